"""Floor-plan geometry of the flight: is a point inside the floor polygon, and where is a
room's centre (the default start). Plain NumPy on (V, 2) polygons [m], so dronesim needs
no room package for it (an `acoustics.Room`'s `.floor` is such a polygon)."""

import numpy as np


def point_in_polygon(pt, poly: np.ndarray) -> bool:
    """Even-odd ray casting test of a 2-D point against a polygon (V, 2)."""
    x, y = float(pt[0]), float(pt[1])
    inside = False
    n = len(poly)
    for i in range(n):
        (x1, y1), (x2, y2) = poly[i], poly[(i + 1) % n]
        if (y1 > y) != (y2 > y):
            xc = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
            if xc > x:
                inside = not inside
    return inside


def _edge_distance(pt, poly: np.ndarray) -> float:
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a
    u = np.clip(((pt - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-300), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + u[:, None] * ab - pt, axis=1)))


def room_centre(poly: np.ndarray) -> np.ndarray:
    """The floor polygon's area centroid, or, where that falls outside (an L-shaped room),
    the interior point of a 5 cm grid farthest from the walls."""
    x, y = poly[:, 0], poly[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    A = cross.sum() / 2
    c = np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / (6 * A)
    if point_in_polygon(c, poly):
        return c
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    best, bd = None, -1.0
    for gx in np.arange(lo[0], hi[0], 0.05):
        for gy in np.arange(lo[1], hi[1], 0.05):
            q = np.array([gx, gy])
            if point_in_polygon(q, poly):
                dist = _edge_distance(q, poly)
                if dist > bd:
                    best, bd = q, dist
    if best is None:
        raise ValueError("the room's floor polygon has no interior point on a 5 cm grid")
    return best

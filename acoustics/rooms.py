"""Rooms: extruded floor polygons with height and absorption; loading, validation, SDF and
the grid of valid drone poses.

A room file is JSON:

    {"name": "room", "floor": [[x, y], ...], "height": 3.0,
     "absorption": {"walls": 0.2, "floor": 0.3, "ceiling": 0.2}}

`floor` is a simple polygon (not closed: the last vertex is not repeated). Vertices given
clockwise are reversed automatically to counter-clockwise (the order is a convention, not
an error); everything else that is wrong is refused with a ValueError naming the problem.
"""

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from assets import BUILTIN_ROOMS as BUILTIN_ROOMS  # re-exported: acoustics.ROOM_NAMES
from assets import ROOMS_DIR
from dronesim.constants import MIC_RADIUS

GEOM_EPS = 1e-9
"""Geometric tolerance [m]: vertices closer than this are 'repeated'; areas below its square
are 'zero'. Room plans are given to mm at best, so 1 nm is far below any real feature."""


@dataclass(frozen=True)
class Room:
    """An extruded polygon room: vertical walls on a floor polygon, flat floor and ceiling."""

    name: str
    """name: room name (built-in name or file stem)."""
    floor: np.ndarray
    """floor: floor polygon vertices [m] (V, 2), counter-clockwise, not closed."""
    height: float
    """height: floor-to-ceiling height [m]."""
    absorption_walls: float
    """absorption_walls: energy absorption coefficient α of every wall, in [0, 1)."""
    absorption_floor: float
    """absorption_floor: energy absorption coefficient α of the floor, in [0, 1)."""
    absorption_ceiling: float
    """absorption_ceiling: energy absorption coefficient α of the ceiling, in [0, 1)."""

    @property
    def nwall(self) -> int:
        """Number of vertical walls (= floor vertices)."""
        return int(self.floor.shape[0])

    @property
    def walls(self) -> tuple[np.ndarray, np.ndarray]:
        """Wall segments (a (V, 2), b (V, 2)) [m]: wall i runs from vertex i to vertex i+1."""
        a = np.asarray(self.floor, dtype=np.float64)
        return a, np.roll(a, -1, axis=0)

    @property
    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        """Floor bounding box (lo (2,), hi (2,)) [m]."""
        return self.floor.min(axis=0), self.floor.max(axis=0)

    @property
    def is_rectangle(self) -> bool:
        """True for an axis-aligned rectangular floor (a shoebox room)."""
        f = self.floor
        if f.shape[0] != 4:
            return False
        lo, hi = self.bbox
        corners = {(float(x), float(y)) for x in (lo[0], hi[0]) for y in (lo[1], hi[1])}
        return {(float(x), float(y)) for x, y in f} == corners

    @property
    def area(self) -> float:
        """Floor area [m²]."""
        return abs(_signed_area(self.floor))


def _signed_area(v: np.ndarray) -> float:
    x, y = v[:, 0], v[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _orient(a, b, c) -> float:
    return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])


def _on_segment(a, b, p) -> bool:
    return (
        min(a[0], b[0]) - GEOM_EPS <= p[0] <= max(a[0], b[0]) + GEOM_EPS
        and min(a[1], b[1]) - GEOM_EPS <= p[1] <= max(a[1], b[1]) + GEOM_EPS
    )


def _segments_touch(p1, p2, q1, q2) -> bool:
    """Closed segments p1p2 and q1q2 share at least one point."""
    d1, d2 = _orient(q1, q2, p1), _orient(q1, q2, p2)
    d3, d4 = _orient(p1, p2, q1), _orient(p1, p2, q2)
    if d1 * d2 < 0 and d3 * d4 < 0:
        return True
    for d, a, b, p in ((d1, q1, q2, p1), (d2, q1, q2, p2), (d3, p1, p2, q1), (d4, p1, p2, q2)):
        if abs(d) <= GEOM_EPS and _on_segment(a, b, p):
            return True
    return False


MAX_ROOM_COORD = 1e4
"""Largest |floor coordinate| and height [m] of a room: a room 1e300 m wide reached exit 2
only after a burst of overflow warnings (and "Maximum allowed size exceeded"); 10 km is far
past any room the image-source method is meant for."""


def validate_room(room: Room) -> Room:
    """Check a room and return it with a counter-clockwise floor.

    Raises ValueError for: fewer than 3 vertices, non-finite coordinates or ones past
    MAX_ROOM_COORD, repeated vertices, zero area, a self-intersecting (non-simple) polygon,
    a height not in (0, MAX_ROOM_COORD], or an absorption coefficient outside [0, 1). A
    clockwise floor is reversed, not refused.
    """
    v = np.asarray(room.floor, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 3:
        raise ValueError(f"room {room.name!r}: floor must be (V>=3, 2) vertices, got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"room {room.name!r}: floor has non-finite coordinates")
    if np.abs(v).max() > MAX_ROOM_COORD:
        raise ValueError(
            f"room {room.name!r}: floor coordinates must lie within ±{MAX_ROOM_COORD:g} m, "
            f"got {np.abs(v).max():g}"
        )
    nv = v.shape[0]
    for i in range(nv):
        for j in range(i + 1, nv):
            if np.linalg.norm(v[i] - v[j]) < GEOM_EPS:
                raise ValueError(
                    f"room {room.name!r}: repeated vertex {v[i].tolist()} (indices {i} and {j})"
                )
    # All vertices on one line (smallest singular value of the centred vertices ~ 0):
    # checked first, since such a polygon would also read as self-overlapping.
    if np.linalg.svd(v - v.mean(axis=0), compute_uv=False)[-1] < GEOM_EPS:
        raise ValueError(f"room {room.name!r}: floor polygon has zero area")
    for i in range(nv):
        a1, a2 = v[i], v[(i + 1) % nv]
        for j in range(i + 1, nv):
            b1, b2 = v[j], v[(j + 1) % nv]
            adjacent = j == i + 1 or (i == 0 and j == nv - 1)
            if adjacent:
                # Neighbours share one vertex; they may not fold back onto each other.
                shared = a2 if j == i + 1 else a1
                other_a = a1 if j == i + 1 else a2
                other_b = b2 if j == i + 1 else b1
                if (
                    abs(_orient(shared, other_a, other_b)) <= GEOM_EPS
                    and np.dot(other_a - shared, other_b - shared) > 0
                ):
                    raise ValueError(
                        f"room {room.name!r}: floor polygon is not simple: "
                        f"edges {i} and {j} overlap"
                    )
                continue
            if _segments_touch(a1, a2, b1, b2):
                raise ValueError(
                    f"room {room.name!r}: floor polygon is not simple: edges {i} "
                    f"({a1.tolist()}-{a2.tolist()}) and {j} ({b1.tolist()}-{b2.tolist()}) intersect"
                )
    area = _signed_area(v)
    if not (math.isfinite(room.height) and 0 < room.height <= MAX_ROOM_COORD):
        raise ValueError(
            f"room {room.name!r}: height must be in (0, {MAX_ROOM_COORD:g}] m, got {room.height}"
        )
    for what in ("absorption_walls", "absorption_floor", "absorption_ceiling"):
        alpha = getattr(room, what)
        # α = 1 would make every reflection vanish (anechoic), α < 0 would amplify:
        # both are outside what an energy absorption coefficient can be for a real wall.
        if not (0.0 <= alpha < 1.0):
            raise ValueError(f"room {room.name!r}: {what} must be in [0, 1), got {alpha}")
    if area < 0:
        v = v[::-1].copy()  # clockwise -> counter-clockwise (fixed automatically)
    return Room(
        name=room.name,
        floor=v,
        height=float(room.height),
        absorption_walls=float(room.absorption_walls),
        absorption_floor=float(room.absorption_floor),
        absorption_ceiling=float(room.absorption_ceiling),
    )


def room_from_dict(d: dict, name: str = "room") -> Room:
    """Build and validate a Room from the JSON structure documented in this module."""
    try:
        floor = np.asarray(d["floor"], dtype=np.float64)
        height = float(d["height"])
        ab = d["absorption"]
        if isinstance(ab, int | float):
            ab = {"walls": ab, "floor": ab, "ceiling": ab}
        walls, flo, ceil = float(ab["walls"]), float(ab["floor"]), float(ab["ceiling"])
    except (KeyError, TypeError) as exc:
        raise ValueError(f"room {name!r}: missing or malformed field {exc}") from None
    room = Room(
        name=str(d.get("name", name)),
        floor=floor,
        height=height,
        absorption_walls=walls,
        absorption_floor=flo,
        absorption_ceiling=ceil,
    )
    return validate_room(room)


def load_room(name_or_path: str | Path) -> Room:
    """Load a built-in room by name ("room", "office", "apartment") or a user's JSON file.

    "naf:F.pt" gives the room of the neural acoustic field F.pt whose transfer functions
    come from the field (`acoustics.naf.FieldRoom`); "tail:R" (or "tail:R:EARLY:LAST") the
    room R with a modelled reverberation tail (`acoustics.tail`: R's image sources to order
    EARLY, default 6, then its equivalent shoebox's to order LAST, default 44)."""
    if isinstance(name_or_path, Room):
        return name_or_path
    s = str(name_or_path)
    if s.startswith("naf:"):  # a neural acoustic field's room (acoustics/naf.py)
        from acoustics.naf import field_room

        return field_room(s[4:])
    if s.startswith("tail:"):  # a modelled tail (acoustics/tail.py)
        from acoustics.tail import EARLY_ORDER, TAIL_ORDER, tail_room

        name, *orders = s[5:].split(":")
        try:
            early, last = (int(orders[0]), int(orders[1])) if orders else (EARLY_ORDER, TAIL_ORDER)
        except (ValueError, IndexError):
            raise ValueError(f"room {s!r}: expected tail:ROOM or tail:ROOM:EARLY:LAST") from None
        return tail_room(name, early, last)
    path = ROOMS_DIR / f"{s}.json" if s in BUILTIN_ROOMS else Path(s)
    if not path.is_file():
        raise ValueError(
            f"unknown room {s!r}: not a built-in ({', '.join(BUILTIN_ROOMS)}) nor a file"
        )
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"room file {path}: invalid JSON ({exc})") from None
    return room_from_dict(d, name=path.stem)


def room_to_dict(room: Room) -> dict:
    """The JSON structure of a room (inverse of `room_from_dict`)."""
    return {
        "name": room.name,
        "floor": np.asarray(room.floor).tolist(),
        "height": room.height,
        "absorption": {
            "walls": room.absorption_walls,
            "floor": room.absorption_floor,
            "ceiling": room.absorption_ceiling,
        },
    }


def _inside_2d(floor: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Even-odd crossing test: (n,) bool, True strictly inside (boundary is measure zero)."""
    x, y = pts[:, 0:1], pts[:, 1:2]
    a = floor[None, :, :]
    b = np.roll(floor, -1, axis=0)[None, :, :]
    ay, by = a[..., 1], b[..., 1]
    cond = (ay > y) != (by > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xc = a[..., 0] + (y - ay) * (b[..., 0] - a[..., 0]) / (by - ay)
    cross = cond & (x < xc)
    return (np.sum(cross, axis=1) % 2) == 1


def _dist_to_walls_2d(floor: np.ndarray, pts: np.ndarray) -> np.ndarray:
    a = floor[None, :, :]
    ab = np.roll(floor, -1, axis=0)[None, :, :] - a
    ap = pts[:, None, :] - a
    t = np.clip(np.sum(ap * ab, -1) / np.sum(ab * ab, -1), 0.0, 1.0)
    d = ap - t[..., None] * ab
    return np.sqrt(np.min(np.sum(d * d, -1), axis=1))


def room_sdf(room: Room, pts: np.ndarray) -> np.ndarray:
    """Signed distance [m] from points to the room's boundary, negative inside.

    pts (n, 2): distance to the walls in the floor plane. pts (n, 3): the exact SDF of the
    extruded room (walls, floor z=0 and ceiling z=height).
    """
    pts = np.atleast_2d(np.asarray(pts, dtype=np.float64))
    if pts.shape[1] not in (2, 3):
        raise ValueError(f"room_sdf: points must be (n, 2) or (n, 3), got {pts.shape}")
    floor = np.asarray(room.floor, dtype=np.float64)
    d = _dist_to_walls_2d(floor, pts[:, :2])
    s2 = np.where(_inside_2d(floor, pts[:, :2]), -d, d)
    if pts.shape[1] == 2:
        return s2
    z = pts[:, 2]
    sz = np.maximum(-z, z - room.height)
    # Exact SDF of an extrusion: the 2D and 1D SDFs combined like a box corner.
    w = np.stack([s2, sz], axis=1)
    return np.minimum(w.max(axis=1), 0.0) + np.linalg.norm(np.maximum(w, 0.0), axis=1)


def room_sdf_torch(room: Room, pts):
    """Torch version of `room_sdf` (pts (n, 2|3) tensor), differentiable in pts.

    The gradient is that of the distance to the nearest wall (piecewise smooth); the
    inside/outside sign is piecewise constant.
    """
    import torch

    floor = torch.as_tensor(np.asarray(room.floor), dtype=pts.dtype, device=pts.device)
    a = floor[None, :, :]
    ab = torch.roll(floor, -1, dims=0)[None, :, :] - a
    p2 = pts[:, :2]
    ap = p2[:, None, :] - a
    t = torch.clamp((ap * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    diff = ap - t[..., None] * ab
    d2 = (diff * diff).sum(-1).min(dim=1).values
    d = torch.sqrt(d2 + 1e-300)  # +tiny keeps the gradient finite exactly on a wall
    inside = torch.as_tensor(
        _inside_2d(np.asarray(room.floor), p2.detach().cpu().numpy()), device=pts.device
    )
    s2 = torch.where(inside, -d, d)
    if pts.shape[1] == 2:
        return s2
    z = pts[:, 2]
    sz = torch.maximum(-z, z - room.height)
    w = torch.stack([s2, sz], dim=1)
    return torch.clamp(w.max(dim=1).values, max=0.0) + torch.sqrt(
        (torch.clamp(w, min=0.0) ** 2).sum(1) + 1e-300
    )


def check_inside(room: Room, point, what: str = "point", margin: float = 0.0) -> np.ndarray:
    """Return `point` as a float array, or raise ValueError if it is not inside the room.

    point: (2,) floor position or (3,) position [m]; margin [m]: required clearance.
    """
    p = np.asarray(point, dtype=np.float64).reshape(-1)
    if p.shape[0] not in (2, 3) or not np.all(np.isfinite(p)):
        raise ValueError(f"{what} must be 2 or 3 finite coordinates, got {point!r}")
    s = float(room_sdf(room, p[None, :])[0])
    if s >= -margin:
        raise ValueError(
            f"{what} {p.tolist()} is outside room {room.name!r}"
            + (f" (or within {margin} m of a wall)" if margin > 0 else "")
            + f": signed distance {s:+.3f} m"
        )
    return p


def pose_grid(
    room: Room, spacing: float = 0.05, norient: int = 32, margin: float = 0.1
) -> np.ndarray:
    """The valid drone poses: (n, 3) [x [m], y [m], yaw [rad]].

    Centres on the grid of multiples of `spacing` whose disk of radius MIC_RADIUS + margin
    (the whole microphone ring, whatever the yaw, plus a clearance) lies inside the floor
    polygon, times `norient` yaws k·2π/norient.
    """
    if spacing <= 0 or norient < 1 or margin < 0:
        raise ValueError(
            f"pose_grid: need spacing > 0, norient >= 1, margin >= 0; "
            f"got {spacing}, {norient}, {margin}"
        )
    lo, hi = room.bbox
    xs = np.arange(math.ceil(lo[0] / spacing), math.floor(hi[0] / spacing) + 1) * spacing
    ys = np.arange(math.ceil(lo[1] / spacing), math.floor(hi[1] / spacing) + 1) * spacing
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    centres = np.stack([gx.ravel(), gy.ravel()], axis=1)
    # A disk lies inside a simple polygon iff its centre is inside and no wall is closer
    # than the radius.
    ok = room_sdf(room, centres) <= -(MIC_RADIUS + margin)
    centres = centres[ok]
    yaw = np.arange(norient) * (2.0 * math.pi / norient)
    out = np.empty((centres.shape[0] * norient, 3))
    out[:, :2] = np.repeat(centres, norient, axis=0)
    out[:, 2] = np.tile(yaw, centres.shape[0])
    return out


def uniform_poses(
    room: Room, n: int, seed: int = 0, norient: int = 16, margin: float = 0.1
) -> np.ndarray:
    """n poses (n, 3) [x [m], y [m], yaw [rad]]: positions uniform over the floor where the
    whole ring has `pose_grid`'s clearance (MIC_RADIUS + margin from every wall), yaws
    k·2π/norient drawn uniformly; a function of `seed` alone. Unlike the grid's they fall
    between its points: a held-out set of any size (the paper tests on 12 575 samples)."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"uniform_poses: need n >= 1 poses, got {n!r}")
    if norient < 1 or margin < 0:
        raise ValueError(f"uniform_poses: need norient >= 1, margin >= 0; got {norient}, {margin}")
    rng = np.random.default_rng([int(seed), 0x0FF6])
    lo, hi = (np.asarray(b, dtype=np.float64) for b in room.bbox)
    out: list = []
    for _ in range(1000):
        xy = rng.uniform(lo, hi, size=(4 * n, 2))
        xy = xy[room_sdf(room, xy) <= -(MIC_RADIUS + margin)]
        out.extend(xy[: n - len(out)])
        if len(out) == n:
            break
    else:
        raise ValueError(
            f"room {room.name!r}: no room for the ring with {margin} m clearance anywhere"
        )
    yaw = rng.integers(0, norient, size=n) * (2.0 * math.pi / norient)
    return np.column_stack([np.array(out), yaw])


def clamp_inside(room: Room, xy, clearance: float) -> np.ndarray:
    """The floor point nearest to `xy` (2,) [m] whose distance to every wall is at least
    `clearance` [m]: `xy` itself when it has that clearance. What a position estimate is
    clamped to before a drone's sound is synthesized there (a fix near a wall may put the
    microphone ring, MIC_RADIUS around it, through the wall).

    Moves the point to `clearance` from its nearest wall point, along the line through it,
    and repeats (near a corner the other wall may then be the nearer); should that not
    converge, the nearest point of a 1 cm grid of the admissible region. ValueError if
    the room has no point with that clearance."""
    p0 = np.asarray(xy, dtype=np.float64).reshape(-1)
    if p0.shape[0] < 2 or not np.all(np.isfinite(p0[:2])):
        raise ValueError(f"a floor position needs 2 finite coordinates, got {xy!r}")
    if not (np.isfinite(clearance) and clearance >= 0):
        raise ValueError(f"clearance must be finite and >= 0 m, got {clearance}")
    floor = np.asarray(room.floor, dtype=np.float64)
    a, ab = floor, np.roll(floor, -1, axis=0) - floor
    target = -float(clearance) - 1e-9
    p = p0[:2].copy()
    for _ in range(50):
        if float(room_sdf(room, p[None, :])[0]) <= target:
            return p
        t = np.clip(np.sum((p - a) * ab, -1) / np.sum(ab * ab, -1), 0.0, 1.0)
        q = a + t[:, None] * ab
        w = int(np.argmin(np.sum((p - q) ** 2, -1)))
        inside = bool(_inside_2d(floor, p[None, :])[0])
        d = p - q[w]
        nd = float(np.linalg.norm(d))
        if nd < 1e-12:  # on the wall: its inward normal (the floor is counter-clockwise or not)
            nrm = np.array([-ab[w, 1], ab[w, 0]]) / np.linalg.norm(ab[w])
            if not _inside_2d(floor, (q[w] + 1e-6 * nrm)[None, :])[0]:
                nrm = -nrm
        else:
            nrm = d / nd if inside else -d / nd
        p = q[w] + (float(clearance) + 1e-6) * nrm
    lo, hi = room.bbox
    xs = np.arange(lo[0], hi[0] + 1e-9, 0.01)
    ys = np.arange(lo[1], hi[1] + 1e-9, 0.01)
    g = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    g = g[np.asarray(room_sdf(room, g)) <= target]
    if g.shape[0] == 0:
        raise ValueError(f"room {room.name!r} has no point {clearance} m from every wall")
    return g[int(np.argmin(np.sum((g - p0[:2]) ** 2, axis=1)))]


def resolve_acoustics(args) -> None:
    """`--acoustics naf:F.pt`: check that the field was fitted in --room (the same name and
    floor; --room may be left out) and point args.room at the field (`acoustics.load_room`
    reads "naf:F.pt" as the field's room), so every command that loads --room takes its
    transfer functions from the field; args.acoustics stays as given, for the outputs.
    ValueError (the CLI's one-line error) names a bad value or another room's field."""
    acx = getattr(args, "acoustics", None)
    if acx is None or acx == "ism":
        return
    if not isinstance(acx, str) or not acx.startswith("naf:") or len(acx) == 4:
        raise ValueError(f"--acoustics must be ism or naf:FIELD.pt, got {acx!r}")
    field = load_room(acx)
    if getattr(args, "room", None):
        room = load_room(args.room)
        same = (
            room.name == field.name
            and np.shape(room.floor) == np.shape(field.floor)
            and np.allclose(room.floor, field.floor)
            and room.height == field.height
        )
        if not same:
            raise ValueError(
                f"--acoustics {acx}: the field was fitted in room {field.name!r}, not in "
                f"--room {args.room!r}"
            )
    args.room = acx

"""The shoebox image lattice: the one generator of image sources for a rectangular room.

Every image-source path of the project takes a shoebox room's images from here: the ISM
(`acoustics.ism.build_images`, the CPU path of every room, factored into floor-plane × z
images) and the batched Warp kernels of `acoustics.propagate.ShoeboxTransfer` (the GPU path
of `MicSynth` and the dataset), which compute the positions in-kernel from this lattice's
indices with the same per-axis formula. The floor/ceiling images of polygon rooms are the z
axis of the same lattice (`axis_lattice`).

Per axis with walls at 0 and L (coordinates relative to the room's floor corner), image
index m ∈ [-N, N] has coordinate

    m·L + x        (m even: an even number of bounces, the source translated)
    (m+1)·L − x    (m odd: mirrored)

and has bounced |m| times, split between the walls: m > 0 hits the upper wall first, so
ceil(m/2) upper and floor(m/2) lower bounces; m < 0 the reverse. A 3D image n = (nx, ny, nz)
belongs to order N when |nx| + |ny| + |nz| ≤ N (pyroomacoustics' meaning of order; 377
images at N = 6). Each bounce scales the pressure by sqrt(1 − α) of its surface (α: energy
absorption; one α for the four walls, one for the floor, one for the ceiling).
"""

import math
from dataclasses import dataclass

import numpy as np


def rect_bounds(room) -> tuple[float, float, float, float]:
    """(x0, y0, x1, y1) [m] of an axis-aligned rectangular floor; ValueError otherwise."""
    floor = np.asarray(room.floor, dtype=np.float64)
    x0, y0 = floor.min(axis=0)
    x1, y1 = floor.max(axis=0)
    corners = {(x0, y0), (x1, y0), (x1, y1), (x0, y1)}
    if floor.shape != (4, 2) or {tuple(p) for p in floor} != corners:
        raise ValueError(
            f"room {room.name!r} is not an axis-aligned rectangle: shoebox images need one "
            "(use acoustics.ism.transfer_functions for polygon rooms)"
        )
    return float(x0), float(y0), float(x1), float(y1)


def is_shoebox(room) -> bool:
    """Whether the room is an axis-aligned rectangle (or None, the free field): the rooms
    whose images this lattice gives (a neural acoustic field room is not one)."""
    if room is None:
        return True
    if getattr(room, "field", None) is not None:  # acoustics.naf.FieldRoom
        return False
    try:
        rect_bounds(room)
    except ValueError:
        return False
    return True


def _check_order(order) -> int:
    if isinstance(order, bool) or not isinstance(order, int | np.integer) or order < 0:
        raise ValueError(f"order must be an integer >= 0, got {order!r}")
    return int(order)


def axis_lattice(order: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One axis of the lattice: indices m = -order..order (2·order+1,) int64 and the number
    of bounces on the lower and the upper wall of each, (n_lo, n_hi) int64."""
    order = _check_order(order)
    m = np.arange(-order, order + 1, dtype=np.int64)
    n_hi = np.where(m > 0, (m + 1) // 2, (-m) // 2)
    return m, np.abs(m) - n_hi, n_hi


def axis_coordinate(m: np.ndarray, length: float, rel: np.ndarray) -> np.ndarray:
    """Coordinate of image index m of a point at `rel` (relative to the lower wall) on an
    axis of `length` [m]: m·L + rel (m even) or (m+1)·L − rel (m odd); broadcasts."""
    m = np.asarray(m)
    return np.where(m % 2 != 0, (m + 1) * length - rel, m * length + rel)


@dataclass(frozen=True)
class ShoeboxLattice:
    """The images of a shoebox room up to `order` reflections (I images, the source first;
    sorted by total reflections, then by index (nx, ny, nz))."""

    order: int
    origin: np.ndarray
    """origin: the floor corner (x0, y0, 0) [m] (3,); the lattice's coordinates start here."""
    size: np.ndarray
    """size: box size (Lx, Ly, height) [m] (3,)."""
    index: np.ndarray
    """index: image indices n = (nx, ny, nz) (I, 3) int64."""
    gain_xy: np.ndarray
    """gain_xy: the walls' pressure factor sqrt(1-α_walls)^(|nx|+|ny|) (I,)."""
    gain_z: np.ndarray
    """gain_z: the floor's and ceiling's factor sqrt(1-α_f)^n_floor·sqrt(1-α_c)^n_ceil (I,)."""
    gains: np.ndarray
    """gains: total pressure gain per image (I,)."""

    @property
    def nimage(self) -> int:
        return int(self.index.shape[0])

    @property
    def nrefl(self) -> np.ndarray:
        """Total reflections |nx|+|ny|+|nz| per image (I,) int64."""
        return np.abs(self.index).sum(axis=1)

    def positions(self, src: np.ndarray) -> np.ndarray:
        """Image positions (S, I, 3) [m] of sources src (S, 3) (or (3,)) [m]."""
        rel = np.asarray(src, dtype=np.float64).reshape(-1, 3) - self.origin
        pos = axis_coordinate(self.index[None], self.size, rel[:, None, :])
        return pos + self.origin


def shoebox_lattice(room, order: int) -> ShoeboxLattice:
    """The image lattice of a shoebox room (see the module docstring); `room=None` is the
    free field: one image, the source, gain 1."""
    order = _check_order(order)
    if room is None:
        one = np.ones(1)
        return ShoeboxLattice(0, np.zeros(3), np.ones(3), np.zeros((1, 3), np.int64), one, one, one)
    x0, y0, x1, y1 = rect_bounds(room)
    m, n_lo, n_hi = axis_lattice(order)
    grid = np.stack(np.meshgrid(m, m, m, indexing="ij"), axis=-1).reshape(-1, 3)
    keep = np.abs(grid).sum(axis=1) <= order
    pick = np.flatnonzero(keep)[np.argsort(np.abs(grid[keep]).sum(axis=1), kind="stable")]
    n = grid[pick]
    iz = n[:, 2] + order  # position of nz in the axis arrays
    rw = math.sqrt(1.0 - room.absorption_walls)
    rf = math.sqrt(1.0 - room.absorption_floor)
    rc = math.sqrt(1.0 - room.absorption_ceiling)
    gain_xy = rw ** (np.abs(n[:, 0]) + np.abs(n[:, 1]))
    floor_part, ceil_part = rf ** n_lo[iz], rc ** n_hi[iz]
    return ShoeboxLattice(
        order=order,
        origin=np.array([x0, y0, 0.0]),
        size=np.array([x1 - x0, y1 - y0, float(room.height)]),
        index=n,
        gain_xy=gain_xy,
        gain_z=floor_part * ceil_part,
        gains=gain_xy * floor_part * ceil_part,
    )


def z_images(room, z: np.ndarray, order: int):
    """Floor/ceiling images of any extruded room (the lattice's z axis), for sources at
    heights z (S,) [m]: z_img (S, Z) [m], z_sign dz_img/dz_src (Z,), gains (Z,), bounces
    (Z,) int32 ascending (the order the ISM kernels sum them in: bounces, then image
    height offset, mirrored before translated)."""
    m, n_lo, n_hi = axis_lattice(order)
    rf = math.sqrt(1.0 - room.absorption_floor)
    rc = math.sqrt(1.0 - room.absorption_ceiling)
    sign = np.where(m % 2 != 0, -1.0, 1.0)
    perm = np.lexsort((sign, (m + 1) // 2, np.abs(m)))
    m, n_lo, n_hi, sign = m[perm], n_lo[perm], n_hi[perm], sign[perm]
    gains = np.array([rf ** int(a) * rc ** int(b) for a, b in zip(n_lo, n_hi)])
    z = np.asarray(z, dtype=np.float64).reshape(-1)
    return (
        axis_coordinate(m[None], float(room.height), z[:, None]),
        sign,
        gains,
        np.abs(m).astype(np.int32),
    )

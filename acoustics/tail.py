"""A modelled reverberation tail for polygon rooms (issue 15; docs/naf.md, "A modelled tail").

The image-source sum of a non-convex floor converges slowly: `office` needs order ~44 and
`apartment` more for the 50–2000 Hz transfer functions to change by < 2 % from ten orders
more, and their beam-traced image trees cost ~28× a shoebox's per pair (docs/naf.md), so
full-reverberation training windows by the polygon ISM alone are out of reach on a CPU.
Late reflections are diffuse: their statistics are set by the room's volume, surface and
absorption, not by the floor's shape. `TailField` therefore keeps the polygon's own
image sources up to `early_order` and adds, as the field's residual, the reflections of
order `early_order` + 1 … `tail_order` of the **equivalent shoebox**: the rectangle with
the same floor area and perimeter (so the same volume, surface and absorption, hence the
same Sabine/Eyring decay), with positions mapped affinely from the floor's bounding box
onto it. The tail is deterministic and smooth in the positions (mics a few cm apart get
correlated tails, as in a diffuse field), differentiable through the gridded image sum, and
cheap (`acoustics.grid_ism`).

Measured against the polygon ISM's own orders 7–30 (4 × 4 pairs, five bands of 50–2000 Hz;
`python -m benchmarks.naf tail --room R`, docs/naf.md): the equivalent box's tail energy is
0.81–1.11 × the polygon's in `office` and 0.86–1.44 × in `apartment`; the early parts
(order ≤ 6) 0.94–1.21 × and 0.99–1.24 ×. The tail's
complex values are not the polygon's (no model can interpolate a diffuse field at the
positions' spacing: docs/naf.md, "Why the learned residual did not fit"): it is a stand-in
with the right energy and decay, not a prediction of measured RIRs.

`load_room("tail:office")` gives a `acoustics.naf.FieldRoom` with this field, so every
command takes it (`dronesim train --room tail:office ...`).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from acoustics import grid_ism
from acoustics.naf import FieldRoom, NeuralAcousticField
from acoustics.rooms import Room
from dronesim.constants import C_SOUND, FS, P

EARLY_ORDER = 6
"""Polygon image sources kept exactly (the shipped polygon fields' geometric order)."""

TAIL_ORDER = 44
"""Last order of the equivalent shoebox's tail: its 50–2000 Hz transfer functions change by
1.2 % (office's box; max 1.5 %) and 0.4 % (apartment's; max 0.6 %) from order 44 to 54
(median over 16 pairs; `benchmarks.naf tail`): under the 2 % of issue 15's criterion."""

GRID_POINTS = grid_ism.GRID_MAX
"""The tail's fixed grid for bins up to `grid_ism.max_bin(8192)` (a bin's value depends on
the positions alone); higher bins take the grid their largest bin needs."""


def floor_area_perimeter(room: Room) -> tuple[float, float]:
    """Floor area [m²] (`Room.area`) and perimeter [m] of the room's polygon."""
    fl = np.asarray(room.floor, dtype=np.float64)
    perimeter = float(np.sum(np.linalg.norm(np.roll(fl, -1, axis=0) - fl, axis=1)))
    return room.area, perimeter


def equivalent_box(room: Room) -> Room:
    """The rectangle (origin at 0) with the floor's area and perimeter, the room's height and
    absorption: the same volume and surface, hence the same diffuse-field decay."""
    area, perimeter = floor_area_perimeter(room)
    half = perimeter / 2.0
    disc = half * half - 4.0 * area
    if area <= 0 or disc < -1e-9:
        raise ValueError(
            f"room {room.name!r}: no rectangle has area {area:g} m² and perimeter "
            f"{perimeter:g} m (needs perimeter² ≥ 16·area)"
        )
    a = (half + math.sqrt(max(disc, 0.0))) / 2.0
    b = half - a
    lo, hi = room.bbox
    if (hi[0] - lo[0]) < (hi[1] - lo[1]):  # keep the long side along the floor's long side
        a, b = b, a
    return Room(
        name=f"{room.name}-equivalent-box",
        floor=np.array([[0.0, 0.0], [a, 0.0], [a, b], [0.0, b]]),
        height=room.height,
        absorption_walls=room.absorption_walls,
        absorption_floor=room.absorption_floor,
        absorption_ceiling=room.absorption_ceiling,
    )


class TailField(NeuralAcousticField):
    """H = polygon ISM(early_order) + the equivalent shoebox's orders early_order+1 …
    tail_order (the module docstring), with the `NeuralAcousticField` query API: the
    residual is the modelled tail. Nothing is learned: the base class's network is built at
    its smallest size and never evaluated (its `basis` still marks the field's device)."""

    residual_per_bin = True
    """The tail's bins come from one fixed grid: a bin's value does not depend on the other
    bins asked with it (`MicSynth` then computes it once for all of a pose's blocks)."""

    def __init__(
        self,
        room: Room,
        early_order: int = EARLY_ORDER,
        tail_order: int = TAIL_ORDER,
        fs: float = FS,
        period: int = P,
        c: float = C_SOUND,
    ):
        if not isinstance(tail_order, int) or not early_order < tail_order <= grid_ism.AXIS_MAX:
            raise ValueError(
                f"tail_order must be an integer in ({early_order}, {grid_ism.AXIS_MAX}], "
                f"got {tail_order!r}"
            )
        super().__init__(
            room, geo_order=early_order, kmax=0, rank=1, width=1, depth=1, nfreq=1,
            fs=fs, period=period, c=c,
        )  # fmt: skip
        self.box = equivalent_box(room)
        self.tail_order = tail_order
        lo, hi = room.bbox
        scale = [self.box.bbox[1][0] / (hi[0] - lo[0]), self.box.bbox[1][1] / (hi[1] - lo[1]), 1.0]
        self.register_buffer("map_lo", torch.tensor([lo[0], lo[1], 0.0], dtype=torch.float64))
        self.register_buffer("map_scale", torch.tensor(scale, dtype=torch.float64))

    def to_box(self, pos: torch.Tensor) -> torch.Tensor:
        """Positions (..., 3) [m] in the room -> the equivalent box (bounding box onto box)."""
        lo, sc = self.map_lo.to(pos.device), self.map_scale.to(pos.device)
        return ((pos.to(torch.float64) - lo) * sc).to(pos.dtype)

    def residual(self, src: torch.Tensor, mic: torch.Tensor, bins=None) -> torch.Tensor:
        """The tail H (..., S, M, K) for every pair of src (..., S, 3) and mic (..., M, 3)
        (no leading axis or one batch axis), differentiable in the positions."""
        bins = np.arange(self.period // 2 + 1) if bins is None else np.asarray(bins, np.int64)
        single = src.ndim == 2
        s = self.to_box(src[None] if single else src)
        m = self.to_box(mic[None] if single else mic)
        kmax = grid_ism.max_bin(GRID_POINTS)
        parts = []
        for sel, points in ((bins <= kmax, GRID_POINTS), (bins > kmax, None)):
            if not sel.any():
                continue
            b = bins[sel]
            kw = dict(c=self.c, fs=self.fs, period=self.period, grid_points=points)
            dev = s.device
            if points is None and dev.type == "cuda":  # past the CUDA kernel's grid
                s_, m_ = s.cpu(), m.cpu()
            else:
                s_, m_ = s, m
            late = grid_ism.transfer_bins_torch(self.box, s_, m_, b, self.tail_order, **kw)
            early = grid_ism.transfer_bins_torch(self.box, s_, m_, b, self.geo_order, **kw)
            parts.append((sel, (late - early).to(dev)))
        out = torch.zeros(s.shape[:-1] + (m.shape[-2], bins.size), dtype=parts[0][1].dtype,
                          device=s.device)  # fmt: skip
        for sel, h in parts:
            out[..., torch.as_tensor(np.flatnonzero(sel), device=s.device)] = h
        return out[0] if single else out

    def residual_pairs(self, src: torch.Tensor, mic: torch.Tensor, bins=None) -> torch.Tensor:
        """The tail for paired src, mic (n, 3) -> (n, K)."""
        h = self.residual(src.reshape(-1, 1, 3), mic.reshape(-1, 1, 3), bins)
        return h[:, 0, 0]


def tail_room(name_or_room, early_order: int = EARLY_ORDER, tail_order: int = TAIL_ORDER):
    """`load_room("tail:NAME")`: the FieldRoom of `TailField(room)` (float64), named as the
    room (so localizers trained in it pass their room checks)."""
    from acoustics.rooms import load_room

    r = load_room(name_or_room) if isinstance(name_or_room, str) else name_or_room
    field = TailField(r, early_order, tail_order).double()
    return FieldRoom(
        name=r.name, floor=r.floor, height=r.height, absorption_walls=r.absorption_walls,
        absorption_floor=r.absorption_floor, absorption_ceiling=r.absorption_ceiling,
        field=field, field_path=f"tail:{r.name}:{early_order}:{tail_order}",
    )  # fmt: skip

"""Neural acoustic fields: a geometry-anchored, phase-correct, differentiable RIR backend.

A field for one room returns transfer functions at the rFFT bins of the steady-state
period (f_k = k·fs/P, the grid the synthesis uses) for batches of (source, microphone)
positions:

    H(s, m, f_k) = H_geo(s, m, f_k) + H_res(s, m, f_k)

- H_geo: the project's image-source model (`acoustics.ism`) at a low order `geo_order`
  (direct path + early reflections) with continuous delays. It carries the arrival times,
  so the phase is right by construction, and it is differentiable in both positions
  (`ism.transfer_functions_torch`, analytic backward).
- H_res: a learned complex residual for the rest (the late reflections / tail) on the bins
  0..kmax (above kmax it is zero), in modal form: a room's Green's function is
  Σ_n ψ_n(s) ψ_n(m) A_n(f) (mode shapes ψ_n, resonance line shapes A_n), so
  H_res = res_scale · Σ_r φ_r(s) φ_r(m) W_r(k), with learned real mode shapes
  φ = MLP(Fourier features of the position normalised to the room's box) and a learned
  complex basis W_r(k) over the bins. Reciprocal by construction; differentiable in the
  positions through autograd.

Published NAFs (Luo et al. 2022) predict log-magnitude STFTs and put random phase on them;
`random_phase_baseline` is that idea with the true magnitude (an oracle upper bound on how
well any magnitude-only model can match a complex transfer function).

Files: `save_field(field, "F.pt")` writes the state dict (torch.save; read back with
`torch.load(weights_only=True)`) and `F.json` with the metadata (room and its digest, bins,
fs, period, c, geo order, architecture, the training recipe, held-out errors).
`load_field("F.pt")` checks the state dict against the metadata.

`load_room("naf:F.pt")` (acoustics.rooms) gives a `FieldRoom`: the field's room whose
transfer functions come from the field wherever the project asks the rooms contract
(`acoustics.ism.transfer_functions` / `transfer_functions_torch`) for them.
"""

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from acoustics.rooms import Room, room_from_dict, room_to_dict
from dronesim.constants import C_SOUND, FS, P

BAND = (50.0, 2000.0)
"""Band [Hz] of the accuracy figures (the drone's harmonics reach 1.97 kHz)."""

FIELD_FMAX = 2100.0
"""Default top of the residual's bins [Hz]: the band plus the modulation sidebands."""

FORMAT = "dronesim-naf-1"
"""Metadata format tag."""


def default_kmax(fs: float = FS, period: int = P, fmax: float = FIELD_FMAX) -> int:
    """Highest bin of the residual: ceil(fmax·period/fs) (717 at the defaults)."""
    return int(math.ceil(fmax * period / fs))


def band_bins(fs: float = FS, period: int = P, band: tuple = BAND) -> np.ndarray:
    """rFFT bins k with band[0] <= k·fs/period <= band[1] (int64)."""
    k = np.arange(period // 2 + 1)
    f = k * fs / period
    return k[(f >= band[0]) & (f <= band[1])].astype(np.int64)


def room_digest(room: Room) -> str:
    """sha256 of the room's canonical JSON (geometry and absorption, not the name)."""
    d = room_to_dict(room)
    d.pop("name", None)
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


def relative_error(h_pred: np.ndarray, h_true: np.ndarray) -> np.ndarray:
    """Per-pair relative complex error ||ĥ - h||₂ / ||h||₂ over the last axis (bins)."""
    h_pred, h_true = np.asarray(h_pred), np.asarray(h_true)
    return np.linalg.norm(h_pred - h_true, axis=-1) / np.linalg.norm(h_true, axis=-1)


def random_phase_baseline(h_true: np.ndarray, seed: int = 0) -> np.ndarray:
    """|h| e^{iφ}, φ uniform: a magnitude-only model with random phase (NAF as published),
    given the exact magnitude (no magnitude-only model can do better on average)."""
    rng = np.random.default_rng(seed)
    phi = rng.uniform(0.0, 2.0 * np.pi, size=np.shape(h_true))
    return np.abs(h_true) * np.exp(1j * phi)


class NeuralAcousticField(torch.nn.Module):
    """H(s, m, f_k) = ISM(geo_order) + learned residual (see the module docstring).

    room: the room (geometry for the ISM part and the position normalisation).
    geo_order: image-source order of the geometric part (0 = direct path only).
    kmax: the residual lives on bins 0..kmax (zero above).
    rank, width, depth, nfreq, sigma: residual architecture (R complex basis functions,
    MLP width and hidden layers, Fourier feature count and scale [cycles per room size]).
    seed: seeds the Fourier features and the initial weights.
    """

    def __init__(
        self,
        room: Room,
        geo_order: int = 2,
        kmax: int | None = None,
        rank: int = 48,
        width: int = 192,
        depth: int = 2,
        nfreq: int = 64,
        sigma: float = 3.0,
        seed: int = 0,
        fs: float = FS,
        period: int = P,
        c: float = C_SOUND,
    ):
        super().__init__()
        if not isinstance(geo_order, int) or geo_order < 0:
            raise ValueError(f"geo_order must be an integer >= 0, got {geo_order!r}")
        kmax = default_kmax(fs, period) if kmax is None else int(kmax)
        if not 0 <= kmax <= period // 2:
            raise ValueError(f"kmax must be in [0, {period // 2}], got {kmax}")
        for name, v in (("rank", rank), ("width", width), ("depth", depth), ("nfreq", nfreq)):
            if int(v) < 1:
                raise ValueError(f"{name} must be >= 1, got {v}")
        self.room = room
        self.geo_order = geo_order
        self.kmax = kmax
        self.fs, self.period, self.c = float(fs), int(period), float(c)
        self.arch = dict(
            rank=int(rank), width=int(width), depth=int(depth), nfreq=int(nfreq), sigma=sigma
        )
        self.seed = int(seed)
        gen = torch.Generator().manual_seed(seed)
        lo, hi = room.bbox
        self.register_buffer("lo", torch.tensor([lo[0], lo[1], 0.0], dtype=torch.float32))
        size = [hi[0] - lo[0], hi[1] - lo[1], room.height]
        self.register_buffer("size", torch.tensor(size, dtype=torch.float32))
        self.register_buffer("ff", torch.randn(3, nfreq, generator=gen) * sigma)
        self.register_buffer("res_scale", torch.ones(()))

        layers: list[torch.nn.Module] = []
        n_in = 2 * nfreq
        for _ in range(depth):
            lin = torch.nn.Linear(n_in, width)
            layers += [lin, torch.nn.SiLU()]
            n_in = width
        layers.append(torch.nn.Linear(n_in, rank))
        self.mlp = torch.nn.Sequential(*layers)
        with torch.no_grad():
            for m in self.mlp:
                if isinstance(m, torch.nn.Linear):
                    w = torch.empty_like(m.weight)
                    torch.nn.init.kaiming_uniform_(w, a=math.sqrt(5), generator=gen)
                    m.weight.copy_(w)
                    m.bias.zero_()
        self.basis = torch.nn.Parameter(
            torch.randn(2, rank, kmax + 1, generator=gen) / math.sqrt(2 * rank)
        )

    # ---------------------------------------------------------------- residual

    def modes(self, pos: torch.Tensor) -> torch.Tensor:
        """Learned real mode shapes φ_r(x) (..., R) at positions (..., 3) [m]."""
        dt = self.basis.dtype
        u = (pos.to(dt) - self.lo.to(dt)) / self.size.to(dt)
        x = 2.0 * math.pi * (u @ self.ff.to(dt))
        return self.mlp(torch.cat([torch.sin(x), torch.cos(x)], dim=-1))

    def coefficients(self, src: torch.Tensor, mic: torch.Tensor) -> torch.Tensor:
        """Coefficients c_r = φ_r(src)·φ_r(mic) (..., R) for paired positions (..., 3) [m]:
        a modal expansion H_res = Σ_r φ_r(s) φ_r(m) W_r(f), reciprocal (H(s,m) = H(m,s))
        and separable, so every position informs the mode shapes through all its pairs."""
        return self.modes(src) * self.modes(mic)

    def residual_pairs(self, src: torch.Tensor, mic: torch.Tensor, bins=None) -> torch.Tensor:
        """H_res complex (..., K) for paired src, mic (..., 3) at bins (K,) (default
        0..kmax); bins above kmax give 0."""
        bins = np.arange(self.kmax + 1) if bins is None else np.asarray(bins, dtype=np.int64)
        return self._real_edges(self._residual(src, mic, bins), bins)

    def _real_edges(self, h: torch.Tensor, bins: np.ndarray) -> torch.Tensor:
        """A real RIR has a real DC bin (and Nyquist bin): drop the residual's imaginary
        part there."""
        edge = (bins == 0) | (bins == self.period // 2)
        if not edge.any():
            return h
        keep = torch.as_tensor((~edge).astype(np.float64), dtype=h.real.dtype, device=h.device)
        return torch.complex(h.real, h.imag * keep)

    def _residual(self, src, mic, bins) -> torch.Tensor:
        return self._from_coefficients(self.coefficients(src, mic), bins)

    def _from_coefficients(self, c: torch.Tensor, bins: np.ndarray) -> torch.Tensor:
        w = torch.complex(self.basis[0], self.basis[1])  # (R, kmax+1)
        c = torch.complex(c, torch.zeros_like(c))
        if bins.size == self.kmax + 1 and np.array_equal(bins, np.arange(self.kmax + 1)):
            return (c @ w) * self.res_scale.to(self.basis.dtype)
        inside = bins <= self.kmax
        out = torch.zeros(c.shape[:-1] + (bins.size,), dtype=c.dtype, device=c.device)
        if inside.any():
            idx = torch.as_tensor(bins[inside], device=c.device)
            cols = torch.as_tensor(np.flatnonzero(inside), device=c.device)
            out[..., cols] = (c @ w[:, idx]) * self.res_scale.to(self.basis.dtype)
        return out

    def residual(self, src: torch.Tensor, mic: torch.Tensor, bins=None) -> torch.Tensor:
        """H_res complex (..., S, M, K) for every pair of src (..., S, 3) and mic (..., M, 3)
        (leading batch axes shared): the mode shapes are evaluated once per position and
        multiplied out (S + M network evaluations, not S·M)."""
        bins = np.arange(self.kmax + 1) if bins is None else np.asarray(bins, dtype=np.int64)
        c = self.modes(src)[..., :, None, :] * self.modes(mic)[..., None, :, :]
        return self._real_edges(self._from_coefficients(c, bins), bins)

    # ---------------------------------------------------------------- queries

    def bins_of(self, freqs) -> np.ndarray:
        """The rFFT bins (int64) of frequencies [Hz] on this field's grid k·fs/period;
        ValueError for a frequency off the grid."""
        f = np.atleast_1d(np.asarray(freqs, dtype=np.float64))
        k = f * self.period / self.fs
        kr = np.rint(k)
        if np.any(np.abs(k - kr) > 1e-6) or np.any(kr < 0) or np.any(kr > self.period // 2):
            bad = f[np.argmax(np.abs(k - kr))]
            raise ValueError(
                f"the field is defined on the bins k·{self.fs:g}/{self.period} Hz; "
                f"{bad:g} Hz is not one of them"
            )
        return kr.astype(np.int64)

    def freqs_of(self, bins) -> np.ndarray:
        """Frequencies [Hz] of bins: k·fs/period."""
        return np.asarray(bins, dtype=np.float64) * (self.fs / self.period)

    def geometric(
        self, src: torch.Tensor, mic: torch.Tensor, bins, grid_points: int | None = None
    ) -> torch.Tensor:
        """ISM(geo_order) complex (..., S, M, K) for src (..., S, 3), mic (..., M, 3) (no
        leading axis or one batch axis), differentiable in src and mic (float64 in →
        complex128). On CUDA a shoebox room takes the gridded image sum (`acoustics.grid_ism`,
        within ~1e-6 of max|H| of the direct sum); elsewhere the ISM (on the CPU its NUFFT
        path, ~1e-11, is faster than the gridded kernel there: docs/benchmarks.md).
        `grid_points` fixes the gridded sum's grid (`grid_ism.transfer_bins_torch`) and
        takes it on the CPU too (float64, ~3e-11): a bin's value then depends on the
        positions alone, not on the other bins asked (the ISM's NUFFT grid follows them)."""
        from acoustics import grid_ism, ism

        bins = np.asarray(bins, dtype=np.int64)
        on_grid = src.device.type == "cuda" or grid_points is not None
        if on_grid and grid_ism.supports(self.room, bins, self.period, self.geo_order, grid_points):
            return grid_ism.transfer_bins_torch(
                self.room, src, mic, bins, self.geo_order, c=self.c, fs=self.fs,
                period=self.period, grid_points=grid_points,
            )  # fmt: skip
        freqs = self.freqs_of(bins)
        if src.ndim == 3:
            return torch.stack(
                [
                    ism.transfer_functions_torch(self.room, s, m, freqs, self.geo_order, c=self.c)
                    for s, m in zip(src, mic, strict=True)
                ]
            )
        return ism.transfer_functions_torch(self.room, src, mic, freqs, self.geo_order, c=self.c)

    def forward(
        self, src: torch.Tensor, mic: torch.Tensor, bins=None, grid_points: int | None = None
    ) -> torch.Tensor:
        """Transfer functions complex (S, M, K) [1/m] for src (S, 3), mic (M, 3) [m] at
        bins (K,) (default 0..kmax); with a batch axis, src (B, S, 3) and mic (B, M, 3) give
        (B, S, M, K). complex128 when src is float64 and the field is (`.double()`), else
        complex64 for the residual added to the ISM part (complex128 for float64 positions,
        complex64 for float32 ones). `grid_points`: as `geometric`."""
        bins = np.arange(self.kmax + 1) if bins is None else np.asarray(bins, dtype=np.int64)
        src = torch.as_tensor(src)
        mic = torch.as_tensor(mic, dtype=src.dtype, device=src.device)
        batch = src.ndim == 3 and mic.ndim == 3 and src.shape[0] == mic.shape[0]
        if not (src.ndim == mic.ndim == 2 or batch) or src.shape[-1] != 3 or mic.shape[-1] != 3:
            raise ValueError(
                f"src and mic must be (n, 3), or (B, n, 3) with one batch size, got "
                f"{tuple(src.shape)} and {tuple(mic.shape)}"
            )
        hg = self.geometric(src, mic, bins, grid_points)
        hr = self.residual(src, mic, bins)
        return hg + hr.to(hg.dtype)

    def transfer(self, src, mic, freqs) -> torch.Tensor:
        """`forward` at frequencies [Hz] (on the grid) instead of bins."""
        return self.forward(src, mic, self.bins_of(freqs))

    def transfer_numpy(self, src: np.ndarray, mic: np.ndarray, freqs) -> np.ndarray:
        """complex128 (S, M, F) NumPy, no gradients (the `ism.transfer_functions` contract)."""
        with torch.no_grad():
            dev = self.basis.device
            s = torch.as_tensor(np.atleast_2d(src), dtype=torch.float64, device=dev)
            m = torch.as_tensor(np.atleast_2d(mic), dtype=torch.float64, device=dev)
            return self.transfer(s, m, freqs).cpu().numpy().astype(np.complex128)

    def rir(self, src: np.ndarray, mic: np.ndarray) -> np.ndarray:
        """Periodic RIR (period,) float64 from src (3,) to mic (3,) [m]: the irFFT of H on
        every bin 0..period/2, i.e. the room impulse response folded modulo the period
        (what the steady-state synthesis convolves with). Sample 0 is the emission time."""
        bins = np.arange(self.period // 2 + 1)
        h = self.transfer_numpy(
            np.reshape(src, (1, 3)), np.reshape(mic, (1, 3)), self.freqs_of(bins)
        )
        return np.fft.irfft(h[0, 0], n=self.period)

    def num_bytes(self) -> int:
        """Bytes of the state dict's tensors."""
        return sum(t.numel() * t.element_size() for t in self.state_dict().values())


# -------------------------------------------------------------------- files


def field_metadata(field: NeuralAcousticField, recipe: dict | None = None, **extra) -> dict:
    """The JSON metadata of a field."""
    return {
        "format": FORMAT,
        "room": room_to_dict(field.room),
        "room_digest": room_digest(field.room),
        "geo_order": field.geo_order,
        "kmax": field.kmax,
        "bins": f"0..{field.kmax} of the rFFT of {field.period} samples (residual; zero above)",
        "fs": field.fs,
        "period": field.period,
        "c": field.c,
        "arch": field.arch,
        "seed": field.seed,
        "recipe": recipe or {},
        **extra,
    }


def _atomic_write_bytes(path: Path, write) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    tmp.replace(path)


def save_field(field: NeuralAcousticField, path, recipe: dict | None = None, **extra) -> Path:
    """Write `path` (state dict, float32) and `path`.json (metadata) atomically."""
    path = Path(path)
    state = {k: v.detach().cpu().float() for k, v in field.state_dict().items()}
    _atomic_write_bytes(path, lambda p: torch.save(state, p))
    meta = field_metadata(field, recipe, **extra)
    _atomic_write_bytes(
        path.with_suffix(".json"), lambda p: p.write_text(json.dumps(meta, indent=2) + "\n")
    )
    return path


def read_metadata(path) -> dict:
    """The metadata beside a field file; ValueError naming the file if missing or bad."""
    path = Path(path)
    mpath = path.with_suffix(".json")
    if not path.is_file():
        raise ValueError(f"field file {path} does not exist")
    if not mpath.is_file():
        raise ValueError(f"field file {path}: its metadata {mpath} is missing")
    try:
        meta = json.loads(mpath.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"field metadata {mpath}: invalid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ValueError(f"field metadata {mpath}: not a {FORMAT} file")
    return meta


def load_field(path, device: str = "cpu", room: Room | None = None) -> NeuralAcousticField:
    """Read a field written by `save_field` (torch.load(weights_only=True)).

    room, if given, must have the field's geometry (same `room_digest`); else ValueError.
    """
    path = Path(path)
    meta = read_metadata(path)
    froom = room_from_dict(meta["room"], name=meta["room"].get("name", "room"))
    if room_digest(froom) != meta.get("room_digest"):
        raise ValueError(f"field metadata {path.with_suffix('.json')}: room digest mismatch")
    if room is not None and room_digest(room) != meta["room_digest"]:
        raise ValueError(
            f"field {path} was fitted in room {froom.name!r}, which differs from room "
            f"{room.name!r} (geometry or absorption)"
        )
    a = meta["arch"]
    field = NeuralAcousticField(
        froom,
        geo_order=int(meta["geo_order"]),
        kmax=int(meta["kmax"]),
        rank=a["rank"],
        width=a["width"],
        depth=a["depth"],
        nfreq=a["nfreq"],
        sigma=a["sigma"],
        seed=int(meta.get("seed", 0)),
        fs=meta["fs"],
        period=int(meta["period"]),
        c=meta["c"],
    )
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        field.load_state_dict(state)
    except (RuntimeError, KeyError, TypeError) as exc:
        msg = str(exc).splitlines()[0]
        raise ValueError(f"field file {path}: does not match its metadata ({msg})") from None
    except Exception as exc:  # unpickling errors of a corrupt file
        raise ValueError(f"field file {path}: cannot be read ({type(exc).__name__})") from None
    field.meta = meta
    return field.to(device)


# -------------------------------------------------------------------- the seam


@dataclass(frozen=True)
class FieldRoom(Room):
    """A room whose transfer functions come from a neural field (`load_room("naf:F.pt")`).

    Geometry and absorption are the field's room; `acoustics.ism.transfer_functions` and
    `transfer_functions_torch` hand a FieldRoom to its field through `transfer_numpy` and
    `transfer_torch` (so acoustics.ism needs no import of this module; the `order` the
    caller passes is ignored: the field has its own), and `propagate.is_shoebox` is False
    for it, so every consumer of the rooms contract goes through the field.
    """

    field: object = None
    """field: the NeuralAcousticField."""
    field_path: str = ""
    """field_path: the file it was read from."""

    def __hash__(self) -> int:
        return hash((self.name, self.field_path))

    def transfer_numpy(self, src, mic, freqs, c: float) -> np.ndarray:
        """What `acoustics.ism.transfer_functions` returns for this room: the field's H,
        complex128 (S, M, F) (`field_transfer_numpy`)."""
        return field_transfer_numpy(self, src, mic, freqs, c)

    def transfer_blocks(self, src, mic, freq_blocks, c: float) -> list[np.ndarray]:
        """`transfer_numpy` at each of `freq_blocks` (`field_transfer_blocks`)."""
        return field_transfer_blocks(self, src, mic, freq_blocks, c)

    def transfer_torch(self, src, mic, freqs, c: float) -> torch.Tensor:
        """What `acoustics.ism.transfer_functions_torch` returns for this room,
        differentiable in src and mic (`field_transfer_torch`)."""
        return field_transfer_torch(self, src, mic, freqs, c)


def field_room(path, device: str = "cpu") -> FieldRoom:
    """A FieldRoom for the field file `path` (float64 on `device`)."""
    field = load_field(path, device=device).double()
    r = field.room
    return FieldRoom(
        name=r.name,
        floor=r.floor,
        height=r.height,
        absorption_walls=r.absorption_walls,
        absorption_floor=r.absorption_floor,
        absorption_ceiling=r.absorption_ceiling,
        field=field,
        field_path=str(path),
    )


def is_field_room(room) -> bool:
    """Whether `room` is a FieldRoom (transfer functions from a neural field)."""
    return getattr(room, "field", None) is not None


def field_transfer_numpy(room: FieldRoom, src, mic, freqs, c: float) -> np.ndarray:
    """`ism.transfer_functions` for a FieldRoom: complex128 (S, M, F)."""
    _check_c(room, c)
    return room.field.transfer_numpy(np.asarray(src), np.asarray(mic), freqs)


def field_transfer_blocks(room: FieldRoom, src, mic, freq_blocks, c: float) -> list[np.ndarray]:
    """`field_transfer_numpy` at each frequency array of `freq_blocks`, equal to one call
    per block bit for bit, with the geometric part's image set built once (on a CPU field;
    the image tree to the field's order is most of its cost). A field on a GPU takes
    one call per block (its geometry is the gridded image sum there, `acoustics.grid_ism`)."""
    _check_c(room, c)
    field = room.field
    if field.basis.device.type != "cpu":
        return [field_transfer_numpy(room, src, mic, f, c) for f in freq_blocks]
    from acoustics import ism

    s = np.ascontiguousarray(np.atleast_2d(np.asarray(src, dtype=np.float64)))
    m = np.ascontiguousarray(np.atleast_2d(np.asarray(mic, dtype=np.float64)))
    s = ism._check_points(field.room, s, "source")
    m = ism._check_points(field.room, m, "microphone")
    im = ism.build_images(field.room, s, m, field.geo_order, device="cpu")
    out = []
    with torch.no_grad():
        st = torch.as_tensor(s, dtype=torch.float64)
        mt = torch.as_tensor(m, dtype=torch.float64)
        for f in freq_blocks:
            bins = field.bins_of(f)
            h = ism.transfer_functions_images(im, field.freqs_of(bins), c=field.c, device="cpu")
            hg = torch.as_tensor(h, dtype=torch.complex128)
            hr = field.residual(st, mt, bins)
            out.append((hg + hr.to(hg.dtype)).numpy().astype(np.complex128))
    return out


def field_transfer_torch(room: FieldRoom, src, mic, freqs, c: float) -> torch.Tensor:
    """`ism.transfer_functions_torch` for a FieldRoom, differentiable in src and mic."""
    _check_c(room, c)
    field = room.field
    dev = src.device
    if field.basis.device != dev:
        field = field.to(dev)
    h = field.transfer(src.to(torch.float64), mic.to(torch.float64), freqs)
    return h if src.dtype == torch.float64 else h.to(torch.complex64)


def _check_c(room: FieldRoom, c: float) -> None:
    if abs(float(c) - room.field.c) > 1e-9:
        raise ValueError(
            f"field {room.field_path} was fitted with c = {room.field.c:g} m/s, asked for {c:g}"
        )

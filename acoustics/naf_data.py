"""Training and held-out data for neural acoustic fields (`acoustics.naf`).

A data set is a `FieldData`: paired positions src (N, 3), mic (N, 3) [m] and transfer
functions H (N, K) complex128 [1/m] at the rFFT bins `bins` (K,) of the steady-state period
(f_k = k·fs/P), in the project's convention (direct path e^{-i2πfd/c}/(4πd), sample 0 of an
RIR the emission time). Three sources:

- `ism_data`: the project's image-source model at a high order (`DATA_ORDER`).
- `pra_hybrid_data`: pyroomacoustics' hybrid simulator (ISM up to `ism_order` + ray
  tracing with scattering), the stand-in for measured RIRs. Its conventions are undone as
  in tests/acoustics/test_ism_pyroomacoustics.py: RIR / 4π, its 40-sample fractional-delay offset
  removed (an exact phase factor per bin), its 10 Hz high-pass off.
- `npz_data`: user RIRs in an `.npz` file (format in `load_rir_npz`), resampled to 12 kHz.

H from an RIR r (any length) is the DTFT at the period's bins, H_k = Σ_n r[n] e^{-i2πkn/P}:
the rFFT of r folded modulo P (`rir_to_bins`), exactly the steady-state transfer.
"""

import math
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np

from acoustics.rooms import Room, room_sdf
from dronesim.constants import C_SOUND, FS, P

DATA_ORDER = {"room": 34, "office": 34, "apartment": 20}
"""Default image-source order of the `ism` training data per built-in room. `room`: the
50–2000 Hz transfer functions change by < 2 % from ten orders more (measured:
`python -m benchmarks.naf convergence`, docs/naf.md). office and apartment: the highest
orders this session could afford (their beam-traced image trees grow much faster); their
change from ten orders more is stated in docs/naf.md."""

PRA_DELAY = 40
"""pyroomacoustics' fixed delay on every arrival: frac_delay_length // 2 samples."""


@dataclass
class FieldData:
    """Paired positions and transfer functions (see the module docstring)."""

    src: np.ndarray
    """src: source positions [m] (N, 3)."""
    mic: np.ndarray
    """mic: microphone positions [m] (N, 3)."""
    H: np.ndarray
    """H: transfer functions complex128 (N, K) at `bins`."""
    bins: np.ndarray
    """bins: rFFT bins of the period (K,) int64."""
    meta: dict = field(default_factory=dict)
    """meta: how the data were made."""

    def subset(self, idx) -> "FieldData":
        """The pairs `idx`."""
        return FieldData(self.src[idx], self.mic[idx], self.H[idx], self.bins, dict(self.meta))

    def save(self, path) -> None:
        """Write an .npz (atomic)."""
        import json

        path = Path(path)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(
            tmp, src=self.src, mic=self.mic, H=self.H, bins=self.bins, meta=json.dumps(self.meta)
        )
        tmp.replace(path)

    @staticmethod
    def load(path) -> "FieldData":
        """Read what `save` wrote."""
        import json

        with np.load(path, allow_pickle=False) as z:
            return FieldData(z["src"], z["mic"], z["H"], z["bins"], json.loads(str(z["meta"])))


def sample_points(room: Room, n: int, rng: np.random.Generator, margin: float = 0.25) -> np.ndarray:
    """n points (n, 3) uniform in the room at least `margin` [m] from every surface."""
    lo, hi = room.bbox
    out = np.empty((0, 3))
    while out.shape[0] < n:
        m = max(64, 2 * (n - out.shape[0]))
        p = np.c_[
            rng.uniform(lo[0], hi[0], m),
            rng.uniform(lo[1], hi[1], m),
            rng.uniform(0.0, room.height, m),
        ]
        out = np.r_[out, p[room_sdf(room, p) < -margin]]
    return out[:n]


def split_points(room: Room, n_train: tuple, n_test: tuple, seed: int, margin: float = 0.25):
    """Disjoint position sets: (train sources, train mics, test sources, test mics), each
    (n, 3), n_train = (S, M) and n_test = (S, M). Held-out pairs use positions never seen
    in training (neither their source nor their mic)."""
    rng = np.random.default_rng(seed)
    pts = sample_points(room, sum(n_train) + sum(n_test), rng, margin)
    a, b, c = np.cumsum([n_train[0], n_train[1], n_test[0]])
    return pts[:a], pts[a:b], pts[b:c], pts[c:]


def outer_pairs(src: np.ndarray, mic: np.ndarray, H: np.ndarray, bins, meta) -> FieldData:
    """FieldData of every (source, mic) pair from H (S, M, K)."""
    S, M = src.shape[0], mic.shape[0]
    return FieldData(
        np.repeat(src, M, axis=0),
        np.tile(mic, (S, 1)),
        H.reshape(S * M, -1),
        np.asarray(bins, dtype=np.int64),
        meta,
    )


def ism_data(
    room: Room,
    src,
    mic,
    bins,
    order: int,
    c: float = C_SOUND,
    fs: float = FS,
    period: int = P,
    chunk: int = 8,
) -> FieldData:
    """The project's ISM at `order` for every pair of src (S, 3) × mic (M, 3)."""
    from acoustics import ism

    f = np.asarray(bins, dtype=np.float64) * fs / period
    H = np.concatenate(
        [
            ism.transfer_functions(room, src[i : i + chunk], mic, f, order, c=c)
            for i in range(0, src.shape[0], chunk)
        ]
    )
    meta = {"data": "ism", "order": order, "c": c, "fs": fs, "period": period}
    return outer_pairs(src, mic, H, bins, meta)


def rir_to_bins(rir: np.ndarray, bins, period: int = P, delay: float = 0.0) -> np.ndarray:
    """DTFT of RIRs (..., L) at f_k = k·fs/period for k in bins: rFFT of r folded modulo
    period, times e^{+i2πk·delay/period} (removes a delay of `delay` samples)."""
    rir = np.asarray(rir, dtype=np.float64)
    L = rir.shape[-1]
    pad = (-L) % period
    r = np.concatenate([rir, np.zeros(rir.shape[:-1] + (pad,))], axis=-1)
    folded = r.reshape(rir.shape[:-1] + (-1, period)).sum(axis=-2)
    k = np.asarray(bins, dtype=np.int64)
    H = np.fft.rfft(folded, axis=-1)[..., k]
    if delay:
        H = H * np.exp(2j * np.pi * k * delay / period)
    return H


def pra_room(room: Room, fs: float, ism_order: int, scattering: float, ray_tracing: bool):
    """The pyroomacoustics room of `room` (single-band materials, no air absorption)."""
    import pyroomacoustics as pra

    r = pra.Room.from_corners(
        np.asarray(room.floor, dtype=np.float64).T,
        fs=int(fs),
        max_order=ism_order,
        materials=pra.Material(room.absorption_walls, scattering),
        ray_tracing=ray_tracing,
        air_absorption=False,
    )
    r.extrude(
        room.height,
        materials={
            "floor": pra.Material(room.absorption_floor, scattering),
            "ceiling": pra.Material(room.absorption_ceiling, scattering),
        },
    )
    if ray_tracing:
        r.set_ray_tracing()
    return r


def pra_hybrid_rirs(
    room: Room,
    src_pt,
    mics,
    fs: float = FS,
    ism_order: int = 3,
    scattering: float = 0.1,
    seed: int = 0,
    ray_tracing: bool = True,
) -> list[np.ndarray]:
    """pyroomacoustics hybrid RIRs from one source (3,) to mics (M, 3), in the project's
    convention except the 40-sample offset (see `pra_hybrid_data`): list of M arrays."""
    import pyroomacoustics as pra

    hpf = pra.constants.get("rir_hpf_enable")
    pra.constants.set("rir_hpf_enable", False)
    try:
        pra.random.seed(int(seed))
        r = pra_room(room, fs, ism_order, scattering, ray_tracing)
        r.add_source(np.asarray(src_pt, dtype=np.float64))
        r.add_microphone_array(np.asarray(mics, dtype=np.float64).T)
        r.compute_rir()
        return [np.asarray(r.rir[m][0], dtype=np.float64) / (4 * math.pi) for m in range(len(mics))]
    finally:
        pra.constants.set("rir_hpf_enable", hpf)


def pra_hybrid_data(
    room: Room,
    src,
    mic,
    bins,
    ism_order: int = 3,
    scattering: float = 0.1,
    seed: int = 0,
    fs: float = FS,
    period: int = P,
    progress=None,
) -> FieldData:
    """pyroomacoustics' hybrid simulator for every pair of src (S, 3) × mic (M, 3): one
    simulation per source (seeded with seed + source index: its ray-traced tail is a
    random Poisson sequence, different for every seed)."""
    S, M = src.shape[0], mic.shape[0]
    H = np.empty((S, M, len(bins)), dtype=np.complex128)
    for i in range(S):
        rirs = pra_hybrid_rirs(room, src[i], mic, fs, ism_order, scattering, seed + i)
        for m, r in enumerate(rirs):
            H[i, m] = rir_to_bins(r, bins, period, delay=PRA_DELAY)
        if progress is not None:
            progress(i + 1, S)
    meta = {
        "data": "pra-hybrid",
        "ism_order": ism_order,
        "scattering": scattering,
        "seed": seed,
        "fs": fs,
        "period": period,
        "pyroomacoustics": _pra_version(),
    }
    return outer_pairs(src, mic, H, bins, meta)


def _pra_version() -> str:
    import pyroomacoustics as pra

    return pra.__version__


NPZ_KEYS = ("src", "mic", "rir", "fs")


def load_rir_npz(path, room: Room | None = None, fs_out: float = FS):
    """Read user RIRs: an .npz with
        src (N, 3) [m] source positions, mic (N, 3) [m] microphone positions,
        rir (N, L) impulse responses (sample 0 = emission time; the project's convention
            H(f) = Σ_n rir[n] e^{-i2πfn/fs}: a direct path at distance d is a band-limited
            impulse of amplitude 1/(4πd) [1/m] at d·fs/c samples),
        fs () sample rate [Hz] (any; resampled to fs_out with scipy.signal.resample_poly),
    optionally delay () [samples at fs]: a fixed offset to remove from every RIR.
    Returns (src, mic, rir at fs_out (N, L'), delay at fs_out). ValueError naming the file
    and key for anything malformed; points outside `room` are refused."""
    from scipy.signal import resample_poly

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"RIR file {path} does not exist")
    try:
        z = np.load(path, allow_pickle=False)
    except Exception as exc:
        raise ValueError(f"RIR file {path}: not a readable .npz ({type(exc).__name__})") from None
    with z:
        missing = [k for k in NPZ_KEYS if k not in z.files]
        if missing:
            raise ValueError(
                f"RIR file {path}: missing key(s) {', '.join(missing)} "
                f"(needs {', '.join(NPZ_KEYS)})"
            )
        src, mic, rir = (np.asarray(z[k], dtype=np.float64) for k in ("src", "mic", "rir"))
        fs = float(np.asarray(z["fs"]).reshape(()))
        delay = float(np.asarray(z["delay"]).reshape(())) if "delay" in z.files else 0.0
    if rir.ndim != 2 or rir.shape[0] < 1 or rir.shape[1] < 2:
        raise ValueError(f"RIR file {path}: rir must be (N, L) with L >= 2, got {rir.shape}")
    N = rir.shape[0]
    for k, a in (("src", src), ("mic", mic)):
        if a.shape != (N, 3):
            raise ValueError(f"RIR file {path}: {k} must be ({N}, 3), got {a.shape}")
    for k, a in (("src", src), ("mic", mic), ("rir", rir)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"RIR file {path}: {k} has non-finite values")
    if not (fs > 0 and math.isfinite(fs)):
        raise ValueError(f"RIR file {path}: fs must be a positive rate in Hz, got {fs}")
    if room is not None:
        for k, a in (("src", src), ("mic", mic)):
            sdf = room_sdf(room, a)
            bad = np.flatnonzero(~(sdf < 0))
            if bad.size:
                raise ValueError(
                    f"RIR file {path}: {k}[{bad[0]}] = {a[bad[0]].tolist()} is "
                    f"outside room {room.name!r}"
                )
    ratio = Fraction(fs_out / fs).limit_denominator(1000)
    if abs(float(ratio) - fs_out / fs) > 1e-9 * fs_out / fs:
        raise ValueError(
            f"RIR file {path}: cannot resample {fs:g} Hz to {fs_out:g} Hz "
            "with a rational factor of denominator <= 1000"
        )
    if ratio != 1:
        # H = Σ_n r[n] e^{-i2πfn/fs} must not change: a discrete impulse response scales by
        # fs/fs_out when resampled (resample_poly preserves the waveform, not the sum).
        rir = resample_poly(rir, ratio.numerator, ratio.denominator, axis=1) * (fs / fs_out)
    return src, mic, rir, delay * fs_out / fs


def npz_data(path, room: Room, bins, fs: float = FS, period: int = P) -> FieldData:
    """FieldData of the RIRs in an .npz (`load_rir_npz`)."""
    src, mic, rir, delay = load_rir_npz(path, room, fs)
    H = rir_to_bins(rir, bins, period, delay=delay)
    meta = {"data": "npz", "file": str(path), "n": int(src.shape[0]), "fs": fs, "period": period}
    return FieldData(src, mic, H, np.asarray(bins, dtype=np.int64), meta)

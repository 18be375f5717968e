"""The rotor recording format: what a free-field test stand gives, on disk.

A recording is a directory holding

- ``mics.wav``: the microphone pressures, one channel per microphone, at fs = 12 000 Hz.
  Either 32-bit float in pascal (``meta["mic_format"] = "float32"``, ``scale_pa`` = 1), or
  16-bit PCM where a sample value v means v / 32768 · ``scale_pa`` pascal
  (``"int16"``; ``scale_pa`` is the pressure of digital full scale).
- ``encoder.npy`` (float64) or ``encoder.wav`` (float32/float64 WAV, one channel): the
  shaft-encoder angle θ(t) [rad], unwrapped, one sample per audio sample. θ is the signed
  shaft angle, so it decreases for a clockwise rotor (θ = s·ψ, docs/architecture.md).
- ``meta.json``: ``{"fs": 12000, "spin": +1 or -1, "positions": [[x, y, z], ...] (nmic, 3),
  "mic_format": "float32" | "int16", "scale_pa": float, "units": {...}}`` with microphone
  positions relative to the hub in the rotor frame [m] (rotor plane z = 0, spin axis +z,
  thrust along +z). Extra keys (a description, the generator's config) are kept.

A user's own test-stand recording in this layout loads and fits exactly like the reference
one (`dronesim rotor fit --recording DIR`).
"""

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dronesim.constants import FS

MIN_SECONDS = 0.5
"""Shortest recording accepted [s]: the fit averages over whole revolutions (≥ 11 here)."""

_UNITS = {"mics": "Pa", "encoder": "rad", "positions": "m", "fs": "Hz"}


@dataclass(frozen=True)
class Recording:
    """A rotor recording: microphone pressures with the shaft angle at the same instants."""

    fs: float
    """fs: sample rate [Hz]."""
    pressure: np.ndarray
    """pressure: microphone pressures [Pa] (nmic, n) float64."""
    theta: np.ndarray
    """theta: signed shaft-encoder angle θ(t), unwrapped [rad] (n,) float64."""
    positions: np.ndarray
    """positions: microphone positions relative to the hub, rotor frame [m] (nmic, 3)."""
    spin: int
    """spin: rotor spin sign s (+1 counter-clockwise seen from +z, −1 clockwise)."""
    meta: dict = field(default_factory=dict)
    """meta: extra metadata (description, generator config), JSON-serializable."""

    @property
    def nmic(self) -> int:
        """Number of microphones."""
        return self.pressure.shape[0]


def validate_recording(rec: Recording, fs: float | None = FS) -> None:
    """Raise ValueError naming the problem if `rec` is not a usable recording; with `fs`
    not None the sample rate must equal it (the project's models are built at FS)."""
    p, th, pos = rec.pressure, rec.theta, rec.positions
    if fs is not None and rec.fs != fs:
        raise ValueError(f"recording: sample rate {rec.fs} Hz, expected {fs} Hz (resample first)")
    if p.ndim != 2:
        raise ValueError(f"recording: pressure must be (nmic, n), got shape {p.shape}")
    if pos.shape != (p.shape[0], 3):
        raise ValueError(
            f"recording: {p.shape[0]} microphone channels but positions have shape {pos.shape}"
        )
    if th.shape != (p.shape[1],):
        raise ValueError(
            f"recording: encoder has {th.shape} samples, audio has {p.shape[1]} per channel"
        )
    if not np.all(np.isfinite(p)):
        raise ValueError("recording: audio contains NaN or inf samples")
    if not np.all(np.isfinite(th)):
        raise ValueError("recording: encoder track contains NaN or inf samples")
    if not np.all(np.isfinite(pos)):
        raise ValueError("recording: microphone positions contain NaN or inf")
    if rec.spin not in (1, -1):
        raise ValueError(f"recording: spin must be +1 or -1, got {rec.spin}")
    if p.shape[1] < MIN_SECONDS * rec.fs:
        raise ValueError(f"recording: {p.shape[1]} samples is shorter than {MIN_SECONDS} s")
    dth = np.diff(th) * rec.spin
    if np.any(dth <= 0) or np.any(dth >= np.pi):
        raise ValueError(
            "recording: encoder angle must be unwrapped and advance monotonically in the "
            "spin direction by less than π per sample"
        )
    if np.any(np.linalg.norm(pos, axis=1) == 0):
        raise ValueError("recording: a microphone sits at the hub")


def write_recording(
    rec: Recording, out: str | Path, mic_format: str = "float32", scale_pa: float | None = None
) -> Path:
    """Write `rec` as a recording directory (module docstring); returns the directory.

    mic_format "int16" stores 16-bit PCM with full scale `scale_pa` [Pa] (default: 1.25 ×
    the peak pressure, rounded up to a power of two).
    """
    from scipy.io import wavfile

    validate_recording(rec, fs=None)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if mic_format == "float32":
        scale = 1.0
        data = rec.pressure.T.astype(np.float32)
    elif mic_format == "int16":
        peak = float(np.max(np.abs(rec.pressure)))
        scale = float(scale_pa) if scale_pa else 2.0 ** np.ceil(np.log2(1.25 * peak + 1e-30))
        if peak >= scale:
            raise ValueError(f"write_recording: peak {peak:.3g} Pa clips at scale {scale} Pa")
        data = np.round(rec.pressure.T / scale * 32768).astype(np.int16)
    else:
        raise ValueError(f"write_recording: mic_format must be float32 or int16, not {mic_format}")
    wavfile.write(out / "mics.wav", int(rec.fs), data)
    np.save(out / "encoder.npy", rec.theta.astype(np.float64))
    meta = dict(rec.meta)
    meta.update(
        fs=rec.fs,
        spin=int(rec.spin),
        positions=np.asarray(rec.positions, dtype=float).tolist(),
        mic_format=mic_format,
        scale_pa=scale,
        units=_UNITS,
    )
    (out / "meta.json").write_text(json.dumps(meta, indent=1))
    return out


def load_recording(path: str | Path, fs: float | None = FS) -> Recording:
    """Load a recording directory (module docstring) and validate it (`validate_recording`).

    Raises FileNotFoundError for a missing directory or file and ValueError for bad
    contents (wrong sample rate, NaN audio, channel count differing from the positions,
    encoder length differing from the audio, an encoder that is not unwrapped).
    """
    from scipy.io import wavfile

    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"recording: no directory {path}")
    for name in ("meta.json", "mics.wav"):
        if not (path / name).is_file():
            raise FileNotFoundError(f"recording: {path} has no {name}")
    try:
        meta = json.loads((path / "meta.json").read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"recording: {path / 'meta.json'} is not valid JSON ({exc})") from exc
    for key in ("fs", "spin", "positions"):
        if key not in meta:
            raise ValueError(f"recording: meta.json lacks '{key}'")
    wav_fs, data = wavfile.read(path / "mics.wav")
    if wav_fs != meta["fs"]:
        raise ValueError(f"recording: mics.wav is at {wav_fs} Hz but meta.json says {meta['fs']}")
    data = np.atleast_2d(data.T) if data.ndim == 2 else data[None, :]
    if data.dtype == np.int16:
        scale = float(meta.get("scale_pa", 1.0))
        pressure = data.astype(np.float64) * (scale / 32768)
    elif data.dtype.kind == "f":
        pressure = data.astype(np.float64) * float(meta.get("scale_pa", 1.0))
    else:
        raise ValueError(f"recording: mics.wav sample type {data.dtype} (use float32 or int16)")
    if (path / "encoder.npy").is_file():
        theta = np.load(path / "encoder.npy", allow_pickle=False)
    elif (path / "encoder.wav").is_file():
        enc_fs, theta = wavfile.read(path / "encoder.wav")
        if enc_fs != wav_fs:
            raise ValueError(f"recording: encoder.wav is at {enc_fs} Hz, mics.wav at {wav_fs} Hz")
        if theta.dtype.kind != "f" or theta.ndim != 1:
            raise ValueError("recording: encoder.wav must be one float channel in rad")
    else:
        raise FileNotFoundError(f"recording: {path} has neither encoder.npy nor encoder.wav")
    try:
        positions = np.asarray(meta["positions"], dtype=np.float64)
        fs_meta, spin = float(meta["fs"]), int(meta["spin"])
    except (TypeError, ValueError) as exc:
        raise ValueError(
            "recording: meta.json needs numeric fs, spin and positions (nmic, 3) [m]"
        ) from exc
    extra = {
        k: v
        for k, v in meta.items()
        if k not in ("fs", "spin", "positions", "mic_format", "scale_pa", "units")
    }
    rec = Recording(
        fs=fs_meta,
        pressure=pressure,
        theta=np.asarray(theta, dtype=np.float64).ravel(),
        positions=positions,
        spin=spin,
        meta=extra,
    )
    validate_recording(rec, fs=fs)
    return rec

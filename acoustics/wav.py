"""The one WAV format every command writes (`dronesim listen`, `attack`, the demo).

32-bit float WAV at the file's sample rate, one column per channel; a sample value v means
the pressure v · full_scale_pa [Pa]. full_scale_pa is HEADROOM × the peak |pressure|
unless given (pass the same value to keep two files on one scale, e.g. attacked and clean
microphones); the writer returns it and the caller records it beside the file (listen.json,
the attack's summary.json). Float samples keep a small perturbation on a loud drone exact
(16-bit PCM would quantize it at 1/32767 of the full scale).
"""

from pathlib import Path

import numpy as np

from dronesim.constants import FS

HEADROOM = 1.25
"""Default full scale relative to the peak |pressure| (peak sample 0.8, ~2 dB headroom)."""


def write_wav(path: str | Path, x: np.ndarray, full_scale_pa: float | None = None, fs=FS) -> float:
    """Write pressures x [Pa] ((n,) or (channels, n)) as a float32 WAV (module docstring);
    returns full_scale_pa [Pa per unit sample]."""
    from scipy.io import wavfile

    x = np.asarray(x, dtype=np.float64)
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{path}: refusing to write non-finite audio")
    if full_scale_pa is None:
        full_scale_pa = HEADROOM * float(np.abs(x).max()) or 1.0
    full_scale_pa = float(full_scale_pa)
    if not full_scale_pa > 0:
        raise ValueError(f"{path}: WAV full scale must be positive, got {full_scale_pa}")
    y = (x / full_scale_pa).astype(np.float32)
    wavfile.write(path, int(fs), y.T if y.ndim == 2 else y)
    return full_scale_pa


def read_wav(path: str | Path, full_scale_pa: float = 1.0) -> tuple[int, np.ndarray]:
    """(fs, pressures [Pa] (channels, n)) of a WAV written by `write_wav` with that scale."""
    from scipy.io import wavfile

    fs, y = wavfile.read(path)
    y = np.asarray(y, dtype=np.float64)
    return int(fs), (y.T if y.ndim == 2 else y[None, :]) * float(full_scale_pa)

"""The attacker's speaker signal (the paper's sine basis, §3.3.2) and its steady-state sound
at the microphones, plus the amplitude and power budgets β, γ relative to the clean signal.

Basis. The perturbation holds only harmonics h of the revolution rate (REV_RATE = 23.4375 Hz)
inside [50, 2000] Hz: h = 3..85, 83 sines. Each is periodic with one revolution (512 samples)
and hence with the modulation period P = 4096; in the P-point DFT harmonic h sits at bin
k = 8h (REVS_PER_PERIOD · h). Two bases:

- ``sine``: s_p(t) = Σ_h α_h sin(2π f_h t)          (the paper's learnable amplitudes);
- ``sincos``: s_p(t) = Σ_h α_h sin(2π f_h t) + b_h cos(2π f_h t), i.e. an amplitude and a
  phase per harmonic (strictly stronger: ``sine`` is the special case b = 0).

Propagation. In steady state the sound at microphone m is the circular convolution of one
period of s_p with the speaker→mic RIR folded modulo P (docs/architecture.md), which for a sum of
harmonics is one complex gain per basis frequency:

    σ_m(t) = Σ_h |H_mh| (α_h sin(2π f_h t + ∠H_mh) + b_h cos(2π f_h t + ∠H_mh))
           = Im( Σ_h (α_h + i b_h) H_mh e^{i 2π f_h t} ),

with H_mh = Σ_n r_m[n] e^{-i 2π f_h n / fs} the transfer function at f_h. t = 0 is the first
sample of the window; the time origin is shared with the drone's synthesis.

Units. Speaker signals are expressed as the free-field pressure they produce at
SPEAKER_REF_DISTANCE = 1 m [Pa] (how loudspeaker output is specified). The transfer bins
H_p the caller supplies must carry the same convention: H_p = 4π·(1 m)·H_ISM, where H_ISM
is the room's transfer with direct path 1/(4πd) (`speaker_transfer` below does this).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from dronesim.constants import C_SOUND, FS, REV_RATE, REVS_PER_PERIOD, P

FMIN = 50.0
"""Lowest basis frequency allowed [Hz] (paper §3.3.2)."""
FMAX = 2000.0
"""Highest basis frequency allowed [Hz] (paper §3.3.2)."""
SPEAKER_REF_DISTANCE = 1.0
"""Reference distance [m] at which a speaker signal equals its free-field pressure."""
BETA_TOP_FRACTION = 0.5
"""β = 1 (the grid top) allows a speaker peak of 50 % of the clean mean peak (paper §4.1)."""
GAMMA_TOP = 2.0
"""γ at the top of the paper's grid; γ = GAMMA_TOP allows 50 % of the clean power."""
GAMMA_TOP_FRACTION = 0.5
"""Fraction of the clean power allowed at γ = GAMMA_TOP (paper §4.1)."""
BASES = ("sine", "sincos")


def basis_harmonics(fmin: float = FMIN, fmax: float = FMAX, rev_rate: float = REV_RATE):
    """Harmonic numbers h with fmin <= h·rev_rate <= fmax, as an int64 array (K,)."""
    if not 0 < fmin <= fmax:
        raise ValueError(f"need 0 < fmin <= fmax, got fmin={fmin}, fmax={fmax}")
    h = np.arange(int(math.ceil(fmin / rev_rate)), int(math.floor(fmax / rev_rate)) + 1)
    if h.size == 0:
        raise ValueError(f"no harmonic of {rev_rate} Hz lies in [{fmin}, {fmax}] Hz")
    return h.astype(np.int64)


def basis_freqs(harmonics=None, rev_rate: float = REV_RATE) -> np.ndarray:
    """Basis frequencies f_h = h·rev_rate [Hz] (K,)."""
    h = basis_harmonics() if harmonics is None else np.asarray(harmonics)
    return h * rev_rate


def basis_bins(harmonics=None, revs_per_period: int = REVS_PER_PERIOD) -> np.ndarray:
    """P-point DFT bins k = revs_per_period·h of the basis (K,)."""
    h = basis_harmonics() if harmonics is None else np.asarray(harmonics)
    return h * revs_per_period


def _basis_matrices(freqs, n: int, fs: float, t0: int, dtype, device):
    # Cached: PGD calls this once per batch with the same arguments.
    key = tuple(float(f) for f in np.asarray(freqs).ravel())
    return _basis_cached(key, int(n), float(fs), int(t0), dtype, str(device))


@functools.lru_cache(maxsize=16)
def _basis_cached(freqs: tuple, n: int, fs: float, t0: int, dtype, device: str):
    # sin/cos of 2π f t for t = t0..t0+n-1: (K, n) each. Phases reduced modulo 2π in
    # float64 before the cast so float32 windows keep full phase accuracy.
    t = np.arange(t0, t0 + n, dtype=np.float64)
    ph = 2.0 * np.pi * np.outer(np.asarray(freqs, dtype=np.float64), t) / fs
    ph = np.mod(ph, 2.0 * np.pi)
    return (
        torch.as_tensor(np.sin(ph), dtype=dtype, device=device),
        torch.as_tensor(np.cos(ph), dtype=dtype, device=device),
    )


def speaker_signal(
    a: torch.Tensor,
    b: torch.Tensor | None,
    n: int,
    freqs=None,
    fs: float = FS,
    t0: int = 0,
) -> torch.Tensor:
    """The speaker's emitted signal s_p(t) [Pa at 1 m] for t = t0..t0+n-1.

    a: sine amplitudes α_h (..., K); b: cosine amplitudes (..., K) or None (``sine`` basis).
    Returns (..., n).
    """
    freqs = basis_freqs() if freqs is None else freqs
    if a.shape[-1] != len(freqs):
        raise ValueError(f"amplitudes have {a.shape[-1]} terms, basis has {len(freqs)}")
    sin, cos = _basis_matrices(freqs, n, fs, t0, a.dtype, a.device)
    out = a @ sin
    if b is not None:
        out = out + b @ cos
    return out


def mic_perturbation(
    a: torch.Tensor,
    b: torch.Tensor | None,
    H: torch.Tensor,
    n: int,
    freqs=None,
    fs: float = FS,
    t0: int = 0,
) -> torch.Tensor:
    """Steady-state perturbation σ_m(t) at the microphones [Pa].

    a, b: basis amplitudes (K,) (b None for ``sine``); H: complex speaker→mic transfer at
    the basis frequencies (B, M, K) (speaker reference convention of this module).
    Returns (B, M, n): σ = Im(Σ_h (a_h + i b_h) H_mh e^{i2π f_h t}), i.e.
    Re(C)·sin + Im(C)·cos with C = (a + i b)·H.
    """
    freqs = basis_freqs() if freqs is None else freqs
    if H.shape[-1] != len(freqs) or a.shape[-1] != len(freqs):
        raise ValueError(
            f"transfer has {H.shape[-1]} bins, amplitudes {a.shape[-1]}, basis {len(freqs)}"
        )
    cr, ci = perturbation_coefficients(a, b, H)
    sin, cos = _basis_matrices(freqs, n, fs, t0, cr.dtype, cr.device)
    return cr @ sin + ci @ cos


def perturbation_coefficients(
    a: torch.Tensor, b: torch.Tensor | None, H: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(Re C, Im C) with C = (a + i b)·H (B, M, K) each: σ = Re C·sin + Im C·cos (the
    coefficients of `mic_perturbation` in the sin/cos basis)."""
    Hr, Hi = H.real, H.imag
    cr = a * Hr if b is None else a * Hr - b * Hi
    ci = a * Hi if b is None else a * Hi + b * Hr
    return cr, ci


def mic_perturbation_at(
    a: torch.Tensor, b: torch.Tensor | None, H: torch.Tensor, t: int, freqs=None, fs=FS
) -> torch.Tensor:
    """σ_m(t) at one sample t (B, M): the value the paper's delineation cannot recover."""
    return mic_perturbation(a, b, H, 1, freqs=freqs, fs=fs, t0=t)[..., 0]


def peak_and_power(
    a: torch.Tensor, b: torch.Tensor | None, freqs=None, fs: float = FS, period: int = P
):
    """(‖s_p‖∞ over one period sampled at fs [Pa], mean-square power per sample [Pa²]).

    The basis is periodic with one revolution, so one period P covers every value the
    speaker ever plays; the peak is the sampled maximum (what a DAC emits). Power is the
    mean of s_p² over the period (the paper's Σ_t s_p² divided by the number of samples, so
    it does not depend on the window length; for the sine basis it equals Σ (a²+b²)/2).
    """
    s = speaker_signal(a, b, period, freqs=freqs, fs=fs)
    return s.abs().amax(dim=-1), (s * s).mean(dim=-1)


@dataclass(frozen=True)
class BudgetScale:
    """What β = 1 and γ = 1 mean in physical units, derived from the clean signal."""

    amplitude: float
    """amplitude: speaker peak [Pa at 1 m] allowed at β = 1 (= 0.5 × clean_peak)."""
    power: float
    """power: speaker mean-square power [Pa²] allowed at γ = 1 (= 0.25 × clean_power)."""
    clean_peak: float
    """clean_peak: mean over samples of the clean window's peak |s_drone| over mics and time
    [Pa]."""
    clean_power: float
    """clean_power: mean-square clean microphone pressure over samples, mics, time [Pa²]."""
    clean_std: float
    """clean_std: standard deviation of the clean microphone pressure [Pa] (noise unit)."""

    def to_dict(self) -> dict:
        return {k: float(getattr(self, k)) for k in self.__dataclass_fields__}


def budget_scale(clean: torch.Tensor) -> BudgetScale:
    """β, γ units from clean microphone windows (N, M, n).

    The paper bounds the grid top (β = 1, γ = 2) by 50 % of the average clean signal's
    amplitude and power (§4.1), with the constraints imposed on the sound at the source.
    The speaker signal is measured as its pressure at 1 m (SPEAKER_REF_DISTANCE), so it
    compares directly with the pressure at the drone's microphones:

    - amplitude: ‖s_p‖∞ <= β·A with A = 0.5 · mean_i max_{m,t} |s_i(m,t)|, so β = 1 is half
      the average clean peak;
    - power: mean_t s_p² <= γ·G with G = 0.5 · mean_{i,m,t} s_i(m,t)² / 2, so γ = 2 is half
      the clean mean-square power (and γ = 1 a quarter).
    """
    if clean.ndim != 3:
        raise ValueError(f"clean windows must be (N, M, n), got {tuple(clean.shape)}")
    x = clean.detach().to(torch.float64)
    peak = float(x.abs().amax(dim=(1, 2)).mean())
    power = float((x * x).mean())
    if not peak > 0:
        raise ValueError("clean windows are silent; cannot scale β and γ")
    return BudgetScale(
        amplitude=BETA_TOP_FRACTION * peak,
        power=GAMMA_TOP_FRACTION * power / GAMMA_TOP,
        clean_peak=peak,
        clean_power=power,
        clean_std=float(x.std()),
    )


def speaker_transfer(
    room, speaker: torch.Tensor, mics: torch.Tensor, order: int, freqs=None, direct_torch=None
) -> torch.Tensor:
    """Speaker→mic transfer bins H_p (B, M, K) in this module's convention, differentiable
    in the speaker position (3,), for mic positions (B, M, 3) [m], through the room's ISM.

    Uses acoustics.ism.transfer_functions_torch (direct_torch: its choice of the torch or
    the Warp sum for rectangular rooms; None = by device); the factor
    4π·SPEAKER_REF_DISTANCE makes a speaker signal equal its pressure at 1 m.
    """
    from acoustics import ism  # lazy: Warp starts only where a transfer is computed

    freqs = basis_freqs() if freqs is None else freqs
    B, M, _ = mics.shape
    H = ism.transfer_functions_torch(
        room, speaker.reshape(1, 3), mics.reshape(B * M, 3), freqs, order,
        direct_torch=direct_torch,
    )  # fmt: skip
    return (4.0 * math.pi * SPEAKER_REF_DISTANCE) * H.reshape(B, M, len(freqs))


def free_field_transfer(
    speaker: torch.Tensor, mics: torch.Tensor, freqs=None, c: float = C_SOUND
) -> torch.Tensor:
    """Free-field H_p (B, M, K) = 4π·1m·e^{-i2πfd/c}/(4πd) (no room), in this module's
    convention (`acoustics.propagate.free_field_transfer` scaled so that a speaker signal
    is its pressure at 1 m): a reference and the fallback path of the benchmark.
    speaker (3,), mics (B, M, 3) [m]; freqs [Hz] default to the basis; c [m/s]."""
    from acoustics import propagate  # lazy: Warp starts only where a transfer is computed

    freqs = basis_freqs() if freqs is None else freqs
    H = propagate.free_field_transfer(speaker.reshape(1, 1, 3).to(mics.dtype), mics, freqs, c)
    return (4.0 * math.pi * SPEAKER_REF_DISTANCE) * H[:, 0]


TransferFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""(sample indices (b,), speaker position (3,)) -> H_p (b, M, K), differentiable in position."""

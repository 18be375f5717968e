"""The learned rotor phase modulation A (4 x 10 sine amplitudes [rad]) during training: its
derivatives and soft penalty, projections (balanced rows), the flown ripple and per-rotor
jitter the synthesis sees, and the flight check of the learned schedule."""

import math

import numpy as np
import torch

from attacks.train_config import DEFAULT_ACCEL_LIMIT, DEFAULT_RATE_LIMIT
from dronesim.constants import FS, NROTOR, WINDOW, P


def modulation_derivatives(
    amplitudes: torch.Tensor, fs: float = FS, period: int = P, n: int | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """φ'_i(t) [rad/s] and φ''_i(t) [rad/s²] (nrotor, n) of the sine schedule
    φ_i(t) = Σ_τ A_iτ sin(2πτ t fs/P)/τ on n samples t = k/fs spanning one period:

        φ'_i(t)  =  Σ_τ A_iτ (2π fs/P)      cos(2πτ t fs/P)
        φ''_i(t) = −Σ_τ A_iτ (2π fs/P)² τ   sin(2πτ t fs/P)
    """
    n = period if n is None else n
    tau = torch.arange(
        1, amplitudes.shape[-1] + 1, dtype=amplitudes.dtype, device=amplitudes.device
    )
    t = torch.arange(n, dtype=amplitudes.dtype, device=amplitudes.device) * (period / n) / fs
    w = 2.0 * math.pi * fs / period
    arg = w * tau[:, None] * t[None, :]  # (nmod, n)
    rate = amplitudes @ (w * torch.cos(arg))
    accel = amplitudes @ (-(w**2) * tau[:, None] * torch.sin(arg))
    return rate, accel


def modulation_penalty(
    amplitudes: torch.Tensor,
    rate_limit: float = DEFAULT_RATE_LIMIT,
    accel_limit: float = DEFAULT_ACCEL_LIMIT,
    fs: float = FS,
    period: int = P,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Soft kinematic penalty Σ_i relu(max_t|φ'_i|/rate_limit − 1)² + relu(max_t|φ''_i|/
    accel_limit − 1)² (zero inside the limits), with the peaks (nrotor,) of |φ'| and |φ''|.
    One period sampled at fs (P points) resolves the peaks: the top harmonic has P/NMOD =
    410 samples per cycle, so a peak is missed by at most 1 − cos(π/410) ≈ 3e-5 relative."""
    rate, accel = modulation_derivatives(amplitudes, fs, period)
    peak_rate = rate.abs().amax(dim=-1)
    peak_accel = accel.abs().amax(dim=-1)
    pen = (torch.relu(peak_rate / rate_limit - 1.0) ** 2).sum() + (
        torch.relu(peak_accel / accel_limit - 1.0) ** 2
    ).sum()
    return pen, peak_rate, peak_accel


def fly_learned_schedule(amplitudes: np.ndarray) -> dict:
    """Check the learned schedule with the flight core: `dronesim.feasibility.check(
    SineSchedule(A))` runs the analytic limits and, if they hold, flies the schedule in
    MuJoCo while hovering. Returns {"status": "passed" | "failed", "flown": ..., "detail": ...}
    (train() reports "not run" when it is given no fly_check)."""
    from dronesim.feasibility import check
    from dronesim.schedule import SineSchedule

    result = check(SineSchedule(np.asarray(amplitudes, dtype=np.float64)))
    simulated = result.get("simulated")
    if simulated is None:  # the analytic check failed, so the flight was not attempted
        return {"status": "failed", "flown": False, "detail": result}
    return {"status": "passed" if result["feasible"] else "failed", "flown": True, "detail": result}


def flown_ripple(
    amplitudes: np.ndarray, settle_windows: int = 2, phase_control: str = "speed"
) -> np.ndarray:
    """The rotors' periodic deviation from the schedule SineSchedule(A) in hover flight,
    (NROTOR, P) [rad of signed shaft angle], to add to the schedule's angles
    (`MicSynth.set_theta_offset`).

    Flown in MuJoCo with the flight controller (truth sensor, hover at the default start),
    the modulation faded in over one window (`Schedule.ramped`); the period starting at
    sample settle_windows·WINDOW (a multiple of P: the schedule's period start) is taken
    from `EpisodeLog.shaft_angles_at_fs`, minus the commanded angles, minus the line
    through its values at the period's two ends (the slow common and differential drift,
    which encoder-timed windows and `phase_jitter` cover; a least-squares line would also
    take the ripple's own projection on a line), minus its mean. What is left is the
    attitude loop's periodic answer to the modulation's torques: ±10-16 samples per rotor
    for the shipped room model's A (docs/closed-loop.md), linear in A, the same wherever
    the drone hovers. That is the speed-only rotor control's ripple (`phase_control`
    "speed", the default here); phase-locked rotors ("angle", the flight default) leave a
    small fraction of it (docs/flight.md)."""
    from dronesim.episode import EpisodeConfig, run_episode
    from dronesim.schedule import SineSchedule, commanded_shaft_angles

    if settle_windows < 2:
        raise ValueError("flown_ripple needs the fade-in window and one more to settle")
    a = np.asarray(amplitudes, dtype=np.float64)
    base = SineSchedule(a)
    n0 = settle_windows * WINDOW
    cfg = EpisodeConfig(phase_control=phase_control)
    log = run_episode(base.ramped(WINDOW / FS), duration=(n0 + 2 * P) / FS, config=cfg)
    _, theta = log.shaft_angles_at_fs()
    n = np.arange(n0, n0 + P + 1)
    dev = theta[:, n0 : n0 + P + 1] - commanded_shaft_angles(base, n / FS)
    u = (n - n0) / P
    dev = dev - (dev[:, -1:] - dev[:, :1]) * u[None, :]  # periodic: equal ends
    dev = dev[:, :P]
    return dev - dev.mean(1, keepdims=True)


def balance_rows(a: torch.Tensor) -> torch.Tensor:
    """A with every row rescaled to the rows' RMS norm: ⟨φ_i'²⟩ = (w0²/2) Σ_τ A_iτ² is then
    the same for every rotor (all-zero rows stay zero)."""
    n = a.norm(dim=1, keepdim=True)
    target = n.pow(2).mean().sqrt()
    return torch.where(n > 0, a * (target / n.clamp_min(1e-300)), a)


def limit_rows(a: torch.Tensor, rate_limit: float, accel_limit: float) -> torch.Tensor:
    """A scaled by min(1, rate_limit / max|φ'|, accel_limit / max|φ''|) (peaks over the
    rotors and one period, `modulation_penalty`), less 1e-6 relative so that the scaled peak
    is inside the limit after rounding: the largest common scale-down that meets both."""
    with torch.no_grad():
        _, peak_rate, peak_accel = modulation_penalty(a.detach(), rate_limit, accel_limit)
        r, c = float(peak_rate.max()), float(peak_accel.max())
    s = min(1.0, rate_limit / r if r > 0 else 1.0, accel_limit / c if c > 0 else 1.0)
    return a if s >= 1.0 else a * (s * (1.0 - 1e-6))


def apply_flown_modulation(synth, amplitudes) -> None:
    """Give `synth` the flown ripple of these amplitudes (`flown_ripple`)."""
    a = torch.as_tensor(amplitudes).detach().to("cpu", torch.float64).numpy()
    synth.set_theta_offset(flown_ripple(a))


def rotor_jitter(n: int, d: float, seed: int, common: float = 0.0) -> np.ndarray:
    """Per-rotor delays (n, NROTOR) [samples]: independent uniform draws in [-d, d] plus one
    per pose in [-common, common] shared by its rotors; seeded (its own stream: the same for
    every run with this seed, whatever else draws random numbers)."""
    rng = np.random.default_rng([int(seed), 0x6A17])
    own = rng.uniform(-d, d, size=(n, NROTOR))
    return own + rng.uniform(-common, common, size=(n, 1))

"""Shaft angles -> point-source signals (Warp kernel), and the sine-basis shaft angles.

The rotor forward model (acoustics/sources.py) gives each rotor the same nsrc stationary
point sources; source q of rotor r radiates
    x_{r,q}(t) = Σ_h amps[q,h] cos(harmonics[h]·ψ_r(t) + phases[q,h]),  ψ_r = s_r·θ_r,
with θ_r the signed shaft angle and s_r = ROTOR_SPIN[r]. Signals are stacked rotor-major:
row r*nsrc + q, matching `acoustics.mics.drone_source_positions`.
"""

import numpy as np
import warp as wp

from acoustics import synthesis_kernels as _k
from acoustics.sources import RotorSourceModel
from acoustics.warp_init import init_warp
from dronesim.constants import FS, NMOD, NROTOR, OMEGA, ROTOR_SPIN, P

init_warp()


def validate_source_model(model: RotorSourceModel) -> None:
    """Raise ValueError if the model's arrays are inconsistent or not finite."""
    if not isinstance(model, RotorSourceModel):
        raise ValueError(f"expected a RotorSourceModel, got {type(model).__name__}")
    offsets = np.asarray(model.offsets)
    harmonics = np.asarray(model.harmonics)
    amps = np.asarray(model.amps)
    phases = np.asarray(model.phases)
    if offsets.ndim != 2 or offsets.shape[1] != 3:
        raise ValueError(f"source model offsets must be (nsrc, 3), got {offsets.shape}")
    nsrc = offsets.shape[0]
    if harmonics.ndim != 1 or harmonics.size == 0:
        raise ValueError(f"source model harmonics must be (nharm,), got {harmonics.shape}")
    nharm = harmonics.size
    for name, a in (("amps", amps), ("phases", phases)):
        if a.shape != (nsrc, nharm):
            raise ValueError(f"source model {name} must be ({nsrc}, {nharm}), got {a.shape}")
    for name, a in (("offsets", offsets), ("amps", amps), ("phases", phases)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"source model {name} has non-finite values")


def _check_theta(theta: np.ndarray) -> np.ndarray:
    theta = np.asarray(theta, dtype=np.float64)
    if theta.ndim != 2 or theta.shape[0] != NROTOR:
        raise ValueError(f"shaft angles theta must be ({NROTOR}, n), got {theta.shape}")
    if theta.shape[1] == 0:
        raise ValueError("shaft angles theta are empty (n = 0)")
    if not np.all(np.isfinite(theta)):
        raise ValueError("shaft angles theta have non-finite values")
    return np.ascontiguousarray(theta)


def source_signals(theta: np.ndarray, model: RotorSourceModel, device: str = "cpu") -> np.ndarray:
    """Point-source signals [Pa·m] (NROTOR*nsrc, n) for signed shaft angles theta (4, n) [rad].

    Runs the Warp kernel `_source_signals` on `device`; float64 throughout.
    """
    theta = _check_theta(theta)
    validate_source_model(model)
    arrs = model_arrays(model, device)
    th = wp.array(theta, dtype=wp.float64, device=device)
    out = wp.zeros(
        (NROTOR * arrs["amps"].shape[0], theta.shape[1]), dtype=wp.float64, device=device
    )
    launch_source_signals(arrs, th, out)
    return out.numpy()


def model_arrays(model: RotorSourceModel, device: str, requires_grad: bool = False) -> dict:
    """The model as Warp float64 arrays: spin (4,), harmonics (nharm,), amps, phases."""
    return {
        "spin": wp.array(np.asarray(ROTOR_SPIN, dtype=np.float64), dtype=wp.float64, device=device),
        "harmonics": wp.array(
            np.asarray(model.harmonics, dtype=np.float64), dtype=wp.float64, device=device
        ),
        "amps": wp.array(
            np.asarray(model.amps, dtype=np.float64),
            dtype=wp.float64,
            device=device,
            requires_grad=requires_grad,
        ),
        "phases": wp.array(
            np.asarray(model.phases, dtype=np.float64),
            dtype=wp.float64,
            device=device,
            requires_grad=requires_grad,
        ),
    }


def launch_source_signals(arrs: dict, theta: wp.array, x_out: wp.array) -> None:
    """Launch `_source_signals` (x_out must be zeroed, shape (NROTOR*nsrc, n))."""
    wp.launch(
        _k._source_signals,
        dim=x_out.shape,
        inputs=[arrs["spin"], arrs["harmonics"], arrs["amps"], arrs["phases"], theta],
        outputs=[x_out],
        device=theta.device,
    )


def sine_shaft_angles(
    amplitudes: np.ndarray, n: int = P, t0: int = 0, samples: np.ndarray | None = None
) -> np.ndarray:
    """Signed shaft angles (4, n) [rad] of the sine-basis schedule at samples t0 .. t0+n-1
    (or at the given, possibly fractional, sample times `samples`).

    θ_i(t) = s_i (Ω t + Σ_τ A_iτ sin(2π τ t fs/P)/τ), t = sample/fs (the flight contract's
    `SineSchedule` + `commanded_shaft_angles`, restated here so the acoustics can be
    tested without the flight package). amplitudes (4, NMOD) [rad].
    """
    amplitudes = np.asarray(amplitudes, dtype=np.float64)
    if amplitudes.shape != (NROTOR, NMOD):
        raise ValueError(f"amplitudes must be ({NROTOR}, {NMOD}), got {amplitudes.shape}")
    if samples is None:
        samples = np.arange(t0, t0 + n, dtype=np.float64)
    samples = np.asarray(samples, dtype=np.float64)
    tau = np.arange(1, NMOD + 1, dtype=np.float64)
    phi = (amplitudes / tau) @ np.sin(2.0 * np.pi * np.outer(tau, samples) / P)
    spin = np.asarray(ROTOR_SPIN, dtype=np.float64)[:, None]
    return spin * (OMEGA * samples / FS + phi)

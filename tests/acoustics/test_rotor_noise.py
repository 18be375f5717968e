"""The reference rotor-noise model: Gutin's closed form, the retarded-time solve, and
formulation 1A against the time-derivative formulation 1."""

import numpy as np
import pytest
from scipy.optimize import brentq

from acoustics import rotor_noise as rn
from dronesim.constants import FS, SAMPLES_PER_REV

GUTIN_R = 300.0
"""Observer distance for the Gutin check [m]: Gutin's formula is the far field of a compact
(point) loading. Our blades are exactly point forces, so compactness holds for any r; the
far field needs k r ≫ 1: at the first BPF harmonic k = 0.86 /m, k r = 258, and the
near-field terms (in quadrature with the far field, relative size 1/(kr)) change the level by
≈ (1/kr)²/2 · 8.7 dB ≈ 7e-5 dB."""

GUTIN_TOL_DB = 0.05
"""The issue asks for 0.5 dB; the far-field arithmetic above leaves < 0.01 dB, and a
periodic record of whole revolutions makes the DFT exact, so 0.05 dB is still generous."""


@pytest.mark.parametrize("theta_deg", [60.0, 120.0, 80.0])
def test_gutin_first_three_harmonics(theta_deg):
    """Steady loading, constant speed: |p_m| = (mBΩ/(2πcr)) |−T cosθ + Qc/(ΩR_e²)|
    J_mB(mBΩR_e sinθ / c). θ = 60° and 120° put the observer on either side of the rotor
    plane, where the thrust and torque terms subtract and add, so a sign error shows."""
    cfg = rn.steady_config()
    th = np.deg2rad(theta_deg)
    x = GUTIN_R * np.array([[np.sin(th) * np.cos(0.3), np.sin(th) * np.sin(0.3), np.cos(th)]])
    nrev = 4
    n = nrev * SAMPLES_PER_REV
    t = 1.0 + np.arange(n) / FS
    p = rn.rotor_pressure(cfg, x, t)[0]
    spec = np.abs(np.fft.rfft(p)) * 2 / n
    for m in (1, 2, 3):
        bin_ = nrev * cfg.nblade * m  # shaft order m·B sits at bin nrev·m·B
        ref = rn.gutin_harmonic(cfg, m, GUTIN_R, th)
        assert abs(20 * np.log10(spec[bin_] / ref)) < GUTIN_TOL_DB, (m, spec[bin_], ref)


RET_TOL_S = 1e-12
"""Retarded-time agreement [s]: both solvers stop at |g| ≲ 1e-13 s; g' = 1 − M_r ≈ 1."""


@pytest.mark.parametrize("spin", [1, -1])
def test_retarded_time_vs_brute_force(spin):
    """Newton's τ against a bracketing root-finder (brentq) on t = τ + |x − y(τ)|/c, with the
    default shaft-speed wobble so the blade angle is not linear in τ."""
    cfg = rn.RotorNoiseConfig(wobble=0.05, wobble_freq=3.0)
    rng = np.random.default_rng(1)
    x = rng.uniform(-1.2, 1.2, (5, 3))
    t = rng.uniform(0.0, 2.0, 7)
    boff = spin * np.pi * np.arange(2)
    tau = rn.retarded_time(cfg, x[:, None, None, :], t[None, None, :], boff[None, :, None], spin)
    for i in range(len(x)):
        for b in range(2):
            for j in range(len(t)):

                def g(s, i=i, b=b, j=j):
                    y = rn._blade_kinematics(cfg, np.array(s), boff[b], spin)[0]
                    return s + np.linalg.norm(x[i] - y) / cfg.c - t[j]

                lo = t[j] - (np.linalg.norm(x[i]) + cfg.radius) / cfg.c - 1e-6
                hi = t[j] - (np.linalg.norm(x[i]) - cfg.radius) / cfg.c + 1e-6
                ref = brentq(g, lo, hi, xtol=1e-15, rtol=1e-15)
                assert abs(tau[i, b, j] - ref) < RET_TOL_S


F1_TOL = 1e-5
"""Formulation 1 uses a central difference in observer time with step 2e-7 s: truncation
error (ωh)²/6 ≈ 1e-6 relative at 2.3 kHz, round-off ≈ 1e-16/2e-7 ≈ 5e-10; 1e-5 of the
peak pressure bounds both."""


def test_formulation_1a_matches_formulation_1():
    """Near the rotor (0.3–1 m, where the near-field terms matter) the 1A pressure equals
    formulation 1, 4πp = (1/c) ∂/∂t [L_r / (r(1−M_r))] + [L_r / (r²(1−M_r))], whose time
    derivative is taken numerically at the observer. Unsteady loading and wobble on."""
    cfg = rn.RotorNoiseConfig(wobble=0.02, wobble_freq=2.0)
    x = np.array([[0.3, 0.1, 0.05], [0.7, -0.4, -0.3], [0.0, 1.0, 0.2]])
    t = np.linspace(0.1, 0.2, 11)
    p1a = rn.rotor_pressure(cfg, x, t)
    boff = 2 * np.pi * np.arange(cfg.nblade) / cfg.nblade

    def bracket(tt):
        """Σ_blades L_r/(r(1−M_r)) and Σ L_r/(r²(1−M_r)) at observer times tt."""
        xx = x[:, None, None, :]
        tau = rn.retarded_time(cfg, xx, tt[None, None, :], boff[None, :, None], 1)
        y, yd, _, alpha, ad, et, er = rn._blade_kinematics(cfg, tau, boff[None, :, None], 1)
        F, _ = rn._loading(cfg, alpha, ad, et, er, 1)
        rv = xx - y
        r = np.linalg.norm(rv, axis=-1)
        rh = rv / r[..., None]
        Lr = np.sum(F * rh, -1)
        om = 1 - np.sum(yd * rh, -1) / cfg.c
        return (Lr / (r * om)).sum(1), (Lr / (r**2 * om)).sum(1)

    h = 2e-7
    dp = (bracket(t + h)[0] - bracket(t - h)[0]) / (2 * h)
    p1 = (dp / cfg.c + bracket(t)[1]) / (4 * np.pi)
    assert np.max(np.abs(p1 - p1a)) < F1_TOL * np.max(np.abs(p1a))


def test_mirror_symmetry_of_clockwise_rotor():
    """A clockwise rotor is the mirror image (y → −y) of the counter-clockwise one."""
    cfg = rn.RotorNoiseConfig()
    x = np.array([[0.7, 0.2, 0.1], [-0.3, 0.9, -0.2]])
    t = np.arange(200) / FS
    pccw = rn.rotor_pressure(cfg, x, t, spin=1)
    pcw = rn.rotor_pressure(cfg, x * [1, -1, 1], t, spin=-1)
    np.testing.assert_allclose(pcw, pccw, rtol=0, atol=1e-12 * np.abs(pccw).max())


def test_harmonics_carry_energy_past_1khz():
    """Blade-passing harmonics above 1 kHz stay within 30 dB of the BPF at 1 m, 45° below
    the rotor plane (≈ −18 dB with the default loading; in the plane, where the thrust
    dipole is silent in the far field, ≈ −40 dB), and shaft orders that are not multiples
    of NBLADE are absent (< −100 dB)."""
    cfg = rn.RotorNoiseConfig(wobble=0.0)
    nrev = 4
    n = nrev * SAMPLES_PER_REV
    p = rn.rotor_pressure(cfg, np.array([[np.sqrt(0.5), 0.0, -np.sqrt(0.5)]]), np.arange(n) / FS)[0]
    spec = np.abs(np.fft.rfft(p))
    orders = np.arange(1, 86)
    amp = spec[nrev * orders]
    bpf = amp[1]
    high = amp[(orders * FS / SAMPLES_PER_REV > 1000) & (orders % 2 == 0)]
    assert 20 * np.log10(np.median(high) / bpf) > -30
    assert 20 * np.log10(amp[orders % 2 == 1].max() / bpf) < -100


def test_bad_config_rejected():
    with pytest.raises(ValueError, match="supersonically"):
        rn.RotorNoiseConfig(omega=3000.0)
    with pytest.raises(ValueError, match="differ in shape"):
        rn.RotorNoiseConfig(unsteady=np.ones(3), unsteady_phases=np.ones(2))

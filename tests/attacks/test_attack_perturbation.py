"""The sine basis, its steady-state propagation, and the β/γ definitions."""

import numpy as np
import pytest
import torch

from attacks.perturbation import (
    FMAX,
    FMIN,
    basis_bins,
    basis_freqs,
    basis_harmonics,
    budget_scale,
    free_field_transfer,
    mic_perturbation,
    peak_and_power,
    speaker_signal,
)
from dronesim.constants import FS, REV_RATE, P

EXACT_TOL = 1e-9
"""float64 sums of ~83 unit-size sines over 12 288 samples: rounding is ~1e-13; 1e-9 is loose
enough for the modulo-reduced phases and still catches any sample or phase offset."""


def test_basis_is_revolution_harmonics_in_band():
    h = basis_harmonics()
    f = basis_freqs()
    assert h[0] == 3 and h[-1] == 85  # 70.3 Hz .. 1992.2 Hz; 46.9 Hz and 2015.6 Hz are out
    assert np.all((f >= FMIN) & (f <= FMAX))
    np.testing.assert_array_equal(basis_bins(), 8 * h)
    # bin k of a P-point DFT is k·fs/P Hz
    np.testing.assert_allclose(basis_bins() * FS / P, f)


def test_bad_band_raises():
    with pytest.raises(ValueError, match="no harmonic"):
        basis_harmonics(30.0, 40.0)


def test_speaker_signal_matches_closed_form():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=83), rng.normal(size=83)
    t = np.arange(700)
    ref = sum(
        a[i] * np.sin(2 * np.pi * f * t / FS) + b[i] * np.cos(2 * np.pi * f * t / FS)
        for i, f in enumerate(basis_freqs())
    )
    got = speaker_signal(torch.tensor(a), torch.tensor(b), 700).numpy()
    np.testing.assert_allclose(got, ref, atol=EXACT_TOL)


def test_steady_state_equals_linear_convolution_after_transient():
    """σ_m = Im(Σ (a+ib) H e^{iωt}) is the circular convolution with the RIR: a long
    speaker signal linearly convolved with an RIR of integer-sample delays must match it
    once the RIR has fully entered (t >= len(rir) − 1)."""
    rng = np.random.default_rng(1)
    K = len(basis_freqs())
    a, b = rng.normal(size=K), rng.normal(size=K)
    nmic, n = 3, 3 * P
    rirs = []
    for _ in range(nmic):
        delays = rng.integers(5, 900, size=4)  # direct path + 3 images, integer samples
        gains = rng.uniform(0.05, 1.0, size=4)
        r = np.zeros(901)
        np.add.at(r, delays, gains)
        rirs.append(r)
    # H_m(f) = Σ_n r_m[n] e^{-i2πfn/fs}
    f = basis_freqs()
    H = np.stack(
        [(r[None, :] * np.exp(-2j * np.pi * np.outer(f, np.arange(901)) / FS)).sum(1) for r in rirs]
    )
    s = speaker_signal(torch.tensor(a), torch.tensor(b), n).numpy()
    lin = np.stack([np.convolve(s, r)[:n] for r in rirs])
    got = mic_perturbation(torch.tensor(a), torch.tensor(b), torch.tensor(H)[None], n)[0].numpy()
    np.testing.assert_allclose(got[:, 900:], lin[:, 900:], atol=EXACT_TOL)
    # ... and the transient really differs (the test could fail)
    assert np.abs(got[:, :100] - lin[:, :100]).max() > 1e-3


def test_sine_basis_propagation_has_mic_phase():
    # σ_m(t) = Σ α |H| sin(ωt + ∠H) for the 'sine' basis (b = None)
    rng = np.random.default_rng(2)
    K = len(basis_freqs())
    a = rng.normal(size=K)
    H = rng.normal(size=(1, 2, K)) + 1j * rng.normal(size=(1, 2, K))
    t = np.arange(300)
    w = 2 * np.pi * basis_freqs()[:, None] * t / FS
    ref = np.stack(
        [
            (a[:, None] * np.abs(H[0, m])[:, None] * np.sin(w + np.angle(H[0, m])[:, None])).sum(0)
            for m in range(2)
        ]
    )
    got = mic_perturbation(torch.tensor(a), None, torch.tensor(H), 300)[0].numpy()
    np.testing.assert_allclose(got, ref, atol=EXACT_TOL)


def test_free_field_transfer_is_delay_and_spreading():
    spk = torch.tensor([1.0, 2.0, 0.3], dtype=torch.float64)
    mic = torch.tensor([[[4.0, 6.0, 0.3]]], dtype=torch.float64)  # d = 5 m
    H = free_field_transfer(spk, mic).numpy()[0, 0]
    f = basis_freqs()
    # 4π·1m · e^{-i2πfd/c}/(4πd) = (1/5) e^{-i2πf·5/343}
    np.testing.assert_allclose(H, 0.2 * np.exp(-2j * np.pi * f * 5 / 343.0), rtol=1e-12)


def test_budget_scale_definition():
    """β = 1 is half the mean clean peak; γ = 2 is half the clean mean-square power."""
    t = torch.arange(4096, dtype=torch.float64)
    tone = torch.sin(2 * np.pi * 3 * REV_RATE * t / FS)
    clean = torch.stack([2.0 * tone.expand(8, -1), 4.0 * tone.expand(8, -1)])  # peaks 2 and 4
    sc = budget_scale(clean)
    assert sc.clean_peak == pytest.approx(3.0, rel=1e-6)  # mean of per-sample peaks
    assert sc.clean_power == pytest.approx((4 / 2 + 16 / 2) / 2, rel=1e-9)  # mean of A²/2
    assert sc.amplitude == pytest.approx(0.5 * 3.0, rel=1e-6)
    assert sc.power * 2 == pytest.approx(0.5 * sc.clean_power, rel=1e-12)


def test_peak_and_power_closed_form():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=83), rng.normal(size=83)
    peak, power = peak_and_power(torch.tensor(a), torch.tensor(b))
    # full periods of orthogonal sines: mean square = Σ (a² + b²)/2
    assert float(power) == pytest.approx(((a**2 + b**2) / 2).sum(), rel=1e-12)
    s = speaker_signal(torch.tensor(a), torch.tensor(b), 3 * P).numpy()
    assert float(peak) == pytest.approx(np.abs(s).max(), rel=1e-12)  # one period covers all


def test_budget_scale_rejects_bad_shape():
    with pytest.raises(ValueError, match=r"\(N, M, n\)"):
        budget_scale(torch.zeros(8, 100))


def test_budget_scale_takes_each_sample_peak_over_all_microphones():
    """β's unit is half the mean over samples of the peak over microphones AND time: with
    microphones of different levels (hand-built: sample i, mic m has amplitude c_i·(m+1)),
    the peak of sample i is 8·c_i, not the mean of its per-mic peaks (4.5·c_i)."""
    t = torch.arange(4096, dtype=torch.float64)
    tone = torch.sin(2 * np.pi * 3 * REV_RATE * t / FS)
    gains = torch.arange(1, 9, dtype=torch.float64)[:, None]  # mic m: (m + 1)
    c = torch.tensor([1.0, 3.0])
    clean = c[:, None, None] * gains[None] * tone[None, None]
    sc = budget_scale(clean)
    peak = float(tone.abs().max())
    assert sc.clean_peak == pytest.approx(8 * peak * c.mean().item(), rel=1e-12)
    assert sc.amplitude == pytest.approx(0.5 * 8 * peak * c.mean().item(), rel=1e-12)
    # mean square over samples, mics and time: Σ c_i² (m+1)² / 2 averaged
    ms = float((c[:, None] ** 2 * gains.T**2).mean()) * float((tone**2).mean())
    assert sc.clean_power == pytest.approx(ms, rel=1e-12)

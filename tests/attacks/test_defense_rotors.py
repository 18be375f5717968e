"""The delineation with one drone term per rotor (`defense.rotor_lstsq`): flown rotors spread
against each other, so a recording's drone part is a sum of per-rotor parts, each at its own
measured offset. Against a closed form (the two-term fast delineation) and hand-built
recordings whose per-rotor parts are shifted exactly in the frequency domain."""

import numpy as np
import pytest
import torch

from attacks import adaptive
from attacks.defense import delineate_fast_recordings, rotor_lstsq

PER = 256  # a short period keeps the hand-built recordings small
SHIFTS = (0, -16, -28, -40, -48, -56, -64, -72)


def _shifted(x: np.ndarray, s: float) -> np.ndarray:
    """x(t + s) for a signal periodic in its last axis, s fractional [samples] (exact for
    a periodic band-limited signal: a phase ramp per bin; the Nyquist bin, whose shift a
    real signal cannot carry, is left out)."""
    X = np.fft.rfft(x, axis=-1)
    X[..., -1] = 0.0
    k = np.arange(X.shape[-1])
    return np.fft.irfft(X * np.exp(2j * np.pi * k * s / x.shape[-1]), n=x.shape[-1], axis=-1)


def _recordings(offsets, noise=0.0, seed=0, nmic=3):
    """(L, 1, M, PER) recordings: four random periodic per-rotor parts, rotor i of recording
    l at shift j_l + offsets[l, i], plus one steady σ; and σ."""
    g = np.random.default_rng(seed)
    d = g.standard_normal((4, nmic, PER))
    sigma = 0.3 * g.standard_normal((nmic, PER))
    sigma -= sigma.mean(-1, keepdims=True)  # the delineation sets S[0] = 0
    recs = []
    for j, off in zip(SHIFTS, offsets):
        y = sum(_shifted(d[i], j + off[i]) for i in range(4)) + sigma
        recs.append(y + noise * g.standard_normal(y.shape))
    return torch.tensor(np.stack(recs)[:, None]), torch.tensor(sigma)


def test_equal_offsets_give_the_two_term_delineation():
    """Every rotor at the same offset: the per-rotor columns coincide (rank 2 per bin) and
    σ̂, the residual and the detector statistic are the closed-form two-term problem's."""
    offs = np.zeros((len(SHIFTS), 4))
    recs, _ = _recordings(offs + np.random.default_rng(1).normal(0, 3, (len(SHIFTS), 1)), 0.01)
    two = delineate_fast_recordings(recs, SHIFTS, period=PER)
    rot = delineate_fast_recordings(recs, SHIFTS, period=PER, rotor_offsets=offs)
    assert torch.allclose(rot.sigma, two.sigma, atol=1e-10)
    assert torch.allclose(rot.residual, two.residual, rtol=1e-9)
    assert rot.ambiguous_bins == two.ambiguous_bins
    r2, ok2 = adaptive._ls_residual(recs, SHIFTS, PER)
    r4, ok4 = adaptive._ls_residual(recs, SHIFTS, PER, rotor_offsets=offs)
    np.testing.assert_array_equal(ok2, ok4)
    assert torch.allclose(r4[..., ok4], r2[..., ok2], atol=1e-9)


def test_spread_rotors_are_delineated_exactly_with_their_offsets():
    """Rotors 0-8 samples apart, differently in every recording: the per-rotor least squares
    recovers σ to round-off; the two-term model (the common shift) leaves a large error."""
    g = np.random.default_rng(2)
    offs = g.uniform(-4, 4, (len(SHIFTS), 4))
    offs[0] = 0.0
    recs, sigma = _recordings(offs)
    rot = delineate_fast_recordings(recs, SHIFTS, period=PER, rotor_offsets=offs)
    two = delineate_fast_recordings(recs, SHIFTS, period=PER)
    err = lambda dl: float((dl.sigma[0] - sigma).norm() / sigma.norm())  # noqa: E731
    assert rot.ambiguous_bins == 0
    assert err(rot) < 1e-9
    assert float(rot.residual.max()) < 1e-20
    assert err(two) > 0.1
    # the recovered window is recording 0 minus σ̂: the drone's own part at shift 0
    drone0 = recs[0, 0] - sigma
    assert torch.allclose(rot.recovered[0], drone0, atol=1e-9)


def test_rotor_residual_keeps_the_detectors_null():
    """With noise and the right offsets the residual's per-bin scale is the two-term
    model's (sqrt((L − 2)/dof)), so the misfit's noise level does not depend on the model:
    the mean residual energy per bin matches the two-term model's on recordings where both
    models are right (equal offsets) within the noise's sampling error."""
    L = len(SHIFTS)
    offs = np.random.default_rng(3).uniform(-4, 4, (L, 4))
    recs, _ = _recordings(offs, noise=0.05, seed=4, nmic=8)
    r4, ok4 = adaptive._ls_residual(recs, SHIFTS, PER, rotor_offsets=offs)
    e4 = float((r4[..., ok4].abs() ** 2).mean())
    same = np.zeros((L, 4))
    recs2, _ = _recordings(same, noise=0.05, seed=4, nmic=8)
    r2, ok2 = adaptive._ls_residual(recs2, SHIFTS, PER)
    e2 = float((r2[..., ok2].abs() ** 2).mean())
    # both: noise of variance 0.05² per sample, E|X_k|² = PER·0.05² per bin, L − 2 dof of L
    expect = 0.05**2 * PER * (L - 2) / L
    assert e2 == pytest.approx(expect, rel=0.1)
    assert e4 == pytest.approx(expect, rel=0.1)
    # and the two-term model on the spread recordings misfits far above the noise
    r2s, ok2s = adaptive._ls_residual(recs, SHIFTS, PER)
    assert float((r2s[..., ok2s].abs() ** 2).mean()) > 10 * expect


def test_rotor_lstsq_gradient_and_per_pose_offsets():
    """σ̂ is linear in the recordings (float64 gradcheck), and offsets given per pose
    (N, L, R) equal each pose delineated alone."""
    L = len(SHIFTS)
    g = np.random.default_rng(5)
    offs = g.uniform(-3, 3, (2, L, 4))
    ra, _ = _recordings(offs[0], seed=6, nmic=2)
    rb, _ = _recordings(offs[1], seed=7, nmic=2)
    both = torch.cat([ra, rb], dim=1)
    Y = torch.fft.rfft(both, dim=-1)
    S, _, _, _ = rotor_lstsq(Y, SHIFTS, offs, PER)
    Sa, _, _, _ = rotor_lstsq(torch.fft.rfft(ra, dim=-1), SHIFTS, offs[0], PER)
    assert torch.allclose(S[0], Sa[0], atol=1e-12)
    small = both[..., :PER][:, :1, :1].clone().requires_grad_(True)

    def f(x):
        return rotor_lstsq(torch.fft.rfft(x, dim=-1), SHIFTS, offs[:1], PER)[0].abs()

    assert torch.autograd.gradcheck(f, (small,), eps=1e-6, atol=1e-6)


def test_rotor_offsets_bad_input():
    recs, _ = _recordings(np.zeros((len(SHIFTS), 4)))
    with pytest.raises(ValueError, match="rotor_offsets must be"):
        delineate_fast_recordings(recs, SHIFTS, period=PER, rotor_offsets=np.zeros((3, 4)))
    with pytest.raises(ValueError, match="NaN"):
        bad = np.zeros((len(SHIFTS), 4))
        bad[2, 1] = np.nan
        delineate_fast_recordings(recs, SHIFTS, period=PER, rotor_offsets=bad)
    with pytest.raises(ValueError, match="need >= 6"):
        delineate_fast_recordings(recs[:4], SHIFTS[:4], period=PER, rotor_offsets=np.zeros((4, 4)))
    with pytest.raises(ValueError, match="need >= 6 recordings"):
        adaptive.misfit_ratio(recs[:5], SHIFTS[:5], PER, rotor_offsets=np.zeros((5, 4)))

"""The paper's delineation, the fast exact variant, the attackers that know the defense, and
the δ-uncertainty analysis, on synthetic periodic signals."""

import numpy as np
import pytest
import torch

from attacks.defense import (
    choose_shifts,
    delineate_fast,
    delineate_paper,
    delta_uncertainty,
    fast_defense_map,
    paper_defense_map,
    random_order_sampler,
    shift_coherence,
    steady_state_record,
)
from attacks.perturbation import basis_freqs, mic_perturbation

PT = 512
"""Test period [samples]: one revolution, which the basis divides (the real P = 4096 only
makes the paper's loop 8× longer)."""
EXACT_TOL = 1e-10
"""float64 subtraction / FFT round trips of O(1) signals: errors ~1e-14; 1e-10 still fails
for any off-by-one sample or a wrong sign of the shift."""


def periodic(shape, period=PT, n=3 * PT, seed=0, dc=True):
    """Random P-periodic signal with content in every bin (drone with phase modulation)."""
    rng = np.random.default_rng(seed)
    one = rng.normal(size=shape + (period,))
    if not dc:
        one = one - one.mean(-1, keepdims=True)
    return torch.tensor(np.tile(one, 3)[..., :n])


def attack_sigma(B=2, n=3 * PT, seed=1):
    rng = np.random.default_rng(seed)
    K = len(basis_freqs())
    a, b = torch.tensor(rng.normal(size=K)), torch.tensor(rng.normal(size=K))
    H = torch.tensor(rng.normal(size=(B, 8, K)) + 1j * rng.normal(size=(B, 8, K)))
    return mic_perturbation(a, b, H, n)


def test_paper_delineation_recovers_sigma_minus_sigma0():
    clean, sigma = periodic((2, 8)), attack_sigma()
    out = delineate_paper(steady_state_record(clean, sigma), period=PT)
    want = sigma[..., :PT] - sigma[..., :1]
    np.testing.assert_allclose(out.sigma.numpy(), want.numpy(), atol=EXACT_TOL)
    # the localizer then sees clean + δ with δ = σ(0) per mic
    np.testing.assert_allclose(
        out.recovered.numpy(), (clean + sigma[..., :1]).numpy(), atol=EXACT_TOL
    )
    assert out.latency_cycles == PT
    # the closed form used by attackers that optimize through the defense
    np.testing.assert_allclose(
        paper_defense_map(clean, sigma[None]).numpy(), out.recovered.numpy(), atol=EXACT_TOL
    )


def test_paper_with_zero_mean_fix_is_exact():
    clean, sigma = periodic((1, 8)), attack_sigma(B=1)
    out = delineate_paper(steady_state_record(clean, sigma), period=PT, zero_mean=True)
    np.testing.assert_allclose(out.sigma.numpy(), sigma[..., :PT].numpy(), atol=EXACT_TOL)


@pytest.mark.parametrize("nshift", [3, 4])
def test_fast_delineation_is_exact_with_few_shifts(nshift):
    clean, sigma = periodic((2, 8)), attack_sigma()
    shifts = choose_shifts(nshift, PT, seed=0)
    out = delineate_fast(steady_state_record(clean, sigma), shifts=shifts, period=PT)
    assert out.ambiguous_bins == 0
    np.testing.assert_allclose(out.sigma.numpy(), sigma[..., :PT].numpy(), atol=EXACT_TOL)
    np.testing.assert_allclose(out.recovered.numpy(), clean.numpy(), atol=EXACT_TOL)
    assert out.latency_cycles == nshift


def test_two_shifts_are_ill_conditioned_and_shift_choice_helps():
    # {0, j}: some bin has kj ≡ ±1 (mod P), coherence cos(π/P) ≈ 1
    assert shift_coherence((0, 1), PT) > 0.99
    # Dirichlet: some bin has all L phasors within ~P^(-1/(L-1)) turns of each other, so
    # coherence near 1 cannot be avoided with few shifts; the search still beats {0, 1} and
    # improves with L (worst-bin noise gain 1/sqrt(L(1 - c²)))
    c3, c6 = shift_coherence(choose_shifts(3, PT), PT), shift_coherence(choose_shifts(6, PT), PT)
    assert c6 < c3 < shift_coherence((0, 1, 2), PT)
    assert c6 < 0.85


def test_fast_bad_shifts_raise():
    rec = steady_state_record(periodic((1, 8)), attack_sigma(B=1))
    with pytest.raises(ValueError, match="shift 0"):
        delineate_fast(rec, shifts=(3, 7), period=PT)


def test_shift_sign_matters():
    """Regression guard: if the recorder delays instead of advancing, the paper's t_j is
    wrong and recovery fails (the test can fail)."""
    clean, sigma = periodic((1, 8)), attack_sigma(B=1)

    def delayed(j):
        return torch.roll(clean, shifts=int(j), dims=-1) + sigma

    out = delineate_paper(delayed, period=PT)
    err = (out.sigma - (sigma[..., :PT] - sigma[..., :1])).abs().max()
    assert err > 1e-2


def test_synchronized_attacker_defeats_both_defenses():
    """Attacker (a): a perturbation that moves with the rotor shift is indistinguishable from
    the drone's own sound; both delineations pass it through untouched."""
    clean, sigma = periodic((2, 8)), attack_sigma()
    rec = steady_state_record(clean, sigma, synchronized=True)
    for out in (delineate_paper(rec, period=PT), delineate_fast(rec, nshift=4, period=PT)):
        np.testing.assert_allclose(out.recovered.numpy(), (clean + sigma).numpy(), atol=1e-9)


def test_fast_defense_map_is_differentiable_and_exact():
    rng = np.random.default_rng(4)
    K = len(basis_freqs())
    a = torch.tensor(rng.normal(size=K), requires_grad=True)
    H = torch.tensor(rng.normal(size=(2, 8, K)) + 1j * rng.normal(size=(2, 8, K)))
    clean = periodic((2, 8))
    sigma = mic_perturbation(a, None, H, 3 * PT)
    defend = fast_defense_map(choose_shifts(3, PT), period=PT)
    x = defend(clean, sigma[None])
    np.testing.assert_allclose(x.detach().numpy(), clean.numpy(), atol=EXACT_TOL)
    w = torch.tensor(rng.normal(size=x.shape))
    (w * x).sum().backward()
    # the recovered input does not depend on a steady perturbation: zero gradient (b), while
    # the same weighting of the undefended input has an O(1) gradient
    assert a.grad.abs().max() < 1e-8
    a2 = a.detach().clone().requires_grad_(True)
    (w * (clean + mic_perturbation(a2, None, H, 3 * PT))).sum().backward()
    assert a2.grad.abs().max() > 1.0


def test_slot_varying_attacker_leaks_through_fast_defense():
    """Attacker (c): a perturbation that changes between recordings breaks the model the LS
    solves (S constant); the recovered input then depends on it, for any shift order."""
    clean = periodic((1, 8))
    sig = torch.stack([attack_sigma(B=1, seed=s) for s in range(3)])
    defend = fast_defense_map(
        choose_shifts(3, PT), period=PT, order_sampler=random_order_sampler(3)
    )
    x = defend(clean, sig)
    assert (x - clean).abs().max() > 1e-2
    # ... but it is detectable: the LS misfit is ~0 for a steady speaker and not for it
    shifts = choose_shifts(3, PT)
    steady = delineate_fast(steady_state_record(clean, sig[0]), shifts=shifts, period=PT)
    recs = torch.stack([torch.roll(clean, -j, -1) + sig[i] for i, j in enumerate(shifts)])
    from attacks.defense import delineate_fast_recordings

    varying = delineate_fast_recordings(recs, shifts, PT)
    assert float(steady.residual.max()) < 1e-20
    assert float(varying.residual.min()) > 1e-3


def test_delta_uncertainty_first_order_matches_actual_for_small_delta():
    torch.manual_seed(0)
    lin = torch.nn.Linear(8 * 64, 2, dtype=torch.float64)

    def model(x, yaw):
        return torch.sigmoid(lin(x.flatten(1)))

    clean = periodic((3, 8), period=64, n=64)
    delta = 1e-4 * torch.randn(3, 8, dtype=torch.float64)
    r = delta_uncertainty(model, clean, torch.zeros(3, dtype=torch.float64), delta)
    # for a small offset the linearization is the change, to O(δ²) (relative ~1e-4)
    np.testing.assert_allclose(r["first_order"], r["actual"], rtol=1e-3)
    assert np.all(r["actual"] <= r["bound_l1"] * (1 + 1e-3))

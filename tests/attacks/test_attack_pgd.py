"""Universal PGD on a tiny localizer double: it attacks, respects the soft budgets, targets,
and its loss gradients match finite differences in float64."""

import numpy as np
import pytest
import torch

from attacks.perturbation import basis_freqs, budget_scale, free_field_transfer
from attacks.pgd import PGDConfig, attack_loss, evaluate, penalty, universal_pgd
from tests.attacks.test_attack_doubles import ROOM, TinyLocalizer, box_sdf, fit_tiny, scenario

SOFT_BUDGET_SLACK = 0.25
"""The penalties are soft (hinge, λ = 1): the data term's gradient pushes past the bound by
about lr per step before the penalty pulls back; with lr = 0.02 β-units and Adam a 25 %
overshoot bounds what we have seen, while a hard violation (no penalty) reaches > 2×."""
FD_RTOL = 1e-5
"""Central differences with h = 1e-6 in float64 on a smooth (tanh/sigmoid) model: truncation
O(h²)·f''' and rounding ~1e-16/h give relative errors ~1e-8; 1e-5 leaves margin."""


@pytest.fixture(scope="module")
def setup():
    poses, clean, yaw, truth, mics = scenario(N=16, n=512)
    model = fit_tiny(TinyLocalizer(512, stride=4), clean, yaw, truth)
    scale = budget_scale(clean)
    spk = np.array([ROOM / 2, ROOM / 2, 0.3])
    H = free_field_transfer(torch.tensor(spk, dtype=clean.dtype), mics)
    return model, clean, yaw, truth, mics, scale, spk, H


def test_untargeted_pgd_increases_error_within_soft_budget(setup):
    model, clean, yaw, truth, mics, scale, spk, H = setup
    cfg = PGDConfig(beta=1.0, gamma=2.0, iterations=40, batch_size=6, patience=40)
    res = universal_pgd(model, clean, yaw, truth, H, scale, cfg, spk)
    a = torch.tensor(res.a, dtype=clean.dtype)
    ev = evaluate(model, clean, yaw, truth, H, a, None, scale)
    assert ev["attacked_rms"] > 1.5 * ev["clean_rms"]
    assert ev["peak_beta_units"][0] <= cfg.beta * (1 + SOFT_BUDGET_SLACK)
    assert ev["power_gamma_units"][0] <= cfg.gamma * (1 + SOFT_BUDGET_SLACK)
    # the returned iterate is the best one: its objective (MSE minus the penalty, the
    # attacker's side) is the largest in the history
    pen = penalty(a.double(), None, scale, cfg)[0].item()
    assert ev["attacked_rms"] ** 2 - pen == pytest.approx(
        max(h["objective"] for h in res.history), rel=1e-4
    )


def test_warm_start_from_a_smaller_budget_is_never_worse(setup):
    """Started from a smaller budget's solution (feasible at the larger one), PGD at the
    larger budget ends at least as strong, even when it stops at once."""
    model, clean, yaw, truth, mics, scale, spk, H = setup
    small = PGDConfig(beta=0.1, gamma=0.25, iterations=30, batch_size=8, patience=30)
    r0 = universal_pgd(model, clean, yaw, truth, H, scale, small, spk)
    big = PGDConfig(beta=1.0, gamma=2.0, iterations=2, batch_size=8, patience=1)
    r1 = universal_pgd(model, clean, yaw, truth, H, scale, big, spk, init=(r0.a, None))
    ev = {
        k: evaluate(model, clean, yaw, truth, H, torch.tensor(r.a, dtype=clean.dtype), None, scale)
        for k, r in (("small", r0), ("big", r1))
    }
    assert ev["big"]["attacked_rms"] >= ev["small"]["attacked_rms"] * (1 - 1e-6)
    # its first iterate is the start itself: the same MSE, no penalty at the larger budget
    assert r1.history[0]["mse"] == pytest.approx(ev["small"]["attacked_rms"] ** 2, rel=1e-4)


def test_budget_binds_small_beta(setup):
    model, clean, yaw, truth, mics, scale, spk, H = setup
    cfg = PGDConfig(beta=0.1, gamma=2.0, iterations=30, batch_size=16, patience=30)
    res = universal_pgd(model, clean, yaw, truth, H, scale, cfg, spk)
    big = universal_pgd(
        model,
        clean,
        yaw,
        truth,
        H,
        scale,
        PGDConfig(1.0, 2.0, iterations=30, batch_size=16, patience=30),
        spk,
    )
    a = torch.tensor(res.a, dtype=clean.dtype)
    ev = evaluate(model, clean, yaw, truth, H, a, None, scale)
    evb = evaluate(model, clean, yaw, truth, H, torch.tensor(big.a, dtype=clean.dtype), None, scale)
    assert ev["peak_beta_units"][0] <= 0.1 * (1 + 2 * SOFT_BUDGET_SLACK) + 0.02
    assert evb["attacked_rms"] >= ev["attacked_rms"]


def test_targeted_pgd_reduces_distance_to_target(setup):
    model, clean, yaw, truth, mics, scale, spk, H = setup
    target = (0.7, 0.3)
    cfg = PGDConfig(beta=1.0, gamma=2.0, target=target, iterations=40, batch_size=16, patience=40)
    res = universal_pgd(model, clean, yaw, truth, H, scale, cfg, spk)
    ev = evaluate(
        model,
        clean,
        yaw,
        truth,
        H,
        torch.tensor(res.a, dtype=clean.dtype),
        None,
        scale,
        target=target,
    )
    assert ev["attacked_target_rms"] < 0.8 * ev["clean_target_rms"]


def test_optimize_location_moves_speaker_and_stays_inside(setup):
    model, clean, yaw, truth, mics, scale, spk, H = setup

    def transfer(idx, pos):
        return free_field_transfer(pos, mics[idx])

    cfg = PGDConfig(
        beta=1.0,
        gamma=2.0,
        iterations=15,
        batch_size=16,
        patience=15,
        optimize_location=True,
        basis="sincos",
    )
    res = universal_pgd(model, clean, yaw, truth, transfer, scale, cfg, spk, sdf=box_sdf)
    assert res.b is not None
    assert not np.allclose(res.speaker[:2], spk[:2])
    assert res.speaker[2] == pytest.approx(spk[2], abs=1e-6)  # height is fixed (float32)
    assert float(box_sdf(torch.tensor(res.speaker))) < 0


def test_config_validation():
    with pytest.raises(ValueError, match="basis"):
        PGDConfig(beta=1, gamma=1, basis="square")
    with pytest.raises(ValueError, match="beta and gamma"):
        PGDConfig(beta=0, gamma=1)


def test_attack_loss_gradients_match_finite_differences():
    """∂J/∂amplitudes and ∂J/∂speaker position (through the free-field transfer and the
    SDF penalty) against central differences, float64, with active penalties."""
    dt = torch.float64
    poses, clean, yaw, truth, mics = scenario(N=4, n=256, dtype=dt)
    model = TinyLocalizer(256, dtype=dt)
    for p in model.parameters():
        p.requires_grad_(False)
    scale = budget_scale(clean)
    K = len(basis_freqs())
    g = torch.Generator().manual_seed(0)
    a0 = 0.3 * scale.amplitude * torch.randn(1, K, generator=g, dtype=dt)
    b0 = 0.3 * scale.amplitude * torch.randn(1, K, generator=g, dtype=dt)
    # speaker outside the shrunk room so the SDF hinge is active and non-zero
    pos0 = torch.tensor([4.99, 2.0, 0.3], dtype=dt)
    cfg = PGDConfig(beta=0.2, gamma=0.2, optimize_location=True)

    def J(a, b, pos):
        H = free_field_transfer(pos, mics)
        return attack_loss(model, clean, yaw, truth, a, b, H, scale, cfg, box_sdf(pos))

    a, b, pos = (
        a0.clone().requires_grad_(),
        b0.clone().requires_grad_(),
        pos0.clone().requires_grad_(),
    )
    J(a, b, pos).backward()
    h = 1e-6
    for which, x, gr in (("a", a0, a.grad), ("b", b0, b.grad), ("pos", pos0, pos.grad)):
        idxs = [0, 1, 2] if which == "pos" else [(0, 0), (0, 40), (0, 82)]
        for i in idxs:
            xp, xm = x.clone(), x.clone()
            xp[i] += h
            xm[i] -= h
            args_p = {"a": a0, "b": b0, "pos": pos0} | {which: xp}
            args_m = {"a": a0, "b": b0, "pos": pos0} | {which: xm}
            fd = (J(**args_p) - J(**args_m)) / (2 * h)
            assert float(gr[i]) == pytest.approx(float(fd), rel=FD_RTOL, abs=1e-9), (which, i)


def test_sign_step_and_noise(setup):
    model, clean, yaw, truth, mics, scale, spk, H = setup
    cfg = PGDConfig(
        beta=1.0, gamma=2.0, iterations=10, patience=10, batch_size=16, step="sign", noise=0.1
    )
    res = universal_pgd(model, clean, yaw, truth, H, scale, cfg, spk)
    a = torch.tensor(res.a, dtype=clean.dtype)
    ev = evaluate(model, clean, yaw, truth, H, a, None, scale, noise=0.1)
    quiet = evaluate(model, clean, yaw, truth, H, a, None, scale)
    assert ev["attacked_rms"] > ev["clean_rms"]
    assert ev["clean_rms"] != quiet["clean_rms"]  # the noise reaches the localizer
    # reproducible: same seed, same amplitudes
    again = universal_pgd(model, clean, yaw, truth, H, scale, cfg, spk)
    np.testing.assert_array_equal(again.a, res.a)


def test_tiny_budget_attack_starts_and_stays_inside_it(setup):
    """Regression: PGD started at a fixed amplitude (peak ≈ 0.18 β-units for the 83-harmonic
    basis) and stepped by a fixed 0.02, so at β = 0.01 every iterate sat far outside the
    budget and early stopping kept the random start (the grid's β = 0.01 and 0.1 rows were
    the same attack). The start is now INIT_BUDGET_FRACTION of the budget and steps scale
    with β: the first iterate is at 10 % of β and the result respects the soft bound."""
    from attacks.pgd import INIT_BUDGET_FRACTION

    model, clean, yaw, truth, mics, scale, spk, H = setup
    cfg = PGDConfig(beta=0.01, gamma=2.0, iterations=20, batch_size=16, patience=20)
    res = universal_pgd(model, clean, yaw, truth, H, scale, cfg, spk)
    first = res.history[0]["peak_beta_units"][0]
    assert first == pytest.approx(INIT_BUDGET_FRACTION * 0.01, rel=1e-3)
    ev = evaluate(model, clean, yaw, truth, H, torch.tensor(res.a, dtype=clean.dtype), None, scale)
    assert ev["peak_beta_units"][0] <= 0.01 * (1 + 2 * SOFT_BUDGET_SLACK)


def test_sign_step_moves_the_amplitudes_against_the_loss_gradient(setup):
    """One signed-gradient step from a known start (init=...), by hand: a1 = a0 − lr·β·A·
    sign(∂J/∂a) with J the attack loss (∓MSE + penalty, grad-checked above). The attacker's
    objective −J must rise after that small step (first order); a reversed step (a0 + ...)
    lowers it and lands elsewhere. The random start alone cannot pass this."""
    model, clean, yaw, truth, mics, scale, spk, H = setup
    cfg = PGDConfig(
        beta=1.0, gamma=2.0, iterations=2, patience=5, batch_size=16, step="sign", lr=1e-3
    )
    K = H.shape[-1]
    g = torch.Generator().manual_seed(4)
    a0 = 0.05 * scale.amplitude * torch.randn(cfg.nslot, K, generator=g, dtype=torch.float64)
    res = universal_pgd(model, clean, yaw, truth, H, scale, cfg, spk, init=(a0.numpy(), None))
    assert res.history[1]["objective"] > res.history[0]["objective"]
    a = a0.to(clean.dtype).clone().requires_grad_()
    attack_loss(model, clean, yaw, truth, a, None, H, scale, cfg).backward()
    grad = a.grad.double()
    want = a0 - cfg.lr * cfg.beta * scale.amplitude * torch.sign(grad)
    # Components whose gradient is well away from 0 (float32 batch sums could flip a sign
    # at ~0): the step there is exactly the signed one.
    sure = grad.abs() > 1e-3 * grad.abs().max()
    assert sure.sum() > 0.5 * sure.numel()
    step = cfg.lr * cfg.beta * scale.amplitude
    got = torch.as_tensor(res.a)
    torch.testing.assert_close(got[sure], want[sure], rtol=0, atol=1e-3 * step)

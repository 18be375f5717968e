"""The PGD objective's parts against values computed by hand (attacks/pgd.py): the soft
budget penalty L_q and the full objective ∓ MSE/2 + L_q. The gradient checks compare the
objective with its own finite differences, so they pass for any formula; mutants such as
`peak / A` -> `peak % A` or `/ (2 N)` -> `+ (2 N)` survived them (benchmarks/mutation.py)."""

import numpy as np
import pytest
import torch

from attacks.perturbation import BudgetScale, basis_freqs, mic_perturbation, peak_and_power
from attacks.pgd import PGDConfig, attack_loss, penalty

SCALE = BudgetScale(amplitude=0.5, power=0.25, clean_peak=1.0, clean_power=1.0, clean_std=1.0)


def _amplitudes():
    K = len(basis_freqs())
    a = torch.zeros((2, K), dtype=torch.float64)
    a[0, 3] = 2.0  # one sine of amplitude 2 Pa: power 2²/2 = 2 Pa² over whole periods
    a[1, 5] = 1e-3  # far inside both budgets: no penalty
    return a


def test_penalty_is_the_weighted_excess_over_each_budget():
    a = _amplitudes()
    cfg = PGDConfig(beta=1.0, gamma=2.0, lam_amp=3.0, lam_pow=5.0)
    pen, amp_u, pow_u = penalty(a, None, SCALE, cfg)
    peak = peak_and_power(a, None)[0]  # the sampled peak (<= 2, tested in perturbation)
    assert 1.99 < float(peak[0]) <= 2.0
    np.testing.assert_allclose(amp_u.numpy(), peak.numpy() / 0.5, rtol=1e-15)
    np.testing.assert_allclose(pow_u[0].item(), 2.0 / 0.25, rtol=1e-12)  # 8 budget units
    # 3 · relu(2·peak − 1) + 5 · relu(8 − 2), slot 1 contributing nothing
    want = 3.0 * (float(peak[0]) / 0.5 - 1.0) + 5.0 * (8.0 - 2.0)
    assert float(pen) == pytest.approx(want, rel=1e-12)
    inside = PGDConfig(beta=10.0, gamma=10.0, lam_amp=3.0, lam_pow=5.0)
    assert float(penalty(a, None, SCALE, inside)[0]) == 0.0


class _Mean:
    """A localizer double: (x, y) = the mean pressure at microphones 0 and 1."""

    def __call__(self, x, yaw):
        return torch.stack([x[:, 0].mean(-1), x[:, 1].mean(-1)], dim=1)


@pytest.mark.parametrize("target", [None, (0.2, 0.7)])
def test_attack_loss_is_signed_half_mean_squared_error_plus_penalty(target):
    rng = np.random.default_rng(3)
    N, M, n = 3, 2, 64
    K = len(basis_freqs())
    clean = torch.tensor(rng.normal(size=(N, M, n)))
    ref = torch.tensor(rng.uniform(size=(N, 2)))
    H = torch.tensor(rng.normal(size=(N, M, K)) + 1j * rng.normal(size=(N, M, K)))
    a = _amplitudes()
    cfg = PGDConfig(beta=1.0, gamma=2.0, target=target)
    got = attack_loss(_Mean(), clean, torch.zeros(N), ref, a, None, H, SCALE, cfg)
    x = clean + mic_perturbation(a[0], None, H, n)  # the localizer hears slot 0
    pred = torch.stack([x[:, 0].mean(-1), x[:, 1].mean(-1)], dim=1)
    mse = float(((pred - ref) ** 2).sum()) / (2 * N)
    sign = -1.0 if target is None else 1.0  # untargeted ascends the error
    want = sign * mse + float(penalty(a, None, SCALE, cfg)[0])
    assert float(got) == pytest.approx(want, rel=1e-12)

"""attacks.frontend: the spectral input stage equals the localizer's direct forward on
clean + σ (float64, outputs and gradients), and PGD takes the same iterates on both paths."""

import numpy as np
import pytest
import torch

from attacks.frontend import SpectralFrontEnd, applicable
from attacks.localizer import Localizer, LocalizerConfig
from attacks.perturbation import (
    BudgetScale,
    basis_freqs,
    free_field_transfer,
    mic_perturbation,
)
from attacks.pgd import PGDConfig, universal_pgd

N_WIN = 384  # a short window keeps the float64 reference cheap; the identity is size-free


def _model(seed=0):
    torch.manual_seed(seed)
    cfg = LocalizerConfig.small(window=N_WIN, nsub=24, width=32, layers=1, heads=2, ff=48)
    m = Localizer(cfg).double()
    bn = m.input_norm  # non-trivial running statistics: the standardization matters
    bn.running_mean.copy_(0.3 * torch.randn_like(bn.running_mean))
    bn.running_var.copy_(0.5 + torch.rand_like(bn.running_var))
    return m.eval()


def _data(N=6, seed=1):
    g = torch.Generator().manual_seed(seed)
    K = len(basis_freqs())
    clean = torch.randn(N, 8, N_WIN, generator=g, dtype=torch.float64)
    H = torch.complex(
        torch.randn(N, 8, K, generator=g, dtype=torch.float64),
        torch.randn(N, 8, K, generator=g, dtype=torch.float64),
    )
    yaw = 2 * np.pi * torch.rand(N, generator=g, dtype=torch.float64)
    return clean, H, yaw, K


@pytest.mark.parametrize("sincos", [False, True])
def test_front_end_equals_direct_forward_and_gradients(sincos):
    model = _model()
    clean, H, yaw, K = _data()
    freqs = basis_freqs()
    fe = SpectralFrontEnd(model, clean, freqs)
    g = torch.Generator().manual_seed(2)
    a = (0.3 * torch.randn(K, generator=g, dtype=torch.float64)).requires_grad_(True)
    b = (0.3 * torch.randn(K, generator=g, dtype=torch.float64)).requires_grad_(True)
    Hd = H.clone().requires_grad_(True)
    bb = b if sincos else None
    idx = torch.tensor([4, 0, 2])
    ref = model(clean[idx] + mic_perturbation(a, bb, Hd[idx], N_WIN, freqs=freqs), yaw[idx])
    got = fe.predict(idx, a, bb, Hd[idx], yaw[idx])
    assert torch.allclose(got, ref, rtol=0, atol=1e-11)
    w = torch.tensor([[0.7, -1.3], [0.2, 0.5], [-0.4, 1.1]], dtype=torch.float64)
    leaves = [a, Hd] + ([b] if sincos else [])
    g_ref = torch.autograd.grad((ref * w).sum(), leaves)
    g_got = torch.autograd.grad((got * w).sum(), leaves)
    for r, o in zip(g_ref, g_got):
        assert torch.allclose(o, r, rtol=1e-9, atol=1e-11)


def test_front_end_gradcheck():
    model = _model()
    clean, _, _, K = _data(N=2)
    fe = SpectralFrontEnd(model, clean, basis_freqs())
    g = torch.Generator().manual_seed(3)
    cr = torch.randn(2, 8, K, generator=g, dtype=torch.float64, requires_grad=True)
    ci = torch.randn(2, 8, K, generator=g, dtype=torch.float64, requires_grad=True)
    idx = torch.tensor([1, 0])
    assert torch.autograd.gradcheck(lambda x, y: fe.subsampled(idx, x, y), (cr, ci))


def test_front_end_refuses_what_it_cannot_reproduce():
    model = _model()
    clean, _, _, _ = _data()
    assert applicable(model, clean) is None
    assert "not (N, 8" in applicable(model, clean[..., :-1])
    model.train()
    assert "training mode" in applicable(model, clean)
    with pytest.raises(ValueError, match="does not apply: the localizer is in training"):
        SpectralFrontEnd(model, clean, basis_freqs())
    assert "not an attacks.localizer.Localizer" in applicable(lambda x, y: x, clean)


def _scale():
    return BudgetScale(amplitude=1.0, power=0.5, clean_peak=4.0, clean_power=1.0, clean_std=1.0)


@pytest.mark.parametrize("optimize", [False, True])
def test_pgd_same_iterates_on_both_paths(optimize):
    model = _model()
    clean, H, yaw, K = _data(N=10)
    truth = torch.rand(10, 2, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    rng = np.random.default_rng(5)
    mics = torch.tensor(
        np.concatenate([rng.uniform(0.5, 4.5, (10, 8, 2)), np.full((10, 8, 1), 1.5)], -1)
    )
    speaker = np.array([2.0, 2.5, 0.3])
    if optimize:

        def transfer(idx, pos):
            return free_field_transfer(pos, mics[idx])

        def sdf(pos):
            return (pos[:2] - 2.5).abs().max() - 2.4

    else:
        transfer, sdf = H, None
    runs = []
    for fast in (True, False):
        cfg = PGDConfig(beta=1.0, gamma=2.0, basis="sincos", iterations=4, patience=4,
                        batch_size=4, optimize_location=optimize, front_end=fast)  # fmt: skip
        runs.append(universal_pgd(model, clean, yaw, truth, transfer, _scale(), cfg, speaker,
                                  sdf=sdf))  # fmt: skip
    fast, direct = runs
    for hf, hd in zip(fast.history, direct.history):
        assert hf["objective"] == pytest.approx(hd["objective"], rel=1e-10, abs=1e-12)
        assert np.allclose(hf["speaker"], hd["speaker"], rtol=0, atol=1e-10)
    assert np.allclose(fast.a, direct.a, rtol=1e-9, atol=1e-12)
    assert np.allclose(fast.b, direct.b, rtol=1e-9, atol=1e-12)
    if optimize:  # the location moved: the position gradient reached it on both paths
        assert not np.allclose(fast.speaker, speaker)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_pgd_front_end_equals_direct():
    model = _model().to("cuda")
    clean, H, yaw, K = _data(N=10)
    truth = torch.rand(10, 2, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    runs = []
    for fast in (True, False):
        cfg = PGDConfig(beta=1.0, gamma=2.0, basis="sincos", iterations=3, patience=3,
                        batch_size=4, front_end=fast)  # fmt: skip
        runs.append(universal_pgd(model, clean, yaw, truth, H, _scale(), cfg,
                                  np.array([2.0, 2.5, 0.3]), device="cuda"))  # fmt: skip
    assert np.allclose(runs[0].a, runs[1].a, rtol=1e-9, atol=1e-12)
    assert np.allclose(runs[0].b, runs[1].b, rtol=1e-9, atol=1e-12)

"""acoustics.shoebox_torch: the torch image sum of a rectangular room equals the Warp ISM
(values and gradients in the source and mic positions, float64) and passes gradcheck."""

import numpy as np
import pytest
import torch

from acoustics import ism, shoebox_torch
from acoustics.rooms import load_room
from attacks.perturbation import basis_freqs


def _points(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.uniform(0.6, 4.4, (n, 2)), rng.uniform(0.4, 2.4, (n, 1))], -1)


@pytest.mark.parametrize("order", [0, 1, 3])
def test_torch_sum_equals_warp_values_and_gradients(order):
    room = load_room("room")
    freqs = basis_freqs()
    out = []
    for direct in (True, False):
        src = torch.tensor(_points(2, 1), requires_grad=True)
        mic = torch.tensor(_points(5, 2), requires_grad=True)
        H = ism.transfer_functions_torch(room, src, mic, freqs, order, direct_torch=direct)
        w = torch.complex(*torch.randn(2, *H.shape, dtype=torch.float64,
                                       generator=torch.Generator().manual_seed(3)))  # fmt: skip
        gs, gm = torch.autograd.grad((H * w).real.sum(), [src, mic])
        out.append((H.detach(), gs, gm))
    (h1, s1, m1), (h0, s0, m0) = out
    scale = h0.abs().max()
    # the Warp path's CPU forward is the NUFFT (accurate to NUFFT_TOL of max|H|); its
    # direct sum and its gradient kernel agree with the torch sum to rounding
    assert torch.allclose(h1, h0, rtol=0, atol=2 * ism.NUFFT_TOL * scale)
    ref = ism.transfer_functions(room, _points(2, 1), _points(5, 2), freqs, order, method="direct")
    assert np.allclose(h1.numpy(), ref, rtol=0, atol=1e-12 * float(scale))
    assert torch.allclose(s1, s0, rtol=1e-9, atol=1e-11 * s0.abs().max())
    assert torch.allclose(m1, m0, rtol=1e-9, atol=1e-11 * m0.abs().max())


def test_torch_sum_gradcheck_and_chunking(monkeypatch):
    room = load_room("room")
    freqs = np.array([100.0, 333.0, 1250.0])
    src = torch.tensor(_points(1, 4), requires_grad=True)
    mic = torch.tensor(_points(3, 5), requires_grad=True)

    def f(s, m):
        return shoebox_torch.transfer_torch(room, s, m, freqs, 2, 343.0)

    assert torch.autograd.gradcheck(f, (src, mic))
    whole = f(src, mic)
    monkeypatch.setattr(shoebox_torch, "CHUNK_TERMS", 1)  # one pair per chunk
    assert torch.equal(f(src, mic), whole)
    assert torch.autograd.gradcheck(f, (src, mic))


def test_positions_outside_the_room_are_refused():
    room = load_room("room")
    src = torch.tensor([[9.0, 1.0, 1.0]], dtype=torch.float64)
    with pytest.raises(ValueError, match="source .* is outside room 'room'"):
        ism.transfer_functions_torch(room, src, torch.tensor(_points(2)), [100.0], 1,
                                     direct_torch=True)  # fmt: skip


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_torch_sum_equals_cpu_warp():
    room = load_room("room")
    freqs = basis_freqs()
    out = []
    for dev, direct in (("cuda", None), ("cpu", False)):  # None on CUDA: the torch sum
        src = torch.tensor(_points(1, 1), device=dev, requires_grad=True)
        mic = torch.tensor(_points(64, 2), device=dev, requires_grad=True)
        H = ism.transfer_functions_torch(room, src, mic, freqs, 3, direct_torch=direct)
        gen = torch.Generator().manual_seed(3)
        w = torch.complex(*torch.randn(2, *H.shape, dtype=torch.float64, generator=gen)).to(dev)
        gs, gm = torch.autograd.grad((H * w).real.sum(), [src, mic])
        out.append([t.detach().cpu() for t in (H, gs, gm)])
    (h1, s1, m1), (h0, s0, m0) = out
    assert torch.allclose(h1, h0, rtol=0, atol=2 * ism.NUFFT_TOL * h0.abs().max())
    assert torch.allclose(s1, s0, rtol=1e-9, atol=1e-11 * s0.abs().max())
    assert torch.allclose(m1, m0, rtol=1e-9, atol=1e-11 * m0.abs().max())

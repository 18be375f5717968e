"""Shoebox-room transfer functions in torch, differentiable in the source and mic positions.

H(s, m, f) = Σ_i g_i e^{-i2πf d_i/c} / (4π d_i), d_i = |image_i(s) − m|, over the image
lattice of `acoustics.shoebox` (every image is valid for every mic in a rectangle, so the
sum is a dense (pairs × images) reduction). It is the same sum the Warp kernels of
`acoustics.ism` evaluate; this path runs where the tensors are (a GPU without host copies:
no image set is built on the CPU and uploaded per call), and its backward recomputes the
phasors chunk by chunk instead of storing the (pairs × images × bins) tensor:

    ∂L/∂d_i = Re Σ_f conj(Ḡ_f) · g_i e^{-ik_f d_i} (−1/d_i − i k_f) / (4π d_i),

with Ḡ = ∂L/∂Re H + i ∂L/∂Im H (torch's convention for complex outputs), k_f = 2πf/c; the
image positions are affine in the source (mirror or translate per axis), so autograd
carries ∂L/∂d to the positions. `acoustics.ism.transfer_functions_torch` takes this path
for rectangular rooms; tests/acoustics/test_shoebox_torch.py checks it against the Warp
path (values and gradients, float64) and by gradcheck.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from acoustics import shoebox

CHUNK_TERMS = 1 << 24
"""Pairs per chunk × images × bins held at once (~270 MB of complex128)."""


def image_positions(room, src: torch.Tensor, order: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Image positions (S, I, 3) of sources src (S, 3) [m] and their gains (I,), as tensors
    on src's device and dtype (differentiable in src)."""
    lat = shoebox.shoebox_lattice(room, int(order))  # small numpy tables (I ≤ 377 at order 6)
    dev, dt = src.device, src.dtype
    idx = torch.as_tensor(lat.index, device=dev)
    size = torch.as_tensor(lat.size, dtype=dt, device=dev)
    origin = torch.as_tensor(lat.origin, dtype=dt, device=dev)
    rel = (src.reshape(-1, 3) - origin)[:, None, :]
    odd = (idx % 2 != 0)[None]
    pos = torch.where(odd, (idx + 1) * size - rel, idx * size + rel) + origin
    return pos, torch.as_tensor(lat.gains, dtype=dt, device=dev)


class _ImageSum(torch.autograd.Function):
    """H (P, F) = Σ_i g_i e^{-i k_f d_pi} / (4π d_pi) for distances d (P, I), gains g (I,),
    wavenumbers k (F,); differentiable in d only."""

    @staticmethod
    def forward(ctx, d, g, k):
        ctx.save_for_backward(d, g, k)
        P, I = d.shape
        F = k.shape[0]
        step = max(1, CHUNK_TERMS // max(I * F, 1))
        cdt = torch.complex128 if d.dtype == torch.float64 else torch.complex64
        out = torch.empty(P, F, dtype=cdt, device=d.device)
        for lo in range(0, P, step):
            dd = d[lo : lo + step]
            amp = g / (4.0 * math.pi * dd)  # (p, I)
            out[lo : lo + step] = torch.polar(amp[..., None], -dd[..., None] * k).sum(dim=1)
        return out

    @staticmethod
    def backward(ctx, grad):
        d, g, k = ctx.saved_tensors
        return image_sum_grad(d, g, k, grad), None, None


def image_sum_grad(d: torch.Tensor, g: torch.Tensor, k: torch.Tensor, grad: torch.Tensor):
    """∂L/∂d (P, I) of H (P, F) = Σ_i g_i e^{-i k_f d_pi}/(4π d_pi) for the upstream gradient
    `grad` (P, F) (torch's convention for complex outputs; see the module docstring),
    recomputing the phasors chunk by chunk. Also the backward of the gridded sum
    (`acoustics.grid_ism.transfer_bins_torch`)."""
    P, I = d.shape
    F = k.shape[0]
    step = max(1, CHUNK_TERMS // max(I * F, 1))
    gd = torch.empty_like(d)
    for lo in range(0, P, step):
        dd = d[lo : lo + step]
        amp = g / (4.0 * math.pi * dd)
        ph = torch.polar(amp[..., None], -dd[..., None] * k)  # a·e^{-ikd}
        deriv = ph * torch.complex(-1.0 / dd[..., None].expand_as(ph.real), -k.expand_as(ph.real))
        gd[lo : lo + step] = (grad[lo : lo + step, None, :].conj() * deriv).real.sum(dim=-1)
    return gd


def transfer_torch(
    room, src: torch.Tensor, mic: torch.Tensor, freqs, order: int, c: float
) -> torch.Tensor:
    """H (S, M, F) complex [1/m] for src (S, 3), mic (M, 3) tensors [m] of a rectangular
    room at freqs (F,) [Hz], differentiable in src and mic (positions are not checked
    here: `acoustics.ism.transfer_functions_torch` does)."""
    pos, g = image_positions(room, src, order)  # (S, I, 3)
    S, M = pos.shape[0], mic.shape[0]
    d = torch.linalg.vector_norm(mic.reshape(1, M, 1, 3) - pos[:, None], dim=-1)  # (S, M, I)
    k = torch.as_tensor(2.0 * np.pi * np.asarray(freqs, dtype=np.float64) / c,
                        dtype=src.dtype, device=src.device)  # fmt: skip
    H = _ImageSum.apply(d.reshape(S * M, -1), g, k.reshape(-1))
    return H.reshape(S, M, -1)

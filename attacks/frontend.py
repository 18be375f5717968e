"""The localizer's input stage in the attack's basis: an exact fast path of universal PGD.

The localizer (`attacks.localizer.Localizer`) starts with three steps that are affine in its
input once the window's RMS is known: the window is divided by its RMS s, standardized per
feature by the input BatchNorm (in eval mode an affine map, x ↦ (x − μ)·g with
g = 1/sqrt(var + eps)), and subsampled by a linear map W (nsub × n) per microphone. In the
attack the input is clean + σ with σ_m(t) = Σ_k q_mk φ_k(t), φ = [sin 2πf_k t; cos 2πf_k t]
(2K basis signals, `attacks.perturbation`), so the subsampled channel of mic m is

    y_m = (W(g_m ⊙ c_m) + Σ_k q_mk W(g_m ⊙ φ_k)) / s − W(g_m ⊙ μ_m),
    s² = (‖c‖² + 2 Σ_mk q_mk ⟨c_m, φ_k⟩ + Σ_m q_mᵀ Φ q_m) / (M n) + eps,   Φ = ⟨φ_k, φ_l⟩,

where W(g ⊙ c), ⟨c, φ⟩ and ‖c‖² depend only on the clean windows and W(g_m ⊙ φ_k), Φ only
on the model and the basis. `SpectralFrontEnd` computes those once per attack; each PGD
batch then costs M·2K·nsub multiply-adds per sample for the input stage instead of
M·n·nsub (n = 12 288 samples against 2K = 166 coefficients: 74× fewer), and no
(b, M, n) tensor is built, added, normalized or back-propagated through. The rest of the
forward (`Localizer.from_subsampled`) is unchanged.

The identity is exact in real arithmetic; in float32 the two paths differ by rounding only
(tests/attacks/test_frontend.py checks outputs (1e-11) and gradients (1e-9) against the
direct forward in float64, and the PGD iterates of both paths). It holds when the localizer
sees clean + σ: `universal_pgd` uses it when no defense transforms the input, there is no
additive noise, the model is a `Localizer` in eval mode with running statistics, and the
window is the model's (`applicable` says which of these fails); otherwise it runs the
direct forward. `PGDConfig.front_end=False` forces the direct path.
"""

from __future__ import annotations

import torch

from attacks.localizer import NORM_EPS, Localizer
from attacks.perturbation import _basis_matrices, perturbation_coefficients
from attacks.precision import precision_context
from dronesim.constants import FS


def applicable(model, clean: torch.Tensor) -> str | None:
    """None when `SpectralFrontEnd(model, clean, ...)` is exact, else why not (a sentence)."""
    base = getattr(model, "wrapped", model)  # attacks.precision.with_precision's wrapper
    if not isinstance(base, Localizer):
        return f"the model is a {type(base).__name__}, not an attacks.localizer.Localizer"
    if base.training:
        return "the localizer is in training mode (its input norm uses batch statistics)"
    bn = base.input_norm
    if bn.running_mean is None or bn.running_var is None:
        return "the localizer's input norm keeps no running statistics"
    if clean.ndim != 3 or clean.shape[1:] != (base.cfg.nmic, base.cfg.window):
        return f"clean windows {tuple(clean.shape)} are not (N, {base.cfg.nmic}, {base.cfg.window})"
    return None


class SpectralFrontEnd:
    """The subsampled channels of `model` for clean[idx] + σ(q), σ in the sin/cos basis.

    model: a `Localizer` in eval mode; clean (N, M, n) windows (any device: moved in chunks
    of `chunk`); freqs: the basis frequencies [Hz] (K,); device: where the precomputed
    tensors live (N·M·(nsub + 2K) + M·2K·nsub values in clean's dtype).
    """

    def __init__(self, model, clean: torch.Tensor, freqs, device="cpu", fs: float = FS,
                 chunk: int = 256):  # fmt: skip
        why = applicable(model, clean)
        if why is not None:
            raise ValueError(f"the spectral front end does not apply: {why}")
        self.model = getattr(model, "wrapped", model)
        N, M, n = clean.shape
        self.M, self.n = M, n
        dtype = clean.dtype
        bn = self.model.input_norm
        with torch.no_grad():
            W = self.model.subsample.weight.detach().to(device, torch.float64)  # (nsub, n)
            mu = bn.running_mean.detach().to(device, torch.float64).reshape(M, n)
            var = bn.running_var.detach().to(device, torch.float64).reshape(M, n)
            g = 1.0 / torch.sqrt(var + bn.eps)
            sin, cos = _basis_matrices(freqs, n, fs, 0, torch.float64, device)
            phi = torch.cat([sin, cos])  # (2K, n)
            # model-and-basis terms, computed in float64 once and stored in clean's dtype
            self.B = torch.stack([(phi * g[m]) @ W.T for m in range(M)]).to(dtype)  # (M,2K,nsub)
            self.Wmu = ((mu * g) @ W.T).to(dtype)  # (M, nsub)
            self.G = (phi @ phi.T).to(dtype)  # (2K, 2K)
            Wd, gd, phid = W.to(dtype), g.to(dtype), phi.to(dtype)
            Wc, Pc, Ec = [], [], []
            for lo in range(0, N, chunk):
                c = clean[lo : lo + chunk].to(device)
                Wc.append((c * gd) @ Wd.T)  # (b, M, nsub): the direct path's product
                Pc.append(c @ phid.T)  # (b, M, 2K)
                Ec.append(c.double().pow(2).sum(dim=(1, 2)).to(dtype))
            self.Wc, self.Pc, self.Ec = torch.cat(Wc), torch.cat(Pc), torch.cat(Ec)

    def subsampled(self, idx: torch.Tensor, cr: torch.Tensor, ci: torch.Tensor) -> torch.Tensor:
        """Channels (b, M, nsub) for clean[idx] + (cr·sin + ci·cos); cr, ci (b, M, K),
        differentiable in them."""
        q = torch.cat([cr, ci], dim=-1)  # (b, M, 2K)
        dev = self.Wc.device
        idx = idx.to(dev)
        energy = (
            self.Ec[idx]
            + 2.0 * (q * self.Pc[idx]).sum(dim=(1, 2))
            + torch.einsum("bmk,kl,bml->b", q, self.G, q)
        )
        s = torch.sqrt(energy / (self.M * self.n) + NORM_EPS)
        y = self.Wc[idx] + torch.einsum("bmk,mkj->bmj", q, self.B)
        return y / s[:, None, None] - self.Wmu

    def predict(self, idx, a, b, H, yaw, precision: str = "fp32", device="cpu"):
        """Localizer output (b, 2) float32 for clean[idx] + σ(a, b, H): a, b (K,) basis
        amplitudes (b None for 'sine'), H (b, M, K) the speaker→mic transfer; the
        transformer runs at `precision` (attacks.precision), the input stage in clean's dtype."""
        cr, ci = perturbation_coefficients(a, b, H)
        x = self.subsampled(idx, cr, ci)
        with precision_context(precision, device):
            out = self.model.from_subsampled(x, yaw)
        return out.float() if precision != "fp32" else out

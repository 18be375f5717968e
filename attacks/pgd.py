"""Universal PGD attack on a localizer (paper §3.3, eq. 2), numerical core on plain tensors.

One universal speaker signal (basis amplitudes, optionally its position) is optimized over
the whole test split. Each PGD iteration is one pass over the split in batches: the
attack term is a mean over samples, so its gradient is the sum of the per-batch gradients
(accumulated, then one step). The objective minimized is

    J = ∓ MSE(F(clean + σ_p + noise), ref) + λ_amp·max(0, ‖s_p‖∞/A − β)
        + λ_pow·max(0, mean s_p²/G − γ) + λ_sdf·max(0, sdf(x_p) + margin)

with ref = truth and the minus sign (untargeted: maximize the error) or ref = target and
the plus sign (targeted). A and G are the β, γ units of `perturbation.budget_scale`, so
the penalties read in units of β and γ and λ = 1 (the paper's setting) is balanced.

Step rule: Adam (default) on the amplitudes in units of A. The loss is a sum of hinge
penalties and a data term whose gradient scale varies by orders of magnitude across the
83 harmonics (the room's transfer and the localizer weigh bands very differently); Adam's
per-coordinate normalization acts like the signed gradient of L∞-PGD but keeps the
hinge penalties' pull smooth, so the iterate settles on the budget instead of chattering
across it. `step="sign"` gives the classic signed-gradient PGD step for comparison.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from attacks import frontend
from attacks.perturbation import (
    BASES,
    BudgetScale,
    basis_freqs,
    mic_perturbation,
    peak_and_power,
)
from attacks.precision import check_precision, with_precision
from dronesim.constants import FS, P

SPEAKER_HEIGHT = 0.3
"""Fixed speaker height [m]: near the floor, 1.2 m below the flight height, so no pose puts
it inside the microphone ring's plane (where the 1/d term of a nearby mic would dominate)."""
SDF_MARGIN = 0.05
"""Keep the optimized speaker this far [m] inside the walls: the penalty starts before the
wall so the image-source model (valid for sources inside) is never queried outside."""

Model = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""A localizer: (mic windows (b, M, n), yaw (b,)) -> positions (b, 2) scaled to [0, 1]."""
Defense = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""(clean windows (b, M, n), perturbations (nslot, b, M, n)) -> what the localizer sees."""


@dataclass(frozen=True)
class PGDConfig:
    """Universal PGD settings; defaults are the paper's (§4.1, appendix)."""

    beta: float
    """beta: amplitude bound in units of BudgetScale.amplitude."""
    gamma: float
    """gamma: power bound in units of BudgetScale.power."""
    basis: str = "sine"
    """basis: 'sine' (amplitudes) or 'sincos' (amplitude and phase per harmonic)."""
    target: tuple[float, float] | None = None
    """target: targeted attack's goal (x, y) scaled to [0, 1]; None for untargeted."""
    iterations: int = 100
    """iterations: PGD iterations (full passes over the split)."""
    patience: int = 5
    """patience: stop after this many iterations without improving the objective."""
    step: str = "adam"
    """step: 'adam' or 'sign' (signed gradient)."""
    lr: float = 0.02
    """lr: amplitude step per harmonic, as a fraction of the bound β (in units of
    BudgetScale.amplitude it is lr·β), so a small budget is explored with small steps."""
    lr_location: float = 0.05
    """lr_location: speaker position step [m] (with optimize_location)."""
    lam_amp: float = 1.0
    """lam_amp: weight of the amplitude penalty."""
    lam_pow: float = 1.0
    """lam_pow: weight of the power penalty."""
    lam_sdf: float = 1.0
    """lam_sdf: weight of the SDF penalty [1/m]."""
    noise: float = 0.0
    """noise: white-noise σ relative to the clean signal's std (paper Table 2)."""
    batch_size: int = 64
    """batch_size: samples per forward/backward pass."""
    seed: int = 0
    """seed: seeds the initial amplitudes and the noise."""
    optimize_location: bool = False
    """optimize_location: also optimize the speaker's (x, y) (height fixed)."""
    nslot: int = 1
    """nslot: independent perturbations per defense recording slot (EOT attacker), else 1."""
    precision: str = "fp32"
    """precision: of the localizer's forward/backward in PGD: fp32, tf32 or bf16
    (`attacks.precision`; the perturbation stays float32, the evaluation is float32)."""
    front_end: bool = True
    """front_end: use the exact spectral input stage (`attacks.frontend`) where it applies
    (no defense, no noise, a `Localizer` in eval mode); False: always the direct forward."""

    def __post_init__(self):
        if self.basis not in BASES:
            raise ValueError(f"basis must be one of {BASES}, got {self.basis!r}")
        if self.step not in ("adam", "sign"):
            raise ValueError(f"step must be 'adam' or 'sign', got {self.step!r}")
        if not (self.beta > 0 and self.gamma > 0):
            raise ValueError(f"beta and gamma must be > 0, got {self.beta}, {self.gamma}")
        if self.iterations < 1 or self.patience < 1 or self.batch_size < 1 or self.nslot < 1:
            raise ValueError("iterations, patience, batch_size and nslot must be >= 1")
        if self.noise < 0:
            raise ValueError(f"noise must be >= 0, got {self.noise}")
        if self.target is not None and len(self.target) != 2:
            raise ValueError(f"target must be (x, y), got {self.target}")
        check_precision(self.precision)


@dataclass
class AttackResult:
    """What universal PGD found (best iterate by objective) and how it did."""

    a: np.ndarray
    """a: sine amplitudes [Pa at 1 m] (nslot, K)."""
    b: np.ndarray | None
    """b: cosine amplitudes [Pa at 1 m] (nslot, K) for 'sincos', else None."""
    speaker: np.ndarray
    """speaker: speaker position [m] (3,)."""
    history: list[dict] = field(default_factory=list)
    """history: per iteration: objective, mse, peak/β-unit, power/γ-unit, speaker."""
    iterations_run: int = 0
    """iterations_run: iterations performed before stopping."""

    def to_dict(self) -> dict:
        d = asdict(self)
        d["a"] = self.a.tolist()
        d["b"] = None if self.b is None else self.b.tolist()
        d["speaker"] = self.speaker.tolist()
        return d


INIT_BUDGET_FRACTION = 0.1
"""The PGD start uses this fraction of the amplitude bound β and of the power bound γ."""


def rms_error(pred: torch.Tensor, ref: torch.Tensor) -> float:
    """RMS error in scaled units: sqrt of the MSE over samples and both coordinates (the
    square root of the localizer's training loss)."""
    return float(torch.sqrt(((pred - ref) ** 2).mean()))


def _noise(shape, sigma_abs: float, gen: torch.Generator, dtype, device):
    """White noise of std sigma_abs, drawn from `gen` (a CPU generator: float64 there, the
    reference) or, when `gen` lives on a CUDA device, there in `dtype` (a study's 12 575
    windows take 0.4 G normal draws per iteration, seconds on the host: the noise cells of
    the fifteenth session's study did not finish in 119 s)."""
    if sigma_abs == 0:
        return None
    if gen.device.type != "cpu":
        return sigma_abs * torch.randn(shape, generator=gen, dtype=dtype, device=gen.device)
    return (sigma_abs * torch.randn(shape, generator=gen, dtype=torch.float64)).to(dtype).to(device)


def _generator(seed: int, device) -> torch.Generator:
    """The noise generator: on the CUDA device the work runs on, else the CPU's."""
    dev = torch.device(device)
    gen = torch.Generator(device=dev) if dev.type == "cuda" else torch.Generator()
    return gen.manual_seed(seed)


def perturbations(
    a: torch.Tensor, b: torch.Tensor | None, H: torch.Tensor, n: int, freqs=None, fs=FS
) -> torch.Tensor:
    """σ for every slot: a, b (nslot, K), H (B, M, K) -> (nslot, B, M, n)."""
    return torch.stack(
        [
            mic_perturbation(a[s], None if b is None else b[s], H, n, freqs=freqs, fs=fs)
            for s in range(a.shape[0])
        ]
    )


def penalty(
    a: torch.Tensor,
    b: torch.Tensor | None,
    scale: BudgetScale,
    cfg: PGDConfig,
    sdf_value: torch.Tensor | None = None,
    freqs=None,
    fs=FS,
):
    """Soft constraint loss L_q (paper eq. 2) and the budget use (peak/A, power/G) per slot."""
    peak, power = peak_and_power(a, b, freqs=freqs, fs=fs)
    amp_u, pow_u = peak / scale.amplitude, power / scale.power
    pen = cfg.lam_amp * torch.relu(amp_u - cfg.beta).sum()
    pen = pen + cfg.lam_pow * torch.relu(pow_u - cfg.gamma).sum()
    if sdf_value is not None:
        pen = pen + cfg.lam_sdf * torch.relu(sdf_value + SDF_MARGIN)
    return pen, amp_u, pow_u


def attack_term(
    model: Model,
    clean: torch.Tensor,
    yaw: torch.Tensor,
    ref: torch.Tensor,
    sigma: torch.Tensor,
    defense: Defense | None = None,
    noise: torch.Tensor | None = None,
) -> torch.Tensor:
    """Sum over the batch of the squared error (both coordinates) of F(input) against ref.

    sigma (nslot, b, M, n). Without a defense the localizer sees clean + σ (slot 0); with
    one it sees defense(clean, σ). Noise (b, M, n) is added to what the microphones hear.
    """
    x = clean + sigma[0] if defense is None else defense(clean, sigma)
    if noise is not None:
        x = x + noise
    pred = model(x, yaw)
    return ((pred - ref) ** 2).sum()


def attack_loss(
    model: Model,
    clean: torch.Tensor,
    yaw: torch.Tensor,
    ref: torch.Tensor,
    a: torch.Tensor,
    b: torch.Tensor | None,
    H: torch.Tensor,
    scale: BudgetScale,
    cfg: PGDConfig,
    sdf_value: torch.Tensor | None = None,
    defense: Defense | None = None,
    freqs=None,
) -> torch.Tensor:
    """The full objective J on one batch taken as the whole split (for gradient checks):
    ∓ MSE + L_q. a, b (nslot, K) [Pa at 1 m]; H (b, M, K)."""
    sigma = perturbations(a, b, H, clean.shape[-1], freqs=freqs)
    mse = attack_term(model, clean, yaw, ref, sigma, defense) / (2 * clean.shape[0])
    sign = -1.0 if cfg.target is None else 1.0
    return sign * mse + penalty(a, b, scale, cfg, sdf_value, freqs=freqs)[0]


def default_speaker(room_center_xy, height: float = SPEAKER_HEIGHT) -> np.ndarray:
    """Fixed speaker position [m] (3,): the room centre at SPEAKER_HEIGHT."""
    x, y = room_center_xy
    return np.array([float(x), float(y), float(height)])


def universal_pgd(
    model: Model,
    clean: torch.Tensor,
    yaw: torch.Tensor,
    truth: torch.Tensor,
    transfer: torch.Tensor | Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    scale: BudgetScale,
    cfg: PGDConfig,
    speaker: np.ndarray,
    sdf: Callable[[torch.Tensor], torch.Tensor] | None = None,
    defense: Defense | None = None,
    device: str = "cpu",
    log: Callable[[dict], None] | None = None,
    *,
    data_gradient: Callable[..., float] | None = None,
    n_total: int | None = None,
    init: tuple | None = None,
) -> AttackResult:
    """Universal PGD over the split (paper eq. 2). Returns the best iterate.

    model: localizer callable; clean (N, M, n) clean windows [Pa]; yaw (N,) [rad];
    truth (N, 2) scaled positions; transfer: fixed H_p (N, M, K) complex, or a callable
    (indices (b,), speaker (3,)) -> (b, M, K) differentiable in the speaker position (needed
    with optimize_location); scale: β, γ units; speaker: initial/fixed position (3,) [m];
    sdf: room SDF of a (3,) tensor (negative inside), required with optimize_location;
    defense: what the drone does before localizing (attackers that know the defense).

    data_gradient(u, v, xy, z, A, ref, sign, sigma_noise, iteration) -> Σ_n term_n, with
    n_total the size of the whole split, replaces the local pass over `clean`: it must set
    the leaves' .grad to d/d(·) of sign·Σ_n term_n / (2 n_total) over the whole split (the
    data-parallel attack passes one all-reduce here; `attacks.distributed`). The penalty,
    step rule and early stopping are the same either way.

    init: (a, b) amplitudes [Pa] (nslot, K) (b None for 'sine') to start from instead of the
    seeded random start, e.g. the solution of a smaller budget (feasible here, so the best
    iterate is at least as good: a budget sweep stays monotone).
    """
    N, M, n = clean.shape
    N_split = N if n_total is None else int(n_total)
    raw_model = model
    model = with_precision(model, cfg.precision, device)
    if yaw.shape != (N,) or truth.shape != (N, 2):
        raise ValueError(f"yaw {tuple(yaw.shape)} / truth {tuple(truth.shape)} do not match N={N}")
    if cfg.optimize_location and (callable(transfer) is False or sdf is None):
        raise ValueError("optimize_location needs a transfer callable and the room's sdf")
    if not callable(transfer) and transfer.shape[:2] != (N, M):
        raise ValueError(f"transfer {tuple(transfer.shape)} does not match clean {(N, M)}")
    freqs = basis_freqs()
    K = len(freqs)
    dtype = clean.dtype
    gen = torch.Generator().manual_seed(cfg.seed)
    # Start small and random (a zero start has a zero phase gradient in 'sincos').
    u = (0.01 * torch.randn(cfg.nslot, K, generator=gen, dtype=torch.float64)).to(dtype)
    u = u.to(device).requires_grad_(True)
    v = None
    if cfg.basis == "sincos":
        v = (0.01 * torch.randn(cfg.nslot, K, generator=gen, dtype=torch.float64)).to(dtype)
        v = v.to(device).requires_grad_(True)
    if init is not None:
        a0, b0 = init
        A0 = scale.amplitude
        a0 = torch.as_tensor(np.asarray(a0, dtype=np.float64)).reshape(cfg.nslot, K) / A0
        u = a0.to(dtype).to(device).requires_grad_(True)
        if v is not None and b0 is not None:
            b0 = torch.as_tensor(np.asarray(b0, dtype=np.float64)).reshape(cfg.nslot, K) / A0
            v = b0.to(dtype).to(device).requires_grad_(True)
    with torch.no_grad():
        # Scale the random start to INIT_BUDGET_FRACTION of the budget: a fixed-size start
        # (peak ≈ 0.18 β-units for 83 harmonics) sits 18x over β = 0.01, and the soft penalty
        # then pulls from outside the budget instead of the attack growing into it.
        A0 = scale.amplitude
        peak0, power0 = peak_and_power(
            u.double() * A0, None if v is None else v.double() * A0, freqs=freqs
        )
        amp_u, pow_u = peak0.max() / A0, power0.max() / scale.power
        shrink = min(
            INIT_BUDGET_FRACTION * cfg.beta / float(amp_u),
            math.sqrt(INIT_BUDGET_FRACTION * cfg.gamma / float(pow_u)),
        )
        if init is not None:
            shrink = 1.0
        for p in (u, v):
            if p is not None:
                p.mul_(shrink)
    xy = torch.tensor(speaker[:2], dtype=dtype, device=device, requires_grad=cfg.optimize_location)
    z = torch.tensor(speaker[2:3], dtype=dtype, device=device)
    params = [p for p in (u, v) if p is not None]
    opt = None
    if cfg.step == "adam":
        groups = [{"params": params, "lr": cfg.lr * cfg.beta}]
        if cfg.optimize_location:
            groups.append({"params": [xy], "lr": cfg.lr_location})
        opt = torch.optim.Adam(groups)
    ref_all = truth if cfg.target is None else torch.tensor(cfg.target, dtype=dtype).expand(N, 2)
    sign = -1.0 if cfg.target is None else 1.0
    sigma_noise = cfg.noise * scale.clean_std
    A = scale.amplitude
    fixed_H = None if callable(transfer) else transfer
    fe = None
    if cfg.front_end and defense is None and sigma_noise == 0 and data_gradient is None:
        if frontend.applicable(raw_model, clean) is None:
            fe = frontend.SpectralFrontEnd(raw_model, clean, freqs, device=device)

    best = (-math.inf, None)
    since_best = 0
    history = []
    it = 0
    for it in range(1, cfg.iterations + 1):
        noise_gen = _generator(cfg.seed + 7919 * it, device)
        for p in params + [xy]:
            p.grad = None
        total = 0.0
        if data_gradient is not None:
            total = float(data_gradient(u, v, xy, z, A, ref_all, sign, sigma_noise, it))
        for lo in range(0, N if data_gradient is None else 0, cfg.batch_size):
            idx = torch.arange(lo, min(lo + cfg.batch_size, N))
            # Rebuilt per batch so each backward frees its own graph.
            a, b, pos = u * A, None if v is None else v * A, torch.cat([xy, z])
            Hb = fixed_H[idx].to(device) if fixed_H is not None else transfer(idx, pos)
            if fe is not None:  # the localizer hears clean + σ of slot 0 (attack_term)
                b0 = None if b is None else b[0]
                pred = fe.predict(idx, a[0], b0, Hb, yaw[idx].to(device), cfg.precision, device)
                term = ((pred - ref_all[idx].to(device)) ** 2).sum()
            else:
                sig = perturbations(a, b, Hb, n, freqs=freqs)
                nz = _noise((len(idx), M, n), sigma_noise, noise_gen, dtype, device)
                term = attack_term(
                    model,
                    clean[idx].to(device),
                    yaw[idx].to(device),
                    ref_all[idx].to(device),
                    sig,
                    defense,
                    nz,
                )
            (sign * term / (2 * N_split)).backward()
            total += float(term.detach())
        a, b, pos = u * A, None if v is None else v * A, torch.cat([xy, z])
        mse = total / (2 * N_split)
        sdf_val = sdf(pos) if cfg.optimize_location else None
        pen, amp_u, pow_u = penalty(a, b, scale, cfg, sdf_val, freqs=freqs)
        pen.backward()
        objective = -(sign * mse + float(pen.detach()))  # larger is better for the attacker
        rec = {
            "iteration": it,
            "objective": objective,
            "mse": mse,
            "peak_beta_units": amp_u.detach().cpu().tolist(),
            "power_gamma_units": pow_u.detach().cpu().tolist(),
            "speaker": pos.detach().cpu().tolist(),
        }
        history.append(rec)
        if log is not None:
            log(rec)
        if objective > best[0]:
            snap = (
                u.detach().clone() * A,
                None if v is None else v.detach().clone() * A,
                pos.detach().clone(),
            )
            best = (objective, snap)
            since_best = 0
        else:
            since_best += 1
            if since_best >= cfg.patience:
                break
        with torch.no_grad():
            if opt is not None:
                opt.step()
            else:
                for p in params:
                    p -= cfg.lr * cfg.beta * torch.sign(p.grad)
                if cfg.optimize_location and xy.grad is not None:
                    xy -= cfg.lr_location * torch.sign(xy.grad)
    a_best, b_best, pos_best = best[1]
    return AttackResult(
        a=a_best.cpu().numpy().astype(np.float64),
        b=None if b_best is None else b_best.cpu().numpy().astype(np.float64),
        speaker=pos_best.cpu().numpy().astype(np.float64),
        history=history,
        iterations_run=it,
    )


@torch.no_grad()
def evaluate(
    model: Model,
    clean: torch.Tensor,
    yaw: torch.Tensor,
    truth: torch.Tensor,
    H: torch.Tensor,
    a: torch.Tensor,
    b: torch.Tensor | None,
    scale: BudgetScale,
    noise: float = 0.0,
    target=None,
    defense: Defense | None = None,
    batch_size: int = 64,
    seed: int = 0,
    device: str = "cpu",
) -> dict:
    """Clean, attacked (and defended, when given) errors of a found perturbation.

    H (N, M, K) at the final speaker position; a, b (nslot, K) [Pa at 1 m]. Returns RMS
    values (scaled units) and per-sample errors ‖pred − truth‖ (N,) for heatmaps.
    """
    N, M, n = clean.shape
    gen = _generator(seed + 104729, device)
    preds = {"clean": [], "attacked": [], "defended": []}
    for lo in range(0, N, batch_size):
        idx = torch.arange(lo, min(lo + batch_size, N))
        c, y = clean[idx].to(device), yaw[idx].to(device)
        nz = _noise((len(idx), M, n), noise * scale.clean_std, gen, clean.dtype, device)
        nz = 0.0 if nz is None else nz
        sig = perturbations(a.to(device), None if b is None else b.to(device), H[idx].to(device), n)
        preds["clean"].append(model(c + nz, y).cpu())
        preds["attacked"].append(model(c + sig[0] + nz, y).cpu())
        if defense is not None:
            preds["defended"].append(model(defense(c, sig) + nz, y).cpu())
    out = {}
    peak, power = peak_and_power(a, b)
    out["peak_beta_units"] = (peak / scale.amplitude).tolist()
    out["power_gamma_units"] = (power / scale.power).tolist()
    truth = truth.detach().cpu()  # predictions are gathered on the CPU
    for k, v in preds.items():
        if not v:
            continue
        pr = torch.cat(v)
        out[f"{k}_rms"] = rms_error(pr, truth)
        out[f"{k}_err"] = torch.linalg.norm(pr - truth, dim=1).numpy()
        if target is not None:
            tgt = torch.tensor(target, dtype=pr.dtype).expand_as(pr)
            out[f"{k}_target_rms"] = rms_error(pr, tgt)
        out[f"{k}_pred"] = pr.numpy()
    return out


def transfer_on_grid(transfer_fn, N: int, pos: torch.Tensor, batch_size: int = 256):
    """Evaluate a transfer callable for all N samples at a fixed position (no grad)."""
    with torch.no_grad():
        return torch.cat(
            [
                transfer_fn(torch.arange(lo, min(lo + batch_size, N)), pos)
                for lo in range(0, N, batch_size)
            ]
        )


__all__ = [
    "P",
    "PGDConfig",
    "AttackResult",
    "SPEAKER_HEIGHT",
    "SDF_MARGIN",
    "attack_loss",
    "attack_term",
    "default_speaker",
    "evaluate",
    "penalty",
    "perturbations",
    "rms_error",
    "transfer_on_grid",
    "universal_pgd",
]

"""Universal PGD over a split sharded across ranks: the budget scale and the attack gradient
from per-rank sums, one all-reduce per iteration (`attacks.distributed`'s docstring)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch

from attacks.distributed.core import (
    DistContext,
    _comm_device,
    all_reduce_flat,
    all_reduce_sum,
    check_same_on_all_ranks,
    shard_range,
)
from attacks.perturbation import BudgetScale, basis_freqs
from attacks.perturbation import budget_scale as _budget_scale_one
from attacks.pgd import (
    AttackResult,
    Defense,
    Model,
    PGDConfig,
    _noise,
    attack_term,
    perturbations,
    universal_pgd,
)
from attacks.precision import with_precision

NOISE_BATCH_STRIDE = 104723
"""Seed stride between global batches for the PGD noise: the noise of batch k at iteration
`it` is seeded with seed + 7919·it + NOISE_BATCH_STRIDE·(k + 1), so it depends on the global
batch, not on which rank holds it (pgd.universal_pgd draws it sequentially instead)."""


def distributed_budget_scale(ctx: DistContext, clean_shard: torch.Tensor, n_total: int):
    """`perturbation.budget_scale` of the whole split from each rank's shard (N_r, M, n):
    the per-window peaks, the sum of squares and the sum are all-reduced; the std is the
    unbiased std over all samples (two passes: mean first, then squared deviations)."""
    if not ctx.distributed:
        return _budget_scale_one(clean_shard)
    x = clean_shard.detach().to(torch.float64)
    count = x.numel()
    s = torch.tensor(
        [
            float(x.abs().amax(dim=(1, 2)).sum()) if x.shape[0] else 0.0,
            float((x * x).sum()),
            float(x.sum()),
            float(count),
            float(x.shape[0]),
        ],
        dtype=torch.float64,
        device=_comm_device(ctx),
    )
    all_reduce_sum(ctx, s)
    peak_sum, sq_sum, tot, cnt, nwin = s.tolist()
    if int(nwin) != n_total:
        raise ValueError(f"shards hold {int(nwin)} windows, expected {n_total}")
    mean = tot / cnt
    dev = torch.tensor([float(((x - mean) ** 2).sum())], dtype=torch.float64, device=s.device)
    all_reduce_sum(ctx, dev)
    peak, power = peak_sum / nwin, sq_sum / cnt
    if not peak > 0:
        raise ValueError("clean windows are silent; cannot scale β and γ")
    from attacks.perturbation import BETA_TOP_FRACTION, GAMMA_TOP, GAMMA_TOP_FRACTION

    return BudgetScale(
        amplitude=BETA_TOP_FRACTION * peak,
        power=GAMMA_TOP_FRACTION * power / GAMMA_TOP,
        clean_peak=peak,
        clean_power=power,
        clean_std=math.sqrt(float(dev[0]) / (cnt - 1)),
    )


def shard_attack_gradient(
    ctx: DistContext,
    model: Model,
    clean: torch.Tensor,
    yaw: torch.Tensor,
    ref: torch.Tensor,
    transfer: torch.Tensor | Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    u: torch.Tensor,
    v: torch.Tensor | None,
    xy: torch.Tensor,
    z: torch.Tensor,
    A: float,
    *,
    n_total: int,
    offset: int,
    batch_size: int,
    sign: float,
    sigma_noise: float = 0.0,
    seed: int = 0,
    iteration: int = 0,
    defense: Defense | None = None,
) -> float:
    """The attack term's gradient over the WHOLE split from this rank's shard: sets u.grad,
    v.grad (and xy.grad when xy requires grad) to d/d(·) of sign·Σ_n term_n / (2 N) summed
    over all ranks, with one all-reduce, and returns Σ_n term_n (the summed squared error).

    u, v: amplitudes in units of A (nslot, K); xy (2,), z (1,) the speaker [m]; clean (N_r,
    M, n), yaw, ref the shard starting at global sample `offset`; transfer: the shard's H_p
    (N_r, M, K) or a callable (global indices, speaker (3,)) -> (b, M, K). The shard is
    processed in the global batches of `batch_size` it holds (each backward frees its graph,
    as pgd.universal_pgd does); noise per global batch (NOISE_BATCH_STRIDE)."""
    Nr, M, n = clean.shape
    device = u.device
    freqs = basis_freqs()
    dtype = clean.dtype
    leaves = [u, v, xy]
    for p in leaves:
        if p is not None:
            p.grad = None
    total = torch.zeros((), dtype=torch.float64)
    for lo in range(offset, offset + Nr, batch_size):
        k, blo, bhi = lo // batch_size, lo - offset, min(lo + batch_size, offset + Nr) - offset
        idx = torch.arange(blo, bhi)
        a, b, pos = u * A, None if v is None else v * A, torch.cat([xy, z])
        Hb = transfer(idx + offset, pos) if callable(transfer) else transfer[idx].to(device)
        sig = perturbations(a, b, Hb, n, freqs=freqs)
        nz = None
        if sigma_noise:
            g = torch.Generator().manual_seed(
                seed + 7919 * iteration + NOISE_BATCH_STRIDE * (k + 1)
            )
            nz = _noise((len(idx), M, n), sigma_noise, g, dtype, device)
        term = attack_term(
            model,
            clean[idx].to(device),
            yaw[idx].to(device),
            ref[idx].to(device),
            sig,
            defense,
            nz,
        )
        (sign * term / (2 * n_total)).backward()
        total += float(term.detach())
    # A rank may hold no batch (more ranks than batches): it contributes zeros.
    live = [p for p in leaves if p is not None and p.requires_grad]
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in live]
    *grads, total = all_reduce_flat(ctx, grads + [total])
    for p, g in zip(live, grads):
        p.grad = g.to(p.device)
    return float(total)


def distributed_universal_pgd(
    ctx: DistContext,
    model: Model,
    clean: torch.Tensor,
    yaw: torch.Tensor,
    truth: torch.Tensor,
    transfer: torch.Tensor | Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    scale: BudgetScale,
    cfg: PGDConfig,
    speaker: np.ndarray,
    *,
    n_total: int,
    offset: int,
    sdf: Callable[[torch.Tensor], torch.Tensor] | None = None,
    defense: Defense | None = None,
    log: Callable[[dict], None] | None = None,
) -> AttackResult:
    """Universal PGD (pgd.universal_pgd's objective, step rule and early stopping) over a
    split of `n_total` samples of which this rank holds [offset, offset + len(clean)),
    which must be `shard_range(n_total, rank, world, cfg.batch_size)`.

    clean (N_r, M, n), yaw (N_r,), truth (N_r, 2) are the rank's shard; transfer is the
    shard's fixed H_p (N_r, M, K) or a callable (GLOBAL indices (b,), speaker (3,)) ->
    (b, M, K); scale is the whole split's (`distributed_budget_scale`). Returns the same
    AttackResult on every rank. With noise = 0 the result equals pgd.universal_pgd on the
    whole split (to float rounding of the cross-rank sum); with noise the draws are seeded
    per global batch (NOISE_BATCH_STRIDE), so the result does not depend on world size.
    """
    Nr, M = clean.shape[:2]
    lo_exp, hi_exp = shard_range(n_total, ctx.rank, ctx.world_size, cfg.batch_size)
    if (offset, offset + Nr) != (lo_exp, hi_exp):
        raise ValueError(
            f"rank {ctx.rank} holds samples [{offset}, {offset + Nr}) but its shard of "
            f"{n_total} in batches of {cfg.batch_size} is [{lo_exp}, {hi_exp})"
        )
    if yaw.shape != (Nr,) or truth.shape != (Nr, 2):
        raise ValueError(f"yaw {tuple(yaw.shape)} / truth {tuple(truth.shape)} do not match {Nr}")
    if cfg.optimize_location and (not callable(transfer) or sdf is None):
        raise ValueError("optimize_location needs a transfer callable and the room's sdf")
    if not callable(transfer) and tuple(transfer.shape[:2]) != (Nr, M):
        raise ValueError(f"transfer {tuple(transfer.shape)} does not match clean {(Nr, M)}")

    shard_model = with_precision(model, cfg.precision, ctx.device)  # attacks/precision.py

    def data_gradient(u, v, xy, z, A, ref, sign, sigma_noise, iteration):
        return shard_attack_gradient(
            ctx,
            shard_model,
            clean,
            yaw,
            ref,
            transfer,
            u,
            v,
            xy,
            z,
            A,
            n_total=n_total,
            offset=offset,
            batch_size=cfg.batch_size,
            sign=sign,
            sigma_noise=sigma_noise,
            seed=cfg.seed,
            iteration=iteration,
            defense=defense,
        )

    # pgd.universal_pgd's initialization, objective, step rule and early stopping, with the
    # data term replaced by this rank's shard + one all-reduce: every rank takes the same steps.
    res = universal_pgd(
        model,
        clean,
        yaw,
        truth,
        transfer,
        scale,
        cfg,
        speaker,
        sdf=sdf,
        defense=defense,
        device=ctx.device,
        log=log if ctx.is_main else None,
        data_gradient=data_gradient,
        n_total=n_total,
    )
    check_same_on_all_ranks(
        ctx,
        {"perturbation a": torch.as_tensor(res.a, device=ctx.device)}
        | ({} if res.b is None else {"perturbation b": torch.as_tensor(res.b, device=ctx.device)}),
    )
    return res

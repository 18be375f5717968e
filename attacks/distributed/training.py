"""Data-parallel joint training: `distributed_train` is `attacks.train.train_loop` with
`DataParallelStep` (per-rank shards of each global batch, global batch statistics,
one all-reduce of the gradients per step)."""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Callable

import numpy as np
import torch
import torch.distributed as dist

from attacks.distributed.core import (
    DistContext,
    all_reduce_flat,
    check_same_on_all_ranks,
    shard_range,
)


class _AllReduceSum(torch.autograd.Function):
    """y = Σ_ranks x, seen by every rank; the total loss is the sum of the ranks' losses, so
    dL/dx_r = Σ_ranks dL_r/dy: the backward is an all-reduce of the incoming gradients."""

    @staticmethod
    def forward(ctx, x):
        y = x.clone()
        dist.all_reduce(y, op=dist.ReduceOp.SUM)
        return y

    @staticmethod
    def backward(ctx, g):
        g = g.clone()
        dist.all_reduce(g, op=dist.ReduceOp.SUM)
        return g


class GlobalBatchNorm1d(torch.nn.BatchNorm1d):
    """BatchNorm1d whose training-mode statistics are those of the global batch (all
    ranks' slices), differentiably: the same normalization and running-statistics update
    as one process that sees the whole batch. Two passes (mean, then squared deviations) as
    PyTorch's own BatchNorm, so the variance does not lose digits when the mean dominates
    (the drone's direct path). Eval mode, or one process, is plain BatchNorm1d."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or not (dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)
        n_local = torch.tensor([float(x.shape[0])], dtype=x.dtype, device=x.device)
        s = _AllReduceSum.apply(torch.cat([x.sum(0), n_local]))
        count = s[-1].detach()
        mean = s[:-1] / count
        var = _AllReduceSum.apply(((x - mean) ** 2).sum(0)) / count
        with torch.no_grad():
            m = self.momentum
            self.running_mean.mul_(1 - m).add_(m * mean.detach())
            self.running_var.mul_(1 - m).add_(m * var.detach() * count / (count - 1))
            self.num_batches_tracked.add_(1)
        return (x - mean) / torch.sqrt(var + self.eps)


def use_global_batch_norm(model: torch.nn.Module) -> torch.nn.Module:
    """Turn every BatchNorm1d of `model` into GlobalBatchNorm1d in place (same parameters,
    buffers and state_dict keys)."""
    for mod in model.modules():
        if type(mod) is torch.nn.BatchNorm1d:
            mod.__class__ = GlobalBatchNorm1d
    return model


def use_plain_batch_norm(model: torch.nn.Module) -> torch.nn.Module:
    """Inverse of `use_global_batch_norm` (for the model handed back or saved)."""
    for mod in model.modules():
        if type(mod) is GlobalBatchNorm1d:
            mod.__class__ = torch.nn.BatchNorm1d
    return model


class DataParallelStep:
    """`attacks.train.TrainStep` for one rank of a data-parallel job: rank r takes its
    `shard_range` slice of every global batch (and of the val split), the localizer's
    input standardization uses the global batch statistics (`GlobalBatchNorm1d`), and the
    gradients of the localizer and the modulation amplitudes are summed with one
    all-reduce per step; the penalty's gradient (which depends on A only) is added once,
    after it. Only rank 0 writes files (with plain batch norm in the saved model)."""

    def __init__(self, ctx: DistContext):
        self.ctx = ctx
        self.is_main = ctx.is_main
        self.min_batch = max(2, ctx.world_size)
        self.params: list[torch.Tensor] = []

    def describe(self) -> str:
        c = self.ctx
        return f" over {c.world_size} process(es), {c.backend}, {c.device}"

    def prepare(self, model, params) -> None:
        use_global_batch_norm(model)
        self.params = list(params)

    def finish(self, model) -> None:
        use_plain_batch_norm(model)

    @contextlib.contextmanager
    def saving(self, model):
        use_plain_batch_norm(model)
        try:
            yield
        finally:
            use_global_batch_norm(model)

    def shard(self, idx: torch.Tensor) -> torch.Tensor:
        lo, hi = shard_range(int(idx.numel()), self.ctx.rank, self.ctx.world_size)
        return idx[lo:hi]

    def backward(self, pred, target, batch: int, pen, weight: float, frozen: bool) -> float:
        # The global batch's mean over `batch` samples and 2 coordinates, as a local sum.
        sq = ((pred - target) ** 2).sum() / (2 * batch)
        sq.backward()
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in self.params]
        *grads, sq_all = all_reduce_flat(self.ctx, grads + [sq.detach().to(torch.float64)])
        for p, g in zip(self.params, grads):
            p.grad = g
        if not frozen:
            (weight * pen).backward()
        return float(sq_all)

    def mean_std(self, e: torch.Tensor, n: int) -> tuple[float, float]:
        e = e.cpu()
        [s] = all_reduce_flat(self.ctx, [e.sum().reshape(1)])
        mean = float(s[0]) / n
        [d] = all_reduce_flat(self.ctx, [((e - mean) ** 2).sum().reshape(1)])
        return mean, math.sqrt(float(d[0]) / n)

    def check_same(self, named: dict[str, torch.Tensor]) -> None:
        check_same_on_all_ranks(self.ctx, named)

    def extra(self) -> dict:
        return {"world_size": self.ctx.world_size, "backend": self.ctx.backend}


def distributed_train(
    ctx: DistContext,
    synth,
    poses: np.ndarray,
    meta,
    loc_cfg,
    cfg,
    out_dir: str | os.PathLike,
    *,
    dtype: torch.dtype = torch.float32,
    log: Callable[[str], None] | None = print,
    fly_check: Callable[[np.ndarray], dict] | None = None,
    resume: bool = False,
) -> dict:
    """`attacks.train.train` data-parallel: the same loop (`attacks.train.train_loop`) with
    `DataParallelStep`, so the same initialization (seed), shuffles, global batches,
    warm-up, checkpoints and resume. Rank 0 writes checkpoint.pt (so `dronesim train
    --resume` can continue it in one process, and this function any checkpoint of
    `train`, with any number of processes), log.csv, model.pt, config.json and
    report.json. The result equals the one-process run up to the order of summation.

    A global batch smaller than max(2, world) is skipped (one process skips only batches
    of one, the standardization needing two samples), so with more than two ranks a tiny
    last batch may be left out where one process would use it. Collective or balanced
    modulation, rotor jitter and the flown modulation are refused (their projections and
    per-pose delays are not sharded). Returns {"model", "amplitudes", "rows", "splits"}
    (the same on every rank)."""
    from attacks import train as tr  # lazy: attacks.train reads the MJCF at import

    if cfg.batch < ctx.world_size:
        raise ValueError(f"batch {cfg.batch} is smaller than the {ctx.world_size} processes")
    if cfg.collective_modulation:
        raise ValueError("distributed training does not implement collective modulation")
    if cfg.phase_jitter or cfg.time_jitter or cfg.flown_modulation or cfg.balanced_modulation:
        raise ValueError(
            "distributed training does not implement rotor jitter (attacks.train does)"
        )
    res = tr.train_loop(
        synth, poses, meta, loc_cfg, cfg, out_dir, DataParallelStep(ctx), resume=resume,
        device=ctx.device, dtype=dtype, log=log, fly_check=fly_check,
    )  # fmt: skip
    return {
        "model": res.model, "amplitudes": res.amplitudes, "rows": res.rows, "splits": res.splits
    }  # fmt: skip

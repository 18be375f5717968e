"""Data parallelism with torch.distributed: universal PGD, dataset generation and the joint
localizer training split across processes (gloo on CPU, NCCL on GPUs, one process a GPU).

Every job runs the same code on each rank with a `DistContext` (rank, world size, device):

- **PGD** (`distributed_universal_pgd`): the attack term is a mean over the split, so its
  gradient w.r.t. the speaker amplitudes (and position) is a sum of per-sample terms. Each
  rank holds a contiguous shard of the split aligned to `cfg.batch_size` batches, sums its
  batches' gradients, and one all-reduce per iteration (gradients + the loss sum in one
  float64 buffer) gives every rank the full gradient; the penalty and the Adam / sign step
  are then computed identically everywhere, so every rank holds the same perturbation and
  takes the same early-stopping decision (on the all-reduced objective).
- **Dataset** (`generate_dataset`): each rank synthesizes a contiguous slice of the pose
  list and writes its own shard file; `load_dataset` reassembles them in pose order.
- **Training** (`distributed_train`): every rank takes a slice of each global batch; the
  localizer's input standardization (BatchNorm1d without affine parameters) uses the
  *global* batch statistics (`GlobalBatchNorm1d`, two all-reduces forward, two backward);
  the gradients of the localizer *and* of the modulation amplitudes are summed in one
  flat all-reduce per step. Same seed and global batch -> the weights of one process
  (`attacks.train.train`), to float rounding.

Launch: `torchrun --nproc_per_node N -m attacks.distributed pgd|dataset|train ...` (one
process a GPU with NCCL, device cuda:LOCAL_RANK), or `python -m attacks.distributed CMD
--nproc N ...`, which spawns N gloo workers on this machine (`launch`). Process groups
get a timeout (`--timeout`, datetime.timedelta): a rank that dies or hangs makes the
others' collectives fail within it, and the launcher stops the job with an error naming
the rank.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import socket
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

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

DEFAULT_TIMEOUT_S = 300.0
"""Process-group timeout [s]: a collective that waits longer than this for a peer fails
(gloo raises; NCCL's watchdog aborts the communicator). Long enough for one PGD iteration
or one training step at paper size on a GPU; tests pass a few seconds."""

NVLS_ENV = {
    "NCCL_NVLS_ENABLE": "0",
    "TORCH_SYMM_MEM_DISABLE_MULTICAST": "1",
    "NVSHMEM_DISABLE_NVLS": "1",
}
"""NVLink multicast stays off on the lent multi-GPU hosts (their KINDS.md): set in every
worker unless the caller set them already."""

NOISE_BATCH_STRIDE = 104723
"""Seed stride between global batches for the PGD noise: the noise of batch k at iteration
`it` is seeded with seed + 7919·it + NOISE_BATCH_STRIDE·(k + 1), so it depends on the global
batch, not on which rank holds it (pgd.universal_pgd draws it sequentially instead)."""


# ----------------------------------------------------------------------------------------
# Process group


@dataclass(frozen=True)
class DistContext:
    """Where this process sits in the job."""

    rank: int
    """rank: global rank in [0, world_size)."""
    world_size: int
    """world_size: number of processes."""
    local_rank: int
    """local_rank: rank on this host (the GPU index with NCCL)."""
    device: str
    """device: torch device of this rank ('cpu' or 'cuda:LOCAL_RANK')."""
    backend: str
    """backend: 'gloo', 'nccl', or 'none' for a single process without a group."""

    @property
    def distributed(self) -> bool:
        """True when collectives are needed (more than one process)."""
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0 writes the outputs."""
        return self.rank == 0


def single_process(device: str = "cpu") -> DistContext:
    """The context of a plain one-process run (no process group, no collectives)."""
    return DistContext(0, 1, 0, device, "none")


def init_distributed(
    backend: str | None = None, timeout_s: float = DEFAULT_TIMEOUT_S, device: str | None = None
) -> DistContext:
    """Join the process group described by the torchrun environment (RANK, WORLD_SIZE,
    LOCAL_RANK, MASTER_ADDR, MASTER_PORT). Without WORLD_SIZE (a plain `python` run) returns
    the single-process context. backend: 'gloo', 'nccl' or None (nccl when CUDA is present,
    else gloo); with nccl the device is cuda:LOCAL_RANK."""
    if "WORLD_SIZE" not in os.environ:
        return single_process(device or "cpu")
    world = int(os.environ["WORLD_SIZE"])
    rank = int(os.environ["RANK"])
    local = int(os.environ.get("LOCAL_RANK", rank))
    if backend is None:
        backend = "nccl" if torch.cuda.is_available() else "gloo"
    if backend not in ("gloo", "nccl"):
        raise ValueError(f"backend must be 'gloo' or 'nccl', got {backend!r}")
    if not timeout_s > 0:
        raise ValueError(f"timeout must be > 0 s, got {timeout_s}")
    for k, v in NVLS_ENV.items():
        os.environ.setdefault(k, v)
    kw = {}
    if backend == "nccl":
        if not torch.cuda.is_available():
            raise ValueError("backend 'nccl' needs CUDA GPUs; use --backend gloo on CPU")
        if local >= torch.cuda.device_count():
            raise ValueError(
                f"LOCAL_RANK {local} but only {torch.cuda.device_count()} GPUs on this host"
            )
        torch.cuda.set_device(local)
        device = f"cuda:{local}"
        kw["device_id"] = torch.device(device)
    else:
        device = device or "cpu"
    if not dist.is_initialized():
        dist.init_process_group(
            backend, rank=rank, world_size=world, timeout=timedelta(seconds=timeout_s), **kw
        )
    return DistContext(rank, world, local, device, backend)


def shutdown(ctx: DistContext) -> None:
    """Leave the process group (no-op for a single process)."""
    if ctx.distributed and dist.is_initialized():
        dist.destroy_process_group()


def all_reduce_sum(ctx: DistContext, t: torch.Tensor) -> torch.Tensor:
    """Sum of `t` over the ranks, in place (identity for one process)."""
    if ctx.distributed:
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return t


def _comm_device(ctx: DistContext) -> str:
    """Where collective buffers live: the GPU with NCCL (which only moves device memory),
    host memory with gloo."""
    return ctx.device if ctx.backend == "nccl" else "cpu"


def all_reduce_flat(ctx: DistContext, tensors: Sequence[torch.Tensor | None]) -> list:
    """Sum a list of tensors over the ranks with ONE all-reduce: they are packed into one
    float64 buffer (float64 also keeps the sum of float32 gradients correctly rounded), then
    unpacked into new tensors of their own dtypes. None entries stay None."""
    live = [t for t in tensors if t is not None]
    if not ctx.distributed or not live:
        return list(tensors)
    dev = _comm_device(ctx)
    buf = torch.cat([t.detach().reshape(-1).to(dev, torch.float64) for t in live])
    dist.all_reduce(buf, op=dist.ReduceOp.SUM)
    out, k = [], 0
    for t in tensors:
        if t is None:
            out.append(None)
            continue
        out.append(buf[k : k + t.numel()].reshape(t.shape).to(t.device, t.dtype))
        k += t.numel()
    return out


def check_same_on_all_ranks(ctx: DistContext, named: dict[str, torch.Tensor]) -> None:
    """Raise if the tensors differ between ranks (max and min over ranks must agree bit for
    bit): the data-parallel updates are meant to keep every rank's copy identical."""
    if not ctx.distributed:
        return
    for name, t in named.items():
        x = t.detach().reshape(-1).to(_comm_device(ctx), torch.float64)
        hi, lo = x.clone(), x.clone()
        dist.all_reduce(hi, op=dist.ReduceOp.MAX)
        dist.all_reduce(lo, op=dist.ReduceOp.MIN)
        if not torch.equal(hi, lo):
            raise RuntimeError(
                f"rank {ctx.rank}: {name} differs between ranks by up to "
                f"{float((hi - lo).abs().max()):.3e}"
            )


# ----------------------------------------------------------------------------------------
# Sharding


def shard_range(n: int, rank: int, world: int, align: int = 1) -> tuple[int, int]:
    """[lo, hi) of rank's contiguous shard of range(n): the ceil(n / align) blocks of `align`
    items are dealt in contiguous runs whose sizes differ by at most one block, so a shard
    starts on a block boundary (PGD shards keep pgd.universal_pgd's batches intact)."""
    if n < 0 or world < 1 or not 0 <= rank < world or align < 1:
        raise ValueError(f"bad shard request n={n} rank={rank} world={world} align={align}")
    nblock = -(-n // align)
    base, extra = divmod(nblock, world)
    b0 = rank * base + min(rank, extra)
    b1 = b0 + base + (1 if rank < extra else 0)
    return min(b0 * align, n), min(b1 * align, n)


# ----------------------------------------------------------------------------------------
# Universal PGD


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


# ----------------------------------------------------------------------------------------
# Dataset generation


SHARD_NAME = "shard-{rank:05d}-of-{world:05d}.npz"
"""File name of one rank's dataset shard."""


def generate_dataset(
    ctx: DistContext,
    synth: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    poses: np.ndarray,
    amplitudes: torch.Tensor,
    out_dir: str | os.PathLike,
    batch: int = 64,
    config: dict | None = None,
) -> Path:
    """Synthesize the microphone windows of `poses` (n, 3), each rank its contiguous slice
    (`shard_range`), into out_dir/shard-RANK-of-WORLD.npz (indices (n_r,), poses (n_r, 3),
    mic (n_r, nmic, window) float32); rank 0 then writes manifest.json (world, n, config).
    synth(poses (b, 3), amplitudes (4, 10)) -> (b, nmic, window). Returns the shard path."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] != 3 or len(poses) == 0:
        raise ValueError(f"poses must be a non-empty (n, 3) array, got {poses.shape}")
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    lo, hi = shard_range(len(poses), ctx.rank, ctx.world_size)
    pt = torch.as_tensor(poses[lo:hi], dtype=torch.float64, device=ctx.device)
    amps = amplitudes.detach().to(ctx.device)
    from dronesim.progress import bar as progress_bar

    starts = range(0, hi - lo, batch)
    parts = []
    # One bar, on rank 0 (its shard is the largest: shard_range gives the remainder first).
    with (
        torch.no_grad(),
        progress_bar(total=hi - lo, desc=f"dataset (rank 0 of {ctx.world_size})", unit="pose")
        if ctx.is_main
        else _nullbar() as bar,
    ):
        for i in starts:
            parts.append(synth(pt[i : i + batch], amps).float().cpu())
            bar.update(min(batch, hi - lo - i))
    mic = torch.cat(parts).numpy() if parts else np.zeros((0, 0, 0), np.float32)
    path = out / SHARD_NAME.format(rank=ctx.rank, world=ctx.world_size)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, indices=np.arange(lo, hi), poses=poses[lo:hi], mic=mic)
    os.replace(tmp, path)
    if ctx.distributed:
        dist.barrier()
    if ctx.is_main:
        manifest = {"world": ctx.world_size, "n": len(poses), "config": config or {}}
        (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return path


class _nullbar:
    """A do-nothing stand-in for a progress bar (ranks other than 0)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def update(self, n: int = 1) -> None:
        pass


def load_dataset(out_dir: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(poses (n, 3), mic (n, nmic, window)) reassembled in pose order from the shards of
    `generate_dataset`; refuses a missing shard or one that does not fit the manifest."""
    out = Path(out_dir)
    mpath = out / "manifest.json"
    if not mpath.is_file():
        raise ValueError(f"{out} holds no manifest.json (not a generated dataset)")
    man = json.loads(mpath.read_text())
    world, n = int(man["world"]), int(man["n"])
    poses, mics = [], []
    for r in range(world):
        p = out / SHARD_NAME.format(rank=r, world=world)
        if not p.is_file():
            raise ValueError(f"dataset shard missing: {p}")
        with np.load(p) as z:
            lo, hi = shard_range(n, r, world)
            if not np.array_equal(z["indices"], np.arange(lo, hi)):
                raise ValueError(f"{p} holds poses {z['indices'][:1]}... not [{lo}, {hi})")
            if hi > lo:
                poses.append(z["poses"])
                mics.append(z["mic"])
    return np.concatenate(poses), np.concatenate(mics)


# ----------------------------------------------------------------------------------------
# Localizer training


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
    from attacks import train as tr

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


# ----------------------------------------------------------------------------------------
# Launching


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now (for MASTER_PORT of a local job)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _worker(
    local_rank: int,
    fn: Callable,
    args: tuple,
    world: int,
    port: int,
    backend: str,
    timeout_s: float,
    result_path: str,
    threads: int,
) -> None:
    os.environ.update(
        {
            "MASTER_ADDR": "127.0.0.1",
            "MASTER_PORT": str(port),
            "RANK": str(local_rank),
            "LOCAL_RANK": str(local_rank),
            "WORLD_SIZE": str(world),
            "LOCAL_WORLD_SIZE": str(world),
        }
    )
    if threads > 0:
        torch.set_num_threads(threads)
    ctx = init_distributed(backend, timeout_s)
    try:
        try:
            result = fn(ctx, *args)
        except Exception as exc:
            # Record when and why this rank failed (before the peers notice): the launcher
            # reports the first failure, not the peers' "connection closed" that follows.
            err = {"time": time.time(), "error": f"{type(exc).__name__}: {exc}"}
            path = Path(result_path).with_name(f"error-{local_rank}.json")
            tmp = path.with_suffix(".tmp")  # atomic: the launcher may read it meanwhile
            tmp.write_text(json.dumps(err))
            os.replace(tmp, path)
            raise RuntimeError(
                f"rank {ctx.rank}/{ctx.world_size} failed: {type(exc).__name__}: {exc}\n"
                + traceback.format_exc()
            ) from exc
        if ctx.is_main:
            torch.save(result, result_path)
        if ctx.distributed:
            # Leave together: a rank that tears its gloo pairs down while a peer still uses
            # them makes that peer abort (SIGABRT, "terminate called without an active
            # exception"; seen about 1 run in 8 of tests/test_distributed_parallel.py).
            dist.barrier()
    except BaseException:
        shutdown(ctx)
        raise
    # Done, and every rank is past the barrier (rank 0's result is saved): leave without
    # tearing the process group down. Its destructors (destroy_process_group, or the
    # interpreter's exit) still aborted a rank now and then after the barrier (SIGABRT,
    # "terminate called without an active exception", 6 setup errors in one suite run of
    # the fourth session), which failed a job whose result was already written.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def _failure_message(tmp: str, processes) -> str:
    """The root cause of a failed local job: a process that exited by itself with a
    non-zero code and left no error record (it died: its peers' errors are consequences),
    else the earliest recorded exception."""
    errors = {}
    for i in range(len(processes)):
        p = Path(tmp) / f"error-{i}.json"
        try:
            errors[i] = json.loads(p.read_text())
        except (OSError, ValueError):  # none (the rank did not raise) or unreadable
            pass
    killed = (-signal.SIGTERM, -signal.SIGKILL)  # stopped by the launcher after a failure
    died = [
        (i, pr.exitcode)
        for i, pr in enumerate(processes)
        if pr.exitcode not in (0, None) and i not in errors and pr.exitcode not in killed
    ]
    if died:
        i, code = died[0]
        return f"distributed job stopped: process {i} exited with code {code}"
    if errors:
        i = min(errors, key=lambda k: errors[k]["time"])
        first = errors[i]["error"].strip().splitlines()[0]
        return f"distributed job stopped: process {i} raised (rank {i} failed: {first})"
    codes = {i: pr.exitcode for i, pr in enumerate(processes)}
    return f"distributed job stopped: exit codes {codes}"


def launch(
    fn: Callable[..., Any],
    nproc: int,
    args: tuple = (),
    backend: str = "gloo",
    timeout_s: float = DEFAULT_TIMEOUT_S,
    threads: int | None = None,
) -> Any:
    """Run fn(ctx, *args) in `nproc` processes on this host (torch.multiprocessing spawn;
    MASTER_ADDR=127.0.0.1 and a free port) and return rank 0's result. fn must be importable
    (a module-level function) and its result picklable by torch.save. If a rank raises or
    exits, the others are stopped and a RuntimeError names it; a rank that hangs makes the
    others' collectives fail after timeout_s. threads: torch threads per worker (default:
    the host's cores / nproc, so N CPU workers do not oversubscribe the cores)."""
    import torch.multiprocessing as mp

    if nproc < 1:
        raise ValueError(f"nproc must be >= 1, got {nproc}")
    if threads is None:
        threads = max(1, (os.cpu_count() or 1) // nproc) if backend == "gloo" else 0
    with tempfile.TemporaryDirectory(prefix="dist-") as tmp:
        res = os.path.join(tmp, "result.pt")
        context = mp.spawn(
            _worker,
            args=(fn, args, nproc, free_port(), backend, timeout_s, res, threads),
            nprocs=nproc,
            join=False,
        )
        try:
            while not context.join():
                pass
        except (mp.ProcessRaisedException, mp.ProcessExitedException) as exc:
            raise RuntimeError(_failure_message(tmp, context.processes)) from exc
        return torch.load(res, weights_only=False) if os.path.exists(res) else None


if __name__ == "__main__":
    # `python -m attacks.distributed ...`: the command line is attacks.cli_distributed, which
    # imports this module; the library itself never imports its command line.
    from attacks.cli_distributed import main

    raise SystemExit(main())

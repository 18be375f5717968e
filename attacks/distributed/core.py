"""Process groups of the data-parallel jobs: where a process sits (`DistContext`), starting
and ending a group, the collectives they use (float64 flat all-reduce, cross-rank equality
checks) and contiguous sharding."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.distributed as dist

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

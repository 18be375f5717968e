"""Dataset generation sharded by pose: each rank writes its shard file, `load_dataset`
reassembles them in pose order."""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from attacks.distributed.core import (
    DistContext,
    shard_range,
)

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

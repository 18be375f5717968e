"""Benchmark: a polygon room's transfer stage per pose, image set built per block of bins
(the baseline, what `MicSynth` did until the thirteenth session) against built once per
pose (`propagate.room_transfer_blocks`), side by side in one process.

    PYTHONPATH=. python -P benchmarks/polygon_transfer.py [--rooms apartment office]
        [--orders 1,2] [--poses 24] [--device cpu|cuda] [--model assets/models/apartment_small.pt]

One pose = the drone's 64 sources and 8 microphones at a pose of the room's 0.2 m grid; the
bins are those the synthesis computes for the model's modulation (`MicSynth.bins_for`, then
whole TRANSFER_BLOCK blocks, `canonical_bins`), one `room_transfer` grid per block as in
`MicSynth._room_blocks`. Both paths must agree bit for bit (checked on every pose). Prints a
markdown table: poses/s of each, the speed-up, and the whole synthesis of a window
(`MicSynth` forward on the same poses, a fresh transfer cache: what a training epoch's window
cache costs per pose).
"""

import argparse
import platform
import time

import numpy as np
import torch

from acoustics import propagate
from acoustics.rooms import load_room, pose_grid
from acoustics.sources import load_default_source_model
from acoustics.synth_torch import (
    TRANSFER_BLOCK,
    MicSynth,
    canonical_bins,
    mic_positions_torch,
    source_positions_torch,
)
from attacks.checkpoint import read_checkpoint


def per_block(room, src, mic, freqs, order, device):
    """The baseline: one `room_transfer` (image set and sum) per block of bins."""
    return [propagate.room_transfer(room, src, mic, f, order, device=device) for f in freqs]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rooms", nargs="+", default=["apartment"])
    ap.add_argument("--orders", default="1,2")
    ap.add_argument("--poses", type=int, default=24)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--model", default="assets/models/apartment_small.pt")
    args = ap.parse_args()
    amps = read_checkpoint(args.model)["amplitudes"].to(torch.float64)
    print(
        f"## Polygon transfer stage, image set per block vs per pose "
        f"(device {args.device}, torch {torch.__version__}, {platform.machine()}, "
        f"{torch.get_num_threads()} torch threads)\n"
    )
    print(
        "| room | order | blocks | poses | per block [poses/s] | per pose [poses/s] | speed-up "
        "| synthesis [windows/s] |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name in args.rooms:
        room = load_room(name)
        for order in (int(o) for o in args.orders.split(",")):
            syn = MicSynth(room, load_default_source_model(), order, device=args.device)
            wp_dev = syn._wp_device
            bins = canonical_bins(syn.bins_for(amps))
            blocks = np.split(bins, np.flatnonzero(np.diff(bins // TRANSFER_BLOCK)) + 1)
            freqs = [propagate.bin_freqs(b) for b in blocks]
            grid = np.asarray(pose_grid(room, spacing=0.2, norient=16), dtype=np.float64)
            pick = np.random.default_rng(0).choice(len(grid), args.poses + 1, replace=False)
            poses = torch.as_tensor(grid[pick])
            src = source_positions_torch(poses, syn.offsets.cpu(), syn.height).numpy()
            mic = mic_positions_torch(poses, syn.height).numpy()
            for fn in (per_block, None):  # warm-up: Warp modules, the first launch
                if fn is None:
                    propagate.room_transfer_blocks(
                        room, src[0], mic[0], freqs, order, device=wp_dev
                    )
                else:
                    fn(room, src[0], mic[0], freqs, order, wp_dev)
            t = time.perf_counter()
            base = [
                per_block(room, src[i], mic[i], freqs, order, wp_dev) for i in range(1, len(src))
            ]
            t_base = time.perf_counter() - t
            t = time.perf_counter()
            new = [
                propagate.room_transfer_blocks(room, src[i], mic[i], freqs, order, device=wp_dev)
                for i in range(1, len(src))
            ]
            t_new = time.perf_counter() - t
            for a, b in zip(base, new):
                if not all(np.array_equal(x, y) for x, y in zip(a, b)):
                    raise SystemExit(f"{name} order {order}: the two paths differ")
            n = len(src) - 1
            fresh = MicSynth(room, load_default_source_model(), order, device=args.device)
            fresh(poses[:1].to(fresh.device), amps.to(fresh.device))  # warm-up
            t = time.perf_counter()
            fresh(poses[1:].to(fresh.device), amps.to(fresh.device))
            if fresh.device.type == "cuda":
                torch.cuda.synchronize()
            t_syn = time.perf_counter() - t
            print(
                f"| {name} | {order} | {len(blocks)} | {n} | {n / t_base:.3g} | {n / t_new:.3g} "
                f"| {t_base / t_new:.2f}x | {n / t_syn:.3g} |"
            )


if __name__ == "__main__":
    main()

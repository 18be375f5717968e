"""Window synthesis for a frozen modulation: in the run's own process against N spawned
CPU workers (`attacks.window_store.synthesize_parallel`), side by side in one process.

Run: PYTHONPATH=. python -P benchmarks/window_workers.py [--room apartment] [--spacing 0.1]
        [--workers 2] [--n 200] [--n-serial 32]
Poses are taken evenly from the room's grid (16 yaws); the shipped model's A; order 1.
"""

import argparse
import os
import time

import numpy as np
import torch

from attacks import load_localizer
from attacks import window_store as ws
from attacks.train_data import build_poses, build_signal_source, load_room
from dronesim.constants import P


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--room", default="apartment")
    ap.add_argument("--spacing", type=float, default=0.1)
    ap.add_argument("--workers", default="2", help="comma-separated worker counts")
    ap.add_argument("--n", type=int, default=200, help="poses per worker run")
    ap.add_argument("--n-serial", type=int, default=32, help="poses of the in-process run")
    a = ap.parse_args()
    room = load_room(a.room)
    grid = build_poses(room, a.spacing, 16)
    amps = load_localizer(f"assets/models/{a.room}_small.pt").amplitudes.float()
    synth = build_signal_source(room, 1, 3 * P, "cpu")
    os.environ.setdefault("DRONESIM_CPU_THREADS", "1")
    torch.set_num_threads(1)
    poses = grid[np.linspace(0, len(grid) - 1, max(a.n, a.n_serial)).astype(int)]
    synth(torch.as_tensor(poses[:2]), amps)  # kernels built before timing
    print(f"{a.room}, {a.spacing} m grid, order 1, {os.cpu_count()} cores")
    print("| synthesis | poses | windows/s | per process |")
    print("|---|---|---|---|")
    t = time.perf_counter()
    for i in range(0, a.n_serial, 16):
        with torch.no_grad():
            synth(torch.as_tensor(poses[i : min(i + 16, a.n_serial)]), amps)
    rate = a.n_serial / (time.perf_counter() - t)
    print(f"| in this process, one thread | {a.n_serial} | {rate:.1f} | {rate:.1f} |")
    for w in (int(x) for x in a.workers.split(",")):
        t = time.perf_counter()
        ws.synthesize_parallel(synth.spec(), poses[: a.n], amps.numpy(), torch.float32, w, P)
        rate = a.n / (time.perf_counter() - t)
        print(f"| {w} spawned workers (start-up included) | {a.n} | {rate:.1f} | {rate / w:.1f} |")


if __name__ == "__main__":
    main()

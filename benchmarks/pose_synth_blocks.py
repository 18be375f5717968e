"""The closed loop's per-pose transfer (`attacks.flight_record.PoseSynth`) on a flown
window's scattered bins: aligned blocks of bins (the fast uniform-grid paths, today's)
against the scattered bins alone (the general image sum, one sincos per image and bin: the
path before the fourteenth session), side by side in one process, per room.

Run: PYTHONPATH=. python -P benchmarks/pose_synth_blocks.py \
        [--rooms room,apartment,naf:assets/naf/room.pt] [--bins 777] [--baseline-bins 48]
The baseline is timed on the first --baseline-bins of the bins (it is linear in them) and
reported per bin and scaled to all of them.
"""

import argparse
import time

import numpy as np

from acoustics import propagate
from acoustics.rooms import load_room
from attacks.flight_record import PoseSynth


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rooms", default="room,apartment,naf:assets/naf/room.pt")
    ap.add_argument("--bins", type=int, default=777, help="scattered bins (room_small's: 777)")
    ap.add_argument("--baseline-bins", type=int, default=48)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    rng = np.random.default_rng(a.seed)
    bins = np.sort(rng.choice(np.arange(20, 1800), a.bins, replace=False))
    print(f"{a.bins} scattered bins in 20..1800, one pose, image order 1 (a field: its own)")
    print("| room | blocks [s] | scattered, per bin [s] | all, scaled [s] | speed-up |")
    print("|---|---|---|---|---|")
    for name in a.rooms.split(","):
        room = load_room(name)
        pose = (5.0, 3.0, 0.0) if "apartment" in name else (2.5, 2.5, 0.0)
        warm = PoseSynth(room, pose, 1)
        warm._transfer(bins[:4])  # Warp kernels built and loaded before timing
        propagate.room_transfer(room, warm.src, warm.mic, propagate.bin_freqs(bins[:3]), 1)
        ps = PoseSynth(room, pose, 1)
        t = time.perf_counter()
        ps._transfer(bins)
        t_blocks = time.perf_counter() - t
        few = propagate.bin_freqs(bins[: a.baseline_bins])
        t = time.perf_counter()
        propagate.room_transfer(room, ps.src, ps.mic, few, 1)
        per_bin = (time.perf_counter() - t) / few.size
        scaled = per_bin * bins.size
        print(
            f"| {name} | {t_blocks:.2f} | {per_bin:.4f} | {scaled:.1f} | {scaled / t_blocks:.1f}x |"
        )


if __name__ == "__main__":
    main()

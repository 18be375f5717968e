"""Cost of the acoustic closed loop: stepped (O(K) windows of flight) against re-flown from
t = 0 for every window (O(K²), the first implementation), side by side in one process.

Run: PYTHONPATH=. python -m benchmarks.closed_loop_cost [--windows 4,8]

Room "room", image order 0 (the synthesis as cheap as it gets, so the flight's share shows),
a constant localizer (a real small Localizer with zero head weights), the shipped model's
modulation faded in over one window, hover at (2.5, 2.5). Both modes give bit-identical
fixes and flights (tests/attacks/test_closedloop_fly.py); the table gives wall seconds and the
physics steps flown.
"""

import argparse
import platform
import time

import numpy as np
import torch

from acoustics.rooms import load_room
from attacks.closed_loop import WINDOW_S, WindowLocalizer, fly_acoustic
from attacks.localizer import Localizer, LocalizerConfig
from dronesim.schedule import SineSchedule


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--windows", default="4,8", help="episode lengths in windows")
    args = ap.parse_args()
    room = load_room("room")
    fl = np.asarray(room.floor, dtype=float)
    lo, hi = fl.min(0), fl.max(0)
    torch.manual_seed(0)
    model = Localizer(LocalizerConfig.small()).eval()
    with torch.no_grad():
        model.head.weight.zero_()
        model.head.bias.copy_(torch.tensor((2.5 - lo) / (hi - lo)))
    amps = torch.load("assets/models/room_small.pt", weights_only=True)["amplitudes"]
    sched = SineSchedule(amps.double().numpy()).ramped(WINDOW_S)
    print(f"machine: {platform.machine()}, python {platform.python_version()}, torch "
          f"{torch.__version__}")  # fmt: skip
    print("| windows K | stepped (O(K)) [s] | re-flown (O(K²)) [s] | ratio |")
    print("|---|---|---|---|")
    for k in (int(x) for x in args.windows.split(",")):
        wall = {}
        for rerun in (False, True):
            loc = WindowLocalizer(room, model, (*lo, *hi), 0)
            t0 = time.perf_counter()
            fly_acoustic(loc, sched, k * WINDOW_S, (2.5, 2.5, 1.5), settle_windows=1,
                         rerun=rerun)  # fmt: skip
            wall[rerun] = time.perf_counter() - t0
        print(f"| {k} | {wall[False]:.1f} | {wall[True]:.1f} | {wall[True] / wall[False]:.2f} |",
              flush=True)  # fmt: skip


if __name__ == "__main__":
    main()

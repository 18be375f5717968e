"""How a localizer's fixes degrade between the positions it was trained on.

A closed-loop flight is off the training grid almost everywhere, so a model's test split
(grid positions held out of training) is not the whole story. This draws positions of the
model's own pose grid (any split: the point is the distance to the grid) and moves each by
a fixed offset in a random direction, with one of the grid's yaw angles, synthesizes the
steady-state window from the schedule's angles (the checkpoint's image order) and reports
the fix error in metres per offset.

Run: PYTHONPATH=. python -m benchmarks.offgrid --model assets/models/room_small.pt \
        [--room room] [--n 24] [--offsets 0,0.05,0.1,0.125] [--seed 0]
"""

import argparse

import numpy as np
import torch

import acoustics
import attacks
from attacks.train import build_poses, load_room


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="localizer checkpoint")
    ap.add_argument("--room", default=None, help="the model's room (default: its meta's)")
    ap.add_argument("--n", type=int, default=24, help="positions per offset")
    ap.add_argument("--offsets", default="0,0.05,0.1,0.125", help="offsets [m], comma-separated")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    loc = attacks.load_localizer(a.model, room=a.room)
    meta = loc.meta
    room = load_room(a.room or meta.room)
    grid = build_poses(room, meta.spacing, meta.norient)
    yaws = np.unique(grid[:, 2])
    synth = acoustics.MicSynth(room, acoustics.load_source_model(), meta.order, window=meta.window)
    rng = np.random.default_rng(a.seed)
    print(f"{a.model}: {room.name}, grid {meta.spacing} m x {meta.norient}, order {meta.order}")
    print("| offset from the grid [m] | n | fix error RMS [m] | max [m] |")
    print("|---|---|---|---|")
    for d in (float(x) for x in a.offsets.split(",")):
        poses = []
        while len(poses) < a.n:
            x, y, _ = grid[rng.integers(len(grid))]
            ang = rng.uniform(0.0, 2.0 * np.pi)
            p = np.array([[x + d * np.cos(ang), y + d * np.sin(ang), rng.choice(yaws)]])
            # keep the ring (0.91 m radius) and the rotors inside the room
            if float(acoustics.room_sdf(room, p[:, :2])[0]) < -1.0:
                poses.append(p[0])
        pt = torch.tensor(np.array(poses), dtype=torch.float64)
        with torch.no_grad():
            w = synth(pt, loc.amplitudes.double()).float()
            xy = np.asarray(loc.locate(w, pt[:, 2].float()))
        err = np.linalg.norm(xy - pt[:, :2].numpy(), axis=1)
        print(f"| {d:.3f} | {len(err)} | {np.sqrt((err**2).mean()):.3f} | {err.max():.3f} |")


if __name__ == "__main__":
    main()

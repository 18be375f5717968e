"""How a localizer's fixes degrade between the positions it was trained on.

A closed-loop flight is off the training grid almost everywhere, so a model's test split
(grid positions held out of training) is not the whole story. This draws positions of the
model's own pose grid (any split: the point is the distance to the grid) and moves each by
a fixed offset in a random direction, with one of the grid's yaw angles, synthesizes the
steady-state window from the schedule's angles (the checkpoint's image order) and reports
the fix error in metres per offset.

Run: PYTHONPATH=. python -m benchmarks.offgrid --model assets/models/room_small.pt \
        [--room room] [--n 24] [--offsets 0,0.05,0.1,0.125] [--seed 0]
     PYTHONPATH=. python -m benchmarks.offgrid --model M --uniform 400
        # N positions uniform over the room (the grid's clearance), one of 16 yaws each: the
        # same poses for every model of the room whatever its grid (seeded by --seed alone)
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
    ap.add_argument(
        "--uniform",
        type=int,
        default=0,
        help="N > 0: N uniform positions over the room instead of the offsets",
    )
    a = ap.parse_args()
    loc = attacks.load_localizer(a.model, room=a.room)
    meta = loc.meta
    room = load_room(a.room or meta.room)
    grid = build_poses(room, meta.spacing, meta.norient)
    yaws = np.unique(grid[:, 2])
    synth = acoustics.MicSynth(room, acoustics.load_source_model(), meta.order, window=meta.window)
    rng = np.random.default_rng(a.seed)
    print(f"{a.model}: {room.name}, grid {meta.spacing} m x {meta.norient}, order {meta.order}")
    if a.uniform > 0:
        poses = acoustics.rooms.uniform_poses(room, a.uniform, a.seed)
        err = fix_errors(loc, synth, poses)
        q = np.percentile(err, [50, 90])
        print(
            f"{a.uniform} uniform poses (seed {a.seed}): fix error RMS "
            f"{np.sqrt((err**2).mean()):.3f} m, median {q[0]:.3f}, "
            f"90th percentile {q[1]:.3f}, max {err.max():.3f}"
        )
        return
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
        err = fix_errors(loc, synth, np.array(poses))
        print(f"| {d:.3f} | {len(err)} | {np.sqrt((err**2).mean()):.3f} | {err.max():.3f} |")


def fix_errors(loc, synth, poses: np.ndarray, batch: int = 64) -> np.ndarray:
    """Fix error [m] of each pose's steady-state window (the schedule's angles)."""
    errs = []
    for i in range(0, len(poses), batch):
        pt = torch.tensor(poses[i : i + batch], dtype=torch.float64)
        with torch.no_grad():
            w = synth(pt, loc.amplitudes.double()).float()
            xy = np.asarray(loc.locate(w, pt[:, 2].float()))
        errs.append(np.linalg.norm(xy - pt[:, :2].numpy(), axis=1))
    return np.concatenate(errs)


if __name__ == "__main__":
    main()

"""How well the small localizer learns a room when the modulation is frozen at a given A:
zero (the unmodulated drone), a seeded random A (the joint training's initialization), or
a checkpoint's learned A. The windows are synthesized once (MicSynth, one period of
P = 4096 samples: the steady-state signal is periodic, so the 3-period window adds no
information) and the localizer (`LocalizerConfig.small(window=P)`) is trained on them
with Adam, batch 32, split 80/20 by grid position. Prints one row per A.

    PYTHONPATH=. python -m benchmarks.frozen_fit --room office --amod zero,rand0.1 \
        --spacing 0.25 --norient 8 --epochs 40

This is the measurement behind `TrainConfig.modulation_warmup` (docs/localizer.md): in
`office`, A = 0 stays near the mean predictor while a frozen random A localizes.
"""

import argparse
import time

import numpy as np
import torch

from acoustics.rooms import load_room
from acoustics.sources import load_default_source_model
from acoustics.synth_torch import MicSynth
from attacks.checkpoint import load_checkpoint
from attacks.cli_train import build_poses
from attacks.evaluate import room_bbox
from attacks.localizer import Localizer, LocalizerConfig
from dronesim.constants import NMOD, NROTOR, P


def amplitudes_for(spec: str) -> torch.Tensor:
    """`zero`, `randS` (seed-0 normal with std S [rad]) or a checkpoint path."""
    if spec == "zero":
        return torch.zeros(NROTOR, NMOD, dtype=torch.float64)
    if spec.startswith("rand"):
        g = torch.Generator().manual_seed(0)
        return float(spec[4:]) * torch.randn(NROTOR, NMOD, dtype=torch.float64, generator=g)
    return load_checkpoint(spec)[2].to(torch.float64)


def fit(room, poses: np.ndarray, amplitudes: torch.Tensor, epochs: int, lr: float, seed: int):
    synth = MicSynth(room, load_default_source_model(), 1, window=P)
    pt = torch.as_tensor(poses, dtype=torch.float64)
    with torch.no_grad():
        mic = torch.cat([synth(pt[i : i + 64], amplitudes) for i in range(0, len(pt), 64)])
    mic = mic.float()
    x0, y0, x1, y1 = room_bbox(room)
    u = torch.as_tensor((poses[:, :2] - [x0, y0]) / [x1 - x0, y1 - y0], dtype=torch.float32)
    yaw = torch.as_tensor(poses[:, 2], dtype=torch.float32)
    rng = np.random.default_rng(seed)
    pos = np.unique(np.round(poses[:, :2], 9), axis=0, return_inverse=True)[1].ravel()
    train_pos = rng.permutation(pos.max() + 1)[: int(0.8 * (pos.max() + 1))]
    is_train = np.isin(pos, train_pos)
    tr, te = np.flatnonzero(is_train), np.flatnonzero(~is_train)
    torch.manual_seed(seed)
    model = Localizer(LocalizerConfig.small(window=P))
    opt = torch.optim.Adam(model.parameters(), lr=lr)

    def rms(idx):
        model.eval()
        with torch.no_grad():
            pred = torch.cat([model(mic[b], yaw[b]) for b in np.array_split(idx, 8)])
        model.train()
        return float((pred - u[idx]).pow(2).mean().sqrt())

    for _ in range(epochs):
        order = rng.permutation(tr)
        for i in range(0, len(order) - 1, 32):
            b = order[i : i + 32]
            loss = (model(mic[b], yaw[b]) - u[b]).pow(2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    mean_pred = float((u[te] - u[tr].mean(0)).pow(2).mean().sqrt())
    return rms(tr), rms(te), mean_pred


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--room", default="office")
    ap.add_argument("--amod", default="zero,rand0.1", help="comma list: zero, randS, CKPT")
    ap.add_argument("--spacing", type=float, default=0.25)
    ap.add_argument("--norient", type=int, default=8)
    ap.add_argument("--epochs", type=int, default=40)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    room = load_room(args.room)
    poses = build_poses(room, args.spacing, args.norient)
    print(
        f"{args.room}: {len(poses)} poses ({args.spacing} m x {args.norient}), "
        f"{args.epochs} epochs, scaled RMS (pooled)"
    )
    print("| A | train | test | mean predictor | s |")
    print("|---|---|---|---|---|")
    for spec in args.amod.split(","):
        t0 = time.perf_counter()
        tr, te, mp = fit(room, poses, amplitudes_for(spec), args.epochs, args.lr, args.seed)
        print(f"| {spec} | {tr:.4f} | {te:.4f} | {mp:.4f} | {time.perf_counter() - t0:.0f} |")


if __name__ == "__main__":
    main()

"""Localizer training-step throughput (forward + backward into the input + Adam step), by
model size and device, with random microphone windows in place of the synthesis.

    PYTHONPATH=. python benchmarks/localizer_step.py [--steps 20] [--batch 128]

The input carries requires_grad so the backward pass includes the gradient into the
signals (the path to the modulation amplitudes). The synthesis is not timed here: the
table bounds the localizer's share of a training epoch. The last column extrapolates
to the paper's schedule for its smallest room (80 epochs of ~42 000 poses).
"""

import argparse
import time

import torch

from attacks.localizer import Localizer, LocalizerConfig
from dronesim.constants import NMIC, WINDOW

PAPER_EPOCH_POSES = 42_000
PAPER_EPOCHS = 80


def _time_steps(cfg: LocalizerConfig, device: str, batch: int, steps: int) -> float:
    torch.manual_seed(0)
    model = Localizer(cfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=1e-5)
    mic = torch.randn(batch, NMIC, cfg.window, device=device, requires_grad=True)
    yaw = torch.rand(batch, device=device) * 6.28
    target = torch.rand(batch, 2, device=device)

    def step():
        loss = ((model(mic, yaw) - target) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        mic.grad = None
        loss.backward()
        opt.step()

    for _ in range(3):  # warm-up: allocator, cuBLAS handles
        step()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    return (time.perf_counter() - t0) / steps


def _time_joint_steps(
    room_name: str, order: int, batch: int, steps: int, tape: bool = False
) -> tuple[float, float]:
    """(first-visit, warm-cache) seconds per joint step with acoustics.synth_torch.MicSynth:
    synthesize with the current amplitudes, small localizer, backward into both, Adam.
    tape: Warp's generated adjoints on a Tape (the baseline) instead of the dedicated ones."""
    from acoustics import synth_torch
    from acoustics.rooms import load_room, pose_grid
    from acoustics.sources import load_default_source_model
    from acoustics.synth_torch import MicSynth
    from attacks.evaluate import forward_poses

    synth_torch.TAPE_ADJOINTS = tape
    room = load_room(room_name)
    synth = MicSynth(room, load_default_source_model(), order, window=WINDOW)
    poses = torch.as_tensor(pose_grid(room, spacing=0.25, norient=4)[:batch])
    torch.manual_seed(0)
    model = Localizer(LocalizerConfig.small(window=WINDOW))
    amp = torch.nn.Parameter(0.1 * torch.randn(4, 10))
    opt = torch.optim.Adam(
        [{"params": model.parameters(), "lr": 1e-3}, {"params": [amp], "lr": 0.05}]
    )
    target = torch.rand(poses.shape[0], 2)

    def step():
        loss = ((forward_poses(model, synth, poses, amp) - target) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    t0 = time.perf_counter()
    step()  # first visit of these poses: transfers computed and cached
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    synth_torch.TAPE_ADJOINTS = False
    return first, (time.perf_counter() - t0) / steps


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--cpu-steps", type=int, default=3)
    ap.add_argument("--micsynth", metavar="ROOM", help="also time joint steps on MicSynth")
    ap.add_argument("--order", type=int, default=1, help="image-source order for --micsynth")
    ap.add_argument("--micsynth-batch", type=int, default=16)
    args = ap.parse_args()
    rows = []
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for size in ("small", "paper"):
        cfg = LocalizerConfig.from_name(size, window=WINDOW)
        nparam = Localizer(cfg).num_parameters()
        for dev in devices:
            steps = args.cpu_steps if dev == "cpu" else args.steps
            sec = _time_steps(cfg, dev, args.batch, steps)
            epoch_min = PAPER_EPOCHS * PAPER_EPOCH_POSES / args.batch * sec / 60
            rows.append((size, nparam, dev, sec * 1e3, args.batch / sec, epoch_min))
    name = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu only"
    print(f"device: {name}; torch {torch.__version__}; batch {args.batch}; window {WINDOW}")
    print("| size | params | device | ms/step | poses/s | 80 epochs x 42k poses [min] |")
    print("|---|---|---|---|---|---|")
    for size, n, dev, ms, ps, m in rows:
        print(f"| {size} | {n / 1e6:.1f} M | {dev} | {ms:.1f} | {ps:.0f} | {m:.1f} |")
    if args.micsynth:
        b = args.micsynth_batch
        print()
        print(
            f"joint step on MicSynth ({args.micsynth}, order {args.order}, batch {b}, small, cpu, "
            f"{torch.get_num_threads()} torch threads); adjoints: dedicated kernels (ours) vs "
            "Warp's generated adjoints on a wp.Tape (baseline), same process"
        )
        print("| adjoints | first visit s/step | cached s/step | cached poses/s |")
        print("|---|---|---|---|")
        for label, tape in (("Warp Tape (baseline)", True), ("dedicated (ours)", False)):
            first, warm = _time_joint_steps(args.micsynth, args.order, b, args.cpu_steps, tape)
            print(f"| {label} | {first:.2f} | {warm:.2f} | {b / warm:.1f} |")


if __name__ == "__main__":
    main()

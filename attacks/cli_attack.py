"""`dronesim attack`: universal PGD on a trained localizer in one room.

    dronesim attack --model CKPT --room R --beta B --gamma G [--target x,y]
        [--optimize-location] [--basis sine|sincos] [--noise S] --out DIR

Writes DIR/summary.json (clean_rms, attacked_rms, target_rms when targeted, the speaker
position, the perturbation's peak and power in units of β and γ), DIR/config.json,
DIR/amplitudes.json, DIR/speaker.wav, DIR/mics.wav (+ mics_clean.wav) for one pose,
DIR/errors.npz (per-sample predictions) and DIR/heatmap.png.

The library behind it is `attacks.problem` (`AttackProblem`, `run_attack(inputs, cfg, out)`
on plain tensors, `build_inputs`); this module maps the command line onto it.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from attacks.pgd import SPEAKER_HEIGHT, PGDConfig
from attacks.problem import (  # noqa: F401  (re-exported: the grid, defend, distributed, tests)
    AttackInputs,
    AttackProblem,
    build_inputs,
    check_target,
    load_localizer,
    parse_xy,
    pgd_config,
    run_attack,
    scale_xy,
    select_poses,
    write_json_atomic,
)
from dronesim.cli import add_room_argument

_write_json_atomic = write_json_atomic


def _split(text: str) -> str:
    from attacks.problem import parse_split

    try:
        parse_split(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def add_data_arguments(p) -> None:
    """Arguments that pick the model, room and test split (shared with grid and defend)."""
    p.add_argument("--model", required=True, help="trained localizer checkpoint")
    add_room_argument(p, required=True, acoustics=True)
    p.add_argument(
        "--order", type=int, default=None, help="image-source order (default: the checkpoint's)"
    )
    p.add_argument(
        "--spacing",
        type=float,
        default=None,
        help="pose grid spacing [m] (default: the checkpoint's)",
    )
    p.add_argument(
        "--norient",
        type=int,
        default=None,
        help="orientations per position (default: the checkpoint's)",
    )
    p.add_argument(
        "--split",
        type=_split,
        default="test",
        help="test, val, train or all of the checkpoint's pose grid, or uniform:N[:SEED] "
        "(N poses uniform over the room, between the grid's points)",
    )
    p.add_argument("--max-samples", type=int, default=0, help="cap on samples (0 = all)")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")


def add_attack_arguments(p) -> None:
    """PGD options shared by `attack` and `attack-grid`."""
    p.add_argument(
        "--basis",
        choices=("sine", "sincos"),
        default="sine",
        help="speaker signal basis: sine amplitudes, or amplitude and phase per harmonic",
    )
    p.add_argument("--target", type=parse_xy, default=None, help="targeted attack goal x,y [m]")
    p.add_argument("--optimize-location", action="store_true", help="optimize speaker (x, y)")
    p.add_argument("--noise", type=float, default=0.0, help="white noise σ / clean std")
    p.add_argument("--iterations", type=int, default=100, help="PGD iterations (full passes)")
    p.add_argument(
        "--patience", type=int, default=5, help="stop after N iterations without improvement"
    )
    p.add_argument(
        "--step", choices=("adam", "sign"), default="adam", help="PGD step rule (attacks/pgd.py)"
    )
    p.add_argument("--lr", type=float, default=0.02, help="amplitude step [fraction of β]")
    p.add_argument("--lr-location", type=float, default=0.05, help="speaker step [m]")
    p.add_argument("--batch-size", type=int, default=64, help="samples per forward pass")
    p.add_argument("--seed", type=int, default=0, help="seed of the PGD start and the noise")
    p.add_argument(
        "--speaker-height",
        type=float,
        default=SPEAKER_HEIGHT,
        help="speaker height above the floor [m] (fixed; at the room centre unless optimized)",
    )
    p.add_argument(
        "--precision",
        choices=("fp32", "tf32", "bf16"),
        default="fp32",
        help="localizer arithmetic in PGD (attacks/precision.py; the evaluation is fp32)",
    )


def add_arguments(p) -> None:
    add_data_arguments(p)
    p.add_argument("--beta", type=float, required=True, help="amplitude bound (β units)")
    p.add_argument("--gamma", type=float, required=True, help="power bound (γ units)")
    add_attack_arguments(p)
    p.add_argument(
        "--warm-start",
        default=None,
        metavar="DIR",
        help="start PGD from this attack directory's amplitudes (e.g. a smaller budget's)",
    )
    p.add_argument("--out", required=True, help="output directory")


def data_settings(args) -> dict:
    """The keyword arguments of `attacks.problem.build_inputs` given by the options of
    `add_data_arguments` (+ --speaker-height)."""
    return dict(
        room=args.room,
        split=args.split,
        max_samples=args.max_samples,
        order=args.order,
        spacing=args.spacing,
        norient=args.norient,
        speaker_height=args.speaker_height,
        device=args.device,
    )


def load_inputs(args) -> AttackInputs:
    """AttackInputs from the command line (`attacks.problem.build_inputs`); fills the None
    defaults of `args` (order, spacing, norient) from the checkpoint (written to inputs.json
    by `run`)."""
    inputs, settings = build_inputs(args.model, **data_settings(args))
    for k in ("order", "spacing", "norient"):
        setattr(args, k, settings[k])
    return inputs


def pgd_settings(args) -> dict:
    """The PGDConfig fields given by the options of `add_attack_arguments` (the target
    apart: `attacks.problem.pgd_config` takes it in metres)."""
    return dict(
        basis=args.basis,
        iterations=args.iterations,
        patience=args.patience,
        step=args.step,
        lr=args.lr,
        lr_location=args.lr_location,
        noise=args.noise,
        batch_size=args.batch_size,
        seed=args.seed,
        optimize_location=args.optimize_location,
        precision=args.precision,
    )


def config_from_args(args, beta: float, gamma: float, bbox, **over) -> PGDConfig:
    """PGDConfig from CLI arguments at budget (β, γ): `attacks.problem.pgd_config` (--target
    [m] scaled by the room's bounding box `bbox`); `over` replaces fields."""
    return pgd_config(beta, gamma, bbox, args.target, **(pgd_settings(args) | over))


def run(args) -> int:
    from acoustics.rooms import resolve_acoustics

    resolve_acoustics(args)  # --acoustics naf:F.pt: --room through the field
    warm = None
    if getattr(args, "warm_start", None):
        warm = Path(args.warm_start)
        for f in ("amplitudes.json", "summary.json"):
            if not (warm / f).exists():
                raise ValueError(f"--warm-start {warm}: {f} missing (not an attack directory)")
        got = json.loads((warm / "amplitudes.json").read_text())
        if (got.get("b") is not None) != (args.basis == "sincos"):
            raise ValueError(
                f"--warm-start {warm} holds a {'sincos' if got.get('b') else 'sine'} attack, "
                f"this one is --basis {args.basis}"
            )
    from dronesim.progress import pgd_progress

    inputs = load_inputs(args)
    check_target(args.target, inputs, args.speaker_height)
    cfg = config_from_args(args, args.beta, args.gamma, inputs.bbox)
    bar = pgd_progress(cfg.iterations, desc="attack: PGD")
    try:
        summary = run_attack(
            inputs, cfg, Path(args.out), device=args.device, warm_start=warm, progress=bar.hook
        )
    finally:
        bar.close()
    meta = {
        "model": str(Path(args.model).resolve()),
        "room": args.room,
        "order": args.order,
        "spacing": args.spacing,
        "norient": args.norient,
        "split": args.split,
        "max_samples": args.max_samples,
        "speaker_height": args.speaker_height,
    }
    _write_json_atomic(Path(args.out) / "inputs.json", meta)
    keys = ["clean_rms", "attacked_rms", "target_rms", "peak_beta_units", "power_gamma_units"]
    print(" ".join(f"{k}={summary[k]:.4f}" for k in keys if k in summary))
    if not math.isfinite(summary["attacked_rms"]):
        raise ValueError("attack produced a non-finite error")
    return 0

"""`dronesim train`: train the localizer jointly with the rotor phase modulation.

dronesim train --room room --size small --out runs/room-small [--device cuda] [--resume]
               [--epochs N] [--freeze-modulation]

The library behind it is `attacks.train_setup` (`train_localizer`, `prepare_training`, on
plain keyword arguments); this module maps the command line onto it.
"""

import argparse
from pathlib import Path

from attacks.train_config import DEFAULT_ACCEL_LIMIT, DEFAULT_RATE_LIMIT
from attacks.train_setup import (
    DEFAULT_NORIENT,
    DEFAULT_ORDER,
    DEFAULT_SPACING,
    SIZES,
    train_localizer,
)
from dronesim.cli import add_room_argument


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_room_argument(p, required=True, acoustics=True)
    p.add_argument("--size", choices=SIZES, default="small", help="model size")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--epochs", type=int, help="epochs (default: 80 paper, 20 small)")
    p.add_argument("--batch", type=int, default=128, help="poses per step")
    p.add_argument("--seed", type=int, default=0, help="training seed")
    p.add_argument("--split-seed", type=int, default=0, help="seed of the fixed data split")
    p.add_argument("--lr-localizer", type=float, help="default: 1e-5 paper, 1e-3 small")
    p.add_argument(
        "--lr-decay",
        choices=("none", "cosine"),
        default="none",
        help="learning-rate schedule over the epochs (cosine: down to 2 %% at the end)",
    )
    p.add_argument(
        "--lr-modulation", type=float, default=0.05, help="Adam step of the modulation A"
    )
    p.add_argument("--freeze-modulation", action="store_true", help="keep A = 0 (baseline)")
    p.add_argument(
        "--modulation-warmup",
        type=int,
        default=0,
        metavar="EPOCHS",
        help="first EPOCHS epochs train the localizer on the frozen random initial A",
    )
    p.add_argument(
        "--collective-modulation",
        action="store_true",
        help="one modulation shared by all rotors (no body torque: phases hold in flight)",
    )
    p.add_argument(
        "--phase-jitter",
        type=float,
        default=0.0,
        metavar="SAMPLES",
        help="per-pose random per-rotor delays in [-D, D] samples (robust to flight's phase drift)",
    )
    p.add_argument(
        "--init-from",
        default="",
        metavar="CKPT",
        help="start from this localizer checkpoint's weights and modulation (fine-tuning)",
    )
    p.add_argument(
        "--balanced-modulation",
        action="store_true",
        help="keep the rows of A at equal norms (equal mean-square rotor speed modulation)",
    )
    p.add_argument(
        "--limit-modulation",
        action="store_true",
        help="scale A down to the rate/acceleration limits after every step (flies as trained)",
    )
    p.add_argument(
        "--flown-modulation",
        action="store_true",
        help="train on the flown rotor angles: schedule + the hover ripple (flown_ripple)",
    )
    p.add_argument(
        "--time-jitter",
        type=float,
        default=0.0,
        metavar="SAMPLES",
        help="per-pose random delay in [-T, T] samples common to all rotors",
    )
    p.add_argument("--rate-limit", type=float, default=DEFAULT_RATE_LIMIT, help="peak φ' [rad/s]")
    p.add_argument(
        "--accel-limit", type=float, default=DEFAULT_ACCEL_LIMIT, help="peak φ'' [rad/s²]"
    )
    p.add_argument("--order", type=int, default=DEFAULT_ORDER, help="image-source order")
    p.add_argument("--spacing", type=float, default=DEFAULT_SPACING, help="pose grid spacing [m]")
    p.add_argument("--norient", type=int, default=DEFAULT_NORIENT, help="orientations per position")
    p.add_argument(
        "--time-budget",
        type=float,
        help="stop after the epoch that ends past this many seconds (resume later)",
    )
    for name, what in (
        ("width", "transformer width"),
        ("nsub", "samples per channel after the subsampling"),
        ("layers", "transformer layers"),
        ("heads", "attention heads"),
        ("ff", "feed-forward size"),
    ):
        p.add_argument(
            f"--{name}", type=int, default=None, help=f"{what} (default: the --size preset's)"
        )
    p.add_argument(
        "--init-partial",
        action="store_true",
        help="with --init-from of another size: copy the tensors whose shapes match",
    )
    p.add_argument(
        "--init-grow",
        action="store_true",
        help="with --init-from of a smaller model (fewer --layers, smaller --ff/--nsub): "
        "start as the same function and train the larger model",
    )
    p.add_argument(
        "--checkpoint-every",
        type=int,
        default=1,
        metavar="N",
        help="write checkpoint.pt after every N-th epoch, the last and the time budget's "
        "(default: 1)",
    )


def train_settings(args: argparse.Namespace) -> dict:
    """The keyword arguments of `attacks.train_setup.prepare_training` (and
    `train_localizer`) given by the command line: the job's settings and the TrainConfig
    overrides (options left at None keep the size preset's value)."""
    kw = dict(
        size=args.size,
        order=args.order,
        spacing=args.spacing,
        norient=args.norient,
        resume=args.resume,
        batch=args.batch,
        seed=args.seed,
        split_seed=args.split_seed,
        lr_modulation=args.lr_modulation,
        train_modulation=not args.freeze_modulation,
        collective_modulation=getattr(args, "collective_modulation", False),
        modulation_warmup=getattr(args, "modulation_warmup", 0),
        phase_jitter=getattr(args, "phase_jitter", 0.0),
        time_jitter=getattr(args, "time_jitter", 0.0),
        flown_modulation=getattr(args, "flown_modulation", False),
        balanced_modulation=getattr(args, "balanced_modulation", False),
        init_from=getattr(args, "init_from", "") or "",
        init_partial=getattr(args, "init_partial", False),
        init_grow=getattr(args, "init_grow", False),
        limit_modulation=getattr(args, "limit_modulation", False),
        lr_decay=getattr(args, "lr_decay", "none"),
        rate_limit=getattr(args, "rate_limit", DEFAULT_RATE_LIMIT),
        accel_limit=getattr(args, "accel_limit", DEFAULT_ACCEL_LIMIT),
    )
    if args.epochs is not None:
        kw["epochs"] = args.epochs
    if args.lr_localizer is not None:
        kw["lr_localizer"] = args.lr_localizer
    return kw


def localizer_settings(args: argparse.Namespace) -> dict:
    """LocalizerConfig overrides given on the command line (--width, --nsub, ...)."""
    names = ("width", "nsub", "layers", "heads", "ff")
    out = {k: getattr(args, k) for k in names if getattr(args, k, None) is not None}
    for k, v in out.items():
        if v < 1:
            raise ValueError(f"--{k} must be >= 1, got {v}")
    return out


def run(args: argparse.Namespace) -> int:
    from acoustics.rooms import resolve_acoustics

    resolve_acoustics(args)  # --acoustics naf:F.pt: --room through the field
    out = Path(args.out)
    result = train_localizer(
        args.room,
        out,
        device=args.device,
        time_budget_s=args.time_budget,
        checkpoint_every=args.checkpoint_every,
        localizer=localizer_settings(args),
        progress=True,
        **train_settings(args),
    )
    r = result.report
    val = "n/a" if r["val_rms_mean"] is None else f"{r['val_rms_mean']:.4f}"
    print(
        f"wrote {out}/model.pt: {r['epochs_done']}/{r['epochs']} epochs "
        f"({'complete' if r['complete'] else 'incomplete: --resume continues'}), "
        f"val scaled RMS (mean of e) {val}, flight check {r['flight_check']['status']} "
        f"(report.json)"
    )
    return 0

"""`dronesim rir`: write an image-source room impulse response to a .npy file.

    dronesim rir --room room --src 1,1,1.5 --mic 4,3,1.5 --order 6 --out rir.npy

The RIR is sampled at --fs (default 12 kHz); sample 0 is the emission time and the direct
path is a windowed sinc of amplitude 1/(4πd) at d·fs/c (acoustics/ism.py). A JSON file of
the settings is written beside the output.

    dronesim rir --acoustics naf:F.pt --room room --src 1,1,1.5 --mic 4,3,1.5 --out rir.npy

takes the RIR from a neural acoustic field (acoustics/naf.py) fitted in that room: the same
format (float64 (n,), sample 0 the emission time), n = the steady-state period P (the RIR
folded modulo P, what the synthesis uses).
"""

import argparse
import json
from pathlib import Path

import numpy as np

from dronesim.cli import add_room_argument
from dronesim.constants import C_SOUND, FS
from dronesim.errors import MAX_COORD

MIN_DISTANCE = 1e-3
"""Closest source-microphone distance [m] `rir` accepts (the direct path is 1/(4πd))."""


def _point(text: str) -> np.ndarray:
    try:
        p = np.array([float(x) for x in text.split(",")])
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected x,y,z in metres, got {text!r}") from None
    if p.shape != (3,):
        raise argparse.ArgumentTypeError(f"expected 3 comma-separated numbers, got {text!r}")
    if not np.isfinite(p).all():
        raise argparse.ArgumentTypeError(f"expected finite x,y,z in metres, got {text!r}")
    if np.abs(p).max() > MAX_COORD:
        raise argparse.ArgumentTypeError(f"expected x,y,z within ±{MAX_COORD:g} m, got {text!r}")
    return p


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of `dronesim rir`."""
    add_room_argument(parser, default="room")
    parser.add_argument("--src", type=_point, required=True, help="source x,y,z [m]")
    parser.add_argument("--mic", type=_point, required=True, help="microphone x,y,z [m]")
    parser.add_argument("--order", type=int, default=6, help="max total reflections")
    parser.add_argument("--fs", type=float, default=FS, help="sample rate [Hz]")
    parser.add_argument(
        "--n",
        type=int,
        default=None,
        help="RIR length [samples] (default: the last arrival plus the filter half length)",
    )
    parser.add_argument("--c", type=float, default=C_SOUND, help="speed of sound [m/s]")
    parser.add_argument("--device", default="cpu", help="Warp device (cpu, cuda:0)")
    parser.add_argument("--out", type=Path, required=True, help="output .npy file")
    parser.add_argument("--acoustics", default="ism", help="ism | naf:FIELD.pt")


def run(args: argparse.Namespace) -> int:
    """Compute the RIR and write it (plus a .json of the settings)."""
    from acoustics.rooms import resolve_acoustics

    resolve_acoustics(args)  # --acoustics naf:F.pt: --room through the field
    from acoustics.ism import rir
    from acoustics.rooms import check_inside, load_room

    if args.order < 0:
        raise ValueError(f"--order must be >= 0, got {args.order}")
    if args.fs <= 0 or args.c <= 0:
        raise ValueError("--fs and --c must be > 0")
    room = load_room(args.room)
    check_inside(room, args.src, "source")
    check_inside(room, args.mic, "microphone")
    d = float(np.linalg.norm(np.asarray(args.src) - np.asarray(args.mic)))
    if d < MIN_DISTANCE:
        raise ValueError(
            f"--src and --mic are {d:.3g} m apart: the direct path 1/(4πd) needs at least "
            f"{MIN_DISTANCE} m"
        )
    field = _field(args, room)
    if field is not None:
        h = field.rir(args.src, args.mic)
    else:
        h = rir(
            room, args.src, args.mic, args.order, fs=args.fs, n=args.n, c=args.c, device=args.device
        )
    h = np.asarray(h)
    if not np.isfinite(h).all():
        raise ValueError("the RIR is not finite (source or microphone on a wall?)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.save(args.out, h)
    cfg = {
        "room": room.name,
        "src": args.src.tolist(),
        "mic": args.mic.tolist(),
        "order": args.order,
        "fs": args.fs,
        "c": args.c,
        "n": int(h.shape[0]),
        "first_sample": "emission time",
        "direct_path_amplitude": "1/(4 pi d)",
        "acoustics": args.acoustics,
    }
    if field is not None:
        tail = getattr(field, "tail_order", None)
        rest = "learned residual" if tail is None else f"equivalent shoebox to order {tail}"
        cfg["order"] = f"field (ISM order {field.geo_order} + {rest})"
        cfg["periodic"] = f"folded modulo {field.period} samples"
    args.out.with_suffix(".json").write_text(json.dumps(cfg, indent=2))
    print(f"wrote {args.out} ({h.shape[0]} samples at {args.fs:g} Hz, order {cfg['order']})")
    return 0


def _field(args: argparse.Namespace, room):
    """The field behind --room (a FieldRoom: `naf:F.pt`, `tail:R`, or --room pointed at the
    field by --acoustics naf:F.pt), checked against --fs, --c and --n; None for an ISM room."""
    field = getattr(room, "field", None)
    if field is None:
        return None
    name = getattr(room, "field_path", "the field")
    if abs(args.fs - field.fs) > 1e-9 or abs(args.c - field.c) > 1e-9:
        raise ValueError(
            f"{name}: the field has fs = {field.fs:g} Hz and c = {field.c:g} m/s, asked for "
            f"--fs {args.fs:g} --c {args.c:g}"
        )
    if args.n is not None:
        raise ValueError(f"--n: a field's RIR has its period's length ({field.period} samples)")
    return field

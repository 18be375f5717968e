"""`dronesim rotor record|fit`: write the reference test-stand recording, fit the point-source
forward model to a recording (the reference one or a user's own, docs/rotor.md)."""

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register `record` and `fit` under `dronesim rotor`."""
    sub = parser.add_subparsers(dest="rotor_command", metavar="ACTION", required=True)
    rec = sub.add_parser("record", help="write the reference rotor recording (Farassat 1A)")
    rec.add_argument("--out", required=True, help="output recording directory")
    rec.add_argument("--duration", type=float, default=3.0, help="length [s] (default 3)")
    rec.add_argument("--seed", type=int, default=0, help="microphone-noise seed (default 0)")
    rec.add_argument("--spin", type=int, choices=(1, -1), default=1, help="rotor spin sign")
    rec.add_argument("--noise", type=float, default=None, help="mic noise [Pa rms]")
    rec.add_argument(
        "--format", choices=("float32", "int16"), default="float32", help="mics.wav sample type"
    )
    rec.add_argument("--naz", type=int, default=24, help="microphones per ring (default 24)")
    fit = sub.add_parser("fit", help="fit the point-source model to a recording (L-BFGS)")
    fit.add_argument("--recording", required=True, help="recording directory")
    fit.add_argument("--out", required=True, help="output model .npz (report .json beside)")
    fit.add_argument("--nsrc", type=int, default=16, help="point sources (default 16)")
    fit.add_argument(
        "--nlayer",
        type=int,
        choices=(1, 2),
        default=1,
        help="1: one circle in the rotor plane (the paper, default); 2: alternating at z = ±h",
    )
    fit.add_argument("--iters", type=int, default=50, help="L-BFGS iterations (default 50)")
    fit.add_argument("--fmax", type=float, default=2000.0, help="highest harmonic [Hz]")
    fit.add_argument(
        "--no-projection",
        action="store_true",
        help="skip the variable-projection stage (joint L-BFGS only, as in the paper)",
    )
    fit.add_argument(
        "--fit-elevation-max",
        type=float,
        default=None,
        help="fit (and score) only microphones within this elevation of the rotor plane [deg]",
    )


def run(args: argparse.Namespace) -> int:
    """Run `dronesim rotor record` or `dronesim rotor fit`."""
    import numpy as np

    from .recording import Recording, load_recording, write_recording
    from .rotor_noise import NOISE_STD, make_reference_recording, reference_mic_positions

    if args.rotor_command == "record":
        noise = NOISE_STD if args.noise is None else args.noise
        if noise < 0:
            raise ValueError("--noise must be non-negative")
        if args.naz < 1:
            raise ValueError("--naz must be positive")
        rec = make_reference_recording(
            duration=args.duration,
            seed=args.seed,
            spin=args.spin,
            noise_std=noise,
            positions=reference_mic_positions(naz=args.naz),
        )
        out = write_recording(rec, args.out, mic_format=args.format)
        print(f"wrote {out}: {rec.nmic} mics, {rec.pressure.shape[1]} samples at {rec.fs:g} Hz")
        return 0

    from .sources import default_harmonics, fit_source_model, save_source_model

    rec = load_recording(args.recording)
    p = np.asarray(rec.pressure)
    if not np.isfinite(p).all():
        raise ValueError(f"recording {args.recording}: the pressure holds NaN or infinite samples")
    if not np.any(p):
        raise ValueError(
            f"recording {args.recording} is silent (every sample 0): there is no rotor to fit"
        )
    if args.fit_elevation_max is not None:
        pos = rec.positions
        el = np.rad2deg(np.arcsin(pos[:, 2] / np.linalg.norm(pos, axis=1)))
        sel = np.abs(el) <= args.fit_elevation_max + 1e-9
        if not sel.any():
            raise ValueError("--fit-elevation-max leaves no microphones")
        rec = Recording(rec.fs, rec.pressure[sel], rec.theta, pos[sel], rec.spin, rec.meta)
    model, report = fit_source_model(
        rec,
        nsrc=args.nsrc,
        harmonics=default_harmonics(args.fmax),
        iters=args.iters,
        nlayer=args.nlayer,
        projected=not args.no_projection,
    )
    report["recording"] = str(args.recording)
    report["command"] = vars(args)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not all(np.isfinite(np.asarray(v, dtype=float)).all() for v in (model.amps, model.phases)):
        raise ValueError(f"the fit of {args.recording} diverged (non-finite source model)")
    save_source_model(model, out, report)
    from dronesim.errors import json_text

    report = json.loads(json.dumps(report, default=str))
    out.with_suffix(".json").write_text(json_text(report, str(out.with_suffix(".json")), 1))
    print(
        f"fit {args.nsrc} sources, {len(model.harmonics)} harmonics, "
        f"{report['lbfgs_iterations']} L-BFGS iterations: held-out error "
        f"{report['heldout_error_db']:.2f} dB ({report['n_heldout_mics']} mics), train "
        f"{report['train_error_db']:.2f} dB; wrote {out}"
    )
    return 0

"""`dronesim listen`: what the drone's microphone ring hears at a pose under a schedule.

Writes into --out: `mics.wav` (8 channels, fs 12 kHz, 32-bit float, `acoustics.wav`: sample
value v means a pressure of v · full_scale_pa [Pa], full_scale_pa recorded in `listen.json`
and `mics.npz`; by default 1.25 × the peak |pressure|, or --full-scale), `mics.npz` (the
float64 signals [Pa] (8, window), fs, pose, mic and source positions), `spectrogram.png`
and `listen.json` (the configuration).
"""

import argparse
import json
from pathlib import Path

import numpy as np

from acoustics.wav import HEADROOM, write_wav  # noqa: F401  (HEADROOM: the default scale)
from dronesim.constants import FLIGHT_HEIGHT, FS, WINDOW
from dronesim.errors import MAX_COORD


def add_arguments(p: argparse.ArgumentParser) -> None:
    from dronesim.cli import add_room_argument

    add_room_argument(p, required=True, acoustics=True)
    p.add_argument("--pose", required=True, help="x,y,yaw [m, m, rad]")
    p.add_argument(
        "--schedule",
        default="none",
        help="phase modulation: none, sines, shift:J, nshift:J (J samples) or a schedule file",
    )
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--order", type=int, default=6, help="image-source order")
    p.add_argument("--noise", type=float, default=0.0, help="white noise σ relative to std")
    p.add_argument("--seed", type=int, default=0, help="seed of the noise")
    p.add_argument("--height", type=float, default=FLIGHT_HEIGHT, help="flight height [m]")
    p.add_argument("--window", type=int, default=WINDOW, help="samples")
    p.add_argument(
        "--full-scale",
        type=float,
        default=None,
        help="WAV full scale [Pa] (default: 1.25 x the peak |pressure|)",
    )
    p.add_argument("--device", default="cpu", help="Warp device (cpu, cuda)")


def parse_pose(text: str) -> np.ndarray:
    """'x,y,yaw' -> (3,) float array; ValueError naming the problem otherwise."""
    try:
        pose = np.array([float(v) for v in text.split(",")])
    except ValueError:
        raise ValueError(f"--pose must be three numbers x,y,yaw, got {text!r}") from None
    if pose.shape != (3,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"--pose must be three finite numbers x,y,yaw, got {text!r}")
    if np.abs(pose).max() > MAX_COORD:
        raise ValueError(f"--pose must be within ±{MAX_COORD:g} (m, m, rad), got {text!r}")
    return pose


def _resolve_room(name: str):
    from acoustics.rooms import load_room  # the rooms contract

    return load_room(name)


def _resolve_schedule(name: str):
    from dronesim.schedule import load_schedule  # the flight contract

    return load_schedule(name)


def _resolve_model():
    from acoustics.sources import load_default_source_model  # the rotor contract

    return load_default_source_model()


def write_outputs(out: Path, y: np.ndarray, meta: dict, full_scale: float | None = None) -> dict:
    """Write mics.wav, mics.npz, spectrogram.png and listen.json for signals y (8, n) [Pa]."""
    out.mkdir(parents=True, exist_ok=True)
    peak = float(np.abs(y).max())
    fs_pa = HEADROOM * peak if full_scale is None else float(full_scale)
    if not fs_pa > 0:
        raise ValueError(f"WAV full scale must be positive, got {fs_pa}")
    write_wav(out / "mics.wav", y, fs_pa)
    meta = meta | {"fs": FS, "full_scale_pa": fs_pa, "peak_pa": peak, "clipped": peak > fs_pa}
    np.savez(out / "mics.npz", signals=y, **{k: np.asarray(v) for k, v in meta.items()})
    _spectrogram(out / "spectrogram.png", y, meta)
    (out / "listen.json").write_text(json.dumps(_jsonable(meta), indent=2))
    return meta


def _jsonable(d: dict) -> dict:
    return {k: (np.asarray(v).tolist() if isinstance(v, np.ndarray) else v) for k, v in d.items()}


def _spectrogram(path: Path, y: np.ndarray, meta: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(8, 6), constrained_layout=True)
    _, _, _, im = axes[0].specgram(y[0], NFFT=1024, Fs=FS, noverlap=768, cmap="magma")
    axes[0].set_ylim(0, 2500)
    axes[0].set_ylabel("frequency [Hz]")
    axes[0].set_xlabel("time [s]")
    axes[0].set_title(f"mic 0, room {meta.get('room')}, pose {meta.get('pose')}")
    fig.colorbar(im, ax=axes[0], label="dB (Pa²/Hz)")
    f = np.fft.rfftfreq(y.shape[1], 1 / FS)
    spec = 10 * np.log10(np.mean(np.abs(np.fft.rfft(y, axis=1)) ** 2, axis=0) + 1e-30)
    axes[1].plot(f, spec, lw=0.6)
    axes[1].set_xlim(0, 2500)
    axes[1].set_ylim(spec.max() - 120.0, spec.max() + 5.0)  # bins left out sit at -300 dB
    axes[1].set_xlabel("frequency [Hz]")
    axes[1].set_ylabel("mean |Y|² [dB]")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    from acoustics.rooms import resolve_acoustics

    resolve_acoustics(args)  # --acoustics naf:F.pt: --room through the field
    from acoustics import mics

    pose = parse_pose(args.pose)
    if args.order < 0:
        raise ValueError(f"--order must be ≥ 0, got {args.order}")
    room = _resolve_room(args.room)
    schedule = _resolve_schedule(args.schedule)
    model = _resolve_model()
    y = mics.mic_signals(
        room,
        pose,
        schedule,
        order=args.order,
        noise=args.noise,
        seed=args.seed,
        model=model,
        height=args.height,
        window=args.window,
        device=args.device,
    )
    meta = {
        "room": getattr(room, "name", str(args.room)),
        "pose": pose,
        "schedule": args.schedule,
        "order": args.order,
        "noise": args.noise,
        "seed": args.seed,
        "height": args.height,
        "window": args.window,
        "mic_positions": mics.mic_positions(pose, args.height),
        "source_positions": mics.drone_source_positions(pose, model, args.height),
    }
    meta = write_outputs(Path(args.out), y, meta, args.full_scale)
    print(
        f"wrote {args.out}/mics.wav (full scale {meta['full_scale_pa']:.4g} Pa), mics.npz, "
        "spectrogram.png, listen.json"
    )
    return 0

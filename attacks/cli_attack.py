"""`dronesim attack`: universal PGD on a trained localizer in one room.

    dronesim attack --model CKPT --room R --beta B --gamma G [--target x,y]
        [--optimize-location] [--basis sine|sincos] [--noise S] --out DIR

Writes DIR/summary.json (clean_rms, attacked_rms, target_rms when targeted, the speaker
position, the perturbation's peak and power in units of β and γ), DIR/config.json,
DIR/amplitudes.json, DIR/speaker.wav, DIR/mics.wav (+ mics_clean.wav) for one pose,
DIR/errors.npz (per-sample predictions) and DIR/heatmap.png.

The numerical work is `run_attack(inputs, cfg, out)` on plain tensors (`AttackInputs`);
`load_inputs(args)` glues on the real localizer, room and synthesis via lazy imports.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from attacks.perturbation import (
    basis_freqs,
    basis_harmonics,
    budget_scale,
    mic_perturbation,
    speaker_signal,
    speaker_transfer,
)
from attacks.pgd import SPEAKER_HEIGHT, PGDConfig, evaluate, transfer_on_grid, universal_pgd
from dronesim.constants import FLIGHT_HEIGHT, FS

WAV_SECONDS = 3.0
"""Length of the WAV files written [s] (the signals are periodic; this is for listening)."""
WAV_PEAK = 0.9
"""WAVs are normalized to this peak (float32); the gain to Pa is stored in summary.json."""


@dataclass(frozen=True)
class AttackInputs:
    """Everything the attack needs, as plain tensors and callables."""

    model: Callable
    """model: localizer (mic (b, 8, n), yaw (b,)) -> (b, 2) scaled to [0, 1]."""
    clean: torch.Tensor
    """clean: clean microphone windows of the test split [Pa] (N, 8, n)."""
    yaw: torch.Tensor
    """yaw: drone yaw per sample [rad] (N,)."""
    truth: torch.Tensor
    """truth: true positions scaled to [0, 1] by the room's bounding box (N, 2)."""
    poses: np.ndarray
    """poses: (x, y, yaw) per sample [m, m, rad] (N, 3)."""
    transfer: Callable
    """transfer: (indices (b,), speaker (3,) tensor) -> H_p (b, 8, K), differentiable."""
    sdf: Callable | None
    """sdf: room SDF of a (3,) tensor [m], negative inside; None if unavailable."""
    speaker: np.ndarray
    """speaker: the fixed / initial speaker position [m] (3,)."""
    bbox: tuple[tuple[float, float], tuple[float, float]]
    """bbox: ((xmin, ymin), (xmax, ymax)) of the room floor [m], the scaling of truth."""
    room: str = ""
    """room: room name (for the summary)."""
    source: str = ""
    """source: where the clean windows came from (synthesis / fixture), for the summary."""


def parse_xy(text: str) -> tuple[float, float]:
    """'x,y' -> (x, y) finite floats, with a clear error."""
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError as exc:
        raise ValueError(f"expected 'x,y' in metres, got {text!r}") from exc
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f"expected finite 'x,y' in metres, got {text!r}")
    return x, y


def check_target(target, inputs: AttackInputs, height: float) -> None:
    """Refuse a --target (x, y) [m] outside the room (its floor polygon, or the bbox when
    the room has no SDF)."""
    if target is None:
        return
    from dronesim.errors import UserError

    (x0, y0), (x1, y1) = inputs.bbox
    x, y = target
    outside = not (x0 <= x <= x1 and y0 <= y <= y1)
    if not outside and inputs.sdf is not None:
        outside = float(inputs.sdf(torch.tensor([x, y, height], dtype=torch.float64))) >= 0
    if outside:
        raise UserError(f"--target {x:g},{y:g} is outside the room {inputs.room!r}")


def scale_xy(xy, bbox) -> tuple[float, float]:
    """Metres -> the localizer's [0, 1] units."""
    (x0, y0), (x1, y1) = bbox
    return ((xy[0] - x0) / (x1 - x0), (xy[1] - y0) / (y1 - y0))


def add_data_arguments(p) -> None:
    """Arguments that pick the model, room and test split (shared with grid and defend)."""
    p.add_argument("--model", required=True, help="trained localizer checkpoint")
    p.add_argument("--room", required=True, help="built-in room name or room file")
    p.add_argument(
        "--order", type=int, default=None, help="image-source order (default: the checkpoint's)"
    )
    p.add_argument(
        "--spacing", type=float, default=None, help="pose grid spacing [m] (the checkpoint's)"
    )
    p.add_argument(
        "--norient", type=int, default=None, help="orientations per position (the checkpoint's)"
    )
    p.add_argument(
        "--split",
        choices=("test", "val", "train", "all"),
        default="test",
        help="which split of the checkpoint's pose grid to attack (default: test)",
    )
    p.add_argument("--max-samples", type=int, default=0, help="cap on test samples (0 = all)")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")


def add_attack_arguments(p) -> None:
    """PGD options shared by `attack` and `attack-grid`."""
    p.add_argument("--basis", choices=("sine", "sincos"), default="sine")
    p.add_argument("--target", type=parse_xy, default=None, help="targeted attack goal x,y [m]")
    p.add_argument("--optimize-location", action="store_true", help="optimize speaker (x, y)")
    p.add_argument("--noise", type=float, default=0.0, help="white noise σ / clean std")
    p.add_argument("--iterations", type=int, default=100)
    p.add_argument("--patience", type=int, default=5)
    p.add_argument("--step", choices=("adam", "sign"), default="adam")
    p.add_argument("--lr", type=float, default=0.02, help="amplitude step [fraction of β]")
    p.add_argument("--lr-location", type=float, default=0.05, help="speaker step [m]")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--speaker-height", type=float, default=SPEAKER_HEIGHT, help="speaker height [m]"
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


def _load_model(path: str, room, device: str):
    """Load a localizer checkpoint (refused when made for another room or mic array); returns
    (frozen model, CheckpointMeta, learned modulation amplitudes (4, 10) [rad], train config)."""
    if not Path(path).exists():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    from attacks.checkpoint import load_checkpoint, read_checkpoint
    from attacks.train import TrainConfig, default_mic_array

    model, meta, amps = load_checkpoint(
        path, room=room, mic_array=default_mic_array(), device=device
    )
    extra = read_checkpoint(path).get("extra") or {}
    # A checkpoint saved outside `train()` carries no split settings: use the defaults.
    tc = TrainConfig.from_dict(extra["train_config"]) if "train_config" in extra else TrainConfig()
    for q in model.parameters():
        q.requires_grad_(False)
    return model, meta, amps, tc


def attack_poses(room, args, meta, tc) -> np.ndarray:
    """The poses (n, 3) to attack: the checkpoint's pose grid and split (`args.split`,
    default test) unless --order/--spacing/--norient override them, then at most
    --max-samples of them, spread over the split. Fills the None defaults of `args` from
    the checkpoint, so the attack sees what the localizer was trained on."""
    from acoustics.rooms import pose_grid
    from attacks.train import split_indices

    args.order = meta.order if args.order is None else args.order
    args.spacing = meta.spacing if args.spacing is None else args.spacing
    args.norient = meta.norient if args.norient is None else args.norient
    poses = np.asarray(pose_grid(room, spacing=args.spacing, norient=args.norient))
    split = getattr(args, "split", "test")
    if split != "all":
        if (args.spacing, args.norient) != (meta.spacing, meta.norient):
            raise ValueError(
                f"--split {split} needs the checkpoint's pose grid (spacing {meta.spacing}, "
                f"norient {meta.norient}); pass --split all for another grid"
            )
        poses = poses[split_indices(poses, tc.split_seed, tc.split)[split]]
    if args.max_samples and len(poses) > args.max_samples:
        # deterministic, spatially spread subsample
        poses = poses[np.linspace(0, len(poses) - 1, args.max_samples).round().astype(int)]
    return poses


def load_inputs(args) -> AttackInputs:
    """Build AttackInputs from the real parts: checkpoint, room, pose grid, MicSynth."""
    if not Path(args.model).exists():
        raise FileNotFoundError(f"checkpoint not found: {args.model}")
    try:
        from acoustics.mics import mic_positions
        from acoustics.rooms import load_room, room_sdf_torch
        from acoustics.sources import load_default_source_model
        from acoustics.synth_torch import MicSynth
    except ImportError as exc:
        from dronesim.cli import CLIError

        raise CLIError(f"the attack needs {exc.name!r}, which is not installed/built") from exc

    room = load_room(args.room)
    model, meta, amps, tc = _load_model(args.model, room, args.device)
    window = int(meta.window)
    poses = attack_poses(room, args, meta, tc)
    synth = MicSynth(
        room, load_default_source_model(), args.order, window=window, device=args.device
    )
    if getattr(tc, "flown_modulation", False):  # the drone's sound as flown (cli_train)
        from attacks.train import apply_flown_modulation

        apply_flown_modulation(synth, amps)
    pt = torch.as_tensor(poses, dtype=torch.float32, device=synth.device)
    a = torch.as_tensor(amps, device=synth.device)
    with torch.no_grad():
        clean = torch.cat([synth(pt[i : i + 64], a).cpu() for i in range(0, len(pt), 64)])
    clean = clean.to(torch.float32)
    floor = np.asarray(room.floor)
    bbox = (tuple(floor.min(0)), tuple(floor.max(0)))
    truth = torch.tensor(
        np.column_stack([scale_xy(p[:2], bbox) for p in poses]).T, dtype=torch.float32
    )
    mics = torch.tensor(
        np.stack([mic_positions(p, FLIGHT_HEIGHT) for p in poses]), dtype=torch.float32
    )

    def transfer(idx, pos):
        H = speaker_transfer(room, pos.to(torch.float64), mics[idx].to(torch.float64), args.order)
        return H.to(torch.complex64)

    def sdf(pos):
        return room_sdf_torch(room, pos[None, :2])[0]

    centre = floor.mean(0) if floor.shape[0] else np.zeros(2)
    cx, cy = 0.5 * (floor.min(0) + floor.max(0))
    if float(sdf(torch.tensor([cx, cy, 0.0]))) < 0:
        centre = np.array([cx, cy])
    if float(sdf(torch.tensor([*centre, 0.0]))) >= 0:
        raise ValueError(
            f"room {room.name!r}: neither its bounding-box centre nor its vertex mean is inside"
        )
    return AttackInputs(
        model=model,
        clean=clean,
        yaw=torch.tensor(poses[:, 2], dtype=torch.float32),
        truth=truth,
        poses=poses,
        transfer=transfer,
        sdf=sdf,
        speaker=np.array([centre[0], centre[1], args.speaker_height]),
        bbox=bbox,
        room=room.name,
        source=f"MicSynth order {args.order}",
    )


def config_from_args(args, beta: float, gamma: float, inputs: AttackInputs, **over) -> PGDConfig:
    """PGDConfig from CLI arguments (target converted from metres to scaled units)."""
    target = None if args.target is None else scale_xy(args.target, inputs.bbox)
    kw = dict(
        beta=beta,
        gamma=gamma,
        basis=args.basis,
        target=target,
        iterations=args.iterations,
        patience=args.patience,
        step=args.step,
        lr=args.lr,
        lr_location=args.lr_location,
        noise=args.noise,
        batch_size=args.batch_size,
        seed=args.seed,
        optimize_location=args.optimize_location,
    )
    kw.update(over)
    return PGDConfig(**kw)


def _write_json_atomic(path: Path, obj) -> None:
    """JSON, atomically, never NaN or Infinity (`dronesim.errors.write_json`)."""
    from dronesim.errors import write_json

    write_json(path, json.loads(json.dumps(obj, default=_json_default)))


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(f"not JSON serializable: {type(o)}")


def _write_wav(path: Path, x: np.ndarray, gain: float | None = None) -> float:
    """Write a float32 WAV (x (n,) or (channels, n)), normalized to WAV_PEAK unless `gain`
    [Pa per unit] is given (to keep two files comparable); returns the gain."""
    from scipy.io import wavfile

    if gain is None:
        gain = (float(np.abs(x).max()) or 1.0) / WAV_PEAK
    y = (x / gain).astype(np.float32)
    wavfile.write(path, FS, y.T if y.ndim == 2 else y)
    return gain


def heatmap(
    path: Path,
    poses: np.ndarray,
    panels: dict[str, np.ndarray],
    title: str = "",
    markers: dict | None = None,
) -> None:
    """Mean error over orientations per position, one panel per entry (scaled units)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xy = np.round(poses[:, :2], 6)
    uniq, inv = np.unique(xy, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    vmax = max(float(np.max(v)) for v in panels.values()) or 1.0
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 3.6), squeeze=False)
    for ax, (name, err) in zip(axes[0], panels.items()):
        m = np.bincount(inv, weights=err) / np.bincount(inv)
        sc = ax.scatter(
            uniq[:, 0], uniq[:, 1], c=m, s=30, marker="s", vmin=0, vmax=vmax, cmap="magma"
        )
        ax.set_title(f"{name}: mean {err.mean():.3f}")
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        for label, (mx, my, col) in (markers or {}).items():
            ax.plot(mx, my, "o", color=col, ms=7, label=label)
        if markers:
            ax.legend(fontsize=7, loc="upper right")
    fig.colorbar(sc, ax=list(axes[0]), label="error (scaled)")
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_attack(
    inputs: AttackInputs,
    cfg: PGDConfig,
    out: Path,
    device: str = "cpu",
    write_media: bool = True,
    defense=None,
    recover=None,
    warm_start: Path | None = None,
) -> dict:
    """Run universal PGD on `inputs`, write the attack directory, return the summary.

    warm_start: an attack directory (of a smaller budget) whose amplitudes and speaker
    position PGD starts from instead of its seeded random start.
    defense: a defense the attacker knows (PGD optimizes through it; evaluated too);
    recover: a defense applied only after the attack is found (the paper's recovered
    table: the attacker does not know it). Its errors are reported as `defended_*`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    N = inputs.clean.shape[0]
    scale = budget_scale(inputs.clean)
    init, speaker0 = None, inputs.speaker
    if warm_start is not None:
        amps = json.loads((Path(warm_start) / "amplitudes.json").read_text())
        init = (np.asarray(amps["a"]), None if amps["b"] is None else np.asarray(amps["b"]))
        if cfg.optimize_location:
            speaker0 = json.loads((Path(warm_start) / "summary.json").read_text())["speaker"]
    t0 = time.perf_counter()
    if cfg.optimize_location:
        if inputs.sdf is None:
            raise ValueError("--optimize-location needs the room's SDF")
        transfer = inputs.transfer
    else:
        pos = torch.tensor(inputs.speaker, dtype=torch.float64)
        transfer = transfer_on_grid(inputs.transfer, N, pos)
    res = universal_pgd(
        inputs.model,
        inputs.clean,
        inputs.yaw,
        inputs.truth,
        transfer,
        scale,
        cfg,
        np.asarray(speaker0, dtype=np.float64),
        sdf=inputs.sdf,
        defense=defense,
        device=device,
        init=init,
    )
    seconds = time.perf_counter() - t0
    H = transfer_on_grid(inputs.transfer, N, torch.tensor(res.speaker, dtype=torch.float64))
    dt = inputs.clean.dtype
    a = torch.tensor(res.a, dtype=dt)
    b = None if res.b is None else torch.tensor(res.b, dtype=dt)
    ev = evaluate(
        inputs.model,
        inputs.clean,
        inputs.yaw,
        inputs.truth,
        H,
        a,
        b,
        scale,
        noise=cfg.noise,
        target=cfg.target,
        defense=defense if recover is None else recover,
        batch_size=cfg.batch_size,
        seed=cfg.seed,
        device=device,
    )
    summary = {
        "warm_start": None if warm_start is None else Path(warm_start).name,
        "room": inputs.room,
        "source": inputs.source,
        "n_samples": N,
        "beta": cfg.beta,
        "gamma": cfg.gamma,
        "basis": cfg.basis,
        "optimize_location": cfg.optimize_location,
        "noise": cfg.noise,
        "clean_rms": ev["clean_rms"],
        "attacked_rms": ev["attacked_rms"],
        "clean_err_mean": float(ev["clean_err"].mean()),
        "clean_err_std": float(ev["clean_err"].std()),
        "attacked_err_mean": float(ev["attacked_err"].mean()),
        "attacked_err_std": float(ev["attacked_err"].std()),
        "speaker": res.speaker.tolist(),
        "speaker_initial": inputs.speaker.tolist(),
        "peak_beta_units": ev["peak_beta_units"][0],
        "power_gamma_units": ev["power_gamma_units"][0],
        "budget_scale": scale.to_dict(),
        "iterations_run": res.iterations_run,
        "pgd_seconds": seconds,
    }
    if cfg.target is not None:
        summary["target_scaled"] = list(cfg.target)
        summary["target_rms"] = ev["attacked_target_rms"]
        summary["clean_target_rms"] = ev["clean_target_rms"]
    if defense is not None or recover is not None:
        summary["defense_known_to_attacker"] = recover is None
        summary["defended_rms"] = ev["defended_rms"]
        summary["defended_err_mean"] = float(ev["defended_err"].mean())
        summary["defended_err_std"] = float(ev["defended_err"].std())
    _write_json_atomic(out / "config.json", asdict(cfg) | {"speaker_initial": inputs.speaker})
    _write_json_atomic(
        out / "amplitudes.json",
        {
            "harmonics": basis_harmonics().tolist(),
            "freqs_hz": basis_freqs().tolist(),
            "a": res.a.tolist(),
            "b": None if res.b is None else res.b.tolist(),
            "units": "Pa at 1 m (speaker reference convention, attacks/perturbation.py)",
            "history": res.history,
        },
    )
    np.savez(
        out / "errors.npz",
        poses=inputs.poses,
        truth=inputs.truth.numpy(),
        clean_pred=ev["clean_pred"],
        attacked_pred=ev["attacked_pred"],
    )
    if write_media:
        n = int(WAV_SECONDS * FS)
        s = speaker_signal(a[0], None if b is None else b[0], n).numpy()
        summary["speaker_wav_pa_per_unit"] = _write_wav(out / "speaker.wav", s)
        i0 = int(np.argmin(np.linalg.norm(inputs.truth.numpy() - 0.5, axis=1)))
        sig = mic_perturbation(
            a[0], None if b is None else b[0], H[i0 : i0 + 1], inputs.clean.shape[-1]
        )[0]
        mic = (inputs.clean[i0] + sig).numpy()
        g = _write_wav(out / "mics.wav", mic)
        _write_wav(out / "mics_clean.wav", inputs.clean[i0].numpy(), gain=g)  # same scale
        summary["mics_wav_pose"] = inputs.poses[i0].tolist()
        summary["mics_wav_pa_per_unit"] = g
        panels = {"clean": ev["clean_err"], "attacked": ev["attacked_err"]}
        markers = {"speaker": (res.speaker[0], res.speaker[1], "tab:blue")}
        if cfg.target is not None:
            (x0, y0), (x1, y1) = inputs.bbox
            tx, ty = x0 + cfg.target[0] * (x1 - x0), y0 + cfg.target[1] * (y1 - y0)
            markers["target"] = (tx, ty, "tab:green")
            tgt = torch.tensor(cfg.target).expand(N, 2).numpy()
            panels["attacked vs target"] = np.linalg.norm(ev["attacked_pred"] - tgt, axis=1)
        heatmap(
            out / "heatmap.png",
            inputs.poses,
            panels,
            title=f"{inputs.room} β={cfg.beta} γ={cfg.gamma}",
            markers=markers,
        )
    _write_json_atomic(out / "summary.json", summary)
    return summary


def run(args) -> int:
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
    inputs = load_inputs(args)
    check_target(args.target, inputs, args.speaker_height)
    cfg = config_from_args(args, args.beta, args.gamma, inputs)
    summary = run_attack(inputs, cfg, Path(args.out), device=args.device, warm_start=warm)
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

"""The attack pipeline as a library: a trained localizer, the test split it is attacked on,
universal PGD and the delineation defense, on plain arguments (the CLIs `dronesim attack`,
`attack-grid`, `defend`, the demo and the distributed PGD job are thin layers over this).

    from attacks import AttackProblem, PGDConfig
    problem = AttackProblem.from_checkpoint("assets/models/room_small.pt", max_samples=16)
    result = problem.attack(PGDConfig(beta=1.0, gamma=2.0, iterations=10))
    defended = problem.defend(result, method="fast")
    print(result.clean_rms, result.attacked_rms, defended.recovered_rms)

Errors are scaled RMS (`attacks.heatmap`: positions scaled to [0, 1] by the room's bounding
box, sqrt of the mean over samples and (x, y) of the squared error).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from attacks.heatmap import error_heatmap, sample_errors
from attacks.perturbation import (
    basis_freqs,
    basis_harmonics,
    budget_scale,
    mic_perturbation,
    speaker_signal,
    speaker_transfer,
)
from attacks.pgd import SPEAKER_HEIGHT, PGDConfig, evaluate, transfer_on_grid, universal_pgd
from dronesim.constants import FLIGHT_HEIGHT, FS, P
from dronesim.errors import MAX_COORD

WAV_SECONDS = 3.0
"""Length of the WAV files written [s] (the signals are periodic; this is for listening)."""
SYNTH_BATCH = 64
"""Poses per MicSynth call when the clean windows are synthesized."""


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
    floor: np.ndarray | None = None
    """floor: the room's floor polygon (V, 2) [m], drawn on the heatmaps; None: not drawn."""


# ----------------------------------------------------------------------------------------
# Small helpers shared by the attack, grid and defense writers


def parse_xy(text: str) -> tuple[float, float]:
    """'x,y' -> (x, y) finite floats, with a clear error."""
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError as exc:
        raise ValueError(f"expected 'x,y' in metres, got {text!r}") from exc
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f"expected finite 'x,y' in metres, got {text!r}")
    if max(abs(x), abs(y)) > MAX_COORD:
        raise ValueError(f"expected 'x,y' within ±{MAX_COORD:g} m, got {text!r}")
    return x, y


def check_target(target, inputs: AttackInputs, height: float, option: str = "--target") -> None:
    """Refuse (`dronesim.errors.UserError`) a target (x, y) [m] outside the room of `inputs`
    (its floor polygon through the SDF at `height` [m], or the bbox when it has no SDF)."""
    if target is None:
        return
    from dronesim.errors import UserError

    (x0, y0), (x1, y1) = inputs.bbox
    x, y = target
    outside = not (x0 <= x <= x1 and y0 <= y <= y1)
    if not outside and inputs.sdf is not None:
        outside = float(inputs.sdf(torch.tensor([x, y, height], dtype=torch.float64))) >= 0
    if outside:
        raise UserError(f"{option} {x:g},{y:g} is outside the room {inputs.room!r}")


def scale_xy(xy, bbox) -> tuple[float, float]:
    """Metres -> the localizer's [0, 1] units; bbox ((xmin, ymin), (xmax, ymax)) [m]."""
    (x0, y0), (x1, y1) = bbox
    return ((xy[0] - x0) / (x1 - x0), (xy[1] - y0) / (y1 - y0))


def write_json_atomic(path: Path, obj) -> None:
    """Write JSON through a temporary file and `os.replace` (never a half-written file),
    never NaN or Infinity (`dronesim.errors.write_json`)."""
    from dronesim.errors import write_json

    write_json(path, json.loads(json.dumps(obj, default=_json_default)))


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(f"not JSON serializable: {type(o)}")


def _heatmap_bbox(inputs: AttackInputs) -> tuple[float, float, float, float]:
    (x0, y0), (x1, y1) = inputs.bbox
    return (x0, y0, x1, y1)


# ----------------------------------------------------------------------------------------
# The localizer and the split


@dataclass(frozen=True)
class TrainedLocalizer:
    """A loaded localizer checkpoint: the frozen model, what it was trained for, and the
    phase modulation it was trained with."""

    model: torch.nn.Module
    """model: (mic windows (b, 8, n) [Pa], yaw (b,) [rad]) -> (b, 2) scaled to [0, 1]."""
    meta: object
    """meta: attacks.checkpoint.CheckpointMeta (room, bbox, mic array, window, pose grid)."""
    amplitudes: torch.Tensor
    """amplitudes: the learned modulation (4, 10) [rad] (float64)."""
    train_config: object
    """train_config: attacks.train.TrainConfig of the run (its split seed and fractions)."""
    path: str = ""
    """path: the checkpoint file."""

    def __call__(self, windows: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
        return self.model(windows, yaw)

    def modulation_schedule(self):
        """The learned modulation as a flight schedule: dronesim SineSchedule(A), A (4, 10)
        [rad] (what `acoustics.listen` and `dronesim fly` take)."""
        from dronesim.schedule import SineSchedule

        return SineSchedule(self.amplitudes.detach().cpu().numpy().astype(np.float64))

    def locate(self, windows, yaw) -> np.ndarray:
        """Positions [m] (b, 2) from windows (b, 8, n) [Pa] and yaw (b,) [rad]."""
        with torch.no_grad():
            w = torch.as_tensor(windows, dtype=torch.float32)
            y = torch.as_tensor(yaw, dtype=torch.float32).reshape(-1)
            uv = self.model(w.reshape(-1, *w.shape[-2:]), y).double().numpy()
        x0, y0, x1, y1 = self.meta.bbox
        return np.column_stack([x0 + uv[:, 0] * (x1 - x0), y0 + uv[:, 1] * (y1 - y0)])


def load_localizer(path, room=None, device: str = "cpu") -> TrainedLocalizer:
    """Load a localizer checkpoint (weights_only), frozen; refused (ValueError; a
    `dronesim.errors.UserError`) when made for another room or microphone array. `room`: a
    name (compared with the checkpoint's) or a Room (also its geometry, acoustics and pose
    grid: `attacks.checkpoint.check_room`). FileNotFoundError when absent."""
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
    return TrainedLocalizer(model, meta, amps, tc, str(path))


def grid_settings(
    meta, order: int | None = None, spacing: float | None = None, norient: int | None = None
) -> tuple[int, float, int]:
    """(image order, grid spacing [m], orientations per position) of an attack on a
    checkpoint: each given value, else the checkpoint's (what the localizer was trained on)."""
    return (
        int(meta.order if order is None else order),
        meta.spacing if spacing is None else spacing,
        meta.norient if norient is None else norient,
    )


def pgd_config(beta: float, gamma: float, bbox, target_xy=None, **kw) -> PGDConfig:
    """PGDConfig(beta, gamma, **kw) with the target given in metres (x, y), converted to the
    localizer's scaled units by the room's bounding box ((xmin, ymin), (xmax, ymax)) [m]."""
    target = None if target_xy is None else scale_xy(target_xy, bbox)
    return PGDConfig(beta=beta, gamma=gamma, target=target, **kw)


def parse_split(split: str):
    """A split name: "test", "val", "train", "all" (the pose grid's) or "uniform:N[:SEED]"
    (N poses uniform over the room, `acoustics.rooms.uniform_poses`; SEED default 0).
    Returns the name, or ("uniform", N, SEED)."""
    if split in ("test", "val", "train", "all"):
        return split
    parts = str(split).split(":")
    if parts[0] == "uniform" and len(parts) in (2, 3):
        try:
            n, seed = int(parts[1]), int(parts[2]) if len(parts) == 3 else 0
        except ValueError:
            n = 0
        if n >= 1:
            return ("uniform", n, seed)
    raise ValueError(
        f"split must be test, val, train, all or uniform:N[:SEED] (N >= 1 poses), got {split!r}"
    )


def select_poses(
    room,
    meta,
    train_config,
    split: str = "test",
    max_samples: int = 0,
    spacing: float | None = None,
    norient: int | None = None,
) -> np.ndarray:
    """The poses (n, 3) [m, m, rad] to attack: the checkpoint's pose grid and split
    ("test", "val", "train" or "all") unless spacing/norient override the grid (then only
    "all"), then at most max_samples of them (0: all), spread over the split. "uniform:N
    [:SEED]": N positions uniform over the room (the grid's wall clearance) with the
    checkpoint's yaws (or `norient`), between the grid's points: held out from training
    whatever its split."""
    from acoustics.rooms import pose_grid, uniform_poses
    from attacks.train import split_indices

    spacing = meta.spacing if spacing is None else spacing
    norient = meta.norient if norient is None else norient
    kind = parse_split(split)
    if isinstance(kind, tuple):
        poses = uniform_poses(room, kind[1], kind[2], norient=norient)
    else:
        poses = np.asarray(pose_grid(room, spacing=spacing, norient=norient))
    if kind in ("test", "val", "train"):
        if (spacing, norient) != (meta.spacing, meta.norient):
            raise ValueError(
                f"--split {split} needs the checkpoint's pose grid (spacing {meta.spacing}, "
                f"norient {meta.norient}); pass --split all for another grid"
            )
        poses = poses[split_indices(poses, train_config.split_seed, train_config.split)[split]]
    if max_samples and len(poses) > max_samples:
        # deterministic, spatially spread subsample
        poses = poses[np.linspace(0, len(poses) - 1, max_samples).round().astype(int)]
    return poses


def build_inputs(
    checkpoint,
    room=None,
    split: str = "test",
    max_samples: int = 0,
    order: int | None = None,
    spacing: float | None = None,
    norient: int | None = None,
    speaker_height: float = SPEAKER_HEIGHT,
    device: str = "cpu",
    localizer: TrainedLocalizer | None = None,
) -> tuple[AttackInputs, dict]:
    """AttackInputs from the real parts: the checkpoint, its room (or `room`, a name, file
    or Room), the pose split, MicSynth at image order `order` (default: the checkpoint's).
    Returns (inputs, settings): settings are the resolved arguments (inputs.json of an
    attack directory, enough to rebuild the same inputs)."""
    from acoustics.mics import mic_positions
    from acoustics.rooms import load_room, room_sdf_torch
    from acoustics.sources import load_default_source_model
    from acoustics.synth_torch import MicSynth

    room_arg = room if isinstance(room, str | os.PathLike) else None
    loc = localizer
    if loc is None:
        if not Path(checkpoint).exists():
            raise FileNotFoundError(f"checkpoint not found: {checkpoint}")
        if room is None:
            from attacks.checkpoint import CheckpointMeta, read_checkpoint

            room = CheckpointMeta.from_dict(read_checkpoint(checkpoint)["meta"]).room
        room = load_room(room)
        loc = load_localizer(checkpoint, room=room, device=device)
    else:
        room = load_room(loc.meta.room if room is None else room)
    meta, tc = loc.meta, loc.train_config
    order, spacing, norient = grid_settings(meta, order, spacing, norient)
    poses = select_poses(room, meta, tc, split, max_samples, spacing, norient)
    if len(poses) == 0:
        raise ValueError(f"split {split!r} of {checkpoint} holds no poses")
    synth = MicSynth(
        room, load_default_source_model(), order, window=int(meta.window), device=device
    )
    if getattr(tc, "flown_modulation", False):  # the drone's sound as flown (cli_train)
        from attacks.train import apply_flown_modulation

        apply_flown_modulation(synth, loc.amplitudes)
    pt = torch.as_tensor(poses, dtype=torch.float32, device=synth.device)
    a = torch.as_tensor(loc.amplitudes, device=synth.device)
    with torch.no_grad():
        clean = torch.cat(
            [synth(pt[i : i + SYNTH_BATCH], a).cpu() for i in range(0, len(pt), SYNTH_BATCH)]
        )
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
        m = mics[idx].to(pos.device, torch.float64)  # the mics stay on the CPU; pos may not
        H = speaker_transfer(room, pos.to(torch.float64), m, order)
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
    inputs = AttackInputs(
        model=loc.model,
        clean=clean,
        yaw=torch.tensor(poses[:, 2], dtype=torch.float32),
        truth=truth,
        poses=poses,
        transfer=transfer,
        sdf=sdf,
        speaker=np.array([centre[0], centre[1], speaker_height]),
        bbox=bbox,
        room=room.name,
        # a FieldRoom ignores `order`: its windows come from the field (its own geometry order)
        source=(
            f"MicSynth, neural field {room.field_path}"
            if getattr(room, "field_path", "")
            else f"MicSynth order {order}"
        ),
        floor=floor,
    )
    settings = {
        "model": str(Path(loc.path or checkpoint).resolve()),
        "room": str(room_arg) if room_arg is not None else room.name,
        "order": order,
        "spacing": spacing,
        "norient": norient,
        "split": split,
        "max_samples": max_samples,
        "speaker_height": speaker_height,
    }
    return inputs, settings


# ----------------------------------------------------------------------------------------
# The attack


def _read_warm_start(warm_start, cfg: PGDConfig):
    """(init amplitudes (a, b), speaker to start from or None) of an attack directory or an
    AttackResult."""
    if isinstance(warm_start, AttackResult):
        init = (warm_start.a, warm_start.b)
        return init, (warm_start.speaker if cfg.optimize_location else None)
    amps = json.loads((Path(warm_start) / "amplitudes.json").read_text())
    init = (np.asarray(amps["a"]), None if amps["b"] is None else np.asarray(amps["b"]))
    speaker = None
    if cfg.optimize_location:
        speaker = json.loads((Path(warm_start) / "summary.json").read_text())["speaker"]
    return init, speaker


@dataclass
class AttackResult:
    """A universal attack on one split and how the localizer does under it.

    (The PGD core's own result, `attacks.pgd.AttackResult`, is `pgd` here.)"""

    clean_rms: float
    """clean_rms: scaled RMS of the localizer on the clean windows."""
    attacked_rms: float
    """attacked_rms: scaled RMS with the speaker playing."""
    a: np.ndarray
    """a: sine amplitudes [Pa at 1 m] (nslot, K) of the basis `freqs_hz`."""
    b: np.ndarray | None
    """b: cosine amplitudes [Pa at 1 m] (nslot, K) ('sincos'), else None."""
    speaker: np.ndarray
    """speaker: speaker position [m] (3,)."""
    clean_err: np.ndarray
    """clean_err: per-sample scaled errors e_n (N,) (attacks.heatmap.sample_errors)."""
    attacked_err: np.ndarray
    """attacked_err: per-sample scaled errors under attack (N,)."""
    clean_pred: np.ndarray
    """clean_pred: scaled predictions (N, 2) on the clean windows."""
    attacked_pred: np.ndarray
    """attacked_pred: scaled predictions (N, 2) under attack."""
    config: PGDConfig
    """config: the PGD settings."""
    defended_err: np.ndarray | None = None
    """defended_err: per-sample scaled errors after the `defense`/`recover` given, else None."""
    summary: dict = field(default_factory=dict)
    """summary: every figure written to summary.json (budgets, target_rms, defended_rms...)."""
    pgd: object = None
    """pgd: attacks.pgd.AttackResult (history, iterations_run)."""

    @property
    def freqs_hz(self) -> np.ndarray:
        """The basis frequencies [Hz] (K,) of a and b."""
        return basis_freqs()

    @property
    def target_rms(self) -> float | None:
        """Scaled RMS distance of the attacked predictions to the target (targeted only)."""
        return self.summary.get("target_rms")


def attack_inputs(
    inputs: AttackInputs,
    cfg: PGDConfig,
    device: str = "cpu",
    defense=None,
    recover=None,
    warm_start=None,
    progress: Callable[[dict], None] | None = None,
) -> tuple[AttackResult, torch.Tensor]:
    """Universal PGD on `inputs`, then the clean / attacked evaluation; no files.

    warm_start: an attack directory (of a smaller budget) or AttackResult whose amplitudes
    (and speaker, with optimize_location) PGD starts from instead of its seeded random start.
    defense: a defense the attacker knows (PGD optimizes through it; evaluated too);
    recover: a defense applied only after the attack is found (the paper's recovered table:
    the attacker does not know it); its errors are the summary's `defended_*`.
    progress: called with each PGD iteration's record (a progress bar).
    Returns (result, H at the final speaker (N, 8, K))."""
    N = inputs.clean.shape[0]
    scale = budget_scale(inputs.clean)
    init, speaker0 = None, inputs.speaker
    if warm_start is not None:
        init, spk = _read_warm_start(warm_start, cfg)
        speaker0 = inputs.speaker if spk is None else spk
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
        log=progress,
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
    truth = inputs.truth.numpy()
    e_clean = sample_errors(ev["clean_pred"], truth)
    e_att = sample_errors(ev["attacked_pred"], truth)
    summary = {
        "warm_start": None
        if warm_start is None or isinstance(warm_start, AttackResult)
        else Path(warm_start).name,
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
        "definition": "*_rms: scaled RMS = sqrt(mean over samples and (x, y) of the squared "
        "error scaled to [0, 1] by the room bounding box); *_err_mean/std: per-sample "
        "Euclidean error in the same units",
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
    result = AttackResult(
        clean_rms=ev["clean_rms"],
        attacked_rms=ev["attacked_rms"],
        a=res.a,
        b=res.b,
        speaker=res.speaker,
        clean_err=e_clean,
        attacked_err=e_att,
        clean_pred=ev["clean_pred"],
        attacked_pred=ev["attacked_pred"],
        config=cfg,
        defended_err=sample_errors(ev["defended_pred"], truth) if "defended_pred" in ev else None,
        summary=summary,
        pgd=res,
    )
    return result, H


def write_attack(
    inputs: AttackInputs, result: AttackResult, H: torch.Tensor, out, write_media: bool = True
) -> dict:
    """Write an attack directory (summary.json, config.json, amplitudes.json, errors.npz and,
    with write_media, speaker.wav, mics.wav, mics_clean.wav and heatmap.png); returns the
    summary. WAVs: `acoustics.wav` (32-bit float, v · full scale [Pa]; the full scales are
    the summary's speaker_wav_pa_per_unit and mics_wav_pa_per_unit)."""
    from acoustics.wav import write_wav

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg, res = result.config, result.pgd
    summary = dict(result.summary)
    N = inputs.clean.shape[0]
    dt = inputs.clean.dtype
    a = torch.tensor(result.a, dtype=dt)
    b = None if result.b is None else torch.tensor(result.b, dtype=dt)
    write_json_atomic(out / "config.json", asdict(cfg) | {"speaker_initial": inputs.speaker})
    write_json_atomic(
        out / "amplitudes.json",
        {
            "harmonics": basis_harmonics().tolist(),
            "freqs_hz": basis_freqs().tolist(),
            "a": result.a.tolist(),
            "b": None if result.b is None else result.b.tolist(),
            "units": "Pa at 1 m (speaker reference convention, attacks/perturbation.py)",
            "history": [] if res is None else res.history,
        },
    )
    np.savez(
        out / "errors.npz",
        poses=inputs.poses,
        truth=inputs.truth.numpy(),
        clean_pred=result.clean_pred,
        attacked_pred=result.attacked_pred,
    )
    if write_media:
        n = int(WAV_SECONDS * FS)
        s = speaker_signal(a[0], None if b is None else b[0], n).numpy()
        summary["speaker_wav_pa_per_unit"] = write_wav(out / "speaker.wav", s)
        i0 = int(np.argmin(np.linalg.norm(inputs.truth.numpy() - 0.5, axis=1)))
        sig = mic_perturbation(
            a[0], None if b is None else b[0], H[i0 : i0 + 1], inputs.clean.shape[-1]
        )[0]
        mic = (inputs.clean[i0] + sig).numpy()
        g = write_wav(out / "mics.wav", mic)
        write_wav(out / "mics_clean.wav", inputs.clean[i0].numpy(), g)  # same scale
        summary["mics_wav_pose"] = inputs.poses[i0].tolist()
        summary["mics_wav_pa_per_unit"] = g
        summary["wav_format"] = "32-bit float, sample v = v * *_pa_per_unit [Pa] (acoustics.wav)"
        panels = {"clean": result.clean_err, "attacked": result.attacked_err}
        markers = {"speaker": (result.speaker[0], result.speaker[1], "tab:red")}
        if cfg.target is not None:
            (x0, y0), (x1, y1) = inputs.bbox
            tx, ty = x0 + cfg.target[0] * (x1 - x0), y0 + cfg.target[1] * (y1 - y0)
            markers["target"] = (tx, ty, "tab:green")
            tgt = np.broadcast_to(np.asarray(cfg.target, dtype=np.float64), (N, 2))
            panels["attacked vs target"] = sample_errors(result.attacked_pred, tgt)
        error_heatmap(
            inputs.poses,
            panels,
            _heatmap_bbox(inputs),
            out / "heatmap.png",
            floor=inputs.floor,
            title=f"{inputs.room}: attack β={cfg.beta:g}, γ={cfg.gamma:g}",
            markers=markers,
        )
    write_json_atomic(out / "summary.json", summary)
    return summary


def run_attack(
    inputs: AttackInputs,
    cfg: PGDConfig,
    out: Path,
    device: str = "cpu",
    write_media: bool = True,
    defense=None,
    recover=None,
    warm_start: Path | None = None,
    progress: Callable[[dict], None] | None = None,
) -> dict:
    """Run universal PGD on `inputs` (`attack_inputs`), write the attack directory
    (`write_attack`), return the summary."""
    result, H = attack_inputs(inputs, cfg, device, defense, recover, warm_start, progress)
    return write_attack(inputs, result, H, out, write_media)


# ----------------------------------------------------------------------------------------
# The defense


def on_model_device(model):
    """`model` as a function of CPU tensors: the inputs (windows (B, nmic, window), yaw (B,))
    go to the model's device, the predictions (B, 2) come back to the CPU. The defense
    works on the CPU windows of `build_inputs` while `device="cuda"` put the localizer on
    the GPU (its input_norm statistics then live there). Differentiable. A model that is not
    a torch Module (a plain callable) is returned as it is."""
    if not isinstance(model, torch.nn.Module):
        return model
    tensors = [*model.parameters(), *model.buffers()]
    dev = tensors[0].device if tensors else torch.device("cpu")

    def call(x: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
        return model(x.to(dev), yaw.to(dev)).cpu()

    return call


@dataclass
class DefenseResult:
    """The delineation defense against one attack."""

    method: str
    """method: 'fast' (exact, a few shifted cycles) or 'paper' (P shifts)."""
    clean_rms: float
    """clean_rms: scaled RMS on the clean windows."""
    attacked_rms: float
    """attacked_rms: scaled RMS under attack, undefended."""
    recovered_rms: float
    """recovered_rms: scaled RMS on the delineated (recovered) windows."""
    latency_cycles: float
    """latency_cycles: modulation periods the defense records before one fix."""
    errors: dict
    """errors: 'clean' / 'attacked' / 'recovered' -> per-sample scaled errors e_n (N,)."""
    summary: dict = field(default_factory=dict)
    """summary: every figure of the defense's summary.json."""


def defend_inputs(
    inputs: AttackInputs,
    a: torch.Tensor,
    b: torch.Tensor | None,
    speaker: np.ndarray,
    method: str,
    out: Path | None = None,
    nshift: int = 4,
    attacker: str = "steady",
    verify: int = 1,
    batch_size: int = 32,
    seed: int = 0,
    period: int = P,
) -> DefenseResult:
    """Delineate the perturbation (a, b) [Pa at 1 m] played from `speaker` [m] for every
    sample of `inputs`, localize; write OUT (summary.json, heatmap.png and, for the paper
    method, the δ-uncertainty analysis delta.npz / delta.png) unless out is None."""
    from attacks.defense import (
        choose_shifts,
        delineate_fast,
        delineate_paper,
        delta_uncertainty,
        paper_defense_map,
        steady_state_record,
    )
    from attacks.pgd import perturbations, rms_error

    if method not in ("paper", "fast"):
        raise ValueError(f"method must be paper or fast, got {method!r}")
    N, M, n = inputs.clean.shape
    model = on_model_device(inputs.model)
    a = a.reshape(-1, a.shape[-1])[:1]  # slot 0: a steady attacker plays one signal
    b = None if b is None else b.reshape(-1, b.shape[-1])[:1]
    H = transfer_on_grid(inputs.transfer, N, torch.tensor(speaker, dtype=torch.float64))
    sync = attacker == "synchronized"
    shifts = choose_shifts(nshift, period, seed) if method == "fast" else tuple(range(period))
    preds = {"clean": [], "attacked": [], "recovered": []}
    sig_err, sig_ref, delta = [], [], []
    latency, verify_dev = None, 0.0
    with torch.no_grad():
        for lo in range(0, N, batch_size):
            sl = slice(lo, min(lo + batch_size, N))
            c = inputs.clean[sl]
            sig = perturbations(a, b, H[sl], n)[0]
            if method == "fast":
                d = delineate_fast(steady_state_record(c, sig, sync), shifts=shifts, period=period)
                rec, latency = d.recovered, d.latency_cycles
            else:
                rec = (c + sig) if sync else paper_defense_map(c, sig[None])
                latency = float(period)
                delta.append(sig[..., 0] if not sync else torch.zeros_like(sig[..., 0]))
            preds["clean"].append(model(c, inputs.yaw[sl]))
            preds["attacked"].append(model(c + sig, inputs.yaw[sl]))
            preds["recovered"].append(model(rec, inputs.yaw[sl]))
            sig_err.append(((rec - c) ** 2).sum())
            sig_ref.append((c**2).sum())
        if method == "paper" and out is not None:
            for i in range(min(verify, N)):
                c = inputs.clean[i : i + 1]
                sig = perturbations(a, b, H[i : i + 1], n)[0]
                lit = delineate_paper(steady_state_record(c, sig, sync), period=period).recovered
                closed = (c + sig) if sync else paper_defense_map(c, sig[None])
                verify_dev = max(verify_dev, float((lit - closed).abs().max()))
    pr = {k: torch.cat(v) for k, v in preds.items()}
    norm = {k: torch.linalg.norm(v - inputs.truth, dim=1).numpy() for k, v in pr.items()}
    err = {k: sample_errors(v.numpy(), inputs.truth.numpy()) for k, v in pr.items()}
    summary = {
        "method": method,
        "attacker": attacker,
        "n_samples": N,
        "clean_rms": rms_error(pr["clean"], inputs.truth),
        "attacked_rms": rms_error(pr["attacked"], inputs.truth),
        "recovered_rms": rms_error(pr["recovered"], inputs.truth),
        "recovered_err_mean": float(norm["recovered"].mean()),
        "recovered_err_std": float(norm["recovered"].std()),
        "recovered_signal_rel_error": float(torch.sqrt(sum(sig_err) / sum(sig_ref))),
        "latency_cycles": latency,
        "latency_seconds": latency * period / FS,
        "paper_latency_cycles": float(period),
        "shifts": list(shifts) if method == "fast" else f"0..{period - 1}",
        "speaker": list(map(float, speaker)),
    }
    result = DefenseResult(
        method=method,
        clean_rms=summary["clean_rms"],
        attacked_rms=summary["attacked_rms"],
        recovered_rms=summary["recovered_rms"],
        latency_cycles=float(latency),
        errors=err,
        summary=summary,
    )
    if out is None:
        return result
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    bbox = _heatmap_bbox(inputs)
    if method == "paper":
        summary["verify_literal_loop_max_dev"] = verify_dev
        dl = torch.cat(delta)
        du = delta_uncertainty(model, inputs.clean, inputs.yaw, dl, batch_size=batch_size)
        np.savez(out / "delta.npz", poses=inputs.poses, delta=dl.numpy(), **du)
        summary["delta_abs_max"] = float(dl.abs().max())
        summary["delta_paper_product_max"] = float(du["paper_product"].max())
        summary["delta_actual_shift_max"] = float(du["actual"].max())
        summary["delta_actual_shift_mean"] = float(du["actual"].mean())
        error_heatmap(
            inputs.poses,
            {"paper |δ|·‖∇F‖∞": du["paper_product"], "actual ‖ΔF‖": du["actual"]},
            bbox,
            out / "delta.png",
            floor=inputs.floor,
            title="δ = σ(0) uncertainty (scaled units)",
        )
    error_heatmap(
        inputs.poses,
        err,
        bbox,
        out / "heatmap.png",
        floor=inputs.floor,
        title=f"{inputs.room}: defense {method}, attacker {attacker}",
        markers={"speaker": (speaker[0], speaker[1], "tab:red")},
    )
    write_json_atomic(out / "summary.json", summary)
    return result


# ----------------------------------------------------------------------------------------
# The user-facing object


class AttackProblem:
    """A trained localizer and the split it is attacked on: `attack(cfg)` and
    `defend(result, method)`. Build it with `from_checkpoint` (the real room synthesis) or
    from AttackInputs of your own (any model, windows and transfer)."""

    def __init__(self, inputs: AttackInputs, settings: dict | None = None, device: str = "cpu"):
        self.inputs = inputs
        self.settings = dict(settings or {})
        self.device = device

    @classmethod
    def from_checkpoint(
        cls,
        checkpoint,
        room=None,
        split: str = "test",
        max_samples: int = 0,
        order: int | None = None,
        spacing: float | None = None,
        norient: int | None = None,
        speaker_height: float = SPEAKER_HEIGHT,
        device: str = "cpu",
    ) -> AttackProblem:
        """Load `checkpoint`, synthesize the clean windows of its room's `split` (at most
        max_samples of them, spread over it; 0: all) with MicSynth at image order `order`
        (default: the checkpoint's); the speaker starts at the room centre, speaker_height
        [m] above the floor. room: a name, file or Room (default: the checkpoint's)."""
        inputs, settings = build_inputs(
            checkpoint, room, split, max_samples, order, spacing, norient, speaker_height, device
        )
        return cls(inputs, settings, device)

    @property
    def n_samples(self) -> int:
        return int(self.inputs.clean.shape[0])

    def clean_errors(self) -> np.ndarray:
        """Per-sample scaled errors e_n (N,) of the localizer on the clean windows."""
        with torch.no_grad():
            pred = torch.cat(
                [
                    self.inputs.model(self.inputs.clean[i : i + 64], self.inputs.yaw[i : i + 64])
                    for i in range(0, self.n_samples, 64)
                ]
            )
        return sample_errors(pred.numpy(), self.inputs.truth.numpy())

    def config(self, beta: float, gamma: float, target_xy=None, **kw) -> PGDConfig:
        """PGDConfig with the target given in metres (x, y) (converted to scaled units)."""
        return pgd_config(beta, gamma, self.inputs.bbox, target_xy, **kw)

    def attack(
        self,
        cfg: PGDConfig | None = None,
        out=None,
        warm_start=None,
        defense=None,
        recover=None,
        progress: bool | Callable[[dict], None] = False,
        **kw,
    ) -> AttackResult:
        """Universal PGD (cfg, or PGDConfig(**kw), e.g. beta=1, gamma=2); writes an attack
        directory when `out` is given (`dronesim defend --attack OUT` reads it).
        progress=True shows a progress bar of the PGD iterations."""
        cfg = cfg if cfg is not None else PGDConfig(**kw)
        hook, bar = progress if callable(progress) else None, None
        if progress is True:
            from dronesim.progress import pgd_progress

            bar = pgd_progress(cfg.iterations)
            hook = bar.hook
        try:
            result, H = attack_inputs(
                self.inputs, cfg, self.device, defense, recover, warm_start, hook
            )
        finally:
            if bar is not None:
                bar.close()
        if out is not None:
            result.summary = write_attack(self.inputs, result, H, out)
            write_json_atomic(Path(out) / "inputs.json", self.settings)
        return result

    def defend(self, result: AttackResult, method: str = "fast", out=None, **kw) -> DefenseResult:
        """The delineation defense ('fast' exact, or 'paper') against `result`'s speaker;
        writes a defense directory when `out` is given. kw: nshift, attacker, verify,
        batch_size, seed (`defend_inputs`)."""
        dt = self.inputs.clean.dtype
        a = torch.tensor(np.asarray(result.a), dtype=dt)
        b = None if result.b is None else torch.tensor(np.asarray(result.b), dtype=dt)
        return defend_inputs(self.inputs, a, b, np.asarray(result.speaker), method, out, **kw)

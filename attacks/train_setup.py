"""A training job from plain settings: the room, its pose grid, the real signal source
(MicSynth), the localizer preset and the checkpoint's meta; `train_localizer` runs it.
`dronesim train`, the demo and the distributed `train` job are thin layers over this.

    from attacks import train_localizer
    result = train_localizer("room", "runs/room-small", epochs=2, spacing=0.5, norient=4)
    print(result.report["val_rms_mean"])
"""

from __future__ import annotations

import os
from dataclasses import fields
from pathlib import Path
from typing import NamedTuple

import numpy as np

from attacks.checkpoint import CheckpointMeta, pose_digest, room_digest
from attacks.evaluate import SignalSource, room_bbox
from attacks.localizer import LocalizerConfig
from attacks.train import (
    TrainConfig,
    TrainResult,
    build_poses,
    build_signal_source,
    default_mic_array,
    load_room,
    small_train_config,
    train,
)
from dronesim.constants import FS, WINDOW

DEFAULT_ORDER = 2
"""Default image-source order of the training synthesis (a speed/fidelity choice: the
first two reflection orders carry most of the position information of a small room)."""
DEFAULT_SPACING = 0.05
"""Default spacing of the training pose grid [m]."""
DEFAULT_NORIENT = 32
"""Default number of drone orientations per grid position."""
SIZES = ("small", "paper")
"""Localizer presets (`LocalizerConfig.from_name`; the training preset goes with it)."""


class TrainingSetup(NamedTuple):
    """What `train` needs, built from the settings of `prepare_training`."""

    config: TrainConfig
    room: object
    """room: the acoustics.rooms.Room trained in."""
    synth: SignalSource
    """synth: the signal source (MicSynth at the job's image order and window)."""
    localizer: LocalizerConfig
    poses: np.ndarray
    """poses: the room's training pose grid (n, 3) [m, m, rad]."""
    meta: CheckpointMeta


def prepare_training(
    room,
    out,
    *,
    size: str = "small",
    order: int = DEFAULT_ORDER,
    spacing: float = DEFAULT_SPACING,
    norient: int = DEFAULT_NORIENT,
    device: str = "cpu",
    resume: bool = False,
    localizer: dict | None = None,
    **overrides,
) -> TrainingSetup:
    """The training job of `room` (a built-in name, a plan file or a Room) written to `out`:
    the `size` preset's TrainConfig with `overrides` (TrainConfig fields: epochs, batch,
    seed, lr_localizer, train_modulation, ...), MicSynth at image order `order` on `device`,
    the pose grid (`spacing` [m], `norient` orientations per position) and the checkpoint's
    meta. `localizer`: LocalizerConfig fields over the size preset (e.g. {"width": 256}).
    Refuses an `out` that already holds a checkpoint unless `resume`."""
    if size not in SIZES:
        raise ValueError(f"size must be one of {', '.join(SIZES)}, got {size!r}")
    known = {f.name for f in fields(TrainConfig)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ValueError(
            f"unknown training setting(s) {', '.join(unknown)} (TrainConfig fields: "
            f"{', '.join(sorted(known))})"
        )
    loc_over = dict(localizer or {})  # checked before the room and the synthesis are built
    loc_known = {f.name for f in fields(LocalizerConfig)} - {"window"}
    bad = sorted(set(loc_over) - loc_known)
    if bad:
        raise ValueError(
            f"unknown localizer setting(s) {', '.join(bad)} (LocalizerConfig fields: "
            f"{', '.join(sorted(loc_known))})"
        )
    cfg = small_train_config(**overrides) if size == "small" else TrainConfig(**overrides)
    out = Path(out)
    if (out / "checkpoint.pt").exists() and not resume:
        raise ValueError(f"{out} already holds a checkpoint; pass --resume or another --out")
    room = load_room(room)
    synth = build_signal_source(room, order, WINDOW, device)
    # The model's input length is the signal source's window (MicSynth keeps it as .window).
    loc_cfg = LocalizerConfig.from_name(
        size, window=int(getattr(synth, "window", WINDOW)), **loc_over
    )
    poses = build_poses(room, spacing, norient)
    meta = CheckpointMeta(
        room=room.name,
        bbox=room_bbox(room),
        mic_array=tuple(tuple(r) for r in default_mic_array().tolist()),
        window=loc_cfg.window,
        fs=float(FS),
        order=order,
        spacing=spacing,
        norient=norient,
        pose_digest=pose_digest(poses),
        room_digest=room_digest(room),
    )
    return TrainingSetup(cfg, room, synth, loc_cfg, poses, meta)


def train_localizer(
    room,
    out: str | os.PathLike,
    *,
    size: str = "small",
    order: int = DEFAULT_ORDER,
    spacing: float = DEFAULT_SPACING,
    norient: int = DEFAULT_NORIENT,
    device: str = "cpu",
    resume: bool = False,
    time_budget_s: float | None = None,
    progress: bool = False,
    checkpoint_every: int = 1,
    localizer: dict | None = None,
    **overrides,
) -> TrainResult:
    """Train the localizer of `room` jointly with the modulation (`prepare_training`, then
    `attacks.train.train`); writes out/model.pt, checkpoint.pt, log.csv, config.json and
    report.json (the learned schedule's flight check included)."""
    job = prepare_training(
        room, out, size=size, order=order, spacing=spacing, norient=norient, device=device,
        resume=resume, localizer=localizer, **overrides,
    )  # fmt: skip
    return train(
        job.synth,
        job.poses,
        job.meta,
        job.localizer,
        job.config,
        out,
        resume=resume,
        device=device,
        time_budget_s=time_budget_s,
        progress=progress,
        checkpoint_every=checkpoint_every,
    )

"""`dronesim evaluate`: scaled RMS of a trained localizer on its room's test split, with a
spatial error heatmap.

    dronesim evaluate --model runs/room-small/model.pt --room room --out runs/room-small/eval
                      [--zero-modulation] [--split test|val|train|all] [--limit N]
                      [--phase-jitter D [--jitter-seed S]]

Writes OUT/summary.json (rms_mean, rms_std, n, ...), OUT/errors.csv and OUT/heatmap.png.
"""

import argparse
import json

import numpy as np
import torch

from attacks.checkpoint import check_meta, load_checkpoint, pose_digest, read_checkpoint
from attacks.evaluate import evaluate, write_evaluation
from attacks.train import (
    TrainConfig,
    apply_flown_modulation,
    build_poses,
    build_signal_source,
    default_mic_array,
    load_room,
    rotor_jitter,
    split_indices,
)
from dronesim.cli import add_room_argument


def add_arguments(p: argparse.ArgumentParser) -> None:
    from attacks.cli_attack import _split

    p.add_argument("--model", required=True, help="checkpoint (model.pt or checkpoint.pt)")
    add_room_argument(p, required=True, what="the model's room: ", acoustics=True)
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--device", default="cpu", help="torch device")
    p.add_argument("--batch", type=int, default=128, help="poses per forward pass")
    p.add_argument(
        "--split",
        type=_split,
        default="test",
        help="test, val, train or all of the checkpoint's pose grid, or uniform:N[:SEED] "
        "(N poses uniform over the room, between the grid's points)",
    )
    p.add_argument("--limit", type=int, help="evaluate only the first N poses of the split")
    p.add_argument(
        "--phase-jitter",
        type=float,
        default=0.0,
        metavar="SAMPLES",
        help="delay each rotor's sound by a seeded uniform draw in [-D, D] samples per pose",
    )
    p.add_argument("--jitter-seed", type=int, default=1, help="seed of the --phase-jitter draw")
    p.add_argument(
        "--zero-modulation",
        action="store_true",
        help="synthesize with A = 0 instead of the learned modulation",
    )


def run(args: argparse.Namespace) -> int:
    from acoustics.rooms import resolve_acoustics, uniform_poses
    from attacks.problem import parse_split

    resolve_acoustics(args)  # --acoustics naf:F.pt: --room through the field
    if not (np.isfinite(args.phase_jitter) and args.phase_jitter >= 0):
        raise ValueError(f"--phase-jitter must be finite and >= 0 samples, got {args.phase_jitter}")
    room = load_room(args.room)
    model, meta, amplitudes = load_checkpoint(
        args.model,
        room=room,
        mic_array=default_mic_array(),
        device=args.device,
        check_poses=False,  # checked below on build_poses' grid
    )
    # The split settings travel in every checkpoint train() writes (model.pt included).
    extra = read_checkpoint(args.model).get("extra") or {}
    # A checkpoint saved outside `train()` carries no split settings: use the defaults.
    tc = TrainConfig.from_dict(extra["train_config"]) if "train_config" in extra else TrainConfig()
    synth = build_signal_source(room, meta.order, meta.window, args.device)
    check_meta(meta, window=int(getattr(synth, "window", meta.window)))
    poses = build_poses(room, meta.spacing, meta.norient)
    if pose_digest(poses) != meta.pose_digest:
        raise ValueError(
            f"the pose grid of room {room.name!r} changed since the model was trained "
            f"(spacing {meta.spacing}, {meta.norient} orientations)"
        )
    kind = parse_split(args.split)
    if isinstance(kind, tuple):  # uniform:N[:SEED]: off the grid, the checkpoint's yaws
        poses = uniform_poses(room, kind[1], kind[2], norient=meta.norient)
        idx = np.arange(poses.shape[0])
    elif kind == "all":
        idx = np.arange(poses.shape[0])
    else:
        idx = split_indices(poses, tc.split_seed, tc.split)[args.split]
    if args.limit is not None:
        idx = idx[: args.limit]
    if args.zero_modulation:
        amplitudes = torch.zeros_like(amplitudes)
    if tc.flown_modulation:  # the sound it was trained on: the flown rotor angles
        apply_flown_modulation(synth, amplitudes)
    delays = None
    if args.phase_jitter > 0:
        # Its own seed: the training draw (TrainConfig.seed) would replay the training
        # poses' delays; a test pose never had any, so any seed is a fresh draw for it.
        delays = rotor_jitter(len(poses), args.phase_jitter, args.jitter_seed)[idx]
    result = evaluate(
        model, synth, poses[idx], meta.bbox, amplitudes, args.batch, args.device, delays=delays
    )
    summary = write_evaluation(
        result,
        args.out,
        meta.bbox,
        floor=room.floor,
        title=f"{room.name}: localizer, {args.split} split",
        extra={
            "room": room.name,
            "split": args.split,
            "limit": args.limit,
            "zero_modulation": bool(args.zero_modulation),
            "phase_jitter": float(args.phase_jitter),
            "jitter_seed": int(args.jitter_seed) if args.phase_jitter > 0 else None,
            "train_phase_jitter": tc.phase_jitter,
            "flown_modulation": tc.flown_modulation,
            "model": str(args.model),
        },
    )
    print(json.dumps({k: summary[k] for k in ("scaled_rms", "rms_mean", "rms_std", "n")}))
    return 0

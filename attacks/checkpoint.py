"""Localizer checkpoints: weights, the learned modulation, and what the model was trained
for (room, microphone array, window, pose grid), so a mismatched use is refused.

Files are written atomically (a temporary file in the same directory, then `os.replace`)
and read with `torch.load(weights_only=True)`: a checkpoint holds only tensors and plain
Python values, never pickled objects, so loading one cannot run code.
"""

import hashlib
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from attacks.localizer import Localizer, LocalizerConfig
from dronesim.errors import CheckpointError, MissingFileError, UserError

FORMAT = "dronesim-localizer/1"
"""Checkpoint format tag; bumped when the layout changes."""

MIC_TOL = 1e-6
"""Microphone positions [m] that differ by less than this are the same array (a float32
round trip of a ~1 m coordinate changes it by ~1e-7 m)."""


@dataclass(frozen=True)
class CheckpointMeta:
    """What a localizer was trained for; checked whenever a checkpoint is loaded."""

    room: str
    """room: room name (built-in name or plan file stem)."""
    bbox: tuple[float, float, float, float]
    """bbox: room floor bounding box (xmin, ymin, xmax, ymax) [m] used to scale targets."""
    mic_array: tuple[tuple[float, float, float], ...]
    """mic_array: microphone positions in the body frame [m] (nmic, 3)."""
    window: int
    """window: samples per channel in a localization window."""
    fs: float
    """fs: sample rate [Hz]."""
    order: int
    """order: image-source reflection order of the synthesis the model was trained on."""
    spacing: float
    """spacing: pose-grid spacing [m]."""
    norient: int
    """norient: orientations per grid position."""
    pose_digest: str
    """pose_digest: sha256 of the float64 pose array (n, 3) the splits were drawn from."""
    room_digest: str = ""
    """room_digest: `room_digest` of the room (geometry and acoustics); "" in checkpoints
    written before it existed (then the built-in room of that name is what they were
    trained on, and `check_room` recomputes its digest)."""

    def to_dict(self) -> dict:
        """Plain dict (JSON and checkpoint safe)."""
        return {
            "room": self.room,
            "bbox": [float(v) for v in self.bbox],
            "mic_array": [[float(v) for v in row] for row in self.mic_array],
            "window": int(self.window),
            "fs": float(self.fs),
            "order": int(self.order),
            "spacing": float(self.spacing),
            "norient": int(self.norient),
            "pose_digest": self.pose_digest,
            "room_digest": self.room_digest,
        }

    @staticmethod
    def from_dict(d: dict) -> "CheckpointMeta":
        """Inverse of `to_dict`."""
        return CheckpointMeta(
            room=str(d["room"]),
            bbox=tuple(float(v) for v in d["bbox"]),
            mic_array=tuple(tuple(float(v) for v in row) for row in d["mic_array"]),
            window=int(d["window"]),
            fs=float(d["fs"]),
            order=int(d["order"]),
            spacing=float(d["spacing"]),
            norient=int(d["norient"]),
            pose_digest=str(d["pose_digest"]),
            room_digest=str(d.get("room_digest", "")),
        )


def pose_digest(poses: np.ndarray) -> str:
    """sha256 of a pose array (n, 3) as contiguous float64 (identifies the pose grid)."""
    return hashlib.sha256(np.ascontiguousarray(poses, dtype=np.float64).tobytes()).hexdigest()


def room_digest(room) -> str:
    """sha256 of a room's geometry and acoustics: the floor polygon (V, 2) [m], the height
    [m] and the three absorption coefficients, as float64 (the name is not part of it)."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(room.floor, dtype=np.float64).tobytes())
    acoustic = (room.height, room.absorption_walls, room.absorption_floor, room.absorption_ceiling)
    h.update(np.asarray(acoustic, dtype=np.float64).tobytes())
    return h.hexdigest()


def trained_room_digest(meta: CheckpointMeta) -> str | None:
    """The room digest a checkpoint was trained for: the stored one, or for a checkpoint
    written before digests were stored, that of the built-in room of its name (the only
    rooms such checkpoints were shipped for); None when neither is known."""
    if meta.room_digest:
        return meta.room_digest
    from acoustics.rooms import BUILTIN_ROOMS, load_room

    return room_digest(load_room(meta.room)) if meta.room in BUILTIN_ROOMS else None


def check_room(meta: CheckpointMeta, room, path="checkpoint", poses: bool = True) -> None:
    """Refuse a checkpoint trained for another room: name, geometry and acoustics
    (`room_digest`), and the pose grid it was trained on (`pose_digest` of the room's grid
    at the checkpoint's spacing and orientations)."""

    if room.name != meta.room:
        raise UserError(
            f"{path} was trained for room {meta.room!r}, not {room.name!r}; "
            f"train a model for {room.name!r} (dronesim train --room ...)"
        )
    want = trained_room_digest(meta)
    if want is not None and room_digest(room) != want:
        raise UserError(
            f"{path} was trained for another room {meta.room!r} (its geometry or absorption "
            f"differ from this room file's)"
        )
    if not poses:  # a use without the pose grid (flight) checks the room only
        return
    from acoustics.rooms import pose_grid

    grid = np.asarray(pose_grid(room, spacing=meta.spacing, norient=meta.norient))
    if pose_digest(grid) != meta.pose_digest:
        raise UserError(
            f"{path}: the pose grid of room {room.name!r} differs from the one the model was "
            f"trained on (spacing {meta.spacing} m, {meta.norient} orientations)"
        )


def atomic_torch_save(obj: dict, path: str | os.PathLike) -> None:
    """`torch.save` to a temporary file beside `path`, then `os.replace` it into place, so a
    crash mid-write never leaves a truncated checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_checkpoint(
    path: str | os.PathLike,
    model: Localizer,
    meta: CheckpointMeta,
    amplitudes: torch.Tensor,
    extra: dict | None = None,
) -> None:
    """Write a model checkpoint: config, weights (float32, CPU), learned modulation
    amplitudes (4, 10) [rad], the training meta, and an optional `extra` dict of plain
    values and tensors (training state)."""
    # Floating tensors as float32 (the training dtype); integer buffers (BatchNorm's
    # num_batches_tracked) keep their dtype.
    state = {
        k: v.detach().to("cpu", torch.float32 if v.is_floating_point() else v.dtype)
        for k, v in model.state_dict().items()
    }
    obj = {
        "format": FORMAT,
        "config": model.cfg.to_dict(),
        "meta": meta.to_dict(),
        "state_dict": state,
        "amplitudes": amplitudes.detach().to("cpu", torch.float64).clone(),
    }
    if extra is not None:
        obj["extra"] = extra
    atomic_torch_save(obj, path)


def _load_reason(exc: Exception) -> str:
    """A short reason for a failed `torch.load` (its first sentence; never torch's advice to
    pass weights_only=False, which must not be taken for a file that is not ours)."""
    text = " ".join(str(exc).split())
    if "Weights only load failed" in text or "weights_only" in text:
        return f"{type(exc).__name__}: not a torch file of tensors and plain values"
    first = text.split(". ")[0][:100] if text else "unreadable"
    return f"{type(exc).__name__}: {first}"


def read_checkpoint(path: str | os.PathLike, map_location: str = "cpu") -> dict:
    """The raw checkpoint dict (weights_only load), with its format checked."""
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"{path}: a directory, not a checkpoint file")
    if not path.is_file():
        raise MissingFileError(f"{path}: no such checkpoint file")
    if path.stat().st_size == 0:
        raise CheckpointError(f"{path}: not a dronesim checkpoint (empty file)")
    try:
        obj = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types for bad bytes; none is the user's bug
        raise CheckpointError(f"{path}: not a dronesim checkpoint ({_load_reason(exc)})") from None
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a dronesim checkpoint (not a {FORMAT} checkpoint)")
    for key in ("config", "meta", "state_dict", "amplitudes"):
        if key not in obj:
            raise CheckpointError(f"{path}: not a dronesim checkpoint (no {key!r} entry)")
    return obj


def check_meta(
    meta: CheckpointMeta,
    *,
    room: str | None = None,
    mic_array: np.ndarray | None = None,
    window: int | None = None,
) -> None:
    """Refuse a checkpoint trained for another room, microphone array or window length,
    with a message naming which."""
    if room is not None and room != meta.room:
        raise UserError(
            f"checkpoint was trained for room {meta.room!r}, not {room!r}; "
            f"train a model for {room!r} (dronesim train --room {room})"
        )
    if mic_array is not None:
        want = np.asarray(mic_array, dtype=np.float64)
        have = np.asarray(meta.mic_array, dtype=np.float64)
        if want.shape != have.shape:
            raise UserError(
                f"checkpoint was trained for a microphone array of {have.shape[0]} mics, "
                f"not {want.shape[0]}"
            )
        diff = float(np.max(np.abs(want - have))) if want.size else 0.0
        if diff > MIC_TOL:
            raise UserError(
                f"checkpoint was trained for another microphone array "
                f"(positions differ by up to {diff:.3g} m)"
            )
    if window is not None and int(window) != meta.window:
        raise UserError(
            f"checkpoint was trained for a window of {meta.window} samples, not {int(window)}"
        )


def load_checkpoint(
    path: str | os.PathLike,
    *,
    room=None,
    mic_array: np.ndarray | None = None,
    window: int | None = None,
    device: str = "cpu",
    check_poses: bool = True,
) -> tuple[Localizer, CheckpointMeta, torch.Tensor]:
    """Load (model in eval mode, meta, amplitudes (4, 10) float64 [rad]); refuse a
    checkpoint made for another room, microphone array or window (whichever are given).
    `room` is a name (compared with the checkpoint's) or a `Room` (then also its geometry,
    acoustics and, with `check_poses`, pose grid: `check_room`). A file that is not a
    checkpoint raises `dronesim.errors.CheckpointError` naming it."""

    obj = read_checkpoint(path)
    try:
        meta = CheckpointMeta.from_dict(obj["meta"])
        cfg = LocalizerConfig.from_dict(obj["config"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: not a dronesim checkpoint (bad metadata: {exc})") from None
    if room is not None and not isinstance(room, str):
        check_room(meta, room, path, poses=check_poses)
        room = room.name
    check_meta(meta, room=room, mic_array=mic_array, window=window)
    if cfg.window != meta.window:
        raise UserError(f"{path}: model window {cfg.window} != meta window {meta.window}")
    model = Localizer(cfg)
    try:
        model.load_state_dict(obj["state_dict"])
    except (RuntimeError, KeyError, TypeError) as exc:
        first = str(exc).strip().splitlines()[0][:120]
        raise CheckpointError(f"{path}: weights do not fit the model config ({first})") from None
    model.to(device).eval()
    return model, meta, obj["amplitudes"].to(torch.float64)


def export_half(src: str | os.PathLike, dst: str | os.PathLike) -> dict:
    """Write `src`'s checkpoint to `dst` with its floating weights in float16 (half the
    file; `load_checkpoint` casts them back to float32 on load, so what is evaluated is the
    rounded model: evaluate the written file, not the source). The modulation amplitudes
    and everything else are kept as they are. Returns {"bytes_src", "bytes_dst"}."""
    obj = read_checkpoint(src)
    obj["state_dict"] = {
        k: v.to(torch.float16) if v.is_floating_point() else v for k, v in obj["state_dict"].items()
    }
    atomic_torch_save(obj, dst)
    return {"bytes_src": Path(src).stat().st_size, "bytes_dst": Path(dst).stat().st_size}


if __name__ == "__main__":  # python -m attacks.checkpoint --half IN OUT
    import sys

    if len(sys.argv) != 4 or sys.argv[1] != "--half":
        sys.exit("usage: python -m attacks.checkpoint --half IN.pt OUT.pt")
    print(export_half(sys.argv[2], sys.argv[3]))

"""Evaluation of a localizer: the paper's scaled RMS on a split, per-sample errors and the
files `dronesim evaluate` writes (summary.json, errors.csv, heatmap.png).

Scaled RMS (the paper: "RMS between predicted and ground-truth locations after being
scaled to the [0, 1] range"). With scaled coordinates u = (x - xmin)/(xmax - xmin),
v = (y - ymin)/(ymax - ymin), the error of one sample is the root mean square over its two
coordinates,

    e_n = sqrt(((û_n - u_n)² + (v̂_n - v_n)²) / 2),

so that the training loss (MSE over both coordinates) is the mean of e_n², and the
reported figure is mean ± std of e_n over the split. The Euclidean scaled distance is
√2 · e_n; summary.json carries it too (`euclid_mean`, `euclid_std`) so either reading of the
paper can be compared.
"""

import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

SignalSource = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""synth(poses (B, 3) [x, y, yaw], amplitudes (4, 10) [rad]) -> mic signals (B, nmic, window)."""


def room_bbox(room) -> tuple[float, float, float, float]:
    """Floor bounding box (xmin, ymin, xmax, ymax) [m] of a `Room`."""
    floor = np.asarray(room.floor, dtype=np.float64)
    lo, hi = floor.min(axis=0), floor.max(axis=0)
    return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))


def scale_xy(xy: np.ndarray, bbox: tuple[float, float, float, float]) -> np.ndarray:
    """Positions (n, 2) [m] scaled to [0, 1]² by the bounding box."""
    xmin, ymin, xmax, ymax = bbox
    if not (xmax > xmin and ymax > ymin):
        raise ValueError(f"degenerate bounding box {bbox}")
    xy = np.asarray(xy, dtype=np.float64)
    return np.stack([(xy[:, 0] - xmin) / (xmax - xmin), (xy[:, 1] - ymin) / (ymax - ymin)], 1)


def unscale_xy(uv: np.ndarray, bbox: tuple[float, float, float, float]) -> np.ndarray:
    """Scaled positions (n, 2) back to metres (inverse of `scale_xy`)."""
    xmin, ymin, xmax, ymax = bbox
    uv = np.asarray(uv, dtype=np.float64)
    return np.stack([xmin + uv[:, 0] * (xmax - xmin), ymin + uv[:, 1] * (ymax - ymin)], 1)


@torch.no_grad()
def locate(
    model: torch.nn.Module,
    mic: np.ndarray,
    yaw: np.ndarray,
    bbox: tuple[float, float, float, float],
) -> np.ndarray:
    """Position fixes [m] (B, 2) from microphone windows (B, nmic, window) [Pa] and known
    yaw (B,) [rad]: what a closed-loop acoustic sensor calls once per window."""
    p = next(model.parameters())
    mic_t = torch.as_tensor(np.asarray(mic), dtype=p.dtype, device=p.device)
    yaw_t = torch.as_tensor(np.asarray(yaw), dtype=p.dtype, device=p.device).reshape(-1)
    if mic_t.ndim == 2:
        mic_t = mic_t[None]
    was_training = model.training
    model.eval()
    uv = model(mic_t, yaw_t).to("cpu", torch.float64).numpy()
    model.train(was_training)
    return unscale_xy(uv, bbox)


def scaled_rms(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-sample scaled RMS e_n (n,) between scaled predictions and targets (n, 2)."""
    return torch.sqrt(((pred - target) ** 2).mean(dim=-1))


def forward_poses(
    model: torch.nn.Module, synth: SignalSource, poses: torch.Tensor, amplitudes: torch.Tensor
) -> torch.Tensor:
    """Scaled predictions (B, 2) for poses (B, 3): synthesize, then run the model in its own
    dtype (MicSynth returns float64; the localizer trains in float32). Differentiable."""
    dt = next(model.parameters()).dtype
    return model(synth(poses, amplitudes).to(dt), poses[:, 2].to(dt))


@torch.no_grad()
def predict(
    model: torch.nn.Module,
    synth: SignalSource,
    poses: torch.Tensor,
    amplitudes: torch.Tensor,
    batch: int = 128,
) -> torch.Tensor:
    """Scaled predictions (n, 2) for poses (n, 3), synthesizing each batch on the fly."""
    was_training = model.training
    model.eval()
    out = []
    for b in range(0, poses.shape[0], batch):
        p = poses[b : b + batch]
        out.append(forward_poses(model, synth, p, amplitudes))
    model.train(was_training)
    if not out:
        raise ValueError("no poses to evaluate")
    return torch.cat(out)


@dataclass(frozen=True)
class EvalResult:
    """Per-sample results of one evaluation."""

    poses: np.ndarray
    """poses: evaluated poses [x, y, yaw] [m, m, rad] (n, 3)."""
    pred: np.ndarray
    """pred: predicted scaled positions (n, 2)."""
    target: np.ndarray
    """target: ground-truth scaled positions (n, 2)."""
    errors: np.ndarray
    """errors: per-sample scaled RMS e_n (n,)."""

    def summary(self) -> dict:
        """scaled_rms, rms_mean, rms_std, n (and the Euclidean reading, median and 90th
        percentile)."""
        e = self.errors
        return {
            "scaled_rms": float(np.sqrt(np.mean(e**2))),
            "rms_mean": float(e.mean()),
            "rms_std": float(e.std()),
            "n": int(e.size),
            "rms_median": float(np.median(e)),
            "rms_p90": float(np.percentile(e, 90)),
            "euclid_mean": float((np.sqrt(2.0) * e).mean()),
            "euclid_std": float((np.sqrt(2.0) * e).std()),
            "definition": "e_n = sqrt(mean over (x, y) of squared error scaled to [0,1] "
            "by the room bounding box); scaled_rms = sqrt(mean of e_n^2) (the figure of "
            "`dronesim attack` and the heatmap titles); rms_mean/rms_std = mean/std of e_n",
        }


def evaluate(
    model: torch.nn.Module,
    synth: SignalSource,
    poses: np.ndarray,
    bbox: tuple[float, float, float, float],
    amplitudes: torch.Tensor,
    batch: int = 128,
    device: str = "cpu",
    dtype: torch.dtype = torch.float32,
    delays: np.ndarray | None = None,
) -> EvalResult:
    """Evaluate `model` on poses (n, 3) with the modulation `amplitudes` (4, 10) [rad];
    `delays` (n, 4) [samples] delays each rotor's sound per pose (MicSynth.forward)."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] != 3:
        raise ValueError(f"poses must have shape (n, 3), got {poses.shape}")
    # Poses stay float64: the grid values are exact and MicSynth caches transfers by pose.
    poses_t = torch.as_tensor(poses, dtype=torch.float64, device=device)
    if delays is not None:
        delays = np.asarray(delays, dtype=np.float64)
        if delays.shape != (poses.shape[0], 4):
            raise ValueError(f"delays must have shape ({poses.shape[0]}, 4), got {delays.shape}")
        poses_t = torch.cat([poses_t, torch.as_tensor(delays, device=device)], dim=1)
    amp = torch.as_tensor(amplitudes, dtype=dtype, device=device)
    pred = predict(model, synth, poses_t, amp, batch).to("cpu", torch.float64)
    target = torch.as_tensor(scale_xy(poses[:, :2], bbox))
    errors = scaled_rms(pred, target)
    return EvalResult(poses, pred.numpy(), target.numpy(), errors.numpy())


def write_evaluation(
    result: EvalResult,
    out_dir: str | os.PathLike,
    bbox: tuple[float, float, float, float],
    floor: np.ndarray | None = None,
    title: str = "",
    extra: dict | None = None,
) -> dict:
    """Write summary.json, errors.csv and heatmap.png into out_dir; return the summary."""
    from attacks.heatmap import error_heatmap

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = result.summary()
    if extra:
        summary.update(extra)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    rows = np.column_stack([result.poses, result.target, result.pred, result.errors])
    np.savetxt(
        out / "errors.csv",
        rows,
        delimiter=",",
        header="x,y,yaw,u_true,v_true,u_pred,v_pred,scaled_rms",
        comments="",
        fmt="%.6g",
    )
    error_heatmap(result.poses, result.errors, bbox, out / "heatmap.png", floor=floor, title=title)
    return summary

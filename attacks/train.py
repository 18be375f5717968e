"""Joint training of the localizer and the rotor phase modulation (the paper's appendix and
Serussi et al. 2024): the 4 × 10 sine-basis amplitudes A_iτ [rad] are parameters, the
microphone signals are synthesized from them every batch (the data stream cannot be
precomputed, since the signals change with A), and both are optimized by Adam on the MSE
of the scaled position plus soft penalties that keep the schedule inside the motors'
analytic limits.

The signal source is any callable `synth(poses (B, 3), amplitudes (4, 10)) -> (B, nmic,
window)` differentiable in the amplitudes; `build_signal_source` makes the real one
(`acoustics.synth_torch.MicSynth`).
"""

import contextlib
import csv
import math
import os
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from attacks.checkpoint import (
    CheckpointMeta,
    pose_digest,
    read_checkpoint,
    save_checkpoint,
)
from attacks.evaluate import SignalSource, forward_poses, scale_xy, scaled_rms
from attacks.localizer import Localizer, LocalizerConfig, grow_into
from attacks.modulation import (  # noqa: F401  (re-exported: the training API in one place)
    apply_flown_modulation,
    balance_rows,
    flown_ripple,
    fly_learned_schedule,
    limit_rows,
    modulation_derivatives,
    modulation_penalty,
    rotor_jitter,
)
from attacks.train_config import (  # noqa: F401
    DEFAULT_ACCEL_LIMIT,
    DEFAULT_RATE_LIMIT,
    LIMIT_MARGIN,
    LR_FLOOR,
    TrainConfig,
    lr_factor,
    small_train_config,
)
from attacks.train_data import (  # noqa: F401
    FrozenWindows,
    build_poses,
    build_signal_source,
    default_mic_array,
    load_room,
    split_indices,
    window_cache_bytes,
)
from dronesim.constants import NMOD, NROTOR
from dronesim.errors import write_json


@dataclass
class TrainResult:
    """What `train` returns."""

    model: Localizer
    """model: the trained localizer (eval mode)."""
    amplitudes: torch.Tensor
    """amplitudes: learned modulation A (4, 10) [rad]."""
    rows: list[dict]
    """rows: one log row per epoch (also in log.csv)."""
    splits: dict[str, np.ndarray]
    """splits: train/val/test pose indices."""
    report: dict = field(default_factory=dict)
    """report: final figures and the feasibility verdicts (also in report.json)."""


CSV_FIELDS = (
    "epoch",
    "train_mse",
    "train_penalty",
    "val_rms_mean",
    "val_rms_std",
    "peak_rate",
    "peak_accel",
    "epoch_s",
)


def _write_csv(path: Path, rows: list[dict]) -> None:
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: r[k] for k in CSV_FIELDS})
    os.replace(tmp, path)


def _rng_state() -> dict:
    name, keys, pos, has_gauss, cached = np.random.get_state(legacy=True)
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "keys": torch.as_tensor(keys.astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached": float(cached),
        },
        "python": random.getstate(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    s = state["numpy"]
    keys = s["keys"].numpy().astype(np.uint32)
    np.random.set_state(("MT19937", keys, s["pos"], s["has_gauss"], s["cached"]))
    v, internal, gauss = state["python"]
    random.setstate((v, tuple(internal), gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _seed_all(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


def _tensorboard(out: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional: the CSV log is the record
        return None
    return SummaryWriter(str(out / "tb"))


class TrainStep:
    """How this process takes part in the training loop `train_loop`: the one-process
    default. The data-parallel job (`attacks.distributed.DataParallelStep`) overrides it:
    each rank takes a shard of every global batch, the gradients are summed across ranks,
    only rank 0 writes files. Everything else (initialization, shuffles, warm-up, frozen
    windows, penalties, projections, checkpoints and resume, the log and the report) is
    the loop's, once for both."""

    is_main = True
    """is_main: this process writes the files and the log."""
    min_batch = 2
    """min_batch: global batches smaller than this are skipped (the input standardization
    needs two samples)."""

    def describe(self) -> str:
        """Appended to the loop's opening line (where the job runs)."""
        return ""

    def prepare(self, model: torch.nn.Module, params: list[torch.Tensor]) -> None:
        """Before the first epoch: the model and the parameters the optimizers update."""

    def finish(self, model: torch.nn.Module) -> None:
        """After the last epoch, before the model is saved and returned."""

    @contextlib.contextmanager
    def saving(self, model: torch.nn.Module):
        """Around each checkpoint.pt written during training (model.pt is written after
        `finish`)."""
        yield

    def shard(self, idx: torch.Tensor) -> torch.Tensor:
        """This process's part of a global batch (or of the val split) of pose indices."""
        return idx

    def backward(self, pred, target, batch: int, pen, weight: float, frozen: bool) -> float:
        """Gradients of one step into .grad: the batch MSE of the scaled position plus
        `weight`·pen (the modulation penalty; not while A is frozen). pred, target: this
        process's (b, 2) rows of a global batch of `batch`. Returns the global batch MSE."""
        mse = ((pred - target) ** 2).mean()
        loss = mse if frozen else mse + weight * pen
        loss.backward()
        return mse.item()

    def mean_std(self, e: torch.Tensor, n: int) -> tuple[float, float]:
        """Mean and population std of the per-sample errors of the whole val split of n
        poses, from this process's part e (float64)."""
        return float(e.mean()), float(e.std(unbiased=False))

    def check_same(self, named: dict[str, torch.Tensor]) -> None:
        """Raise if these tensors differ between processes (no-op in one process)."""

    def extra(self) -> dict:
        """Entries added to the checkpoint's `extra` and to report.json."""
        return {}


def train(
    synth: SignalSource,
    poses: np.ndarray,
    meta: CheckpointMeta,
    loc_cfg: LocalizerConfig,
    cfg: TrainConfig,
    out_dir: str | os.PathLike,
    *,
    resume: bool = False,
    device: str = "cpu",
    dtype: torch.dtype = torch.float32,
    log: Callable[[str], None] | None = print,
    fly_check: Callable[[np.ndarray], dict] | None = fly_learned_schedule,
    time_budget_s: float | None = None,
    progress: bool = False,
    checkpoint_every: int = 1,
) -> TrainResult:
    """Train the localizer jointly with the modulation on the pose grid `poses` (n, 3).

    Writes into out_dir: checkpoint.pt (atomically after every epoch, with optimizer and
    RNG states), log.csv (one row per epoch), and at the end model.pt (weights, A, meta),
    config.json and report.json. With `resume`, continues from checkpoint.pt and gives the
    same result as an uninterrupted run; `cfg.epochs` may grow (not under `lr_decay`, whose
    schedule runs over them), nothing else may change.
    With `time_budget_s`, stops after the first epoch that ends past the budget (a device
    call with a wall-clock limit then ends on a checkpoint; `--resume` goes on from it).
    With `progress`, a bar over the epochs (steps within the epoch, ETA; dronesim.progress)
    replaces the per-step log lines; the per-epoch lines are printed above it.
    `checkpoint_every` N > 1 writes checkpoint.pt only after every N-th epoch, the last one
    and the one the time budget stops after (a paper-size checkpoint is ~0.5 GB with both
    Adam states; a run killed in between resumes from the last one written, exactly).
    """
    return train_loop(
        synth, poses, meta, loc_cfg, cfg, out_dir, TrainStep(), resume=resume, device=device,
        dtype=dtype, log=log, fly_check=fly_check, time_budget_s=time_budget_s,
        progress=progress, checkpoint_every=checkpoint_every,
    )  # fmt: skip


def train_loop(
    synth: SignalSource,
    poses: np.ndarray,
    meta: CheckpointMeta,
    loc_cfg: LocalizerConfig,
    cfg: TrainConfig,
    out_dir: str | os.PathLike,
    step: TrainStep,
    *,
    resume: bool = False,
    device: str = "cpu",
    dtype: torch.dtype = torch.float32,
    log: Callable[[str], None] | None = print,
    fly_check: Callable[[np.ndarray], dict] | None = fly_learned_schedule,
    time_budget_s: float | None = None,
    progress: bool = False,
    checkpoint_every: int = 1,
) -> TrainResult:
    """The one training loop (`train`'s documentation), with `step` deciding how this
    process takes part (`TrainStep`: one process; `attacks.distributed`: one rank of a
    data-parallel job, which passes time_budget_s=None so that every rank runs every
    epoch). Only the main process logs, writes files and runs `fly_check`."""
    t_start = time.perf_counter()
    if not (isinstance(checkpoint_every, int) and checkpoint_every >= 1):
        raise ValueError(f"checkpoint_every must be an integer >= 1, got {checkpoint_every!r}")
    out = Path(out_dir)
    main = step.is_main
    if main:
        out.mkdir(parents=True, exist_ok=True)
    log = log if main else None
    say = log or (lambda _s: None)
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] != 3:
        raise ValueError(f"poses must have shape (n, 3), got {poses.shape}")
    if meta.pose_digest != pose_digest(poses):
        raise ValueError("meta.pose_digest does not match the pose array")
    if loc_cfg.window != meta.window:
        raise ValueError(f"localizer window {loc_cfg.window} != meta window {meta.window}")
    splits = split_indices(poses, cfg.split_seed, cfg.split)
    # Poses stay float64: the grid values are exact and MicSynth caches transfers by pose.
    poses_t = torch.as_tensor(poses, dtype=torch.float64, device=device)
    if cfg.phase_jitter > 0 or cfg.time_jitter > 0:  # 4 more pose columns: rotor delays
        delays = rotor_jitter(len(poses), cfg.phase_jitter, cfg.seed, cfg.time_jitter)
        poses_t = torch.cat([poses_t, torch.as_tensor(delays, device=device)], dim=1)
    targets = torch.as_tensor(scale_xy(poses[:, :2], meta.bbox), dtype=dtype, device=device)
    train_idx = torch.as_tensor(splits["train"], device=device)
    val_idx = torch.as_tensor(splits["val"], device=device)
    ckpt_path = out / "checkpoint.pt"
    for stale in out.glob("*.tmp") if main else ():  # a job killed mid-write (SIGKILL)
        stale.unlink(missing_ok=True)

    _seed_all(cfg.seed)
    model = Localizer(loc_cfg).to(device=device, dtype=dtype)
    if cfg.train_modulation:
        init = cfg.init_amplitude_std * torch.randn(NROTOR, NMOD, dtype=torch.float64)
        if cfg.collective_modulation:
            init = init.mean(0, keepdim=True).expand(NROTOR, NMOD) * math.sqrt(NROTOR)
        if cfg.balanced_modulation:
            init = balance_rows(init)
        if cfg.limit_modulation:
            init = limit_rows(init, cfg.rate_limit, cfg.accel_limit)
    else:
        init = torch.zeros(NROTOR, NMOD, dtype=torch.float64)
    if cfg.init_from:
        src = read_checkpoint(cfg.init_from)
        if cfg.init_partial and cfg.init_grow:
            raise ValueError("--init-partial and --init-grow exclude each other: choose one")
        if src.get("config") != loc_cfg.to_dict() and not (cfg.init_partial or cfg.init_grow):
            raise ValueError(
                f"--init-from {cfg.init_from}: localizer size differs from this run "
                "(--init-partial copies the tensors whose shapes match, --init-grow starts "
                "a larger model as the same function)"
            )
        if cfg.init_grow:
            try:
                grown = grow_into(
                    model, src["state_dict"], LocalizerConfig.from_dict(src["config"])
                )
            except ValueError as e:
                raise ValueError(f"--init-grow from {cfg.init_from}: {e}") from None
            say(f"init-from {cfg.init_from}: grown ({', '.join(grown) or 'same size'})")
        elif cfg.init_partial:
            own = model.state_dict()
            take = {
                k: v for k, v in src["state_dict"].items() if k in own and own[k].shape == v.shape
            }
            model.load_state_dict(take, strict=False)
            left = sorted(k for k in own if k not in take)
            say(
                f"init-from {cfg.init_from}: {len(take)} of {len(own)} tensors copied; "
                f"fresh: {', '.join(left) if left else 'none'}"
            )
        else:
            model.load_state_dict(src["state_dict"])
        model.to(device=device, dtype=dtype)
        init = src["amplitudes"].to(torch.float64)
        if cfg.collective_modulation:
            init = init.mean(0, keepdim=True).expand(NROTOR, NMOD).clone()
        if cfg.balanced_modulation:
            init = balance_rows(init)
        if cfg.limit_modulation:
            init = limit_rows(init, cfg.rate_limit, cfg.accel_limit)
    amplitudes = torch.nn.Parameter(init.to(device=device, dtype=dtype))
    amplitudes.requires_grad_(cfg.train_modulation)
    opt_loc = torch.optim.Adam(model.parameters(), lr=cfg.lr_localizer)
    opt_mod = torch.optim.Adam([amplitudes], lr=cfg.lr_modulation)
    shuffle = torch.Generator().manual_seed(cfg.seed + 1)
    rows: list[dict] = []
    start_epoch = 0

    if resume and ckpt_path.exists():
        obj = read_checkpoint(ckpt_path)
        extra = obj["extra"]
        saved_cfg = TrainConfig.from_dict(extra["train_config"])
        diff = [
            f.name
            for f in fields(TrainConfig)
            if f.name != "epochs" and getattr(saved_cfg, f.name) != getattr(cfg, f.name)
        ]
        if cfg.lr_decay != "none" and saved_cfg.epochs != cfg.epochs:
            diff.append("epochs (the learning-rate decay runs over them)")
        if diff:
            raise ValueError(f"cannot resume {ckpt_path}: training settings differ in {diff}")
        if obj["config"] != loc_cfg.to_dict():
            raise ValueError(f"cannot resume {ckpt_path}: localizer config differs")
        if CheckpointMeta.from_dict(obj["meta"]) != meta:
            raise ValueError(f"cannot resume {ckpt_path}: room/mic array/window/pose grid differ")
        model.load_state_dict(obj["state_dict"])
        model.to(device=device, dtype=dtype)
        with torch.no_grad():
            amplitudes.copy_(obj["amplitudes"].to(device=device, dtype=dtype))
        opt_loc.load_state_dict(extra["opt_loc"])
        opt_mod.load_state_dict(extra["opt_mod"])
        shuffle.set_state(extra["shuffle"])
        _set_rng_state(extra["rng"])
        rows = list(extra["rows"])
        start_epoch = int(extra["epoch"])
        say(f"resumed from {ckpt_path} after epoch {start_epoch}")
    elif resume:
        say(f"no checkpoint in {out}; starting fresh")

    step.prepare(model, list(model.parameters()) + ([amplitudes] if cfg.train_modulation else []))
    step.check_same({"initial weights": _flat(model.parameters())})
    tb = _tensorboard(out) if main else None
    n_train = int(train_idx.numel())
    steps = math.ceil(n_train / cfg.batch)
    say(
        f"training {model.num_parameters()} parameters on {n_train} poses "
        f"({steps} steps/epoch), val {val_idx.numel()}, test {len(splits['test'])}"
        f"{step.describe()}"
    )
    frozen_windows = FrozenWindows(
        synth, poses_t, dtype, window_cache_bytes(), fill=torch.cat([train_idx, val_idx]), log=say
    )
    if cfg.flown_modulation and not hasattr(synth, "set_theta_offset"):
        raise ValueError("flown_modulation needs a signal source with set_theta_offset (MicSynth)")
    ripple_key = None
    bar = None
    if progress and main:
        from dronesim.progress import bar as progress_bar

        bar = progress_bar(
            total=(cfg.epochs - start_epoch) * steps, desc="train", unit="step", leave=True
        )
        if not bar.disable:
            say = bar.write  # epoch lines above the bar, not through it
    for epoch in range(start_epoch, cfg.epochs):
        t0 = time.perf_counter()
        for opt, lr in ((opt_loc, cfg.lr_localizer), (opt_mod, cfg.lr_modulation)):
            for group in opt.param_groups:
                group["lr"] = lr * lr_factor(cfg, epoch)
        key = amplitudes.detach().cpu().numpy().tobytes()
        if cfg.flown_modulation and key != ripple_key:  # A moved since the last ripple
            apply_flown_modulation(synth, amplitudes)
            ripple_key = key
        frozen = not cfg.train_modulation or epoch < cfg.modulation_warmup
        if not frozen:  # joint epochs synthesize every batch: free the warm-up's windows
            frozen_windows.clear()
        model.train()
        perm = torch.randperm(n_train, generator=shuffle).to(device)
        sum_mse = sum_pen = 0.0
        n_seen = 0
        for k in range(steps):
            gidx = train_idx[perm[k * cfg.batch : (k + 1) * cfg.batch]]
            batch = int(gidx.numel())
            if batch < step.min_batch:  # the input standardization needs two samples
                continue
            idx = step.shard(gidx)
            p = poses_t[idx]
            if frozen:  # A does not move this epoch: reuse the synthesized windows
                pred = model(frozen_windows.windows(idx, amplitudes), p[:, 2].to(dtype))
            else:
                pred = forward_poses(model, synth, p, amplitudes)
            pen, _, _ = modulation_penalty(
                amplitudes, cfg.rate_limit, cfg.accel_limit, cfg.fs, cfg.P
            )
            opt_loc.zero_grad(set_to_none=True)
            opt_mod.zero_grad(set_to_none=True)
            mse = step.backward(pred, targets[idx], batch, pen, cfg.penalty_weight, frozen)
            opt_loc.step()
            if not frozen:
                opt_mod.step()
                if cfg.collective_modulation:  # project onto equal rows
                    with torch.no_grad():
                        amplitudes.copy_(amplitudes.mean(0, keepdim=True).expand_as(amplitudes))
                if cfg.balanced_modulation:
                    with torch.no_grad():
                        amplitudes.copy_(balance_rows(amplitudes))
                if cfg.limit_modulation:
                    with torch.no_grad():
                        amplitudes.copy_(limit_rows(amplitudes, cfg.rate_limit, cfg.accel_limit))
            sum_mse += mse * batch
            sum_pen += pen.item() * batch
            n_seen += batch
            if bar is not None:
                bar.set_postfix(epoch=f"{epoch + 1}/{cfg.epochs}", mse=f"{mse:.2e}")
                bar.update(1)
            elif log and (k + 1) % max(1, steps // 10) == 0 and steps > 1:
                say(f"  epoch {epoch + 1}/{cfg.epochs} step {k + 1}/{steps} mse {mse:.3e}")
        with torch.no_grad():
            _, peak_rate, peak_accel = modulation_penalty(
                amplitudes, cfg.rate_limit, cfg.accel_limit, cfg.fs, cfg.P
            )
        val = _val_rms(step, model, frozen_windows, targets, val_idx, amplitudes, cfg.batch)
        row = {
            "epoch": epoch + 1,
            "train_mse": sum_mse / max(n_seen, 1),
            "train_penalty": sum_pen / max(n_seen, 1),
            "val_rms_mean": val[0],
            "val_rms_std": val[1],
            "peak_rate": float(peak_rate.max()),
            "peak_accel": float(peak_accel.max()),
            "epoch_s": time.perf_counter() - t0,
        }
        rows.append(row)
        extra = {
            "epoch": epoch + 1,
            "train_config": cfg.to_dict(),
            "opt_loc": opt_loc.state_dict(),
            "opt_mod": opt_mod.state_dict(),
            "shuffle": shuffle.get_state(),
            "rng": _rng_state(),
            "rows": rows,
            **step.extra(),
        }
        budget_hit = time_budget_s is not None and time.perf_counter() - t_start > time_budget_s
        save = budget_hit or epoch + 1 == cfg.epochs or (epoch + 1) % checkpoint_every == 0
        if main and save:
            with step.saving(model):
                save_checkpoint(ckpt_path, model, meta, amplitudes, extra)
        if main:
            _write_csv(out / "log.csv", rows)
        if tb is not None:
            for k in CSV_FIELDS[1:]:
                tb.add_scalar(k, row[k], epoch + 1)
        say(
            f"epoch {epoch + 1}/{cfg.epochs}: train mse {row['train_mse']:.3e} "
            f"val scaled RMS {val[0]:.4f} ± {val[1]:.4f}  peak φ' {row['peak_rate']:.2f} rad/s "
            f"φ'' {row['peak_accel']:.1f} rad/s²  ({row['epoch_s']:.1f} s)"
        )
        if budget_hit:
            if epoch + 1 < cfg.epochs:
                say(f"time budget {time_budget_s:.0f} s spent: stopping after epoch {epoch + 1}")
            break
    if tb is not None:
        tb.close()
    if bar is not None:
        bar.close()
        say = log or (lambda _s: None)
    if rows and main:  # a job killed between its last checkpoint and log.csv: log from rows
        _write_csv(out / "log.csv", rows)
    step.check_same({"weights": _flat(model.parameters()), "amplitudes": amplitudes.detach()})
    step.finish(model)
    model.eval()
    amp = amplitudes.detach().to("cpu", torch.float64)
    if not main:
        return TrainResult(model, amp, rows, splits, {})
    save_checkpoint(  # after step.finish: the model as handed back
        out / "model.pt", model, meta, amp, {"train_config": cfg.to_dict(), "epoch": len(rows)}
    )
    with torch.no_grad():
        _, peak_rate, peak_accel = modulation_penalty(
            amp, cfg.rate_limit, cfg.accel_limit, cfg.fs, cfg.P
        )
    analytic_ok = bool(
        float(peak_rate.max()) <= cfg.rate_limit and float(peak_accel.max()) <= cfg.accel_limit
    )
    report = {
        "epochs": cfg.epochs,
        "epochs_done": len(rows),
        "complete": len(rows) >= cfg.epochs,
        "val_rms_mean": rows[-1]["val_rms_mean"] if rows else None,
        "val_rms_std": rows[-1]["val_rms_std"] if rows else None,
        "amplitudes": amp.tolist(),
        "peak_rate": peak_rate.tolist(),
        "peak_accel": peak_accel.tolist(),
        "analytic_limits": {
            "rate_limit": cfg.rate_limit,
            "accel_limit": cfg.accel_limit,
            "within": analytic_ok,
        },
        "flight_check": fly_check(amp.numpy()) if fly_check is not None else {"status": "not run"},
        **step.extra(),
    }
    config = {"localizer": loc_cfg.to_dict(), "train": cfg.to_dict(), "meta": meta.to_dict()}
    write_json(out / "config.json", config)
    write_json(out / "report.json", report, nonfinite="null")  # NaN: an empty split
    say(
        f"done: soft modulation limits (φ', φ'') {'met' if analytic_ok else 'exceeded'}; "
        f"flight check: {report['flight_check']['status']}"
    )
    return TrainResult(model, amp, rows, splits, report)


@torch.no_grad()
def _val_rms(step: TrainStep, model, windows: FrozenWindows, targets, idx, amplitudes, batch):
    """Mean and std of the scaled RMS over poses idx, as `evaluate.predict` computes it
    (eval mode, batches of `batch`), through the window store (A is fixed here); each
    process predicts its `step.shard` of idx."""
    n = int(idx.numel())
    if n == 0:
        return (float("nan"), float("nan"))
    part = step.shard(idx)
    e = torch.zeros(0, dtype=torch.float64)
    if part.numel():
        was_training = model.training
        model.eval()
        pred = torch.cat(
            [
                model(windows.windows(b, amplitudes), windows.poses_t[b, 2].to(windows.dtype))
                for b in torch.split(part, batch)
            ]
        )
        model.train(was_training)
        e = scaled_rms(pred.double(), targets[part].double())
    return step.mean_std(e, n)


def _flat(tensors) -> torch.Tensor:
    return torch.cat([t.detach().reshape(-1) for t in tensors])

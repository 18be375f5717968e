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
from dataclasses import asdict, dataclass, field, fields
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
from attacks.localizer import Localizer, LocalizerConfig
from dronesim.constants import FS, NMOD, NROTOR, OMEGA, WINDOW, P
from dronesim.errors import write_json
from dronesim.feasibility import THRUST_RIPPLE_MAX, TORQUE_MARGIN
from dronesim.model import load_quadrotor

LIMIT_MARGIN = 0.9
"""The soft penalty starts at this fraction of an analytic limit: a soft penalty lets the
optimum sit slightly past its threshold, and the flight check must still pass."""

DEFAULT_RATE_LIMIT = LIMIT_MARGIN * (math.sqrt(1.0 + THRUST_RIPPLE_MAX) - 1.0) * OMEGA
"""Default peak |φ'| [rad/s] = 15.7: speed Ω + φ' keeps thrust (∝ speed²) within +25 % of
hover (the tighter side of ±25 %: φ' ≤ 0.118 Ω = 17.4 rad/s), with LIMIT_MARGIN."""


def _accel_limit() -> float:
    """LIMIT_MARGIN × the largest φ'' [rad/s²] whose torque J φ'' + k_Q ψ'² stays inside
    TORQUE_MARGIN of the motor's peak torque at the fastest allowed speed; J, k_Q and the
    peak torque are read from the quadrotor model (assets/quadrotor.xml)."""
    p = load_quadrotor().params
    speed = (1.0 + DEFAULT_RATE_LIMIT / OMEGA) * OMEGA
    J = float(np.max(p.J_rotor))
    return LIMIT_MARGIN * (TORQUE_MARGIN * p.tau_max - p.k_Q * speed**2) / J


DEFAULT_ACCEL_LIMIT = _accel_limit()
"""Default peak |φ''| [rad/s²] ≈ 2.3e3 (`_accel_limit`). The real bounds are
dronesim.feasibility's (speed, torque with the motor lag, thrust ripple); these defaults
only keep the optimizer near them, and the final flight check decides."""


@dataclass(frozen=True)
class TrainConfig:
    """Optimization settings of the joint training (defaults: the paper's)."""

    epochs: int = 80
    """epochs: passes over the training split."""
    batch: int = 128
    """batch: poses per optimizer step."""
    lr_localizer: float = 1e-5
    """lr_localizer: Adam learning rate of the localizer."""
    lr_modulation: float = 0.05
    """lr_modulation: Adam learning rate of the modulation amplitudes [rad per step scale]."""
    train_modulation: bool = True
    """train_modulation: optimize A jointly; False keeps A frozen at zero (the baseline)."""
    init_amplitude_std: float = 0.1
    """init_amplitude_std: std of the seeded normal initialization of A [rad]."""
    rate_limit: float = DEFAULT_RATE_LIMIT
    """rate_limit: peak |φ'| allowed before the soft penalty acts [rad/s]."""
    accel_limit: float = DEFAULT_ACCEL_LIMIT
    """accel_limit: peak |φ''| allowed before the soft penalty acts [rad/s²]."""
    penalty_weight: float = 1.0
    """penalty_weight: weight of the kinematic penalty against the MSE."""
    modulation_warmup: int = 0
    """modulation_warmup: epochs at the start during which A stays at its (random, seeded)
    initialization and only the localizer learns; joint training follows. A localizer that
    has not learned yet gives A no useful gradient, while Adam still moves every A_iτ by
    about lr_modulation per step, so the input changes under it faster than it learns: in
    `office` and `apartment` joint training from step 0 stayed at the mean predictor,
    while a localizer trained on a frozen random A localized (docs/localizer.md). Frozen
    epochs also reuse the synthesized windows (`FrozenWindows`), so they cost little."""
    collective_modulation: bool = False
    """collective_modulation: one modulation row shared by the 4 rotors (projected after
    every step). It exerts no torque on the body, so in hover the rotors keep their
    relative phases (docs/flight.md); per-rotor modulation is the paper's."""
    phase_jitter: float = 0.0
    """phase_jitter: D [samples]; each grid pose gets its own per-rotor delays of the
    rotors' sound, uniform in [-D, D] (drawn once, seeded by `seed`), in training and
    validation. In flight the attitude loop moves single rotors off the schedule by several
    samples per second, and a localizer trained at D = 0 fails on a 1-sample offset
    (docs/closed-loop.md); D > 0 trains it to tolerate them. Test evaluations
    (`dronesim evaluate`) stay at D = 0 unless `--phase-jitter` asks."""
    flown_modulation: bool = False
    """flown_modulation: synthesize from the schedule's shaft angles plus the rotors'
    periodic deviation in hover flight (`flown_ripple`, recomputed whenever A has moved
    since, at an epoch's start), i.e. train on the sound the drone makes when flying the
    schedule rather than on the commanded schedule's. Needs a signal source with
    `set_theta_offset` (MicSynth)."""
    time_jitter: float = 0.0
    """time_jitter: T [samples]; each grid pose also gets one delay uniform in [-T, T]
    common to all rotors (a time shift of the drone's whole sound: what a window timed
    off the rotors' common drift sees), drawn like `phase_jitter`."""
    balanced_modulation: bool = False
    """balanced_modulation: rows of A rescaled to their RMS norm at initialization and after
    every step (`balance_rows`), so every rotor's ⟨φ_i'²⟩ is the same: in hover the rotors
    then drift together rather than apart (docs/closed-loop.md: ±1.5 instead of ±4 samples
    per window for the shipped room model's A)."""
    init_from: str = ""
    """init_from: a localizer checkpoint (model.pt or checkpoint.pt of the same localizer
    size) whose weights and modulation A start the training instead of a random init (A
    then balanced and projected as the options below say): fine-tuning a trained model for a
    changed modulation, e.g. the balanced rows phase-locked flight needs, costs a fraction
    of training it afresh. "" trains from scratch."""
    seed: int = 0
    """seed: seeds model init, A init, batch order (torch, numpy and python RNGs)."""
    split_seed: int = 0
    """split_seed: seed of the train/val/test split (kept apart from `seed`, so retraining
    with another seed keeps the same test set)."""
    split: tuple[float, float, float] = (0.8, 0.1, 0.1)
    """split: fractions of grid positions for train, val, test."""
    fs: float = FS
    """fs: sample rate [Hz] of the modulation's time axis."""
    P: int = P
    """P: modulation period [samples]."""

    def __post_init__(self) -> None:
        if self.epochs < 0 or self.batch < 1:
            raise ValueError(f"epochs must be >= 0 and batch >= 1, got {self.epochs}, {self.batch}")
        for name in ("phase_jitter", "time_jitter"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"TrainConfig.{name} must be finite and >= 0 samples, got {v}")
        if self.modulation_warmup < 0:
            raise ValueError(f"modulation_warmup must be >= 0, got {self.modulation_warmup}")
        for name in ("lr_localizer", "lr_modulation", "rate_limit", "accel_limit"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TrainConfig.{name} must be > 0, got {getattr(self, name)}")
        if len(self.split) != 3 or min(self.split) < 0 or abs(sum(self.split) - 1) > 1e-9:
            raise ValueError(
                f"split must be three non-negative fractions summing to 1: {self.split}"
            )

    def to_dict(self) -> dict:
        """Plain dict (JSON and checkpoint safe)."""
        d = asdict(self)
        d["split"] = list(self.split)
        return d

    @staticmethod
    def from_dict(d: dict) -> "TrainConfig":
        """Inverse of `to_dict` (a checkpoint written before a field existed gets its
        default, which is what that run used)."""
        d = dict(d)
        d.setdefault("modulation_warmup", 0)
        d.setdefault("collective_modulation", False)
        d.setdefault("phase_jitter", 0.0)
        d.setdefault("time_jitter", 0.0)
        d.setdefault("flown_modulation", False)
        d.setdefault("balanced_modulation", False)
        d.setdefault("init_from", "")
        d["split"] = tuple(d["split"])
        return TrainConfig(**d)


def small_train_config(**overrides) -> TrainConfig:
    """The `small` preset: lr 1e-3 for the localizer (1e-5 is the paper's for width 1024 and
    80 epochs of ~40 000 samples; a width-128 model on a CPU budget needs larger steps) and
    20 epochs. Everything else as the paper."""
    base = {"lr_localizer": 1e-3, "epochs": 20}
    base.update(overrides)
    return TrainConfig(**base)


# ----------------------------------------------------------------------------------------
# Modulation kinematics in closed form


def modulation_derivatives(
    amplitudes: torch.Tensor, fs: float = FS, period: int = P, n: int | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """φ'_i(t) [rad/s] and φ''_i(t) [rad/s²] (nrotor, n) of the sine schedule
    φ_i(t) = Σ_τ A_iτ sin(2πτ t fs/P)/τ on n samples t = k/fs spanning one period:

        φ'_i(t)  =  Σ_τ A_iτ (2π fs/P)      cos(2πτ t fs/P)
        φ''_i(t) = −Σ_τ A_iτ (2π fs/P)² τ   sin(2πτ t fs/P)
    """
    n = period if n is None else n
    tau = torch.arange(
        1, amplitudes.shape[-1] + 1, dtype=amplitudes.dtype, device=amplitudes.device
    )
    t = torch.arange(n, dtype=amplitudes.dtype, device=amplitudes.device) * (period / n) / fs
    w = 2.0 * math.pi * fs / period
    arg = w * tau[:, None] * t[None, :]  # (nmod, n)
    rate = amplitudes @ (w * torch.cos(arg))
    accel = amplitudes @ (-(w**2) * tau[:, None] * torch.sin(arg))
    return rate, accel


def modulation_penalty(
    amplitudes: torch.Tensor,
    rate_limit: float = DEFAULT_RATE_LIMIT,
    accel_limit: float = DEFAULT_ACCEL_LIMIT,
    fs: float = FS,
    period: int = P,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Soft kinematic penalty Σ_i relu(max_t|φ'_i|/rate_limit − 1)² + relu(max_t|φ''_i|/
    accel_limit − 1)² (zero inside the limits), with the peaks (nrotor,) of |φ'| and |φ''|.
    One period sampled at fs (P points) resolves the peaks: the top harmonic has P/NMOD =
    410 samples per cycle, so a peak is missed by at most 1 − cos(π/410) ≈ 3e-5 relative."""
    rate, accel = modulation_derivatives(amplitudes, fs, period)
    peak_rate = rate.abs().amax(dim=-1)
    peak_accel = accel.abs().amax(dim=-1)
    pen = (torch.relu(peak_rate / rate_limit - 1.0) ** 2).sum() + (
        torch.relu(peak_accel / accel_limit - 1.0) ** 2
    ).sum()
    return pen, peak_rate, peak_accel


# ----------------------------------------------------------------------------------------
# Data: the pose grid, its fixed split, and the real signal source


def split_indices(
    poses: np.ndarray, seed: int, fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)
) -> dict[str, np.ndarray]:
    """Fixed train/val/test split of a pose grid (n, 3) by grid *position*: all orientations
    of one (x, y) fall in the same split, so the test set holds positions never seen in
    training. Deterministic in `seed`; returns sorted int64 index arrays."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] != 3 or poses.shape[0] == 0:
        raise ValueError(f"poses must be a non-empty (n, 3) array, got {poses.shape}")
    _, group = np.unique(np.round(poses[:, :2], 6), axis=0, return_inverse=True)
    group = group.reshape(-1)
    ngroup = int(group.max()) + 1
    order = np.random.default_rng(seed).permutation(ngroup)
    n_test = int(round(fractions[2] * ngroup))
    n_val = int(round(fractions[1] * ngroup))
    if ngroup >= 3:
        n_test = max(n_test, 1) if fractions[2] > 0 else 0
        n_val = max(n_val, 1) if fractions[1] > 0 else 0
    n_train = ngroup - n_test - n_val
    if n_train < 1:
        raise ValueError(f"pose grid has {ngroup} positions: too few for split {fractions}")
    part = np.empty(ngroup, dtype=np.int64)
    part[order[:n_train]] = 0
    part[order[n_train : n_train + n_val]] = 1
    part[order[n_train + n_val :]] = 2
    p = part[group]
    return {name: np.flatnonzero(p == k) for k, name in enumerate(("train", "val", "test"))}


def default_mic_array() -> np.ndarray:
    """Microphone positions in the body frame (nmic, 3) [m]: `acoustics.mics.mic_positions`
    of a drone at the origin, in the rotor plane."""
    from acoustics.mics import mic_positions

    return np.asarray(mic_positions(np.zeros(3), 0.0), dtype=np.float64)


def load_room(name_or_path: str):
    """The `Room` for a built-in name or plan path (`acoustics.rooms.load_room`)."""
    from acoustics.rooms import load_room as _load_room

    return _load_room(name_or_path)


def build_signal_source(room, order: int, window: int, device: str = "cpu") -> SignalSource:
    """The real signal source for a room: `acoustics.synth_torch.MicSynth` with the default
    rotor source model."""
    from acoustics.sources import load_default_source_model
    from acoustics.synth_torch import MicSynth

    return MicSynth(room, load_default_source_model(), order, window=window, device=device)


def build_poses(room, spacing: float, norient: int) -> np.ndarray:
    """The room's training pose grid (n, 3) [x, y, yaw] (`acoustics.rooms.pose_grid`)."""
    from acoustics.rooms import pose_grid

    return np.asarray(pose_grid(room, spacing=spacing, norient=norient), dtype=np.float64)


# ----------------------------------------------------------------------------------------
# The flight check of the learned schedule


def fly_learned_schedule(amplitudes: np.ndarray) -> dict:
    """Check the learned schedule with the flight core: `dronesim.feasibility.check(
    SineSchedule(A))` runs the analytic limits and, if they hold, flies the schedule in
    MuJoCo while hovering. Returns {"status": "passed" | "failed", "flown": ..., "detail": ...}
    (train() reports "not run" when it is given no fly_check)."""
    from dronesim.feasibility import check
    from dronesim.schedule import SineSchedule

    result = check(SineSchedule(np.asarray(amplitudes, dtype=np.float64)))
    simulated = result.get("simulated")
    if simulated is None:  # the analytic check failed, so the flight was not attempted
        return {"status": "failed", "flown": False, "detail": result}
    return {"status": "passed" if result["feasible"] else "failed", "flown": True, "detail": result}


def flown_ripple(
    amplitudes: np.ndarray, settle_windows: int = 2, phase_control: str = "speed"
) -> np.ndarray:
    """The rotors' periodic deviation from the schedule SineSchedule(A) in hover flight,
    (NROTOR, P) [rad of signed shaft angle], to add to the schedule's angles
    (`MicSynth.set_theta_offset`).

    Flown in MuJoCo with the flight controller (truth sensor, hover at the default start),
    the modulation faded in over one window (`Schedule.ramped`); the period starting at
    sample settle_windows·WINDOW (a multiple of P: the schedule's period start) is taken
    from `EpisodeLog.shaft_angles_at_fs`, minus the commanded angles, minus the line
    through its values at the period's two ends (the slow common and differential drift,
    which encoder-timed windows and `phase_jitter` cover; a least-squares line would also
    take the ripple's own projection on a line), minus its mean. What is left is the
    attitude loop's periodic answer to the modulation's torques: ±10-16 samples per rotor
    for the shipped room model's A (docs/closed-loop.md), linear in A, the same wherever
    the drone hovers. That is the speed-only rotor control's ripple (`phase_control`
    "speed", the default here); phase-locked rotors ("angle", the flight default) leave a
    small fraction of it (docs/flight.md)."""
    from dronesim.episode import EpisodeConfig, run_episode
    from dronesim.schedule import SineSchedule, commanded_shaft_angles

    if settle_windows < 2:
        raise ValueError("flown_ripple needs the fade-in window and one more to settle")
    a = np.asarray(amplitudes, dtype=np.float64)
    base = SineSchedule(a)
    n0 = settle_windows * WINDOW
    cfg = EpisodeConfig(phase_control=phase_control)
    log = run_episode(base.ramped(WINDOW / FS), duration=(n0 + 2 * P) / FS, config=cfg)
    _, theta = log.shaft_angles_at_fs()
    n = np.arange(n0, n0 + P + 1)
    dev = theta[:, n0 : n0 + P + 1] - commanded_shaft_angles(base, n / FS)
    u = (n - n0) / P
    dev = dev - (dev[:, -1:] - dev[:, :1]) * u[None, :]  # periodic: equal ends
    dev = dev[:, :P]
    return dev - dev.mean(1, keepdims=True)


# ----------------------------------------------------------------------------------------
# Training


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


def balance_rows(a: torch.Tensor) -> torch.Tensor:
    """A with every row rescaled to the rows' RMS norm: ⟨φ_i'²⟩ = (w0²/2) Σ_τ A_iτ² is then
    the same for every rotor (all-zero rows stay zero)."""
    n = a.norm(dim=1, keepdim=True)
    target = n.pow(2).mean().sqrt()
    return torch.where(n > 0, a * (target / n.clamp_min(1e-300)), a)


def apply_flown_modulation(synth, amplitudes) -> None:
    """Give `synth` the flown ripple of these amplitudes (`flown_ripple`)."""
    a = torch.as_tensor(amplitudes).detach().to("cpu", torch.float64).numpy()
    synth.set_theta_offset(flown_ripple(a))


def rotor_jitter(n: int, d: float, seed: int, common: float = 0.0) -> np.ndarray:
    """Per-rotor delays (n, NROTOR) [samples]: independent uniform draws in [-d, d] plus one
    per pose in [-common, common] shared by its rotors; seeded (its own stream: the same for
    every run with this seed, whatever else draws random numbers)."""
    rng = np.random.default_rng([int(seed), 0x6A17])
    own = rng.uniform(-d, d, size=(n, NROTOR))
    return own + rng.uniform(-common, common, size=(n, 1))


def window_cache_bytes() -> int:
    """Memory cap of `FrozenWindows` [bytes]: DRONESIM_WINDOW_CACHE_GB (default 4)."""
    gb = os.environ.get("DRONESIM_WINDOW_CACHE_GB", "4")
    try:
        value = float(gb)
    except ValueError:
        raise ValueError(f"DRONESIM_WINDOW_CACHE_GB must be a number, got {gb!r}") from None
    if value < 0:
        raise ValueError(f"DRONESIM_WINDOW_CACHE_GB must be >= 0, got {value}")
    return int(value * 2**30)


class FrozenWindows:
    """Synthesized windows of a pose grid, kept while the modulation is frozen.

    With A fixed (the warm-up epochs, or the frozen baseline) each pose's window is a pure
    function of the pose, so it is synthesized once, stored in the model's dtype, and
    reused: every later step costs only the localizer. `windows(idx, amplitudes)` returns
    exactly `synth(poses[idx], amplitudes).to(dtype)` (the synthesis is per pose, so
    batch composition does not change a window; tests/test_localizer_train.py checks the
    training result is the same with and without). A noisy source (`synth.noise > 0`)
    draws fresh noise each call and is never cached; neither is a grid past `max_bytes`.
    """

    def __init__(self, synth, poses_t: torch.Tensor, dtype: torch.dtype, max_bytes: int):
        self.synth, self.poses_t, self.dtype = synth, poses_t, dtype
        self.max_bytes = max_bytes
        self.enabled = not getattr(synth, "noise", 0.0)
        self._key: bytes | None = None
        self._store: dict[int, torch.Tensor] = {}
        self._bytes = 0

    def windows(self, idx: torch.Tensor, amplitudes: torch.Tensor) -> torch.Tensor:
        """(B, nmic, window) windows of poses_t[idx] for the frozen `amplitudes`."""
        a = amplitudes.detach()
        if not self.enabled:
            return self.synth(self.poses_t[idx], a).to(self.dtype)
        key = a.cpu().numpy().tobytes()
        if key != self._key:
            self._key, self._store, self._bytes = key, {}, 0
        ids = idx.tolist()
        missing = [i for i in dict.fromkeys(ids) if i not in self._store]
        if missing:
            new = self.synth(self.poses_t[torch.as_tensor(missing, device=idx.device)], a)
            new = new.to(self.dtype)
            if self._bytes + new.numel() * new.element_size() > self.max_bytes:
                fetched = dict(zip(missing, new))  # past the cap: used once, not kept
                return torch.stack([self._store.get(i, fetched.get(i)) for i in ids])
            for i, w in zip(missing, new):
                self._store[i] = w
            self._bytes += new.numel() * new.element_size()
        return torch.stack([self._store[i] for i in ids])

    def clear(self) -> None:
        """Drop the stored windows (A is about to move: they would never be used again)."""
        self._key, self._store, self._bytes = None, {}, 0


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
        """Around each write of the model (checkpoint.pt, model.pt)."""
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
) -> TrainResult:
    """Train the localizer jointly with the modulation on the pose grid `poses` (n, 3).

    Writes into out_dir: checkpoint.pt (atomically after every epoch, with optimizer and
    RNG states), log.csv (one row per epoch), and at the end model.pt (weights, A, meta),
    config.json and report.json. With `resume`, continues from checkpoint.pt and gives the
    same result as an uninterrupted run; `cfg.epochs` may grow, nothing else may change.
    With `time_budget_s`, stops after the first epoch that ends past the budget (a device
    call with a wall-clock limit then ends on a checkpoint; `--resume` goes on from it).
    With `progress`, a bar over the epochs (steps within the epoch, ETA; dronesim.progress)
    replaces the per-step log lines; the per-epoch lines are printed above it.
    """
    return train_loop(
        synth, poses, meta, loc_cfg, cfg, out_dir, TrainStep(), resume=resume, device=device,
        dtype=dtype, log=log, fly_check=fly_check, time_budget_s=time_budget_s,
        progress=progress,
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
) -> TrainResult:
    """The one training loop (`train`'s documentation), with `step` deciding how this
    process takes part (`TrainStep`: one process; `attacks.distributed`: one rank of a
    data-parallel job, which passes time_budget_s=None so that every rank runs every
    epoch). Only the main process logs, writes files and runs `fly_check`."""
    t_start = time.perf_counter()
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
    else:
        init = torch.zeros(NROTOR, NMOD, dtype=torch.float64)
    if cfg.init_from:
        src = read_checkpoint(cfg.init_from)
        if src.get("config") != loc_cfg.to_dict():
            raise ValueError(f"--init-from {cfg.init_from}: localizer size differs from this run")
        model.load_state_dict(src["state_dict"])
        model.to(device=device, dtype=dtype)
        init = src["amplitudes"].to(torch.float64)
        if cfg.collective_modulation:
            init = init.mean(0, keepdim=True).expand(NROTOR, NMOD).clone()
        if cfg.balanced_modulation:
            init = balance_rows(init)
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
    frozen_windows = FrozenWindows(synth, poses_t, dtype, window_cache_bytes())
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
        if main:
            with step.saving(model):
                save_checkpoint(ckpt_path, model, meta, amplitudes, extra)
            _write_csv(out / "log.csv", rows)
        if tb is not None:
            for k in CSV_FIELDS[1:]:
                tb.add_scalar(k, row[k], epoch + 1)
        say(
            f"epoch {epoch + 1}/{cfg.epochs}: train mse {row['train_mse']:.3e} "
            f"val scaled RMS {val[0]:.4f} ± {val[1]:.4f}  peak φ' {row['peak_rate']:.2f} rad/s "
            f"φ'' {row['peak_accel']:.1f} rad/s²  ({row['epoch_s']:.1f} s)"
        )
        if time_budget_s is not None and time.perf_counter() - t_start > time_budget_s:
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
    with step.saving(model):
        save_checkpoint(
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

"""Settings of the joint training (`TrainConfig`) and the soft limits of the modulation
penalty, derived from the quadrotor model (assets/quadrotor.xml) and the flight core's
feasibility margins."""

import math
from dataclasses import asdict, dataclass

import numpy as np

from dronesim.constants import FS, OMEGA, P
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
    lr_decay: str = "none"
    """lr_decay: "none" (constant rates) or "cosine": epoch e (0-based) of E trains the
    localizer (and A) at lr · (f + (1 - f)(1 + cos(π e / E)) / 2), f = `LR_FLOOR`: a
    constant Adam step leaves the small localizer rattling at ~0.17 m in `room`
    (docs/localizer.md); decaying it lets the fit settle. A function of the epoch only,
    so a resumed run steps exactly as an uninterrupted one."""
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
    limit_modulation: bool = False
    """limit_modulation: A scaled down by one common factor (rows keep their balance) to
    within the analytic rate and acceleration limits (`rate_limit`, `accel_limit`) at
    initialization and after every modulation step (`attacks.modulation.limit_rows`). The
    soft penalty lets A overshoot the limits by a few per cent, and balancing raises the
    peak of the rotor whose harmonics add up in phase (the fifth session's `room` model's
    balanced A peaked at 17.7 rad/s against the 15.6 limit and failed the flight core's
    thrust-ripple check); a model for flight flies what it was trained on."""
    init_from: str = ""
    """init_from: a localizer checkpoint (model.pt or checkpoint.pt of the same localizer
    size) whose weights and modulation A start the training instead of a random init (A
    then balanced and projected as the options below say): fine-tuning a trained model for a
    changed modulation, e.g. the balanced rows phase-locked flight needs, costs a fraction
    of training it afresh. "" trains from scratch."""
    init_partial: bool = False
    """init_partial: with `init_from` of another localizer size, copy the tensors whose name
    and shape match (e.g. the subsampling and input statistics into a wider transformer)
    and keep the fresh init for the rest; without it a size mismatch is refused."""
    init_grow: bool = False
    """init_grow: with `init_from` of a smaller localizer (fewer layers, a smaller ff or
    nsub, the same width), start as the same function (`attacks.localizer.grow_into`: the
    added layers as identities, the added units with zero output weights) and train the
    larger model from there; exclusive with `init_partial`."""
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
        if self.lr_decay not in ("none", "cosine"):
            raise ValueError(f"lr_decay must be none or cosine, got {self.lr_decay!r}")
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
        d.setdefault("init_partial", False)
        d.setdefault("init_grow", False)
        d.setdefault("limit_modulation", False)
        d.setdefault("lr_decay", "none")
        d["split"] = tuple(d["split"])
        return TrainConfig(**d)


LR_FLOOR = 0.02
"""Final fraction of the learning rates under `lr_decay="cosine"`."""


def lr_factor(cfg: "TrainConfig", epoch: int) -> float:
    """The learning-rate multiplier of 0-based `epoch` (1 without decay)."""
    if cfg.lr_decay == "none" or cfg.epochs <= 1:
        return 1.0
    return LR_FLOOR + (1.0 - LR_FLOOR) * 0.5 * (1.0 + math.cos(math.pi * epoch / cfg.epochs))


def small_train_config(**overrides) -> TrainConfig:
    """The `small` preset: lr 1e-3 for the localizer (1e-5 is the paper's for width 1024 and
    80 epochs of ~40 000 samples; a width-128 model on a CPU budget needs larger steps) and
    20 epochs. Everything else as the paper."""
    base = {"lr_localizer": 1e-3, "epochs": 20}
    base.update(overrides)
    return TrainConfig(**base)

"""Phase-modulation schedules: first-class, serializable descriptions of φ_i(t).

A schedule gives, for each rotor i, the phase offset φ_i(t) [rad of shaft angle] added to
the nominal advance Ω t; the commanded shaft angle is θ_i(t) = s_i (Ω t + φ_i(t)) with s_i the
rotor's spin sign (`commanded_shaft_angles`). Every schedule evaluates its phase, rate φ' and
acceleration φ'' in closed form (or from an exact spline), which the feasibility check and the
motor phase-tracking loop use as feed-forward.

Kinds (all frozen dataclasses, `to_dict()` / `schedule_from_dict()` round-trip through JSON):

- `ZeroSchedule` ("none"): no modulation.
- `SineSchedule`: the base work's sine basis φ_i(t) = Σ_τ A_iτ sin(2π τ t fs/P) / τ.
- `ShiftSchedule(base, j)`: the same schedule advanced by j samples at fs,
  θ(t) -> θ(t + j/fs), reached by a smooth (quintic, minimum-jerk) transition. This is what
  the delineation defense asks for; `Schedule.shifted(j)` builds it (`neutral=True`: a
  momentum-neutral transition that a hovering drone keeps).
- `PiecewiseSchedule`: segments that start at given times, joined by quintic blends.
- `SampledSchedule`: arbitrary φ_i sampled at a rate, interpolated by a C² cubic spline.

Built-in names (`schedule_from_name`): "none", "sines", "shift:J" (J samples, may be negative),
"nshift:J" (the same shift, momentum-neutral: kept by a hovering drone; see ShiftSchedule).
"""

import json
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from dronesim.constants import FS, NMOD, NROTOR, OMEGA, ROTOR_SPIN, SAMPLES_PER_REV, P

MIN_TRANSITION = 0.25
"""Shortest default shift transition [s]."""

SHIFT_RATE_FRACTION = 0.05
"""Default shift transitions keep the peak extra rotor speed below this fraction of Ω, so the
thrust changes by at most ~10 % during the transition (well inside the feasibility bounds)."""

NEUTRAL_DITHER_FRACTION = 0.08
"""A momentum-neutral shift's dither keeps its peak speed amplitude at this fraction of Ω
(thrust ripple ~±20 % per rotor, in the pitch mode so it cancels in total thrust, roll and
yaw); its default duration follows: 7.5 |Δ| / (fraction² Ω), ~0.5 s per rad of retreat.

Why it is needed: to first order a rotor's extra vertical impulse is 2 k_T Ω Δψ, so a drone
that must end at rest (a position-holding controller) takes any collective shift back; the
second-order impulse k_T ∫ψ'² dt is what can pay for a retreat (Δψ < 0)."""

_QUINTIC_PEAK_RATE = 1.875
"""Peak of r'(u) for the quintic smoothstep r(u) = 10u³ - 15u⁴ + 6u⁵ on [0, 1]."""


def _times(t) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    if t.ndim > 1:
        raise ValueError(f"times must be a scalar or a 1-D array, got shape {t.shape}")
    t = np.atleast_1d(t)
    if not np.isfinite(t).all():
        raise ValueError("times must be finite")
    return t


def _smoothstep(t: np.ndarray, t0: float, duration: float):
    """Quintic smoothstep r and its first two time derivatives over [t0, t0 + duration]."""
    if duration <= 0:
        r = (t >= t0).astype(np.float64)
        return r, np.zeros_like(t), np.zeros_like(t)
    u = np.clip((t - t0) / duration, 0.0, 1.0)
    inside = (t > t0) & (t < t0 + duration)
    r = u**3 * (10 - 15 * u + 6 * u**2)
    dr = np.where(inside, 30 * u**2 * (1 - u) ** 2 / duration, 0.0)
    ddr = np.where(inside, 60 * u * (1 - u) * (1 - 2 * u) / duration**2, 0.0)
    return r, dr, ddr


LAZY_SHIFTS = True
"""Evaluate a ShiftSchedule's transition only at the times inside it (`ShiftSchedule._split`;
before it the base at t, after it the base at t + j/fs). Evaluating the base at both
everywhere costs 2-3 base calls per level, so a race of L chained shifts cost ~3^L calls of
the innermost base (a 16-shift race flew for > 25 min); split, ~L. False: everywhere (the
dense reference the tests compare with)."""

SHIFT_PROFILES = ("quintic", "late")
"""How a ShiftSchedule's transition moves the shift: "quintic" (minimum jerk, the default)
or "late" (`_late_step`: slow start, most of the motion at the end, a short stop)."""

LATE_PROFILE_MN = (6, 60)
"""(m, n) of the "late" profile: r'(u) ∝ u^m (1 − u^n)². Its speed peaks near u = 0.96
at ~5.4 / duration (the quintic's: 1.875 at u = 0.5) and falls to zero over the last
~1/n of the transition (C² at both ends, like the quintic): a follower τ late is then
behind by ~speed·τ at the end instead of ~10 (τ/T)³."""


def _late_step(t: np.ndarray, t0: float, duration: float, mn=LATE_PROFILE_MN):
    """The "late" profile r, r', r'' over [t0, t0 + duration]: r'(u) = C u^m (1 − u^n)²,
    C normalizing r(1) = 1 (closed form: r is a polynomial)."""
    if duration <= 0:
        return _smoothstep(t, t0, duration)
    m, n = mn
    e = (m + 1, m + n + 1, m + 2 * n + 1)
    C = 1.0 / (1 / e[0] - 2 / e[1] + 1 / e[2])
    u = np.clip((t - t0) / duration, 0.0, 1.0)
    inside = (t > t0) & (t < t0 + duration)
    r = C * (u ** e[0] / e[0] - 2 * u ** e[1] / e[1] + u ** e[2] / e[2])
    dr = np.where(inside, C * u**m * (1 - u**n) ** 2 / duration, 0.0)
    d2 = m * u ** (m - 1) * (1 - u**n) ** 2 - 2 * n * u ** (m + n - 1) * (1 - u**n)
    ddr = np.where(inside, C * d2 / duration**2, 0.0)
    return r, dr, ddr


def _finite(name: str, x) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return a


class Schedule(ABC):
    """Base class: per-rotor phase offsets φ_i(t) [rad of shaft angle] and derivatives."""

    nrotor = NROTOR

    @abstractmethod
    def phase(self, t) -> np.ndarray:
        """φ_i(t) [rad] (nrotor, n) for times t [s] (n,)."""

    @abstractmethod
    def rate(self, t) -> np.ndarray:
        """φ_i'(t) [rad/s] (nrotor, n)."""

    @abstractmethod
    def accel(self, t) -> np.ndarray:
        """φ_i''(t) [rad/s²] (nrotor, n)."""

    @abstractmethod
    def to_dict(self) -> dict:
        """JSON-serializable description; `schedule_from_dict` inverts it."""

    @property
    def natural_duration(self) -> float:
        """A duration [s] that shows the whole schedule (used by checks by default)."""
        return 3 * P / FS

    def shifted(
        self,
        j: float,
        t0: float = 0.0,
        duration: float | None = None,
        wrap: bool = True,
        neutral: bool = False,
        **kw,
    ) -> "ShiftSchedule":
        """The same schedule advanced by j samples at fs (θ(t) -> θ(t + j/fs)), reached by a
        smooth quintic transition starting at t0 [s] lasting `duration` [s] (default: the
        shortest that keeps the extra rotor speed below SHIFT_RATE_FRACTION Ω). With
        neutral=True the transition is momentum-neutral, so that a hovering, position-
        holding drone keeps the shift (see ShiftSchedule.neutral). kw: further ShiftSchedule
        fields (dither_hz, duck)."""
        return ShiftSchedule(
            base=self, j=float(j), t0=float(t0), duration=duration, wrap=wrap, neutral=neutral,
            **kw,
        )  # fmt: skip

    def ramped(self, duration: float, t0: float = 0.0) -> "RampSchedule":
        """The same schedule faded in from zero over [t0, t0 + duration] by a quintic
        envelope (see RampSchedule: a drone that starts a modulation this way keeps its
        rotor phases; one that starts it at full amplitude does not)."""
        return RampSchedule(base=self, duration=float(duration), t0=float(t0))

    def save(self, path: str | Path) -> None:
        """Write the schedule as JSON."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=1))


@dataclass(frozen=True)
class ZeroSchedule(Schedule):
    """No modulation: φ_i(t) = 0."""

    def phase(self, t) -> np.ndarray:
        return np.zeros((NROTOR, _times(t).size))

    rate = phase
    accel = phase

    def to_dict(self) -> dict:
        return {"type": "none"}

    @property
    def natural_duration(self) -> float:
        return P / FS


@dataclass(frozen=True, eq=False)
class SineSchedule(Schedule):
    """The base work's sine basis: φ_i(t) = Σ_{τ=1..K} A_iτ sin(2π τ t fs/P) / τ."""

    amplitudes: np.ndarray
    """amplitudes: A_iτ [rad] (nrotor, K), K = NMOD by default."""
    P: int = P
    """P: modulation period [samples at fs]."""
    fs: float = FS
    """fs: sample rate defining the period [Hz]."""

    def __post_init__(self):
        a = _finite("sine amplitudes", self.amplitudes)
        if a.ndim != 2 or a.shape[0] != NROTOR or a.shape[1] < 1:
            raise ValueError(f"sine amplitudes must have shape ({NROTOR}, K), got {a.shape}")
        if not (self.P > 0 and np.isfinite(self.fs) and self.fs > 0):
            raise ValueError("sine schedule needs P > 0 and fs > 0")
        object.__setattr__(self, "amplitudes", a)

    @property
    def _w(self) -> np.ndarray:
        # Angular frequency of each basis term [rad/s] (K,).
        return 2 * np.pi * np.arange(1, self.amplitudes.shape[1] + 1) * self.fs / self.P

    def phase(self, t) -> np.ndarray:
        t = _times(t)
        tau = np.arange(1, self.amplitudes.shape[1] + 1)
        return (self.amplitudes / tau) @ np.sin(np.outer(self._w, t))

    def rate(self, t) -> np.ndarray:
        t = _times(t)
        w0 = 2 * np.pi * self.fs / self.P
        return (self.amplitudes * w0) @ np.cos(np.outer(self._w, t))

    def accel(self, t) -> np.ndarray:
        t = _times(t)
        w0 = 2 * np.pi * self.fs / self.P
        return -(self.amplitudes * w0 * self._w) @ np.sin(np.outer(self._w, t))

    def to_dict(self) -> dict:
        return {"type": "sine", "amplitudes": self.amplitudes.tolist(), "P": self.P, "fs": self.fs}

    @property
    def natural_duration(self) -> float:
        return 3 * self.P / self.fs


@dataclass(frozen=True, eq=False)
class RampSchedule(Schedule):
    """`base` faded in: φ(t) = r(t) φ_base(t), r the quintic smoothstep from 0 at t0 to 1 at
    t0 + duration (so φ, φ' and φ'' start at zero and join the base smoothly).

    Why (docs/closed-loop.md): a per-rotor modulation torques the body periodically. Started
    at full amplitude from rest, its first cycles leave the body with a momentum that the
    periodic steady state does not have; the attitude loop removes it with differential
    rotor speeds, which integrate into phase offsets of 150-300 samples per rotor in the
    first second, kept for good (a drone at rest must end with no net phase change,
    docs/flight.md). Faded in over a window, the response follows the periodic state and
    the offsets stay at a few samples.
    """

    base: Schedule
    """base: the schedule faded in."""
    duration: float
    """duration: length of the fade [s] (> 0)."""
    t0: float = 0.0
    """t0: start of the fade [s]; before it φ = 0."""

    def __post_init__(self):
        if not isinstance(self.base, Schedule):
            raise ValueError("a ramp needs a base Schedule")
        if not (np.isfinite(self.duration) and self.duration > 0 and np.isfinite(self.t0)):
            raise ValueError(f"ramp duration must be finite and > 0 s, got {self.duration}")

    def phase(self, t) -> np.ndarray:
        t = _times(t)
        r, _, _ = _smoothstep(t, self.t0, self.duration)
        return r * self.base.phase(t)

    def rate(self, t) -> np.ndarray:
        t = _times(t)
        r, dr, _ = _smoothstep(t, self.t0, self.duration)
        return dr * self.base.phase(t) + r * self.base.rate(t)

    def accel(self, t) -> np.ndarray:
        t = _times(t)
        r, dr, ddr = _smoothstep(t, self.t0, self.duration)
        b = self.base
        return ddr * b.phase(t) + 2 * dr * b.rate(t) + r * b.accel(t)

    def to_dict(self) -> dict:
        return {
            "type": "ramp", "base": self.base.to_dict(), "duration": self.duration, "t0": self.t0,
        }  # fmt: skip

    @property
    def natural_duration(self) -> float:
        return self.t0 + self.duration + self.base.natural_duration


def default_transition(delta: float) -> float:
    """Default duration [s] of a quintic transition by `delta` [rad] of shaft angle."""
    return max(MIN_TRANSITION, _QUINTIC_PEAK_RATE * abs(delta) / (SHIFT_RATE_FRACTION * OMEGA))


@dataclass(frozen=True, eq=False)
class ShiftSchedule(Schedule):
    """`base` advanced by j samples at fs, reached by a quintic blend over [t0, t0+duration].

    After the transition θ_i(t) = θ_base,i(t + j/fs), i.e. φ(t) = φ_base(t + j/fs) + Ω j/fs.
    With wrap=True the constant part Ω j/fs = 2π j/512 is taken modulo 2π into [-π, π) (the
    same shaft angle, reached by the shorter way); the base pattern is still moved by j/fs.
    A position-holding hover takes a plain shift back (momentum, docs/flight.md); with
    neutral=True the transition is a retreat plus a thrust-replacing dither and is kept.
    """

    base: Schedule = field(default_factory=ZeroSchedule)
    """base: schedule being shifted."""
    j: float = 0.0
    """j: shift [samples at fs]; every shaft angle advances by 2π j / SAMPLES_PER_REV."""
    t0: float = 0.0
    """t0: start of the transition [s]."""
    duration: float | None = None
    """duration: length of the transition [s] (None: `default_transition`)."""
    wrap: bool = True
    """wrap: reach the constant shaft-angle offset modulo 2π (the shorter way)."""
    fs: float = FS
    """fs: sample rate the shift is counted in [Hz]."""
    neutral: bool = False
    """neutral: make the transition momentum-neutral, so a hovering drone keeps the shift
    (see `NEUTRAL_DITHER_FRACTION`): the offset is reached backwards, in [-2π, 0), while
    a pitch-mode speed dither supplies the thrust the slowed rotors lose."""
    dither_hz: float = 20.0
    """dither_hz: frequency of the momentum-neutral dither [Hz]."""
    profile: str = "quintic"
    """profile: how the shift moves along the transition (SHIFT_PROFILES): "quintic" or
    "late" (most of the motion at the end, so a speaker that follows the drone's shift late
    is behind by ~speed·latency when the transition ends; the dither is unchanged, so the
    net impulse is still zero, only its timing within the transition differs)."""
    duck: float = 0.0
    """duck: fraction in [0, 1] by which the base's modulation is scaled down during the
    transition, by q(t) = 1 - duck e(u) with the dither's envelope e = 4u(1-u) (so fully at
    mid-transition for duck = 1, and back to 1 with zero slope at both ends). The sound
    during a transition is not recorded, and a modulation already near the motor's torque
    and the thrust-ripple limits leaves no room for the dither otherwise
    (`dronesim.feasibility.fast_shift`). 0 (the default) keeps the earlier transition."""

    def __post_init__(self):
        if not isinstance(self.base, Schedule):
            raise ValueError("shift base must be a Schedule")
        if not (np.isfinite(self.dither_hz) and self.dither_hz > 0):
            raise ValueError("shift dither_hz must be positive")
        if not (np.isfinite(self.duck) and 0.0 <= self.duck <= 1.0):
            raise ValueError(f"shift duck must be in [0, 1], got {self.duck}")
        if self.profile not in SHIFT_PROFILES:
            raise ValueError(f"shift profile must be one of {SHIFT_PROFILES}, got {self.profile!r}")
        for name in ("j", "t0", "fs"):
            _finite(f"shift {name}", getattr(self, name))
        if self.fs <= 0:
            raise ValueError("shift fs must be positive")
        if self.duration is None:
            if self.neutral:
                dur = max(
                    MIN_TRANSITION, 7.5 * abs(self.delta) / (NEUTRAL_DITHER_FRACTION**2 * OMEGA)
                )
            else:
                dur = default_transition(self.delta)
            object.__setattr__(self, "duration", dur)
        d = float(_finite("shift duration", self.duration))
        if d < 0:
            raise ValueError(f"shift duration must be >= 0, got {d}")
        object.__setattr__(self, "duration", d)

    @property
    def delta(self) -> float:
        """Constant shaft-angle offset reached [rad]: Ω j/fs (mod 2π into [-π, π) if wrap)."""
        d = OMEGA * self.j / self.fs
        if self.neutral:
            # Only a retreat can be momentum-neutral (its thrust deficit is what the dither's
            # mean-square speed makes up), so the offset is taken into [-2π, 0).
            d = d % (2 * math.pi) - 2 * math.pi if d % (2 * math.pi) else 0.0
        elif self.wrap:
            d = (d + math.pi) % (2 * math.pi) - math.pi
        return d

    def _g(self, t, fn):
        dt = self.j / self.fs
        return fn(t + dt) - fn(t)

    def _dither(self, t: np.ndarray, order: int) -> np.ndarray:
        """The momentum-neutral dither a_i A e(u) sin(w t) (or its derivative of `order`)
        with envelope e = 4u(1-u), u = (t - t0)/duration: its mean-square speed
        A² w² e² / 2 equals 2 Ω |Δ| r'(t), the thrust the retreat r(t) Δ takes away."""
        T = self.duration
        if not (self.neutral and T > 0):
            return np.zeros((NROTOR, t.size))
        w = 2 * np.pi * self.dither_hz
        A = math.sqrt(7.5 * OMEGA * abs(self.delta) / T) / w
        u = np.clip((t - self.t0) / T, 0.0, 1.0)
        inside = (t > self.t0) & (t < self.t0 + T)
        e = np.where(inside, 4 * u * (1 - u), 0.0)
        e1 = np.where(inside, 4 * (1 - 2 * u) / T, 0.0)
        e2 = np.where(inside, -8 / T**2, 0.0)
        sn, cs = np.sin(w * (t - self.t0)), np.cos(w * (t - self.t0))
        if order == 0:
            y = e * sn
        elif order == 1:
            y = e1 * sn + e * w * cs
        else:
            y = e2 * sn + 2 * e1 * w * cs - e * w * w * sn
        return A * np.asarray(_PITCH_MODE)[:, None] * y[None, :]

    def _duck(self, t: np.ndarray):
        """The modulation's scale q = 1 - duck e(u) and its first two derivatives (n,)."""
        T = self.duration
        if not (self.duck > 0 and T > 0):
            one = np.ones_like(t)
            return one, 0 * one, 0 * one
        u = np.clip((t - self.t0) / T, 0.0, 1.0)
        inside = (t > self.t0) & (t < self.t0 + T)
        q = 1 - self.duck * np.where(inside, 4 * u * (1 - u), 0.0)
        q1 = -self.duck * np.where(inside, 4 * (1 - 2 * u) / T, 0.0)
        q2 = -self.duck * np.where(inside, -8 / T**2, 0.0)
        return q, q1, q2

    def _pattern(self, t: np.ndarray, r, dr, ddr, order: int) -> np.ndarray:
        """The modulation part m = base(t) + r (base(t + j/fs) - base(t)) (or a derivative),
        the base evaluated at t and t + j/fs. `_split` calls it only at times inside the
        transition (with LAZY_SHIFTS): before and after it one base call serves."""
        b = self.base
        g0 = self._g(t, b.phase)
        if order == 0:
            return b.phase(t) + r * g0
        g1 = self._g(t, b.rate)
        if order == 1:
            return b.rate(t) + dr * g0 + r * g1
        return b.accel(t) + ddr * g0 + 2 * dr * g1 + r * self._g(t, b.accel)

    def _ducked_part(self, t, r, dr, ddr, order: int) -> np.ndarray:
        """`_pattern` of `order` where the duck's derivatives multiply it; 0 without a duck."""
        if self.duck == 0:
            return np.zeros((NROTOR, t.size))
        return self._pattern(t, r, dr, ddr, order)

    def _step(self, t: np.ndarray):
        """The transition's r, r', r'' (`profile`)."""
        if self.profile == "late":
            return _late_step(t, self.t0, self.duration)
        return _smoothstep(t, self.t0, self.duration)

    def _split(self, t, order: int, full):
        """`full(t)` (the order's closed form) only at the times inside the transition:
        before it the schedule is the base's, after it the base's at t + j/fs (plus Δ for
        the phase). A time lies inside at most one transition of a race, so each level of
        a chain costs its base's call, not its own profile's, elsewhere."""
        t = _times(t)
        if not LAZY_SHIFTS:
            return full(t)
        T = self.duration
        before = t <= self.t0 if T > 0 else t < self.t0
        after = ~before & (t >= self.t0 + T)
        inside = ~(before | after)
        if inside.all():
            return full(t)
        fn = (self.base.phase, self.base.rate, self.base.accel)[order]
        out = np.empty((NROTOR, t.size))
        if before.any():
            out[:, before] = fn(t[before])
        if after.any():
            out[:, after] = fn(t[after] + self.j / self.fs) + (self.delta if order == 0 else 0.0)
        if inside.any():
            out[:, inside] = full(t[inside])
        return out

    def phase(self, t) -> np.ndarray:
        return self._split(t, 0, self._phase_full)

    def rate(self, t) -> np.ndarray:
        return self._split(t, 1, self._rate_full)

    def accel(self, t) -> np.ndarray:
        return self._split(t, 2, self._accel_full)

    def _phase_full(self, t) -> np.ndarray:
        r, dr, ddr = self._step(t)
        q, _, _ = self._duck(t)
        m = self._pattern(t, r, dr, ddr, 0)
        return q * m + r * self.delta + self._dither(t, 0)

    def _rate_full(self, t) -> np.ndarray:
        r, dr, ddr = self._step(t)
        q, q1, _ = self._duck(t)
        m0 = self._ducked_part(t, r, dr, ddr, 0)
        m1 = self._pattern(t, r, dr, ddr, 1)
        return q * m1 + q1 * m0 + dr * self.delta + self._dither(t, 1)

    def _accel_full(self, t) -> np.ndarray:
        r, dr, ddr = self._step(t)
        q, q1, q2 = self._duck(t)
        m2 = self._pattern(t, r, dr, ddr, 2)
        if self.duck > 0:
            m0 = self._ducked_part(t, r, dr, ddr, 0)
            m1 = self._ducked_part(t, r, dr, ddr, 1)
            return q * m2 + 2 * q1 * m1 + q2 * m0 + ddr * self.delta + self._dither(t, 2)
        return m2 + ddr * self.delta + self._dither(t, 2)

    def to_dict(self) -> dict:
        return {
            "type": "shift",
            "base": self.base.to_dict(),
            "j": self.j,
            "t0": self.t0,
            "duration": self.duration,
            "wrap": self.wrap,
            "fs": self.fs,
            "neutral": self.neutral,
            "dither_hz": self.dither_hz,
            "duck": self.duck,
            "profile": self.profile,
        }

    @property
    def natural_duration(self) -> float:
        return self.t0 + self.duration + self.base.natural_duration


@dataclass(frozen=True, eq=False)
class PiecewiseSchedule(Schedule):
    """Segments: schedule k applies from starts[k]; a quintic blend of `transition` seconds
    beginning at starts[k] carries the phase from segment k-1 to segment k."""

    segments: tuple = ()
    """segments: the schedules, in time order (nseg,)."""
    starts: tuple = ()
    """starts: start time of each segment [s] (nseg,); segment 0 applies before starts[1]."""
    transition: float = MIN_TRANSITION
    """transition: blend duration between consecutive segments [s]."""

    def __post_init__(self):
        if len(self.segments) == 0 or len(self.segments) != len(self.starts):
            raise ValueError("piecewise schedule needs one start time per segment (at least one)")
        if not all(isinstance(s, Schedule) for s in self.segments):
            raise ValueError("piecewise segments must be schedules")
        st = _finite("piecewise starts", self.starts)
        tr = float(_finite("piecewise transition", self.transition))
        if tr < 0:
            raise ValueError("piecewise transition must be >= 0")
        if np.any(np.diff(st) < tr):
            raise ValueError("piecewise segments must start at least one transition apart")
        object.__setattr__(self, "segments", tuple(self.segments))
        object.__setattr__(self, "starts", tuple(float(s) for s in st))

    def _eval(self, t, order: int) -> np.ndarray:
        t = _times(t)
        fns = ("phase", "rate", "accel")
        vals = [[getattr(s, fns[o])(t) for o in range(order + 1)] for s in self.segments]
        out = vals[0][order].copy()
        for k in range(1, len(self.segments)):
            r = _smoothstep(t, self.starts[k], self.transition)
            dif = [vals[k][o] - vals[k - 1][o] for o in range(order + 1)]
            if order == 0:
                out += r[0] * dif[0]
            elif order == 1:
                out += r[1] * dif[0] + r[0] * dif[1]
            else:
                out += r[2] * dif[0] + 2 * r[1] * dif[1] + r[0] * dif[2]
        return out

    def phase(self, t) -> np.ndarray:
        return self._eval(t, 0)

    def rate(self, t) -> np.ndarray:
        return self._eval(t, 1)

    def accel(self, t) -> np.ndarray:
        return self._eval(t, 2)

    def to_dict(self) -> dict:
        return {
            "type": "piecewise",
            "segments": [s.to_dict() for s in self.segments],
            "starts": list(self.starts),
            "transition": self.transition,
        }

    @property
    def natural_duration(self) -> float:
        return self.starts[-1] + self.transition + self.segments[-1].natural_duration


@dataclass(frozen=True, eq=False)
class SampledSchedule(Schedule):
    """φ_i sampled at rate `fs` from t = 0, interpolated by a C² cubic spline (scipy
    CubicSpline, not-a-knot; periodic boundary if `periodic`, with period n/fs). Outside the
    samples a non-periodic schedule holds its end values (rate and acceleration zero)."""

    phi: np.ndarray
    """phi: phase samples [rad] (nrotor, n)."""
    fs: float = FS
    """fs: rate of the samples [Hz]."""
    periodic: bool = False
    """periodic: the samples are one period of a periodic schedule."""

    def __post_init__(self):
        a = _finite("sampled phase", self.phi)
        if a.ndim != 2 or a.shape[0] != NROTOR or a.shape[1] < 4:
            raise ValueError(f"sampled phase must have shape ({NROTOR}, n>=4), got {a.shape}")
        if not (np.isfinite(self.fs) and self.fs > 0):
            raise ValueError("sampled schedule fs must be positive")
        object.__setattr__(self, "phi", a)

    @cached_property
    def _spline(self):
        from scipy.interpolate import CubicSpline

        n = self.phi.shape[1]
        if self.periodic:
            y = np.concatenate([self.phi, self.phi[:, :1]], axis=1)
            return CubicSpline(np.arange(n + 1) / self.fs, y, axis=1, bc_type="periodic")
        return CubicSpline(np.arange(n) / self.fs, self.phi, axis=1)

    def _eval(self, t, nu: int) -> np.ndarray:
        t = _times(t)
        T = self.phi.shape[1] / self.fs
        if self.periodic:
            return self._spline(np.mod(t, T), nu)
        tend = (self.phi.shape[1] - 1) / self.fs
        tc = np.clip(t, 0.0, tend)
        out = self._spline(tc, nu)
        if nu > 0:
            out = np.where((t < 0) | (t > tend), 0.0, out)
        return out

    def phase(self, t) -> np.ndarray:
        return self._eval(t, 0)

    def rate(self, t) -> np.ndarray:
        return self._eval(t, 1)

    def accel(self, t) -> np.ndarray:
        return self._eval(t, 2)

    def to_dict(self) -> dict:
        return {
            "type": "sampled",
            "phi": self.phi.tolist(),
            "fs": self.fs,
            "periodic": self.periodic,
        }

    @property
    def natural_duration(self) -> float:
        return self.phi.shape[1] / self.fs * (3 if self.periodic else 1)


_PITCH_MODE = (1.0, 1.0, -1.0, -1.0)


def default_sine_amplitudes() -> np.ndarray:
    """The "sines" built-in: the base work's shape, mostly the τ = 10 term.

    A_i,10 = ±0.4 rad (peak offset 0.04 rad ≈ 2.3°) with small alternating lower terms
    (0.01 rad), peak |φ| ≈ 0.054 rad ≈ 3.1°. The τ = 10 signs (+, +, -, -) follow the pitch
    mode of the rotor layout: the rotors' thrust ripple then cancels in total thrust and
    roll, and both the drag-torque ripple and the motors' reaction torques J φ'' cancel in
    yaw (Σ s_i a_i = 0), leaving only a 29 Hz pitch-moment ripple of ~1e-4 rad.
    """
    a = np.zeros((NROTOR, NMOD))
    tau = np.arange(1, NMOD)
    for i in range(NROTOR):
        a[i, : NMOD - 1] = 0.01 * (-1.0) ** (i + tau)
        a[i, NMOD - 1] = 0.4 * _PITCH_MODE[i]
    return a


def schedule_from_name(name: str) -> Schedule:
    """Built-in schedules: "none", "sines", "shift:J" (constant shift of J samples)."""
    if not isinstance(name, str):
        raise ValueError(f"schedule name must be a string, got {type(name).__name__}")
    key = name.strip().lower()
    if key == "none":
        return ZeroSchedule()
    if key == "sines":
        return SineSchedule(default_sine_amplitudes())
    if key.startswith(("shift:", "nshift:")):
        kind, _, num = key.partition(":")
        try:
            j = float(num)
        except ValueError:
            raise ValueError(f"{kind}:J needs a number of samples J, got {name!r}") from None
        if not math.isfinite(j):
            raise ValueError(f"{kind}:J needs a finite J, got {name!r}")
        return ZeroSchedule().shifted(j, neutral=kind == "nshift")
    raise ValueError(f"unknown schedule name {name!r} (built-ins: none, sines, shift:J, nshift:J)")


def schedule_from_dict(d: dict) -> Schedule:
    """Inverse of `Schedule.to_dict`; raises ValueError naming what is malformed."""
    if not isinstance(d, dict) or "type" not in d:
        raise ValueError("schedule description must be an object with a 'type' field")
    kind = d["type"]
    try:
        if kind == "none":
            return ZeroSchedule()
        if kind == "sine":
            return SineSchedule(
                np.asarray(d["amplitudes"], dtype=float),
                P=int(d.get("P", P)),
                fs=float(d.get("fs", FS)),
            )
        if kind == "shift":
            return ShiftSchedule(
                base=schedule_from_dict(d.get("base", {"type": "none"})),
                j=float(d["j"]),
                t0=float(d.get("t0", 0.0)),
                duration=None if d.get("duration") is None else float(d["duration"]),
                wrap=bool(d.get("wrap", True)),
                fs=float(d.get("fs", FS)),
                neutral=bool(d.get("neutral", False)),
                dither_hz=float(d.get("dither_hz", 20.0)),
                duck=float(d.get("duck", 0.0)),
                profile=str(d.get("profile", "quintic")),
            )
        if kind == "ramp":
            return RampSchedule(
                base=schedule_from_dict(d["base"]),
                duration=float(d["duration"]),
                t0=float(d.get("t0", 0.0)),
            )
        if kind == "piecewise":
            return PiecewiseSchedule(
                segments=tuple(schedule_from_dict(s) for s in d["segments"]),
                starts=tuple(float(s) for s in d["starts"]),
                transition=float(d.get("transition", MIN_TRANSITION)),
            )
        if kind == "sampled":
            return SampledSchedule(
                np.asarray(d["phi"], dtype=float),
                fs=float(d.get("fs", FS)),
                periodic=bool(d.get("periodic", False)),
            )
    except KeyError as exc:
        raise ValueError(f"{kind} schedule lacks the field {exc.args[0]!r}") from None
    except TypeError as exc:
        raise ValueError(f"malformed {kind} schedule: {exc}") from None
    raise ValueError(f"unknown schedule type {kind!r}")


def load_schedule(name_or_path: "str | Path | Schedule") -> Schedule:
    """A built-in name, a JSON file (`Schedule.save`), or an .npz with `phi` (nrotor, n) and
    optional `fs`, `periodic` (a sampled schedule). A Schedule is returned as is."""
    if isinstance(name_or_path, Schedule):
        return name_or_path
    s = str(name_or_path)
    key = s.strip().lower()
    if key in ("none", "sines") or key.startswith(("shift:", "nshift:")):
        return schedule_from_name(s)
    path = Path(s)
    if not path.exists():
        raise ValueError(
            f"unknown schedule {s!r}: not a built-in name (none, sines, shift:J) or a file"
        )
    if path.suffix == ".npz":
        try:
            with np.load(path) as z:
                phi = z["phi"]
                fs = float(z["fs"]) if "fs" in z else FS
                periodic = bool(z["periodic"]) if "periodic" in z else False
        except KeyError:
            raise ValueError(f"schedule file {path} lacks the array 'phi'") from None
        except Exception as exc:  # a corrupt archive: zipfile/pickle errors
            if isinstance(exc, ValueError):
                raise ValueError(f"schedule file {path}: {exc}") from None
            raise ValueError(f"schedule file {path} is not a readable .npz: {exc}") from None
        return SampledSchedule(phi, fs=fs, periodic=periodic)
    try:
        d = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"schedule file {path} is not valid JSON: {exc}") from None
    try:
        return schedule_from_dict(d)
    except ValueError as exc:
        raise ValueError(f"schedule file {path}: {exc}") from None


def commanded_shaft_angles(schedule: Schedule, t) -> np.ndarray:
    """θ_i(t) = s_i (Ω t + φ_i(t)) [rad] (nrotor, n) float64, unwrapped.

    Ω t is formed in float64 from t; at t = 10⁶ s its rounding is ~3e-8 rad, 2e-6 samples.
    """
    t = _times(t)
    s = np.asarray(ROTOR_SPIN, dtype=np.float64)[:, None]
    return s * (OMEGA * t[None, :] + schedule.phase(t))


def samples_to_rad(j: float) -> float:
    """Shaft angle [rad] corresponding to a shift of j samples at fs: 2π j / SAMPLES_PER_REV."""
    return 2 * math.pi * j / SAMPLES_PER_REV


__all__ = [
    "PiecewiseSchedule",
    "SampledSchedule",
    "Schedule",
    "ShiftSchedule",
    "SineSchedule",
    "ZeroSchedule",
    "commanded_shaft_angles",
    "default_sine_amplitudes",
    "load_schedule",
    "samples_to_rad",
    "schedule_from_dict",
    "schedule_from_name",
]

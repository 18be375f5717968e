"""Feasibility of a phase-modulation schedule, two ways.

Analytic: on a grid at fs, the rotor advance speed Ω + φ_i' must stay within (omega_min,
omega_noload), the torque command J φ'' + k_Q ψ'² plus the lag's share tau_m d/dt of it must
stay inside the motor's bounds (current limit and torque-speed line), and the thrust ripple
k_T ψ'² / (k_T Ω²) - 1 within ±THRUST_RIPPLE_MAX.

Simulated: fly the schedule while hovering (ground-truth sensor) and bound the position and
attitude excursions, the motor saturation time and the phase-tracking error.

A failed check names the limit, the rotor and the first time it is exceeded.
"""

from dataclasses import dataclass, field

import numpy as np

from dronesim.constants import FLIGHT_HEIGHT, FS, OMEGA
from dronesim.model import QuadParams, load_quadrotor
from dronesim.motors import required_torque, torque_bounds
from dronesim.schedule import Schedule, load_schedule

THRUST_RIPPLE_MAX = 0.25
"""Largest relative thrust deviation of one rotor from hover thrust; beyond it the attitude
controller's margin (it needs differential thrust) is eaten by the modulation."""

SPEED_MIN_FRACTION = 0.5
"""Rotor speed must stay above this fraction of Ω (thrust and ESC commutation need it)."""

TORQUE_MARGIN = 0.9
"""Analytic checks keep the schedule's torque inside this fraction of the motor bound,
leaving the rest for the flight and phase loops."""

POSITION_EXCURSION_MAX = 0.05
"""Simulated check: largest allowed position deviation in hover [m]."""

ATTITUDE_EXCURSION_MAX = np.radians(5.0)
"""Simulated check: largest allowed tilt or yaw deviation in hover [rad]."""

SATURATION_TIME_MAX = 0.02
"""Simulated check: longest allowed total motor saturation time per rotor [s]."""

PHASE_ERROR_MAX = 0.5
"""Simulated check: largest allowed phase-tracking error [samples at fs]."""


@dataclass(frozen=True)
class Violation:
    """One exceeded limit."""

    limit: str
    """limit: which limit (speed_max, speed_min, torque, thrust_ripple, position, ...)."""
    rotor: int | None
    """rotor: rotor index, or None for whole-drone limits."""
    time: float
    """time: first time the limit is exceeded [s]."""
    value: float
    """value: the offending value (unit of the limit)."""
    bound: float
    """bound: the limit's value."""

    def __str__(self) -> str:
        who = "drone" if self.rotor is None else f"rotor {self.rotor}"
        return (
            f"{self.limit} limit violated by {who} at t = {self.time:.4f} s "
            f"({self.value:.4g} vs {self.bound:.4g})"
        )


@dataclass(frozen=True)
class Verdict:
    """Result of a feasibility check."""

    feasible: bool
    """feasible: no limit exceeded."""
    violations: tuple = ()
    """violations: the exceeded limits, first per (limit, rotor)."""
    figures: dict = field(default_factory=dict)
    """figures: the measured peaks (JSON-serializable)."""

    def __str__(self) -> str:
        if self.feasible:
            return "feasible"
        return "infeasible: " + "; ".join(str(v) for v in self.violations)

    def to_dict(self) -> dict:
        return {
            "feasible": self.feasible,
            "verdict": str(self),
            "violations": [v.__dict__ for v in self.violations],
            "figures": self.figures,
        }


def _first(mask: np.ndarray, t: np.ndarray, value: np.ndarray, limit: str, bound: float):
    out = []
    for i in range(mask.shape[0]):
        idx = np.flatnonzero(mask[i])
        if idx.size:
            k = idx[0]
            out.append(Violation(limit, i, float(t[k]), float(value[i, k]), float(bound)))
    return out


def check_analytic(
    schedule: Schedule | str,
    params: QuadParams | None = None,
    duration: float | None = None,
    fs: float = FS,
    start: float = 0.0,
) -> Verdict:
    """Analytic bounds on a grid at fs over [start, duration] (default: the schedule's own
    duration from 0)."""
    sch = load_schedule(schedule)
    p = params or load_quadrotor().params
    T = sch.natural_duration if duration is None else float(duration)
    if not (np.isfinite(start) and 0.0 <= start < T):
        raise ValueError(f"check start must be in [0, {T}) s, got {start}")
    t = start + np.arange(int(np.ceil((T - start) * fs)) + 1) / fs
    speed = OMEGA + sch.rate(t)
    acc = sch.accel(t)
    tau = required_torque(p, speed, acc)
    # The command the lagged motor needs is tau + tau_m dtau/dt.
    cmd = tau + p.tau_m * np.gradient(tau, t, axis=1)
    lo, hi = torque_bounds(p, speed)
    ripple = speed**2 / OMEGA**2 - 1
    v = []
    v += _first(speed >= p.omega_noload, t, speed, "speed_max", p.omega_noload)
    v += _first(
        speed <= SPEED_MIN_FRACTION * OMEGA, t, speed, "speed_min", SPEED_MIN_FRACTION * OMEGA
    )
    over = (cmd > TORQUE_MARGIN * hi) | (cmd < TORQUE_MARGIN * lo)
    v += _first(over, t, cmd, "torque", TORQUE_MARGIN * p.tau_max)
    v += _first(np.abs(ripple) > THRUST_RIPPLE_MAX, t, ripple, "thrust_ripple", THRUST_RIPPLE_MAX)
    figures = {
        "max_speed_rad_s": float(speed.max()),
        "min_speed_rad_s": float(speed.min()),
        "max_accel_rad_s2": float(np.abs(acc).max()),
        "max_torque_command_Nm": float(np.abs(cmd).max()),
        "max_thrust_ripple": float(np.abs(ripple).max()),
        "duration_s": T,
    }
    v.sort(key=lambda x: x.time)
    return Verdict(not v, tuple(v), figures)


def check_simulated(
    schedule: Schedule | str,
    duration: float | None = None,
    start=(0.0, 0.0, FLIGHT_HEIGHT),
    log=None,
) -> Verdict:
    """Fly the schedule while hovering with the ground-truth sensor and judge the flight
    (or judge a given EpisodeLog `log`)."""
    from dronesim.episode import run_episode

    if log is None:
        sch = load_schedule(schedule)
        T = sch.natural_duration if duration is None else float(duration)
        log = run_episode(sch, duration=T, start=start)
    t = log.t
    pd = np.array([np.interp(t, log.t_ctrl, log.pos_des[:, i]) for i in range(3)]).T
    pos_err = np.linalg.norm(log.pos - pd, axis=1)
    att = np.maximum(log.tilt(), np.abs(log.yaw() - log.yaw_des))
    pe = np.abs(log.phase_error_samples()).T  # (4, n+1)
    sat = log.saturated.T
    v = []
    v += _first(
        pos_err[None] > POSITION_EXCURSION_MAX, t, pos_err[None], "position", POSITION_EXCURSION_MAX
    )
    v += _first(
        att[None] > ATTITUDE_EXCURSION_MAX,
        t,
        np.degrees(att)[None],
        "attitude",
        np.degrees(ATTITUDE_EXCURSION_MAX),
    )
    v = [Violation(x.limit, None, x.time, x.value, x.bound) for x in v]
    satc = np.cumsum(sat, axis=1) * log.dt
    v += _first(satc > SATURATION_TIME_MAX, t[1:], satc, "saturation_time", SATURATION_TIME_MAX)
    v += _first(pe > PHASE_ERROR_MAX, t, pe, "phase_error", PHASE_ERROR_MAX)
    figures = {
        "max_position_excursion_m": float(pos_err.max()),
        "max_attitude_excursion_deg": float(np.degrees(att.max())),
        "saturation_time_s": [float(x) for x in sat.sum(axis=1) * log.dt],
        "phase_error_rms_samples": [float(x) for x in np.sqrt(np.mean(pe**2, axis=1))],
        "phase_error_max_samples": [float(x) for x in pe.max(axis=1)],
        "duration_s": float(t[-1]),
        # Not a limit: how fast the held hover pulls the shaft angles off the schedule (mean
        # thrust of a modulated rotor exceeds hover; see docs/flight.md), least squares.
        "schedule_drift_samples_per_s": [
            float(np.polyfit(t, sd, 1)[0]) for sd in log.schedule_deviation_samples().T
        ],
    }
    v.sort(key=lambda x: x.time)
    return Verdict(not v, tuple(v), figures)


def check(schedule: Schedule | str, duration: float | None = None, simulate: bool = True) -> dict:
    """Both checks; {"feasible", "analytic", "simulated"} as JSON-ready dicts. The simulation
    is skipped when the analytic check already fails."""
    a = check_analytic(schedule, duration=duration)
    out = {"feasible": a.feasible, "analytic": a.to_dict(), "simulated": None}
    if simulate and a.feasible:
        s = check_simulated(schedule, duration=duration)
        out["simulated"] = s.to_dict()
        out["feasible"] = s.feasible
    return out


FAST_SHIFT_DITHER_HZ = (10.0, 20.0)
"""Dither frequencies `fast_shift` tries [Hz]: a lower one costs less motor torque (the
dither's acceleration grows with its frequency), a higher one less attitude wobble."""

FAST_SHIFT_CHECK_FS = 3000.0
"""A coarser grid rate [Hz] for `fast_shift(fs=...)` on long retreats: 100 points per cycle
of the dither and of the sine basis' top term. It underrates the lag term τ_m dτ/dt where
the dither's envelope starts with a kink (the motor command's jump at t0), so the result is
confirmed at FS (the default grid) and lengthened until it passes there."""

FAST_SHIFT_DUCK = (0.0, 1.0)
"""Modulation ducks `fast_shift` tries (ShiftSchedule.duck)."""


def _shift_ok(sch: Schedule, params, base_fig: dict, fs: float) -> bool:
    """The transition window of a shift passes the analytic limits, the thrust-ripple limit
    raised to the base modulation's own peak (a transition may not add a violation, but it
    cannot remove the base's own)."""
    T = sch.t0 + sch.duration + 0.05
    v = check_analytic(sch, params, duration=T, fs=fs)
    lim = max(THRUST_RIPPLE_MAX, base_fig["max_thrust_ripple"] * (1 + 1e-9))
    return all(x.limit == "thrust_ripple" and abs(x.value) <= lim for x in v.violations) and (
        v.figures["max_thrust_ripple"] <= lim
    )


def fast_shift(
    base: Schedule | str,
    j: float,
    t0: float = 0.0,
    params: QuadParams | None = None,
    fs: float = FS,
    rel_tol: float = 0.02,
    profile: str = "quintic",
):
    """The fastest momentum-neutral shift by j samples that the analytic limits allow.

    Tries every dither frequency of FAST_SHIFT_DITHER_HZ and duck of FAST_SHIFT_DUCK and,
    for each, bisects the transition's duration (the dither's amplitude grows as the
    duration shrinks: its mean-square speed must pay for the retreat, ShiftSchedule) down to
    the shortest that passes `check_analytic` over the transition (torque with
    TORQUE_MARGIN, speed, thrust ripple ≤ max(THRUST_RIPPLE_MAX, the base's own peak)).
    The result is confirmed at the audio rate FS (and lengthened by rel_tol steps until it
    passes there). Returns the fastest ShiftSchedule found (neutral=True), or raises
    ValueError when not even 4× the default-length transition (ShiftSchedule's
    NEUTRAL_DITHER_FRACTION) passes.
    profile: the shift's path along the transition (`dronesim.schedule.SHIFT_PROFILES`).
    The attitude and position budget is then a simulated matter (`check_simulated`;
    `attacks.flight_record` measures the flown shifts).
    """
    sch0 = load_schedule(base)
    p = params or load_quadrotor().params
    base_fig = check_analytic(sch0, p, fs=FS).figures
    d_default = sch0.shifted(j, t0=t0, neutral=True).duration
    best = None
    for hz in FAST_SHIFT_DITHER_HZ:
        for duck in FAST_SHIFT_DUCK:

            def make(T, hz=hz, duck=duck):
                return sch0.shifted(
                    j, t0=t0, duration=T, neutral=True, dither_hz=hz, duck=duck, profile=profile
                )

            hi = 4 * d_default
            if not _shift_ok(make(hi), p, base_fig, fs):
                continue
            lo = 0.02
            if _shift_ok(make(lo), p, base_fig, fs):
                hi = lo
            while hi - lo > rel_tol * hi:
                mid = 0.5 * (lo + hi)
                if _shift_ok(make(mid), p, base_fig, fs):
                    hi = mid
                else:
                    lo = mid
            if best is None or hi < best.duration:
                best = make(hi)
    if best is None:
        raise ValueError(f"no momentum-neutral shift by {j} samples passes the analytic limits")
    # The search ran on a coarse grid; confirm at the audio rate (growing by rel_tol until
    # it passes: a peak between grid points may sit just above a bound).
    for _ in range(20):
        if _shift_ok(best, p, base_fig, FS):
            return best
        best = sch0.shifted(
            j, t0=t0, duration=best.duration * (1 + rel_tol), neutral=True,
            dither_hz=best.dither_hz, duck=best.duck, profile=profile,
        )  # fmt: skip
    raise ValueError(f"no momentum-neutral shift by {j} samples passes the analytic limits")

"""Closed-loop flight episodes: MuJoCo rigid body + spinning rotor hinges, motors, the SE(3)
controller with a pluggable position sensor, and a phase-modulation schedule.

One physics step (dt = 4 ms by default, 48 audio samples) is a short list of stages:

1. every 1/control_rate seconds: sensor -> estimator -> SE(3) controller -> mixer ->
   per-rotor speed corrections dw (their integral chi joins the phase reference);
2. phase-tracking loop per motor (dronesim.motors): torque command = PD on the shaft angle
   error + lag-inverted feed-forward, clipped to the motor's torque bounds;
3. aerodynamics from the hinge speeds: thrust k_T w^2 along the body z axis at each rotor,
   drag torque -k_Q w|w| on each rotor (its reaction on the body comes from the motor
   torque through the hinge, so yaw torque is not double counted);
4. `mujoco.mj_step` (the motor lag is the actuator's filterexact state).

A batch of episodes (`run_episodes`) shares the loop: stages 1-3 are vectorized over the
batch, each episode has its own MjData; a batched run equals the single runs.

Shaft angles are MuJoCo hinge qpos, float64 and never wrapped; time is k * dt from an
integer step counter, so nothing drifts over long episodes.
"""

import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import mujoco
import numpy as np

from dronesim.constants import FLIGHT_HEIGHT, FS, NROTOR, OMEGA, SAMPLES_PER_REV
from dronesim.controller import (
    AlphaBetaEstimator,
    LeeGains,
    ScalarLee,
)
from dronesim.model import QuadModel, load_quadrotor
from dronesim.motors import PhaseLoopGains, lag_factor
from dronesim.schedule import Schedule, ZeroSchedule, load_schedule
from dronesim.sensors import GroundTruthSensor, Sensor, make_sensor

RAD_PER_SAMPLE = 2 * np.pi / SAMPLES_PER_REV
"""Shaft angle per audio sample at the nominal speed [rad] (a shift of one sample)."""

PHASE_CONTROLS = ("auto", "angle", "speed")
"""Values of `EpisodeConfig.phase_control`."""

MAX_TRIM = 0.2
"""Largest modulation trim |g_i| (angle mode): a fifth of the amplitude."""


@dataclass(frozen=True)
class EpisodeConfig:
    """Settings shared by every episode of a batch."""

    duration: float = 2.0
    """duration: simulated time [s]."""
    dt: float = 0.004
    """dt: physics timestep [s] (48 audio samples; 0.002 halves the resampling error)."""
    control_rate: float = 50.0
    """control_rate: rate of the position/attitude controller [Hz] (divides 1/dt); 16x the
    3 Hz attitude bandwidth."""
    vmax: float = 0.5
    """vmax: peak speed of the waypoint reference [m/s]."""
    gains: LeeGains = field(default_factory=LeeGains)
    """gains: SE(3) controller gains."""
    loop: PhaseLoopGains = field(default_factory=PhaseLoopGains)
    """loop: motor phase-tracking loop gains."""
    flight_control: bool = True
    """flight_control: run the SE(3) controller; False flies open loop (the motors follow the
    schedule alone, a "test stand" for the phase loop; the drone then drifts)."""
    phase_control: str = "auto"
    """phase_control: how the rotors hold the schedule (docs/flight.md, "Phase-locked rotors").
    "angle": phase-locked rotors. The schedule runs on the drone's clock Ω t + χ̄ (χ̄ the
    common part of the controller's speed corrections, which thrust needs), each rotor's
    differential correction is pulled back to zero by `phase_feedback`, and the controller
    is fed the state minus the body's open-loop answer to the modulation (so it does not
    spend differential speed fighting it). "speed": the flight controller's speed
    corrections integrate into the rotor phases unchecked (the earlier behaviour). "auto":
    angle for any schedule but the zero one."""
    phase_feedback: float = 2.0
    """phase_feedback: K_φ [1/s] of the differential phase loop, χ_d' = Δω_d - K_φ χ_d (angle
    mode). Body rates are tied to the differential phases (roll rate = (8 a k_T Ω / I_x) x
    roll-mode phase, docs/flight.md), so K_φ acts as rate damping toward the schedule."""
    phase_trim: float = 1.0
    """phase_trim: gain k [1/(rad s)] of the modulation trim (angle mode): each rotor's
    modulation is scaled by 1 + g_i, g_i' = k χ_d,i (differential phase offset χ_d [rad],
    g kept zero-mean and within ±MAX_TRIM). Second-order effects of the modulation leave
    small DC moments that only a lasting speed difference, i.e. a growing phase offset,
    could balance; the trim balances them with the rotors' own mean-square speed instead
    (a 3 % amplitude change moves a rotor's mean thrust by ~6 % of its modulation's
    ⟨φ'²⟩), so the offsets stay bounded. 0 disables it."""
    trim_modes: str = "all"
    """trim_modes: which differential phase offsets the modulation trim acts on: "all" (the
    default), or "tilt": the roll and pitch modes only, the yaw mode (CW rotors against
    CCW) left to the phase loop. Trimming the yaw mode scales the CW rotors' modulation
    against the CCW rotors', which changes their drag torques against each other: a yaw
    torque the yaw loop answers with a yaw-mode speed difference, which feeds the trim."""
    fix_blend: float = 0.1
    """fix_blend: time constant [s] over which the estimator blends in a position fix's
    correction (`AlphaBetaEstimator.tau_blend`); longer is gentler on the attitude loop."""
    phase_tilt_rate: float = 0.05
    """phase_tilt_rate: largest turn rate of the commanded thrust direction in angle mode
    [rad/s] (replaces gains.tilt_rate_max there). 0.05 rad/s of roll rate needs 7 samples of
    roll-mode phase (0.58 rad/s per rad): the budget that keeps every rotor within 8 samples
    of its schedule while manoeuvring. The waypoint reference's jerk is kept to
    g phase_tilt_rate / 2 in angle mode (so a far waypoint is approached more slowly)."""


@dataclass
class EpisodeSpec:
    """What differs between the episodes of a batch."""

    schedule: Schedule | str = "none"
    """schedule: phase-modulation schedule or a name/file for `load_schedule`."""
    sensor: "Sensor | str | None" = None
    """sensor: position sensor (None: ground truth)."""
    start: tuple = (0.0, 0.0, FLIGHT_HEIGHT)
    """start: initial position [m] (3,); the drone starts hovering there at rest."""
    waypoints: tuple = ()
    """waypoints: positions to visit in turn [m] ((3,), ...) after the start."""
    yaw: float = 0.0
    """yaw: initial and desired yaw [rad]."""
    seed: int = 0
    """seed: seed of the sensor's noise."""


def _reference(start, waypoints, vmax, jerk_max: float = np.inf):
    """Minimum-jerk segments start -> waypoint_1 -> ...; returns a function t -> (x, v, a)
    and the time the last waypoint is reached [s]. A segment of length d and duration T
    peaks at speed 1.875 d / T and jerk 60 d / T³: T is the shortest that keeps both within
    vmax [m/s] and jerk_max [m/s³] (and at least 1 s)."""
    pts = [np.asarray(start, dtype=float)] + [np.asarray(w, dtype=float) for w in waypoints]
    times = [0.0]
    for a, b in zip(pts[:-1], pts[1:]):
        dist = float(np.linalg.norm(b - a))
        T = max(1.0, 1.875 * dist / vmax, (60.0 * dist / jerk_max) ** (1.0 / 3.0))
        times.append(times[-1] + T)

    def ref(t: float):
        for k in range(len(pts) - 1):
            if t < times[k + 1]:
                T = times[k + 1] - times[k]
                u = max(t - times[k], 0.0) / T
                d = pts[k + 1] - pts[k]
                s = u**3 * (10 - 15 * u + 6 * u**2)
                ds = 30 * u**2 * (1 - u) ** 2 / T
                dds = 60 * u * (1 - u) * (1 - 2 * u) / T**2
                return pts[k] + s * d, ds * d, dds * d
        return pts[-1], np.zeros(3), np.zeros(3)

    return ref, times[-1]


@dataclass
class EpisodeLog:
    """Everything an episode recorded; arrays at physics steps unless named *_ctrl."""

    t: np.ndarray
    """t: step times [s] (n+1,), t = k dt."""
    pos: np.ndarray
    """pos: body position [m] (n+1, 3)."""
    quat: np.ndarray
    """quat: body orientation, MuJoCo (w, x, y, z) (n+1, 4)."""
    vel: np.ndarray
    """vel: body linear velocity, world frame [m/s] (n+1, 3)."""
    shaft_angle: np.ndarray
    """shaft_angle: hinge angle θ_i [rad] (n+1, nrotor), unwrapped float64."""
    shaft_speed: np.ndarray
    """shaft_speed: hinge speed θ_i' [rad/s] (n+1, nrotor)."""
    ref_angle: np.ndarray
    """ref_angle: phase-loop reference s_i(Ωt + φ_i + χ_i) [rad] (n+1, nrotor)."""
    schedule_angle: np.ndarray
    """schedule_angle: commanded s_i(Ωt + φ_i) without control corrections [rad] (n+1, nrotor)."""
    torque: np.ndarray
    """torque: commanded motor torque along +s_i (advance direction) [N m] (n, nrotor)."""
    saturated: np.ndarray
    """saturated: the torque command hit a motor bound (n, nrotor) bool."""
    t_ctrl: np.ndarray
    """t_ctrl: controller update times [s] (m,)."""
    pos_des: np.ndarray
    """pos_des: desired position at controller updates [m] (m, 3)."""
    pos_est: np.ndarray
    """pos_est: estimated position at controller updates [m] (m, 3)."""
    yaw_des: float
    """yaw_des: desired yaw [rad]."""
    dt: float
    """dt: physics timestep [s]."""
    meta: dict
    """meta: schedule, sensor and config descriptions (JSON-serializable)."""
    clock: np.ndarray | None = None
    """clock: the drone's clock offset χ̄ [rad of shaft angle] (n+1,): the clock runs at
    Ω t + χ̄ and the schedule on it (angle mode; zeros in speed mode, None in old logs)."""

    def __post_init__(self):
        if self.clock is None:
            self.clock = np.zeros_like(self.t)

    def until(self, i: int) -> "EpisodeLog":
        """The log up to and including step i (its first i + 1 states, the i commands between
        them, the controller updates at or before t[i]): an episode that ended there."""
        if not 0 <= i < self.t.size:
            raise ValueError(f"step {i} is not in a log of {self.t.size} states")
        state = {k: getattr(self, k)[: i + 1] for k in
                 ("t", "pos", "quat", "vel", "shaft_angle", "shaft_speed", "ref_angle",
                  "schedule_angle", "clock")}  # fmt: skip
        m = int(np.searchsorted(self.t_ctrl, self.t[i], side="right"))
        ctrl = {k: getattr(self, k)[:m] for k in ("t_ctrl", "pos_des", "pos_est")}
        return replace(self, torque=self.torque[:i], saturated=self.saturated[:i], **state, **ctrl)

    def shaft_angles_at_fs(self, fs: float = FS) -> tuple[np.ndarray, np.ndarray]:
        """Shaft angles resampled at fs: t (n,) = k/fs over the episode, theta (nrotor, n).

        Interpolation: a C² cubic spline (scipy CubicSpline, not-a-knot) through the
        deviation θ_i - s_i Ω t at the physics steps, plus s_i Ω t formed exactly at each
        output time. The deviation is small and smooth (a few rad at most), so the spline
        works on small numbers and no phase is lost however long the episode; its error is
        ~ (5/384) dt⁴ max|φ''''| (2e-4 rad, 0.015 samples, for "sines" at dt = 4 ms).
        """
        from scipy.interpolate import CubicSpline

        s = np.sign(self.shaft_speed[0]).astype(float)
        s[s == 0] = 1.0
        dev = self.shaft_angle - s * OMEGA * self.t[:, None]
        n = int(np.floor(self.t[-1] * fs + 1e-9)) + 1
        ts = np.arange(n) / fs
        spline = CubicSpline(self.t, dev, axis=0)
        theta = s[:, None] * OMEGA * ts[None, :] + spline(ts).T
        return ts, theta

    def clock_time(self) -> np.ndarray:
        """The drone's clock at the physics steps [s] (n+1,): t + χ̄/Ω (t in speed mode)."""
        return self.t + self.clock / OMEGA

    def shaft_angles_on_clock(self, fs: float = FS) -> tuple[np.ndarray, np.ndarray]:
        """Shaft angles sampled on the drone's clock: (t_n (n,) the real times [s] at which
        the clock reads n/fs, theta (nrotor, n)).

        A drone that samples its microphones on the clock its rotors are locked to (an ADC
        clocked from the motor controller's reference, or recordings resampled by the shaft
        encoders: order tracking) hears its own sound exactly periodic in P samples however
        the thrust loop moves the common rotor speed. In speed mode the clock is real time
        and this equals `shaft_angles_at_fs`. Same spline as `shaft_angles_at_fs` through
        θ_i - s_i Ω t; the clock (monotonic, χ̄' << Ω) is inverted by linear interpolation
        between steps, whose error (dt² |χ̄''| / 8 / Ω) is far below a microsecond.
        """
        from scipy.interpolate import CubicSpline

        tc = self.clock_time()
        if not np.all(np.diff(tc) > 0):
            raise ValueError("the drone's clock must run forward")
        n = int(np.floor(tc[-1] * fs + 1e-9)) + 1
        n0 = int(np.ceil(tc[0] * fs - 1e-9))
        ts = np.interp(np.arange(n0, n) / fs, tc, self.t)
        s = np.sign(self.shaft_speed[0]).astype(float)
        s[s == 0] = 1.0
        dev = self.shaft_angle - s * OMEGA * self.t[:, None]
        spline = CubicSpline(self.t, dev, axis=0)
        theta = s[:, None] * OMEGA * ts[None, :] + spline(ts).T
        return ts, theta

    def phase_error_samples(self) -> np.ndarray:
        """Phase-loop tracking error (θ - reference) in audio samples (n+1, nrotor)."""
        return (self.shaft_angle - self.ref_angle) / RAD_PER_SAMPLE * self._s

    def schedule_deviation_samples(self) -> np.ndarray:
        """Shaft angle minus the schedule's commanded angle, in samples (n+1, nrotor):
        tracking error plus the controller's integrated speed corrections."""
        return (self.shaft_angle - self.schedule_angle) / RAD_PER_SAMPLE * self._s

    @property
    def _s(self) -> np.ndarray:
        s = np.sign(self.shaft_speed[0])
        s[s == 0] = 1.0
        return s

    def tilt(self) -> np.ndarray:
        """Angle between body z and world z [rad] (n+1,)."""
        w, x, y, _ = self.quat.T
        return np.arccos(np.clip(1 - 2 * (x * x + y * y), -1.0, 1.0))

    def yaw(self) -> np.ndarray:
        """Yaw angle [rad] (n+1,), unwrapped."""
        w, x, y, z = self.quat.T
        return np.unwrap(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))

    def summary(self) -> dict:
        """Scalar figures of the episode (position RMS error, attitude, saturation, phase)."""
        pd = np.array([np.interp(self.t, self.t_ctrl, self.pos_des[:, i]) for i in range(3)]).T
        err = np.linalg.norm(self.pos - pd, axis=1)
        pe = self.phase_error_samples()
        sd = self.schedule_deviation_samples()
        sat_time = self.saturated.sum(axis=0) * self.dt
        return {
            "duration_s": float(self.t[-1]),
            "position_rms_error_m": float(np.sqrt(np.mean(err**2))),
            "position_max_error_m": float(err.max()),
            "max_tilt_deg": float(np.degrees(self.tilt().max())),
            "max_yaw_error_deg": float(np.degrees(np.abs(self.yaw() - self.yaw_des).max())),
            "saturation_time_s": [float(x) for x in sat_time],
            "phase_error_rms_samples": [float(x) for x in np.sqrt(np.mean(pe**2, axis=0))],
            "phase_error_max_samples": [float(x) for x in np.abs(pe).max(axis=0)],
            "schedule_deviation_rms_samples": [float(x) for x in np.sqrt(np.mean(sd**2, axis=0))],
            "schedule_deviation_max_samples": [float(x) for x in np.abs(sd).max(axis=0)],
            "schedule_deviation_end_samples": [float(x) for x in sd[-1]],
            "phase_control": self.meta.get("phase_control", "speed"),
            "clock_offset_end_samples": float(self.clock[-1] / RAD_PER_SAMPLE),
        }

    def save(self, path: str | Path) -> None:
        """Write all arrays to an .npz (meta as a JSON string)."""
        arrays = {k: v for k, v in self.__dict__.items() if isinstance(v, np.ndarray)}
        np.savez_compressed(
            path, **arrays, yaw_des=self.yaw_des, dt=self.dt, meta=json.dumps(self.meta)
        )

    @classmethod
    def load(cls, path: str | Path) -> "EpisodeLog":
        """Read a log written by `save`."""
        with np.load(path) as z:
            kw = {k: z[k] for k in z.files if k not in ("meta", "yaw_des", "dt")}
            kw.setdefault("clock", None)
            return cls(
                **kw,
                yaw_des=float(z["yaw_des"]),
                dt=float(z["dt"]),
                meta=json.loads(str(z["meta"])),
            )


def _validate(spec: EpisodeSpec) -> None:
    start = np.asarray(spec.start, dtype=float)
    if start.shape != (3,) or not np.isfinite(start).all():
        raise ValueError(f"start must be 3 finite numbers [m], got {spec.start!r}")
    for w in spec.waypoints:
        w = np.asarray(w, dtype=float)
        if w.shape != (3,) or not np.isfinite(w).all():
            raise ValueError(f"waypoint must be 3 finite numbers [m], got {w!r}")
    if not np.isfinite(spec.yaw):
        raise ValueError("yaw must be finite")


def _validate_config(config: EpisodeConfig) -> int:
    """Check the shared settings; return the physics steps per control update."""
    if not (np.isfinite(config.duration) and config.duration > 0):
        raise ValueError(f"duration must be positive, got {config.duration}")
    if not (np.isfinite(config.dt) and config.dt > 0):
        raise ValueError(f"dt must be a positive number of seconds, got {config.dt}")
    if not (np.isfinite(config.control_rate) and config.control_rate > 0):
        raise ValueError(f"control rate must be a positive number of Hz, got {config.control_rate}")
    nsub_f = 1.0 / (config.dt * config.control_rate)
    nsub = int(round(nsub_f))
    if nsub < 1 or abs(nsub - nsub_f) > 1e-9:
        raise ValueError("control_rate must divide the physics rate 1/dt")
    if config.phase_control not in PHASE_CONTROLS:
        choices = ", ".join(PHASE_CONTROLS)
        raise ValueError(f"phase control must be one of {choices}, got {config.phase_control!r}")
    if not (np.isfinite(config.phase_feedback) and config.phase_feedback >= 0):
        raise ValueError(f"phase feedback must be >= 0 [1/s], got {config.phase_feedback}")
    if not (np.isfinite(config.fix_blend) and config.fix_blend > 0):
        raise ValueError(f"fix blend must be > 0 s, got {config.fix_blend}")
    if config.trim_modes not in ("all", "tilt"):
        raise ValueError(f"trim_modes must be 'all' or 'tilt', got {config.trim_modes!r}")
    if not (np.isfinite(config.phase_trim) and config.phase_trim >= 0):
        raise ValueError(f"phase trim must be >= 0 [1/(rad s)], got {config.phase_trim}")
    if not (np.isfinite(config.phase_tilt_rate) and config.phase_tilt_rate > 0):
        raise ValueError(f"phase tilt rate must be > 0 [rad/s], got {config.phase_tilt_rate}")
    return nsub


def resolve_phase_control(config: EpisodeConfig, schedule: Schedule) -> str:
    """The rotor control this schedule flies with: "angle" or "speed" ("auto" gives angle
    for every schedule but the zero one)."""
    if config.phase_control != "auto":
        return config.phase_control
    return "speed" if isinstance(schedule, ZeroSchedule) else "angle"


def _quat_zaxis(q) -> tuple[float, float, float]:
    """Third column of the rotation matrix of a unit quaternion (w, x, y, z): body z in world."""
    w, x, y, z = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    return 2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)


def _quat_mat(q) -> list[float]:
    """Row-major rotation matrix (9 floats) of a unit quaternion (w, x, y, z)."""
    w, x, y, z = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    return [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip


class ModulationFeedForward:
    """The body's open-loop answer to the modulation, which angle-mode control accepts.

    A rotor flying φ_i changes its thrust by 2 k_T Ω φ_i' and its yaw reaction by
    -s_i (J φ_i'' + 2 k_Q Ω φ_i') (first order in φ). Integrated over the body's inertia,
    with the body at rest at t = 0, the rates and angles it causes are linear in φ and its
    integral (docs/flight.md, "Phase-locked rotors"):

        ω_x = (2 k_T Ω / I_x) Σ y_i φ̃_i,  ω_y = -(2 k_T Ω / I_y) Σ x_i φ̃_i,
        ω_z = -(1 / I_z) Σ s_i (J φ_i' + 2 k_Q Ω φ̃_i),

    and the same with φ̃ → ∫φ̃ dt (J φ' → J φ̃) for the small attitude wobble. φ̃ = φ - φ̄ is
    the modulation with its slow mean (an exponential average over `tau` seconds) removed:
    a periodic schedule's wobble is then zero-mean, and a lasting differential offset (which
    truly rotates the body) is left to the attitude loop. The controller is given the state
    minus this wobble, so it does not fight the modulation with differential speed, which
    would integrate into the rotor phases. The vertical
    (common-mode) answer is not fed
    forward: the thrust loop's common corrections move only the drone's clock, which the
    rotors' sound follows exactly, and a collective shift must be taken back in real time
    anyway (docs/flight.md).
    """

    def __init__(self, p, dt_ctrl: float, tau: float = 5.0):
        I = np.diag(p.inertia)
        c = 2 * p.k_T * OMEGA
        x, y = p.hub[:, 0], p.hub[:, 1]
        # rows: roll, pitch, yaw rates per unit φ̃ (angle part) [rad/s per rad]
        self.G = np.stack([c * y / I[0], -c * x / I[1], -2 * p.k_Q * OMEGA * p.spin / I[2]])
        self.Gr = -p.J_rotor * p.spin / I[2]  # yaw rate per unit φ' (reaction) [rad/s per rad/s]
        self.alpha = -math.expm1(-dt_ctrl / tau)
        self.mean = None  # φ̄ (4,)
        self.integral = np.zeros(NROTOR)  # ∫ φ̃ dt (4,)

    def update(self, phi_prev, phi_now, interval_sum, dt: float, dt_ctrl: float):
        """Advance to a control step k: φ (4,) at steps k - 1 and k, and Σ φ over the steps
        of the interval that ends at k (4,) (None at the first step); dt the physics step,
        dt_ctrl the control interval [s]. Returns (wobble rate (3,) body frame [rad/s],
        wobble angle (3,) [rad]).

        The model is taken at the simulator's instants: the body is integrated explicitly
        (its rate at step k has seen the thrusts up to step k - 1: a 4 ms lag, 0.7 rad at
        the basis' 29 Hz top term), and the rotor-acceleration reaction acts through the
        hinge at once. Measured on the test stand (no control): residual 5 % / 4 % / 1 % of
        the roll / pitch / yaw rate wobble, against 37 % / 21 % / 22 % for the continuous-
        time formula. The angle is the same sum the simulator makes, dt Σ_j ω_j."""
        if self.mean is None:
            self.mean = phi_prev.copy()  # the body is at rest with the schedule's start
        if interval_sum is not None:
            self.integral += dt * interval_sum - dt_ctrl * self.mean
            self.integral *= 1 - self.alpha
        self.mean += self.alpha * (phi_prev - self.mean)
        w = self.G @ (phi_prev - self.mean)
        w[2] += self.Gr @ ((phi_now - phi_prev) / dt)
        ang = self.G @ self.integral
        ang[2] += self.Gr @ (phi_now - self.mean)
        return w, ang


class Episode:
    """A batch of closed-loop episodes that can be advanced step by step (resumable).

    `advance(k)` runs the physics up to step k (exclusive of k's own update: the state is
    that at t = k dt); `logs()` returns what was recorded so far. Running to the end in one
    call or in many gives bit-identical logs, so a caller can stop at any step, look at the
    shaft angles flown so far (e.g. to localize a finished window) and hand the sensor a new
    fix before going on: the closed loop is then linear in the number of windows.
    """

    def __init__(
        self,
        specs: list[EpisodeSpec],
        config: EpisodeConfig = EpisodeConfig(),
        quad: QuadModel | None = None,
    ):
        if not specs:
            raise ValueError("run_episodes needs at least one episode")
        self.nsub = nsub = _validate_config(config)
        for s in specs:
            _validate(s)
        quad = quad or load_quadrotor(dt=config.dt)
        if abs(quad.params.dt - config.dt) > 1e-15:
            quad = load_quadrotor(dt=config.dt)
        self.quad, self.config, self.specs = quad, config, specs
        m, p = quad.model, quad.params
        B = self.B = len(specs)
        self.nstep = int(round(config.duration / config.dt))
        self.schedules = [load_schedule(s.schedule) for s in specs]
        self.modes = [resolve_phase_control(config, s) for s in self.schedules]
        self.angle = np.array([md == "angle" for md in self.modes])
        self.sensors = [make_sensor(s.sensor) for s in specs]
        for sen, sp in zip(self.sensors, specs):
            sen.reset(sp.seed)
        # Angle mode: tilt rate ~ jerk / g, and roll/pitch rate is tied to the rotors'
        # differential phase, so the reference's jerk is kept to half the tilt-rate budget.
        g = quad.params.gravity
        self.refs = [
            _reference(
                sp.start, sp.waypoints, config.vmax,
                0.5 * g * config.phase_tilt_rate if a else np.inf,
            )[0]
            for sp, a in zip(specs, self.angle)
        ]  # fmt: skip
        self.yaw_d = [float(sp.yaw) for sp in specs]
        if not (np.diff(quad.rotor_body_ids) == 1).all():
            raise ValueError("rotor bodies must be consecutive")
        self.rot = slice(int(quad.rotor_body_ids[0]), int(quad.rotor_body_ids[0]) + NROTOR)
        q0, v0 = int(quad.shaft_qpos[0]), int(quad.shaft_dof[0])
        if not (np.diff(quad.shaft_qpos) == 1).all() or not (np.diff(quad.shaft_dof) == 1).all():
            raise ValueError("rotor hinges must be consecutive in qpos/qvel")
        self.q0, self.v0 = q0, v0
        self.qs, self.vs = slice(q0, q0 + NROTOR), slice(v0, v0 + NROTOR)
        S = self.S = p.spin
        self.kp, self.kd = config.loop.pd(p.J_rotor)
        e = lag_factor(p)
        self.c_ff, self.c_prev = 1.0 / (1.0 - e), e / (1.0 - e)
        dt = config.dt

        # Initial state: hovering at rest on the schedule, motors settled on the drag torque.
        phi0 = np.stack([sch.phase([0.0])[:, 0] for sch in self.schedules])
        phim = np.stack([sch.phase([-dt])[:, 0] for sch in self.schedules])
        rate0 = (phi0 - phim) / dt  # backward difference, as the discrete feed-forward expects
        self.datas = []
        for b, sp in enumerate(specs):
            d = mujoco.MjData(m)
            d.qpos[0:3] = sp.start
            d.qpos[3:7] = [np.cos(sp.yaw / 2), 0, 0, np.sin(sp.yaw / 2)]
            d.qpos[self.qs] = S * phi0[b]
            d.qvel[self.vs] = S * (OMEGA + rate0[b])
            d.act[:] = S * p.k_Q * (OMEGA + rate0[b]) ** 2
            mujoco.mj_forward(m, d)
            self.datas.append(d)
        self.xf_views = [d.xfrc_applied[self.rot] for d in self.datas]

        n1 = self.nstep + 1
        self.log_qpos = np.empty((B, n1, m.nq))
        self.log_qvel = np.empty((B, n1, m.nv))
        self.log_chi = np.empty((B, n1, NROTOR))
        self.log_phi = np.empty((B, n1, NROTOR))
        self.log_raw = np.empty((B, n1, NROTOR))
        self.log_clock = np.empty((B, n1))
        self.log_tau = np.empty((B, self.nstep, NROTOR))
        self.log_hi = np.empty((B, self.nstep, NROTOR))
        nctrl = (self.nstep + nsub - 1) // nsub + 1
        self.log_tc = np.empty(nctrl)
        self.log_pd = np.empty((B, nctrl, 3))
        self.log_pe = np.empty((B, nctrl, 3))
        self.ic = 0

        self.est = AlphaBetaEstimator(
            np.array([sp.start for sp in specs], dtype=float), tau_blend=config.fix_blend
        )
        self.all_truth = all(isinstance(sen, GroundTruthSensor) for sen in self.sensors)
        self.imu = [None, None]
        self.ctl = ScalarLee(p, config.gains, config.control_rate)
        phase_gains = replace(config.gains, tilt_rate_max=config.phase_tilt_rate)
        self.ctl_angle = ScalarLee(p, phase_gains, config.control_rate)
        self.b3_prev = [None] * B
        self.ydelta = np.zeros(B)
        self.ff_models = [
            ModulationFeedForward(p, nsub * dt) if a else None for a in self.angle
        ]  # fmt: skip
        self.kphi = np.where(self.angle, config.phase_feedback, 0.0)

        # Loop state per episode and rotor: integrated speed corrections chi, the ramped
        # controller correction dw and its per-step increment, the speed correction applied
        # last step, the last lagged feed-forward, the clock offset chibar (angle mode: the
        # common part of chi, the drone's clock runs at Omega t + chibar), and the schedule
        # on the clock at the previous, current and following steps of the control interval.
        self.chi = np.zeros((B, NROTOR))
        self.dw = np.zeros((B, NROTOR))
        self.dwr = np.zeros((B, NROTOR))
        self.corr_prev = np.zeros((B, NROTOR))
        self.ff_prev = S * np.stack([d.act.copy() for d in self.datas])
        self.chibar = np.zeros(B)
        self.phi_prev = phim
        self.phi0 = phi0  # φ at step 0, logged until the first control step
        self.phi_int = None  # (B, nsub + 1, 4): φ (trimmed) on the clock, steps k0 .. k0 + nsub
        self.raw_int = None  # (B, nsub + 1, 4): the schedule's φ there, untrimmed
        self.trim = np.zeros((B, NROTOR))  # modulation trim g (angle mode)
        self.cb_int = None  # (B, nsub + 1): chibar at those steps
        self.k0 = 0
        self.k = 0
        self._record(0)  # so that logs() is the initial state before any advance
        self._finish_record()

    # -- control ---------------------------------------------------------------------
    def _control(self, k: int) -> None:
        """Sensor, estimator, SE(3) controller and mixer at step k; sets the interval's
        speed-correction ramp and the schedule on the clock over the interval."""
        p, cfg, B, nsub, dt = self.quad.params, self.config, self.B, self.nsub, self.config.dt
        t = k * dt
        est = self.est
        xs, vs_ = np.empty((B, 3)), np.empty((B, 3))
        for b, d in enumerate(self.datas):
            xs[b], vs_[b] = d.qpos[0:3], d.qvel[0:3]
        if self.all_truth:
            est.x[:], est.v[:] = xs, vs_
        else:
            if k:
                # Perfect IMU: the true velocity change and the displacement beyond v_start T.
                imu = self.imu
                est.predict(nsub * dt, vs_ - imu[1], xs - imu[0] - imu[1] * (nsub * dt))
            self.imu[0], self.imu[1] = xs, vs_
            for b in range(B):
                meas = self.sensors[b].measure(t, xs[b].copy(), vs_[b].copy())
                if meas is not None:
                    est.update(b, t, meas.pos, meas.vel, meas.time)
            est.record(t)
        T_all = np.empty((B, NROTOR))
        xd = np.empty((B, 3))
        for b, d in enumerate(self.datas):
            xd_b, vd_b, ad_b = self.refs[b](t)
            xd[b] = xd_b
            R = _quat_mat(d.qpos[3:7])
            W = d.qvel[3:6].tolist()
            v = est.v[b].tolist()
            ctl = self.ctl
            ffm = self.ff_models[b]
            if ffm is not None:
                ctl = self.ctl_angle
                tau = t + self.chibar[b] / OMEGA
                sch = self.schedules[b]
                ph = sch.phase([tau - dt, tau])
                if ffm.mean is not None:
                    pt = ph - ffm.mean[:, None]
                    ph = ph + self.trim[b][:, None] * (pt - pt.mean(axis=0, keepdims=True))
                isum = None if self.phi_int is None else self.phi_int[b, :nsub].sum(axis=0)
                w_w, a_w = ffm.update(ph[:, 0], ph[:, 1], isum, dt, nsub * dt)
                R = _dewobble(R, a_w)
                W = [W[0] - w_w[0], W[1] - w_w[1], W[2] - w_w[2]]
            T, ystep, self.b3_prev[b] = ctl.thrusts(
                R, W, est.x[b].tolist(), v, xd_b.tolist(), vd_b.tolist(), ad_b.tolist(),
                self.yaw_d[b], self.b3_prev[b],
            )  # fmt: skip
            self.ydelta[b] += ystep
            T_all[b] = T
        self.log_tc[self.ic] = t
        self.log_pd[:, self.ic], self.log_pe[:, self.ic] = xd, est.x
        self.ic += 1
        target = np.sqrt(T_all / p.k_T) - OMEGA + self.S * self.ydelta[:, None]
        if cfg.flight_control:
            # First-order hold: ramp to the new correction over the control interval
            # rather than jumping (a jump is a torque spike J Δw/dt on every motor).
            self.dwr = (target - self.dw) / nsub
        else:
            self.dwr = np.zeros_like(self.dw)
        # The clock over the interval: chibar grows by the mean applied correction (the
        # phase feedback below is differential, so it leaves the mean alone).
        cb = np.zeros((B, nsub + 1))
        if self.angle.any():
            # Same arithmetic as NumPy's mean over 4 rotors (a left-to-right sum, then / 4),
            # in floats: this runs every control step.
            for b in np.flatnonzero(self.angle):
                dw_b, dwr_b = self.dw[b].tolist(), self.dwr[b].tolist()
                acc = float(self.chibar[b])
                row = [acc]
                for j in range(1, nsub + 1):
                    w0, w1, w2, w3 = (dw_b[i] + j * dwr_b[i] for i in range(NROTOR))
                    acc = acc + ((w0 + w1) + w2 + w3) / NROTOR * dt
                    row.append(acc)
                cb[b] = row
        ts = (k + np.arange(nsub + 1)) * dt
        raw = np.stack(
            [sch.phase(ts + cb[b] / OMEGA).T for b, sch in enumerate(self.schedules)]
        )  # (B, nsub + 1, 4)
        phi = raw.copy()
        u = np.arange(nsub + 1)[:, None] / nsub
        for b, ffm in enumerate(self.ff_models):
            if ffm is None or cfg.phase_trim == 0 or not cfg.flight_control:
                continue
            # Trim: g' = k χ_d, ramped over the interval like the speed correction.
            chi_d = self.chi[b] - self.chi[b].mean()
            if cfg.trim_modes == "tilt":  # the yaw mode (CW against CCW) left to the phase loop
                chi_d = chi_d - (chi_d @ self.S / NROTOR) * self.S
            g_new = self.trim[b] + cfg.phase_trim * chi_d * (nsub * dt)
            g_new = np.clip(g_new - g_new.mean(), -MAX_TRIM, MAX_TRIM)
            g = self.trim[b][None, :] + u * (g_new - self.trim[b])[None, :]
            # Only the differential part of the modulation is scaled: a collective step (a
            # defense's shift) must stay collective.
            pt = raw[b] - ffm.mean[None, :]
            phi[b] = raw[b] + g * (pt - pt.mean(axis=1, keepdims=True))
            self.trim[b] = g_new
        self.phi_int, self.raw_int = phi, raw
        self.cb_int = cb
        self.k0 = k

    # -- stepping --------------------------------------------------------------------
    def advance(self, k_end: int | None = None) -> None:
        """Run the physics until step k_end (default: the end of the episode)."""
        k_end = self.nstep if k_end is None else int(k_end)
        if k_end < self.k or k_end > self.nstep:
            raise ValueError(f"cannot advance from step {self.k} to {k_end} (0..{self.nstep})")
        if self.B == 1:
            self._advance_scalar(k_end)
        else:
            self._advance_batch(k_end)

    def _record(self, k: int) -> None:
        for b, d in enumerate(self.datas):
            self.log_qpos[b, k] = d.qpos
            self.log_qvel[b, k] = d.qvel

    def _advance_batch(self, k_end: int) -> None:
        p, S, dt, nsub = self.quad.params, self.S, self.config.dt, self.nsub
        J, kT, kQ = p.J_rotor, p.k_T, p.k_Q
        kp, kd, kpS, kdS = self.kp, self.kd, self.kp * S, self.kd * S
        tau_max, tau_stall, slopeS = p.tau_max, p.tau_stall, p.tau_stall / p.omega_noload * S
        body_q = slice(3, 7)
        while self.k <= k_end:
            k = self.k
            self._record(k)
            if k == k_end:
                break
            if k % nsub == 0:
                self._control(k)
            j = k - self.k0
            Q = self.log_qpos[:, k, self.qs]
            W = self.log_qvel[:, k, self.vs]
            self.dw = self.dw + self.dwr
            chibar = self.cb_int[:, j]
            corr = self.dw - self.kphi[:, None] * (self.chi - chibar[:, None])
            phk, phk1 = self.phi_int[:, j], self.phi_int[:, j + 1]
            self.log_chi[:, k] = self.chi
            self.log_phi[:, k] = phk
            self.log_raw[:, k] = self.raw_int[:, j]
            self.log_clock[:, k] = chibar
            v_k = OMEGA + (phk - self.phi_prev) / dt + self.corr_prev
            v_k1 = OMEGA + (phk1 - phk) / dt + corr
            ff = J * (v_k1 - v_k) / dt + kQ * v_k1 * np.abs(v_k1)
            r_k = OMEGA * (k * dt) + self.chi + phk
            u = kp * r_k - kpS * Q + kd * v_k - kdS * W
            u += self.c_ff * ff - self.c_prev * self.ff_prev
            hi = np.minimum(tau_max, tau_stall - slopeS * W)  # = motors.torque_bounds()
            np.maximum(u, -tau_max, out=u)
            np.minimum(u, hi, out=u)
            self.log_tau[:, k], self.log_hi[:, k] = u, hi
            ctrl = S * u
            thrust = kT * W * W
            drag = -kQ * W * np.abs(W)
            for b, d in enumerate(self.datas):
                zb = np.array(_quat_zaxis(d.qpos[body_q]))
                d.ctrl[:] = ctrl[b]
                xf = self.xf_views[b]
                np.multiply.outer(thrust[b], zb, out=xf[:, 0:3])
                np.multiply.outer(drag[b], zb, out=xf[:, 3:6])
                mujoco.mj_step(self.quad.model, d)
            self.chi = self.chi + corr * dt
            self.chibar = self.cb_int[:, j + 1].copy()
            self.phi_prev = phk
            self.corr_prev = corr
            self.ff_prev = ff
            self.k = k + 1
        self._finish_record()

    def _advance_scalar(self, k_end: int) -> None:
        """The same step as `_advance_batch` for one drone, in Python floats (NumPy's
        per-call overhead on 4-vectors dominates otherwise); tests check they agree."""
        p, dt, nsub = self.quad.params, self.config.dt, self.nsub
        m, d, xf = self.quad.model, self.datas[0], self.xf_views[0]
        S = self.S.tolist()
        kp, kd = self.kp.tolist(), self.kd.tolist()
        Jdt = (p.J_rotor / dt).tolist()
        kT, kQ = p.k_T, p.k_Q
        c_ff, c_prev = self.c_ff, self.c_prev
        tau_max, tau_stall, slope = p.tau_max, p.tau_stall, p.tau_stall / p.omega_noload
        kphi = float(self.kphi[0])
        q0, v0 = self.q0, self.v0
        r4 = range(NROTOR)
        chi, dw = self.chi[0].tolist(), self.dw[0].tolist()
        dwr, corr_prev = self.dwr[0].tolist(), self.corr_prev[0].tolist()
        ffp, php = self.ff_prev[0].tolist(), self.phi_prev[0].tolist()
        u_l, hi_l, ctrl, corr = [0.0] * 4, [0.0] * 4, [0.0] * 4, [0.0] * 4
        rows = [[0.0] * 6 for _ in r4]
        lq, lv = self.log_qpos[0], self.log_qvel[0]
        lchi, lphi, lclk = self.log_chi[0], self.log_phi[0], self.log_clock[0]
        lraw = self.log_raw[0]
        ltau, lhi = self.log_tau[0], self.log_hi[0]
        phi_l = cb_l = raw_l = None
        k = self.k
        while k <= k_end:
            qpos, qvel = d.qpos, d.qvel
            lq[k] = qpos
            lv[k] = qvel
            if k == k_end:
                break
            if k % nsub == 0:
                self.chi[0], self.dw[0] = chi, dw
                if self.cb_int is not None:
                    self.chibar[0] = self.cb_int[0, k - self.k0]
                self._control(k)
                dwr = self.dwr[0].tolist()
                phi_l, cb_l = self.phi_int[0].tolist(), self.cb_int[0].tolist()
                raw_l = self.raw_int[0].tolist()
            elif phi_l is None:
                phi_l, cb_l = self.phi_int[0].tolist(), self.cb_int[0].tolist()
                raw_l = self.raw_int[0].tolist()
            j = k - self.k0
            phk, phk1, chibar = phi_l[j], phi_l[j + 1], cb_l[j]
            lchi[k] = chi
            lphi[k] = phk
            lraw[k] = raw_l[j]
            lclk[k] = chibar
            Q = qpos[q0 : q0 + 4].tolist()
            W = qvel[v0 : v0 + 4].tolist()
            z0, z1, z2 = _quat_zaxis(qpos[3:7])
            base = OMEGA * (k * dt)
            for i in r4:
                s, w = S[i], W[i]
                dwi = dw[i] + dwr[i]
                dw[i] = dwi
                ci = dwi - kphi * (chi[i] - chibar)
                corr[i] = ci
                v_k = OMEGA + (phk[i] - php[i]) / dt + corr_prev[i]
                v_k1 = OMEGA + (phk1[i] - phk[i]) / dt + ci
                ff = Jdt[i] * (v_k1 - v_k) + kQ * v_k1 * abs(v_k1)
                ui = kp[i] * (base + chi[i] + phk[i] - s * Q[i]) + kd[i] * (v_k - s * w)
                ui += c_ff * ff - c_prev * ffp[i]
                ffp[i] = ff
                hi = tau_stall - slope * s * w
                if hi > tau_max:
                    hi = tau_max
                if ui > hi:
                    ui = hi
                if ui < -tau_max:
                    ui = -tau_max
                u_l[i], hi_l[i], ctrl[i] = ui, hi, s * ui
                th = kT * w * w
                dr = -kQ * w * abs(w)
                rows[i][:] = (th * z0, th * z1, th * z2, dr * z0, dr * z1, dr * z2)
            ltau[k] = u_l
            lhi[k] = hi_l
            d.ctrl[:] = ctrl
            xf[:] = rows
            mujoco.mj_step(m, d)
            for i in r4:
                chi[i] += corr[i] * dt
            corr_prev = corr[:]
            php = phk
            k += 1
        self.k = k
        self.chi[0], self.dw[0], self.dwr[0] = chi, dw, dwr
        self.corr_prev[0], self.ff_prev[0], self.phi_prev[0] = corr_prev, ffp, php
        if self.cb_int is not None:
            self.chibar[0] = self.cb_int[0, self.k - self.k0]
        self._finish_record()

    def _finish_record(self) -> None:
        # The state at the current step is recorded by the loop; its chi/phi/clock too.
        k = self.k
        if self.cb_int is None:  # only at k = 0: no control step has run yet
            self.log_chi[:, k] = self.chi
            self.log_phi[:, k] = self.log_raw[:, k] = self.phi0
            self.log_clock[:, k] = 0.0
            return
        j = k - self.k0
        self.log_chi[:, k] = self.chi
        if j <= self.nsub:
            self.log_phi[:, k] = self.phi_int[:, j]
            self.log_raw[:, k] = self.raw_int[:, j]
            self.log_clock[:, k] = self.cb_int[:, j]

    @property
    def t(self) -> float:
        """Current simulated time [s]."""
        return self.k * self.config.dt

    def logs(self) -> list[EpisodeLog]:
        """Logs of the steps run so far (0 .. current step)."""
        n1 = self.k + 1
        cfg, S = self.config, self.S
        tau = self.log_tau[:, : self.k]
        sat = (tau >= self.log_hi[:, : self.k]) | (tau <= -self.quad.params.tau_max)
        meta_cfg = json.loads(json.dumps(asdict(cfg)))  # tuples -> lists, as saved
        t_all = np.arange(n1) * cfg.dt
        ic = self.ic
        out = []
        for b in range(self.B):
            clock = self.log_clock[b, :n1].copy()
            sched = S * (OMEGA * t_all[:, None] + clock[:, None] + self.log_raw[b, :n1])
            trim = S * (self.log_phi[b, :n1] - self.log_raw[b, :n1])
            out.append(
                EpisodeLog(
                    t=t_all,
                    pos=self.log_qpos[b, :n1, 0:3].copy(),
                    quat=self.log_qpos[b, :n1, 3:7].copy(),
                    vel=self.log_qvel[b, :n1, 0:3].copy(),
                    shaft_angle=self.log_qpos[b, :n1, self.qs].copy(),
                    shaft_speed=self.log_qvel[b, :n1, self.vs].copy(),
                    ref_angle=sched + trim + S * (self.log_chi[b, :n1] - clock[:, None]),
                    schedule_angle=sched,
                    torque=tau[b].copy(),
                    saturated=sat[b].copy(),
                    t_ctrl=self.log_tc[:ic].copy(),
                    pos_des=self.log_pd[b, :ic].copy(),
                    pos_est=self.log_pe[b, :ic].copy(),
                    yaw_des=self.yaw_d[b],
                    dt=cfg.dt,
                    clock=clock,
                    meta={
                        "schedule": self.schedules[b].to_dict(),
                        "sensor": self.sensors[b].describe(),
                        "start": list(map(float, self.specs[b].start)),
                        "waypoints": [list(map(float, w)) for w in self.specs[b].waypoints],
                        "seed": int(self.specs[b].seed),
                        "phase_control": self.modes[b],
                        "config": meta_cfg,
                    },
                )
            )
        return out


def _dewobble(R: list, a: np.ndarray) -> list:
    """R (row-major 9 floats) times exp(-[a]x) to first order: the attitude without the
    small body-frame wobble a [rad] (3,)."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    # R (I - [a]x): column j of [a]x: [0,-a2,a1; a2,0,-a0; -a1,a0,0]
    out = []
    for r in range(3):
        r0, r1, r2 = R[3 * r], R[3 * r + 1], R[3 * r + 2]
        out += [r0 - (r1 * a2 - r2 * a1), r1 - (-r0 * a2 + r2 * a0), r2 - (r0 * a1 - r1 * a0)]
    return out


def run_episodes(
    specs: list[EpisodeSpec], config: EpisodeConfig = EpisodeConfig(), quad: QuadModel | None = None
) -> list[EpisodeLog]:
    """Run a batch of closed-loop episodes that share `config`; one log per spec."""
    ep = Episode(specs, config, quad)
    ep.advance()
    return ep.logs()


def run_episode(
    schedule: Schedule | str = "none",
    duration: float = 2.0,
    sensor: "Sensor | str | None" = None,
    start=(0.0, 0.0, FLIGHT_HEIGHT),
    waypoints=(),
    yaw: float = 0.0,
    seed: int = 0,
    config: EpisodeConfig | None = None,
    quad: QuadModel | None = None,
) -> EpisodeLog:
    """Run one closed-loop episode (hover at `start`, or fly the waypoints) and log it."""
    cfg = config or EpisodeConfig()
    if duration != cfg.duration:
        cfg = EpisodeConfig(**{**cfg.__dict__, "duration": float(duration)})
    spec = EpisodeSpec(
        schedule=schedule,
        sensor=sensor,
        start=tuple(start),
        waypoints=tuple(waypoints),
        yaw=yaw,
        seed=seed,
    )
    return run_episodes([spec], cfg, quad)[0]

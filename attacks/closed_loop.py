"""Closed-loop acoustic flight: the controller flies on the localizer's fixes, one per
localization window, each computed from microphone signals synthesized from the SIMULATED
shaft angles and pose of that window; optionally an attack speaker plays during the
episode and the drone runs the delineation on each window before localizing.

How the loop is closed. Fix k describes window k = samples [k·WINDOW, (k+1)·WINDOW) of the
window clock (the drone's clock with phase-locked rotors) and becomes available at the
window's end (+ `fix_latency`), so it depends on windows < k only. `fly_acoustic` advances
one `dronesim.episode.Episode` window by window (O(K)): it pauses at the first control step
after window k has been flown, synthesizes and localizes it, and hands the fix to a
`ReplaySensor`, which the controller reads at that step. `rerun=True` re-flies the episode
from t = 0 for every window instead (the first loop, K(K+1)/2 windows of flight): MuJoCo and
the controller are deterministic, and the two are tested bit-identical.

Synthesis of a window (`synthesis="per-period"`, the default): each of its three periods P
is synthesized in steady state from that period's logged shaft angles
(`EpisodeLog.shaft_angles_at_fs`) at that period's mean logged pose (x, y, yaw), and the
three are concatenated: the actual shaft-angle history, with the room's response to each
period taken as steady (its transient from one period to the next is neglected) and the
pose held per period (no Doppler). `"last-period"` tiles the window's last period only.
The localizer gets the window's mean yaw (the orientation is known). The height is not
localized: the fix's z is the true height (an altimeter). Rotor compensation
(`WindowLocalizer.compensate`, `dronesim fly --rotor-compensation on`, the default on flown
angles): the drone takes what its rotors' measured deviation from the schedule did to the
window out of it before the final fix (docs/closed-loop.md, sixth session).

Attack: the speaker's steady perturbation (attacks.perturbation) at each period's
microphone positions, added to the drone's sound. Defense on each window:
- ``fast``: `defense.delineate_fast` once per period of the window, with recordings
  re-synthesized from that period's shaft angles delayed by j samples (θ(t + j), j ≤ 0: the
  log holds them) at its pose plus the steady perturbation there; each period's recovered
  σ̂ is subtracted from it.
- ``paper``: Alg. 1's closed form on steady recordings (`defense.paper_defense_map`,
  tested against the loop in tests/attacks/test_defense_delineation.py): the window minus
  σ plus σ(0); 4096 syntheses per window would be too slow.
Both are delivered at the window's end unless `fix_latency` says otherwise; the latency
the delineation would cost in flight is reported (`latency_cycles`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from dronesim.constants import FS, MIC_RADIUS, NROTOR, OMEGA, WINDOW, P
from dronesim.sensors import Measurement, Sensor

WINDOW_S = WINDOW / FS
"""Duration of one localization window [s] (1.024 s)."""

DEFENSES = (None, "fast", "paper", "flown")

RACE_GAP = 15
"""The flown defense's hold mode (the default): periods of hover between a race's fix and
the next race's first transition (5.1 s). The drone's correction toward a fix takes ~2.5 s
(time constant; measured in `room`: 5.5 cm in ~8 s); flying it before the next race begins
lets that race hear a drone at rest. In the sliding mode (a fix per recording from the last
`race`) each fix moves the drone while the races that span it are recorded (measured in
`room`: 1.5-14 cm over a race, the speaker's estimate 10-94 % off; docs/closed-loop.md,
"Eleventh session")."""

SYNTH_CLEARANCE = 0.02
"""Clearance [m] of the microphone ring from the walls where the self-sound model is
synthesized at a position estimate (`WindowLocalizer.synthesis_point`)."""

FUSE_WINDOWS = 4
"""Windows per fix (`WindowLocalizer.fuse`): fix k is the mean of windows k − 3 .. k's own
fixes, each carried to window k's instant by the drone's displacement between them (its
inertial dead reckoning: the perfect IMU the estimator also has, `dronesim.controller.
AlphaBetaEstimator`). Why: one window's error is a rough function of the position it was
heard from (docs/closed-loop.md, "Fifteenth session": consecutive windows' errors correlate
0.50 / 0.32 / 0.21 at lags 1 / 2 / 3 on the apartment tour), so windows heard from other
positions average it down (measured on the fourteenth session's apartment tour, offline:
0.184 m RMS for one window, 0.158 / 0.142 / 0.131 for 2 / 3 / 4); in hover the windows are
heard from one position and the fix is nearly the single window's. 1: each window alone
(every figure before the fifteenth session)."""

CLOCK_MARGIN_S = 0.2
"""Extra flight [s] past an acoustic episode's duration, so that its last window on the
drone's clock (which lags real time by χ̄/Ω: 4 ms after 8 s in hover) can end."""


@dataclass(frozen=True)
class Attack:
    """A speaker attack as written by `dronesim attack`."""

    a: np.ndarray
    """a: sine amplitudes of the basis (K,) [Pa at 1 m]."""
    b: np.ndarray | None
    """b: cosine amplitudes (K,) (sincos basis) or None."""
    speaker: np.ndarray
    """speaker: speaker position [m] (3,)."""
    target_scaled: tuple | None = None
    """target_scaled: targeted attack's target in scaled [0, 1] units, or None."""
    path: str = ""
    """path: directory it was read from."""


def load_attack(path: str | Path) -> Attack:
    """Read amplitudes.json and summary.json of an attack directory (ValueError if absent)."""
    d = Path(path)
    for name in ("amplitudes.json", "summary.json"):
        if not (d / name).is_file():
            raise ValueError(f"{d} is not an attack directory (no {name}; run dronesim attack)")
    amp = json.loads((d / "amplitudes.json").read_text())
    summ = json.loads((d / "summary.json").read_text())
    from attacks.perturbation import basis_freqs

    def vec(x):
        if x is None:
            return None
        v = np.asarray(x, dtype=np.float64)
        v = v.reshape(-1, v.shape[-1])[0]  # one steady slot
        if v.shape != (len(basis_freqs()),):
            raise ValueError(f"{d}: amplitudes have {v.shape} terms, basis {len(basis_freqs())}")
        return v

    spk = np.asarray(summ.get("speaker"), dtype=np.float64).reshape(-1)
    if spk.shape != (3,):
        raise ValueError(f"{d}/summary.json: speaker must be x,y,z, got {summ.get('speaker')}")
    tgt = summ.get("target_scaled")
    return Attack(vec(amp["a"]), vec(amp.get("b")), spk, tuple(tgt) if tgt else None, str(d))


def acoustic_episode_config(**overrides):
    """The flight settings of an acoustic closed loop: `EpisodeConfig` with the fixes'
    corrections blended in over 2 s (not 0.1 s), a 0.2 Hz position loop (not 0.4 Hz), and
    the controller at 125 Hz (not 50 Hz; a flight controller's usual rate is higher still).

    Why: with phase-locked rotors, roll and pitch rates are tied to the rotors' differential
    phases (0.58 rad/s per rad, docs/flight.md), so every manoeuvre costs phase. A fix once
    per 1.024 s window, 0.1-0.2 m off, stepped into the estimate within 0.1 s, made the
    position loop tilt the drone by 2-4 degrees and moved rotors 10-19 samples off the
    schedule (measured, `room` model, hover at (2.5, 2.5)); blended over 1 s into a 0.2 Hz
    loop the same fixes cost 1-5 samples, and the fixes were no worse (docs/closed-loop.md).
    At 125 Hz the controller samples the modulation's 29 Hz top term 4x per cycle instead
    of 1.7x, and the hover's rotor deviations halve (max 2.3 -> 1.4 samples, truth sensor;
    fix error RMS 0.209 -> 0.151 m in the closed-loop hover of docs/closed-loop.md).
    Blending over 2 s rather than 1 s brought the largest deviation there from 2.4 to 1.4
    samples (fix RMS 0.151 -> 0.148 m; commanded angles 0.142 -> 0.140 m).
    The thrust direction turns at most 0.025 rad/s (not 0.05): on the 1 m square tour of
    docs/closed-loop.md (32.768 s) the rotors then stay within 3.8 samples of the schedule
    instead of 7.3 (RMS 1.2 instead of 1.9; shipped `room` model of the fifth session, fix
    RMS 0.266 against 0.281 m), and the tour still ends on its last waypoint.
    """
    from dronesim.controller import LeeGains
    from dronesim.episode import EpisodeConfig

    kw = {
        "fix_blend": 2.0, "gains": LeeGains(pos_bandwidth=0.2), "control_rate": 125.0,
        "phase_tilt_rate": 0.025,
    }  # fmt: skip
    kw.update(overrides)
    return EpisodeConfig(**kw)


class ReplaySensor(Sensor):
    """Hands out precomputed fixes at their delivery times (deterministic; reset replays)."""

    name = "acoustic"

    def __init__(self, description: dict | None = None):
        self.fixes: list[tuple[float, Measurement]] = []
        self._next = 0
        self.description = description or {}

    def reset(self, seed: int = 0) -> None:
        self._next = 0

    def measure(self, t, pos, vel):
        out = None
        while self._next < len(self.fixes) and self.fixes[self._next][0] <= t + 1e-9:
            out = self.fixes[self._next][1]
            self._next += 1
        return out

    def describe(self) -> dict:
        return {"type": self.name, **self.description}


@dataclass
class WindowLocalizer:
    """Turns one flown window (shaft angles, poses) into a position fix."""

    room: object
    """room: acoustics.rooms.Room."""
    model: torch.nn.Module
    """model: the localizer (eval mode)."""
    bbox: tuple
    """bbox: (xmin, ymin, xmax, ymax) [m] the localizer's outputs are scaled by."""
    order: int
    """order: image-source order of the synthesis."""
    attack: Attack | None = None
    """attack: the speaker playing during the episode, or None."""
    defense: str | None = None
    """defense: None, "fast", "paper" or "flown" (the shifts flown, `attacks.closed_loop_race`)."""
    nshift: int = 4
    """nshift: shifts of the fast delineation."""
    synthesis: str = "per-period"
    """synthesis: "per-period" (the window's history) or "last-period" (tiled)."""
    source_model: object = None
    """source_model: RotorSourceModel (None: the default)."""
    compensate: bool = False
    """compensate: rotor compensation. The drone measures its shaft angles and knows its own
    sound model, so it can take out what its rotors' deviation from the schedule did to
    the window: after a first fix p̂ it subtracts S(p̂, θ_flown) - S(p̂, θ_schedule) (the
    window synthesized at p̂ from the measured and from the scheduled angles) and
    localizes again. The difference is mostly the direct path from the rotors to the ring,
    which does not depend on the position, so p̂ need not be exact. Needs `theta_ref` in
    `fix`; the self-sound model is the simulator's own (a real drone would fit it,
    `dronesim rotor fit`)."""
    race: int = 8
    """race: recordings per delineation of the flown defense (>= 6: four rotor terms and
    the speaker's per bin, and a residual; `closed_loop_race.RACE_LENGTH`)."""
    race_key: int = 0
    """race_key: the secret key of the flown defense's shift sequence (`keyed_shifts`)."""
    race_settle: int = 6
    """race_settle: periods of hover before the flown defense's first transition (2.05 s:
    the modulation's fade-in and the first second of the rotors' trim)."""
    race_gap: int | None = RACE_GAP
    """race_gap: the flown defense's hold mode: races of `race` fresh recordings, `race_gap`
    periods of hover after each fix before the next race (`RACE_GAP`); None: sliding, a fix
    per recording from the last `race`."""
    noise: float = 0.0
    """noise: white microphone noise of the flown defense's recordings, × their clean std."""
    fuse: int = FUSE_WINDOWS
    """fuse: windows per fix in `fly_acoustic` (`FUSE_WINDOWS`; 1: each window alone). The
    flown defense's fixes (one per race) are not fused."""
    period_fixes: bool = False
    """period_fixes: localize each of a window's three periods alone (tiled to a window: no
    seam between periods heard from different poses) and average the three fixes, each
    carried to the middle period's pose by the drone's displacement (docs/closed-loop.md,
    "Fifteenth session": the living-bay apartment tour). False: the window as heard."""
    fuse_velocity_noise: float = 0.0
    """fuse_velocity_noise: σ_v [m/s] per axis of the velocity error with which the drone
    integrates its displacement for the fusion (0: the perfect IMU): each fix draws one
    δv ~ N(0, σ_v²) (seeded by the episode's seed and the window), and window m of its
    span is moved by δv (t_k − t_m) off the true displacement."""
    info: list = field(default_factory=list)
    """info: per-window diagnostics (dicts) of the fixes computed."""

    def __post_init__(self):
        if self.defense not in DEFENSES:
            raise ValueError(f"defense must be one of fast, paper, flown, got {self.defense!r}")
        if not isinstance(self.race, int) or self.race < 6:
            raise ValueError(f"the flown defense needs race >= 6 recordings, got {self.race!r}")
        if not isinstance(self.race_settle, int) or self.race_settle < 0:
            raise ValueError(f"race_settle must be an int >= 0, got {self.race_settle!r}")
        if self.race_gap is not None and (not isinstance(self.race_gap, int) or self.race_gap < 0):
            raise ValueError(f"race_gap must be None or an int >= 0, got {self.race_gap!r}")
        if not (np.isfinite(self.noise) and self.noise >= 0):
            raise ValueError(f"noise must be finite and >= 0, got {self.noise}")
        if type(self.fuse) not in (int, np.int64) or self.fuse < 1:
            raise ValueError(f"fuse must be an int >= 1 (windows per fix), got {self.fuse!r}")
        if not (np.isfinite(self.fuse_velocity_noise) and self.fuse_velocity_noise >= 0):
            raise ValueError(
                f"fuse_velocity_noise must be finite and >= 0 m/s, got {self.fuse_velocity_noise}"
            )
        if self.defense in ("fast", "paper") and self.attack is None:
            raise ValueError("a defense needs an attack (--attack DIR)")
        if self.synthesis not in ("per-period", "last-period"):
            raise ValueError(f"synthesis must be per-period or last-period, {self.synthesis!r}")
        if self.source_model is None:
            from acoustics.sources import load_default_source_model

            self.source_model = load_default_source_model()
        from attacks.defense import choose_shifts

        # Delays (j <= 0): cheap for a real drone (docs/flight.md) and, here, angles the
        # window's log already holds. Negating keeps the coherence (complex conjugate).
        self.shifts = tuple(-j for j in choose_shifts(self.nshift))

    def synthesis_point(self, xy) -> np.ndarray:
        """Where the self-sound model is synthesized for a position estimate xy: xy
        clamped to the room with the microphone ring and SYNTH_CLEARANCE inside the walls
        (`acoustics.rooms.clamp_inside`; a fix at a wall would put the ring through it)."""
        from acoustics.rooms import clamp_inside

        return clamp_inside(self.room, xy, MIC_RADIUS + SYNTH_CLEARANCE)

    def _synth(self, pose):
        from attacks.flight_record import PoseSynth

        return PoseSynth(self.room, pose, self.order, model=self.source_model)

    def _sigma(self, pose, t0: int) -> np.ndarray:
        from attacks.flight_record import speaker_window

        at = self.attack
        return speaker_window(self.room, at.speaker, at.a, at.b, pose, self.order, n=P, t0=t0)

    def _periods(self):
        return range(3) if self.synthesis == "per-period" else [2]

    def _drone_window(self, thetas, starts, poses) -> list[np.ndarray]:
        """The drone's own sound, one window per angle array in `thetas` (each (4, n)),
        its periods cut at `starts` and synthesized at `poses` (3, 3) (one synthesizer per
        period pose, shared by the arrays: the room transfer is computed once)."""
        out = [[] for _ in thetas]
        for p in self._periods():
            a, synth = starts[p], self._synth(poses[p])
            for o, th in zip(out, thetas):
                o.append(synth(th[:, a : a + P], window=P))
        return [np.tile(np.concatenate(o, axis=-1), WINDOW // (P * len(o))) for o in out]

    def window_signals(self, theta: np.ndarray, s0: int, poses: np.ndarray, starts=None):
        """(clean (8, WINDOW), sigma (8, WINDOW) or None) for the window starting at sample
        s0 of the episode; theta (4, n) the episode's angles, poses (3, 3) per period;
        `starts` (3,) the samples each period is cut from (default s0 + p P)."""
        starts = [s0 + p * P for p in range(3)] if starts is None else [int(a) for a in starts]
        (clean,) = self._drone_window([theta], starts, poses)
        if self.attack is None:
            return clean, None
        sig = [self._sigma(poses[p], starts[p]) for p in self._periods()]
        return clean, np.tile(np.concatenate(sig, axis=-1), WINDOW // (P * len(sig)))

    def _locate_window(self, x: np.ndarray, yaw: float, poses) -> tuple[np.ndarray, list]:
        """`_locate` of the window x (8, WINDOW), or with `period_fixes` the mean of its
        periods' fixes, each tiled, moved by poses[1] − poses[p] (the periods' mean poses)."""
        if not self.period_fixes:
            return self._locate(x, yaw)
        reps = WINDOW // P
        fixes = []
        for p in range(reps):
            xy_p, _ = self._locate(np.tile(x[:, p * P : (p + 1) * P], reps), yaw)
            fixes.append(xy_p + (np.asarray(poses[1][:2]) - np.asarray(poses[p][:2])))
        xy = np.mean(fixes, axis=0)
        xmin, ymin, xmax, ymax = self.bbox
        return xy, [(xy[0] - xmin) / (xmax - xmin), (xy[1] - ymin) / (ymax - ymin)]

    def _locate(self, x: np.ndarray, yaw: float) -> tuple[np.ndarray, list]:
        with torch.no_grad():
            u = self.model(torch.as_tensor(x[None], dtype=torch.float32), torch.tensor([yaw]))
        u = u[0].double().numpy()
        xmin, ymin, xmax, ymax = self.bbox
        return np.array([xmin + u[0] * (xmax - xmin), ymin + u[1] * (ymax - ymin)]), u.tolist()

    def fix(
        self, theta: np.ndarray, s0: int, poses: np.ndarray, starts=None, theta_ref=None
    ) -> tuple[np.ndarray, dict]:
        """Position fix (x, y) [m] of the window starting at sample s0 (its periods cut at
        `starts`, default s0 + p P). theta_ref (4, n): the scheduled angles on theta's
        sample grid, which `compensate` needs."""
        if self.compensate and (theta_ref is None or np.shape(theta_ref) != np.shape(theta)):
            raise ValueError(
                "rotor compensation needs the scheduled shaft angles on the window's sample "
                f"grid (theta_ref of shape {np.shape(theta)}), got "
                f"{None if theta_ref is None else np.shape(theta_ref)}"
            )
        from attacks import defense as D

        starts = [s0 + p * P for p in range(3)] if starts is None else [int(a) for a in starts]
        clean, sig = self.window_signals(theta, s0, poses, starts)
        x = clean if sig is None else clean + sig
        info = {"s0": int(s0), "period_starts": starts}
        if self.defense == "fast":
            # One delineation per period, at that period's pose: the speaker's sound at the
            # microphones moves with the drone (at 2 kHz a 1 cm move turns its phase by
            # 21 degrees), so the last period's σ̂ does not fit the earlier ones of a
            # moving drone. j <= 0 reaches back before the period (into the window, or
            # before it; a period too close to sample 0 reuses the next period's σ̂).
            periods = range(3) if self.synthesis == "per-period" else [2]
            shats, errs, misfit, latency = {}, [], 0.0, 0.0
            for p in reversed(periods):
                a = starts[p]
                if a + min(self.shifts) < 0:
                    shats[p] = shats[p + 1]
                    continue
                synth = self._synth(poses[p])
                sig_p = sig[:, p * P : (p + 1) * P]

                def record(j: int, synth=synth, a=a, sig_p=sig_p) -> torch.Tensor:
                    d = synth(theta[:, a + j : a + j + P], window=P)
                    return torch.as_tensor(d + sig_p)

                dl = D.delineate_fast(record, shifts=self.shifts)
                shats[p] = dl.sigma.numpy()
                errs.append(float(np.linalg.norm(shats[p] - sig_p) / np.linalg.norm(sig_p)))
                misfit = max(misfit, float(dl.residual))
                latency = dl.latency_cycles
            if len(shats) == 3:
                shat = np.concatenate([shats[p] for p in range(3)], axis=-1)
            else:
                shat = shats[2]
            x = x - np.tile(shat, WINDOW // shat.shape[-1])
            info.update(latency_cycles=latency, sigma_error_rel=max(errs), ls_misfit=misfit)
        elif self.defense == "paper":
            # Alg. 1 on steady recordings leaves the offset δ = σ(0) per microphone.
            x = clean + sig[:, :1]
            info.update(latency_cycles=float(P))
        yaw = float(np.mean(poses[:, 2]))
        xy, u = self._locate_window(x, yaw, poses)
        if self.compensate:
            at = self.synthesis_point(xy)
            est = np.array([[at[0], at[1], poses[p, 2]] for p in range(3)])
            flown, sched = self._drone_window([theta, theta_ref], starts, est)
            comp = flown - sched
            info.update(
                fix_uncompensated=xy.tolist(),
                compensation_rel=float(np.linalg.norm(comp) / np.linalg.norm(x)),
            )
            xy, u = self._locate_window(x - comp, yaw, poses)
        info.update(fix=xy.tolist(), scaled=u)
        self.info.append(info)
        return xy, info


@dataclass
class ClosedLoopResult:
    """A closed-loop acoustic episode."""

    log: object
    """log: dronesim.episode.EpisodeLog of the whole episode."""
    fixes: list
    """fixes: per window dict (window, t_mid, t_available, fix [x, y], truth [x, y], error_m)."""
    prefix_max_diff: float
    """prefix_max_diff: largest |position| difference between the last re-run and each
    earlier one over their common time [m] (0: the re-runs repeat exactly)."""
    race: dict | None = None
    """race: the flown defense's shifts, recording starts and transition durations."""
    wall_contact: dict | None = None
    """wall_contact: where the drone's microphone ring first touched a wall ({"t": s,
    "pos": [x, y]}; `wall_contact`): the episode ends there (it crashed). None: it never did."""


def wall_contact(room, log, i0: int = 0) -> tuple[dict | None, int]:
    """The first logged step from index i0 at which the drone's microphone ring (radius
    MIC_RADIUS around its position, the drone's widest part) reaches a wall: ({"t", "pos"}
    or None, the index to resume the search from). MuJoCo's world has no walls; the closed
    loop ends an episode there, since no window can be heard from beyond a wall."""
    from acoustics.rooms import room_sdf

    xy = np.asarray(log.pos[i0:, :2], dtype=np.float64)
    if xy.shape[0] == 0:
        return None, i0
    bad = np.flatnonzero(np.asarray(room_sdf(room, xy)) > -MIC_RADIUS)
    if bad.size == 0:
        return None, i0 + xy.shape[0]
    i = i0 + int(bad[0])
    return {"t": float(log.t[i]), "pos": [float(v) for v in log.pos[i, :2]]}, i


def encoder_window_start(log, s0: int) -> int:
    """Start sample of the segment due at s0 (a multiple of P), timed by the shaft encoders:
    s0 - round(d) moved back by whole periods into (s0 - P, s0], d the rotors' mean
    deviation from the schedule [samples] averaged over one period (a rotor d samples ahead
    reaches the schedule's period-start angle d samples early; a period's mean leaves out
    the attitude loop's periodic ripple, `attacks.train.flown_ripple`, which is part of the
    sound a flown-modulation localizer knows). d is first taken over the period before s0,
    then over the segment so found (the rotors drift by samples per period). The segment
    then ends no later than the clock's, so it has been flown; s0 itself where it would
    start before sample 0."""
    sd = log.schedule_deviation_samples().mean(axis=1)

    def mean_dev(a: int) -> float:
        a = max(a, 0)
        return float(np.interp(np.linspace(a, a + P, 257) / FS, log.t, sd).mean())

    back = int(round(mean_dev(s0 - P))) % P  # samples to start earlier, in [0, P)
    back = int(round(mean_dev(s0 - back))) % P
    return s0 - back if s0 - back >= 0 else s0


def _period_poses(log, s0: int, clock: bool = False) -> np.ndarray:
    """Mean logged (x, y, yaw) over each of the three periods of the window at sample s0
    (3, 3); `clock`: s0 counts samples of the drone's clock (`EpisodeLog.clock_time`)."""
    yaw = log.yaw()
    tc = log.clock_time() if clock else log.t
    out = []
    for p in range(3):
        a, b = (s0 + p * P) / FS, (s0 + (p + 1) * P) / FS
        m = (tc >= a - 1e-12) & (tc <= b + 1e-12)
        out.append([log.pos[m, 0].mean(), log.pos[m, 1].mean(), yaw[m].mean()])
    return np.array(out)


def _real_time(log, n: float, clock: bool) -> float:
    """Real time [s] at which sample n of the window clock falls (the drone's clock or t)."""
    if not clock:
        return n / FS
    return float(np.interp(n / FS, log.clock_time(), log.t))


def fly_acoustic(
    localizer: WindowLocalizer,
    schedule,
    duration: float,
    start,
    waypoints=(),
    yaw: float = 0.0,
    seed: int = 0,
    config=None,
    fix_latency: float = 0.0,
    settle_windows: int = 0,
    timing: str = "clock",
    angles: str = "flown",
    rerun: bool = False,
) -> ClosedLoopResult:
    """Fly an episode on the localizer's fixes (see the module docstring).

    The episode is advanced window by window (`dronesim.episode.Episode`, linear in the
    number of windows): at the first control step after window k has been flown (+
    `fix_latency`) it pauses, window k is synthesized from the log so far and localized, and
    the fix is handed to the sensor, which the controller reads at that same step.
    `rerun=True` instead flies the episode afresh up to each such step, as the first closed
    loop did (quadratic; kept as the reference the stepped loop is tested against: they are
    bit-identical).

    settle_windows: the first windows give no fix (the modulation's fade-in,
    `Schedule.ramped`; the drone holds on its IMU meanwhile). timing: "clock" takes window k
    at samples [k·WINDOW, (k+1)·WINDOW) of the drone's clock: with phase-locked rotors
    (`EpisodeConfig.phase_control` "angle", the default for a modulation) the clock the
    rotors are locked to, on which the drone samples its microphones
    (`EpisodeLog.shaft_angles_on_clock`), so its own sound is periodic in P samples whatever
    the thrust loop does to the common rotor speed; with speed-only control, real time.
    "encoder" (speed control) moves a window's start back by less than a period so that the
    rotors' mean shaft angle is where the schedule has it at a period start
    (`encoder_window_start`); "encoder-period" times each of the window's three periods so.
    angles: "flown" synthesizes each window from the simulated shaft angles; "commanded"
    from the schedule's (`commanded_shaft_angles`) at the flown poses, on real time: the
    paper's assumption that the drone realizes its modulation exactly, which isolates what
    the attack and the defense do."""
    from dronesim.episode import Episode, EpisodeSpec, resolve_phase_control
    from dronesim.schedule import commanded_shaft_angles, load_schedule

    if localizer.defense == "flown":
        raise ValueError(
            "the flown defense flies its own schedule (a race): use "
            "attacks.closed_loop_race.fly_race"
        )
    cfg = config or acoustic_episode_config(duration=duration)
    # The drone's clock runs a few ms off real time (the thrust loop's common corrections):
    # fly a little past `duration` so that the last window on the clock can end.
    cfg = replace(cfg, duration=float(duration) + CLOCK_MARGIN_S)
    if not (np.isfinite(fix_latency) and fix_latency >= 0):
        raise ValueError(f"fix latency must be finite and >= 0 s, got {fix_latency}")
    if timing not in ("clock", "encoder", "encoder-period"):
        raise ValueError(f"window timing must be clock, encoder or encoder-period, {timing!r}")
    if angles not in ("flown", "commanded"):
        raise ValueError(f"rotor angles must be flown or commanded, got {angles!r}")
    if angles == "commanded" and timing != "clock":
        raise ValueError("encoder timing follows the flown angles; commanded angles need clock")
    if settle_windows < 0:
        raise ValueError(f"settle_windows must be >= 0, got {settle_windows}")
    nwin = int(math.floor(duration / WINDOW_S + 1e-9))
    if nwin < 1:
        raise ValueError(f"duration {duration} s is shorter than one window ({WINDOW_S} s)")
    if settle_windows >= nwin:
        raise ValueError(f"{settle_windows} settle windows leave none of the {nwin} for fixes")
    sched = load_schedule(schedule)
    on_clock = angles == "flown" and resolve_phase_control(cfg, sched) == "angle"
    sensor = ReplaySensor(
        {
            "defense": localizer.defense,
            "attack": localizer.attack.path if localizer.attack else None,
        }
    )
    spec = EpisodeSpec(
        schedule=sched, sensor=sensor, start=tuple(start), waypoints=tuple(waypoints),
        yaw=yaw, seed=seed,
    )  # fmt: skip
    nsub = int(round(1.0 / (cfg.dt * cfg.control_rate)))
    ep = Episode([spec], cfg)
    fixes, runs, heard = [], [], []  # heard: (t_mid, window fix) of the windows so far
    contact, i_wall = None, 0
    sched_angles = np.empty((NROTOR, 0))  # commanded_shaft_angles on k / FS, k < its length

    def flown_to(k_stop: int):
        """The log up to step k_stop: the stepped episode, or a fresh one (rerun)."""
        if not rerun:
            ep.advance(k_stop)
            return ep.logs()[0]
        fresh = Episode([spec], replace(cfg, duration=k_stop * cfg.dt))
        fresh.advance()
        log = fresh.logs()[0]
        runs.append(log.pos.copy())
        return log

    def clock_at(log) -> float:
        """The window clock at the log's last step [s]."""
        return float(log.clock_time()[-1] if on_clock else log.t[-1])

    for k in range(settle_windows, nwin):
        # Pause at the first control step at or after the window's end on the window clock
        # (+ latency). First find the first control step by which the clock has passed the
        # end (the clock is within milliseconds of real time), then the fix's step.
        n_end = (k + 1) * WINDOW
        if rerun:
            kk = max(nsub, (int(n_end / FS / cfg.dt) // nsub - 2) * nsub)
            while kk < ep.nstep and clock_at(flown_to(kk)) < n_end / FS:
                kk += nsub
            log = flown_to(min(kk, ep.nstep))
        else:
            while ep.k < ep.nstep and ep.k * cfg.dt + ep.log_clock[0, ep.k] / OMEGA < n_end / FS:
                ep.advance(min(ep.k + nsub, ep.nstep))
            log = ep.logs()[0]
        if clock_at(log) < n_end / FS - 1e-12:
            raise ValueError(f"window {k} was not flown to its end (episode too short)")
        t_end = _real_time(log, n_end, on_clock)
        k_stop = int(math.ceil((t_end + fix_latency) / (cfg.dt * nsub) - 1e-9)) * nsub
        k_stop = min(max(k_stop, log.t.size - 1), ep.nstep)
        if k_stop != log.t.size - 1:
            log = flown_to(k_stop)
        contact, i_wall = wall_contact(localizer.room, log, i_wall)
        if contact is not None:
            break
        if on_clock:
            ts, theta = log.shaft_angles_on_clock()
        else:
            ts, theta = log.shaft_angles_at_fs()
            if angles == "commanded":
                theta = commanded_shaft_angles(sched, ts)
        s0 = k * WINDOW
        starts = None
        if timing == "encoder":
            s0 = encoder_window_start(log, s0)
        elif timing == "encoder-period":
            starts = [encoder_window_start(log, s0 + p * P) for p in range(3)]
        poses = _period_poses(log, s0, clock=on_clock)
        ref = {}
        if localizer.compensate:
            # The schedule's angles on theta's grid, sample n at n / FS (of the drone's clock,
            # which runs the schedule; of real time under speed control). The grid only grows
            # from window to window: extend the cached angles rather than recompute them.
            n, m = theta.shape[1], sched_angles.shape[1]
            if n > m:
                extra = commanded_shaft_angles(sched, np.arange(m, n) / FS)
                sched_angles = np.concatenate([sched_angles, extra], axis=1)
            ref = {"theta_ref": sched_angles[:, :n]}
        xy_w, info = localizer.fix(theta, s0, poses, starts, **ref)
        info["clock_start"] = k * WINDOW
        t_mid = _real_time(log, s0 + WINDOW / 2, on_clock)
        z = float(np.interp(t_mid, log.t, log.pos[:, 2]))
        truth = np.array([np.interp(t_mid, log.t, log.pos[:, i]) for i in range(2)])
        heard.append((t_mid, xy_w))
        dv = None
        if localizer.fuse_velocity_noise > 0:
            rng = np.random.default_rng([seed, k, 0xF05E])
            dv = localizer.fuse_velocity_noise * rng.standard_normal(2)
        xy = fuse_fixes(heard[-localizer.fuse :], log, dv)
        info.update(window_fix=xy_w.tolist(), window_error_m=float(np.linalg.norm(xy_w - truth)),
                    fused_windows=min(len(heard), localizer.fuse))  # fmt: skip
        # The steady-state model (and the delineation) needs the drone's sound periodic:
        # how far the rotor phases moved against the schedule over the window's last period.
        sd = log.schedule_deviation_samples()
        ta, tb = (_real_time(log, s0 + (2 + q) * P, on_clock) for q in (0, 1))
        drift = [float(np.interp(tb, log.t, sd[:, r]) - np.interp(ta, log.t, sd[:, r]))
                 for r in range(sd.shape[1])]  # fmt: skip
        info["period_drift_samples"] = float(np.max(np.abs(drift)))
        win = (log.t >= _real_time(log, s0, on_clock)) & (log.t <= t_end)
        info["phase_error_max_samples"] = float(np.abs(sd[win]).max())
        t_av = t_end + fix_latency
        sensor.fixes.append((t_av, Measurement(np.array([xy[0], xy[1], z]), time=t_mid)))
        fixes.append(
            {
                "window": k,
                "t_mid": t_mid,
                "t_available": t_av,
                "fix": xy.tolist(),
                "truth": truth.tolist(),
                "error_m": float(np.linalg.norm(xy - truth)),
                **{key: v for key, v in info.items() if key not in ("fix",)},
            }
        )
    if contact is not None:  # it crashed: the episode ends at the contact
        log, diff = log.until(i_wall), 0.0
    elif rerun:
        fresh = Episode([spec], cfg)
        fresh.advance()
        log = fresh.logs()[0]
        diff = max((float(np.abs(log.pos[: len(r)] - r).max()) for r in runs), default=0.0)
    else:
        ep.advance()
        log = ep.logs()[0]
        diff = 0.0
    return ClosedLoopResult(log, fixes, diff, wall_contact=contact)


def fuse_fixes(heard, log, dv=None) -> np.ndarray:
    """The fix at the last of `heard` = [(t_mid [s], window fix (x, y) [m]), ...]: the mean
    of the window fixes, each moved by the drone's displacement from its instant to the
    last's (`FUSE_WINDOWS`). The displacement is the log's (what a perfect IMU integrates),
    off by dv (t_last − t) when a velocity error dv [m/s] (2,) is given; one window: its own
    fix exactly."""
    t_last = heard[-1][0]
    if len(heard) == 1:
        return np.asarray(heard[-1][1], dtype=np.float64)
    here = np.array([np.interp(t_last, log.t, log.pos[:, i]) for i in range(2)])
    out = np.zeros(2)
    for t, xy in heard:
        then = np.array([np.interp(t, log.t, log.pos[:, i]) for i in range(2)])
        out += np.asarray(xy, dtype=np.float64) + (here - then)
        if dv is not None:
            out += np.asarray(dv, dtype=np.float64) * (t_last - t)
    return out / len(heard)


def compare(result: ClosedLoopResult, reference, bbox, target_m=None) -> dict:
    """Flown path against the same episode on the ground-truth sensor (`reference` log)."""
    a, r = result.log.pos, reference.pos
    n = min(len(a), len(r))
    dev = np.linalg.norm(a[:n, :2] - r[:n, :2], axis=1)
    err = np.array([f["error_m"] for f in result.fixes])
    ext = np.array([bbox[2] - bbox[0], bbox[3] - bbox[1]])
    sc = [
        np.sqrt(np.mean(((np.array(f["fix"]) - np.array(f["truth"])) / ext) ** 2))
        for f in result.fixes
    ]
    out = {
        "position_rms_vs_reference_m": float(np.sqrt(np.mean(dev**2))),
        "max_deviation_m": float(dev.max()),
        "end_deviation_m": float(dev[-1]),
        "fix_error_rms_m": float(np.sqrt(np.mean(err**2))) if err.size else None,
        "fix_error_max_m": float(err.max()) if err.size else None,
        "fix_scaled_rms": float(np.sqrt(np.mean(np.square(sc)))) if err.size else None,
        **_window_errors(result.fixes),
        "nfix": len(result.fixes),
        "rerun_prefix_max_diff_m": result.prefix_max_diff,
        "wall_contact": result.wall_contact,
    }
    if target_m is not None:
        t = np.asarray(target_m, dtype=float)
        d = np.linalg.norm(a[:n, :2] - t, axis=1)
        d_ref = np.linalg.norm(r[:n, :2] - t, axis=1)
        out.update(
            target_m=t.tolist(),
            target_distance_end_m=float(d[-1]),
            target_distance_min_m=float(d.min()),
            reference_target_distance_end_m=float(d_ref[-1]),
            pulled_toward_target_m=float(d_ref[-1] - d[-1]),
        )
    lat = [f["latency_cycles"] for f in result.fixes if "latency_cycles" in f]
    if lat:
        out["latency_cycles"] = float(lat[0])
        out["latency_s"] = float(lat[0]) * P / FS
    out["period_drift_max_samples"] = float(
        max(f.get("period_drift_samples", 0.0) for f in result.fixes)
    )
    rel = [f["sigma_error_rel"] for f in result.fixes if "sigma_error_rel" in f]
    if rel:
        out["sigma_error_rel_max"] = float(max(rel))
    return out


def _window_errors(fixes) -> dict:
    """RMS and max of the single windows' errors where the fixes are fused (`FUSE_WINDOWS`)."""
    w = np.array([f["window_error_m"] for f in fixes if "window_error_m" in f])
    if not w.size:
        return {}
    return {"window_fix_error_rms_m": float(np.sqrt(np.mean(w**2))),
            "window_fix_error_max_m": float(w.max()),
            "fused_windows": int(max(f["fused_windows"] for f in fixes))}  # fmt: skip


def fixes_vs(result: ClosedLoopResult, other: ClosedLoopResult) -> float | None:
    """RMS distance [m] between the fixes of two runs over the windows (or race slots) both
    have; None if they share none."""
    a = {f["window"]: np.asarray(f["fix"]) for f in result.fixes}
    b = {f["window"]: np.asarray(f["fix"]) for f in other.fixes}
    common = sorted(set(a) & set(b))
    if not common:
        return None
    return float(np.sqrt(np.mean([np.sum((a[k] - b[k]) ** 2) for k in common])))


def plot_comparison(path, reference, runs: dict, room=None, attack=None, target_m=None):
    """Top view of the reference (ground-truth sensor) path and each acoustic run (name ->
    ClosedLoopResult) with its fixes, and deviation from the reference against time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 4.5))
    if room is not None:
        fl = np.asarray(room.floor, dtype=float)
        ax[0].plot(*np.vstack([fl, fl[:1]]).T, color="0.6", lw=1)
    ax[0].plot(reference.pos[:, 0], reference.pos[:, 1], "k-", lw=2, label="truth sensor")
    ax[0].plot(*reference.pos[0, :2], "ko", ms=5)  # start (a hover's whole path)
    for i, (name, res) in enumerate(runs.items()):
        c = f"C{i}"
        ax[0].plot(res.log.pos[:, 0], res.log.pos[:, 1], color=c, label=name)
        fx = np.array([f["fix"] for f in res.fixes])
        ax[0].plot(fx[:, 0], fx[:, 1], "x", color=c, ms=6)
        n = min(len(res.log.pos), len(reference.pos))
        dev = np.linalg.norm(res.log.pos[:n, :2] - reference.pos[:n, :2], axis=1)
        ax[1].plot(res.log.t[:n], dev, color=c, label=name)
    if attack is not None:
        ax[0].plot(*attack.speaker[:2], "s", color="tab:red", label="speaker")
    if target_m is not None:
        ax[0].plot(*target_m, "*", color="tab:red", ms=12, label="target")
    ax[0].set(xlabel="x [m]", ylabel="y [m]", title="top view (x: fixes)")
    ax[0].axis("equal")
    ax[0].legend(fontsize=8)
    ax[1].set(xlabel="t [s]", ylabel="m", title="distance from the truth-sensor path")
    ax[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)

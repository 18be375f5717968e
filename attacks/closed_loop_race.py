"""The fast defense in the closed loop with its shifts FLOWN: the drone hops through a keyed
sequence of retreats while it flies on its own fixes, and every fix is the delineation of
its last `WindowLocalizer.race` recordings (docs/closed-loop.md, "Eleventh session").

Why. The closed loop's `fast` defense records the delineation's shifts as the same
flight's shaft angles delayed by j (θ(t + j)): several recordings of one instant, which no
drone can make. Flown, the shifts are transitions of the rotor phases in time, one
recording after another, and the rotors spread against each other on the way
(docs/closed-loop.md, "Fast flown shifts"); the per-rotor delineation
(`attacks.defense.rotor_lstsq`) with the offsets the shaft encoders measure absorbs that.

The timeline (`race_schedule`): after `race_settle` periods of hover, shift j_l
(`attacks.adaptive.keyed_shifts`: cumulative retreats of 8-16 samples drawn from a secret
key) is reached by the fastest feasible momentum-neutral transition
(`dronesim.feasibility.fast_shift`, "late" profile) that ends on a period boundary of the
drone's clock; recording l (one period P, 341 ms) starts RECORD_DELAY periods later (the
rotors and the clock settle); the next transition starts right after it. A slot is 5-6
periods (1.7-2.1 s). In the hold mode (the default, `WindowLocalizer.race_gap`) a fix is due
at the end of each race of `race` fresh recordings, and the next race's first transition
waits `race_gap` periods of hover (the drone flies its correction meanwhile); in the
sliding mode (`race_gap=None`) fix l (l ≥ race − 1) is due at the end of every recording l,
from the last `race`. Before the first fix the drone holds on its IMU (as in the
modulation's fade-in).

What the drone does with recordings m = l − race + 1 .. l (all of it from what a drone
has: its microphones, its shaft encoders, its two clocks, its own sound model):
1. y_m: the microphones sampled on the drone's clock (its sound periodic in P) at the
   recording's logged mean pose: the room's response to the flown shaft angles
   (`flight_record.PoseSynth` at the localizer's image order) plus the speaker's steady
   sound sampled at the real times of those clock samples, plus `noise` × the clean std of
   white noise (seeded).
2. Each rotor's offset δ_mi: its measured angle minus the schedule's (which holds j_m),
   in samples, averaged over the recording. What varies within the recording around that
   mean is taken out with the direct paths from the rotors to the ring (image order 0:
   body-fixed, so no position is needed; the yaw is known): y_m − [d(θ_flown) −
   d(θ_commanded at each rotor's mean offset)].
3. The speaker is steady in real time, the recordings start on the drone's clock: with
   ε_m = (real − clock) samples at the recording's start, Y_m e^{−i2πkε_m/P} has the
   speaker's term common to all recordings, and rotor i's term at j_m + δ_mi − ε_m.
   `rotor_lstsq` returns Ŝ per bin; σ̂_l = Ŝ e^{i2πkε_l/P}.
4. The defended recording y_l − σ̂_l, its rotors' deviation from the schedule taken out
   with the self-sound model at the first fix (the rotor compensation of
   `WindowLocalizer.compensate`), rolled by j_l so that the schedule's phase is the base's
   (what the localizer was trained on), tiled to a window and localized at the
   recording's yaw.

Limits, stated: the race assumes the drone's own sound and the speaker's sound at the ring
constant over its recordings (the drone hovers; it moves by centimetres over a race, which
at 2 kHz turns the speaker's phase at the ring by ~21 degrees per cm); the pose is held
per recording (no Doppler, the room's transient between periods neglected), as in the
closed loop's per-period synthesis.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import torch

from attacks.closed_loop import RACE_GAP as RACE_GAP  # the hold mode's gap (re-exported)
from dronesim.constants import FS, NROTOR, OMEGA, ROTOR_SPIN, SAMPLES_PER_REV, WINDOW, P

WITHIN_ORDER = -1
"""Image order of the self-sound model that takes out what varies within a recording
(-1, the default: the localizer's order at the latest fix, measured 1.0 % σ̂ error against
3.0 % at rest in `room`; 0: the direct paths alone, body-fixed, no position needed)."""

WITHIN_AT_TRUTH = False
"""Diagnostic (an oracle no drone has): the within-recording model at the true pose instead
of the latest fix."""

RECORD_DELAY = 2
"""Periods of hover between a transition's end and its recording's start (0.68 s). Right
after a retreat the rotors and the drone's clock are still settling, and what changes
within a real-time recording is what the self-sound model at the estimate must take out.
Measured (`benchmarks/race_trim.py`, clean race in `room`, fixes 1 and 2): delay 0 → the
within-recording part 0.198, 0.464 of the drone's sound, fixes 0.051, 0.125 m; delay 1 →
0.103, 0.269 and 0.061, 0.059 m; delay 2 → 0.049, 0.149 and 0.039, 0.045 m
(docs/closed-loop.md, "Twelfth session")."""

RACE_LENGTH = 8
"""Recordings per delineation (the default): one drone term per rotor and the speaker's make
five unknowns per bin, so six is the least that leaves a residual; with six (one degree of
freedom) 1 % microphone noise is amplified into the speaker's estimate and the fixes degrade
within three slots (measured in `room`: 0.04, 0.03, 0.18, 0.20 m with the within-recording
model at the true pose), with eight (three) they hold (0.049, 0.068, 0.075 m)."""


PLACE_TRIES = 40
"""Tries to place a transition: `fast_shift` finds its duration at one phase of the base;
placed where the race needs it, the modulation's phase there may push the torque command
a few per cent over its bound (measured 2.30-2.34 N m against 2.25) or the thrust ripple
over its own, so the placed transition is checked (`check_analytic` over it) and
lengthened by PLACE_STEP until it passes. The ripple is not monotonic in the duration (the
dither beats against the modulation: in `office` at 40.5 s, 0.29 at 0.9 s, 0.33 at 1.1 s,
0.23 at 1.3 s, 0.33 at 1.7 s against its 0.25 bound), hence the many tries."""
PLACE_STEP = 0.05


def _unramped(schedule):
    from dronesim.schedule import RampSchedule

    while isinstance(schedule, RampSchedule):
        schedule = schedule.base
    return schedule


def race_schedule(base, shifts, profile: str = "late", settle_periods: int = 12, waits=None,
                  until: float | None = None, delay: int | None = None):  # fmt: skip
    """The schedule that flies `shifts` one after the other, each transition the fastest
    feasible momentum-neutral retreat (`fast_shift`: its duration, dither and duck; lengthened
    where its placement needs it, PLACE_TRIES) ending on a multiple of P where its recording
    starts; the first recording starts after
    `settle_periods` periods of hover. The retreats are searched on the base without its
    fade-in (`Schedule.ramped`): a transition flown at full modulation must pass the limits
    there. waits: {recording index: periods of hover before its transition} (the hold
    mode's gaps between races, `RACE_GAP`); until [samples]: no transition placed whose
    recording would end after it (None: every shift flown); delay: periods of hover between
    a transition's end and its recording (None: RECORD_DELAY). Returns (schedule, recording
    starts [samples], transition durations [s])."""
    from dronesim.feasibility import THRUST_RIPPLE_MAX, check_analytic, fast_shift

    shifts = [int(j) for j in shifts]
    if len(shifts) < 1 or shifts[0] != 0:
        raise ValueError(f"a race starts at shift 0, got {shifts[:3]}")
    if settle_periods < 0:
        raise ValueError(f"settle_periods must be >= 0, got {settle_periods}")
    waits = {} if waits is None else {int(k): int(v) for k, v in dict(waits).items()}
    delay = RECORD_DELAY if delay is None else int(delay)
    if delay < 0:
        raise ValueError(f"the recording delay must be >= 0 periods, got {delay}")
    if any(v < 0 for v in waits.values()):
        raise ValueError(f"waits must be >= 0 periods, got {waits}")
    probe_base = _unramped(base)
    # the base's own peak ripple: a modulation at the ripple limit may touch it anyway
    ripple0 = check_analytic(probe_base, duration=probe_base.natural_duration).figures[
        "max_thrust_ripple"
    ]
    rip = max(THRUST_RIPPLE_MAX, ripple0)
    sch, rec, durs, probes = base, [(settle_periods + 1) * P], [], {}
    for m, (jp, j) in enumerate(zip(shifts[:-1], shifts[1:]), start=1):
        if j >= jp:
            raise ValueError(f"a race's shifts are retreats (decreasing), got {jp} then {j}")
        free = rec[-1] + P + waits.get(m, 0) * P
        if j - jp not in probes:  # searched once per retreat (a nested schedule is dearer)
            probes[j - jp] = fast_shift(probe_base, j - jp, t0=0.05, profile=profile)
        probe = probes[j - jp]
        d = float(probe.duration)
        for _ in range(PLACE_TRIES):  # placed on the base's phase there, confirmed
            b = int(np.ceil((free + d * FS) / P)) * P
            if until is not None and b + (1 + delay) * P > until:
                break  # its recording would end past the episode: the race ends here
            kw = dict(dither_hz=probe.dither_hz, duck=probe.duck, profile=profile)
            new = sch.shifted(j - jp, t0=b / FS - d, duration=d, neutral=True, **kw)
            v = check_analytic(new, duration=b / FS, start=b / FS - d)
            if not [x for x in v.violations if x.limit != "thrust_ripple"] and (
                v.figures["max_thrust_ripple"] <= rip * (1 + 1e-9)
            ):
                break
            d *= 1.0 + PLACE_STEP
        else:
            raise ValueError(f"no feasible transition by {j - jp} samples at {b / FS:.3f} s")
        if until is not None and b + (1 + delay) * P > until:
            break  # (the placement loop stopped at the episode's end)
        sch = new
        rec.append(b + delay * P)  # the recording starts after the delay
        durs.append(d)
    return sch, rec, durs


def plan_race(base, duration: float, key: int, race: int, settle_periods: int,
              gap: int | None = None, delay: int | None = None):  # fmt: skip
    """Keyed shifts enough for `duration` seconds of the drone's clock and their race:
    (schedule, shifts, recording starts, durations), only recordings that end within
    `duration` kept. gap: None, a fix per recording from the last `race` (sliding); an
    int, the hold mode (`RACE_GAP`): races of `race` fresh recordings, each after `gap`
    periods of hover following the previous race's fix, only whole races kept. delay:
    `race_schedule`'s. Refuses a duration too short for one delineation."""
    from attacks.adaptive import keyed_shifts

    if gap is not None and (not isinstance(gap, int) or gap < 0):
        raise ValueError(f"the race gap must be an int >= 0 periods, got {gap!r}")
    n_avail = int(math.floor(duration * FS / P)) - settle_periods - 1
    nmax = max(race, n_avail // 2 + 1)  # a slot is >= 2 periods (a transition + a record)
    shifts = keyed_shifts(key, max(nmax, 3))
    waits = None if gap is None else {m: gap for m in range(race, len(shifts), race)}
    sch, rec, durs = race_schedule(base, shifts, settle_periods=settle_periods, waits=waits,
                                   until=duration * FS + 1e-9, delay=delay)  # fmt: skip
    n = sum(1 for b in rec if b + P <= duration * FS + 1e-9)
    if gap is not None:
        n -= n % race
    if n < race:
        raise ValueError(
            f"a {duration:g} s episode holds {n} race recordings; the flown defense needs "
            f"{race} for its first fix (a longer --duration)"
        )
    return sch, tuple(shifts[:n]), tuple(rec[:n]), tuple(durs[: n - 1])


def fix_slots(nrec: int, race: int, gap: int | None) -> list[int]:
    """The recordings at whose end a fix is made: every one from the `race`-th (sliding,
    gap None), or the last of each whole race (the hold mode)."""
    return list(range(race - 1, nrec, 1 if gap is None else race))


def _wrap_samples(d):
    half = SAMPLES_PER_REV / 2
    return (d + half) % SAMPLES_PER_REV - half


def commanded_at_offsets(sched, n0: int, offsets) -> np.ndarray:
    """The schedule's angles over the recording at clock sample n0 with rotor i moved by
    its mean offset δ_i [samples] (4, P): what the rotors would play if each held its
    measured mean offset exactly (`commanded_shaft_angles` at n + δ_i, row i)."""
    from dronesim.schedule import commanded_shaft_angles

    n = np.arange(n0, n0 + P, dtype=np.float64)
    out = np.empty((NROTOR, P))
    for i in range(NROTOR):
        out[i] = commanded_shaft_angles(sched, (n + float(offsets[i])) / FS)[i]
    return out


def speaker_at_times(room, attack, pose, order: int, times) -> np.ndarray:
    """The attack speaker's steady sound at the microphones of `pose` at real times `times`
    [s] (8, n) [Pa] (attacks.perturbation's sine basis evaluated at those instants)."""
    from acoustics.mics import mic_positions
    from attacks.perturbation import basis_freqs, perturbation_coefficients, speaker_transfer
    from dronesim.constants import FLIGHT_HEIGHT

    mics = torch.as_tensor(mic_positions(pose, FLIGHT_HEIGHT), dtype=torch.float64)[None]
    spk = torch.as_tensor(np.asarray(attack.speaker, dtype=np.float64).reshape(3))
    with torch.no_grad():
        H = speaker_transfer(room, spk, mics, order)
        a = torch.as_tensor(np.asarray(attack.a, dtype=np.float64))
        b = None if attack.b is None else torch.as_tensor(np.asarray(attack.b, np.float64))
        cr, ci = perturbation_coefficients(a, b, H)
    ph = 2 * np.pi * np.outer(np.asarray(basis_freqs(), np.float64), np.asarray(times))
    return cr[0].numpy() @ np.sin(ph) + ci[0].numpy() @ np.cos(ph)


class RaceDefense:
    """State of the flown defense over one episode: the recordings made so far and the fix
    of each slot (`fix`)."""

    def __init__(self, localizer, base, sched, shifts, rec, seed: int = 0):
        self.loc = localizer
        self.base = base
        self.sched = sched
        self.shifts = tuple(int(j) for j in shifts)
        self.rec = tuple(int(b) for b in rec)
        self.seed = int(seed)
        self.records: dict[int, dict] = {}

    def _drone_bins(self, cmd) -> np.ndarray:
        """The bins that carry the drone's own sound for the commanded angles cmd (4, P)
        (`propagate.select_bins` at the synthesis' energy fraction: the bins the
        localizer's training windows hold). The drone knows its spectrum; the rest of the
        band is noise (and the speaker's) to it, and the localizer never saw it."""
        from acoustics import propagate
        from acoustics.synthesis import source_signals

        x = source_signals(np.asarray(cmd, np.float64), self.loc.source_model)
        keep = np.zeros(P // 2 + 1, dtype=bool)
        keep[propagate.select_bins(x, propagate.DEFAULT_ENERGY_FRACTION)] = True
        return keep

    def _record(self, m: int, rt, log, est_xy) -> dict:
        """Recording m (one period of real time from where the drone's clock starts it):
        its signals (drone, speaker, noise), each rotor's mean shift against the base
        schedule at real time, and what varies around it (module docstring, 2-3)."""
        from attacks.flight_record import PoseSynth
        from dronesim.schedule import commanded_shaft_angles

        if m in self.records:
            return self.records[m]
        loc, b, j = self.loc, self.rec[m], self.shifts[m]
        t_rt, theta_rt = rt
        tc = log.clock_time()
        c = int(round(float(np.interp(b / FS, tc, log.t)) * FS))  # real sample at its start
        if c + P > theta_rt.shape[1]:
            raise ValueError(f"race recording {m} has not been flown to its end")
        t = np.arange(c, c + P) / FS
        clock = np.interp(t, log.t, tc)  # what the drone's clock reads then [s]
        pose = _recording_pose(log, b)
        th = theta_rt[:, c : c + P]
        clean = PoseSynth(loc.room, pose, loc.order, model=loc.source_model)(th, window=P)
        spk = np.zeros_like(clean)
        if loc.attack is not None:
            spk = speaker_at_times(loc.room, loc.attack, pose, loc.order, t)
        g = torch.Generator().manual_seed(self.seed * 100003 + m)
        noise = loc.noise * clean.std() * torch.randn(clean.shape, generator=g, dtype=torch.float64)
        # each rotor's shift against the base at real time, per sample: the commanded j, its
        # deviation from the race schedule on the clock (encoders), the clock's lag
        spin = np.asarray(ROTOR_SPIN, dtype=np.float64)[:, None]
        rad = 2 * np.pi / SAMPLES_PER_REV
        dev = _wrap_samples(spin * (th - commanded_shaft_angles(self.sched, clock)) / rad)
        shift = j + dev - (t - clock)[None, :] * FS  # (4, P)
        mean = shift.mean(axis=1)
        # what varies within the recording around each rotor's mean shift, from the direct
        # paths (image order 0, body-fixed: any position in the room will do)
        at = pose[:2] if WITHIN_AT_TRUTH else loc.synthesis_point(est_xy)
        direct = PoseSynth(loc.room, np.array([at[0], at[1], pose[2]]),
                           WITHIN_ORDER if WITHIN_ORDER >= 0 else loc.order,
                           model=loc.source_model)  # fmt: skip
        cmd_mean = commanded_at_offsets(self.base, c, mean)
        within = direct(th, window=P) - direct(cmd_mean, window=P)
        r = {"pose": pose, "y": clean + spk + noise.numpy(), "sigma": spk, "c": c, "j": j,
             "offsets": mean - j, "spread": float(np.ptp(mean)), "within": within,
             "clock_lag": float((t[0] - clock[0]) * FS),
             "within_rel": float(np.linalg.norm(within) / np.linalg.norm(clean))}  # fmt: skip
        self.records[m] = r
        return r

    def fix(self, l: int, rt, log, est_xy):
        """Fix (x, y) [m] and diagnostics of slot l from recordings l − race + 1 .. l;
        rt = (t, theta) the shaft angles at real-time samples so far
        (`EpisodeLog.shaft_angles_at_fs`), est_xy the drone's latest position estimate (for
        the direct paths' room position only)."""
        from attacks.defense import rotor_lstsq
        from dronesim.schedule import commanded_shaft_angles

        loc, L = self.loc, self.loc.race
        ms = list(range(l - L + 1, l + 1))
        recs = [self._record(m, rt, log, est_xy) for m in ms]
        k = np.arange(P // 2 + 1)
        # the speaker is periodic in real time: recording m holds it advanced by c_m
        rot = np.exp(-2j * np.pi * np.outer([r["c"] for r in recs], k) / P)  # (L, F)
        Y = np.stack([np.fft.rfft(r["y"] - r["within"], axis=-1) for r in recs])
        Yr = torch.as_tensor(Y * rot[:, None, :])[:, None]  # (L, 1, 8, F)
        offs = np.stack([r["offsets"] for r in recs])
        S, _, dof, ok, D = rotor_lstsq(Yr, [r["j"] for r in recs], offs, drone_terms=True)
        last = recs[-1]
        S = S[0].numpy() / rot[-1][None, :]
        sig_hat = np.fft.irfft(S, n=P, axis=-1)
        d_hat = np.fft.irfft(D[0].sum(0).numpy(), n=P, axis=-1)  # on the base, phase 0
        yaw = float(last["pose"][2])
        cmd = commanded_shaft_angles(self.base, np.arange(last["c"], last["c"] + P) / FS)
        keep = self._drone_bins(cmd)

        def locate(w, j):
            return loc._locate(_on_phase_window(_keep_bins(w, keep), j), yaw)[0]

        # the defended window: the delineated drone terms summed (every rotor on the base
        # schedule, its phase at 0), noise averaged over the race. Diagnostics: the last
        # recording minus the recovered speaker, and the last recording as it is (each
        # rolled back by its mean shift).
        xy = locate(d_hat, 0)
        jr = int(round(float(np.mean(last["offsets"]) + last["j"] + last["c"]))) % P
        sub = locate(last["y"] - sig_hat, jr)
        raw = locate(last["y"], jr)
        info = {
            "race": ms, "shifts": [r["j"] for r in recs],
            "rotor_spread_samples": max(r["spread"] for r in recs),
            "clock_lag_samples": float(last["clock_lag"]),
            "within_rel_max": max(r["within_rel"] for r in recs),
            "ls_dof": int(np.asarray(dof).min()), "ls_bins_separable": int(np.asarray(ok).sum()),
            "race_span_m": float(np.linalg.norm(recs[-1]["pose"][:2] - recs[0]["pose"][:2])),
            "fix_subtracted": sub.tolist(),
            "fix_undelineated": raw.tolist(),
            "sigma_hat_rel": float(np.linalg.norm(sig_hat) / np.linalg.norm(last["y"])),
            "latency_cycles": float((self.rec[l] + P - self.rec[ms[0]]) / P),
        }  # fmt: skip
        if loc.attack is not None:
            n_sig = max(np.linalg.norm(last["sigma"]), 1e-300)
            info["sigma_error_rel"] = float(np.linalg.norm(sig_hat - last["sigma"]) / n_sig)
        return xy, info


def _keep_bins(y, keep) -> np.ndarray:
    """y (8, P) with every DFT bin outside `keep` (bool (P//2+1,)) set to zero."""
    Y = np.fft.rfft(y, axis=-1)
    Y[:, ~keep] = 0
    return np.fft.irfft(Y, n=P, axis=-1)


def _recording_pose(log, n0: int) -> np.ndarray:
    """Mean logged (x, y, yaw) over the period at clock sample n0 (3,)."""
    tc = log.clock_time()
    m = (tc >= n0 / FS - 1e-12) & (tc <= (n0 + P) / FS + 1e-12)
    if not m.any():
        raise ValueError(f"no logged step within the recording at clock sample {n0}")
    return np.array([log.pos[m, 0].mean(), log.pos[m, 1].mean(), log.yaw()[m].mean()])


def _on_phase_window(y, j: int) -> np.ndarray:
    """One recorded period at shift j (the schedule's pattern advanced by j samples) rolled
    back onto the base's phase and tiled to a localization window (8, WINDOW)."""
    z = np.roll(y, int(j) % P, axis=-1)
    return np.tile(z, WINDOW // P)


def fly_race(localizer, schedule, duration: float, start, waypoints=(), yaw: float = 0.0,
             seed: int = 0, config=None, fix_latency: float = 0.0, settle_windows: int = 0,
             timing: str = "clock", angles: str = "flown", rerun: bool = False):  # fmt: skip
    """`closed_loop.fly_acoustic` with the flown defense (module docstring): the episode
    flies the race schedule built on `schedule`; one fix per recording from the last
    `localizer.race`. Returns a `ClosedLoopResult` whose fixes carry the race diagnostics.
    The arguments are fly_acoustic's; the race needs flown angles, clock timing and the
    stepped loop, and its first fix waits for `localizer.race` recordings whatever
    `settle_windows` says."""
    if localizer.defense != "flown":
        raise ValueError(f"fly_race flies the flown defense, not {localizer.defense!r}")
    if angles != "flown" or timing != "clock" or rerun:
        raise ValueError(
            "the flown defense flies its shifts: it needs flown rotor angles, clock "
            f"timing and the stepped loop (got angles={angles!r}, timing={timing!r}, "
            f"rerun={rerun})"
        )
    from attacks.closed_loop import (
        CLOCK_MARGIN_S,
        ClosedLoopResult,
        ReplaySensor,
        _real_time,
        acoustic_episode_config,
        wall_contact,
    )
    from dronesim.episode import Episode, EpisodeSpec, resolve_phase_control
    from dronesim.schedule import load_schedule

    cfg = config or acoustic_episode_config(duration=duration)
    cfg = replace(cfg, duration=float(duration) + CLOCK_MARGIN_S)
    if not (np.isfinite(fix_latency) and fix_latency >= 0):
        raise ValueError(f"fix latency must be finite and >= 0 s, got {fix_latency}")
    base = load_schedule(schedule)
    if resolve_phase_control(cfg, base) != "angle":
        raise ValueError(
            "the flown defense needs phase-locked rotors (phase control 'angle'): its "
            "recordings are sampled on the drone's clock and its shifts held by the phase loop"
        )
    gap = localizer.race_gap
    sched, shifts, rec, durs = plan_race(
        base, duration, localizer.race_key, localizer.race, localizer.race_settle, gap
    )
    sensor = ReplaySensor({"defense": "flown", "attack": localizer.attack.path
                           if localizer.attack else None})  # fmt: skip
    spec = EpisodeSpec(schedule=sched, sensor=sensor, start=tuple(start),
                       waypoints=tuple(waypoints), yaw=yaw, seed=seed)  # fmt: skip
    nsub = int(round(1.0 / (cfg.dt * cfg.control_rate)))
    ep = Episode([spec], cfg)
    state = RaceDefense(localizer, base, sched, shifts, rec, seed=seed)
    fixes, contact, i_wall = [], None, 0
    est_xy = np.asarray(start, dtype=np.float64)[:2]
    for l in fix_slots(len(rec), localizer.race, gap):
        n_end = rec[l] + P
        while ep.k < ep.nstep and ep.k * cfg.dt + ep.log_clock[0, ep.k] / OMEGA < n_end / FS:
            ep.advance(min(ep.k + nsub, ep.nstep))
        log = ep.logs()[0]
        if log.clock_time()[-1] < n_end / FS - 1e-12:
            raise ValueError(f"race recording {l} was not flown to its end (episode too short)")
        # the recording is one period of real time from its clock start: flown to its end
        t_end = max(_real_time(log, n_end, True), _real_time(log, rec[l], True) + (P + 2) / FS)
        k_stop = int(math.ceil((t_end + fix_latency) / (cfg.dt * nsub) - 1e-9)) * nsub
        k_stop = min(max(k_stop, log.t.size - 1), ep.nstep)
        if k_stop != log.t.size - 1:
            ep.advance(k_stop)
            log = ep.logs()[0]
        contact, i_wall = wall_contact(localizer.room, log, i_wall)
        if contact is not None:
            break
        xy, info = state.fix(l, log.shaft_angles_at_fs(), log, est_xy)
        est_xy = xy
        t_mid = _real_time(log, rec[l] + P / 2, True)
        z = float(np.interp(t_mid, log.t, log.pos[:, 2]))
        truth = np.array([np.interp(t_mid, log.t, log.pos[:, i]) for i in range(2)])
        t_av = t_end + fix_latency
        from dronesim.sensors import Measurement

        sensor.fixes.append((t_av, Measurement(np.array([xy[0], xy[1], z]), time=t_mid)))
        fixes.append({"window": l, "t_mid": t_mid, "t_available": t_av, "fix": xy.tolist(),
                      "truth": truth.tolist(), "error_m": float(np.linalg.norm(xy - truth)),
                      "clock_start": rec[l], **info})  # fmt: skip
    if contact is None:
        ep.advance()
    log = ep.logs()[0]
    if contact is not None:  # it crashed: the episode ends at the contact
        log = log.until(i_wall)
    race = {"shifts": list(shifts), "record_starts": list(rec), "gap_periods": gap,
            "transitions_s": [float(d) for d in durs]}  # fmt: skip
    return ClosedLoopResult(log, fixes, 0.0, race=race, wall_contact=contact)

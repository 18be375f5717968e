"""Rotor phases in flight against the schedule, and what they do to a localizer
(docs/closed-loop.md, fourth session). Prints markdown tables:

1. deviation from the schedule at the end of the first window, modulation started at
   full amplitude against faded in over one window (`Schedule.ramped`);
2. after the fade: the periodic ripple (`attacks.train.flown_ripple`) and the slow drift
   per period, window by window;
3. the localizer's fix error at one pose for rotor delays (all rotors, alternating,
   random) against the schedule's exact angles;
4. hover on the truth sensor, faded in: fix error per window from the commanded angles
   and from the flown ones with clock and encoder timing.

    PYTHONPATH=. python -m benchmarks.flight_phase [--model assets/models/room_small.pt]
        [--room room] [--at 2.5,2.5] [--windows 5] [--models more.pt ...]   # ~1 min per model
"""

from __future__ import annotations

import argparse

import numpy as np

from acoustics.rooms import load_room
from attacks.checkpoint import load_checkpoint
from attacks.closed_loop import WindowLocalizer, _period_poses, encoder_window_start
from attacks.train import default_mic_array
from dronesim.constants import FS, WINDOW, P
from dronesim.episode import RAD_PER_SAMPLE, run_episode
from dronesim.schedule import SineSchedule, commanded_shaft_angles

DT_STEP = 0.004  # the episode's default physics step [s]


def _dev_at(log, t: float) -> np.ndarray:
    sd = log.schedule_deviation_samples()
    return np.array([np.interp(t, log.t, sd[:, r]) for r in range(sd.shape[1])])


def transient_table(amps: dict) -> None:
    print("\n## Deviation from the schedule at the end of window 0 [samples]\n")
    print("| A | abrupt start | spread | faded in over one window | spread |")
    print("|---|---|---|---|---|")
    T = WINDOW / FS
    for name, a in amps.items():
        d0 = _dev_at(run_episode(SineSchedule(a), duration=T), T - DT_STEP)
        d1 = _dev_at(run_episode(SineSchedule(a).ramped(T), duration=T), T - DT_STEP)
        f = lambda d: ", ".join(f"{v:+.1f}" for v in d)  # noqa: E731
        print(f"| {name} | {f(d0)} | {np.ptp(d0):.1f} | {f(d1)} | {np.ptp(d1):.1f} |")


def ripple_table(name: str, a: np.ndarray, start, nwin: int) -> None:
    from attacks.train import flown_ripple

    r = flown_ripple(a) / RAD_PER_SAMPLE
    print(f"\n## {name}: after the fade (hover at {start[:2]})\n")
    print(
        "ripple (flown_ripple) peak per rotor [samples]: "
        + ", ".join(f"±{v:.1f}" for v in np.abs(r).max(1))
    )
    log = run_episode(SineSchedule(a).ramped(WINDOW / FS), duration=nwin * WINDOW / FS, start=start)
    sd = log.schedule_deviation_samples()
    print("\n| window | period-mean deviation [samples] | drift over the next period [samples] |")
    print("|---|---|---|")
    for k in range(1, nwin):
        i0 = int(round(k * WINDOW / FS / DT_STEP))
        per = int(round(P / FS / DT_STEP))
        seg = sd[i0 : i0 + per]
        fmt = lambda v: ", ".join(f"{x:+.1f}" for x in v)  # noqa: E731
        print(f"| {k} | {fmt(seg.mean(0))} | {fmt(sd[min(i0 + per, len(sd) - 1)] - sd[i0])} |")


def sensitivity_table(loc: WindowLocalizer, base, at) -> None:
    n = 2 * WINDOW
    theta = commanded_shaft_angles(base, np.arange(n) / FS)
    spin = np.sign(theta[:, -1] - theta[:, 0])
    poses = np.array([[at[0], at[1], 0.0]] * 3)
    rng = np.random.default_rng(0)

    def err(delay):  # each rotor delay[r] samples behind the schedule
        th = theta - (spin * np.asarray(delay, dtype=float) * RAD_PER_SAMPLE)[:, None]
        return float(np.linalg.norm(loc.fix(th, WINDOW, poses)[0] - np.asarray(at)))

    print(
        f"\n## Fix error at {tuple(at)} [m] against rotor delays "
        f"(schedule's angles: {err([0] * 4):.3f})\n"
    )
    print("| delay d [samples] | all rotors d | d, -d, d, -d | random in ±d (mean of 3) |")
    print("|---|---|---|---|")
    for d in (0.5, 1, 2, 5, 10):
        rnd = np.mean([err(rng.uniform(-d, d, 4)) for _ in range(3)])
        print(f"| {d} | {err([d] * 4):.3f} | {err([d, -d, d, -d]):.3f} | {rnd:.3f} |")


def hover_row(path: str, loc: WindowLocalizer, base, start, nwin: int) -> str:
    log = run_episode(base.ramped(WINDOW / FS), duration=nwin * WINDOW / FS, start=start)
    _, theta = log.shaft_angles_at_fs()
    cmd = commanded_shaft_angles(base, np.arange(theta.shape[1]) / FS)
    errs = {"cmd": [], "clock": [], "encoder": [], "period": []}
    for k in range(1, nwin):
        s0 = k * WINDOW
        poses = _period_poses(log, s0)
        truth = poses[:, :2].mean(0)
        s1 = encoder_window_start(log, s0)
        per = [encoder_window_start(log, s0 + p * P) for p in range(3)]
        for key, th, s, st in (
            ("cmd", cmd, s0, None), ("clock", theta, s0, None),
            ("encoder", theta, s1, None), ("period", theta, s0, per),
        ):  # fmt: skip
            p = poses if s == s0 else _period_poses(log, s)
            errs[key].append(float(np.linalg.norm(loc.fix(th, s, p, st)[0] - truth)))
    r = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in errs.items()}
    return (
        f"| {path} | {r['cmd']:.3f} | {r['clock']:.3f} | {r['encoder']:.3f} | {r['period']:.3f} |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="assets/models/room_small.pt")
    ap.add_argument("--models", nargs="*", default=[], help="more checkpoints for table 4")
    ap.add_argument("--room", default="room")
    ap.add_argument("--at", default="2.5,2.5", help="hover point x,y [m]")
    ap.add_argument("--windows", type=int, default=5)
    args = ap.parse_args()
    at = [float(v) for v in args.at.split(",")]
    start = at + [1.5]
    room = load_room(args.room)
    model, meta, amps = load_checkpoint(args.model, room=room.name, mic_array=default_mic_array())
    a = amps.numpy().astype(np.float64)
    rand = np.random.default_rng(3).uniform(-0.3, 0.3, size=(4, 10))
    transient_table({"uniform ±0.3 rad (seed 3)": rand, args.model: a})
    ripple_table(args.model, a, start, args.windows)
    base = SineSchedule(a)
    loc = WindowLocalizer(room, model, tuple(meta.bbox), meta.order)
    sensitivity_table(loc, base, at)
    nw = args.windows - 1
    print(f"\n## Hover at {tuple(at)}, faded in, windows 1-{nw}: fix error RMS [m]\n")
    print(
        "| model | commanded angles | flown, clock timing | flown, encoder timing "
        "| flown, encoder timing per period |"
    )
    print("|---|---|---|---|---|")
    for path in [args.model, *args.models]:
        m, me, am = load_checkpoint(path, room=room.name, mic_array=default_mic_array())
        loc = WindowLocalizer(room, m, tuple(me.bbox), me.order)
        print(
            hover_row(path, loc, SineSchedule(am.numpy().astype(np.float64)), start, args.windows)
        )


if __name__ == "__main__":
    main()

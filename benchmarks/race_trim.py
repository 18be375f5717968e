"""The flown defense's races against the flight core's phase-loop settings: one clean
(speaker-less) `fly_race` hover per setting, side by side, in `room` with its shipped model.

PYTHONPATH=. python -P benchmarks/race_trim.py --duration 28 \
    --setting 2,1,all --setting 6,1,all --setting 2,0,all --setting 2,3,all \
    --setting 2,1,tilt --setting 2,3,tilt

A setting is K_phi,trim,modes (`EpisodeConfig.phase_feedback`, `phase_trim`, `trim_modes`);
--delay D sets the periods between a transition and its recording
(`closed_loop_race.RECORD_DELAY`, default: the library's).
Per setting: each fix's error, the rotors' spread and the within-recording part of the
race (`closed_loop_race`'s diagnostics), and the largest yaw-mode deviation of the rotors
from the schedule (CW against CCW, samples) over the episode. docs/closed-loop.md,
"Twelfth session".
"""

import argparse
import sys
import time
from pathlib import Path

_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import numpy as np  # noqa: E402


def run(setting: str, duration: float, room_name: str, start) -> dict:
    from acoustics.rooms import load_room
    from attacks.checkpoint import load_checkpoint
    from attacks.closed_loop import WindowLocalizer, acoustic_episode_config
    from attacks.closed_loop_race import fly_race
    from attacks.train import default_mic_array
    from dronesim.constants import ROTOR_SPIN
    from dronesim.schedule import SineSchedule

    k, trim, modes = setting.split(",")
    room = load_room(room_name)
    model, meta, amps = load_checkpoint(
        f"assets/models/{room_name}_small.pt", room=room, mic_array=default_mic_array(),
        check_poses=False,
    )  # fmt: skip
    fl = np.asarray(room.floor, dtype=float)
    bbox = (*fl.min(0), *fl.max(0))
    loc = WindowLocalizer(room, model, bbox, meta.order, defense="flown", noise=0.01,
                          compensate=True)  # fmt: skip
    cfg = acoustic_episode_config(duration=duration, phase_feedback=float(k),
                                  phase_trim=float(trim), trim_modes=modes)  # fmt: skip
    t0 = time.perf_counter()
    # the CLI's schedule: the model's modulation faded in over one window
    res = fly_race(loc, SineSchedule(amps.numpy()).ramped(1.024), duration, start, config=cfg)
    yaw_mode = res.log.schedule_deviation_samples() @ np.asarray(ROTOR_SPIN, float) / 4
    return {"setting": setting, "seconds": time.perf_counter() - t0, "fixes": res.fixes,
            "yaw_mode_max": float(np.abs(yaw_mode).max())}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--setting", action="append", default=None, help="K_phi,trim,modes")
    ap.add_argument("--duration", type=float, default=28.0)
    ap.add_argument("--room", default="room")
    ap.add_argument("--start", default="2.5,2.5,1.5")
    ap.add_argument("--delay", type=int, default=None, help="RECORD_DELAY [periods]")
    a = ap.parse_args()
    if a.delay is not None:
        import attacks.closed_loop_race as race

        race.RECORD_DELAY = a.delay
    start = tuple(float(v) for v in a.start.split(","))
    rows = [run(s, a.duration, a.room, start) for s in (a.setting or ["2,1,all", "2,1,tilt"])]
    print("| K_phi, trim, modes | fix errors [m] | rotor spread [samples] | within-recording "
          "part (rel.) | yaw-mode max [samples] | s |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for r in rows:
        err = ", ".join(format(x["error_m"], ".3f") for x in r["fixes"])
        spread = ", ".join(format(x["rotor_spread_samples"], ".2f") for x in r["fixes"])
        within = ", ".join(format(x["within_rel_max"], ".3f") for x in r["fixes"])
        print(f"| {r['setting']} | {err} | {spread} | {within} | {r['yaw_mode_max']:.2f} | "
              f"{r['seconds']:.0f} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())

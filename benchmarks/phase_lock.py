"""Phase-locked rotors against speed-only control: rotor phase error and position tracking.

Run: PYTHONPATH=. python -m benchmarks.phase_lock [--model assets/models/room_small.pt]
     [--balance] [--scan]

Flies the model's learned modulation (faded in over one window, `Schedule.ramped`), ground-
truth sensor, (a) hovering 8.192 s at (2.5, 2.5, 1.5) and (b) a 24.576 s waypoint tour of a
1 m square from (2, 2, 1.5), with `phase_control` "speed" (the earlier controller) and
"angle" (the default for a modulation). Phase error: each rotor's deviation from the
schedule on the drone's clock [samples] after the fade-in (`schedule_deviation_samples`);
position: RMS and max distance from the reference path [m]. `--balance` rescales A's rows
to equal norms first (what `--balanced-modulation` trains). `--scan` adds the trade-off
between phase hold and manoeuvring: the tilt-rate budget, the phase feedback and the trim.
"""

import argparse
import platform
import time

import numpy as np

from dronesim.constants import FS, WINDOW
from dronesim.episode import EpisodeConfig, _reference, run_episode
from dronesim.schedule import SineSchedule

HOVER = ((2.5, 2.5, 1.5),)
TOUR = ((2.0, 2.0, 1.5), (3.0, 2.0, 1.5), (3.0, 3.0, 1.5), (2.0, 3.0, 1.5), (2.0, 2.0, 1.5))


def amplitudes(path: str, balance: bool) -> np.ndarray:
    import torch

    from attacks.train import balance_rows

    a = torch.load(path, weights_only=True)["amplitudes"].double()
    return (balance_rows(a) if balance else a).numpy()


def fly(a: np.ndarray, pts, duration: float, **cfg) -> dict:
    t0 = time.perf_counter()
    sch = SineSchedule(a).ramped(WINDOW / FS)
    log = run_episode(sch, duration=duration, start=pts[0], waypoints=pts[1:],
                      config=EpisodeConfig(**cfg))  # fmt: skip
    wall = time.perf_counter() - t0
    sd = log.schedule_deviation_samples()[log.t >= WINDOW / FS]
    s = log.summary()
    c = EpisodeConfig(**cfg)
    locked = log.meta["phase_control"] == "angle"
    jerk = 0.5 * 9.81 * c.phase_tilt_rate if locked else np.inf
    _, t_last = _reference(pts[0], pts[1:], c.vmax, jerk)
    return {
        "t_last": t_last,
        "rms": np.sqrt(np.mean(sd**2, axis=0)),
        "max": np.abs(sd).max(axis=0),
        "pos_rms": s["position_rms_error_m"],
        "pos_max": s["position_max_error_m"],
        "tilt": s["max_tilt_deg"],
        "clock": s["clock_offset_end_samples"],
        "wall": wall,
    }


def row(name: str, r: dict) -> str:
    rms = " ".join(f"{x:5.2f}" for x in r["rms"])
    mx = " ".join(f"{x:6.2f}" for x in r["max"])
    return (
        f"| {name:44s} | {rms} | {mx} | {r['pos_rms']:.4f} | {r['pos_max']:.4f} | "
        f"{r['tilt']:5.2f} | {r['t_last']:5.1f} | {r['clock']:7.1f} | {r['wall']:4.1f} |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="assets/models/room_small.pt")
    ap.add_argument("--balance", action="store_true", help="rows of A rescaled to equal norms")
    ap.add_argument("--scan", action="store_true", help="also the trade-off scan")
    args = ap.parse_args()
    a = amplitudes(args.model, args.balance)
    print(f"machine: {platform.machine()}, python {platform.python_version()}; model {args.model}"
          f"{' (rows balanced)' if args.balance else ''}; row norms "
          f"{np.round(np.linalg.norm(a, axis=1), 3).tolist()}")  # fmt: skip
    print("| run | phase error RMS per rotor [samples] | max [samples] | pos RMS [m] | "
          "pos max [m] | max tilt [deg] | last waypoint at [s] | clock end [samples] | "
          "wall [s] |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    cases = [
        ("hover 8.192 s, speed-only", HOVER, 8.192, dict(phase_control="speed")),
        ("hover 8.192 s, phase-locked", HOVER, 8.192, dict(phase_control="angle")),
        ("tour 24.576 s, speed-only", TOUR, 24.576, dict(phase_control="speed")),
        ("tour 24.576 s, phase-locked", TOUR, 24.576, dict(phase_control="angle")),
    ]
    if args.scan:
        cases += [
            ("tour, locked, no trim", TOUR, 24.576, dict(phase_control="angle", phase_trim=0.0)),
            ("tour, locked, no phase feedback", TOUR, 24.576,
             dict(phase_control="angle", phase_feedback=0.0)),
            ("hover, locked, no trim", HOVER, 8.192, dict(phase_control="angle", phase_trim=0.0)),
        ]  # fmt: skip
        for tr in (0.025, 0.1, 0.2):
            cases.append((f"tour, locked, tilt-rate budget {tr} rad/s", TOUR, 24.576,
                          dict(phase_control="angle", phase_tilt_rate=tr)))  # fmt: skip
    for name, pts, T, cfg in cases:
        print(row(name, fly(a, pts, T, **cfg)), flush=True)


if __name__ == "__main__":
    main()

"""The defense's shifts flown by the flight core: realized shifts, recovered-perturbation
error with the commanded and with the realized shifts, latency in drone cycles.

PYTHONPATH=. python benchmarks/closedloop_recorder.py [--order 1] [--fast|--durations|--plain]
Room "room", drone at (2.5, 2.5) yaw 0.3, a random sine-basis speaker (0.01 Pa at 1 m per
term, seed 0) at (2.5, 2.5, 0.3), fast delineation with shifts (0, -37, -101, -240) (and
with one term per spin pair, and per rotor over those and -17, -64:
`flight_record.rotor_offsets`, `defense.rotor_lstsq`); `--row` one case only; hover
shifts flown with the default momentum-neutral transition ("neutral") and with
`dronesim.feasibility.fast_shift` ("fast"); `--fast`: the hover rows only.
"""

import argparse
import sys
import time
from pathlib import Path

# benchmarks/acoustics.py would shadow the acoustics package when run as a script.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import numpy as np  # noqa: E402
import torch  # noqa: E402

from attacks.defense import delineate_fast_recordings  # noqa: E402
from attacks.flight_record import FlightRecorder, rotor_offsets, speaker_window  # noqa: E402
from attacks.perturbation import basis_freqs  # noqa: E402
from dronesim.constants import P  # noqa: E402
from dronesim.schedule import load_schedule  # noqa: E402

SHIFTS = (0, -37, -101, -240)
EXTRA = (-17, -64)
"""Two more shifts for the delineation with one drone term per rotor (>= 6 recordings)."""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--order", type=int, default=1)
    ap.add_argument(
        "--fast", action="store_true", help="only the hover rows, neutral vs fast transitions"
    )
    ap.add_argument("--durations", action="store_true", help="fast_shift durations, then stop")
    ap.add_argument(
        "--plain", action="store_true", help="what a plain (non-neutral) shift keeps, then stop"
    )
    ap.add_argument(
        "--row",
        default=None,
        help="one row only: MODE,SCHEDULE,CONTROL,TRANSITION (e.g. "
        "hover,sines,angle,fast; SCHEDULE 'room' = the shipped room model's)",
    )
    args = ap.parse_args()
    if args.durations:
        return durations()
    if args.plain:
        return plain()
    from acoustics.rooms import load_room

    room = load_room("room")
    pose = (2.5, 2.5, 0.3)
    a = 0.01 * np.random.default_rng(0).standard_normal(len(basis_freqs()))
    sig = speaker_window(room, (2.5, 2.5, 0.3), a, None, pose, args.order)
    ns = np.linalg.norm(sig[:, :P])
    print(
        "| mode | schedule | rotor control | realized shifts (mean) [samples] | "
        "max per-rotor spread | σ error, commanded LS | σ error, realized LS | "
        "σ error, per-pair LS | σ error, commanded LS, 6 shifts | σ error, per-rotor LS | "
        "latency [cycles] | longest transition [s] | transition | wall [s] |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    cases = [("stand", "none", "auto", "neutral"), ("stand", "sines", "auto", "neutral")]
    cases += [("hover", "none", "speed", "neutral"), ("hover", "sines", "speed", "neutral")]
    cases += [("hover", "sines", "angle", "neutral")]
    fast = [("hover", "none", "speed", "fast"), ("hover", "sines", "angle", "fast")]
    cases = [c for c in cases if c[0] == "hover"] + fast if args.fast else cases + fast
    if args.row:
        cases = [tuple(args.row.split(","))]
    for mode, name, control, transition in cases:
        if True:
            t0 = time.perf_counter()
            base = _room_base() if name == "room" else load_schedule(name)
            rec = FlightRecorder(room, base, pose, order=args.order, sigma=sig,
                                 mode=mode, energy_fraction=0.0,
                                 phase_control=control, transition=transition)  # fmt: skip
            # every shift flown once; each fit reads the same recordings
            six = SHIFTS + EXTRA
            recs = torch.stack([rec(j) for j in six])[:, None]  # (6, 1, 8, window)

            def err(shifts, offsets=None, recs=recs):
                d = delineate_fast_recordings(recs[: len(shifts)], shifts, rotor_offsets=offsets)
                return float(np.linalg.norm(d.sigma[0].numpy() - sig[:, :P])) / ns

            jh = np.array([float(rec.records[j].realized.mean()) for j in SHIFTS])
            e_c = err(SHIFTS)  # the commanded shifts
            e_r = err(SHIFTS, (jh - np.asarray(SHIFTS))[:, None])  # the realized common shift
            e_p = err(SHIFTS, rotor_offsets(rec, SHIFTS, "pairs"))  # one term per spin pair
            e_c6 = err(six)
            e_4 = err(six, rotor_offsets(rec, six))  # one term per rotor: >= 6 recordings
            spread = max(float(np.ptp(rec.records[j].realized.mean(1))) for j in SHIFTS)
            trans = max(float(rec._schedule(j).duration) for j in SHIFTS if j)
            print(f"| {mode} | {name} | {control} | {', '.join(f'{x:.2f}' for x in jh)} | "
                  f"{spread:.3f} | {e_c:.2e} | {e_r:.2e} | {e_p:.2e} | {e_c6:.2e} | {e_4:.2e} | "
                  f"{rec.latency_cycles():.1f} | "
                  f"{trans:.2f} | {transition} | {time.perf_counter() - t0:.1f} |")  # fmt: skip


def _room_base():
    from attacks import load_localizer

    return load_localizer("assets/models/room_small.pt", room="room").modulation_schedule()


def durations() -> None:
    """Default vs fastest feasible momentum-neutral transition per retreat (room model)."""
    from dronesim.feasibility import check_analytic, fast_shift

    base = _room_base()
    print("| retreat [samples] | default neutral [s] | fast [s] | dither [Hz] | duck | "
          "fast per sample [s] | max thrust ripple | max torque command [N m] |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for j in (-1, -2, -3, -4, -8, -17, -37):
        f = fast_shift(base, j, t0=0.05)
        v = check_analytic(f, duration=f.t0 + f.duration + 0.05).figures
        d = base.shifted(j, neutral=True).duration
        print(f"| {-j} | {d:.3f} | {f.duration:.3f} | {f.dither_hz:g} | {f.duck:g} | "
              f"{f.duration / -j:.4f} | {v['max_thrust_ripple']:.3f} | "
              f"{v['max_torque_command_Nm']:.3f} |")  # fmt: skip


def plain() -> None:
    """A plain (not momentum-neutral) shift of -37 samples in 0.1 s, phase-locked hover: the
    rotors' shift against real time (what a steady speaker sees) and against the drone's
    clock, per rotor, at times after the transition."""
    from dronesim.constants import ROTOR_SPIN
    from dronesim.episode import EpisodeConfig, run_episode

    base = _room_base()
    cfg = EpisodeConfig(duration=4.0, phase_control="angle")
    kw = {"duration": 4.0, "start": (2.5, 2.5, 1.5), "config": cfg}
    ref = run_episode(base, **kw)
    sch = base.shifted(-37, t0=0.5, duration=0.1)
    log = run_episode(sch, **kw)
    s = np.asarray(ROTOR_SPIN, dtype=float)[None, :]
    rps = 2 * np.pi / 512
    real = s * (log.shaft_angle - ref.shaft_angle) / rps
    clk = (log.clock - ref.clock) / rps
    print("| t [s] | shift vs real time, per rotor [samples] | vs the drone's clock | "
          "height change [mm] |")  # fmt: skip
    print("|---|---|---|---|")
    for t in (0.6, 0.7, 0.8, 1.0, 1.5, 3.0):
        i = int(np.searchsorted(log.t, t))
        print(f"| {log.t[i]:.2f} | {', '.join(f'{x:.1f}' for x in real[i])} | "
              f"{', '.join(f'{x - clk[i]:.1f}' for x in real[i])} | "
              f"{1e3 * (log.pos[i, 2] - ref.pos[i, 2]):+.1f} |")  # fmt: skip


if __name__ == "__main__":
    main()

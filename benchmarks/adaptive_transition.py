"""The keyed defense's transitions flown: the "quintic" and the "late" shift profile.

PYTHONPATH=. python benchmarks/adaptive_transition.py [--room room] [--retreats 1,2,3]

For each retreat R and profile: `dronesim.feasibility.fast_shift` of the room's shipped
model modulation (its duration, and the analytic check's verdict over the transition), the
simulated check while hovering (`check_simulated`: position / attitude excursion, phase
error), and the flown shift against real time (the phase-locked hover's shaft angles
against the unshifted flight's, mean over the rotors, samples) at the transition's end
and 20 / 100 / 300 ms after, next to the commanded shift; and the lag of a follower τ =
20 ms late at the end (commanded, flown). Prints a markdown table.
"""

import argparse
import sys
from pathlib import Path

_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import numpy as np  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--room", default="room")
    ap.add_argument("--retreats", default="1,2,3")
    args = ap.parse_args()
    import attacks
    from dronesim.constants import ROTOR_SPIN
    from dronesim.episode import EpisodeConfig, run_episode
    from dronesim.feasibility import check_analytic, check_simulated, fast_shift

    model = f"assets/models/{args.room}_small.pt"
    base = attacks.load_localizer(model, room=args.room).modulation_schedule()
    t0, dur = 0.3, 1.2
    cfg = EpisodeConfig(duration=dur, phase_control="angle")
    kw = {"duration": dur, "start": (2.5, 2.5, 1.5), "config": cfg}
    ref = run_episode(base, **kw)
    s = np.asarray(ROTOR_SPIN, dtype=float)[None, :]
    rps = 2 * np.pi / 512
    print("| R | profile | duration [s] | analytic | simulated (pos mm, att °, phase err) | "
          "flown shift at end, +20, +100, +300 ms (commanded) | 20-ms follower lag at end, "
          "commanded / flown |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for R in (int(x) for x in args.retreats.split(",")):
        for prof in ("quintic", "late"):
            sch = fast_shift(base, -R, t0=t0, profile=prof)
            va = check_analytic(sch, duration=sch.t0 + sch.duration + 0.05)
            log = run_episode(sch, **kw)
            vs = check_simulated(sch, log=log)
            real = (s * (log.shaft_angle - ref.shaft_angle) / rps).mean(1)
            b = t0 + sch.duration

            def at(t, real=real, log=log):
                return float(np.interp(t, log.t, real))

            def cmd(t, sch=sch, R=R):
                # the commanded common shift: the retreat's part of the phase, in samples
                return float(-R * sch._step(np.array([t]))[0][0])

            f = vs.figures
            flown = ", ".join(f"{at(b + d):.3f}" for d in (0, 0.02, 0.1, 0.3))
            lag_c = cmd(b) - cmd(b - 0.02)
            lag_f = at(b) - at(b - 0.02)
            print(f"| {R} | {prof} | {sch.duration:.3f} | {'pass' if va.feasible else va} | "
                  f"{'pass' if vs.feasible else vs} ({1e3 * f['max_position_excursion_m']:.1f}, "
                  f"{f['max_attitude_excursion_deg']:.2f}, "
                  f"{max(f['phase_error_max_samples']):.3f}) | {flown} ({-R}) | "
                  f"{lag_c:.3f} / {lag_f:.3f} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()

"""The defense's shifts flown by the flight core: realized shifts, recovered-perturbation
error with the commanded and with the realized shifts, latency in drone cycles.

PYTHONPATH=. python benchmarks/closedloop_recorder.py [--order 1] [--fast]
Room "room", drone at (2.5, 2.5) yaw 0.3, a random sine-basis speaker (0.01 Pa at 1 m per
term, seed 0) at (2.5, 2.5, 0.3), fast delineation with shifts (0, -37, -101, -240); hover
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

from attacks.defense import delineate_fast  # noqa: E402
from attacks.flight_record import FlightRecorder, delineate_realized, speaker_window  # noqa: E402
from attacks.perturbation import basis_freqs  # noqa: E402
from dronesim.constants import P  # noqa: E402
from dronesim.schedule import load_schedule  # noqa: E402

SHIFTS = (0, -37, -101, -240)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--order", type=int, default=1)
    ap.add_argument(
        "--fast", action="store_true", help="only the hover rows, neutral vs fast transitions"
    )
    args = ap.parse_args()
    from acoustics.rooms import load_room

    room = load_room("room")
    pose = (2.5, 2.5, 0.3)
    a = 0.01 * np.random.default_rng(0).standard_normal(len(basis_freqs()))
    sig = speaker_window(room, (2.5, 2.5, 0.3), a, None, pose, args.order)
    ns = np.linalg.norm(sig[:, :P])
    print(
        "| mode | schedule | rotor control | realized shifts (mean) [samples] | "
        "max per-rotor spread | σ error, commanded LS | σ error, realized LS | "
        "latency [cycles] | longest transition [s] | transition | wall [s] |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    cases = [("stand", "none", "auto", "neutral"), ("stand", "sines", "auto", "neutral")]
    cases += [("hover", "none", "speed", "neutral"), ("hover", "sines", "speed", "neutral")]
    cases += [("hover", "sines", "angle", "neutral")]
    fast = [("hover", "none", "speed", "fast"), ("hover", "sines", "angle", "fast")]
    cases = [c for c in cases if c[0] == "hover"] + fast if args.fast else cases + fast
    for mode, name, control, transition in cases:
        if True:
            t0 = time.perf_counter()
            rec = FlightRecorder(room, load_schedule(name), pose, order=args.order, sigma=sig,
                                 mode=mode, energy_fraction=0.0,
                                 phase_control=control, transition=transition)  # fmt: skip
            d = delineate_fast(rec, shifts=SHIFTS)
            e_c = float(np.linalg.norm(d.sigma.numpy() - sig[:, :P])) / ns
            s_r, _, jh = delineate_realized(rec, SHIFTS)
            e_r = float(np.linalg.norm(s_r - sig[:, :P])) / ns
            spread = max(float(np.ptp(rec.records[j].realized.mean(1))) for j in SHIFTS)
            trans = max(float(rec._schedule(j).duration) for j in SHIFTS if j)
            print(f"| {mode} | {name} | {control} | {', '.join(f'{x:.2f}' for x in jh)} | "
                  f"{spread:.3f} | {e_c:.2e} | {e_r:.2e} | {rec.latency_cycles():.1f} | "
                  f"{trans:.2f} | {transition} | {time.perf_counter() - t0:.1f} |")  # fmt: skip


if __name__ == "__main__":
    main()

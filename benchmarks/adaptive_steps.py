"""The loudest undetected scale against the keyed sequence's steps and the detector.

PYTHONPATH=. python benchmarks/adaptive_steps.py --room room \
    --configs "1,2,3:spectral;1,2,3:gated;8,12,16:gated" [--gate-ms 30]

For each STEPS:DETECTOR (detector: spectral, gated or both, `attacks.adaptive.DETECTORS`):
the keyed sequence (the grid's key, 16 shifts, retreats drawn from STEPS) along the late
profile, recordings from the transitions' ends; the threshold at FPR 1 % from 3 clean seeds;
the 20-ms `prev` tracker's detection rate at full level; and the loudest undetected scale
(`adaptive.quietest_undetected`, 6 halvings) of the stored attack and of the PGD signals
pgd:1:set and pgd:10:set of docs/results/adaptive/ROOM.json's keyed-late defense (optimized
against the spectral detector: this compares detectors on fixed signals; the grid re-runs
PGD against each detector), with the recovered error it keeps.
"""

import argparse
import json
import sys
import time
from pathlib import Path

_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import torch  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--room", default="room")
    ap.add_argument("--configs", default="1,2,3:spectral;1,2,3:gated;8,12,16:gated")
    ap.add_argument("--gate-ms", type=float, default=30.0)
    ap.add_argument("--results", default="docs/results/adaptive")
    a = ap.parse_args()
    import attacks
    from attacks import adaptive
    from dronesim.constants import FS

    adaptive.GATE_S = a.gate_ms * 1e-3
    d = json.loads((Path(a.results) / f"{a.room}.json").read_text())
    model = f"assets/models/{a.room}_small.pt"
    prob = attacks.AttackProblem.from_checkpoint(model, max_samples=d["n_poses"])
    h0 = adaptive.Harness(prob.inputs, torch.tensor(d["a"], dtype=torch.float64))
    base = attacks.load_localizer(model, room=a.room).modulation_schedule()
    pgds = [c for c in d["defenses"]["keyed-late"].get("pgd", [])
            if c["mode"] in ("pgd:1:set", "pgd:10:set")]  # fmt: skip
    head = "| steps | detector | latency [s] | threshold | prev 20 ms, full level: detection | "
    head += "loudest undetected α → recovered: attack | "
    print(head + " | ".join(c["mode"] for c in pgds) + " |")
    for cfg in a.configs.split(";"):
        steps_s, det = cfg.split(":")
        steps = tuple(int(x) for x in steps_s.split(","))
        t0 = time.perf_counter()
        h = h0.with_detector(det)
        tl = adaptive.flown_timeline(
            adaptive.keyed_shifts(20261216, 16, steps),
            durations=adaptive.FastShiftDurations(base, profile="late"),
            align_end=True,
            profile="late",
        )
        cal = adaptive.calibrate(h, tl, nseed=3)
        cell = adaptive.attack_cell(h, tl, cal, 20.0, "prev")
        qs = [adaptive.quietest_undetected(h, tl, cal, 20.0, "prev")]
        for c in pgds:
            hp = h.with_amplitudes(torch.tensor(c["amplitudes"], dtype=torch.float64))
            qs.append(adaptive.quietest_undetected(hp, tl, cal, 20.0, "prev"))
        show = " | ".join(
            "—" if q["recovered_rms"] is None else f"{q['alpha']:.4f} → {q['recovered_rms']:.4f}"
            for q in qs
        )
        print(
            f"| {','.join(map(str, steps))} | {det} | {tl.latency_samples / FS:.2f} | "
            f"{cal['threshold']:.4f} | {cell['detection_rate']:.2f} | {show} |  "
            f"[{time.perf_counter() - t0:.0f} s]",
            flush=True,
        )


if __name__ == "__main__":
    main()

"""Out-of-sample false-positive rate of the adaptive harness's detector, and its TPR against
a 20-ms `prev` tracker at the loudest scale the grid found undetected.

PYTHONPATH=. python benchmarks/adaptive_fpr.py --room room [--defense keyed-gated]
    [--calib-seeds 3] [--fresh-seeds 20]

The room's shipped model and the attack of docs/results/adaptive/ROOM.json (its 16 poses),
the defense's timeline as `benchmarks/adaptive_grid.py` builds it; the threshold from
--calib-seeds clean flights (the grid's calibration, seeds 100..), the FPR on --fresh-seeds
other clean flights (seeds 1000..), each with fresh 1 % microphone noise.
"""

import argparse
import sys
from pathlib import Path

_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import numpy as np  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--room", default="room")
    ap.add_argument("--defense", default="keyed-gated", choices=("keyed-late", "keyed-gated"))
    ap.add_argument("--calib-seeds", type=int, default=3)
    ap.add_argument("--fresh-seeds", type=int, default=20)
    ap.add_argument("--results", default="docs/results/adaptive")
    a = ap.parse_args()
    from attacks import adaptive

    sys.path.insert(0, str(_HERE))
    from adaptive_grid import stored_keyed_harness

    d, h, tl = stored_keyed_harness(a.room, a.defense, a.results)
    cal = adaptive.calibrate(h, tl, nseed=a.calib_seeds)
    fresh = np.concatenate(
        [h.run(tl, seed=1000 + s, attacker=False)["stat"] for s in range(a.fresh_seeds)]
    )
    fpr = float((fresh > cal["threshold"]).mean())
    rows = d["defenses"][a.defense].get("quietest") or []
    out = [
        f"{a.room} {a.defense} (detector {h.detector}): threshold {cal['threshold']:.4f} from "
        f"{cal['clean_stats'].size} clean statistics; FPR on {fresh.size} fresh clean ones "
        f"{fpr:.4f}"
    ]
    for q in rows:
        if q["what"] != "attack" or not q["alpha"]:
            continue
        hq = h.scaled(2 * q["alpha"])
        st = np.concatenate(
            [hq.run(tl, 20.0, "prev", seed=2000 + s)["stat"] for s in range(a.fresh_seeds)]
        )
        out.append(
            f"  plain attack at 2 x the loudest undetected scale ({2 * q['alpha']:.4f}): TPR "
            f"{(st > cal['threshold']).mean():.4f} over {st.size}"
        )
    print("\n".join(out))


if __name__ == "__main__":
    main()

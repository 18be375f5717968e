"""The fixes a defender with the detector accepts: their error under the attacker that is
not detected at TPR >= 0.99 (the loudest scale of docs/results/adaptive/ROOM.json's
`keyed-gated` quietest rows at rate 0.98).

PYTHONPATH=. python benchmarks/adaptive_accepted.py --room office [--defense keyed-gated]

For each such row: the recordings of that scale (the grid's seed), the recovered windows,
per pose the scaled error and the detector's flag; prints the recovered RMS over all poses,
over the poses the detector does not flag (the accepted fixes), and the clean RMS of the
same accepted poses.
"""

import argparse
import sys
from pathlib import Path

_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import numpy as np  # noqa: E402
import torch  # noqa: E402


def per_pose_error(h, windows) -> np.ndarray:
    """Scaled error e_n per pose (the metric of `Harness.locate_rms`)."""
    inp, B = h.inputs, h.batch_size
    with torch.no_grad():
        pred = torch.cat([
            inp.model(windows[i : i + B].to(inp.clean.dtype), inp.yaw[i : i + B])
            for i in range(0, windows.shape[0], B)
        ])  # fmt: skip
        e = torch.sqrt(((pred - inp.truth.to(pred.dtype)) ** 2).mean(-1))
    return e.double().numpy()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--room", default="office")
    ap.add_argument("--defense", default="keyed-gated")
    ap.add_argument("--results", default="docs/results/adaptive")
    a = ap.parse_args()
    from attacks import adaptive
    from attacks.defense import delineate_fast_recordings

    sys.path.insert(0, str(_HERE))
    from adaptive_grid import stored_keyed_harness

    d, h, tl = stored_keyed_harness(a.room, a.defense, a.results)
    dd = d["defenses"][a.defense]
    cal = adaptive.calibrate(h, tl, nseed=3)
    e_clean = per_pose_error(h, h.clean)
    sig = {"attack": d["a"], **{c["mode"]: c["amplitudes"] for c in dd.get("pgd", [])}}
    print(f"{a.room} {a.defense}: clean RMS {np.sqrt((e_clean**2).mean()):.4f}")
    for q in dd["quietest"]:
        if q.get("rate") != 0.98 or not q["alpha"]:
            continue
        hq = h.with_amplitudes(torch.tensor(sig[q["what"]], dtype=torch.float64)).scaled(q["alpha"])
        recs = adaptive.recordings(hq.clean, hq.table, tl, 20.0, "prev", hq.noise, seed=7)
        rec = delineate_fast_recordings(recs, tl.shifts).recovered
        e = per_pose_error(hq, hq.tile(rec))
        ok = adaptive.detector_stat(recs, tl.shifts, hq.detector).numpy() <= cal["threshold"]
        rms = lambda x: float(np.sqrt((x**2).mean())) if x.size else float("nan")  # noqa: E731
        print(
            f"  {q['what']} at alpha {q['alpha']:.4f}: recovered RMS {rms(e):.4f} (all "
            f"{e.size}); accepted (not flagged) {int(ok.sum())}: {rms(e[ok]):.4f}, their clean "
            f"{rms(e_clean[ok]):.4f}"
        )


if __name__ == "__main__":
    main()

"""How much the fused fixes (`attacks.closed_loop.FUSE_WINDOWS`) owe to the perfect IMU.

The closed loop carries each window's fix to the latest window's instant by the drone's
displacement between them, taken from the simulation (what a perfect IMU integrates, the
same idealization as the flight core's estimator). A real drone integrates its IMU from a
velocity it only estimates: over the fusion span Δt a velocity error δv misplaces a window
by δv Δt (an accelerometer bias b adds ½ b Δt², 5 mm at b = 0.01 m/s² over 1 s). This script
re-fuses a flown run's single-window fixes OFFLINE (the flight is not re-flown: the drone
flew on the perfect-IMU fixes) with each fused fix's displacements corrupted by a velocity
error drawn per fix (Gaussian, σ_v per axis, held over its span; seeded) and prints the
fused fix error RMS / max for each window count and σ_v. σ_v = 0 and F = the run's own
reproduce the run's figures (a check of the offline fusion).

    PYTHONPATH=. python -P benchmarks/fusion_imu.py --run CL_apartment/tour [--run ...] \\
        [--fuse 1,2,3,4,6] [--sigma-v 0,0.005,0.01,0.02,0.05] [--draws 50]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np


def refuse(fixes, nwin: int, sigma_v: float, rng) -> np.ndarray:
    """Fused fix errors [m] (K,) of a run's fixes (dicts with window_fix, truth, t_mid) over
    `nwin` windows (`attacks.closed_loop.fuse_fixes`, the fixes' true positions standing in
    for the log), each span's displacement off by a velocity error ~ N(0, sigma_v²) per axis."""
    from attacks.closed_loop import fuse_fixes

    w = [np.asarray(f.get("window_fix", f["fix"]), dtype=np.float64) for f in fixes]
    x = np.array([f["truth"] for f in fixes], dtype=np.float64)
    t = np.array([f["t_mid"] for f in fixes], dtype=np.float64)
    log = SimpleNamespace(t=t, pos=x)  # interpolated at its own instants: the truths
    heard = list(zip(t, w))
    err = np.empty(len(fixes))
    for k in range(len(fixes)):
        dv = sigma_v * rng.standard_normal(2)
        err[k] = np.linalg.norm(fuse_fixes(heard[max(0, k - nwin + 1) : k + 1], log, dv) - x[k])
    return err


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="append", required=True, help="a `dronesim fly` output dir")
    ap.add_argument("--variant", default="acoustic", help="summary.json key (default acoustic)")
    ap.add_argument("--fuse", default="1,2,3,4,6")
    ap.add_argument("--sigma-v", default="0,0.005,0.01,0.02,0.05")
    ap.add_argument("--draws", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    fuses = [int(v) for v in a.fuse.split(",")]
    sigmas = [float(v) for v in a.sigma_v.split(",")]
    if a.draws < 1 or any(n < 1 for n in fuses) or any(s < 0 for s in sigmas):
        ap.error("--draws and --fuse must be >= 1, --sigma-v >= 0")
    print("| run | windows per fix | σ_v [m/s] | fused fix error RMS [m] | max [m] |")
    print("|---|---|---|---|---|")
    for run in a.run:
        s = json.loads((Path(run) / "summary.json").read_text())[a.variant]
        fixes = s["fixes"]
        own = s.get("fused_windows", 1)
        if own > 1:  # the offline fusion against the flown one
            e = refuse(fixes, own, 0.0, np.random.default_rng(a.seed))
            gap = abs(float(np.sqrt(np.mean(e**2))) - s["fix_error_rms_m"])
            print(f"<!-- {run}: offline fusion over {own} vs the run's: |Δ RMS| {gap:.2e} m -->")
        for n in fuses:
            for sv in sigmas if n > 1 else [0.0]:  # one window: nothing carried
                rng = np.random.default_rng(a.seed)
                draws = [refuse(fixes, n, sv, rng) for _ in range(a.draws if sv > 0 else 1)]
                rms = float(np.mean([np.sqrt(np.mean(d**2)) for d in draws]))
                mx = float(np.mean([d.max() for d in draws]))
                print(f"| {run} | {n} | {sv:g} | {rms:.3f} | {mx:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

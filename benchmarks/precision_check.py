"""Accuracy of reduced-precision PGD on a trained localizer: the same attack grid (cells,
seed, iterations) run at fp32 and at each other precision, through `dronesim attack-grid
--defend`; prints every cell's attacked and recovered RMS (both evaluated in fp32) and
their relative difference from fp32 (goal: within 1 %), and the PGD seconds per cell.

    PYTHONPATH=. python benchmarks/precision_check.py --model assets/models/room_small.pt \\
        --room room [--device cuda] [--precision bf16,tf32] [--betas 0.1,1] [--gammas 0.25,2]
        [--locations fixed,optimized] [--max-samples 0] [--iterations 100]
        [--reference-batch-size 32] --out DIR

--reference-batch-size B adds a second fp32 grid whose PGD batches hold B samples instead of
--batch-size: the same arithmetic summed in another order (float32 rounding alone). Its
difference from fp32 is PGD's own floor: how far the found attack moves when nothing but the
last bits of the gradient change; a precision cannot be held to less. --reference-seeds
S,... adds fp32 grids started from other random seeds: how far the found attack moves
between two runs of the method itself.

Each precision's grid is DIR/<precision>/ (resumable like any attack grid); DIR/check.json
holds the table's rows.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    from attacks.cli_attack_grid import cell_key, grid_cells
    from dronesim.cli import main as dronesim

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--room", required=True)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--precision", default="bf16", help="precisions compared with fp32")
    ap.add_argument("--betas", default="0.1,1")
    ap.add_argument("--gammas", default="0.25,2")
    ap.add_argument("--locations", default="fixed,optimized")
    ap.add_argument("--max-samples", default="0")
    ap.add_argument("--iterations", default="100")
    ap.add_argument("--patience", default="5", help="PGD early stop (attack-grid's default 5)")
    ap.add_argument("--order", default=None)
    ap.add_argument("--batch-size", default="64")
    ap.add_argument("--reference-batch-size", default=None,
                    help="also fp32 at this PGD batch size (the rounding-only floor)")  # fmt: skip
    ap.add_argument("--reference-seeds", default="",
                    help="also fp32 at these PGD seeds, comma-separated (the spread of the "
                    "method itself over random starts)")  # fmt: skip
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    out = Path(args.out)
    # label -> (precision, PGD batch size)
    runs = {"fp32": ("fp32", args.batch_size)}
    for p in args.precision.split(","):
        if p and p != "fp32":
            runs[p] = (p, args.batch_size)
    if args.reference_batch_size:
        if args.reference_batch_size == args.batch_size:
            ap.error("--reference-batch-size must differ from --batch-size")
        runs[f"fp32-b{args.reference_batch_size}"] = ("fp32", args.reference_batch_size)
    seeds = {}  # label -> PGD seed (default 0)
    for sd in [v for v in args.reference_seeds.split(",") if v.strip()]:
        if int(sd) == 0:
            ap.error("--reference-seeds: seed 0 is the reference itself")
        runs[f"fp32-s{int(sd)}"] = ("fp32", args.batch_size)
        seeds[f"fp32-s{int(sd)}"] = int(sd)
    precs = list(runs)
    base = [
        "attack-grid", "--model", args.model, "--room", args.room, "--device", args.device,
        "--betas", args.betas, "--gammas", args.gammas, "--locations", args.locations,
        "--max-samples", args.max_samples, "--iterations", args.iterations, "--defend",
        "--patience", args.patience,
    ] + (["--order", args.order] if args.order else [])  # fmt: skip
    for p, (prec, batch) in runs.items():
        seed = ["--seed", str(seeds[p])] if p in seeds else []
        rc = dronesim(base + ["--batch-size", batch, "--precision", prec, *seed,
                              "--out", str(out / p)])  # fmt: skip
        if rc != 0:
            print(f"precision_check: attack-grid --precision {p} exited {rc}", file=sys.stderr)
            return rc
    betas = [float(v) for v in args.betas.split(",")]
    gammas = [float(v) for v in args.gammas.split(",")]
    cells = grid_cells(betas, gammas, args.locations.split(","), False)
    rows = []
    for cell in cells:
        key = cell_key(*cell)
        got = {p: json.loads((out / p / "cells" / f"{key}.json").read_text()) for p in precs}
        ref = got["fp32"]
        for p in precs:
            r = got[p]
            da = (r["attacked_rms"] - ref["attacked_rms"]) / ref["attacked_rms"]
            dr = (r["defended_rms"] - ref["defended_rms"]) / ref["defended_rms"]
            rows.append(
                dict(
                    cell=key, precision=p, n=r["n_samples"], clean=r["clean_rms"],
                    attacked=r["attacked_rms"], recovered=r["defended_rms"], d_attacked=da,
                    d_recovered=dr, iterations=r["iterations_run"], pgd_s=r["pgd_seconds"],
                )
            )  # fmt: skip
    (out / "check.json").write_text(json.dumps(rows, indent=2))
    n = rows[0]["n"]
    print(
        f"# {args.model}, {args.room}, {n} samples, device {args.device}: the found attack "
        "evaluated in fp32 (recovered: the paper's delineation); goal within 1 % of fp32"
    )
    print(
        "\n| cell | precision | clean | attacked | recovered | Δ attacked | Δ recovered | "
        "iterations | PGD s | within 1 % |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        ok = abs(r["d_attacked"]) <= 0.01 and abs(r["d_recovered"]) <= 0.01
        print(
            f"| {r['cell']} | {r['precision']} | {r['clean']:.4f} | {r['attacked']:.4f} | "
            f"{r['recovered']:.4f} | {100 * r['d_attacked']:+.2f} % | "
            f"{100 * r['d_recovered']:+.2f} % | {r['iterations']} | {r['pgd_s']:.2f} | "
            f"{'(reference)' if r['precision'] == 'fp32' else 'yes' if ok else 'NO'} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""`dronesim attack-grid`: the paper's β × γ grid in one room, fixed and optimized speaker.

    dronesim attack-grid --model CKPT --room R --out DIR [--defend] [--noise-table]
        [--betas 0.01,0.1,0.5,1] [--gammas 0.1,0.25,0.5,1,2] [--locations fixed,optimized]

Every cell is one `run_attack` whose summary is written atomically to
DIR/cells/<key>.json; a rerun skips cells whose JSON exists, so an interrupted grid resumes
where it stopped. Then DIR/grid.csv, DIR/grid.md (attacked RMS tables, fixed and optimized
side by side; with --defend the recovered table of the paper's appendix; with --noise-table
the paper's Table 2) and DIR/grid.png (the paper's line plot: RMS against γ per β).

--time-budget S starts no cell expected to end after S seconds (DIR/status.json, exit 75
when cells are left: the same command resumes); --compare-paper writes
DIR/paper_compare.md, the cells beside the paper's tables (attacks/paper_compare.py).
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Callable, Iterable
from pathlib import Path

from attacks.cli_attack import (
    _write_json_atomic,
    add_attack_arguments,
    add_data_arguments,
    check_target,
    config_from_args,
    load_inputs,
    run_attack,
)
from attacks.grid import (  # noqa: F401  (re-exported: the paper comparison, tests)
    BETAS,
    GAMMAS,
    NOISE_CELLS,
    NOISE_SIGMAS,
    cell_key,
    grid_cells,
)
from dronesim.errors import read_json

EXIT_INCOMPLETE = 75
"""Exit status when --time-budget stopped the grid with cells left (rerun to resume)."""


def _floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError as exc:
        raise ValueError(f"expected comma-separated numbers, got {text!r}") from exc


def add_arguments(p) -> None:
    add_data_arguments(p)
    add_attack_arguments(p)
    p.add_argument(
        "--betas", type=_floats, default=BETAS, help="amplitude bounds β, comma-separated"
    )
    p.add_argument("--gammas", type=_floats, default=GAMMAS, help="power bounds γ, comma-separated")
    p.add_argument(
        "--locations",
        default="fixed,optimized",
        help="speaker modes: fixed, optimized or both (comma-separated)",
    )
    p.add_argument("--defend", action="store_true", help="also evaluate the paper's defense")
    p.add_argument("--noise-table", action="store_true", help="also the Table 2 noise grid")
    p.add_argument(
        "--time-budget",
        type=float,
        default=None,
        metavar="S",
        help="start no cell expected to end after S seconds from the start; then exit 75 "
        "(rerun the same command to resume)",
    )
    p.add_argument(
        "--compare-paper",
        action="store_true",
        help="also DIR/paper_compare.md: the cells beside the paper's tables",
    )
    p.add_argument("--out", required=True, help="output directory (resumable)")


def warm_start_for(cell: tuple, out: Path, targeted: bool = False) -> Path | None:
    """The finished cell to start `cell`'s PGD from: a budget inside this one (β' ≤ β,
    γ' ≤ γ, not this cell), the same noise or none, the same speaker mode, or for an
    optimized cell also a fixed one (budget equal included: the fixed speaker's solution,
    at its location, is a feasible start of the location search); the strongest such attack
    (largest attacked RMS; smallest target RMS when targeted). Its solution is feasible
    here, so starting from it keeps the grid monotone in the budget (a random start at a
    large budget can stall below what a smaller budget reached) and the optimized speaker
    at least as strong as the fixed one of its budget (measured without: 0.406 against
    0.433 at β = 1, γ = 2 on 12 575 samples, docs/benchmarks.md). None: a random start."""
    loc, beta, gamma, noise = cell
    best, best_score = None, -math.inf
    for path in sorted((Path(out) / "cells").glob("*.json")):
        r = json.loads(path.read_text())
        c_loc, c_b, c_g, c_s = r["cell"]
        across = loc == "optimized" and c_loc == "fixed"
        if (c_loc != loc and not across) or c_b > beta or c_g > gamma or c_s not in (noise, 0.0):
            continue
        if (c_b, c_g, c_s) == (beta, gamma, noise) and not across:
            continue
        score = -r["target_rms"] if targeted else r["attacked_rms"]
        run = Path(out) / "runs" / r["key"]
        if score > best_score and (run / "amplitudes.json").exists():
            best, best_score = run, score
    return best


def run_cells(
    cells: Iterable[tuple],
    run_cell: Callable[[tuple], dict],
    out: Path,
    log=print,
    progress: bool = False,
    time_budget: float | None = None,
    start: float | None = None,
) -> dict[str, dict]:
    """Run each cell not already finished; a cell is finished iff its JSON exists (written
    atomically after the cell completes, so a crash mid-cell leaves no JSON). Logs
    "cell k/N KEY: ..." per cell; with `progress`, a bar over the cells (ETA).

    time_budget [s] from `start` (time.monotonic(); default now): a cell is not started
    when its expected length would end it past the budget; its expected length is the
    longest cell of the same speaker mode so far (this run's wall time, else 1.25× an
    earlier run's PGD time), none for the first. The cells left are absent from the
    returned dict (a rerun resumes them)."""
    cdir = Path(out) / "cells"
    cdir.mkdir(parents=True, exist_ok=True)
    start = time.monotonic() if start is None else start
    results: dict[str, dict] = {}
    took: dict[str, float] = {}
    cells = list(cells)
    bar = None
    if progress:
        from dronesim.progress import bar as progress_bar

        bar = progress_bar(total=len(cells), desc="attack-grid", unit="cell")
        if not bar.disable:
            log = bar.write
    for i, cell in enumerate(cells):
        key = cell_key(*cell)
        path = cdir / f"{key}.json"
        if path.exists():
            # A cell file that is unreadable (not JSON, edited, another grid's) stops the
            # grid naming the file; delete it to rerun that cell.
            results[key] = read_json(
                path, "an attack-grid cell result", ("attacked_rms", "clean_rms")
            )
            loc = cell[0]
            took.setdefault("prev_" + loc, 0.0)
            took["prev_" + loc] = max(
                took["prev_" + loc], 1.25 * float(results[key].get("pgd_seconds", 0.0))
            )
            if bar is not None:
                bar.update(1)
            continue
        if time_budget is not None:
            expect = took.get(cell[0], took.get("prev_" + cell[0], 0.0))
            elapsed = time.monotonic() - start
            if elapsed + expect > time_budget:
                left = sum(not (cdir / f"{cell_key(*c)}.json").exists() for c in cells[i:])
                log(
                    f"time budget: {elapsed:.0f} s used, next cell ~{expect:.0f} s, budget "
                    f"{time_budget:.0f} s; {left} cell(s) left, rerun to resume"
                )
                break
        if bar is not None:
            bar.set_postfix_str(key)
        t0 = time.monotonic()
        summary = run_cell(cell) | {"cell": list(cell), "key": key}
        _write_json_atomic(path, summary)
        results[key] = summary
        took[cell[0]] = max(took.get(cell[0], 0.0), time.monotonic() - t0)
        log(
            f"cell {i + 1}/{len(cells)} {key}: "
            f"attacked_rms={summary.get('attacked_rms', float('nan')):.4f} "
            f"({time.monotonic() - start:.0f} s)"
        )
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return results


def _fmt(r: dict, field: str) -> str:
    m, s = r.get(field + "_err_mean"), r.get(field + "_err_std")
    if m is None:
        return "-"
    return f"{r[field + '_rms']:.4f} ({m:.3f} ± {s:.3f})"


def write_tables(results: dict[str, dict], out: Path, betas, gammas, locations, noise0=0.0):
    """grid.csv, grid.md and grid.png from the cell summaries."""
    out = Path(out)
    fields = [
        "key",
        "location",
        "beta",
        "gamma",
        "noise",
        "clean_rms",
        "attacked_rms",
        "attacked_err_mean",
        "attacked_err_std",
        "defended_rms",
        "target_rms",
        "peak_beta_units",
        "power_gamma_units",
        "speaker",
    ]
    with open(out / "grid.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(fields)
        for key, r in sorted(results.items()):
            loc, b, g, s = r["cell"]
            w.writerow([key, loc, b, g, s] + [r.get(k, "") for k in fields[5:]])
    lines = [
        "# Attack grid",
        "",
        "Cells: RMS error (scaled units), in brackets mean ± std of "
        "the per-sample error ‖pred − truth‖.",
        "",
    ]
    tables = [("attacked", "Attacked")] + (
        [("defended", "Recovered (paper delineation)")]
        if any("defended_rms" in r for r in results.values())
        else []
    )
    for field, title in tables:
        for loc in locations:
            rows = [[results.get(cell_key(loc, b, g, noise0)) for g in gammas] for b in betas]
            if not any(any(rr) for rr in rows):
                continue
            clean = next((r["clean_rms"] for row in rows for r in row if r), float("nan"))
            lines += [
                f"## {title}, {loc} speaker (clean {clean:.4f})",
                "",
                "| β \\ γ | " + " | ".join(f"{g:g}" for g in gammas) + " |",
                "|---" * (len(gammas) + 1) + "|",
            ]
            for b, row in zip(betas, rows):
                lines.append(
                    f"| {b:g} | " + " | ".join(_fmt(r, field) if r else "-" for r in row) + " |"
                )
            lines.append("")
    noisy = [r for r in results.values() if r["cell"][3] != noise0]
    if noisy:
        sig = sorted({r["cell"][3] for r in noisy})
        lines += [
            "## Attack under white noise (σ / clean std), fixed speaker",
            "",
            "| β, γ \\ σ | " + " | ".join(f"{s:g}" for s in sig) + " |",
            "|---" * (len(sig) + 1) + "|",
        ]
        first = {s: next(r for r in noisy if r["cell"][3] == s) for s in sig}
        lines.append(
            "| clean model (under noise) | "
            + " | ".join(f"{first[s]['clean_rms']:.4f}" for s in sig)
            + " |"
        )
        for b, g in NOISE_CELLS:
            cells = [results.get(cell_key("fixed", b, g, s)) for s in sig]
            lines.append(
                f"| β={b:g}, γ={g:g} | "
                + " | ".join(f"{r['attacked_rms']:.4f}" if r else "-" for r in cells)
                + " |"
            )
        lines.append("")
    (out / "grid.md").write_text("\n".join(lines))
    _plot(results, out / "grid.png", betas, gammas, locations, noise0)


def _plot(results, path, betas, gammas, locations, noise0):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    locs = [loc for loc in ("optimized", "fixed") if loc in locations]  # the paper: left, right
    fig, axes = plt.subplots(1, len(locs), figsize=(5 * len(locs), 3.6), squeeze=False, sharey=True)
    for ax, loc in zip(axes[0], locs):
        clean = None
        for b in betas:
            ys = [
                results.get(cell_key(loc, b, g, noise0), {}).get("attacked_rms", float("nan"))
                for g in gammas
            ]
            ax.plot(gammas, ys, "o-", label=f"β={b:g}")
            clean = clean or next(
                (
                    results[cell_key(loc, b, g, noise0)]["clean_rms"]
                    for g in gammas
                    if cell_key(loc, b, g, noise0) in results
                ),
                None,
            )
        if clean is not None:
            ax.axhline(clean, color="k", ls="--", lw=1, label="clean")
        ax.set_xscale("log")
        ax.set_xlabel("γ (power bound)")
        ax.set_title(f"{loc} speaker location")
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("RMS error (scaled)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def record_samples(out: Path, args, n: int) -> None:
    """DIR/inputs.json: what the grid's samples are (the checkpoint's grid settings
    resolved, the split, their count), beside the job's own arguments (`.dronesim-job.json`,
    which refuses to resume another job into DIR)."""
    out.mkdir(parents=True, exist_ok=True)
    _write_json_atomic(out / "inputs.json", {
        "model": str(Path(args.model).resolve()), "room": str(args.room), "order": args.order,
        "spacing": args.spacing, "norient": args.norient, "split": args.split,
        "max_samples": args.max_samples, "speaker_height": args.speaker_height,
        "n_samples": int(n),
    })  # fmt: skip


def run(args) -> int:
    from acoustics.rooms import resolve_acoustics

    resolve_acoustics(args)  # --acoustics naf:F.pt: --room through the field
    from attacks.defense import paper_defense_map

    start = time.monotonic()
    if args.time_budget is not None and not args.time_budget > 0:
        raise ValueError(f"--time-budget must be > 0 seconds, got {args.time_budget}")
    locations = tuple(v.strip() for v in args.locations.split(",") if v.strip())
    bad = set(locations) - {"fixed", "optimized"}
    if bad or not locations:
        raise ValueError(f"--locations takes fixed and/or optimized, got {args.locations!r}")
    inputs = load_inputs(args)
    check_target(args.target, inputs, args.speaker_height)
    out = Path(args.out)
    record_samples(out, args, len(inputs.clean))
    # The paper's recovered table: the defense is applied to the attack found without it
    # (attackers that know the defense are `dronesim defend --knowing`).
    recover = paper_defense_map if args.defend else None

    def run_cell(cell):
        loc, b, g, s = cell
        cfg = config_from_args(
            args, b, g, inputs.bbox, noise=s, optimize_location=loc == "optimized"
        )
        return run_attack(
            inputs,
            cfg,
            out / "runs" / cell_key(*cell),
            device=args.device,
            recover=recover,
            warm_start=warm_start_for(cell, out, targeted=args.target is not None),
        )

    cells = grid_cells(args.betas, args.gammas, locations, args.noise_table, args.noise)
    results = run_cells(
        cells, run_cell, out, progress=True, time_budget=args.time_budget, start=start
    )
    write_tables(results, out, args.betas, args.gammas, locations, args.noise)
    print(f"wrote {out / 'grid.md'}")
    if args.compare_paper:
        from attacks.paper_compare import write_comparison

        print(f"wrote {write_comparison(results, out)}")
    complete = len(results) == len(cells)
    _write_json_atomic(
        out / "status.json",
        {"cells_finished": len(results), "cells": len(cells), "complete": complete},
    )
    return 0 if complete else EXIT_INCOMPLETE

"""The paper's numbers (assets/paper/tables.json) against its source, the cell-by-cell
comparison, and the attack grid's time budget (stop cleanly, resume)."""

import json
import time
from pathlib import Path

import pytest

from attacks.cli_attack_grid import EXIT_INCOMPLETE, cell_key, grid_cells, run_cells
from attacks.paper_compare import (
    TABLES_PATH,
    compare_markdown,
    compare_rows,
    extract_tables,
    load_tables,
)
from dronesim.cli import main

ROOT = Path(__file__).resolve().parents[2]
PAPER_GLOB = "seeds/000_*.txt"


def _paper() -> Path | None:
    for shared in (ROOT.parent / "shared", ROOT.parent.parent / "shared", Path("/work/shared")):
        hits = sorted(shared.glob(PAPER_GLOB)) if shared.is_dir() else []
        if hits:
            return hits[0]
    return None


def test_shipped_tables_are_the_papers():
    paper = _paper()
    if paper is None:
        pytest.skip("the paper's LaTeX source (shared/seeds/000_*.txt) is not at hand")
    assert extract_tables(paper.read_text()) == load_tables()


def test_shipped_tables_have_the_papers_layout():
    t = load_tables(TABLES_PATH)
    rec = t["recovered"]
    assert rec["gammas"] == [0.1, 0.25, 0.5, 1.0, 2.0] and len(rec["cells"]) == 4
    assert all(len(c) == 5 for c in rec["cells"].values())
    assert t["noise"]["sigmas"] == [0.01, 0.025, 0.05, 0.075, 0.1]
    assert set(t["noise"]["rows"]) == {"0.1,0.25", "0.5,0.5", "1,2"}
    assert t["text"]["attacked_top_rms"] > t["text"]["clean_rms"] > 0
    assert t["resources"]["n_samples"] == 12575
    assert t["resources"]["seconds"]["batch"] == [1, 2, 3]


def _fake_results(out, betas=(0.1, 1.0), gammas=(0.25, 2.0), noise=True):
    cells = grid_cells(betas, gammas, ("fixed", "optimized"), noise)

    def run_cell(cell):
        loc, b, g, s = cell
        return {
            "clean_rms": 0.04 + s,
            "attacked_rms": 0.1 * b + g / 100 + s,
            "defended_rms": 0.05,
            "defended_err_mean": 0.06,
            "defended_err_std": 0.03,
            "n_samples": 7,
            "pgd_seconds": 0.0,
        }

    return run_cells(cells, run_cell, out, log=lambda m: None), cells


def test_comparison_puts_each_cell_beside_the_papers(tmp_path):
    results, _ = _fake_results(tmp_path)
    t = load_tables()
    rows = compare_rows(results, t)
    top = [r for r in rows if r["what"] == "attacked RMS, fixed speaker"][0]
    assert top["paper"] == t["text"]["attacked_top_rms"]
    assert top["ours"] == results[cell_key("fixed", 1.0, 2.0, 0.0)]["attacked_rms"]
    rec = [r for r in rows if r["source"].startswith("Table 2") and r["cell"] == "β=0.1, γ=0.25"]
    assert [r["paper"] for r in rec] == [t["recovered"]["cells"]["0.1"]["0.25"][0]] * 2
    assert all(r["ours"] == 0.05 and r["ratio"] == 0.05 / r["paper"] for r in rec)
    missing = [r for r in rows if r["cell"] == "β=0.5, γ=0.5" and "recovered" in r["what"]]
    assert missing and all(r["ours"] is None for r in missing)  # not in this grid
    nz = [r for r in rows if r["cell"] == "β=1, γ=2, σ=0.05"][0]
    assert nz["paper"] == t["noise"]["rows"]["1,2"][2]
    assert nz["ours"] == results[cell_key("fixed", 1.0, 2.0, 0.05)]["attacked_rms"]
    md = compare_markdown(results, t)
    assert "| Table 1 (tab:attack_noise) | attacked under noise, fixed speaker |" in md
    assert f"{len([r for r in rows if r['ours'] is not None])} of {len(rows)}" in md


def test_time_budget_stops_between_cells_and_resumes(tmp_path):
    calls = []

    def run_cell(cell):
        calls.append(cell)
        time.sleep(0.3)
        return {"clean_rms": 0.02, "attacked_rms": 0.1, "pgd_seconds": 0.3}

    cells = grid_cells((0.1, 1.0), (2.0,), ("fixed",), False)
    # first cell: no estimate, runs (0.3 s); second would end at ~0.6 s > 0.45 s: stop
    got = run_cells(cells, run_cell, tmp_path, log=lambda m: None, time_budget=0.45)
    assert len(got) == 1 and len(calls) == 1
    got = run_cells(cells, run_cell, tmp_path, log=lambda m: None)
    assert len(got) == 2 and len(calls) == 2  # the finished cell was not redone
    # an earlier run's PGD time is the estimate of a fresh process
    (tmp_path / "cells" / f"{cell_key(*cells[1])}.json").unlink()
    got = run_cells(cells, run_cell, tmp_path, log=lambda m: None, time_budget=0.2)
    assert len(got) == 1 and len(calls) == 2


def test_grid_cli_budget_exit_75_then_resume_and_compare(tmp_path, capsys):
    """The study from one command on a tiny model on the CPU: a budget spent before the
    first cell stops cleanly (exit 75, status.json), the rerun finishes and compares."""
    out = tmp_path / "g"
    args = [
        "attack-grid", "--model", "assets/models/room_small.pt", "--room", "room",
        "--order", "1", "--max-samples", "4", "--iterations", "1", "--betas", "1",
        "--gammas", "2", "--locations", "fixed,optimized", "--defend", "--compare-paper",
        "--precision", "bf16", "--out", str(out),
    ]  # fmt: skip
    assert main(args + ["--time-budget", "0.001"]) == EXIT_INCOMPLETE
    st = json.loads((out / "status.json").read_text())
    assert st == {"cells_finished": 0, "cells": 2, "complete": False}
    assert main(args) == 0
    assert json.loads((out / "status.json").read_text())["complete"] is True
    md = (out / "paper_compare.md").read_text()
    fixed = json.loads((out / "cells" / f"{cell_key('fixed', 1.0, 2.0, 0.0)}.json").read_text())
    assert f"{fixed['attacked_rms']:.4f}" in md
    assert "Ours: 2 grid cells, 4 test samples each" in md
    assert main(args[:-2] + ["--out", str(tmp_path / "h"), "--time-budget", "-1"]) == 2


def test_compare_cli_reads_a_shipped_grid_csv(tmp_path):
    from attacks.paper_compare import load_results
    from attacks.paper_compare import main as pc_main

    csv_path = ROOT / "docs" / "results" / "room_grid.csv"
    results = load_results(csv_path)
    assert len(results) == 55 and results["fixed_b1_g2_n0.1"]["cell"] == ["fixed", 1.0, 2.0, 0.1]
    out = tmp_path / "c.md"
    assert pc_main(["compare", str(csv_path), "--out", str(out)]) == 0
    md = out.read_text()
    nz = results["fixed_b1_g2_n0.1"]["attacked_rms"]
    assert f"| β=1, γ=2, σ=0.1 | 0.35 | {nz:.4f} |" in md
    assert "63 of 63 of the paper's numbers" in md  # 3 text, 40 recovered, 20 noise

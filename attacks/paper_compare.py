"""The paper's attack and defense numbers, and a cell-by-cell comparison with a grid.

The numbers are not typed in: `extract_tables(text)` reads them from the paper's LaTeX
source (Shor, Baskin, Bronstein, TMLR 2026) and

    PYTHONPATH=. python -m attacks.paper_compare extract PAPER.txt --out assets/paper/tables.json

writes them, each with the table (number in the paper, LaTeX label, caption) or sentence
(section) it comes from; tests/attacks/test_paper_compare.py re-extracts them from the paper when
it is at hand and checks the file. What the paper gives as numbers:

- Table 1 (`tab:attack_noise`, §4.4 Noise Modeling): attack RMS under white noise σ for
  three (β, γ) rows and the clean model under noise, fixed speaker;
- Table 2 (`tab:defense`, appendix "Phase Modulation Perturbation Delineation"): RMS mean
  ± std after the perturbation recovery, every β × γ cell, and the clean model;
- Tables 3 and 4 (appendix "Resource Analysis"): memory [GB] and runtime [s] of one PGD
  iteration over 12 575 samples on an A6000, batch 1-3, optimized and fixed location;
- §4.2 and §4.3 sentences: clean error 4.87 %, attacked 37.4 % at the highest bounds.

The attacked β × γ grid itself is only a figure in the paper (Figure 3), so the attacked
table is compared at the one cell the text states. `compare_markdown(results, tables)`
takes attack-grid's cell summaries (`cli_attack_grid.run_cells`) and writes the
comparison: ours (RMS, and mean ± std of the per-sample error) beside the paper's.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

TABLES_PATH = Path(__file__).resolve().parent.parent / "assets" / "paper" / "tables.json"
"""The extracted numbers, shipped with the package."""
_NUM = r"([0-9]*\.?[0-9]+)"


def _table_block(text: str, label: str) -> tuple[str, str]:
    """(body, caption) of the table environment holding \\label{label}."""
    end = text.index(f"\\label{{{label}}}")
    start = text.rfind("\\begin{table", 0, end)
    block = text[start:end]
    cap = re.search(r"\\caption\{(.*?)\}\s*\n", block, re.S)
    return block, (cap.group(1).strip() if cap else "")


def _table_number(text: str, label: str) -> int:
    """1-based position of the table among the paper's table environments."""
    starts = [m.start() for m in re.finditer(r"\\begin\{table\*?\}", text)]
    at = text.index(f"\\label{{{label}}}")
    return sum(s < at for s in starts)


def _section_of(text: str, pos: int) -> str:
    heads = [
        (m.start(), m.group(2))
        for m in re.finditer(r"\\(sub)?section\{([^}]*)\}", text)
        if m.start() < pos
    ]
    return heads[-1][1] if heads else ""


def extract_tables(text: str) -> dict:
    """The paper's numbers (see the module docstring) from its LaTeX source `text`."""
    out: dict = {
        "source": "Shor, Baskin, Bronstein: On Adversarial Attacks In Acoustic "
        "Localization (TMLR 2026), LaTeX source"
    }
    # Table 2: recovered RMS mean ± std, rows β, columns clean + γ
    block, cap = _table_block(text, "tab:defense")
    head = re.search(r"\\textbf\{clean\}((?:\s*&\s*\\textbf\{[^}]*\})+)", block)
    gammas = [float(g) for g in re.findall(r"\\textbf\{([0-9.]+)\}", head.group(1))]
    rows = {}
    for m in re.finditer(r"\\textbf\{([0-9.]+)\}\s*((?:&[^&\\]*\$\\pm\$[^&\\]*)+)\\\\", block):
        pairs = re.findall(_NUM + r"\s*\$\\pm\$\s*" + _NUM, m.group(2))
        rows[m.group(1)] = [[float(a), float(b)] for a, b in pairs]
    out["recovered"] = {
        "table": _table_number(text, "tab:defense"),
        "label": "tab:defense",
        "caption": cap,
        "section": "Phase Modulation Perturbation Delineation (appendix)",
        "gammas": gammas,
        "clean": {b: v[0] for b, v in rows.items()},
        "cells": {b: dict(zip(map(str, gammas), v[1:])) for b, v in rows.items()},
        "values": "RMS mean, std (scaled units)",
    }
    # Table 1: attack under white noise, fixed speaker
    block, cap = _table_block(text, "tab:attack_noise")
    sig = re.search(r"/ \$\\sigma\$\}((?:\s*&\s*\\textbf\{[^}]*\})+)", block)
    sigmas = [float(s) for s in re.findall(r"\\textbf\{([0-9.]+)\}", sig.group(1))]
    clean = re.search(r"Clean model \(under noise\)((?:\s*&\s*[0-9.]+)+)", block)
    noise_rows = {}
    for m in re.finditer(r"\\beta=([0-9.]+),\s*\\gamma=([0-9.]+)\$\}((?:\s*&\s*[0-9.]+)+)", block):
        noise_rows[f"{float(m.group(1)):g},{float(m.group(2)):g}"] = [
            float(v) for v in re.findall(_NUM, m.group(3))
        ]
    out["noise"] = {
        "table": _table_number(text, "tab:attack_noise"),
        "label": "tab:attack_noise",
        "caption": cap,
        "section": _section_of(text, text.index("\\label{tab:attack_noise}")),
        "sigmas": sigmas,
        "clean": [float(v) for v in re.findall(_NUM, clean.group(1))],
        "rows": noise_rows,
        "values": "attacked RMS (scaled units), σ = noise std / clean std",
    }
    # Tables 3 and 4: one PGD iteration over 12 575 samples, A6000
    res = {}
    for m in re.finditer(r"\\begin\{table\}\[h\](.*?)\\end\{table\}", text, re.S):
        body = m.group(1)
        cap = re.search(r"\\caption\{(.*?)\}", body, re.S).group(1)
        kind = "memory_gb" if "memory" in cap else "seconds" if "runtime" in cap else None
        if kind is None:
            continue
        n = sum(s < m.start() for s in (t.start() for t in re.finditer(r"\\begin\{table", text)))
        rows3 = re.findall(r"^\s*([0-9]+)\s*&\s*" + _NUM + r"\s*&\s*" + _NUM, body, re.M)
        res[kind] = {
            "table": n + 1,
            "caption": cap.strip(),
            "batch": [int(r[0]) for r in rows3],
            "optimized": [float(r[1]) for r in rows3],
            "fixed": [float(r[2]) for r in rows3],
        }
    n_test = re.search(r"entire dataset of ([0-9]+) samples", text)
    out["resources"] = res | {
        "section": "Resource Analysis (appendix)",
        "gpu": "NVIDIA A6000",
        "n_samples": int(n_test.group(1)),
    }
    # sentences
    m = re.search(r"error of ([0-9.]+)\\% reported for clean localization", text)
    m2 = re.search(r"to ([0-9.]+)\\% for highest amplitude and power bounds", text)
    out["text"] = {
        "clean_rms": float(m.group(1)) / 100,
        "clean_rms_section": _section_of(text, m.start()),
        "attacked_top_rms": float(m2.group(1)) / 100,
        "attacked_top_cell": [1.0, 2.0],
        "attacked_top_section": _section_of(text, m2.start()),
    }
    return out


def load_tables(path: str | Path = TABLES_PATH) -> dict:
    return json.loads(Path(path).read_text())


def _ours(r: dict | None, field: str) -> str:
    if not r or f"{field}_rms" not in r:
        return "-"
    return f"{r[f'{field}_rms']:.4f} ({r[f'{field}_err_mean']:.4f} ± {r[f'{field}_err_std']:.4f})"


def _rel(ours: float | None, paper: float) -> str:
    if ours is None:
        return "-"
    return f"{ours / paper:.2f}"


def compare_rows(results: dict[str, dict], tables: dict) -> list[dict]:
    """One row per compared number: table, row, column, paper value, ours, ratio."""
    from attacks.grid import cell_key

    rows = []
    t = tables["text"]
    any_r = next(iter(results.values()), None)
    rows.append(
        dict(
            what="clean RMS",
            source=f"§ {t['clean_rms_section']}",
            cell="",
            paper=t["clean_rms"],
            ours=None if any_r is None else any_r["clean_rms"],
        )
    )
    b, g = t["attacked_top_cell"]
    for loc in ("fixed", "optimized"):
        r = results.get(cell_key(loc, b, g, 0.0))
        rows.append(
            dict(
                what=f"attacked RMS, {loc} speaker",
                source=f"§ {t['attacked_top_section']}",
                cell=f"β={b:g}, γ={g:g}",
                paper=t["attacked_top_rms"],
                ours=None if r is None else r["attacked_rms"],
            )
        )
    rec = tables["recovered"]
    for bs, cells in rec["cells"].items():
        for gs, (mean, std) in cells.items():
            for loc in ("fixed", "optimized"):
                r = results.get(cell_key(loc, float(bs), float(gs), 0.0))
                rows.append(
                    dict(
                        what=f"recovered, {loc} speaker (paper: mean ± std {mean} ± {std})",
                        source=f"Table {rec['table']} ({rec['label']})",
                        cell=f"β={float(bs):g}, γ={float(gs):g}",
                        paper=mean,
                        ours=None if r is None or "defended_rms" not in r else r["defended_rms"],
                        ours_mean=None if r is None else r.get("defended_err_mean"),
                        ours_std=None if r is None else r.get("defended_err_std"),
                        paper_std=std,
                    )
                )
    nz = tables["noise"]
    for i, s in enumerate(nz["sigmas"]):
        r = next(
            (r for r in results.values() if r["cell"][3] == s and r["cell"][0] == "fixed"), None
        )
        rows.append(
            dict(
                what="clean model under noise",
                source=f"Table {nz['table']} ({nz['label']})",
                cell=f"σ={s:g}",
                paper=nz["clean"][i],
                ours=None if r is None else r["clean_rms"],
            )
        )
    for bg, vals in nz["rows"].items():
        b, g = (float(v) for v in bg.split(","))
        for s, v in zip(nz["sigmas"], vals):
            r = results.get(cell_key("fixed", b, g, s))
            rows.append(
                dict(
                    what="attacked under noise, fixed speaker",
                    source=f"Table {nz['table']} ({nz['label']})",
                    cell=f"β={b:g}, γ={g:g}, σ={s:g}",
                    paper=v,
                    ours=None if r is None else r["attacked_rms"],
                )
            )
    for row in rows:
        row["ratio"] = None if row["ours"] is None else row["ours"] / row["paper"]
    return rows


def compare_markdown(results: dict[str, dict], tables: dict, title: str = "") -> str:
    """The comparison as markdown: our number beside the paper's, cell by cell."""
    rows = compare_rows(results, tables)
    n = next((r.get("n_samples") for r in results.values()), None)
    each = "" if n is None else f", {n} test samples each"
    lines = [
        f"# Against the paper{': ' + title if title else ''}",
        "",
        f"Ours: {len(results)} grid cells{each}. Paper: its `apartment_2_frl` "
        f"test set ({tables['resources']['n_samples']} samples). Values are scaled RMS "
        "(ours in brackets: mean ± std of the per-sample error); ratio = ours / paper. "
        "The paper's numbers come from assets/paper/tables.json (extracted from its "
        "LaTeX source by `python -m attacks.paper_compare extract`).",
        "",
        "| source | what | cell | paper | ours | ours mean ± std | ratio |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ours = "-" if r["ours"] is None else f"{r['ours']:.4f}"
        ms = f"{r['ours_mean']:.4f} ± {r['ours_std']:.4f}" if r.get("ours_mean") is not None else ""
        paper = f"{r['paper']:g}" + (f" ± {r['paper_std']:g}" if "paper_std" in r else "")
        ratio = "-" if r["ratio"] is None else f"{r['ratio']:.2f}"
        lines.append(
            f"| {r['source']} | {r['what'].split(' (paper')[0]} | {r['cell']} | "
            f"{paper} | {ours} | {ms} | {ratio} |"
        )
    done = sum(r["ours"] is not None for r in rows)
    lines += ["", f"{done} of {len(rows)} of the paper's numbers have a counterpart here.", ""]
    return "\n".join(lines)


def write_comparison(results: dict[str, dict], out: Path, tables: dict | None = None) -> Path:
    """DIR/paper_compare.md and DIR/paper_compare.json."""
    import os

    tables = load_tables() if tables is None else tables
    out = Path(out)
    md = out / "paper_compare.md"
    tmp = md.with_name(md.name + ".tmp")
    tmp.write_text(compare_markdown(results, tables))
    os.replace(tmp, md)
    js = out / "paper_compare.json"
    tmp = js.with_name(js.name + ".tmp")
    tmp.write_text(json.dumps(compare_rows(results, tables), indent=2))
    os.replace(tmp, js)
    return md


def load_results(path: str | Path) -> dict[str, dict]:
    """Grid cell summaries from an attack-grid directory (DIR/cells/*.json) or its
    grid.csv (the numeric columns; no per-sample statistics of the recovered errors)."""
    import csv

    path = Path(path)
    if path.is_dir() and (path / "cells").is_dir():
        rs = [json.loads(p.read_text()) for p in sorted((path / "cells").glob("*.json"))]
        return {r["key"]: r for r in rs}
    csv_path = path / "grid.csv" if path.is_dir() else path
    if not csv_path.exists():
        raise FileNotFoundError(f"{path}: neither an attack-grid directory nor its grid.csv")
    out = {}
    with open(csv_path) as f:
        for row in csv.DictReader(f):
            r = {"key": row["key"]}
            r["cell"] = [row["location"], *(float(row[k]) for k in ("beta", "gamma", "noise"))]
            for k, v in row.items():
                if k.endswith(("_rms", "_mean", "_std")) and v != "":
                    r[k] = float(v)
            out[row["key"]] = r
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="the paper's tables: extract them from its source")
    sub = ap.add_subparsers(dest="cmd", required=True)
    ex = sub.add_parser("extract", help="read the numbers from the paper's LaTeX source")
    ex.add_argument("paper", help="the paper's LaTeX source (text file)")
    ex.add_argument("--out", default=str(TABLES_PATH))
    cp = sub.add_parser("compare", help="an attack grid beside the paper's numbers")
    cp.add_argument("grid", help="attack-grid directory, or its grid.csv")
    cp.add_argument("--out", required=True, help="markdown file to write")
    cp.add_argument("--title", default="")
    args = ap.parse_args(argv)
    if args.cmd == "compare":
        md = compare_markdown(load_results(args.grid), load_tables(), args.title)
        md += (
            f"Written by `python -m attacks.paper_compare compare {args.grid} --out {args.out}`.\n"
        )
        Path(args.out).write_text(md)
        print(f"wrote {args.out}")
        return 0
    tables = extract_tables(Path(args.paper).read_text())
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(tables, indent=2, ensure_ascii=False) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Mutation testing of the physics, synthesis, perturbation, PGD and defense cores with
cosmic-ray (a documented benchmark, not part of CI; docs/reliability.md).

    nice -n 10 .venv/bin/python -m benchmarks.mutation --per-module 10 --seed 0 --out out/mutation
    nice -n 10 .venv/bin/python -m benchmarks.mutation --only pgd --per-module 5   # one target
    nice -n 10 .venv/bin/python -m benchmarks.mutation --survivors out/mutation/results.json \
        --out out/mutation-after   # the survivors again, with the tests added since

For each target (a core module and the fast tests that target it, `TARGETS`):

1. cosmic-ray's operators (every operator that takes no arguments: arithmetic, comparison,
   boolean and unary operator replacement, number and keyword replacement, break/continue,
   exceptions, zero-iteration loops, removed decorators) enumerate every mutant of the
   module, in cosmic-ray's own order (`cosmic_ray.commands.init`'s work items);
2. a seeded sample of `--per-module` of them (at most the target's cap) is drawn
   (`random.Random(f"{seed}:{name}").sample`, so adding a target does not change the
   others' samples; all of them when the module has fewer);
3. each sampled mutant is applied and tested by `cosmic_ray.mutating.mutate_and_test` in a
   scratch copy of the repository (its files as they are in the working tree: the
   working tree itself is never mutated), running `python -m pytest -x -q TESTS`: a test
   failure or a timeout (3x the unmutated run, at least 60 s) kills it.

The unmutated test command must pass first (else the target is reported as broken).
Writes OUT/results.json (every mutant: module, operator, occurrence, line, outcome, diff)
and OUT/report.md (kill rate per target; each survivor with its diff and, when listed in
`EQUIVALENT`, why it cannot be killed; the goal: >= 90 % of the non-equivalent mutants).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# name -> (module path, targeted fast tests (pytest arguments), cap on the sample). PGD: only
# its two tests that need no synthesized pose grid (the others share a module fixture that
# took 70 s, and the whole file 270 s, on the loaded 2-core machine; docs/reliability.md).
TARGETS: dict[str, tuple[str, tuple[str, ...], int | None]] = {
    "physics": (
        "dronesim/motors.py",
        (
            "tests/dronesim/test_motor_limits.py",
            "tests/dronesim/test_flight_physics.py",
            "tests/dronesim/test_spin_convention.py",
        ),
        None,
    ),
    "synthesis": (
        "acoustics/synthesis.py",
        (
            "tests/acoustics/test_synth_validation.py",
            "tests/acoustics/test_synth_kernels.py",
            "tests/acoustics/test_synth_mics.py",
        ),
        None,
    ),
    "perturbation": (
        "attacks/perturbation.py",
        ("tests/attacks/test_attack_perturbation.py", "tests/attacks/test_perturbation_edges.py"),
        None,
    ),
    "pgd": (
        "attacks/pgd.py",
        (
            "tests/attacks/test_pgd_objective.py",
            "tests/attacks/test_attack_pgd.py",
            "-k",
            "config_validation or gradients_match or penalty or attack_loss_is",
        ),
        6,
    ),
    "defense": ("attacks/defense.py", ("tests/attacks/test_defense_delineation.py",), None),
}

EQUIVALENT: dict[tuple[str, str, int], str] = {
    ("acoustics/synthesis.py", "core/ReplaceComparisonOperator_NotEq_IsNot", 1): (
        "`theta.shape[0] is not NROTOR` for `!=`: both are Python ints below 257, which "
        "CPython caches, so identity and equality agree"
    ),
    ("attacks/defense.py", "core/NumberReplacer", 144): (
        "`delta_uncertainty`'s default batch_size 32 -> 33: how many poses go through the "
        "localizer at once; a pose's results do not depend on its batch (eval mode; up to "
        "the summation order of batched kernels)"
    ),
    ("attacks/perturbation.py", "core/ReplaceBinaryOperator_Mul_Div", 17): (
        "`4π / SPEAKER_REF_DISTANCE` for `4π · SPEAKER_REF_DISTANCE`: the distance is 1 m, so "
        "both are the same number (tests/attacks/test_perturbation_edges.py pins the product's "
        "value)"
    ),
}
"""(module path, operator, occurrence) -> why the mutant behaves exactly like the original
(filled in from a run's survivors after reading each one; docs/reliability.md)."""


def _scratch_copy(dest: Path) -> None:
    """The repository's files (tracked, and new ones git does not ignore), as in the
    working tree, under `dest`."""
    files = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=REPO,
        capture_output=True,
        check=True,
    ).stdout.split(b"\0")
    for raw in files:
        if not raw:
            continue
        rel = raw.decode()
        src = REPO / rel
        if not src.is_file():
            continue  # deleted in the working tree
        (dest / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dest / rel)


def _annotation_spans(module: str) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """(start, end) (line, column) of every annotation in the module: with `from __future__
    import annotations` they are never evaluated, so a mutant inside one (`int | None` ->
    `int ** None`) is equivalent by construction."""
    import ast

    tree = ast.parse(Path(module).read_text())
    spans = []
    for node in ast.walk(tree):
        anns = []
        if isinstance(node, ast.arg | ast.AnnAssign) and node.annotation is not None:
            anns.append(node.annotation)
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.returns is not None:
            anns.append(node.returns)
        for a in anns:
            spans.append(((a.lineno, a.col_offset), (a.end_lineno, a.end_col_offset)))
    return spans


def _work_items(module: str) -> tuple[list, int]:
    """cosmic-ray's mutants of the module, less those inside annotations (and their count)."""
    from cosmic_ray.commands.init import _all_work_items

    lazy = "from __future__ import annotations" in Path(module).read_text()
    spans = _annotation_spans(module) if lazy else []
    items, skipped = [], 0
    for item in _all_work_items([Path(module)], {}):
        pos = tuple(item.mutations[0].start_pos)
        if any(a <= pos < b for a, b in spans):
            skipped += 1
        else:
            items.append(item)
    return items, skipped


def _test_command(tests: tuple[str, ...]) -> str:
    """The shell-quoted pytest command (cosmic-ray splits it with shlex)."""
    argv = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests]
    return shlex.join(argv)


def run_target(
    name: str, per_module: int, seed: int, scratch: Path, log, only: list | None = None
) -> dict:
    """Sample and run one target's mutants in `scratch` (the current directory); `only`:
    run just these (operator, occurrence) instead (`--survivors`)."""
    from cosmic_ray.mutating import mutate_and_test

    module, tests, cap = TARGETS[name]
    items, in_annotations = _work_items(module)
    if only is None:
        rng = random.Random(f"{seed}:{name}")
        n = min(per_module, len(items), cap or per_module)
        chosen = rng.sample(range(len(items)), n)
    else:
        index = {
            (w.mutations[0].operator_name, w.mutations[0].occurrence): i
            for i, w in enumerate(items)
        }
        chosen = [index[tuple(k)] for k in only]
    cmd = _test_command(tests)
    t0 = time.perf_counter()
    base = subprocess.run(shlex.split(cmd), capture_output=True, text=True, cwd=scratch)
    base_s = time.perf_counter() - t0
    out = {
        "module": module,
        "tests": list(tests),
        "mutants_total": len(items),
        "in_annotations": in_annotations,
        "sampled": len(chosen),
        "baseline_seconds": round(base_s, 1),
        "mutants": [],
    }
    if base.returncode != 0:
        out["broken"] = base.stdout[-2000:]
        log(f"{name}: the unmutated tests fail; skipped")
        return out
    timeout = max(3.0 * base_s, 60.0)
    log(
        f"{name}: {len(items)} mutants of {module} ({in_annotations} more inside annotations, "
        f"left out), {len(chosen)} sampled; tests {base_s:.0f} s"
    )
    for k, i in enumerate(sorted(chosen)):
        item = items[i]
        m = item.mutations[0]
        t1 = time.perf_counter()
        res = mutate_and_test(item.mutations, cmd, timeout)
        outcome = (res.test_outcome or res.worker_outcome).value
        if res.output == "timeout":
            outcome = "killed (timeout)"
        key = (Path(m.module_path).as_posix(), m.operator_name, m.occurrence)
        out["mutants"].append(
            {
                "operator": m.operator_name,
                "occurrence": m.occurrence,
                "line": m.start_pos[0],
                "outcome": outcome,
                "seconds": round(time.perf_counter() - t1, 1),
                "diff": "\n".join(res.diff.splitlines()[2:]) if res.diff else "",
                "equivalent": EQUIVALENT.get(key),
            }
        )
        log(f"  [{k + 1}/{len(chosen)}] {m.operator_name} #{m.occurrence} line {m.start_pos[0]}: "
            f"{outcome}")  # fmt: skip
    return out


def summarize(res: dict) -> dict:
    """Counts of one target's results; the kill rate over the non-equivalent mutants."""
    ms = res["mutants"]
    killed = sum(m["outcome"].startswith("killed") for m in ms)
    survived = [m for m in ms if m["outcome"] == "survived"]
    equivalent = sum(1 for m in survived if m["equivalent"])
    other = len(ms) - killed - len(survived)  # incompetent / no test
    denom = killed + len(survived) - equivalent
    return {
        "killed": killed,
        "survived": len(survived),
        "equivalent": equivalent,
        "other": other,
        "rate": killed / denom if denom else float("nan"),
    }


def report(results: dict, args) -> str:
    lines = [
        "# Mutation testing (cosmic-ray)",
        "",
        f"`python -m benchmarks.mutation --per-module {args.per_module} --seed {args.seed}"
        f"{' --survivors ' + args.survivors if args.survivors else ''}"
        f"{' --combine ' + ' '.join(args.combine) if args.combine else ''}`"
        f" ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {args.seconds:.0f} s).",
        "",
        "| target | module | mutants (+ in annotations, left out) | sampled | killed | survived "
        "| equivalent | other | kill rate (non-equivalent) | tests | test run [s] |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    tot = {"killed": 0, "survived": 0, "equivalent": 0, "other": 0}
    for name, res in results.items():
        s = summarize(res)
        for k in tot:
            tot[k] += s[k]
        lines.append(
            f"| {name} | `{res['module']}` | {res['mutants_total']} "
            f"(+ {res.get('in_annotations', 0)}) | {res['sampled']} | "
            f"{s['killed']} | {s['survived']} | {s['equivalent']} | {s['other']} | "
            f"{100 * s['rate']:.0f} % | {' '.join(Path(t).name for t in res['tests'])} | "
            f"{res['baseline_seconds']} |"
        )
    denom = tot["killed"] + tot["survived"] - tot["equivalent"]
    rate = tot["killed"] / denom if denom else float("nan")
    lines += [
        "",
        f"All: {tot['killed']} killed, {tot['survived']} survived ({tot['equivalent']} "
        f"equivalent), {tot['other']} other; kill rate {100 * rate:.1f} % of the "
        "non-equivalent mutants.",
        "",
        "## Survivors",
        "",
    ]
    for name, res in results.items():
        for m in res["mutants"]:
            if m["outcome"] != "survived":
                continue
            why = f" — equivalent: {m['equivalent']}" if m["equivalent"] else ""
            lines += [
                f"- {name} `{res['module']}` line {m['line']}, {m['operator']} "
                f"#{m['occurrence']}{why}",
                "",
                "```diff",
                m["diff"].strip(),
                "```",
                "",
            ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-module", type=int, default=10, help="mutants sampled per target")
    ap.add_argument("--seed", type=int, default=0, help="seed of the samples")
    ap.add_argument("--only", action="append", choices=sorted(TARGETS), help="these targets")
    ap.add_argument("--out", default="out/mutation", help="output directory")
    ap.add_argument(
        "--survivors",
        metavar="RESULTS",
        help="rerun only the survivors of an earlier run's results.json (same module sources)",
    )
    ap.add_argument(
        "--combine",
        nargs="+",
        metavar="RESULTS",
        help="only write the report of these results.json files (runs of other targets)",
    )
    args = ap.parse_args(argv)
    if args.combine:
        results = {}
        for f in args.combine:
            results.update(json.loads(Path(f).read_text()))
        for res in results.values():  # the equivalence notes as listed now
            for m in res["mutants"]:
                m["equivalent"] = EQUIVALENT.get((res["module"], m["operator"], m["occurrence"]))
        args.seconds = float("nan")
        text = report(results, args)
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "report.md").write_text(text)
        print(text)
        return 0
    names = args.only or list(TARGETS)
    replay = None
    if args.survivors:
        earlier = json.loads(Path(args.survivors).read_text())
        replay = {
            n: [
                (m["operator"], m["occurrence"]) for m in r["mutants"] if m["outcome"] == "survived"
            ]
            for n, r in earlier.items()
            if n in names
        }
        names = [n for n in names if replay.get(n)]
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results = {}

    def log(msg):
        print(msg, flush=True)

    with tempfile.TemporaryDirectory(prefix="dronesim-mutation-") as d:
        scratch = Path(d)
        _scratch_copy(scratch)
        here = os.getcwd()
        os.environ["PYTHONPATH"] = str(scratch)
        os.chdir(scratch)
        try:
            for name in names:
                only = None if replay is None else replay[name]
                results[name] = run_target(name, args.per_module, args.seed, scratch, log, only)
                (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
        finally:
            os.chdir(here)
    args.seconds = time.perf_counter() - t0
    text = report(results, args)
    (out / "report.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

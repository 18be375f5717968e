"""`dronesim study`: run a declared set of jobs resumably, locally or on a Ray cluster.

    dronesim study SPEC --out STUDY [--resume] [--workers N] [--ray ADDRESS|local]
        [--time-budget S] [--dry-run]

SPEC is a JSON or TOML file (format in `dronesim/study.py`). Local runs use N worker
processes (one per GPU when GPUs exist); `--ray ADDRESS` sends the jobs to a Ray cluster,
`--ray local` starts one here. Writes STUDY/results.csv and STUDY/results.md. Exit status:
0 all jobs finished, 1 some failed, 75 stopped by --time-budget with jobs left.
"""

from __future__ import annotations

from pathlib import Path

from dronesim.study import (
    EXIT_INCOMPLETE,
    SpecError,
    expand,
    load_spec,
    prepare,
    run_local,
    run_ray,
    write_results,
)


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = -1.0
    if not v > 0:
        import argparse

        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text!r}")
    return v


def add_arguments(p) -> None:
    p.add_argument("spec", help="study spec, .json or .toml")
    p.add_argument("--out", required=True, help="study directory")
    p.add_argument("--resume", action="store_true", help="continue a study, skip finished jobs")
    p.add_argument(
        "--workers", type=int, default=None, help="parallel jobs (default: GPUs, else 1)"
    )
    p.add_argument(
        "--ray", default=None, metavar="ADDRESS", help="run on a Ray cluster ('local': start one)"
    )
    p.add_argument(
        "--time-budget",
        type=_positive,
        default=None,
        metavar="S",
        help="start no job expected to end after S seconds (then exit 75; rerun with --resume)",
    )
    p.add_argument("--dry-run", action="store_true", help="print the jobs' command lines only")


def run(args) -> int:
    if args.workers is not None and args.workers < 1:
        raise SpecError(f"--workers must be >= 1, got {args.workers}")
    spec = load_spec(args.spec)
    out = Path(args.out)
    jobs = expand(spec, out, where=str(args.spec))
    if args.dry_run:
        for j in jobs:
            print(f"{j.id}: " + " ".join(j.command_line()[2:]))
        return 0
    prepare(out, spec, jobs, args.resume)
    if args.ray:
        res = run_ray(out, jobs, args.ray, args.workers, args.time_budget)
    else:
        res = run_local(out, jobs, args.workers, args.time_budget)
    csv_path, md_path = write_results(out, spec, jobs)
    print(f"wrote {csv_path} and {md_path}")
    if res["failed"]:
        print(
            f"{len(res['failed'])} job(s) failed: {', '.join(res['failed'][:5])} "
            f"(logs in {out / 'jobs'}/<id>/log.txt)"
        )
        return 1
    return EXIT_INCOMPLETE if res["left"] else 0

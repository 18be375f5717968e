"""Studies: a declared set of `dronesim` jobs, run resumably, locally or on a Ray cluster.

A study spec (JSON or TOML) declares groups of jobs; each group is one existing
subcommand (attack, defend, evaluate, attack-grid, train, rir, ...) run over the cartesian
product of its grid axes (rooms × models × budgets × seeds × defenses, whatever the
command takes). Example (TOML):

    [study]
    name = "budgets"

    [[group]]
    name = "attack"
    command = "attack"
    args = { model = "assets/models/room_small.pt", max-samples = 16, iterations = 20 }
    grid = { room = ["room"], beta = [0.1, 1.0], gamma = [2.0], seed = [0, 1] }
    report = ["clean_rms", "attacked_rms"]

    [[group]]
    name = "defend"
    command = "defend"
    args = { attack = "{job:attack}", method = "fast" }
    grid = { beta = [0.1, 1.0], gamma = [2.0], seed = [0, 1], _method = ["fast"] }

Every grid axis becomes the option `--axis value` of the command (underscores become
dashes) unless its name starts with "_" (then it only names the job and fills templates).
`args` are the fixed options: `true` is a bare flag, `false` leaves it out, a list is
joined by commas. String values are templates: `{axis}` is the job's value of that axis,
`{study}` the study directory, `{out}` the job's output directory, and `{job:GROUP}` the
output directory of the one job of GROUP whose values agree on the axes the two share
(`_beta` and `beta` are the same axis);
such a job runs only after the one it names has finished. `device = "auto"` becomes
`cuda` in a slot that holds a GPU and `cpu` otherwise. `--out {out}` is added unless
`args` gives `out` (e.g. `out = "{out}/h.npy"` for `rir`). `resume_flag = "--resume"`
is passed to a job whose output directory exists from an unfinished earlier try.

Layout of the study directory (`--out STUDY`):

    STUDY/spec.json                 the spec as read (JSON), the study's config
    STUDY/jobs/<id>/job.json        the job's config: command, argv, axis values, deps
    STUDY/jobs/<id>/out/            the command's --out
    STUDY/jobs/<id>/log.txt         its stdout and stderr
    STUDY/jobs/<id>/done.json       written atomically after exit status 0: it is finished
    STUDY/jobs/<id>/failed.json     exit status and the log's last lines
    STUDY/results.csv, results.md   every finished job's summary, one row per result

A job is finished iff done.json exists; a rerun with `--resume` skips finished jobs (and
refuses a job whose arguments changed since it ran) and retries failed ones. This module
imports neither torch nor ray (ray only inside `run_ray`).
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
"""The directory holding the dronesim package (put on the jobs' PYTHONPATH)."""
EXIT_INCOMPLETE = 75
"""Exit status of a run stopped by --time-budget with jobs left (rerun with --resume)."""
DEFAULT_REPORT = (
    "clean_rms",
    "attacked_rms",
    "defended_rms",
    "recovered_rms",
    "target_rms",
    "rms_mean",
    "rms_std",
)
"""Summary fields shown in results.md when a group names no `report` (those present)."""
_TEMPLATE = re.compile(r"\{([A-Za-z_][A-Za-z0-9_\-]*(?::[A-Za-z0-9_\-]+)?)\}")


class SpecError(ValueError):
    """A bad study spec: the message names the file, the group and what is wrong."""


@dataclass
class Job:
    """One command of the study."""

    id: str
    """id: file-safe unique name (group name and axis values), the job's directory name."""
    group: str
    """group: the spec group it belongs to."""
    command: str
    """command: the dronesim subcommand."""
    argv: list[str]
    """argv: the subcommand's arguments (with --out); "{device}" is filled per slot."""
    axes: dict
    """axes: the job's value of each grid axis."""
    deps: list[str] = field(default_factory=list)
    """deps: ids of the jobs that must finish first."""
    resume_flag: str | None = None
    """resume_flag: appended when out/ exists from an unfinished try (e.g. --resume)."""

    def command_line(self, device: str = "cpu") -> list[str]:
        """The full command line, with "{device}" replaced."""
        args = [device if a == "{device}" else a for a in self.argv]
        return [sys.executable, "-m", "dronesim", self.command, *args]


def load_spec(path: str | Path) -> dict:
    """Read a JSON or TOML spec (chosen by the suffix; .toml, else JSON)."""
    path = Path(path)
    if not path.exists():
        raise SpecError(f"{path}: study spec not found")
    text = path.read_text()
    try:
        spec = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise SpecError(
            f"{path}: not valid {'TOML' if path.suffix == '.toml' else 'JSON'}: {exc}"
        ) from exc
    if not isinstance(spec, dict) or not isinstance(spec.get("group"), list) or not spec["group"]:
        raise SpecError(f"{path}: needs at least one [[group]] (a list 'group' of tables)")
    return spec


def _fmt_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def _slug(v) -> str:
    s = re.sub(r"[^A-Za-z0-9.+\-]+", "-", _fmt_value(v)).strip("-")
    return s or "x"


def _option(name: str) -> str:
    return "--" + name.lstrip("-").replace("_", "-")


def expand(spec: dict, study_dir: str | Path, where: str = "spec") -> list[Job]:
    """All jobs of a spec, in declaration order (group by group, grid in row-major order).

    Raises SpecError (naming `where` and the group) for an unknown command, a bad grid,
    a template naming an unknown axis or group, or a {job:G} that matches no or several
    jobs of G."""
    from dronesim.cli import SUBCOMMANDS

    study_dir = Path(study_dir)
    jobs: list[Job] = []
    by_group: dict[str, list[Job]] = {}
    for gi, g in enumerate(spec["group"]):
        if not isinstance(g, dict):
            raise SpecError(f"{where}: group {gi + 1} is not a table")
        name = str(g.get("name") or g.get("command") or "")
        ctx = f"{where}: group {name or gi + 1!r}"
        cmd = g.get("command")
        if cmd not in SUBCOMMANDS or cmd == "study":
            known = ", ".join(k for k in SUBCOMMANDS if k != "study")
            raise SpecError(f"{ctx}: command {cmd!r} is not a dronesim subcommand ({known})")
        if name in by_group:
            raise SpecError(f"{ctx}: two groups are named {name!r}")
        unknown = set(g) - {"name", "command", "args", "grid", "report", "resume_flag"}
        if unknown:
            raise SpecError(f"{ctx}: unknown keys {sorted(unknown)}")
        args = g.get("args", {})
        grid = g.get("grid", {})
        if not isinstance(args, dict) or not isinstance(grid, dict):
            raise SpecError(f"{ctx}: 'args' and 'grid' must be tables")
        for k, vals in grid.items():
            if not isinstance(vals, list) or not vals:
                raise SpecError(f"{ctx}: grid axis {k!r} must be a non-empty list")
        both = set(grid) & set(args)
        if both:
            raise SpecError(f"{ctx}: {sorted(both)} given both as grid axis and fixed arg")
        by_group[name] = []
        keys = list(grid)
        for combo in itertools.product(*(grid[k] for k in keys)):
            axes = dict(zip(keys, combo))
            jid = "_".join([name] + [f"{k.lstrip('_')}{_slug(v)}" for k, v in axes.items()])
            out = study_dir / "jobs" / jid / "out"
            deps: list[str] = []

            def fill(text: str, axes=axes, out=out, deps=deps, ctx=ctx) -> str:
                def sub(m):
                    key = m.group(1)
                    if key.startswith("job:"):
                        other = key[4:]
                        if other not in by_group:
                            raise SpecError(
                                f"{ctx}: {{{key}}} names no earlier group "
                                f"(groups so far: {sorted(by_group) or 'none'})"
                            )
                        mine = {a.lstrip("_"): v for a, v in axes.items()}
                        hits = [
                            j
                            for j in by_group[other]
                            if all(
                                mine[a.lstrip("_")] == v
                                for a, v in j.axes.items()
                                if a.lstrip("_") in mine
                            )
                        ]
                        if len(hits) != 1:
                            raise SpecError(
                                f"{ctx}: {{{key}}} matches {len(hits)} jobs of {other!r} for "
                                f"{axes} (it must match exactly one: share more axes)"
                            )
                        deps.append(hits[0].id)
                        return str(study_dir / "jobs" / hits[0].id / "out")
                    if key == "study":
                        return str(study_dir)
                    if key == "out":
                        return str(out)
                    if key == "device":
                        return "{device}"
                    if key in axes:
                        return _fmt_value(axes[key])
                    raise SpecError(f"{ctx}: template {{{key}}} names no axis of the group")

                return _TEMPLATE.sub(sub, text)

            argv: list[str] = []
            items = [(k, v) for k, v in axes.items() if not k.startswith("_")]
            items += list(args.items())
            if not any(k == "out" for k, _ in items):
                items.append(("out", "{out}"))
            for k, v in items:
                if v is False:
                    continue
                argv.append(_option(k))
                if v is True:
                    continue
                if isinstance(v, list):
                    v = ",".join(_fmt_value(x) for x in v)
                text = fill(v) if isinstance(v, str) else _fmt_value(v)
                if k == "device" and text == "auto":
                    text = "{device}"
                argv.append(text)
            job = Job(jid, name, cmd, argv, axes, deps, g.get("resume_flag"))
            by_group[name].append(job)
            jobs.append(job)
    ids = [j.id for j in jobs]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise SpecError(f"{where}: job ids collide: {dup[:3]} (make the axis values distinct)")
    return jobs


def _write_json_atomic(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2))
    os.replace(tmp, path)


def job_dir(study_dir: Path, job: Job) -> Path:
    return Path(study_dir) / "jobs" / job.id


def is_done(study_dir: Path, job: Job) -> bool:
    return (job_dir(study_dir, job) / "done.json").exists()


def prepare(study_dir: Path, spec: dict, jobs: list[Job], resume: bool) -> None:
    """Create the study directory, save the spec, write each job's job.json.

    Without `resume` the directory must not hold jobs yet; with it, a finished job whose
    stored argv differs from the spec's is refused (its result would be stale)."""
    study_dir = Path(study_dir)
    jdir = study_dir / "jobs"
    if jdir.exists() and any(jdir.iterdir()) and not resume:
        raise SpecError(f"--out {study_dir}: holds a study already; pass --resume to continue it")
    jdir.mkdir(parents=True, exist_ok=True)
    _write_json_atomic(study_dir / "spec.json", spec)
    for job in jobs:
        d = job_dir(study_dir, job)
        cfg = d / "job.json"
        if cfg.exists():
            old = json.loads(cfg.read_text())
            if old.get("argv") != job.argv or old.get("command") != job.command:
                if is_done(study_dir, job):
                    raise SpecError(
                        f"job {job.id}: its arguments changed since it finished "
                        f"({old.get('argv')} -> {job.argv}); use another --out or delete {d}"
                    )
        d.mkdir(parents=True, exist_ok=True)
        _write_json_atomic(cfg, asdict(job))


def detect_gpus() -> list[str]:
    """GPU indices visible here: CUDA_VISIBLE_DEVICES when set, else `nvidia-smi -L`."""
    env = os.environ.get("CUDA_VISIBLE_DEVICES")
    if env is not None:
        return [g.strip() for g in env.split(",") if g.strip() and g.strip() != "-1"]
    exe = shutil.which("nvidia-smi")
    if exe is None:
        return []
    try:
        p = subprocess.run([exe, "-L"], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return []
    return [str(i) for i, line in enumerate(p.stdout.splitlines()) if line.startswith("GPU ")]


def _job_env(gpu: str | None) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(REPO_ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    )
    if gpu is not None:
        env["CUDA_VISIBLE_DEVICES"] = gpu
    return env


def _launch_argv(study_dir: Path, job: Job, device: str) -> list[str]:
    argv = job.command_line(device)
    out = job_dir(study_dir, job) / "out"
    if job.resume_flag and out.exists() and any(out.iterdir()):
        argv.append(job.resume_flag)
    out.mkdir(parents=True, exist_ok=True)
    return argv


def _tail(path: Path, n: int = 12) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


def _record(study_dir: Path, job: Job, rc: int, seconds: float, where: str) -> None:
    d = job_dir(study_dir, job)
    info = {"returncode": rc, "seconds": seconds, "where": where, "finished": time.time()}
    if rc == 0:
        (d / "failed.json").unlink(missing_ok=True)
        _write_json_atomic(d / "done.json", info)
    else:
        _write_json_atomic(d / "failed.json", info | {"log_tail": _tail(d / "log.txt")})


class Progress:
    """'job k of N' lines with an ETA from the mean duration of this run's jobs."""

    def __init__(self, total: int, already: int, slots: int, log: Callable[[str], None]):
        self.total, self.k, self.slots, self.log = total, already, max(1, slots), log
        self.durations: list[float] = []

    def finished(self, job: Job, rc: int, seconds: float, extra: str = "") -> None:
        self.k += 1
        self.durations.append(seconds)
        left = self.total - self.k
        mean = sum(self.durations) / len(self.durations)
        eta = mean * math.ceil(left / self.slots)
        status = "ok" if rc == 0 else f"FAILED (exit {rc})"
        self.log(
            f"job {self.k} of {self.total}: {job.id} {status} in {seconds:.1f} s{extra}; "
            f"ETA {eta:.0f} s"
        )

    def mean(self) -> float | None:
        return sum(self.durations) / len(self.durations) if self.durations else None


def _ready(job: Job, done: set[str]) -> bool:
    return all(d in done for d in job.deps)


def _budget_allows(start: float, budget: float | None, progress: Progress) -> bool:
    """Start another job only if its expected length (mean so far) fits the budget."""
    if budget is None:
        return True
    elapsed = time.monotonic() - start
    m = progress.mean() or 0.0
    return elapsed + m <= budget


def run_local(
    study_dir: Path,
    jobs: list[Job],
    workers: int | None = None,
    time_budget: float | None = None,
    log: Callable[[str], None] = print,
    gpus: list[str] | None = None,
) -> dict:
    """Run the unfinished jobs in local worker processes: one job per GPU when GPUs exist
    (CUDA_VISIBLE_DEVICES set to it, device "cuda"), else `workers` CPU slots (default 1).
    Returns {"done": n, "failed": [ids], "blocked": [ids], "left": [ids]}."""
    study_dir = Path(study_dir)
    gpus = detect_gpus() if gpus is None else gpus
    if gpus:
        slots: list[str | None] = list(gpus[: workers or len(gpus)])
    else:
        slots = [None] * max(1, workers or 1)
    done = {j.id for j in jobs if is_done(study_dir, j)}
    todo = [j for j in jobs if j.id not in done]
    progress = Progress(len(jobs), len(done), len(slots), log)
    log(
        f"study {study_dir}: {len(jobs)} jobs, {len(done)} finished before, {len(todo)} to run "
        f"on {len(slots)} {'GPU' if gpus else 'CPU'} slot(s)"
    )
    failed: set[str] = set()
    running: dict[int, tuple[subprocess.Popen, Job, float, object]] = {}
    free = list(range(len(slots)))
    start = time.monotonic()
    stopped = False
    try:
        while todo or running:
            # jobs whose dependency failed cannot run
            blocked = [j for j in todo if any(d in failed for d in j.deps)]
            for j in blocked:
                todo.remove(j)
                failed.add(j.id)
                log(f"job {j.id}: not run (a job it needs failed)")
            while free and not stopped:
                nxt = next((j for j in todo if _ready(j, done)), None)
                if nxt is None:
                    break
                if not _budget_allows(start, time_budget, progress):
                    stopped = True
                    break
                s = free.pop(0)
                gpu = slots[s]
                argv = _launch_argv(study_dir, nxt, "cuda" if gpu is not None else "cpu")
                fh = open(job_dir(study_dir, nxt) / "log.txt", "w")
                fh.write("$ " + " ".join(argv) + "\n")
                fh.flush()
                p = subprocess.Popen(
                    argv, stdout=fh, stderr=subprocess.STDOUT, env=_job_env(gpu), cwd=os.getcwd()
                )
                running[s] = (p, nxt, time.monotonic(), fh)
                todo.remove(nxt)
            if not running:
                break
            time.sleep(0.1)
            for s, (p, job, t0, fh) in list(running.items()):
                rc = p.poll()
                if rc is None:
                    continue
                fh.close()
                secs = time.monotonic() - t0
                where = f"local, GPU {slots[s]}" if slots[s] is not None else "local, CPU"
                _record(study_dir, job, rc, secs, where)
                (done if rc == 0 else failed).add(job.id)
                progress.finished(job, rc, secs)
                del running[s]
                free.append(s)
                free.sort()
    except KeyboardInterrupt:
        for p, _, _, _ in running.values():
            p.terminate()
        raise
    left = [j.id for j in todo]
    if stopped and left:
        log(f"time budget reached: {len(left)} job(s) left; rerun with --resume to continue")
    return {"done": len(done), "failed": sorted(failed), "left": left}


def _ray_task():
    """The Ray task body, built as a closure so Ray pickles it by value (the workers need
    not import this module): run the job's command line, logging to its log file."""

    def task(argv: list[str], log_path: str, env_extra: dict) -> tuple[int, float, str]:
        import os
        import socket
        import subprocess
        import time

        env = dict(os.environ)
        pp = env_extra.get("PYTHONPATH")
        if pp:
            env["PYTHONPATH"] = pp + os.pathsep + env.get("PYTHONPATH", "")
        gpu = env.get("CUDA_VISIBLE_DEVICES", "")
        t0 = time.monotonic()
        with open(log_path, "w") as fh:
            fh.write("$ " + " ".join(argv) + "\n")
            fh.flush()
            rc = subprocess.call(argv, stdout=fh, stderr=subprocess.STDOUT, env=env)
        where = f"ray {socket.gethostname()}" + (f", GPU {gpu}" if gpu else ", CPU")
        return rc, time.monotonic() - t0, where

    return task


def run_ray(
    study_dir: Path,
    jobs: list[Job],
    address: str,
    workers: int | None = None,
    time_budget: float | None = None,
    log: Callable[[str], None] = print,
) -> dict:
    """Run the unfinished jobs as Ray tasks: on the cluster at `address`, or on a local one
    started here when address is "local" (`workers` CPUs, default all). One GPU per job
    when the cluster has GPUs, else one CPU. The study directory must be on a filesystem
    every node sees (the jobs write their outputs there); the head writes done.json."""
    try:
        import ray
    except ImportError as exc:
        raise SpecError("--ray needs the 'ray' package: pip install 'dronesim[ray]'") from exc
    study_dir = Path(study_dir).resolve()
    started_here = False
    if not ray.is_initialized():
        if address == "local":
            kw = {"num_cpus": workers} if workers else {}
            gpus = detect_gpus()
            if gpus:
                kw["num_gpus"] = len(gpus)
            ray.init(include_dashboard=False, log_to_driver=False, **kw)
        else:
            try:
                ray.init(address=address, log_to_driver=False)
            except Exception as exc:  # unreachable head, version mismatch: one line
                msg = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
                raise SpecError(
                    f"--ray {address}: cannot join the cluster ({type(exc).__name__}: {msg})"
                ) from exc
        started_here = True
    try:
        res = ray.cluster_resources()
        ngpu = int(res.get("GPU", 0))
        slots = ngpu if ngpu else int(res.get("CPU", 1))
        opts = {"num_gpus": 1, "num_cpus": 1} if ngpu else {"num_cpus": 1}
        task = ray.remote(**opts)(_ray_task())
        env_extra = {"PYTHONPATH": str(REPO_ROOT)}
        done = {j.id for j in jobs if is_done(study_dir, j)}
        todo = [j for j in jobs if j.id not in done]
        progress = Progress(len(jobs), len(done), slots, log)
        log(
            f"study {study_dir}: {len(jobs)} jobs, {len(done)} finished before, {len(todo)} "
            f"to run on Ray ({slots} {'GPU' if ngpu else 'CPU'} slot(s))"
        )
        failed: set[str] = set()
        pending: dict = {}
        start = time.monotonic()
        stopped = False
        while todo or pending:
            for j in [j for j in todo if any(d in failed for d in j.deps)]:
                todo.remove(j)
                failed.add(j.id)
                log(f"job {j.id}: not run (a job it needs failed)")
            for j in [j for j in todo if _ready(j, done)]:
                if len(pending) >= slots:
                    break
                if not _budget_allows(start, time_budget, progress):
                    stopped = True
                    break
                argv = _launch_argv(study_dir, j, "cuda" if ngpu else "cpu")
                ref = task.remote(argv, str(job_dir(study_dir, j) / "log.txt"), env_extra)
                pending[ref] = j
                todo.remove(j)
            if stopped or not pending:
                if not pending:
                    break
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                job = pending.pop(ref)
                try:
                    rc, secs, where = ray.get(ref)
                except Exception as exc:  # a lost node, a killed worker
                    rc, secs, where = 1, 0.0, f"ray error: {type(exc).__name__}: {exc}"
                _record(study_dir, job, rc, secs, where)
                (done if rc == 0 else failed).add(job.id)
                progress.finished(job, rc, secs, f" ({where})")
        left = [j.id for j in todo]
        if stopped and left:
            log(f"time budget reached: {len(left)} job(s) left; rerun with --resume to continue")
        return {"done": len(done), "failed": sorted(failed), "left": left}
    finally:
        if started_here:
            ray.shutdown()


def _scalar(v) -> bool:
    return isinstance(v, (int, float, str, bool)) or v is None


def job_rows(study_dir: Path, job: Job) -> list[dict]:
    """The results of a finished job: out/summary.json as one row, or (attack-grid) one
    row per out/cells/*.json; scalar fields only."""
    out = job_dir(study_dir, job) / "out"
    sources = []
    if (out / "summary.json").exists():
        sources = [out / "summary.json"]
    elif (out / "cells").is_dir():
        sources = sorted((out / "cells").glob("*.json"))
    done = json.loads((job_dir(study_dir, job) / "done.json").read_text())
    base = {"job": job.id, "group": job.group, "command": job.command}
    base |= {k.lstrip("_"): v for k, v in job.axes.items()}
    base["seconds"] = round(done["seconds"], 2)
    rows = []
    for src in sources or [None]:
        row = dict(base)
        if src is not None:
            data = json.loads(src.read_text())
            if "key" in data:
                row["cell"] = data["key"]
            row |= {k: v for k, v in data.items() if _scalar(v) and k not in row}
        rows.append(row)
    return rows


def _cell(v) -> str:
    if isinstance(v, float):
        return f"{v:.4f}" if abs(v) < 1e4 else f"{v:.4g}"
    return "" if v is None else str(v)


def write_results(study_dir: Path, spec: dict, jobs: list[Job]) -> tuple[Path, Path]:
    """STUDY/results.csv (every finished job's rows, union of the fields) and
    STUDY/results.md (one table per group: the axes and the group's report fields)."""
    study_dir = Path(study_dir)
    rows = [r for j in jobs if is_done(study_dir, j) for r in job_rows(study_dir, j)]
    fields: list[str] = []
    for r in rows:
        fields += [k for k in r if k not in fields]
    csv_path, md_path = study_dir / "results.csv", study_dir / "results.md"
    tmp = csv_path.with_name("results.csv.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, csv_path)
    name = (spec.get("study") or {}).get("name", study_dir.name)
    n_done = sum(is_done(study_dir, j) for j in jobs)
    lines = [f"# Study {name}", "", f"{n_done} of {len(jobs)} jobs finished.", ""]
    for g in spec["group"]:
        gname = str(g.get("name") or g.get("command"))
        grows = [r for r in rows if r["group"] == gname]
        axes = [k.lstrip("_") for k in g.get("grid", {})]
        if any("cell" in r for r in grows):
            axes.append("cell")
        report = g.get("report") or [k for k in DEFAULT_REPORT if any(k in r for r in grows)]
        cols = axes + list(report) + ["seconds"]
        lines += [f"## {gname} (`dronesim {g['command']}`)", ""]
        if not grows:
            lines += ["no job finished yet", ""]
            continue
        lines += ["| " + " | ".join(cols) + " |", "|---" * len(cols) + "|"]
        for r in grows:
            cells = [_cell(r.get(c)) for c in cols[:-1]] + [f"{r['seconds']:.1f}"]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    tmp = md_path.with_name("results.md.tmp")
    tmp.write_text("\n".join(lines))
    os.replace(tmp, md_path)
    return csv_path, md_path

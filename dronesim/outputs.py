"""Safe `--out` handling shared by every writing command (`dronesim.cli` applies it).

Three modes:

- "dir": the command writes a results directory. It writes into a temporary directory
  beside --out (`.NAME.tmp-PID`), which is moved into place only when the command succeeds,
  so an error leaves no partial output. An --out that already holds results is refused
  unless --force (then replaced, also only on success).
- "file": the command writes a file (and files beside it, e.g. X.npy and X.json). They are
  written into a temporary directory beside it and moved into place on success; an
  existing file is refused unless --force; an --out that is a directory is refused.
- "inplace": a long job that checkpoints into --out and resumes from it (`train`,
  `attack-grid`). It writes in place (each file atomically); an --out holding another
  job's results (another command, or other settings) is refused unless --force (which
  clears it first).

In every mode a lock file beside --out (`.NAME.lock`, holding the pid) refuses a second job
on the same --out while the first runs, and temporaries left by killed jobs (dead pid) are
removed. Each results directory carries `.dronesim-job.json`: the command and the settings
that identify the job.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

from dronesim.errors import UserError

MARKER = ".dronesim-job.json"
"""File in a results directory naming the job that wrote it."""


def process_alive(pid: int) -> bool:
    """Whether process `pid` (> 0) exists on this machine."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _pid_suffix(name: str) -> int:
    try:
        return int(name.rsplit("-", 1)[1])
    except (IndexError, ValueError):
        return -1


def clean_stale(out: Path) -> list[Path]:
    """Remove temporaries of jobs on `out` whose process is gone (a SIGKILL leaves them):
    `.NAME.tmp-PID` / `.NAME.old-PID` beside it, `*.tmp` files inside it. Returns them."""
    removed = []
    parent = out.parent
    if parent.is_dir():
        for p in parent.glob(f".{out.name}.tmp-*"):
            if not process_alive(_pid_suffix(p.name)):
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
                removed.append(p)
        for p in parent.glob(f".{out.name}.old-*"):
            if not process_alive(_pid_suffix(p.name)):
                shutil.rmtree(p, ignore_errors=True)
                removed.append(p)
    if out.is_dir():
        for p in out.rglob("*.tmp"):
            if p.is_file():
                p.unlink(missing_ok=True)
                removed.append(p)
    return removed


@contextlib.contextmanager
def _lock(out: Path, option: str) -> Iterator[None]:
    lock = out.parent / f".{out.name}.lock"
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                pid = int(lock.read_text().strip() or -1)
            except (OSError, ValueError):
                pid = -1
            if process_alive(pid) and pid != os.getpid():
                raise UserError(
                    f"{option} {out} is in use by a running job (pid {pid}; lock {lock})"
                ) from None
            lock.unlink(missing_ok=True)  # stale: its job is gone
            continue
        with os.fdopen(fd, "w") as f:
            f.write(f"{os.getpid()}\n")
        break
    else:
        raise UserError(f"{option} {out}: cannot take the lock {lock}")
    try:
        yield
    finally:
        lock.unlink(missing_ok=True)


def _prepare_parent(out: Path, option: str) -> None:
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise UserError(f"{option} {out}: {out.parent} is a file, not a directory") from None
    except OSError as exc:
        raise UserError(f"{option} {out}: cannot create {out.parent} ({exc.strerror})") from None
    if not os.access(out.parent, os.W_OK | os.X_OK):
        raise UserError(f"{option} {out}: {out.parent} is not writable")


def read_marker(out: Path) -> dict | None:
    """The job marker of a results directory, or None (none, or unreadable)."""
    try:
        return json.loads((out / MARKER).read_text())
    except (OSError, ValueError):
        return None


def _describe(marker: dict | None) -> str:
    if not marker:
        return "results of another job"
    return f"results of another `dronesim {marker.get('command', '?')}` job"


def _differences(have: dict | None, want: dict) -> str:
    """' (other settings: a, b)' naming the job settings that differ, or ''."""
    if not have or have.get("command") != want.get("command"):
        return ""
    a, b = have.get("job") or {}, want.get("job") or {}
    diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    return f" (other settings: {', '.join(diff)})" if diff else ""


TEXT_SUFFIXES = (".json", ".md", ".csv", ".txt")
"""Outputs whose text may name the temporary path (configs, reports, logs)."""


def _repoint(tmp: Path, staged_path: Path, final: Path) -> None:
    """Replace the staged path by the final one in the text outputs under `tmp` (a saved
    config or report names --out, or a file inside it, as the command saw it)."""
    pairs = [(str(staged_path.resolve()), str(final.resolve())), (str(staged_path), str(final))]
    for f in tmp.rglob("*"):
        if f.suffix not in TEXT_SUFFIXES or not f.is_file():
            continue
        try:
            text = f.read_text()
        except (OSError, UnicodeDecodeError):
            continue
        new = text
        for a, b in pairs:
            new = new.replace(a, b)
        if new != text:
            f.write_text(new)


def _nonempty(out: Path) -> bool:
    return out.is_dir() and any(out.iterdir())


@contextlib.contextmanager
def staged(
    out,
    command: str,
    job: dict,
    *,
    mode: str = "dir",
    force: bool = False,
    option: str = "--out",
    adopt: str | None = None,
) -> Iterator[Path]:
    """Context for a command writing `out`: yields the path the command should write to
    (a temporary for "dir"/"file", `out` itself for "inplace"); see the module docstring.
    `job` (JSON-safe) identifies the job (compared for "inplace"). `adopt` ("inplace"): a
    directory without a job marker that holds this file is taken as this command's, written
    before markers existed (the command's own resume checks then decide)."""
    if mode not in ("dir", "file", "inplace"):
        raise ValueError(f"unknown output mode {mode!r}")
    out = Path(out)
    if str(out) in ("", "."):
        raise UserError(f"{option} must name a new directory or file, got {str(out)!r}")
    if mode == "file":
        if out.is_dir():
            raise UserError(f"{option} {out} is a directory; give a file path")
    elif out.exists() and not out.is_dir():
        raise UserError(f"{option} {out} is a file, not a directory")
    _prepare_parent(out, option)
    with _lock(out, option):
        clean_stale(out)
        marker = {"command": command, "job": job}
        if mode == "inplace":
            if _nonempty(out):
                have = read_marker(out)
                legacy = have is None and adopt is not None and (out / adopt).exists()
                if have != marker and not legacy:
                    if not force:
                        raise UserError(
                            f"{option} {out} holds {_describe(have)}{_differences(have, marker)}"
                            f"; --resume continues only the same job: pass --force to replace "
                            f"it or choose another {option}"
                        )
                    shutil.rmtree(out)
            out.mkdir(parents=True, exist_ok=True)
            (out / MARKER).write_text(json.dumps(marker, indent=2) + "\n")
            yield out
            return
        if mode == "file" and out.exists() and not force:
            raise UserError(f"{option} {out} exists; pass --force to replace it")
        if mode == "dir" and _nonempty(out) and not force:
            raise UserError(
                f"{option} {out} already holds {_describe(read_marker(out))}; pass --force "
                f"to replace them or choose another {option}"
            )
        tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        try:
            if mode == "file":
                yield tmp / out.name
                _repoint(tmp, tmp / out.name, out)
                _repoint(tmp, tmp, out.parent)  # files beside it (X.json)
                for p in sorted(tmp.iterdir()):
                    os.replace(p, out.parent / p.name)
            else:
                yield tmp
                _repoint(tmp, tmp, out)
                (tmp / MARKER).write_text(json.dumps(marker, indent=2) + "\n")
                old = out.parent / f".{out.name}.old-{os.getpid()}"
                if out.exists():
                    os.replace(out, old)
                os.replace(tmp, out)
                shutil.rmtree(old, ignore_errors=True)
        except OSError as exc:
            if exc.errno in (errno.EXDEV, errno.ENOTEMPTY):
                raise UserError(f"{option} {out}: cannot move the results into place") from exc
            raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

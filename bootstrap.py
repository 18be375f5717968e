#!/usr/bin/env python3
"""Set up `.venv` on a fresh machine (only python3 needed) and run a job in it.

    python3 bootstrap.py demo [ARGS]   # the end-to-end demo (writes out/demo/)
    python3 bootstrap.py test [ARGS]   # the test suite
    python3 bootstrap.py lint          # ruff check + ruff format --check
    python3 bootstrap.py run CMD ...   # any dronesim subcommand

The venv is created once; the project is installed editable with its `dev` extra.
A stamp file records the hash of pyproject.toml, so editing it re-installs.
"""

import hashlib
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / ("Scripts" if os.name == "nt" else "bin")
PY = BIN / "python"


def _ensure_venv() -> None:
    digest = hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()
    stamp = VENV / ".installed"
    if stamp.exists() and stamp.read_text().strip() == digest:
        return
    if not PY.exists():
        print("bootstrap: creating .venv", flush=True)
        subprocess.check_call([sys.executable, "-m", "venv", str(VENV)])
    print("bootstrap: installing the project and its pinned dependencies", flush=True)
    pip = [str(PY), "-m", "pip", "install", "-q", "--disable-pip-version-check"]
    # torch first and by exact version: a looser request pulls a multi-GB CUDA build.
    subprocess.check_call([*pip, "torch==2.13.0"])
    subprocess.check_call([*pip, "-e", f"{ROOT}[dev]"])
    stamp.write_text(digest)


def main(argv: list[str]) -> int:
    if not argv or argv[0] in {"-h", "--help"}:
        print(__doc__)
        return 0
    _ensure_venv()
    job, rest = argv[0], argv[1:]
    env = dict(os.environ)
    if job == "test":
        cmd = [str(PY), "-m", "pytest", *rest]
    elif job == "lint":
        rc = subprocess.call([str(BIN / "ruff"), "check", "."], cwd=ROOT)
        return rc or subprocess.call([str(BIN / "ruff"), "format", "--check", "."], cwd=ROOT)
    elif job == "demo":
        # The demo rewrites its own report (out/demo) on every run.
        cmd = [str(BIN / "dronesim"), "demo", *rest]
        if "--force" not in rest:
            cmd.append("--force")
    elif job == "run":
        cmd = [str(BIN / "dronesim"), *rest]
    else:
        print(f"bootstrap: unknown job {job!r} (demo, test, lint, run)", file=sys.stderr)
        return 2
    return subprocess.call(cmd, cwd=ROOT, env=env)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

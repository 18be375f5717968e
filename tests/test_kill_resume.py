"""SIGKILL at random points, then resume: `train` and `attack-grid` end bit-identical to an
uninterrupted run (tiny configs; the real CLI in fresh processes, as a user would run it).

Before the MicSynth transfers were computed on aligned bin blocks, a resumed `train`
differed from an uninterrupted one in 35 of 38 model tensors (the resumed process starts
with an empty transfer cache; see tests/test_synth_torch.py).
"""

import csv
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
MODEL = REPO / "assets" / "models" / "room_small.pt"

TRAIN = "train --room room --epochs 2 --spacing 0.5 --norient 2 --order 0 --batch 16".split()
"""Big enough for the modulation's bins to move between epochs (on a coarser grid the old
transfer cache happened to give identical runs)."""
GRID = [
    "attack-grid", "--model", str(MODEL), "--room", "room", "--betas", "0.1,1", "--gammas", "1",
    "--locations", "fixed", "--iterations", "2", "--max-samples", "4", "--order", "0",
]  # fmt: skip


def _start(argv):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen(
        [sys.executable, "-m", "dronesim", *argv],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


def _run(argv, timeout=600):
    p = _start(argv)
    _, err = p.communicate(timeout=timeout)
    assert p.returncode == 0, err[-2000:]


def _kill_at(argv, first: Path, pattern: str, delay: float):
    """Start the command; once a file matching `pattern` exists under `first` (its first
    checkpoint or cell: a resume then has something to continue from), SIGKILL it `delay`
    seconds later, if it is still running."""
    p = _start(argv)
    while p.poll() is None and not list(first.glob(pattern)):
        time.sleep(0.02)
    try:
        p.wait(timeout=delay)
    except subprocess.TimeoutExpired:
        p.send_signal(signal.SIGKILL)
        p.wait()
    p.stderr.close()


def _tensors(obj, prefix=""):
    if isinstance(obj, torch.Tensor):
        yield prefix, obj
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from _tensors(v, f"{prefix}/{k}")
    elif isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            yield from _tensors(v, f"{prefix}/{i}")


def _log(path):
    with open(path) as f:
        return [{k: v for k, v in r.items() if k != "epoch_s"} for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def train_reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "train"
    t0 = time.perf_counter()
    _run([*TRAIN, "--out", str(out)])
    return out, time.perf_counter() - t0


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2])
def test_train_killed_at_a_random_point_resumes_bit_identical(train_reference, tmp_path, seed):
    ref, wall = train_reference
    out = tmp_path / "train"
    delay = random.Random(seed).uniform(0.0, 0.5) * wall  # mid-epoch or mid-write
    _kill_at([*TRAIN, "--out", str(out)], out, "checkpoint.pt", delay)
    _run([*TRAIN, "--out", str(out), "--resume"])
    a = torch.load(ref / "model.pt", weights_only=True)
    b = torch.load(out / "model.pt", weights_only=True)
    ta, tb = dict(_tensors(a)), dict(_tensors(b))
    assert ta.keys() == tb.keys()
    differ = [k for k in ta if not torch.equal(ta[k], tb[k])]
    assert not differ, f"killed after {delay:.1f} s: {len(differ)} of {len(ta)} differ"
    assert _log(ref / "log.csv") == _log(out / "log.csv")
    assert not list(out.rglob("*.tmp")) and not list(tmp_path.glob(".train.*"))


def _cells(out):
    res = {}
    for p in sorted((out / "cells").glob("*.json")):
        d = json.loads(p.read_text())
        res[p.name] = {k: v for k, v in d.items() if not k.endswith("_seconds")}
    return res


@pytest.fixture(scope="module")
def grid_reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "grid"
    t0 = time.perf_counter()
    _run([*GRID, "--out", str(out)])
    return out, time.perf_counter() - t0


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1])
def test_attack_grid_killed_at_a_random_point_resumes_bit_identical(grid_reference, tmp_path, seed):
    ref, wall = grid_reference
    out = tmp_path / "grid"
    delay = random.Random(seed).uniform(0.0, 0.5) * wall
    _kill_at([*GRID, "--out", str(out)], out / "cells", "*.json", delay)
    _run([*GRID, "--out", str(out)])
    assert _cells(ref) == _cells(out), f"killed after {delay:.1f} s"
    assert (ref / "grid.csv").read_text() == (out / "grid.csv").read_text()
    assert not list(out.rglob("*.tmp")) and not list(tmp_path.glob(".grid.*"))

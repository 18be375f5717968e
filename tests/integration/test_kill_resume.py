"""SIGKILL at random points, then resume: `train`, `attack-grid`, the dataset generation
(`python -m attacks.distributed dataset`) and `naf fit` end bit-identical to an
uninterrupted run (tiny configs; the real CLI in fresh processes, as a user would run it).

Before the MicSynth transfers were computed on aligned bin blocks, a resumed `train`
differed from an uninterrupted one in 35 of 38 model tensors (the resumed process starts
with an empty transfer cache; see tests/acoustics/test_synth_torch.py).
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

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[2]
MODEL = REPO / "assets" / "models" / "room_small.pt"

TRAIN = "train --room room --epochs 2 --spacing 0.5 --norient 2 --order 0 --batch 16".split()
"""Big enough for the modulation's bins to move between epochs (on a coarser grid the old
transfer cache happened to give identical runs)."""
GRID = [
    "attack-grid", "--model", str(MODEL), "--room", "room", "--betas", "0.1,1", "--gammas", "1",
    "--locations", "fixed", "--iterations", "2", "--max-samples", "4", "--order", "0",
]  # fmt: skip


DATASET = [
    "dataset", "--nproc", "1", "--room", "room", "--order", "1", "--spacing", "0.5",
    "--norient", "2", "--batch", "8",
]  # fmt: skip
"""50 poses in 7 batches: a kill after the first batch usually lands mid-run. Order 1: in the
free field (order 0) every pose hears the same windows, so batches mixed up would pass."""


NAF = [
    "naf", "fit", "--room", "room", "--data", "ism", "--order", "1", "--geo-order", "1",
    "--train", "4,4", "--test", "2,2", "--steps", "750", "--batch", "16", "--rank", "4",
    "--width", "16", "--depth", "1", "--nfreq", "8",
]  # fmt: skip
"""A field fit checkpointing every 250 steps (acoustics.naf_fit's default), ~4 s of steps."""


def _start(argv, module="dronesim"):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen(
        [sys.executable, "-m", module, *argv],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


def _run(argv, timeout=600, module="dronesim"):
    p = _start(argv, module)
    _, err = p.communicate(timeout=timeout)
    assert p.returncode == 0, err[-2000:]


def _kill_at(argv, first: Path, pattern: str, delay: float, module="dronesim") -> bool:
    """Start the command; once a file matching `pattern` exists under `first` (its first
    checkpoint or cell: a resume then has something to continue from), SIGKILL it `delay`
    seconds later, if it is still running. Returns whether it was killed."""
    p = _start(argv, module)
    while p.poll() is None and not list(first.glob(pattern)):
        time.sleep(0.02)
    killed = False
    try:
        p.wait(timeout=delay)
    except subprocess.TimeoutExpired:
        p.send_signal(signal.SIGKILL)
        p.wait()
        killed = True
    p.stderr.close()
    return killed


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


@pytest.fixture(scope="module")
def dataset_reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "dataset"
    t0 = time.perf_counter()
    _run([*DATASET, "--out", str(out)], module="attacks.distributed")
    return out, time.perf_counter() - t0


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2])
def test_dataset_killed_at_a_random_point_resumes_bit_identical(dataset_reference, tmp_path, seed):
    from attacks.distributed import load_dataset

    ref, wall = dataset_reference
    out = tmp_path / "dataset"
    partial = out / ".partial-00000-of-00001"
    delay = random.Random(seed).uniform(0.0, 0.5) * wall
    argv = [*DATASET, "--out", str(out)]
    killed = _kill_at(argv, partial, "batch-*.npy", delay, module="attacks.distributed")
    # A kill can also land after the shard and manifest are written, while the process
    # cleans up and exits: then there is nothing to resume, only the rerun to check.
    killed = killed and not (out / "manifest.json").exists()
    if killed:
        kept = len(list(partial.glob("batch-*.npy")))
        assert kept >= 1
    res = subprocess.run(
        [sys.executable, "-m", "attacks.distributed", *argv],
        cwd=REPO,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    if killed:  # the rerun read back what the killed run finished, and computed the rest
        assert json.loads(res.stdout.strip().splitlines()[-1])["batches_resumed"] == kept
    pa, ma = load_dataset(ref)
    pb, mb = load_dataset(out)
    assert np.array_equal(pa, pb)
    assert np.array_equal(ma, mb), f"killed after {delay:.1f} s"
    assert (ref / "manifest.json").read_text() == (out / "manifest.json").read_text()
    assert not partial.exists() and not list(out.rglob("*.tmp*"))


def test_resumable_synth_reads_back_only_whole_batches_of_the_same_job(tmp_path):
    """The dataset's batch store: a batch is computed once and read back bit for bit; a
    leftover `.tmp` (a kill mid-write) is removed; another job's batches are cleared."""
    from attacks.cli_distributed import ResumableSynth

    calls = []

    def synth(poses, amplitudes):
        calls.append(poses.shape[0])
        return torch.sin(poses.sum(dim=1))[:, None, None] * torch.ones(1, 2, 5) + amplitudes

    d = tmp_path / "partial"
    poses = torch.tensor([[1.0, 2.0, 0.1], [1.5, 2.5, 0.2]], dtype=torch.float64)
    first = ResumableSynth(synth, d, {"order": 1})(poses, torch.tensor(0.25))
    assert first.dtype == torch.float32 and calls == [2]
    (d / "batch-0.tmp").write_bytes(b"half a batch")
    again = ResumableSynth(synth, d, {"order": 1})
    assert not list(d.glob("*.tmp"))
    assert torch.equal(again(poses, torch.tensor(0.25)), first) and calls == [2]
    assert again.reused == 1 and again.computed == 0
    assert torch.equal(again(poses[:1], torch.tensor(0.25)), first[:1])  # other poses: computed
    assert calls == [2, 1]
    other = ResumableSynth(synth, d, {"order": 2})  # another job: nothing reused
    assert len(list(d.glob("batch-*.npy"))) == 0
    other(poses, torch.tensor(0.25))
    assert calls == [2, 1, 2] and other.reused == 0


def _without_times(obj):
    """A field's metadata less its timings and its --out (which differ between the runs)."""
    if isinstance(obj, dict):
        return {k: _without_times(v) for k, v in obj.items() if "second" not in k and k != "out"}
    if isinstance(obj, list):
        return [_without_times(v) for v in obj]
    return obj


@pytest.fixture(scope="module")
def naf_reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "field.pt"
    t0 = time.perf_counter()
    _run([*NAF, "--out", str(out)])
    return out, time.perf_counter() - t0


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1])
def test_naf_fit_killed_at_a_random_point_resumes_bit_identical(naf_reference, tmp_path, seed):
    """`naf fit` already resumed from F.ckpt.pt (tests/acoustics/test_naf.py interrupts it
    in-process); here a SIGKILL at a random point after its first checkpoint, in a fresh
    process."""
    ref, wall = naf_reference
    out = tmp_path / "field.pt"
    delay = random.Random(seed).uniform(0.0, 0.3) * wall
    killed = _kill_at([*NAF, "--out", str(out)], tmp_path, "field.ckpt.pt", delay)
    res = subprocess.run(
        [sys.executable, "-m", "dronesim", *NAF, "--out", str(out)],
        cwd=REPO,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    if killed:  # it had written a checkpoint (atomically): the rerun continues from it
        assert "resuming from" in res.stdout
    a = torch.load(ref, weights_only=True)
    b = torch.load(out, weights_only=True)
    ta, tb = dict(_tensors(a)), dict(_tensors(b))
    assert ta.keys() == tb.keys()
    differ = [k for k in ta if not torch.equal(ta[k], tb[k])]
    assert not differ, f"killed after {delay:.1f} s: {len(differ)} of {len(ta)} differ"
    ja = _without_times(json.loads(ref.with_suffix(".json").read_text()))
    jb = _without_times(json.loads(out.with_suffix(".json").read_text()))
    assert ja == jb
    assert not list(tmp_path.glob("*.tmp*"))

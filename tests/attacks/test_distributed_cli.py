"""The CLI on the real parts: `python -m attacks.distributed pgd --nproc 2` against
`dronesim attack` in one process (room `room`, MicSynth at image order 0, 8 poses, a tiny
localizer checkpoint with A = 0, fixed speaker, 3 PGD iterations in float32), and
`dataset --nproc 2` against one process's MicSynth."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from attacks.checkpoint import CheckpointMeta, pose_digest, save_checkpoint
from attacks.evaluate import room_bbox
from attacks.localizer import Localizer, LocalizerConfig
from attacks.train import build_poses, default_mic_array, load_room
from dronesim.constants import FS, WINDOW

ROOT = Path(__file__).resolve().parents[2]
F32_REL = 1e-4
"""float32 end to end: the two runs differ only in how the split's gradient is summed
(two shard sums + an all-reduce in float64 vs one running sum), ~1e-7 relative per
gradient entry; Adam divides by sqrt(v) so three steps move the amplitudes by that
relative amount of the step (lr = 0.02 A), and the RMS errors follow; 1e-4 of the largest
amplitude / of the RMS bounds it with margin while any lost or doubled shard is O(1)."""


def _checkpoint(path: Path) -> None:
    room = load_room("room")
    torch.manual_seed(0)
    cfg = LocalizerConfig(window=WINDOW, nsub=8, width=16, layers=1, heads=2, ff=32)
    meta = CheckpointMeta(
        room=room.name,
        bbox=room_bbox(room),
        mic_array=tuple(tuple(r) for r in default_mic_array().tolist()),
        window=WINDOW,
        fs=float(FS),
        order=0,
        spacing=1.0,
        norient=2,
        pose_digest=pose_digest(build_poses(room, 1.0, 2)),
    )
    save_checkpoint(path, Localizer(cfg).eval(), meta, torch.zeros(4, 10, dtype=torch.float64))


def test_cli_pgd_two_processes_match_dronesim_attack(tmp_path):
    ck = tmp_path / "model.pt"
    _checkpoint(ck)
    common = ["--model", str(ck), "--room", "room", "--order", "0", "--spacing", "1.0"]
    common += ["--norient", "2", "--iterations", "3", "--beta", "1", "--gamma", "2"]
    common += ["--batch-size", "4", "--split", "all"]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    runs = {
        "dist": [sys.executable, "-m", "attacks.distributed", "pgd", "--nproc", "2"],
        "one": [sys.executable, "-m", "dronesim", "attack"],
    }
    out = {}
    for name, cmd in runs.items():
        d = tmp_path / name
        r = subprocess.run(
            cmd + common + ["--out", str(d)],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=240,
        )
        assert r.returncode == 0, r.stderr[-2000:]
        out[name] = (
            json.loads((d / "summary.json").read_text()),
            json.loads((d / "amplitudes.json").read_text()),
        )
    (s2, a2), (s1, a1) = out["dist"], out["one"]
    assert s2["world_size"] == 2 and s2["n_samples"] == s1["n_samples"] >= 8
    for k in ("clean_rms", "attacked_rms", "peak_beta_units", "power_gamma_units"):
        assert s2[k] == pytest.approx(s1[k], rel=F32_REL), k
    assert s2["attacked_rms"] != pytest.approx(s2["clean_rms"], rel=1e-3)  # it attacked
    a_dist, a_one = np.asarray(a2["a"]), np.asarray(a1["a"])
    np.testing.assert_allclose(a_dist, a_one, rtol=0, atol=F32_REL * np.abs(a_one).max())
    assert s2["budget_scale"]["amplitude"] == pytest.approx(
        s1["budget_scale"]["amplitude"], rel=1e-6
    )


def test_cli_dataset_two_processes_match_one(tmp_path):
    from attacks import distributed as D
    from attacks.train import build_signal_source

    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "attacks.distributed", "dataset", "--nproc", "2"]
    cmd += ["--room", "room", "--order", "0", "--spacing", "2.0", "--norient", "2"]
    cmd += ["--out", str(out), "--timeout", "60"]
    root = ROOT
    env = dict(os.environ, PYTHONPATH=str(root))
    r = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    poses, mic = D.load_dataset(out)
    room = load_room("room")
    ref_poses = build_poses(room, 2.0, 2)
    assert len(ref_poses) >= 2
    np.testing.assert_array_equal(poses, ref_poses)
    synth = build_signal_source(room, 0, WINDOW)
    with torch.no_grad():
        ref = synth(torch.as_tensor(ref_poses), torch.zeros(4, 10, dtype=torch.float64))
    # float32 storage: relative rounding 6e-8 of the window's peak.
    np.testing.assert_allclose(mic, ref.float().numpy(), rtol=0, atol=1e-6 * float(ref.abs().max()))
    # A bad option is a one-line error, exit 2.
    bad = subprocess.run(
        cmd[:4] + ["--nproc", "0", "--room", "room", "--out", str(tmp_path / "x")],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "nproc must be >= 1" in bad.stderr

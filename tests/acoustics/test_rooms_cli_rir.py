"""`dronesim rir` writes the RIR of acoustics.ism.rir and refuses points outside the room."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from acoustics import ism
from acoustics.rooms import load_room


def _run(*args):
    return subprocess.run(
        [sys.executable, "-m", "dronesim", "rir", *args],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[2],  # `-m` finds the packages from the repo root
    )


def test_rir_cli_writes_file(tmp_path):
    out = tmp_path / "h.npy"
    p = _run(
        "--room",
        "office",
        "--src",
        "1,1,1.5",
        "--mic",
        "4,3,1.5",
        "--order",
        "2",
        "--out",
        str(out),
    )
    assert p.returncode == 0, p.stderr
    h = np.load(out)
    want = ism.rir(load_room("office"), [1, 1, 1.5], [4, 3, 1.5], 2, 12000)
    np.testing.assert_array_equal(h, want)
    cfg = json.loads(out.with_suffix(".json").read_text())
    assert cfg["order"] == 2 and cfg["room"] == "office"


def test_rir_cli_outside_is_one_line_error(tmp_path):
    p = _run(
        "--room",
        "apartment",
        "--src",
        "2,7,1.5",
        "--mic",
        "4,3,1.5",
        "--out",
        str(tmp_path / "h.npy"),
    )
    assert p.returncode == 2
    assert "source [2.0, 7.0, 1.5] is outside room 'apartment'" in p.stderr
    assert "Traceback" not in p.stderr
    p = _run("--src", "1,1,1", "--mic", "1,1,9", "--out", str(tmp_path / "h.npy"))
    assert p.returncode == 2 and "microphone" in p.stderr

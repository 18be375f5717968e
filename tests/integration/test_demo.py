"""The end-to-end demo runs every stage and writes a report whose numbers come from the run."""

import json

import numpy as np
import pytest
from scipy.io import wavfile

from attacks import cli_demo
from dronesim.cli import main


def test_quick_demo_writes_report_with_computed_numbers(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--train", "--out", str(out)]) == 0
    report = (out / "report.md").read_text()
    for stage in ("flight", "listen", "train", "evaluate", "attack", "defend"):
        assert (out / stage).is_dir(), stage
    for wav in ("listen/mics.wav", "attack/speaker.wav", "attack/mics.wav"):
        assert (out / wav).stat().st_size > 1000, wav
        assert wavfile.read(out / wav)[1].dtype == np.float32, wav  # the one WAV format
    assert (out / "flight" / "path_in_room.png").stat().st_size > 1000
    attack = json.loads((out / "attack" / "summary.json").read_text())
    defend = json.loads((out / "defend" / "summary.json").read_text())
    evaluate = json.loads((out / "evaluate" / "summary.json").read_text())
    # The report quotes the computed figures, not typed-in ones.
    assert cli_demo._fmt(attack["attacked_rms"]) in report
    assert cli_demo._fmt(defend["recovered_rms"]) in report
    # One clean error: every stage measures the same metric on the same poses.
    assert evaluate["n"] == attack["n_samples"] == defend["n_samples"]
    assert evaluate["scaled_rms"] == pytest.approx(attack["clean_rms"], rel=1e-5)
    assert defend["clean_rms"] == pytest.approx(attack["clean_rms"], rel=1e-5)
    assert f"| clean | {cli_demo._fmt(attack['clean_rms'])} |" in report
    assert "scaled RMS" in report and "bounding box" in report  # its definition
    cfg = json.loads((out / "demo.json").read_text())
    assert set(cfg["steps"]) == {"fly", "listen", "train", "evaluate", "attack", "defend"}

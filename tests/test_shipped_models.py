"""The shipped localizer reproduces its recorded test error (assets/models/*_eval.json,
written by `dronesim evaluate` when the model was made; docs/localizer.md)."""

import json

import pytest

from assets import ASSETS_DIR
from dronesim.cli import main

# float32 inference: the same numbers up to summation order (BLAS kernel choice differs
# across CPUs); 1e-4 relative is ~1000 float32 ulps of accumulated rounding.
EVAL_RTOL = 1e-4


@pytest.mark.parametrize("room", ["room", "office", "apartment"])
def test_shipped_model_reproduces_recorded_error(room, tmp_path):
    model = ASSETS_DIR / "models" / f"{room}_small.pt"
    recorded = json.loads((ASSETS_DIR / "models" / f"{room}_small_eval.json").read_text())
    assert main(["evaluate", "--model", str(model), "--room", room, "--out", str(tmp_path)]) == 0
    got = json.loads((tmp_path / "summary.json").read_text())
    assert got["n"] == recorded["n"]
    assert got["rms_mean"] == pytest.approx(recorded["rms_mean"], rel=EVAL_RTOL)
    assert got["rms_std"] == pytest.approx(recorded["rms_std"], rel=EVAL_RTOL)

"""The attack / grid / defend glue on fixture inputs: files written, grid resume, defense."""

import json

import numpy as np
import pytest
import torch

from attacks.cli_attack import AttackInputs, parse_xy, run_attack, scale_xy
from attacks.cli_attack_grid import cell_key, grid_cells, run_cells, warm_start_for, write_tables
from attacks.cli_defend import defend
from attacks.perturbation import free_field_transfer
from attacks.pgd import PGDConfig
from dronesim.cli import main
from tests.attacks.test_attack_doubles import ROOM, TinyLocalizer, box_sdf, fit_tiny, scenario

N_WIN = 1536
"""3 revolutions: periodic content for the defense with period 512 (the basis's period)."""


@pytest.fixture(scope="module")
def inputs():
    poses, clean, yaw, truth, mics = scenario(N=12, n=N_WIN)
    model = fit_tiny(TinyLocalizer(N_WIN, stride=8), clean, yaw, truth)
    return AttackInputs(
        model=model,
        clean=clean,
        yaw=yaw,
        truth=truth,
        poses=poses,
        transfer=lambda idx, pos: free_field_transfer(pos.to(clean.dtype), mics[idx]),
        sdf=box_sdf,
        speaker=np.array([ROOM / 2, ROOM / 2, 0.3]),
        bbox=((0.0, 0.0), (ROOM, ROOM)),
        room="fixture-box",
        source="free-field fixture",
    )


def test_run_attack_writes_outputs_and_defend_recovers(inputs, tmp_path):
    cfg = PGDConfig(beta=1.0, gamma=2.0, iterations=8, patience=8, batch_size=12, lr=0.05)
    s = run_attack(inputs, cfg, tmp_path / "atk")
    for f in (
        "summary.json",
        "config.json",
        "amplitudes.json",
        "speaker.wav",
        "mics.wav",
        "mics_clean.wav",
        "heatmap.png",
        "errors.npz",
    ):
        assert (tmp_path / "atk" / f).exists(), f
    on_disk = json.loads((tmp_path / "atk" / "summary.json").read_text())
    assert on_disk["attacked_rms"] == pytest.approx(s["attacked_rms"])
    assert s["attacked_rms"] > s["clean_rms"]
    amps = json.loads((tmp_path / "atk" / "amplitudes.json").read_text())
    a = torch.tensor(amps["a"], dtype=inputs.clean.dtype)
    for method in ("paper", "fast"):
        d = defend(inputs, a, None, np.array(s["speaker"]), method, tmp_path / method, period=512)
        if method == "fast":  # exact: the clean error comes back
            assert d["recovered_rms"] == pytest.approx(d["clean_rms"], abs=1e-4)
        else:
            # paper leaves δ = σ(0) in every sample (its windows are exactly clean + σ(0):
            # `verify_literal_loop_max_dev` below); how much δ costs depends on the model and
            # on the attack's strength, so only require that it removes most of the damage.
            assert d["recovered_rms"] < 0.5 * d["attacked_rms"]
        assert (tmp_path / method / "heatmap.png").exists()
    assert d["latency_cycles"] == 4 and (tmp_path / "paper" / "delta.png").exists()
    paper = json.loads((tmp_path / "paper" / "summary.json").read_text())
    assert paper["latency_cycles"] == 512
    assert paper["verify_literal_loop_max_dev"] < 1e-4  # float32 windows
    sync = defend(
        inputs,
        a,
        None,
        np.array(s["speaker"]),
        "fast",
        tmp_path / "sync",
        attacker="synchronized",
        period=512,
    )
    assert sync["recovered_rms"] == pytest.approx(sync["attacked_rms"], rel=1e-4)


def test_grid_resumes_without_redoing_finished_cells(tmp_path):
    calls = []

    def fake_cell(cell):
        calls.append(cell)
        if len(calls) == 3:
            raise RuntimeError("crash mid-grid")
        loc, b, g, s = cell
        return {
            "clean_rms": 0.05,
            "attacked_rms": 0.05 + b * g,
            "clean_err_mean": 0.04,
            "clean_err_std": 0.01,
            "attacked_err_mean": b,
            "attacked_err_std": g,
        }

    cells = grid_cells((0.1, 1.0), (0.5, 2.0), ("fixed",), noise_table=False)
    with pytest.raises(RuntimeError):
        run_cells(cells, fake_cell, tmp_path, log=lambda *_: None)
    done = sorted(p.name for p in (tmp_path / "cells").glob("*.json"))
    assert len(done) == 2 and not list((tmp_path / "cells").glob("*.tmp"))
    calls.clear()
    res = run_cells(cells, fake_cell, tmp_path, log=lambda *_: None)
    assert calls == cells[2:]  # the two finished cells were not rerun
    assert len(res) == 4
    write_tables(res, tmp_path, (0.1, 1.0), (0.5, 2.0), ("fixed",))
    md = (tmp_path / "grid.md").read_text()
    assert "fixed speaker" in md and f"{0.05 + 2.0:.4f}" in md
    assert (tmp_path / "grid.png").exists() and (tmp_path / "grid.csv").exists()
    assert cell_key("fixed", 0.1, 2.0, 0.0) in (tmp_path / "grid.csv").read_text()


def test_noise_table_cells():
    cells = grid_cells((1.0,), (2.0,), ("fixed",), noise_table=True)
    assert ("fixed", 0.5, 0.5, 0.075) in cells and len(cells) == 1 + 15


def test_parse_and_scale_target():
    assert parse_xy("1.5,2") == (1.5, 2.0)
    with pytest.raises(ValueError, match="x,y"):
        parse_xy("1.5")
    assert scale_xy((2.5, 1.0), ((0, 0), (5, 4))) == (0.5, 0.25)


def test_recover_defense_does_not_change_the_attack(inputs, tmp_path):
    """Regression: `attack-grid --defend` passed the defense into PGD, so the grid's
    "attacked" cells were attacks through the defense (weaker) and its recovered table was
    empty. `recover` is applied only after the attack is found: the attack equals the one
    run without it, and the recovered errors are reported."""
    from attacks.defense import paper_defense_map

    cfg = PGDConfig(beta=1.0, gamma=2.0, iterations=4, patience=5, batch_size=6, seed=1)
    plain = run_attack(inputs, cfg, tmp_path / "plain", write_media=False)
    rec = run_attack(inputs, cfg, tmp_path / "rec", write_media=False, recover=paper_defense_map)
    assert rec["attacked_rms"] == plain["attacked_rms"]
    assert rec["defense_known_to_attacker"] is False
    assert {"defended_rms", "defended_err_mean", "defended_err_std"} <= set(rec)
    res = {cell_key("fixed", 1.0, 2.0, 0.0): rec | {"cell": ["fixed", 1.0, 2.0, 0.0]}}
    write_tables(res, tmp_path, (1.0,), (2.0,), ("fixed",))
    assert f"{rec['defended_rms']:.4f}" in (tmp_path / "grid.md").read_text()


def test_warm_start_picks_the_strongest_cell_inside_the_budget(tmp_path):
    """warm_start_for: same speaker mode, β' ≤ β and γ' ≤ γ (not the cell itself), noise
    equal or none, the largest attacked RMS (smallest target RMS when targeted)."""
    cells = {
        ("fixed", 0.1, 0.5, 0.0): dict(attacked_rms=0.20, target_rms=0.5),
        ("fixed", 0.5, 0.5, 0.0): dict(attacked_rms=0.30, target_rms=0.6),
        ("fixed", 0.5, 2.0, 0.0): dict(attacked_rms=0.90, target_rms=0.1),  # γ too large
        ("optimized", 0.1, 0.5, 0.0): dict(attacked_rms=0.95, target_rms=0.1),  # other mode
        ("fixed", 0.1, 0.25, 0.05): dict(attacked_rms=0.99, target_rms=0.05),  # other noise
    }
    (tmp_path / "cells").mkdir()
    for cell, r in cells.items():
        key = cell_key(*cell)
        (tmp_path / "cells" / f"{key}.json").write_text(json.dumps(r | {"cell": cell, "key": key}))
        (tmp_path / "runs" / key).mkdir(parents=True)
        (tmp_path / "runs" / key / "amplitudes.json").write_text("{}")
    got = warm_start_for(("fixed", 1.0, 1.0, 0.0), tmp_path)
    assert got == tmp_path / "runs" / cell_key("fixed", 0.5, 0.5, 0.0)
    got = warm_start_for(("fixed", 1.0, 1.0, 0.0), tmp_path, targeted=True)
    assert got == tmp_path / "runs" / cell_key("fixed", 0.1, 0.5, 0.0)
    assert warm_start_for(("fixed", 0.1, 0.5, 0.0), tmp_path) is None  # only itself fits
    assert warm_start_for(("fixed", 0.5, 0.5, 0.1), tmp_path) == tmp_path / "runs" / cell_key(
        "fixed", 0.5, 0.5, 0.0
    )
    # An optimized cell may start from a fixed one, of its own budget too (feasible there);
    # a fixed cell never from an optimized one (its speaker moved).
    got = warm_start_for(("optimized", 0.5, 0.5, 0.0), tmp_path)
    assert got == tmp_path / "runs" / cell_key("optimized", 0.1, 0.5, 0.0)  # 0.95: strongest
    got = warm_start_for(("optimized", 0.1, 0.5, 0.0), tmp_path)
    assert got == tmp_path / "runs" / cell_key("fixed", 0.1, 0.5, 0.0)  # same budget, fixed
    assert warm_start_for(("optimized", 0.1, 0.25, 0.0), tmp_path) is None


def test_warm_started_attack_is_at_least_its_start(inputs, tmp_path):
    """run_attack(warm_start=DIR) starts from DIR's amplitudes (a smaller budget): the larger
    budget ends at least as strong and names its start; the CLI refuses a directory that is
    not an attack, or of the other basis, by name."""
    small = PGDConfig(beta=0.1, gamma=0.25, iterations=8, patience=8, batch_size=12, lr=0.05)
    s0 = run_attack(inputs, small, tmp_path / "small", write_media=False)
    big = PGDConfig(beta=1.0, gamma=2.0, iterations=2, patience=1, batch_size=12, lr=0.05)
    s1 = run_attack(inputs, big, tmp_path / "big", write_media=False, warm_start=tmp_path / "small")
    assert s1["warm_start"] == "small"
    assert s1["attacked_rms"] >= s0["attacked_rms"] * (1 - 1e-6)
    base = ["attack", "--model", "m.pt", "--room", "room", "--beta", "1", "--gamma", "2"]
    assert main([*base, "--warm-start", str(tmp_path), "--out", str(tmp_path / "x")]) == 2
    sincos = [*base, "--basis", "sincos", "--warm-start", str(tmp_path / "small")]
    assert main([*sincos, "--out", str(tmp_path / "y")]) == 2


def test_uniform_split_is_held_out_poses_of_any_size():
    """--split uniform:N[:SEED]: acoustics.rooms.uniform_poses with the checkpoint's yaws
    (a held-out set of any size, e.g. the paper's 12 575); --max-samples still caps it."""
    from acoustics.rooms import load_room, uniform_poses
    from attacks.checkpoint import CheckpointMeta, read_checkpoint
    from attacks.problem import parse_split, select_poses
    from attacks.train_config import TrainConfig

    meta = CheckpointMeta.from_dict(read_checkpoint("assets/models/room_small.pt")["meta"])
    room = load_room("room")
    got = select_poses(room, meta, TrainConfig(), "uniform:40:1")
    np.testing.assert_array_equal(got, uniform_poses(room, 40, 1, norient=meta.norient))
    assert select_poses(room, meta, TrainConfig(), "uniform:40", max_samples=10).shape == (10, 3)
    assert parse_split("uniform:12575") == ("uniform", 12575, 0)
    assert parse_split("test") == "test"
    for bad in ("uniform", "uniform:x", "uniform:0", "uniform:1:2:3", "grid", "uniform:5:y"):
        with pytest.raises(ValueError, match="uniform:N"):
            parse_split(bad)


def test_evaluate_on_a_uniform_split(tmp_path):
    """`dronesim evaluate --split uniform:N`: the shipped room model at N poses off its grid."""
    out = tmp_path / "E"
    argv = ["evaluate", "--model", "assets/models/room_small.pt", "--room", "room", "--split",
            "uniform:4:7", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["n"] == 4 and s["split"] == "uniform:4:7" and 0 < s["rms_mean"] < 0.2


def test_attack_grid_on_a_uniform_split_records_its_samples(tmp_path):
    out = tmp_path / "G"
    argv = ["attack-grid", "--model", "assets/models/room_small.pt", "--room", "room",
            "--split", "uniform:4", "--betas", "1", "--gammas", "2", "--locations", "fixed",
            "--iterations", "1", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    rec = json.loads((out / "inputs.json").read_text())
    assert rec["split"] == "uniform:4" and rec["n_samples"] == 4 and rec["order"] == 1
    cell = json.loads(next((out / "cells").glob("*.json")).read_text())
    assert cell["n_samples"] == 4

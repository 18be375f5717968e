"""The public Python API (docs/api.md): the quick start, the package re-exports, and the
parts of a tool that talks (progress bars, quiet Warp, --help with defaults)."""

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


def _env(**extra):
    env = dict(os.environ, PYTHONPATH=str(ROOT), **extra)
    env.pop("DRONESIM_VERBOSE", None)
    return env | extra


def test_quickstart_runs_within_a_minute_and_reports_the_three_errors():
    text = (ROOT / "examples" / "quickstart.py").read_text()
    assert len(text.splitlines()) <= 30
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "quickstart.py")],
        capture_output=True,
        text=True,
        env=_env(),
        timeout=60,  # the goal: within 60 s on 2 cores
    )
    assert proc.returncode == 0, proc.stderr
    lines = {ln.split()[0]: ln for ln in proc.stdout.splitlines() if ln.strip()}
    rms = {k: float(lines[k].split()[-1]) for k in ("clean", "attacked", "recovered")}
    assert rms["attacked"] > 2 * rms["clean"]  # the attack works ...
    assert rms["recovered"] == pytest.approx(rms["clean"], abs=1e-4)  # ... the defense undoes it
    assert "Warp" not in proc.stderr  # no banner without --verbose
    assert time.perf_counter() - t0 < 60
    # The README's first Python code block is the quick start itself (after the two
    # set-up commands the README starts with).
    readme = (ROOT / "README.md").read_text()
    first = readme.split("```python\n", 1)[1].split("```", 1)[0]
    assert first.strip() == text.strip()


def test_import_dronesim_is_light_and_its_api_imports_no_torch():
    code = (
        "import sys, dronesim; assert 'mujoco' not in sys.modules and 'torch' not in sys.modules;"
        "dronesim.fly; dronesim.load_schedule('sines'); assert 'torch' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True, env=_env())


@pytest.mark.parametrize(
    "package, names",
    [
        ("dronesim", ["fly", "load_schedule", "check_schedule", "run_episode", "load_quadrotor"]),
        ("acoustics", ["load_room", "ROOM_NAMES", "listen", "pose_grid", "write_wav"]),
        (
            "attacks",
            ["AttackProblem", "AttackResult", "load_localizer", "PGDConfig", "pgd_config"]
            + ["train", "train_localizer", "prepare_training"],
        ),
    ],
)
def test_each_package_exports_its_documented_api(package, names):
    import importlib

    mod = importlib.import_module(package)
    for name in names:
        assert name in mod.__all__ and getattr(mod, name) is not None, (package, name)
        assert f"`{name}" in mod.__doc__, f"{package}.__doc__ does not document {name}"
    api_md = (ROOT / "docs" / "api.md").read_text()
    assert all(f"`{package}.{n}" in api_md for n in names), package
    with pytest.raises(AttributeError):
        mod.no_such_name  # noqa: B018


def test_fly_hovers_in_a_room_and_refuses_a_start_outside():
    import acoustics
    import dronesim

    room = acoustics.load_room("room")
    log = dronesim.fly("none", duration=0.2, room=room)
    centre = 0.5 * (room.floor.min(0) + room.floor.max(0))
    np.testing.assert_allclose(log.pos[0, :2], centre, atol=1e-9)
    assert np.abs(log.pos - log.pos[0]).max() < 0.01  # a hover
    with pytest.raises(ValueError, match="outside the room"):
        dronesim.fly("none", duration=0.2, room=room, start=(9.0, 9.0, 1.5))
    with pytest.raises(ValueError, match="Room object"):
        dronesim.fly("none", duration=0.2, room="room")


def test_listen_with_the_learned_schedule_is_what_the_localizer_was_trained_on(shipped_model):
    """acoustics.listen(schedule = the checkpoint's SineSchedule(A)) against MicSynth with A:
    two routes (flight schedule -> shaft angles -> numpy synthesis; torch modulation bins)
    of the same sound. Tolerance: listen keeps the bins holding all but 1e-8 of the energy
    (propagate.DEFAULT_ENERGY_FRACTION), MicSynth all: ~1e-4 of the peak."""
    import torch

    import acoustics
    import attacks
    from dronesim.constants import P

    loc = attacks.load_localizer(shipped_model, room="room")
    room = acoustics.load_room("room")
    pose = (1.5, 3.0, 0.4)
    y = acoustics.listen(room, pose, loc.modulation_schedule(), order=1, window=P)
    synth = acoustics.MicSynth(room, acoustics.load_source_model(), 1, window=P)
    w = synth(torch.tensor([pose], dtype=torch.float64), loc.amplitudes).double().numpy()[0]
    assert np.abs(y - w).max() < 1e-3 * np.abs(w).max()
    zero = acoustics.listen(room, pose, "none", order=1, window=P)
    assert np.abs(zero - w).max() > 0.05 * np.abs(w).max()  # the modulation is audible


@pytest.fixture(scope="module")
def problem():
    """AttackProblem on the free-field fixture of tests/attacks/test_attack_cli.py (tiny model)."""
    from attacks import AttackInputs, AttackProblem
    from attacks.perturbation import free_field_transfer
    from tests.attacks.test_attack_cli import N_WIN
    from tests.attacks.test_attack_doubles import ROOM, TinyLocalizer, box_sdf, fit_tiny, scenario

    poses, clean, yaw, truth, mics = scenario(N=12, n=N_WIN)
    model = fit_tiny(TinyLocalizer(N_WIN, stride=8), clean, yaw, truth)
    inputs = AttackInputs(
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
    return AttackProblem(inputs)


def test_attack_problem_attack_and_defend_on_plain_inputs(problem, tmp_path, capsys, monkeypatch):
    from attacks import PGDConfig
    from attacks.heatmap import scaled_rms

    monkeypatch.setenv("DRONESIM_PROGRESS", "1")  # the bar, even though stderr is captured
    cfg = PGDConfig(beta=1.0, gamma=2.0, iterations=4, patience=4, batch_size=12, lr=0.05)
    result = problem.attack(cfg, out=tmp_path / "a", progress=True)
    err = capsys.readouterr().err
    assert "PGD" in err and "4/4" in err and "iter" in err  # one tick per iteration
    assert result.attacked_rms > result.clean_rms
    # One metric: the result's figures are the scaled RMS of its per-sample errors.
    assert result.clean_rms == pytest.approx(scaled_rms(result.clean_err), rel=1e-6)
    assert result.attacked_rms == pytest.approx(scaled_rms(result.attacked_err), rel=1e-6)
    np.testing.assert_allclose(problem.clean_errors(), result.clean_err, rtol=1e-6)
    d = problem.defend(result, method="fast", period=512)
    assert d.recovered_rms == pytest.approx(d.clean_rms, abs=1e-4)
    assert d.clean_rms == pytest.approx(result.clean_rms, rel=1e-6)
    p = problem.defend(result, method="paper", period=512)
    assert p.recovered_rms < p.attacked_rms
    assert (tmp_path / "a" / "summary.json").exists() and (tmp_path / "a" / "inputs.json").exists()


def test_attack_wavs_are_float32_at_the_stated_full_scale(problem, tmp_path):
    """mics_clean.wav · mics_wav_pa_per_unit gives back the clean window [Pa] (float32
    rounding only), and the attacked one differs from it by the perturbation."""
    import json

    from scipy.io import wavfile

    from attacks import PGDConfig

    cfg = PGDConfig(beta=1.0, gamma=2.0, iterations=2, patience=2, batch_size=12)
    problem.attack(cfg, out=tmp_path)
    s = json.loads((tmp_path / "summary.json").read_text())
    i0 = int(np.argmin(np.abs(problem.inputs.poses[:, :2] - s["mics_wav_pose"][:2]).sum(1)))
    fs, clean = wavfile.read(tmp_path / "mics_clean.wav")
    _, att = wavfile.read(tmp_path / "mics.wav")
    assert clean.dtype == att.dtype == np.float32 and fs == 12000
    g = s["mics_wav_pa_per_unit"]
    want = problem.inputs.clean[i0].numpy().T
    assert np.abs(clean * g - want).max() <= 2.0**-23 * g
    assert np.abs(att - clean).max() > 1e-4  # the speaker is in the attacked file
    assert np.abs(att).max() <= 1.0  # the shared full scale fits the louder (attacked) file


def test_help_shows_defaults_room_and_schedule_names():
    from dronesim.cli import main

    def help_of(*argv):
        with pytest.raises(SystemExit):
            main([*argv, "--help"])

    import contextlib
    import io

    for argv, wants in [
        (["attack"], ["(default: 100)", "room, office, apartment", "{sine,sincos}"]),
        (["listen"], ["sines, shift:J", "(default: 6)", "room, office, apartment"]),
        (["train"], ["(default: 0.05)", "room, office, apartment"]),
        (["attack-grid"], ["(default: 0.01,0.1,0.5,1)", "(default: fixed,optimized)"]),
        (["schedule", "check"], ["nshift:J"]),
    ]:
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            help_of(*argv)
        text = " ".join(buf.getvalue().split())  # help lines wrap anywhere
        for w in wants:
            assert w in text, (argv, w)


def test_every_option_of_every_command_has_help_and_shows_its_default():
    """Every option of every `dronesim` command (nested ones too) and of the distributed
    jobs has a help text, and its --help line gives the default (dronesim.cli.HelpFormatter:
    appended unless the text states it, or there is none: None, False, [])."""
    import argparse
    import importlib

    from attacks.cli_distributed import build_parser
    from dronesim.cli import SUBCOMMANDS, HelpFormatter

    def walk(prog, p):
        yield prog, p
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, child in a.choices.items():
                    yield from walk(f"{prog} {name}", child)

    tops = [("python -m attacks.distributed", build_parser())]
    for name, (module, _) in SUBCOMMANDS.items():
        p = argparse.ArgumentParser(prog=f"dronesim {name}", formatter_class=HelpFormatter)
        importlib.import_module(module).add_arguments(p)
        tops.append((f"dronesim {name}", p))
    bad = []
    for top in tops:
        for prog, p in walk(*top):
            for a in p._actions:
                if isinstance(a, argparse._HelpAction | argparse._SubParsersAction):
                    continue
                opt = "/".join(a.option_strings) or a.dest
                if not a.help:
                    bad.append(f"{prog} {opt}: no help text")
                    continue
                text = HelpFormatter(prog)._get_help_string(a)
                d = a.default
                empty = d is None or d is False or (isinstance(d, tuple | list) and not d)
                if not (empty or "default" in text.lower()):
                    bad.append(f"{prog} {opt}: default {d!r} not shown")
    assert not bad, bad


def test_distributed_help_keeps_its_layout():
    out = subprocess.run(
        [sys.executable, "-m", "attacks.distributed", "--help"],
        capture_output=True,
        text=True,
        env=_env(),
        check=True,
    ).stdout
    assert "\n    torchrun --nproc_per_node 4" in out  # the synopsis is not reflowed
    assert "\n- dataset:" in out


def test_warp_banner_only_with_verbose():
    code = "import acoustics.propagate"
    quiet = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=_env(), check=True
    )
    loud = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env=_env(DRONESIM_VERBOSE="1"),
        check=True,
    )
    assert "Warp" not in quiet.stdout + quiet.stderr
    assert "Warp 1." in loud.stdout + loud.stderr


def test_heatmap_cells_and_titles_use_the_scaled_rms(tmp_path):
    from attacks.heatmap import error_heatmap, position_grid, sample_errors

    rng = np.random.default_rng(0)
    xy = np.array([(x, y) for x in (0.5, 1.0, 1.5) for y in (0.5, 1.0)])
    poses = np.array([(*p, yaw) for p in xy for yaw in (0.0, np.pi)])
    pred, truth = rng.random((12, 2)), rng.random((12, 2))
    e = sample_errors(pred, truth)
    np.testing.assert_allclose(e, np.sqrt(((pred - truth) ** 2).mean(1)), rtol=1e-12)
    _, _, grid = position_grid(poses, e, reduce="rms")
    assert grid[0, 0] == pytest.approx(np.sqrt((e[:2] ** 2).mean()), rel=1e-12)  # (0.5, 0.5)
    rms = error_heatmap(poses, {"a": e, "b": 2 * e}, (0, 0, 2, 1.5), tmp_path / "h.png")
    assert rms["a"] == pytest.approx(float(np.sqrt(((pred - truth) ** 2).mean())), rel=1e-12)
    assert rms["b"] == pytest.approx(2 * rms["a"], rel=1e-12)
    assert (tmp_path / "h.png").stat().st_size > 1000

"""`dronesim study`: spec expansion, resumable local runs, the time budget, dependencies,
results tables, and the same study on a local Ray cluster (CPU jobs)."""

import csv
import json
import os

import pytest

from dronesim.cli import main
from dronesim.study import SpecError, _job_env, _launch_argv, detect_gpus, expand, load_spec

RIR = {"room": "room", "mic": "2,2,1.5", "order": 1, "out": "{out}/h.npy"}
"""Fixed arguments of a cheap job (`dronesim rir`, ~2 s: imports Warp only)."""


def _spec(tmp_path, groups, name="spec.json"):
    path = tmp_path / name
    path.write_text(json.dumps({"study": {"name": "t"}, "group": groups}))
    return path


def _rir_group(srcs=("1,1,1", "3,3,1"), seeds=(0,)):
    return {
        "name": "rir",
        "command": "rir",
        "args": RIR,
        "grid": {"src": list(srcs), "_seed": list(seeds)},
    }


def test_expand_grid_ids_templates_and_dependencies(tmp_path):
    spec = {
        "group": [
            {
                "name": "atk",
                "command": "attack",
                "args": {"model": "m.pt", "room": "room", "optimize_location": False},
                "grid": {"beta": [0.1, 1.0], "gamma": [2.0], "seed": [0, 1]},
            },
            {
                "name": "def",
                "command": "defend",
                "args": {"attack": "{job:atk}", "method": "{_m}", "device": "auto"},
                "grid": {"beta": [0.1, 1.0], "gamma": [2.0], "seed": [0, 1], "_m": ["fast"]},
            },
        ]
    }
    jobs = expand(spec, tmp_path)
    assert [j.id for j in jobs[:4]] == [
        "atk_beta0.1_gamma2_seed0",
        "atk_beta0.1_gamma2_seed1",
        "atk_beta1_gamma2_seed0",
        "atk_beta1_gamma2_seed1",
    ]
    assert jobs[0].argv == [
        "--beta", "0.1", "--gamma", "2", "--seed", "0", "--model", "m.pt", "--room", "room",
        "--out", str(tmp_path / "jobs" / jobs[0].id / "out"),
    ]  # fmt: skip
    d = jobs[5]  # def, beta 0.1, seed 1
    assert d.deps == ["atk_beta0.1_gamma2_seed1"]
    assert str(tmp_path / "jobs" / "atk_beta0.1_gamma2_seed1" / "out") in d.argv
    assert d.argv[d.argv.index("--method") + 1] == "fast"
    assert "--m" not in d.argv  # "_" axes only name the job
    assert d.command_line("cuda")[d.command_line("cuda").index("--device") + 1] == "cuda"
    assert d.command_line("cpu")[d.command_line("cpu").index("--device") + 1] == "cpu"


@pytest.mark.parametrize(
    "group, message",
    [
        ({"command": "nosuch"}, "is not a dronesim subcommand"),
        ({"command": "study"}, "is not a dronesim subcommand"),
        ({"command": "rir", "args": {"room": "{nope}"}}, "template {nope} names no axis"),
        ({"command": "rir", "args": {"room": "{job:zz}"}}, "names no earlier group"),
        ({"command": "rir", "grid": {"order": []}}, "must be a non-empty list"),
        ({"command": "rir", "grid": {"order": [1]}, "args": {"order": 2}}, "both as grid axis"),
        ({"command": "rir", "colour": 1}, "unknown keys"),
    ],
)
def test_bad_specs_are_refused_naming_the_problem(tmp_path, group, message):
    with pytest.raises(SpecError, match=message):
        expand({"group": [group]}, tmp_path, where="s.json")


def test_ambiguous_job_reference_is_refused(tmp_path):
    spec = {
        "group": [
            {"name": "a", "command": "rir", "grid": {"order": [1, 2]}},
            {"name": "b", "command": "rir", "args": {"room": "{job:a}"}},
        ]
    }
    with pytest.raises(SpecError, match="matches 2 jobs of 'a'"):
        expand(spec, tmp_path)


def test_cli_errors_are_one_line_exit_2(tmp_path, capsys):
    assert main(["study", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o")]) == 2
    assert "study spec not found" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[[group]\ncommand=")
    assert main(["study", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "not valid TOML" in err and len(err.strip().splitlines()) == 1


def test_toml_spec_is_read(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('[[group]]\ncommand = "rir"\ngrid = { order = [1, 2] }\n')
    assert [j.id for j in expand(load_spec(p), tmp_path)] == ["rir_order1", "rir_order2"]


def test_local_run_resumes_budget_stops_and_failures_are_retried(tmp_path, capsys):
    spec = _spec(tmp_path, [_rir_group(seeds=(0, 1))])
    out = tmp_path / "study"
    # a budget below one job's length: the first job runs, then the runner stops cleanly
    rc = main(["study", str(spec), "--out", str(out), "--time-budget", "0.01"])
    text = capsys.readouterr().out
    assert rc == 75, text
    assert "job 1 of 4" in text and "ETA" in text and "time budget reached" in text
    done = sorted(p.parent.name for p in out.glob("jobs/*/done.json"))
    assert len(done) == 1
    stamp = (out / "jobs" / done[0] / "done.json").stat().st_mtime_ns
    # without --resume an existing study is refused
    assert main(["study", str(spec), "--out", str(out)]) == 2
    assert main(["study", str(spec), "--out", str(out), "--resume", "--workers", "2"]) == 0
    text = capsys.readouterr().out
    assert "1 finished before, 3 to run" in text and "job 4 of 4" in text
    assert (out / "jobs" / done[0] / "done.json").stat().st_mtime_ns == stamp  # skipped
    for d in out.glob("jobs/*"):
        assert (d / "out" / "h.npy").exists() and json.loads((d / "job.json").read_text())["argv"]
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert len(rows) == 4 and {r["seed"] for r in rows} == {"0", "1"}
    assert "| src | seed | seconds |" in (out / "results.md").read_text()
    # a failing job: exit 1, failed.json with the log's tail; fixed spec -> retried
    bad = _spec(tmp_path, [_rir_group(srcs=("9,9,9",))], name="bad.json")
    out2 = tmp_path / "study2"
    assert main(["study", str(bad), "--out", str(out2)]) == 1
    failed = json.loads(next(out2.glob("jobs/*/failed.json")).read_text())
    assert failed["returncode"] == 2 and "error" in failed["log_tail"]
    # a finished job whose arguments changed is refused on resume (stale result)
    changed = _spec(tmp_path, [_rir_group(seeds=(0, 1)) | {"args": RIR | {"order": 2}}], "c.json")
    assert main(["study", str(changed), "--out", str(out), "--resume"]) == 2
    assert "arguments changed since it finished" in capsys.readouterr().err


def test_attack_then_defend_dependency_and_report(tmp_path, capsys):
    """A real two-stage study: an attack on the shipped small model, then the fast defense
    of that attack's directory; results.md shows the attacked and recovered RMS."""
    spec = {
        "study": {"name": "chain"},
        "group": [
            {
                "name": "attack",
                "command": "attack",
                "args": {
                    "model": "assets/models/room_small.pt",
                    "room": "room",
                    "order": 1,
                    "max-samples": 6,
                    "iterations": 2,
                    "gamma": 2.0,
                },
                "grid": {"beta": [1.0]},
                "report": ["clean_rms", "attacked_rms"],
            },
            {
                "name": "defend",
                "command": "defend",
                "args": {"attack": "{job:attack}", "method": "fast", "verify": 0},
                "grid": {"_beta": [1.0]},  # defend takes no --beta: it only picks the attack
            },
        ],
    }
    path = tmp_path / "chain.json"
    path.write_text(json.dumps(spec))
    out = tmp_path / "s"
    assert main(["study", str(path), "--out", str(out), "--workers", "2"]) == 0, capsys.readouterr()
    rows = {r["group"]: r for r in csv.DictReader(open(out / "results.csv"))}
    assert float(rows["attack"]["attacked_rms"]) > float(rows["attack"]["clean_rms"])
    assert "recovered_rms" in rows["defend"]
    md = (out / "results.md").read_text()
    assert "| beta | clean_rms | attacked_rms | seconds |" in md and "recovered_rms" in md
    cfg = json.loads((out / "jobs" / "defend_beta1" / "job.json").read_text())
    assert cfg["deps"] == ["attack_beta1"]


def test_gpu_slots_env_and_device():
    env = _job_env("3")
    assert env["CUDA_VISIBLE_DEVICES"] == "3" and env["PYTHONPATH"].split(os.pathsep)[0]
    old = os.environ.get("CUDA_VISIBLE_DEVICES")
    try:
        os.environ["CUDA_VISIBLE_DEVICES"] = "0,2"
        assert detect_gpus() == ["0", "2"]
        os.environ["CUDA_VISIBLE_DEVICES"] = ""
        assert detect_gpus() == []
    finally:
        if old is None:
            os.environ.pop("CUDA_VISIBLE_DEVICES", None)
        else:
            os.environ["CUDA_VISIBLE_DEVICES"] = old


def test_resume_flag_is_added_when_output_exists(tmp_path):
    spec = {"group": [{"command": "train", "args": {"device": "auto"}, "resume_flag": "--resume"}]}
    (job,) = expand(spec, tmp_path)
    first = _launch_argv(tmp_path, job, "cuda")
    assert "--resume" not in first and first[first.index("--device") + 1] == "cuda"
    (tmp_path / "jobs" / job.id / "out" / "checkpoint.pt").write_text("x")
    assert _launch_argv(tmp_path, job, "cpu")[-1] == "--resume"


def test_study_on_a_local_ray_cluster(tmp_path, capsys):
    pytest.importorskip("ray", reason="ray is not installed (pip install 'dronesim[ray]')")
    spec = _spec(tmp_path, [_rir_group(seeds=(0, 1))])
    out = tmp_path / "ray"
    # --ray local starts ray.init(num_cpus=2) here and shuts it down after
    assert main(["study", str(spec), "--out", str(out), "--ray", "local", "--workers", "2"]) == 0
    text = capsys.readouterr().out
    assert "on Ray (2 CPU slot(s))" in text and "job 4 of 4" in text
    for d in out.glob("jobs/*"):
        info = json.loads((d / "done.json").read_text())
        assert info["where"].startswith("ray ") and (d / "out" / "h.npy").exists()
    assert len(list(csv.DictReader(open(out / "results.csv")))) == 4
    # resumed locally: nothing left to run
    assert main(["study", str(spec), "--out", str(out), "--resume"]) == 0
    assert "4 finished before, 0 to run" in capsys.readouterr().out


def test_shipped_example_spec_expands(tmp_path, capsys, repo_root):
    spec = repo_root / "docs" / "examples" / "study_budgets.toml"
    jobs = expand(load_spec(spec), tmp_path)
    assert len(jobs) == 18 + 18 + 8
    defend = [j for j in jobs if j.group == "defend"]
    assert all(len(j.deps) == 1 and j.deps[0].startswith("attack_") for j in defend)
    assert len({j.deps[0] for j in defend}) == 18  # each attack defended once
    assert main(["study", str(spec), "--out", str(tmp_path / "s"), "--dry-run"]) == 0
    assert len(capsys.readouterr().out.splitlines()) == 44

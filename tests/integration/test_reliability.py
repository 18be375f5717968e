"""The validation layer: every bad input ends with exit 2 and one line naming the option or
file, no traceback, no output left (benchmarks/reliability.py's CASES, run in-process);
the helpers under property-based fuzzing (hypothesis); staged --out, locks, --force;
room digests; NaN-free JSON."""

import json
import math
import os

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from benchmarks.reliability import CASES, MODEL, setup
from dronesim import errors, outputs, validate
from dronesim.cli import main


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    t = tmp_path_factory.mktemp("bad")
    setup(t)
    return t


@pytest.mark.parametrize(
    "cmd,want", CASES, ids=[c.split()[0] + f"-{i}" for i, (c, _) in enumerate(CASES)]
)
def test_bad_input_is_one_line_exit_2_and_leaves_nothing(cmd, want, scratch, capsys):
    argv = cmd.format(t=scratch).split()
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse's own errors (a bad --target text) exit 2
        rc = exc.code
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    err = [ln for ln in err if not ln.startswith("Module ") and "took" not in ln]
    assert rc == 2, err
    assert len(err) == 1 and want in err[-1], err
    assert not (scratch / "out").exists() and not (scratch / "out.npy").exists()
    assert not list(scratch.glob(".out.tmp-*"))


# -- the helpers, fuzzed ----------------------------------------------------------------

anything = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(10**30), max_value=10**30),
    st.text(max_size=12),
    st.none(),
    st.booleans(),
)


@settings(max_examples=300, deadline=None)
@given(
    anything,
    st.one_of(st.none(), st.floats(-1e6, 1e6)),
    st.one_of(st.none(), st.floats(-1e6, 1e6)),
    st.booleans(),
)
def test_number_returns_a_finite_value_in_range_or_names_the_option(v, lo, hi, lo_open):
    try:
        x = errors.number(v, "--opt", lo=lo, hi=hi, lo_open=lo_open)
    except errors.UserError as exc:
        assert "--opt" in str(exc) and "\n" not in str(exc)
        return
    assert math.isfinite(x)
    assert lo is None or (x > lo if lo_open else x >= lo)
    assert hi is None or x <= hi


@settings(max_examples=300, deadline=None)
@given(anything, st.one_of(st.none(), st.integers(-100, 100)))
def test_integer_returns_an_int_in_range_or_names_the_option(v, lo):
    try:
        x = errors.integer(v, "--n", lo=lo)
    except errors.UserError as exc:
        assert "--n" in str(exc)
        return
    assert isinstance(x, int) and float(v) == x and (lo is None or x >= lo)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(st.floats(), st.text(max_size=4)), max_size=4), st.integers(1, 3))
def test_vector_parses_n_finite_numbers_or_names_the_option(parts, n):
    text = ",".join(str(p) for p in parts)
    try:
        v = errors.vector(text, "--target", n)
    except errors.UserError as exc:
        assert "--target" in str(exc)
        return
    assert len(v) == n and all(math.isfinite(x) and abs(x) <= errors.MAX_COORD for x in v)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(sorted(validate.RULES)), anything)
def test_every_rule_accepts_in_range_values_only(dest, v):
    kind, lo, hi, lo_open = validate.RULES[dest]
    try:
        x = validate.check_value(dest, v, "--" + dest)
    except errors.UserError as exc:
        assert ("--" + dest) in str(exc)
        return
    if v is None or isinstance(v, bool):
        assert x is v
        return
    assert math.isfinite(x) and (lo is None or x >= lo) and (hi is None or x <= hi)
    assert not (lo_open and x == lo)
    assert kind == "i" or abs(x) <= errors.MAX_MAGNITUDE


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.floats(), st.lists(st.floats(), max_size=3).map(tuple)))
def test_an_option_without_a_rule_is_finite_and_bounded(v):
    """A float option no rule names (e.g. `fly --yaw`): finite, |x| <= MAX_MAGNITUDE
    (`--yaw 1e300` was accepted; `--noise 1e300` overflowed into a burst of warnings)."""
    try:
        x = validate.check_value("yaw", v, "--yaw")
    except errors.UserError as exc:
        assert "--yaw" in str(exc) and "\n" not in str(exc)
        return
    for y in x if isinstance(x, tuple) else (x,):
        assert math.isfinite(y) and abs(y) <= errors.MAX_MAGNITUDE


json_values = st.recursive(
    st.one_of(st.floats(), st.integers(), st.text(max_size=5), st.none(), st.booleans()),
    lambda c: st.one_of(st.lists(c, max_size=4), st.dictionaries(st.text(max_size=4), c)),
    max_leaves=12,
)


@settings(max_examples=300, deadline=None)
@given(json_values)
def test_json_text_never_writes_nan_or_infinity(obj):
    try:
        text = errors.json_text(obj, "x.json")
    except errors.UserError as exc:
        assert "x.json" in str(exc) and "not finite" in str(exc)
    else:
        json.loads(text, parse_constant=lambda c: pytest.fail(c))
    nulled = errors.json_text(obj, nonfinite="null")
    json.loads(nulled, parse_constant=lambda c: pytest.fail(c))


def test_json_error_names_the_key():
    with pytest.raises(errors.UserError, match=r"a\.b\[1\] is not finite"):
        errors.json_text({"a": {"b": [1.0, float("inf")]}}, "s.json")
    assert json.loads(errors.json_text({"v": float("nan")}, nonfinite="null")) == {"v": None}


# -- staged outputs ---------------------------------------------------------------------


def test_staged_dir_moves_into_place_only_on_success(tmp_path):
    out = tmp_path / "res"
    with pytest.raises(RuntimeError):
        with outputs.staged(out, "x", {}) as p:
            (p / "partial.txt").write_text("half")
            raise RuntimeError("boom")
    assert not out.exists() and not list(tmp_path.glob(".res.*"))
    with outputs.staged(out, "x", {"a": 1}) as p:
        (p / "done.txt").write_text("ok")
        (p / "config.json").write_text(json.dumps({"model": str(p / "model.pt")}))
    assert (out / "done.txt").read_text() == "ok" and (out / outputs.MARKER).exists()
    # a saved config names the final path, not the temporary one
    assert json.loads((out / "config.json").read_text()) == {"model": str(out / "model.pt")}
    with pytest.raises(errors.UserError, match="already holds"):
        with outputs.staged(out, "x", {"a": 1}):
            pass
    with outputs.staged(out, "x", {"a": 2}, force=True) as p:
        (p / "new.txt").write_text("2")
    assert sorted(f.name for f in out.iterdir()) == [outputs.MARKER, "new.txt"]


def test_inplace_refuses_another_job_and_continues_its_own(tmp_path):
    out = tmp_path / "run"
    with outputs.staged(out, "train", {"seed": 0}, mode="inplace") as p:
        (p / "checkpoint.pt").write_text("c")
    with outputs.staged(out, "train", {"seed": 0}, mode="inplace") as p:
        assert (p / "checkpoint.pt").exists()  # the same job: resumes in place
    with pytest.raises(errors.UserError, match="another `dronesim train` job"):
        with outputs.staged(out, "train", {"seed": 1}, mode="inplace"):
            pass
    with outputs.staged(out, "train", {"seed": 1}, mode="inplace", force=True) as p:
        assert not (p / "checkpoint.pt").exists()
    # A run from before job markers: adopted when it holds the command's own file.
    old = tmp_path / "old"
    old.mkdir()
    (old / "checkpoint.pt").write_text("c")
    with outputs.staged(old, "train", {}, mode="inplace", adopt="checkpoint.pt") as p:
        assert (p / "checkpoint.pt").exists() and (p / outputs.MARKER).exists()
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("x")
    with pytest.raises(errors.UserError, match="results of another job"):
        with outputs.staged(tmp_path / "foreign", "train", {}, mode="inplace", adopt="x.pt"):
            pass


def test_stale_temporaries_and_locks_of_dead_jobs_are_cleaned(tmp_path):
    out = tmp_path / "res"
    dead = 2**22 + 12345  # above the default pid_max: no such process
    (tmp_path / f".res.tmp-{dead}").mkdir()
    (tmp_path / ".res.lock").write_text(f"{dead}\n")
    out.mkdir()
    (out / "checkpoint.pt.abc.tmp").write_text("torn")
    with outputs.staged(out, "train", {}, mode="inplace", force=True):
        pass
    assert not list(tmp_path.glob(".res.tmp-*")) and not (tmp_path / ".res.lock").exists()
    assert not list(out.glob("*.tmp"))
    (tmp_path / ".res.lock").write_text(f"{os.getppid()}\n")  # alive, not us
    with pytest.raises(errors.UserError, match="in use by a running job"):
        with outputs.staged(out, "train", {}, mode="inplace"):
            pass


def test_staged_file_mode(tmp_path):
    out = tmp_path / "r.npy"
    with outputs.staged(out, "rir", {}, mode="file") as p:
        np.save(p, np.zeros(3))
        p.with_suffix(".json").write_text("{}")
    assert out.exists() and (tmp_path / "r.json").exists()
    with pytest.raises(errors.UserError, match="exists; pass --force"):
        with outputs.staged(out, "rir", {}, mode="file"):
            pass


# -- checkpoints ------------------------------------------------------------------------


def test_shipped_models_load_with_their_rooms_and_refuse_a_changed_copy(scratch):
    from acoustics.rooms import load_room
    from attacks.checkpoint import load_checkpoint, read_checkpoint, room_digest

    for name in ("room", "office", "apartment"):
        path = MODEL.replace("room_small", f"{name}_small")
        # the sixth session's models carry the digest of the room they were trained in
        assert read_checkpoint(path)["meta"]["room_digest"] == room_digest(load_room(name))
        load_checkpoint(path, room=load_room(name))
    # a checkpoint from before the digests (none in its meta) still loads with its room
    obj = torch.load(MODEL, weights_only=True)
    obj["meta"] = {k: v for k, v in obj["meta"].items() if k != "room_digest"}
    torch.save(obj, scratch / "legacy.pt")
    load_checkpoint(scratch / "legacy.pt", room=load_room("room"))
    other = load_room(scratch / "room.json")
    assert other.name == "room" and room_digest(other) != room_digest(load_room("room"))
    with pytest.raises(errors.UserError, match="another room"):
        load_checkpoint(MODEL, room=other)
    with pytest.raises(errors.CheckpointError, match="not a dronesim checkpoint"):
        load_checkpoint(scratch / "random.pt")


def test_a_new_checkpoint_carries_the_room_digest(tmp_path):
    from acoustics.rooms import load_room
    from attacks.checkpoint import CheckpointMeta, load_checkpoint, room_digest, save_checkpoint
    from attacks.localizer import Localizer, LocalizerConfig

    room = load_room("room")
    old, _, amps = load_checkpoint(MODEL)
    meta = CheckpointMeta.from_dict(
        torch.load(MODEL, weights_only=True)["meta"] | {"room_digest": room_digest(room)}
    )
    save_checkpoint(tmp_path / "m.pt", Localizer(LocalizerConfig(**old.cfg.to_dict())), meta, amps)
    load_checkpoint(tmp_path / "m.pt", room=room)
    bad = CheckpointMeta.from_dict(meta.to_dict() | {"room_digest": "0" * 64})
    save_checkpoint(tmp_path / "b.pt", old, bad, amps)
    with pytest.raises(errors.UserError, match="another room"):
        load_checkpoint(tmp_path / "b.pt", room=room)


def test_grid_cell_that_is_not_json_is_named(tmp_path):
    from attacks.cli_attack_grid import cell_key, run_cells

    cell = ("fixed", 0.1, 1.0, 0.0)
    (tmp_path / "cells").mkdir()
    bad = tmp_path / "cells" / f"{cell_key(*cell)}.json"
    bad.write_text("{not json")
    with pytest.raises(errors.UserError, match=str(bad)):
        run_cells([cell], lambda c: {}, tmp_path, log=lambda *_: None)


def test_warnings_before_a_user_error_are_dropped_and_shown_otherwise():
    """`dronesim.cli.HeldWarnings`: a bad input that trips overflow warnings on its way to
    the error prints one line; warnings of a command that succeeds, or that come after the
    hold period, are still shown."""
    import warnings

    from dronesim.cli import HeldWarnings

    with warnings.catch_warnings(record=True) as shown:
        warnings.simplefilter("always")
        with HeldWarnings(hold_s=60) as held:
            warnings.warn("overflow on the way to a user error", RuntimeWarning, stacklevel=1)
            assert shown == []
            held.drop()
        assert shown == []
        with HeldWarnings(hold_s=60):
            warnings.warn("kept", RuntimeWarning, stacklevel=1)
            assert shown == []
        assert [str(w.message) for w in shown] == ["kept"]
        with HeldWarnings(hold_s=0.0):
            warnings.warn("late", RuntimeWarning, stacklevel=1)
            assert [str(w.message) for w in shown] == ["kept", "late"]  # shown at once


def test_a_burst_of_overflow_warnings_before_the_error_prints_one_line(monkeypatch, capsys):
    """A command that trips NumPy's overflow warnings, then raises a UserError: one line on
    stderr and no warning shown (a planted `schedule` run); the same warnings before a
    success are shown."""
    import warnings

    import numpy as np

    import dronesim.cli_schedule
    from dronesim.cli import main

    def planted(fail):
        def run(args):
            with np.errstate(over="warn"):
                for _ in range(5):
                    np.float64(1e300) * np.float64(1e300)
            if fail:
                raise errors.UserError("--planted is out of range")
            return 0

        return run

    with warnings.catch_warnings(record=True) as shown:
        warnings.simplefilter("always")
        monkeypatch.setattr(dronesim.cli_schedule, "run", planted(True))
        assert main(["schedule", "check", "none"]) == 2
        assert shown == []
        err = capsys.readouterr().err
        assert err.strip().splitlines() == ["dronesim schedule: error: --planted is out of range"]
        monkeypatch.setattr(dronesim.cli_schedule, "run", planted(False))
        assert main(["schedule", "check", "none"]) == 0
        assert len(shown) == 5 and all(w.category is RuntimeWarning for w in shown)

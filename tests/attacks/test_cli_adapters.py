"""The commands are thin adapters over the library: `dronesim train`, `dronesim attack` and
the distributed jobs map their options onto `attacks.train_setup.prepare_training` and
`attacks.problem.pgd_config`, and their defaults are the library's."""

import argparse

import pytest

from attacks import cli_attack, cli_train
from attacks.cli_distributed import build_parser
from attacks.pgd import PGDConfig
from attacks.problem import grid_settings, pgd_config, scale_xy
from attacks.train_config import small_train_config
from attacks.train_setup import (
    DEFAULT_NORIENT,
    DEFAULT_ORDER,
    DEFAULT_SPACING,
    prepare_training,
)

JOB_KEYS = ("size", "order", "spacing", "norient", "resume")
"""The settings of `prepare_training` that are not TrainConfig fields."""


def _parse(add_arguments, argv):
    p = argparse.ArgumentParser()
    add_arguments(p)
    return p.parse_args(argv)


def test_train_command_defaults_are_the_library_defaults(tmp_path):
    kw = cli_train.train_settings(_parse(cli_train.add_arguments, ["--room", "room", "--out", "o"]))
    job = {k: kw.pop(k) for k in JOB_KEYS}
    assert job == dict(
        size="small", order=DEFAULT_ORDER, spacing=DEFAULT_SPACING, norient=DEFAULT_NORIENT,
        resume=False,
    )  # fmt: skip
    assert small_train_config(**kw) == small_train_config()
    # The distributed `train` job's parser has a subset of the options (and order 3).
    dargs = build_parser().parse_args(["train", "--room", "room", "--out", "o"])
    dkw = cli_train.train_settings(dargs)
    assert {k: dkw.pop(k) for k in JOB_KEYS}["order"] == 3
    assert small_train_config(**dkw) == small_train_config()
    # Options given reach the TrainConfig.
    argv = ["--room", "room", "--out", "o", "--epochs", "3", "--freeze-modulation", "--size"]
    kw = cli_train.train_settings(_parse(cli_train.add_arguments, argv + ["paper"]))
    assert kw["epochs"] == 3 and kw["train_modulation"] is False and kw["size"] == "paper"


def test_prepare_training_refuses_bad_settings(tmp_path):
    with pytest.raises(ValueError, match="size must be one of small, paper, got 'huge'"):
        prepare_training("room", tmp_path, size="huge")
    with pytest.raises(ValueError, match="unknown training setting.* epoch "):
        prepare_training("room", tmp_path, epoch=3)
    (tmp_path / "checkpoint.pt").write_bytes(b"")
    with pytest.raises(ValueError, match="already holds a checkpoint; pass --resume"):
        prepare_training("room", tmp_path)


def test_prepare_training_builds_what_train_needs(tmp_path):
    from acoustics.rooms import load_room, pose_grid
    from attacks.checkpoint import pose_digest, room_digest

    job = prepare_training("room", tmp_path, order=0, spacing=1.0, norient=2, epochs=1)
    room = load_room("room")
    assert job.room.name == "room" and job.meta.room_digest == room_digest(room)
    assert len(job.poses) == len(pose_grid(room, spacing=1.0, norient=2))
    assert job.meta.pose_digest == pose_digest(job.poses)
    assert (job.meta.order, job.meta.spacing, job.meta.norient) == (0, 1.0, 2)
    assert job.localizer.window == job.synth.window == job.meta.window
    assert job.config.epochs == 1 and job.config.lr_localizer == 1e-3  # the small preset


def test_attack_command_maps_onto_pgd_config():
    argv = ["--model", "m.pt", "--room", "room", "--beta", "1", "--gamma", "2", "--out", "o"]
    args = _parse(cli_attack.add_arguments, argv)
    bbox = ((0.0, 0.0), (4.0, 5.0))
    assert cli_attack.config_from_args(args, 1.0, 2.0, bbox) == PGDConfig(beta=1.0, gamma=2.0)
    args = _parse(cli_attack.add_arguments, argv + ["--target", "1,2", "--step", "sign"])
    got = cli_attack.config_from_args(args, 0.5, 2.0, bbox, noise=0.1)
    want = pgd_config(0.5, 2.0, bbox, (1.0, 2.0), step="sign", noise=0.1)
    assert got == want and want.target == scale_xy((1.0, 2.0), bbox) == (0.25, 0.4)
    settings = cli_attack.data_settings(args)
    assert settings["split"] == "test" and settings["order"] is None


def test_grid_settings_fill_the_checkpoints_values(shipped_model):
    from attacks.checkpoint import CheckpointMeta, read_checkpoint

    meta = CheckpointMeta.from_dict(read_checkpoint(shipped_model)["meta"])
    assert grid_settings(meta) == (meta.order, meta.spacing, meta.norient)
    assert grid_settings(meta, 0, 0.5, 4) == (0, 0.5, 4)

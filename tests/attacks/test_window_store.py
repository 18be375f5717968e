"""The frozen modulation's windows made once (`attacks.window_store`): by spawned worker
processes equal to the run's own synthesis, saved and loaded by content key, shared by a
lock whose dead holder is taken over, and refused settings named."""

import os

import numpy as np
import pytest
import torch

from acoustics.rooms import load_room
from acoustics.sources import load_default_source_model
from acoustics.synth_torch import MicSynth
from attacks import window_store as ws
from attacks.train_data import FrozenWindows
from dronesim.constants import NMOD, NROTOR, P


def _synth(noise: float = 0.0):
    return MicSynth(load_room("room"), load_default_source_model(), 0, noise=noise)


def _poses(n: int = 6) -> torch.Tensor:
    rng = np.random.default_rng(3)
    xy = rng.uniform(1.5, 3.5, size=(n, 2))
    yaw = rng.choice([0.0, np.pi / 2, np.pi], size=(n, 1))
    delays = rng.uniform(-1, 1, size=(n, NROTOR))  # the jitter columns travel too
    return torch.as_tensor(np.hstack([xy, yaw, delays]), dtype=torch.float64)


def _amps() -> torch.Tensor:
    return 0.05 * torch.arange(NROTOR * NMOD, dtype=torch.float32).reshape(NROTOR, NMOD) / 40


def test_workers_equal_the_runs_own_synthesis():
    synth, poses, a = _synth(), _poses(), _amps()
    ref = synth(poses, a).float()
    got = ws.synthesize_parallel(synth.spec(), poses.numpy(), a.numpy(), torch.float32, 2, P)
    assert got.shape == (poses.shape[0], ref.shape[1], P)
    assert torch.equal(torch.from_numpy(got), ref[..., :P])
    assert torch.equal(ref[..., P : 2 * P], ref[..., :P])  # the window is the period tiled


def test_store_saves_loads_and_tiles_back_to_the_window(tmp_path, monkeypatch):
    synth, poses, a = _synth(), _poses(), _amps()
    ref = synth(poses, a).float()
    monkeypatch.setenv("DRONESIM_WINDOW_STORE", str(tmp_path / "store"))
    fill = torch.tensor([0, 2, 3, 5])
    first = FrozenWindows(synth, poses, torch.float32, 2**30, fill=fill)
    assert torch.equal(first.windows(torch.tensor([5, 0, 5]), a), ref[[5, 0, 5]])
    saved = list((tmp_path / "store").glob("windows-*.npy"))
    assert len(saved) == 1 and np.load(saved[0]).shape == (4, ref.shape[1], P)

    def never(*_a, **_k):
        raise AssertionError("synthesized again although the store holds the key")

    monkeypatch.setattr(ws, "synthesize_parallel", never)
    second = FrozenWindows(_synth(), poses, torch.float32, 2**30, fill=fill)
    second.synth = _Counting(second.synth)
    assert torch.equal(second.windows(torch.tensor([3, 2]), a), ref[[3, 2]])
    assert second.synth.poses == 1  # the probe (is the window periodic?) alone
    assert torch.equal(second.windows(torch.tensor([1]), a), ref[[1]])  # outside `fill`
    # another A, or other jitter columns, is another key
    FrozenWindows(synth, poses, torch.float32, 2**30, fill=fill).windows(fill[:1], 2 * a)
    other = poses.clone()
    other[:, 3] += 0.5
    FrozenWindows(synth, other, torch.float32, 2**30, fill=fill).windows(fill[:1], a)
    assert len(list((tmp_path / "store").glob("windows-*.npy"))) == 3


class _Counting:
    def __init__(self, synth):
        self.synth, self.poses = synth, 0

    def __call__(self, p, a):
        self.poses += p.shape[0]
        return self.synth(p, a)

    def spec(self):
        return self.synth.spec()


def test_over_the_cap_falls_back_to_the_batches(tmp_path, monkeypatch):
    synth, poses, a = _synth(), _poses(), _amps()
    monkeypatch.setenv("DRONESIM_WINDOW_STORE", str(tmp_path))
    lines = []
    fw = FrozenWindows(synth, poses, torch.float32, 1000, fill=torch.arange(6), log=lines.append)
    assert torch.equal(fw.windows(torch.tensor([4]), a), synth(poses[[4]], a).float())
    assert any("over DRONESIM_WINDOW_CACHE_GB" in s for s in lines)
    assert not list(tmp_path.glob("*.npy"))


def test_lock_of_a_dead_maker_is_taken_over_and_a_live_one_waited_for(tmp_path, monkeypatch):
    key = "k" * 24
    (tmp_path / f"windows-{key}.lock").write_text("999999999")  # no such process
    arr = ws.load_or_make(tmp_path, key, lambda: np.ones((2, 3), np.float32))
    assert arr.shape == (2, 3) and not (tmp_path / f"windows-{key}.lock").exists()
    # a live holder (this process): the waiter polls until the file appears
    key2 = "m" * 24
    (tmp_path / f"windows-{key2}.lock").write_text(str(os.getpid()))
    polls = []

    def sleep(_s):
        polls.append(1)
        np.save(tmp_path / f"windows-{key2}.npy", np.zeros(4, np.float32))

    monkeypatch.setattr(ws.time, "sleep", sleep)
    got = ws.load_or_make(tmp_path, key2, lambda: pytest.fail("made although another holds it"))
    assert polls == [1] and got.shape == (4,)


def test_bad_settings_are_named(monkeypatch):
    monkeypatch.setenv("DRONESIM_SYNTH_WORKERS", "two")
    with pytest.raises(ValueError, match="DRONESIM_SYNTH_WORKERS must be a positive integer"):
        ws.synth_workers()
    with pytest.raises(ValueError, match="noisy MicSynth"):
        _synth(noise=0.01).spec()

"""Streaming dataset: fixed split, batches equal to per-pose mic_signals, cache."""

import numpy as np
import pytest
import torch

from acoustics import mics
from acoustics import synth_torch as st
from acoustics import synthesis as sy
from acoustics.dataset import DatasetConfig, PoseDataset, split_indices
from dronesim.constants import NMIC, P

# float64 batched kernels vs the per-pose NumPy path: same sums in another order.
F64_RTOL = 1e-10
# float32: the phase k·df·d/c of the far images reaches ~1e2–1e3 rad, float32 rounding
# 6e-8 relative, so ~1e-4 relative error in H and in the mic signals.
F32_RTOL = 1e-3


@pytest.fixture(scope="module")
def case_of(random_source_model, box_room):
    """`case_of(rng)`: a random source model, the box room and 10 poses, drawn from `rng`."""

    def case(rng):
        model = random_source_model(rng)
        poses = np.c_[rng.uniform(1.5, 3.5, size=(10, 2)), rng.uniform(-np.pi, np.pi, 10)]
        return model, box_room(), poses

    return case


def test_split_is_fixed_disjoint_and_covering():
    a = split_indices(101, seed=3)
    b = split_indices(101, seed=3)
    c = split_indices(101, seed=4)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert not np.array_equal(a["train"], c["train"])
    allidx = np.concatenate(list(a.values()))
    assert np.array_equal(np.sort(allidx), np.arange(101))
    assert [len(v) for v in a.values()] == [81, 10, 10]
    with pytest.raises(ValueError, match="fractions"):
        split_indices(10, 0, (0.5, 0.5, 0.5))


def test_batches_equal_per_pose_mic_signals(case_of):
    rng = np.random.default_rng(0)
    model, room, poses = case_of(rng)
    amp = rng.normal(size=(4, 10)) * 0.02
    cfg = DatasetConfig(order=2, batch_size=4, window=P + 7, fractions=(1.0, 0.0, 0.0))
    ds = PoseDataset(room, model, "train", cfg, poses=poses, amplitudes=amp, dtype=torch.float64)
    theta = sy.sine_shaft_angles(amp)
    seen = 0
    for pb, yb in ds:
        assert yb.shape == (pb.shape[0], NMIC, P + 7)
        for p, y in zip(pb.numpy(), yb.numpy()):
            ref = mics.mic_signals(room, p, theta, order=2, model=model, window=P + 7)
            np.testing.assert_allclose(y, ref, rtol=0, atol=F64_RTOL * np.abs(ref).max())
            seen += 1
    assert seen == 10 and len(ds) == 3
    # the batch split over two CPU threads gives the same numbers
    ds2 = PoseDataset(
        room, model, "train", cfg, poses=poses, amplitudes=amp, dtype=torch.float64, cpu_threads=2
    )
    ds1 = PoseDataset(room, model, "train", cfg, poses=poses, amplitudes=amp, dtype=torch.float64)
    idx = np.arange(4)
    torch.testing.assert_close(ds2.batch(idx)[1], ds1.batch(idx)[1], rtol=0, atol=0)
    ds32 = PoseDataset(room, model, "train", cfg, poses=poses, amplitudes=amp)
    p32, y32 = next(iter(ds32))
    ref = mics.mic_signals(room, p32[0].double().numpy(), theta, order=2, model=model, window=P + 7)
    assert np.abs(y32[0].numpy() - ref).max() < F32_RTOL * np.abs(ref).max()


def test_transfer_output_synthesizes_the_same_signals(case_of):
    rng = np.random.default_rng(1)
    model, room, poses = case_of(rng)
    cfg = DatasetConfig(order=1, batch_size=3, window=P, shuffle=False)
    kw = dict(poses=poses, dtype=torch.float64)
    sig = PoseDataset(room, model, "train", cfg, **kw)
    tr = PoseDataset(room, model, "train", cfg, output="transfer", bins=sig.bins, **kw)
    (p1, y1), (p2, H) = next(iter(sig)), next(iter(tr))
    np.testing.assert_array_equal(p1.numpy(), p2.numpy())
    syn = st.MicSynth(room, model, 1, window=P, bins=sig.bins)
    x = syn.source_signals(torch.zeros(4, 10, dtype=torch.float64))
    y2 = st.periodic_propagate_torch(x, H, sig.bins, window=P)
    np.testing.assert_allclose(y1.numpy(), y2.numpy(), atol=F64_RTOL * y1.abs().max().item())


def test_cache_dir_round_trip(tmp_path, case_of):
    rng = np.random.default_rng(2)
    model, room, poses = case_of(rng)
    cfg = DatasetConfig(order=1, batch_size=4, window=P, fractions=(0.6, 0.2, 0.2))
    ds = PoseDataset(room, model, "train", cfg, poses=poses, cache_dir=tmp_path)
    first = list(ds)
    assert (tmp_path / "config.json").exists() and len(list(tmp_path.glob("*.pt"))) == 2
    second = list(ds)  # loaded, not recomputed
    for (pa, ya), (pb, yb) in zip(first, second):
        torch.testing.assert_close(pa, pb, rtol=0, atol=0)
        torch.testing.assert_close(ya, yb, rtol=0, atol=0)


def test_dataset_rejects_bad_arguments(case_of):
    rng = np.random.default_rng(3)
    model, room, poses = case_of(rng)
    with pytest.raises(ValueError, match="split"):
        PoseDataset(room, model, "dev", poses=poses)
    with pytest.raises(ValueError, match="poses"):
        PoseDataset(room, model, "train", poses=poses[:, :2])


def test_threaded_first_launch_in_a_fresh_process():
    """The threaded CPU launches on first use in a fresh process: the table and the fused
    shoebox kernels, each first launched through launch_blocks with 2 threads, agree. (The
    first launch of a generic kernel from two threads at once once raced in Warp's overload
    build, a KeyError in the module's kernel hashes, intermittently; launch_blocks now runs
    each call site's first call block by block.)"""
    import subprocess
    import sys

    code = (
        "import numpy as np, torch\n"
        "from acoustics.dataset import DatasetConfig, PoseDataset\n"
        "from acoustics.rooms import load_room, pose_grid\n"
        "from acoustics.sources import load_default_source_model\n"
        "room = load_room('room')\n"
        "poses = np.asarray(pose_grid(room, spacing=0.5, norient=4))\n"
        "ds = PoseDataset(room, load_default_source_model(), 'train',\n"
        "    DatasetConfig(order=1, batch_size=4, shuffle=False), poses=poses,\n"
        "    dtype=torch.float32, cpu_threads=2)\n"
        "a = next(iter(ds))[1]\n"
        "ds._shoebox.table = False  # a second kernel, first used from the threads\n"
        "b = next(iter(ds))[1]\n"
        "print(a.shape, float((a - b).abs().max() / a.abs().max()) < 1e-4)\n"
    )
    env = dict(__import__("os").environ, DRONESIM_CPU_THREADS="2")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "torch.Size([4, 8, 12288]) True" in p.stdout

"""The localizer on the real signal source, acoustics.synth_torch.MicSynth: gradients of
the localization loss reach the modulation amplitudes through the Warp bridge and match
finite differences (float64), and one joint-training epoch runs end to end."""

import numpy as np
import pytest
import torch

from acoustics import rooms, sources, synth_torch
from attacks.checkpoint import CheckpointMeta, pose_digest
from attacks.evaluate import room_bbox, scale_xy
from attacks.localizer import Localizer, LocalizerConfig
from attacks.train import TrainConfig, default_mic_array, train
from dronesim.constants import FS, NMOD, NROTOR

WINDOW = 256
"""A short window keeps the test fast; MicSynth tiles one period, so any window works."""

FD_RTOL = 1e-5
"""Relative agreement of analytic and central-difference directional derivatives."""
FD_ATOL = 1e-12
"""Absolute floor for a direction whose derivative is near zero (float64 rounding)."""


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def room_and_poses():
    room = rooms.load_room("room")
    poses = np.asarray(rooms.pose_grid(room, spacing=1.0, norient=2), dtype=np.float64)
    return room, poses


def test_loss_gradient_wrt_amplitudes_through_micsynth_matches_finite_differences(
    room_and_poses,
):
    room, poses = room_and_poses
    torch.manual_seed(0)
    a0 = 0.2 * torch.randn(NROTOR, NMOD, dtype=torch.float64)
    probe = synth_torch.MicSynth(room, sources.load_default_source_model(), 1, window=WINDOW)
    # Fixed frequency bins: the default bin set follows the amplitudes' energy and may jump
    # under a finite-difference step, which is a discontinuity, not a gradient error.
    synth = synth_torch.MicSynth(
        room, sources.load_default_source_model(), 1, window=WINDOW, bins=probe.bins_for(a0)
    )
    cfg = LocalizerConfig.small(window=WINDOW, nsub=8, width=16, heads=2, ff=16)
    model = Localizer(cfg).double()
    p = torch.as_tensor(poses[:2])
    target = torch.as_tensor(scale_xy(poses[:2, :2], room_bbox(room)))

    def loss(a):
        return ((model(synth(p, a), p[:, 2]) - target) ** 2).mean()

    a = a0.clone().requires_grad_(True)
    loss(a).backward()
    assert torch.all(torch.isfinite(a.grad)) and a.grad.abs().max() > 0
    # Directional central differences (3 random directions + 2 single amplitudes) instead
    # of a full 40-column gradcheck: the same property at 10 synthesis calls instead of 80.
    # float64 end to end; step h = 1e-5 rad: truncation h^2 |L'''| / 6 and rounding
    # 1e-16 |L| / h are both far below FD_RTOL times the derivatives seen here.
    gen = torch.Generator().manual_seed(1)
    dirs = [torch.randn(NROTOR, NMOD, dtype=torch.float64, generator=gen) for _ in range(3)]
    for i, j in ((0, 0), (3, 9)):
        e = torch.zeros(NROTOR, NMOD, dtype=torch.float64)
        e[i, j] = 1.0
        dirs.append(e)
    h = 1e-5
    with torch.no_grad():
        for v in dirs:
            fd = float((loss(a0 + h * v) - loss(a0 - h * v)) / (2 * h))
            an = float((a.grad * v).sum())
            assert abs(fd - an) <= FD_RTOL * abs(an) + FD_ATOL, (fd, an)


def test_one_joint_epoch_on_micsynth(tmp_path, room_and_poses):
    room, poses = room_and_poses
    synth = synth_torch.MicSynth(room, sources.load_default_source_model(), 1, window=WINDOW)
    meta = CheckpointMeta(
        room=room.name,
        bbox=room_bbox(room),
        mic_array=tuple(tuple(r) for r in default_mic_array().tolist()),
        window=WINDOW,
        fs=float(FS),
        order=1,
        spacing=1.0,
        norient=2,
        pose_digest=pose_digest(poses),
    )
    cfg = TrainConfig(epochs=1, batch=8, lr_localizer=1e-3)
    loc = LocalizerConfig.small(window=WINDOW, nsub=16, width=16, heads=2, ff=16)
    res = train(synth, poses, meta, loc, cfg, tmp_path, log=None, fly_check=None)
    assert np.isfinite(res.rows[0]["val_rms_mean"])
    assert not torch.equal(res.amplitudes, torch.zeros(NROTOR, NMOD, dtype=torch.float64))

"""benchmarks.naf crosseval's pose-grid overlap (models trained on another grid)."""

import math

import numpy as np

from acoustics.rooms import load_room
from attacks.train import build_poses, split_indices
from benchmarks.naf import grid_overlap


def test_grid_overlap_counts_coincident_poses_per_split():
    room = load_room("room")
    a = build_poses(room, 0.4, 4)
    b = build_poses(room, 0.15, 8)
    splits = split_indices(b, 0)
    got = grid_overlap(a, b, splits)
    # Brute force: a pose of `a` is on `b` when x, y and yaw (mod 2π) all agree.
    for k, v in splits.items():
        d = np.abs(a[:, None, :2] - b[v][None, :, :2]).max(-1)
        dyaw = np.abs(np.angle(np.exp(1j * (a[:, None, 2] - b[v][None, :, 2]))))
        assert got[k] == int(((d < 1e-9) & (dyaw < 1e-9)).any(1).sum())
    # x, y on multiples of 1.2 m with yaws k·π/2 are on both grids; nothing else is.
    on_both = (np.isclose(np.mod(a[:, :2] / 1.2 + 0.5, 1.0), 0.5).all(1)).sum()
    assert sum(got.values()) == on_both > 0


def test_grid_overlap_wraps_yaw_and_misses_off_grid_poses():
    grid = np.array([[1.0, 2.0, 0.0], [1.0, 2.0, math.pi]])
    splits = {"train": np.array([0]), "test": np.array([1])}
    poses = np.array([[1.0, 2.0, 2 * math.pi], [1.0, 2.0, -math.pi], [1.0, 2.05, 0.0]])
    assert grid_overlap(poses, grid, splits) == {"train": 1, "test": 1}

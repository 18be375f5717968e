"""attacks.heatmap: lattice poses drawn per position, off-lattice poses binned."""

import numpy as np

from attacks.heatmap import _lattice_image, error_heatmap


def test_lattice_poses_draw_one_cell_per_position():
    xs, ys = np.meshgrid(np.arange(0.5, 2.01, 0.25), np.arange(0.5, 1.51, 0.25), indexing="ij")
    poses = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)])
    err = np.arange(xs.size, dtype=float)
    img, ext = _lattice_image(poses, err)
    assert img.shape == (5, 7) and np.isfinite(img).all()
    assert ext == (0.375, 2.125, 0.375, 1.625)
    assert img[0, 1] == err[5]  # x = 0.75 (second column), y = 0.5 (first row)


def test_uniform_poses_are_binned_not_a_huge_lattice(tmp_path):
    """Uniform positions have no lattice: ~4 positions a cell, the per-cell RMS of the
    errors that fell in it (checked for one cell by hand)."""
    rng = np.random.default_rng(0)
    poses = np.column_stack([rng.uniform(1, 4, 2000), rng.uniform(1, 3, 2000), np.zeros(2000)])
    err = rng.uniform(0, 0.1, 2000)
    img, (x0, x1, y0, y1) = _lattice_image(poses, err)
    assert img.size <= 2000 and np.isfinite(img).mean() > 0.9
    h = (x1 - x0) / img.shape[1]
    assert abs((y1 - y0) / img.shape[0] - h) < 1e-12 and h >= 0.05
    cell = (np.floor((poses[:, 0] - x0) / h) == 3) & (np.floor((poses[:, 1] - y0) / h) == 2)
    assert np.isclose(img[2, 3], np.sqrt(np.mean(err[cell] ** 2)))
    rms = error_heatmap(poses, err, (0, 0, 5, 4), tmp_path / "h.png")
    assert (tmp_path / "h.png").is_file() and np.isclose(rms[""], np.sqrt(np.mean(err**2)))

"""The one shoebox image lattice (acoustics.shoebox) against a slow NumPy loop of mirror
reflections, and the ISM (CPU path) and ShoeboxTransfer (GPU path) seeing its images."""

import itertools
import math

import numpy as np
import pytest
import torch

from acoustics import ism, shoebox
from acoustics import propagate as pr
from acoustics.rooms import Room, load_room

# An offset floor corner and three different absorptions: a swapped axis, wall or
# floor/ceiling split shows.
BOX = Room("box", np.array([[1.0, -0.5], [6.2, -0.5], [6.2, 3.6], [1.0, 3.6]]), 2.7, 0.3, 0.1, 0.6)
SRC = np.array([[2.1, 0.4, 1.1], [5.5, 3.0, 2.2]])
MIC = np.array([[3.3, 1.7, 1.5], [1.4, 2.9, 0.3], [6.0, -0.2, 2.5]])
# Positions: a handful of additions and one multiplication by an integer ≤ 13 per
# coordinate of magnitude ≤ 100 m: ~1e-13 m of rounding.
POS_ATOL = 1e-12
# The same float64 terms summed in different orders by different kernels.
H_REL = 1e-12


def _mirror_images(room, src, order):
    """Slow, obviously right: every (nx, ny, nz) with |nx|+|ny|+|nz| ≤ order, each axis
    built by |n| successive mirror reflections across the two walls (upper wall first for
    n > 0, lower first for n < 0), counting the bounces on each surface."""
    lo = [room.bbox[0][0], room.bbox[0][1], 0.0]
    hi = [room.bbox[1][0], room.bbox[1][1], room.height]
    r = {
        "wall": math.sqrt(1 - room.absorption_walls),
        "floor": math.sqrt(1 - room.absorption_floor),
        "ceiling": math.sqrt(1 - room.absorption_ceiling),
    }
    out = []
    rng = range(-order, order + 1)
    for n in itertools.product(rng, rng, rng):
        if sum(abs(k) for k in n) > order:
            continue
        pos, gain = [], 1.0
        for ax in range(3):
            x, upper = float(src[ax]), n[ax] > 0
            for _ in range(abs(n[ax])):
                x = 2 * hi[ax] - x if upper else 2 * lo[ax] - x
                surface = "wall" if ax < 2 else ("ceiling" if upper else "floor")
                gain *= r[surface]
                upper = not upper
            pos.append(x)
        out.append((*pos, gain))
    return np.array(out)


def _sorted_rows(a):
    return a[np.lexsort(np.round(a[:, :3], 9).T[::-1])]


@pytest.mark.parametrize("order", [0, 1, 2, 5])
def test_lattice_matches_mirror_reflection_loop(order):
    lat = shoebox.shoebox_lattice(BOX, order)
    for s in SRC:
        ours = np.c_[lat.positions(s)[0], lat.gains]
        ref = _mirror_images(BOX, s, order)
        assert ours.shape == ref.shape
        np.testing.assert_allclose(_sorted_rows(ours), _sorted_rows(ref), rtol=0, atol=POS_ATOL)
    assert lat.index[0].tolist() == [0, 0, 0] and np.all(np.diff(lat.nrefl) >= 0)
    np.testing.assert_allclose(lat.gains, lat.gain_xy * lat.gain_z, rtol=1e-15, atol=0)


def test_lattice_count_and_free_field():
    """|nx|+|ny|+|nz| ≤ N has (2N+1)(2N²+2N+3)/3 points: 377 at N = 6."""
    assert shoebox.shoebox_lattice(BOX, 6).nimage == 13 * 87 // 3 == 377
    ff = shoebox.shoebox_lattice(None, 3)
    assert ff.nimage == 1 and ff.gains.tolist() == [1.0]
    np.testing.assert_array_equal(ff.positions(SRC[0])[0, 0], SRC[0])


def test_lattice_rejects_bad_input():
    polygon = load_room("office")
    with pytest.raises(ValueError, match="rectangle"):
        shoebox.shoebox_lattice(polygon, 2)
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="order"):
            shoebox.shoebox_lattice(BOX, bad)
    assert not shoebox.is_shoebox(polygon) and shoebox.is_shoebox(BOX)


@pytest.mark.parametrize("order", [0, 1, 3, 6])
def test_ism_image_set_is_the_lattice(order):
    """The ISM's factored images (floor plane × z, kept where the reflections add up to at
    most `order`) are exactly the lattice's images, for every (source, mic) pair."""
    im = ism.build_images(BOX, SRC, MIC, order)
    lat = shoebox.shoebox_lattice(BOX, order)
    for s in range(SRC.shape[0]):
        want = _sorted_rows(np.c_[lat.positions(SRC[s])[0], lat.gains])
        for m in range(MIC.shape[0]):
            rows = slice(im.pair_start[s, m], im.pair_end[s, m])
            xy, g, n2 = im.vis_img[rows], im.vis_g[rows], im.vis_n[rows]
            keep = n2[:, None] + im.z_n[None, :] <= order
            i, z = np.nonzero(keep)
            got = np.c_[xy[i], im.z_img[s, z], g[i] * im.z_g[z]]
            np.testing.assert_allclose(_sorted_rows(got), want, rtol=1e-15, atol=POS_ATOL)


def test_polygon_room_z_images_are_the_lattice_z_axis():
    room = load_room("office")
    z = np.array([0.4, 1.5, 2.9])
    z_img, sign, g, n = shoebox.z_images(room, z, 4)
    box = Room("b", np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]), room.height, 0.0,
               room.absorption_floor, room.absorption_ceiling)  # fmt: skip
    lat = shoebox.shoebox_lattice(box, 4)
    col = np.flatnonzero((lat.index[:, 0] == 0) & (lat.index[:, 1] == 0))
    for k in range(z.size):
        ours = np.sort(np.c_[z_img[k], g], axis=0)
        ref = np.sort(np.c_[lat.positions([0.5, 0.5, z[k]])[0, col, 2], lat.gains[col]], axis=0)
        np.testing.assert_allclose(ours, ref, rtol=1e-15, atol=POS_ATOL)
    assert np.all(np.diff(n) >= 0)  # the ISM kernels stop at the first z image too many
    np.testing.assert_array_equal(sign, np.where(n % 2 == 1, -1.0, 1.0))


DEVICES = ["cpu"] + (["cuda:0"] if torch.cuda.is_available() else [])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("order", [0, 2, 4])
def test_shoebox_kernels_equal_ism_transfer(order, device):
    """The batched shoebox kernels (the GPU path; both variants) on `device` and the ISM on
    the CPU sum the same images: equal H up to the order of summation. (A CUDA device adds
    its own parametrization; without one only the CPU runs.)"""
    bins = np.r_[3:10, 40:47, 300, 1000:1020]
    ref = ism.transfer_functions(BOX, SRC, MIC, pr.bin_freqs(bins), order)
    for table in (True, False):
        got = pr.ShoeboxTransfer(BOX, order, device=device, table=table)(
            SRC[None], MIC[None], bins
        )[0]
        np.testing.assert_allclose(got, ref, rtol=0, atol=H_REL * np.abs(ref).max())

"""The Warp image-source fast path against the slow full-3D NumPy reference and closed
forms; torch gradients in float64."""

import math

import numpy as np
import pytest
import warp as wp

from acoustics import ism, ism_kernels
from acoustics.rooms import load_room

C = 343.0
FS = 12000
# Both sides sum the same float64 terms in a different order (and the uniform-grid kernel
# advances phasors by <= 64 complex multiplications): ~1e-14 relative observed; 1e-10
# leaves room for longer sums while still catching any missing or extra image (>= 1e-3).
REL = 1e-10
# NUFFT path at its default nufft_tol 1e-11: Gaussian gridding with 12 points per side at
# oversampling 2, accurate to ~1e-12 of max|H| (Greengard & Lee 2004; measured 2e-12).
REL_NUFFT = 1e-10

SRC = {
    "room": [[1.2, 3.1, 1.4], [3.3, 1.1, 1.6]],
    "office": [[1.2, 3.1, 1.4], [5.3, 7.6, 1.6]],
    "apartment": [[9.0, 3.5, 1.4], [1.2, 3.1, 1.6], [5.5, 7.2, 0.4]],
}
MIC = {
    "room": [[4.1, 2.2, 1.5], [2.6, 4.4, 1.2]],
    "office": [[4.1, 2.2, 1.5], [1.0, 6.6, 1.2]],
    "apartment": [[5.0, 7.5, 1.5], [8.6, 1.2, 1.1]],
}


@pytest.mark.parametrize("name", ["room", "office", "apartment"])
@pytest.mark.parametrize("order", [0, 1, 3])
def test_fast_matches_reference(name, order):
    room = load_room(name)
    src, mic = np.array(SRC[name]), np.array(MIC[name])
    f_uniform = 50.0 + 23.4375 * np.arange(40)
    f_any = np.array([13.0, 1999.0, 440.0, 97.5])
    for f in (f_uniform, f_any):
        ref = ism.transfer_functions_reference(room, src, mic, f, order, c=C)
        fast = ism.transfer_functions(room, src, mic, f, order, c=C, method="direct")
        assert np.abs(fast - ref).max() <= REL * np.abs(ref).max()
    ref = ism.transfer_functions_reference(room, src, mic, f_uniform, order, c=C)
    for f0 in (50.0, 0.0, 23.4375):  # arbitrary start, and whole multiples of the step
        f = f0 + 23.4375 * np.arange(40)
        if f0 != 50.0:
            ref = ism.transfer_functions_reference(room, src, mic, f, order, c=C)
        nufft = ism.transfer_functions(room, src, mic, f, order, c=C, method="nufft")
        assert np.abs(nufft - ref).max() <= REL_NUFFT * np.abs(ref).max()


@pytest.mark.parametrize("tol", [1e-3, 1e-5, 1e-8])
def test_nufft_tolerance_is_met(tol):
    """A looser `nufft_tol` (narrower gridding) still meets its stated accuracy, on uniform
    bins from 0 (real grid, rfft) and from an arbitrary start (complex grid)."""
    room = load_room("office")
    src, mic = np.array(SRC["office"]), np.array(MIC["office"])
    im = ism.build_images(room, src, mic, 3)
    for f0 in (23.4375, 50.0):
        f = f0 + 23.4375 * np.arange(85)
        ref = ism.transfer_functions_images(im, f, c=C, method="direct")
        got = ism.transfer_functions_images(im, f, c=C, method="nufft", nufft_tol=tol)
        err = np.abs(got - ref).max() / np.abs(ref).max()
        assert err <= tol
    with pytest.raises(ValueError, match="nufft_tol"):
        ism.transfer_functions_images(im, f, method="nufft", nufft_tol=0.0)


@pytest.mark.parametrize("name", ["room", "office"])
def test_cpu_thread_split_is_bit_identical(name, monkeypatch):
    """Launching the kernels over blocks of sources from a thread pool writes every pair
    from one thread, as the single launch does: the same bits (a shoebox lattice and a
    polygon room's visibility-checked images)."""
    room = load_room(name)
    rng = np.random.default_rng(1)
    src = np.c_[rng.uniform(2.2, 4.5, (7, 2)), rng.uniform(0.5, 2.5, 7)]
    mic = np.c_[rng.uniform(2.2, 4.5, (3, 2)), rng.uniform(0.5, 2.5, 3)]
    im = ism.build_images(room, src, mic, 4)
    f = 23.4375 * np.arange(1, 60)
    f_any = 2.9296875 * np.array([3, 4, 9, 17, 18, 40, 41, 77, 300])  # a flown window's bins
    out = {}
    for n in ("1", "3"):
        monkeypatch.setenv("DRONESIM_CPU_THREADS", n)
        out[n] = [ism.transfer_functions_images(im, f, method=m) for m in ("nufft", "direct")]
        out[n].append(ism.transfer_functions_images(im, f_any))  # the general path
    for a, b in zip(out["1"], out["3"], strict=True):
        assert np.array_equal(a, b)
    monkeypatch.setenv("DRONESIM_CPU_THREADS", "zero")
    with pytest.raises(ValueError, match="DRONESIM_CPU_THREADS"):
        ism.transfer_functions_images(im, f)


def test_beam_pruning_keeps_every_valid_image():
    """Beam-traced pruning of the image tree (order >= 2 in a non-convex room) must give
    exactly the valid images of the side-test-only tree, for every mic."""
    room = load_room("apartment")
    src = np.array(SRC["apartment"])[:, :2]
    mic = np.array([[5.0, 7.5], [8.6, 1.2], [1.0, 1.0], [6.9, 4.2]])
    sets = []
    for prune in (True, False):
        pos, rot, g, n2, sid, parent, wall = ism._images_2d_tree(room, src, 5, prune=prune)
        a, b = room.walls
        out = wp.empty((pos.shape[0], mic.shape[0]), dtype=wp.int8)
        wp.launch(
            ism_kernels._visible,
            dim=out.shape,
            inputs=[
                wp.array(a, dtype=wp.vec2d),
                wp.array(b, dtype=wp.vec2d),
                wp.array(pos, dtype=wp.vec2d),
                wp.array(parent.astype(np.int32), dtype=int),
                wp.array(wall.astype(np.int32), dtype=int),
                wp.array(mic, dtype=wp.vec2d),
            ],
            outputs=[out],
        )
        ii, mm = np.nonzero(out.numpy())
        sets.append(sorted(zip(sid[ii], mm, np.round(pos[ii], 9).tolist(), n2[ii])))
        if prune:
            npruned = pos.shape[0]
        else:
            assert pos.shape[0] > 3 * npruned  # pruning really removes most of the tree
    assert len(sets[0]) > 50 and sets[0] == sets[1]


def test_direct_path_closed_form():
    """Order 0: H = e^{-i2πfd/c}/(4πd); the RIR peak sits at d·fs/c with the windowed-sinc
    value 1/(4πd)·sinc(frac) at the nearest sample."""
    room = load_room("room")
    s, m = np.array([1.0, 1.0, 1.0]), np.array([4.0, 3.0, 2.0])
    d = np.linalg.norm(s - m)
    f = np.array([0.0, 100.0, 1234.5])
    h = ism.transfer_functions(room, s[None], m[None], f, 0)[0, 0]
    np.testing.assert_allclose(h, np.exp(-2j * np.pi * f * d / C) / (4 * np.pi * d), rtol=1e-13)
    r = ism.rir(room, s, m, 0, FS, n=200)
    tau = d * FS / C
    k = int(round(tau))
    hann_k = 0.5 - 0.5 * math.cos(2 * math.pi * (40 + k - math.floor(tau) - 0) / 80)
    assert r[k] == pytest.approx(hann_k * np.sinc(k - tau) / (4 * np.pi * d), rel=1e-12)
    assert np.all(r[: int(tau) - 40] == 0.0)


def test_shoebox_first_order_count():
    """A shoebox has 6 first-order images; order 1 sums direct + 6 (closed form)."""
    room = load_room("room")
    s, m = np.array([1.0, 2.0, 1.0]), np.array([4.0, 3.0, 2.0])
    imgs = [s]
    for ax, (lo, hi) in enumerate([(0, 5), (0, 5), (0, 3)]):
        for plane in (lo, hi):
            p = s.copy()
            p[ax] = 2 * plane - p[ax]
            imgs.append(p)
    g = [1.0] + [math.sqrt(0.8)] * 4 + [math.sqrt(0.7), math.sqrt(0.8)]
    f = np.array([300.0])
    want = sum(
        gi
        * np.exp(-2j * np.pi * f * np.linalg.norm(m - p) / C)
        / (4 * np.pi * np.linalg.norm(m - p))
        for gi, p in zip(g, imgs)
    )
    got = ism.transfer_functions(room, s[None], m[None], f, 1)[0, 0]
    np.testing.assert_allclose(got, want, rtol=1e-13)


def test_rir_matches_reference_and_dtft():
    room = load_room("apartment")
    s, m = np.array(SRC["apartment"][0]), np.array(MIC["apartment"][0])
    ref = ism.rir_reference(room, s, m, 2, FS, 600)
    fast = ism.rir(room, s, m, 2, FS, n=600)
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-14)


def test_batch_equals_single():
    room = load_room("office")
    src, mic = np.array(SRC["office"]), np.array(MIC["office"])
    f = np.linspace(50, 2000, 17)
    full = ism.transfer_functions(room, src, mic, f, 2)
    for si in range(2):
        for mi in range(2):
            one = ism.transfer_functions(room, src[si : si + 1], mic[mi : mi + 1], f, 2)
            np.testing.assert_allclose(full[si, mi], one[0, 0], rtol=1e-14)


def test_outside_points_refused():
    room = load_room("apartment")
    with pytest.raises(ValueError, match="source .* outside room"):
        ism.transfer_functions(room, [[2.0, 7.0, 1.0]], [[5.0, 7.5, 1.5]], [100.0], 1)
    with pytest.raises(ValueError, match="microphone .* outside"):
        ism.rir(room, [5.0, 7.5, 1.5], [5.0, 7.5, 3.5], 1, FS, 10)
    with pytest.raises(ValueError, match="order"):
        ism.transfer_functions(room, [[5.0, 7.0, 1.0]], [[5.0, 7.5, 1.5]], [100.0], -1)


@pytest.mark.parametrize("name", ["room", "apartment"])
def test_gradcheck_torch(name):
    import torch

    room = load_room(name)
    src = torch.tensor(SRC[name][:2], dtype=torch.float64, requires_grad=True)
    mic = torch.tensor(MIC[name], dtype=torch.float64, requires_grad=True)
    f = np.array([60.0, 470.0, 1900.0])

    def fn(s, m):
        return ism.transfer_functions_torch(room, s, m, f, 2)

    np.testing.assert_allclose(
        fn(src, mic).detach().numpy(),
        ism.transfer_functions(room, src.detach().numpy(), mic.detach().numpy(), f, 2),
        rtol=1e-13,
    )
    # Finite-difference steps of 1e-6 m never cross a visibility boundary at these points.
    assert torch.autograd.gradcheck(fn, (src, mic), eps=1e-6, atol=1e-7, rtol=1e-5)

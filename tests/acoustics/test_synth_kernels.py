"""Synthesis and propagation Warp kernels against NumPy references and closed forms."""

import numpy as np
import pytest

from acoustics import propagate as pr
from acoustics import synthesis as sy
from acoustics.rooms import Room
from acoustics.shoebox import shoebox_lattice
from acoustics.sources import RotorSourceModel
from dronesim.constants import SAMPLES_PER_REV

BASE_WORK_SPIN = (+1, -1, -1, +1)
"""The rotors' spin signs of the base work (Serussi et al. 2024; assets/quadrotor.xml's
notes): +1 = counter-clockwise seen from above. Typed here, not imported from the code
under test, so a flipped constant there fails this reference."""

# float64 sums of a few cosines of arguments up to ~1e3 rad: the argument carries
# ~1e3·eps ≈ 2e-13 rad of rounding, times amplitudes O(1) and a few terms.
SIGNAL_ATOL = 1e-10
# Periodic (FFT) vs time-domain convolution in float64: both are sums of ~1e4 terms of
# size ≤ 1, so rounding stays well below 1e-11 relative to the signal's peak.
MODES_RTOL = 1e-11
# float32 transfer kernel: the phase 2π k df d/c reaches ~1e3 rad for the far images, so
# float32's 6e-8 relative rounding gives ~1e-4 rad of phase error.
H32_RTOL = 3e-4
# pyroomacoustics stores image damping in float32.
PRA_ATOL = 1e-6


@pytest.fixture(scope="module")
def kernel_model(random_source_model):
    """`kernel_model(rng, nsrc=3, harmonics=(2, 4, 6, 8))`: random sources 0.1 m apart."""

    def model(rng, nsrc=3, harmonics=(2, 4, 6, 8)):
        return random_source_model(rng, nsrc, harmonics, spread=0.1)

    return model


def _room():
    floor = np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 4.0], [0.0, 4.0]])
    return Room("box", floor, 3.0, 0.3, 0.2, 0.5)


def test_source_signals_match_numpy_loop(kernel_model):
    rng = np.random.default_rng(0)
    model = kernel_model(rng)
    theta = rng.uniform(-500, 500, size=(4, 37))
    x = sy.source_signals(theta, model)
    nsrc = model.offsets.shape[0]
    ref = np.full_like(x, np.nan)
    for r in range(4):
        for q in range(nsrc):
            for t in range(theta.shape[1]):
                psi = BASE_WORK_SPIN[r] * theta[r, t]
                ref[r * nsrc + q, t] = sum(
                    model.amps[q, h] * np.cos(model.harmonics[h] * psi + model.phases[q, h])
                    for h in range(model.harmonics.size)
                )
    np.testing.assert_allclose(x, ref, rtol=0, atol=SIGNAL_ATOL)


def test_source_signals_reject_bad_input(kernel_model):
    rng = np.random.default_rng(0)
    model = kernel_model(rng)
    with pytest.raises(ValueError, match="theta"):
        sy.source_signals(np.zeros((3, 10)), model)
    with pytest.raises(ValueError, match="non-finite"):
        sy.source_signals(np.full((4, 10), np.nan), model)
    bad = RotorSourceModel(model.offsets, model.harmonics, model.amps[:, :2], model.phases)
    with pytest.raises(ValueError, match="amps"):
        sy.source_signals(np.zeros((4, 10)), bad)


def test_periodic_rir_dft_equals_free_field_transfer():
    """D_n(l − τ)/(4πd) has DFT e^{-i2πkτ/n}/(4πd) (closed form) below Nyquist."""
    rng = np.random.default_rng(1)
    n = 256
    src = rng.uniform(0, 3, size=(4, 3))
    mic = rng.uniform(0, 3, size=(2, 3))
    rir = pr.free_field_periodic_rir(src, mic, n=n)
    k = np.arange(n // 2 + 1)
    H = pr.free_field_transfer(src, mic, pr.bin_freqs(k, period=n))
    D = np.fft.rfft(rir, axis=-1)
    np.testing.assert_allclose(D[..., :-1], H[..., :-1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(D[..., -1], H[..., -1].real, rtol=0, atol=1e-12)


def test_periodic_mode_equals_linear_convolution_after_transient(kernel_model):
    """Steady state = linear convolution once t ≥ L − 1 (the RIR length), for a periodic x.

    Period 512 (one revolution): unmodulated shaft angles make every source periodic.
    The RIR (length 512 < signal 1536) is the free-field band-limited fractional delay,
    whose DFT at the bins equals H (test above), so both modes see the same room.
    """
    rng = np.random.default_rng(2)
    n = SAMPLES_PER_REV
    model = kernel_model(rng, nsrc=2)
    theta = sy.sine_shaft_angles(np.zeros((4, 10)), n=3 * n)
    x = sy.source_signals(theta, model)
    src = rng.uniform(0.5, 4.0, size=(x.shape[0], 3))
    mic = rng.uniform(0.5, 4.0, size=(3, 3))
    bins = np.arange(n // 2 + 1)
    H = pr.free_field_transfer(src, mic, pr.bin_freqs(bins, period=n))
    y_per = pr.periodic_mic_signals(x[:, :n], H, bins, window=3 * n, period=n)
    rir = pr.free_field_periodic_rir(src, mic, n=n)
    y_lin = pr.linear_mic_signals(x, rir)
    scale = np.abs(y_per).max()
    err = np.abs(y_lin[:, n - 1 :] - y_per[:, n - 1 :]).max() / scale
    assert err < MODES_RTOL
    # the transient is real: before the room has filled, the two differ
    assert np.abs(y_lin[:, :50] - y_per[:, :50]).max() / scale > 1e-3


def test_periodic_batched_equals_per_item():
    rng = np.random.default_rng(3)
    n = 256
    x = rng.normal(size=(2, 5, n))
    bins = np.array([1, 2, 3, 10, 11, 40, 128])
    H = rng.normal(size=(2, 5, 3, bins.size)) + 1j * rng.normal(size=(2, 5, 3, bins.size))
    yb = pr.periodic_mic_signals(x, H, bins, window=600, period=n)
    for b in range(2):
        np.testing.assert_allclose(
            yb[b], pr.periodic_mic_signals(x[b], H[b], bins, window=600, period=n), atol=1e-12
        )


def test_shoebox_images_match_pyroomacoustics():
    pra = pytest.importorskip("pyroomacoustics")
    room = _room()
    src = np.array([1.0, 2.0, 1.5])
    walls = {k: pra.Material(room.absorption_walls) for k in ("east", "west", "north", "south")}
    mats = walls | {
        "floor": pra.Material(room.absorption_floor),
        "ceiling": pra.Material(room.absorption_ceiling),
    }
    ref = pra.ShoeBox([5, 4, 3], fs=12000, materials=mats, max_order=3, air_absorption=False)
    ref.add_source(src)
    ref.add_microphone([3.0, 1.0, 1.2])
    ref.image_source_model()
    lat = shoebox_lattice(room, 3)
    ours = np.c_[lat.positions(src)[0], lat.gains]
    theirs = np.c_[ref.sources[0].images.T, ref.sources[0].damping[0]]
    assert ours.shape == theirs.shape
    ours = ours[np.lexsort(ours[:, :3].round(9).T)]
    theirs = theirs[np.lexsort(theirs[:, :3].round(9).T)]
    np.testing.assert_allclose(ours, theirs, atol=PRA_ATOL)


def test_shoebox_kernel_matches_numpy_sum_over_images():
    rng = np.random.default_rng(4)
    room = _room()
    src = rng.uniform(0.5, 2.5, size=(2, 5, 3))
    mic = rng.uniform(0.5, 2.5, size=(2, 3, 3))
    bins = np.r_[3:10, 40:47, 100, 200:230, 2048]  # 200:230 spans several chunks
    ref = np.stack(
        [pr.room_transfer(room, src[b], mic[b], pr.bin_freqs(bins), 3) for b in range(2)]
    )
    h64 = pr.ShoeboxTransfer(room, 3)(src, mic, bins)
    np.testing.assert_allclose(h64, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    fused = pr.ShoeboxTransfer(room, 3, table=False)(src, mic, bins)
    np.testing.assert_allclose(fused, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    for table in (True, False):
        h32 = pr.ShoeboxTransfer(room, 3, dtype=np.float32, table=table)(src, mic, bins)
        assert np.abs(h32 - ref).max() < H32_RTOL * np.abs(ref).max()
    # free field: one image, the source
    ff = pr.ShoeboxTransfer(None, 0)(src, mic, bins)
    np.testing.assert_allclose(
        ff[1], pr.free_field_transfer(src[1], mic[1], pr.bin_freqs(bins)), atol=1e-14
    )


def test_select_bins_error_within_bound(kernel_model):
    """Dropping bins holding a fraction δ of the energy: x's relative RMS error ≤ √δ, and
    the mic error energy ≤ max_k Σ_{s,m}|H|² · δ · E_x (Cauchy–Schwarz per bin)."""
    rng = np.random.default_rng(5)
    model = kernel_model(rng, nsrc=4, harmonics=tuple(range(2, 42, 2)))
    amp = rng.normal(size=(4, 10)) * 0.03
    x = sy.source_signals(sy.sine_shaft_angles(amp), model)
    src = rng.uniform(0.5, 4.0, size=(x.shape[0], 3))
    mic = rng.uniform(0.5, 4.0, size=(2, 3))
    every = np.arange(x.shape[1] // 2 + 1)
    Hall = pr.free_field_transfer(src, mic, pr.bin_freqs(every))
    y_all = pr.periodic_mic_signals(x, Hall, every, window=x.shape[1])
    for delta in (1e-4, 1e-8):
        bins = pr.select_bins(x, delta)
        assert bins.size < every.size // 2  # the structure is really exploited
        X = np.zeros((x.shape[0], every.size), complex)
        X[:, bins] = np.fft.rfft(x)[:, bins]
        xb = np.fft.irfft(X, n=x.shape[1])
        assert np.sum((xb - x) ** 2) <= delta * np.sum(x**2) * (1 + 1e-9)
        y = pr.periodic_mic_signals(x, Hall[..., bins], bins, window=x.shape[1])
        bound = (np.abs(Hall) ** 2).sum(axis=(0, 1)).max() * delta * np.sum(x**2)
        assert np.sum((y - y_all) ** 2) <= bound


def test_bin_chunks_cover_bins_in_consecutive_pieces():
    bins = np.r_[0, 5:25, 30, 31, 100:103]
    k0, off, ln = pr.bin_chunks(bins, chunk=8)
    assert ln.max() <= 8
    rebuilt = np.concatenate([np.arange(a, a + n) for a, n in zip(k0, ln)])
    np.testing.assert_array_equal(rebuilt, bins)
    np.testing.assert_array_equal(off, np.r_[0, np.cumsum(ln)[:-1]])


@pytest.mark.parametrize("name", ["room", "apartment", None])
def test_room_transfer_blocks_equal_one_call_per_block(name):
    """The image set built once for every block of bins gives exactly (bit for bit) what one
    `room_transfer` per block gives, in a shoebox, a polygon room and the free field."""
    from acoustics.rooms import load_room

    room = None if name is None else load_room(name)
    rng = np.random.default_rng(11)
    centre = np.array([2.5, 2.5, 1.5]) if name != "apartment" else np.array([5.0, 3.0, 1.5])
    src = centre + rng.uniform(-0.2, 0.2, size=(6, 3))
    mic = centre + rng.uniform(-0.9, 0.9, size=(4, 3)) * [1, 1, 0.1]
    blocks = [pr.bin_freqs(np.r_[3:40]), pr.bin_freqs(np.r_[512:560]), pr.bin_freqs(np.r_[900:905])]
    for order in (1, 2):
        got = pr.room_transfer_blocks(room, src, mic, blocks, order)
        want = [pr.room_transfer(room, src, mic, f, order) for f in blocks]
        assert len(got) == len(want)
        for g, w in zip(got, want):
            assert g.shape == w.shape and np.array_equal(g, w)

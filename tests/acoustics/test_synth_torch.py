"""Torch bridge: float64 gradient checks, and agreement with the NumPy/Warp path."""

import numpy as np
import pytest
import torch

from acoustics import propagate as pr
from acoustics import synth_torch as st
from acoustics import synthesis as sy
from dronesim.constants import NMIC, P

BASE_WORK_SPIN = (+1, -1, -1, +1)
"""The base work's spin signs (+1 = counter-clockwise seen from above; Serussi et al. 2024),
typed here: the reference `sy.source_signals` reads the package's ROTOR_SPIN, so a flip of
that constant makes the two disagree instead of flipping both."""

# Steady-state synthesis via torch vs via NumPy: the same float64 FFT arithmetic.
FORWARD_RTOL = 1e-10
# gradcheck defaults (eps 1e-6, atol 1e-5, rtol 1e-3) suit float64 central differences
# of smooth functions with O(1) derivatives.


@pytest.fixture(scope="module")
def small_model(random_source_model):
    """`small_model(rng, nsrc=2, harmonics=(2, 4))`: a random source model on 2 harmonics."""

    def model(rng, nsrc=2, harmonics=(2, 4)):
        return random_source_model(rng, nsrc, harmonics)

    return model


def _f64(a, grad=False):
    return torch.tensor(np.asarray(a), dtype=torch.float64, requires_grad=grad)


def test_source_signals_fn_gradcheck(small_model):
    rng = np.random.default_rng(0)
    m = small_model(rng)
    theta = _f64(sy.sine_shaft_angles(rng.normal(size=(4, 10)) * 0.1, n=24), True)
    amps, phases = _f64(m.amps, True), _f64(m.phases, True)
    spin, harm = _f64(BASE_WORK_SPIN), _f64(m.harmonics)
    out = st.SourceSignalsFn.apply(theta, amps, phases, spin, harm)
    np.testing.assert_allclose(out.detach().numpy(), sy.source_signals(theta.detach().numpy(), m))
    assert torch.autograd.gradcheck(
        lambda t, a, p: st.SourceSignalsFn.apply(t, a, p, spin, harm), (theta, amps, phases)
    )
    # frozen source model (training): the dedicated θ-only adjoint kernel
    a0, p0 = amps.detach(), phases.detach()
    assert torch.autograd.gradcheck(
        lambda t: st.SourceSignalsFn.apply(t, a0, p0, spin, harm), theta
    )


def test_bin_mix_fn_gradcheck():
    rng = np.random.default_rng(1)
    hr, hi = (_f64(rng.normal(size=(2, 3, 2, 4)), True) for _ in range(2))
    xr, xi = (_f64(rng.normal(size=(1, 3, 4)), True) for _ in range(2))
    yr, yi = st.BinMixFn.apply(hr, hi, xr, xi)
    H = hr.detach().numpy() + 1j * hi.detach().numpy()
    X = xr.detach().numpy() + 1j * xi.detach().numpy()
    np.testing.assert_allclose(yr.detach().numpy() + 1j * yi.detach().numpy(), pr.mix_bins(H, X))
    assert torch.autograd.gradcheck(st.BinMixFn.apply, (hr, hi, xr, xi))


@pytest.mark.parametrize("batched", [False, True])
@pytest.mark.parametrize("wrt", ["all", "x", "h"])
def test_bin_mix_fn_adjoint_kernels(batched, wrt, monkeypatch):
    """The dedicated adjoint kernels (X shared or per pose; grads only where asked), with
    the CPU block split over 3 threads for B = 5 poses."""
    monkeypatch.setenv("DRONESIM_CPU_THREADS", "3")
    rng = np.random.default_rng(2)
    hr, hi = (_f64(rng.normal(size=(5, 3, 2, 4)), wrt in ("all", "h")) for _ in range(2))
    xr, xi = (_f64(rng.normal(size=(5 if batched else 1, 3, 4)), wrt != "h") for _ in range(2))
    yr, yi = st.BinMixFn.apply(hr, hi, xr, xi)
    X = xr.detach().numpy() + 1j * xi.detach().numpy()
    H = hr.detach().numpy() + 1j * hi.detach().numpy()
    ref = np.einsum("bsmk,bsk->bmk", H, np.broadcast_to(X, (5, *X.shape[1:])))
    np.testing.assert_allclose(yr.detach().numpy() + 1j * yi.detach().numpy(), ref)
    args = [t for t in (hr, hi, xr, xi) if t.requires_grad]

    def f(*a):
        it = iter(a)
        full = [next(it) if t.requires_grad else t for t in (hr, hi, xr, xi)]
        return st.BinMixFn.apply(*full)

    assert torch.autograd.gradcheck(f, tuple(args))


def test_free_field_transfer_torch_equals_numpy_and_gradcheck():
    """The one free-field transfer on torch tensors (batched, differentiable) equals its
    NumPy evaluation per batch item; float64 gradcheck in the source and mic positions."""
    rng = np.random.default_rng(2)
    src = _f64(rng.uniform(0, 2, size=(2, 3, 3)), True)
    mic = _f64(rng.uniform(2.5, 4, size=(2, 2, 3)), True)
    f = _f64([3.0, 47.0, 900.0])
    h = pr.free_field_transfer(src, mic, f)
    ref = np.stack(
        [pr.free_field_transfer(src[b].detach(), mic[b].detach(), f.numpy()) for b in range(2)]
    )
    np.testing.assert_allclose(h.detach().numpy(), ref, rtol=1e-12)
    assert torch.autograd.gradcheck(
        lambda s, m: torch.view_as_real(pr.free_field_transfer(s, m, f)), (src, mic)
    )


def test_positions_torch_match_numpy(small_model):
    from acoustics import mics

    rng = np.random.default_rng(3)
    m = small_model(rng, nsrc=3)
    poses = rng.uniform(0, 3, size=(2, 3))
    pt = _f64(poses)
    for b in range(2):
        np.testing.assert_allclose(
            st.mic_positions_torch(pt)[b].numpy(), mics.mic_positions(poses[b]), atol=1e-14
        )
        np.testing.assert_allclose(
            st.source_positions_torch(pt, _f64(m.offsets))[b].numpy(),
            mics.drone_source_positions(poses[b], m),
            atol=1e-14,
        )


@pytest.fixture(scope="module")
def synth_of(small_model):
    """`synth_of(rng, window=P, **kw)`: a free-field MicSynth on a small random model and
    random amplitudes drawn from `rng`, with its bins: (synth, model, amplitudes, bins)."""

    def synth(rng, window=P, **kw):
        m = small_model(rng)
        amp0 = rng.normal(size=(4, 10)) * 0.02
        bins = st.modulation_bins(m, amp0, 1e-8)
        return st.MicSynth(None, m, 0, window=window, bins=bins, **kw), m, amp0, bins

    return synth


def test_micsynth_forward_matches_numpy_path(synth_of):
    rng = np.random.default_rng(4)
    syn, m, amp0, bins = synth_of(rng, window=P + 100)
    poses = rng.uniform(1, 4, size=(2, 3))
    y = syn(_f64(poses), _f64(amp0)).detach().numpy()
    assert y.shape == (2, NMIC, P + 100)
    from acoustics import mics

    x = sy.source_signals(sy.sine_shaft_angles(amp0), m)
    for b in range(2):
        H = pr.free_field_transfer(
            mics.drone_source_positions(poses[b], m),
            mics.mic_positions(poses[b]),
            pr.bin_freqs(bins),
        )
        ref = pr.periodic_mic_signals(x, H, bins, window=P + 100)
        np.testing.assert_allclose(y[b], ref, rtol=0, atol=FORWARD_RTOL * np.abs(ref).max())
    # the transfer bins are cached per pose and exposed
    assert len(syn._cache) == 2
    h = syn.transfer(_f64(poses), bins)
    assert h.shape == (2, 4 * m.offsets.shape[0], NMIC, bins.size)


def test_micsynth_rotor_delays_match_shaft_angles_sampled_late(synth_of):
    """Per-rotor delays (poses' extra columns) against the obviously right reference: the
    source signals computed from each rotor's shaft angles sampled d_r samples earlier
    (θ_r(t - d_r); fractional d too: the sound is a finite sum of harmonics, so sampling it
    at shifted times is the exact delay), then the NumPy propagation."""
    rng = np.random.default_rng(14)
    syn, m, amp0, bins = synth_of(rng, window=P)
    pose = rng.uniform(1, 4, size=3)
    delays = np.array([3.0, -17.0, 0.0, 2.5])
    y = syn(_f64(np.r_[pose, delays][None]), _f64(amp0)).detach().numpy()[0]
    from acoustics import mics

    n = np.arange(P, dtype=np.float64)
    theta = np.stack([sy.sine_shaft_angles(amp0, samples=n - d)[r] for r, d in enumerate(delays)])
    x = sy.source_signals(theta, m)
    H = pr.free_field_transfer(
        mics.drone_source_positions(pose, m), mics.mic_positions(pose), pr.bin_freqs(bins)
    )
    ref = pr.periodic_mic_signals(x, H, bins, window=P)
    np.testing.assert_allclose(y, ref, rtol=0, atol=FORWARD_RTOL * np.abs(ref).max())
    # Zero delays are the plain pose; a common integer delay is a circular shift.
    y0 = syn(_f64(pose[None]), _f64(amp0)).detach().numpy()[0]
    z = syn(_f64(np.r_[pose, np.zeros(4)][None]), _f64(amp0)).detach().numpy()[0]
    np.testing.assert_array_equal(z, y0)
    c = syn(_f64(np.r_[pose, np.full(4, 5.0)][None]), _f64(amp0)).detach().numpy()[0]
    np.testing.assert_allclose(c, np.roll(y0, 5, axis=-1), rtol=0, atol=1e-10 * np.abs(y0).max())
    with pytest.raises(ValueError, match="finite"):
        syn(_f64(np.r_[pose, [0, np.nan, 0, 0]][None]), _f64(amp0))


def test_micsynth_theta_offset_adds_to_the_schedule_angles(small_model):
    """set_theta_offset (the flown ripple): the same as the NumPy path fed the schedule's
    shaft angles plus the offset; its bins follow the offset; bad offsets are refused."""
    rng = np.random.default_rng(15)
    m = small_model(rng)
    amp0 = rng.normal(size=(4, 10)) * 0.02
    syn = st.MicSynth(None, m, 0, window=P, energy_fraction=1e-8)
    off = 0.05 * np.sin(2 * np.pi * np.outer([1, 2, 3, 1], np.arange(P)) / P)
    syn.set_theta_offset(off)
    bins = syn.bins_for(_f64(amp0))
    assert np.array_equal(bins, st.modulation_bins(m, amp0, 1e-8, theta_offset=off))
    pose = rng.uniform(1, 4, size=3)
    y = syn(_f64(pose[None]), _f64(amp0)).detach().numpy()[0]
    from acoustics import mics

    x = sy.source_signals(sy.sine_shaft_angles(amp0) + off, m)
    H = pr.free_field_transfer(
        mics.drone_source_positions(pose, m), mics.mic_positions(pose), pr.bin_freqs(bins)
    )
    ref = pr.periodic_mic_signals(x, H, bins, window=P)
    np.testing.assert_allclose(y, ref, rtol=0, atol=FORWARD_RTOL * np.abs(ref).max())
    syn.set_theta_offset(None)
    assert not np.array_equal(syn(_f64(pose[None]), _f64(amp0)).detach().numpy()[0], y)
    for bad in (np.zeros((4, 10)), np.full((4, P), np.nan)):
        with pytest.raises(ValueError, match="theta offset"):
            syn.set_theta_offset(bad)


def test_micsynth_gradcheck_amplitudes_source_amps_and_poses(synth_of):
    rng = np.random.default_rng(5)
    syn, m, amp0, bins = synth_of(rng, window=P)
    proj = torch.randn(3, NMIC, P, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    poses = _f64(rng.uniform(1, 4, size=(1, 3)))

    def f(amplitudes, source_amps, p):
        y = syn(p, amplitudes, source_amps=source_amps)
        return (y[0][None] * proj).sum(dim=(1, 2))  # 3 random projections of the window

    a = _f64(amp0, True)
    sa = _f64(m.amps, True)
    assert torch.autograd.gradcheck(lambda a_, s_: f(a_, s_, poses), (a, sa))
    pg = _f64(poses.numpy(), True)
    assert torch.autograd.gradcheck(lambda p_: f(a.detach(), sa.detach(), p_), (pg,))


def test_micsynth_noise_relative_std(synth_of):
    rng = np.random.default_rng(6)
    syn, m, amp0, bins = synth_of(rng, noise=0.1, seed=3)
    clean = st.MicSynth(None, m, 0, window=P, bins=bins)
    poses = _f64(rng.uniform(1, 4, size=(1, 3)))
    y = syn(poses, _f64(amp0))
    y0 = clean(poses, _f64(amp0))
    ratio = ((y - y0).std() / y0.std()).item()
    # 8·4096 Gaussian samples: the std estimate's relative spread is 1/sqrt(2n) ≈ 0.4 %.
    assert abs(ratio - 0.1) < 0.1 * 0.03


def test_micsynth_rejects_bad_input(synth_of):
    rng = np.random.default_rng(7)
    syn, m, amp0, bins = synth_of(rng)
    with pytest.raises(ValueError, match="poses"):
        syn(_f64(np.zeros((2, 2))), _f64(amp0))
    with pytest.raises(ValueError, match="amplitudes"):
        syn(_f64(np.ones((1, 3))), _f64(np.zeros((4, 9))))


def test_modulation_bins_keep_gradient_sidebands_at_zero_modulation(small_model):
    """At A = 0 the sidebands carry no energy but the gradient lives there."""
    rng = np.random.default_rng(8)
    m = small_model(rng)
    bins = st.modulation_bins(m, np.zeros((4, 10)), 1e-10)
    lines = pr.select_bins(sy.source_signals(sy.sine_shaft_angles(np.zeros((4, 10))), m), 1e-10)
    assert set(lines) <= set(bins)
    assert {int(lines[0]) + 1, int(lines[0]) + 10} <= set(bins)


def test_micsynth_room_pose_gradient_through_ism_torch(small_model):
    """In a room, pose gradients go through acoustics.ism.transfer_functions_torch."""
    from acoustics.rooms import Room

    rng = np.random.default_rng(9)
    m = small_model(rng, nsrc=1)
    floor = np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 5.0], [0.0, 5.0]])
    room = Room("room", floor, 3.0, 0.3, 0.3, 0.3)
    amp = _f64(rng.normal(size=(4, 10)) * 0.02)
    syn = st.MicSynth(room, m, 1, window=P, bins=st.modulation_bins(m, amp.numpy(), 1e-6))
    proj = torch.randn(2, NMIC, P, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    p = _f64([[2.5, 2.4, 0.3]], True)
    # the cached (no-grad) path and the differentiable path give the same signals
    y0 = syn(p.detach(), amp)
    y1 = syn(p, amp)
    torch.testing.assert_close(y1.detach(), y0, rtol=0, atol=1e-10 * y0.abs().max().item())
    assert torch.autograd.gradcheck(lambda p_: (syn(p_, amp)[0][None] * proj).sum((1, 2)), (p,))


def test_micsynth_transfer_cache_is_bounded_and_exact_after_eviction(small_model):
    """Regression: the per-pose transfer cache grew without bound (OOM-killed at 23 GB while
    training on 776 poses). With a cap of about two poses, evicted poses are recomputed and
    the result is unchanged."""
    rng = np.random.default_rng(9)
    model = small_model(rng)
    poses = _f64([[0.0, 0.0, 0.0], [0.3, 0.1, 0.5], [-0.2, 0.4, 1.0]])
    full = st.MicSynth(None, model, 0)
    amps = torch.zeros(4, 10, dtype=torch.float64)
    ref = full(poses, amps)
    one = full.transfer(poses[:1])
    cap = int(2.5 * one.numel() * one.element_size())
    small = st.MicSynth(None, model, 0, cache_bytes=cap)
    y = torch.cat([small(poses[i : i + 1], amps) for i in (0, 1, 2, 0)])
    assert len(small._cache) <= 2
    assert small._cache_used <= small.cache_bytes
    torch.testing.assert_close(y[:3], ref, rtol=0, atol=0)
    torch.testing.assert_close(y[3], ref[0], rtol=0, atol=0)


def test_cache_cap_from_environment(monkeypatch, small_model):
    """DRONESIM_SYNTH_CACHE_GB sets the default cap; nonsense is refused by name."""
    model = small_model(np.random.default_rng(3))
    monkeypatch.setenv("DRONESIM_SYNTH_CACHE_GB", "0.5")
    assert st.MicSynth(None, model, 0).cache_bytes == 1 << 29
    assert st.MicSynth(None, model, 0, cache_bytes=7).cache_bytes == 7
    monkeypatch.setenv("DRONESIM_SYNTH_CACHE_GB", "lots")
    with pytest.raises(ValueError, match="DRONESIM_SYNTH_CACHE_GB"):
        st.MicSynth(None, model, 0)
    monkeypatch.delenv("DRONESIM_SYNTH_CACHE_GB")
    assert st.MicSynth(None, model, 0).cache_bytes == st.DEFAULT_CACHE_BYTES


def test_micsynth_batched_shoebox_path_equals_per_pose_ism(random_source_model, box_room):
    """The batched shoebox kernel (the CUDA default) and the per-pose image-source path
    (the CPU default) give the same transfers and signals (both sum the same images in
    float64; ~1e-13 relative observed), with a cache hit in the batch; a polygon room is
    refused by the shoebox path by name."""
    from acoustics.rooms import load_room

    rng = np.random.default_rng(4)
    m = random_source_model(rng)
    amp = _f64(rng.normal(size=(4, 10)) * 0.02)
    poses = _f64([[2.5, 2.4, 0.3], [1.9, 3.0, -1.0], [2.5, 2.4, 0.3], [3.1, 2.2, 2.0]])
    ys = {}
    for path in ("ism", "shoebox"):
        syn = st.MicSynth(box_room(), m, 2, window=P, transfer_path=path)
        syn(poses[:1], amp)  # one pose already cached when the batch comes
        ys[path] = syn(poses, amp)
    ref = ys["ism"]
    torch.testing.assert_close(ys["shoebox"], ref, rtol=0, atol=1e-10 * ref.abs().max().item())
    with pytest.raises(ValueError, match="rectangular"):
        st.MicSynth(load_room("office"), m, 1, transfer_path="shoebox")
    with pytest.raises(ValueError, match="transfer_path"):
        st.MicSynth(box_room(), m, 1, transfer_path="fast")


def test_dedicated_adjoints_equal_warp_tape_adjoints(monkeypatch, random_source_model, box_room):
    """A joint step's gradients (modulation amplitudes and poses' upstream signals) through
    the dedicated adjoint kernels equal Warp's generated adjoints on a Tape."""
    rng = np.random.default_rng(5)
    m = random_source_model(rng)
    poses = _f64([[2.5, 2.4, 0.3], [1.9, 3.0, -1.0], [3.1, 2.2, 2.0]])
    proj = torch.randn(3, NMIC, P, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    grads = {}
    for tape in (False, True):
        monkeypatch.setattr(st, "TAPE_ADJOINTS", tape)
        syn = st.MicSynth(box_room(), m, 1, window=P)
        amp = _f64(rng.normal(size=(4, 10)) * 0.02 if not grads else grads["amp0"], True)
        grads.setdefault("amp0", amp.detach().clone())
        (syn(poses, amp) * proj).sum().backward()
        grads[tape] = amp.grad.clone()
    torch.testing.assert_close(grads[False], grads[True], rtol=1e-10, atol=1e-12)


def test_transfer_cache_merges_new_bins_exactly(random_source_model, box_room):
    """When the modulation's bins move, only the new bins are computed and merged into the
    cached pose (in bin order): the transfers equal a fresh computation."""
    rng = np.random.default_rng(6)
    m = random_source_model(rng)
    poses = _f64([[2.5, 2.4, 0.3], [1.9, 3.0, -1.0]])
    b1 = np.array([8, 16, 24, 40, 41, 42])
    b2 = np.array([7, 16, 25, 40, 42, 100])
    syn = st.MicSynth(box_room(), m, 1, window=P)
    syn.transfer(poses, b1)
    got = syn.transfer(poses, b2)
    fresh = st.MicSynth(box_room(), m, 1, window=P).transfer(poses, b2)
    torch.testing.assert_close(got, fresh, rtol=0, atol=0)
    key = next(iter(syn._cache))
    assert np.array_equal(syn._cache[key][0], st.canonical_bins(np.union1d(b1, b2)))


def test_transfer_values_do_not_depend_on_the_cache_history(random_source_model, box_room):
    """A pose's transfer on runs of consecutive bins (the phasor recurrence and NUFFT paths,
    whose values depend on the grid a bin is computed in) is bit-identical whatever bins
    were asked for before: a training run resumed in a fresh process (empty cache) then
    synthesizes the same windows as an uninterrupted one. Before the transfers were
    computed on aligned blocks, this differed by ~1e-9 relative."""
    m = random_source_model(np.random.default_rng(7))
    poses = _f64([[2.5, 2.4, 0.3]])
    first, then = np.arange(3, 200), np.arange(150, 300)
    syn = st.MicSynth(box_room(), m, 2, window=P)
    syn.transfer(poses, first)
    got = syn.transfer(poses, then)
    fresh = st.MicSynth(box_room(), m, 2, window=P).transfer(poses, then)
    assert torch.equal(got, fresh)
    blocks = st.canonical_bins(np.array([5, 300]), block=256)
    assert np.array_equal(blocks, np.arange(512))

"""MicSynth's batched transfer paths "grid" (the gridded image sum) and "field" (a neural
field's room) against the per-pose image-source path, and `choose_transfer_path`."""

import numpy as np
import pytest
import torch

from acoustics import naf
from acoustics import synth_torch as st
from acoustics.rooms import load_room
from dronesim.constants import P

ROOM = load_room("room")

# The CPU grid is float64 with 11 kernel taps: 2e-11 of max|H| against the direct sum
# (docs/synthesis.md, "Gridded image sum"); 1e-9 leaves room for the irFFT's rounding.
CPU_TOL = 1e-9
# CUDA grids are float32 (7 taps): ~1e-6 of max|H|, float32 atomics add in a varying order.
CUDA_TOL = 5e-6


def _poses():
    return torch.tensor([[1.0, 1.5, 0.3], [3.9, 2.2, -2.0], [2.5, 4.1, 1.1]], dtype=torch.float64)


def _rel(a, b):
    return float((a - b).abs().max() / b.abs().max())


def _field_room(geo_order=3, seed=1):
    """A FieldRoom of `room` with a small random (non-zero) residual."""
    field = naf.NeuralAcousticField(
        ROOM, geo_order=geo_order, kmax=300, rank=3, width=8, depth=1, nfreq=4, seed=seed
    ).double()
    r = ROOM
    return naf.FieldRoom(
        name=r.name, floor=r.floor, height=r.height, absorption_walls=r.absorption_walls,
        absorption_floor=r.absorption_floor, absorption_ceiling=r.absorption_ceiling,
        field=field, field_path="test-field",
    )  # fmt: skip


def test_grid_path_equals_the_per_pose_ism_in_signals_and_transfers(random_source_model):
    rng = np.random.default_rng(3)
    m = random_source_model(rng)
    amp = torch.tensor(rng.normal(size=(4, st.NMOD)) * 0.05)
    ref = st.MicSynth(ROOM, m, 3, window=P, transfer_path="ism")
    grid = st.MicSynth(ROOM, m, 3, window=P, transfer_path="grid")
    assert grid.transfer_path == "grid"
    y_ref, y = ref(_poses(), amp), grid(_poses(), amp)
    assert _rel(y, y_ref) < CPU_TOL
    # bins past the grid's (GRID_KMAX) take the direct sum, inside the same call
    bins = np.r_[np.arange(40, 60), np.arange(st.GRID_KMAX - 5, st.GRID_KMAX + 300)]
    h = grid.transfer(_poses(), bins)
    h_ref = ref.transfer(_poses(), bins)
    assert h.dtype == torch.complex128
    assert _rel(h, h_ref) < CPU_TOL


def test_grid_and_field_values_do_not_depend_on_the_other_bins_asked():
    """The grid is fixed (SYNTH_GRID_POINTS), so a pose's bins come out the same, bit for
    bit, whether a call also asked for bins up to Nyquist or not (a resumed run's fresh
    cache then reproduces an uninterrupted one)."""
    from acoustics.sources import load_default_source_model

    m = load_default_source_model()
    low, wide = np.arange(10, 200), np.r_[np.arange(10, 200), np.arange(1200, P // 2 + 1)]
    for room, path in ((ROOM, "grid"), (_field_room(), "field")):
        a = st.MicSynth(room, m, 4, transfer_path=path).transfer(_poses()[:2], low)
        b = st.MicSynth(room, m, 4, transfer_path=path).transfer(_poses()[:2], wide)
        assert torch.equal(a, b[..., : low.size]), path


def test_field_path_equals_the_per_pose_path(random_source_model):
    rng = np.random.default_rng(4)
    m = random_source_model(rng)
    amp = torch.tensor(rng.normal(size=(4, st.NMOD)) * 0.05)
    room = _field_room()
    ref = st.MicSynth(room, m, 1, window=P, transfer_path="ism")
    batched = st.MicSynth(room, m, 1, window=P)
    assert batched.transfer_path == "field"  # the default for a field's room
    y_ref, y = ref(_poses(), amp), batched(_poses(), amp)
    assert _rel(y, y_ref) < CPU_TOL
    # a cached pose in a later batch is reused, not recomputed
    again = batched(_poses()[[2, 0]], amp)
    torch.testing.assert_close(again, y[[2, 0]], rtol=0, atol=0)


def test_transfer_path_choice_and_refusals():
    cuda, cpu = torch.device("cuda"), torch.device("cpu")
    assert st.choose_transfer_path(ROOM, 2, cuda) == "shoebox"  # few images: the direct sum
    assert st.choose_transfer_path(ROOM, 6, cuda) == "grid"
    assert st.choose_transfer_path(ROOM, 6, cpu) == "ism"
    assert st.choose_transfer_path(None, 0, cuda) == "shoebox"
    apt = load_room("apartment")
    assert st.choose_transfer_path(apt, 6, cuda) == "ism"
    assert st.choose_transfer_path(_field_room(), 1, cpu) == "field"
    with pytest.raises(ValueError, match="rectangular ISM room"):
        st.choose_transfer_path(apt, 2, cpu, "grid")
    with pytest.raises(ValueError, match="rectangular ISM room"):
        st.choose_transfer_path(_field_room(), 2, cpu, "grid")
    with pytest.raises(ValueError, match="neural field"):
        st.choose_transfer_path(ROOM, 2, cpu, "field")
    with pytest.raises(ValueError, match="orders"):
        st.choose_transfer_path(ROOM, 65, cpu, "grid")
    with pytest.raises(ValueError, match="free field"):
        st.choose_transfer_path(None, 0, cpu, "grid")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_grid_and_field_paths_match_the_cpu():
    from acoustics.sources import load_default_source_model

    m = load_default_source_model()
    amp = torch.zeros(4, st.NMOD, dtype=torch.float64)
    ref = st.MicSynth(ROOM, m, 8, window=P, transfer_path="ism")(_poses(), amp)
    gpu = st.MicSynth(ROOM, m, 8, window=P, device="cuda")
    assert gpu.transfer_path == "grid"
    assert _rel(gpu(_poses().cuda(), amp.cuda()).cpu(), ref) < CUDA_TOL
    field = naf.field_room("assets/naf/room.pt")
    ref = st.MicSynth(field, m, 1, window=P)(_poses()[:1], amp)
    field_gpu = naf.field_room("assets/naf/room.pt", device="cuda")
    syn = st.MicSynth(field_gpu, m, 1, window=P, device="cuda")
    assert syn.transfer_path == "field"
    h_ref = st.MicSynth(field, m, 1, window=P).transfer(_poses()[:1])
    assert _rel(syn.transfer(_poses()[:1].cuda()).cpu(), h_ref) < CUDA_TOL
    # the signals sum 64 sources' contributions that partly cancel: the transfers' error
    # grows relative to max|y| (1.8e-5 measured on an H100)
    assert _rel(syn(_poses()[:1].cuda(), amp.cuda()).cpu(), ref) < 10 * CUDA_TOL

"""The modelled reverberation tail (acoustics/tail.py): polygon ISM to an early order plus
the equivalent shoebox's later orders."""

import numpy as np
import pytest
import torch

from acoustics import ism, tail
from acoustics import synth_torch as st
from acoustics.rooms import load_room
from dronesim.constants import FS, P

# The tail's CPU grid is float64 with 11 taps: ~3e-11 of max|H| against the direct sum.
TOL = 1e-9


def test_equivalent_box_keeps_area_perimeter_height_and_absorption():
    for name in ("office", "apartment"):
        room = load_room(name)
        box = tail.equivalent_box(room)
        assert box.is_rectangle
        np.testing.assert_allclose(tail.floor_area_perimeter(box), tail.floor_area_perimeter(room))
        assert box.height == room.height
        assert box.absorption_walls == room.absorption_walls
        (w, h), (lo, hi) = box.bbox[1], room.bbox
        assert (w >= h) == (hi[0] - lo[0] >= hi[1] - lo[1])  # long side along the floor's
    sq = tail.equivalent_box(load_room("room"))  # a square is its own equivalent box
    np.testing.assert_allclose(sq.floor, load_room("room").floor, atol=1e-9)


def test_in_a_shoebox_early_plus_tail_is_the_ism_to_the_last_order():
    """In `room` the equivalent box is the room itself and the map the identity, so ISM
    order 2 of the room plus the box's orders 3..5 is ISM order 5, bin for bin."""
    room = load_room("room")
    r = load_room("tail:room:2:5")
    src = np.array([[1.0, 1.2, 1.5], [3.0, 2.0, 1.0]])
    mic = np.array([[4.0, 3.5, 1.5], [2.0, 4.0, 2.2], [0.6, 0.7, 0.5]])
    bins = np.r_[3:60, 1400:1500]  # both sides of the fixed grid's last bin (1462)
    f = bins * FS / P
    got = ism.transfer_functions(r, src, mic, f, 1)  # the order passed is the field's own
    want = ism.transfer_functions(room, src, mic, f, 5)
    np.testing.assert_allclose(got, want, rtol=0, atol=TOL * np.abs(want).max())
    # differentiable in the source position: the tail's gradient is the direct sum's
    s = torch.tensor(src, requires_grad=True)
    h = r.field.residual(s, torch.tensor(mic), bins[:20])
    h.abs().sum().backward()
    s2 = torch.tensor(src, requires_grad=True)
    late = ism.transfer_functions_torch(room, s2, torch.tensor(mic), f[:20], 5)
    early = ism.transfer_functions_torch(room, s2, torch.tensor(mic), f[:20], 2)
    (late - early).abs().sum().backward()
    torch.testing.assert_close(s.grad, s2.grad, rtol=1e-6, atol=1e-9)


def test_tail_room_synthesis_paths_agree_and_refusals(random_source_model):
    rng = np.random.default_rng(2)
    m = random_source_model(rng)
    amp = torch.tensor(rng.normal(size=(4, st.NMOD)) * 0.05)
    r = load_room("tail:office:1:4")
    assert r.name == "office" and r.field.geo_order == 1 and r.field.tail_order == 4
    from acoustics.rooms import pose_grid

    poses = torch.tensor(pose_grid(r, 0.7, 4)[[3, 60]], dtype=torch.float64)
    fast = st.MicSynth(r, m, 1, window=P)
    assert fast.transfer_path == "field"  # the tail is per bin: batched
    y, y_ref = fast(poses, amp), st.MicSynth(r, m, 1, window=P, transfer_path="ism")(poses, amp)
    assert float((y - y_ref).abs().max() / y_ref.abs().max()) < TOL
    # the tail adds to the polygon's early reflections, nothing else
    y_early = st.MicSynth(load_room("office"), m, 1, window=P)(poses, amp)
    assert 0 < float((y - y_early).abs().max()) < float(y_early.abs().max())
    for bad in ("tail:office:x", "tail:office:3"):
        with pytest.raises(ValueError, match="tail:ROOM"):
            load_room(bad)
    with pytest.raises(ValueError, match="tail_order"):
        load_room("tail:office:6:6")
    learned = load_room("naf:assets/naf/office.pt")  # a learned polygon field: per block
    assert st.choose_transfer_path(learned, 1, torch.device("cpu")) == "ism"
    with pytest.raises(ValueError, match="learned polygon field"):
        st.choose_transfer_path(learned, 1, torch.device("cpu"), "field")


def test_cli_rir_takes_the_tail_and_a_field_given_as_the_room(tmp_path):
    """`dronesim rir --room tail:R` (and `--room naf:F.pt`) write the field's periodic RIR,
    not the bare room's image sources."""
    from dronesim.cli import main

    args = ["--src", "2,3,1.5", "--mic", "4,5,1.2"]
    assert main(["rir", "--room", "tail:office:1:4", *args, "--out", str(tmp_path / "t.npy")]) == 0
    assert (
        main(["rir", "--room", "office", "--order", "1", *args, "--out", str(tmp_path / "i.npy")])
        == 0
    )
    t, i = np.load(tmp_path / "t.npy"), np.load(tmp_path / "i.npy")
    assert t.shape == (P,)  # folded modulo the period
    r = load_room("tail:office:1:4")
    np.testing.assert_allclose(t, r.field.rir(np.array([2, 3, 1.5]), np.array([4, 5, 1.2])))
    assert not np.allclose(t[: i.size], i)  # the tail is in it
    meta = (tmp_path / "t.json").read_text()
    assert "equivalent shoebox to order 4" in meta
    assert (
        main(["rir", "--room", "naf:assets/naf/office.pt", *args, "--out", str(tmp_path / "n.npy")])
        == 0
    )
    assert np.load(tmp_path / "n.npy").shape == (P,)

"""The defense's shifts flown by the flight core (attacks.flight_record) against the ideal
steady-state recorder of attacks.defense."""

import numpy as np
import pytest
import torch

from attacks.defense import delineate_fast, steady_state_record
from attacks.flight_record import (
    FlightRecorder,
    delineate_realized,
    ls_gain,
    rotor_offsets,
    shift_error_bound,
    speaker_window,
)
from attacks.perturbation import basis_freqs
from dronesim.constants import P
from dronesim.schedule import load_schedule

SHIFTS = (0, -37, -101, -240)
POSE = (2.5, 2.5, 0.3)


@pytest.fixture(scope="module")
def setting():
    from acoustics.rooms import load_room

    room = load_room("room")
    rng = np.random.default_rng(0)
    a = 0.01 * rng.standard_normal(len(basis_freqs()))
    sig = speaker_window(room, (2.5, 2.5, 0.3), a, None, POSE, order=1)
    rec = FlightRecorder(
        room, load_schedule("sines"), POSE, order=1, sigma=sig, mode="stand", energy_fraction=0.0
    )
    return room, sig, rec


def test_stand_recorder_matches_steady_state_within_shift_error(setting):
    room, sig, rec = setting
    fast = delineate_fast(rec, shifts=SHIFTS)
    clean = torch.as_tensor(rec.drone_period(0)[0])
    steady = delineate_fast(steady_state_record(clean, torch.as_tensor(sig)), shifts=SHIFTS)
    # The steady recorder is exact; the flown one differs by the realized-shift error.
    assert torch.allclose(steady.sigma, torch.as_tensor(sig[:, :P]), atol=1e-9)
    err = float((fast.sigma - steady.sigma).norm())
    pred, meas = [], []
    for j in SHIFTS:
        info = rec.records[j]
        assert np.abs(info.realized - j).max() < 0.1  # the phase loop tracks the shift
        e = (rec(j) - torch.roll(clean, -j, -1) - torch.as_tensor(sig))[:, :P].numpy()
        bound = shift_error_bound(rec, j)
        assert np.linalg.norm(e) <= bound + 1e-12
        pred.append(bound)
        meas.append(np.linalg.norm(e))
    tol = ls_gain(SHIFTS) * np.sqrt(np.sum(np.square(pred)))
    print("recovered-sigma error", err, "tolerance", tol, "recording errors", meas, pred)
    assert err <= tol
    # Not vacuous: a recorder that mis-shifts by one sample errs by ~‖ḋ‖/fs, 30x this.
    assert tol < 0.05 * np.linalg.norm(sig[:, :P])
    # Realized shifts in the LS: the same, within the same bound.
    s_r, _, jh = delineate_realized(rec, SHIFTS)
    assert np.allclose(jh, SHIFTS, atol=0.05)
    assert np.linalg.norm(s_r - sig[:, :P]) <= tol
    # One drone term per spin pair (4 shifts) or per rotor (6): on the stand every rotor
    # sits on its shift, the extra columns carry nothing, and σ̂ stays within the bound
    # (nearly equal columns are dropped by the rank cut, defense.RANK_RTOL).
    s_p, _, _ = delineate_realized(rec, SHIFTS, rotors="pairs")
    assert np.linalg.norm(s_p - sig[:, :P]) <= tol
    more = SHIFTS + (-17, -64)
    s_4, rcv, _ = delineate_realized(rec, more, rotors="each")
    assert np.linalg.norm(s_4 - sig[:, :P]) <= tol
    assert rcv.shape == (8, rec.window)
    assert rotor_offsets(rec, more).shape == (6, 4)
    assert rotor_offsets(rec, more, "pairs").shape == (6, 2)
    assert np.abs(rotor_offsets(rec, more)).max() < 0.1
    with pytest.raises(ValueError, match="rotors must be"):
        delineate_realized(rec, SHIFTS, rotors="three")
    with pytest.raises(ValueError, match="need >= 6"):
        delineate_realized(rec, SHIFTS, rotors="each")
    # Latency: each recording costs its transition, the settle time and one period.
    assert rec.latency_cycles() > len(SHIFTS)


def test_recorder_refuses_bad_input(setting):
    room, sig, _ = setting
    with pytest.raises(ValueError, match="mode"):
        FlightRecorder(room, load_schedule("none"), POSE, mode="wind")
    with pytest.raises(ValueError, match="sigma"):
        FlightRecorder(room, load_schedule("none"), POSE, sigma=np.zeros((8, 10)))
    rec = FlightRecorder(room, load_schedule("none"), POSE)
    with pytest.raises(ValueError, match="shift"):
        rec(P)


@pytest.mark.parametrize("name", ["room", "apartment", "field"])
def test_pose_synth_blocks_equal_the_direct_sum_and_do_not_depend_on_the_request(name):
    """PoseSynth computes a flown window's scattered bins on whole aligned blocks (the fast
    uniform-grid paths); each bin equals the direct image sum at that frequency alone to the
    NUFFT's accuracy (1e-11 of max|H|, `acoustics.ism.NUFFT_TOL`; 1e-9 here), and its value
    is the same whichever other bins were asked for first (bit for bit)."""
    from acoustics import propagate
    from acoustics.rooms import load_room
    from assets import ASSETS_DIR
    from attacks.flight_record import PoseSynth

    room = load_room(f"naf:{ASSETS_DIR / 'naf' / 'room.pt'}" if name == "field" else name)
    pose = (5.0, 3.0, 0.3) if name == "apartment" else (2.5, 2.5, 0.3)
    bins = np.array([5, 6, 77, 300, 301, 1000, 2047, 2048])  # to Nyquist (a field's last bin)
    one = PoseSynth(room, pose, 1)
    h = one._transfer(bins)
    freq = propagate.bin_freqs(bins)
    ref = np.stack(
        [propagate.room_transfer(room, one.src, one.mic, freq[i : i + 1], 1)[..., 0]
         for i in range(bins.size)], axis=-1,
    )  # fmt: skip
    np.testing.assert_allclose(h, ref, rtol=0, atol=1e-9 * np.abs(ref).max())
    other = PoseSynth(room, pose, 1)
    other._transfer(np.array([3, 290, 1500]))  # other bins of the same blocks first
    assert np.array_equal(other._transfer(bins), h)

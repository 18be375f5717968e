"""Microphone ring geometry, source positions, and mic_signals against closed forms."""

import numpy as np
import pytest

from acoustics import mics
from acoustics import synthesis as sy
from acoustics.rooms import Room
from acoustics.sources import RotorSourceModel
from dronesim.constants import C_SOUND, FS, HUB_POSITIONS, MIC_RADIUS, NMIC, WINDOW, P

# Free-field steady state vs the continuous-time closed form: the signals are band-limited
# far below fs/2 (harmonics ≤ 20·23.4 Hz, phase modulation of 0.02 rad, whose Bessel
# sidebands decay faster than exponentially), so only float64 rounding remains.
CLOSED_FORM_RTOL = 1e-9


def _model(rng, nsrc=3):
    h = np.arange(2, 22, 2)
    return RotorSourceModel(
        offsets=np.c_[rng.normal(size=(nsrc, 2)) * 0.1, rng.normal(size=nsrc) * 0.02],
        harmonics=h,
        amps=rng.normal(size=(nsrc, h.size)),
        phases=rng.uniform(-np.pi, np.pi, size=(nsrc, h.size)),
    )


def test_mic_ring_geometry():
    pose = (1.0, 2.0, 0.4)
    m = mics.mic_positions(pose, height=1.3)
    assert m.shape == (NMIC, 3)
    np.testing.assert_allclose(np.hypot(m[:, 0] - 1.0, m[:, 1] - 2.0), MIC_RADIUS, rtol=1e-14)
    np.testing.assert_allclose(m[:, 2], 1.3)
    ang = np.arctan2(m[:, 1] - 2.0, m[:, 0] - 1.0)
    np.testing.assert_allclose(np.exp(1j * ang), np.exp(1j * (0.4 + 2 * np.pi * np.arange(8) / 8)))


def test_source_positions_mirror_and_yaw():
    rng = np.random.default_rng(0)
    model = _model(rng)
    nsrc = model.offsets.shape[0]
    s0 = mics.drone_source_positions((0.0, 0.0, 0.0), model, height=1.0)
    # rotor 1 (clockwise) has the offsets mirrored y -> -y, rotor 0 not
    np.testing.assert_allclose(s0[:nsrc, :2], np.array(HUB_POSITIONS[0]) + model.offsets[:, :2])
    mirrored = model.offsets[:, :2] * [1, -1]
    np.testing.assert_allclose(s0[nsrc : 2 * nsrc, :2], np.array(HUB_POSITIONS[1]) + mirrored)
    np.testing.assert_allclose(s0[:, 2], 1.0 + np.tile(model.offsets[:, 2], 4))
    yaw = 0.7
    s1 = mics.drone_source_positions((3.0, -1.0, yaw), model, height=1.0)
    R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    np.testing.assert_allclose(s1[:, :2], s0[:, :2] @ R.T + [3.0, -1.0], atol=1e-14)


def test_free_field_mic_signals_equal_delayed_closed_form():
    """Free field: y_m(t) = Σ_s x_s(t − d_sm/c)/(4π d_sm) with x_s evaluated in closed form
    at the fractional emission times (docs/architecture.md: 1/(4πd) amplitude, d/c delay)."""
    rng = np.random.default_rng(1)
    model = _model(rng)
    amp = rng.normal(size=(4, 10)) * 0.02
    pose = (0.3, -0.2, 1.1)
    theta = sy.sine_shaft_angles(amp)
    y = mics.mic_signals(None, pose, theta, model=model, window=WINDOW, energy_fraction=0.0)
    assert y.shape == (NMIC, WINDOW)
    src = mics.drone_source_positions(pose, model)
    mic = mics.mic_positions(pose)
    t = np.arange(0, WINDOW, 97, dtype=np.float64)  # a subsample keeps the loop cheap
    ref = np.zeros((NMIC, t.size))
    nsrc = model.offsets.shape[0]
    for j, s in enumerate(src):
        r, q = divmod(j, nsrc)
        for m_ in range(NMIC):
            d = np.linalg.norm(s - mic[m_])
            th = sy.sine_shaft_angles(amp, samples=t - d * FS / C_SOUND)[r]
            psi = (1 if r in (0, 3) else -1) * th
            xs = (model.amps[q] * np.cos(np.outer(psi, model.harmonics) + model.phases[q])).sum(1)
            ref[m_] += xs / (4 * np.pi * d)
    np.testing.assert_allclose(y[:, t.astype(int)], ref, atol=CLOSED_FORM_RTOL * np.abs(ref).max())


def test_mic_signals_noise_and_seed():
    rng = np.random.default_rng(2)
    model = _model(rng)
    theta = sy.sine_shaft_angles(np.zeros((4, 10)))
    clean = mics.mic_signals(None, (0, 0, 0), theta, model=model, window=P)
    a = mics.mic_signals(None, (0, 0, 0), theta, model=model, window=P, noise=0.2, seed=4)
    b = mics.mic_signals(None, (0, 0, 0), theta, model=model, window=P, noise=0.2, seed=4)
    np.testing.assert_array_equal(a, b)
    # 8·4096 samples: the std estimate's relative spread is ≈ 0.4 %
    assert abs((a - clean).std() / clean.std() - 0.2) < 0.2 * 0.03


def test_mic_signals_in_shoebox_room_reject_outside_pose():
    rng = np.random.default_rng(3)
    model = _model(rng)
    floor = np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 5.0], [0.0, 5.0]])
    room = Room("room", floor, 3.0, 0.3, 0.3, 0.3)
    theta = sy.sine_shaft_angles(np.zeros((4, 10)))
    y = mics.mic_signals(room, (2.5, 2.5, 0.0), theta, model=model, order=1, window=P)
    assert np.all(np.isfinite(y)) and y.std() > 0
    with pytest.raises(ValueError, match="outside"):
        mics.mic_signals(room, (0.2, 2.5, 0.0), theta, model=model, order=1)
    with pytest.raises(ValueError, match="pose"):
        mics.mic_signals(room, (1.0, 2.0), theta, model=model, order=1)
    with pytest.raises(ValueError, match="theta"):
        mics.mic_signals(room, (2.5, 2.5, 0.0), theta[:, :100], model=model, order=1)

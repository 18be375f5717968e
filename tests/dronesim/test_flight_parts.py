"""Controller fast path vs its vectorized reference, sensors, logs, room checks of `fly`."""

import argparse
import sys
import types

import numpy as np
import pytest

from dronesim.controller import LeeGains, ScalarLee, lee_control, mixer_matrix, yaw_differential
from dronesim.episode import EpisodeLog, run_episode
from dronesim.floorplan import point_in_polygon, room_centre
from dronesim.model import load_quadrotor
from dronesim.schedule import SampledSchedule, load_schedule
from dronesim.sensors import CallableSensor, NoisySensor, make_sensor


def _rot(rng):
    # Random rotation from a normalized quaternion (w, x, y, z).
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def test_scalar_controller_equals_vectorized_reference():
    # The episode's plain-float controller against the vectorized NumPy formulas, with the
    # limits (tilt, thrust, moment, speed) and the command slew all active on random states.
    p = load_quadrotor().params
    g = LeeGains()
    rng = np.random.default_rng(0)
    B = 8
    R = np.stack([_rot(rng) for _ in range(B)])
    W, x, v, xd, vd, ad = (rng.normal(size=(B, 3)) for _ in range(6))
    yd = rng.uniform(-3, 3, B)
    prev = rng.normal(size=(B, 3)) * 0.2 + [0, 0, 1]
    prev /= np.linalg.norm(prev, axis=1, keepdims=True)
    turn = g.tilt_rate_max / 50.0
    f, M = lee_control(p, g.matrices(p), R, W, x, v, xd, vd, ad, yd, g, prev, turn)
    M[:, 2] = 0.0
    T = np.maximum(np.concatenate([f[:, None], M], 1) @ np.linalg.inv(mixer_matrix(p)).T, 0)
    yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    dnext = yaw_differential(p, np.zeros(B), W[:, 2], yaw, yd, g)
    fast = ScalarLee(p, g, control_rate=50.0)
    for b in range(B):
        args = [a[b].tolist() for a in (W, x, v, xd, vd, ad)]
        Tb, step, b3 = fast.thrusts(R[b].ravel().tolist(), *args, float(yd[b]), prev[b].tolist())
        # Same formulas, other summation order: round-off of ~10 N-scale sums.
        assert np.allclose(Tb, T[b], rtol=0, atol=1e-11)
        assert step == pytest.approx(dnext[b], rel=1e-12, abs=1e-12)
        assert np.degrees(np.arccos(np.clip(np.dot(b3, prev[b]), -1, 1))) <= np.degrees(turn) + 1e-9


def test_noisy_sensor_rate_latency_and_seed():
    s = NoisySensor(noise=0.0, latency=0.05, rate=10.0)
    s.reset(0)
    got = []
    for k in range(50):  # control steps of 20 ms
        t = k * 0.02
        m = s.measure(t, np.array([t, 0.0, 0.0]), np.zeros(3))
        if m is not None:
            got.append((t, m.pos[0]))
    # A fix taken at t0 = 0, 0.1, ... arrives at the first step >= t0 + 50 ms.
    assert [round(t, 3) for t, _ in got[:3]] == [0.06, 0.16, 0.26]
    assert [round(x, 3) for _, x in got[:3]] == [0.0, 0.1, 0.2]
    a, b = NoisySensor(0.1), NoisySensor(0.1)
    a.reset(7), b.reset(7)
    assert np.array_equal(a.measure(0, np.zeros(3), 0).pos, b.measure(0, np.zeros(3), 0).pos)


def test_sensor_specs_and_callables():
    assert make_sensor(None).name == "truth"
    assert make_sensor("noisy:0.02:0.1:5").rate == 5.0
    for bad in ("gps", "noisy:x", "noisy:-1"):
        with pytest.raises(ValueError):
            make_sensor(bad)
    sen = CallableSensor(lambda t, pos, vel: [np.nan, 0, 0])
    with pytest.raises(ValueError, match="3 finite"):
        sen.measure(0.0, np.zeros(3), np.zeros(3))


@pytest.mark.parametrize(
    "sensor,bound",
    [
        ("noisy:0.005:0.0:50", 0.02),  # 5 mm fixes at 50 Hz: millimetre wander
        # Like the acoustic localizer: one 2 cm fix per window (1.024 s), a window late.
        ("noisy:0.02:1.024:0.9765625", 0.1),
    ],
)
def test_hover_with_noisy_sensor_stays_close(sensor, bound):
    # Regression: noisy position-only fixes once drove the loop unstable (a velocity from
    # raw fix differences; then a saturated attitude/position loop; then a delayed
    # alpha-beta correction). The bounds are a few times the observed wander.
    log = run_episode("none", duration=8.0, sensor=sensor, seed=1)
    err = np.linalg.norm(log.pos - log.pos[0], axis=1)
    assert err.max() < bound
    assert err.max() > 1e-5  # and the noise does reach the flight
    assert not log.saturated.any()


def test_bad_fix_is_recovered():
    # One fix 3 m off: the speed limit, tilt limit and command slew bring the drone back.
    def fn(t, pos, vel):
        if abs(t - 1.0) < 1e-6:
            return pos + np.array([3.0, 0.0, 0.0])
        return pos if abs(t - round(t)) < 1e-6 else None

    log = run_episode("none", duration=13.0, sensor=CallableSensor(fn))
    # One fix a second: the estimator folds the residual in over ~4 s, so the drone returns
    # within ~10 s (observed: peak tilt 14 deg; after 10 s under 1.2 deg and 0.12 m off).
    assert np.degrees(log.tilt().max()) < 22.0  # commanded tilt is clipped at 20 deg
    assert np.abs(log.pos[-1] - log.pos[0]).max() < 0.25
    assert np.degrees(log.tilt()[log.t > 10].max()) < 2.0


def test_episode_log_round_trip(tmp_path):
    log = run_episode("sines", duration=0.2)
    log.save(tmp_path / "log.npz")
    back = EpisodeLog.load(tmp_path / "log.npz")
    assert np.array_equal(back.shaft_angle, log.shaft_angle)
    assert back.meta == log.meta
    t, th = back.shaft_angles_at_fs()
    assert th.dtype == np.float64 and th.shape == (4, t.size)


def test_sampled_schedule_from_npz(tmp_path):
    phi = 0.01 * np.random.default_rng(0).normal(size=(4, 64))
    np.savez(tmp_path / "s.npz", phi=phi, fs=100.0)
    s = load_schedule(tmp_path / "s.npz")
    assert isinstance(s, SampledSchedule)
    assert np.allclose(s.phase(np.arange(64) / 100.0), phi, atol=1e-15)
    np.savez(tmp_path / "bad.npz", amplitudes=phi)
    with pytest.raises(ValueError, match="phi"):
        load_schedule(tmp_path / "bad.npz")


def test_point_in_polygon_matches_matplotlib():
    from matplotlib.path import Path

    poly = np.array([[0, 0], [4, 0], [4, 3], [2, 1.5], [0, 3]], float)  # non-convex
    pts = np.random.default_rng(2).uniform(-1, 5, size=(400, 2))
    ref = Path(poly).contains_points(pts)
    ours = np.array([point_in_polygon(q, poly) for q in pts])
    assert np.array_equal(ours, ref)


def test_fly_in_a_room_centre_and_refuses_outside(tmp_path, monkeypatch):
    from dronesim import cli_fly
    from dronesim.cli import CLIError

    class FakeRoom:
        name = "box"
        floor = np.array([[0, 0], [5, 0], [5, 4], [0, 4]], float)
        height = 3.0

    mod = types.ModuleType("acoustics.rooms")
    mod.load_room = lambda name: FakeRoom()
    monkeypatch.setitem(sys.modules, "acoustics.rooms", mod)
    parser = argparse.ArgumentParser()
    cli_fly.add_arguments(parser)
    args = parser.parse_args(["--room", "box", "--duration", "0.2", "--out", str(tmp_path)])
    args.no_plots = True
    assert cli_fly.run(args) == 0
    log = EpisodeLog.load(tmp_path / "log.npz")
    assert np.allclose(log.pos[0], [2.5, 2.0, 1.5])
    args = parser.parse_args(["--room", "box", "--waypoint", "6,1,1.5", "--out", str(tmp_path)])
    with pytest.raises(CLIError, match="outside the room"):
        cli_fly.run(args)


def test_room_centre_is_inside_even_for_an_l_shaped_room():
    square = np.array([[0, 0], [5, 0], [5, 4], [0, 4]], float)
    assert np.allclose(room_centre(square), [2.5, 2.0])
    # L-shape whose area centroid is close to the notch but inside; a U-shape's is outside.
    u = np.array([[0, 0], [6, 0], [6, 5], [4, 5], [4, 1], [2, 1], [2, 5], [0, 5]], float)
    c = room_centre(u)
    assert point_in_polygon(c, u)


def test_episode_log_until_is_the_prefix():
    """EpisodeLog.until(i): every per-state array cut after state i, the commands before
    it, the controller updates at or before t[i]; out-of-range refused."""
    from dronesim.episode import run_episode

    log = run_episode("none", duration=0.5, start=(2.5, 2.5, 1.5))
    i = log.t.size // 2
    cut = log.until(i)
    assert cut.t.size == i + 1 and cut.t[-1] == log.t[i]
    np.testing.assert_array_equal(cut.pos, log.pos[: i + 1])
    np.testing.assert_array_equal(cut.shaft_angle, log.shaft_angle[: i + 1])
    np.testing.assert_array_equal(cut.clock, log.clock[: i + 1])
    assert cut.torque.shape[0] == i and cut.saturated.shape[0] == i
    assert cut.t_ctrl.size and cut.t_ctrl[-1] <= log.t[i] < log.t_ctrl[cut.t_ctrl.size]
    assert cut.pos_est.shape[0] == cut.t_ctrl.size == cut.pos_des.shape[0]
    with pytest.raises(ValueError, match="not in a log"):
        log.until(log.t.size)

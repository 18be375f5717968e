"""The motor model's formulas (dronesim/motors.py) against values computed by hand.

The flight tests exercise `lag_factor`/`lag_inverse` through MuJoCo; `torque_bounds`,
`required_torque` and the phase-loop gains reach them only through `dronesim.feasibility`,
whose verdicts tolerate a wrong limit, so mutants of these lines survived the targeted
tests (benchmarks/mutation.py, docs/reliability.md). Parameters chosen for round numbers.
"""

import dataclasses

import numpy as np
import pytest

from dronesim.model import load_quadrotor
from dronesim.motors import (
    PhaseLoopGains,
    lag_factor,
    lag_inverse,
    required_torque,
    torque_bounds,
)


@pytest.fixture(scope="module")
def params():
    p = load_quadrotor().params
    return dataclasses.replace(
        p,
        tau_max=2.0,
        tau_stall=3.0,
        omega_noload=100.0,
        k_Q=0.01,
        J_rotor=np.array([1.0, 2.0, 3.0, 4.0]),
        tau_m=0.02,
        dt=0.004,
    )


def test_torque_bounds_are_the_current_limit_and_the_torque_speed_line(params):
    speed = np.array([0.0, 50.0, 120.0, -100.0])
    lo, hi = torque_bounds(params, speed)
    # hi = min(tau_max, tau_stall (1 - w / w_noload)): min(2, 3), min(2, 1.5),
    # min(2, 3 * (1 - 1.2)), min(2, 3 * 2)
    np.testing.assert_allclose(hi, [2.0, 1.5, -0.6, 2.0], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(lo, [-2.0] * 4)
    lo2, hi2 = torque_bounds(params, speed.reshape(2, 2))
    assert lo2.shape == hi2.shape == (2, 2)


def test_required_torque_is_inertia_times_acceleration_plus_quadratic_drag(params):
    speed = np.array([10.0, -10.0, 0.0, 20.0])
    accel = np.array([1.0, 1.0, -2.0, 0.5])
    # J a + k_Q w |w|: 1 + 1, 2 - 1, -6 + 0, 2 + 4
    np.testing.assert_allclose(
        required_torque(params, speed, accel), [2.0, 1.0, -6.0, 6.0], rtol=0, atol=1e-12
    )
    # Over time (rotors on axis 0): J broadcast per row.
    t = required_torque(params, np.zeros((4, 3)), np.ones((4, 3)))
    np.testing.assert_array_equal(t, np.repeat([[1.0], [2.0], [3.0], [4.0]], 3, axis=1))


def test_phase_loop_gains_are_a_second_order_loop(params):
    g = PhaseLoopGains(bandwidth=10.0, damping=0.5)
    kp, kd = g.pd(params.J_rotor)
    w = 2 * np.pi * 10.0
    np.testing.assert_allclose(kp, params.J_rotor * w * w, rtol=1e-15)
    np.testing.assert_allclose(kd, params.J_rotor * w, rtol=1e-15)  # 2 * 0.5 * w * J


def test_lag_inverse_undoes_one_filterexact_step(params):
    e = lag_factor(params)
    assert e == pytest.approx(np.exp(-0.2), rel=1e-15)
    prev, want = np.array([0.3, -0.1, 0.0, 1.0]), np.array([0.5, 0.2, -0.4, 1.0])
    u = lag_inverse(want, prev, e)
    np.testing.assert_allclose(e * prev + (1 - e) * u, want, rtol=0, atol=1e-14)

"""The rotors spin the base work's way: an independent reference for the spin signs.

A flip of every rotor's spin is a symmetry of the flight dynamics as modelled (thrust does
not depend on the sense of rotation, and the reaction torques flip with it), so the flight
tests, which all read `ROTOR_SPIN`, pass with it. These checks read the simulated hinges
against the base work's convention typed here (Serussi et al. 2024; assets/quadrotor.xml's
notes: rotors 0 and 3 counter-clockwise seen from above, 1 and 2 clockwise).
"""

import numpy as np

from dronesim.constants import OMEGA
from dronesim.episode import run_episode
from dronesim.model import load_quadrotor

BASE_WORK_SPIN = np.array([+1.0, -1.0, -1.0, +1.0])
"""+1 = counter-clockwise seen from above (the hinge axes are the body's +z)."""


def test_hover_shafts_turn_the_base_work_way():
    quad = load_quadrotor()
    log = run_episode("none", duration=0.2, quad=quad)
    # The hinge axis is +z of a level body: qpos grows for a counter-clockwise rotor.
    turned = log.shaft_angle[-1] - log.shaft_angle[0]
    np.testing.assert_array_equal(np.sign(turned), BASE_WORK_SPIN)
    np.testing.assert_allclose(np.sign(log.shaft_speed[-1]), BASE_WORK_SPIN)
    assert np.allclose(np.abs(turned), OMEGA * (log.t[-1] - log.t[0]), rtol=1e-6)

"""The training defaults agree with the flight core: a schedule whose peaks sit exactly at
the default penalty thresholds passes the analytic limits and the MuJoCo hover flight, and
a far larger one is refused."""

import numpy as np
import pytest
import torch

from attacks.train import (
    DEFAULT_ACCEL_LIMIT,
    DEFAULT_RATE_LIMIT,
    fly_learned_schedule,
    modulation_penalty,
)
from dronesim.constants import NMOD, NROTOR


def _at_thresholds(seed: int) -> np.ndarray:
    r = np.random.default_rng(seed).normal(size=(NROTOR, NMOD))
    _, pr, pa = modulation_penalty(torch.tensor(r), DEFAULT_RATE_LIMIT, DEFAULT_ACCEL_LIMIT)
    return r * min(DEFAULT_RATE_LIMIT / pr.max().item(), DEFAULT_ACCEL_LIMIT / pa.max().item())


@pytest.mark.parametrize("seed", [0, 1])
def test_schedule_at_the_penalty_thresholds_flies(seed):
    verdict = fly_learned_schedule(_at_thresholds(seed))
    assert verdict["status"] == "passed" and verdict["flown"], verdict["detail"]


def test_schedule_far_past_the_limits_is_refused():
    verdict = fly_learned_schedule(3.0 * np.ones((NROTOR, NMOD)))
    assert verdict["status"] == "failed" and not verdict["flown"]
    assert "speed_max" in str(verdict["detail"])

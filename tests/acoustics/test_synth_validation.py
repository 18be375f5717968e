"""acoustics/synthesis.py refuses every malformed source model and shaft-angle array, each
edge case separately (benchmarks/mutation.py found mutants of these checks, e.g. `ndim != 2`
-> `ndim < 2`, that no test told apart), and accepts the well-formed ones."""

import numpy as np
import pytest

from acoustics import synthesis as sy
from acoustics.sources import RotorSourceModel


@pytest.fixture(scope="module")
def model_with(random_source_model):
    """`model_with(**change)`: a well-formed random source model (seed 0) with the given
    fields replaced."""

    def model(**change):
        m = random_source_model(np.random.default_rng(0), nsrc=2, harmonics=(2, 4, 6))
        parts = dict(offsets=m.offsets, harmonics=m.harmonics, amps=m.amps, phases=m.phases)
        parts.update(change)
        return RotorSourceModel(**parts)

    return model


BAD_MODELS = {
    "offsets of 3 dims": (dict(offsets=np.zeros((2, 3, 1))), "offsets must be"),
    "offsets of 1 dim": (dict(offsets=np.zeros(3)), "offsets must be"),
    "offsets (n, 2)": (dict(offsets=np.zeros((2, 2))), "offsets must be"),
    "offsets (n, 4)": (dict(offsets=np.zeros((2, 4))), "offsets must be"),
    "harmonics 2-D": (dict(harmonics=np.array([[2, 4, 6]])), "harmonics must be"),
    "no harmonics": (
        dict(harmonics=np.array([], int), amps=np.zeros((2, 0)), phases=np.zeros((2, 0))),
        "harmonics must be",
    ),
    "amps of other shape": (dict(amps=np.zeros((2, 2))), "amps must be"),
    "phases of other shape": (dict(phases=np.zeros((3, 3))), "phases must be"),
    "NaN offset": (dict(offsets=np.array([[0, 0, np.nan], [0, 0, 0]])), "offsets has non-finite"),
    "inf amplitude": (dict(amps=np.full((2, 3), np.inf)), "amps has non-finite"),
    "NaN phase": (dict(phases=np.full((2, 3), np.nan)), "phases has non-finite"),
}


@pytest.mark.parametrize("case", sorted(BAD_MODELS))
def test_each_malformed_source_model_is_refused(case, model_with):
    change, match = BAD_MODELS[case]
    with pytest.raises(ValueError, match=match):
        sy.validate_source_model(model_with(**change))


def test_a_well_formed_model_passes_and_a_non_model_is_refused(model_with):
    sy.validate_source_model(model_with())
    sy.validate_source_model(model_with(offsets=np.zeros((1, 3)), amps=np.ones((1, 3)),
                                    phases=np.zeros((1, 3))))  # fmt: skip
    with pytest.raises(ValueError, match="expected a RotorSourceModel"):
        sy.validate_source_model({"offsets": np.zeros((2, 3))})


@pytest.mark.parametrize(
    "theta,match",
    [
        (np.zeros((4, 10, 1)), r"must be \(4, n\)"),
        (np.zeros(4), r"must be \(4, n\)"),
        (np.zeros((3, 10)), r"must be \(4, n\)"),
        (np.zeros((5, 10)), r"must be \(4, n\)"),
        (np.zeros((4, 0)), "empty"),
        (np.full((4, 3), np.inf), "non-finite"),
    ],
)
def test_each_malformed_theta_is_refused(theta, match, model_with):
    with pytest.raises(ValueError, match=match):
        sy.source_signals(theta, model_with())


def test_theta_of_one_sample_is_accepted(model_with):
    x = sy.source_signals(np.zeros((4, 1)), model_with())
    m = model_with()
    # psi = 0: each source is sum_h a_qh cos(phi_qh), the same for every rotor.
    want = (m.amps * np.cos(m.phases)).sum(axis=1)
    np.testing.assert_allclose(x[:, 0], np.tile(want, 4), rtol=0, atol=1e-12)

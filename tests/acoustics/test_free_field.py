"""The project's one free-field transfer function against its closed form."""

import cmath
import math

import numpy as np
import pytest
import torch

from acoustics import propagate as pr
from attacks.perturbation import basis_freqs
from attacks.perturbation import free_field_transfer as speaker_free_field

SRC = [[0.5, 1.0, 1.5], [2.0, -1.0, 0.2]]
MIC = [[3.5, 5.0, 1.5], [0.5, 1.0, 0.5], [1.0, 1.0, 1.0]]
FREQS = [0.0, 46.875, 1000.0, 1999.7]
# float64 phases 2πfd/c ≤ ~200 rad: ~1e-13 rad of rounding in the argument.
REL = 1e-12


def _closed_form(src, mic, f, c):
    """H = e^{-i2πf d/c}/(4π d), one term at a time with cmath."""
    d = math.dist(src, mic)
    return cmath.exp(-2j * math.pi * f * d / c) / (4 * math.pi * d)


@pytest.mark.parametrize("c", [343.0, 331.3])
def test_numpy_and_torch_equal_closed_form(c):
    ref = np.array([[[_closed_form(s, m, f, c) for f in FREQS] for m in MIC] for s in SRC])
    h_np = pr.free_field_transfer(np.array(SRC), np.array(MIC), FREQS, c=c)
    assert h_np.dtype == np.complex128 and h_np.shape == (2, 3, 4)
    np.testing.assert_allclose(h_np, ref, rtol=REL, atol=0)
    src_t = torch.tensor(SRC, dtype=torch.float64)[None]  # a leading batch dimension
    h_t = pr.free_field_transfer(src_t, torch.tensor(MIC, dtype=torch.float64)[None], FREQS, c=c)
    assert h_t.dtype == torch.complex128 and h_t.shape == (1, 2, 3, 4)
    np.testing.assert_allclose(h_t[0].numpy(), ref, rtol=REL, atol=0)


def test_speed_of_sound_is_a_parameter_everywhere():
    """A different c changes the phase as e^{-i2πfd/c} says, in the speaker convention too
    (4π·1 m times H: the pressure per unit speaker signal at 1 m)."""
    spk = torch.tensor(SRC[0], dtype=torch.float64)
    mics = torch.tensor(MIC, dtype=torch.float64)[None]
    f = basis_freqs()
    for c in (343.0, 300.0):
        got = speaker_free_field(spk, mics, c=c)[0].numpy()
        ref = np.array([[4 * math.pi * _closed_form(SRC[0], m, fk, c) for fk in f] for m in MIC])
        np.testing.assert_allclose(got, ref, rtol=REL, atol=0)


def test_coincident_points_are_refused():
    with pytest.raises(ValueError, match="coincides"):
        pr.free_field_transfer(np.array(SRC[:1]), np.array(SRC[:1]), FREQS)

"""attacks/perturbation.py: the room path of the speaker transfer against the free-field
closed form, and the size check's message (benchmarks/mutation.py found mutants of both,
e.g. 4π·1m -> 4π/1m in `speaker_transfer`, that no test told apart)."""

import numpy as np
import pytest
import torch

from acoustics.rooms import load_room
from attacks.perturbation import (
    basis_freqs,
    free_field_transfer,
    mic_perturbation,
    speaker_transfer,
)


def test_speaker_transfer_at_order_0_is_the_free_field_closed_form():
    """Order 0 keeps only the direct path: H = 4π·1m·e^{-i2πfd/c}/(4πd) = e^{-i2πfd/c}/d."""
    room = load_room("room")
    spk = torch.tensor([2.5, 2.0, 0.3], dtype=torch.float64)
    mics = torch.tensor(
        [[[1.0, 1.0, 1.5], [4.0, 3.0, 1.5]], [[2.5, 4.0, 1.5], [0.5, 0.5, 2.5]]],
        dtype=torch.float64,
    )
    got = speaker_transfer(room, spk, mics, order=0).numpy()  # default: the basis freqs
    d = np.linalg.norm(mics.numpy() - spk.numpy(), axis=-1)[..., None]
    want = np.exp(-2j * np.pi * basis_freqs() * d / 343.0) / d
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=0)
    np.testing.assert_allclose(free_field_transfer(spk, mics).numpy(), want, rtol=1e-12)


def test_mismatched_sizes_are_named():
    K = len(basis_freqs())
    H = torch.zeros((1, 3, K), dtype=torch.complex128)
    with pytest.raises(ValueError, match=f"transfer has {K} bins, amplitudes {K + 1}, basis {K}"):
        mic_perturbation(torch.zeros(K + 1, dtype=torch.float64), None, H, 10)
    with pytest.raises(ValueError, match=f"transfer has {K - 1} bins, amplitudes {K}, basis {K}"):
        mic_perturbation(torch.zeros(K, dtype=torch.float64), None, H[..., 1:], 10)

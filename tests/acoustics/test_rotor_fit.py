"""The point-source forward model: time-domain synthesis against the frequency-domain model,
recovery of a known model through the recording format, and the objective's gradient."""

import numpy as np
import pytest
import torch

from acoustics import sources as S
from acoustics.recording import Recording, load_recording, write_recording
from acoustics.rotor_noise import reference_mic_positions
from dronesim.constants import C_SOUND, FS, OMEGA

DEMOD_TOL_DB = -60.0
"""Time-domain synthesis (linear interpolation of a constant-speed angle track: exact) vs
the frequency-domain model; the Hann-windowed order tracking leaks < −100 dB between shaft
harmonics, so −60 dB leaves room for the float32 of nothing (this path is float64)."""

HELDOUT_TOL_DB = -30.0
"""The issue's recovery goal on held-out microphones."""


def _known_model(seed=0, nsrc=16, radius=0.15):
    rng = np.random.default_rng(seed)
    harm = np.arange(2, 22, 2)
    ang = 2 * np.pi * np.arange(nsrc) / nsrc
    off = np.stack([radius * np.cos(ang), radius * np.sin(ang), np.zeros(nsrc)], -1)
    amps = 0.05 * rng.uniform(0.2, 1.0, (nsrc, len(harm))) / np.sqrt(harm)
    return S.RotorSourceModel(off, harm, amps, rng.uniform(-np.pi, np.pi, amps.shape))


def _freq_model(model, pos, omega):
    k = model.harmonics * omega / C_SOUND
    d = np.linalg.norm(pos[:, None] - model.offsets[None], axis=-1)
    G = np.exp(-1j * k * d[..., None]) / (4 * np.pi * d[..., None])
    return np.einsum("mqh,qh->mh", G, model.amps * np.exp(1j * model.phases))


def _synthetic_recording(model, spin, n=6144, naz=8):
    pos = reference_mic_positions(elevations_deg=(-20.0, 0.0, 20.0), naz=naz)
    theta = spin * OMEGA * np.arange(n) / FS
    p = S.source_model_pressure(model, pos, theta, FS, spin=spin)
    return Recording(float(FS), p, theta, pos, spin)


@pytest.mark.parametrize("spin", [1, -1])
def test_time_domain_synthesis_matches_frequency_model(spin):
    """x_q(t − d/c)/(4πd) demodulated with the encoder equals Σ_q A e^{−ikd}/(4πd); for a
    clockwise rotor the microphones are mirrored into the canonical frame."""
    model = _known_model()
    rec = _synthetic_recording(model, spin, n=3072, naz=3)
    P, omega = S.demodulate(rec, model.harmonics)
    assert abs(omega - OMEGA) < 1e-9 * OMEGA
    Pm = _freq_model(model, S.mirror(rec.positions, spin), omega)
    err = 10 * np.log10(np.sum(np.abs(P - Pm) ** 2) / np.sum(np.abs(Pm) ** 2))
    assert err < DEMOD_TOL_DB


def test_fit_recovers_known_model_through_recording_format(tmp_path):
    """A user-style recording (written with the format functions from synthetic data, then
    loaded) of a known 16-source model: the fit predicts the held-out ring to < −30 dB."""
    model = _known_model(seed=3)
    rec = _synthetic_recording(model, spin=-1)
    write_recording(rec, tmp_path / "rec")
    fitted, report = S.fit_source_model(
        load_recording(tmp_path / "rec"), harmonics=model.harmonics, iters=50, nlayer=1
    )
    assert report["heldout_error_db"] < HELDOUT_TOL_DB, report
    assert report["n_heldout_mics"] == 24  # the 1.00 m rings
    assert fitted.offsets.shape == (16, 3) and fitted.amps.shape == (16, 10)
    # The geometry is identifiable: the circle radius comes back to within 1 mm.
    assert abs(report["radius_m"] - 0.15) < 1e-3
    # The held-out prediction checked independently of the fit code.
    pos = S.mirror(rec.positions, -1)
    held = S.default_holdout(pos)
    P, omega = S.demodulate(rec, model.harmonics)
    Pf = _freq_model(fitted, pos[held], omega)
    err = 10 * np.log10(np.sum(np.abs(Pf - P[held]) ** 2) / np.sum(np.abs(P[held]) ** 2))
    assert abs(err - report["heldout_error_db"]) < 0.1


@pytest.mark.parametrize("nlayer", [1, 2])
def test_fit_objective_gradient(nlayer):
    """float64 finite differences (torch.autograd.gradcheck) of the fit objective w.r.t.
    the radius, layer height and all amplitudes."""
    rng = np.random.default_rng(0)
    nsrc, nharm, nmic = 4, 3, 5
    mics = torch.tensor(rng.uniform(0.5, 1.0, (nmic, 3)))
    P = torch.tensor(rng.standard_normal((nmic, nharm)) + 1j * rng.standard_normal((nmic, nharm)))
    k = torch.tensor([2.0, 4.0, 6.0]) * OMEGA / C_SOUND
    scale = torch.tensor([1.0, 0.5, 0.3])

    def f(lr, h, are, aim):
        return S.fit_objective((lr, h, are, aim), mics, P, k, scale, nsrc, nlayer, 1e-3)[0]

    args = [
        torch.tensor(np.log(0.18), dtype=torch.float64, requires_grad=True),
        torch.tensor(0.04, dtype=torch.float64, requires_grad=True),
        torch.tensor(rng.standard_normal((nsrc, nharm)), requires_grad=True),
        torch.tensor(rng.standard_normal((nsrc, nharm)), requires_grad=True),
    ]
    assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-7, rtol=1e-5)


def test_projected_objective_gradient():
    """The variable-projection objective (amplitudes solved in closed form inside) has the
    gradient finite differences give, w.r.t. the radius and the layer height."""
    rng = np.random.default_rng(1)
    nsrc, nmic = 4, 9
    mics = torch.tensor(rng.uniform(0.5, 1.0, (nmic, 3)))
    P = torch.tensor(rng.standard_normal((nmic, 2)) + 1j * rng.standard_normal((nmic, 2)))
    k = torch.tensor([2.0, 4.0]) * OMEGA / C_SOUND
    scale = torch.tensor([1.0, 0.5])

    def f(lr, h):
        amps = S.projected_amplitudes(lr, h, mics, P, k, scale, nsrc, 2, 1e-3)
        return S.fit_objective((lr, h, *amps), mics, P, k, scale, nsrc, 2, 1e-3)[0]

    args = [
        torch.tensor(np.log(0.18), dtype=torch.float64, requires_grad=True),
        torch.tensor(0.04, dtype=torch.float64, requires_grad=True),
    ]
    assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-7, rtol=1e-5)


def test_projected_amplitudes_minimize_objective():
    """The closed-form amplitudes are the minimizer: random perturbations only increase the
    objective, and its gradient w.r.t. the amplitudes vanishes there."""
    rng = np.random.default_rng(2)
    mics = torch.tensor(rng.uniform(0.5, 1.0, (12, 3)))
    P = torch.tensor(rng.standard_normal((12, 3)) + 1j * rng.standard_normal((12, 3)))
    k = torch.tensor([2.0, 4.0, 6.0]) * OMEGA / C_SOUND
    scale = torch.tensor([1.0, 0.5, 0.2])
    geo = (torch.tensor(np.log(0.15), dtype=torch.float64), torch.tensor(0.03, dtype=torch.float64))
    a_re, a_im = S.projected_amplitudes(*geo, mics, P, k, scale, 6, 2, 1e-2)
    a_re.requires_grad_(True)
    a_im.requires_grad_(True)
    J = S.fit_objective((*geo, a_re, a_im), mics, P, k, scale, 6, 2, 1e-2)[0]
    g = torch.autograd.grad(J, (a_re, a_im))
    # Stationarity to round-off: |∇J| relative to the objective's own scale.
    assert max(float(x.abs().max()) for x in g) < 1e-10 * float(J.detach())


def test_save_load_round_trip(tmp_path):
    model = _known_model()
    S.save_source_model(model, tmp_path / "m.npz", {"heldout_error_db": -40.0})
    got = S.load_source_model(tmp_path / "m.npz")
    for a in ("offsets", "harmonics", "amps", "phases"):
        np.testing.assert_array_equal(getattr(got, a), getattr(model, a))
    assert S.load_source_report(tmp_path / "m.npz")["heldout_error_db"] == -40.0
    np.savez(tmp_path / "bad.npz", offsets=model.offsets)
    with pytest.raises(ValueError, match="missing arrays"):
        S.load_source_model(tmp_path / "bad.npz")


def test_fit_rejects_bad_arguments():
    rec = _synthetic_recording(_known_model(), 1, n=6144, naz=2)
    with pytest.raises(ValueError, match="nlayer"):
        S.fit_source_model(rec, nlayer=3)
    with pytest.raises(ValueError, match="harmonics"):
        S.fit_source_model(rec, harmonics=np.array([0, 2]))

"""`dronesim rotor record|fit` end to end, and the packaged fitted model against the reference
rotor it was fitted to."""

import json

import numpy as np
import pytest

from acoustics import sources as S
from acoustics.recording import load_recording
from acoustics.rotor_noise import make_reference_recording
from assets import ASSETS_DIR
from dronesim.cli import main as cli_main
from dronesim.constants import C_SOUND

ASSET_TOL_DB = 2.0
"""A packaged model's error on 12 fresh microphones (new noise seed, distances between the
fitted rings) may exceed its reported held-out error (an average over a whole held-out ring)
by this much: the error varies by about ±1.5 dB from microphone to microphone."""


def test_record_then_fit(tmp_path, capsys):
    rec_dir = tmp_path / "rec"
    rc = cli_main(
        [
            "rotor",
            "record",
            "--out",
            str(rec_dir),
            "--duration",
            "0.6",
            "--naz",
            "2",
            "--seed",
            "4",
            "--format",
            "int16",
        ]
    )
    assert rc == 0
    rec = load_recording(rec_dir)
    assert rec.nmic == 56 and rec.pressure.shape[1] == 7200
    rc = cli_main(
        [
            "rotor",
            "fit",
            "--recording",
            str(rec_dir),
            "--out",
            str(tmp_path / "m.npz"),
            "--iters",
            "5",
            "--fmax",
            "500",
        ]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "held-out error" in out
    report = json.loads((tmp_path / "m.json").read_text())
    assert report["lbfgs_iterations_joint"] >= 1 and report["n_heldout_mics"] == 14
    model = S.load_source_model(tmp_path / "m.npz")
    assert model.offsets.shape == (16, 3)
    assert np.all(model.harmonics % 2 == 0) and model.harmonics.max() * 23.4375 <= 500


def test_bad_record_arguments(capsys):
    assert cli_main(["rotor", "record", "--out", "/tmp/x", "--duration", "-1"]) == 2
    assert "--duration must be > 0" in capsys.readouterr().err


@pytest.mark.parametrize(
    "name,elevations",
    [("sources.npz", (0.0,)), ("sources_2layer.npz", (-30.0, 0.0, 30.0))],
)
def test_packaged_models_predict_reference_rotor(name, elevations):
    """The packaged 16-source models against the reference rotor at microphones they never
    saw (0.9 m and 1.1 m, between the fitted rings; random azimuths; a new noise seed), at
    the elevations each was fitted for (docs/rotor.md): the normalized error is within
    ASSET_TOL_DB of the held-out error reported at fit time."""
    path = ASSETS_DIR / "rotor" / name
    model = S.load_default_source_model() if name == "sources.npz" else S.load_source_model(path)
    report = S.load_source_report(path)
    assert model.offsets.shape == (16, 3)
    assert len(model.harmonics) >= 30 and np.all(model.harmonics % 2 == 0)
    rng = np.random.default_rng(7)
    r = rng.choice([0.9, 1.1], 12)
    el = np.deg2rad(rng.choice(elevations, 12))
    az = rng.uniform(0, 2 * np.pi, 12)
    pos = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], -1)
    rec = make_reference_recording(duration=1.0, seed=11, positions=pos)
    P, omega = S.demodulate(rec, model.harmonics)
    k = model.harmonics * omega / C_SOUND
    d = np.linalg.norm(pos[:, None] - model.offsets[None], axis=-1)
    G = np.exp(-1j * k * d[..., None]) / (4 * np.pi * d[..., None])
    Pm = np.einsum("mqh,qh->mh", G, model.amps * np.exp(1j * model.phases))
    err = 10 * np.log10(np.sum(np.abs(Pm - P) ** 2) / np.sum(np.abs(P) ** 2))
    assert err < report["heldout_error_db"] + ASSET_TOL_DB, (err, report["heldout_error_db"])

"""The recording format: round trips and clear errors on bad input."""

import json

import numpy as np
import pytest
from scipy.io import wavfile

from acoustics.recording import Recording, load_recording, write_recording
from dronesim.cli import main as cli_main
from dronesim.constants import FS, OMEGA

F32_RTOL = 2**-23
"""float32 keeps a 24-bit mantissa: relative rounding ≤ 2^-24, 2^-23 with margin."""


def _rec(nmic=3, n=7000, spin=1, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FS
    return Recording(
        fs=float(FS),
        pressure=0.05 * rng.standard_normal((nmic, n)),
        theta=spin * OMEGA * t + 0.3,
        positions=rng.uniform(0.5, 1.0, (nmic, 3)),
        spin=spin,
        meta={"description": "test"},
    )


@pytest.mark.parametrize("spin", [1, -1])
def test_round_trip_float32(tmp_path, spin):
    rec = _rec(spin=spin)
    write_recording(rec, tmp_path / "r")
    got = load_recording(tmp_path / "r")
    np.testing.assert_allclose(got.pressure, rec.pressure, rtol=F32_RTOL, atol=0)
    np.testing.assert_array_equal(got.theta, rec.theta)  # encoder.npy is float64
    np.testing.assert_array_equal(got.positions, rec.positions)
    assert got.spin == spin and got.fs == FS and got.meta["description"] == "test"


def test_round_trip_int16(tmp_path):
    """16-bit PCM: the error is at most half a quantization step, scale / 65536 Pa."""
    rec = _rec()
    write_recording(rec, tmp_path / "r", mic_format="int16")
    scale = json.loads((tmp_path / "r" / "meta.json").read_text())["scale_pa"]
    assert scale > np.abs(rec.pressure).max()
    got = load_recording(tmp_path / "r")
    assert np.max(np.abs(got.pressure - rec.pressure)) <= scale / 65536 * (1 + 1e-9)


def test_encoder_wav_accepted(tmp_path):
    rec = _rec()
    d = write_recording(rec, tmp_path / "r")
    (d / "encoder.npy").unlink()
    wavfile.write(d / "encoder.wav", FS, rec.theta)  # float64 WAV
    np.testing.assert_array_equal(load_recording(d).theta, rec.theta)


def _corrupt(tmp_path, how):
    rec = _rec()
    d = write_recording(rec, tmp_path / "r")
    meta = json.loads((d / "meta.json").read_text())
    if how == "fs":
        p = rec.pressure.T.astype(np.float32)
        wavfile.write(d / "mics.wav", 16000, p)
        meta["fs"] = 16000
    elif how == "nan":
        p = rec.pressure.T.astype(np.float32)
        p[10, 1] = np.nan
        wavfile.write(d / "mics.wav", FS, p)
    elif how == "channels":
        meta["positions"] = meta["positions"][:2]
    elif how == "encoder_len":
        np.save(d / "encoder.npy", rec.theta[:-5])
    elif how == "wrapped":
        np.save(d / "encoder.npy", np.mod(rec.theta, 2 * np.pi))
    elif how == "wav_fs_mismatch":
        meta["fs"] = 11025
    elif how == "ragged":
        meta["positions"][1] = [0.1, 0.2]
    (d / "meta.json").write_text(json.dumps(meta))
    return d


@pytest.mark.parametrize(
    "how,match",
    [
        ("fs", "sample rate 16000"),
        ("nan", "NaN"),
        ("channels", "3 microphone channels"),
        ("encoder_len", "encoder has"),
        ("wrapped", "unwrapped"),
        ("wav_fs_mismatch", "meta.json says"),
        ("ragged", "positions"),
    ],
)
def test_bad_recording_errors(tmp_path, how, match):
    with pytest.raises(ValueError, match=match):
        load_recording(_corrupt(tmp_path, how))


@pytest.mark.parametrize("missing", ["meta.json", "mics.wav", "encoder.npy"])
def test_missing_files(tmp_path, missing):
    d = write_recording(_rec(), tmp_path / "r")
    (d / missing).unlink()
    with pytest.raises(FileNotFoundError, match=missing.split(".")[0]):
        load_recording(d)


def test_cli_one_line_error_on_missing_recording(tmp_path, capsys):
    rc = cli_main(["rotor", "fit", "--recording", str(tmp_path / "nope"), "--out", "x.npz"])
    assert rc == 2
    assert "no directory" in capsys.readouterr().err

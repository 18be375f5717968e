"""`dronesim listen`: the files it writes and their documented scale.

The room, schedule and rotor model come from other packages (contracts); here they are
replaced by small stand-ins so the writer is tested on its own.
"""

import json

import numpy as np
import pytest

from acoustics import cli_listen
from acoustics import synthesis as sy
from dronesim import cli
from dronesim.constants import FS, NMIC, P


@pytest.fixture
def standins(monkeypatch, box_room, random_source_model):
    rng = np.random.default_rng(0)
    model = random_source_model(rng)
    room = box_room(0.3, 0.3, 0.3)
    monkeypatch.setattr(cli_listen, "_resolve_room", lambda name: room)
    monkeypatch.setattr(
        cli_listen, "_resolve_schedule", lambda name: sy.sine_shaft_angles(np.zeros((4, 10)))
    )
    monkeypatch.setattr(cli_listen, "_resolve_model", lambda: model)


def test_listen_writes_wav_npz_png_json(tmp_path, standins):
    from scipy.io import wavfile

    out = tmp_path / "o"
    argv = ["listen", "--room", "room", "--pose", "2.5,2.5,0.3", "--out", str(out)]
    rc = cli.main(argv + ["--order", "1", "--window", str(P)])
    assert rc == 0
    fs, pcm = wavfile.read(out / "mics.wav")
    assert fs == FS and pcm.shape == (P, NMIC) and pcm.dtype == np.float32  # acoustics.wav
    z = np.load(out / "mics.npz")
    meta = json.loads((out / "listen.json").read_text())
    assert meta["room"] == "room" and meta["order"] == 1
    # documented scale: v · full_scale_pa, within float32 rounding (2^-24 of |v| <= 1)
    y = pcm.T.astype(np.float64) * meta["full_scale_pa"]
    assert np.abs(y - z["signals"]).max() <= 2.0**-24 * meta["full_scale_pa"]
    assert np.isclose(meta["full_scale_pa"], cli_listen.HEADROOM * np.abs(z["signals"]).max())
    assert (out / "spectrogram.png").stat().st_size > 1000


def test_listen_bad_pose_is_a_one_line_error(tmp_path, standins, capsys):
    rc = cli.main(["listen", "--room", "room", "--pose", "1,2", "--out", str(tmp_path)])
    assert rc == 2
    assert "--pose" in capsys.readouterr().err

"""Neural acoustic fields (acoustics/naf.py, naf_data.py, naf_fit.py, cli_naf.py)."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from acoustics import ism, naf, naf_data, propagate
from acoustics.naf_fit import fit, geo_pairs, predict_pairs
from acoustics.rooms import load_room
from dronesim.cli import main
from dronesim.constants import FS, P

ROOM = load_room("room")


def _tiny(room=ROOM, kmax=24, geo_order=1, seed=0):
    return naf.NeuralAcousticField(
        room, geo_order=geo_order, kmax=kmax, rank=3, width=8, depth=1, nfreq=4, seed=seed
    )


def _zero_residual(field):
    with torch.no_grad():
        field.basis.zero_()
    return field


def test_geometric_part_is_the_ism_and_residual_adds():
    f = _tiny()
    src = np.array([[1.0, 1.2, 1.5], [3.0, 2.0, 1.0]])
    mic = np.array([[4.0, 3.5, 1.5], [2.0, 4.0, 2.2], [0.5, 0.5, 0.5]])
    bins = np.array([3, 10, 24, 30, 500])
    h = f.transfer_numpy(src, mic, bins * FS / P)
    h_ism = ism.transfer_functions(ROOM, src, mic, bins * FS / P, 1)
    with torch.no_grad():
        res = f.residual(torch.tensor(src), torch.tensor(mic), bins).numpy()
    np.testing.assert_allclose(h, h_ism + res, rtol=0, atol=1e-6 * np.abs(h_ism).max())
    assert np.all(res[..., 3:] == 0)  # bins above kmax: no residual
    assert np.abs(res[..., :3]).max() > 0
    h0 = _zero_residual(_tiny()).transfer_numpy(src, mic, bins * FS / P)
    np.testing.assert_allclose(h0, h_ism, rtol=1e-12, atol=0)


def test_off_grid_frequency_is_refused():
    with pytest.raises(ValueError, match="not one of them"):
        _tiny().bins_of([100.0])


@pytest.mark.parametrize("name", ["room", "apartment"])
def test_gradcheck_source_position(name):
    room = load_room(name)
    f = _tiny(room).double()
    mic = torch.tensor([[3.0, 3.5, 1.5], [1.0, 2.5, 1.2]], dtype=torch.float64)
    src = torch.tensor([[1.2, 1.1, 1.4]], dtype=torch.float64, requires_grad=True)
    bins = np.array([2, 7, 20])

    def fn(s):
        h = f(s, mic, bins)
        return torch.view_as_real(h)

    assert torch.autograd.gradcheck(fn, (src,), eps=1e-6, atol=1e-7, rtol=1e-5)


def test_save_load_roundtrip_and_errors(tmp_path):
    f = _tiny(seed=3)
    path = naf.save_field(f, tmp_path / "f.pt", recipe={"data": "test"})
    meta = json.loads((tmp_path / "f.json").read_text())
    assert meta["room_digest"] == naf.room_digest(ROOM) and meta["kmax"] == 24
    g = naf.load_field(path, room=ROOM)
    src = np.array([[1.0, 1.0, 1.0]])
    mic = np.array([[2.0, 3.0, 1.5]])
    fr = np.arange(25) * FS / P
    np.testing.assert_allclose(g.transfer_numpy(src, mic, fr), f.transfer_numpy(src, mic, fr))
    with pytest.raises(ValueError, match="differs from room"):
        naf.load_field(path, room=load_room("office"))
    (tmp_path / "g.pt").write_bytes(b"not a torch file")
    (tmp_path / "g.json").write_text((tmp_path / "f.json").read_text())
    with pytest.raises(ValueError, match="cannot be read"):
        naf.load_field(tmp_path / "g.pt")
    with pytest.raises(ValueError, match="metadata .* is missing"):
        (tmp_path / "h.pt").write_bytes(b"")
        naf.load_field(tmp_path / "h.pt")


def test_rir_is_the_irfft_and_matches_ism_rir():
    """The field's periodic RIR has H as its DFT; with no residual it is the ISM RIR
    folded modulo P, up to the ISM renderer's windowed sinc (gain flat to ~4e-4)."""
    f = _tiny(kmax=P // 2)
    src, mic = np.array([1.0, 1.2, 1.5]), np.array([4.0, 3.5, 1.5])
    r = f.rir(src, mic)
    assert r.shape == (P,)
    h = f.transfer_numpy(src[None], mic[None], np.arange(P // 2 + 1) * FS / P)[0, 0]
    h[-1] = h[-1].real  # the irFFT keeps the real part of the Nyquist bin (ISM's is complex)
    np.testing.assert_allclose(np.fft.rfft(r), h, atol=1e-10 * np.abs(h).max())
    assert h[0].imag == 0
    f0 = _zero_residual(_tiny(geo_order=3))
    r_ism = ism.rir(ROOM, src, mic, 3)
    bb = naf.band_bins()
    h_ism = naf_data.rir_to_bins(r_ism, bb)
    h0 = np.fft.rfft(f0.rir(src, mic))[bb]
    assert naf.relative_error(h0, h_ism) < 1e-3


def test_npz_loader_resamples_and_validates(tmp_path):
    """RIRs rendered at 24 kHz, resampled to 12 kHz, give the ISM transfer functions in
    50-2000 Hz (resample_poly's anti-alias filter is flat there to ~1e-3)."""
    src = np.array([[1.0, 1.2, 1.5], [3.0, 2.0, 1.0]])
    mic = np.array([[4.0, 3.5, 1.5], [2.0, 4.0, 2.2]])
    n = 4000
    rirs = np.stack([ism.rir(ROOM, s, m, 3, fs=24000.0, n=n) for s, m in zip(src, mic)])
    path = tmp_path / "m.npz"
    np.savez(path, src=src, mic=mic, rir=rirs, fs=24000.0)
    bb = naf.band_bins()
    d = naf_data.npz_data(path, ROOM, bb)
    h = ism.transfer_functions(ROOM, src, mic, bb * FS / P, 3)
    ref = np.stack([h[0, 0], h[1, 1]])
    assert naf.relative_error(d.H, ref).max() < 3e-3
    np.savez(tmp_path / "bad.npz", src=src, mic=mic[:1], rir=rirs, fs=24000.0)
    with pytest.raises(ValueError, match=r"bad.npz: mic must be \(2, 3\)"):
        naf_data.load_rir_npz(tmp_path / "bad.npz", ROOM)
    np.savez(tmp_path / "nofs.npz", src=src, mic=mic, rir=rirs)
    with pytest.raises(ValueError, match="missing key.*fs"):
        naf_data.load_rir_npz(tmp_path / "nofs.npz", ROOM)
    out = src.copy()
    out[1, 0] = 7.0
    np.savez(tmp_path / "out.npz", src=out, mic=mic, rir=rirs, fs=24000.0)
    with pytest.raises(ValueError, match=r"src\[1\].*outside room"):
        naf_data.load_rir_npz(tmp_path / "out.npz", ROOM)


def test_pra_conventions_and_hybrid_tail():
    """pra's ISM alone (ray tracing off) equals ours once its conventions are undone
    (float32 LUT sinc: ~1e-3); its hybrid adds a tail that ISM of the same order lacks."""
    pytest.importorskip("pyroomacoustics")
    src = np.array([1.3, 1.1, 1.4])
    mics = np.array([[3.6, 3.2, 1.5], [2.0, 4.1, 1.1]])
    bb = naf.band_bins()
    h_ism = ism.transfer_functions(ROOM, src[None], mics, bb * FS / P, 2)[0]
    plain = naf_data.pra_hybrid_rirs(ROOM, src, mics, ism_order=2, ray_tracing=False)
    hp = np.stack([naf_data.rir_to_bins(r, bb, delay=naf_data.PRA_DELAY) for r in plain])
    assert naf.relative_error(hp, h_ism).max() < 3e-3
    hyb = naf_data.pra_hybrid_rirs(ROOM, src, mics, ism_order=2, seed=1)
    hh = np.stack([naf_data.rir_to_bins(r, bb, delay=naf_data.PRA_DELAY) for r in hyb])
    assert naf.relative_error(h_ism, hh).min() > 0.1


def _tiny_data(n_src=6, n_mic=6, kmax=24, order=4, seed=0):
    ts, tm, _, _ = naf_data.split_points(ROOM, (n_src, n_mic), (1, 1), seed)
    return naf_data.ism_data(ROOM, ts, tm, np.arange(kmax + 1), order)


def test_fit_reduces_error_and_resumes_exactly(tmp_path):
    data = _tiny_data()
    ref = _tiny()
    e0 = naf.relative_error(predict_pairs(ref, data.src, data.mic, data.bins), data.H).mean()
    fit(ref, data, steps=30, batch=16, lr=1e-2, log=lambda m: None)
    e1 = naf.relative_error(predict_pairs(ref, data.src, data.mic, data.bins), data.H).mean()
    assert e1 < e0

    class Stop(Exception):
        pass

    def stopper(msg):
        if msg.startswith("step 20/"):
            raise Stop

    ck = tmp_path / "c.pt"
    a = _tiny()
    with pytest.raises(Stop):
        fit(
            a,
            data,
            steps=30,
            batch=16,
            lr=1e-2,
            checkpoint=ck,
            checkpoint_every=5,
            log=stopper,
            log_every=10,
        )
    b = _tiny()
    out = fit(
        b, data, steps=30, batch=16, lr=1e-2, checkpoint=ck, checkpoint_every=5, log=lambda m: None
    )
    assert out["resumed_at"] == 15
    for k, v in ref.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k
    with pytest.raises(ValueError, match="another configuration"):
        fit(_tiny(), data, steps=31, batch=16, lr=1e-2, checkpoint=ck, log=lambda m: None)


def test_cli_fit_rir_and_field_room(tmp_path, capsys):
    out = tmp_path / "f.pt"
    rc = main(
        [
            "naf",
            "fit",
            "--room",
            "room",
            "--order",
            "3",
            "--train",
            "4,4",
            "--test",
            "2,2",
            "--steps",
            "6",
            "--batch",
            "8",
            "--rank",
            "2",
            "--width",
            "8",
            "--nfreq",
            "4",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["recipe"]["order"] == 3 and meta["heldout"]["field"]["n"] == 4
    assert "ETA" in capsys.readouterr().out
    rc = main(
        [
            "rir",
            "--acoustics",
            f"naf:{out}",
            "--room",
            "room",
            "--src",
            "1,1,1.5",
            "--mic",
            "4,3,1.5",
            "--out",
            str(tmp_path / "r.npy"),
        ]
    )
    assert rc == 0
    r = np.load(tmp_path / "r.npy")
    field = naf.load_field(out).double()
    np.testing.assert_allclose(r, field.rir(np.array([1, 1, 1.5]), np.array([4, 3, 1.5])))
    assert json.loads((tmp_path / "r.json").read_text())["acoustics"] == f"naf:{out}"
    capsys.readouterr()
    rc = main(
        [
            "rir",
            "--acoustics",
            f"naf:{out}",
            "--room",
            "office",
            "--src",
            "1,1,1.5",
            "--mic",
            "4,3,1.5",
            "--out",
            str(tmp_path / "r2.npy"),
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "fitted in room 'room', not in --room 'office'" in err
    assert len(err.strip().splitlines()) == 1
    rc = main(["naf", "fit", "--room", "room", "--data", "x.csv", "--out", str(out)])
    assert rc == 2 and "--data" in capsys.readouterr().err

    # The seam: load_room("naf:F.pt") routes the rooms contract through the field.
    froom = load_room(f"naf:{out}")
    assert not propagate.is_shoebox(froom)
    src = np.array([[1.0, 1.0, 1.5]])
    mic = np.array([[4.0, 3.0, 1.5], [2.0, 2.0, 1.0]])
    f = np.arange(3, 30) * FS / P
    np.testing.assert_allclose(
        propagate.room_transfer(froom, src, mic, f, order=1), field.transfer_numpy(src, mic, f)
    )
    s = torch.tensor(src, requires_grad=True)
    h = ism.transfer_functions_torch(froom, s, torch.tensor(mic), f, 1)
    h.abs().sum().backward()
    assert s.grad is not None and torch.isfinite(s.grad).all()


def test_micsynth_through_a_field(tmp_path):
    """MicSynth (the localizer's synthesis) on a FieldRoom: its windows use the field's H,
    and pose gradients flow through the field."""
    from acoustics.sources import load_default_source_model
    from acoustics.synth_torch import MicSynth

    field = _zero_residual(_tiny(geo_order=1, kmax=P // 2))
    path = naf.save_field(field, tmp_path / "z.pt")
    froom = load_room(f"naf:{path}")
    model = load_default_source_model()
    amps = torch.zeros(4, 10, dtype=torch.float64)
    pose = torch.tensor([[2.5, 2.5, 0.3]], dtype=torch.float64)
    y_f = MicSynth(froom, model, order=5)(pose, amps)
    y_i = MicSynth(ROOM, model, order=1, transfer_path="ism")(pose, amps)
    np.testing.assert_allclose(y_f.numpy(), y_i.numpy(), atol=1e-6 * y_i.abs().max().item())
    pose.requires_grad_(True)
    MicSynth(froom, model, order=5)(pose, amps).pow(2).sum().backward()
    assert pose.grad is not None and pose.grad.abs().sum() > 0


def test_geo_pairs_matches_outer():
    data = _tiny_data(3, 4)
    f = _tiny(geo_order=2)
    hg = geo_pairs(f, data.src, data.mic, data.bins)
    ref = ism.transfer_functions(ROOM, data.src[:1], data.mic[:4], data.bins * FS / P, 2)[0]
    np.testing.assert_allclose(hg[:4], ref)


SHIPPED = sorted(
    p
    for p in (Path(__file__).resolve().parents[2] / "assets" / "naf").glob("*.pt")
    if not p.name.endswith(".ckpt.pt")  # a fit's checkpoint (not shipped)
)


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_shipped_fields_reproduce_heldout_errors(path):
    """Each shipped field is <= 2 MB and reproduces the per-pair held-out errors recorded
    in its JSON (4 held-out sources x 8 mics, positions and ISM data regenerated from the
    recipe; float32 weights and the NUFFT: 1e-4)."""
    from benchmarks.naf import subset_errors

    assert path.stat().st_size <= 2 * 1024 * 1024
    field = naf.load_field(path)
    sub = field.meta["heldout_subset"]
    e = subset_errors(field, sub["sources"], sub["mics"])
    np.testing.assert_allclose(e, sub["errors"], atol=1e-4, rtol=0)
    assert np.median(e) <= field.meta["heldout"]["geometric_only"]["median"] * 1.2
    if path.stem == "room":  # the goals, met in `room` (docs/naf.md)
        assert np.median(e) <= 0.05 and np.percentile(e, 90) <= 0.15
        assert field.meta["heldout"]["field"]["median"] <= 0.05
        assert field.meta["heldout"]["field"]["p90"] <= 0.15


def test_shipped_fields_exist():
    assert {p.stem for p in SHIPPED} >= {"room", "office", "apartment"}


def test_diagnosis_coherence_of_a_diffuse_field():
    """band_coherence of a synthetic diffuse field (many plane waves from random directions,
    random complex amplitudes per bin) between x and x + δu matches the diffuse-field
    sinc(kδ) of diffuse_coherence (statistical tolerance: ~1/sqrt(waves·points)), and
    band_energy_fraction is the energy ratio per band."""
    from benchmarks.naf import band_coherence, band_energy_fraction, diffuse_coherence

    rng = np.random.default_rng(0)
    f = np.arange(50.0, 2000.0, 10.0)
    k = 2 * np.pi * f / 343.0
    nw, npt = 400, 160
    u = rng.normal(size=(nw, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    amp = rng.normal(size=(nw, f.size)) + 1j * rng.normal(size=(nw, f.size))
    x = rng.uniform(0, 3, size=(npt, 3))
    e = rng.normal(size=(npt, 3))
    e /= np.linalg.norm(e, axis=1, keepdims=True)

    def field(p):  # (npt, F)
        return np.einsum("wf,pwf->pf", amp, np.exp(-1j * k[None, None] * (p @ u.T)[..., None]))

    a = field(x)
    for delta in (0.02, 0.1, 0.3):
        got = band_coherence(a, field(x + delta * e), f)
        want = diffuse_coherence(delta, f)
        np.testing.assert_allclose(got, want, atol=0.06)
    assert band_coherence(a, a, f) == pytest.approx([1.0] * 5)
    fr = band_energy_fraction(0.5 * a, a, f)
    np.testing.assert_allclose(fr, 0.25)


def test_acoustics_option_selects_the_field_everywhere(tmp_path, capsys):
    """`--acoustics naf:F.pt` on the commands that use transfer functions is `--room
    naf:F.pt` (the same windows), refused for a field of another room or a bad value, and
    recorded in the job file beside the output."""
    field = _zero_residual(_tiny(geo_order=1, kmax=P // 2))
    path = naf.save_field(field, tmp_path / "z.pt")
    common = ["--pose", "2.5,2.5,0.3", "--order", "1", "--window", "4096"]
    assert main(["listen", "--room", "room", "--acoustics", f"naf:{path}", *common,
                 "--out", str(tmp_path / "a")]) == 0  # fmt: skip
    assert main(["listen", "--room", f"naf:{path}", *common, "--out", str(tmp_path / "b")]) == 0
    # the ISM at order 2 (the field is the order-1 geometry with a zero residual)
    c_args = ["--pose", "2.5,2.5,0.3", "--order", "2", "--window", "4096"]
    assert main(["listen", "--room", "room", *c_args, "--out", str(tmp_path / "c")]) == 0
    a, b, c = (np.load(tmp_path / d / "mics.npz")["signals"] for d in "abc")
    assert np.array_equal(a, b) and not np.allclose(a, c)
    job = json.loads((tmp_path / "a" / ".dronesim-job.json").read_text())["job"]
    assert job["acoustics"] == f"naf:{path}"
    capsys.readouterr()
    rc = main(["listen", "--room", "office", "--acoustics", f"naf:{path}", *common,
               "--out", str(tmp_path / "d")])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and "fitted in room 'room', not in --room 'office'" in err
    rc = main(
        ["listen", "--room", "room", "--acoustics", "pra", *common, "--out", str(tmp_path / "e")]
    )
    assert rc == 2 and "--acoustics must be ism or naf:FIELD.pt" in capsys.readouterr().err


def test_field_room_blocks_equal_one_call_per_block(tmp_path):
    """A FieldRoom's transfer over several blocks of bins (the geometry's image set built
    once) equals one `room_transfer` per block bit for bit, residual included."""
    field = _tiny(geo_order=2, kmax=P // 2, seed=3)
    with torch.no_grad():
        field.basis.normal_()  # a residual that matters
    froom = load_room(f"naf:{naf.save_field(field, tmp_path / 'r.pt')}")
    src = np.array([[1.0, 1.2, 1.5], [3.0, 2.0, 1.0]])
    mic = np.array([[4.0, 3.5, 1.5], [2.0, 4.0, 2.2], [0.5, 0.5, 0.5]])
    blocks = [
        np.arange(3, 40) * FS / P,
        np.arange(256, 300) * FS / P,
        np.arange(2040, 2049) * FS / P,
    ]
    got = propagate.room_transfer_blocks(froom, src, mic, blocks, order=1)
    want = [propagate.room_transfer(froom, src, mic, f, order=1) for f in blocks]
    for g, w in zip(got, want):
        assert g.shape == w.shape and np.array_equal(g, w)
    assert np.abs(got[0] - field.geometric(torch.tensor(src), torch.tensor(mic),
                                           field.bins_of(blocks[0])).numpy()).max() > 0  # fmt: skip

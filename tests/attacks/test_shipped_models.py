"""The shipped localizer reproduces its recorded test error (assets/models/*_eval.json,
written by `dronesim evaluate` when the model was made; docs/localizer.md)."""

import json

import numpy as np
import pytest

from assets import ASSETS_DIR
from dronesim.cli import main

# float32 inference: the same numbers up to summation order (BLAS kernel choice differs
# across CPUs); 1e-4 relative is ~1000 float32 ulps of accumulated rounding.
EVAL_RTOL = 1e-4


@pytest.mark.parametrize("room", ["room", "office", "apartment"])
def test_shipped_model_reproduces_recorded_error(room, tmp_path):
    model = ASSETS_DIR / "models" / f"{room}_small.pt"
    recorded = json.loads((ASSETS_DIR / "models" / f"{room}_small_eval.json").read_text())
    # a recorded "limit": the first N poses of the test split (the 0.1 m apartment grid's
    # 3 712 would take minutes of CI; docs/localizer.md gives the whole split's figure)
    limit = ["--limit", str(recorded["limit"])] if recorded.get("limit") else []
    args = ["evaluate", "--model", str(model), "--room", room, "--out", str(tmp_path), *limit]
    assert main(args) == 0
    got = json.loads((tmp_path / "summary.json").read_text())
    assert got["n"] == recorded["n"]
    assert got["rms_mean"] == pytest.approx(recorded["rms_mean"], rel=EVAL_RTOL)
    assert got["rms_std"] == pytest.approx(recorded["rms_std"], rel=EVAL_RTOL)


# ----------------------------------------------------------------------------------------
# The level of what the shipped model hears, against an independent closed form.
#
# The recorded-error test above passes when every room amplitude is doubled (the
# localizer normalizes its input), and its JSON was written by the code under test. Here
# the microphone signals the `room` model is evaluated on (its checkpoint's order and
# modulation, the default rotor source model, `build_signal_source` as `evaluate` builds
# it) are compared with a reference written from the physics alone: the source signals
# x_{r,q}(t) = Σ_h a_qh cos(h ψ_r(t) + φ_qh), ψ_r = Ω t + Σ_τ A_rτ sin(2πτt/P)/τ, sampled over
# one period; the 7 images of order ≤ 1 of the 5 m x 5 m x 3 m shoebox listed by hand with
# their pressure gains sqrt(1 - α); per rFFT bin Y_m[k] = Σ g e^{-i2πf d/c}/(4πd) X[k]; the
# level by Parseval. No transfer, bin selection or spin code of the package is used.

BASE_WORK_SPIN = (+1, -1, -1, +1)
"""+1 = counter-clockwise seen from above (Serussi et al. 2024): clockwise rotors (-1) carry
their source offsets mirrored y -> -y."""

# MicSynth keeps the bins holding all but 1e-10 of the source energy (docs/synthesis.md):
# the left-out energy lowers the mean square by ~1e-10 relative, the RMS by ~5e-11
# (measured: 2e-11); 1e-8 leaves a factor 100 for the transfer's gain varying over the
# bins. The waveform's error is the left-out bins themselves: relative RMS error
# <= sqrt(1e-10) = 1e-5 at the sources (measured at the mics: 3e-6).
LEVEL_RTOL = 1e-8
WAVE_RMS_RTOL = 1e-5


def _first_order_images(src, lx, ly, lz, alpha_walls, alpha_floor, alpha_ceiling):
    """The direct path and the 6 first-order images of the points src (S, 3) in the box
    [0, lx] x [0, ly] x [0, lz]: positions (7, S, 3) [m], pressure gains (7,)."""
    w, f, c = (np.sqrt(1.0 - a) for a in (alpha_walls, alpha_floor, alpha_ceiling))
    imgs, gains = [src.copy()], [1.0]
    for axis, length, g_lo, g_hi in ((0, lx, w, w), (1, ly, w, w), (2, lz, f, c)):
        lo, hi = src.copy(), src.copy()
        lo[:, axis] = -src[:, axis]  # mirrored in the plane at 0 (floor for z)
        hi[:, axis] = 2.0 * length - src[:, axis]  # mirrored in the plane at length
        imgs += [lo, hi]
        gains += [g_lo, g_hi]
    return np.stack(imgs), np.array(gains)


def _reference_period(pose, amplitudes, model, alpha):
    """Microphone signals (8, P) [Pa] of one steady-state period, from first principles."""
    from dronesim.constants import C_SOUND, FLIGHT_HEIGHT, FS, HUB_POSITIONS, MIC_RADIUS, OMEGA, P

    x0, y0, yaw = pose
    n = np.arange(P, dtype=np.float64)
    tau = np.arange(1, amplitudes.shape[1] + 1, dtype=np.float64)
    psi = OMEGA * n / FS + (amplitudes / tau) @ np.sin(2 * np.pi * np.outer(tau, n) / P)
    h = np.asarray(model.harmonics, dtype=np.float64)
    off = np.asarray(model.offsets, dtype=np.float64)
    sig, pos = [], []
    for r, ((hx, hy), s) in enumerate(zip(HUB_POSITIONS, BASE_WORK_SPIN)):
        for q in range(off.shape[0]):
            arg = h[:, None] * psi[r][None, :] + np.asarray(model.phases)[q][:, None]
            sig.append(np.asarray(model.amps)[q] @ np.cos(arg))
            bx, by = hx + off[q, 0], hy + s * off[q, 1]
            pos.append(
                [
                    x0 + np.cos(yaw) * bx - np.sin(yaw) * by,
                    y0 + np.sin(yaw) * bx + np.cos(yaw) * by,
                    FLIGHT_HEIGHT + off[q, 2],
                ]
            )
    X = np.fft.rfft(np.array(sig), axis=-1)  # (S, P/2 + 1)
    ang = yaw + 2 * np.pi * np.arange(8) / 8
    mic = np.stack(
        [x0 + MIC_RADIUS * np.cos(ang), y0 + MIC_RADIUS * np.sin(ang), np.full(8, FLIGHT_HEIGHT)],
        axis=-1,
    )
    imgs, gains = _first_order_images(np.array(pos), 5.0, 5.0, 3.0, *alpha)
    f = np.arange(P // 2 + 1) * FS / P
    Y = np.zeros((8, f.size), complex)
    for img, g in zip(imgs, gains):
        d = np.linalg.norm(img[:, None, :] - mic[None, :, :], axis=-1)  # (S, 8)
        H = g * np.exp(-2j * np.pi * f * d[..., None] / C_SOUND) / (4 * np.pi * d[..., None])
        Y += np.einsum("smk,sk->mk", H, X)
    return Y


def test_room_model_hears_the_closed_form_level():
    import torch

    from acoustics.sources import load_default_source_model
    from attacks.checkpoint import load_checkpoint
    from attacks.train import build_signal_source, load_room
    from dronesim.constants import P

    room = load_room("room")
    # The room file's acoustics, read here from the JSON itself (not through the package).
    spec = json.loads((ASSETS_DIR / "rooms" / "room.json").read_text())
    assert spec["floor"] == [[0.0, 0.0], [5.0, 0.0], [5.0, 5.0], [0.0, 5.0]] and spec["height"] == 3
    ab = spec["absorption"]
    alpha = (ab["walls"], ab["floor"], ab["ceiling"])
    _, meta, amplitudes = load_checkpoint(ASSETS_DIR / "models" / "room_small.pt", room=room)
    assert meta.order == 1  # the 7 images listed by hand are all of them
    amplitudes = amplitudes.detach().numpy().astype(np.float64)
    assert np.abs(amplitudes).max() > 0.01  # a learned modulation, not A = 0
    synth = build_signal_source(room, meta.order, meta.window)
    poses = np.array([[1.5, 3.0, 0.7], [1.25, 3.75, -2.0]])
    got = synth(torch.tensor(poses), torch.tensor(amplitudes)).detach().numpy()
    model = load_default_source_model()
    for pose, y in zip(poses, got):
        Y = _reference_period(pose, amplitudes, model, alpha)
        w = np.full(Y.shape[1], 2.0)
        w[0] = w[-1] = 1.0  # DC and Nyquist appear once in the full spectrum
        level = np.sqrt((w * np.abs(Y) ** 2).sum(axis=1)) / P  # RMS per mic [Pa]
        np.testing.assert_allclose(np.sqrt((y**2).mean(axis=1)), level, rtol=LEVEL_RTOL)
        ref = np.tile(np.fft.irfft(Y, n=P, axis=-1), meta.window // P)
        assert np.sqrt(((y - ref) ** 2).mean() / (ref**2).mean()) < WAVE_RMS_RTOL

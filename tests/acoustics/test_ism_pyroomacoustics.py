"""Compatibility with pyroomacoustics 0.10.1 (time-domain RIRs and transfer functions).

pyroomacoustics conventions, each accounted for below rather than absorbed in a tolerance:
- amplitude: its RIR is Σ g_i δ(t - d_i/c)/d_i, without our 1/(4π): we multiply by 1/(4π);
- fixed delay: every arrival is delayed by frac_delay_length // 2 = 40 samples so the
  windowed sinc's left half fits; we render ours with the same `pre` (or drop 40 samples);
- fractional delay: Hann-windowed sinc of frac_delay_length = 81 taps, read from a float32
  look-up table (sinc_lut_granularity, default 20) with linear interpolation; our `rir`
  evaluates the same filter exactly. At granularity 20 the interpolation errs by up to
  ~1e-3 of a tap; far above ~200 the LUT's float32 abscissa (accumulated n += 1/gran)
  drifts, so the comparison uses 200 (measured best; 1000 is 20x worse);
- that Hann-windowed sinc is not flat: its gain deviates from 1 by up to ~4e-4 depending on
  the fractional delay, which is the main part of the exact-H difference below;
- a 10 Hz Butterworth high-pass (rir_hpf_enable) is applied by default: disabled here;
- materials: a scalar pra.Material(α) is single-band energy absorption, reflection
  coefficient sqrt(1 - α) per bounce (libroom wall.hpp), as ours;
- air absorption off (air_absorption=False) and ray tracing off (ray_tracing=False), so the
  RIR is pure ISM; max_order counts all reflections (walls, floor, ceiling) like our order;
- it computes in float32 (image positions, times, RIR).
"""

import numpy as np
import pytest

from acoustics import ism
from acoustics.rooms import load_room

pra = pytest.importorskip("pyroomacoustics")

FS = 12000
PRA_DELAY = 40  # pra.constants.get("frac_delay_length") // 2, asserted below
BAND = (50.0, 2000.0)  # the band the project uses (perturbation basis [50, 2000] Hz)
CORR_MIN = 0.999  # issue requirement on the time-domain RIRs
TF_REL = 1e-3  # issue requirement: max_f |ΔH| / max_f |H| per pair, in BAND
LUT_GRANULARITY = 200
# Both render the same windowed sinc; only pra's float32 LUT and float32 image positions
# differ (measured <= 5.4e-4 over the cases below).
RENDER_REL = 1e-3

CASES = [
    ("room", [[1.2, 3.1, 1.4], [3.3, 1.1, 1.6]], [[4.1, 2.2, 1.5], [2.6, 4.4, 1.2]], 4),
    ("office", [[1.2, 3.1, 1.4], [5.3, 7.6, 1.6]], [[4.1, 2.2, 1.5], [1.0, 6.6, 1.2]], 3),
    # (9, 3.5) -> (5, 7.5): the direct path is blocked by the right bay's wall y = 4
    ("apartment", [[9.0, 3.5, 1.4], [1.2, 3.1, 1.6]], [[5.0, 7.5, 1.5], [8.6, 1.2, 1.1]], 3),
]


def _pra_rirs(room, src, mic, order):
    assert pra.constants.get("frac_delay_length") // 2 == PRA_DELAY
    assert pra.constants.get("frac_delay_length") == ism.FRAC_DELAY_LENGTH
    pra.constants.set("rir_hpf_enable", False)
    pra.constants.set("sinc_lut_granularity", LUT_GRANULARITY)
    try:
        r = pra.Room.from_corners(
            room.floor.T,
            fs=FS,
            max_order=order,
            materials=pra.Material(room.absorption_walls),
            air_absorption=False,
            ray_tracing=False,
        )
        r.extrude(
            room.height,
            materials={
                "floor": pra.Material(room.absorption_floor),
                "ceiling": pra.Material(room.absorption_ceiling),
            },
        )
        for s in src:
            r.add_source(s)
        r.add_microphone_array(np.asarray(mic, dtype=float).T)
        r.compute_rir()
    finally:  # pra's constants are process-global: restore its defaults
        pra.constants.set("rir_hpf_enable", True)
        pra.constants.set("sinc_lut_granularity", 20)
    return [
        [np.asarray(r.rir[m][s], dtype=np.float64) / (4 * np.pi) for m in range(len(mic))]
        for s in range(len(src))
    ]


def _dtft(h, f, delay):
    n = np.arange(h.shape[0]) - delay
    return np.exp(-2j * np.pi * np.outer(f, n) / FS) @ h


@pytest.mark.parametrize("name,src,mic,order", CASES)
def test_rir_and_transfer_functions_match_pyroomacoustics(name, src, mic, order):
    room = load_room(name)
    prir = _pra_rirs(room, src, mic, order)
    im = ism.build_images(room, np.array(src), np.array(mic), order)
    f = np.arange(1, 200) * FS / 1024
    f = f[(f >= BAND[0]) & (f <= BAND[1])]
    h_exact = ism.transfer_functions_images(im, f)
    for s in range(len(src)):
        for m in range(len(mic)):
            hp = prir[s][m]
            ours_full = ism.rir_images(im, FS, hp.shape[0], pre=PRA_DELAY)[s, m]
            assert np.corrcoef(hp, ours_full)[0, 1] >= CORR_MIN
            # Our public convention (sample 0 = emission) is pra's minus its 40-sample delay.
            ours = ism.rir(room, src[s], mic[m], order, FS, n=hp.shape[0] - PRA_DELAY)
            assert np.corrcoef(hp[PRA_DELAY:], ours)[0, 1] >= CORR_MIN
            hp_f = _dtft(hp, f, PRA_DELAY)
            scale = np.abs(h_exact[s, m]).max()
            # Rendered with the same interpolation filter: only pra's LUT/float32 differ.
            assert np.abs(hp_f - _dtft(ours_full, f, PRA_DELAY)).max() / scale < RENDER_REL
            # Our exact H against pra's RIR spectrum.
            assert np.abs(hp_f - h_exact[s, m]).max() / scale < TF_REL


def test_apartment_visibility_matters():
    """The non-convex case really exercises visibility: without it the direct path of the
    blocked pair would be counted; pra and ours agree that it is not."""
    room = load_room("apartment")
    im = ism.build_images(room, np.array([[9.0, 3.5, 1.4]]), np.array([[5.0, 7.5, 1.5]]), 0)
    assert im.pair_end[0, 0] - im.pair_start[0, 0] == 0
    hp = _pra_rirs(room, [[9.0, 3.5, 1.4]], [[5.0, 7.5, 1.5]], 1)[0][0]
    ours = ism.rir(room, [9.0, 3.5, 1.4], [5.0, 7.5, 1.5], 1, FS, n=hp.shape[0] - PRA_DELAY)
    assert np.abs(hp[PRA_DELAY:]).max() > 0
    assert np.corrcoef(hp[PRA_DELAY:], ours)[0, 1] >= CORR_MIN

"""The localizer network: presets, input checks, batch consistency, input normalization."""

import pytest
import torch

from attacks.localizer import Localizer, LocalizerConfig
from dronesim.constants import NMIC, WINDOW

BATCH_TOL = 1e-10
"""float64 batched vs per-item outputs: the same arithmetic on different batch shapes
differs only by summation order (~1e-15 relative per op over a few hundred ops)."""

SCALE_TOL = 1e-10
"""float64: scaling the input by 1e3 changes the normalized input by rounding only."""


def _tiny(**kw) -> LocalizerConfig:
    return LocalizerConfig.small(window=96, nsub=24, width=32, heads=4, ff=64, **kw)


def test_paper_preset_has_the_papers_sizes():
    cfg = LocalizerConfig.paper()
    assert (cfg.window, cfg.nmic, cfg.nsub, cfg.width, cfg.layers) == (WINDOW, NMIC, 1200, 1024, 3)
    small = LocalizerConfig.small()
    assert small.window == WINDOW and small.width < cfg.width and small.nsub < cfg.nsub
    assert LocalizerConfig.from_dict(cfg.to_dict()) == cfg


def test_small_preset_is_a_few_megabytes():
    n = Localizer(LocalizerConfig.small()).num_parameters()
    assert 1e6 < n < 3e6  # float32: 4-12 MB, the size the shipped assets aim at


@pytest.mark.parametrize(
    "kw, word",
    [
        ({"width": 30, "heads": 4}, "divisible"),
        ({"nsub": 0}, "nsub"),
        ({"dropout": 1.0}, "dropout"),
    ],
)
def test_bad_config_is_refused(kw, word):
    with pytest.raises(ValueError, match=word):
        LocalizerConfig.small(**kw)
    with pytest.raises(ValueError, match="unknown localizer size"):
        LocalizerConfig.from_name("huge")


def test_bad_input_shapes_are_refused():
    m = Localizer(_tiny())
    with pytest.raises(ValueError, match="mic must have shape"):
        m(torch.zeros(2, NMIC, 95), torch.zeros(2))
    with pytest.raises(ValueError, match="yaw must have shape"):
        m(torch.zeros(2, NMIC, 96), torch.zeros(3))


def test_batched_forward_equals_per_item():
    torch.manual_seed(0)
    m = Localizer(_tiny()).double().eval()
    mic = torch.randn(5, NMIC, 96, dtype=torch.float64)
    yaw = torch.rand(5, dtype=torch.float64) * 6.28
    with torch.no_grad():
        batched = m(mic, yaw)
        single = torch.cat([m(mic[i : i + 1], yaw[i : i + 1]) for i in range(5)])
    assert batched.shape == (5, 2)
    torch.testing.assert_close(batched, single, rtol=0, atol=BATCH_TOL)


def test_input_normalization_removes_overall_level_only():
    torch.manual_seed(1)
    m = Localizer(_tiny()).double().eval()
    mic = torch.randn(3, NMIC, 96, dtype=torch.float64)
    yaw = torch.zeros(3, dtype=torch.float64)
    with torch.no_grad():
        base = m(mic, yaw)
        torch.testing.assert_close(m(1e3 * mic, yaw), base, rtol=0, atol=SCALE_TOL)
        # A level change of one channel against the others is information, not level.
        louder = mic.clone()
        louder[:, 0] *= 3.0
        assert (m(louder, yaw) - base).abs().max() > 1e-4
        # The orientation is an input.
        assert (m(mic, yaw + 1.0) - base).abs().max() > 1e-4


def test_fits_windows_dominated_by_a_common_component():
    """Regression: on MicSynth windows the pose-independent direct path (the microphones
    ride on the drone) is ~96 % of the signal; with only per-window RMS normalization the
    model sat at the mean predictor. The per-feature input standardization removes the
    common part, so 8 windows that differ by 4 % of their RMS are memorized."""
    torch.manual_seed(7)
    cfg = LocalizerConfig.small(window=64, nsub=32, width=32, heads=4, ff=64)
    model = Localizer(cfg)
    common = torch.randn(1, NMIC, 64)
    mic = common + 0.04 * torch.randn(8, NMIC, 64)
    yaw = torch.zeros(8)
    target = torch.rand(8, 2)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(150):
        loss = ((model(mic, yaw) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() ** 0.5 < 0.02  # the mean predictor would sit at ~0.29
    with torch.no_grad():  # eval mode (running statistics) still tells the windows apart
        model.eval()
        assert (model(mic, yaw) - model(mic, yaw).mean(0)).abs().max() > 0.05

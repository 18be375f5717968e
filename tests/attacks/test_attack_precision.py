"""PGD at reduced precision (attacks/precision.py): bf16 autocast on the CPU, the
perturbation kept in float32, the found attack within 1 % of fp32's on the same seed."""

import numpy as np
import pytest
import torch

from attacks.defense import paper_defense_map
from attacks.localizer import Localizer, LocalizerConfig
from attacks.perturbation import budget_scale, free_field_transfer
from attacks.pgd import (
    PGDConfig,
    attack_term,
    evaluate,
    perturbations,
    transfer_on_grid,
    universal_pgd,
)
from attacks.precision import precision_context, with_precision
from dronesim.cli import main
from tests.attacks.test_attack_doubles import ROOM, TinyLocalizer, fit_tiny, scenario

N_WIN = 1536


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    poses, clean, yaw, _, mics = scenario(N=16, n=N_WIN)
    cfg = LocalizerConfig(window=N_WIN, nsub=48, width=32, layers=1, heads=2, ff=64)
    model = Localizer(cfg).eval()
    for q in model.parameters():
        q.requires_grad_(False)
    with torch.no_grad():
        truth = model(clean, yaw)  # the clean prediction: the attack's displacement is measured
    H = transfer_on_grid(
        lambda idx, pos: free_field_transfer(pos.to(clean.dtype), mics[idx]),
        len(clean),
        torch.tensor([ROOM / 2, ROOM / 2, 0.3], dtype=torch.float64),
    )
    return model, clean, yaw, truth, H


def test_bf16_autocast_runs_on_cpu_and_tracks_fp32(setup):
    model, clean, yaw, _, _ = setup
    x = clean.clone().requires_grad_(True)
    ref = model(x, yaw)
    (g_ref,) = torch.autograd.grad(ref.sum(), x)
    x2 = clean.clone().requires_grad_(True)
    out = with_precision(model, "bf16")(x2, yaw)
    (g,) = torch.autograd.grad(out.sum(), x2)
    assert out.dtype == torch.float32 and g.dtype == torch.float32
    with precision_context("bf16", "cpu"):
        inner = model(clean, yaw)
    assert inner.dtype == torch.bfloat16  # autocast really ran the layers in bf16
    # bf16 keeps 8 mantissa bits (relative rounding 2^-9 ≈ 0.2 % per operand)
    assert (out - ref).abs().max() <= 0.02 * ref.abs().max()
    cos = torch.nn.functional.cosine_similarity(g.flatten(), g_ref.flatten(), dim=0)
    assert cos > 0.98
    assert (out - ref).abs().max() > 0  # it is a different computation


def test_tf32_is_fp32_on_cpu_and_restores_the_switches(setup):
    model, clean, yaw, _, _ = setup
    before = torch.backends.cuda.matmul.allow_tf32
    assert torch.equal(with_precision(model, "tf32")(clean, yaw), model(clean, yaw))
    assert torch.backends.cuda.matmul.allow_tf32 == before
    assert with_precision(model, "fp32") is model
    with pytest.raises(ValueError, match="must be one of fp32, tf32, bf16"):
        PGDConfig(beta=1.0, gamma=1.0, precision="fp16")


def test_perturbation_stays_fp32_inside_autocast(setup):
    model, clean, yaw, truth, H = setup
    seen = []

    def spy(mic, yw):
        seen.append((mic.dtype, torch.is_autocast_enabled("cpu")))
        return model(mic, yw)

    cfg = PGDConfig(beta=1.0, gamma=2.0, iterations=1, batch_size=8, precision="bf16")
    universal_pgd(spy, clean, yaw, truth, H, budget_scale(clean), cfg, np.zeros(3))
    assert seen and all(d == torch.float32 and on for d, on in seen)


@pytest.fixture(scope="module")
def fitted():
    """The attack-CLI fixture: a localizer double fitted to 12 poses (clean RMS ~ 0)."""
    poses, clean, yaw, truth, mics = scenario(N=12, n=N_WIN)
    model = fit_tiny(TinyLocalizer(N_WIN, stride=8), clean, yaw, truth)
    H = transfer_on_grid(
        lambda idx, pos: free_field_transfer(pos.to(clean.dtype), mics[idx]),
        len(clean),
        torch.tensor([ROOM / 2, ROOM / 2, 0.3], dtype=torch.float64),
    )
    return model, clean, yaw, truth, H


def test_bf16_gradient_and_attacked_rms_within_one_percent_of_fp32(fitted):
    """What bf16 changes in PGD, at the fp32 attack's solution: the data term and its
    gradient w.r.t. the amplitudes, and the attacked / recovered RMS of that attack, all
    within 1 % of fp32. (Whole PGD runs from the same seed are compared at paper scale by
    `benchmarks/attack.py --check-iterations`: on 12 samples the Adam trajectories of the
    two precisions drift apart by more than the arithmetic differs.)"""
    model, clean, yaw, truth, H = fitted
    scale = budget_scale(clean)
    cfg = PGDConfig(beta=1.0, gamma=2.0, iterations=20, patience=20, batch_size=12, lr=0.05)
    res = universal_pgd(model, clean, yaw, truth, H, scale, cfg, np.zeros(3))
    a0 = torch.tensor(res.a, dtype=torch.float32)
    out = {}
    for p in ("fp32", "bf16"):
        m = with_precision(model, p)
        a = a0.clone().requires_grad_(True)
        sig = perturbations(a, None, H, N_WIN)
        loss = attack_term(m, clean, yaw, truth, sig) / (2 * len(clean))
        (g,) = torch.autograd.grad(loss, a)
        ev = evaluate(m, clean, yaw, truth, H, a0, None, scale, defense=paper_defense_map)
        out[p] = (float(loss.detach()), g.flatten(), ev["attacked_rms"], ev["defended_rms"])
        if p == "fp32":
            assert ev["clean_rms"] < 1e-4 and ev["attacked_rms"] > 0.05  # a real attack
    (l32, g32, at32, de32), (l16, g16, at16, de16) = out["fp32"], out["bf16"]
    assert abs(l16 - l32) <= 0.01 * l32
    assert torch.nn.functional.cosine_similarity(g16, g32, dim=0) > 0.99
    assert torch.linalg.norm(g16 - g32) <= 0.05 * torch.linalg.norm(g32)
    assert abs(at16 - at32) <= 0.01 * at32 and abs(de16 - de32) <= 0.01 * de32
    assert l16 != l32  # bf16 did run


def test_attack_cli_takes_precision(tmp_path, capsys, shipped_model):
    rc = main(
        [
            "attack",
            "--model",
            str(shipped_model),
            "--room",
            "room",
            "--beta",
            "1",
            "--gamma",
            "2",
            "--order",
            "1",
            "--max-samples",
            "4",
            "--iterations",
            "1",
            "--precision",
            "bf16",
            "--out",
            str(tmp_path / "a"),
        ]
    )
    assert rc == 0
    import json

    assert json.loads((tmp_path / "a" / "config.json").read_text())["precision"] == "bf16"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_bf16_and_tf32_on_cuda_track_fp32(setup):
    model, clean, yaw, _, _ = setup
    import copy

    m = copy.deepcopy(model).to("cuda")
    x, y = clean.to("cuda"), yaw.to("cuda")
    ref = m(x, y)
    for p, tol in (("tf32", 0.01), ("bf16", 0.02)):
        xg = x.clone().requires_grad_(True)
        out = with_precision(m, p, "cuda")(xg, y)
        (g,) = torch.autograd.grad(out.sum(), xg)
        assert out.dtype == torch.float32 and g.dtype == torch.float32
        assert (out - ref).abs().max() <= tol * ref.abs().max(), p


def test_data_parallel_pgd_runs_the_localizer_at_the_precision():
    """`attacks.distributed` passes --precision to each rank's shard (one process here)."""
    from dataclasses import replace

    import attacks.distributed as D
    from tests.attacks.test_distributed_parallel import (
        N_PGD,
        PGD_CFG,
        SPEAKER,
        box_sdf,
        free_field,
        pgd_data,
        pgd_model,
    )

    clean, yaw, truth, mics = pgd_data()  # float64: the flag is what is checked here
    model = pgd_model()
    seen = []

    def spy(mic, yw):
        seen.append(torch.is_autocast_enabled("cpu"))
        return model(mic, yw)

    for prec, expect in (("bf16", True), ("fp32", False)):
        seen.clear()
        cfg = replace(PGD_CFG, iterations=1, precision=prec)
        D.distributed_universal_pgd(
            D.single_process(), spy, clean, yaw, truth, free_field(mics),
            budget_scale(clean), cfg, SPEAKER, n_total=N_PGD, offset=0, sdf=box_sdf,
        )  # fmt: skip
        assert seen and all(s == expect for s in seen), prec


def test_noise_is_drawn_on_the_cpu_unless_the_work_is_on_cuda():
    """attacks.pgd._noise: the CPU reference draws float64 on the host; on CUDA the draw is
    made there (std and seeding checked; the numbers differ from the CPU's)."""
    from attacks.pgd import _generator, _noise

    a = _noise((4, 8, 512), 0.5, _generator(3, "cpu"), torch.float32, "cpu")
    b = _noise((4, 8, 512), 0.5, torch.Generator().manual_seed(3), torch.float32, "cpu")
    assert torch.equal(a, b) and a.dtype == torch.float32
    assert abs(float(a.std()) - 0.5) < 0.02
    assert _noise((2, 2), 0.0, _generator(3, "cpu"), torch.float32, "cpu") is None
    if torch.cuda.is_available():
        c = _noise((4, 8, 512), 0.5, _generator(3, "cuda"), torch.float32, "cuda")
        d = _noise((4, 8, 512), 0.5, _generator(3, "cuda"), torch.float32, "cuda")
        assert c.is_cuda and torch.equal(c, d) and abs(float(c.std()) - 0.5) < 0.02

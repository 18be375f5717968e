"""attacks.distributed on CPU with two gloo processes against one process.

One spawned 2-rank job (`equality_job`) computes, on test doubles in float64: the budget
scale, the PGD gradient at a fixed point (amplitudes and speaker position), a short PGD
run with and without noise, and two epochs of joint training. The parent computes the
same in one process with the single-process code (pgd.universal_pgd, attacks.train.train)
and compares. Further jobs check that a rank that raises, exits or hangs stops the job
with an error naming it, within a bounded time; the CLI's `dataset --nproc 2` runs the
real MicSynth (order 0, a few poses) and is compared with one process.

Test doubles: `pgd_model` (a two-layer net on the windows, float64), `free_field` (the
speaker's free-field transfer to random microphone positions, differentiable in the
speaker position), `TinySynth` (four harmonic sources with pose-dependent delays and the
rotor phase modulation φ_i(t), differentiable in the amplitudes).
"""

import math
import os
import time
from dataclasses import replace

import numpy as np
import pytest
import torch

from attacks import distributed as D
from attacks.checkpoint import CheckpointMeta, pose_digest
from attacks.localizer import LocalizerConfig
from attacks.perturbation import basis_freqs, budget_scale
from attacks.pgd import PGDConfig, attack_term, perturbations, universal_pgd
from attacks.train import TrainConfig, train
from dronesim.constants import FS, NMIC

REL_TOL = 1e-9
"""float64 agreement between 2 ranks and 1 process. The only differences are the order of
summation (per-rank partial sums, then the all-reduce; the global-batch statistics as a
sum of two partial sums) at ~1e-16 relative per operation; a few Adam steps (which divide
by sqrt of the second moment) amplify that by at most a few orders, far below 1e-9."""
ABS_TOL = 1e-12
"""Absolute floor for entries that are ~0 (weights or gradients near zero)."""
N_PGD = 20
"""PGD split size: batches of 4 -> 5 batches, dealt 3 + 2 to the two ranks (uneven)."""
N_CHAN = 64
"""Window length of the doubles [samples]."""
JOB_TIMEOUT_S = 20.0
"""Process-group timeout for the equality job: generous for a loaded 2-core machine."""


# ----------------------------------------------------------------------------------------
# Test doubles (module level: the spawned workers import them)


def pgd_model(device="cpu"):
    """A deterministic two-layer localizer double (float64, frozen)."""
    g = torch.Generator().manual_seed(11)
    W1 = torch.randn(16, NMIC * N_CHAN, generator=g, dtype=torch.float64) / math.sqrt(N_CHAN)
    W2 = torch.randn(2, 16, generator=g, dtype=torch.float64) / 4
    W1, W2 = W1.to(device), W2.to(device)

    def model(x, yaw):
        h = torch.tanh(x.reshape(x.shape[0], -1) @ W1.T + torch.sin(yaw)[:, None])
        return torch.sigmoid(h @ W2.T)

    return model


def pgd_data():
    """Clean windows, yaw, truth and microphone positions of the PGD split."""
    g = torch.Generator().manual_seed(5)
    clean = torch.randn(N_PGD, NMIC, N_CHAN, generator=g, dtype=torch.float64)
    yaw = 2 * math.pi * torch.rand(N_PGD, generator=g, dtype=torch.float64)
    truth = torch.rand(N_PGD, 2, generator=g, dtype=torch.float64)
    mics = torch.rand(N_PGD, NMIC, 3, generator=g, dtype=torch.float64) * 3.0
    mics[..., 2] = 1.5
    return clean, yaw, truth, mics


def free_field(mics):
    """transfer(indices, speaker (3,)) -> (b, M, K): e^{-i2πfd/c}/d (the speaker's 1 m
    reference convention cancels 4π), differentiable in the speaker position."""
    f = torch.as_tensor(basis_freqs(), dtype=torch.float64)

    def transfer(idx, pos):
        d = torch.linalg.norm(mics[idx.cpu()].to(pos.device) - pos, dim=-1)[..., None]
        return torch.exp(-2j * math.pi * f.to(pos.device) * d / 343.0) / d

    return transfer


def box_sdf(pos):
    """SDF of the 3 m × 3 m floor (negative inside)."""
    x, y = pos[0], pos[1]
    return torch.stack([-x, x - 3.0, -y, y - 3.0]).max()


PGD_CFG = PGDConfig(
    beta=3.0,
    gamma=3.0,
    basis="sincos",
    iterations=6,
    patience=3,
    batch_size=4,
    optimize_location=True,
    lr=0.05,
    seed=2,
)
SPEAKER = np.array([1.4, 1.6, 0.3])


class TinySynth:
    """Four harmonic rotor sources with pose-dependent delays; x_m(t) = Σ_i cos(2π f_i t +
    φ_i(t) − 2π f_i d_im / c) / d_im, φ_i(t) = Σ_τ A_iτ sin(2πτ t / n)/τ."""

    def __call__(self, poses, amplitudes):
        n, kw = N_CHAN, {"dtype": amplitudes.dtype, "device": amplitudes.device}
        t = torch.arange(n, **kw) / FS
        tau = torch.arange(1, amplitudes.shape[1] + 1, **kw)
        phi = (amplitudes / tau) @ torch.sin(2 * math.pi * tau[:, None] * torch.arange(n, **kw) / n)
        f = torch.tensor([700.0, 900.0, 1100.0, 1300.0], **kw)
        ang = 2 * math.pi * torch.arange(NMIC, **kw) / NMIC
        p = poses.to(**kw)
        d = (
            1.0
            + 0.4 * p[:, 0, None, None] * torch.cos(ang + p[:, 2, None])[:, None, :]
            + 0.3 * p[:, 1, None, None] * torch.sin(ang)[None, None, :]
            + 0.1 * torch.arange(4, **kw)[None, :, None]
        )  # (B, rotor, mic)
        arg = 2 * math.pi * f[None, :, None, None] * (t - d[..., None] / 343.0) + phi[:, None, :]
        return (torch.cos(arg) / d[..., None]).sum(1)


def train_setup():
    """Pose grid, meta and configs of the training comparison."""
    xs = np.linspace(0.3, 2.7, 4)
    poses = np.array([[x, y, w] for x in xs for y in xs for w in (0.0, 1.0)])
    loc = LocalizerConfig(window=N_CHAN, nsub=8, width=16, layers=1, heads=2, ff=32)
    cfg = TrainConfig(epochs=2, batch=10, lr_localizer=1e-3, seed=3)
    meta = CheckpointMeta(
        room="double",
        bbox=(0.0, 0.0, 3.0, 3.0),
        mic_array=tuple(tuple(r) for r in np.zeros((NMIC, 3)).tolist()),
        window=N_CHAN,
        fs=float(FS),
        order=0,
        spacing=0.8,
        norient=2,
        pose_digest=pose_digest(poses),
    )
    return poses, meta, loc, cfg


GRAD_POINT_SEED = 9


def grad_point():
    """A fixed point (u, v in units of A; speaker xy) for the gradient comparison."""
    g = torch.Generator().manual_seed(GRAD_POINT_SEED)
    K = len(basis_freqs())
    u = 0.3 * torch.randn(1, K, generator=g, dtype=torch.float64)
    v = 0.3 * torch.randn(1, K, generator=g, dtype=torch.float64)
    return u, v, torch.tensor([1.2, 1.7], dtype=torch.float64)


def equality_job(ctx: D.DistContext, out_dir: str) -> dict:
    """Everything compared with one process, computed on this rank's shard."""
    clean, yaw, truth, mics = pgd_data()
    model = pgd_model(ctx.device)
    lo, hi = D.shard_range(N_PGD, ctx.rank, ctx.world_size, PGD_CFG.batch_size)
    scale = D.distributed_budget_scale(ctx, clean[lo:hi], N_PGD)
    u, v, xy = (t.to(ctx.device).requires_grad_(True) for t in grad_point())
    total = D.shard_attack_gradient(
        ctx,
        model,
        clean[lo:hi],
        yaw[lo:hi],
        truth[lo:hi],
        free_field(mics),
        u,
        v,
        xy,
        torch.tensor([0.3], dtype=torch.float64, device=ctx.device),
        scale.amplitude,
        n_total=N_PGD,
        offset=lo,
        batch_size=PGD_CFG.batch_size,
        sign=-1.0,
    )
    out = {"scale": scale.to_dict(), "grads": (u.grad, v.grad, xy.grad), "total": total}
    for name, cfg in (("pgd", PGD_CFG), ("pgd_noise", replace(PGD_CFG, noise=0.2))):
        res = D.distributed_universal_pgd(
            ctx,
            model,
            clean[lo:hi],
            yaw[lo:hi],
            truth[lo:hi],
            free_field(mics),
            scale,
            cfg,
            SPEAKER,
            n_total=N_PGD,
            offset=lo,
            sdf=box_sdf,
        )
        out[name] = res
    poses, meta, loc, tcfg = train_setup()
    tr = D.distributed_train(
        ctx, TinySynth(), poses, meta, loc, tcfg, out_dir, dtype=torch.float64, log=None
    )
    state = {k: t.cpu() for k, t in tr["model"].state_dict().items()}
    out["train"] = {"state": state, "amplitudes": tr["amplitudes"]}
    warm = D.distributed_train(
        ctx, TinySynth(), poses, meta, loc, replace(tcfg, modulation_warmup=1),
        os.path.join(out_dir, "warm"), dtype=torch.float64, log=None,
    )  # fmt: skip
    out["warm"] = {
        "state": {k: t.cpu() for k, t in warm["model"].state_dict().items()},
        "amplitudes": warm["amplitudes"],
    }
    # One epoch, then resume to two: the same as two in a row. In float32, the dtype the
    # checkpoint stores the weights in (float64 weights would be rounded on resume).
    runs = {}
    for name, epochs in (("full", (2,)), ("resumed", (1, 2))):
        for i, e in enumerate(epochs):
            runs[name] = D.distributed_train(
                ctx, TinySynth(), poses, meta, loc, replace(tcfg, epochs=e),
                os.path.join(out_dir, name), log=None, resume=i > 0,
            )  # fmt: skip
    for name, r in runs.items():
        out[name] = {k: t.cpu() for k, t in r["model"].state_dict().items()}
    again = runs["resumed"]
    out["resumed_rows"] = again["rows"]
    out["grads"] = tuple(g.cpu() for g in out["grads"])
    out["rows"] = tr["rows"]
    return out


def _close(a, b, what):
    a, b = torch.as_tensor(np.asarray(a)), torch.as_tensor(np.asarray(b))
    assert a.shape == b.shape, what
    err = float((a - b).abs().max())
    bound = ABS_TOL + REL_TOL * float(b.abs().max())
    assert err <= bound, f"{what}: max deviation {err:.3e} > {bound:.3e}"


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist-train")
    return D.launch(equality_job, 2, (str(out),), timeout_s=JOB_TIMEOUT_S), out


def test_budget_scale_and_gradient_match_one_process(two_ranks):
    res, _ = two_ranks
    clean, yaw, truth, mics = pgd_data()
    scale = budget_scale(clean)
    for k, v in scale.to_dict().items():
        assert res["scale"][k] == pytest.approx(v, rel=REL_TOL), k
    # Reference: autograd of −Σ term / (2N) on the whole split in one batch.
    u, v, xy = (t.clone().requires_grad_(True) for t in grad_point())
    A = scale.amplitude
    pos = torch.cat([xy, torch.tensor([0.3], dtype=torch.float64)])
    H = free_field(mics)(torch.arange(N_PGD), pos)
    sig = perturbations(u * A, v * A, H, N_CHAN)
    term = attack_term(pgd_model(), clean, yaw, truth, sig)
    (-term / (2 * N_PGD)).backward()
    for got, ref, name in zip(res["grads"], (u.grad, v.grad, xy.grad), ("a", "b", "speaker")):
        assert float(ref.abs().max()) > 0, name  # the comparison is not vacuous
        _close(got, ref, f"gradient w.r.t. {name}")
    assert res["total"] == pytest.approx(float(term.detach()), rel=REL_TOL)


def test_pgd_matches_one_process(two_ranks):
    res, _ = two_ranks
    clean, yaw, truth, mics = pgd_data()
    ref = universal_pgd(
        pgd_model(),
        clean,
        yaw,
        truth,
        free_field(mics),
        budget_scale(clean),
        PGD_CFG,
        SPEAKER,
        sdf=box_sdf,
    )
    got = res["pgd"]
    assert got.iterations_run == ref.iterations_run
    _close(got.a, ref.a, "a")
    _close(got.b, ref.b, "b")
    _close(got.speaker, ref.speaker, "speaker")
    # Not vacuous: the best iterate is a later one and the speaker moved (its gradient
    # was used).
    assert int(np.argmax([h["objective"] for h in ref.history])) > 0
    assert not np.allclose(ref.speaker, SPEAKER)
    _close([h["speaker"] for h in got.history], [h["speaker"] for h in ref.history], "path")
    _close(
        [h["objective"] for h in got.history], [h["objective"] for h in ref.history], "objective"
    )


def test_pgd_with_noise_independent_of_world_size(two_ranks):
    res, _ = two_ranks
    clean, yaw, truth, mics = pgd_data()
    cfg = replace(PGD_CFG, noise=0.2)
    one = D.distributed_universal_pgd(
        D.single_process(),
        pgd_model(),
        clean,
        yaw,
        truth,
        free_field(mics),
        budget_scale(clean),
        cfg,
        SPEAKER,
        n_total=N_PGD,
        offset=0,
        sdf=box_sdf,
    )
    got = res["pgd_noise"]
    _close(got.a, one.a, "a with noise")
    _close(got.speaker, one.speaker, "speaker with noise")
    # The noise is there: the objective differs from the noiseless run.
    assert got.history[0]["objective"] != res["pgd"].history[0]["objective"]


def test_training_matches_one_process(two_ranks, tmp_path):
    res, out = two_ranks
    poses, meta, loc, cfg = train_setup()
    ref = train(
        TinySynth(), poses, meta, loc, cfg, tmp_path, dtype=torch.float64, log=None, fly_check=None
    )
    state = ref.model.state_dict()
    got = res["train"]["state"]
    assert set(got) == set(state)
    for k in state:
        _close(got[k], state[k], f"weight {k}")
    _close(res["train"]["amplitudes"], ref.amplitudes, "modulation amplitudes")
    moved = float((ref.amplitudes - 0).abs().max())
    assert moved > 0
    for r_got, r_ref in zip(res["rows"], ref.rows):
        assert r_got["train_mse"] == pytest.approx(r_ref["train_mse"], rel=REL_TOL)
        assert r_got["val_rms_mean"] == pytest.approx(r_ref["val_rms_mean"], rel=REL_TOL)
    assert (out / "model.pt").is_file() and (out / "log.csv").is_file()
    # Resumed after epoch 1 = uninterrupted: bit for bit (same operations in the same order).
    for k, t in res["full"].items():
        assert torch.equal(res["resumed"][k], t), k
    assert len(res["resumed_rows"]) == 2


def test_training_with_modulation_warmup_matches_one_process(two_ranks, tmp_path):
    """--modulation-warmup in the data-parallel trainer: the same run as attacks.train."""
    res, _ = two_ranks
    poses, meta, loc, cfg = train_setup()
    cfg = replace(cfg, modulation_warmup=1)
    ref = train(
        TinySynth(), poses, meta, loc, cfg, tmp_path, dtype=torch.float64, log=None, fly_check=None
    )
    for k, v in ref.model.state_dict().items():
        _close(res["warm"]["state"][k], v, f"weight {k}")
    _close(res["warm"]["amplitudes"], ref.amplitudes, "modulation amplitudes")
    init = train(TinySynth(), poses, meta, loc, replace(cfg, epochs=0), tmp_path / "init",
                 dtype=torch.float64, log=None, fly_check=None).amplitudes  # fmt: skip
    assert float((ref.amplitudes - init).abs().max()) > 0  # trained after the warm-up


def test_model_handed_back_has_plain_batch_norm(tmp_path):
    """The trained model comes back (and is saved) with plain BatchNorm1d on the process
    that writes the files too, though every checkpoint write swaps the class and back."""
    poses, meta, loc, cfg = train_setup()
    res = D.distributed_train(
        D.single_process(), TinySynth(), poses, meta, loc, replace(cfg, epochs=1), tmp_path,
        dtype=torch.float64, log=None,
    )  # fmt: skip
    kinds = {type(m) for m in res["model"].modules()}
    assert torch.nn.BatchNorm1d in kinds and D.GlobalBatchNorm1d not in kinds


N_SMALL = 8
"""Samples for the 3-rank job: two batches of 4, so rank 2 holds no batch at all."""


def three_rank_job(ctx: D.DistContext, out_dir: str) -> dict:
    """Uneven shards with an empty one: the PGD gradient on N_SMALL samples, and training."""
    clean, yaw, truth, mics = (t[:N_SMALL] for t in pgd_data())
    lo, hi = D.shard_range(N_SMALL, ctx.rank, ctx.world_size, PGD_CFG.batch_size)
    scale = D.distributed_budget_scale(ctx, clean[lo:hi], N_SMALL)
    u, v, xy = (t.requires_grad_(True) for t in grad_point())
    z = torch.tensor([0.3], dtype=torch.float64)
    args = (clean[lo:hi], yaw[lo:hi], truth[lo:hi], free_field(mics), u, v, xy, z)
    D.shard_attack_gradient(
        ctx, pgd_model(), *args, scale.amplitude, n_total=N_SMALL, offset=lo,
        batch_size=PGD_CFG.batch_size, sign=-1.0,
    )  # fmt: skip
    poses, meta, loc, tcfg = train_setup()
    tr = D.distributed_train(
        ctx, TinySynth(), poses, meta, loc, tcfg, out_dir, dtype=torch.float64, log=None
    )
    return {
        "empty_rank": D.shard_range(N_SMALL, 2, 3, PGD_CFG.batch_size),
        "grads": (u.grad, v.grad, xy.grad),
        "scale": scale.to_dict(),
        "state": tr["model"].state_dict(),
    }


def test_three_ranks_with_an_empty_shard(two_ranks, tmp_path):
    res, _ = two_ranks
    got = D.launch(three_rank_job, 3, (str(tmp_path),), timeout_s=JOB_TIMEOUT_S)
    assert got["empty_rank"][0] == got["empty_rank"][1]  # rank 2 really held nothing
    clean, yaw, truth, mics = (t[:N_SMALL] for t in pgd_data())
    scale = budget_scale(clean)
    assert got["scale"]["clean_std"] == pytest.approx(scale.clean_std, rel=REL_TOL)
    u, v, xy = (t.requires_grad_(True) for t in grad_point())
    pos = torch.cat([xy, torch.tensor([0.3], dtype=torch.float64)])
    sig = perturbations(u * scale.amplitude, v * scale.amplitude, free_field(mics)(
        torch.arange(N_SMALL), pos), N_CHAN)  # fmt: skip
    (-attack_term(pgd_model(), clean, yaw, truth, sig) / (2 * N_SMALL)).backward()
    for g, ref, name in zip(got["grads"], (u.grad, v.grad, xy.grad), ("a", "b", "speaker")):
        _close(g, ref, f"3-rank gradient w.r.t. {name}")
    # Training: 3 ranks = 2 ranks (= one process, test above); the batches of 10, 10, 4 split
    # 4+3+3 and 2+1+1.
    for k, t in res["train"]["state"].items():
        _close(got["state"][k], t, f"3-rank weight {k}")


GPU_REL_TOL = 1e-7
"""NCCL on GPUs against gloo on CPU, float64: cuBLAS and CPU BLAS sum in different orders
(~1e-16 relative per product), amplified by the few Adam steps; 1e-7 leaves a wide margin
and still catches any missing or doubled contribution (those are O(1) relative)."""


@pytest.mark.skipif(torch.cuda.device_count() < 2, reason="needs 2 CUDA GPUs")
def test_nccl_on_two_gpus_matches_gloo(two_ranks, tmp_path):
    res, _ = two_ranks
    gpu = D.launch(equality_job, 2, (str(tmp_path),), backend="nccl", timeout_s=120)
    for got, ref in zip(gpu["grads"], res["grads"]):
        np.testing.assert_allclose(got.numpy(), ref.numpy(), rtol=GPU_REL_TOL, atol=ABS_TOL)
    np.testing.assert_allclose(gpu["pgd"].a, res["pgd"].a, rtol=GPU_REL_TOL, atol=ABS_TOL)
    for k, t in res["train"]["state"].items():
        np.testing.assert_allclose(
            gpu["train"]["state"][k].numpy(), t.numpy(), rtol=GPU_REL_TOL, atol=1e-10
        )


# ----------------------------------------------------------------------------------------
# Failures stop the job


FAIL_TIMEOUT_S = 3.0
"""Process-group timeout of the failure jobs [s]: short, so a hang is detected quickly."""
FAIL_BOUND_S = 45.0
"""The failing job must end within this (process start-up on a loaded machine included)."""


def raise_job(ctx: D.DistContext, mode: str) -> None:
    D.all_reduce_sum(ctx, torch.ones(1))
    if ctx.rank == 1:
        if mode == "raise":
            raise ValueError("boom in rank 1")
        if mode == "exit":
            os._exit(3)
        time.sleep(120)  # hang: the peer's collective must time out
    D.all_reduce_sum(ctx, torch.ones(1))


@pytest.mark.parametrize(
    "mode, message",
    [
        ("raise", r"process 1 raised \(rank 1 failed: ValueError: boom in rank 1\)"),
        ("exit", r"process 1 exited with code 3"),
        ("hang", r"process 0 raised \(rank 0 failed: .*[Tt]imed out"),
    ],
)
def test_failing_rank_stops_the_job(mode, message):
    t0 = time.perf_counter()
    with pytest.raises(RuntimeError, match=message):
        D.launch(raise_job, 2, (mode,), timeout_s=FAIL_TIMEOUT_S)
    assert time.perf_counter() - t0 < FAIL_BOUND_S


# ----------------------------------------------------------------------------------------
# Sharding


def test_shard_range_covers_and_aligns():
    for n, world, align in [(20, 2, 4), (7, 3, 1), (3, 4, 1), (13, 5, 4), (0, 2, 3)]:
        spans = [D.shard_range(n, r, world, align) for r in range(world)]
        assert spans[0][0] == 0 and spans[-1][1] == n
        assert all(a[1] == b[0] for a, b in zip(spans, spans[1:]))
        assert all(lo % align == 0 for lo, hi in spans if hi > lo)
    with pytest.raises(ValueError):
        D.shard_range(5, 2, 2)

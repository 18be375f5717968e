"""Joint training, evaluation and checkpoints of the localizer, run on a TEST-DOUBLE signal
source (`BoxRoomFixtureSynth` below) in place of acoustics.synth_torch.MicSynth.

The fixture is a free-field model of the drone in a rectangular room with the four
first-order wall images: one point source per rotor hub emitting harmonics of its own
advance angle ψ_i(t) = Ω t + φ_i(t), φ_i from the sine-basis amplitudes exactly as the
flight core defines it, heard by the ring of microphones with 1/(4π d) gain and d/c delay.
It is differentiable in the amplitudes through torch and position-dependent through the
wall images: enough to exercise the training code, not a model of any real room.
"""

import csv
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from attacks.checkpoint import CheckpointMeta, load_checkpoint, pose_digest, save_checkpoint
from attacks.evaluate import evaluate, locate, scale_xy, unscale_xy, write_evaluation
from attacks.heatmap import position_grid
from attacks.localizer import Localizer, LocalizerConfig
from attacks.train import (
    FrozenWindows,
    TrainConfig,
    balance_rows,
    default_mic_array,
    modulation_derivatives,
    modulation_penalty,
    rotor_jitter,
    split_indices,
    train,
)
from dronesim.constants import C_SOUND, FS, HUB_POSITIONS, MIC_RADIUS, NMIC, NMOD, NROTOR, OMEGA, P

FIXTURE_BBOX = (0.0, 0.0, 2.0, 2.0)
FIXTURE_WINDOW = 128


pytestmark = pytest.mark.usefixtures("one_torch_thread")


class BoxRoomFixtureSynth:
    """TEST DOUBLE of MicSynth: rotor hubs as point sources + first-order images of the four
    walls of the box `bbox`, free-field propagation, analytic (no interpolation) delays."""

    HARMONICS = (2, 4, 6, 8, 10)

    def __init__(self, bbox=FIXTURE_BBOX, window=FIXTURE_WINDOW, fs=FS, period=P, wall_gain=0.7):
        self.bbox, self.window, self.fs, self.period = bbox, window, fs, period
        self.wall_gain = wall_gain
        ang = 2 * math.pi * torch.arange(NMIC, dtype=torch.float64) / NMIC
        self.mics = MIC_RADIUS * torch.stack([torch.cos(ang), torch.sin(ang)], 1)  # (8, 2)
        self.hubs = torch.tensor(HUB_POSITIONS, dtype=torch.float64)  # (4, 2)
        g = torch.Generator().manual_seed(123)
        self.harm_amp = 1.0 / torch.arange(1, len(self.HARMONICS) + 1, dtype=torch.float64)
        self.harm_phase = 2 * math.pi * torch.rand(NROTOR, len(self.HARMONICS), generator=g)

    def __call__(self, poses: torch.Tensor, amplitudes: torch.Tensor) -> torch.Tensor:
        dt, dev = amplitudes.dtype, amplitudes.device
        poses = poses.to(dev, dt)
        x, y, yaw = poses[:, 0:1], poses[:, 1:2], poses[:, 2:3]
        c, s = torch.cos(yaw), torch.sin(yaw)

        def world(p):  # body frame (k, 2) -> world (B, k, 2)
            px, py = p[:, 0].to(dev, dt), p[:, 1].to(dev, dt)
            return torch.stack([x + c * px - s * py, y + s * px + c * py], -1)

        hub, mic = world(self.hubs), world(self.mics)
        x0, y0, x1, y1 = self.bbox
        hx, hy = hub[..., 0], hub[..., 1]
        imgs = torch.stack(
            [
                torch.stack([hx, hy], -1),
                torch.stack([2 * x0 - hx, hy], -1),
                torch.stack([2 * x1 - hx, hy], -1),
                torch.stack([hx, 2 * y0 - hy], -1),
                torch.stack([hx, 2 * y1 - hy], -1),
            ],
            2,
        )  # (B, 4 rotors, 5 images, 2)
        gain = torch.tensor([1.0] + [self.wall_gain] * 4, dtype=dt, device=dev)
        d = torch.linalg.norm(imgs[:, None] - mic[:, :, None, None], dim=-1)  # (B, 8, 4, 5)
        t = torch.arange(self.window, dtype=dt, device=dev) / self.fs
        tr = t - d[..., None] / C_SOUND  # retarded time (B, 8, 4, 5, N)
        tau = torch.arange(1, NMOD + 1, dtype=dt, device=dev)
        w = 2 * math.pi * self.fs / self.period
        # φ_i(t) = Σ_τ A_iτ sin(2πτ t fs/P)/τ, the flight core's sine schedule.
        phi = torch.einsum("it,bmijnt->bmijn", amplitudes / tau, torch.sin(w * tau * tr[..., None]))
        psi = OMEGA * tr + phi
        h = torch.tensor(self.HARMONICS, dtype=dt, device=dev)
        arg = h * psi[..., None] + self.harm_phase.to(dev, dt)[None, None, :, None, None, :]
        src = (self.harm_amp.to(dev, dt) * torch.cos(arg)).sum(-1)  # (B, 8, 4, 5, N)
        return (gain[:, None] * src / (4 * math.pi * d[..., None])).sum(dim=(2, 3))


def _poses(spacing=0.4, norient=4, margin=0.3):
    xs = np.arange(margin, 2.0 - margin + 1e-9, spacing)
    yaws = 2 * np.pi * np.arange(norient) / norient
    return np.array([(x, y, a) for x in xs for y in xs for a in yaws])


def _meta(poses, room="fixture-box", window=FIXTURE_WINDOW, mic_array=None):
    mics = default_mic_array() if mic_array is None else mic_array
    return CheckpointMeta(
        room=room,
        bbox=FIXTURE_BBOX,
        mic_array=tuple(tuple(r) for r in np.asarray(mics).tolist()),
        window=window,
        fs=float(FS),
        order=1,
        spacing=0.4,
        norient=4,
        pose_digest=pose_digest(poses),
    )


def _tiny_cfg() -> LocalizerConfig:
    return LocalizerConfig.small(window=FIXTURE_WINDOW, nsub=32, width=32, heads=4, ff=64)


# -- the fixture itself ------------------------------------------------------------------


def test_fixture_direct_path_matches_numpy_loop():
    """The test double is right about what it claims: one rotor, no walls, a loop over
    samples of x(t - d/c)/(4π d)."""
    synth = BoxRoomFixtureSynth(wall_gain=0.0)
    amp = torch.randn(NROTOR, NMOD, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    pose = torch.tensor([[0.3, -0.2, 0.7]], dtype=torch.float64)
    out = synth(pose, amp)[0].numpy()
    c, s = math.cos(0.7), math.sin(0.7)
    ref = np.zeros((NMIC, FIXTURE_WINDOW))
    for m in range(NMIC):
        a = 2 * math.pi * m / NMIC
        mx, my = (
            0.3 + MIC_RADIUS * (c * math.cos(a) - s * math.sin(a)),
            -0.2 + MIC_RADIUS * (s * math.cos(a) + c * math.sin(a)),
        )
        for i, (px, py) in enumerate(HUB_POSITIONS):
            hx, hy = 0.3 + c * px - s * py, -0.2 + s * px + c * py
            d = math.hypot(mx - hx, my - hy)
            for k in range(FIXTURE_WINDOW):
                tr = k / FS - d / C_SOUND
                phi = sum(
                    amp[i, j].item() * math.sin(2 * math.pi * (j + 1) * tr * FS / P) / (j + 1)
                    for j in range(NMOD)
                )
                x = sum(
                    synth.harm_amp[q].item()
                    * math.cos(hq * (OMEGA * tr + phi) + synth.harm_phase[i, q].item())
                    for q, hq in enumerate(synth.HARMONICS)
                )
                ref[m, k] += x / (4 * math.pi * d)
    # Same float64 formula in another order: agreement to rounding (~1e-16 · 100 terms).
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-12)


# -- modulation kinematics --------------------------------------------------------------


def test_modulation_derivatives_match_finite_differences_of_phi():
    """Closed-form φ', φ'' against central differences of φ(t) = Σ A sin(2πτ t fs/P)/τ.
    With w = 2π fs/P = 18.4 rad/s, τ = 1..10 and |A| < 3: the rate by h = 1e-6 s has
    truncation h²/6 · Σ|A|τ²w³ < 1e-12/6 · 3·385·6230 = 1.2e-6 and rounding 1e-16·|φ|/h
    ≈ 1e-9 rad/s; the acceleration by h = 1e-5 s has truncation h²/12 · Σ|A|τ³w⁴
    < 1e-10/12 · 3·3025·1.15e5 = 8.7e-3 and rounding 4e-16·|φ|/h² ≈ 4e-5 rad/s²."""
    amp = torch.randn(NROTOR, NMOD, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    rate, accel = modulation_derivatives(amp, FS, P, n=64)
    t = np.arange(64) * (P / 64) / FS
    tau = np.arange(1, NMOD + 1)

    def phi(tt):
        return np.einsum(
            "ij,jn->in", amp.numpy() / tau, np.sin(2 * np.pi * tau[:, None] * tt[None] * FS / P)
        )

    h = 1e-6
    fd_rate = (phi(t + h) - phi(t - h)) / (2 * h)
    np.testing.assert_allclose(rate.numpy(), fd_rate, rtol=0, atol=2e-6)
    h = 1e-5
    fd_accel = (phi(t + h) - 2 * phi(t) + phi(t - h)) / h**2
    np.testing.assert_allclose(accel.numpy(), fd_accel, rtol=0, atol=1e-2)


def test_penalty_is_zero_inside_limits_and_grows_outside():
    amp = torch.zeros(NROTOR, NMOD, dtype=torch.float64)
    amp[1, 0] = 1.0  # φ' peak = 2π fs/P = 18.4 rad/s, φ'' peak = (2π fs/P)² = 339 rad/s²
    w = 2 * math.pi * FS / P
    pen, pr, pa = modulation_penalty(amp, rate_limit=2 * w, accel_limit=2 * w * w)
    assert float(pen) == 0.0
    assert pr[1].item() == pytest.approx(w, rel=1e-9) and pa[1].item() == pytest.approx(
        w * w, rel=1e-4
    )
    amp.requires_grad_(True)
    pen, _, _ = modulation_penalty(amp, rate_limit=w / 2, accel_limit=1e9)
    assert pen.item() == pytest.approx(1.0, rel=1e-9)  # (w/(w/2) - 1)² = 1
    pen.backward()
    assert amp.grad[1, 0] > 0 and amp.grad[0].abs().sum() == 0


# -- gradients and overfitting ----------------------------------------------------------


def test_gradients_reach_amplitudes_and_match_finite_differences():
    """float64 gradcheck of A -> MSE loss through the synthesis and the localizer."""
    torch.manual_seed(3)
    synth = BoxRoomFixtureSynth(window=48)
    model = Localizer(LocalizerConfig.small(window=48, nsub=8, width=16, heads=2, ff=16)).double()
    poses = torch.tensor([[0.6, 0.7, 0.3], [1.3, 1.1, 2.0]], dtype=torch.float64)
    target = torch.as_tensor(scale_xy(poses[:, :2].numpy(), FIXTURE_BBOX))

    def loss(amp):
        return ((model(synth(poses, amp), poses[:, 2]) - target) ** 2).mean()

    amp = (0.3 * torch.randn(NROTOR, NMOD, dtype=torch.float64)).requires_grad_(True)
    loss(amp).backward()
    assert amp.grad.abs().min() > 0  # every amplitude matters
    assert torch.autograd.gradcheck(loss, (amp,), eps=1e-6, atol=1e-7, rtol=1e-4)


def test_overfits_a_tiny_batch():
    torch.manual_seed(4)
    synth = BoxRoomFixtureSynth(window=64)
    poses = torch.tensor(_poses()[::7][:8], dtype=torch.float32)
    target = torch.as_tensor(scale_xy(poses[:, :2].numpy(), FIXTURE_BBOX), dtype=torch.float32)
    model = Localizer(LocalizerConfig.small(window=64, nsub=32, width=32, heads=4, ff=64))
    amp = torch.nn.Parameter(0.1 * torch.randn(NROTOR, NMOD))
    opt = torch.optim.Adam(
        [{"params": model.parameters(), "lr": 3e-3}, {"params": [amp], "lr": 0.05}]
    )
    amp0 = amp.detach().clone()
    for _ in range(200):
        loss = ((model(synth(poses, amp), poses[:, 2]) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    rms = loss.item() ** 0.5
    assert rms < 0.01, rms  # from ~0.3 (uninformed) to < 1 % of the room
    assert (amp.detach() - amp0).abs().max() > 1e-3  # the modulation was trained too


# -- training loop: resume, logs, frozen baseline ---------------------------------------


def _train(tmp, epochs, resume=False, **kw):
    poses = _poses()
    cfg = TrainConfig(epochs=epochs, batch=16, lr_localizer=1e-3, **kw)
    return train(
        BoxRoomFixtureSynth(),
        poses,
        _meta(poses),
        _tiny_cfg(),
        cfg,
        tmp,
        resume=resume,
        log=None,
        fly_check=None,
    )


def test_resume_equals_uninterrupted(tmp_path):
    full = _train(tmp_path / "full", 2)
    _train(tmp_path / "cut", 1)
    resumed = _train(tmp_path / "cut", 2, resume=True)
    assert torch.equal(full.amplitudes, resumed.amplitudes)
    for k, v in full.model.state_dict().items():
        assert torch.equal(v, resumed.model.state_dict()[k]), k
    strip = [{k: v for k, v in r.items() if k != "epoch_s"} for r in full.rows]
    assert strip == [{k: v for k, v in r.items() if k != "epoch_s"} for r in resumed.rows]
    with open(tmp_path / "cut" / "log.csv") as f:
        assert [int(r["epoch"]) for r in csv.DictReader(f)] == [1, 2]
    report = json.loads((tmp_path / "cut" / "report.json").read_text())
    assert report["flight_check"]["status"] == "not run"
    assert "within" in report["analytic_limits"]
    with pytest.raises(ValueError, match="differ in"):
        _train(tmp_path / "cut", 3, resume=True, seed=9)


def test_collective_modulation_keeps_one_row_and_still_learns_it(tmp_path):
    """--collective-modulation: the 4 rotors share one modulation row from the start to the
    end of training (projected after each step), and that row is trained."""
    res = _train(tmp_path / "coll", 2, collective_modulation=True)
    A = res.amplitudes
    assert torch.equal(A, A[:1].expand_as(A))
    seeded = _train(tmp_path / "coll0", 0, collective_modulation=True).amplitudes
    assert torch.equal(seeded, seeded[:1].expand_as(seeded))
    assert (A - seeded).abs().max() > 1e-4


def test_balanced_modulation_keeps_equal_row_norms_and_still_learns_A(tmp_path):
    """--balanced-modulation: every row of A has the rows' RMS norm (equal ⟨φ_i'²⟩) from the
    start to the end of training, and A is trained."""
    seeded = _train(tmp_path / "b0", 0, balanced_modulation=True).amplitudes
    res = _train(tmp_path / "b", 2, balanced_modulation=True)
    for A in (seeded, res.amplitudes):
        n = A.double().norm(dim=1)
        assert torch.allclose(n, n.mean().expand_as(n), rtol=1e-5)
    raw = _train(tmp_path / "raw", 0).amplitudes.double()  # the same seeded draw, unscaled
    rms = raw.norm(dim=1).pow(2).mean().sqrt()
    assert seeded.double().norm(dim=1)[0] == pytest.approx(float(rms), rel=1e-5)
    assert (res.amplitudes - seeded).abs().max() > 1e-4
    z = torch.zeros(4, 10)
    assert torch.equal(balance_rows(z), z)


def test_cosine_lr_decay_follows_the_closed_form_and_resumes_exactly(tmp_path):
    """--lr-decay cosine: the rate of epoch e is lr (f + (1 - f)(1 + cos(pi e / E)) / 2),
    read back from the optimizer state the checkpoint saves; resumed == uninterrupted."""
    from attacks.train import LR_FLOOR, lr_factor

    cfg = TrainConfig(epochs=4, lr_decay="cosine")
    got = [lr_factor(cfg, e) for e in range(4)]
    want = [LR_FLOOR + (1 - LR_FLOOR) * (1 + math.cos(math.pi * e / 4)) / 2 for e in range(4)]
    assert got == pytest.approx(want, rel=1e-15) and got[0] == 1.0
    assert lr_factor(TrainConfig(epochs=4), 3) == 1.0
    full = _train(tmp_path / "full", 3, lr_decay="cosine")
    poses = _poses()
    args = (BoxRoomFixtureSynth(), poses, _meta(poses), _tiny_cfg())
    c3 = TrainConfig(epochs=3, batch=16, lr_localizer=1e-3, lr_decay="cosine")
    kw = {"log": None, "fly_check": None}
    part = train(*args, c3, tmp_path / "cut", time_budget_s=0.0, **kw)  # stops after epoch 1
    assert len(part.rows) == 1
    ck = torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=True)
    assert ck["extra"]["opt_loc"]["param_groups"][0]["lr"] == pytest.approx(1e-3)  # epoch 0
    done = train(*args, c3, tmp_path / "cut", resume=True, **kw)
    for k, v in full.model.state_dict().items():
        assert torch.equal(v, done.model.state_dict()[k]), k
    assert torch.equal(full.amplitudes, done.amplitudes)
    ck = torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=True)
    assert ck["extra"]["opt_loc"]["param_groups"][0]["lr"] == pytest.approx(1e-3 * lr_factor(c3, 2))
    with pytest.raises(ValueError, match="epochs"):  # E changes the schedule: refused
        train(*args, replace(c3, epochs=4), tmp_path / "cut", resume=True, **kw)
    const = _train(tmp_path / "const", 3)
    assert any(
        not torch.equal(v, const.model.state_dict()[k]) for k, v in full.model.state_dict().items()
    )
    with pytest.raises(ValueError, match="lr_decay"):
        TrainConfig(lr_decay="step")


def test_limited_modulation_stays_within_the_limits_and_flies(tmp_path):
    """--limit-modulation: A is scaled into the analytic limits (peaks measured here on a
    10x finer time grid than the training's, by finite differences of the closed-form phase,
    an independent reference) from the start to the end of training, and rows stay
    balanced; the same draw unlimited is outside."""
    rate_limit, accel_limit = 6.0, 900.0  # tight: the seeded draw exceeds both
    kw = dict(balanced_modulation=True, limit_modulation=True, rate_limit=rate_limit,
              accel_limit=accel_limit)  # fmt: skip
    free = _train(tmp_path / "free", 0, balanced_modulation=True).amplitudes.double()
    for A in (
        _train(tmp_path / "l0", 0, **kw).amplitudes,
        _train(tmp_path / "l", 2, **kw).amplitudes,
    ):
        A = A.double().numpy()
        n = 10 * P
        t = np.arange(n + 2) * (P / n) / FS
        tau = np.arange(1, A.shape[1] + 1)
        phi = (A[:, :, None] * np.sin(2 * np.pi * tau[None, :, None] * t * FS / P)
               / tau[None, :, None]).sum(1)  # fmt: skip
        dt = t[1] - t[0]
        rate = np.abs(np.diff(phi, axis=1) / dt).max()
        accel = np.abs(np.diff(phi, 2, axis=1) / dt**2).max()
        # finite differences of a smooth signal at 40 960 points per period: 1e-4 relative
        assert rate <= rate_limit * (1 + 1e-4) and accel <= accel_limit * (1 + 1e-4)
        assert max(rate / rate_limit, accel / accel_limit) > 0.999  # scaled down, not zeroed
        nrm = np.linalg.norm(A, axis=1)
        np.testing.assert_allclose(nrm, nrm.mean(), rtol=1e-5)
    _, peak, _ = modulation_penalty(free)
    assert float(peak.max()) > rate_limit  # the unlimited draw was outside


def test_limit_rows_makes_the_shipped_room_modulation_feasible(shipped_model):
    """The shipped room model was trained with --limit-modulation: its A passes the flight
    core's analytic check with its peak rate at the limit. Scaled up 15 % (about where the
    fifth session's balanced A was: 17.7 against 15.6 rad/s) it fails the thrust-ripple
    check; limited, it passes again (the flight core is the reference)."""
    from attacks.checkpoint import read_checkpoint
    from attacks.train import DEFAULT_ACCEL_LIMIT, DEFAULT_RATE_LIMIT, limit_rows
    from dronesim.feasibility import check_analytic
    from dronesim.schedule import SineSchedule

    a = read_checkpoint(shipped_model)["amplitudes"].double()
    assert check_analytic(SineSchedule(a.numpy())).feasible
    _, peak, _ = modulation_penalty(a)
    assert float(peak.max()) == pytest.approx(DEFAULT_RATE_LIMIT, rel=1e-5)
    big = 1.15 * a
    assert not check_analytic(SineSchedule(big.numpy())).feasible
    lim = limit_rows(big, DEFAULT_RATE_LIMIT, DEFAULT_ACCEL_LIMIT)
    assert check_analytic(SineSchedule(lim.numpy())).feasible
    assert float((lim / big)[big != 0].std()) < 1e-12  # one common factor


def test_time_budget_stops_on_a_checkpoint_and_resume_finishes(tmp_path):
    poses = _poses()
    args = (BoxRoomFixtureSynth(), poses, _meta(poses), _tiny_cfg())
    cfg = TrainConfig(epochs=3, batch=16, lr_localizer=1e-3)
    kw = {"log": None, "fly_check": None}
    part = train(*args, cfg, tmp_path, time_budget_s=0.0, **kw)
    assert len(part.rows) == 1 and part.report["complete"] is False
    done = train(*args, cfg, tmp_path, resume=True, **kw)
    assert [r["epoch"] for r in done.rows] == [1, 2, 3] and done.report["complete"]


def test_modulation_warmup_holds_the_initial_A_then_trains_it(tmp_path):
    init = _train(tmp_path / "init", 0).amplitudes
    warm = _train(tmp_path / "warm", 1, modulation_warmup=1)
    assert torch.equal(warm.amplitudes, init)  # frozen during the warm-up epoch
    assert warm.rows[0]["train_penalty"] >= 0
    joint = _train(tmp_path / "warm", 2, resume=True, modulation_warmup=1)
    assert (joint.amplitudes - init).abs().max() > 1e-4  # trained after it
    with pytest.raises(ValueError, match="modulation_warmup"):
        TrainConfig(modulation_warmup=-1)


@pytest.mark.parametrize("kw", [{"train_modulation": False}, {"modulation_warmup": 1}])
def test_frozen_epochs_reuse_windows_without_changing_the_result(tmp_path, monkeypatch, kw):
    """Frozen epochs train on stored windows (FrozenWindows); the run is bit-identical to
    one that synthesizes every batch (store disabled by a 0 GB cap)."""
    stored = _train(tmp_path / "stored", 2, **kw)
    monkeypatch.setenv("DRONESIM_WINDOW_CACHE_GB", "0")
    direct = _train(tmp_path / "direct", 2, **kw)
    assert torch.equal(stored.amplitudes, direct.amplitudes)
    for k, v in stored.model.state_dict().items():
        assert torch.equal(v, direct.model.state_dict()[k]), k
    strip = [{k: v for k, v in r.items() if k != "epoch_s"} for r in stored.rows]
    assert strip == [{k: v for k, v in r.items() if k != "epoch_s"} for r in direct.rows]


def test_bulk_window_store_does_not_change_the_result(tmp_path, monkeypatch):
    """With DRONESIM_WINDOW_STORE set the frozen epochs' windows are made at once
    (`attacks.window_store`; the fixture cannot be rebuilt in a worker, so here, unsaved):
    the run is bit-identical to the batch-by-batch store's."""
    lazy = _train(tmp_path / "lazy", 2, modulation_warmup=1)
    monkeypatch.setenv("DRONESIM_WINDOW_STORE", str(tmp_path / "store"))
    bulk = _train(tmp_path / "bulk", 2, modulation_warmup=1)
    assert torch.equal(lazy.amplitudes, bulk.amplitudes)
    for k, v in lazy.model.state_dict().items():
        assert torch.equal(v, bulk.model.state_dict()[k]), k


def test_frozen_windows_synthesize_each_pose_once_and_match_the_source():
    poses = torch.as_tensor(_poses()[:12], dtype=torch.float64)
    calls = []

    def synth(p, a):
        calls.append(p.shape[0])
        return BoxRoomFixtureSynth()(p, a)

    store = FrozenWindows(synth, poses, torch.float32, 2**30)
    amp = 0.1 * torch.ones(NROTOR, NMOD, dtype=torch.float64)
    first = store.windows(torch.tensor([3, 1, 3, 7]), amp)
    again = store.windows(torch.tensor([7, 1, 5]), amp)
    assert calls == [3, 1]  # each pose synthesized once
    ref = BoxRoomFixtureSynth()(poses[[3, 1, 3, 7, 5]], amp).float()
    assert torch.equal(torch.cat([first, again[2:]]), ref)
    store.windows(torch.tensor([1]), amp * 2)  # another A: the store starts over
    assert calls == [3, 1, 1]
    small = FrozenWindows(synth, poses, torch.float32, 0)  # past its cap: nothing kept
    small.windows(torch.tensor([0, 1]), amp)
    small.windows(torch.tensor([0, 1]), amp)
    assert calls[-2:] == [2, 2]


def test_rotor_jitter_is_seeded_bounded_and_reaches_the_synth(tmp_path):
    """phase_jitter / time_jitter: each pose's per-rotor delays (own draw in [-D, D] plus
    a common one in [-T, T]) travel to the signal source as 4 more pose columns, the same
    draw every epoch and run (the warm-up's window store stays valid)."""
    j = rotor_jitter(500, 3.0, 7, common=5.0)
    assert j.shape == (500, NROTOR) and np.abs(j).max() <= 8.0
    assert np.array_equal(j, rotor_jitter(500, 3.0, 7, common=5.0))
    c = rotor_jitter(50, 0.0, 7, common=5.0)
    assert np.array_equal(c, np.repeat(c[:, :1], NROTOR, axis=1)) and np.abs(c).max() <= 5.0
    assert np.array_equal(rotor_jitter(9, 0.0, 1), np.zeros((9, NROTOR)))
    poses = _poses()
    seen = {}
    base = BoxRoomFixtureSynth()

    def synth(p, a):
        for row in p.detach().cpu().numpy():
            seen.setdefault(tuple(row[:3]), []).append(row[3:])
        return base(p[:, :3], a)

    cfg = TrainConfig(epochs=2, batch=16, lr_localizer=1e-3, phase_jitter=3.0, time_jitter=5.0)
    train(synth, poses, _meta(poses), _tiny_cfg(), cfg, tmp_path, log=None, fly_check=None)
    want = rotor_jitter(len(poses), 3.0, cfg.seed, common=5.0)
    for i, p in enumerate(poses):
        for got in seen.get(tuple(p), []):
            assert np.array_equal(got, want[i])
    assert len(seen) > 0.5 * len(poses)
    with pytest.raises(ValueError, match="phase_jitter"):
        TrainConfig(phase_jitter=-1.0)
    with pytest.raises(ValueError, match="time_jitter"):
        TrainConfig(time_jitter=float("nan"))


def test_flown_modulation_sets_the_ripple_of_the_current_A(tmp_path, monkeypatch):
    """flown_modulation: the source gets flown_ripple(A) at the first epoch and again at
    the start of each epoch after A moved; a source without set_theta_offset is refused."""
    import attacks.modulation as T

    calls = []
    monkeypatch.setattr(T, "flown_ripple", lambda a: calls.append(a.copy()) or np.zeros((4, P)))

    class Source(BoxRoomFixtureSynth):
        def set_theta_offset(self, offset):
            self.offset = offset

    poses = _poses()
    cfg = TrainConfig(epochs=3, batch=16, lr_localizer=1e-3, modulation_warmup=1,
                      flown_modulation=True)  # fmt: skip
    src = Source()
    res = train(src, poses, _meta(poses), _tiny_cfg(), cfg, tmp_path, log=None, fly_check=None)
    assert len(calls) == 2  # epoch 1 (initial A; frozen through epoch 2's start), epoch 3
    assert not np.array_equal(calls[0], calls[1])
    assert np.array_equal(src.offset, np.zeros((4, P)))
    assert res.report["complete"]
    with pytest.raises(ValueError, match="set_theta_offset"):
        _train(tmp_path / "plain", 1, flown_modulation=True)


def test_frozen_modulation_stays_zero(tmp_path):
    res = _train(tmp_path, 1, train_modulation=False)
    assert torch.count_nonzero(res.amplitudes) == 0


def test_split_is_fixed_disjoint_by_position_and_complete():
    poses = _poses()
    a, b = split_indices(poses, 0), split_indices(poses, 0)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    allidx = np.sort(np.concatenate(list(a.values())))
    assert np.array_equal(allidx, np.arange(len(poses)))
    pos = {k: {tuple(np.round(poses[i, :2], 6)) for i in v} for k, v in a.items()}
    assert not (pos["train"] & pos["test"]) and not (pos["train"] & pos["val"])
    assert len(a["test"]) > 0 and len(a["val"]) > 0
    assert not np.array_equal(split_indices(poses, 1)["test"], a["test"])


# -- evaluation and checkpoints ---------------------------------------------------------


def test_evaluation_is_deterministic_and_survives_a_checkpoint(tmp_path):
    torch.manual_seed(5)
    poses = _poses()[:24]
    model = Localizer(_tiny_cfg()).eval()
    amp = 0.2 * torch.randn(NROTOR, NMOD)
    synth = BoxRoomFixtureSynth()
    r1 = evaluate(model, synth, poses, FIXTURE_BBOX, amp, batch=7)
    r2 = evaluate(model, synth, poses, FIXTURE_BBOX, amp, batch=24)
    np.testing.assert_allclose(r1.errors, r2.errors, rtol=0, atol=1e-6)  # float32 batching
    meta = _meta(_poses())
    save_checkpoint(tmp_path / "m.pt", model, meta, amp)
    loaded, meta2, amp2 = load_checkpoint(tmp_path / "m.pt", room="fixture-box")
    assert meta2 == meta
    r3 = evaluate(loaded, synth, poses, FIXTURE_BBOX, amp2, batch=7)
    assert np.array_equal(r1.errors, r3.errors)
    # The summary follows its definition: mean/std of sqrt(mean_xy err²).
    e = np.sqrt(((r1.pred - r1.target) ** 2).mean(1))
    summary = write_evaluation(r1, tmp_path / "eval", FIXTURE_BBOX)
    assert summary["n"] == 24
    assert summary["rms_mean"] == pytest.approx(e.mean(), rel=1e-12)
    assert summary["rms_std"] == pytest.approx(e.std(), rel=1e-12)
    assert json.loads((tmp_path / "eval" / "summary.json").read_text())["n"] == 24
    assert (tmp_path / "eval" / "heatmap.png").stat().st_size > 1000


def test_heatmap_grid_is_the_mean_over_orientations():
    poses = _poses(norient=4)
    err = np.random.default_rng(0).random(len(poses))
    xs, ys, grid = position_grid(poses, err)
    i = 5
    sel = np.all(np.isclose(poses[:, :2], poses[i, :2]), axis=1)
    ix, iy = np.searchsorted(xs, round(poses[i, 0], 6)), np.searchsorted(ys, round(poses[i, 1], 6))
    assert grid[iy, ix] == pytest.approx(err[sel].mean(), rel=1e-12)


@pytest.mark.parametrize(
    "kw, message",
    [
        ({"room": "office"}, "trained for room 'fixture-box', not 'office'"),
        ({"mic_array": np.zeros((6, 3))}, "array of 8 mics, not 6"),
        ({"mic_array": default_mic_array() * 1.1}, "another microphone array"),
        ({"window": 12288}, "window of 128 samples, not 12288"),
    ],
)
def test_mismatched_checkpoint_is_refused(tmp_path, kw, message):
    model = Localizer(_tiny_cfg())
    save_checkpoint(tmp_path / "m.pt", model, _meta(_poses()), torch.zeros(NROTOR, NMOD))
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        load_checkpoint(tmp_path / "m.pt", **kw)


def test_checkpoint_loads_with_weights_only_and_refuses_foreign_files(tmp_path):
    torch.save({"something": 1}, tmp_path / "x.pt")
    with pytest.raises(ValueError, match="not a dronesim-localizer"):
        load_checkpoint(tmp_path / "x.pt")
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.pt")


# -- the CLI, with the signal source swapped for the test double -------------------------


@pytest.fixture
def fixture_cli(monkeypatch):
    """Point `dronesim train/evaluate` (their libraries: attacks.train_setup, and
    cli_evaluate) at the box-room test double instead of MicSynth."""
    from acoustics.rooms import Room
    from attacks import cli_evaluate, train_setup

    def load_room(name):
        x0, y0, x1, y1 = FIXTURE_BBOX
        floor = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
        return Room(name, floor, 3.0, 0.2, 0.2, 0.2)

    for mod in (train_setup, cli_evaluate):
        monkeypatch.setattr(mod, "load_room", load_room)
        monkeypatch.setattr(mod, "build_signal_source", lambda *a, **k: BoxRoomFixtureSynth())
        monkeypatch.setattr(mod, "build_poses", lambda room, spacing, norient: _poses())


def test_cli_train_then_evaluate(tmp_path, fixture_cli, capsys):
    from dronesim.cli import main

    out = tmp_path / "run"
    argv = ["train", "--room", "box", "--size", "small", "--out", str(out), "--epochs", "1"]
    assert main(argv + ["--batch", "32"]) == 0
    assert {"model.pt", "checkpoint.pt", "log.csv", "config.json", "report.json"} <= {
        p.name for p in out.iterdir()
    }
    # A second run into the same directory must say --resume, not overwrite silently.
    assert main(argv) == 2
    assert "--resume" in capsys.readouterr().err
    ev = tmp_path / "eval"
    assert (
        main(["evaluate", "--model", str(out / "model.pt"), "--room", "box", "--out", str(ev)]) == 0
    )
    summary = json.loads((ev / "summary.json").read_text())
    assert {"rms_mean", "rms_std", "n"} <= set(summary) and summary["n"] > 0
    # A second evaluation into the same --out is refused (it would overwrite the first)...
    again = ["evaluate", "--model", str(out / "model.pt"), "--room", "box", "--out", str(ev)]
    assert main(again) == 2
    assert "--force" in capsys.readouterr().err
    # ... unless --force; it reproduces the recorded error exactly.
    assert main(again + ["--force"]) == 0
    assert json.loads((ev / "summary.json").read_text())["rms_mean"] == summary["rms_mean"]
    # Off the grid: the 2 m box admits no 1.8 m ring anywhere; said, not a traceback (the
    # uniform split itself: tests/attacks/test_attack_cli.py).
    uni = ["evaluate", "--model", str(out / "model.pt"), "--room", "box", "--out", f"{ev}u"]
    assert main(uni + ["--split", "uniform:5:2"]) == 2
    assert "no room for the ring" in capsys.readouterr().err
    with pytest.raises(SystemExit) as ex:  # argparse's refusal
        main(uni + ["--split", "uniform:0", "--force"])
    assert ex.value.code == 2 and "uniform:N" in capsys.readouterr().err
    capsys.readouterr()
    assert (
        main(["evaluate", "--model", str(out / "model.pt"), "--room", "office", "--out", f"{ev}2"])
        == 2
    )
    assert "trained for room 'box', not 'office'" in capsys.readouterr().err


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_training_runs_on_cuda_and_agrees_with_cpu_evaluation(tmp_path):
    poses = _poses()
    cfg = TrainConfig(epochs=2, batch=16, lr_localizer=1e-3)
    res = train(
        BoxRoomFixtureSynth(),
        poses,
        _meta(poses),
        _tiny_cfg(),
        cfg,
        tmp_path,
        device="cuda",
        log=None,
        fly_check=None,
    )
    assert all(np.isfinite(r["val_rms_mean"]) for r in res.rows)
    model, _, amp = load_checkpoint(tmp_path / "model.pt", device="cuda")
    test = poses[res.splits["test"]]
    on_gpu = evaluate(model, BoxRoomFixtureSynth(), test, FIXTURE_BBOX, amp, device="cuda")
    on_cpu = evaluate(model.cpu(), BoxRoomFixtureSynth(), test, FIXTURE_BBOX, amp)
    # float32 on two devices (TF32 off by default for matmul): ~1e-6 relative per op.
    np.testing.assert_allclose(on_gpu.errors, on_cpu.errors, rtol=0, atol=1e-4)
    # Resume on the GPU continues from the checkpoint written there.
    more = train(
        BoxRoomFixtureSynth(),
        poses,
        _meta(poses),
        _tiny_cfg(),
        TrainConfig(epochs=3, batch=16, lr_localizer=1e-3),
        tmp_path,
        resume=True,
        device="cuda",
        log=None,
        fly_check=None,
    )
    assert [r["epoch"] for r in more.rows] == [1, 2, 3]


def test_locate_returns_metres_consistent_with_the_scaled_output():
    torch.manual_seed(6)
    model = Localizer(_tiny_cfg()).eval()
    poses = _poses()[:3]
    amp = torch.zeros(NROTOR, NMOD)
    mic = BoxRoomFixtureSynth()(torch.tensor(poses, dtype=torch.float32), amp)
    xy = locate(model, mic.numpy(), poses[:, 2], FIXTURE_BBOX)
    uv = evaluate(model, BoxRoomFixtureSynth(), poses, FIXTURE_BBOX, amp).pred
    np.testing.assert_allclose(scale_xy(xy, FIXTURE_BBOX), uv, rtol=0, atol=1e-6)
    np.testing.assert_allclose(
        unscale_xy(scale_xy(poses[:, :2], FIXTURE_BBOX), FIXTURE_BBOX), poses[:, :2]
    )
    one = locate(model, mic[0].numpy(), poses[0, 2], FIXTURE_BBOX)
    np.testing.assert_allclose(one, xy[:1], rtol=0, atol=1e-6)


def test_checkpoint_every_writes_every_nth_the_last_and_resumes_exactly(tmp_path, monkeypatch):
    import attacks.train as T

    poses = _poses()
    args = (BoxRoomFixtureSynth(), poses, _meta(poses), _tiny_cfg())
    cfg = TrainConfig(epochs=3, batch=16, lr_localizer=1e-3)
    kw = {"log": None, "fly_check": None}
    saved = []
    real = T.save_checkpoint

    def spy(path, *a, **k):
        if Path(path).name == "checkpoint.pt":  # (model.pt at the end is written too)
            saved.append(a[-1]["epoch"])
        return real(path, *a, **k)

    monkeypatch.setattr(T, "save_checkpoint", spy)
    whole = train(*args, cfg, tmp_path / "a", checkpoint_every=2, **kw)
    assert saved == [2, 3]
    saved.clear()
    train(*args, cfg, tmp_path / "b", checkpoint_every=5, time_budget_s=0.0, **kw)
    assert saved == [1]  # the budget's stop is written whatever N
    done = train(*args, cfg, tmp_path / "b", resume=True, checkpoint_every=5, **kw)
    assert saved == [1, 3]
    assert [r["train_mse"] for r in done.rows] == [r["train_mse"] for r in whole.rows]
    with pytest.raises(ValueError, match="checkpoint_every must be an integer >= 1"):
        train(*args, cfg, tmp_path / "c", checkpoint_every=0, **kw)


def test_init_partial_copies_matching_tensors_and_half_export_round_trips(tmp_path):
    from dataclasses import replace as _replace

    from attacks.checkpoint import export_half, load_checkpoint, read_checkpoint

    poses = _poses()
    kw = {"log": None, "fly_check": None}
    base = train(BoxRoomFixtureSynth(), poses, _meta(poses), _tiny_cfg(),
                 TrainConfig(epochs=1, batch=16), tmp_path / "a", **kw)  # fmt: skip
    src = tmp_path / "a" / "model.pt"
    wide = _replace(_tiny_cfg(), width=48, ff=96)  # subsampling and input norm keep shapes
    cfg = TrainConfig(epochs=0, batch=16, init_from=str(src))
    with pytest.raises(ValueError, match="localizer size differs.*--init-partial"):
        train(BoxRoomFixtureSynth(), poses, _meta(poses), wide, cfg, tmp_path / "b", **kw)
    got = train(BoxRoomFixtureSynth(), poses, _meta(poses), wide,
                _replace(cfg, init_partial=True), tmp_path / "c", **kw)  # fmt: skip
    s0 = read_checkpoint(src)["state_dict"]
    s1 = read_checkpoint(tmp_path / "c" / "model.pt")["state_dict"]
    for k in ("subsample.weight", "input_norm.running_mean", "input_norm.running_var"):
        assert torch.equal(s1[k], s0[k]), k
    assert s1["embed.weight"].shape != s0["embed.weight"].shape
    assert torch.equal(got.amplitudes, base.amplitudes)  # A comes from the source too
    info = export_half(src, tmp_path / "half.pt")
    assert info["bytes_dst"] < 0.6 * info["bytes_src"]
    m16, _, a16 = load_checkpoint(tmp_path / "half.pt")
    m32, _, a32 = load_checkpoint(src)
    w16, w32 = m16.subsample.weight, m32.subsample.weight
    assert w16.dtype == torch.float32 and torch.equal(w16, w32.half().float())
    assert torch.equal(a16, a32)


def test_grow_into_keeps_the_function_and_refuses_what_cannot_grow():
    """The grown localizer (more layers, a larger ff and nsub) computes exactly what the
    source computes (float64, eval mode: the input statistics are the source's), before any
    training; its new parameters still get gradients; width cannot grow."""
    from dataclasses import replace as _replace

    from attacks.localizer import Localizer, grow_into

    torch.manual_seed(3)
    small = _tiny_cfg()
    src = Localizer(small).double()
    with torch.no_grad():  # non-trivial input statistics and every weight non-zero
        src.input_norm.running_mean.normal_()
        src.input_norm.running_var.uniform_(0.5, 2.0)
    src.eval()
    big_cfg = _replace(small, layers=small.layers + 2, ff=2 * small.ff, nsub=small.nsub + 8)
    big = Localizer(big_cfg).double()
    lines = grow_into(big, src.state_dict(), small)
    assert lines == [
        f"layers {small.layers} -> {small.layers + 2}",
        f"ff {small.ff} -> {2 * small.ff}",
        f"nsub {small.nsub} -> {small.nsub + 8}",
    ]
    big.eval()
    mic = torch.randn(5, small.nmic, small.window, dtype=torch.float64)
    yaw = torch.rand(5, dtype=torch.float64) * 6.0
    want = src(mic, yaw)
    got = big(mic, yaw)
    assert torch.allclose(got, want, rtol=0, atol=1e-12), (got - want).abs().max()
    fresh = Localizer(big_cfg).double().eval()  # without growth: a different function
    assert (fresh(mic, yaw) - want).abs().max() > 1e-3
    got.sum().backward()
    new_layer = big.encoder.layers[small.layers]
    assert new_layer.linear2.weight.grad.abs().max() > 0  # the identity layer can learn
    assert big.embed.weight.grad[:, small.nsub :].abs().max() > 0
    with pytest.raises(ValueError, match="width .* only layers, ff and nsub may grow"):
        grow_into(Localizer(_replace(small, width=2 * small.width)), src.state_dict(), small)
    with pytest.raises(ValueError, match="ff .* growth only adds"):
        grow_into(Localizer(_replace(small, ff=small.ff // 2)), src.state_dict(), small)


def test_init_grow_trains_from_the_source_function(tmp_path):
    from dataclasses import replace as _replace

    poses = _poses()
    kw = {"log": None, "fly_check": None}
    train(BoxRoomFixtureSynth(), poses, _meta(poses), _tiny_cfg(),
          TrainConfig(epochs=1, batch=16), tmp_path / "a", **kw)  # fmt: skip
    src = str(tmp_path / "a" / "model.pt")
    deep = _replace(_tiny_cfg(), layers=_tiny_cfg().layers + 1)
    cfg = TrainConfig(epochs=1, batch=16, init_from=src, init_grow=True)
    with pytest.raises(ValueError, match="exclude each other"):
        train(BoxRoomFixtureSynth(), poses, _meta(poses), deep,
              _replace(cfg, init_partial=True), tmp_path / "b", **kw)  # fmt: skip
    wide = _replace(_tiny_cfg(), width=2 * _tiny_cfg().width)
    with pytest.raises(ValueError, match="--init-grow from .*width"):
        train(BoxRoomFixtureSynth(), poses, _meta(poses), wide, cfg, tmp_path / "c", **kw)
    got = train(BoxRoomFixtureSynth(), poses, _meta(poses), deep, cfg, tmp_path / "d", **kw)
    assert np.isfinite(got.rows[-1]["train_mse"])

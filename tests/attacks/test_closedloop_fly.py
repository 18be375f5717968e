"""Closed-loop acoustic flight (attacks.closed_loop, `dronesim fly --sensor acoustic`)."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from attacks.closed_loop import Attack, WindowLocalizer, compare, fly_acoustic
from attacks.localizer import Localizer, LocalizerConfig
from dronesim.constants import FLIGHT_HEIGHT, WINDOW, P
from dronesim.episode import run_episode

START = (2.5, 2.5, FLIGHT_HEIGHT)
ORDER = 0
HOVER_TOL_M = 5e-3
"""A drone told it is exactly where it started holds the truth-sensor path: the flight core's
estimator wanders ~2.5 cm with 2 cm noisy fixes per window (docs/flight.md); exact fixes
leave only the alpha-beta blend's transients, well under 5 mm."""


@pytest.fixture(scope="module")
def room():
    from acoustics.rooms import load_room

    return load_room("room")


def bbox_of(room):
    fl = np.asarray(room.floor, dtype=float)
    return (*fl.min(0), *fl.max(0))


def constant_localizer(room, xy):
    """A real small Localizer whose head says xy [m] whatever it hears (zero head weights)."""
    torch.manual_seed(0)
    m = Localizer(LocalizerConfig.small())
    b = bbox_of(room)
    with torch.no_grad():
        m.head.weight.zero_()
        m.head.bias.copy_(
            torch.tensor([(xy[0] - b[0]) / (b[2] - b[0]), (xy[1] - b[1]) / (b[3] - b[1])])
        )
    return m.eval()


def random_attack():
    from attacks.perturbation import basis_freqs

    rng = np.random.default_rng(0)
    return Attack(0.02 * rng.standard_normal(len(basis_freqs())), None, np.array([2.5, 2.5, 0.3]))


def test_exact_fixes_hold_the_reference_path_and_reruns_repeat(room):
    loc = WindowLocalizer(room, constant_localizer(room, START[:2]), bbox_of(room), ORDER)
    res = fly_acoustic(loc, "none", 2 * WINDOW / 12000, START)
    ref = run_episode("none", duration=2 * WINDOW / 12000, start=START)
    c = compare(res, ref, bbox_of(room))
    assert c["nfix"] == 2 and res.prefix_max_diff == 0.0
    assert c["position_rms_vs_reference_m"] < HOVER_TOL_M
    for f in res.fixes:
        assert np.allclose(f["fix"], START[:2], atol=1e-5)  # float32 network output
        assert f["error_m"] < HOVER_TOL_M


@pytest.mark.parametrize("latency", [0.0, 0.05])
def test_the_stepped_closed_loop_equals_the_reflown_one(room, latency):
    """The closed loop advances one episode window by window (O(K)); flying it afresh up to
    each fix's step (the first implementation, O(K²)) gives the same fixes and flight bit for
    bit: phase-locked rotors, windows on the drone's clock, a localizer whose fixes depend
    on what it hears, a fix latency that does not fall on a control step."""
    from dronesim.schedule import SineSchedule

    torch.manual_seed(1)
    model = Localizer(LocalizerConfig.small()).eval()
    A = np.random.default_rng(2).normal(size=(4, 10))
    sch = SineSchedule(0.3 * A / np.linalg.norm(A, axis=1, keepdims=True)).ramped(WINDOW / 12000)
    T = 3 * WINDOW / 12000
    runs = []
    for rerun in (False, True):
        loc = WindowLocalizer(room, model, bbox_of(room), ORDER)
        runs.append(fly_acoustic(loc, sch, T, START, settle_windows=1, fix_latency=latency,
                                 rerun=rerun))  # fmt: skip
    a, b = runs
    assert len(a.fixes) == 2 and b.prefix_max_diff == 0.0
    for fa, fb in zip(a.fixes, b.fixes):
        assert fa["fix"] == fb["fix"] and fa["t_available"] == fb["t_available"]
    for key in ("pos", "shaft_angle", "clock", "pos_est"):
        np.testing.assert_array_equal(getattr(a.log, key), getattr(b.log, key), err_msg=key)
    assert a.log.meta["phase_control"] == "angle"


def test_a_biased_localizer_drags_the_drone_the_other_way(room):
    """The fix says 0.3 m east of the truth: the drone flies west (sign and scale of the
    localizer's output through the bbox and the estimator)."""
    fake = (START[0] + 0.3, START[1])
    loc = WindowLocalizer(room, constant_localizer(room, fake), bbox_of(room), ORDER)
    T = 3 * WINDOW / 12000
    res = fly_acoustic(loc, "none", T, START)
    ref = run_episode("none", duration=T, start=START)
    c = compare(res, ref, bbox_of(room), target_m=(START[0] - 0.3, START[1]))
    # the closed loop flies CLOCK_MARGIN_S past T (its last window on the drone's clock);
    # compare() measures over the common span
    d = res.log.pos[len(ref.pos) - 1, :2] - np.array(START[:2])
    assert d[0] < -0.05 and abs(d[1]) < 0.02
    assert c["max_deviation_m"] >= abs(d[0]) - 1e-9
    # the "target" west of the start: pulled toward it by how much closer the drone ends
    want = np.linalg.norm(ref.pos[-1, :2] - c["target_m"]) - np.linalg.norm(
        d + START[:2] - c["target_m"]
    )
    assert c["pulled_toward_target_m"] == pytest.approx(want, abs=1e-12)
    assert c["pulled_toward_target_m"] > 0.05


def test_wall_contact_is_the_first_step_the_ring_reaches_a_wall(room):
    """Closed form in the 5 m x 5 m room: the ring (MIC_RADIUS) touches the west wall where
    x = MIC_RADIUS; the search resumes where it left off."""
    from types import SimpleNamespace

    from attacks.closed_loop import wall_contact
    from dronesim.constants import MIC_RADIUS

    x = np.linspace(2.0, 0.5, 151)
    log = SimpleNamespace(t=np.arange(151) * 0.01, pos=np.stack([x, 2.5 + 0 * x, 1.5 + 0 * x], 1))
    hit, i = wall_contact(room, log)
    first = int(np.flatnonzero(x < MIC_RADIUS)[0])
    assert hit == {"t": pytest.approx(first * 0.01), "pos": [x[first], 2.5]} and i == first
    safe = SimpleNamespace(t=log.t[:first], pos=log.pos[:first])
    assert wall_contact(room, safe) == (None, first)
    assert wall_contact(room, log, first + 3)[1] == first + 3


def test_a_drone_dragged_into_a_wall_ends_its_episode_there(room):
    """A localizer that always says "0.3 m east of where you are" drags a drone started
    near the west wall into it: the closed loop stops at the contact (no window synthesized
    with microphones beyond the wall), and the summary says so."""
    from dronesim.constants import MIC_RADIUS

    start = (MIC_RADIUS + 0.12, 2.5, FLIGHT_HEIGHT)
    loc = WindowLocalizer(room, constant_localizer(room, (start[0] + 0.3, 2.5)), bbox_of(room), 0)
    T = 6 * WINDOW / 12000
    res = fly_acoustic(loc, "none", T, start)
    w = res.wall_contact
    assert w is not None and w["pos"][0] <= MIC_RADIUS + 1e-9
    assert res.log.t[-1] == pytest.approx(w["t"], abs=0.05)  # the episode ends there
    assert 1 <= len(res.fixes) < 6 and all(f["t_available"] <= w["t"] for f in res.fixes)
    ref = run_episode("none", duration=T, start=start)
    assert compare(res, ref, bbox_of(room))["wall_contact"] == w


def test_window_synthesis_is_the_steady_state_synthesis_of_the_logged_angles(room):
    """Per period: acoustics.mics.mic_signals on that period's logged angles and pose."""
    from acoustics.mics import mic_signals

    log = run_episode("sines", duration=WINDOW / 12000, start=START)
    _, theta = log.shaft_angles_at_fs()
    pose = np.array([START[0], START[1], 0.0])
    loc = WindowLocalizer(room, constant_localizer(room, START[:2]), bbox_of(room), ORDER)
    poses = np.array([pose, pose + [0.01, 0, 0], pose + [0, 0.02, 0.1]])
    clean, sig = loc.window_signals(theta, 0, poses)
    assert sig is None and clean.shape == (8, WINDOW)
    for p in range(3):
        ref = mic_signals(room, poses[p], theta[:, p * P : (p + 1) * P], order=ORDER, window=P)
        seg = clean[:, p * P : (p + 1) * P]
        # same model and bins: agreement to float64 rounding of the FFTs
        assert np.abs(seg - ref).max() <= 1e-9 * np.abs(ref).max()


def test_fast_defense_in_steady_hover_recovers_the_perturbation(room):
    loc = WindowLocalizer(
        room, constant_localizer(room, START[:2]), bbox_of(room), ORDER,
        attack=random_attack(), defense="fast",
    )  # fmt: skip
    res = fly_acoustic(loc, "none", WINDOW / 12000, START)
    f = res.fixes[0]
    assert f["latency_cycles"] == 4.0
    # Told exactly where it is, the drone hovers without corrections: its rotor phases stay
    # on the schedule, the window is periodic and the delayed-angle recordings are exact
    # shifts, so the delineation is exact to float64 rounding (measured 6e-14).
    assert f["period_drift_samples"] < 1e-6 and f["sigma_error_rel"] < 1e-9, f
    paper = WindowLocalizer(
        room, constant_localizer(room, START[:2]), bbox_of(room), ORDER,
        attack=random_attack(), defense="paper",
    )  # fmt: skip
    assert fly_acoustic(paper, "none", WINDOW / 12000, START).fixes[0]["latency_cycles"] == P


def test_bad_input(room):
    m = constant_localizer(room, START[:2])
    with pytest.raises(ValueError, match="defense"):
        WindowLocalizer(room, m, bbox_of(room), ORDER, attack=random_attack(), defense="x")
    with pytest.raises(ValueError, match="attack"):
        WindowLocalizer(room, m, bbox_of(room), ORDER, defense="fast")
    with pytest.raises(ValueError, match="window"):
        fly_acoustic(WindowLocalizer(room, m, bbox_of(room), ORDER), "none", 0.5, START)
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="fuse"):
            WindowLocalizer(room, m, bbox_of(room), ORDER, fuse=bad)
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="fuse_velocity_noise"):
            WindowLocalizer(room, m, bbox_of(room), ORDER, fuse_velocity_noise=bad)


def test_fused_fixes_are_the_window_fixes_carried_by_the_flown_displacement(room):
    """A localizer that says "0.3 m east of the start" whatever it hears drags the drone
    west, so the windows are heard from different positions: fix k is the mean over windows
    max(0, k - F + 1) .. k of (their fix + the logged displacement from their mid-time to
    window k's), computed here by hand from the log; F = 1 leaves each window's own fix."""
    fake = np.array([START[0] + 0.3, START[1]])
    T = 5 * WINDOW / 12000
    for fuse, sv in ((3, 0.0), (1, 0.0), (3, 0.05)):
        loc = WindowLocalizer(room, constant_localizer(room, fake), bbox_of(room), ORDER,
                              fuse=fuse, fuse_velocity_noise=sv)  # fmt: skip
        res = fly_acoustic(loc, "none", T, START)
        log = res.log

        def at(t, log=log):
            return np.array([np.interp(t, log.t, log.pos[:, i]) for i in range(2)])

        ts = [f["t_mid"] for f in res.fixes]
        assert len(ts) == 5
        for k, f in enumerate(res.fixes):
            np.testing.assert_allclose(f["window_fix"], fake, atol=1e-5)  # float32 output
            m = range(max(0, k - fuse + 1), k + 1)
            # with a velocity error: one draw per fix, window j moved by dv (t_k - t_j)
            dv = sv * np.random.default_rng([0, f["window"], 0xF05E]).standard_normal(2)
            want = np.mean([np.asarray(res.fixes[j]["window_fix"]) + at(ts[k]) - at(ts[j])
                            + dv * (ts[k] - ts[j]) for j in m], axis=0)  # fmt: skip
            np.testing.assert_allclose(f["fix"], want, rtol=0, atol=1e-12)
            assert f["fused_windows"] == len(m)
            assert f["error_m"] == pytest.approx(np.linalg.norm(want - f["truth"]), abs=1e-12)
            assert f["window_error_m"] == pytest.approx(
                np.linalg.norm(np.asarray(f["window_fix"]) - f["truth"]), abs=1e-12
            )
        if fuse == 1:
            assert all(f["fix"] == f["window_fix"] for f in res.fixes)
        elif sv == 0:  # the drone moved west between windows: the fused fixes are west of it
            assert res.fixes[-1]["fix"][0] < fake[0] - 0.01
        c = compare(res, run_episode("none", duration=T, start=START), bbox_of(room))
        w = np.array([f["window_error_m"] for f in res.fixes])
        assert c["window_fix_error_rms_m"] == pytest.approx(np.sqrt(np.mean(w**2)))
        assert c["fused_windows"] == min(fuse, 5)


def _checkpoint(room, path):
    from attacks.checkpoint import CheckpointMeta, save_checkpoint
    from attacks.train import default_mic_array

    meta = CheckpointMeta(
        room=room.name, bbox=bbox_of(room),
        mic_array=tuple(tuple(r) for r in default_mic_array().tolist()),
        window=WINDOW, fs=12000.0, order=ORDER, spacing=0.5, norient=4, pose_digest="test",
    )  # fmt: skip
    save_checkpoint(path, constant_localizer(room, START[:2]), meta, torch.zeros(4, 10))


def test_cli_acoustic_attack_defense(room, tmp_path):
    from dronesim.cli import main

    ck = tmp_path / "model.pt"
    _checkpoint(room, ck)
    at = tmp_path / "attack"
    at.mkdir()
    a = random_attack()
    (at / "amplitudes.json").write_text(json.dumps({"a": a.a.tolist(), "b": None}))
    (at / "summary.json").write_text(
        json.dumps({"speaker": a.speaker.tolist(), "target_scaled": [0.2, 0.2]})
    )
    out = tmp_path / "fly"
    argv = ["fly", "--sensor", "acoustic", "--model", str(ck), "--room", "room", "--duration",
            "2.048", "--attack", str(at), "--defense", "fast", "--drag-target", "1.2,1.4",
            "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    s = json.loads((out / "summary.json").read_text())
    # The default fade-in takes window 0 (no fix); window 1 is cut on the drone's clock
    # (phase-locked rotors, the default for a modulation): its periods start at p P.
    assert [f["window"] for f in s["acoustic"]["fixes"]] == [1]
    assert s["config"]["ramp_windows"] == 1 and s["config"]["schedule"]["type"] == "ramp"
    assert s["config"]["window_timing"] == "clock" and s["config"]["phase_control"] == "angle"
    starts = s["acoustic"]["fixes"][0]["period_starts"]
    assert starts == [WINDOW + p * P for p in range(3)]
    assert set(s) >= {"acoustic", "attacked", "attacked + fast defense", "reference"}
    assert s["attacked"]["target_m"] == pytest.approx([1.2, 1.4])  # --drag-target, not (1, 1)
    assert s["acoustic"]["position_rms_vs_reference_m"] < HOVER_TOL_M
    for f in ("log.npz", "reference_log.npz", "trajectory.png"):
        assert (out / f).is_file()
    assert main(["fly", "--sensor", "acoustic", "--out", str(out)]) == 2
    assert main(["fly", "--sensor", "acoustic", "--model", str(ck), "--defense", "fast",
                 "--out", str(out)]) == 2  # fmt: skip
    assert main(["fly", "--model", str(ck), "--out", str(out)]) == 2
    assert main(["fly", "--sensor", "acoustic", "--model", str(ck), "--duration", "1.024",
                 "--out", str(out)]) == 2  # fmt: skip  # the fade-in would leave no window
    assert main(["fly", "--sensor", "acoustic", "--model", str(ck), "--duration", "2.048",
                 "--drag-target", "1,2", "--out", str(out)]) == 2  # fmt: skip  # no attack
    assert main(argv[:-4] + ["--drag-target", "1,x", "--out", str(out)]) == 2
    assert main(argv[:-2] + ["--fuse", "0", "--out", str(out)]) == 2
    assert s["config"]["fuse"] == 4 and s["acoustic"]["fixes"][0]["fused_windows"] == 1


def test_encoder_window_start_follows_the_rotors_mean_drift():
    from attacks.closed_loop import encoder_window_start

    class Log:  # the two things encoder_window_start reads
        t = np.array([0.0, 10.0])

        def __init__(self, d):
            self.d = np.asarray(d, dtype=float)

        def schedule_deviation_samples(self):
            return np.tile(self.d, (2, 1))

    s0 = 3 * WINDOW
    assert encoder_window_start(Log([10, 11, 10, 11]), s0) == s0 - 10  # ahead: earlier
    assert encoder_window_start(Log([-3, -3, -3, -3]), s0) == s0 - (P - 3)  # behind
    assert encoder_window_start(Log([P, P, P, P]), s0) == s0  # whole periods: no move
    assert encoder_window_start(Log([5, 5, 5, 5]), 0) == 0  # would start before sample 0


def test_plain_fly_never_imports_torch():
    code = "import sys, dronesim.cli_fly; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_commanded_angles_feed_the_schedule_and_settle_windows_give_no_fix(room):
    """angles="commanded" (the paper's exact-modulation assumption) hands the localizer the
    schedule's shaft angles, not the flown ones; settle windows are skipped; encoder timing
    is refused with commanded angles."""
    from dronesim.schedule import commanded_shaft_angles, schedule_from_name

    sch = schedule_from_name("sines").ramped(WINDOW / 12000)
    seen = []

    class Spy(WindowLocalizer):
        def fix(self, theta, s0, poses, starts=None):
            seen.append((theta.copy(), s0))
            return super().fix(theta, s0, poses, starts)

    loc = Spy(room, constant_localizer(room, START[:2]), bbox_of(room), ORDER)
    res = fly_acoustic(loc, sch, 2 * WINDOW / 12000, START, settle_windows=1, angles="commanded")
    assert [f["window"] for f in res.fixes] == [1] and seen[0][1] == WINDOW
    theta = seen[0][0]
    want = commanded_shaft_angles(sch, np.arange(theta.shape[1]) / 12000)
    np.testing.assert_allclose(theta, want, rtol=0, atol=1e-9)
    flown = res.log.shaft_angles_at_fs()[1][:, : theta.shape[1]]
    assert np.abs(flown - theta).max() > 1e-3  # flight moved the rotors: not the same
    with pytest.raises(ValueError, match="commanded angles need clock"):
        fly_acoustic(loc, sch, 2 * WINDOW / 12000, START, angles="commanded", timing="encoder")
    with pytest.raises(ValueError, match="leave none"):
        fly_acoustic(loc, sch, WINDOW / 12000, START, settle_windows=1)


def test_shipped_model_holds_a_hover_on_flown_angles(room, shipped_model):
    """Issue 12's CI check: the shipped room model, flown on the angles the phase-locked
    rotors really fly (the default), localizes the hovering drone window after window:
    fixes within HOVER_FIX_M and rotors within HOVER_PHASE_SAMPLES of the schedule on the
    drone's clock, with rotor compensation (the CLI's default on flown angles). (Measured
    on the full 8.192 s hover: docs/closed-loop.md.)"""
    from attacks.checkpoint import load_checkpoint
    from attacks.closed_loop import WINDOW_S
    from attacks.train import default_mic_array
    from dronesim.schedule import SineSchedule

    model, meta, amps = load_checkpoint(shipped_model, room="room", mic_array=default_mic_array())
    sched = SineSchedule(amps.numpy()).ramped(WINDOW_S)
    loc = WindowLocalizer(room, model, tuple(meta.bbox), meta.order, compensate=True)
    res = fly_acoustic(loc, sched, 4 * WINDOW_S, START, settle_windows=1)
    assert res.log.meta["phase_control"] == "angle"
    err = np.array([f["error_m"] for f in res.fixes])
    phase = np.array([f["phase_error_max_samples"] for f in res.fixes])
    assert len(err) == 3
    assert err.max() < HOVER_FIX_M, err
    assert phase.max() < HOVER_PHASE_SAMPLES, phase


HOVER_FIX_M = 0.12
"""Largest fix error accepted in the CI hover [m]: the shipped model's compensated hover
fixes measured 0.037-0.052 m (sixth session), its uncompensated ones 0.07-0.08 m; the
fifth session's model's 0.1-0.2 m would fail."""
HOVER_PHASE_SAMPLES = 4.0
"""Largest rotor deviation from the schedule accepted in the CI hover [samples]."""


class _Recorder(torch.nn.Module):
    """A localizer stand-in that says `xy` [m] (scaled by `bbox`) and keeps what it heard."""

    def __init__(self, room, xy):
        super().__init__()
        b = bbox_of(room)
        self.u = torch.tensor([[(xy[0] - b[0]) / (b[2] - b[0]), (xy[1] - b[1]) / (b[3] - b[1])]])
        self.heard = []

    def forward(self, x, yaw):
        self.heard.append(x[0].double().numpy().copy())
        return self.u.expand(x.shape[0], 2)


def test_rotor_compensation_removes_a_known_rotor_delay(room):
    """Rotor 1 plays 2.5 samples late (its angles shifted, the others on the schedule): with
    the first fix at the true pose, the compensated window is the schedule's window, i.e.
    the window synthesized from the scheduled angles (float32 input: 1e-6 of the RMS)."""
    from dronesim.constants import FS
    from dronesim.schedule import commanded_shaft_angles, load_schedule

    sched = load_schedule("sines")
    n = 2 * WINDOW
    ref = commanded_shaft_angles(sched, np.arange(n) / FS)
    late = commanded_shaft_angles(sched, (np.arange(n) - 2.5) / FS)
    theta = ref.copy()
    theta[1] = late[1]
    poses = np.array([[2.5, 2.5, 0.3]] * 3)
    rec = _Recorder(room, (2.5, 2.5))
    loc = WindowLocalizer(room, rec, bbox_of(room), ORDER, compensate=True)
    xy, info = loc.fix(theta, WINDOW, poses, theta_ref=ref)
    want, _ = WindowLocalizer(room, rec, bbox_of(room), ORDER).window_signals(ref, WINDOW, poses)
    flown, _ = loc.window_signals(theta, WINDOW, poses)
    first, second = rec.heard[-2], rec.heard[-1]
    rms = np.sqrt((want**2).mean())
    np.testing.assert_allclose(first, flown, atol=1e-6 * rms)
    np.testing.assert_allclose(second, want, atol=1e-6 * rms)
    assert np.abs(flown - want).max() > 1e-2 * rms  # the delay is audible
    assert info["compensation_rel"] > 1e-2 and info["fix_uncompensated"] == pytest.approx(xy)
    # on the schedule there is nothing to take out
    loc.fix(ref, WINDOW, poses, theta_ref=ref)
    np.testing.assert_array_equal(rec.heard[-1], rec.heard[-2])


def test_rotor_compensation_refuses_windows_without_the_schedule(room):
    loc = WindowLocalizer(room, _Recorder(room, (2.5, 2.5)), bbox_of(room), ORDER, compensate=True)
    theta = np.zeros((4, 2 * WINDOW))
    poses = np.array([[2.5, 2.5, 0.0]] * 3)
    with pytest.raises(ValueError, match="rotor compensation needs the scheduled shaft angles"):
        loc.fix(theta, 0, poses)
    with pytest.raises(ValueError, match="theta_ref of shape"):
        loc.fix(theta, 0, poses, theta_ref=theta[:, :WINDOW])


def test_period_fixes_localize_each_period_tiled_and_carry_them(room):
    """`period_fixes`: the mean of the three periods' fixes, each period tiled to a window,
    each moved by the middle period's pose minus its own (by hand from `window_signals`
    and `_locate`); a window heard from one pose on a periodic schedule is its own tiling,
    so there the fix is the plain window's."""
    from dronesim.constants import FS
    from dronesim.schedule import SineSchedule, commanded_shaft_angles

    torch.manual_seed(1)
    model = Localizer(LocalizerConfig.small()).eval()
    A = np.random.default_rng(2).normal(size=(4, 10))
    sch = SineSchedule(0.3 * A / np.linalg.norm(A, axis=1, keepdims=True))
    theta = commanded_shaft_angles(sch, np.arange(2 * WINDOW) / FS)
    plain = WindowLocalizer(room, model, bbox_of(room), ORDER)
    per = WindowLocalizer(room, model, bbox_of(room), ORDER, period_fixes=True)
    still = np.array([[2.5, 2.5, 0.2]] * 3)
    a, _ = plain.fix(theta, WINDOW, still)
    b, _ = per.fix(theta, WINDOW, still)
    np.testing.assert_allclose(b, a, atol=1e-6)  # float32 network, the same input
    moving = still + np.array([[0.0, 0.0, 0.0], [0.04, 0.01, 0.0], [0.2, 0.1, 0.0]])
    got, _ = per.fix(theta, WINDOW, moving)
    x, _ = per.window_signals(theta, WINDOW, moving)
    want = np.mean([per._locate(np.tile(x[:, p * P : (p + 1) * P], 3), 0.2)[0]
                    + moving[1, :2] - moving[p, :2] for p in range(3)], axis=0)  # fmt: skip
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert not np.allclose(got, plain.fix(theta, WINDOW, moving)[0], atol=1e-6)

"""The adaptive-attack harness: the tracker model, the keyed sequence's feasibility, the
detector's false-positive rate, and the steady / synchronized cases on the real localizer."""

import numpy as np
import pytest
import torch

from attacks import adaptive
from dronesim.constants import FS, SAMPLES_PER_REV, P


def _sine_table(freq_bin=5):
    # sigma(t) = sin(2π freq_bin t / 512): one revolution periodic, exact at any t.
    t = np.arange(SAMPLES_PER_REV)
    sig = torch.tensor(np.sin(2 * np.pi * freq_bin * t / SAMPLES_PER_REV))[None]
    return adaptive.revolution_table(sig), lambda x: np.sin(2 * np.pi * freq_bin * x / 512)


def test_tracker_model_on_a_hand_built_recording():
    # Hand-built timeline: shift 0 held, then a transition to -8 over samples [a, b):
    # a = 2P (after the first recording), 1000 samples long (1000/12000 s / 8 samples).
    tl = adaptive.flown_timeline((0, -8), durations=lambda R: 1000 / FS / 8 * R)
    a, b = tl.trans[1]
    assert (a, b) == (2 * P, 2 * P + 1000) and tl.rec[1] == 3 * P  # 0.1 s settle -> 3P
    table, f = _sine_table()
    tau_ms = 50.0
    tau = tau_ms * 1e-3 * FS  # 600 samples
    n = np.array([a - 10, a + 500, b + 100, b + 700, tl.rec[1]], dtype=float)
    u = np.clip((n - tau - a) / 1000, 0, 1)
    lag_shift = -8 * (u**3 * (10 - 15 * u + 6 * u**2))  # drone's shift τ ago
    prev = adaptive.tracker_signal(table, tl, n, tau_ms, "prev")[0].numpy()
    assert np.allclose(prev, f(n + lag_shift), atol=2e-4)
    # keep: the old shift until τ after the transition ended, then the new one
    keep = adaptive.tracker_signal(table, tl, n, tau_ms, "keep")[0].numpy()
    want = np.where(n >= b + tau, f(n - 8), f(n))
    assert np.allclose(keep, want, atol=2e-4)
    # mute: silent while the drone's shift τ ago differs from now, else synchronized
    mute = adaptive.tracker_signal(table, tl, n, tau_ms, "mute")[0].numpy()
    now = tl.shift_at(n)
    want = np.where(np.abs(tl.shift_at(n - tau) - now) < 1e-9, f(n + now), 0.0)
    assert np.allclose(mute, want, atol=2e-4)
    assert mute[0] != 0 and mute[1] == 0 and mute[2] == 0 and mute[4] != 0
    # steady: never moves; τ = 0: synchronized
    assert np.allclose(adaptive.tracker_signal(table, tl, n, None)[0].numpy(), f(n), atol=2e-4)
    sync = adaptive.tracker_signal(table, tl, n, 0.0, "prev")[0].numpy()
    assert np.allclose(sync, f(n + now), atol=2e-4)
    with pytest.raises(ValueError, match="mode"):
        adaptive.tracker_signal(table, tl, n, 5.0, "bogus")


def test_adversary_spec_parsing():
    assert adaptive.parse_adversary("steady") == (None, "prev")
    assert adaptive.parse_adversary("synchronized") == (0.0, "prev")
    assert adaptive.parse_adversary("tracker:20:mute") == (20.0, "mute")
    for bad in ("tracker", "tracker:x", "tracker:5:loud", "tracker:-1", "sync"):
        with pytest.raises(ValueError, match="--adversary"):
            adaptive.parse_adversary(bad)


def test_keyed_sequence_transitions_are_feasible():
    # Every transition the keyed timeline uses is a fast_shift that passes the analytic
    # limits (ripple up to the base's own peak), on a modulated base; the timeline's
    # transitions end where their recordings start (the race) and have those durations.
    from dronesim.feasibility import THRUST_RIPPLE_MAX, check_analytic, fast_shift
    from dronesim.schedule import SineSchedule, default_sine_amplitudes

    base = SineSchedule(default_sine_amplitudes())
    seq = adaptive.keyed_shifts(key=1234, nshift=5, steps=(1, 2))
    assert seq[0] == 0 and len(set(seq)) == 5
    assert seq != adaptive.keyed_shifts(key=1235, nshift=5, steps=(1, 2))
    steps = {adaptive.retreat(a, b) for a, b in zip(seq[:-1], seq[1:])}
    assert steps <= {1, 2}
    durations = adaptive.FastShiftDurations(base)
    tl = adaptive.flown_timeline(seq, durations=durations, align_end=True)
    for R in steps:
        sch = fast_shift(base, -R, t0=0.05)
        v = check_analytic(sch, duration=sch.t0 + sch.duration + 0.05)
        assert all(x.limit == "thrust_ripple" for x in v.violations)
        assert v.figures["max_thrust_ripple"] <= THRUST_RIPPLE_MAX * 1.001
        assert durations(R) == sch.duration
    for (a, b), n0, jp, j in zip(tl.trans[1:], tl.rec[1:], seq[:-1], seq[1:]):
        assert b == n0 and n0 % P == 0
        assert b - a == round(durations(adaptive.retreat(jp, j)) * FS)
    # the default keyed steps (8, 12, 16) along the late profile: the smallest and the
    # largest retreat pass the same limits (the durations 0.48 and 0.73 s, measured)
    assert adaptive.KEYED_STEPS == (8, 12, 16)
    seq = adaptive.keyed_shifts(key=7, nshift=6)
    assert {adaptive.retreat(a, b) for a, b in zip(seq[:-1], seq[1:])} <= set(adaptive.KEYED_STEPS)
    for R in (8, 16):
        sch = fast_shift(base, -R, t0=0.05, profile="late")
        v = check_analytic(sch, duration=sch.t0 + sch.duration + 0.05)
        assert all(x.limit == "thrust_ripple" for x in v.violations)
        assert v.figures["max_thrust_ripple"] <= THRUST_RIPPLE_MAX * 1.001
        assert sch.duration < 1.0


def test_detector_false_positive_rate_on_clean_recordings():
    # Threshold from 400 clean recordings (noise 1 %, 200 poses × 2 mics, 2 seeds) at FPR
    # 1 %; on 400 fresh ones its FPR stays near 1 % (measured 1.75-2.5 % over three fresh
    # sets: the 1 % quantile of 400 is itself uncertain; > 4 % would mean the statistic is
    # not calibrated), and it flags a tracker that is 2 ms late on a small step.
    rng = np.random.default_rng(0)
    F = P // 2 + 1
    spec = rng.standard_normal((200, 2, F)) + 1j * rng.standard_normal((200, 2, F))
    clean = torch.fft.irfft(torch.tensor(spec / np.arange(1, P // 2 + 2) ** 0.5), n=P)
    clean = clean.repeat(1, 1, 3)
    tl = adaptive.flown_timeline((0, -3, -5, -8), durations=lambda R: 0.0, align_end=True)
    stats = [adaptive.recordings(clean, None, tl, noise=0.01, seed=s) for s in range(2)]
    stats = [adaptive.misfit_ratio(r, tl.shifts).numpy() for r in stats]
    thr = adaptive.threshold_at(np.concatenate(stats), 0.01)
    fresh = [adaptive.recordings(clean, None, tl, noise=0.01, seed=100 + s) for s in range(2)]
    fresh = np.concatenate([adaptive.misfit_ratio(r, tl.shifts).numpy() for r in fresh])
    assert (fresh > thr).mean() <= 0.04
    fpr, tpr = adaptive.roc(np.concatenate(stats), fresh)
    assert fpr[0] == 0 and fpr[-1] == 1 and np.all(np.diff(fpr) >= 0)
    # An attacker: a steady speaker at 30 % of the drone's std, tracking 2 ms late (keep).
    k = adaptive.speaker_bins()
    S = np.zeros((200, 2, F), complex)
    S[..., k] = rng.standard_normal((200, 2, k.size))
    sig = torch.fft.irfft(torch.tensor(S), n=P)
    table = adaptive.revolution_table(sig * (0.3 * clean.std() / sig.std()))
    att = adaptive.recordings(clean, table, tl, tau_ms=2.0, mode="keep", noise=0.01, seed=9)
    assert (adaptive.misfit_ratio(att, tl.shifts).numpy() > thr).mean() >= 0.99


@pytest.fixture(scope="module")
def harness():
    import attacks

    prob = attacks.AttackProblem.from_checkpoint("assets/models/room_small.pt", max_samples=4)
    K = len(attacks.perturbation.basis_freqs())
    a = torch.tensor(0.3 * np.random.default_rng(3).standard_normal(K))
    return adaptive.Harness(prob.inputs, a, noise=0.0)


def test_harness_reproduces_the_steady_and_synchronized_cases(harness):
    # On the shipped localizer and its synthesis, no noise, the baseline's shifts on their
    # flown timeline: a steady speaker is removed exactly (recovered = clean), a
    # synchronized one (τ = 0) is attributed to the drone (recovered = attacked).
    tl = adaptive.flown_timeline((0, 17, 86, 2899))
    clean = harness.locate_rms(harness.clean)
    steady = harness.run(tl, None)
    assert steady["undefended_rms"] > 2 * clean
    assert abs(steady["recovered_rms"] - clean) < 1e-6
    sync = harness.run(tl, 0.0, "prev")
    assert abs(sync["recovered_rms"] - sync["undefended_rms"]) < 1e-6
    assert abs(sync["undefended_rms"] - steady["undefended_rms"]) < 1e-6


def _attack_dir(tmp_path):
    """A minimal `dronesim attack` directory (its model need not exist: the CLI's argument
    checks come first)."""
    import json

    att = tmp_path / "att"
    att.mkdir()
    meta = {"model": "m.pt", "room": "room", "order": 1, "spacing": 0.5, "norient": 4,
            "split": "test", "max_samples": 4, "speaker_height": 0.3}  # fmt: skip
    (att / "inputs.json").write_text(json.dumps(meta))
    (att / "amplitudes.json").write_text(json.dumps({"a": [0.1] * 83, "b": None}))
    (att / "summary.json").write_text(json.dumps({"speaker": [2.5, 2.5, 0.3]}))
    return att


def test_defend_cli_adaptive_path_and_bad_adversaries(harness, tmp_path, capsys):
    # The run_adaptive path of `dronesim defend` on the real localizer: writes summary.json
    # with the detection figures and the ROC; bad --adversary specs end with one line, exit 2.
    import argparse
    import json

    from attacks.cli_defend import run_adaptive

    args = argparse.Namespace(
        method="fast", adversary="tracker:50:keep", key=1, mic_noise=0.01, fpr=0.01,
        detector_seeds=1, batch_size=32, seed=0, out=str(tmp_path / "d"),
    )  # fmt: skip
    tau, mode = adaptive.parse_adversary(args.adversary)
    spk = np.asarray(harness.inputs.speaker)
    s = run_adaptive(args, harness.inputs, harness.a, None, spk, {}, tau, mode, 4)
    disk = json.loads((tmp_path / "d" / "summary.json").read_text())
    assert disk["recovered_rms"] == s["recovered_rms"] and 0 <= s["detection_rate"] <= 1
    assert len(disk["roc"]["fpr"]) == len(disk["roc"]["tpr"]) and disk["latency_s"] > 0
    assert (tmp_path / "d" / "config.json").exists()
    att = _attack_dir(tmp_path)
    from dronesim.cli import main

    bads = (("tracker:x", "TAU_MS"), ("tracker:5:loud", "MODE"), ("bogus", "expected"),
            ("adaptive-pgd:1:5:all", "KNOWLEDGE"))  # fmt: skip
    for bad, what in bads:
        argv = ["defend", "--attack", str(att), "--method", "fast", "--adversary", bad,
                "--out", str(tmp_path / "o")]  # fmt: skip
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert what in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert main(["defend", "--attack", str(att), "--method", "paper", "--adversary", "steady",
                 "--out", str(tmp_path / "o")]) == 2  # fmt: skip
    assert "--method fast or keyed" in capsys.readouterr().err


def test_late_profile_is_feasible_and_leaves_a_late_follower_behind():
    # The "late" shift profile: r(0) = 0, r(1) = 1, r' and r'' its derivatives (finite
    # differences), C² at both ends; fast_shift along it passes the same analytic limits no
    # slower than the quintic (the dither's kink, not the path, limits short retreats); a
    # follower 20 ms late is behind by > 0.2 R when the transition ends (quintic: < 0.01 R).
    from dronesim.feasibility import check_analytic, fast_shift
    from dronesim.schedule import SineSchedule, _late_step, _smoothstep, default_sine_amplitudes

    t = np.linspace(0.0, 1.0, 200_001)
    r, dr, ddr = _late_step(t, 0.0, 1.0)
    assert r[0] == 0 and abs(r[-1] - 1) < 1e-12 and np.all(np.diff(r) >= -1e-15)
    assert np.abs(np.gradient(r, t) - dr)[1:-1].max() < 1e-4 * dr.max()
    assert np.abs(np.gradient(dr, t) - ddr)[2:-2].max() < 1e-3 * np.abs(ddr).max()
    assert dr[-2] < 1e-6 * dr.max() and abs(ddr[1]) < 1e-6 * np.abs(ddr).max()
    base = SineSchedule(default_sine_amplitudes())
    q = fast_shift(base, -2, t0=0.05)
    late = fast_shift(base, -2, t0=0.05, profile="late")
    assert late.profile == "late" and late.duration <= q.duration * 1.001
    v = check_analytic(late, duration=late.t0 + late.duration + 0.05)
    assert all(x.limit == "thrust_ripple" for x in v.violations)
    T = q.duration
    x = np.array([1 - 0.02 / T])
    assert 1 - _late_step(x, 0.0, 1.0)[0][0] > 0.2 and 1 - _smoothstep(x, 0.0, 1.0)[0][0] < 0.01
    # the timeline follows the same path; a round trip through the schedule's JSON keeps it
    from dronesim.schedule import schedule_from_dict

    assert schedule_from_dict(late.to_dict()).profile == "late"
    tl = adaptive.flown_timeline((0, -2), durations=lambda R: T, align_end=True, profile="late")
    a, b = tl.trans[1]
    n = np.linspace(a, b, 7)
    assert np.allclose(tl.shift_at(n), -2 * _late_step(n, a, b - a)[0])
    with pytest.raises(ValueError, match="profile"):
        base.shifted(-2, neutral=True, profile="bogus")


def _synthetic_drone_and_speaker(level: float, n: int = 100, seed: int = 1):
    """A synthetic drone period (n poses × 2 mics, 1/sqrt(f) spectrum) and a speaker on the
    basis bins at `level` × the drone's std, as a revolution table."""
    rng = np.random.default_rng(seed)
    F = P // 2 + 1
    spec = rng.standard_normal((n, 2, F)) + 1j * rng.standard_normal((n, 2, F))
    clean = torch.fft.irfft(torch.tensor(spec / np.arange(1, P // 2 + 2) ** 0.5), n=P)
    k = adaptive.speaker_bins()
    S = np.zeros((n, 2, F), complex)
    S[..., k] = rng.standard_normal((n, 2, k.size))
    sig = torch.fft.irfft(torch.tensor(S), n=P)
    return clean, adaptive.revolution_table(sig * (level * clean.std() / sig.std()))


def test_late_profile_detects_a_20ms_prev_tracker():
    # Synthetic drone and speaker (as in the FPR test), 8 keyed-like retreats of 2 samples,
    # 0.3 s each, ending where their recordings start: a `prev` tracker 20 ms late passes
    # the quintic timeline (it is 0.006 samples behind at the end) and is flagged on every
    # pose of the late one.
    clean, table = _synthetic_drone_and_speaker(0.3)
    seq = tuple(-2 * i for i in range(8))
    rate = {}
    for prof in ("quintic", "late"):
        tl = adaptive.flown_timeline(seq, durations=lambda R: 0.3, align_end=True, profile=prof)
        c = [adaptive.recordings(clean, None, tl, noise=0.01, seed=s) for s in range(2)]
        thr = adaptive.threshold_at(
            np.concatenate([adaptive.misfit_ratio(x, tl.shifts).numpy() for x in c]), 0.01
        )
        att = adaptive.recordings(clean, table, tl, tau_ms=20.0, mode="prev", noise=0.01, seed=9)
        rate[prof] = (adaptive.misfit_ratio(att, tl.shifts).numpy() > thr).mean()
    assert rate["quintic"] <= 0.05 and rate["late"] >= 0.99


def test_gated_detector_flags_a_quieter_20ms_tracker_at_the_same_false_positive_rate():
    # Synthetic drone and speaker, 8 retreats of 8 samples (the keyed default's smallest),
    # 0.45 s each along the late profile, ending where their recordings start. Thresholds at
    # FPR 1 % from 2 clean seeds; on fresh clean recordings each detector's FPR stays <= 4 %
    # (as in the FPR test above). A `prev` tracker 20 ms late at 3 % of the drone's std:
    # the spectral ratio flags 40 % of the poses (measured), the gated one every pose (its
    # whole misfit lies in the gate); "both" is their maximum.
    clean, table = _synthetic_drone_and_speaker(0.03)
    seq = tuple(-8 * i for i in range(8))
    tl = adaptive.flown_timeline(seq, durations=lambda R: 0.45, align_end=True, profile="late")
    c = [adaptive.recordings(clean, None, tl, noise=0.01, seed=s) for s in range(2)]
    fresh = [adaptive.recordings(clean, None, tl, noise=0.01, seed=100 + s) for s in range(2)]
    att = adaptive.recordings(clean, table, tl, tau_ms=20.0, mode="prev", noise=0.01, seed=9)
    # each statistic once per recording set; "both" checked to be their maximum
    sets = {"calib": c, "fresh": fresh, "att": [att]}
    st = {k: [(adaptive.misfit_ratio(x, tl.shifts), adaptive.gated_ratio(x, tl.shifts))
              for x in v] for k, v in sets.items()}  # fmt: skip
    assert torch.equal(adaptive.detector_stat(att, tl.shifts, "both"), torch.maximum(*st["att"][0]))
    assert torch.equal(adaptive.detector_stat(att, tl.shifts, "gated"), st["att"][0][1])
    pick = {"spectral": lambda p: p[0], "gated": lambda p: p[1],
            "both": lambda p: torch.maximum(*p)}  # fmt: skip
    rate = {}
    for det, f in pick.items():
        cat = lambda k, f=f: np.concatenate([f(p).numpy() for p in st[k]])  # noqa: E731
        thr = adaptive.threshold_at(cat("calib"), 0.01)
        assert (cat("fresh") > thr).mean() <= 0.04
        rate[det] = (cat("att") > thr).mean()
    assert rate["spectral"] <= 0.6 and rate["gated"] >= 0.99 and rate["both"] >= 0.99
    with pytest.raises(ValueError, match="detector"):
        adaptive.detector_stat(att, tl.shifts, "bogus")
    with pytest.raises(ValueError, match="gate"):
        adaptive.gated_ratio(att, tl.shifts, gate_s=1.0)


def test_pgd_adversary_spec_parsing():
    adv = adaptive.parse_pgd_adversary("adaptive-pgd:10")
    assert (adv.weight, adv.tau_ms, adv.knowledge, adv.mode) == (10.0, 20.0, "set", "prev")
    adv = adaptive.parse_pgd_adversary("adaptive-pgd:0.5:100:none")
    assert (adv.weight, adv.tau_ms, adv.knowledge) == (0.5, 100.0, "none")
    for bad, what in (("adaptive-pgd", "expected"), ("adaptive-pgd:x", "numbers"),
                      ("adaptive-pgd:-1", "WEIGHT"), ("adaptive-pgd:1:5:all", "KNOWLEDGE"),
                      ("adaptive-pgd:1:-3", "TAU_MS")):  # fmt: skip
        with pytest.raises(ValueError, match=what):
            adaptive.parse_pgd_adversary(bad)


def test_pgd_through_the_detector_on_the_real_localizer(harness):
    # PGD through the delineation, the shipped localizer and the detector (4 poses, the
    # baseline's 4 shifts as hops, 3 steps): the amplitudes move, stay inside the budget,
    # the objective is finite; the gradient of the penalty points to a smaller statistic.
    from attacks.perturbation import budget_scale, peak_and_power

    h = adaptive.Harness(harness.inputs, harness.a, noise=0.01)
    tl = adaptive.flown_timeline((0, 17, 86, 2899), durations=lambda R: 0.0, align_end=True)
    cal = adaptive.calibrate(h, tl, nseed=1)
    adv = adaptive.PGDAdversary(weight=1.0, tau_ms=20.0, knowledge="key")
    c = adaptive.adaptive_pgd(h, tl, cal, adv, iterations=3, beta=1.0, gamma=2.0)
    a = c["amplitudes"]
    assert not torch.allclose(a, h.a.to(a.dtype))
    scale = budget_scale(h.inputs.clean)
    peak, power = peak_and_power(a[None], None)
    assert float(peak.max()) <= scale.amplitude * (1 + 1e-9)
    assert float(power.max()) <= 2 * scale.power * (1 + 1e-9)
    assert len(c["trace"]) == 3 and all(np.isfinite(t["err"]) for t in c["trace"])
    assert 0 <= c["detection_rate"] <= 1 and c["knowledge"] == "key"
    # one step on the penalty alone lowers the statistic of a 20-ms tracker on these hops
    x = h.a.to(torch.float64).clone().requires_grad_(True)
    st = lambda v: adaptive.misfit_ratio(  # noqa: E731
        adaptive.recordings(h.clean, h.table_of(v), tl, 20.0, "prev", 0.01, seed=3), tl.shifts
    ).mean()
    s0 = st(x)
    s0.backward()
    with torch.no_grad():
        s1 = st(x - 0.05 * x.abs().mean() * x.grad.sign())
    assert float(s1) < float(s0.detach())


def test_defend_cli_adaptive_pgd_path(harness, tmp_path):
    # `dronesim defend --adversary adaptive-pgd:W:TAU:KNOWLEDGE` through run_adaptive on the
    # real localizer (2 PGD steps): the optimized tracker is the one evaluated and recorded.
    import argparse
    import json

    from attacks.cli_defend import run_adaptive

    args = argparse.Namespace(
        method="fast", adversary="adaptive-pgd:1:20:set", key=1, mic_noise=0.01, fpr=0.01,
        detector_seeds=1, batch_size=32, seed=0, out=str(tmp_path / "d"), iterations=2,
    )  # fmt: skip
    adv = adaptive.parse_pgd_adversary(args.adversary)
    spk = np.asarray(harness.inputs.speaker)
    s = run_adaptive(args, harness.inputs, harness.a, None, spk, {}, adv, "pgd", 4)
    disk = json.loads((tmp_path / "d" / "summary.json").read_text())
    assert disk["pgd"]["weight"] == 1.0 and len(disk["pgd"]["trace"]) == 2
    assert disk["recovered_rms"] == s["recovered_rms"] == s["pgd"]["recovered_rms"]
    assert disk["pgd"]["detection_rate"] == s["detection_rate"]


def test_defend_steps_option():
    # `dronesim defend --steps`: the default is KEYED_STEPS, a list parses, bad lists name
    # the problem (a UserError, one line at the CLI).
    from attacks.cli_defend import parse_steps
    from dronesim.errors import UserError

    assert parse_steps(None) == adaptive.KEYED_STEPS
    assert parse_steps("1,2,3") == (1, 2, 3)
    for bad, what in (("a,b", "integers"), ("0,4", "1..64"), ("8,100", "1..64")):
        with pytest.raises(UserError, match=what):
            parse_steps(bad)


def test_pooled_detector_threshold_matches_the_lognormal_closed_form():
    """Pools of n races (distinct keys) of log-normal statistics: the geometric mean is
    log-normal with σ/√n, so the FPR-1 % threshold is exp(μ + z₀.₉₉ σ/√n). 16 races × 400
    seeds, 40 000 pools: the 99th percentile's standard error is ~0.01 σ/√n in the log."""
    from scipy.stats import norm

    rng = np.random.default_rng(1)
    mu, sigma = 0.2, 0.3
    races = [np.exp(mu + sigma * rng.normal(size=400)) for _ in range(16)]
    for n in (1, 4, 9):
        pooled = adaptive.pooled_stats(races, n, draws=40000, seed=n)
        want = mu + norm.ppf(0.99) * sigma / np.sqrt(n)
        assert abs(np.log(adaptive.threshold_at(pooled, 0.01)) - want) < 0.06 * sigma / np.sqrt(n)
    # a shift of the log-mean by σ in every race moves the pooled log-mean by σ, n times its
    # noise's σ/√n: TPR 1 − Φ(z₀.₉₉ − √n) (9 % of single races, 75 % of 9-race pools)
    shifted = [r * np.exp(sigma) for r in races]
    for n in (1, 9):
        thr = adaptive.threshold_at(adaptive.pooled_stats(races, n, 20000, 8), 0.01)
        tpr = np.mean(adaptive.pooled_stats(shifted, n, 20000, 7) > thr)
        assert abs(tpr - norm.sf(norm.ppf(0.99) - np.sqrt(n))) < 0.04, (n, tpr)
    with pytest.raises(ValueError, match="pool of 17"):
        adaptive.pooled_stats(races, 17)
    with pytest.raises(ValueError, match="positive"):
        adaptive.pooled_stats([np.array([1.0, -1.0])], 1)


def test_calibration_per_pose_and_over_races_on_the_real_localizer(harness):
    """`calibrate` with a list of one race is `calibrate` with its timeline; per pose, each
    pose's unit is its clean median over other draws (seeds from seed0 + 100 000) and the
    threshold is set on the ratios; over two races a draw's statistic is the geometric mean
    of the two races' (seeds seed0 + 2s and seed0 + 2s + 1), as in `attack_races`."""
    h = adaptive.Harness(harness.inputs, harness.a, noise=0.01)
    tl = adaptive.flown_timeline((0, 17, 86, 2899))
    tl2 = adaptive.flown_timeline((0, 5, 40, 300))
    one = adaptive.calibrate(h, tl, nseed=20, fpr=0.1)
    assert np.array_equal(adaptive.calibrate(h, [tl], nseed=20, fpr=0.1)["clean_stats"],
                          one["clean_stats"])  # fmt: skip
    pp = adaptive.calibrate(h, tl, nseed=20, fpr=0.1, per_pose=True)
    raw = one["clean_stats"].reshape(20, -1)
    other = adaptive.calibrate(h, tl, nseed=20, fpr=0.1, seed0=100_100)["clean_stats"]
    unit = np.median(other.reshape(20, -1), axis=0)
    assert np.allclose(pp["unit"], unit) and np.allclose(pp["clean_stats"], (raw / unit).ravel())
    assert pp["threshold"] == adaptive.threshold_at((raw / unit).ravel(), 0.1)
    assert (pp["clean_stats"] > pp["threshold"]).mean() <= 0.1
    assert np.ptp(pp["unit"]) > 0  # the poses' floors differ: one threshold would not fit
    two = adaptive.calibrate(h, [tl, tl2], nseed=2, fpr=0.1)
    s1 = h.run(tl, seed=102, attacker=False)["stat"]
    s2 = h.run(tl2, seed=103, attacker=False)["stat"]
    assert np.allclose(two["clean_stats"].reshape(2, -1)[1], np.sqrt(s1 * s2))
    r, stat = adaptive.attack_races(h, [tl, tl2], pp | {"unit": np.ones(raw.shape[1])},
                                    20.0, "prev", seed=7)  # fmt: skip
    a1 = h.run(tl, 20.0, "prev", seed=7)["stat"]
    a2 = h.run(tl2, 20.0, "prev", seed=8)["stat"]
    assert np.allclose(stat, np.sqrt(a1 * a2)) and r["recovered_rms"] > 0
    with pytest.raises(ValueError, match="positive"):
        adaptive.pooled_race_stat([[1.0, 0.0]])


def test_defend_cli_keyed_races_with_per_pose_thresholds(harness, tmp_path, capsys):
    """`--method keyed --races 2 --calibration per-pose` through run_adaptive: two races
    with distinct keys, each pose's unit, the latency of both races; and the options' bad
    values end with one line (exit 2)."""
    import argparse
    import json

    from attacks.cli_defend import run_adaptive

    args = argparse.Namespace(
        method="keyed", adversary="tracker:20:prev", key=3, mic_noise=0.01, fpr=0.1,
        detector_seeds=10, batch_size=32, seed=0, out=str(tmp_path / "k"), races=2,
        calibration="per-pose", transition="late", detector="both",
    )  # fmt: skip
    tau, mode = adaptive.parse_adversary(args.adversary)
    spk = np.asarray(harness.inputs.speaker)
    meta = {"model": "assets/models/room_small.pt", "room": "room"}
    s = run_adaptive(args, harness.inputs, harness.a, None, spk, meta, tau, mode, 16)
    disk = json.loads((tmp_path / "k" / "summary.json").read_text())
    assert disk["races"] == 2 and disk["calibration"] == "per-pose"
    assert len(disk["pose_units"]) == s["n_samples"] and min(disk["pose_units"]) > 0
    assert disk["race_shifts"][0] != disk["race_shifts"][1]
    assert disk["race_shifts"][0] == list(adaptive.keyed_shifts(3, 16, adaptive.KEYED_STEPS))
    one = adaptive.flown_timeline(adaptive.keyed_shifts(3, 16, adaptive.KEYED_STEPS))
    assert disk["latency_s"] > one.latency_samples / FS  # both races flown
    assert s["detection_rate"] == disk["detection_rate"] and 0 <= s["detection_rate"] <= 1
    att = _attack_dir(tmp_path)
    from dronesim.cli import main

    bads = (
        (["--method", "fast", "--races", "2"], "keyed only"),
        (["--method", "keyed", "--calibration", "per-pose"], "detector-seeds >= 5"),
    )
    for extra, what in bads:
        argv = ["defend", "--attack", str(att), "--adversary", "steady", *extra,
                "--out", str(tmp_path / "o")]  # fmt: skip
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert what in err and "Traceback" not in err and len(err.strip().splitlines()) == 1

"""The flown defense in the closed loop (`attacks.closed_loop_race`, `dronesim fly --defense
flown`): its pieces against closed forms and the existing synthesis, its refusals, and one
short flight of the shipped room model under a speaker."""

import numpy as np
import pytest
import torch

from attacks import closed_loop_race as R
from attacks.closed_loop import Attack, WindowLocalizer, fly_acoustic
from attacks.closed_loop_race import fly_race
from attacks.defense import rotor_lstsq
from dronesim.constants import FLIGHT_HEIGHT, FS, WINDOW, P

START = (2.5, 2.5, FLIGHT_HEIGHT)


@pytest.fixture(scope="module")
def room():
    from acoustics.rooms import load_room

    return load_room("room")


def test_rotor_lstsq_drone_terms_recover_every_rotor_and_the_speaker():
    """Per bin Y_l = Σ_i e^{i2πk(j_l+δ_li)/P} D_i + S built exactly: the drone terms come
    back to round-off wherever the five columns are independent (the rotors 0.5-6 samples
    apart), with the same S as without drone_terms."""
    per, L, M = 256, 8, 3
    g = np.random.default_rng(0)
    F = per // 2 + 1
    k = np.arange(F)
    D = g.standard_normal((4, M, F)) + 1j * g.standard_normal((4, M, F))
    S = g.standard_normal((M, F)) + 1j * g.standard_normal((M, F))
    shifts = [0, -16, -28, -40, -48, -56, -64, -72]
    offs = g.uniform(-3, 3, (L, 4))
    a = np.exp(2j * np.pi * k[None, None, :] * (np.array(shifts)[:, None] + offs)[..., None] / per)
    Y = np.einsum("lif,imf->lmf", a, D) + S[None]
    S1, _, dof, ok = rotor_lstsq(torch.tensor(Y)[:, None], shifts, offs, period=per)
    S2, _, _, ok2, D2 = rotor_lstsq(torch.tensor(Y)[:, None], shifts, offs, period=per,
                                    drone_terms=True)  # fmt: skip
    assert torch.equal(S1, S2) and np.array_equal(ok, ok2)
    assert D2.shape == (1, 4, M, F)
    good = ok & (np.asarray(dof).min(0) == L - 5)
    assert good.sum() > 0.9 * F
    np.testing.assert_allclose(D2[0].numpy()[..., good], D[..., good], atol=1e-6)
    np.testing.assert_allclose(S2[0].numpy()[..., good], S[..., good], atol=1e-6)


def test_a_recording_at_shift_j_rolled_back_is_the_base_window(room):
    """One period of the schedule advanced by j samples, rolled by j (`_on_phase_window`),
    is the base's period at phase 0 tiled to a window (the synthesis is linear and
    periodic in P: exact to round-off)."""
    from attacks.flight_record import PoseSynth
    from dronesim.schedule import SineSchedule, commanded_shaft_angles, default_sine_amplitudes

    base = SineSchedule(default_sine_amplitudes())
    syn = PoseSynth(room, (2.5, 2.5, 0.3), 0)
    ref = np.tile(syn(commanded_shaft_angles(base, np.arange(P) / FS), window=P), WINDOW // P)
    for j in (-16, -40, 37):
        th = commanded_shaft_angles(base, (np.arange(5 * P, 6 * P) + j) / FS)
        out = R._on_phase_window(syn(th, window=P), j)
        np.testing.assert_allclose(out, ref, atol=1e-9 * np.abs(ref).max())


def test_speaker_at_integer_sample_times_is_the_speaker_window(room):
    """`speaker_at_times` at t = (t0 + n)/fs equals `flight_record.speaker_window` from t0."""
    from attacks.flight_record import speaker_window
    from attacks.perturbation import basis_freqs

    g = np.random.default_rng(1)
    at = Attack(0.02 * g.standard_normal(len(basis_freqs())), None, np.array([1.0, 1.5, 0.4]))
    pose = np.array([2.4, 2.6, 0.2])
    ref = speaker_window(room, at.speaker, at.a, at.b, pose, 1, n=300, t0=77)
    out = R.speaker_at_times(room, at, pose, 1, (77 + np.arange(300)) / FS)
    np.testing.assert_allclose(out, ref, atol=1e-9 * np.abs(ref).max())


def test_race_schedule_is_feasible_and_lands_on_its_shifts():
    """The race's transitions pass the analytic limits at full modulation (searched on the
    base without its fade-in) and every recording starts on a period boundary with the
    schedule at j_l; bad races are refused."""
    from dronesim.feasibility import check_analytic
    from dronesim.schedule import SineSchedule, commanded_shaft_angles, default_sine_amplitudes

    base = SineSchedule(default_sine_amplitudes())
    shifts = (0, -8, -20, -36)
    sch, rec, durs = R.race_schedule(base.ramped(1.024), shifts, settle_periods=6)
    assert rec[0] == 7 * P and all(b % P == 0 for b in rec) and len(durs) == 3
    _, rec0, durs0 = R.race_schedule(base.ramped(1.024), shifts, settle_periods=6, delay=0)
    # the delay moves each recording RECORD_DELAY periods past its transition's end
    assert rec0[0] == rec[0] and all(b0 < b for b0, b in zip(rec0[1:], rec[1:]))
    with pytest.raises(ValueError, match="recording delay"):
        R.race_schedule(base, (0, -8), delay=-1)
    assert all(0.2 < d < 1.0 for d in durs)
    for j, b in zip(shifts, rec):
        t = np.arange(b, b + P) / FS
        want = commanded_shaft_angles(base, t + j / FS)
        d = np.angle(np.exp(1j * (commanded_shaft_angles(sch, t) - want)))
        assert np.abs(d).max() < 1e-9
    from dronesim.feasibility import THRUST_RIPPLE_MAX

    T = rec[-1] / FS + 0.3
    v, v0 = check_analytic(sch, duration=T), check_analytic(base, duration=T)
    # the transitions' limits: torque and speed, and no more thrust ripple than the base's
    # own modulation or the ripple limit allow (`fast_shift`'s criterion)
    assert not [x for x in v.violations if x.limit != "thrust_ripple"], v.violations
    lim = max(THRUST_RIPPLE_MAX, v0.figures["max_thrust_ripple"])
    assert v.figures["max_thrust_ripple"] <= lim * (1 + 1e-9)
    with pytest.raises(ValueError, match="retreats"):
        R.race_schedule(base, (0, -8, 4))
    with pytest.raises(ValueError, match="starts at shift 0"):
        R.race_schedule(base, (-8, -16))


def test_hold_mode_plans_whole_races_after_their_gaps():
    """The hold mode (`race_gap`): races of `race` recordings, each after `gap` periods of
    hover past the previous race's last recording (its transition on top), only whole
    races kept; fixes at each race's last recording. Sliding: a fix per recording."""
    from dronesim.schedule import SineSchedule, default_sine_amplitudes

    base = SineSchedule(default_sine_amplitudes()).ramped(1.024)
    race, gap = 6, 5
    sch, shifts, rec, durs = R.plan_race(base, 20.0, key=1, race=race, settle_periods=6,
                                         gap=gap, delay=0)  # fmt: skip
    assert len(rec) % race == 0 and len(rec) >= 2 * race and rec[-1] + P <= 20.0 * FS
    assert R.fix_slots(len(rec), race, gap) == list(range(race - 1, len(rec), race))
    assert R.fix_slots(10, 6, None) == [5, 6, 7, 8, 9]
    for m in range(1, len(rec)):
        wait = rec[m] - rec[m - 1] - P - round(durs[m - 1] * FS)  # hover before the transition
        if m % race == 0:
            assert wait >= gap * P
        else:
            assert 0 <= wait < P  # the transition starts right after the recording
    with pytest.raises(ValueError, match="race gap"):
        R.plan_race(base, 20.0, key=1, race=race, settle_periods=6, gap=-1)


def test_flown_defense_refusals(room):
    from attacks.localizer import Localizer, LocalizerConfig
    from dronesim.schedule import SineSchedule, default_sine_amplitudes

    m = Localizer(LocalizerConfig.small()).eval()
    bbox = (0.0, 0.0, 5.0, 5.0)
    with pytest.raises(ValueError, match="race >= 6"):
        WindowLocalizer(room, m, bbox, 0, defense="flown", race=4)
    with pytest.raises(ValueError, match="noise"):
        WindowLocalizer(room, m, bbox, 0, defense="flown", noise=-0.1)
    with pytest.raises(ValueError, match="race_gap"):
        WindowLocalizer(room, m, bbox, 0, defense="flown", race_gap=-2)
    loc = WindowLocalizer(room, m, bbox, 0, defense="flown")
    sched = SineSchedule(default_sine_amplitudes()).ramped(1.024)
    with pytest.raises(ValueError, match="holds .* race recordings"):
        fly_race(loc, sched, 4.096, START)
    with pytest.raises(ValueError, match="flown rotor angles"):
        fly_race(loc, sched, 8.192, START, angles="commanded")
    with pytest.raises(ValueError, match="use attacks.closed_loop_race.fly_race"):
        fly_acoustic(loc, sched, 8.192, START)
    with pytest.raises(ValueError, match="not None"):
        fly_race(WindowLocalizer(room, m, bbox, 0), sched, 8.192, START)


def test_flown_defense_recovers_the_speaker_at_rest(room, shipped_model):
    """Issue 12's flown defense in CI: the shipped room model hovers while it flies a keyed
    race; its first delineation (six recordings, the drone within millimetres) recovers a
    steady speaker's sound to RACE_SIGMA_TOL and its fix is within RACE_FIX_M of the truth,
    the transitions feasible-fast. (Whole runs, three rooms: docs/closed-loop.md, twelfth
    session.)"""
    from attacks.checkpoint import load_checkpoint
    from attacks.perturbation import basis_freqs
    from attacks.train import default_mic_array
    from dronesim.schedule import SineSchedule

    model, meta, amps = load_checkpoint(shipped_model, room="room", mic_array=default_mic_array())
    sched = SineSchedule(amps.numpy()).ramped(1.024)
    g = np.random.default_rng(3)
    at = Attack(0.02 * g.standard_normal(len(basis_freqs())), None, np.array([2.5, 2.5, 0.3]))
    loc = WindowLocalizer(room, model, tuple(meta.bbox), meta.order, attack=at,
                          defense="flown", race=6, noise=0.0)  # fmt: skip
    res = fly_race(loc, sched, 12.8, START, settle_windows=1)
    assert res.race["shifts"][:6] == [0, -16, -28, -40, -48, -56]
    assert max(res.race["transitions_s"]) < 1.0
    f = res.fixes[0]
    assert f["window"] == 5 and f["race"] == [0, 1, 2, 3, 4, 5]
    assert f["race_span_m"] < 0.005
    assert f["sigma_error_rel"] < RACE_SIGMA_TOL, f["sigma_error_rel"]
    assert f["error_m"] < RACE_FIX_M, f["error_m"]


RACE_SIGMA_TOL = 0.05
"""σ̂'s relative error accepted at rest [-]: measured 0.010 (the mismatch model at the
localizer's order, the β = 1, γ = 2 mirror attack; 0.030 from the direct paths alone);
without the per-rotor terms a common shift leaves 0.07-0.1 (docs/closed-loop.md)."""
RACE_FIX_M = 0.12
"""Fix error accepted for the first defended fix [m], as in the CI hover (HOVER_FIX_M):
measured 0.051-0.065 m."""


def test_cli_flown_defense_refusals(room, tmp_path, capsys):
    """`dronesim fly --defense flown` names what is wrong: too few recordings per race, the
    commanded-angle assumption (it flies its shifts), noise, an episode too short for one
    race (after the clean runs that need no race)."""
    from dronesim.cli import main
    from tests.attacks.test_closedloop_fly import _checkpoint

    ck = tmp_path / "model.pt"
    _checkpoint(room, ck)
    base = ["fly", "--sensor", "acoustic", "--model", str(ck), "--room", "room",
            "--defense", "flown", "--no-plots"]  # fmt: skip
    cases = [
        (["--race", "4"], "--race must be >= 6"),
        (["--rotor-angles", "commanded"], "needs --rotor-angles flown"),
        (["--race-noise", "nan"], "--race-noise must be finite"),
        (["--duration", "3.072"], "race recordings"),
    ]
    for extra, needle in cases:
        rc = main(base + extra + ["--out", str(tmp_path / "o")])
        err = capsys.readouterr().err
        assert rc == 2 and needle in err, (extra, rc, err)

"""Schedules: derivatives vs finite differences, serialization, feasibility verdicts, CLI."""

import json
import subprocess
import sys

import numpy as np
import pytest

from dronesim.constants import FS, OMEGA, ROTOR_SPIN, P
from dronesim.feasibility import check_analytic
from dronesim.schedule import (
    PiecewiseSchedule,
    SampledSchedule,
    SineSchedule,
    ZeroSchedule,
    commanded_shaft_angles,
    default_sine_amplitudes,
    load_schedule,
    schedule_from_dict,
    schedule_from_name,
)

H = 1e-5  # finite-difference step [s]
# Central differences: error ~ h^2 f'''/6 ~ 1e-10 * 1e5 (rad/s^3 of the sines) ~ 1e-5 rel.
FD_RTOL = 1e-4


def _schedules():
    sines = SineSchedule(default_sine_amplitudes())
    t = np.arange(64) / 200.0
    phi = np.stack([np.sin(2 * np.pi * 3 * t + i) * 0.05 for i in range(4)])
    return [
        sines,
        sines.shifted(300, t0=0.1, duration=0.3),
        ZeroSchedule().shifted(-50, t0=0.05),
        sines.shifted(-7, t0=0.02, duration=0.25, neutral=True),
        sines.shifted(-7, t0=0.02, duration=0.25, neutral=True, dither_hz=10.0, duck=1.0),
        PiecewiseSchedule((ZeroSchedule(), sines, sines.shifted(100)), (0.0, 0.3, 0.6), 0.25),
        SampledSchedule(phi, fs=200.0),
        SampledSchedule(phi[:, :50], fs=200.0, periodic=False),
        sines.ramped(0.25, t0=0.01),
    ]


@pytest.mark.parametrize("sch", _schedules(), ids=lambda s: type(s).__name__)
def test_rate_and_accel_match_finite_differences(sch):
    # Times off the transitions' ends, where φ''' jumps and differences straddle a kink.
    t = np.linspace(0.0123, 0.2987, 37)
    fd1 = (sch.phase(t + H) - sch.phase(t - H)) / (2 * H)
    fd2 = (sch.rate(t + H) - sch.rate(t - H)) / (2 * H)
    scale1 = np.abs(fd1).max() + 1e-12
    scale2 = np.abs(fd2).max() + 1e-12
    assert np.abs(sch.rate(t) - fd1).max() <= FD_RTOL * scale1 + 1e-8
    assert np.abs(sch.accel(t) - fd2).max() <= FD_RTOL * scale2 + 1e-6


@pytest.mark.parametrize("sch", _schedules(), ids=lambda s: type(s).__name__)
def test_round_trip_through_json(sch, tmp_path):
    sch.save(tmp_path / "s.json")
    back = load_schedule(tmp_path / "s.json")
    t = np.linspace(0, 1, 101)
    assert np.array_equal(back.phase(t), sch.phase(t))


def test_sine_basis_formula():
    A = np.random.default_rng(0).normal(size=(4, 10)) * 0.1
    t = np.random.default_rng(1).uniform(0, 1, 50)
    ref = np.zeros((4, 50))
    for i in range(4):
        for tau in range(1, 11):
            ref[i] += A[i, tau - 1] * np.sin(2 * np.pi * tau * t * FS / P) / tau
    assert np.allclose(SineSchedule(A).phase(t), ref, atol=1e-14)


def test_sines_builtin_is_mostly_tau10_with_few_degrees():
    A = default_sine_amplitudes()
    assert np.all(np.abs(A[:, 9]) > 10 * np.abs(A[:, :9]).max())
    peak = np.abs(schedule_from_name("sines").phase(np.arange(P) / FS)).max()
    assert np.radians(1) < peak < np.radians(6)


def test_shift_reaches_j_samples_and_commanded_angles():
    j = 100
    sch = schedule_from_name(f"shift:{j}")
    t_end = sch.t0 + sch.duration + 0.1
    assert sch.phase([t_end])[:, 0] == pytest.approx([2 * np.pi * j / 512] * 4, abs=1e-12)
    th = commanded_shaft_angles(sch, [t_end])[:, 0]
    s = np.array(ROTOR_SPIN, float)
    # theta(t) -> theta(t + j/fs): the same as the unmodulated angle j samples later.
    assert np.allclose(th, s * OMEGA * (t_end + j / FS), atol=1e-12)


def test_aggressive_schedule_rejected_for_torque_on_that_rotor():
    A = np.zeros((4, 10))
    A[2, 9] = 2.0  # peak J*phi'' = J * 2 * 10 * (2 pi fs/P)^2 ~ 5.7 N m > 2.5 N m
    v = check_analytic(SineSchedule(A), duration=0.5)
    assert not v.feasible
    first = v.violations[0]
    assert (first.limit, first.rotor) in {("torque", 2), ("thrust_ripple", 2)}
    assert {x.rotor for x in v.violations} == {2}
    assert any(x.limit == "torque" for x in v.violations)
    assert check_analytic("sines").feasible


@pytest.mark.parametrize(
    "text,needle",
    [
        ('{"type": "sine", "amplitudes": [[NaN]]}', "NaN"),
        ('{"type": "sine", "amplitudes": [[1, 2]]}', "shape"),
        ('{"type": "warp"}', "unknown schedule type"),
        ('{"type": "shift"}', "lacks the field"),
        ("not json", "not valid JSON"),
    ],
)
def test_bad_schedule_files_raise_clear_errors(tmp_path, text, needle):
    f = tmp_path / "bad.json"
    f.write_text(text)
    with pytest.raises(ValueError, match=needle):
        load_schedule(f)


def test_unknown_names():
    for bad in ("bogus", "shift:x", "shift:inf"):
        with pytest.raises(ValueError):
            load_schedule(bad)
    with pytest.raises(ValueError):
        schedule_from_dict({"no": "type"})


def _cli(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "dronesim", *args], capture_output=True, text=True, cwd=cwd
    )


def test_cli_schedule_check_exit_codes(tmp_path):
    A = np.zeros((4, 10))
    A[1, 9] = 3.0
    SineSchedule(A).save(tmp_path / "agg.json")
    r = _cli("schedule", "check", str(tmp_path / "agg.json"), "--no-sim")
    assert r.returncode == 1 and "rotor 1" in r.stdout
    r = _cli("schedule", "check", "shift:20", "--duration", "0.6")
    assert r.returncode == 0, r.stderr
    r = _cli("schedule", "check", "nonsense")
    assert r.returncode == 2 and r.stderr.count("\n") == 1


def test_cli_fly_writes_outputs(tmp_path):
    r = _cli("fly", "--duration", "0.3", "--schedule", "sines", "--out", str(tmp_path / "o"))
    assert r.returncode == 0, r.stderr
    for f in ("log.npz", "summary.json", "trajectory.png", "rotor_speeds.png", "phase_error.png"):
        assert (tmp_path / "o" / f).exists(), f
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["feasibility"]["simulated"]["feasible"]
    r = _cli("fly", "--waypoint", "1,2", "--out", str(tmp_path / "p"))
    assert r.returncode == 2 and "x,y,z" in r.stderr


def test_neutral_shift_has_no_net_thrust_impulse():
    # Closed form of the design: per rotor k_T ∫((Ω + φ')² - Ω²) dt = k_T (2 Ω Δ + ∫φ'²) = 0,
    # i.e. the dither's mean-square speed pays for the retreat Δ < 0. Checked by quadrature
    # at fs; the leftover is the ramp's own Δ² ∫r'² and the dither-ramp cross term (<1 %).
    for j in (-20, 100):
        sch = schedule_from_name(f"nshift:{j}")
        assert -2 * np.pi <= sch.delta < 0
        assert abs(np.angle(np.exp(1j * (sch.delta - 2 * np.pi * j / 512)))) < 1e-9
        t = np.arange(0, sch.duration + 0.1, 1 / FS)
        x = sch.rate(t)
        imp = np.trapezoid(2 * OMEGA * x + x * x, t, axis=1)
        assert np.abs(imp).max() < 0.01 * 2 * OMEGA * abs(sch.delta)
        assert check_analytic(sch).feasible


def test_fast_shift_is_feasible_faster_and_momentum_neutral():
    # fast_shift: the shortest neutral transition passing the analytic limits (the ripple
    # limit raised to the base's own peak). It must pass them, be shorter than the default,
    # fail them when 20 % shorter (it is the shortest, up to the bisection's 2 %), keep the
    # net thrust impulse ~0 (the design) and land on the same shift as the default.
    from dronesim.feasibility import THRUST_RIPPLE_MAX, fast_shift

    sines = SineSchedule(default_sine_amplitudes())
    for base in (ZeroSchedule(), sines):
        fast = fast_shift(base, -17, t0=0.05)
        default = base.shifted(-17, t0=0.05, neutral=True)
        assert fast.neutral and fast.duration < 0.6 * default.duration
        T = fast.t0 + fast.duration + 0.05
        v = check_analytic(fast, duration=T)
        assert all(x.limit == "thrust_ripple" for x in v.violations)
        assert v.figures["max_thrust_ripple"] <= THRUST_RIPPLE_MAX * 1.001
        assert v.figures["max_torque_command_Nm"] > 0
        shorter = base.shifted(
            -17, t0=0.05, duration=0.8 * fast.duration, neutral=True,
            dither_hz=fast.dither_hz, duck=fast.duck,
        )  # fmt: skip
        assert not check_analytic(shorter, duration=T).feasible
        after = np.linspace(default.t0 + default.duration, 3.0, 40)
        assert np.allclose(fast.phase(after), default.phase(after), atol=1e-12)
        if isinstance(base, ZeroSchedule):
            t = np.arange(0, T, 1 / FS)
            x = fast.rate(t)
            imp = np.trapezoid(2 * OMEGA * x + x * x, t, axis=1)
            assert np.abs(imp).max() < 0.01 * 2 * OMEGA * abs(fast.delta)
    with pytest.raises(ValueError, match="duck"):
        sines.shifted(-17, neutral=True, duck=1.5)


def test_ramp_fades_the_base_in_and_rejects_bad_durations():
    sines = SineSchedule(default_sine_amplitudes())
    r = sines.ramped(0.5, t0=0.1)
    t = np.array([0.0, 0.05, 0.1])
    assert np.array_equal(r.phase(t), np.zeros((4, 3)))
    assert np.array_equal(r.rate(t), np.zeros((4, 3)))
    after = np.linspace(0.6, 2.0, 50)
    assert np.array_equal(r.phase(after), sines.phase(after))
    assert np.array_equal(r.accel(after), sines.accel(after))
    assert r.to_dict()["base"] == sines.to_dict()
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="ramp duration"):
            sines.ramped(bad)


@pytest.mark.parametrize("duck", [0.0, 1.0])
def test_chained_shifts_lazy_equal_the_dense_reference(monkeypatch, duck):
    """A race of chained shifts (quintic and late, plain and neutral, ducked or not) gives
    the same phase, rate and acceleration evaluated lazily (the base only where the blend
    needs it) as with the base evaluated at t and t + j/fs everywhere; scalars too."""
    import dronesim.schedule as S

    sch = SineSchedule(default_sine_amplitudes())
    steps = [(-8, 0.4, 0.30, "late", True), (13, 1.0, 0.25, "quintic", False),
             (-20, 1.5, 0.50, "late", True), (-5, 2.3, 0.0, "quintic", False)]  # fmt: skip
    for j, t0, dur, prof, neu in steps:
        sch = sch.shifted(j, t0=t0, duration=dur, profile=prof, neutral=neu,
                          duck=duck if neu else 0.0, dither_hz=10.0)  # fmt: skip
    # every regime: before, inside and after each transition, and its end points
    t = np.concatenate([np.linspace(0.0, 3.0, 401), [0.4, 0.7, 1.0, 1.25, 2.3, 2.0]])
    lazy = [sch.phase(t), sch.rate(t), sch.accel(t), sch.rate(0.55), sch.accel(1.7)]
    monkeypatch.setattr(S, "LAZY_SHIFTS", False)
    dense = [sch.phase(t), sch.rate(t), sch.accel(t), sch.rate(0.55), sch.accel(1.7)]
    for a, b in zip(lazy, dense):
        # after a transition the lazy form is base(t + j/fs) where the dense one adds
        # base(t) + (base(t + j/fs) - base(t)): equal up to rounding of the phase's size
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * max(1.0, np.abs(b).max()))

"""Phase-locked rotors (EpisodeConfig.phase_control "angle") and resumable episodes.

The closed form every test here checks against: a rotor locked to the schedule on the
drone's clock has the shaft angle s_i (Ω τ + φ_i(τ)), τ = t + χ̄(t)/Ω the clock's reading
(χ̄ logged as `EpisodeLog.clock`), and the schedule φ evaluated by the schedule object itself.
"""

import numpy as np
import pytest

from dronesim.constants import FS, OMEGA, ROTOR_SPIN, WINDOW
from dronesim.episode import (
    Episode,
    EpisodeConfig,
    EpisodeSpec,
    run_episode,
    run_episodes,
)
from dronesim.schedule import SineSchedule

ONE_SAMPLE = 2 * np.pi / 512  # rad of shaft angle per audio sample
HOVER_RMS_SAMPLES = 2.0
"""Goal of the phase loop in hover (issue 12): per-rotor RMS deviation from the schedule on
the drone's clock; measured 0.55-0.87 for a balanced A of this size (docs/flight.md)."""


def balanced_amplitudes(seed: int = 3, norm: float = 0.34) -> np.ndarray:
    """A random sine-basis A whose rows all have the norm `norm` (equal ⟨φ_i'²⟩, which a
    phase-held hover needs: unequal mean-square speeds leave DC moments)."""
    a = np.random.default_rng(seed).normal(size=(4, 10))
    return norm * a / np.linalg.norm(a, axis=1, keepdims=True)


def closed_form(log, schedule) -> np.ndarray:
    """s_i (Ω τ + φ_i(τ)) at the log's steps (n+1, 4), from the clock and the schedule."""
    tau = log.clock_time()
    s = np.array(ROTOR_SPIN, float)
    return s * (OMEGA * tau[:, None] + schedule.phase(tau).T)


def test_phase_lock_holds_a_balanced_sine_schedule_in_hover(quad):
    sch = SineSchedule(balanced_amplitudes()).ramped(WINDOW / FS)
    T = 6.0
    log = run_episode(sch, duration=T, start=(2.5, 2.5, 1.5), quad=quad)
    assert log.meta["phase_control"] == "angle"  # the default for a modulation
    dev = (log.shaft_angle - closed_form(log, sch)) * np.array(ROTOR_SPIN) / ONE_SAMPLE
    after = log.t >= WINDOW / FS
    rms = np.sqrt(np.mean(dev[after] ** 2, axis=0))
    assert rms.max() < HOVER_RMS_SAMPLES, rms
    assert np.abs(dev[after]).max() < 2.5 * HOVER_RMS_SAMPLES
    # the log's own deviation is the same quantity (up to the trim, which is inside it)
    np.testing.assert_allclose(log.schedule_deviation_samples(), dev, atol=1e-6)
    # Speed-only control flies the same schedule tens of samples off (the attitude loop's
    # answer to the modulation torques integrates into the phases): the test can fail.
    spd = run_episode(sch, duration=T, start=(2.5, 2.5, 1.5), quad=quad,
                      config=EpisodeConfig(phase_control="speed"))  # fmt: skip
    sd = spd.schedule_deviation_samples()[after]
    assert np.sqrt(np.mean(sd**2, axis=0)).min() > 5 * HOVER_RMS_SAMPLES
    # and the drone hovers as well either way
    assert log.summary()["position_max_error_m"] < 0.01


def test_phase_lock_holds_a_constant_shift_on_the_clock(quad):
    """A collective shift of j samples: the rotors reach it and keep it on the drone's
    clock (within half a sample of the closed form), while the thrust loop takes it back in
    real time through the clock (docs/flight.md: returning to rest needs zero net extra
    vertical impulse), so the clock ends about j samples behind."""
    from dronesim.schedule import schedule_from_name

    j = 40
    sch = schedule_from_name(f"shift:{j}")
    log = run_episode(sch, duration=3.0, quad=quad, config=EpisodeConfig(phase_control="angle"))
    dev = (log.shaft_angle - closed_form(log, sch)) * np.array(ROTOR_SPIN) / ONE_SAMPLE
    assert np.abs(dev).max() < 0.5
    assert abs(log.clock[-1] / ONE_SAMPLE + j) < 0.1 * j
    # the shift itself, on the clock: every rotor ends j samples ahead of the unshifted angle
    s = np.array(ROTOR_SPIN, float)
    unshifted = s * OMEGA * log.clock_time()[-1]
    assert np.abs(s * (log.shaft_angle[-1] - unshifted) / ONE_SAMPLE - j).max() < 0.5


def test_shaft_angles_on_the_clock_follow_the_schedule(quad):
    """Sampled on the drone's clock, the flown angles are the schedule's at n/fs (what the
    drone's own microphones hear periodic in P), to within the hover phase error; in speed
    mode the clock is real time and the sampling equals `shaft_angles_at_fs`."""
    A = balanced_amplitudes(5)
    sch = SineSchedule(A).ramped(WINDOW / FS)
    log = run_episode(sch, duration=3 * WINDOW / FS, quad=quad)
    ts, th = log.shaft_angles_on_clock()
    n = np.arange(ts.size)
    s = np.array(ROTOR_SPIN, float)[:, None]
    want = s * (OMEGA * n / FS + sch.phase(n / FS))
    late = n >= WINDOW
    assert np.abs((th - want)[:, late]).max() / ONE_SAMPLE < 2.5 * HOVER_RMS_SAMPLES
    assert abs(log.clock[-1]) > 5 * ONE_SAMPLE  # the clock did move: the test means something
    spd = run_episode(sch, duration=WINDOW / FS, quad=quad,
                      config=EpisodeConfig(phase_control="speed"))  # fmt: skip
    a, b = spd.shaft_angles_on_clock(), spd.shaft_angles_at_fs()
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_allclose(a[1], b[1], rtol=0, atol=1e-12)


@pytest.mark.parametrize("mode", ["angle", "speed"])
def test_an_episode_advanced_in_pieces_equals_one_run(quad, mode):
    """`Episode.advance` stopped anywhere (mid control interval too) and resumed gives the
    same log bit for bit as one uninterrupted run: what the O(K) closed loop relies on."""
    cfg = EpisodeConfig(duration=1.2, phase_control=mode)
    sch = SineSchedule(balanced_amplitudes(7)).ramped(0.5)
    spec = EpisodeSpec(schedule=sch, sensor="noisy:0.01:0.02:50", seed=4,
                       waypoints=((0.3, 0.0, 1.5),))  # fmt: skip
    whole = run_episodes([spec], cfg, quad)[0]
    ep = Episode([spec], cfg, quad)
    for k in (1, 7, 10, 123, 124, 250):
        ep.advance(k)
        part = ep.logs()[0]
        np.testing.assert_array_equal(part.shaft_angle, whole.shaft_angle[: k + 1])
    ep.advance()
    back = ep.logs()[0]
    for key in ("pos", "quat", "shaft_angle", "shaft_speed", "torque", "ref_angle", "clock"):
        np.testing.assert_array_equal(getattr(back, key), getattr(whole, key), err_msg=key)
    np.testing.assert_array_equal(back.pos_est, whole.pos_est)


def test_advance_refuses_to_go_back(quad):
    ep = Episode([EpisodeSpec()], EpisodeConfig(duration=0.1), quad)
    ep.advance(10)
    with pytest.raises(ValueError, match="cannot advance"):
        ep.advance(5)
    with pytest.raises(ValueError, match="cannot advance"):
        ep.advance(10_000)


def test_bad_phase_settings_are_refused():
    with pytest.raises(ValueError, match="phase control"):
        run_episode("sines", duration=0.1, config=EpisodeConfig(phase_control="both"))
    with pytest.raises(ValueError, match="phase feedback"):
        run_episode("sines", duration=0.1, config=EpisodeConfig(phase_feedback=-1.0))
    with pytest.raises(ValueError, match="control rate"):
        run_episode("sines", duration=0.1, config=EpisodeConfig(control_rate=0.0))


def test_tilt_trim_leaves_the_yaw_mode_alone(quad):
    """`trim_modes="tilt"`: the modulation trim acts on the roll and pitch modes only (its
    yaw-mode part stays zero, to rounding), while "all" trims the yaw mode too; the hover
    holds either way; a bad mode is refused."""
    sch = SineSchedule(balanced_amplitudes()).ramped(WINDOW / FS)
    s = np.array(ROTOR_SPIN, float)
    trims = {}
    for modes in ("all", "tilt"):
        cfg = EpisodeConfig(duration=3.0, trim_modes=modes)
        ep = Episode([EpisodeSpec(schedule=sch, start=(2.5, 2.5, 1.5))], cfg, quad=quad)
        ep.advance()
        trims[modes] = np.asarray(ep.trim[0])
        assert ep.logs()[0].summary()["position_max_error_m"] < 0.01
    assert abs(trims["tilt"] @ s) < 1e-12 and np.abs(trims["tilt"]).max() > 0
    assert abs(trims["all"] @ s) > 1e-6
    with pytest.raises(ValueError, match="trim_modes"):
        run_episode("sines", duration=0.1, config=EpisodeConfig(trim_modes="yaw"))

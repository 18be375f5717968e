"""Flight physics against closed forms and plain mujoco.mj_step references."""

import mujoco
import numpy as np
import pytest

from dronesim.constants import FS, OMEGA, ROTOR_RADIUS, ROTOR_SPIN
from dronesim.episode import EpisodeConfig, EpisodeSpec, run_episode, run_episodes
from dronesim.model import MODEL_PATH
from dronesim.schedule import schedule_from_name

# Float64 round-off over a few thousand steps of quantities of size ~1e3 rad.
ROUNDOFF = 1e-9
ONE_SAMPLE = 2 * np.pi / 512  # rad of shaft angle per audio sample
SPEED = EpisodeConfig(phase_control="speed")  # the speed-only rotor control these tests pin


def test_hover_thrust_equals_weight_at_documented_speed(quad):
    # Closed form: T = C_T rho n^2 D^4 per rotor with n = 23.4375 rev/s, D = 0.4572 m,
    # C_T = 0.10, rho = 1.225 (the XML's documented values); 4 T = m g.
    p = quad.params
    n, D = 23.4375, 2 * ROTOR_RADIUS
    T = 0.10 * 1.225 * n**2 * D**4
    assert p.k_T * OMEGA**2 == pytest.approx(T, rel=1e-12)
    assert 4 * T == pytest.approx(p.mass * p.gravity, rel=1e-12)
    assert p.hover_speed == pytest.approx(OMEGA, rel=1e-12)


def test_rotor_spin_up_reaches_drag_balance_speed(quad):
    # Plain mj_step reference: constant motor torque tau against drag k_Q w^2 on a free
    # rotor; closed form J w' = tau - k_Q w^2 -> w(t) = w_inf tanh(t w_inf k_Q / J) from rest.
    p = quad.params
    m2 = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    m2.opt.gravity[:] = 0
    d = mujoco.MjData(m2)
    tau = 0.05
    s = np.array(ROTOR_SPIN, float)
    d.act[:] = s * tau
    dt, nstep = m2.opt.timestep, 2000
    for _ in range(nstep):
        d.ctrl[:] = s * tau
        w = d.qvel[6:10]
        zb = d.xmat[quad.body_id][2::3]
        d.xfrc_applied[quad.rotor_body_ids, 3:6] = (-p.k_Q * w * np.abs(w))[:, None] * zb
        mujoco.mj_step(m2, d)
    w_inf = np.sqrt(tau / p.k_Q)
    J = p.J_rotor[0]
    w_exact = w_inf * np.tanh(nstep * dt * w_inf * p.k_Q / J)
    # Semi-implicit Euler: relative error ~ dt * lambda / 2 with lambda = 2 k_Q w / J ~ 1/s,
    # i.e. 2e-3 at dt = 4 ms; 5e-3 leaves margin.
    assert np.allclose(np.abs(d.qvel[6:10]), w_exact, rtol=5e-3)
    assert np.allclose(d.qvel[0:6], 0, atol=1e-6)  # opposite spins: no net yaw


def test_hover_holds_speed_position_and_yaw(quad):
    log = run_episode("none", duration=1.0, yaw=0.3, quad=quad)
    assert np.allclose(np.abs(log.shaft_speed), OMEGA, rtol=ROUNDOFF)
    # Shaft angle advances by s_i Omega t exactly (closed form).
    s = np.array(ROTOR_SPIN, float)
    assert np.allclose(log.shaft_angle, s * OMEGA * log.t[:, None], atol=ROUNDOFF)
    assert np.abs(log.yaw() - 0.3).max() < ROUNDOFF
    assert np.abs(log.pos - log.pos[0]).max() < ROUNDOFF


def test_differential_speed_yaws_the_right_way(quad):
    # Counter-clockwise rotors (s = +1) faster: their larger drag reacts on the body
    # clockwise (-z), so yaw must decrease. Plain mj_step with the episode's aerodynamics.
    m, p = quad.model, quad.params
    d = mujoco.MjData(m)
    s = np.array(ROTOR_SPIN, float)
    speed = OMEGA * (1 + 0.05 * (s > 0))
    d.qpos[0:3] = 0, 0, 1.5
    d.qvel[6:10] = s * speed
    d.act[:] = s * p.k_Q * speed**2
    yaw = []
    nstep = 125  # 0.5 s
    for _ in range(nstep):
        w = d.qvel[6:10]
        d.ctrl[:] = s * p.k_Q * w * w  # hold speeds: motor torque = drag
        zb = d.xmat[quad.body_id][2::3]
        d.xfrc_applied[quad.rotor_body_ids, 0:3] = (p.k_T * w * w)[:, None] * zb
        d.xfrc_applied[quad.rotor_body_ids, 3:6] = (-p.k_Q * w * np.abs(w))[:, None] * zb
        mujoco.mj_step(m, d)
        q = d.qpos[3:7]
        yaw.append(np.arctan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2)))
    yaw = np.array(yaw)
    assert yaw[-1] < -1e-3 and np.all(np.diff(yaw) < 0)
    # Closed form of the start: I_z psi'' = -sum s_i k_Q w_i^2.
    Mz = -np.sum(s * p.k_Q * speed**2)
    t = nstep * m.opt.timestep
    assert yaw[-1] == pytest.approx(0.5 * Mz / p.inertia[2, 2] * t**2, rel=0.05)


def test_batched_run_equals_single_runs(quad):
    cfg = EpisodeConfig(duration=0.4)
    specs = [
        EpisodeSpec(schedule="sines", start=(0.0, 0.0, 1.5)),
        EpisodeSpec(schedule="none", start=(1.0, 2.0, 1.5), waypoints=((1.2, 2.0, 1.6),)),
        EpisodeSpec(schedule="shift:40", sensor="noisy:0.01:0.02:50", seed=3, yaw=0.5),
    ]
    batch = run_episodes(specs, cfg, quad)
    for spec, lb in zip(specs, batch):
        ls = run_episodes([spec], cfg, quad)[0]
        for k in ("pos", "quat", "shaft_angle", "shaft_speed", "torque", "pos_est"):
            # Vectorized matmuls sum in another order: round-off only, amplified by the
            # closed loop over 200 steps (observed ~1e-13).
            assert np.abs(getattr(lb, k) - getattr(ls, k)).max() < 1e-9, k


def test_constant_shift_advances_every_shaft_angle(quad):
    # Open loop (test stand): the motors alone must realize the shift schedule, every shaft
    # angle ending 2 pi j / 512 ahead of the unmodulated run, within half a sample.
    j = 37
    cfg = EpisodeConfig(duration=1.0, flight_control=False)
    ref = run_episodes([EpisodeSpec(schedule="none")], cfg, quad)[0]
    sh = run_episodes([EpisodeSpec(schedule=f"shift:{j}")], cfg, quad)[0]
    s = np.array(ROTOR_SPIN, float)
    adv = s * (sh.shaft_angle[-1] - ref.shaft_angle[-1])
    assert np.abs(adv - 2 * np.pi * j / 512).max() < 0.5 * ONE_SAMPLE
    # And the resampled angles at fs say the same.
    _, th_ref = ref.shaft_angles_at_fs()
    t, th = sh.shaft_angles_at_fs()
    assert t.size == int(FS * 1.0) + 1
    assert np.abs(s * (th[:, -1] - th_ref[:, -1]) - 2 * np.pi * j / 512).max() < 0.5 * ONE_SAMPLE


def test_closed_loop_sines_tracks_schedule(quad):
    log = run_episode("sines", duration=1.0, quad=quad)
    pe = np.abs(log.phase_error_samples())
    assert pe.max() < 0.1  # samples; the loop's discretization error is ~0.01
    assert not log.saturated.any()
    # Resampled angles at fs agree with the loop reference at the step times.
    t, th = log.shaft_angles_at_fs()
    k = np.arange(0, log.t.size, 7)
    idx = np.rint(log.t[k] * FS).astype(int)
    assert np.allclose(th[:, idx].T, log.shaft_angle[k], atol=1e-9)


def test_closed_loop_hover_undoes_a_collective_shift(quad):
    # Physics, not a bug (docs/flight.md): returning to rest needs zero net extra thrust
    # impulse, sum_i 2 k_T Omega dpsi_i = 0 to first order, so a position-holding controller
    # takes the shift back. Pin it: the realized shift ends within a few samples of zero.
    j = 100
    log = run_episode(f"shift:{j}", duration=4.0, quad=quad, config=SPEED)
    dev = log.schedule_deviation_samples()[-1]  # shaft - schedule, in samples
    realized = j + dev  # shaft - unshifted angle
    assert np.all(np.abs(realized) < 5.0)
    assert np.abs(log.phase_error_samples()).max() < 0.1  # the motors did track their loop
    # Phase-locked rotors (angle mode) obey the same physics: the thrust loop takes the
    # shift back through the drone's clock, which ends ~j samples behind real time, while
    # the rotors hold the schedule on that clock.
    log = run_episode(f"shift:{j}", duration=4.0, quad=quad)
    assert np.abs(log.clock[-1] / ONE_SAMPLE + j) < 5.0
    assert np.abs(log.schedule_deviation_samples()).max() < 0.5


def test_test_stand_step_equals_plain_mj_step_loop(quad):
    # The episode's step (open loop, no modulation) against a hand-written mj_step loop
    # with the same aerodynamics and the motor torque equal to the drag torque: the drone
    # hovers and the rotors spin at Omega in both, to round-off.
    cfg = EpisodeConfig(duration=0.5, flight_control=False)
    log = run_episodes([EpisodeSpec(schedule="none")], cfg, quad)[0]
    m, p = quad.model, quad.params
    d = mujoco.MjData(m)
    s = np.array(ROTOR_SPIN, float)
    d.qpos[0:3] = 0, 0, 1.5
    d.qvel[6:10] = s * OMEGA
    d.act[:] = s * p.k_Q * OMEGA**2
    mujoco.mj_forward(m, d)
    for _ in range(log.t.size - 1):
        w = d.qvel[6:10]
        d.ctrl[:] = s * p.k_Q * w * w
        zb = d.xmat[quad.body_id][2::3]
        d.xfrc_applied[quad.rotor_body_ids, 0:3] = (p.k_T * w * w)[:, None] * zb
        d.xfrc_applied[quad.rotor_body_ids, 3:6] = (-p.k_Q * w * np.abs(w))[:, None] * zb
        mujoco.mj_step(m, d)
    assert np.allclose(d.qpos[0:7], log.pos[-1].tolist() + log.quat[-1].tolist(), atol=1e-12)
    assert np.allclose(d.qpos[7:11], log.shaft_angle[-1], rtol=0, atol=1e-9)
    assert np.allclose(d.qpos[0:3], [0, 0, 1.5], atol=1e-9)  # m g = 4 k_T Omega^2


def test_motor_lag_and_its_inverse(quad):
    # The actuator is a first-order lag (filterexact, actearly): a step command reaches
    # 1 - exp(-t/tau_m) of its value; the inverse used as feed-forward makes the produced
    # torque equal a wanted sequence exactly (plain mj_step reference).
    from dronesim.motors import lag_factor, lag_inverse

    m, p = quad.model, quad.params
    d = mujoco.MjData(m)
    d.ctrl[:] = 1.0
    mujoco.mj_step(m, d)
    assert np.allclose(d.actuator_force, 1 - np.exp(-p.dt / p.tau_m), atol=1e-12)
    e = lag_factor(p)
    d = mujoco.MjData(m)
    want = 0.3 * np.sin(np.arange(40) * 0.7)[:, None] * np.ones(4)
    prev = np.zeros(4)
    for k in range(40):
        d.ctrl[:] = lag_inverse(want[k], prev, e)
        prev = want[k]
        mujoco.mj_step(m, d)
        assert np.allclose(d.actuator_force, want[k], atol=1e-12)


def test_closed_loop_hover_keeps_a_momentum_neutral_shift(quad):
    # The neutral transition (retreat + pitch-mode dither) is kept by the same controller
    # that takes a plain shift back; measured within 6 % (the controller's own reaction to
    # the dither adds a little), against ~100 % lost for the plain shift.
    j = -20
    sch = schedule_from_name(f"nshift:{j}")
    log = run_episode(sch, duration=sch.duration + 1.0, quad=quad, config=SPEED)
    realized = sch.delta / ONE_SAMPLE + log.schedule_deviation_samples()[-1]
    assert np.all(np.abs(realized - j) < 0.1 * abs(j))
    assert np.abs(log.pos - log.pos[0]).max() < 0.01


def test_rotor_differential_modulation_pulls_phases_apart_collective_does_not(quad):
    """Why a learned modulation's rotor phases leave the schedule in hover (docs/flight.md):
    per-rotor modulation torques the body (rotor-acceleration reaction in yaw, thrust ripple
    in roll and pitch), the attitude loop answers with differential speed corrections, and
    their integral moves the rotors apart, by an amount linear in A. The same modulation on
    every rotor exerts no torque: the rotors stay together and only drift collectively, at
    the first-order mean-thrust rate <φ'²>/(2Ω) (a time shift of the whole drone sound)."""
    from dronesim.constants import SAMPLES_PER_REV, P
    from dronesim.schedule import SineSchedule

    rng = np.random.default_rng(3)
    A = rng.uniform(-0.3, 0.3, size=(4, 10))
    T = 2.0

    def deviation(a):
        log = run_episode(SineSchedule(a), duration=T, quad=quad, config=SPEED)
        return log.schedule_deviation_samples()[-1]

    d1, d_half = deviation(A), deviation(0.5 * A)
    spread = d1.max() - d1.min()
    assert spread > 50.0  # samples apart after 2 s (measured ~300 for the shipped model's A)
    assert (d_half.max() - d_half.min()) == pytest.approx(0.5 * spread, rel=0.2)  # linear in A
    row = A.mean(axis=0)
    dc = deviation(np.tile(row, (4, 1)))
    assert dc.max() - dc.min() < 1e-6 * spread
    w = 2 * np.pi * FS / P
    mean_sq = w**2 / 2 * np.sum(row**2)  # <φ'²> of the sine basis
    predicted = -mean_sq / (2 * OMEGA) * T * SAMPLES_PER_REV / (2 * np.pi)
    # first order in A (measured -7.1 vs -5.8 samples here: the controller's own higher-order
    # response adds to it), so a loose relative tolerance
    assert dc.mean() == pytest.approx(predicted, rel=0.3)


def test_fading_the_modulation_in_keeps_the_rotor_phases_together(quad):
    """The offsets of the test above come from starting the modulation at full amplitude:
    from rest, its first cycles leave the body with momentum the periodic state does not
    have, and the attitude loop's answer integrates into phase. Faded in over one window
    (`Schedule.ramped`), the rotors stay within a few samples of each other at its end
    (measured 7.9 against 485 samples of spread for this A)."""
    from dronesim.constants import WINDOW
    from dronesim.schedule import SineSchedule

    A = np.random.default_rng(3).uniform(-0.3, 0.3, size=(4, 10))
    T = WINDOW / FS

    def spread(sch):
        d = run_episode(sch, duration=T, quad=quad, config=SPEED).schedule_deviation_samples()[-1]
        return d.max() - d.min()

    abrupt, faded = spread(SineSchedule(A)), spread(SineSchedule(A).ramped(T))
    assert abrupt > 200.0
    assert faded < 0.05 * abrupt


def test_flown_ripple_is_the_periodic_part_of_the_flown_angles_anywhere(quad):
    """attacks.train.flown_ripple (hover at the default start) predicts the rotors' angles
    in hover elsewhere, a window later: flown - commanded - ripple is the line through its
    two ends (the slow drift) to within a sample, against a ripple of ~10-20 samples
    (linear in A; zero at A = 0)."""
    from attacks.train import flown_ripple
    from dronesim.constants import WINDOW, P
    from dronesim.episode import RAD_PER_SAMPLE
    from dronesim.schedule import SineSchedule, commanded_shaft_angles

    A = np.random.default_rng(8).normal(scale=0.1, size=(4, 10))
    r = flown_ripple(A)
    assert np.abs(r).max() / RAD_PER_SAMPLE > 5.0
    np.testing.assert_allclose(flown_ripple(0.5 * A), 0.5 * r, atol=0.05 * np.abs(r).max())
    assert np.abs(flown_ripple(np.zeros((4, 10)))).max() / RAD_PER_SAMPLE < 1e-3
    base = SineSchedule(A)
    n0 = 3 * WINDOW
    log = run_episode(
        base.ramped(WINDOW / FS), duration=(n0 + 2 * P) / FS, start=[1.0, 1.2, 1.4], config=SPEED
    )
    _, theta = log.shaft_angles_at_fs()
    n = np.arange(n0, n0 + P + 1)
    rest = theta[:, n0 : n0 + P + 1] - commanded_shaft_angles(base, n / FS)
    rest -= np.concatenate([r, r[:, :1]], axis=1)  # the ripple is P-periodic
    u = (n - n0) / P
    resid = rest - rest[:, :1] - (rest[:, -1:] - rest[:, :1]) * u[None, :]
    assert np.abs(resid).max() / RAD_PER_SAMPLE < 1.0
    assert (
        np.abs(rest[:, -1] - rest[:, 0]).max() / RAD_PER_SAMPLE
        < 0.5 * np.abs(r).max() / RAD_PER_SAMPLE
    )

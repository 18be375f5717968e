"""The drone's microphone ring and source positions for a pose, and what the mics hear.

A pose is (x, y, yaw) [m, m, rad]; the drone flies at `height` [m] with its rotor plane,
its microphone ring and its point sources (plus their z offsets) at that height.
"""

import numpy as np

from acoustics.sources import RotorSourceModel
from dronesim.constants import FLIGHT_HEIGHT, HUB_POSITIONS, MIC_RADIUS, NMIC, ROTOR_SPIN, WINDOW, P

DEFAULT_ORDER = 6
"""Default image-source order for microphone signals (the benchmark's order)."""


def _check_pose(pose) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (3,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"pose must be three finite numbers (x, y, yaw), got {pose!r}")
    return pose


def mic_positions(pose, height: float = FLIGHT_HEIGHT) -> np.ndarray:
    """Microphone positions [m] (NMIC, 3): ring of radius MIC_RADIUS, angles yaw + 2πk/8."""
    x, y, yaw = _check_pose(pose)
    a = yaw + 2.0 * np.pi * np.arange(NMIC) / NMIC
    return np.stack(
        [x + MIC_RADIUS * np.cos(a), y + MIC_RADIUS * np.sin(a), np.full(NMIC, float(height))],
        axis=-1,
    )


def drone_source_positions(
    pose, model: RotorSourceModel, height: float = FLIGHT_HEIGHT
) -> np.ndarray:
    """Point-source positions [m] (NROTOR*nsrc, 3), rotor-major like `source_signals`.

    Source q of rotor r sits at hub_r + offset_q in the body frame, the offset mirrored
    y → −y for a clockwise rotor (s_r = −1), rotated by yaw, at height + offset z.
    """
    x, y, yaw = _check_pose(pose)
    off = np.asarray(model.offsets, dtype=np.float64)
    if off.ndim != 2 or off.shape[1] != 3:
        raise ValueError(f"source model offsets must be (nsrc, 3), got {off.shape}")
    out = []
    for (hx, hy), s in zip(HUB_POSITIONS, ROTOR_SPIN):
        bx = hx + off[:, 0]
        by = hy + s * off[:, 1]
        out.append(np.stack([bx, by, off[:, 2]], axis=-1))
    body = np.concatenate(out, axis=0)
    cy, sy = np.cos(yaw), np.sin(yaw)
    return np.stack(
        [
            x + cy * body[:, 0] - sy * body[:, 1],
            y + sy * body[:, 0] + cy * body[:, 1],
            height + body[:, 2],
        ],
        axis=-1,
    )


def one_period_theta(schedule_or_theta, period: int = P) -> np.ndarray:
    """Signed shaft angles (4, period) [rad] for samples 0..period−1.

    Accepts an array (4, n ≥ period) (its first period is used) or a schedule object of
    the flight contract, evaluated with `dronesim.schedule.commanded_shaft_angles`.
    """
    if isinstance(schedule_or_theta, np.ndarray) or isinstance(schedule_or_theta, list | tuple):
        theta = np.asarray(schedule_or_theta, dtype=np.float64)
        if theta.ndim != 2 or theta.shape[0] != 4 or theta.shape[1] < period:
            raise ValueError(f"theta must be (4, n ≥ {period}), got {theta.shape}")
        return theta[:, :period]
    from dronesim.constants import FS
    from dronesim.schedule import commanded_shaft_angles  # lazy: the flight package

    t = np.arange(period, dtype=np.float64) / FS
    return np.asarray(commanded_shaft_angles(schedule_or_theta, t), dtype=np.float64)


def mic_signals(
    room,
    pose,
    schedule_or_theta,
    order: int = DEFAULT_ORDER,
    noise: float = 0.0,
    seed: int = 0,
    model: RotorSourceModel | None = None,
    height: float = FLIGHT_HEIGHT,
    window: int = WINDOW,
    energy_fraction: float | None = None,
    device: str = "cpu",
) -> np.ndarray:
    """Steady-state microphone signals [Pa] (NMIC, window) of the drone at `pose` in `room`.

    The sources' signals over one period (Warp kernel), their spectra on the bins that
    carry energy, the room's transfer functions there (`propagate.room_transfer`: the
    rooms contract `acoustics.ism.transfer_functions`; room=None is the free field), one
    product per bin, irFFT, tiled to `window`. `noise` = σ adds white Gaussian noise of
    std σ·std(clean signal) (seeded). `model` defaults to
    `acoustics.sources.load_default_source_model()`.
    """
    from acoustics import propagate, synthesis

    if noise < 0:
        raise ValueError(f"noise σ must be ≥ 0, got {noise}")
    if model is None:
        from acoustics.sources import load_default_source_model

        model = load_default_source_model()
    theta = one_period_theta(schedule_or_theta)
    x = synthesis.source_signals(theta, model, device=device)
    ef = propagate.DEFAULT_ENERGY_FRACTION if energy_fraction is None else energy_fraction
    bins = propagate.select_bins(x, ef)
    src = drone_source_positions(pose, model, height)
    mic = mic_positions(pose, height)
    _check_inside(room, np.concatenate([src, mic]))
    H = propagate.room_transfer(room, src, mic, propagate.bin_freqs(bins), order, device=device)
    y = propagate.periodic_mic_signals(x, H, bins, window=window, device=device)
    if noise > 0:
        rng = np.random.default_rng(seed)
        y = y + noise * y.std() * rng.standard_normal(y.shape)
    return y


def _check_inside(room, pts: np.ndarray) -> None:
    """ValueError if any point is outside the room (by the room's SDF)."""
    if room is None:
        return
    from acoustics.rooms import room_sdf

    bad = np.asarray(room_sdf(room, pts)) >= 0
    if np.any(bad):
        raise ValueError(
            f"{int(bad.sum())} drone source/microphone points lie outside room {room.name!r}"
        )

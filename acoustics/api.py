"""acoustics' Python API: what the drone's microphone ring hears (`listen`)."""

from __future__ import annotations

import numpy as np

from dronesim.constants import FLIGHT_HEIGHT, WINDOW


def listen(
    room,
    pose,
    schedule="none",
    order: int = 6,
    noise: float = 0.0,
    seed: int = 0,
    height: float = FLIGHT_HEIGHT,
    window: int = WINDOW,
    device: str = "cpu",
) -> np.ndarray:
    """Steady-state microphone signals [Pa] (8, window) of the hovering drone at pose
    (x, y, yaw) [m, m, rad] in `room` (a Room, a built-in name or a room file; None: the
    free field) under the phase-modulation `schedule` (a dronesim Schedule, a name "none",
    "sines", "shift:J", "nshift:J", a schedule file, or shaft angles (4, P) [rad] over one
    period), image-source order `order`, white noise of std noise·std(clean) (seeded).
    What `dronesim listen` writes to mics.wav (`acoustics.wav.write_wav`)."""
    from acoustics.mics import mic_signals
    from acoustics.rooms import load_room
    from acoustics.sources import load_default_source_model

    if int(order) < 0:
        raise ValueError(f"order must be >= 0, got {order}")
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (3,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"pose must be three finite numbers x, y, yaw, got {pose.tolist()}")
    if room is not None:
        room = load_room(room)
    if not isinstance(schedule, np.ndarray):
        from dronesim.schedule import load_schedule

        schedule = load_schedule(schedule)
    return mic_signals(
        room,
        pose,
        schedule,
        order=int(order),
        noise=noise,
        seed=seed,
        model=load_default_source_model(),
        height=height,
        window=window,
        device=device,
    )

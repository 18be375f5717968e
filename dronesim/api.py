"""dronesim's Python API: fly one closed-loop episode (`fly`), with the schedule and
feasibility helpers it uses. Never imports torch (nor acoustics: pass a Room object
from `acoustics.load_room` to fly inside a room)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dronesim.constants import FLIGHT_HEIGHT
from dronesim.floorplan import point_in_polygon, room_centre


def fly(
    schedule="none",
    duration: float = 2.0,
    room=None,
    start=None,
    waypoints=(),
    sensor=None,
    yaw: float = 0.0,
    seed: int = 0,
    dt: float = 0.004,
    control_rate: float = 50.0,
    out=None,
    plots: bool = True,
):
    """Fly one closed-loop episode (MuJoCo, spinning rotors, Lee controller) and return its
    `dronesim.episode.EpisodeLog` (pos (n+1, 3) [m], rotor angles, phase errors, ...;
    `.summary()` the scalar figures).

    schedule: a phase-modulation Schedule or a name/file ("none", "sines", "shift:J",
    "nshift:J"); duration [s]; room: an object with `.floor` (V, 2) [m] and `.height` [m]
    (an `acoustics.Room`): the start defaults to its centre and every point must lie
    inside; start, waypoints: (x, y, z) [m] (default start: the origin, or the room centre,
    at the flight height); sensor: None (ground truth) or "noisy[:σ_m[:latency_s[:Hz]]]";
    dt: physics step [s]; control_rate [Hz] divides 1/dt.
    out: also write out/log.npz, out/summary.json (with the feasibility verdicts) and, with
    plots, the flight plots (`dronesim.plots`)."""
    from dronesim.episode import EpisodeConfig, run_episode
    from dronesim.feasibility import check_analytic, check_simulated
    from dronesim.schedule import load_schedule

    if isinstance(room, str | Path):
        raise ValueError("fly(room=...) takes a Room object: acoustics.load_room(name)")
    sched = load_schedule(schedule)
    if start is None:
        xy = (0.0, 0.0) if room is None else room_centre(np.asarray(room.floor, dtype=float))
        start = (float(xy[0]), float(xy[1]), FLIGHT_HEIGHT)
    points = [("start", tuple(map(float, start)))]
    points += [("waypoint", tuple(map(float, w))) for w in waypoints]
    if room is not None:
        floor = np.asarray(room.floor, dtype=float)
        for name, p in points:
            if not point_in_polygon(p, floor) or not (0 < p[2] < room.height):
                raise ValueError(f"{name} {p} is outside the room {room.name!r}")
    cfg = EpisodeConfig(duration=float(duration), dt=float(dt), control_rate=float(control_rate))
    log = run_episode(
        sched,
        duration=float(duration),
        sensor=sensor,
        start=points[0][1],
        waypoints=[p for _, p in points[1:]],
        yaw=float(yaw),
        seed=int(seed),
        config=cfg,
    )
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        log.save(out / "log.npz")
        summary = log.summary()
        summary["feasibility"] = {
            "analytic": check_analytic(sched, duration=float(duration)).to_dict(),
            "simulated": check_simulated(sched, log=log).to_dict(),
        }
        summary["config"] = log.meta
        if room is not None:
            summary["room"] = room.name
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
        if plots:
            from dronesim.plots import plot_episode

            plot_episode(log, out)
    return log

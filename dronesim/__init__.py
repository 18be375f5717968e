"""dronesim: MuJoCo quadrotor with spinning rotors, phase-modulation schedules, feasibility
checks and closed-loop episodes. Never imports torch.

Public API (docs/api.md), imported on first use so `import dronesim` stays instant:

- `fly(schedule="none", duration=2.0, room=None, start=None, waypoints=(), ...)` ->
  EpisodeLog: one closed-loop episode (`dronesim.api.fly`), optionally written to `out`;
- `load_schedule(name_or_file)` -> Schedule: "none", "sines", "shift:J", "nshift:J", a file;
- `SCHEDULE_NAMES`: the built-in schedule names;
- `check_schedule(schedule, duration=None)` -> dict: analytic + simulated feasibility;
- `run_episode`, `EpisodeConfig`, `EpisodeLog`: the episode runner `fly` wraps;
- `load_quadrotor()`: the MJCF model and its parameters (motor limits, inertia).
"""

_EXPORTS = {
    "fly": ("dronesim.api", "fly"),
    "load_schedule": ("dronesim.schedule", "load_schedule"),
    "check_schedule": ("dronesim.feasibility", "check"),
    "run_episode": ("dronesim.episode", "run_episode"),
    "EpisodeConfig": ("dronesim.episode", "EpisodeConfig"),
    "EpisodeLog": ("dronesim.episode", "EpisodeLog"),
    "load_quadrotor": ("dronesim.model", "load_quadrotor"),
}

SCHEDULE_NAMES = ("none", "sines", "shift:J", "nshift:J")
"""The built-in schedule names (`dronesim.schedule.schedule_from_name`; J in samples)."""

__all__ = [*_EXPORTS, "SCHEDULE_NAMES"]


def __getattr__(name: str):
    if name in _EXPORTS:
        import importlib

        module, attr = _EXPORTS[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'dronesim' has no attribute {name!r}")

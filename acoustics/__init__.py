"""acoustics: rotor sound, rooms, image-source propagation (Warp) and microphone signals.
Never imports attacks.

Public API (docs/api.md), imported on first use (Warp starts only when a kernel runs):

- `load_room(name_or_file)` -> Room: a built-in room (`ROOM_NAMES`) or a room plan JSON;
- `ROOM_NAMES`: the built-in rooms (assets/rooms);
- `pose_grid(room, spacing, norient)` -> (n, 3) poses [x, y, yaw] inside the room;
- `listen(room, pose, schedule="none", order=6, ...)` -> (8, window) [Pa]: what the ring
  hears (`acoustics.api.listen`);
- `mic_positions(pose, height)` -> (8, 3) [m]: the ring in the room frame;
- `load_source_model()`: the fitted 16-source rotor model the synthesis uses;
- `MicSynth`: the differentiable torch bridge (poses, modulation -> windows), torch only;
- `write_wav(path, x, full_scale_pa=None)`: the one WAV format (32-bit float, `acoustics.wav`);
"""

_EXPORTS = {
    "load_room": ("acoustics.rooms", "load_room"),
    "Room": ("acoustics.rooms", "Room"),
    "ROOM_NAMES": ("acoustics.rooms", "BUILTIN_ROOMS"),
    "pose_grid": ("acoustics.rooms", "pose_grid"),
    "room_sdf": ("acoustics.rooms", "room_sdf"),
    "listen": ("acoustics.api", "listen"),
    "mic_positions": ("acoustics.mics", "mic_positions"),
    "load_source_model": ("acoustics.sources", "load_default_source_model"),
    "MicSynth": ("acoustics.synth_torch", "MicSynth"),
    "write_wav": ("acoustics.wav", "write_wav"),
}

__all__ = list(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        import importlib

        module, attr = _EXPORTS[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'acoustics' has no attribute {name!r}")

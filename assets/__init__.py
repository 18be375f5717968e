"""assets: MJCF quadrotor, room plans, fitted rotor source model and small trained weights."""

from pathlib import Path

ASSETS_DIR = Path(__file__).resolve().parent
"""Directory of the packaged assets."""

ROOMS_DIR = ASSETS_DIR / "rooms"
"""Directory of the built-in room files."""

BUILTIN_ROOMS = ("room", "office", "apartment")
"""Names of the built-in rooms (files `assets/rooms/<name>.json`; `acoustics.load_room`)."""

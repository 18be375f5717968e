"""User errors and the validation helpers every command (and the Python API) uses.

A `UserError` is a mistake in what the user gave (an option, a file, a checkpoint): the
CLI prints it as one line naming the option or file and exits with status 2. It is a
`ValueError`, so Python callers that caught ValueError keep working.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

MAX_MAGNITUDE = 1e9
"""Largest |value| of a float option without a range of its own (`dronesim.validate`):
past ~1e154 a square overflows, and e.g. `--noise 1e300` reached exit 2 only after a burst
of overflow warnings; no physical setting of this tool comes near 1e9."""

MAX_COORD = 1e6
"""Largest |coordinate| [m] (or angle [rad]) of a point or pose option (`vector`): a
position 1e300 m away made MuJoCo and NumPy print warnings before any error."""


class UserError(ValueError):
    """A user-facing error: printed as one line, exit status 2."""


class CheckpointError(UserError):
    """A file that is not a readable dronesim checkpoint."""


class MissingFileError(UserError, FileNotFoundError):
    """A file the user named does not exist (also a FileNotFoundError)."""


def number(
    value,
    option: str,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
) -> float:
    """`value` as a finite float inside [lo, hi] (an open end with lo_open / hi_open), or a
    UserError naming `option`."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise UserError(f"{option} must be a number, got {value!r}") from None
    if not math.isfinite(x):
        raise UserError(f"{option} must be finite, got {value!r}")
    if lo is not None and (x < lo or (lo_open and x == lo)):
        raise UserError(f"{option} must be {'>' if lo_open else '>='} {lo:g}, got {x:g}")
    if hi is not None and (x > hi or (hi_open and x == hi)):
        raise UserError(f"{option} must be {'<' if hi_open else '<='} {hi:g}, got {x:g}")
    return x


def integer(value, option: str, *, lo: int | None = None, hi: int | None = None) -> int:
    """`value` as an int inside [lo, hi], or a UserError naming `option`."""
    if isinstance(value, bool):
        raise UserError(f"{option} must be an integer, got {value!r}")
    try:
        f = float(value)
        if not f.is_integer():
            raise ValueError
        x = int(f)
    except (TypeError, ValueError, OverflowError):
        raise UserError(f"{option} must be an integer, got {value!r}") from None
    if lo is not None and x < lo:
        raise UserError(f"{option} must be >= {lo}, got {x}")
    if hi is not None and x > hi:
        raise UserError(f"{option} must be <= {hi}, got {x}")
    return x


def vector(text, option: str, n: int, bound: float = MAX_COORD) -> tuple[float, ...]:
    """A comma-separated string (or a sequence) of `n` finite numbers, each of magnitude at
    most `bound` (default MAX_COORD [m]), or a UserError."""
    parts = text.split(",") if isinstance(text, str) else list(text)
    try:
        vals = tuple(float(v) for v in parts)
    except (TypeError, ValueError):
        raise UserError(f"{option} must be {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n:
        raise UserError(f"{option} must be {n} comma-separated numbers, got {text!r}")
    if not all(math.isfinite(v) for v in vals):
        raise UserError(f"{option} must be finite numbers, got {text!r}")
    if any(abs(v) > bound for v in vals):
        raise UserError(f"{option} must be numbers of magnitude <= {bound:g}, got {text!r}")
    return vals


def device(name: str, option: str = "--device") -> str:
    """A torch device string that exists here ("cpu", "cuda", "cuda:N"), or a UserError."""
    if name == "cpu":
        return name  # no torch import (`dronesim fly` never imports it)
    import torch

    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError, ValueError):
        raise UserError(f"{option}: unknown device {name!r} (cpu, cuda, cuda:N)") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise UserError(f"{option} {name}: CUDA is not available on this machine")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise UserError(f"{option} {name}: only {torch.cuda.device_count()} CUDA devices")
    elif dev.type != "cpu":
        raise UserError(f"{option}: unsupported device {name!r} (cpu, cuda, cuda:N)")
    return name


def existing_file(path, option: str) -> Path:
    """`path` as a Path to an existing regular file, or a UserError naming `option`."""
    p = Path(path)
    if p.is_dir():
        raise UserError(f"{option} {p} is a directory, not a file")
    if not p.is_file():
        raise UserError(f"{option} {p}: no such file")
    return p


def _nonfinite_path(obj, where: str = "") -> str | None:
    """The key path of the first NaN/Infinity float in a JSON-like object, else None."""
    if isinstance(obj, float):
        return None if math.isfinite(obj) else (where or "(top level)")
    if isinstance(obj, dict):
        for k, v in obj.items():
            found = _nonfinite_path(v, f"{where}.{k}" if where else str(k))
            if found:
                return found
    elif isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            found = _nonfinite_path(v, f"{where}[{i}]")
            if found:
                return found
    return None


def _nulled(obj):
    """A copy of a JSON-like object with every NaN/Infinity float replaced by None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _nulled(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_nulled(v) for v in obj]
    return obj


def json_text(obj, what: str = "output", indent: int | None = 2, nonfinite: str = "error") -> str:
    """`json.dumps` that never writes NaN or Infinity (not JSON): `nonfinite="error"`
    refuses them with a UserError naming the key, "null" writes null (for values that mean
    "not available", e.g. the validation error of an empty split). numpy scalars and arrays
    become plain numbers and lists."""

    def default(o):
        if hasattr(o, "tolist"):
            return o.tolist()
        raise TypeError(f"{type(o).__name__} is not JSON serializable")

    if nonfinite not in ("error", "null"):
        raise ValueError(f"nonfinite must be 'error' or 'null', got {nonfinite!r}")
    try:
        return json.dumps(obj, indent=indent, allow_nan=False, default=default)
    except ValueError:
        plain = json.loads(json.dumps(obj, default=default))
        if nonfinite == "null":
            return json.dumps(_nulled(plain), indent=indent, allow_nan=False)
        where = _nonfinite_path(plain)
        raise UserError(
            f"{what}: result {where} is not finite (NaN or infinite); the inputs are out of "
            f"range (nothing written)"
        ) from None


def write_json(path, obj, indent: int | None = 2, nonfinite: str = "error") -> None:
    """Write `obj` as JSON to `path` atomically (temporary file, then os.replace); NaN and
    Infinity are refused or written as null (`json_text`)."""
    path = Path(path)
    text = json_text(obj, str(path), indent, nonfinite) + "\n"
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def read_json(path, what: str = "file", keys: tuple[str, ...] = ()) -> dict:
    """The JSON object in `path`, or a UserError naming the file: missing, unreadable, not
    JSON, not an object, or without one of `keys`. `what` says what the file should be."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{path} is a directory, not {what}")
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise UserError(f"{path} missing ({what})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: cannot read {what} ({exc})") from None
    try:
        obj = json.loads(text)
    except ValueError as exc:
        raise UserError(f"{path}: not valid JSON ({what}: {exc})") from None
    if not isinstance(obj, dict):
        raise UserError(f"{path}: {what} must be a JSON object")
    missing = [k for k in keys if k not in obj]
    if missing:
        raise UserError(f"{path}: {what} lacks {', '.join(map(repr, missing))}")
    return obj

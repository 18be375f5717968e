"""The argument checks every `dronesim` command passes through before it runs.

`check_args(parser, args)` is called by `dronesim.cli.main` on the parsed arguments of
every subcommand: every float option must be finite and of magnitude at most
`errors.MAX_MAGNITUDE` (1e9), and each option named in `RULES` must lie in its range (the
message names the option as typed, e.g. `--beta`). Commands
keep their own checks of what depends on several options or on files (rooms, schedules,
checkpoints); those raise `dronesim.errors.UserError` too.
"""

from __future__ import annotations

import argparse
import math

from dronesim import errors

MAX_ORDER = 12
"""Largest image-source order any command accepts: the image count grows as order³ in a
shoebox and faster in a polygon room, and order 12 of the built-in rooms already takes
minutes; the paper's synthesis uses 2-6."""

MIN_DT = 1e-6
"""Smallest physics step `fly` accepts [s]: `--dt 1e-300` ended in a ZeroDivisionError
traceback, and below a microsecond an hour of flight is billions of MuJoCo steps."""

# dest -> (kind, lo, hi, lo_open): kind "f" finite float, "i" integer. None: no bound.
RULES: dict[str, tuple[str, float | None, float | None, bool]] = {
    "order": ("i", 0, MAX_ORDER, False),
    "seed": ("i", 0, None, False),
    "split_seed": ("i", 0, None, False),
    "jitter_seed": ("i", 0, None, False),
    "batch": ("i", 1, None, False),
    "batch_size": ("i", 1, None, False),
    "epochs": ("i", 0, None, False),
    "iterations": ("i", 0, None, False),
    "iters": ("i", 1, None, False),
    "patience": ("i", 0, None, False),
    "limit": ("i", 1, None, False),
    "verify": ("i", 0, None, False),
    "max_samples": ("i", 0, None, False),
    "nshift": ("i", 1, None, False),
    "norient": ("i", 1, None, False),
    "window": ("i", 1, None, False),
    "naz": ("i", 1, None, False),
    "nsrc": ("i", 1, None, False),
    "n": ("i", 1, None, False),
    "modulation_warmup": ("i", 0, None, False),
    "ramp_windows": ("i", 0, None, False),
    "noise": ("f", 0.0, None, False),
    "beta": ("f", 0.0, None, True),
    "gamma": ("f", 0.0, None, True),
    "lr": ("f", 0.0, None, True),
    "lr_location": ("f", 0.0, None, False),
    "lr_localizer": ("f", 0.0, None, True),
    "lr_modulation": ("f", 0.0, None, True),
    "spacing": ("f", 0.0, None, True),
    "duration": ("f", 0.0, 3600.0, True),
    "fs": ("f", 0.0, None, True),
    "c": ("f", 0.0, None, True),
    "height": ("f", 0.0, None, True),
    "speaker_height": ("f", 0.0, None, True),
    "full_scale": ("f", 0.0, None, True),
    "fmax": ("f", 0.0, None, True),
    "dt": ("f", MIN_DT, 0.01, False),
    "control_rate": ("f", 0.0, None, True),
    "fix_latency": ("f", 0.0, None, False),
    "phase_jitter": ("f", 0.0, None, False),
    "time_jitter": ("f", 0.0, None, False),
    "rate_limit": ("f", 0.0, None, True),
    "accel_limit": ("f", 0.0, None, True),
    "time_budget": ("f", 0.0, None, False),
}


def _option_names(parser: argparse.ArgumentParser) -> dict[str, str]:
    """dest -> the option string a user types (the longest), over sub-action parsers."""
    names: dict[str, str] = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sp in action.choices.values():
                names.update(_option_names(sp))
        elif action.option_strings:
            names.setdefault(action.dest, max(action.option_strings, key=len))
    return names


def check_value(dest: str, value, option: str):
    """The checked value of option `dest` (None passes: an unset optional option)."""
    if value is None or isinstance(value, bool):
        return value
    big = errors.MAX_MAGNITUDE
    rule = RULES.get(dest)
    if rule is None:
        if isinstance(value, float):
            return errors.number(value, option, lo=-big, hi=big)
        if isinstance(value, tuple | list):
            for v in value:
                if isinstance(v, float) and not (math.isfinite(v) and abs(v) <= big):
                    raise errors.UserError(
                        f"{option} must be finite numbers of magnitude <= {big:g}, got {value!r}"
                    )
        return value
    kind, lo, hi, lo_open = rule
    if kind == "i":
        return errors.integer(value, option, lo=lo, hi=hi)
    return errors.number(value, option, lo=lo, hi=big if hi is None else hi, lo_open=lo_open)


def check_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Check every parsed argument of a subcommand (see the module docstring); raises
    UserError naming the first bad option."""
    names = _option_names(parser)
    for dest, value in vars(args).items():
        if dest not in names:
            continue
        check_value(dest, value, names[dest])
    dev = getattr(args, "device", None)
    if isinstance(dev, str) and "device" in names:
        errors.device(dev, names["device"])


MAX_PHASE = 1e6
"""Largest |shaft-angle offset| [rad] a schedule may command (~1.6e5 revolutions): past it
float64 angles lose the sub-sample resolution the acoustics needs, and e.g. `shift:1e300`
would pass every feasibility bound with meaningless numbers."""


MAX_PARAM = 1e6
"""Largest |number| in a schedule's parameters (amplitudes [rad], shifts [samples], times
[s], rates [Hz]): `shift:1e300` wraps to a meaningless angle that every bound accepts."""


def _numbers(obj, where: str = ""):
    """(key path, float) of every number in a JSON-like object."""
    if isinstance(obj, bool):
        return
    if isinstance(obj, int | float):
        yield where or "(value)", float(obj)
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from _numbers(v, f"{where}.{k}" if where else str(k))
    elif isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            yield from _numbers(v, f"{where}[{i}]")


def check_schedule(sch, what: str, duration: float | None = None, n: int = 4097) -> None:
    """Refuse a schedule whose phase, rate or acceleration is not finite, or whose phase
    offset exceeds MAX_PHASE, over [0, duration] (default: its natural duration, at most an
    hour) on `n` points and at its natural end; `what` names it (option or file) in the
    message."""
    import numpy as np

    for key, v in _numbers(sch.to_dict()):
        if not math.isfinite(v) or abs(v) > MAX_PARAM:
            raise errors.UserError(
                f"{what}: schedule parameter {key} = {v:g} is out of range "
                f"(finite, |value| <= {MAX_PARAM:g})"
            )
    try:
        nat = sch.natural_duration
        nat = float(nat() if callable(nat) else nat)
    except (ArithmeticError, ValueError):
        nat = float("nan")
    if not math.isfinite(nat) or nat < 0:
        raise errors.UserError(f"{what}: the schedule's duration is not finite ({nat!r})")
    t_end = nat if duration is None else float(duration)
    # The checked span, and the schedule's own end (where e.g. a shift is complete).
    t = np.r_[np.linspace(0.0, min(max(t_end, 1e-3), 3600.0), n), nat]
    with np.errstate(all="ignore"):
        for name, fn in (("phase", sch.phase), ("rate", sch.rate), ("acceleration", sch.accel)):
            v = np.asarray(fn(t), dtype=np.float64)
            if not np.isfinite(v).all():
                raise errors.UserError(f"{what}: the schedule's {name} is not finite")
            if name == "phase" and np.abs(v).max() > MAX_PHASE:
                raise errors.UserError(
                    f"{what}: the schedule's phase offset reaches {np.abs(v).max():.3g} rad "
                    f"(more than {MAX_PHASE:g} rad)"
                )

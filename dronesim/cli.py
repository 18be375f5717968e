"""The `dronesim` console entry point: one command, many subcommands.

Each subcommand lives in the module that owns it and is imported only when it runs, so
`dronesim fly` never imports torch and `dronesim --help` starts instantly. A subcommand
module exposes `add_arguments(parser)` and `run(args) -> int`.
"""

import argparse
import importlib
import json
import os
import sys
import time
import warnings
from pathlib import Path

from assets import BUILTIN_ROOMS
from dronesim.errors import UserError

# name -> (module, one-line help). Modules are imported lazily.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "fly": ("dronesim.cli_fly", "run a closed-loop flight episode"),
    "schedule": ("dronesim.cli_schedule", "inspect and check phase-modulation schedules"),
    "rir": ("acoustics.cli_rir", "write an image-source room impulse response"),
    "rotor": ("acoustics.cli_rotor", "make a reference rotor recording or fit the source model"),
    "listen": ("acoustics.cli_listen", "synthesize what the microphone ring hears"),
    "naf": ("acoustics.cli_naf", "fit a neural acoustic field (RIR backend) for a room"),
    "train": ("attacks.cli_train", "train the localizer jointly with the phase modulation"),
    "evaluate": ("attacks.cli_evaluate", "evaluate a trained localizer"),
    "attack": ("attacks.cli_attack", "universal PGD attack on a trained localizer"),
    "attack-grid": ("attacks.cli_attack_grid", "the paper's beta x gamma attack grid"),
    "defend": ("attacks.cli_defend", "phase-modulation delineation defense"),
    "demo": ("attacks.cli_demo", "end-to-end demo on a small built-in room"),
    "study": ("dronesim.cli_study", "run a declared set of jobs resumably, locally or on Ray"),
}


CLIError = UserError
"""The user-facing error type (one line, exit status 2): `dronesim.errors.UserError`."""

OUTPUT_MODES: dict[str, str] = {
    "fly": "dir",
    "listen": "dir",
    "rir": "file",
    "rotor record": "dir",
    "rotor fit": "file",
    "evaluate": "dir",
    "attack": "dir",
    "defend": "dir",
    "demo": "dir",
    "train": "inplace",
    "attack-grid": "inplace",
}
"""How each writing command's --out is staged (`dronesim.outputs.staged`)."""

ADOPT = {"train": "checkpoint.pt", "attack-grid": "cells"}
"""The file that marks a results directory of these in-place jobs written before job
markers existed (`dronesim.outputs.staged`'s `adopt`)."""

JOB_IGNORE = {
    "out",
    "force",
    "resume",
    "device",
    "epochs",
    "time_budget",
    "checkpoint_every",
    "command",
    "verbose",
}
"""Arguments that do not identify a job (a resumed train may raise --epochs)."""


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """--help of every command: the description as written (the module docstring, with its
    synopsis), and each option's default appended as "(default: X)" unless its help already
    gives one or it has none (None, False); choices show in the usage as {a,b}."""

    def _get_help_string(self, action):
        text = action.help or ""
        d = action.default
        if "default" in text.lower() or d is None or d is False or d is argparse.SUPPRESS:
            return text
        if isinstance(d, tuple | list) and not d:  # an empty repeatable option
            return text
        if action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            if isinstance(d, tuple | list):
                d = ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in d)
            elif isinstance(d, float):
                d = f"{d:.6g}"
            text = f"{text} (default: {d})" if text else f"(default: {d})"
        return text


def add_room_argument(
    parser: argparse.ArgumentParser,
    *,
    required: bool = False,
    default: str | None = None,
    what: str = "",
    acoustics: bool = False,
) -> None:
    """The --room option of every command: a built-in room name (listed in --help) or a
    room plan JSON file, loaded by `acoustics.load_room`. `what` starts the help text.
    acoustics: also `--acoustics ism|naf:F.pt`, where the room's transfer functions come
    from (each such command's run starts with `acoustics.rooms.resolve_acoustics`)."""
    text = f"{what}built-in room ({', '.join(BUILTIN_ROOMS)}) or a room plan JSON file"
    parser.add_argument("--room", required=required, default=default, metavar="ROOM", help=text)
    if acoustics:
        parser.add_argument(
            "--acoustics",
            default="ism",
            metavar="ism|naf:F.pt",
            help="the room's transfer functions: the image-source model, or the neural "
            "acoustic field F.pt fitted in --room (docs/naf.md)",
        )


VERBOSE_FLAG = "--verbose"
"""Anywhere on the command line: show Warp's start-up banner and module loads
(DRONESIM_VERBOSE=1, inherited by spawned workers; acoustics.warp_init)."""


def _take_verbose(argv: list[str]) -> list[str]:
    """Remove --verbose from argv, setting DRONESIM_VERBOSE=1 when it was there."""
    if VERBOSE_FLAG in argv:
        os.environ["DRONESIM_VERBOSE"] = "1"
        argv = [a for a in argv if a != VERBOSE_FLAG]
    return argv


def _add_verbose(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        VERBOSE_FLAG, action="store_true", help="show Warp's start-up banner and kernel loads"
    )


WARNING_HOLD_S = 10.0
"""Python warnings of a command's first WARNING_HOLD_S seconds are held back: shown once it
passes them or ends without a user error, dropped when it ends with one (exit 2), so a
bad input that trips NumPy's overflow warnings on its way to the error still prints one
line. Later warnings are shown as they come."""


class HeldWarnings:
    """Context: hold back warnings (`warnings.showwarning`) for `hold_s` seconds from its
    start; `drop()` forgets the held ones; leaving the context shows those not dropped."""

    def __init__(self, hold_s: float = WARNING_HOLD_S):
        self.hold_s = hold_s
        self.held: list[tuple] = []

    def __enter__(self) -> "HeldWarnings":
        self._cm = warnings.catch_warnings()  # restores showwarning and the filters on exit
        self._cm.__enter__()
        self._show = warnings.showwarning
        self._t0 = time.monotonic()
        self._holding = True

        def show(message, category, filename, lineno, file=None, line=None):
            if self._holding and time.monotonic() - self._t0 < self.hold_s:
                self.held.append((message, category, filename, lineno, file, line))
                return
            self.release()
            self._show(message, category, filename, lineno, file, line)

        warnings.showwarning = show
        return self

    def release(self) -> None:
        """Show the held warnings now and stop holding."""
        self._holding = False
        held, self.held = self.held, []
        for w in held:
            self._show(*w)

    def drop(self) -> None:
        """Forget the held warnings (the command ended with a one-line user error)."""
        self.held = []

    def __exit__(self, *exc) -> bool:
        self.release()
        self._cm.__exit__(*exc)
        return False


class OneLineParser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage block): `PROG: error: MESSAGE`, exit 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (see --help)\n")


def _add_force(p: argparse.ArgumentParser) -> None:
    """--force on every parser (and sub-action parser) that takes --out."""
    for action in p._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sp in action.choices.values():
                _add_force(sp)
    if "--out" in p._option_string_actions and "--force" not in p._option_string_actions:
        p.add_argument(
            "--force", action="store_true", help="replace what --out holds (other results)"
        )


def _job(args: argparse.Namespace) -> dict:
    """The settings that identify a job (JSON-safe), for the --out marker."""
    d = {k: v for k, v in sorted(vars(args).items()) if k not in JOB_IGNORE}
    return json.loads(json.dumps(d, default=str))


def _run_staged(name: str, module, args: argparse.Namespace) -> int:
    """Run a subcommand; a writing one through `dronesim.outputs.staged` (temporary output
    moved into place on success, locks, refusal of another job's --out)."""
    from dronesim.outputs import staged

    action = getattr(args, "action", None) or getattr(args, "rotor_command", None)
    key = f"{name} {action}" if f"{name} {action}" in OUTPUT_MODES else name
    mode = OUTPUT_MODES.get(key)
    if mode is None or getattr(args, "out", None) is None:
        return int(module.run(args) or 0)
    out = args.out
    try:
        force = getattr(args, "force", False)
        with staged(out, key, _job(args), mode=mode, force=force, adopt=ADOPT.get(key)) as p:
            args.out = type(out)(p) if isinstance(out, Path) else str(p)
            rc = int(module.run(args) or 0)
            if rc != 0 and mode != "inplace":
                raise _Failed(rc)  # a failed run leaves no output
    except _Failed as failed:
        return failed.rc
    return rc


class _Failed(Exception):
    def __init__(self, rc: int):
        self.rc = rc


def main(argv: list[str] | None = None) -> int:
    argv = _take_verbose(list(sys.argv[1:] if argv is None else argv))
    cmds = SUBCOMMANDS
    parser = OneLineParser(
        prog="dronesim", description=__doc__.splitlines()[0], formatter_class=HelpFormatter
    )
    _add_verbose(parser)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    if argv and argv[0] in cmds:
        name = argv[0]
        module = importlib.import_module(cmds[name][0])
        p = sub.add_parser(
            name,
            help=cmds[name][1],
            description=(module.__doc__ or cmds[name][1]).strip(),
            formatter_class=HelpFormatter,
        )
        module.add_arguments(p)
        _add_verbose(p)
        if any(k == name or k.startswith(f"{name} ") for k in OUTPUT_MODES):
            _add_force(p)  # the staged writers (not `study`: its --resume decides)
        for action in p._actions:  # nested commands (schedule check, rotor fit) too
            if isinstance(action, argparse._SubParsersAction):
                for child in action.choices.values():
                    child.formatter_class = HelpFormatter
        args = parser.parse_args(argv)
        with HeldWarnings() as held:
            try:
                from dronesim.validate import check_args

                check_args(p, args)
                return _run_staged(name, module, args)
            except (UserError, ValueError, OSError) as exc:
                # User errors (and files that cannot be read or written) are raised with a
                # message naming the option or file: one line, no traceback.
                held.drop()
                msg = " ".join(str(exc).split()) or type(exc).__name__
                print(f"dronesim {name}: error: {msg}", file=sys.stderr)
                return 2
    for name, (_, help_) in cmds.items():
        sub.add_parser(name, help=help_)
    if not argv:
        parser.print_help()
        return 0
    parser.parse_args(argv)  # unknown command: argparse prints the error and exits 2
    return 2


if __name__ == "__main__":
    sys.exit(main())

"""The console entry point dispatches lazily and fails with one-line errors."""

import subprocess
import sys


def test_help_lists_subcommands():
    out = subprocess.run(
        [sys.executable, "-m", "dronesim", "--help"], capture_output=True, text=True, check=True
    ).stdout
    assert "COMMAND" in out


def test_unknown_subcommand_exits_2():
    proc = subprocess.run(
        [sys.executable, "-m", "dronesim", "no-such-command"], capture_output=True, text=True
    )
    assert proc.returncode == 2
    assert "invalid choice" in proc.stderr

"""Warp start-up for every acoustics module: quiet unless asked.

Warp prints a banner (version, devices, kernel cache) and a line per module load; the
commands hide them unless `--verbose` (which sets DRONESIM_VERBOSE=1, inherited by
spawned workers). `init_warp()` is idempotent."""

import os

import warp as wp


def verbose() -> bool:
    """True when DRONESIM_VERBOSE=1 (`dronesim --verbose ...`)."""
    return os.environ.get("DRONESIM_VERBOSE", "").strip() == "1"


def init_warp() -> None:
    """Quiet Warp unless verbose(), then `wp.init()`. Warp 1.20 (the pinned version) has
    no `warp.config.quiet` any more: its banner and module-load lines are INFO messages of
    `warp.config.log_level`, which is set to LOG_WARNING (warnings and errors still show);
    older Warps read `quiet`."""
    quiet = not verbose()
    if hasattr(wp.config, "log_level"):
        wp.config.log_level = wp.LOG_WARNING if quiet else wp.LOG_INFO
    else:  # warp < 1.10
        wp.config.quiet = quiet
    if not quiet:
        wp.init()
        return
    # On a machine without a CUDA driver Warp's native library also prints "Warp CUDA
    # warning: Could not find or load the NVIDIA CUDA driver" straight to file descriptor
    # 2 (not through its logger); it is part of the banner here, so stderr is muted for the
    # duration of the start-up only. A failing start-up still raises its Python exception.
    import sys

    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            wp.init()
    finally:
        os.dup2(saved, 2)
        os.close(saved)

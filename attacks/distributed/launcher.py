"""Launching a data-parallel job on this machine: spawn gloo/NCCL workers, collect rank 0's
result, and stop the job with an error naming the rank that failed or hung."""

from __future__ import annotations

import json
import os
import signal
import socket
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist

from attacks.distributed.core import (
    DEFAULT_TIMEOUT_S,
    init_distributed,
    shutdown,
)


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now (for MASTER_PORT of a local job)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _worker(
    local_rank: int,
    fn: Callable,
    args: tuple,
    world: int,
    port: int,
    backend: str,
    timeout_s: float,
    result_path: str,
    threads: int,
) -> None:
    os.environ.update(
        {
            "MASTER_ADDR": "127.0.0.1",
            "MASTER_PORT": str(port),
            "RANK": str(local_rank),
            "LOCAL_RANK": str(local_rank),
            "WORLD_SIZE": str(world),
            "LOCAL_WORLD_SIZE": str(world),
        }
    )
    if threads > 0:
        torch.set_num_threads(threads)
    ctx = init_distributed(backend, timeout_s)
    try:
        try:
            result = fn(ctx, *args)
        except Exception as exc:
            # Record when and why this rank failed (before the peers notice): the launcher
            # reports the first failure, not the peers' "connection closed" that follows.
            err = {"time": time.time(), "error": f"{type(exc).__name__}: {exc}"}
            path = Path(result_path).with_name(f"error-{local_rank}.json")
            tmp = path.with_suffix(".tmp")  # atomic: the launcher may read it meanwhile
            tmp.write_text(json.dumps(err))
            os.replace(tmp, path)
            raise RuntimeError(
                f"rank {ctx.rank}/{ctx.world_size} failed: {type(exc).__name__}: {exc}\n"
                + traceback.format_exc()
            ) from exc
        if ctx.is_main:
            torch.save(result, result_path)
        if ctx.distributed:
            # Leave together: a rank that tears its gloo pairs down while a peer still uses
            # them makes that peer abort (SIGABRT, "terminate called without an active
            # exception"; seen about 1 run in 8 of tests/attacks/test_distributed_parallel.py).
            dist.barrier()
    except BaseException:
        shutdown(ctx)
        raise
    # Done, and every rank is past the barrier (rank 0's result is saved): leave without
    # tearing the process group down. Its destructors (destroy_process_group, or the
    # interpreter's exit) still aborted a rank now and then after the barrier (SIGABRT,
    # "terminate called without an active exception", 6 setup errors in one suite run of
    # the fourth session), which failed a job whose result was already written.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def _failure_message(tmp: str, processes) -> str:
    """The root cause of a failed local job: a process that exited by itself with a
    non-zero code and left no error record (it died: its peers' errors are consequences),
    else the earliest recorded exception."""
    errors = {}
    for i in range(len(processes)):
        p = Path(tmp) / f"error-{i}.json"
        try:
            errors[i] = json.loads(p.read_text())
        except (OSError, ValueError):  # none (the rank did not raise) or unreadable
            pass
    killed = (-signal.SIGTERM, -signal.SIGKILL)  # stopped by the launcher after a failure
    died = [
        (i, pr.exitcode)
        for i, pr in enumerate(processes)
        if pr.exitcode not in (0, None) and i not in errors and pr.exitcode not in killed
    ]
    if died:
        i, code = died[0]
        return f"distributed job stopped: process {i} exited with code {code}"
    if errors:
        i = min(errors, key=lambda k: errors[k]["time"])
        first = errors[i]["error"].strip().splitlines()[0]
        return f"distributed job stopped: process {i} raised (rank {i} failed: {first})"
    codes = {i: pr.exitcode for i, pr in enumerate(processes)}
    return f"distributed job stopped: exit codes {codes}"


def launch(
    fn: Callable[..., Any],
    nproc: int,
    args: tuple = (),
    backend: str = "gloo",
    timeout_s: float = DEFAULT_TIMEOUT_S,
    threads: int | None = None,
) -> Any:
    """Run fn(ctx, *args) in `nproc` processes on this host (torch.multiprocessing spawn;
    MASTER_ADDR=127.0.0.1 and a free port) and return rank 0's result. fn must be importable
    (a module-level function) and its result picklable by torch.save. If a rank raises or
    exits, the others are stopped and a RuntimeError names it; a rank that hangs makes the
    others' collectives fail after timeout_s. threads: torch threads per worker (default:
    the host's cores / nproc, so N CPU workers do not oversubscribe the cores)."""
    import torch.multiprocessing as mp

    if nproc < 1:
        raise ValueError(f"nproc must be >= 1, got {nproc}")
    if threads is None:
        threads = max(1, (os.cpu_count() or 1) // nproc) if backend == "gloo" else 0
    with tempfile.TemporaryDirectory(prefix="dist-") as tmp:
        res = os.path.join(tmp, "result.pt")
        context = mp.spawn(
            _worker,
            args=(fn, args, nproc, free_port(), backend, timeout_s, res, threads),
            nprocs=nproc,
            join=False,
        )
        try:
            while not context.join():
                pass
        except (mp.ProcessRaisedException, mp.ProcessExitedException) as exc:
            raise RuntimeError(_failure_message(tmp, context.processes)) from exc
        return torch.load(res, weights_only=False) if os.path.exists(res) else None

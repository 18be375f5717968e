"""Warp CPU launches over blocks of a kernel's first dimension, in parallel.

A Warp launch on the CPU runs on one core and releases the GIL, so launches over disjoint
blocks of the first dimension run side by side from a thread pool. The result is the same,
bit for bit, as one launch when every output element is written by one thread (no atomics
across blocks), which is what the callers guarantee.
"""

import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import warp as wp

_POOLS: dict[int, ThreadPoolExecutor] = {}
_WARM: set = set()
"""Call sites (launch's code object, caller's key) that have run once: Warp builds a
kernel's overload and (re)loads its module on first use, which is not thread-safe, so the
first call of each site runs its blocks one after another."""
_WARM_LOCK = threading.Lock()


def cpu_threads() -> int:
    """Threads for the CPU kernels: DRONESIM_CPU_THREADS, else the machine's cores."""
    env = os.environ.get("DRONESIM_CPU_THREADS")
    if env is not None:
        if not env.isdigit() or int(env) < 1:
            raise ValueError(f"DRONESIM_CPU_THREADS must be a positive integer, got {env!r}")
        return int(env)
    return max(1, os.cpu_count() or 1)


def launch_blocks(
    n: int, device, launch: Callable[[int, int], None], threads: int | None = None, key=None
) -> None:
    """launch(a, b) for blocks [a, b) covering range(n): one call on a GPU (or with one
    thread), else one block per CPU thread (`threads`, default `cpu_threads()`), run
    concurrently. `key` distinguishes calls of one site that may instantiate different
    kernel overloads (a dtype): each (site, key) runs its first call's blocks in turn."""
    nthr = cpu_threads() if threads is None else max(1, int(threads))
    nthr = min(nthr, n) if wp.get_device(device).is_cpu else 1
    if nthr <= 1:
        launch(0, n)
        return
    cuts = np.linspace(0, n, nthr + 1).round().astype(int)
    site = (launch.__code__, key)
    if site not in _WARM:
        with _WARM_LOCK:
            if site not in _WARM:
                for a, b in zip(cuts[:-1], cuts[1:], strict=True):
                    if b > a:
                        launch(int(a), int(b))
                _WARM.add(site)
                return
    pool = _POOLS.get(nthr)
    if pool is None:
        pool = _POOLS[nthr] = ThreadPoolExecutor(nthr, thread_name_prefix="warp-cpu")
    futures = [
        pool.submit(launch, int(a), int(b))
        for a, b in zip(cuts[:-1], cuts[1:], strict=True)
        if b > a
    ]
    for f in futures:
        f.result()

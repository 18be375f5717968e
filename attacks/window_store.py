"""Synthesizing a frozen modulation's training windows once: in parallel worker processes,
and on disk so that a resumed run (a later call on the same machine) loads them.

Why. While A is frozen a pose's window is a pure function of the pose (`FrozenWindows`),
so a run synthesizes each pose once, in its first epoch. In a polygon room that first
epoch is the run's cost: the per-pose image trees and their non-uniform FFTs run on the
CPU (10-16 windows/s on one core of the 2-core VM at order 1 in `apartment`, the
shipped model's A / A = 0; ~70/s in one process beside an H100), and a 0.1 m apartment
grid has 37 104 poses (docs/localizer.md, "Shipped model: `apartment_small.pt` of the
fourteenth session"). Two things cut it:
- `DRONESIM_SYNTH_WORKERS=N` (N ≥ 2): the windows of the poses a run will use are
  synthesized up front by N spawned processes, each a single-threaded CPU `MicSynth`
  rebuilt from the run's (`MicSynth.spec`: room, source model, order, bins, theta offset);
- `DRONESIM_WINDOW_STORE=DIR`: they are saved there, one `.npy` per content key (the
  source's spec, the poses with their jitter columns, A, the dtype), written atomically,
  and loaded by any later run with the same key. Runs that share a key (two fine-tunes of
  one model, side by side) take a lock: one synthesizes, the others wait and load.
A window is the period tiled (`MicSynth`'s steady state), so one period per pose is kept
(a third of the window): 131 kB per pose in float32 (4.9 GB for the 0.1 m apartment grid).

Equality: the workers compute on the CPU; a run on the CPU gets exactly the windows it
would synthesize itself (tested); a run on a GPU gets the CPU's float64 computation of the
same windows, equal to the GPU's to float64 rounding before the cast to the model's dtype.
"""

from __future__ import annotations

import hashlib
import multiprocessing
import os
import pickle
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch

from dronesim.constants import P
from dronesim.outputs import process_alive

STORE_VERSION = 1
"""Bumped when what a stored window means changes (the key includes it)."""

CHUNK = 16
"""Poses per worker task (small: the tasks balance across workers, progress is smooth)."""

LOCK_POLL_S = 2.0


def synth_workers() -> int:
    """DRONESIM_SYNTH_WORKERS (default 1: the run synthesizes in its own process)."""
    env = os.environ.get("DRONESIM_SYNTH_WORKERS", "1")
    if not env.isdigit() or int(env) < 1:
        raise ValueError(f"DRONESIM_SYNTH_WORKERS must be a positive integer, got {env!r}")
    return int(env)


def store_dir() -> Path | None:
    """DRONESIM_WINDOW_STORE (default unset: nothing written)."""
    env = os.environ.get("DRONESIM_WINDOW_STORE", "")
    return Path(env) if env else None


def window_key(spec: dict, poses: np.ndarray, amplitudes: np.ndarray, dtype: torch.dtype) -> str:
    """Content key of a set of stored windows: sha256 over the store version, the source's
    spec (pickled), the poses (float64, with any jitter columns), A and the dtype."""
    h = hashlib.sha256()
    h.update(f"v{STORE_VERSION} {dtype} {P}".encode())
    h.update(pickle.dumps(spec, protocol=4))
    h.update(np.ascontiguousarray(poses, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(amplitudes, dtype=np.float64).tobytes())
    return h.hexdigest()[:24]


_WORKER: dict = {}


def _init_worker(spec: dict) -> None:
    os.environ["DRONESIM_CPU_THREADS"] = "1"
    torch.set_num_threads(1)
    from acoustics.synth_torch import MicSynth

    _WORKER["synth"] = MicSynth.from_spec(spec, device="cpu", cache_bytes=0)


def _synthesize_chunk(args) -> np.ndarray:
    poses, amplitudes, dtype_name, keep = args
    synth = _WORKER["synth"]
    with torch.no_grad():
        y = synth(torch.as_tensor(poses), torch.as_tensor(amplitudes))
    return y[..., :keep].to(getattr(torch, dtype_name)).numpy()


def synthesize_parallel(
    spec: dict,
    poses: np.ndarray,
    amplitudes: np.ndarray,
    dtype: torch.dtype,
    workers: int,
    keep: int,
    log: Callable[[str], None] | None = None,
) -> np.ndarray:
    """Windows[..., :keep] (n, nmic, keep) of `poses` for `amplitudes`, in `dtype`,
    synthesized by `workers` spawned CPU processes (MicSynth.from_spec), CHUNK poses a task."""
    poses = np.ascontiguousarray(poses, dtype=np.float64)
    amplitudes = np.ascontiguousarray(amplitudes)  # its own dtype: the run's A exactly
    name = str(dtype).removeprefix("torch.")
    tasks = [(poses[i : i + CHUNK], amplitudes, name, keep) for i in range(0, len(poses), CHUNK)]
    out: list[np.ndarray] = []
    t0 = time.perf_counter()
    ctx = multiprocessing.get_context("spawn")  # CUDA and Warp are not fork-safe
    # one thread per worker in every numeric library (read when they load, so set in the
    # environment the workers are spawned with); the caller's settings come back after
    saved = {k: os.environ.get(k) for k in _THREAD_VARS}
    os.environ.update({k: "1" for k in _THREAD_VARS})
    try:
        pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker,
                                   initargs=(spec,))  # fmt: skip
        with pool:
            for k, part in enumerate(pool.map(_synthesize_chunk, tasks)):
                out.append(part)
                _progress(log, k, len(tasks), len(poses), workers, t0)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return np.concatenate(out) if out else np.zeros((0, 0, keep), dtype=np.float32)


_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def _progress(log, k: int, ntask: int, npose: int, workers: int, t0: float) -> None:
    step = max(1, ntask // 10)
    if log and ((k + 1) % step == 0 or k + 1 == ntask):
        done = min((k + 1) * CHUNK, npose)
        rate = done / max(time.perf_counter() - t0, 1e-9)
        log(f"  windows {done}/{npose} ({workers} workers, {rate:.0f}/s)")


def load_or_make(
    directory: Path | None, key: str, make: Callable[[], np.ndarray],
    log: Callable[[str], None] | None = None,
) -> np.ndarray:  # fmt: skip
    """The stored array `key` from `directory`, else make() (saved there atomically when a
    directory is given). Concurrent callers with one key: the first to take the lock
    makes it, the others wait for the file (a lock whose holder died is taken over)."""
    if directory is None:
        return make()
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"windows-{key}.npy"
    lock = directory / f"windows-{key}.lock"
    waited = False
    while True:
        if path.exists():
            if log:
                log(f"  windows loaded from {path}")
            return np.load(path)
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                holder = int(lock.read_text() or "0")
            except (OSError, ValueError):
                holder = 0
            if holder and not process_alive(holder):
                lock.unlink(missing_ok=True)  # its maker died: take over
                continue
            if log and not waited:
                log(f"  waiting for process {holder or '?'} to synthesize {path.name}")
                waited = True
            time.sleep(LOCK_POLL_S)
            continue
        try:
            os.write(fd, str(os.getpid()).encode())
            os.close(fd)
            if path.exists():  # made between our check and the lock
                continue
            arr = make()
            tmp = directory / f".windows-{key}.{os.getpid()}.tmp.npy"
            np.save(tmp, arr)
            os.replace(tmp, path)
            if log:
                log(f"  windows saved to {path} ({arr.nbytes / 2**30:.2f} GiB)")
            return arr
        finally:
            lock.unlink(missing_ok=True)

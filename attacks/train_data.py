"""What the training loop trains on: the fixed data split, the room's pose grid and the
real signal source (MicSynth), and the store of synthesized windows while A is frozen."""

import os

import numpy as np
import torch

from attacks.evaluate import SignalSource
from dronesim.constants import P


def split_indices(
    poses: np.ndarray, seed: int, fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)
) -> dict[str, np.ndarray]:
    """Fixed train/val/test split of a pose grid (n, 3) by grid *position*: all orientations
    of one (x, y) fall in the same split, so the test set holds positions never seen in
    training. Deterministic in `seed`; returns sorted int64 index arrays."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] != 3 or poses.shape[0] == 0:
        raise ValueError(f"poses must be a non-empty (n, 3) array, got {poses.shape}")
    _, group = np.unique(np.round(poses[:, :2], 6), axis=0, return_inverse=True)
    group = group.reshape(-1)
    ngroup = int(group.max()) + 1
    order = np.random.default_rng(seed).permutation(ngroup)
    n_test = int(round(fractions[2] * ngroup))
    n_val = int(round(fractions[1] * ngroup))
    if ngroup >= 3:
        n_test = max(n_test, 1) if fractions[2] > 0 else 0
        n_val = max(n_val, 1) if fractions[1] > 0 else 0
    n_train = ngroup - n_test - n_val
    if n_train < 1:
        raise ValueError(f"pose grid has {ngroup} positions: too few for split {fractions}")
    part = np.empty(ngroup, dtype=np.int64)
    part[order[:n_train]] = 0
    part[order[n_train : n_train + n_val]] = 1
    part[order[n_train + n_val :]] = 2
    p = part[group]
    return {name: np.flatnonzero(p == k) for k, name in enumerate(("train", "val", "test"))}


def default_mic_array() -> np.ndarray:
    """Microphone positions in the body frame (nmic, 3) [m]: `acoustics.mics.mic_positions`
    of a drone at the origin, in the rotor plane."""
    from acoustics.mics import mic_positions

    return np.asarray(mic_positions(np.zeros(3), 0.0), dtype=np.float64)


def load_room(name_or_path: str):
    """The `Room` for a built-in name or plan path (`acoustics.rooms.load_room`)."""
    from acoustics.rooms import load_room as _load_room

    return _load_room(name_or_path)


def build_signal_source(room, order: int, window: int, device: str = "cpu") -> SignalSource:
    """The real signal source for a room: `acoustics.synth_torch.MicSynth` with the default
    rotor source model."""
    from acoustics.sources import load_default_source_model
    from acoustics.synth_torch import MicSynth

    return MicSynth(room, load_default_source_model(), order, window=window, device=device)


def build_poses(room, spacing: float, norient: int) -> np.ndarray:
    """The room's training pose grid (n, 3) [x, y, yaw] (`acoustics.rooms.pose_grid`)."""
    from acoustics.rooms import pose_grid

    return np.asarray(pose_grid(room, spacing=spacing, norient=norient), dtype=np.float64)


def window_cache_bytes() -> int:
    """Memory cap of `FrozenWindows` [bytes]: DRONESIM_WINDOW_CACHE_GB (default 4)."""
    gb = os.environ.get("DRONESIM_WINDOW_CACHE_GB", "4")
    try:
        value = float(gb)
    except ValueError:
        raise ValueError(f"DRONESIM_WINDOW_CACHE_GB must be a number, got {gb!r}") from None
    if value < 0:
        raise ValueError(f"DRONESIM_WINDOW_CACHE_GB must be >= 0, got {value}")
    return int(value * 2**30)


class FrozenWindows:
    """Synthesized windows of a pose grid, kept while the modulation is frozen.

    With A fixed (the warm-up epochs, or the frozen baseline) each pose's window is a pure
    function of the pose, so it is synthesized once, stored in the model's dtype, and
    reused: every later step costs only the localizer. `windows(idx, amplitudes)` returns
    exactly `synth(poses[idx], amplitudes).to(dtype)` (the synthesis is per pose, so
    batch composition does not change a window; tests/attacks/test_localizer_train.py checks the
    training result is the same with and without). A noisy source (`synth.noise > 0`)
    draws fresh noise each call and is never cached; neither is a grid past `max_bytes`.
    """

    def __init__(
        self, synth, poses_t: torch.Tensor, dtype: torch.dtype, max_bytes: int,
        fill: torch.Tensor | None = None, log=None,
    ):  # fmt: skip
        self.synth, self.poses_t, self.dtype = synth, poses_t, dtype
        self.max_bytes = max_bytes
        self.enabled = not getattr(synth, "noise", 0.0)
        self._key: bytes | None = None
        self._store: dict[int, torch.Tensor] = {}
        self._bytes = 0
        # Bulk mode (`attacks.window_store`): with DRONESIM_SYNTH_WORKERS >= 2 or
        # DRONESIM_WINDOW_STORE set, the windows of the poses `fill` (the run's train and
        # validation poses) are made at once for each A, one period per pose.
        from attacks.window_store import store_dir, synth_workers

        self.workers, self.store_dir = synth_workers(), store_dir()
        bulk = self.workers > 1 or self.store_dir is not None
        self.fill = fill if bulk and fill is not None else None
        self.log = log
        self._dense: torch.Tensor | None = None
        self._row: torch.Tensor | None = None
        self._window = 0

    def windows(self, idx: torch.Tensor, amplitudes: torch.Tensor) -> torch.Tensor:
        """(B, nmic, window) windows of poses_t[idx] for the frozen `amplitudes`."""
        a = amplitudes.detach()
        if not self.enabled:
            return self.synth(self.poses_t[idx], a).to(self.dtype)
        key = a.cpu().numpy().tobytes()
        if key != self._key:
            self._key, self._store, self._bytes = key, {}, 0
            self._dense = self._row = None
            if self.fill is not None:
                self._bulk_fill(a)
        if self._dense is not None:
            rows = self._row[idx.to(self._row.device)]
            if bool((rows >= 0).all()):
                w = self._dense[rows.to(self._dense.device)]
                reps = -(-self._window // w.shape[-1])
                return w.repeat(1, 1, reps)[..., : self._window]
        ids = idx.tolist()
        missing = [i for i in dict.fromkeys(ids) if i not in self._store]
        if missing:
            new = self.synth(self.poses_t[torch.as_tensor(missing, device=idx.device)], a)
            new = new.to(self.dtype)
            if self._bytes + new.numel() * new.element_size() > self.max_bytes:
                fetched = dict(zip(missing, new))  # past the cap: used once, not kept
                return torch.stack([self._store.get(i, fetched.get(i)) for i in ids])
            for i, w in zip(missing, new):
                self._store[i] = w
            self._bytes += new.numel() * new.element_size()
        return torch.stack([self._store[i] for i in ids])

    def clear(self) -> None:
        """Drop the stored windows (A is about to move: they would never be used again)."""
        self._key, self._store, self._bytes = None, {}, 0
        self._dense = self._row = None

    def _bulk_fill(self, a: torch.Tensor) -> None:
        """Make the windows of every pose in `fill` for A = a at once (`window_store`):
        loaded from the store when its key is there, else synthesized (by the worker
        processes when there are several and the source can be rebuilt in them) and saved.
        One period per pose when the source's windows are that period tiled (checked on
        the first pose), else the whole window."""
        from attacks import window_store as ws

        fill = torch.unique(self.fill.to(self.poses_t.device))
        probe = self.synth(self.poses_t[fill[:1]], a).to(self.dtype)
        self._window = probe.shape[-1]
        periodic = self._window >= 2 * P and all(
            torch.equal(probe[..., k : k + P], probe[..., :P].expand_as(probe[..., k : k + P]))
            for k in range(P, self._window - P + 1, P)
        )
        keep = P if periodic else self._window
        nbytes = fill.numel() * probe.shape[1] * keep * probe.element_size()
        if nbytes > self.max_bytes:
            if self.log:
                self.log(
                    f"window store: {fill.numel()} poses need {nbytes / 2**30:.2f} GiB, over "
                    f"DRONESIM_WINDOW_CACHE_GB; synthesizing them as the batches come"
                )
            return
        poses = self.poses_t[fill].detach().cpu().numpy()
        amps = a.detach().cpu().numpy()
        try:
            spec = self.synth.spec()
        except (AttributeError, ValueError):
            spec = None  # not rebuildable elsewhere: synthesized here, not stored

        def make() -> np.ndarray:
            if spec is not None and self.workers > 1:
                return ws.synthesize_parallel(
                    spec, poses, amps, self.dtype, self.workers, keep, log=self.log
                )
            parts = []
            for b in torch.split(fill, ws.CHUNK * 4):
                with torch.no_grad():
                    y = self.synth(self.poses_t[b], a)
                parts.append(y[..., :keep].to(self.dtype).cpu().numpy())
            return np.concatenate(parts)

        if self.log:
            self.log(f"window store: {fill.numel()} poses, {nbytes / 2**30:.2f} GiB")
        if spec is None:
            arr = make()
        else:
            key = ws.window_key(spec, poses, amps, self.dtype)
            arr = ws.load_or_make(self.store_dir, key, make, log=self.log)
        if arr.shape != (fill.numel(), probe.shape[1], keep):
            raise ValueError(f"stored windows have shape {arr.shape}, expected "
                             f"{(fill.numel(), probe.shape[1], keep)}")  # fmt: skip
        dense = torch.from_numpy(np.ascontiguousarray(arr)).to(self.poses_t.device)
        row = torch.full((self.poses_t.shape[0],), -1, dtype=torch.long, device=fill.device)
        row[fill] = torch.arange(fill.numel(), device=fill.device)
        self._dense, self._row = dense, row

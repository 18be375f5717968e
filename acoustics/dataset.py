"""A streaming dataset of (pose, microphone window) over a room's pose grid.

Batches are synthesized on the fly in steady-state periodic mode: the drone's source
signals depend only on the schedule, so their spectrum X on the needed bins is computed
once; per batch only the transfer bins H of each pose are computed (for a shoebox room
or the free field by the batched Warp kernel `_shoebox_transfer`, otherwise through the
rooms contract `acoustics.ism.transfer_functions` per pose), then Y = Σ_s H X (Warp
`_bin_mix`), irFFT and tiling. Nothing is stored unless `cache_dir` is given.

The split is fixed by `seed`: the pose indices are permuted once with that seed and cut
into train / val / test by `fractions`; the order within a split is reshuffled per epoch
(seed + 1 + epoch) when `shuffle`.
"""

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import warp as wp

from acoustics import propagate, synthesis
from acoustics import synth_torch as st
from acoustics.sources import RotorSourceModel
from dronesim.constants import FLIGHT_HEIGHT, NMIC, NMOD, NROTOR, WINDOW, P

SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class DatasetConfig:
    """How a dataset is drawn and synthesized (saved beside a cache as JSON)."""

    order: int = 6
    """order: image-source reflection order."""
    seed: int = 0
    """seed: seed of the split permutation (and of the noise)."""
    fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)
    """fractions: train / val / test shares of the pose grid."""
    batch_size: int = 64
    """batch_size: poses per batch."""
    window: int = WINDOW
    """window: samples per microphone window."""
    noise: float = 0.0
    """noise: white-noise std relative to each clean window's std (σ)."""
    energy_fraction: float = propagate.DEFAULT_ENERGY_FRACTION
    """energy_fraction: energy of the source signals left out by the bin selection."""
    height: float = FLIGHT_HEIGHT
    """height: flight height [m]."""
    shuffle: bool = True
    """shuffle: reshuffle the split's order every epoch."""


def split_indices(n: int, seed: int, fractions=(0.8, 0.1, 0.1)) -> dict[str, np.ndarray]:
    """Disjoint index sets {train, val, test} covering range(n), fixed by `seed`."""
    fr = np.asarray(fractions, dtype=np.float64)
    if fr.shape != (3,) or np.any(fr < 0) or abs(fr.sum() - 1.0) > 1e-9:
        raise ValueError(f"fractions must be three shares ≥ 0 summing to 1, got {fractions}")
    perm = np.random.default_rng(seed).permutation(n)
    cuts = np.round(np.cumsum(fr)[:2] * n).astype(int)
    return dict(zip(SPLITS, np.split(perm, cuts)))


class PoseDataset:
    """Iterable of batches over one split of a room's poses.

    Yields (poses (B, 3) [x, y, yaw], mics (B, NMIC, window)) with output="signals", or
    (poses, H complex (B, S, NMIC, Kb)) with output="transfer", H on `self.bins`: the
    bins to synthesize differentiably with `synth_torch.periodic_propagate_torch`.
    `room=None` is the free field. `poses` defaults to `acoustics.rooms.pose_grid(room)`.
    The drone's schedule is the sine basis with `amplitudes` (4, NMOD) [rad] (zeros: no
    modulation). dtype float32 (throughput) or float64. `cpu_threads` splits the transfer
    kernel's batch over that many CPU cores (Warp runs one CPU launch on one core).
    transfer: how a shoebox room's transfer bins are computed: "direct" (the image sum per
    bin, `propagate.ShoeboxTransfer`), "grid" (the gridded image sum, `acoustics.grid_ism`:
    images × W taps and one FFT per pair, within ~1e-6 of max|H| on CUDA, ~1e-11 on the
    CPU), or "auto" (grid where the bins fit its grid and the work count says it pays,
    `grid_ism.pays`: e.g. `room` at order 6 on the drone's bins, not at order 1; never for
    float64 work on CUDA, whose grid is float32).
    """

    def __init__(
        self,
        room,
        source_model: RotorSourceModel,
        split: str = "train",
        config: DatasetConfig = DatasetConfig(),
        poses: np.ndarray | None = None,
        amplitudes: np.ndarray | None = None,
        output: str = "signals",
        bins: np.ndarray | None = None,
        device: str = "cpu",
        dtype: torch.dtype = torch.float32,
        cache_dir: str | Path | None = None,
        cpu_threads: int = 1,
        transfer: str = "auto",
    ):
        if transfer not in ("auto", "direct", "grid"):
            raise ValueError(f"transfer must be 'auto', 'direct' or 'grid', got {transfer!r}")
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        if output not in ("signals", "transfer"):
            raise ValueError(f"output must be 'signals' or 'transfer', got {output!r}")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        if config.batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {config.batch_size}")
        synthesis.validate_source_model(source_model)
        if poses is None:
            from acoustics.rooms import pose_grid  # lazy: the rooms package

            poses = pose_grid(room)
        poses = np.asarray(poses, dtype=np.float64)
        if poses.ndim != 2 or poses.shape[1] != 3 or poses.shape[0] == 0:
            raise ValueError(f"poses must be a non-empty (n, 3) array, got {poses.shape}")
        self.room = room
        self.model = source_model
        self.split = split
        self.config = config
        self.output = output
        self.device = st.normalize_device(device)
        self.dtype = dtype
        self.all_poses = poses
        self.indices = split_indices(poses.shape[0], config.seed, config.fractions)[split]
        self.amplitudes = (
            np.zeros((NROTOR, NMOD)) if amplitudes is None else np.asarray(amplitudes, float)
        )
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self.epoch = 0
        self.cpu_threads = cpu_threads
        # The drone's spectrum is pose-independent: one period, once.
        x = synthesis.source_signals(synthesis.sine_shaft_angles(self.amplitudes), source_model)
        if bins is None:
            if output == "transfer":  # differentiable use needs the gradient's sidebands
                bins = st.modulation_bins(source_model, self.amplitudes, config.energy_fraction)
            else:
                bins = propagate.select_bins(x, config.energy_fraction)
        self.bins = np.asarray(bins, dtype=np.int64)
        X = np.fft.rfft(x, axis=-1)[:, self.bins][None]
        tdev = dict(dtype=dtype, device=self.device)
        self._x_re = torch.tensor(X.real, **tdev).contiguous()
        self._x_im = torch.tensor(X.imag, **tdev).contiguous()
        self._bins_t = torch.as_tensor(self.bins, device=self.device)
        self._offsets = torch.tensor(np.asarray(source_model.offsets), **tdev)
        self.nsrc_total = NROTOR * source_model.offsets.shape[0]
        self._shoebox = None
        if propagate.is_shoebox(room):
            wpdt = np.float32 if dtype == torch.float32 else np.float64
            self._shoebox = propagate.ShoeboxTransfer(
                room, config.order, dtype=wpdt, device=str(wp.device_from_torch(self.device))
            )
            self._runs = self._shoebox.runs(self.bins)
            self._origin = torch.tensor(self._shoebox.origin, **tdev)
        self._grid = None
        if transfer != "direct":
            from acoustics import grid_ism

            fits = room is not None and grid_ism.supports(room, self.bins, order=config.order)
            if transfer == "grid" and not fits:
                raise ValueError(
                    "transfer='grid' needs a shoebox room and bins whose grid fits "
                    f"{grid_ism._k.GRID_MAX} points (largest bin {int(self.bins.max())})"
                )
            # float64 work keeps float64 accuracy: on CUDA the grid is float32 (~1e-6)
            fits = fits and not (self.device.type == "cuda" and dtype == torch.float64
                                 and transfer == "auto")  # fmt: skip
            if fits:
                gt = grid_ism.GridTransfer(room, config.order)
                mr = grid_ism.grid_size(int(self.bins.max()))
                w = gt.width_on(self.device)
                if transfer == "grid" or grid_ism.pays(gt.nimage, self.bins.size, w, mr):
                    self._grid = gt
        self.transfer_method = "grid" if self._grid is not None else (
            "direct" if self._shoebox is not None else "ism"
        )  # fmt: skip
        self._gen = torch.Generator(device=self.device).manual_seed(config.seed)

    def __len__(self) -> int:
        return -(-self.indices.size // self.config.batch_size)

    def _order(self) -> np.ndarray:
        if not self.config.shuffle:
            return self.indices
        rng = np.random.default_rng(self.config.seed + 1 + self.epoch)
        return self.indices[rng.permutation(self.indices.size)]

    def __iter__(self):
        order = self._order()
        self.epoch += 1
        bs = self.config.batch_size
        for i in range(len(self)):
            idx = order[i * bs : (i + 1) * bs]
            yield self._cached(i, idx) if self.cache_dir else self.batch(idx)

    def _cached(self, i: int, idx: np.ndarray):
        # A cached batch keeps the composition of the epoch that wrote it (poses stored
        # with their data, so a reshuffle never mismatches them).
        path = self.cache_dir / f"{self.split}_{self.output}_{i:06d}.pt"
        if path.exists():
            poses, data = torch.load(path, weights_only=True)
            return poses.to(self.device), data.to(self.device)
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        cfg = self.cache_dir / "config.json"
        if not cfg.exists():
            cfg.write_text(json.dumps(asdict(self.config) | {"bins": self.bins.tolist()}, indent=2))
        poses, data = self.batch(idx)
        torch.save((poses.cpu(), data.cpu()), path)
        return poses, data

    def transfer(self, poses: torch.Tensor) -> torch.Tensor:
        """Transfer bins complex (B, S, NMIC, Kb) for poses (B, 3) on this dataset's bins."""
        h_re, h_im = self._transfer_parts(poses)
        return torch.complex(h_re, h_im)

    def _transfer_parts(self, poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B = poses.shape[0]
        src = st.source_positions_torch(poses, self._offsets, self.config.height)
        mic = st.mic_positions_torch(poses, self.config.height)
        if self._grid is not None:
            H = self._grid(src, mic, self.bins).to(self._complex())
            return H.real.contiguous(), H.imag.contiguous()
        if self._shoebox is None:
            H = [
                propagate.room_transfer(
                    self.room,
                    src[b].cpu().numpy(),
                    mic[b].cpu().numpy(),
                    propagate.bin_freqs(self.bins),
                    self.config.order,
                )
                for b in range(B)
            ]
            H = torch.as_tensor(np.stack(H), device=self.device).to(self._complex())
            return H.real.contiguous(), H.imag.contiguous()
        h_re = torch.zeros(
            (B, self.nsrc_total, NMIC, self.bins.size), dtype=self.dtype, device=self.device
        )
        h_im = torch.zeros_like(h_re)
        with st.torch_stream(self.device):
            self._shoebox.launch(
                st._wp((src - self._origin).contiguous()),
                st._wp((mic - self._origin).contiguous()),
                self._runs,
                st._wp(h_re),
                st._wp(h_im),
                threads=self.cpu_threads,
            )
        return h_re, h_im

    def _complex(self) -> torch.dtype:
        return torch.complex64 if self.dtype == torch.float32 else torch.complex128

    def batch(self, idx: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """One batch for the given pose indices: (poses (B, 3), mics or H)."""
        poses = torch.tensor(self.all_poses[idx], dtype=self.dtype, device=self.device)
        with torch.no_grad():
            if self.output == "transfer":
                return poses, self.transfer(poses)
            y = self.synthesize(*self._transfer_parts(poses))
        return poses, y

    def synthesize(self, h_re: torch.Tensor, h_im: torch.Tensor) -> torch.Tensor:
        """Mic windows (B, NMIC, window) from transfer bins H = h_re + i·h_im (B, S, NMIC, Kb)."""
        B = h_re.shape[0]
        y_re = torch.zeros((B, NMIC, self.bins.size), dtype=self.dtype, device=self.device)
        y_im = torch.zeros_like(y_re)
        with st.torch_stream(self.device):
            st._launch_mix(
                [
                    st._wp(h_re.contiguous()),
                    st._wp(h_im.contiguous()),
                    st._wp(self._x_re),
                    st._wp(self._x_im),
                ],
                False,
                st._wp(y_re),
                st._wp(y_im),
            )
        full = torch.zeros((B, NMIC, P // 2 + 1), dtype=self._complex(), device=self.device)
        full[:, :, self._bins_t] = torch.complex(y_re, y_im)
        y = torch.fft.irfft(full, n=P, dim=-1)
        reps = -(-self.config.window // P)
        y = y.repeat(1, 1, reps)[..., : self.config.window]
        if self.config.noise > 0:
            std = y.std(dim=(1, 2), keepdim=True)
            y = y + self.config.noise * std * torch.randn(
                y.shape, generator=self._gen, dtype=y.dtype, device=y.device
            )
        return y

"""Gridded image sum: shoebox transfer functions on a period's bins in O(images·W + P log P)
per (source, mic) pair instead of O(images·bins).

The steady-state synthesis needs H at the bins k·fs/P of the period P (docs/synthesis.md):

    H[k] = Σ_i a_i e^{-i2πk τ_i/P},   a_i = g_i/(4π d_i),  τ_i = d_i·fs/c  [samples],

a type-1 non-uniform DFT of the images' arrivals folded modulo one period. Here every
image adds a_i·φ(n − x_i) to the W grid points n nearest its delay x_i = τ_i·Mr/P on a grid
of Mr points per period (φ the "exponential of semicircle" kernel, Barnett et al. 2019,
φ(u) = exp(β(sqrt(1 − (2u/W)²) − 1)) on |u| < W/2); the grid's rFFT at bin k is
Σ_i a_i e^{-i2πk τ_i/P} φ̂(k/Mr), so H[k] = G[k]/φ̂(k/Mr). The error is set by the
oversampling σ = Mr/(2·kmax) and W: measured against the direct sum (400 random arrivals,
P = 4096, bins 0..726, the drone's band up to 2.1 kHz; max error relative to max|H|) at
σ = 2.8 (Mr = P): W = 4, 5, ..., 12 give 3.6e-4, 3.0e-5, 3.2e-6, 3.7e-7, 2.4e-8,
2.7e-9, 1.6e-10, 2.0e-11, 1.8e-12 with β/W = 2.4–2.55; at σ = 1.4 (Mr = P/2) W = 7 gives
only 5.1e-5. `grid_size` keeps σ ≥ 2.8; CUDA uses W = 7 (float32 weights and grid, ~1e-6,
are the floor there anyway), the CPU W = 11 in float64.
`tests/acoustics/test_grid_ism.py` checks it against the direct sum
(`shoebox_torch`), values and gradients.

Why: at the image-source order a converged reverberation needs (26 in `room`, ~23 000 images
per pair; docs/naf.md) the direct sum costs images × bins ≈ 1.7·10⁷ complex terms per pair;
gridding costs images × W ≈ 1.6·10⁵ kernel taps plus one FFT of Mr points.

Kernels (`acoustics.grid_kernels`): on CUDA one block per pair accumulates its grid in
shared memory (float32); elsewhere one thread per pair accumulates its own float64 row.
The gradient (`transfer_bins_torch`) is the exact one of the direct sum
(`shoebox_torch.image_sum_grad`): positions enter only through the distances.
"""

from __future__ import annotations

import numpy as np
import torch
import warp as wp

from acoustics import grid_kernels as _k
from acoustics.parallel import launch_blocks
from acoustics.shoebox import shoebox_lattice
from acoustics.warp_init import init_warp
from dronesim.constants import C_SOUND, FS, P

init_warp()

CUDA_WIDTH = 7
"""Kernel taps per image on CUDA (float32 weights and grid: ~1e-6 is the floor there)."""

CUDA_KERNELS = ("fixed", "tables", "lean")
"""The CUDA spreading kernels (`acoustics.grid_kernels`): "fixed" accumulates in int32
fixed point (single-instruction shared atomics, bit-for-bit deterministic), "tables" in
float32 (compare-and-swap atomics; the sum depends on the threads' order at ~1e-7), "lean"
is "fixed" with less work an image (`grid_kernels.lean_snippet`: polynomial taps, a
refined float32 square root, a grid sized to mr; widths 5 and 7)."""

CUDA_KERNEL = "lean"
"""The default of `GridTransfer(kernel=...)`: "lean", 2.5× "fixed" on an H200 at the same
error (docs/benchmarks.md, twenty-second session)."""

CPU_WIDTH = 11
"""Kernel taps per image on the CPU (float64 throughout: 2e-11 at σ = 2.8, so finite
differences and the exact gradient agree)."""

BETA_PER_WIDTH = 2.4
"""The kernel's shape β = BETA_PER_WIDTH·W (the measured optimum at σ ≈ 2.8)."""

GRID_MAX = _k.GRID_MAX
"""Largest grid the CUDA kernel holds (points per period)."""

AXIS_MAX = _k.AXIS_MAX
"""Largest order the CUDA kernel takes."""

SIGMA_MIN = 2.8
"""Smallest oversampling Mr/(2·kmax) `grid_size` accepts."""

CHUNK_BYTES = 1 << 28
"""Grid memory per launch (pairs × Mr × 4 B on CUDA, 8 B on the CPU)."""


def check_grid_points(mr: int, kmax: int, period: int = P) -> int:
    """`mr` as a grid for bins up to `kmax`: period·2^j, at least 64, and oversampling
    Mr ≥ 2·SIGMA_MIN·kmax (a fixed grid makes a bin's value independent of the other bins
    asked for with it: `acoustics.synth_torch.MicSynth`); ValueError otherwise."""
    mr = int(mr)
    if kmax < 0 or kmax > period // 2:
        raise ValueError(f"bins must lie in [0, {period // 2}], got a largest bin of {kmax}")
    ratio = mr / period
    if mr < 64 or not np.isclose(np.log2(ratio), np.round(np.log2(ratio))):
        raise ValueError(f"a grid must be period·2^j points (≥ 64), got {mr} for period {period}")
    if mr < 2.0 * SIGMA_MIN * kmax:
        raise ValueError(
            f"a grid of {mr} points is too coarse for bin {kmax} (needs ≥ "
            f"{2.0 * SIGMA_MIN * kmax:.0f}: oversampling {SIGMA_MIN})"
        )
    return mr


def max_bin(mr: int) -> int:
    """The largest bin a grid of `mr` points serves at oversampling SIGMA_MIN."""
    return int(np.floor(mr / (2.0 * SIGMA_MIN)))


def grid_size(kmax: int, period: int = P) -> int:
    """Grid points per period: period·2^j (j may be negative) with Mr ≥ 2·SIGMA_MIN·kmax,
    at least 64."""
    kmax = int(kmax)
    if kmax < 0 or kmax > period // 2:
        raise ValueError(f"bins must lie in [0, {period // 2}], got a largest bin of {kmax}")
    need = max(64.0, 2.0 * SIGMA_MIN * max(kmax, 1))
    mr = float(period)
    while mr / 2 >= need and (mr / 2).is_integer():
        mr /= 2
    while mr < need:
        mr *= 2
    return int(mr)


def kernel_hat(xi: np.ndarray, width: int, beta: float) -> np.ndarray:
    """Fourier transform ∫ φ(u) e^{-i2πξu} du of the kernel (real, even) at ξ (cycles per
    grid point), by 256-point Gauss–Legendre quadrature on |u| < W/2."""
    xg, wg = np.polynomial.legendre.leggauss(256)
    u, w = xg * width / 2, wg * width / 2
    phi = np.exp(beta * (np.sqrt(np.clip(1.0 - (2.0 * u / width) ** 2, 0.0, None)) - 1.0))
    return (w * phi * np.cos(2.0 * np.pi * np.outer(np.asarray(xi, np.float64), u))).sum(axis=1)


def _wp_device(t: torch.Tensor) -> str:
    return "cpu" if t.device.type == "cpu" else f"cuda:{t.device.index or 0}"


def far_bound(lattice) -> tuple[np.ndarray, int, float]:
    """A pair-independent bound on the far images' Σ|a_i| for sources and mics inside the
    box: (the images' order with the near ones first, how many are near, the bound).

    Along an axis an image of index n lies in [nL, (n+1)L] and the mic in [0, L], so they are
    at least L·max(0, |n| − 1) apart. The 27 images with every |n| ≤ 1 (the source and its
    first reflections) can be as close as the pair itself: "near", summed exactly per pair.
    Every other image is at least its d_min away: Σ_far |g_i|/(4π d_min,i) bounds their sum
    for every pair in the box, so a kernel need not make a pass over all images to set its
    fixed-point quantum (`grid_kernels.lean_snippet`'s `far`)."""
    n = np.asarray(lattice.index)
    near = np.all(np.abs(n) <= 1, axis=1)
    order = np.concatenate([np.flatnonzero(near), np.flatnonzero(~near)])
    gap = np.clip(np.abs(n[~near]) - 1, 0, None) * np.asarray(lattice.size)[None, :]
    dmin = np.sqrt((gap**2).sum(axis=1))
    bound = float(np.sum(np.abs(lattice.gains[~near]) / (4 * np.pi * dmin)))
    return order, int(near.sum()), bound


class GridTransfer:
    """Transfer functions of one shoebox room at one order on a period's bins, gridded.

    `__call__(src (B, S, 3), mic (B, M, 3), bins)` -> complex (B, S, M, K) for tensors in
    room coordinates [m] on any device (CUDA: the shared-memory kernel, complex64, W =
    CUDA_WIDTH, orders ≤ AXIS_MAX, `kernel` one of CUDA_KERNELS; CPU: the row kernel,
    complex128, W = CPU_WIDTH; `width` overrides both).
    Not differentiable (see `transfer_bins_torch`).
    """

    def __init__(
        self,
        room,
        order: int,
        fs: float = FS,
        period: int = P,
        c: float = C_SOUND,
        width: int | None = None,
        kernel: str = CUDA_KERNEL,
    ):
        if width is not None and (not isinstance(width, int) or not 2 <= width <= 16):
            raise ValueError(f"width must be an integer in [2, 16], got {width!r}")
        if kernel not in CUDA_KERNELS:
            raise ValueError(f"kernel must be one of {CUDA_KERNELS}, got {kernel!r}")
        if kernel == "lean" and width is not None and width not in _k.HORNER_DEGREE:
            widths = sorted(_k.HORNER_DEGREE)
            raise ValueError(f"the 'lean' kernel takes widths {widths}, got {width}")
        self.kernel = kernel
        self.room = room
        self.lattice = shoebox_lattice(room, order)
        self.order, self.fs, self.period, self.c = int(order), float(fs), int(period), float(c)
        self.width = width
        self._tables: dict[str, tuple] = {}
        self._hat: dict[tuple, torch.Tensor] = {}

    @property
    def nimage(self) -> int:
        return self.lattice.nimage

    def _arrays(self, wdev: str, near_first: bool = False) -> tuple:
        """The lattice as the device's kernel reads it: (packed indices, float32 g/(4π),
        box) for `_grid_tables` on CUDA, (indices, gains, box) for `_grid_rows`.
        `near_first` (CUDA): the images in `far_bound`'s order, its near ones first."""
        key = (wdev, near_first)
        if key not in self._tables:
            lat = self.lattice
            box = wp.array(lat.size.astype(np.float64), dtype=wp.float64, device=wdev)
            if wdev.startswith("cuda"):
                order = far_bound(lat)[0] if near_first else slice(None)
                n = lat.index[order] + self.order  # 0..2·order per axis
                packed = (n[:, 0] | (n[:, 1] << 8) | (n[:, 2] << 16)).astype(np.int32)
                g = (lat.gains[order] / (4 * np.pi)).astype(np.float32)
                self._tables[key] = (
                    wp.array(packed, dtype=int, device=wdev),
                    wp.array(g, dtype=wp.float32, device=wdev),
                    box,
                )
            else:
                self._tables[key] = (
                    wp.array(lat.index.astype(np.int32).ravel(), dtype=int, device=wdev),
                    wp.array(lat.gains.astype(np.float64), dtype=wp.float64, device=wdev),
                    box,
                )
        return self._tables[key]

    def width_on(self, device) -> int:
        """Kernel taps per image on a torch device."""
        if self.width is not None:
            return self.width
        return CUDA_WIDTH if torch.device(device).type == "cuda" else CPU_WIDTH

    def _inv_hat(self, mr: int, bins: np.ndarray, device, dtype) -> torch.Tensor:
        key = (mr, bins.tobytes(), str(device), dtype)
        if key not in self._hat:
            w = self.width_on(device)
            h = kernel_hat(bins / mr, w, BETA_PER_WIDTH * w)
            self._hat[key] = torch.as_tensor(1.0 / h, dtype=dtype, device=device)
        return self._hat[key]

    def grid(self, src: torch.Tensor, mic: torch.Tensor, mr: int) -> torch.Tensor:
        """The spread grids (B·S·M, mr) for src (B, S, 3), mic (B, M, 3) [m] (room
        coordinates): float32 on CUDA, float64 elsewhere."""
        width = self.width_on(src.device)
        if src.device.type == "cuda":
            if mr > _k.GRID_MAX:
                raise ValueError(f"a grid of {mr} points exceeds the kernel's {_k.GRID_MAX}")
            if self.order > _k.AXIS_MAX:
                raise ValueError(f"order {self.order} exceeds the CUDA kernel's {_k.AXIS_MAX}")
            if self.kernel == "lean":
                kern = _k.lean_kernel(mr, width, BETA_PER_WIDTH * width)
            else:
                kern = _k._grid_fixed if self.kernel == "fixed" else _k._grid_tables
            return self.cuda_grid(kern, src, mic, mr, width)
        pairs, head, tail, wdev = self._launch_args(src, mic, mr, width)
        out = torch.zeros(pairs * mr, dtype=torch.float64)
        wout = wp.from_torch(out)
        args = head + tail  # `_grid_rows` takes no order

        def block(a, b):  # pairs [a, b): disjoint rows, so the threads never collide
            wp.launch(_k._grid_rows, dim=b - a, inputs=[*args, a], outputs=[wout], device=wdev)

        launch_blocks(pairs, wdev, block)
        return out.reshape(pairs, mr)

    def _launch_args(self, src, mic, mr: int, width: int, near_first: bool = False):
        """(pairs, the kernels' inputs before the order: images, gains, box, src, mic, S, M;
        after it: mr, width, beta, scale; the Warp device) for src (B, S, 3), mic (B, M, 3)
        in room coordinates."""
        B, S, M = src.shape[0], src.shape[1], mic.shape[1]
        origin = torch.as_tensor(self.lattice.origin, dtype=torch.float64, device=src.device)
        s = (src.detach().to(torch.float64) - origin).contiguous().reshape(-1)
        m = (mic.detach().to(torch.float64) - origin).contiguous().reshape(-1)
        wdev = _wp_device(src)
        images, gains, box = self._arrays(wdev, near_first)
        scale = self.fs * mr / (self.c * self.period)
        beta = float(BETA_PER_WIDTH * width)
        head = [images, gains, box, wp.from_torch(s), wp.from_torch(m), S, M]
        return B * S * M, head, [mr, width, beta, float(scale)], wdev

    def cuda_grid(self, kern, src, mic, mr: int, width: int, near_first: bool = False):
        """The float32 grids (B·S·M, mr) by the CUDA kernel `kern` (`grid_kernels.spread_kernel`'s
        signature; `grid` passes the shipped one, `benchmarks/grid_ablate.py` its variants)
        with `width` taps, unchecked; `near_first`: the lattice in `far_bound`'s order (for a
        kernel built with its bound)."""
        pairs, head, tail, wdev = self._launch_args(src, mic, mr, width, near_first)
        args = [*head, self.order, *tail]
        out = torch.empty(pairs * mr, dtype=torch.float32, device=src.device)
        with wp.ScopedStream(wp.stream_from_torch(src.device)):
            wp.launch(kern, dim=pairs * _k.BLOCK, block_dim=_k.BLOCK, inputs=args,
                      outputs=[wp.from_torch(out)], device=wdev)  # fmt: skip
        return out.reshape(pairs, mr)

    def __call__(
        self, src: torch.Tensor, mic: torch.Tensor, bins, grid_points: int | None = None
    ) -> torch.Tensor:
        """H on `bins`; `grid_points` fixes the grid (default `grid_size` of the largest
        bin: then a bin's value depends, at the ~1e-6 level, on the largest bin asked)."""
        bins = np.asarray(bins, dtype=np.int64).reshape(-1)
        if bins.size == 0:
            raise ValueError("bins must be non-empty")
        if src.ndim != 3 or src.shape[-1] != 3 or mic.ndim != 3 or mic.shape[-1] != 3:
            raise ValueError(
                f"src must be (B, S, 3) and mic (B, M, 3), got {src.shape}, {mic.shape}"
            )
        if src.shape[0] != mic.shape[0]:
            raise ValueError(f"src and mic batch sizes differ: {src.shape[0]} vs {mic.shape[0]}")
        if bins.min() < 0:
            raise ValueError("bins must be >= 0")
        if grid_points is None:
            mr = grid_size(int(bins.max()), self.period)
        else:
            mr = check_grid_points(grid_points, int(bins.max()), self.period)
        B, S, M = src.shape[0], src.shape[1], mic.shape[1]
        cuda = src.device.type == "cuda"
        cdt = torch.complex64 if cuda else torch.complex128
        out = torch.empty((B, S, M, bins.size), dtype=cdt, device=src.device)
        b0 = int(bins[0])  # contiguous bins (the synthesis's): a slice, not a gather
        idx = (slice(b0, b0 + bins.size) if np.array_equal(bins, np.arange(b0, b0 + bins.size))
               else torch.as_tensor(bins, device=src.device))  # fmt: skip
        inv = self._inv_hat(mr, bins, src.device, torch.float32 if cuda else torch.float64)
        per = max(1, CHUNK_BYTES // ((4 if cuda else 8) * mr * S * M))  # samples per launch
        for lo in range(0, B, per):
            hi = min(B, lo + per)
            g = self.grid(src[lo:hi], mic[lo:hi], mr)
            G = torch.fft.rfft(g, dim=-1)[:, idx] * inv
            out[lo:hi] = G.reshape(hi - lo, S, M, bins.size)
        return out


_CACHE: dict[tuple, GridTransfer] = {}


def grid_transfer(room, order: int, fs: float = FS, period: int = P, c: float = C_SOUND):
    """A cached `GridTransfer` for (room, order, fs, period, c)."""
    key = (id(room), int(order), float(fs), int(period), float(c))
    gt = _CACHE.get(key)
    if gt is None or gt.room is not room:  # (an id reused by a new room)
        gt = _CACHE[key] = GridTransfer(room, order, fs, period, c)
    return gt


def transfer_bins_torch(
    room, src: torch.Tensor, mic: torch.Tensor, bins, order: int,
    c: float = C_SOUND, fs: float = FS, period: int = P, grid_points: int | None = None,
) -> torch.Tensor:  # fmt: skip
    """H (..., S, M, K) on `bins` of the period for src (..., S, 3), mic (..., M, 3) of a
    shoebox room, gridded (no leading axis or one batch axis shared by src and mic);
    complex128 for float64 inputs (complex64 otherwise). Differentiable in src and mic:
    the backward pass is the exact gradient of the direct image sum (the gridded value
    agrees with it to ~1e-6 of max|H|). `grid_points`: as `GridTransfer.__call__`."""
    from acoustics import shoebox_torch

    bins = np.asarray(bins, dtype=np.int64).reshape(-1)
    single = src.ndim == 2
    s3, m3 = (src[None], mic[None]) if single else (src, mic)
    gt = grid_transfer(room, order, fs, period, c)
    cdt = torch.complex128 if src.dtype == torch.float64 else torch.complex64
    k = torch.as_tensor(2.0 * np.pi * bins * fs / (period * c), dtype=src.dtype, device=src.device)

    class _Grid(torch.autograd.Function):
        @staticmethod
        def forward(ctx, s_t, m_t):
            ctx.save_for_backward(s_t, m_t)
            return gt(s_t, m_t, bins, grid_points).to(cdt)

        @staticmethod
        def backward(ctx, grad):
            s_t, m_t = ctx.saved_tensors
            B, S, M = s_t.shape[0], s_t.shape[1], m_t.shape[1]
            with torch.enable_grad():
                s_ = s_t.detach().requires_grad_(True)
                m_ = m_t.detach().requires_grad_(True)
                pos, g = shoebox_torch.image_positions(room, s_.reshape(-1, 3), order)
                pos = pos.reshape(B, S, 1, -1, 3)
                d = torch.linalg.vector_norm(m_[:, None, :, None, :] - pos, dim=-1)
                gd = shoebox_torch.image_sum_grad(
                    d.detach().reshape(B * S * M, -1), g, k, grad.reshape(B * S * M, -1)
                )
                gs, gm = torch.autograd.grad(d, (s_, m_), gd.reshape(d.shape))
            return gs, gm

    h = _Grid.apply(s3, m3)
    return h[0] if single else h


def pays(nimage: int, nbins: int, width: int, mr: int) -> bool:
    """Whether gridding beats the direct sum by the work count per pair: direct ~8 flops
    per (image, bin); gridded ~20 per (image, tap) plus the FFT's ~5·Mr·log2(Mr), with a
    factor 2 in favour of the direct kernel's simpler inner loop."""
    return 8.0 * nimage * nbins > 2.0 * (20.0 * nimage * width + 5.0 * mr * np.log2(mr))


def supports(room, bins, period: int = P, order: int = 0, grid_points: int | None = None) -> bool:
    """True when the gridded path applies: a shoebox room, bins whose grid (`grid_points`,
    default `grid_size`) fits the CUDA kernel's shared memory, and an order within its axis
    tables (≤ AXIS_MAX)."""
    from acoustics.shoebox import is_shoebox

    bins = np.asarray(bins).reshape(-1)
    if bins.size == 0 or room is None or not is_shoebox(room) or int(order) > _k.AXIS_MAX:
        return False
    kmax = int(bins.max())
    if grid_points is not None:
        return int(grid_points) <= _k.GRID_MAX and kmax <= max_bin(grid_points)
    return grid_size(kmax, period) <= _k.GRID_MAX

"""Source signals -> microphone signals: steady-state periodic mode and linear convolution.

Steady state (docs/architecture.md, "Steady state: one product per frequency bin"): every
source signal repeats with period P, so after the room's reverberation has built up each
microphone hears the circular convolution of one period with the RIR folded modulo P,
i.e. per bin k
    Y_m[k] = Σ_s H_sm(k·fs/P) · X_s[k],
X_s the rFFT of one period. One period of y is the irFFT, and the window is that period
tiled. This is exact in steady state, not an approximation.

Only bins where X has energy are needed (`select_bins`): the drone's spectrum sits on the
revolution-rate harmonics and their modulation sidebands. The transfer functions are then
evaluated only on those bins, on runs of contiguous bins (`bin_runs`) so that the phase
e^{-i2πf d/c} advances by one complex multiply per bin (`ShoeboxTransfer`).
"""

import numpy as np
import warp as wp

from acoustics import propagate_kernels as _k
from acoustics.parallel import launch_blocks
from acoustics.shoebox import is_shoebox as is_shoebox  # re-exported
from acoustics.shoebox import shoebox_lattice
from acoustics.warp_init import init_warp
from dronesim.constants import C_SOUND, FS, WINDOW, P

init_warp()

DEFAULT_ENERGY_FRACTION = 1e-10
"""Default energy left out by `select_bins`: the dropped bins hold at most this fraction of
the source signals' energy, so the relative RMS error of each period of x is ≤ 1e-5."""

_WP_FLOAT = {np.float32: wp.float32, np.float64: wp.float64}


def bin_freqs(bins: np.ndarray, fs: float = FS, period: int = P) -> np.ndarray:
    """Frequencies [Hz] of rFFT bins of a period of `period` samples: k·fs/period."""
    return np.asarray(bins, dtype=np.float64) * (fs / period)


def select_bins(
    x: np.ndarray, energy_fraction: float = DEFAULT_ENERGY_FRACTION, period: int = P
) -> np.ndarray:
    """The rFFT bins (sorted int (Kb,)) that hold all but `energy_fraction` of the energy.

    x: one period of the source signals (S, period) (or (period,)). The kept set is the
    smallest set of bins whose left-out energy, summed over sources, is ≤ energy_fraction
    times the total (Parseval: the relative RMS error of the band-limited x is then
    ≤ sqrt(energy_fraction)). energy_fraction = 0 keeps every bin with nonzero energy.
    """
    x = np.atleast_2d(np.asarray(x, dtype=np.float64))
    if x.shape[-1] != period:
        raise ValueError(f"select_bins needs one period ({period} samples), got {x.shape[-1]}")
    if not 0.0 <= energy_fraction < 1.0:
        raise ValueError(f"energy_fraction must be in [0, 1), got {energy_fraction}")
    X = np.fft.rfft(x.reshape(-1, period), axis=-1)
    e = (np.abs(X) ** 2).sum(axis=0)
    # Bins other than DC and Nyquist appear twice in the two-sided spectrum.
    w = np.full(e.shape, 2.0)
    w[0] = 1.0
    if period % 2 == 0:
        w[-1] = 1.0
    e = e * w
    total = e.sum()
    if total == 0.0:
        raise ValueError("source signals are identically zero: no bins carry energy")
    order = np.argsort(e)  # ascending
    dropped = np.cumsum(e[order])
    ndrop = int(np.searchsorted(dropped, energy_fraction * total, side="right"))
    keep = order[ndrop:]
    keep = keep[e[keep] > 0.0]
    return np.sort(keep).astype(np.int64)


def bin_runs(bins: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split sorted bins into runs of consecutive bins: (first bin, column offset, length)."""
    bins = np.asarray(bins, dtype=np.int64)
    if bins.ndim != 1 or bins.size == 0:
        raise ValueError("bins must be a non-empty 1-D array")
    if np.any(np.diff(bins) <= 0):
        raise ValueError("bins must be strictly increasing")
    starts = np.flatnonzero(np.r_[True, np.diff(bins) != 1])
    lengths = np.diff(np.r_[starts, bins.size])
    return bins[starts].astype(np.int32), starts.astype(np.int32), lengths.astype(np.int32)


def bin_chunks(bins: np.ndarray, chunk: int | None = None) -> tuple[np.ndarray, ...]:
    """Runs of consecutive bins cut into chunks of ≤ `chunk` bins (default the kernel's
    CHUNK): (first bin, column offset, length) int32 arrays, one entry per chunk."""
    chunk = int(_k.CHUNK) if chunk is None else chunk
    k0, off, ln = bin_runs(bins)
    starts = [np.arange(0, n, chunk) for n in ln]
    reps = np.array([s.size for s in starts])
    within = np.concatenate(starts)
    ck0 = np.repeat(k0, reps) + within
    coff = np.repeat(off, reps) + within
    clen = np.minimum(np.repeat(ln, reps) - within, chunk)
    return ck0.astype(np.int32), coff.astype(np.int32), clen.astype(np.int32)


def free_field_transfer(src, mic, freqs, c: float = C_SOUND):
    """Free-field transfer functions H = e^{-i2πf d/c}/(4π d) [1/m], d = |src − mic| [m]:
    the project's one free-field Green's function (rooms add images to it, the speaker's
    1 m convention scales it: `attacks.perturbation.free_field_transfer`).

    NumPy in, complex128 NumPy out: src (S, 3), mic (M, 3) (or flat) [m], freqs (F,) [Hz]
    -> (S, M, F). Torch tensors in, a complex tensor out in their dtype and device,
    differentiable in src and mic: src (..., S, 3), mic (..., M, 3) with broadcasting
    leading dims -> (..., S, M, F). c: speed of sound [m/s].
    """
    if type(src).__module__.startswith("torch") or type(mic).__module__.startswith("torch"):
        import torch  # only for torch inputs: the NumPy path stays torch-free

        ref = src if isinstance(src, torch.Tensor) else mic
        src = torch.as_tensor(src, dtype=ref.dtype, device=ref.device)
        mic = torch.as_tensor(mic, dtype=ref.dtype, device=ref.device)
        if not isinstance(freqs, torch.Tensor):
            freqs = torch.as_tensor(np.asarray(freqs, dtype=np.float64))
        f = freqs.detach().to(dtype=ref.dtype, device=ref.device)
        xp, cplx = torch, torch.complex
    else:
        src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
        mic = np.asarray(mic, dtype=np.float64).reshape(-1, 3)
        f = np.asarray(freqs, dtype=np.float64)
        xp, cplx = np, lambda re, im: re + 1j * im
    diff = src[..., :, None, :] - mic[..., None, :, :]
    d = xp.sqrt((diff * diff).sum(-1))[..., None]
    if bool((d <= 0.0).any()):
        raise ValueError("a source coincides with a microphone (distance 0)")
    ph = (-2.0 * np.pi / c) * f * d
    a = 1.0 / (4.0 * np.pi * d)
    return cplx(a * xp.cos(ph), a * xp.sin(ph))


def free_field_periodic_rir(
    src: np.ndarray, mic: np.ndarray, n: int = P, fs: float = FS, c: float = C_SOUND
) -> np.ndarray:
    """Free-field RIRs (S, M, n) as band-limited fractional delays, periodic in n samples.

    rir[l] = D_n(l − τ)/(4π d), τ = d·fs/c, with the periodic sinc (even n)
    D_n(u) = sin(πu) / (n tan(πu/n)), D_n(0) = 1: the band-limited (|f| < fs/2) delay
    by τ, wrapped modulo n. Its n-point DFT at bin k is exactly e^{-i2πkτ/n}/(4πd) =
    H(k·fs/n) for 0 < k < n/2 (at the Nyquist bin its real part), so circular
    convolution with it is the steady-state propagation, and linear convolution agrees
    with it once t ≥ n − 1.
    """
    if n % 2:
        raise ValueError(f"free_field_periodic_rir needs an even length, got {n}")
    src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    mic = np.asarray(mic, dtype=np.float64).reshape(-1, 3)
    d = np.linalg.norm(src[:, None, :] - mic[None, :, :], axis=-1)
    u = np.arange(n, dtype=np.float64) - (d * fs / c)[..., None]
    su = np.sin(np.pi * u)
    tu = n * np.tan(np.pi * u / n)
    near = np.abs(tu) < 1e-12
    D = np.where(near, 1.0, su / np.where(near, 1.0, tu))
    return D / (4.0 * np.pi * d[..., None])


def _f(dtype) -> type:
    dtype = np.dtype(dtype).type
    if dtype not in _WP_FLOAT:
        raise ValueError(f"dtype must be float32 or float64, got {np.dtype(dtype).name}")
    return _WP_FLOAT[dtype]


def mix_bins(H: np.ndarray, X: np.ndarray, device: str = "cpu") -> np.ndarray:
    """Y[b,m,k] = Σ_s H[b,s,m,k]·X[b,s,k] with the Warp kernel `_bin_mix`.

    H complex (B, S, M, Kb); X complex (B, S, Kb) or (1, S, Kb) (shared by the batch).
    Computed in float64 if H is complex128, else float32. Returns complex (B, M, Kb).
    """
    H = np.asarray(H)
    X = np.asarray(X)
    if H.ndim != 4 or X.ndim != 3:
        raise ValueError(f"H must be (B, S, M, Kb) and X (B|1, S, Kb), got {H.shape}, {X.shape}")
    B, S, M, Kb = H.shape
    if X.shape[1:] != (S, Kb) or X.shape[0] not in (1, B):
        raise ValueError(f"X shape {X.shape} does not match H shape {H.shape}")
    ft = np.float64 if H.dtype == np.complex128 else np.float32
    wt = _f(ft)

    def arr(a):
        return wp.array(np.ascontiguousarray(a, dtype=ft), dtype=wt, device=device)

    y_re = wp.zeros((B, M, Kb), dtype=wt, device=device)
    y_im = wp.zeros((B, M, Kb), dtype=wt, device=device)
    wp.launch(
        _k._bin_mix,
        dim=(B, M, Kb),
        inputs=[arr(H.real), arr(H.imag), arr(X.real), arr(X.imag), int(X.shape[0] > 1)],
        outputs=[y_re, y_im],
        device=device,
    )
    return y_re.numpy() + 1j * y_im.numpy()


def periodic_mic_signals(
    x: np.ndarray,
    H: np.ndarray,
    bins: np.ndarray,
    window: int = WINDOW,
    period: int = P,
    device: str = "cpu",
) -> np.ndarray:
    """Steady-state microphone signals from one period of the source signals.

    x: one period of the source signals (S, period) (shared by the batch) or (B, S, period).
    H: transfer functions at the bins, complex (S, M, Kb) or (B, S, M, Kb), at frequencies
    `bin_freqs(bins, period=period)`. bins: sorted rFFT bins (Kb,) (see `select_bins`;
    bins left out are treated as silent). Returns (M, window) or (B, M, window): the
    period of y = irFFT(Σ_s H X) tiled to `window` samples (starting at t = 0).
    """
    x = np.asarray(x, dtype=np.float64)
    H = np.asarray(H)
    bins = np.asarray(bins, dtype=np.int64)
    batched = H.ndim == 4
    if not batched:
        if H.ndim != 3:
            raise ValueError(f"H must be (S, M, Kb) or (B, S, M, Kb), got {H.shape}")
        H = H[None]
    if x.ndim == 2:
        x = x[None]
    if x.ndim != 3 or x.shape[-1] != period:
        raise ValueError(f"x must hold one period of {period} samples per source, got {x.shape}")
    if bins.ndim != 1 or bins.size != H.shape[-1]:
        raise ValueError(f"bins ({bins.size}) must match the last axis of H {H.shape}")
    if bins.size and (bins.min() < 0 or bins.max() > period // 2):
        raise ValueError(f"bins must lie in [0, {period // 2}]")
    if x.shape[1] != H.shape[1]:
        raise ValueError(f"x has {x.shape[1]} sources but H has {H.shape[1]}")
    if window <= 0:
        raise ValueError(f"window must be positive, got {window}")
    X = np.fft.rfft(x, axis=-1)[..., bins]
    Y = mix_bins(H, X.astype(np.complex128 if H.dtype == np.complex128 else np.complex64), device)
    full = np.zeros(Y.shape[:2] + (period // 2 + 1,), dtype=np.complex128)
    full[..., bins] = Y
    y = np.fft.irfft(full, n=period, axis=-1)
    y = tile_period(y, window)
    return y if batched else y[0]


def tile_period(y: np.ndarray, window: int) -> np.ndarray:
    """Repeat a period (..., period) to (..., window) samples starting at t = 0."""
    period = y.shape[-1]
    reps = -(-window // period)
    return np.tile(y, (1,) * (y.ndim - 1) + (reps,))[..., :window]


def linear_mic_signals(x: np.ndarray, rir: np.ndarray, device: str = "cpu") -> np.ndarray:
    """Plain linear convolution y_m[t] = Σ_s (rir_sm * x_s)[t], t = 0..n-1 (Warp kernel).

    x (S, n) source signals from t = 0 (silence before); rir (S, M, L). Returns (M, n)
    float64. The first L − 1 samples hold the transient (the room filling up).
    """
    x = np.asarray(x, dtype=np.float64)
    rir = np.asarray(rir, dtype=np.float64)
    if x.ndim != 2 or rir.ndim != 3 or rir.shape[0] != x.shape[0]:
        raise ValueError(f"x must be (S, n) and rir (S, M, L), got {x.shape}, {rir.shape}")
    y = wp.empty((rir.shape[1], x.shape[1]), dtype=wp.float64, device=device)
    wp.launch(
        _k._linear_conv,
        dim=y.shape,
        inputs=[
            wp.array(np.ascontiguousarray(rir), dtype=wp.float64, device=device),
            wp.array(np.ascontiguousarray(x), dtype=wp.float64, device=device),
        ],
        outputs=[y],
        device=device,
    )
    return y.numpy()


class ShoeboxTransfer:
    """Shoebox (or free-field) transfer functions on bin runs with the Warp kernel.

    Holds the room's image indices and gains (`acoustics.shoebox.shoebox_lattice`, the
    lattice the ISM uses too; the kernels compute the positions from the indices with its
    per-axis formula) on `device`; `__call__` takes Warp arrays
    src (B, S, 3), mics (B, M, 3) in room coordinates and writes H into zeroed Warp arrays
    h_re, h_im (B, S, M, Kb). `room=None` is the free field.

    table=True (default) first tabulates each image's amplitude, delay and unit phase step
    (`_image_table`, 16 B per source–mic–image), then sums on the bin chunks
    (`_table_transfer`: one sincos per image and chunk); table=False fuses both into
    `_shoebox_transfer` (no table memory, one more sincos and the image geometry per chunk).
    """

    def __init__(
        self,
        room,
        order: int,
        fs: float = FS,
        period: int = P,
        c: float = C_SOUND,
        dtype=np.float64,
        device: str = "cpu",
        table: bool = True,
    ):
        self.table = table
        self.wt = _f(dtype)
        self.dtype = np.dtype(dtype).type
        self.device = device
        lat = shoebox_lattice(room, order)
        self.origin = lat.origin
        self.nimage = lat.nimage
        self.nimg = wp.array(lat.index.astype(np.int32), dtype=int, device=device)
        self.gains = wp.array(lat.gains.astype(self.dtype), dtype=self.wt, device=device)
        box = np.r_[lat.size, fs / period / c].astype(self.dtype)
        self.box = wp.array(box, dtype=self.wt, device=device)

    def runs(self, bins: np.ndarray) -> tuple:
        """The bin chunks of `bins` as Warp int arrays (see `bin_chunks`)."""
        return tuple(wp.array(a, dtype=int, device=self.device) for a in bin_chunks(bins))

    def launch(
        self, src: wp.array, mics: wp.array, runs: tuple, h_re, h_im, threads: int = 1
    ) -> None:
        """Launch `_shoebox_transfer` (src and mics already shifted by -origin).

        On the CPU a Warp launch runs on one core; `threads` > 1 splits the batch into
        that many launches on a thread pool (`acoustics.parallel.launch_blocks`).
        """

        def block(a, b):
            sl = slice(a, b)
            s_, m_, hr, hi = src[sl], mics[sl], h_re[sl], h_im[sl]
            if self.table:
                S, M = s_.shape[1], m_.shape[1]
                tab = wp.empty((b - a, S, M, 4 * self.nimage), dtype=self.wt, device=self.device)
                wp.launch(
                    _k._image_table,
                    dim=(b - a, S, M, self.nimage),
                    inputs=[self.nimg, self.gains, self.box, s_, m_],
                    outputs=[tab],
                    device=self.device,
                )
                wp.launch(
                    _k._table_transfer,
                    dim=(b - a, S, M, runs[0].shape[0]),
                    inputs=[tab, *runs],
                    outputs=[hr, hi],
                    device=self.device,
                )
                return
            wp.launch(
                _k._shoebox_transfer,
                dim=(b - a, s_.shape[1], m_.shape[1], runs[0].shape[0]),
                inputs=[self.nimg, self.gains, self.box, s_, m_, *runs],
                outputs=[hr, hi],
                device=self.device,
            )

        launch_blocks(src.shape[0], self.device, block, threads, key=(self.wt, self.table))

    def __call__(self, src: np.ndarray, mics: np.ndarray, bins: np.ndarray) -> np.ndarray:
        """H complex (B, S, M, Kb) for src (B, S, 3) and mics (B, M, 3) [m] (NumPy in/out)."""
        src = np.asarray(src, dtype=np.float64)
        mics = np.asarray(mics, dtype=np.float64)
        if src.ndim != 3 or src.shape[-1] != 3 or mics.ndim != 3 or mics.shape[-1] != 3:
            raise ValueError(
                f"src must be (B, S, 3) and mics (B, M, 3), got {src.shape}, {mics.shape}"
            )
        B, S, _ = src.shape
        M = mics.shape[1]
        Kb = int(np.asarray(bins).size)
        h_re = wp.zeros((B, S, M, Kb), dtype=self.wt, device=self.device)
        h_im = wp.zeros((B, S, M, Kb), dtype=self.wt, device=self.device)

        def arr(a):
            return wp.array((a - self.origin).astype(self.dtype), dtype=self.wt, device=self.device)

        self.launch(arr(src), arr(mics), self.runs(bins), h_re, h_im)
        return h_re.numpy() + 1j * h_im.numpy()


def room_transfer(
    room,
    src: np.ndarray,
    mic: np.ndarray,
    freqs: np.ndarray,
    order: int,
    c: float = C_SOUND,
    device: str = "cpu",
) -> np.ndarray:
    """Room transfer functions complex128 (S, M, F) at `freqs` [Hz]: the one hook.

    `room=None` is the free field; a room goes through the project's image-source model
    `acoustics.ism.transfer_functions` (shoebox and polygon rooms alike).
    """
    if room is None:
        return free_field_transfer(src, mic, freqs, c)
    from acoustics import ism

    return np.asarray(ism.transfer_functions(room, src, mic, freqs, order, c=c, device=device))


def room_transfer_blocks(
    room,
    src: np.ndarray,
    mic: np.ndarray,
    freq_blocks,
    order: int,
    c: float = C_SOUND,
    device: str = "cpu",
) -> list[np.ndarray]:
    """`room_transfer` at each frequency array of `freq_blocks` for one source/mic set,
    equal to one call per block bit for bit; a room's image set is built once
    (`acoustics.ism.transfer_functions_blocks`)."""
    if room is None:
        return [free_field_transfer(src, mic, f, c) for f in freq_blocks]
    from acoustics import ism

    return [
        np.asarray(h)
        for h in ism.transfer_functions_blocks(
            room, src, mic, freq_blocks, order, c=c, device=device
        )
    ]

"""Torch bridge to the synthesis and propagation Warp kernels, and the `MicSynth` module.

`torch.autograd.Function`s wrap the Warp kernels; their backward replays the kernel on a
`wp.Tape` (Warp's own adjoint), so torch gets gradients with respect to shaft angles
(hence the modulation amplitudes), source amplitudes and phases, the transfer bins and
(through the free-field closed form, or `acoustics.ism.transfer_functions_torch` in a
room) the source and microphone positions. Tensors are shared with Warp zero-copy
(`wp.from_torch`), so the same code runs on CPU and CUDA.
"""

import contextlib
import math
import os
from collections import OrderedDict

import numpy as np
import torch
import warp as wp

from acoustics import grid_ism, propagate, synthesis
from acoustics import propagate_kernels as _pk
from acoustics import synthesis_kernels as _sk
from acoustics.parallel import launch_blocks
from acoustics.sources import RotorSourceModel
from acoustics.warp_init import init_warp
from dronesim.constants import (
    C_SOUND,
    FLIGHT_HEIGHT,
    FS,
    HUB_POSITIONS,
    MIC_RADIUS,
    NMIC,
    NMOD,
    NROTOR,
    OMEGA,
    ROTOR_SPIN,
    WINDOW,
    P,
)

init_warp()


def _wp(t: torch.Tensor, grad: torch.Tensor | None = None) -> wp.array:
    """A Warp view of a contiguous tensor; `grad` (same shape) becomes its adjoint."""
    a = wp.from_torch(t.detach().contiguous())
    if grad is not None:
        a.grad = wp.from_torch(grad)
    return a


def torch_stream(device: torch.device):
    """Context that makes Warp launch on torch's current CUDA stream (a no-op on the CPU),
    so Warp kernels and torch ops on shared memory run in order."""
    if torch.device(device).type != "cuda":
        return contextlib.nullcontext()
    return wp.ScopedStream(wp.stream_from_torch(torch.cuda.current_stream(device)))


def normalize_device(device) -> torch.device:
    """torch.device with an explicit CUDA index (Warp needs 'cuda:N')."""
    dev = torch.device(device)
    if dev.type == "cuda" and dev.index is None:
        dev = torch.device("cuda", torch.cuda.current_device())
    return dev


TAPE_ADJOINTS = False
"""True: SourceSignalsFn and BinMixFn take Warp's generated adjoints on a wp.Tape (the
reference, and the baseline of benchmarks/localizer_step.py) instead of the dedicated
adjoint kernels (one thread per output, gradients only where asked)."""


class SourceSignalsFn(torch.autograd.Function):
    """x (NROTOR*nsrc, n) = source_signals(theta (4, n), amps, phases); float64.

    Gradients w.r.t. theta, amps (nsrc, nharm) and phases (nsrc, nharm).
    """

    @staticmethod
    def forward(ctx, theta, amps, phases, spin, harmonics):
        n = theta.shape[1]
        x = torch.zeros((NROTOR * amps.shape[0], n), dtype=torch.float64, device=theta.device)
        arrs = {
            "spin": _wp(spin),
            "harmonics": _wp(harmonics),
            "amps": _wp(amps),
            "phases": _wp(phases),
        }
        nsrc = amps.shape[0]

        def block(a, b):  # rotors [a, b): rows a*nsrc .. b*nsrc of x
            sub = dict(arrs, spin=_wp(spin[a:b]))
            synthesis.launch_source_signals(sub, _wp(theta[a:b]), _wp(x[a * nsrc : b * nsrc]))

        with torch_stream(theta.device):
            launch_blocks(NROTOR, _wp(x).device, block)
        ctx.save_for_backward(theta, amps, phases, spin, harmonics)
        return x

    @staticmethod
    def backward(ctx, gx):
        theta, amps, phases, spin, harmonics = ctx.saved_tensors
        if not (ctx.needs_input_grad[1] or ctx.needs_input_grad[2] or TAPE_ADJOINTS):
            return SourceSignalsFn._grad_theta_only(theta, amps, phases, spin, harmonics, gx)
        g_theta = torch.zeros_like(theta)
        g_amps = torch.zeros_like(amps)
        g_phases = torch.zeros_like(phases)
        arrs = {
            "spin": _wp(spin),
            "harmonics": _wp(harmonics),
            "amps": _wp(amps, g_amps),
            "phases": _wp(phases, g_phases),
        }
        th = _wp(theta, g_theta)
        x = torch.zeros(
            (NROTOR * amps.shape[0], theta.shape[1]), dtype=torch.float64, device=theta.device
        )
        xw = _wp(x, gx.contiguous().clone())
        with torch_stream(theta.device):
            tape = wp.Tape()
            with tape:
                synthesis.launch_source_signals(arrs, th, xw)
            tape.backward()
        return g_theta, g_amps, g_phases, None, None

    @staticmethod
    def _grad_theta_only(theta, amps, phases, spin, harmonics, gx):
        """The adjoint for θ alone (frozen source model): one thread per (rotor, sample)."""
        g_theta = torch.empty_like(theta)
        gx = gx.contiguous()
        nsrc = amps.shape[0]
        ins = [_wp(harmonics), _wp(amps), _wp(phases)]
        dev = _wp(theta).device

        def block(a, b):
            wp.launch(
                _sk._source_signals_grad_theta,
                dim=(b - a, theta.shape[1]),
                inputs=[_wp(spin[a:b]), *ins, _wp(theta[a:b]), _wp(gx[a * nsrc : b * nsrc])],
                outputs=[_wp(g_theta[a:b])],
                device=dev,
            )

        with torch_stream(theta.device):
            launch_blocks(NROTOR, dev, block)
        return g_theta, None, None, None, None


class BinMixFn(torch.autograd.Function):
    """(Y_re, Y_im) (B, M, Kb) of Y = Σ_s H[b,s,m,k] X[bx,s,k] (Warp `_bin_mix`).

    H given as h_re, h_im (B, S, M, Kb), X as x_re, x_im (B|1, S, Kb), all real tensors of
    one dtype (float32 or float64). Gradients w.r.t. H and X.
    """

    @staticmethod
    def forward(ctx, h_re, h_im, x_re, x_im):
        B, S, M, Kb = h_re.shape
        y_re = torch.zeros((B, M, Kb), dtype=h_re.dtype, device=h_re.device)
        y_im = torch.zeros_like(y_re)
        batched = x_re.shape[0] > 1

        def block(a, b):
            xs = slice(a, b) if batched else slice(None)
            arrs = [_wp(h_re[a:b]), _wp(h_im[a:b]), _wp(x_re[xs]), _wp(x_im[xs])]
            _launch_mix(arrs, batched, _wp(y_re[a:b]), _wp(y_im[a:b]))

        with torch_stream(h_re.device):
            launch_blocks(B, _wp(y_re).device, block, key=h_re.dtype)
        ctx.save_for_backward(h_re, h_im, x_re, x_im)
        return y_re, y_im

    @staticmethod
    def backward(ctx, g_yre, g_yim):
        """Dedicated adjoint kernels (one thread per output element, no atomics); the grad
        w.r.t. H only when asked for (the cached transfers of training need none)."""
        if TAPE_ADJOINTS:
            return BinMixFn._tape_backward(ctx, g_yre, g_yim)
        h_re, h_im, x_re, x_im = ctx.saved_tensors
        g_any = g_yre if g_yre is not None else g_yim  # autograd passes at least one
        gyr = (torch.zeros_like(g_any) if g_yre is None else g_yre).contiguous()
        gyi = (torch.zeros_like(g_any) if g_yim is None else g_yim).contiguous()
        batched = int(x_re.shape[0] > 1)
        dev = _wp(h_re).device
        g_hre = g_him = g_xre = g_xim = None
        with torch_stream(h_re.device):
            if ctx.needs_input_grad[2] or ctx.needs_input_grad[3]:
                g_xre, g_xim = torch.empty_like(x_re), torch.empty_like(x_im)

                def xblock(a, b):
                    bs = slice(a, b) if batched else slice(None)
                    wp.launch(
                        _pk._bin_mix_grad_x,
                        dim=(b - a, *x_re.shape[1:]),
                        inputs=[_wp(h_re[bs]), _wp(h_im[bs]), _wp(gyr[bs]), _wp(gyi[bs]), batched],
                        outputs=[_wp(g_xre[a:b]), _wp(g_xim[a:b])],
                        device=dev,
                    )

                launch_blocks(x_re.shape[0], dev, xblock, key=h_re.dtype)
            if ctx.needs_input_grad[0] or ctx.needs_input_grad[1]:
                g_hre, g_him = torch.empty_like(h_re), torch.empty_like(h_im)

                def hblock(a, b):
                    xs = slice(a, b) if batched else slice(None)
                    wp.launch(
                        _pk._bin_mix_grad_h,
                        dim=(b - a, *h_re.shape[1:]),
                        inputs=[
                            _wp(x_re[xs]),
                            _wp(x_im[xs]),
                            _wp(gyr[a:b]),
                            _wp(gyi[a:b]),
                            batched,
                        ],
                        outputs=[_wp(g_hre[a:b]), _wp(g_him[a:b])],
                        device=dev,
                    )

                launch_blocks(h_re.shape[0], dev, hblock, key=h_re.dtype)
        return g_hre, g_him, g_xre, g_xim

    @staticmethod
    def _tape_backward(ctx, g_yre, g_yim):
        """The reference adjoint: Warp's generated adjoint of `_bin_mix`, replayed on a Tape
        (every input's gradient, accumulated with atomics)."""
        ins = ctx.saved_tensors
        grads = [torch.zeros_like(t) for t in ins]
        arrs = [_wp(t, g) for t, g in zip(ins, grads, strict=True)]
        y_re = torch.zeros_like(g_yre if g_yre is not None else g_yim)
        y_im = torch.zeros_like(y_re)
        gre = torch.zeros_like(y_re) if g_yre is None else g_yre.contiguous().clone()
        gim = torch.zeros_like(y_re) if g_yim is None else g_yim.contiguous().clone()
        with torch_stream(y_re.device):
            tape = wp.Tape()
            with tape:
                _launch_mix(arrs, ins[2].shape[0] > 1, _wp(y_re, gre), _wp(y_im, gim))
            tape.backward()
        return tuple(grads)


def _launch_mix(arrs, x_batched: bool, y_re: wp.array, y_im: wp.array) -> None:
    wp.launch(
        _pk._bin_mix,
        dim=y_re.shape,
        inputs=[*arrs, int(x_batched)],
        outputs=[y_re, y_im],
        device=y_re.device,
    )


def sine_theta_torch(amplitudes: torch.Tensor, period: int = P) -> torch.Tensor:
    """θ_i(t) = s_i(Ω t + Σ_τ A_iτ sin(2πτ t fs/P)/τ) (4, period), t = 0..period−1 samples."""
    if amplitudes.shape != (NROTOR, NMOD):
        raise ValueError(f"amplitudes must be ({NROTOR}, {NMOD}), got {tuple(amplitudes.shape)}")
    dt = amplitudes.dtype
    dev = amplitudes.device
    n = torch.arange(period, dtype=dt, device=dev)
    tau = torch.arange(1, NMOD + 1, dtype=dt, device=dev)
    phi = (amplitudes / tau) @ torch.sin(2.0 * math.pi * tau[:, None] * n[None, :] / P)
    spin = torch.tensor(ROTOR_SPIN, dtype=dt, device=dev)[:, None]
    return spin * (OMEGA * n / FS + phi)


def mic_positions_torch(poses: torch.Tensor, height: float = FLIGHT_HEIGHT) -> torch.Tensor:
    """Microphone positions (B, NMIC, 3) [m] for poses (B, 3) [x, y, yaw]; differentiable."""
    a = (
        poses[:, 2:3]
        + 2.0 * math.pi * torch.arange(NMIC, dtype=poses.dtype, device=poses.device) / NMIC
    )
    z = torch.full_like(a, float(height))
    return torch.stack(
        [poses[:, :1] + MIC_RADIUS * torch.cos(a), poses[:, 1:2] + MIC_RADIUS * torch.sin(a), z], -1
    )


def source_positions_torch(
    poses: torch.Tensor, offsets: torch.Tensor, height: float = FLIGHT_HEIGHT
) -> torch.Tensor:
    """Source positions (B, NROTOR*nsrc, 3) [m] (as `mics.drone_source_positions`)."""
    hubs = torch.tensor(HUB_POSITIONS, dtype=poses.dtype, device=poses.device)
    spin = torch.tensor(ROTOR_SPIN, dtype=poses.dtype, device=poses.device)
    bx = (hubs[:, None, 0] + offsets[None, :, 0]).reshape(-1)
    by = (hubs[:, None, 1] + spin[:, None] * offsets[None, :, 1]).reshape(-1)
    bz = offsets[:, 2].repeat(NROTOR)
    cy = torch.cos(poses[:, 2:3])
    sy = torch.sin(poses[:, 2:3])
    x = poses[:, :1] + cy * bx - sy * by
    y = poses[:, 1:2] + sy * bx + cy * by
    return torch.stack([x, y, (height + bz).expand_as(x)], -1)


def modulation_bins(
    model: RotorSourceModel,
    amplitudes: np.ndarray,
    energy_fraction: float = propagate.DEFAULT_ENERGY_FRACTION,
    device: str = "cpu",
    theta_offset: np.ndarray | None = None,
) -> np.ndarray:
    """Bins needed for the drone's signal AND its gradient w.r.t. the modulation amplitudes
    (shaft angles: the sine schedule's plus `theta_offset` (4, P) [rad], if given).

    Bins by energy alone would drop the sidebands at A = 0, where their energy is 0 but
    their derivative is not. ∂x_{r,q}/∂A_rτ = ∂x/∂ψ · s_r sin(2πτt/P)/τ, so the bins keep
    all but `energy_fraction` of the energy of x and, separately, of those 40·nsrc·...
    derivative signals (∂x/∂ψ is the same kernel with amps·h and phases + π/2).
    """
    amplitudes = np.asarray(amplitudes, dtype=np.float64)
    theta = synthesis.sine_shaft_angles(amplitudes, P)
    if theta_offset is not None:
        theta = theta + theta_offset
    x = synthesis.source_signals(theta, model, device)
    deriv = RotorSourceModel(
        offsets=model.offsets,
        harmonics=model.harmonics,
        amps=np.asarray(model.amps) * np.asarray(model.harmonics)[None, :],
        phases=np.asarray(model.phases) + np.pi / 2,
    )
    xd = synthesis.source_signals(theta, deriv, device)  # ∂x/∂ψ (up to sign)
    n = np.arange(P)
    tau = np.arange(1, NMOD + 1)
    basis = np.sin(2.0 * np.pi * np.outer(tau, n) / P) / tau[:, None]  # (NMOD, P)
    dx = (xd[:, None, :] * basis[None]).reshape(-1, P)
    b1 = propagate.select_bins(x, energy_fraction)
    b2 = propagate.select_bins(dx, energy_fraction)
    return np.union1d(b1, b2).astype(np.int64)


def periodic_propagate_torch(
    x: torch.Tensor, h: torch.Tensor, bins: np.ndarray, window: int = WINDOW, period: int = P
) -> torch.Tensor:
    """Steady-state mic signals (B, M, window) from one period x (S, period) or (B, S, period)
    and transfer bins h complex (B, S, M, Kb); differentiable in x and h (Warp `_bin_mix`)."""
    bins_t = torch.as_tensor(np.asarray(bins), dtype=torch.long, device=x.device)
    X = torch.fft.rfft(x, dim=-1)[..., bins_t]
    if X.ndim == 2:
        X = X[None]
    rdt = h.real.dtype
    y_re, y_im = BinMixFn.apply(
        h.real.contiguous(),
        h.imag.contiguous(),
        X.real.to(rdt).contiguous(),
        X.imag.to(rdt).contiguous(),
    )
    B, M = y_re.shape[:2]
    full = torch.zeros(
        (B, M, period // 2 + 1),
        dtype=torch.complex128 if rdt == torch.float64 else torch.complex64,
        device=x.device,
    )
    full[:, :, bins_t] = torch.complex(y_re, y_im)
    y = torch.fft.irfft(full, n=period, dim=-1)
    reps = -(-window // period)
    return y.repeat(1, 1, reps)[..., :window]


def rotor_delay_factors(
    delays: torch.Tensor, bins: np.ndarray, nsrc: int, period: int = P
) -> torch.Tensor:
    """Phase factors complex128 (B, NROTOR*nsrc, Kb) that delay rotor r's sound by
    delays[b, r] samples (fractional allowed; positive: later, a rotor behind its schedule).

    The steady-state signal is `period`-periodic, so a delay is exactly the per-bin factor
    exp(-2πi k d / period) on bin k (a circular shift of that rotor's one period). It delays
    the rotor's whole sound, carrier and modulation; a flown drift of χ samples is an angle
    offset of the carrier alone, which differs from it by the modulation's change over χ
    samples (|φ'| χ / fs rad: 0.3 sample of shaft angle for χ = 16 and |φ'| = 4 rad/s).
    Sources are rotor-major (`source_positions_torch`)."""
    d = torch.as_tensor(delays, dtype=torch.float64)
    if d.ndim != 2 or d.shape[1] != NROTOR:
        raise ValueError(f"rotor delays must be (B, {NROTOR}) samples, got {tuple(d.shape)}")
    if not torch.isfinite(d).all():
        raise ValueError("rotor delays must be finite")
    k = torch.as_tensor(np.asarray(bins), dtype=torch.float64, device=d.device)
    angle = -2 * math.pi * d[:, :, None] * k / period
    return torch.polar(torch.ones_like(angle), angle).repeat_interleave(nsrc, dim=1)


TRANSFER_BLOCK = 256
"""MicSynth computes transfer bins in aligned blocks of this many bins (a multiple of the
Warp kernels' CHUNK): a bin's value is then a function of the pose and its block only."""


def canonical_bins(bins: np.ndarray, block: int = TRANSFER_BLOCK) -> np.ndarray:
    """Every bin of the aligned blocks [j·block, (j+1)·block) that `bins` touch, sorted
    (int64). Computing transfers on these makes each bin's value independent of which other
    bins were asked for (the kernels' recurrences start at a run's first bin)."""
    bins = np.asarray(bins, dtype=np.int64)
    if bins.size == 0:
        return bins
    starts = np.unique(bins // block) * block
    return (starts[:, None] + np.arange(block)[None, :]).reshape(-1)


def block_transfer(room, src: np.ndarray, mic: np.ndarray, bins: np.ndarray, order: int,
                   device: str = "cpu") -> np.ndarray:  # fmt: skip
    """H complex128 (S, M, len(bins)) on `bins`, sorted and a union of aligned TRANSFER_BLOCK
    blocks (`canonical_bins`, possibly cut at the end), one `room_transfer` grid per block
    with the pose's image set built once (`propagate.room_transfer_blocks`): a bin's value
    depends only on the pose and its block."""
    blocks = np.split(bins, np.flatnonzero(np.diff(bins // TRANSFER_BLOCK)) + 1)
    freqs = [propagate.bin_freqs(blk) for blk in blocks]
    out = propagate.room_transfer_blocks(room, src, mic, freqs, order, device=device)
    return np.concatenate(out, axis=-1)


TRANSFER_PATHS = ("auto", "ism", "shoebox", "grid", "field")
"""MicSynth's transfer paths: "ism" per pose (`block_transfer`, any room); "shoebox" the
direct image sum batched over poses (`propagate.ShoeboxTransfer`, float64); "grid" the
gridded image sum batched (`acoustics.grid_ism`; float32 on CUDA, ~1e-6 of max|H|);
"field" a neural field's room (`acoustics.naf.FieldRoom`) batched through the field;
"auto" picks by `choose_transfer_path`."""

SYNTH_GRID_POINTS = grid_ism.GRID_MAX
"""The fixed grid of MicSynth's gridded paths (points per period): the CUDA kernel's
largest, serving bins up to GRID_KMAX (4.28 kHz at 12 kHz; the drone's band ends near
2.1 kHz). Fixed so that a bin's value does not depend on the largest bin asked with it."""

GRID_KMAX = grid_ism.max_bin(SYNTH_GRID_POINTS)
"""Largest bin the gridded paths compute (oversampling 2.8, `grid_ism.SIGMA_MIN`); bins
above take the direct sum."""

GRID_PAYS_BINS = 768
"""Bins per pair assumed when `choose_transfer_path` weighs the gridded against the direct
sum (three canonical blocks: the drone's band)."""


def choose_transfer_path(room, order: int, device: torch.device, path: str = "auto") -> str:
    """The transfer path of a MicSynth (TRANSFER_PATHS), checked against the room. "auto":
    a neural field's room takes "field" where its room is a shoebox or its residual is
    computed bin by bin on a fixed grid (`residual_per_bin`: the modelled tail), on the
    CPU too (1.9 against 2.2 s per pose of the `room` field by "ism" on the 2-core VM),
    "ism" otherwise (a learned polygon field: per block, bit for bit as `block_transfer`);
    on CUDA a shoebox takes "grid" where the work count says the gridded sum pays at this
    order (`grid_ism.pays`: from order 5 in `room`) and "shoebox" otherwise; everything
    else (shoeboxes on the CPU, polygon rooms) "ism"."""
    from acoustics.naf import is_field_room

    field = is_field_room(room)
    shoebox = room is None or (not field and propagate.is_shoebox(room))
    if path in ("shoebox", "grid") and not shoebox:
        name = getattr(room, "name", room)
        raise ValueError(f"transfer_path {path!r} needs a rectangular ISM room, not {name!r}")
    if path == "grid" and room is None:
        raise ValueError("transfer_path 'grid' needs a room (the free field has no images)")
    if path == "grid" and int(order) > grid_ism.AXIS_MAX:
        raise ValueError(f"transfer_path 'grid' takes orders ≤ {grid_ism.AXIS_MAX}, got {order}")
    if path == "field" and not field:
        raise ValueError("transfer_path 'field' needs a neural field's room (naf:F.pt)")
    if path == "field" and not (
        propagate.is_shoebox(room.field.room) or getattr(room.field, "residual_per_bin", False)
    ):
        raise ValueError(
            "transfer_path 'field' needs a field in a shoebox room or one whose residual is "
            "per bin (acoustics.tail); a learned polygon field takes 'ism'"
        )
    if path != "auto":
        return path
    if field:
        per_bin = getattr(room.field, "residual_per_bin", False)
        return "field" if per_bin or propagate.is_shoebox(room.field.room) else "ism"
    if torch.device(device).type != "cuda":
        return "ism"
    if not shoebox:
        return "ism"
    if room is not None and int(order) <= grid_ism.AXIS_MAX:
        from acoustics.shoebox import shoebox_lattice

        nimage = shoebox_lattice(room, order).nimage
        w = grid_ism.CUDA_WIDTH
        if grid_ism.pays(nimage, GRID_PAYS_BINS, w, SYNTH_GRID_POINTS):
            return "grid"
    return "shoebox"


DEFAULT_CACHE_BYTES = 2 << 30
"""Default cap of MicSynth's per-pose transfer cache [bytes] (2 GiB); the environment
variable DRONESIM_SYNTH_CACHE_GB overrides it (a training grid whose transfers fit in
memory then computes them once instead of every epoch)."""


def default_cache_bytes() -> int:
    """DRONESIM_SYNTH_CACHE_GB [GiB] if set, else DEFAULT_CACHE_BYTES."""
    env = os.environ.get("DRONESIM_SYNTH_CACHE_GB")
    if env is None:
        return DEFAULT_CACHE_BYTES
    try:
        gb = float(env)
    except ValueError:
        gb = -1.0
    if not (gb >= 0 and math.isfinite(gb)):
        raise ValueError(f"DRONESIM_SYNTH_CACHE_GB must be a size in GiB >= 0, got {env!r}")
    return int(gb * (1 << 30))


class MicSynth(torch.nn.Module):
    """Differentiable microphone signals of the drone for poses and a sine-basis schedule.

    forward(poses (B, 3) [x, y, yaw], amplitudes (4, NMOD) [rad]) -> (B, NMIC, window):
    θ_i(t) = s_i(Ω t + Σ_τ A_iτ sin(2πτ t fs/P)/τ) over one period, the source signals
    (Warp), their spectra on the needed bins (`modulation_bins`, recomputed when the
    amplitudes change), times the per-pose cached transfer bins, irFFT, tiled. Gradients
    flow to `amplitudes`, `source_amps`, `source_phases` (nn.Parameters, frozen by
    default) and, when `poses.requires_grad`, to the poses through the source and
    microphone positions (free field analytic; a room needs
    `acoustics.ism.transfer_functions_torch`). `noise` = σ adds white noise of std
    σ·std(clean) per sample (seeded generator).
    """

    def __init__(
        self,
        room,
        source_model: RotorSourceModel,
        order: int,
        window: int = WINDOW,
        device: str = "cpu",
        height: float = FLIGHT_HEIGHT,
        noise: float = 0.0,
        seed: int = 0,
        energy_fraction: float = propagate.DEFAULT_ENERGY_FRACTION,
        bins: np.ndarray | None = None,
        cache_bytes: int | None = None,
        transfer_path: str = "auto",
    ):
        super().__init__()
        if transfer_path not in TRANSFER_PATHS:
            raise ValueError(
                f"transfer_path must be one of {', '.join(TRANSFER_PATHS)}, got {transfer_path!r}"
            )
        synthesis.validate_source_model(source_model)
        if noise < 0:
            raise ValueError(f"noise σ must be ≥ 0, got {noise}")
        if window <= 0:
            raise ValueError(f"window must be positive, got {window}")
        self.room = room
        self.model = source_model
        self.order = order
        self.window = window
        self.device = normalize_device(device)
        self._wp_device = str(wp.device_from_torch(self.device))
        self.transfer_path = choose_transfer_path(room, order, self.device, transfer_path)
        self._shoebox = None
        self._grid = None
        self.height = height
        self.noise = noise
        self.energy_fraction = energy_fraction
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        f64 = dict(dtype=torch.float64, device=self.device)
        self.source_amps = torch.nn.Parameter(
            torch.tensor(np.asarray(source_model.amps), **f64), requires_grad=False
        )
        self.source_phases = torch.nn.Parameter(
            torch.tensor(np.asarray(source_model.phases), **f64), requires_grad=False
        )
        self.register_buffer("spin", torch.tensor(ROTOR_SPIN, **f64))
        self.register_buffer("harmonics", torch.tensor(np.asarray(source_model.harmonics), **f64))
        self.register_buffer("offsets", torch.tensor(np.asarray(source_model.offsets), **f64))
        self.fixed_bins = None if bins is None else np.asarray(bins, dtype=np.int64)
        self._bins_key = None
        self._bins = None
        # Per-pose transfer bins, least recently used first. Bounded: at full bandwidth one
        # pose holds 64 x 8 x 2049 complex128 = 17 MB, so a training grid of a few thousand
        # poses would exhaust memory (an unbounded cache was OOM-killed at 23 GB).
        self.cache_bytes = default_cache_bytes() if cache_bytes is None else int(cache_bytes)
        self._cache: OrderedDict[tuple, tuple[np.ndarray, torch.Tensor]] = OrderedDict()
        self._cache_used = 0
        self.theta_offset: np.ndarray | None = None

    def spec(self) -> dict:
        """What rebuilds this source in another process (`from_spec`): the room, the source
        model with the current `source_amps` / `source_phases`, the order, window, height,
        bins and the theta offset; picklable. Refused with noise (its draws are this
        process's generator's)."""
        if self.noise > 0:
            raise ValueError("a noisy MicSynth cannot be rebuilt elsewhere (its noise draws)")
        return {
            "room": self.room,
            "source_model": self.current_source_model(),
            "order": self.order,
            "window": self.window,
            "height": self.height,
            "energy_fraction": self.energy_fraction,
            "bins": self.fixed_bins,
            "theta_offset": self.theta_offset,
        }

    def current_source_model(self) -> RotorSourceModel:
        """The rotor source model with the current `source_amps` / `source_phases` (copies)."""
        return RotorSourceModel(
            offsets=np.asarray(self.model.offsets),
            harmonics=np.asarray(self.model.harmonics),
            amps=self.source_amps.detach().cpu().numpy().copy(),
            phases=self.source_phases.detach().cpu().numpy().copy(),
        )

    @classmethod
    def from_spec(cls, spec: dict, device: str = "cpu", cache_bytes: int | None = None):
        """The MicSynth of `spec()` on `device` (transfer path chosen for that device)."""
        synth = cls(
            spec["room"],
            spec["source_model"],
            spec["order"],
            window=spec["window"],
            device=device,
            height=spec["height"],
            energy_fraction=spec["energy_fraction"],
            bins=spec["bins"],
            cache_bytes=cache_bytes,
        )
        synth.set_theta_offset(spec["theta_offset"])
        return synth

    def set_theta_offset(self, offset: np.ndarray | None) -> None:
        """Add `offset` (NROTOR, P) [rad, signed shaft angle] to the schedule's shaft angles
        of every later forward (None: none): the flown rotors' periodic deviation from the
        schedule (`attacks.train.flown_ripple`). It is data, not a function of the
        amplitudes: their gradient ignores how the ripple would change with them."""
        if offset is not None:
            offset = np.asarray(offset, dtype=np.float64)
            if offset.shape != (NROTOR, P) or not np.isfinite(offset).all():
                raise ValueError(f"theta offset must be finite ({NROTOR}, {P}) [rad]")
        self.theta_offset = offset
        self._bins_key = None

    def bins_for(self, amplitudes: torch.Tensor) -> np.ndarray:
        """The rFFT bins used for these modulation amplitudes (cached per amplitude value)."""
        if self.fixed_bins is not None:
            return self.fixed_bins
        a = amplitudes.detach().cpu().numpy()
        off = self.theta_offset
        key = a.tobytes() + (b"" if off is None else off.tobytes())
        if key != self._bins_key:
            model = self.current_source_model()
            # On this module's device: the source-signal kernel is the cost of a step
            # whose amplitudes changed (a paper-size epoch spent 56 of 65 s in it on the CPU).
            self._bins = modulation_bins(
                model, a, self.energy_fraction, device=self._wp_device, theta_offset=off
            )
            self._bins_key = key
        return self._bins

    def transfer(self, poses: torch.Tensor, bins: np.ndarray | None = None) -> torch.Tensor:
        """Transfer bins complex128 (B, S, NMIC, Kb) of the drone's sources to its mics.

        bins default to those of the last forward (or of the unmodulated drone). Cached
        per pose unless poses require grad (then computed differentiably each call).
        """
        if poses.ndim != 2 or poses.shape[1] != 3:
            raise ValueError(f"poses must be (B, 3) [x, y, yaw], got {tuple(poses.shape)}")
        if bins is None:
            bins = (
                self._bins
                if self._bins is not None
                else self.bins_for(torch.zeros(NROTOR, NMOD, dtype=torch.float64))
            )
        bins = np.asarray(bins, dtype=np.int64)
        freqs = propagate.bin_freqs(bins)
        src = source_positions_torch(poses.to(torch.float64), self.offsets, self.height)
        mic = mic_positions_torch(poses.to(torch.float64), self.height)
        if poses.requires_grad:
            return self._transfer_diff(src, mic, freqs)
        keys = [tuple(np.round(p.astype(np.float64), 12)) for p in poses.detach().cpu().numpy()]
        entries: list = [None] * len(keys)
        missing = []
        for b, key in enumerate(keys):
            cached = self._cache.get(key)
            if cached is not None:
                self._cache.move_to_end(key)
                if np.all(np.isin(bins, cached[0])):
                    entries[b] = cached
                    continue
            missing.append(b)
        # Transfers are computed on whole aligned blocks of bins (`canonical_bins`): the
        # fast paths (phasor recurrences from a run's first bin, the NUFFT's grid) give a
        # bin a value that depends on which other bins are computed with it, so a pose's
        # entry would depend on the history of the cache, and a training run resumed in a
        # fresh process (empty cache) would drift from an uninterrupted one.
        if missing and self.transfer_path != "ism":
            # One batched computation on this device for every pose not cached.
            full = canonical_bins(bins)
            H = self._batched_transfer(src[missing].detach(), mic[missing].detach(), full)
            for j, b in enumerate(missing):
                # a copy, not a view: an evicted pose must free its memory (views would
                # keep their whole batch alive: an OOM on an H100 when the bins moved)
                entries[b] = (full, H[j].clone())
                self._remember(keys[b], entries[b])
        elif missing:
            for b in missing:
                # Only the blocks not cached yet (the modulation's bins move a little with
                # every step of A), merged into the pose's entry in bin order.
                cached = self._cache.get(keys[b])
                new = canonical_bins(bins if cached is None else np.setdiff1d(bins, cached[0]))
                if cached is not None:
                    new = np.setdiff1d(new, cached[0])
                H = torch.as_tensor(
                    self._room_blocks(
                        src[b].detach().cpu().numpy(), mic[b].detach().cpu().numpy(), new
                    ),
                    dtype=torch.complex128,
                    device=self.device,
                )
                if cached is not None:
                    allb = np.concatenate([cached[0], new])
                    order = np.argsort(allb, kind="stable")
                    idx = torch.as_tensor(order, device=self.device)
                    new, H = allb[order], torch.cat([cached[1], H], dim=-1)[..., idx]
                entries[b] = (new, H)
                self._remember(keys[b], entries[b])
        out = []
        for need, H in entries:
            cols = torch.as_tensor(np.searchsorted(need, bins), device=self.device)
            out.append(H[..., cols])
        return torch.stack(out).to(torch.complex128)

    def _room_blocks(self, src: np.ndarray, mic: np.ndarray, bins: np.ndarray) -> np.ndarray:
        """H complex128 (S, NMIC, len(bins)) for src (S, 3), mic (NMIC, 3) [m] on `bins`, a
        union of whole TRANSFER_BLOCK blocks, one `room_transfer` grid per block: a bin's
        value depends only on the pose and its block. The pose's image set is built once for
        all its blocks (`propagate.room_transfer_blocks`)."""
        device = self._wp_device if self.room is not None else "cpu"
        return block_transfer(self.room, src, mic, bins, self.order, device)

    def _batched_transfer(self, src: torch.Tensor, mic: torch.Tensor, bins: np.ndarray):
        """H (n, S, NMIC, Kb) for src (n, S, 3), mic (n, NMIC, 3) [m] on `bins` (canonical),
        batched on this device by the chosen path. "grid" and "field" compute the bins up
        to GRID_KMAX on the fixed SYNTH_GRID_POINTS grid and the rest by the direct sum,
        so a bin's value depends on the pose alone (as `canonical_bins` ensures for the
        other paths); on CUDA their float32 values are kept as complex64."""
        if self.transfer_path == "shoebox":
            return self._shoebox_transfer(src, mic, bins)
        low, high = bins[bins <= GRID_KMAX], bins[bins > GRID_KMAX]
        parts = []
        with torch.no_grad():
            if self.transfer_path == "field":
                field = self.room.field
                if field.basis.device != self.device:
                    field.to(self.device)
                if propagate.is_shoebox(field.room):
                    if low.size:
                        parts.append(field(src, mic, low, grid_points=SYNTH_GRID_POINTS))
                    blocks = [high] if high.size else []
                    parts += [field(src, mic, blk) for blk in blocks]
                else:  # a polygon's geometry per pose (`block_transfer`: its image tree
                    # once, one canonical block a grid), the residual (per bin on a fixed
                    # grid: `residual_per_bin`) once for every pose and bin
                    hg = torch.stack([
                        torch.as_tensor(block_transfer(
                            field.room, s.cpu().numpy(), m.cpu().numpy(), bins, field.geo_order,
                            self._wp_device), device=self.device)
                        for s, m in zip(src, mic, strict=True)
                    ])  # fmt: skip
                    parts.append(hg + field.residual(src, mic, bins).to(hg.dtype))
            else:
                if self._grid is None:
                    self._grid = grid_ism.GridTransfer(self.room, self.order)
                if low.size:
                    parts.append(self._grid(src, mic, low, grid_points=SYNTH_GRID_POINTS))
                if high.size:
                    parts.append(self._shoebox_transfer(src, mic, high))
        dtype = torch.complex64 if self.device.type == "cuda" else torch.complex128
        return torch.cat([h.to(dtype) for h in parts], dim=-1)

    def _shoebox_transfer(self, src: torch.Tensor, mic: torch.Tensor, bins: np.ndarray):
        """H complex128 (n, S, NMIC, Kb) of a shoebox (or the free field) for src (n, S, 3)
        and mic (n, NMIC, 3) [m] by `propagate.ShoeboxTransfer` on this device."""
        if self._shoebox is None:
            self._shoebox = propagate.ShoeboxTransfer(
                self.room, self.order, dtype=np.float64, device=self._wp_device
            )
            self._shoebox_origin = torch.tensor(
                self._shoebox.origin, dtype=torch.float64, device=self.device
            )
        shape = (src.shape[0], src.shape[1], mic.shape[1], bins.size)
        h_re = torch.zeros(shape, dtype=torch.float64, device=self.device)
        h_im = torch.zeros_like(h_re)
        with torch_stream(self.device):
            self._shoebox.launch(
                _wp((src - self._shoebox_origin).contiguous()),
                _wp((mic - self._shoebox_origin).contiguous()),
                self._shoebox.runs(bins),
                _wp(h_re),
                _wp(h_im),
            )
        return torch.complex(h_re, h_im)

    def _remember(self, key: tuple, entry: tuple[np.ndarray, torch.Tensor]) -> None:
        """Cache `entry` for pose `key`, evicting least recently used poses past the cap."""
        old = self._cache.pop(key, None)
        if old is not None:
            self._cache_used -= old[1].numel() * old[1].element_size()
        size = entry[1].numel() * entry[1].element_size()
        if size > self.cache_bytes:
            return
        while self._cache and self._cache_used + size > self.cache_bytes:
            _, (_, dropped) = self._cache.popitem(last=False)
            self._cache_used -= dropped.numel() * dropped.element_size()
        self._cache[key] = entry
        self._cache_used += size

    def _transfer_diff(
        self, src: torch.Tensor, mic: torch.Tensor, freqs: np.ndarray
    ) -> torch.Tensor:
        f = torch.as_tensor(freqs, dtype=torch.float64, device=self.device)
        if self.room is None:
            return propagate.free_field_transfer(src, mic, f, C_SOUND)
        from acoustics import ism

        return torch.stack(
            [
                ism.transfer_functions_torch(self.room, src[b], mic[b], f, self.order)
                for b in range(src.shape[0])
            ]
        )

    def source_signals(
        self,
        amplitudes: torch.Tensor,
        source_amps: torch.Tensor | None = None,
        source_phases: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """One period of the source signals (NROTOR*nsrc, P) [Pa·m]; differentiable.

        source_amps / source_phases (nsrc, nharm) override the module's parameters.
        """
        theta = sine_theta_torch(amplitudes.to(device=self.device, dtype=torch.float64))
        if self.theta_offset is not None:
            theta = theta + torch.as_tensor(self.theta_offset, device=self.device)
        sa = self.source_amps if source_amps is None else source_amps
        sp = self.source_phases if source_phases is None else source_phases
        return SourceSignalsFn.apply(theta, sa, sp, self.spin, self.harmonics)

    def forward(
        self,
        poses: torch.Tensor,
        amplitudes: torch.Tensor,
        source_amps: torch.Tensor | None = None,
        source_phases: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Microphone windows (B, NMIC, window) [Pa] for poses (B, 3) and amplitudes (4, NMOD).

        poses may carry NROTOR more columns: per-rotor delays [samples] of each rotor's
        sound (`rotor_delay_factors`), the rotor phase drift of flight (training
        augmentation, `TrainConfig.phase_jitter`).

        source_amps / source_phases (nsrc, nharm), if given, replace the module's
        parameters for this call (functional use, e.g. gradient checks).
        """
        poses = torch.as_tensor(poses, device=self.device)
        if poses.ndim != 2 or poses.shape[1] not in (3, 3 + NROTOR):
            raise ValueError(
                f"poses must be (B, 3) [x, y, yaw] or (B, {3 + NROTOR}) with per-rotor delays, "
                f"got {tuple(poses.shape)}"
            )
        delays = poses[:, 3:] if poses.shape[1] > 3 else None
        poses = poses[:, :3]
        bins = self.bins_for(amplitudes)
        x = self.source_signals(amplitudes, source_amps, source_phases)
        h = self.transfer(poses, bins)
        if delays is not None:
            h = h * rotor_delay_factors(delays, bins, h.shape[1] // NROTOR)[:, :, None, :]
        y = periodic_propagate_torch(x, h, bins, self.window)
        if self.noise > 0:
            std = y.detach().std(dim=(1, 2), keepdim=True)
            noise = torch.randn(y.shape, generator=self.generator, dtype=y.dtype, device=y.device)
            y = y + self.noise * std * noise
        return y

"""Warp kernels: source signals -> microphone signals, and transfer functions on bins.

Generic over the float type (float32 for throughput, float64 for gradient checks); Warp
instantiates an overload per dtype at launch. Backward is enabled for `_bin_mix` (the
steady-state product the torch bridge differentiates); `_linear_conv` and
`_shoebox_transfer` are forward-only (their adjoints are never used: `_linear_conv` keeps
a loop-carried local accumulator, whose adjoint Warp does not replay correctly).
"""

import os
from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": True})


@wp.kernel
def _bin_mix(
    # In:
    h_re: wp.array4d(dtype=Any),
    h_im: wp.array4d(dtype=Any),
    x_re: wp.array3d(dtype=Any),
    x_im: wp.array3d(dtype=Any),
    x_batched: int,
    # Out:
    y_re_out: wp.array3d(dtype=Any),
    y_im_out: wp.array3d(dtype=Any),
):
    """Y[b,m,k] += Σ_s H[b,s,m,k]·X[bx,s,k] (complex, split in re/im); Y must be zeroed.

    bx = b when x_batched else 0 (one drone signal shared by every pose of a batch).
    """
    b, m, k = wp.tid()
    bx = b * x_batched
    for s in range(h_re.shape[1]):
        hr = h_re[b, s, m, k]
        hi = h_im[b, s, m, k]
        xr = x_re[bx, s, k]
        xi = x_im[bx, s, k]
        y_re_out[b, m, k] += hr * xr - hi * xi
        y_im_out[b, m, k] += hr * xi + hi * xr


@wp.kernel
def _bin_mix_grad_x(
    # In:
    h_re: wp.array4d(dtype=Any),
    h_im: wp.array4d(dtype=Any),
    gy_re: wp.array3d(dtype=Any),
    gy_im: wp.array3d(dtype=Any),
    x_batched: int,
    # Out:
    gx_re_out: wp.array3d(dtype=Any),
    gx_im_out: wp.array3d(dtype=Any),
):
    """Adjoint of `_bin_mix` w.r.t. X: gX[bx,s,k] = Σ_{b,m} conj(H[b,s,m,k])·gY[b,m,k]
    (b = bx only when x_batched, else every b), split in re/im; one thread per output, so
    no atomics. Thread grid (Bx, S, Kb)."""
    bx, s, k = wp.tid()
    b0 = bx
    b1 = bx + 1
    if x_batched == 0:
        b0 = 0
        b1 = h_re.shape[0]
    ar = gx_re_out.dtype(0.0)
    ai = gx_re_out.dtype(0.0)
    for b in range(b0, b1):
        for m in range(h_re.shape[2]):
            hr = h_re[b, s, m, k]
            hi = h_im[b, s, m, k]
            gr = gy_re[b, m, k]
            gi = gy_im[b, m, k]
            ar += hr * gr + hi * gi
            ai += hr * gi - hi * gr
    gx_re_out[bx, s, k] = ar
    gx_im_out[bx, s, k] = ai


@wp.kernel
def _bin_mix_grad_h(
    # In:
    x_re: wp.array3d(dtype=Any),
    x_im: wp.array3d(dtype=Any),
    gy_re: wp.array3d(dtype=Any),
    gy_im: wp.array3d(dtype=Any),
    x_batched: int,
    # Out:
    gh_re_out: wp.array4d(dtype=Any),
    gh_im_out: wp.array4d(dtype=Any),
):
    """Adjoint of `_bin_mix` w.r.t. H: gH[b,s,m,k] = conj(X[bx,s,k])·gY[b,m,k] (re/im)."""
    b, s, m, k = wp.tid()
    bx = b * x_batched
    xr = x_re[bx, s, k]
    xi = x_im[bx, s, k]
    gr = gy_re[b, m, k]
    gi = gy_im[b, m, k]
    gh_re_out[b, s, m, k] = xr * gr + xi * gi
    gh_im_out[b, s, m, k] = xr * gi - xi * gr


@wp.kernel
def _linear_conv(
    # In:
    rir: wp.array3d(dtype=Any),
    x: wp.array2d(dtype=Any),
    # Out:
    y_out: wp.array2d(dtype=Any),
):
    """y_out[m, t] = Σ_s Σ_{l ≤ t} rir[s, m, l]·x[s, t − l] (plain linear convolution)."""
    m, t = wp.tid()
    acc = y_out.dtype(0.0)
    nl = rir.shape[2]
    for s in range(rir.shape[0]):
        for l in range(wp.min(nl, t + 1)):
            acc += rir[s, m, l] * x[s, t - l]
    y_out[m, t] = acc


CHUNK = wp.constant(int(os.environ.get("ACOUSTICS_CHUNK", "16")))
"""Bins per thread in `_shoebox_transfer` (a tuning knob, env ACOUSTICS_CHUNK, read at
import): its accumulators live in registers. One sincos pair and one image distance per
(image, chunk) are amortized over up to CHUNK bins; longer chunks cost registers and
idle lanes on the short runs of an unmodulated spectrum (single harmonic lines)."""


@wp.kernel
def _shoebox_transfer(
    # Model:
    nimg: wp.array2d(dtype=int),
    gains: wp.array(dtype=Any),
    box: wp.array(dtype=Any),
    # In:
    src: wp.array3d(dtype=Any),
    mics: wp.array3d(dtype=Any),
    chunk_k0: wp.array(dtype=int),
    chunk_off: wp.array(dtype=int),
    chunk_len: wp.array(dtype=int),
    # Out:
    h_re_out: wp.array4d(dtype=Any),
    h_im_out: wp.array4d(dtype=Any),
):
    """H[b,s,m,j] = Σ_i g_i e^{-i2π f_j d_i/c}/(4π d_i) over shoebox images, on bin chunks.

    src (B, S, 3) and mics (B, M, 3) in box coordinates [m] (floor corner at the origin);
    nimg (I, 3) image indices, gains (I,); box = (Lx, Ly, Lz, df/c) with df = fs/P. Image
    i of a source at x has coordinate n·L + x (n even) or (n+1)·L − x (n odd) per axis;
    the free field is I = 1 with n = (0, 0, 0) and gain 1. Chunk r covers the consecutive
    bins chunk_k0[r] .. + chunk_len[r]−1 (≤ CHUNK), stored at columns chunk_off[r] ...
    One sincos pair per (image, chunk), then the phase advances by one complex multiply
    per bin, accumulated in registers: a handful of flops per (source, mic, image, bin).
    """
    b, s, m, r = wp.tid()
    k0 = chunk_k0[r]
    off = chunk_off[r]
    n = chunk_len[r]
    dfc = box[3]
    two_pi = gains.dtype(6.283185307179586)
    four_pi = gains.dtype(12.566370614359172)
    acc_re = wp.vector(length=CHUNK, dtype=gains.dtype)
    acc_im = wp.vector(length=CHUNK, dtype=gains.dtype)
    sx = src[b, s, 0]
    sy = src[b, s, 1]
    sz = src[b, s, 2]
    mx = mics[b, m, 0]
    my = mics[b, m, 1]
    mz = mics[b, m, 2]
    for i in range(nimg.shape[0]):
        nx = nimg[i, 0]
        ny = nimg[i, 1]
        nz = nimg[i, 2]
        ix = gains.dtype(nx) * box[0] + sx
        if nx % 2 != 0:
            ix = gains.dtype(nx + 1) * box[0] - sx
        iy = gains.dtype(ny) * box[1] + sy
        if ny % 2 != 0:
            iy = gains.dtype(ny + 1) * box[1] - sy
        iz = gains.dtype(nz) * box[2] + sz
        if nz % 2 != 0:
            iz = gains.dtype(nz + 1) * box[2] - sz
        dx = ix - mx
        dy = iy - my
        dz = iz - mz
        d = wp.sqrt(dx * dx + dy * dy + dz * dz)
        a = gains[i] / (four_pi * d)
        ph0 = -two_pi * gains.dtype(k0) * dfc * d
        st = -two_pi * dfc * d
        zr = a * wp.cos(ph0)
        zi = a * wp.sin(ph0)
        wr = wp.cos(st)
        wi = wp.sin(st)
        for j in range(CHUNK):
            if j < n:  # short chunks (single harmonic lines) skip the idle lanes
                acc_re[j] += zr
                acc_im[j] += zi
                tr = zr * wr - zi * wi
                zi = zr * wi + zi * wr
                zr = tr
    for j in range(CHUNK):
        if j < n:
            h_re_out[b, s, m, off + j] = acc_re[j]
            h_im_out[b, s, m, off + j] = acc_im[j]


@wp.kernel
def _image_table(
    # Model:
    nimg: wp.array2d(dtype=int),
    gains: wp.array(dtype=Any),
    box: wp.array(dtype=Any),
    # In:
    src: wp.array3d(dtype=Any),
    mics: wp.array3d(dtype=Any),
    # Out:
    table_out: wp.array4d(dtype=Any),
):
    """Per (b, s, m, image): amplitude g/(4πd), cycles per bin d·df/c, and the unit phase
    step e^{-i2π d·df/c} (cos, sin), stored in table_out[b, s, m, 4i .. 4i+3].

    The first half of `_shoebox_transfer` done once per image instead of once per chunk.
    """
    b, s, m, i = wp.tid()
    nx = nimg[i, 0]
    ny = nimg[i, 1]
    nz = nimg[i, 2]
    ix = gains.dtype(nx) * box[0] + src[b, s, 0]
    if nx % 2 != 0:
        ix = gains.dtype(nx + 1) * box[0] - src[b, s, 0]
    iy = gains.dtype(ny) * box[1] + src[b, s, 1]
    if ny % 2 != 0:
        iy = gains.dtype(ny + 1) * box[1] - src[b, s, 1]
    iz = gains.dtype(nz) * box[2] + src[b, s, 2]
    if nz % 2 != 0:
        iz = gains.dtype(nz + 1) * box[2] - src[b, s, 2]
    dx = ix - mics[b, m, 0]
    dy = iy - mics[b, m, 1]
    dz = iz - mics[b, m, 2]
    d = wp.sqrt(dx * dx + dy * dy + dz * dz)
    x = box[3] * d
    st = gains.dtype(-6.283185307179586) * x
    table_out[b, s, m, 4 * i + 0] = gains[i] / (gains.dtype(12.566370614359172) * d)
    table_out[b, s, m, 4 * i + 1] = x
    table_out[b, s, m, 4 * i + 2] = wp.cos(st)
    table_out[b, s, m, 4 * i + 3] = wp.sin(st)


@wp.kernel
def _table_transfer(
    # In:
    table: wp.array4d(dtype=Any),
    chunk_k0: wp.array(dtype=int),
    chunk_off: wp.array(dtype=int),
    chunk_len: wp.array(dtype=int),
    # Out:
    h_re_out: wp.array4d(dtype=Any),
    h_im_out: wp.array4d(dtype=Any),
):
    """`_shoebox_transfer` from the per-image table of `_image_table`: per (image, chunk)
    one sincos (the chunk's start phase) and a complex rotation per bin."""
    b, s, m, r = wp.tid()
    k0 = chunk_k0[r]
    off = chunk_off[r]
    n = chunk_len[r]
    acc_re = wp.vector(length=CHUNK, dtype=table.dtype)
    acc_im = wp.vector(length=CHUNK, dtype=table.dtype)
    kf = table.dtype(k0)
    for i in range(table.shape[3] // 4):
        a = table[b, s, m, 4 * i]
        cyc = kf * table[b, s, m, 4 * i + 1]
        cyc = cyc - wp.floor(cyc)  # keep the sincos argument in [0, 2π)
        ph0 = table.dtype(-6.283185307179586) * cyc
        zr = a * wp.cos(ph0)
        zi = a * wp.sin(ph0)
        wr = table[b, s, m, 4 * i + 2]
        wi = table[b, s, m, 4 * i + 3]
        for j in range(CHUNK):
            if j < n:
                acc_re[j] += zr
                acc_im[j] += zi
                tr = zr * wr - zi * wi
                zi = zr * wi + zi * wr
                zr = tr
    for j in range(CHUNK):
        if j < n:
            h_re_out[b, s, m, off + j] = acc_re[j]
            h_im_out[b, s, m, off + j] = acc_im[j]

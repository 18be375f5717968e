"""Warp kernels of the image-source method (acoustics/ism.py prepares and launches them).

Complex numbers are wp.vec2d (re, im). All arithmetic is float64.
"""

import warp as wp

from acoustics.warp_init import init_warp

init_warp()

# The gradients are analytic (_tf_grad), so no adjoint kernels are generated.
wp.set_module_options({"enable_backward": False})

# Geometric tolerance in the segment tests, in units of the segment parameters (0..1):
# a path that grazes a wall end within 1e-9 of its length is measure-zero either way.
_PEPS = 1.0e-9


@wp.func
def _cross2(ax: wp.float64, ay: wp.float64, bx: wp.float64, by: wp.float64) -> wp.float64:
    return ax * by - ay * bx


@wp.func
def _blocked(
    wall_a: wp.array(dtype=wp.vec2d),
    wall_b: wp.array(dtype=wp.vec2d),
    p: wp.vec2d,
    q: wp.vec2d,
    skip1: int,
    skip2: int,
) -> int:
    """1 if a wall other than skip1/skip2 crosses the open segment p-q."""
    nw = wall_a.shape[0]
    rx = q[0] - p[0]
    ry = q[1] - p[1]
    for w in range(nw):
        if w == skip1 or w == skip2:
            continue
        a = wall_a[w]
        b = wall_b[w]
        sx = b[0] - a[0]
        sy = b[1] - a[1]
        den = _cross2(rx, ry, sx, sy)
        if den == wp.float64(0.0):
            continue
        apx = a[0] - p[0]
        apy = a[1] - p[1]
        t = _cross2(apx, apy, sx, sy) / den
        u = _cross2(apx, apy, rx, ry) / den
        eps = wp.float64(_PEPS)
        if t > eps and t < wp.float64(1.0) - eps and u >= -eps and u <= wp.float64(1.0) + eps:
            return 1
    return 0


@wp.kernel
def _visible(
    # Model:
    wall_a: wp.array(dtype=wp.vec2d),
    wall_b: wp.array(dtype=wp.vec2d),
    # In:
    img_pos: wp.array(dtype=wp.vec2d),
    img_parent: wp.array(dtype=int),
    img_wall: wp.array(dtype=int),
    mic: wp.array(dtype=wp.vec2d),
    # Out:
    valid_out: wp.array2d(dtype=wp.int8),
):
    """Backtracking validity of 2D image i for mic m: walk from the mic towards the image,
    reflect off each generating wall (the hit must lie on the wall segment) and check that
    no other wall blocks any leg of the path."""
    i, m = wp.tid()
    p = mic[m]
    cur = i
    prev = int(-1)  # noqa: UP018 (Warp needs a dynamic variable, not a constant)
    ok = wp.int8(1)
    while True:
        w = img_wall[cur]
        q = img_pos[cur]
        if w < 0:
            if _blocked(wall_a, wall_b, p, q, prev, -1) == 1:
                ok = wp.int8(0)
            break
        a = wall_a[w]
        b = wall_b[w]
        rx = q[0] - p[0]
        ry = q[1] - p[1]
        sx = b[0] - a[0]
        sy = b[1] - a[1]
        den = _cross2(rx, ry, sx, sy)
        if den == wp.float64(0.0):
            ok = wp.int8(0)
            break
        apx = a[0] - p[0]
        apy = a[1] - p[1]
        t = _cross2(apx, apy, sx, sy) / den
        u = _cross2(apx, apy, rx, ry) / den
        if (
            t <= wp.float64(0.0)
            or t >= wp.float64(1.0)
            or u < wp.float64(0.0)
            or u > wp.float64(1.0)
        ):
            ok = wp.int8(0)
            break
        x = wp.vec2d(p[0] + t * rx, p[1] + t * ry)
        if _blocked(wall_a, wall_b, p, x, prev, w) == 1:
            ok = wp.int8(0)
            break
        p = x
        prev = w
        cur = img_parent[cur]
    valid_out[i, m] = ok


@wp.func
def _image_amp(
    d2xy: wp.float64, dz: wp.float64, g: wp.float64
) -> wp.vec2d:  # pragma: no cover - helper
    d = wp.sqrt(d2xy + dz * dz)
    return wp.vec2d(d, g / (wp.float64(12.566370614359172) * d))


@wp.kernel
def _tf_uniform(
    # Model:
    order: int,
    inv_c: wp.float64,
    f0: wp.float64,
    df: wp.float64,
    nfreq: int,
    chunk: int,
    # In:
    pair_start: wp.array2d(dtype=int),
    pair_end: wp.array2d(dtype=int),
    vis_d2xy: wp.array(dtype=wp.float64),
    vis_g: wp.array(dtype=wp.float64),
    vis_n: wp.array(dtype=int),
    z_img: wp.array2d(dtype=wp.float64),
    z_g: wp.array(dtype=wp.float64),
    z_n: wp.array(dtype=int),
    mic_z: wp.array(dtype=wp.float64),
    # Out:
    h_out: wp.array(dtype=wp.float64),
):
    """H[s, m, k] at f_k = f0 + k·df, k in this thread's chunk. Each image's phasor is
    advanced bin by bin by complex multiplication (exact up to rounding, ~chunk·1e-16
    relative), as four interleaved chains (bins k, k+1, k+2, k+3 stepped by w⁴) so that
    the multiplications do not wait on each other. h_out is (S·M·F·2) re/im interleaved."""
    s, m, c = wp.tid()
    k0 = c * chunk
    k1 = wp.min(k0 + chunk, nfreq)
    if k0 >= k1:
        return
    nm = pair_start.shape[1]
    base = ((s * nm + m) * nfreq) * 2
    nz = z_n.shape[0]
    two_pi = wp.float64(6.283185307179586)
    n4 = (k1 - k0) / 4 * 4
    for idx in range(pair_start[s, m], pair_end[s, m]):
        d2 = vis_d2xy[idx]
        n2 = vis_n[idx]
        g2 = vis_g[idx]
        for j in range(nz):
            if n2 + z_n[j] > order:
                break  # z images are sorted by reflection count
            dz = mic_z[m] - z_img[s, j]
            da = _image_amp(d2, dz, g2 * z_g[j])
            d = da[0]
            amp = da[1]
            ph0 = -two_pi * (f0 + wp.float64(k0) * df) * d * inv_c
            dph = -two_pi * df * d * inv_c
            wr = wp.cos(dph)
            wi = wp.sin(dph)
            # chains r = 0..3 start at w^r
            ar = amp * wp.cos(ph0)
            ai = amp * wp.sin(ph0)
            br = ar * wr - ai * wi
            bi = ar * wi + ai * wr
            cr = br * wr - bi * wi
            ci = br * wi + bi * wr
            er = cr * wr - ci * wi
            ei = cr * wi + ci * wr
            w2r = wr * wr - wi * wi
            w2i = wp.float64(2.0) * wr * wi
            w4r = w2r * w2r - w2i * w2i
            w4i = wp.float64(2.0) * w2r * w2i
            o = base + k0 * 2
            for _q in range(n4 / 4):
                h_out[o + 0] = h_out[o + 0] + ar
                h_out[o + 1] = h_out[o + 1] + ai
                h_out[o + 2] = h_out[o + 2] + br
                h_out[o + 3] = h_out[o + 3] + bi
                h_out[o + 4] = h_out[o + 4] + cr
                h_out[o + 5] = h_out[o + 5] + ci
                h_out[o + 6] = h_out[o + 6] + er
                h_out[o + 7] = h_out[o + 7] + ei
                t0 = ar * w4r - ai * w4i
                ai = ar * w4i + ai * w4r
                ar = t0
                t1 = br * w4r - bi * w4i
                bi = br * w4i + bi * w4r
                br = t1
                t2 = cr * w4r - ci * w4i
                ci = cr * w4i + ci * w4r
                cr = t2
                t3 = er * w4r - ei * w4i
                ei = er * w4i + ei * w4r
                er = t3
                o += 8
            for _k in range(k0 + n4, k1):
                h_out[o + 0] = h_out[o + 0] + ar
                h_out[o + 1] = h_out[o + 1] + ai
                t0 = ar * wr - ai * wi
                ai = ar * wi + ai * wr
                ar = t0
                o += 2


@wp.kernel
def _tf_general(
    # Model:
    order: int,
    inv_c: wp.float64,
    # In:
    freqs: wp.array(dtype=wp.float64),
    pair_start: wp.array2d(dtype=int),
    pair_end: wp.array2d(dtype=int),
    vis_d2xy: wp.array(dtype=wp.float64),
    vis_g: wp.array(dtype=wp.float64),
    vis_n: wp.array(dtype=int),
    z_img: wp.array2d(dtype=wp.float64),
    z_g: wp.array(dtype=wp.float64),
    z_n: wp.array(dtype=int),
    mic_z: wp.array(dtype=wp.float64),
    # Out:
    h_out: wp.array3d(dtype=wp.vec2d),
):
    """H[s, m, f] at arbitrary frequencies: one sincos per image and bin."""
    s, m, k = wp.tid()
    nz = z_n.shape[0]
    kk = wp.float64(6.283185307179586) * freqs[k] * inv_c
    acc = wp.vec2d(wp.float64(0.0), wp.float64(0.0))
    for idx in range(pair_start[s, m], pair_end[s, m]):
        d2 = vis_d2xy[idx]
        n2 = vis_n[idx]
        g2 = vis_g[idx]
        for j in range(nz):
            if n2 + z_n[j] > order:
                break
            dz = mic_z[m] - z_img[s, j]
            da = _image_amp(d2, dz, g2 * z_g[j])
            ph = -kk * da[0]
            acc = acc + wp.vec2d(da[1] * wp.cos(ph), da[1] * wp.sin(ph))
    h_out[s, m, k] = acc


@wp.kernel
def _tf_grad(
    # Model:
    order: int,
    inv_c: wp.float64,
    # In:
    freqs: wp.array(dtype=wp.float64),
    grad_h: wp.array3d(dtype=wp.vec2d),
    pair_start: wp.array2d(dtype=int),
    pair_end: wp.array2d(dtype=int),
    vis_img: wp.array(dtype=wp.vec2d),
    vis_rot: wp.array(dtype=wp.mat22d),
    vis_g: wp.array(dtype=wp.float64),
    vis_n: wp.array(dtype=int),
    z_img: wp.array2d(dtype=wp.float64),
    z_sign: wp.array(dtype=wp.float64),
    z_g: wp.array(dtype=wp.float64),
    z_n: wp.array(dtype=int),
    mic: wp.array(dtype=wp.vec3d),
    # Out:
    gsrc_out: wp.array2d(dtype=wp.vec3d),
    gmic_out: wp.array2d(dtype=wp.vec3d),
):
    """Vector-Jacobian product of H w.r.t. source and mic positions, per (s, m).

    With A(d) = g e^{-ikd}/(4πd), dA/dd = A(-ik - 1/d); d = |mic - img|, img = R·src + t
    (R maps the source through the reflections), so dd/dmic = u and dd/dsrc = -Rᵀu with
    u = (mic - img)/d. Torch's convention for a real input and complex output is
    grad = Re(Σ conj(G)·∂H/∂p).
    """
    s, m = wp.tid()
    nz = z_n.shape[0]
    nf = freqs.shape[0]
    two_pi = wp.float64(6.283185307179586)
    pm = mic[m]
    gs = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
    gm = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
    for idx in range(pair_start[s, m], pair_end[s, m]):
        im = vis_img[idx]
        rot = vis_rot[idx]
        n2 = vis_n[idx]
        g2 = vis_g[idx]
        dx = pm[0] - im[0]
        dy = pm[1] - im[1]
        for j in range(nz):
            if n2 + z_n[j] > order:
                break
            dz = pm[2] - z_img[s, j]
            d = wp.sqrt(dx * dx + dy * dy + dz * dz)
            amp = g2 * z_g[j] / (wp.float64(12.566370614359172) * d)
            coef = wp.float64(0.0)
            for k in range(nf):
                kk = two_pi * freqs[k] * inv_c
                ph = -kk * d
                ar = amp * wp.cos(ph)
                ai = amp * wp.sin(ph)
                # dA/dd = A·(-1/d - i k)
                br = -ar / d + kk * ai
                bi = -ai / d - kk * ar
                gk = grad_h[s, m, k]
                coef = coef + gk[0] * br + gk[1] * bi  # Re(conj(G)·dA/dd)
            ux = dx / d
            uy = dy / d
            uz = dz / d
            gm = gm + wp.vec3d(coef * ux, coef * uy, coef * uz)
            # -Rᵀ u in the floor plane, -σ u_z vertically
            rx = rot[0, 0] * ux + rot[1, 0] * uy
            ry = rot[0, 1] * ux + rot[1, 1] * uy
            gs = gs - wp.vec3d(coef * rx, coef * ry, coef * z_sign[j] * uz)
    gsrc_out[s, m] = gs
    gmic_out[s, m] = gm


@wp.kernel
def _rir_images(
    # Model:
    order: int,
    fs_over_c: wp.float64,
    pre: wp.float64,
    fdl: int,
    # In:
    pair_start: wp.array2d(dtype=int),
    pair_end: wp.array2d(dtype=int),
    vis_d2xy: wp.array(dtype=wp.float64),
    vis_g: wp.array(dtype=wp.float64),
    vis_n: wp.array(dtype=int),
    z_img: wp.array2d(dtype=wp.float64),
    z_g: wp.array(dtype=wp.float64),
    z_n: wp.array(dtype=int),
    mic_z: wp.array(dtype=wp.float64),
    hann: wp.array(dtype=wp.float64),
    # Out:
    rir_out: wp.array3d(dtype=wp.float64),
):
    """Time-domain RIR per (s, m): each image adds a Hann-windowed sinc of `fdl` taps
    centred on its arrival time d·fs/c + pre [samples]; taps outside [0, n) are dropped."""
    s, m = wp.tid()
    nz = z_n.shape[0]
    n = rir_out.shape[2]
    half = (fdl - 1) / 2
    pi = wp.float64(3.141592653589793)
    for idx in range(pair_start[s, m], pair_end[s, m]):
        d2 = vis_d2xy[idx]
        n2 = vis_n[idx]
        g2 = vis_g[idx]
        for j in range(nz):
            if n2 + z_n[j] > order:
                break
            dz = mic_z[m] - z_img[s, j]
            da = _image_amp(d2, dz, g2 * z_g[j])
            tau = da[0] * fs_over_c + pre
            ip = int(wp.floor(tau))
            fp = tau - wp.float64(ip)
            for k in range(fdl):
                t = ip - half + k
                if t < 0 or t >= n:
                    continue
                x = wp.float64(k - half) - fp
                sc = wp.float64(1.0)
                if x != wp.float64(0.0):
                    sc = wp.sin(pi * x) / (pi * x)
                rir_out[s, m, t] = rir_out[s, m, t] + da[1] * hann[k] * sc


@wp.kernel
def _tf_spread(
    # Model:
    order: int,
    inv_c: wp.float64,
    f0: wp.float64,
    df: wp.float64,
    ngrid: int,
    msp: int,
    inv_4tau: wp.float64,
    # In:
    pair_start: wp.array2d(dtype=int),
    pair_end: wp.array2d(dtype=int),
    vis_d2xy: wp.array(dtype=wp.float64),
    vis_g: wp.array(dtype=wp.float64),
    vis_n: wp.array(dtype=int),
    z_img: wp.array2d(dtype=wp.float64),
    z_g: wp.array(dtype=wp.float64),
    z_n: wp.array(dtype=int),
    mic_z: wp.array(dtype=wp.float64),
    e3: wp.array(dtype=wp.float64),
    # Out:
    grid_out: wp.array(dtype=wp.float64),
):
    """Gaussian gridding of one pair's images (type-1 NUFFT, Greengard & Lee 2004).

    Image j contributes c_j = amp·e^{-i2πf0τ_j} at x_j = 2π·df·τ_j mod 2π (τ_j = d_j/c; the
    bins f0 + k·df see e^{-ikx} periodic in x) to the 2·msp grid points around it with
    weights exp(-(x_j - ξ)²/(4τ)), computed as E1·E2^l·E3[l] (two exps per image).
    grid_out is (S·M·(ngrid + 2·msp)·2) re/im interleaved, or, for f0 = 0 (real c_j: the
    bins are whole multiples of df), (S·M·(ngrid + 2·msp)) real."""
    s, m = wp.tid()
    nm = pair_start.shape[1]
    base = (s * nm + m) * (ngrid + 2 * msp)
    nz = z_n.shape[0]
    two_pi = wp.float64(6.283185307179586)
    h = two_pi / wp.float64(ngrid)
    real = f0 == wp.float64(0.0)
    st = 2  # values per grid point
    if real:
        st = 1
    for idx in range(pair_start[s, m], pair_end[s, m]):
        d2 = vis_d2xy[idx]
        n2 = vis_n[idx]
        g2 = vis_g[idx]
        for j in range(nz):
            if n2 + z_n[j] > order:
                break
            dz = mic_z[m] - z_img[s, j]
            da = _image_amp(d2, dz, g2 * z_g[j])
            tau = da[0] * inv_c
            cr = da[1]
            ci = wp.float64(0.0)
            if f0 != wp.float64(0.0):
                ph = -two_pi * f0 * tau
                cr = da[1] * wp.cos(ph)
                ci = da[1] * wp.sin(ph)
            # grid coordinate of x_j = 2π·df·τ_j, wrapped to [0, ngrid) (float ops: an
            # integer modulo per image costs more than the rest of the setup)
            u = df * tau * wp.float64(ngrid)
            u = u - wp.floor(u / wp.float64(ngrid)) * wp.float64(ngrid)
            fl = wp.floor(u)
            delta = (u - fl) * h  # x_j - ξ_{m0}, in [0, h)
            m0 = wp.min(int(fl), ngrid - 1)
            e1 = wp.exp(-delta * delta * inv_4tau)
            e2 = wp.exp(wp.float64(2.0) * delta * h * inv_4tau)
            # l = 0, 1, ..., msp right of x_j's cell start and l = -1, ..., -(msp-1) left;
            # the grid row is padded by msp on each side (folded back by the caller), so no
            # index wraps here.
            o = (base + m0 + msp) * st
            p = e1
            for l in range(msp + 1):
                wgt = p * e3[l]
                grid_out[o] = grid_out[o] + wgt * cr
                if not real:
                    grid_out[o + 1] = grid_out[o + 1] + wgt * ci
                p = p * e2
                o += st
            ie2 = wp.float64(1.0) / e2
            p = e1 * ie2
            o = (base + m0 + msp - 1) * st
            for l in range(1, msp):
                wgt = p * e3[l]
                grid_out[o] = grid_out[o] + wgt * cr
                if not real:
                    grid_out[o + 1] = grid_out[o + 1] + wgt * ci
                p = p * ie2
                o -= st

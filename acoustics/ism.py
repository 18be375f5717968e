"""Image-source method for extruded polygon rooms (vertical walls, flat floor and ceiling).

Because the walls are vertical and the floor and ceiling horizontal, every 3D image is a
2D image of the floor polygon (reflections across wall lines) combined with a 1D image in
z (reflections across z=0 and z=height), and a 3D path is valid exactly when its floor-plane
projection is a valid 2D path (the floor/ceiling hits lie above/below that projection,
inside the room). The "order" is the total number of reflections n2d + nz.

Per image the pressure gain is g = Π sqrt(1 - α) over its reflections (α: energy
absorption), and the free-field Green's function gives

    H(f) = Σ_images g_i exp(-i 2π f d_i / c) / (4π d_i)          (d_i: image–mic distance)

Fast path (`transfer_functions`, `rir`): images depend on the source only; they are built for
all sources at once, level by level. An axis-aligned rectangle uses the closed-form image
lattice of `acoustics.shoebox` (the one the GPU shoebox kernels use too), valid for every
receiver, so no visibility test; the floor/ceiling images of every room are its z axis.
Other floors build the reflection tree with beam-tracing pruning (a child only where its
wall meets the parent's beam), then run the standard backtracking validity check per
(image, mic) in a Warp kernel: from the mic, the ray towards the image must hit the
generating wall inside its segment, the hit point becomes the new receiver for the parent
image, and no other wall may block any leg.
H at uniformly spaced bins is a type-1 non-uniform FFT per pair on the CPU (Gaussian
gridding, ~1e-12 of max|H|) or a direct sum with a phasor recurrence; arbitrary bins are
a direct sum. The slow reference (`transfer_functions_reference`, `rir_reference`) does the
same physics as a plain full-3D depth-first search with 3D backtracking, like
pyroomacoustics' C++ engine.

Time-domain RIRs (`rir`): each image adds a Hann-windowed sinc of `fdl` = 81 taps (the
interpolation pyroomacoustics uses, evaluated exactly instead of from its look-up table)
centred on its arrival time d·fs/c; sample 0 is the emission time, so the direct path
arrives at d·fs/c samples with amplitude 1/(4πd); sinc taps that would fall before t=0
are dropped (they matter only for paths shorter than 40 samples ≈ 1.14 m at 12 kHz).
"""

import math
from dataclasses import dataclass

import numpy as np
import scipy.fft
import warp as wp

from acoustics import ism_kernels as _k
from acoustics import shoebox
from acoustics.parallel import cpu_threads, launch_blocks
from acoustics.rooms import Room
from dronesim.constants import C_SOUND, FS

FRAC_DELAY_LENGTH = 81
"""Taps of the windowed-sinc fractional delay filter (pyroomacoustics' default)."""

_CHUNK = 64
"""Frequency bins per thread in the uniform-grid kernel (phasor recurrence length)."""


@dataclass(frozen=True)
class ImageSet:
    """Valid images for S sources × M mics, in compressed (source, mic) rows."""

    order: int
    """order: maximum total number of reflections."""
    pair_start: np.ndarray
    """pair_start: first row of pair (s, m) in the vis_* arrays (S, M) int."""
    pair_end: np.ndarray
    """pair_end: one past the last row of pair (s, m) (S, M) int."""
    vis_img: np.ndarray
    """vis_img: floor-plane image positions [m] (nvis, 2)."""
    vis_rot: np.ndarray
    """vis_rot: linear part R of the map src_xy -> image_xy (nvis, 2, 2)."""
    vis_g: np.ndarray
    """vis_g: wall reflection gain Π sqrt(1-α_wall) of each 2D image (nvis,)."""
    vis_n: np.ndarray
    """vis_n: number of wall reflections of each 2D image (nvis,) int."""
    vis_d2xy: np.ndarray
    """vis_d2xy: squared floor-plane image–mic distance [m²] (nvis,)."""
    z_img: np.ndarray
    """z_img: z of the floor/ceiling images [m] (S, Z), sorted by z_n."""
    z_sign: np.ndarray
    """z_sign: dz_img/dz_src (+1 or -1) (Z,)."""
    z_g: np.ndarray
    """z_g: floor/ceiling reflection gain (Z,)."""
    z_n: np.ndarray
    """z_n: number of floor/ceiling reflections (Z,) int, ascending."""
    mic: np.ndarray
    """mic: microphone positions [m] (M, 3)."""

    @property
    def nimage(self) -> int:
        """Total number of valid 3D images summed over all (s, m) pairs."""
        zn = self.z_n
        counts = np.searchsorted(zn, self.order - self.vis_n, side="right")
        return int(counts.sum())


# --------------------------------------------------------------------------------------
# Image construction (NumPy, vectorized over all sources)


_BEAM_EPS = 1e-9
"""Slack [m²] in the beam-clipping cross products: a wall grazing a beam edge is kept
(keeping too much costs only time; the per-mic check decides validity)."""


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _clip_to_beam(img, ap_a, ap_b, wa, wb, lo, hi):
    """Parameter interval [lo, hi] of wall segment wa + u(wb - wa) inside the beam from img
    through aperture ap_a-ap_b, beyond the aperture (lo > hi: misses the beam)."""
    swap = _cross(ap_a - img, ap_b - img) < 0
    A = np.where(swap[:, None], ap_b, ap_a)
    B = np.where(swap[:, None], ap_a, ap_b)
    d = wb - wa
    side_img = np.sign(_cross(B - A, img - A))
    # each constraint reads alpha + beta·u >= 0
    cons = [
        (_cross(A - img, wa - img), _cross(A - img, d)),
        (_cross(wa - img, B - img), _cross(d, B - img)),
        (-side_img * _cross(B - A, wa - A), -side_img * _cross(B - A, d)),
    ]
    for alpha, beta in cons:
        alpha = alpha + _BEAM_EPS
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = -alpha / beta
        lo = np.where(beta > 0, np.maximum(lo, bound), lo)
        hi = np.where(beta < 0, np.minimum(hi, bound), hi)
        hi = np.where((beta == 0) & (alpha < 0), -1.0, hi)
    return lo, np.where(lo <= hi, hi, -1.0)


def _images_2d_tree(room: Room, src: np.ndarray, order: int, prune: bool = True):
    """The 2D images up to `order` wall reflections that some receiver could possibly see,
    level by level for all sources (beam tracing without occlusion).

    An image is reflected across wall w only if it lies strictly on the room side of w's
    line (no ray from it can hit the front of w otherwise; this also excludes reflecting
    back across its own generating wall), and only if w meets the image's beam: the cone
    from the image through its aperture (the part of its generating wall its own parent's
    beam lights), beyond that aperture. The child's aperture is that part of w. Every ray
    of a valid path runs inside these beams, so pruning loses no valid image; occlusion by
    other walls is left to the per-mic check (prune=False: side test only, for tests).
    Returns flat arrays with parent indices.
    """
    a, b = room.walls
    t = b - a
    nrm = np.stack([t[:, 1], -t[:, 0]], axis=1)  # outward for a counter-clockwise floor
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    off = np.sum(nrm * a, axis=1)  # n·x = off on the wall line
    refl = np.eye(2)[None] - 2.0 * nrm[:, :, None] * nrm[:, None, :]  # (W, 2, 2)
    S = src.shape[0]
    pos = [src.copy()]
    rot = [np.broadcast_to(np.eye(2), (S, 2, 2)).copy()]
    parent = [np.full(S, -1)]
    wall = [np.full(S, -1)]
    level = [np.zeros(S, dtype=np.int32)]
    srcid = [np.arange(S)]
    start = 0
    cur_pos, cur_rot, cur_wall, cur_src = pos[0], rot[0], wall[0], srcid[0]
    cur_ap = np.zeros((S, 2, 2))
    for lev in range(1, order + 1):
        npar = cur_pos.shape[0]
        dist = off[None, :] - cur_pos @ nrm.T  # (npar, W) > 0: on the room side
        ok = (dist > 1e-12) & (np.arange(room.nwall)[None, :] != cur_wall[:, None])
        pi, wi = np.nonzero(ok)
        lo_u, hi_u = np.zeros(pi.shape[0]), np.ones(pi.shape[0])
        if lev > 1 and prune:
            lo_u, hi_u = _clip_to_beam(
                cur_pos[pi], cur_ap[pi, 0], cur_ap[pi, 1], a[wi], b[wi], lo_u, hi_u
            )
            keep = lo_u <= hi_u
            pi, wi, lo_u, hi_u = pi[keep], wi[keep], lo_u[keep], hi_u[keep]
        dw = (b - a)[wi]
        new_ap = np.stack([a[wi] + lo_u[:, None] * dw, a[wi] + hi_u[:, None] * dw], axis=1)
        new_pos = cur_pos[pi] + 2.0 * dist[pi, wi][:, None] * nrm[wi]
        new_rot = np.einsum("nij,njk->nik", refl[wi], cur_rot[pi])
        pos.append(new_pos)
        rot.append(new_rot)
        parent.append(start + pi)
        wall.append(wi)
        level.append(np.full(pi.shape[0], lev, dtype=np.int32))
        srcid.append(cur_src[pi])
        start += npar
        cur_pos, cur_rot, cur_wall, cur_src = new_pos, new_rot, wi, cur_src[pi]
        cur_ap = new_ap
        if cur_pos.shape[0] == 0:
            break
    n2 = np.concatenate(level)
    rw = math.sqrt(1.0 - room.absorption_walls)
    return (
        np.concatenate(pos),
        np.concatenate(rot),
        rw**n2,
        n2,
        np.concatenate(srcid),
        np.concatenate(parent),
        np.concatenate(wall),
    )


def _build_images_rect(room: Room, src: np.ndarray, mic: np.ndarray, order: int) -> ImageSet:
    """build_images for an axis-aligned rectangle, from the shoebox lattice
    (`acoustics.shoebox`, the generator the GPU path uses too), factored as the ISM kernels
    sum it: the floor-plane images are the lattice's nz = 0 layer, the z images its
    nx = ny = 0 column; every image is valid for every mic, so the rows in (s, m, i) order
    are broadcasts of the per-source images."""
    S, M = src.shape[0], mic.shape[0]
    lat = shoebox.shoebox_lattice(room, order)
    n = lat.index
    layer = np.flatnonzero(n[:, 2] == 0)
    # the kernels' summation order: per axis by (ceil(m/2), mirrored), x before y
    kx, ky = (n[layer, 0] + 1) // 2, (n[layer, 1] + 1) // 2
    layer = layer[np.lexsort((n[layer, 1] % 2, ky, n[layer, 0] % 2, kx))]
    nxy = n[layer, :2]
    pos = lat.positions(src)[:, layer, :2]  # (S, K, 2); z = 0 layer: x, y as the lattice's
    K = layer.size
    rot = np.zeros((K, 2, 2))
    rot[:, 0, 0] = np.where(nxy[:, 0] % 2 != 0, -1.0, 1.0)
    rot[:, 1, 1] = np.where(nxy[:, 1] % 2 != 0, -1.0, 1.0)
    g, n2 = lat.gain_xy[layer], np.abs(nxy).sum(axis=1).astype(np.int32)
    pos = pos.reshape(S, 1, K, 2)
    dxy = mic[None, :, None, :2] - pos  # (S, M, K, 2)
    counts = np.full((S, M), K, dtype=np.int64)
    end = np.cumsum(counts.ravel()).reshape(S, M)
    z_img, z_sign, z_g, z_n = shoebox.z_images(room, src[:, 2], order)
    return ImageSet(
        order=order,
        pair_start=(end - counts).astype(np.int32),
        pair_end=end.astype(np.int32),
        vis_img=np.broadcast_to(pos, (S, M, K, 2)).reshape(-1, 2),
        vis_rot=np.broadcast_to(rot.reshape(1, 1, K, 2, 2), (S, M, K, 2, 2)).reshape(-1, 2, 2),
        vis_g=np.broadcast_to(g, (S, M, K)).reshape(-1),
        vis_n=np.broadcast_to(n2, (S, M, K)).reshape(-1),
        vis_d2xy=np.einsum("smki,smki->smk", dxy, dxy).reshape(-1),
        z_img=np.ascontiguousarray(z_img),
        z_sign=z_sign,
        z_g=z_g,
        z_n=z_n,
        mic=mic,
    )


def build_images(
    room: Room, src: np.ndarray, mic: np.ndarray, order: int, device: str = "cpu"
) -> ImageSet:
    """Valid images of every source for every mic (see the module docstring)."""
    src = np.ascontiguousarray(np.atleast_2d(np.asarray(src, dtype=np.float64)))
    mic = np.ascontiguousarray(np.atleast_2d(np.asarray(mic, dtype=np.float64)))
    if src.shape[1] != 3 or mic.shape[1] != 3:
        raise ValueError(f"src and mic must be (n, 3), got {src.shape} and {mic.shape}")
    if not isinstance(order, int | np.integer) or order < 0:
        raise ValueError(f"order must be an integer >= 0, got {order!r}")
    order = int(order)
    S, M = src.shape[0], mic.shape[0]
    if room.is_rectangle:
        return _build_images_rect(room, src, mic, order)
    pos, rot, g, n2, sid, parent, wall = _images_2d_tree(room, src[:, :2], order)
    a, b = room.walls
    valid_wp = wp.empty((pos.shape[0], M), dtype=wp.int8, device=device)
    wp.launch(
        _k._visible,
        dim=(pos.shape[0], M),
        inputs=[
            wp.array(a, dtype=wp.vec2d, device=device),
            wp.array(b, dtype=wp.vec2d, device=device),
            wp.array(pos, dtype=wp.vec2d, device=device),
            wp.array(parent.astype(np.int32), dtype=int, device=device),
            wp.array(wall.astype(np.int32), dtype=int, device=device),
            wp.array(np.ascontiguousarray(mic[:, :2]), dtype=wp.vec2d, device=device),
        ],
        outputs=[valid_wp],
        device=device,
    )
    valid = valid_wp.numpy().astype(bool)
    ii, mm = np.nonzero(valid)
    ss = sid[ii]
    perm = np.lexsort((ii, mm, ss))
    ii, mm, ss = ii[perm], mm[perm], ss[perm]
    counts = np.bincount(ss * M + mm, minlength=S * M).reshape(S, M)
    end = np.cumsum(counts.ravel()).reshape(S, M)
    start = end - counts
    dxy = mic[mm, :2] - pos[ii]
    z_img, z_sign, z_g, z_n = shoebox.z_images(room, src[:, 2], order)
    return ImageSet(
        order=order,
        pair_start=start.astype(np.int32),
        pair_end=end.astype(np.int32),
        vis_img=np.ascontiguousarray(pos[ii]),
        vis_rot=np.ascontiguousarray(rot[ii]),
        vis_g=np.ascontiguousarray(g[ii]),
        vis_n=n2[ii].astype(np.int32),
        vis_d2xy=np.sum(dxy * dxy, axis=1),
        z_img=np.ascontiguousarray(z_img),
        z_sign=z_sign,
        z_g=z_g,
        z_n=z_n,
        mic=mic,
    )


# --------------------------------------------------------------------------------------
# Fast path (Warp)


def _common_inputs(im: ImageSet, device: str) -> list:
    return [
        wp.array(im.pair_start, dtype=int, device=device),
        wp.array(im.pair_end, dtype=int, device=device),
        wp.array(im.vis_d2xy, dtype=wp.float64, device=device),
        wp.array(im.vis_g, dtype=wp.float64, device=device),
        wp.array(im.vis_n, dtype=int, device=device),
        wp.array(im.z_img, dtype=wp.float64, device=device),
        wp.array(im.z_g, dtype=wp.float64, device=device),
        wp.array(im.z_n, dtype=int, device=device),
        wp.array(np.ascontiguousarray(im.mic[:, 2]), dtype=wp.float64, device=device),
    ]


def _launch_by_source(
    kernel, im: ImageSet, head: list, tail: list, out, per_source: int, device, extra_dim=()
):
    """wp.launch(kernel, dim=(S, M, *extra_dim), inputs=[*head, *_common_inputs(im), *tail],
    outputs=[out])
    where `out` is flat with `per_source` values per source; on the CPU the sources are
    split into contiguous blocks launched from a thread pool (same result, bit for bit:
    every (s, m) is written by one thread either way)."""
    S, M = im.pair_start.shape
    common = _common_inputs(im, device)

    # _common_inputs: pair_start, pair_end, vis_d2xy, vis_g, vis_n, z_img, z_g, z_n, mic_z;
    # the per-source ones (pair_start, pair_end, z_img) are sliced by rows.
    def one(a, b):
        c = list(common)
        if (a, b) != (0, S):
            c[0], c[1], c[5] = common[0][a:b], common[1][a:b], common[5][a:b]
        wp.launch(
            kernel,
            dim=(b - a, M, *extra_dim),
            inputs=[*head, *c, *tail],
            outputs=[out[a * per_source : b * per_source]],
            device=device,
        )

    launch_blocks(S, device, one, key=kernel)


def _uniform_step(freqs: np.ndarray) -> float | None:
    if freqs.shape[0] < 2:
        return None
    d = np.diff(freqs)
    if np.all(np.abs(d - d[0]) <= 1e-12 * max(abs(d[0]), 1e-300)) and d[0] > 0:
        return float(d[0])
    return None


NUFFT_TOL = 1e-11
"""Default accuracy of the NUFFT path, relative to max|H| (the direct sum is the reference)."""


def _nufft_msp(tol: float) -> int:
    """Gaussian gridding half-width [grid points] at oversampling 2 for relative accuracy
    `tol`. Measured against the direct sum (64 x 8 pairs, order 6, `room`): half-width
    4/5/6/8/12 gives 1e-4/8e-6/1.2e-6/1.4e-8/2e-12 (Greengard & Lee 2004: ~10^-msp), so
    msp = ceil(-log10 tol) + 1, in [4, 13]."""
    if not (0 < tol < 1):
        raise ValueError(f"nufft_tol must be in (0, 1), got {tol!r}")
    return int(min(13, max(4, math.ceil(-math.log10(tol) - 1e-9) + 1)))


def _smooth_size(n: int) -> int:
    """Smallest 2·3·5-smooth even integer >= n (fast FFT sizes)."""
    k = max(n, 2)
    while True:
        r = k
        for p in (2, 3, 5):
            while r % p == 0:
                r //= p
        if r == 1 and k % 2 == 0:
            return k
        k += 1


def _tf_nufft(
    im: ImageSet, f0: float, df: float, F: int, c: float, device: str, tol: float = NUFFT_TOL
) -> np.ndarray:
    """Uniform bins by a type-1 NUFFT per pair: Gaussian gridding (Warp) + FFT + deconvolve.

    H[k] = Σ_j c_j e^{-ikx_j}: spread onto Mr = 2·M points (M >= 2F modes), FFT, divide by
    the Gaussian's Fourier coefficients sqrt(τ/π)·e^{-k²τ}, τ = π·msp/(M²·R(R-1/2)), R=2.
    """
    S, M = im.pair_start.shape
    # Bins that are a whole number n0 of steps from 0 (the harmonic grids) need no phase
    # factor per image: compute modes 0..n0+F-1 and drop the first n0.
    n0 = round(f0 / df)
    if abs(n0 * df - f0) <= 1e-12 * abs(f0) and 0 <= n0 <= 4 * F:
        f0_eff = 0.0
    else:
        n0, f0_eff = 0, f0
    mr = _smooth_size(4 * (F + n0))
    nmode = mr // 2
    msp = _nufft_msp(tol)
    tau = math.pi * msp / (nmode**2 * 2 * 1.5)
    h = 2 * math.pi / mr
    e3 = np.exp(-((np.arange(msp + 1) * h) ** 2) / (4 * tau))
    row = mr + 2 * msp
    real = f0_eff == 0.0  # real coefficients: a real grid and a half-length FFT
    vals = 1 if real else 2
    grid = wp.zeros(S * M * row * vals, dtype=wp.float64, device=device)
    _launch_by_source(
        _k._tf_spread,
        im,
        [im.order, 1.0 / c, float(f0_eff), float(df), mr, msp, 1.0 / (4 * tau)],
        [wp.array(e3, dtype=wp.float64, device=device)],
        grid,
        M * row * vals,
        device,
    )
    padded = grid.numpy()
    padded = padded.reshape(S * M, row) if real else padded.view(np.complex128).reshape(S * M, row)
    g = padded[:, msp : msp + mr]  # a view: fold the padding in place (indices wrap mod mr;
    g[:, :msp] += padded[:, mr + msp :]  # the two padding strips and their targets are
    g[:, mr - msp :] += padded[:, :msp]  # disjoint)
    fft = scipy.fft.rfft if real else scipy.fft.fft  # rfft: modes 0..mr/2, enough here
    spec = fft(g, axis=1, workers=cpu_threads())[:, n0 : n0 + F]
    k = np.arange(n0, n0 + F)
    spec *= (math.sqrt(math.pi / tau) / mr) * np.exp(k * k * tau)
    return spec.reshape(S, M, F)


def transfer_functions_images(
    im: ImageSet,
    freqs: np.ndarray,
    c: float = C_SOUND,
    device: str = "cpu",
    method: str = "auto",
    nufft_tol: float = NUFFT_TOL,
) -> np.ndarray:
    """H (S, M, F) complex128 from a prepared ImageSet (reuse it for many frequency sets).

    method: "direct" sums every image at every bin (phasor recurrence on uniform grids, one
    sincos per term otherwise); "nufft" (uniform grids only) grids the images and uses one
    FFT per pair, O(images·24 + F log F) instead of O(images·F); "auto" takes "nufft" for
    uniform grids on the CPU and "direct" elsewhere (a GPU has threads to spare).
    nufft_tol: the NUFFT's accuracy relative to max|H| (the gridding width follows from it).
    """
    freqs = np.ascontiguousarray(np.atleast_1d(np.asarray(freqs, dtype=np.float64)))
    if method not in ("auto", "direct", "nufft"):
        raise ValueError(f"method must be 'auto', 'direct' or 'nufft', got {method!r}")
    S, M = im.pair_start.shape
    F = freqs.shape[0]
    df = _uniform_step(freqs)
    if method == "nufft" and df is None:
        raise ValueError("method 'nufft' needs uniformly spaced frequencies")
    if df is not None and (
        method == "nufft" or (method == "auto" and wp.get_device(device).is_cpu and F >= 8)
    ):
        return _tf_nufft(im, float(freqs[0]), df, F, c, device, nufft_tol)
    if df is not None:
        # One thread per pair on the CPU (threads run one after another, so fewer chunks
        # mean fewer sincos); chunks of _CHUNK bins on a GPU for parallelism.
        chunk = F if wp.get_device(device).is_cpu else _CHUNK
        nchunk = (F + chunk - 1) // chunk
        flat = wp.zeros(S * M * F * 2, dtype=wp.float64, device=device)
        _launch_by_source(
            _k._tf_uniform,
            im,
            [im.order, 1.0 / c, float(freqs[0]), df, F, chunk],
            [],
            flat,
            M * F * 2,
            device,
            extra_dim=(nchunk,),
        )
        return flat.numpy().view(np.complex128).reshape(S, M, F)
    # Arbitrary bins (a flown window's): one sincos per image and bin, split over blocks of
    # sources on the CPU like the uniform path (each (s, m, f) written by one thread).
    out = wp.zeros((S, M, F), dtype=wp.vec2d, device=device)
    head = [im.order, 1.0 / c, wp.array(freqs, dtype=wp.float64, device=device)]
    _launch_by_source(_k._tf_general, im, head, [], out, 1, device, extra_dim=(F,))
    h = out.numpy()
    return h[..., 0] + 1j * h[..., 1]


def _check_points(room: Room, pts: np.ndarray, what: str) -> np.ndarray:
    from acoustics.rooms import room_sdf

    pts = np.atleast_2d(np.asarray(pts, dtype=np.float64))
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"{what} positions must be (n, 3), got {pts.shape}")
    sdf = room_sdf(room, pts)
    bad = np.nonzero(~(sdf < 0))[0]
    if bad.size:
        raise ValueError(
            f"{what} {pts[bad[0]].tolist()} is outside room {room.name!r} "
            f"(signed distance {sdf[bad[0]]:+.3f} m)"
        )
    return pts


def transfer_functions(
    room: Room,
    src: np.ndarray,
    mic: np.ndarray,
    freqs: np.ndarray,
    order: int,
    c: float = C_SOUND,
    device: str = "cpu",
    method: str = "auto",
) -> np.ndarray:
    """Image-source transfer functions H (S, M, F) complex128 [1/m] for src (S, 3) and
    mic (M, 3) [m] at freqs (F,) [Hz]: Σ_images g_i e^{-i2πf d_i/c}/(4π d_i).

    Uniformly spaced freqs use a phasor recurrence (one complex multiply per image and bin);
    others one sincos per image and bin.
    """
    src = _check_points(room, src, "source")
    mic = _check_points(room, mic, "microphone")
    if getattr(room, "field", None) is not None:  # acoustics.naf.FieldRoom: the field's H
        return room.transfer_numpy(src, mic, freqs, c)
    im = build_images(room, src, mic, order, device=device)
    return transfer_functions_images(im, freqs, c=c, device=device, method=method)


def transfer_functions_blocks(
    room: Room,
    src: np.ndarray,
    mic: np.ndarray,
    freq_blocks,
    order: int,
    c: float = C_SOUND,
    device: str = "cpu",
) -> list[np.ndarray]:
    """`transfer_functions` at each frequency array of `freq_blocks`, with the image set
    built once: the images do not depend on frequency, so this equals one
    `transfer_functions` call per block bit for bit (tested) at a fraction of the cost in
    polygon rooms, where building the image tree is most of a low order's work (apartment,
    order 1, 64 sources x 8 mics: 5.2 ms to build, 22 ms to sum 710 bins on one CPU core;
    on a GPU the sum is cheap and the build is the cost; docs/synthesis.md)."""
    src = _check_points(room, src, "source")
    mic = _check_points(room, mic, "microphone")
    if getattr(room, "field", None) is not None:
        return room.transfer_blocks(src, mic, freq_blocks, c)
    im = build_images(room, src, mic, order, device=device)
    return [transfer_functions_images(im, f, c=c, device=device) for f in freq_blocks]


def rir_images(
    im: ImageSet,
    fs: float,
    n: int,
    c: float = C_SOUND,
    pre: float = 0.0,
    fdl: int = FRAC_DELAY_LENGTH,
    device: str = "cpu",
) -> np.ndarray:
    """Time-domain RIRs (S, M, n) from an ImageSet; `pre` [samples] delays every arrival."""
    if fdl < 1 or fdl % 2 != 1:
        raise ValueError(f"fractional delay length must be odd and >= 1, got {fdl}")
    S, M = im.pair_start.shape
    out = wp.zeros((S, M, int(n)), dtype=wp.float64, device=device)
    hann = 0.5 - 0.5 * np.cos(2.0 * np.pi * np.arange(fdl) / (fdl - 1)) if fdl > 1 else np.ones(1)
    inputs = _common_inputs(im, device)
    wp.launch(
        _k._rir_images,
        dim=(S, M),
        inputs=[
            im.order,
            float(fs) / c,
            float(pre),
            int(fdl),
            *inputs,
            wp.array(hann, dtype=wp.float64, device=device),
        ],
        outputs=[out],
        device=device,
    )
    return out.numpy()


def rir(
    room: Room,
    src: np.ndarray,
    mic: np.ndarray,
    order: int,
    fs: float = FS,
    n: int | None = None,
    c: float = C_SOUND,
    device: str = "cpu",
) -> np.ndarray:
    """Time-domain room impulse response (n,) from src (3,) to mic (3,) [m].

    Sample 0 is the emission time; the direct path is a windowed sinc of amplitude
    1/(4πd) centred at d·fs/c. n defaults to the last arrival plus the filter's half length.
    """
    src = _check_points(room, np.asarray(src, dtype=np.float64).reshape(1, -1), "source")
    mic = _check_points(room, np.asarray(mic, dtype=np.float64).reshape(1, -1), "microphone")
    im = build_images(room, src, mic, order, device=device)
    if n is None:
        n = rir_length(im, fs, c)
    if int(n) < 1:
        raise ValueError(f"rir length n must be >= 1, got {n}")
    return rir_images(im, fs, int(n), c=c, device=device)[0, 0]


def rir_length(im: ImageSet, fs: float, c: float = C_SOUND) -> int:
    """Samples needed to hold every arrival of an ImageSet plus the sinc's right half."""
    dmax = 0.0
    if im.vis_d2xy.size:
        dz = np.abs(im.mic[None, :, 2, None] - im.z_img[:, None, :]).max()
        dmax = math.sqrt(im.vis_d2xy.max() + dz * dz)
    return int(math.ceil(dmax * fs / c)) + FRAC_DELAY_LENGTH // 2 + 2


# --------------------------------------------------------------------------------------
# Torch bridge


def transfer_functions_torch(
    room: Room,
    src,
    mic,
    freqs,
    order: int,
    c: float = C_SOUND,
    device: str | None = None,
    direct_torch: bool | None = None,
):
    """Differentiable `transfer_functions`: src (S, 3), mic (M, 3) float tensors ->
    complex tensor (S, M, F) with gradients w.r.t. src and mic (the set of valid images is
    held fixed: it is piecewise constant in the positions). device: the Warp device of the
    kernels; None = that of `src` (a CUDA tensor runs them on its GPU). direct_torch: for
    rectangular rooms, True takes `acoustics.shoebox_torch` (the same sum in torch, on the
    tensors' device, no image set built on the host), False the Warp kernels; None (default)
    takes torch for CUDA tensors and Warp on the CPU (where its threaded kernels with the
    phasor recurrence are ~15x faster than torch's dense sum)."""
    import torch

    field = getattr(room, "field", None) is not None  # acoustics.naf.FieldRoom: its own H
    if direct_torch is None:  # auto: the torch sum where there is no host round trip
        direct_torch = src.device.type == "cuda"
    if field or (room.is_rectangle and direct_torch):  # (the Warp path checks in forward)
        _check_points(room, src.detach().cpu().double().numpy(), "source")
        _check_points(room, mic.detach().cpu().double().numpy(), "microphone")
    if field:
        return room.transfer_torch(src, mic, freqs, c)
    if room.is_rectangle and direct_torch:  # every image valid for every mic: a dense sum
        from acoustics import shoebox_torch

        return shoebox_torch.transfer_torch(room, src, mic, freqs, order, c)
    if device is None:
        device = f"cuda:{src.device.index or 0}" if src.device.type == "cuda" else "cpu"

    class _TF(torch.autograd.Function):
        @staticmethod
        def forward(ctx, src_t, mic_t):
            s_np = src_t.detach().cpu().double().numpy()
            m_np = mic_t.detach().cpu().double().numpy()
            s_np = _check_points(room, s_np, "source")
            m_np = _check_points(room, m_np, "microphone")
            im = build_images(room, s_np, m_np, order, device=device)
            f_np = np.atleast_1d(np.asarray(freqs, dtype=np.float64))
            h = transfer_functions_images(im, f_np, c=c, device=device)
            ctx.im, ctx.freqs = im, f_np
            ctx.dtype, ctx.dev = src_t.dtype, src_t.device
            cdtype = torch.complex128 if src_t.dtype == torch.float64 else torch.complex64
            return torch.as_tensor(h, dtype=cdtype, device=src_t.device)

        @staticmethod
        def backward(ctx, grad_h):
            im = ctx.im
            g = grad_h.detach().cpu().to(torch.complex128).numpy()
            g2 = np.ascontiguousarray(np.stack([g.real, g.imag], axis=-1))
            S, M = im.pair_start.shape
            gs = wp.zeros((S, M), dtype=wp.vec3d, device=device)
            gm = wp.zeros((S, M), dtype=wp.vec3d, device=device)
            wp.launch(
                _k._tf_grad,
                dim=(S, M),
                inputs=[
                    im.order,
                    1.0 / c,
                    wp.array(ctx.freqs, dtype=wp.float64, device=device),
                    wp.array(g2, dtype=wp.vec2d, device=device),
                    wp.array(im.pair_start, dtype=int, device=device),
                    wp.array(im.pair_end, dtype=int, device=device),
                    wp.array(im.vis_img, dtype=wp.vec2d, device=device),
                    wp.array(im.vis_rot, dtype=wp.mat22d, device=device),
                    wp.array(im.vis_g, dtype=wp.float64, device=device),
                    wp.array(im.vis_n, dtype=int, device=device),
                    wp.array(im.z_img, dtype=wp.float64, device=device),
                    wp.array(im.z_sign, dtype=wp.float64, device=device),
                    wp.array(im.z_g, dtype=wp.float64, device=device),
                    wp.array(im.z_n, dtype=int, device=device),
                    wp.array(im.mic, dtype=wp.vec3d, device=device),
                ],
                outputs=[gs, gm],
                device=device,
            )
            gsrc = gs.numpy().sum(axis=1)
            gmic = gm.numpy().sum(axis=0)
            return (
                torch.as_tensor(gsrc, dtype=ctx.dtype, device=ctx.dev),
                torch.as_tensor(gmic, dtype=ctx.dtype, device=ctx.dev),
            )

    return _TF.apply(src, mic)


# --------------------------------------------------------------------------------------
# Slow reference: full 3D depth-first search with 3D backtracking (pure Python/NumPy)


def _faces(room: Room):
    """Planar faces as (kind, normal (3,), offset, data): walls then floor, ceiling."""
    a, b = room.walls
    faces = []
    for w in range(room.nwall):
        t = b[w] - a[w]
        n = np.array([t[1], -t[0], 0.0]) / np.linalg.norm(t)
        faces.append(("wall", n, float(n[:2] @ a[w]), (a[w], b[w])))
    faces.append(("floor", np.array([0.0, 0.0, -1.0]), 0.0, None))
    faces.append(("ceiling", np.array([0.0, 0.0, 1.0]), room.height, None))
    return faces


def _hit_face(room: Room, face, p: np.ndarray, q: np.ndarray):
    """Point where segment p->q crosses the face's plane inside the face, or None."""
    from acoustics.rooms import _inside_2d

    kind, n, off, data = face
    den = n @ (q - p)
    if den == 0.0:
        return None
    t = (off - n @ p) / den
    if not (0.0 < t < 1.0):
        return None
    x = p + t * (q - p)
    if kind == "wall":
        a, b = data
        ab = b - a
        u = ((x[:2] - a) @ ab) / (ab @ ab)
        if not (0.0 <= u <= 1.0 and 0.0 <= x[2] <= room.height):
            return None
    elif not _inside_2d(np.asarray(room.floor), x[None, :2])[0]:
        return None
    return x


def _blocked_ref(room, faces, p, q, skip) -> bool:
    eps = 1e-9
    for fi, face in enumerate(faces):
        if fi in skip or face[0] != "wall":
            continue  # floor/ceiling cannot block a path between two points inside
        x = _hit_face(room, face, p, q)
        if x is not None:
            t = np.linalg.norm(x - p) / np.linalg.norm(q - p)
            if eps < t < 1 - eps:
                return True
    return False


def _images_reference(room: Room, src: np.ndarray, mic: np.ndarray, order: int):
    """List of (distance, gain) of the valid 3D images for one source-mic pair."""
    faces = _faces(room)
    refl = {
        "wall": math.sqrt(1 - room.absorption_walls),
        "floor": math.sqrt(1 - room.absorption_floor),
        "ceiling": math.sqrt(1 - room.absorption_ceiling),
    }
    out = []

    def valid(chain):  # chain: [(pos, face index)] from the source outwards
        p, prev = mic, None
        for pos, fi in reversed(chain[1:]):
            x = _hit_face(room, faces[fi], p, pos)
            if x is None:
                return False
            if _blocked_ref(room, faces, p, x, {fi, prev}):
                return False
            p, prev = x, fi
        return not _blocked_ref(room, faces, p, chain[0][0], {prev})

    def dfs(chain, gain):
        pos, last = chain[-1]
        if valid(chain):
            out.append((float(np.linalg.norm(mic - pos)), gain))
        if len(chain) - 1 == order:
            return
        for fi, (kind, n, off, _) in enumerate(faces):
            dist = off - n @ pos
            if fi == last or dist <= 1e-12:
                continue
            dfs([*chain, (pos + 2 * dist * n, fi)], gain * refl[kind])

    dfs([(np.asarray(src, dtype=np.float64), None)], 1.0)
    return out


def transfer_functions_reference(
    room: Room, src: np.ndarray, mic: np.ndarray, freqs: np.ndarray, order: int, c: float = C_SOUND
) -> np.ndarray:
    """Slow, obviously right H (S, M, F): full 3D image DFS and backtracking per pair."""
    src = np.atleast_2d(np.asarray(src, dtype=np.float64))
    mic = np.atleast_2d(np.asarray(mic, dtype=np.float64))
    freqs = np.atleast_1d(np.asarray(freqs, dtype=np.float64))
    h = np.zeros((src.shape[0], mic.shape[0], freqs.shape[0]), dtype=np.complex128)
    for s in range(src.shape[0]):
        for m in range(mic.shape[0]):
            for d, g in _images_reference(room, src[s], mic[m], order):
                h[s, m] += g * np.exp(-2j * np.pi * freqs * d / c) / (4 * np.pi * d)
    return h


def rir_reference(
    room: Room,
    src: np.ndarray,
    mic: np.ndarray,
    order: int,
    fs: float,
    n: int,
    c: float = C_SOUND,
    pre: float = 0.0,
    fdl: int = FRAC_DELAY_LENGTH,
) -> np.ndarray:
    """Slow reference RIR (n,): the windowed sinc of each image written out in NumPy."""
    out = np.zeros(int(n))
    half = (fdl - 1) // 2
    k = np.arange(fdl)
    hann = 0.5 - 0.5 * np.cos(2 * np.pi * k / (fdl - 1))
    for d, g in _images_reference(room, np.asarray(src, float), np.asarray(mic, float), order):
        tau = d * fs / c + pre
        ip = math.floor(tau)
        taps = g / (4 * np.pi * d) * hann * np.sinc(k - half - (tau - ip))
        idx = ip - half + k
        keep = (idx >= 0) & (idx < n)
        out[idx[keep]] += taps[keep]
    return out

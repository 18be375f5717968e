"""Warp kernels of the gridded image sum (`acoustics.grid_ism`): spread every image of a
shoebox lattice onto one period's grid with the exponential-of-semicircle kernel.

For one (source, mic) pair each image i adds a_i·φ(n − x_i) at the grid points n within
W/2 of its delay x_i (grid units, folded modulo the grid length Mr), with
a_i = g_i/(4π d_i) and φ(u) = exp(β(sqrt(1 − (2u/W)²) − 1)). `acoustics.grid_ism` takes
the rFFT of the grid and divides by φ's Fourier transform.

Two kernels, the same arithmetic: `_grid_rows` (any device, one thread per pair writing its
own row, all in float64: the CPU path and the reference of the other), and `_grid_tables`
(CUDA only, one block of `BLOCK` threads per pair: the pair's squared per-axis distances
tabulated in shared memory first, delays in float64, weights in float32; the images are
split over the block's threads, which add into the pair's grid in shared memory with shared
atomics, then copy it out as float32). A CUDA twin computing each image's geometry as
`_grid_rows` does was measured 5 % slower on an H200 (docs/benchmarks.md, sixteenth
session) and removed. `_grid_fixed` accumulates in int32 fixed point instead; `lean_kernel`
(the default since the twenty-second session) is `_grid_fixed` with less work an image:
2.5× on an H200 at the same error (docs/benchmarks.md).
"""

import numpy as np
import warp as wp

BLOCK = 256
"""Threads per pair (one CUDA block) of `_grid_tables`."""

GRID_MAX = 8192
"""Largest grid (points per period) `_grid_tables` holds in shared memory (32 KiB)."""


@wp.func
def _axis(n: int, length: wp.float64, x: wp.float64) -> wp.float64:
    """Image coordinate along one axis: n·L + x (n even) or (n+1)·L − x (n odd)."""
    if n % 2 != 0:
        return wp.float64(n + 1) * length - x
    return wp.float64(n) * length + x


@wp.kernel(enable_backward=False)
def _grid_rows(
    nimg: wp.array(dtype=int),
    gains: wp.array(dtype=wp.float64),
    box: wp.array(dtype=wp.float64),
    src: wp.array(dtype=wp.float64),
    mic: wp.array(dtype=wp.float64),
    S: int,
    M: int,
    mr: int,
    width: int,
    beta: wp.float64,
    scale: wp.float64,
    p0: int,
    out: wp.array(dtype=wp.float64),
):
    """out[p·mr + n] = Σ_i a_i φ(n − x_i) for pair p = p0 + tid = (b·S + s)·M + m (zeroed
    by the caller).

    nimg (3I,) image indices, gains (I,), box (Lx, Ly, Lz) [m]; src (3BS,), mic (3BM,) in
    box coordinates [m]; scale = grid points per metre of path (fs·mr/(c·period))."""
    p = wp.tid() + p0
    m = p % M
    s = (p // M) % S
    b = p // (S * M)
    sb = 3 * (b * S + s)
    mb = 3 * (b * M + m)
    row = p * mr
    half = wp.float64(width) * wp.float64(0.5)
    two_w = wp.float64(2.0) / wp.float64(width)
    four_pi = wp.float64(12.566370614359172)
    fmr = wp.float64(mr)
    one = wp.float64(1.0)
    for i in range(gains.shape[0]):
        dx = _axis(nimg[3 * i], box[0], src[sb]) - mic[mb]
        dy = _axis(nimg[3 * i + 1], box[1], src[sb + 1]) - mic[mb + 1]
        dz = _axis(nimg[3 * i + 2], box[2], src[sb + 2]) - mic[mb + 2]
        d = wp.sqrt(dx * dx + dy * dy + dz * dz)
        a = gains[i] / (four_pi * d)
        x = d * scale
        x = x - fmr * wp.floor(x / fmr)
        n0 = int(wp.floor(x - half)) + 1
        fr = x - wp.float64(n0)
        for j in range(width):
            u = (wp.float64(j) - fr) * two_w
            q = one - u * u
            if q > wp.float64(0.0):
                w = wp.exp(beta * (wp.sqrt(q) - one))
                n = n0 + j
                if n < 0:
                    n += mr
                elif n >= mr:
                    n -= mr
                out[row + n] = out[row + n] + a * w


AXIS_MAX = 64
"""Largest order `_grid_tables` takes (its per-axis tables hold 2·AXIS_MAX + 1 entries)."""


def _quantum(far: float | None = None) -> str:
    """The block's sum of its threads' asum (plus `far`, a bound on the images they did not
    sum) and the fixed-point quantum qs = 2^30/Σ|a_i| from it (0 when the sum is 0): the end
    of the int32 kernels' bound pass."""
    start = "float total = 0.0f;" if far is None else f"float total = {float(far):.9e}f;"
    return f"""    for (int o = 16; o > 0; o >>= 1) asum += __shfl_down_sync(0xffffffffu, asum, o);
    if ((t & 31) == 0) part[t >> 5] = asum;
    __syncthreads();
    if (t == 0) {{
        {start}
        for (int k = 0; k < {BLOCK // 32}; ++k) total += part[k];
        part[0] = total > 0.0f ? 1073741824.0f / total : 0.0f;
    }}
    __syncthreads();
    const float qs = part[0];"""


def _snippet(
    fixed: bool,
    bound: str | None = None,
    weight: str | None = None,
    add: str | None = None,
    after: str = "",
) -> str:
    """The CUDA body of `_grid_tables` (float32 shared atomics) or `_grid_fixed` (int32
    fixed-point shared atomics: a pass over the images first bounds every cell by
    Σ|a_i|, which sets the quantum Σ|a_i|/2^30).

    The other arguments replace one stage each (defaults: the kernels' own), for
    `benchmarks/grid_ablate.py`, which times variants that leave a stage out: `bound` the
    first pass (it must define `const float qs`; "{default}" in it stands for the
    kernel's own), `weight` the tap weight (a float expression of q = 1 − u², the
    kernel's argument), `add` the statement adding `v` (the
    weighted value, already scaled by qs when `fixed`) at grid index n, `after` code run
    by each thread after its images (before the block's barrier)."""
    grid_t = "int" if fixed else "float"
    default_bound = (
        f"""
    float asum = 0.0f;
    for (int i = t; i < nimage; i += {BLOCK}) {{
        const int q3 = packed[i];
        const double d = sqrt(ax[0][q3 & 255] + ax[1][(q3 >> 8) & 255] + ax[2][(q3 >> 16) & 255]);
        asum += fabsf(__fdividef(gain4pi[i], (float)d));
    }}
{_quantum()}"""
        if fixed
        else ""
    )
    bound = default_bound if bound is None else bound.replace("{default}", default_bound)
    weight = "__expf(beta * (sqrtf(q) - 1.0f))" if weight is None else weight
    value = f"__float2int_rn(a * qs * {weight})" if fixed else f"a * {weight}"
    if add is None:
        add = "atomicAdd(&grid[n], v);"
    add = f"{{ const {grid_t} v = {value}; {add} }}"
    store = (
        "const float inv = qs > 0.0f ? 1.0f / qs : 0.0f;\n"
        f"    for (int n = t; n < mr; n += {BLOCK}) out[p * mr + n] = (float)grid[n] * inv;"
        if fixed
        else f"for (int n = t; n < mr; n += {BLOCK}) out[p * mr + n] = grid[n];"
    )
    return f"""
#if defined(__CUDA_ARCH__)
    __shared__ {grid_t} grid[{GRID_MAX}];
    __shared__ double ax[3][{2 * AXIS_MAX + 1}];
    __shared__ float part[{BLOCK // 32}];
    const int t = tid % {BLOCK};
    const long long p = tid / {BLOCK};
    const int m = (int)(p % M);
    const int s = (int)((p / M) % S);
    const long long b = p / ((long long)S * M);
    for (int n = t; n < mr; n += {BLOCK}) grid[n] = 0;
    const int na = 2 * order + 1;
    for (int k = t; k < 3 * na; k += {BLOCK}) {{
        const int axis = k / na, n = k % na - order;
        const double L = box[axis], x = src[3 * (b * S + s) + axis];
        const double c = (n % 2 != 0) ? (n + 1) * L - x : n * L + x;
        const double d = c - mic[3 * (b * M + m) + axis];
        ax[axis][k % na] = d * d;
    }}
    const int nimage = packed.shape[0];
    __syncthreads();{bound}
    const double half = 0.5 * width, fmr = (double)mr, inv_fmr = 1.0 / fmr;
    const float two_w = 2.0f / (float)width;
    for (int i = t; i < nimage; i += {BLOCK}) {{
        const int q3 = packed[i];
        const double d = sqrt(ax[0][q3 & 255] + ax[1][(q3 >> 8) & 255] + ax[2][(q3 >> 16) & 255]);
        const float a = __fdividef(gain4pi[i], (float)d);
        double x = d * scale;
        x -= fmr * floor(x * inv_fmr);
        const int n0 = (int)floor(x - half) + 1;
        const float fr = (float)(x - (double)n0);
        for (int j = 0; j < width; ++j) {{
            const float u = ((float)j - fr) * two_w;
            const float q = 1.0f - u * u;
            if (q > 0.0f) {{
                int n = n0 + j;
                if (n < 0) n += mr; else if (n >= mr) n -= mr;
                {add}
            }}
        }}
    }}{after}
    __syncthreads();
    {store}
#endif
"""


def spread_kernel(snippet: str):
    """A CUDA kernel of the gridded sum running `snippet` (a body from `_snippet`), one block
    of `BLOCK` threads per pair (launch with dim = pairs·BLOCK and block_dim = BLOCK; mr ≤
    GRID_MAX; order ≤ AXIS_MAX); out float32 (pairs·mr,), fully written. Inputs: the image
    indices packed into one int ((nx + order) | (ny + order) << 8 | (nz + order) << 16),
    gains float32 g/(4π), box, src (3BS,), mic (3BM,) float64 in box coordinates, scale as
    `_grid_rows`'. The snippet is empty in a CPU build (`acoustics.grid_ism` launches these
    on CUDA only)."""

    @wp.func_native(snippet)
    def spread(
        packed: wp.array(dtype=int),
        gain4pi: wp.array(dtype=wp.float32),
        box: wp.array(dtype=wp.float64),
        src: wp.array(dtype=wp.float64),
        mic: wp.array(dtype=wp.float64),
        S: int,
        M: int,
        order: int,
        mr: int,
        width: int,
        beta: wp.float32,
        scale: wp.float64,
        out: wp.array(dtype=wp.float32),
        tid: int,
    ): ...

    @wp.kernel(enable_backward=False, module="unique")
    def kernel(
        packed: wp.array(dtype=int),
        gain4pi: wp.array(dtype=wp.float32),
        box: wp.array(dtype=wp.float64),
        src: wp.array(dtype=wp.float64),
        mic: wp.array(dtype=wp.float64),
        S: int,
        M: int,
        order: int,
        mr: int,
        width: int,
        beta: wp.float32,
        scale: wp.float64,
        out: wp.array(dtype=wp.float32),
    ):
        spread(packed, gain4pi, box, src, mic, S, M, order, mr, width, beta, scale, out, wp.tid())

    return kernel


_grid_tables = spread_kernel(_snippet(fixed=False))
"""`_grid_rows` on CUDA, float32 shared atomics: the pair's squared per-axis distances are
tabulated in shared memory first (d² = X²[nx] + Y²[ny] + Z²[nz]: two adds per image), no
float64 division in the loop."""

_grid_fixed = spread_kernel(_snippet(fixed=True))
"""`_grid_tables` accumulating in int32 fixed point: shared-memory float atomics are a
compare-and-swap loop on NVIDIA GPUs, integer ones a single instruction, and integer sums
do not depend on the order the threads add in (the result is bit for bit the same on every
run and in every batch). A first pass over the images sums |a_i| (the block's reduction);
the quantum Σ|a_i|/2^30 keeps every cell, a sum of some of those terms times kernel
weights ≤ 1, inside int32 with a factor 2 to spare. Rounding error: ~5e-7 of max|H| at
order 26 in `room` (emulated in NumPy), beside the float32 taps' ~1e-6."""


HORNER_DEGREE = {5: 6, 7: 8}
"""Degree of `lean_kernel`'s per-tap polynomials by width: the lowest whose float32 Horner
value is within e^-β of φ (W = 5: 7.5e-6, W = 7: 7.6e-8; φ's own edge, e^-β, is the
floor: a polynomial cannot follow the square root's infinite slope at |u| = 1)."""

LEAN_GRIDS = (1024, 2048, 4096, GRID_MAX)
"""Shared grid capacities `lean_kernel` is built for (the smallest that holds mr is used:
a 4 096-point grid takes 16 KiB a block where GRID_MAX takes 32 KiB)."""


def horner_coefficients(width: int, beta: float, degree: int | None = None):
    """(width, degree + 1) float64 monomial coefficients, highest power first, of φ at the
    taps: tap j of an image whose delay has fractional part e = frac(x − W/2) sits at
    z_j = j + 1 − W/2 − e, and φ(2z_j/W) ≈ Σ_k c[j, k]·s^(degree − k) with s = 2e − 1 in
    [−1, 1) (a Chebyshev fit on 4 001 points, converted to monomials)."""
    degree = HORNER_DEGREE[width] if degree is None else int(degree)
    e = np.linspace(0.0, 1.0, 4001)
    s = 2.0 * e - 1.0
    out = np.empty((width, degree + 1))
    for j in range(width):
        u = 2.0 * (j + 1 - width / 2 - e) / width
        q = np.clip(1.0 - u * u, 0.0, None)
        phi = np.where(q > 0.0, np.exp(beta * (np.sqrt(q) - 1.0)), 0.0)
        c = np.polynomial.chebyshev.chebfit(s, phi, degree)
        out[j] = np.polynomial.chebyshev.cheb2poly(c)[::-1]
    return out


def horner_weights(coef, e):
    """The float32 tap weights (..., W) that `lean_kernel` computes for fractional parts
    e (...,): Horner in float32 on s = 2e − 1 with `horner_coefficients`' float32 values
    (the NumPy twin of the CUDA code, for tests)."""
    c = np.asarray(coef, np.float32)
    s = (np.float32(2.0) * np.asarray(e, np.float32) - np.float32(1.0))[..., None]
    acc = np.broadcast_to(c[:, 0], s.shape[:-1] + (c.shape[0],)).astype(np.float32)
    for k in range(1, c.shape[1]):
        acc = (acc * s + c[:, k]).astype(np.float32)
    return acc


def lean_snippet(
    grid_cap: int, width: int, pow2: bool, beta: float, taps: str = "horner", far=None
):
    """The CUDA body of `lean_kernel`: `_grid_fixed`'s int32 fixed-point sum with the
    per-image work cut down, each cut checked against `_grid_fixed` on the GPU
    (`benchmarks/grid_ablate.py`):

    - the shared grid holds `grid_cap` + W − 1 points (not GRID_MAX): a tap never wraps (the
      W − 1 points past mr fold back onto the first when the grid is stored), and smaller
      blocks fit more of them on an SM;
    - the bound pass: float32 squared distances and `rsqrtf` (it only sets the quantum,
      with a factor 2 to spare);
    - the distance: float32 `rsqrtf` refined by one float64 Newton step (relative error
      ~1e-13 against float64 `sqrt`'s ~1e-16: 1e-11 m at 100 m), the amplitude g·r in float32;
    - the delay's cell and fraction with one float64 floor; mr a power of two (`pow2`):
      the cell by a mask;
    - the taps (W and β fixed when the kernel is built, the loop unrolled): `taps="horner"`
      a degree-HORNER_DEGREE[W] polynomial each, float32 FMAs with literal coefficients
      (`horner_coefficients`); `taps="mufu"` φ itself with the fast intrinsics (`rsqrtf`,
      `__expf`), for the ablation;
    - `far` = (nnear, bound) (`grid_ism.far_bound`, the images in its order): the bound pass
      sums the nnear near images only and adds the far ones' pair-independent bound (a
      candidate, for the ablation: valid for sources and mics inside the box)."""
    if taps not in ("horner", "mufu"):
        raise ValueError(f"taps must be 'horner' or 'mufu', got {taps!r}")
    W = int(width)
    cells = grid_cap + W - 1
    if taps == "horner":
        coef = horner_coefficients(W, beta)
        lines = []
        for j in range(W):
            expr = f"{float(coef[j, 0]):.9e}f"
            for c in coef[j, 1:]:
                expr = f"fmaf({expr}, s, {float(c):.9e}f)"
            lines.append(f"w[{j}] = {expr};")
        tapw = "\n            ".join(lines)
    else:
        tapw = (
            f"for (int j = 0; j < {W}; ++j) {{\n"
            f"                const float u = ((float)(j + 1) - {W / 2!r}f - e) * {2.0 / W!r}f;\n"
            "                const float q = 1.0f - u * u;\n"
            f"                w[j] = q > 0.0f ? __expf({beta!r}f * (q * rsqrtf(q) - 1.0f))"
            " : 0.0f;\n"
            "            }"
        )
    nimage_bound = "nimage" if far is None else f"min(nimage, {int(far[0])})"
    cell = (
        "n0 & (mr - 1)"
        if pow2  # else a float quotient, off by one at most: corrected
        else "n0 - mr * (int)floorf((float)n0 * inv_mr);\n"
        "        c0 += c0 < 0 ? mr : 0;\n        c0 -= c0 >= mr ? mr : 0"
    )
    return f"""
#if defined(__CUDA_ARCH__)
    __shared__ int grid[{cells}];
    __shared__ double ax[3][{2 * AXIS_MAX + 1}];
    __shared__ float axf[3][{2 * AXIS_MAX + 1}];
    __shared__ float part[{BLOCK // 32}];
    const int t = tid % {BLOCK};
    const long long p = tid / {BLOCK};
    const int m = (int)(p % M);
    const int s0 = (int)((p / M) % S);
    const long long b = p / ((long long)S * M);
    const int ncell = mr + {W - 1};
    for (int n = t; n < ncell; n += {BLOCK}) grid[n] = 0;
    const int na = 2 * order + 1;
    for (int k = t; k < 3 * na; k += {BLOCK}) {{
        const int axis = k / na, n = k % na - order;
        const double L = box[axis], x = src[3 * (b * S + s0) + axis];
        const double c = (n % 2 != 0) ? (n + 1) * L - x : n * L + x;
        const double d = c - mic[3 * (b * M + m) + axis];
        ax[axis][k % na] = d * d;
        axf[axis][k % na] = (float)(d * d);
    }}
    const int nimage = packed.shape[0];
    __syncthreads();
    float asum = 0.0f;
    for (int i = t; i < {nimage_bound}; i += {BLOCK}) {{
        const int q3 = packed[i];
        const float d2 = axf[0][q3 & 255] + axf[1][(q3 >> 8) & 255] + axf[2][(q3 >> 16) & 255];
        asum += fabsf(gain4pi[i]) * rsqrtf(d2);
    }}
{_quantum(None if far is None else 1.0001 * far[1])}
    const double half = {W / 2!r};
    const float inv_mr = 1.0f / (float)mr;
    float w[{W}];
    for (int i = t; i < nimage; i += {BLOCK}) {{
        const int q3 = packed[i];
        const double d2 = ax[0][q3 & 255] + ax[1][(q3 >> 8) & 255] + ax[2][(q3 >> 16) & 255];
        const float r = rsqrtf((float)d2);
        const double d0 = d2 * (double)r;
        const double d = fma(fma(-d0, d0, d2), 0.5 * (double)r, d0);
        const float aq = gain4pi[i] * r * qs;
        const double xm = d * scale - half;
        const double fl = floor(xm);
        const float e = (float)(xm - fl);
        const int n0 = (int)fl + 1;
        int c0 = {cell};
        {{
            const float s = 2.0f * e - 1.0f;
            {tapw}
        }}
#pragma unroll
        for (int j = 0; j < {W}; ++j) atomicAdd(&grid[c0 + j], __float2int_rn(aq * w[j]));
    }}
    __syncthreads();
    const float inv = qs > 0.0f ? 1.0f / qs : 0.0f;
    for (int n = t; n < mr; n += {BLOCK}) {{
        const int v = grid[n] + (n < {W - 1} ? grid[n + mr] : 0);
        out[p * mr + n] = (float)v * inv;
    }}
#endif
"""


_LEAN: dict = {}


def lean_kernel(mr: int, width: int, beta: float, taps: str = "horner", far=None):
    """`lean_snippet`'s kernel for grids of `mr` points (the smallest of LEAN_GRIDS that
    holds it; mr ≤ GRID_MAX) and `width` taps of shape β, built once per key; the launch
    is `spread_kernel`'s (its width and beta arguments are ignored: they are built in).
    `far`: `lean_snippet`'s (launch on the lattice in `grid_ism.far_bound`'s order)."""
    if mr > GRID_MAX:
        raise ValueError(f"a grid of {mr} points exceeds the kernel's {GRID_MAX}")
    if taps == "horner" and width not in HORNER_DEGREE:
        raise ValueError(f"the Horner taps exist for widths {sorted(HORNER_DEGREE)}, got {width}")
    cap = next(g for g in LEAN_GRIDS if g >= mr)
    pow2 = mr & (mr - 1) == 0
    far = None if far is None else (int(far[0]), float(far[1]))
    key = (cap, int(width), bool(pow2), float(beta), taps, far)
    if key not in _LEAN:
        _LEAN[key] = spread_kernel(lean_snippet(cap, width, pow2, beta, taps, far))
    return _LEAN[key]

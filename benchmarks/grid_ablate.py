"""Where the CUDA gridded image sum's time goes (`acoustics.grid_kernels._grid_fixed`).

Without hardware counters, time variants of the kernel that leave one stage out or make it
cheaper, on the same inputs, in one process, and take differences:

- `full`: the kernel as shipped (W = CUDA_WIDTH taps per image);
- `W=k`: the same kernel with k taps (the slope over k is the cost of a tap, the intercept
  the per-image geometry and the first pass);
- `bound-rsqrt`: the first pass (Σ|a_i|, which sets the fixed-point quantum) with a float
  reciprocal square root instead of a float64 square root and a division — a candidate
  change: its output is compared with `full`'s;
- `no-bound`: no first pass at all (a constant quantum: timing only);
- `float-dist`: the main pass's float64 square root in float32 (timing only: the delays
  need float64);
- `const-tap`: the tap weight q = 1 − u² instead of exp(β(sqrt(q) − 1)) (timing only);
- `no-atomic`: each thread sums its taps in a register and adds once at the end, instead of
  one shared atomic per tap (timing only).

and the candidate that replaces it, `grid_kernels.lean_kernel` (every cut at once), with
variants that take one cut back:

- `lean`: polynomial taps, float32 bound pass, refined float32 square root, a grid sized to
  mr (W = CUDA_WIDTH); `lean W=5` the same with five taps (compared with `full` at W = 5);
- `lean-mufu`: `lean` with φ itself as the taps (fast `rsqrtf` and `__expf`);
- `lean-8192`: `lean` with the GRID_MAX-point shared grid (fewer blocks an SM);
- `lean-farbound`: `lean` whose bound pass sums only the 27 near images and adds
  `grid_ism.far_bound`'s pair-independent bound on the rest (a candidate).

"timing only" variants compute wrong grids on purpose; `bound-rsqrt` and the `lean` rows
must agree with `full` (the `lean` ones to the polynomial's ~1e-7 of the largest cell).
CUDA only (`--device cuda`); on the CPU `--compile-only` builds
every variant's PTX for sm_90 (a check that the generated code compiles).

    PYTHONPATH=. python -P benchmarks/grid_ablate.py --device cuda --batch 64 --order 26
"""

import argparse
import math
import sys
import tempfile
import time

import numpy as np
import torch
import warp as wp

from acoustics import grid_ism
from acoustics import grid_kernels as K
from acoustics.rooms import load_room

_BOUND_GEOMETRY = (
    "const double d = sqrt(ax[0][q3 & 255] + ax[1][(q3 >> 8) & 255] + ax[2][(q3 >> 16) & 255]);\n"
    "        asum += fabsf(__fdividef(gain4pi[i], (float)d));"
)
_BOUND_RSQRT = (
    "const float d2 = (float)(ax[0][q3 & 255] + ax[1][(q3 >> 8) & 255]"
    " + ax[2][(q3 >> 16) & 255]);\n"
    "        asum += fabsf(gain4pi[i]) * rsqrtf(d2);"
)
_MAIN_DIST = (
    "const double d = sqrt(ax[0][q3 & 255] + ax[1][(q3 >> 8) & 255] + ax[2][(q3 >> 16) & 255]);\n"
    "        const float a"
)
_MAIN_FLOAT = (
    "const double d = (double)sqrtf((float)(ax[0][q3 & 255] + ax[1][(q3 >> 8) & 255]"
    " + ax[2][(q3 >> 16) & 255]));\n        const float a"
)


def variant_snippets() -> dict[str, str]:
    """CUDA bodies of the variants (see the module docstring), from `K._snippet`."""
    full = K._snippet(True)
    if full.count(_BOUND_GEOMETRY) != 1 or full.count(_MAIN_DIST) != 1:
        raise RuntimeError("grid_kernels._snippet changed: update benchmarks/grid_ablate.py")
    return {
        "full": full,
        "bound-rsqrt": full.replace(_BOUND_GEOMETRY, _BOUND_RSQRT),
        "no-bound": K._snippet(True, bound="\n    const float qs = 1.0e3f;"),
        "float-dist": full.replace(_MAIN_DIST, _MAIN_FLOAT),
        "const-tap": K._snippet(True, weight="q"),
        "no-atomic": K._snippet(
            True,
            bound="{default}\n    int acc = 0;",
            add="acc += v;",
            after="\n    atomicAdd(&grid[t % mr], acc);",
        ),
    }


def _inputs(room_name: str, order: int, batch: int, S: int, M: int, seed: int, device):
    room = load_room(room_name)
    lo, hi = (np.asarray(v, np.float64) for v in room.bbox)
    rng = np.random.default_rng(seed)
    h = float(room.height)

    def draw(n):
        xy = lo + 0.5 + rng.random((batch, n, 2)) * (hi - lo - 1.0)
        z = 0.5 + rng.random((batch, n, 1)) * (h - 1.0)
        return torch.as_tensor(np.concatenate([xy, z], axis=2), device=device)

    return room, draw(S), draw(M)


def _launch(kern, tr, src, mic, mr, width, near_first=False):
    """`GridTransfer.grid`'s CUDA launch with another kernel; returns the float32 grids."""
    return tr.cuda_grid(kern, src, mic, mr, width, near_first)


def _time(fn, reps: int) -> float:
    fn()
    torch.cuda.synchronize()
    best = math.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--room", default="room")
    ap.add_argument("--order", type=int, default=26, help="image order (the field's: 26)")
    ap.add_argument("--batch", type=int, default=64, help="samples of 64 x 8 pairs a launch")
    ap.add_argument("--kmax", type=int, default=710, help="largest bin (sets the grid size)")
    ap.add_argument("--widths", default="1,3,5,7", help="taps per image for the W=k rows")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--compile-only", action="store_true", help="build every variant's PTX")
    ap.add_argument("--only", default=None, help="comma-separated variants (default: all)")
    args = ap.parse_args(argv)
    wp.init()
    snippets = variant_snippets()
    lean_names = ("lean", "lean-mufu", "lean-8192", "lean W=5", "lean-farbound")
    keep = [v.strip() for v in args.only.split(",")] if args.only else None
    if keep:
        unknown = set(keep) - set(snippets) - set(lean_names)
        if unknown:
            known = sorted([*snippets, *lean_names])
            ap.error(f"--only: unknown variants {sorted(unknown)}; known: {known}")
        snippets = {k: snippets[k] for k in keep if k in snippets}
    kernels = {name: K.spread_kernel(text) for name, text in snippets.items()}
    room = load_room(args.room)
    tr = grid_ism.GridTransfer(room, args.order)
    mr = grid_ism.grid_size(args.kmax, tr.period)
    w0 = grid_ism.CUDA_WIDTH
    beta = grid_ism.BETA_PER_WIDTH * w0
    widths = {name: w0 for name in kernels}
    lean = {
        "lean": (K.lean_kernel(mr, w0, beta), w0),
        "lean-mufu": (K.lean_kernel(mr, w0, beta, taps="mufu"), w0),
        "lean-8192": (
            K.spread_kernel(K.lean_snippet(K.GRID_MAX, w0, mr & (mr - 1) == 0, beta)),
            w0,
        ),
        "lean W=5": (K.lean_kernel(mr, 5, grid_ism.BETA_PER_WIDTH * 5), 5),
        "lean-farbound": (K.lean_kernel(mr, w0, beta, far=grid_ism.far_bound(tr.lattice)[1:]), w0),
    }
    for name, (kern, w) in lean.items():
        if keep is None or name in keep:
            kernels[name], widths[name] = kern, w
    if args.compile_only:
        for name, kern in kernels.items():
            with tempfile.TemporaryDirectory() as d:
                wp.compile_aot_module(kern.module, arch=90, module_dir=d, use_ptx=True)
            print(f"{name}: compiled for sm_90")
        return 0
    if not args.device.startswith("cuda") or not torch.cuda.is_available():
        print("grid_ablate: needs --device cuda on a machine with a GPU (or --compile-only)")
        return 2
    dev = torch.device(args.device)
    _, src, mic = _inputs(args.room, args.order, args.batch, 64, 8, args.seed, dev)
    pairs = args.batch * 64 * 8
    print(
        f"room {args.room}, order {args.order} ({tr.nimage} images a pair), {pairs} pairs "
        f"({args.batch} samples of 64 x 8), grid {mr}, best of {args.reps}; "
        f"{torch.cuda.get_device_name(dev)}"
    )
    full = kernels.get("full") or K.spread_kernel(K._snippet(True))
    refs = {}
    rows = []
    for name, kern in kernels.items():
        w = widths[name]
        nf = name == "lean-farbound"  # (its lattice near images first)
        t = _time(lambda k=kern, w=w, nf=nf: _launch(k, tr, src, mic, mr, w, nf), args.reps)
        dev_err = ""
        if name in ("full", "bound-rsqrt") or name.startswith("lean"):
            if w not in refs:
                refs[w] = _launch(full, tr, src, mic, mr, w)
            got = _launch(kern, tr, src, mic, mr, w, nf)
            dev_err = f"{float((got - refs[w]).abs().max() / refs[w].abs().max()):.1e}"
        rows.append((name, w, t, dev_err))
    for w in (int(v) for v in args.widths.split(",")):
        if args.only:
            break
        t = _time(lambda w=w: _launch(full, tr, src, mic, mr, w), args.reps)
        rows.append((f"W={w}", w, t, ""))
    t_full = rows[0][2]
    print(
        "| variant | taps | ms a launch | vs full | samples/s (kernel alone) | max dev / max grid |"
    )
    print("|---|---|---|---|---|---|")
    for name, w, t, e in rows:
        print(f"| {name} | {w} | {1e3 * t:.2f} | {t / t_full:.3f} | {args.batch / t:,.0f} | {e} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

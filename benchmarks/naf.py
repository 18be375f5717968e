"""Neural acoustic fields: accuracy on held-out pairs, ISM convergence, throughput.

    python -m benchmarks.naf convergence --room room --orders 30,34,36
    python -m benchmarks.naf heldout --field assets/naf/room.pt
    python -m benchmarks.naf noise-floor --room room
    python -m benchmarks.naf throughput --field assets/naf/room.pt [--device cuda]
    python -m benchmarks.naf diagnose --room room
    python -m benchmarks.naf crosseval --models A.pt,B.pt --rooms naf:F.pt,room [--any-grid]

`heldout` reads the held-out pairs the fit wrote (F.data.npz, positions no training pair
uses; regenerated from the recipe in F.json if absent) and prints, in 50–2000 Hz, the
per-pair relative complex error ||Ĥ - H|| / ||H|| (median, p90) of the field, of its
geometric part alone, of the project's ISM at orders 1 and 2 (the shipped localizers'
orders), and of a magnitude-only random-phase model given the exact magnitude (NAF as
published, an oracle bound on any magnitude-only model), plus the direct-path arrival error.
`noise-floor` measures how much two pyroomacoustics hybrid runs of the same pairs differ
(its tail is a random Poisson sequence per run): no field can match held-out hybrid RIRs
closer than that. `throughput` times transfer functions of one sample (64 sources × 8 mics
of the drone at a pose, the bins MicSynth uses at |A| = 0.05 rad) for the field (batched
calls of --chunk samples; on CUDA its geometry is the gridded image sum, acoustics.grid_ism),
its parts, the direct image sum it replaces there, and the ISM.
"""

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from acoustics import grid_ism, ism, naf, naf_data, tail
from acoustics.naf_fit import band_errors, geo_pairs, predict_pairs, summarize
from acoustics.rooms import load_room
from dronesim.constants import C_SOUND, FS, P


def _machine() -> str:
    return f"{platform.processor() or platform.machine()}, torch {torch.__version__}"


def convergence(args) -> None:
    """Max/median change of the 50–2000 Hz transfer functions from order o to o + 10."""
    room = load_room(args.room)
    ns, nm = (int(v) for v in args.pairs.split(","))
    rng = np.random.default_rng(args.seed)
    pts = naf_data.sample_points(room, ns + nm, rng, margin=0.3)
    src, mic = pts[:ns], pts[ns:]
    f = naf.band_bins() * FS / P
    orders = [int(o) for o in args.orders.split(",")]
    print(f"## ISM convergence, room {room.name!r}, {ns}x{nm} pairs, 50-2000 Hz ({_machine()})")
    print("| order | vs order+10: median | max | time of order+10 [s] |")
    print("|---|---|---|---|")
    for o in orders:
        h0 = ism.transfer_functions(room, src, mic, f, o)
        t = time.perf_counter()
        h1 = ism.transfer_functions(room, src, mic, f, o + 10)
        dt = time.perf_counter() - t
        e = naf.relative_error(h0, h1).ravel()
        print(f"| {o} | {np.median(e):.4f} | {e.max():.4f} | {dt:.1f} |")


def _arrival(h: np.ndarray, d: np.ndarray, fs: float, period: int, up: int = 16) -> np.ndarray:
    """Direct-path arrival [samples] from H on bins 0..K-1 (N, K): the peak of the
    band-limited RIR (zero-padded irFFT, `up`× finer) within ±3 samples of d·fs/c, refined
    by a parabola through the peak and its neighbours."""
    n = period * up
    out = np.empty(h.shape[0])
    for a in range(0, h.shape[0], 32):
        r = np.fft.irfft(h[a : a + 32], n=n, axis=-1)
        for i in range(r.shape[0]):
            t0 = d[a + i] * fs / C_SOUND
            idx = np.arange(int((t0 - 3) * up), int((t0 + 3) * up) + 1)  # periodic: wrap
            j = idx[int(np.argmax(r[i].take(idx, mode="wrap")))]
            y0, y1, y2 = r[i].take([j - 1, j, j + 1], mode="wrap")
            den = y0 - 2 * y1 + y2
            out[a + i] = (j + (0.5 * (y0 - y2) / den if den != 0 else 0.0)) / up
    return out


def _test_set(path: Path, meta: dict, data: str | None):
    """Held-out (src, mic, H): from `data` (an .npz the fit wrote, F.data.npz by default)
    if it exists, else regenerated from the recipe (ISM data only)."""
    cache = Path(data) if data else path.with_suffix(".data.npz")
    if cache.is_file():
        with np.load(cache, allow_pickle=False) as z:
            return z["te_src"], z["te_mic"], z["te_H"]
    r = meta["recipe"]
    if r["data"] != "ism":
        raise ValueError(f"{cache} is missing: only ISM held-out data can be regenerated")
    room = naf.room_from_dict(meta["room"], name=meta["room"]["name"])
    _, _, es, em = naf_data.split_points(room, tuple(r["train"]), tuple(r["test"]), r["seed"])
    d = naf_data.ism_data(room, es, em, np.arange(r["kmax"] + 1), r["order"])
    return d.src, d.mic, d.H


def heldout(args) -> None:
    """Accuracy table of a field on its held-out pairs."""
    path = Path(args.field)
    field = naf.load_field(path)
    meta = field.meta
    src, mic, H = _test_set(path, meta, args.data)
    if args.pairs and args.pairs < src.shape[0]:
        src, mic, H = src[: args.pairs], mic[: args.pairs], H[: args.pairs]
    bins = np.arange(H.shape[1])
    room = field.room
    hg = geo_pairs(field, src, mic, bins)
    hp = predict_pairs(field, src, mic, bins, h_geo=hg)
    rows = [("field", hp), (f"its geometric part (ISM order {field.geo_order})", hg)]
    for o in sorted({int(v) for v in args.ism_orders.split(",") if v}):
        if o != field.geo_order:
            rows.append(
                (f"project ISM order {o}", geo_pairs(_with_order(field, o), src, mic, bins))
            )
    rows.append(
        ("random phase, exact magnitude (NAF as published)", naf.random_phase_baseline(H, seed=0))
    )
    r = meta["recipe"]
    what = f"ISM order {r.get('order')}" if r["data"] == "ism" else r["data"]
    print(
        f"## Held-out pairs: {path} vs its data ({what}), room {room.name!r}, "
        f"{src.shape[0]} pairs, 50-2000 Hz ({_machine()})"
    )
    print("| model | median rel. error | p90 | max |")
    print("|---|---|---|---|")
    med = {}
    for name, h in rows:
        s = summarize(band_errors(h, H, bins, field.fs, field.period))
        med[name] = s["median"]
        print(f"| {name} | {s['median']:.4f} | {s['p90']:.4f} | {s['max']:.4f} |")
    for name in list(med)[1:-1]:
        print(f"factor {name} / field (medians): {med[name] / med['field']:.2f}")
    d = np.linalg.norm(src - mic, axis=1)
    ta = _arrival(H, d, field.fs, field.period)
    tf = _arrival(hp, d, field.fs, field.period)
    err = np.abs(tf - ta)
    print(
        f"direct-path arrival (peak of the 0-{(H.shape[1] - 1) * field.fs / field.period:.0f} Hz "
        f"RIR): |field - data| median {np.median(err):.4f}, p90 {np.percentile(err, 90):.4f}, "
        f"max {err.max():.4f} samples; data vs d·fs/c median "
        f"{np.median(np.abs(ta - d * field.fs / C_SOUND)):.4f} samples"
    )


def _with_order(field, order: int):
    g = naf.NeuralAcousticField(field.room, geo_order=order, kmax=1, rank=1, width=1, nfreq=1)
    return g


def noise_floor(args) -> None:
    """Relative difference between two pyroomacoustics hybrid runs of the same pairs."""
    room = load_room(args.room)
    ns, nm = (int(v) for v in args.pairs.split(","))
    rng = np.random.default_rng(args.seed)
    pts = naf_data.sample_points(room, ns + nm, rng)
    src, mic = pts[:ns], pts[ns:]
    bb = naf.band_bins()
    a = naf_data.pra_hybrid_data(room, src, mic, bb, args.pra_ism_order, args.scattering, 1)
    b = naf_data.pra_hybrid_data(room, src, mic, bb, args.pra_ism_order, args.scattering, 2)
    e = naf.relative_error(a.H, b.H)
    print(
        f"## pyroomacoustics hybrid, room {room.name!r}, ISM order {args.pra_ism_order}, "
        f"scattering {args.scattering}, {ns}x{nm} pairs, 50-2000 Hz"
    )
    print(
        f"two seeds, same pairs: median {np.median(e):.4f}, p90 {np.percentile(e, 90):.4f} "
        "(the tail is random per run: the floor for any model of held-out hybrid RIRs, "
        f"times 1/√2 for the best deterministic one: {np.median(e) / np.sqrt(2):.4f})"
    )
    for o in sorted({1, 2, args.pra_ism_order}):
        h_ism = ism.transfer_functions(room, src, mic, bb * FS / P, o)
        e_ism = naf.relative_error(h_ism.reshape(-1, bb.size), a.H)
        print(
            f"project ISM order {o} vs hybrid: median {np.median(e_ism):.4f}, "
            f"p90 {np.percentile(e_ism, 90):.4f}"
        )


def throughput(args) -> None:
    """Samples/s of transfer functions for one sample: 64 sources × 8 mics at a pose."""
    from acoustics.sources import load_default_source_model
    from acoustics.synth_torch import mic_positions_torch, modulation_bins, source_positions_torch

    torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    wdev = "cpu" if dev.type == "cpu" else f"cuda:{dev.index or 0}"
    field = naf.load_field(args.field, device=str(dev)).double()
    room = field.room
    model = load_default_source_model()
    amps = np.random.default_rng(0).uniform(-0.05, 0.05, (4, 10))
    bins = modulation_bins(model, amps)
    freqs = bins * FS / P
    lo, hi = room.bbox
    rng = np.random.default_rng(1)
    poses = []
    while len(poses) < args.batch:
        p = np.r_[rng.uniform(lo + 0.8, hi - 0.8), rng.uniform(0, 2 * np.pi)]
        poses.append(p)
    poses = torch.tensor(np.array(poses), dtype=torch.float64)
    offsets = torch.tensor(np.asarray(model.offsets), dtype=torch.float64)
    src = source_positions_torch(poses, offsets).to(dev)
    mic = mic_positions_torch(poses).to(dev)
    S, M = src.shape[1], mic.shape[1]
    print(
        f"## Throughput: one sample = {S} sources x {M} mics x {bins.size} bins, room "
        f"{room.name!r}, device {args.device}, {args.threads} torch thread(s) ({_machine()})"
    )
    print("| model | samples/s |")
    print("|---|---|")

    def timed(fn) -> float:
        fn()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        for _ in range(args.reps):
            fn()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        return args.reps * args.batch / (time.perf_counter() - t)

    field32 = naf.load_field(args.field, device=str(dev))  # float32 weights
    src32, mic32 = src.float(), mic.float()
    chunk = max(1, args.chunk)

    def batched(f, s, m):
        def run():
            with torch.no_grad():
                for lo in range(0, args.batch, chunk):
                    f(s[lo : lo + chunk], m[lo : lo + chunk], bins)

        return run

    def direct_sum():  # the previous geometric path: every image at every bin
        from acoustics import shoebox_torch

        with torch.no_grad():
            for b in range(args.batch):
                shoebox_torch.transfer_torch(room, src[b], mic[b], freqs, field.geo_order, C_SOUND)

    def timed_direct() -> float:  # few samples: it is ~1000x slower
        nb, args.batch = args.batch, max(1, min(args.batch, args.direct_batch))
        try:
            return timed(direct_sum)
        finally:
            args.batch = nb

    g = field.geo_order
    rows = [
        (f"field (ISM order {g} gridded + residual), batched, float64", batched(field, src, mic)),
        ("field, batched, float32 positions and weights", batched(field32, src32, mic32)),
        ("its geometric part alone (gridded, float64)", batched(field.geometric, src, mic)),
        ("its residual alone (batched, float64)", batched(field.residual, src, mic)),
    ]
    if dev.type == "cuda" and grid_ism.supports(room, bins, order=g):
        # each row's error against the CPU's float64 grid (W = 11) on two samples
        ref = grid_ism.GridTransfer(room, g)(src[:2].cpu(), mic[:2].cpu(), bins)
        for kern in grid_ism.CUDA_KERNELS:
            for w in sorted({grid_ism.CUDA_WIDTH, *[int(x) for x in args.widths.split(",") if x]}):
                gt = grid_ism.GridTransfer(room, g, width=w, kernel=kern)

                def geo(s, m, b, gt=gt):
                    return gt(s, m, b) + field.residual(s, m, b).to(torch.complex64)

                h = gt(src[:2], mic[:2], bins).cpu().to(torch.complex128)
                err = float((h - ref).abs().max() / ref.abs().max())
                rows.append((f"field with the {kern!r} kernel, W = {w} (geometry's error "
                             f"{err:.1e} of max abs H)", batched(geo, src, mic)))  # fmt: skip
    for name, fn in rows:
        print(f"| {name} | {timed(fn):.4g} |")
    if room.is_rectangle and not args.no_direct:
        name = f"geometric part by the direct sum (order {g}, every image x bin: the previous path)"
        print(f"| {name} | {timed_direct():.4g} |")
    s_np, m_np = src.cpu().numpy(), mic.cpu().numpy()
    orders = sorted({1, *[int(o) for o in args.ism_orders.split(",") if o]})
    nb, args.batch = args.batch, max(1, min(args.batch, args.ism_batch))
    for o in orders:  # one sample per call, few samples

        def ism_all(o=o):
            for b in range(args.batch):
                ism.transfer_functions(room, s_np[b], m_np[b], freqs, o, device=wdev)

        print(
            f"| project ISM order {o} (acoustics.ism.transfer_functions) | {timed(ism_all):.4g} |"
        )
    args.batch = nb


BANDS = ((50.0, 150.0), (150.0, 300.0), (300.0, 600.0), (600.0, 1200.0), (1200.0, 2000.0))
"""Frequency bands [Hz] of the `diagnose` tables."""


def tail_check(args) -> None:
    """The modelled tail (`acoustics.tail`) against the polygon's own high orders: energy per
    band of the early part (order ≤ early) and of the tail (early+1 … high), polygon ISM vs
    the equivalent box with the field's position map; then the box's convergence."""
    from acoustics.rooms import pose_grid

    room = load_room(args.room)
    field = tail.TailField(room, args.early, args.tail).double()
    box = field.box
    rng = np.random.default_rng(args.seed)
    g = pose_grid(room, 0.2, 1)[:, :2]
    ns, nm = (int(x) for x in args.pairs.split(","))
    pts = g[rng.choice(len(g), ns + nm, replace=False)]
    src = np.c_[pts[:ns], rng.uniform(0.5, room.height - 0.5, ns)]
    mic = np.c_[pts[ns:], rng.uniform(0.5, room.height - 0.5, nm)]
    bins = naf.band_bins()
    f = bins * FS / P
    t0 = time.perf_counter()
    h_e = ism.transfer_functions(room, src, mic, f, args.early)
    h_h = ism.transfer_functions(room, src, mic, f, args.high)
    t_poly = time.perf_counter() - t0
    sb = field.to_box(torch.tensor(src))[None]
    mb = field.to_box(torch.tensor(mic))[None]
    b_e = grid_ism.transfer_bins_torch(box, sb, mb, bins, args.early)[0].numpy()
    b_h = grid_ism.transfer_bins_torch(box, sb, mb, bins, args.high)[0].numpy()
    a, b = box.bbox[1]
    print(
        f"## {room.name}: equivalent box {a:.3f} x {b:.3f} x {box.height:g} m, {ns} x {nm} "
        f"pairs, polygon ISM orders {args.early} and {args.high} ({t_poly:.1f} s)"
    )
    print(
        "| band [Hz] | early energy, polygon / box | tail energy (orders "
        f"{args.early + 1}-{args.high}), polygon / box | tail share, polygon / box | "
        "box/polygon tail |"
    )
    print("|---|---|---|---|---|")
    for lo, hi in BANDS:
        c = _band_mask(f, lo, hi)

        def e(h, c=c):
            return float(np.sum(np.abs(h[..., c]) ** 2))

        tp, tb = e(h_h - h_e), e(b_h - b_e)
        print(f"| {lo:g}-{hi:g} | {e(h_e):.4g} / {e(b_e):.4g} | {tp:.4g} / {tb:.4g} | "
              f"{tp / e(h_h):.2f} / {tb / e(b_h):.2f} | {tb / tp:.2f} |")  # fmt: skip
    orders = [int(o) for o in args.box_orders.split(",")]
    hb = {o: grid_ism.transfer_bins_torch(box, sb, mb, bins, o)[0].numpy() for o in orders}
    print("\n| box order o | change to o + 10 (median, max over pairs) |\n|---|---|")
    for o in orders:
        if o + 10 in hb:
            d = np.linalg.norm(hb[o + 10] - hb[o], axis=-1) / np.linalg.norm(hb[o + 10], axis=-1)
            print(f"| {o} | {np.median(d):.4f}, {d.max():.4f} |")


def _band_mask(f: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Bins with lo <= f < hi (f <= hi for the band's top, 2000 Hz)."""
    return (f >= lo) & ((f < hi) if hi < naf.BAND[1] else (f <= hi))


def band_energy_fraction(r: np.ndarray, h: np.ndarray, f: np.ndarray, bands=BANDS) -> list:
    """Σ|r|² / Σ|h|² over all pairs and the bins of each band (f [Hz] the last axis's)."""
    return [
        float(np.sum(np.abs(r[..., c]) ** 2) / np.sum(np.abs(h[..., c]) ** 2))
        for c in (_band_mask(f, lo, hi) for lo, hi in bands)
    ]


def band_coherence(a: np.ndarray, b: np.ndarray, f: np.ndarray, bands=BANDS) -> list:
    """|Σ a b*| / sqrt(Σ|a|² Σ|b|²) over all pairs and the bins of each band: 1 for fields
    equal up to a common factor, ~0 for unrelated ones."""
    out = []
    for lo, hi in bands:
        c = _band_mask(f, lo, hi)
        num = abs(np.sum(a[..., c] * np.conj(b[..., c])))
        out.append(
            float(num / np.sqrt(np.sum(np.abs(a[..., c]) ** 2) * np.sum(np.abs(b[..., c]) ** 2)))
        )
    return out


def diffuse_coherence(delta: float, f: np.ndarray, bands=BANDS, c: float = C_SOUND) -> list:
    """|mean over each band's bins of sinc(kδ)| (sin(kδ)/(kδ)): what `band_coherence` gives
    for a diffuse field (plane waves from every direction, equal power per bin) at
    displacement δ [m]."""
    kd = 2 * np.pi * f * delta / c
    return [float(abs(np.mean(np.sinc(kd[_band_mask(f, lo, hi)] / np.pi)))) for lo, hi in bands]


def diagnose(args) -> None:
    """Why a learned residual does not generalize: what the geometry leaves, and how far
    apart in space that remainder decorrelates, per frequency band.

    1. Energy fraction of the data (ISM at --data-order) that ISM at order g does not
       explain, Σ|H - H_g|² / Σ|H|², per band, over S × M pairs.
    2. Spatial correlation of the remainder L = H - H_g0 between a source s and s + δu
       (u a random unit vector), per band: ρ(δ) = |Σ L(s) L*(s+δu)| / sqrt(Σ|L(s)|² Σ|L(s+δu)|²)
       over pairs and bins, beside the diffuse-field value |sinc(kδ)| averaged over the band.
    3. The training recipe's position spacing: median distance from a held-out position to
       the nearest training position (what a residual has to interpolate across).
    """
    room = load_room(args.room)
    ns, nm = (int(v) for v in args.pairs.split(","))
    rng = np.random.default_rng(args.seed)
    pts = naf_data.sample_points(room, ns + nm, rng, margin=0.6)
    src, mic = pts[:ns], pts[ns:]
    deltas = [float(v) for v in args.deltas.split(",")]
    u = rng.normal(size=(ns, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    bins = naf.band_bins()
    f = bins * FS / P
    allsrc = np.concatenate([src] + [src + d * u for d in deltas])
    t = time.perf_counter()
    H = ism.transfer_functions(room, allsrc, mic, f, args.data_order)
    t_data = time.perf_counter() - t
    geo = sorted({int(v) for v in args.geo_orders.split(",")} | {args.corr_order})
    Hg = {g: ism.transfer_functions(room, allsrc, mic, f, g) for g in geo}
    print(
        f"## Diagnosis, room {room.name!r}: data ISM order {args.data_order}, {ns} sources x "
        f"{nm} mics (+{len(deltas)} displaced copies of each source), seed {args.seed} "
        f"({_machine()}; data {t_data:.1f} s)"
    )
    print()
    print("Energy fraction of the data not explained by ISM order g, per band [Hz]:")
    print()
    print("| g | " + " | ".join(f"{a:.0f}-{b:.0f}" for a, b in BANDS) + " | 50-2000 |")
    print("|---" * (len(BANDS) + 2) + "|")
    h0 = H[:ns]
    for g in geo:
        row = band_energy_fraction(h0 - Hg[g][:ns], h0, f, BANDS + (naf.BAND,))
        print(f"| {g} | " + " | ".join(f"{v:.4f}" for v in row) + " |")
    print()
    g0 = args.corr_order
    L = H - Hg[g0]
    print(
        f"Spatial correlation of the remainder H - H_{g0} between s and s + δu, per band "
        f"(measured / diffuse field, |band mean of sinc(kδ)|):"
    )
    print()
    print("| δ [m] | " + " | ".join(f"{a:.0f}-{b:.0f}" for a, b in BANDS) + " |")
    print("|---" * (len(BANDS) + 1) + "|")
    for i, d in enumerate(deltas):
        rho = band_coherence(L[:ns], L[(i + 1) * ns : (i + 2) * ns], f)
        th = diffuse_coherence(d, f)
        print(f"| {d:g} | " + " | ".join(f"{a:.3f} / {b:.3f}" for a, b in zip(rho, th)) + " |")
    print()
    if args.pra:
        _diagnose_pra(room, src[: args.pra], mic, f, bins, args)
    rs, rm = (int(v) for v in args.recipe_train.split(","))
    ts, tm = (int(v) for v in args.recipe_test.split(","))
    a, b, c, e = naf_data.split_points(room, (rs, rm), (ts, tm), 0)
    tr = np.r_[a, b]
    te = np.r_[c, e]
    dist = np.sqrt(((te[:, None, :] - tr[None, :, :]) ** 2).sum(-1)).min(axis=1)
    print(
        f"Training recipe {rs},{rm} (sources, mics; seed 0): {tr.shape[0]} training positions; "
        f"a held-out position's nearest training position: median {np.median(dist):.3f} m, "
        f"p90 {np.percentile(dist, 90):.3f} m; λ/2 at 300 / 1000 / 2000 Hz: "
        + " / ".join(f"{C_SOUND / (2 * v):.3f}" for v in (300.0, 1000.0, 2000.0))
        + " m"
    )


def _diagnose_pra(room, src, mic, f, bins, args) -> None:
    """Per-band energy table of pyroomacoustics hybrid data (two seeds of the same pairs)."""
    t = time.perf_counter()
    a = naf_data.pra_hybrid_data(room, src, mic, bins, args.pra_ism_order, 0.1, 1).H
    b = naf_data.pra_hybrid_data(room, src, mic, bins, args.pra_ism_order, 0.1, 2).H
    a = a.reshape(src.shape[0], mic.shape[0], -1)
    b = b.reshape(a.shape)
    rows = [("random part (half the seed-to-seed difference energy)", (a - b) / np.sqrt(2.0))]
    for g in (args.pra_ism_order, args.data_order):
        rows.append(
            (
                f"not explained by project ISM order {g}",
                a - ism.transfer_functions(room, src, mic, f, g),
            )
        )
    print(
        f"pyroomacoustics hybrid (ISM order {args.pra_ism_order} + ray tracing, scattering 0.1), "
        f"{src.shape[0]} sources x {mic.shape[0]} mics, seeds 1 and 2 "
        f"({time.perf_counter() - t:.0f} s): energy fraction of the hybrid data, per band [Hz]:"
    )
    print()
    print("| part | " + " | ".join(f"{lo:.0f}-{hi:.0f}" for lo, hi in BANDS) + " | 50-2000 |")
    print("|---" * (len(BANDS) + 2) + "|")
    for name, r in rows:
        vals = band_energy_fraction(r, a, f, BANDS + (naf.BAND,))
        print(f"| {name} | " + " | ".join(f"{v:.4f}" for v in vals) + " |")
    print()


def crosseval(args) -> None:
    """Scaled RMS (the figure of `dronesim evaluate`) of several localizers on the test
    split of their common pose grid, with windows from each of several acoustics (a room,
    `naf:F.pt`), one signal source per acoustics shared by all models (transfers cached
    per pose once)."""
    from attacks.checkpoint import load_checkpoint, pose_digest, read_checkpoint
    from attacks.evaluate import evaluate
    from attacks.train import (
        TrainConfig,
        build_poses,
        build_signal_source,
        default_mic_array,
        split_indices,
    )

    models = [m for m in args.models.split(",") if m]
    specs = [r for r in args.rooms.split(",") if r]
    rooms = {r: load_room(r) for r in specs}
    loaded = []
    for m in models:
        model, meta, amps = load_checkpoint(
            m, room=rooms[specs[0]], mic_array=default_mic_array(), check_poses=False
        )
        extra = read_checkpoint(m).get("extra") or {}
        tc = (
            TrainConfig.from_dict(extra["train_config"])
            if "train_config" in extra
            else TrainConfig()
        )
        loaded.append((m, model, meta, amps, tc))
    meta0, tc0 = loaded[0][2], loaded[0][4]
    poses = build_poses(rooms[specs[0]], meta0.spacing, meta0.norient)
    idx = split_indices(poses, tc0.split_seed, tc0.split)[args.split]
    if args.limit:
        idx = idx[: args.limit]
    grid_notes = []
    for m, _, meta, _, tc in loaded:
        if meta.pose_digest == pose_digest(poses) and (tc.split_seed, tc.split) == (
            tc0.split_seed,
            tc0.split,
        ):
            continue
        if not args.any_grid:
            raise ValueError(
                f"{m}: another pose grid or split than {loaded[0][0]} (--any-grid evaluates "
                "it on the first model's poses anyway)"
            )
        own = build_poses(rooms[specs[0]], meta.spacing, meta.norient)
        hits = grid_overlap(poses[idx], own, split_indices(own, tc.split_seed, tc.split))
        grid_notes.append(
            f"{m}: trained on another grid (spacing {meta.spacing} m, {meta.norient} yaws); "
            "of the evaluated poses, on its grid: " + ", ".join(f"{k} {v}" for k, v in hits.items())
        )
    print(
        f"## Cross-evaluation: scaled RMS on {idx.size} {args.split} poses "
        f"(spacing {meta0.spacing} m, {meta0.norient} yaws) ({_machine()})"
    )
    print("| model | " + " | ".join(f"windows: {r}" for r in specs) + " |")
    print("|---" * (len(specs) + 1) + "|")
    res = {m: [] for m in models}
    notes = []
    for r in specs:
        order = args.ism_order if args.ism_order is not None else meta0.order
        t = time.perf_counter()
        synth = build_signal_source(rooms[r], order, meta0.window)
        for m, model, meta, amps, _ in loaded:
            e = evaluate(model, synth, poses[idx], meta.bbox, amps).errors
            res[m].append(float(np.sqrt(np.mean(e**2))))
        notes.append(
            f"windows {r}: ISM order {order} unless a field, {time.perf_counter() - t:.0f} s"
        )
    for m in models:
        print(f"| {m} | " + " | ".join(f"{v:.4f}" for v in res[m]) + " |")
    print("(" + "; ".join(notes) + ")")
    for note in grid_notes:
        print(f"- {note}")


def grid_overlap(poses: np.ndarray, grid: np.ndarray, splits: dict) -> dict[str, int]:
    """How many of `poses` (n, 3) [x, y, yaw] coincide (to 1 µm and 1 µrad, yaw modulo 2π)
    with a pose of each split of another pose grid `grid` ({split: indices})."""

    def keys(p: np.ndarray) -> list[tuple]:
        p = np.asarray(p, dtype=np.float64)
        yaw = np.mod(p[:, 2], 2 * np.pi)
        yaw = np.where(np.isclose(yaw, 2 * np.pi, atol=1e-6), 0.0, yaw)
        q = np.round(np.stack([p[:, 0] * 1e6, p[:, 1] * 1e6, yaw * 1e6], axis=1)).astype(int)
        return [tuple(r) for r in q]

    mine = keys(poses)
    out = {}
    for k, v in splits.items():
        theirs = set(keys(grid[v]))
        out[k] = sum(key in theirs for key in mine)
    return out


def subset_errors(field, ns: int = 4, nm: int = 8) -> np.ndarray:
    """Per-pair 50–2000 Hz errors of an ISM-trained field on the first ns held-out sources ×
    nm held-out mics of its recipe (positions regenerated from the recipe's seed)."""
    r = field.meta["recipe"]
    if r["data"] != "ism":
        raise ValueError("the held-out subset is regenerated for ISM-trained fields only")
    _, _, es, em = naf_data.split_points(field.room, tuple(r["train"]), tuple(r["test"]), r["seed"])
    bins = np.arange(r["kmax"] + 1)
    d = naf_data.ism_data(field.room, es[:ns], em[:nm], bins, r["order"])
    hp = predict_pairs(field, d.src, d.mic, bins)
    return band_errors(hp, d.H, bins, field.fs, field.period)


def subset(args) -> None:
    """Record the held-out subset's errors in F.json (the shipped-field tests redo them)."""
    path = Path(args.field)
    field = naf.load_field(path)
    e = subset_errors(field, args.sources, args.mics)
    meta = json.loads(path.with_suffix(".json").read_text())
    meta["heldout_subset"] = {
        "sources": args.sources,
        "mics": args.mics,
        "errors": [round(float(v), 6) for v in e],
        "median": float(np.median(e)),
        "command": f"python -m benchmarks.naf subset --field {path}",
    }
    path.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")
    print(
        f"{path}: subset of {e.size} held-out pairs, median {np.median(e):.4f} "
        f"(all held-out: {meta['heldout']['field']['median']:.4f})"
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("convergence")
    p.add_argument("--room", default="room")
    p.add_argument("--orders", default="30,32,34,36")
    p.add_argument("--pairs", default="4,4", help="sources,mics")
    p.add_argument("--seed", type=int, default=0)
    p = sub.add_parser("heldout")
    p.add_argument("--field", required=True)
    p.add_argument("--pairs", type=int, default=0, help="first N held-out pairs (0: all)")
    p.add_argument("--ism-orders", default="1,2", help="project ISM orders to compare")
    p.add_argument("--data", default=None, help="held-out data .npz (default F.data.npz)")
    p = sub.add_parser("noise-floor")
    p.add_argument("--room", default="room")
    p.add_argument("--pairs", default="8,8")
    p.add_argument("--pra-ism-order", type=int, default=3)
    p.add_argument("--scattering", type=float, default=0.1)
    p.add_argument("--seed", type=int, default=0)
    p = sub.add_parser("throughput")
    p.add_argument("--field", required=True)
    p.add_argument("--device", default="cpu")
    p.add_argument("--batch", type=int, default=8, help="samples per timed call")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--ism-orders", default="", help="more ISM orders to time, e.g. 6,34")
    p.add_argument("--chunk", type=int, default=64, help="samples per field call")
    p.add_argument("--no-direct", action="store_true", help="skip the direct-sum row (slow)")
    p.add_argument("--direct-batch", type=int, default=4, help="samples of the direct-sum row")
    p.add_argument("--ism-batch", type=int, default=16, help="samples of the ISM rows")
    p.add_argument("--widths", default="5", help="CUDA: more kernel widths to time, e.g. 5,6")
    p = sub.add_parser("diagnose")
    p.add_argument("--room", default="room")
    p.add_argument("--pairs", default="8,8", help="sources,mics")
    p.add_argument("--data-order", type=int, default=34)
    p.add_argument("--geo-orders", default="1,2,6,10,20,26")
    p.add_argument("--corr-order", type=int, default=6, help="g0 of the correlation table")
    p.add_argument("--deltas", default="0.02,0.05,0.1,0.2,0.5", help="displacements [m]")
    p.add_argument("--pra", type=int, default=0, help="sources of a pra-hybrid table (0: none)")
    p.add_argument("--pra-ism-order", type=int, default=3)
    p.add_argument("--recipe-train", default="200,8")
    p.add_argument("--recipe-test", default="40,32")
    p.add_argument("--seed", type=int, default=0)
    p = sub.add_parser("crosseval")
    p.add_argument("--models", required=True, help="localizer checkpoints, comma-separated")
    p.add_argument("--rooms", required=True, help="acoustics: rooms / naf:F.pt, comma-separated")
    p.add_argument("--ism-order", type=int, default=None, help="default: the first model's")
    p.add_argument("--split", default="test")
    p.add_argument("--limit", type=int, default=0)
    p.add_argument(
        "--any-grid",
        action="store_true",
        help="allow models trained on another pose grid (evaluated on the first model's "
        "poses; the output says how many of them lie on each one's own grid and splits)",
    )
    p = sub.add_parser("tail")
    p.add_argument("--room", default="office")
    p.add_argument("--early", type=int, default=tail.EARLY_ORDER)
    p.add_argument("--tail", type=int, default=tail.TAIL_ORDER)
    p.add_argument("--high", type=int, default=30, help="polygon ISM order of the reference")
    p.add_argument("--pairs", default="4,4", help="sources,mics")
    p.add_argument("--box-orders", default="24,34,44,54")
    p.add_argument("--seed", type=int, default=0)
    p = sub.add_parser("subset")
    p.add_argument("--field", required=True)
    p.add_argument("--sources", type=int, default=4)
    p.add_argument("--mics", type=int, default=8)
    args = ap.parse_args(argv)
    {
        "convergence": convergence,
        "heldout": heldout,
        "noise-floor": noise_floor,
        "throughput": throughput,
        "subset": subset,
        "diagnose": diagnose,
        "crosseval": crosseval,
        "tail": tail_check,
    }[args.cmd](args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

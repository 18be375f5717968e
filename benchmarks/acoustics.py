"""Dataset samples per second: the full drone (64 sources, 8 mics) in `room` at order 6.

    PYTHONPATH=. python benchmarks/acoustics.py --threads 2            # 2 CPU cores
    PYTHONPATH=. python benchmarks/acoustics.py --device cuda --batch 256

One sample = the 8 microphone windows (8 × 12 288, float32) of one pose: the transfer
bins of 64 sources × 8 mics × I image sources on the bins that carry the drone's energy
(Warp `_shoebox_transfer`), Y = Σ_s H X (Warp `_bin_mix`), irFFT, tiling. Rows, all in
this process on the same device: ours on the selected bins (modulated and unmodulated
drone), ours on every bin (no structure exploited), and on the CPU the paper's route
(pyroomacoustics RIRs + time-domain FFT convolution) for one sample. Prints a table and
the operation count per sample; writes JSON with --out.
"""

import argparse
import json
import math
import sys
import time
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path and its name would shadow
# the `acoustics` package; drop it (the repository root is on PYTHONPATH).
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import numpy as np  # noqa: E402
import torch  # noqa: E402

from acoustics import propagate  # noqa: E402
from acoustics.dataset import DatasetConfig, PoseDataset  # noqa: E402
from dronesim.constants import FLIGHT_HEIGHT, MIC_RADIUS, NMIC, NMOD, NROTOR, WINDOW, P  # noqa: E402

H100_FP32_TFLOPS = 67.0
"""NVIDIA H100 SXM peak FP32 (non-tensor) throughput [TFLOP/s], the datasheet figure."""


def _source_model(rng):
    from acoustics.sources import load_default_source_model

    return load_default_source_model(), "acoustics.sources.load_default_source_model()"


def _room(name: str = "room"):
    from acoustics.rooms import load_room

    return load_room(name), f"acoustics.rooms.load_room({name!r})"


def _poses(room, n, rng):
    from acoustics import propagate

    if not propagate.is_shoebox(room):  # a polygon: positions from its valid pose grid
        from acoustics.rooms import pose_grid

        grid = pose_grid(room, 0.1, 1)
        xy = grid[rng.choice(len(grid), size=n, replace=len(grid) < n), :2]
        return np.c_[xy, rng.uniform(-np.pi, np.pi, n)]
    lo = np.asarray(room.floor).min(0) + MIC_RADIUS + 0.1
    hi = np.asarray(room.floor).max(0) - MIC_RADIUS - 0.1
    return np.c_[rng.uniform(lo, hi, size=(n, 2)), rng.uniform(-np.pi, np.pi, n)]


def _sync(device):
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def time_dataset(ds, nbatch, device) -> float:
    """Samples per second over `nbatch` batches after one warm-up batch."""
    it = iter(ds)
    next(it)
    _sync(device)
    t0 = time.perf_counter()
    n = 0
    for _ in range(nbatch):
        p, y = next(it)
        n += p.shape[0]
    _sync(device)
    return n / (time.perf_counter() - t0)


def op_count(S, M, nimg, bins) -> dict:
    """Floating-point work per sample of the transfer kernel and the mix."""
    k0, off, ln = propagate.bin_chunks(bins)
    nchunk = k0.size
    # Table path (the default): per (source, mic, image) ~25 flops (image position,
    # distance, g/(4πd), d·df/c) + 2 trig (the unit step); per (triple, chunk): 2 trig
    # (start phase) + ~8 flops (phase, reduction, amplitude) + per lane a complex
    # rotation (6) and 2 adds.
    per_img = 25 + nchunk * 8 + bins.size * 8  # useful lanes only (idle lanes skip)
    flops_h = S * M * nimg * per_img
    trig = S * M * nimg * (2 + 2 * nchunk)
    flops_mix = S * M * bins.size * 8
    flops_fft = M * 2.5 * P * math.log2(P)
    return {
        "Kb": int(bins.size),
        "chunks": int(nchunk),
        "chunk": int(propagate._k.CHUNK),
        "flops_transfer": float(flops_h),
        "trig_transfer": float(trig),
        "flops_mix": float(flops_mix),
        "flops_irfft": float(flops_fft),
        "flops_total": float(flops_h + flops_mix + flops_fft),
        "bytes_out": NMIC * WINDOW * 4,
    }


def pra_baseline(room, model, pose, amplitudes, order) -> float:
    """Seconds for one sample by the paper's route: 512 RIRs, then time-domain convolution."""
    import pyroomacoustics as pra
    from scipy.signal import fftconvolve

    from acoustics import mics, synthesis

    x0, y0 = np.asarray(room.floor).min(0)
    x1, y1 = np.asarray(room.floor).max(0)
    t0 = time.perf_counter()
    src = mics.drone_source_positions(pose, model, FLIGHT_HEIGHT)
    mic = mics.mic_positions(pose, FLIGHT_HEIGHT)
    mats = {k: pra.Material(room.absorption_walls) for k in ("east", "west", "north", "south")}
    mats |= {
        "floor": pra.Material(room.absorption_floor),
        "ceiling": pra.Material(room.absorption_ceiling),
    }
    r = pra.ShoeBox(
        [x1 - x0, y1 - y0, room.height],
        fs=12000,
        materials=mats,
        max_order=order,
        air_absorption=False,
    )
    for s in src:
        r.add_source(s - [x0, y0, 0])
    r.add_microphone_array((mic - [x0, y0, 0]).T)
    r.compute_rir()
    L = max(len(h) for row in r.rir for h in row)
    theta = synthesis.sine_shaft_angles(amplitudes, n=WINDOW + L)
    x = synthesis.source_signals(theta, model)
    y = np.zeros((NMIC, WINDOW + L))
    for m in range(NMIC):
        for s in range(src.shape[0]):
            h = r.rir[m][s]
            y[m] += fftconvolve(x[s], h)[: WINDOW + L]
    return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=2, help="CPU cores (torch and Warp)")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--nbatch", type=int, default=2)
    ap.add_argument("--order", type=int, default=6)
    ap.add_argument("--mod", type=float, default=0.05, help="modulation amplitude |A| [rad]")
    ap.add_argument(
        "--sines", action="store_true", help="the flight package's 'sines' amplitudes instead"
    )
    ap.add_argument(
        "--dense-batch", type=int, default=0, help="batch for the every-bin row (0: --batch)"
    )
    ap.add_argument("--no-pra", action="store_true", help="skip the pyroomacoustics row")
    ap.add_argument(
        "--few-rows", action="store_true",
        help="only the modulated rows (direct and gridded): for high orders",
    )  # fmt: skip
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="write the results as JSON")
    ap.add_argument(
        "--room",
        default="room",
        help="built-in room (a polygon room such as apartment: the dataset rows only; its "
        "per-pose image trees are built on the CPU)",
    )
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    model, model_src = _source_model(rng)
    room, room_src = _room(args.room)
    amps = rng.choice([-1.0, 1.0], size=(NROTOR, NMOD)) * args.mod
    mod_name = f"|A|={args.mod:g}"
    if args.sines:
        from dronesim.schedule import default_sine_amplitudes

        amps, mod_name = default_sine_amplitudes(), "'sines'"
    nsamp = args.batch * (args.nbatch + 1)
    poses = _poses(room, nsamp, rng)
    S = NROTOR * model.offsets.shape[0]
    threads = args.threads if args.device == "cpu" else 1

    def ds(amplitudes, bins=None, batch=args.batch, transfer="direct"):
        cfg = DatasetConfig(order=args.order, batch_size=batch, fractions=(1.0, 0.0, 0.0))
        return PoseDataset(
            room,
            model,
            "train",
            cfg,
            poses=poses,
            amplitudes=amplitudes,
            bins=bins,
            device=args.device,
            cpu_threads=threads,
            transfer=transfer,
        )

    def transfer_stage(d) -> float:
        """Samples/s of the transfer stage alone (poses -> H on the bins)."""
        pt = torch.tensor(poses[: args.batch], dtype=torch.float32, device=args.device)
        d._transfer_parts(pt)
        _sync(args.device)
        t0 = time.perf_counter()
        for _ in range(args.nbatch):
            d._transfer_parts(pt)
        _sync(args.device)
        return args.batch * args.nbatch / (time.perf_counter() - t0)

    d_mod = ds(amps)
    rows = []
    rows.append(
        (
            f"ours, selected bins, modulated {mod_name}",
            d_mod.bins.size,
            time_dataset(d_mod, args.nbatch, args.device),
        )
    )
    if d_mod._shoebox is None:  # a polygon room: no shoebox kernel rows, no op count
        return _polygon_report(args, rows, room_src, model_src, ds, S)
    nimg = d_mod._shoebox.nimage
    ops = op_count(S, NMIC, nimg, d_mod.bins)
    # The transfer stage alone (poses -> H on the bins), to show where the time goes.
    rows.append(("  of which the transfer stage alone", d_mod.bins.size, transfer_stage(d_mod)))
    from acoustics import grid_ism

    if grid_ism.supports(room, d_mod.bins):
        d_grid = ds(amps, transfer="grid")
        w = d_grid._grid.width_on(args.device)
        name = f"ours, gridded image sum (images x {w} taps + one FFT per pair), modulated"
        rows.append((name, d_grid.bins.size, time_dataset(d_grid, args.nbatch, args.device)))
        rows.append(("  of which the transfer stage alone", d_grid.bins.size,
                     transfer_stage(d_grid)))  # fmt: skip
        for kern in grid_ism.CUDA_KERNELS if args.device.startswith("cuda") else ():
            if kern == d_grid._grid.kernel:
                continue
            d_k = ds(amps, transfer="grid")
            d_k._grid.kernel = kern  # the other CUDA kernel, side by side
            rows.append((f"  the same with the {kern!r} CUDA kernel", d_k.bins.size,
                         time_dataset(d_k, args.nbatch, args.device)))  # fmt: skip
    if not args.few_rows:
        d_fused = ds(amps)
        d_fused._shoebox.table = False
        rows.append(
            (
                "ours, fused kernel (no per-image table)",
                d_fused.bins.size,
                time_dataset(d_fused, args.nbatch, args.device),
            )
        )
        d0 = ds(np.zeros((NROTOR, NMOD)))
        rows.append(
            (
                "ours, selected bins, unmodulated",
                d0.bins.size,
                time_dataset(d0, args.nbatch, args.device),
            )
        )
        dense_b = args.dense_batch or args.batch
        dd = ds(amps, bins=np.arange(P // 2 + 1), batch=dense_b)
        rows.append(
            ("ours, every bin (no structure)", P // 2 + 1, time_dataset(dd, 1, args.device))
        )
    if not args.no_pra:
        sec = pra_baseline(room, model, poses[0], amps, args.order)
        rows.append(("pyroomacoustics RIRs + FFT convolution", "-", 1.0 / sec))
    dev = torch.cuda.get_device_name() if args.device.startswith("cuda") else f"CPU x{args.threads}"
    print(f"device: {dev}; room: {room_src}; model: {model_src}")
    print(
        f"order {args.order}: {nimg} image sources; {S} sources x {NMIC} mics; batch {args.batch}"
    )
    print(f"{'method':76s} {'bins':>6s} {'samples/s':>12s}")
    for name, kb, sps in rows:
        print(f"{name:76s} {str(kb):>6s} {sps:12.2f}")
    per = ops["flops_total"]
    print(
        f"per sample (modulated): {ops['flops_transfer'] / 1e9:.3f} GFLOP transfer "
        f"({ops['trig_transfer'] / 1e6:.1f} M sin/cos), {ops['flops_mix'] / 1e6:.2f} MFLOP mix, "
        f"{ops['flops_irfft'] / 1e6:.2f} MFLOP irFFT, {ops['bytes_out'] / 1e3:.0f} kB written"
    )
    sps = rows[0][2]
    print(
        f"achieved {sps * per / 1e12:.3f} TFLOP/s; H100 FP32 peak {H100_FP32_TFLOPS} TFLOP/s "
        f"bounds this at {H100_FP32_TFLOPS * 1e12 / per:.0f} samples/s"
    )
    if args.out:
        with open(args.out, "w") as f:
            json.dump(
                {
                    "args": vars(args),
                    "device": dev,
                    "room": room_src,
                    "model": model_src,
                    "nimage": nimg,
                    "ops": ops,
                    "rows": rows,
                },
                f,
                indent=2,
            )
    return 0


def _polygon_report(args, rows, room_src, model_src, ds, S) -> int:
    d0 = ds(np.zeros((NROTOR, NMOD)))
    rows.append(
        ("ours, selected bins, unmodulated", d0.bins.size, time_dataset(d0, 1, args.device))
    )
    dev = torch.cuda.get_device_name() if args.device.startswith("cuda") else f"CPU x{args.threads}"
    print(f"device: {dev}; room: {room_src} (polygon); model: {model_src}")
    print(f"order {args.order}; {S} sources x {NMIC} mics; batch {args.batch}")
    print(f"{'method':76s} {'bins':>6s} {'samples/s':>12s}")
    for name, kb, sps in rows:
        print(f"{name:76s} {str(kb):>6s} {sps:12.2f}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(
                {"args": vars(args), "device": dev, "room": room_src, "model": model_src,
                 "rows": rows},
                f,
                indent=2,
            )  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

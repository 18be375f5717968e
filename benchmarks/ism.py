"""Benchmark: all source-mic transfer functions of one dataset sample, ours vs pyroomacoustics.

    PYTHONPATH=. python benchmarks/ism.py [--rooms room apartment] [--order 6]
        [--pra-sources N] [--repeat R]

One sample = the drone at one pose: 64 point sources (16 per rotor on a circle of radius
0.75·ROTOR_RADIUS around each of the 4 hubs) and the 8 microphones of the 0.9144 m ring,
all at FLIGHT_HEIGHT. Needed bins, two sets, both timed:
  harm: the harmonics of the revolution rate k·fs/512 up to 2 kHz (85 bins) — the
        unmodulated drone's sound;
  pfft: every P-FFT bin k·fs/4096 up to 2 kHz (682 bins) — the modulated sound (period P).
Ours: build the images for the 64 sources (lattice for the shoebox, beam-pruned tree + Warp
visibility for other floors) and evaluate H on the bins (Warp, CPU, float64): "ours" is the
default path on the CPU (type-1 NUFFT by Gaussian gridding, ~1e-12 of max|H|), "ours
direct" the plain sum over images and bins (phasor recurrence). Times are best of --repeat,
each including the image construction (a new pose moves every source). pyroomacoustics
0.10.1 computes the same 64×8 RIRs at the same order (ShoeBox = its fast path for `room`;
Room.from_corners + extrude for `apartment`, its visibility-checked slow path), single-band
materials, no air absorption, no ray tracing, HPF off; its time excludes the DFT to the bins
(which favours it). For slow rooms pra runs on --pra-sources of the 64 sources (all 8 mics)
and its time is scaled by 64/N (its cost is linear in the sources: one image tree each).
Accuracy column: max_bins |H_pra - H_ours| / max_bins |H_ours| over the pairs pra computed
(pra's RIR spectrum with its 40-sample filter delay and its 1/(4π) scale removed).
"""

import argparse
import json
import os
import platform
import time

import numpy as np

from acoustics import ism
from acoustics.parallel import cpu_threads
from acoustics.rooms import load_room
from dronesim.constants import (
    FLIGHT_HEIGHT,
    FS,
    HUB_POSITIONS,
    MIC_RADIUS,
    NMIC,
    ROTOR_RADIUS,
    SAMPLES_PER_REV,
    P,
)

POSES = {"room": (2.5, 2.5, 0.3), "office": (3.0, 3.5, 0.3), "apartment": (5.5, 3.0, 0.3)}
"""Drone pose (x, y, yaw) per room used for the sample."""


def sample_geometry(pose):
    x, y, yaw = pose
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    ang = np.arange(16) * 2 * np.pi / 16
    ring = 0.75 * ROTOR_RADIUS * np.stack([np.cos(ang), np.sin(ang)], 1)
    body = np.concatenate([np.asarray(h)[None] + ring for h in HUB_POSITIONS])
    src = np.column_stack([body @ rot.T + [x, y], np.full(64, FLIGHT_HEIGHT)])
    ma = np.arange(NMIC) * 2 * np.pi / NMIC
    mic_b = MIC_RADIUS * np.stack([np.cos(ma), np.sin(ma)], 1)
    mic = np.column_stack([mic_b @ rot.T + [x, y], np.full(NMIC, FLIGHT_HEIGHT)])
    return src, mic


BINS = {
    "harm": np.arange(1, int(2000 // (FS / SAMPLES_PER_REV)) + 1) * (FS / SAMPLES_PER_REV),
    "pfft": np.arange(1, int(2000 // (FS / P)) + 1) * (FS / P),
}


MATCHED_TOL = 1e-5
"""The "matched accuracy" row: NUFFT accuracy relative to max|H|, still >= 60x tighter
than pyroomacoustics' own error on these RIRs (6e-4 to 1.2e-3, see the table)."""


def ours(room, src, mic, order, freqs, repeat, device="cpu", method="auto", tol=ism.NUFFT_TOL):
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        im = ism.build_images(room, src, mic, order, device=device)
        h = ism.transfer_functions_images(im, freqs, device=device, method=method, nufft_tol=tol)
        best = min(best, time.perf_counter() - t0)
    return best, h, im


def pra_rirs(room, src, mic, order):
    import pyroomacoustics as pra

    pra.constants.set("rir_hpf_enable", False)
    mat = {
        "east": pra.Material(room.absorption_walls),
        "west": pra.Material(room.absorption_walls),
        "north": pra.Material(room.absorption_walls),
        "south": pra.Material(room.absorption_walls),
        "floor": pra.Material(room.absorption_floor),
        "ceiling": pra.Material(room.absorption_ceiling),
    }
    t0 = time.perf_counter()
    if room.is_rectangle:
        lo, hi = room.bbox
        assert np.allclose(lo, 0)
        r = pra.ShoeBox(
            [*hi, room.height],
            fs=FS,
            max_order=order,
            materials=mat,
            air_absorption=False,
            ray_tracing=False,
        )
    else:
        r = pra.Room.from_corners(
            room.floor.T,
            fs=FS,
            max_order=order,
            materials=pra.Material(room.absorption_walls),
            air_absorption=False,
            ray_tracing=False,
        )
        r.extrude(room.height, materials={"floor": mat["floor"], "ceiling": mat["ceiling"]})
    for s in src:
        r.add_source(s)
    r.add_microphone_array(mic.T)
    r.compute_rir()
    dt = time.perf_counter() - t0
    pra.constants.set("rir_hpf_enable", True)
    return dt, r.rir


def pra_spectrum(h, freqs):
    n = np.arange(h.shape[0]) - 40  # pra's fixed frac_delay_length // 2 delay
    return (np.exp(-2j * np.pi * np.outer(freqs, n) / FS) @ h) / (4 * np.pi)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rooms", nargs="+", default=["room", "apartment"])
    ap.add_argument("--order", type=int, default=6)
    ap.add_argument(
        "--pra-sources",
        type=int,
        default=None,
        help="pra runs on this many sources (default: 64 for a shoebox, 2 else)",
    )
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--device", default="cpu", help="Warp device for ours (cpu, cuda:0)")
    ap.add_argument("--json", default=None, help="also write the rows here")
    args = ap.parse_args()
    rows = []
    for name in args.rooms:
        room = load_room(name)
        src, mic = sample_geometry(POSES[name])
        npra = args.pra_sources or (64 if room.is_rectangle else 2)
        t_pra, rirs = pra_rirs(room, src[:npra], mic, args.order)
        for _ in range(args.repeat - 1 if room.is_rectangle else 0):  # best of repeats
            t_pra = min(t_pra, pra_rirs(room, src[:npra], mic, args.order)[0])
        t_pra_full = t_pra * 64 / npra
        for bins, f in BINS.items():
            ours(room, src, mic, args.order, f, 1, args.device)  # warm-up: kernel load
            t_ours, h, im = ours(room, src, mic, args.order, f, args.repeat, args.device)
            ours(room, src, mic, args.order, f, 1, args.device, "direct")
            t_direct, h_d, _ = ours(
                room, src, mic, args.order, f, args.repeat, args.device, "direct"
            )
            nufft_err = np.abs(h - h_d).max() / np.abs(h_d).max()
            t_m, h_m, _ = ours(
                room, src, mic, args.order, f, args.repeat, args.device, tol=MATCHED_TOL
            )
            matched_err = np.abs(h_m - h_d).max() / np.abs(h_d).max()
            err = 0.0
            for s in range(npra):
                for m in range(NMIC):
                    hp = pra_spectrum(np.asarray(rirs[m][s], dtype=np.float64), f)
                    err = max(err, np.abs(hp - h[s, m]).max() / np.abs(h[s, m]).max())
            rows.append(
                dict(
                    room=name,
                    order=args.order,
                    bins=bins,
                    nbin=len(f),
                    nimage=im.nimage,
                    ours_s=t_ours,
                    direct_s=t_direct,
                    pra_s=t_pra_full,
                    pra_sources=npra,
                    speedup=t_pra_full / t_ours,
                    ours_vs_pra=err,
                    nufft_vs_direct=nufft_err,
                    matched_s=t_m,
                    matched_speedup=t_pra_full / t_m,
                    matched_vs_direct=matched_err,
                )
            )
    cpu = "?"
    if os.path.exists("/proc/cpuinfo"):
        names = [ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if "model name" in ln]
        cpu = names[0] if names else cpu
    print(
        f"ours on {args.device}; machine: {cpu}, {os.cpu_count()} CPUs "
        f"(shared), {platform.python_implementation()} {platform.python_version()}; "
        f"CPU kernel threads {cpu_threads()}; matched = nufft_tol {MATCHED_TOL:g}"
    )
    hdr = (
        "room",
        "order",
        "bins",
        "nbin",
        "images",
        "ours [s]",
        "ours direct [s]",
        "pra [s]",
        "pra src",
        "speedup",
        "ours vs pra",
        "nufft vs direct",
        "matched [s]",
        "speedup matched",
        "matched vs direct",
    )
    print("| " + " | ".join(hdr) + " |")
    print("|" + "---|" * len(hdr))
    for r in rows:
        print(
            f"| {r['room']} | {r['order']} | {r['bins']} | {r['nbin']} | {r['nimage']} | "
            f"{r['ours_s']:.4f} | {r['direct_s']:.4f} | {r['pra_s']:.3f} | "
            f"{r['pra_sources']} | {r['speedup']:.1f}x | {r['ours_vs_pra']:.1e} | "
            f"{r['nufft_vs_direct']:.1e} | {r['matched_s']:.4f} | {r['matched_speedup']:.1f}x | "
            f"{r['matched_vs_direct']:.1e} |"
        )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)


if __name__ == "__main__":
    main()

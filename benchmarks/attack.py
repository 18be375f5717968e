"""Time and peak memory of one universal-PGD iteration over N samples against batch size,
fixed and optimized speaker location (the paper's resource tables, appendix), plus the
paper-style baseline (time-domain RIR convolution of the speaker signal per sample and mic)
for the fixed location, in the same process. Prints a markdown table.

    PYTHONPATH=. python benchmarks/attack.py [--n 256] [--batch 16,64] [--device cpu|cuda]
        [--precision fp32,bf16] [--check-iterations K] [--localizer paper|small]

`--precision` lists the localizer arithmetics to time (attacks/precision.py), each
optionally with `:direct` (e.g. `fp32:direct,fp32,bf16`): PGD through the localizer's own
forward on clean + σ instead of the exact spectral input stage (attacks/frontend.py, the
default); the table puts them side by side per mode and batch, with each one's peak memory
and set-up (the front end's precomputation, once per attack; an iteration is timed as the
difference of a 3-iteration and a 1-iteration call, / 2). With
`--check-iterations K` every configuration also runs K PGD iterations from seed 0 (patience
K) and evaluates the found attack in fp32 with the paper's delineation defense; the
accuracy table gives each precision's attacked and recovered RMS against fp32's on the
same seed and mode (goal: within 1 %).

Each configuration runs in a fresh subprocess so peak memory is its own (CUDA:
torch.cuda.max_memory_allocated; CPU: peak RSS growth). What is measured is stated in the
table header: the localizer (attacks.localizer.Localizer, paper config), the speaker
transfer (the image-source model of `room` at order 3, acoustics.ism.transfer_functions_torch;
for the optimized location it is recomputed with its position gradient every batch), and
clean windows (random P-periodic data: their content does not change the cost).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import torch

from attacks.perturbation import basis_freqs, budget_scale, free_field_transfer, speaker_transfer
from attacks.pgd import PGDConfig, universal_pgd
from dronesim.constants import FLIGHT_HEIGHT, MIC_RADIUS, NMIC, WINDOW, P

RIR_SECONDS = 0.5
"""Baseline RIR length [s] (a reverberant room's RIR is a few tenths of a second)."""


def make_model(device: str, size: str = "paper"):
    from attacks.localizer import Localizer, LocalizerConfig

    torch.manual_seed(0)  # the same weights in every child (the accuracy check compares)
    model = Localizer(LocalizerConfig.from_name(size)).to(device).eval()
    for q in model.parameters():
        q.requires_grad_(False)
    nparam = sum(q.numel() for q in model.parameters()) / 1e6
    return model, f"attacks.localizer {size} ({nparam:.1f} M parameters)"


def make_transfer(kind: str = "ism"):
    if kind == "free-field":
        # For `fixed` the transfer is computed once, outside the timed iteration, so its
        # values do not change the cost; for `optimized` this is NOT the room's cost.
        return free_field_transfer, "free field (torch only; for `optimized` not the ISM cost)"
    from acoustics.rooms import load_room  # lazy: the free-field path needs no Warp

    room = load_room("room")
    warp = kind == "ism-warp"  # the Warp kernels wherever the tensors are (host round trips)

    def tf(pos, mics):
        H = speaker_transfer(
            room, pos.double(), mics.double(), 3, direct_torch=False if warp else None
        )
        return H.to(torch.complex64)

    how = "Warp kernels" if warp else "torch sum on CUDA, Warp kernels on the CPU"
    return tf, f"ISM order 3 of `room` (acoustics.ism.transfer_functions_torch: {how})"


def child(args) -> dict:
    dev = args.device
    torch.manual_seed(0)
    n, N = args.window, args.n
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    model, mname = make_model(dev, args.localizer)
    period = torch.randn(N, NMIC, P, device=dev)
    clean = period.repeat(1, 1, math.ceil(n / P))[..., :n].contiguous()
    rng = np.random.default_rng(0)
    poses = np.column_stack([rng.uniform(1, 4, (N, 2)), rng.uniform(0, 2 * np.pi, N)])
    ang = poses[:, 2:3] + 2 * np.pi * np.arange(NMIC) / NMIC
    mics = torch.tensor(
        np.stack(
            [
                poses[:, :1] + MIC_RADIUS * np.cos(ang),
                poses[:, 1:2] + MIC_RADIUS * np.sin(ang),
                np.full(ang.shape, FLIGHT_HEIGHT),
            ],
            -1,
        ),
        dtype=torch.float32,
        device=dev,
    )
    yaw = torch.tensor(poses[:, 2], dtype=torch.float32, device=dev)
    truth = torch.rand(N, 2, device=dev)
    scale = budget_scale(clean[:64].cpu())
    spk = np.array([2.5, 2.5, 0.3])
    tf, tname = make_transfer(args.transfer)
    precision, _, path = args.precision.partition(":")
    cfg = PGDConfig(
        beta=1.0,
        gamma=2.0,
        iterations=1,
        patience=3,
        batch_size=args.batch,
        optimize_location=args.mode == "optimized",
        precision=precision,
        front_end=path != "direct",
    )

    def sdf(pos):
        q = torch.abs(pos[:2] - 2.5) - 2.5
        return torch.clamp(q, min=0).norm() + torch.clamp(q.max(), max=0)

    if args.mode == "fixed":
        pos = torch.tensor(spk, dtype=torch.float32, device=dev)
        with torch.no_grad():
            transfer = torch.cat([tf(pos, mics[i : i + 1024]) for i in range(0, N, 1024)])
    elif args.mode == "optimized":

        def transfer(idx, pos):
            return tf(pos, mics[idx.to(mics.device)])
    else:  # baseline: time-domain RIR convolution (FFT) per sample and mic
        L = int(RIR_SECONDS * 12000)
        rirs = torch.randn(N, NMIC, L, device=dev) * torch.exp(
            -torch.arange(L, device=dev) / 1200.0
        )
        transfer = None

    def sync():
        if dev.startswith("cuda"):
            torch.cuda.synchronize()

    def one_iter(iterations=1):
        if transfer is not None:
            universal_pgd(
                model,
                clean,
                yaw,
                truth,
                transfer,
                scale,
                replace(cfg, iterations=iterations),
                spk,
                sdf=sdf if cfg.optimize_location else None,
                device=dev,
            )
            return
        from attacks.perturbation import speaker_signal
        from attacks.precision import with_precision

        run_model = with_precision(model, precision, dev)
        K = len(basis_freqs())
        a = torch.zeros(K, device=dev, requires_grad=True)
        for lo in range(0, N, args.batch):
            sl = slice(lo, min(lo + args.batch, N))
            # the speaker signal must cover the RIR tail before the window (steady state)
            s = speaker_signal(a * scale.amplitude, None, n + L)
            nfft = 1 << math.ceil(math.log2(n + 2 * L))
            y = torch.fft.irfft(torch.fft.rfft(s, nfft) * torch.fft.rfft(rirs[sl], nfft), nfft)
            sig = y[..., L : L + n]
            loss = -((run_model(clean[sl] + sig, yaw[sl]) - truth[sl]) ** 2).sum() / (2 * N)
            loss.backward()

    one_iter()  # warm-up (CUDA kernels, allocator)
    sync()
    if dev.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    times, setups = [], []
    for _ in range(args.reps):
        # one call of 1 iteration and one of 3: their difference / 2 is an iteration, the
        # rest of the 1-iteration call the set-up (the spectral front end's precomputation)
        t0 = time.perf_counter()
        one_iter(1)
        sync()
        t1 = time.perf_counter() - t0
        if transfer is None:  # the baseline has no set-up
            times.append(t1)
            setups.append(0.0)
            continue
        t0 = time.perf_counter()
        one_iter(3)
        sync()
        per = (time.perf_counter() - t0 - t1) / 2
        times.append(per)
        setups.append(max(t1 - per, 0.0))
    if dev.startswith("cuda"):
        peak = torch.cuda.max_memory_allocated() / 2**30
    else:
        peak = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 2**20
    check = {}
    if args.check_iterations and transfer is not None:
        check = accuracy_check(
            args, model, clean, yaw, truth, transfer, scale, cfg, spk, sdf, tf, mics
        )
    return {
        "mode": args.mode,
        "batch": args.batch,
        "n": N,
        "precision": args.precision,
        "seconds": float(np.median(times)),
        "setup_s": float(np.median(setups)),
        "peak_gib": peak,
        "model": mname,
        "transfer": tname,
        "device_name": torch.cuda.get_device_name() if dev.startswith("cuda") else "cpu",
    } | check


def accuracy_check(args, model, clean, yaw, truth, transfer, scale, cfg, spk, sdf, tf, mics):
    """K PGD iterations from seed 0 at this precision, the found attack evaluated in fp32
    (attacked, and recovered by the paper's delineation) on the same data and weights."""
    from attacks.defense import paper_defense_map
    from attacks.pgd import evaluate

    dev = args.device
    K = args.check_iterations
    c = replace(cfg, iterations=K, patience=K)
    res = universal_pgd(
        model, clean, yaw, truth, transfer, scale, c, spk,
        sdf=sdf if c.optimize_location else None, device=dev,
    )  # fmt: skip
    pos = torch.tensor(res.speaker, dtype=torch.float32, device=dev)
    with torch.no_grad():
        H = torch.cat([tf(pos, mics[i : i + 1024]) for i in range(0, len(clean), 1024)])
    a = torch.tensor(res.a, dtype=torch.float32)
    ev = evaluate(
        model, clean, yaw, truth, H, a, None, scale,
        defense=paper_defense_map, batch_size=args.batch, device=dev,
    )  # fmt: skip
    return {
        "check_iterations": K,
        "clean_rms": ev["clean_rms"],
        "attacked_rms": ev["attacked_rms"],
        "recovered_rms": ev["defended_rms"],
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=256, help="samples in the split")
    ap.add_argument("--batch", default="16,64", help="batch sizes, comma-separated")
    ap.add_argument("--modes", default="fixed,optimized,baseline")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--window", type=int, default=WINDOW)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--baseline-n", type=int, default=0, help="N for the baseline (0 = --n)")
    ap.add_argument(
        "--transfer",
        choices=("ism", "ism-warp", "free-field"),
        default="ism",
        help="speaker transfer (ism: acoustics.shoebox_torch on CUDA; ism-warp: the Warp "
        "kernels on any device; free-field: torch only, no Warp; exact cost for `fixed`)",
    )
    ap.add_argument(
        "--precision",
        default="fp32",
        help="entries PREC[:direct], comma-separated, PREC in fp32,tf32,bf16; ':direct' runs "
        "the localizer's own forward instead of the spectral front end (the first entry is "
        "the baseline of the speedups and the accuracy check)",
    )
    ap.add_argument(
        "--check-iterations",
        type=int,
        default=0,
        help="also run K PGD iterations per configuration and compare RMS with fp32",
    )
    ap.add_argument("--localizer", choices=("paper", "small"), default="paper")
    ap.add_argument("--out", default=None, help="also write the rows as JSON here")
    ap.add_argument("--child-mode", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child_mode:
        args.mode, args.batch = args.child_mode, int(args.batch)
        print(json.dumps(child(args)))
        return
    precisions = [p.strip() for p in args.precision.split(",") if p.strip()]
    rows = []
    for mode, b, prec in (
        (m, int(b), p)
        for m in args.modes.split(",")
        for b in args.batch.split(",")
        for p in precisions
    ):
        n = args.baseline_n if (mode == "baseline" and args.baseline_n) else args.n
        cmd = [
            sys.executable,
            "-P",  # benchmarks/acoustics.py must not shadow the acoustics package
            __file__,
            "--child-mode",
            mode,
            "--batch",
            str(b),
            "--n",
            str(n),
            "--device",
            args.device,
            "--window",
            str(args.window),
            "--reps",
            str(args.reps),
            "--transfer",
            args.transfer,
            "--precision",
            prec,
            "--check-iterations",
            str(args.check_iterations),
            "--localizer",
            args.localizer,
        ]
        env = dict(os.environ, PYTHONPATH=os.environ.get("PYTHONPATH", "."))
        p = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if p.returncode != 0:
            print(p.stderr[-2000:], file=sys.stderr)
            rows.append(
                {
                    "mode": mode,
                    "batch": b,
                    "n": n,
                    "precision": prec,
                    "seconds": float("nan"),
                    "peak_gib": float("nan"),
                    "model": "?",
                    "transfer": "?",
                    "device_name": "failed",
                }
            )
            continue
        rows.append(json.loads(p.stdout.strip().splitlines()[-1]))
        print(f"# done {mode} batch {b} {prec}", file=sys.stderr)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=2)
    print_tables(rows, precisions, args)


def print_tables(rows, precisions, args) -> None:
    """Time and peak memory per (mode, batch), the precisions side by side; then the
    accuracy table when the rows carry a check."""
    r0 = next((r for r in rows if r["model"] != "?"), rows[0])
    print(f"# One universal-PGD iteration (forward + backward over the split), {r0['device_name']}")
    print(
        f"# localizer: {r0['model']}; transfer: {r0['transfer']}; window {args.window}; "
        f"median of {args.reps} after a warm-up; s / 12 575 = s / iteration scaled to 12 575"
    )
    print(
        "# entries: precision[:direct] (direct: the localizer's own forward on clean + σ; "
        "else the exact spectral front end, attacks/frontend.py); set-up: its one-time "
        f"precomputation per attack; speedups against the first entry, {precisions[0]}"
    )
    base = precisions[0]
    head = ["mode", "batch", "N"]
    for p in precisions:
        head += [f"{p} s/iter", f"{p} s / 12 575", f"{p} set-up s", f"{p} peak GiB"]
    head += [f"{p} speedup" for p in precisions[1:]]
    print("\n| " + " | ".join(head) + " |")
    print("|---" * len(head) + "|")
    keys = list(dict.fromkeys((r["mode"], r["batch"]) for r in rows))
    for mode, b in keys:
        by = {r.get("precision", "fp32"): r for r in rows if (r["mode"], r["batch"]) == (mode, b)}
        n = next(iter(by.values()))["n"]
        cells = [mode, str(b), str(n)]
        for p in precisions:
            r = by.get(p, {"seconds": float("nan"), "peak_gib": float("nan"), "n": n})
            cells += [
                f"{r['seconds']:.3f}",
                f"{r['seconds'] * 12575 / r['n']:.3f}",
                f"{r.get('setup_s', float('nan')):.3f}",
                f"{r['peak_gib']:.2f}",
            ]
        for p in precisions[1:]:
            ok = p in by and base in by
            cells.append(f"{by[base]['seconds'] / by[p]['seconds']:.2f}x" if ok else "-")
        print("| " + " | ".join(cells) + " |")
    checked = [r for r in rows if "attacked_rms" in r]
    if not checked:
        return
    it = checked[0]["check_iterations"]
    print(
        f"\n# Accuracy: {it} PGD iterations from seed 0 per precision, the found attack "
        "evaluated in fp32 (recovered: the paper's delineation); goal within 1 % of "
        f"the first entry, {precisions[0]}"
    )
    print(
        "\n| mode | batch | precision | clean | attacked | recovered | vs first: attacked | "
        "recovered | within 1 % |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in checked:
        ref = next(
            (
                q
                for q in checked
                if (q["mode"], q["batch"], q["precision"]) == (r["mode"], r["batch"], precisions[0])
            ),
            None,
        )
        if ref is None:
            da = dr = float("nan")
        else:
            da = (r["attacked_rms"] - ref["attacked_rms"]) / ref["attacked_rms"]
            dr = (r["recovered_rms"] - ref["recovered_rms"]) / ref["recovered_rms"]
        ok = "yes" if abs(da) <= 0.01 and abs(dr) <= 0.01 else "NO"
        print(
            f"| {r['mode']} | {r['batch']} | {r['precision']} | {r['clean_rms']:.4f} | "
            f"{r['attacked_rms']:.4f} | {r['recovered_rms']:.4f} | {100 * da:+.2f} % | "
            f"{100 * dr:+.2f} % | {ok if ref is not r else '(reference)'} |"
        )


if __name__ == "__main__":
    main()

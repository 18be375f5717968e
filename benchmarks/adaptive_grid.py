"""Trackers × defenses on a shipped model: recovered error and detection rate against τ.

PYTHONPATH=. python benchmarks/adaptive_grid.py --room room [--max-samples 48]
    [--iterations 100] [--out docs/results/adaptive]

The room's shipped small model, its test split (max_samples poses spread over it), a
universal PGD attack (β = 1, γ = 2, fixed speaker), 1 % microphone noise. Defenses:
- fast: the fast delineation's shifts (choose_shifts(4)), flown one after the other
  (transitions from the linear law of `fast_shift`, 0.1 s settle): the baseline;
- fast-hop: the same shifts as instantaneous hops, each recording starting at its hop
  (not flyable; the idealization of an evaluation that ignores the flight);
- keyed: `keyed_shifts(key, 16, steps (1, 2, 3))`, each transition `fast_shift` of the
  model's modulation, ending where its recording starts (the race);
- keyed-late: the same with the "late" shift profile (`dronesim.schedule.LATE_PROFILE_MN`:
  most of each retreat at its end, so a tracker τ late is behind by ~speed·τ there);
- keyed-gated: retreats of `adaptive.KEYED_STEPS` (8, 12, 16) along the late profile, judged by
  the "both" detector (`adaptive.detector_stat`: the gated misfit at each recording's start
  or the spectral ratio, whichever is larger) — `dronesim defend --method keyed`'s default.
Detector (the others): `misfit_ratio`, threshold at FPR 1 % on clean flights (--detector-seeds noise
seeds × the poses). Writes OUT/ROOM.json, OUT/ROOM.md (the table) and OUT/ROOM.png
(recovered error and detection rate against τ per mode and defense).
"""

import argparse
import json
import sys
import time
from pathlib import Path

_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import numpy as np  # noqa: E402
import torch  # noqa: E402

from attacks import adaptive  # noqa: E402
from attacks.defense import choose_shifts  # noqa: E402
from dronesim.constants import FS, P  # noqa: E402

TAUS = (0.0, 5.0, 20.0, 100.0, 400.0)
KEY = 20261216
DETECTOR = {"keyed-gated": "both"}
"""Detector statistic per defense (`adaptive.DETECTORS`; the others: "spectral")."""
STEPS = {"keyed-gated": adaptive.KEYED_STEPS}
"""Retreats of the keyed sequences per defense (the others: (1, 2, 3))."""


def stored_keyed_harness(room: str, defense: str, results: str = "docs/results/adaptive"):
    """(the grid's stored ROOM.json, its harness judged by `defense`'s detector, `defense`'s
    keyed timeline along the late profile) for the scripts that re-use a stored grid
    (adaptive_fpr.py, adaptive_accepted.py)."""
    import attacks

    d = json.loads((Path(results) / f"{room}.json").read_text())
    model = f"assets/models/{room}_small.pt"
    prob = attacks.AttackProblem.from_checkpoint(model, max_samples=d["n_poses"])
    h = adaptive.Harness(prob.inputs, torch.tensor(d["a"], dtype=torch.float64))
    h = h.with_detector(DETECTOR.get(defense, "spectral"))
    base = attacks.load_localizer(model, room=room).modulation_schedule()
    tl = adaptive.flown_timeline(
        adaptive.keyed_shifts(KEY, 16, STEPS.get(defense, (1, 2, 3))),
        durations=adaptive.FastShiftDurations(base, profile="late"),
        align_end=True,
        profile="late",
    )
    return d, h, tl


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--room", default="room")
    ap.add_argument("--max-samples", type=int, default=48)
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--detector-seeds", type=int, default=3)
    ap.add_argument("--taus", default=",".join(f"{t:g}" for t in TAUS), help="τ list [ms]")
    ap.add_argument("--out", default="docs/results/adaptive")
    ap.add_argument(
        "--defenses", default="fast,fast-hop,keyed,keyed-late,keyed-gated", help="which to run"
    )
    ap.add_argument("--merge", action="store_true", help="add to an existing OUT/ROOM.json")
    ap.add_argument(
        "--pgd-defenses", default="keyed-late,keyed-gated", help="defenses the PGD attacker meets"
    )
    ap.add_argument("--pgd-weights", default="1,10,100", help="detector-penalty weights")
    ap.add_argument("--pgd-knowing", default="key,none", help="extra knowledge levels (top weight)")
    ap.add_argument("--pgd-tau", type=float, default=20.0, help="the PGD tracker's latency [ms]")
    ap.add_argument("--pgd-iterations", type=int, default=15)
    ap.add_argument(
        "--quietest-steps",
        type=int,
        default=8,
        help="bisection halvings of the loudest undetected scale (resolution 2^-steps)",
    )
    ap.add_argument(
        "--quietest-only",
        action="store_true",
        help="with --merge: only add the loudest undetected scale of the stored attack and "
        "PGD results on the --pgd-defenses (no tracker or PGD runs)",
    )
    ap.add_argument(
        "--summary",
        default=None,
        help="ROOMS (comma-separated): print the cross-room summary table from OUT/ROOM.json",
    )
    ap.add_argument("--replot", default=None, help="ROOMS: redraw OUT/ROOM.png from OUT/ROOM.json")
    args = ap.parse_args()
    if args.replot:
        for r in args.replot.split(","):
            plot(
                json.loads((Path(args.out) / f"{r}.json").read_text()), Path(args.out) / f"{r}.png"
            )
        return
    if args.summary:
        print(summary([json.loads((Path(args.out) / f"{r}.json").read_text())
                       for r in args.summary.split(",")]))  # fmt: skip
        return
    import attacks
    from attacks.pgd import rms_error

    torch.manual_seed(0)
    t0 = time.perf_counter()
    model = f"assets/models/{args.room}_small.pt"
    prob = attacks.AttackProblem.from_checkpoint(model, max_samples=args.max_samples)
    od = Path(args.out)
    prev = None
    if args.merge and (od / f"{args.room}.json").exists():
        prev = json.loads((od / f"{args.room}.json").read_text())
    if prev is not None and prev.get("n_poses") == args.max_samples and "a" in prev:
        a, attacked = torch.tensor(prev["a"], dtype=torch.float64), prev["attacked_rms_offline"]
    else:
        res = prob.attack(attacks.PGDConfig(beta=1.0, gamma=2.0, iterations=args.iterations))
        a = torch.as_tensor(np.asarray(res.a), dtype=torch.float64).reshape(-1)
        attacked = res.attacked_rms
    print(f"attack: attacked {attacked:.4f}", flush=True)
    h = adaptive.Harness(prob.inputs, a)
    loc = attacks.load_localizer(model, room=args.room)
    base = loc.modulation_schedule()
    fast_js = choose_shifts(4)
    keyed_js = adaptive.keyed_shifts(KEY, 16, (1, 2, 3))
    defenses = {
        "fast": adaptive.flown_timeline(fast_js),
        "fast-hop": adaptive.flown_timeline(fast_js, durations=lambda R: 0.0, align_end=True),
        "keyed": adaptive.flown_timeline(
            keyed_js, durations=adaptive.FastShiftDurations(base), align_end=True
        ),
        "keyed-late": adaptive.flown_timeline(
            keyed_js,
            durations=adaptive.FastShiftDurations(base, profile="late"),
            align_end=True,
            profile="late",
        ),
    }
    if "keyed-gated" in args.defenses.split(",") or "keyed-gated" in args.pgd_defenses.split(","):
        defenses["keyed-gated"] = adaptive.flown_timeline(
            adaptive.keyed_shifts(KEY, 16, adaptive.KEYED_STEPS),
            durations=adaptive.FastShiftDurations(base, profile="late"),
            align_end=True,
            profile="late",
        )
    with torch.no_grad():
        clean_rms = rms_error(
            torch.cat([prob.inputs.model(h.clean[i : i + 32].float(), prob.inputs.yaw[i : i + 32])
                       for i in range(0, h.clean.shape[0], 32)]), prob.inputs.truth)  # fmt: skip
    out = {"room": args.room, "model": model, "n_poses": int(h.clean.shape[0]),
           "iterations": args.iterations, "detector_seeds": args.detector_seeds,
           "clean_rms": clean_rms, "attacked_rms_offline": attacked, "a": a.tolist(),
           "noise": h.noise, "defenses": {}}  # fmt: skip
    if prev is not None:
        out["defenses"] = prev["defenses"]
    hs = {name: h.with_detector(DETECTOR.get(name, "spectral")) for name in defenses}
    for name in [] if args.quietest_only else args.defenses.split(","):
        tl, h = defenses[name], hs[name]
        cal = adaptive.calibrate(h, tl, nseed=args.detector_seeds)
        cells = [adaptive.attack_cell(h, tl, cal, None, "prev")]
        for tau in (float(x) for x in args.taus.split(",")):
            for mode in adaptive.TRACKER_MODES:
                cells.append(adaptive.attack_cell(h, tl, cal, tau, mode))
        pgd = []
        if name in args.pgd_defenses.split(",") and args.pgd_weights:
            ws = [float(x) for x in args.pgd_weights.split(",")]
            runs = [(w, "set") for w in ws]
            runs += [(ws[-1], k) for k in args.pgd_knowing.split(",") if k]
            sampler = adaptive.KeyedTimelines(base, 16, STEPS.get(name, (1, 2, 3)), tl.profile)
            for w, kn in runs:
                adv = adaptive.PGDAdversary(w, args.pgd_tau, kn)
                c = adaptive.adaptive_pgd(h, tl, cal, adv, sampler=sampler,
                                          iterations=args.pgd_iterations)  # fmt: skip
                c["amplitudes"] = c["amplitudes"].tolist()
                show = {k: v for k, v in c.items() if k not in ("trace", "amplitudes")}
                print("   pgd", json.dumps(show), flush=True)
                pgd.append(c)
        on = name in args.pgd_defenses.split(",")
        q = quietest(h, tl, cal, pgd, args.pgd_tau, args.quietest_steps) if on else []
        out["defenses"][name] = {
            "quietest": q,
            "shifts": list(tl.shifts),
            "latency_cycles": tl.latency_samples / P,
            "latency_s": tl.latency_samples / FS,
            "longest_transition_s": max((b - a_) / FS for a_, b in tl.trans),
            "ls_condition": adaptive.ls_condition(tl.shifts),
            "threshold": cal["threshold"],
            "detector": h.detector,
            "defended_clean_rms": cal["defended_clean_rms"],
            "clean_stat_median": float(np.median(cal["clean_stats"])),
            "cells": cells,
            "pgd": pgd,
        }
        info = {k: v for k, v in out["defenses"][name].items() if k != "cells"}
        print(name, json.dumps(info), flush=True)
        for c in cells:
            print("  ", json.dumps(c), flush=True)
    if args.quietest_only:
        for name in args.pgd_defenses.split(","):
            tl, d, h = defenses[name], out["defenses"][name], hs[name]
            cal = adaptive.calibrate(h, tl, nseed=args.detector_seeds)
            d["quietest"] = quietest(
                h, tl, cal, d.get("pgd", []), args.pgd_tau, args.quietest_steps
            )
    out["pgd_iterations"], out["pgd_tau_ms"] = args.pgd_iterations, args.pgd_tau
    out["wall_s"] = time.perf_counter() - t0
    od.mkdir(parents=True, exist_ok=True)
    (od / f"{args.room}.json").write_text(json.dumps(out, indent=1))
    (od / f"{args.room}.md").write_text(table(out))
    plot(out, od / f"{args.room}.png")
    print(table(out))


def quietest(h, tl, cal, pgd, tau, steps: int = 8, rates=(0.01, 0.98)) -> list:
    """The detector as a one-dimensional penalty: the loudest scale of the plain attack and
    of each PGD result whose detection rate (a `prev` tracker τ late) stays <= each of
    `rates`, and the recovered error it then reaches (`adaptive.quietest_undetected`, `steps`
    halvings; the seventh session's files used 6 and the rate 0.01 only). Rate 0.01: the
    loudest undetected; rate 0.98: the loudest not detected with TPR >= 0.99 (on 16 poses,
    at most 15 flagged): the attacker issue 16's goal is about."""
    rows = []
    for rate in rates:
        q = lambda hh, r=rate: adaptive.quietest_undetected(  # noqa: E731
            hh, tl, cal, tau, "prev", steps=steps, rate=r
        )
        rows.append({"what": "attack", "steps": steps, "rate": rate, **q(h)})
        for c in pgd:
            hp = h.with_amplitudes(torch.tensor(c["amplitudes"], dtype=torch.float64))
            rows.append({"what": c["mode"], "steps": steps, "rate": rate, **q(hp)})
    for r in rows:
        print("   quietest", json.dumps(r), flush=True)
    return rows


def summary(outs: list) -> str:
    """Cross-room markdown: per room the clean and attacked errors, and per defense the
    defended clean error, latency, the worst detection rate over the trackers with τ >= 20
    ms, the 20-ms `prev` tracker, the PGD attacker's best (highest recovered error among the
    undetected, else the lowest detection rate) and the loudest undetected scale's error."""
    lines = [
        "| room | clean / attacked | defense | defended clean | latency [s] | worst TPR, "
        "trackers τ ≥ 20 ms | prev 20 ms: recovered / TPR | PGD (τ 20 ms): lowest TPR "
        "(its recovered) | loudest undetected (≤ 1 %): α → recovered | loudest not detected "
        "at TPR ≥ 0.99: α → recovered |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for out in outs:
        for name, d in out["defenses"].items():
            late = [c for c in d["cells"][1:] if c["tau_ms"] >= 20]
            p20 = next(c for c in d["cells"] if c["tau_ms"] == 20 and c["mode"] == "prev")
            pg = min(d.get("pgd") or [{}], key=lambda c: c.get("detection_rate", 2))
            pgs = (f"{pg['detection_rate']:.2f} ({pg['recovered_rms']:.4f}, {pg['mode']})"
                   if pg else "—")  # fmt: skip
            qt = []
            for rate in (0.01, 0.98):
                qs = [q for q in d.get("quietest") or [] if q["recovered_rms"] is not None
                      and q.get("rate", 0.01) == rate]  # fmt: skip
                qb = max(qs, key=lambda q: q["recovered_rms"]) if qs else None
                qt.append(f"{qb['alpha']:.3f} → {qb['recovered_rms']:.4f} ({qb['what']})"
                          if qb else "—")  # fmt: skip
            lines.append(
                f"| {out['room']} | {out['clean_rms']:.4f} / {out['attacked_rms_offline']:.4f} "
                f"| {name} | {d['defended_clean_rms']:.4f} | {d['latency_s']:.2f} | "
                f"{min(c['detection_rate'] for c in late):.2f} | {p20['recovered_rms']:.4f} / "
                f"{p20['detection_rate']:.2f} | {pgs} | {qt[0]} | {qt[1]} |"
            )
    return "\n".join(lines)


def table(out: dict) -> str:
    cmd = (
        f"PYTHONPATH=. python benchmarks/adaptive_grid.py --room {out['room']} "
        f"--max-samples {out['n_poses']} --iterations {out.get('iterations', 100)} "
        f"--detector-seeds {out.get('detector_seeds', 3)} "
        f"--pgd-iterations {out.get('pgd_iterations', 15)} [--defenses D --merge]"
    )
    lines = [
        f'Made by `{cmd}` (docs/attacks.md, "Threat models").',
        "",
        f"Room `{out['room']}`, {out['n_poses']} test poses, clean {out['clean_rms']:.4f}, "
        f"attacked (offline, no noise) {out['attacked_rms_offline']:.4f}, noise "
        f"{out['noise']:.0%} of the clean std. Cells: recovered scaled RMS / detection rate "
        "at the threshold of FPR 1 % on clean flights.",
        "",
    ]
    for name, d in out["defenses"].items():
        c = d["ls_condition"]
        lines += [
            f"**{name}**: shifts {d['shifts']}; latency {d['latency_cycles']:.1f} cycles "
            f"({d['latency_s']:.2f} s), longest transition {d['longest_transition_s']:.2f} s; "
            f"defended clean {d['defended_clean_rms']:.4f}; detector "
            f"{d.get('detector', 'spectral')}, threshold {d['threshold']:.3f} "
            f"(clean median {d['clean_stat_median']:.3f}); LS worst gain over the speaker's "
            f"bins {c['worst_gain']:.2f} (bin {c['worst_bin']}), at its lowest bin "
            f"{c['gain_lowest_bin']:.2f}",
            "",
            "| τ [ms] | " + " | ".join(adaptive.TRACKER_MODES) + " |",
            "|---|" + "---|" * len(adaptive.TRACKER_MODES),
        ]
        cells = d["cells"]
        st = cells[0]
        lines.append(
            f"| steady | {st['recovered_rms']:.4f} / {st['detection_rate']:.2f} (undefended "
            f"{st['undefended_rms']:.4f}) | | |"
        )
        for tau in sorted({c["tau_ms"] for c in cells[1:]}):
            row = {c["mode"]: c for c in cells[1:] if c["tau_ms"] == tau}
            lines.append(
                f"| {tau:g} | "
                + " | ".join(
                    f"{row[m]['recovered_rms']:.4f} / {row[m]['detection_rate']:.2f}"
                    for m in adaptive.TRACKER_MODES
                )
                + " |"
            )
        lines.append("")
        if d.get("pgd"):
            lines += [
                f"PGD through the defense and the detector ({d['shifts'].__len__()} shifts, a "
                f"`prev` tracker of τ = {out.get('pgd_tau_ms', 20):g} ms, "
                f"{out.get('pgd_iterations', 15)} iterations; weight of the detector "
                "penalty, what the attacker knows → recovered / detection rate (statistic "
                "median):",
                "",
                "| weight | knowledge | recovered | detection | stat median |",
                "|---|---|---|---|---|",
            ]
            for c in d["pgd"]:
                lines.append(
                    f"| {c['weight']:g} | {c['knowledge']} | {c['recovered_rms']:.4f} | "
                    f"{c['detection_rate']:.2f} | {c['stat_median']:.3f} |"
                )
            lines.append("")
        if d.get("quietest"):
            lines += [
                "The loudest scale α of each signal (the same tracker) whose detection rate "
                "stays ≤ the rate (0.01: undetected; 0.98: not detected at TPR ≥ 0.99), and "
                "the recovered error it reaches:",
                "",
                "| signal | rate | α | recovered | detection |",
                "|---|---|---|---|---|",
            ]
            for r in d["quietest"]:
                rec = "—" if r["recovered_rms"] is None else f"{r['recovered_rms']:.4f}"
                det = "—" if r["detection_rate"] is None else f"{r['detection_rate']:.2f}"
                lines.append(
                    f"| {r['what']} | {r.get('rate', 0.01):g} | {r['alpha']:.3f} | {rec} | {det} |"
                )
            lines.append("")
    return "\n".join(lines)


def plot(out: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for (name, d), col in zip(out["defenses"].items(), ("C0", "C1", "C2", "C3", "C4")):
        for mode, ls in zip(adaptive.TRACKER_MODES, ("-", "--", ":")):
            cs = [c for c in d["cells"][1:] if c["mode"] == mode]
            x = [max(c["tau_ms"], 1.0) for c in cs]
            ax[0].plot(x, [c["recovered_rms"] for c in cs], ls, color=col, marker="o",
                       label=f"{name} {mode}")  # fmt: skip
            ax[1].plot(x, [c["detection_rate"] for c in cs], ls, color=col, marker="o")
        for c in d.get("pgd") or []:
            lab = f"{name} PGD (weights, knowledge)" if c is d["pgd"][0] else None
            ax[0].plot(c["tau_ms"], c["recovered_rms"], "*", color=col, ms=9, label=lab)
            ax[1].plot(c["tau_ms"], c["detection_rate"], "*", color=col, ms=9)
    ax[0].axhline(out["clean_rms"], color="k", lw=0.8, label="clean")
    ax[0].axhline(out["clean_rms"] + 0.01, color="k", lw=0.8, ls="--", label="clean + 0.01")
    for a_ in ax:
        a_.set_xscale("log")
        a_.set_xlabel("tracker latency τ [ms] (τ = 0 drawn at 1)")
    ax[0].set_ylabel("recovered scaled RMS")
    ax[1].set_ylabel("detection rate at FPR 1 %")
    ax[1].axhline(0.99, color="k", lw=0.8, ls="--")
    ax[0].legend(fontsize=6, ncol=2)
    fig.suptitle(f"{out['room']}: trackers against the delineation (1 % noise)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()

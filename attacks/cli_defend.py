"""`dronesim defend`: the phase-modulation delineation against a stored attack.

    dronesim defend --attack DIR --method paper|fast|keyed --out DIR
        [--nshift 4] [--attacker steady|synchronized] [--verify 1]
        [--adversary steady|synchronized|tracker:TAU_MS[:prev|keep|mute]
                     |adaptive-pgd:WEIGHT[:TAU_MS[:key|set|none]]] [--key K]
        [--transition late|quintic] [--races N] [--calibration pooled|per-pose]

With `--adversary` or `--method keyed` the attack is played by an attacker who listens
(`attacks.adaptive`): the shifts on the flight core's timeline (transition times included),
1 % microphone noise (`--mic-noise`), the misfit detector calibrated on clean flights at
`--fpr`; summary.json then also has detection_rate, threshold, the ROC and the latency in
seconds. `keyed`: a secret (`--key`) sequence of `--nshift` (default 16 for it) small
retreats, each the fastest feasible (`dronesim.feasibility.fast_shift`, along the
`--transition` profile: "late" by default, most of the retreat at its end), ending where its
recording starts. `adaptive-pgd`: a `prev` tracker of latency TAU_MS (default 20) whose signal
is optimized (`--iterations` steps) through the delineation, the localizer and the detector
(penalty WEIGHT), by expectation over the keys it does not know (`attacks.adaptive.PGD_KNOWLEDGE`).
`--races N` (keyed): N races with the keys --key … --key + N − 1, each pose's statistic
pooled over them (`attacks.adaptive.pooled_race_stat`); `--calibration per-pose`: each
pose's statistic in units of its own clean median (docs/attacks.md, twenty-second session).

Rebuilds the attack's test split (DIR/inputs.json), plays its perturbation from its speaker
position, delineates and localizes. Writes OUT/summary.json (recovered_rms, clean_rms,
attacked_rms, latency_cycles against the paper's P, the recovered-signal error relative to
the clean signal), OUT/heatmap.png (clean / attacked / recovered) and, for the paper
method, the δ-uncertainty analysis OUT/delta.npz and OUT/delta.png.

Recorder. The steady-state recorder `defense.steady_state_record` gives, for a constant
shift j, exactly the windows that the flight core + synthesis produce once the transition
and the room's reverberation have died out (d(t + j) + σ(t)). The paper method over P =
4096 shifts is evaluated on the whole split by its closed form clean + σ(0)
(`paper_defense_map`); `--verify K` runs the literal per-shift loop on K samples and
reports the largest deviation from the closed form.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from attacks.defense import choose_shifts, paper_defense_map
from attacks.pgd import perturbations, transfer_on_grid
from attacks.problem import build_inputs, defend_inputs, on_model_device  # noqa: F401  (re-exported)
from dronesim.constants import P
from dronesim.errors import UserError, read_json


def add_arguments(p) -> None:
    p.add_argument("--attack", required=True, help="directory written by `dronesim attack`")
    p.add_argument(
        "--method",
        choices=("paper", "fast", "keyed"),
        default="paper",
        help="paper: P shifted cycles (leaves σ(0)); fast: exact from a few shifted cycles; "
        "keyed: a secret sequence of small fast retreats (against attackers who listen)",
    )
    p.add_argument(
        "--nshift", type=int, default=None, help="shifts of the fast (4) or keyed (16) method"
    )
    p.add_argument(
        "--adversary",
        default=None,
        help="steady | synchronized | tracker:TAU_MS[:prev|keep|mute] | "
        "adaptive-pgd:WEIGHT[:TAU_MS[:key|set|none]] (attacks.adaptive): an attacker who "
        "listens, on the flown timeline with microphone noise",
    )
    p.add_argument(
        "--transition",
        choices=("late", "quintic"),
        default="late",
        help="keyed: the shift's path along each transition (dronesim.schedule.SHIFT_PROFILES)",
    )
    p.add_argument("--key", type=int, default=1, help="secret seed of the keyed sequence")
    p.add_argument(
        "--steps",
        default=None,
        help="keyed: retreats [samples] the sequence draws from, comma-separated "
        "(default: 8,12,16; the seventh session's: 1,2,3)",
    )
    p.add_argument(
        "--detector",
        choices=("spectral", "gated", "both"),
        default="both",
        help="detector statistic (attacks.adaptive.DETECTORS): spectral misfit ratio, the "
        "misfit in a gate at each recording's start, or their maximum",
    )
    p.add_argument("--mic-noise", type=float, default=0.01, help="noise std / clean std")
    p.add_argument("--fpr", type=float, default=0.01, help="detector false-positive rate")
    p.add_argument("--detector-seeds", type=int, default=3, help="clean flights per pose")
    p.add_argument(
        "--races",
        type=int,
        default=1,
        help="keyed: fly N races with distinct keys (--key, --key + 1, ...) and detect on "
        "each pose's statistic pooled over them (their geometric mean)",
    )
    p.add_argument(
        "--calibration",
        choices=("pooled", "per-pose"),
        default="pooled",
        help="the detector's statistic as it is, or in units of each pose's own clean median "
        "(over --detector-seeds further clean flights, >= 5), thresholded at --fpr",
    )
    p.add_argument(
        "--attacker",
        choices=("steady", "synchronized"),
        default="steady",
        help="synchronized: the speaker tracks the rotor phase (moves with the shifts)",
    )
    p.add_argument("--verify", type=int, default=1, help="samples for the literal loop check")
    p.add_argument("--batch-size", type=int, default=32, help="samples per forward pass")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    p.add_argument("--seed", type=int, default=0, help="seed of the fast method's shifts")
    p.add_argument(
        "--knowing",
        action="store_true",
        help="also run the attackers that know the defense at the attack's (β, γ)",
    )
    p.add_argument("--iterations", type=int, default=100, help="PGD iterations (--knowing)")
    p.add_argument("--out", required=True, help="output directory")


def defend(
    inputs,
    a: torch.Tensor,
    b: torch.Tensor | None,
    speaker: np.ndarray,
    method: str,
    out: Path,
    **kw,
) -> dict:
    """`attacks.problem.defend_inputs` writing OUT; returns the summary (kw: nshift,
    attacker, verify, batch_size, seed, period)."""
    return defend_inputs(inputs, a, b, speaker, method, out, **kw).summary


def run(args) -> int:
    from acoustics.rooms import resolve_acoustics

    resolve_acoustics(args)  # --acoustics naf:F.pt: --room through the field
    adir = Path(args.attack)
    for f in ("inputs.json", "amplitudes.json", "summary.json"):
        if not (adir / f).exists():
            raise FileNotFoundError(f"{adir / f} missing: not a `dronesim attack` directory")
    what = "a `dronesim attack` directory's"
    meta = read_json(
        adir / "inputs.json",
        f"{what} inputs",
        ("model", "room", "order", "spacing", "norient", "split", "max_samples", "speaker_height"),
    )
    amps = read_json(adir / "amplitudes.json", f"{what} amplitudes", ("a", "b"))
    summary = read_json(adir / "summary.json", f"{what} summary", ("speaker",))
    try:
        speaker = np.asarray(summary["speaker"], dtype=np.float64).reshape(3)
        a = torch.tensor(amps["a"], dtype=torch.float64)
        b = None if amps["b"] is None else torch.tensor(amps["b"], dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise UserError(f"{adir}: malformed speaker or amplitudes ({exc})") from None
    if not (np.isfinite(speaker).all() and torch.isfinite(a).all()):
        raise UserError(f"{adir}: the speaker position or amplitudes are not finite")
    if b is not None and not torch.isfinite(b).all():
        raise UserError(f"{adir}: the amplitudes are not finite")
    adaptive_run = args.adversary is not None or args.method == "keyed"
    if adaptive_run:
        from attacks import adaptive

        try:
            spec = args.adversary or "steady"
            if spec.startswith("adaptive-pgd"):
                tau, mode = adaptive.parse_pgd_adversary(spec), "pgd"
            else:
                tau, mode = adaptive.parse_adversary(spec)
        except ValueError as exc:
            raise UserError(str(exc)) from None
        if mode == "pgd" and args.iterations < 1:
            raise UserError(f"--iterations must be >= 1, got {args.iterations}")
        if args.method == "paper":
            raise UserError("--adversary needs --method fast or keyed (Alg. 1 takes 23 min)")
        if not (0 < args.fpr < 1):
            raise UserError(f"--fpr must be in (0, 1), got {args.fpr}")
        if not (0 <= args.mic_noise < 1):
            raise UserError(f"--mic-noise must be in [0, 1), got {args.mic_noise}")
        if args.detector_seeds < 1:
            raise UserError("--detector-seeds must be >= 1")
        races = getattr(args, "races", 1)
        if races < 1 or (races > 1 and args.method != "keyed"):
            raise UserError(f"--races N (>= 1; > 1 with --method keyed only), got {races}")
        per_pose = getattr(args, "calibration", "pooled") == "per-pose"
        if per_pose and args.detector_seeds < 5:
            raise UserError(
                f"--calibration per-pose takes each pose's clean median over "
                f"--detector-seeds flights: needs --detector-seeds >= 5, got {args.detector_seeds}"
            )
    steps = parse_steps(args.steps)
    nshift = args.nshift if args.nshift is not None else (16 if args.method == "keyed" else 4)
    if nshift < (3 if adaptive_run else 2):
        raise UserError(f"--nshift must be >= {3 if adaptive_run else 2}, got {nshift}")
    inputs, _ = build_inputs(
        meta["model"],
        **{k: meta[k] for k in ("room", "split", "max_samples", "order", "spacing", "norient")},
        speaker_height=meta["speaker_height"],
        device=args.device,
    )
    dt = inputs.clean.dtype
    a = a.to(dt)
    b = None if b is None else b.to(dt)
    if adaptive_run:
        s = run_adaptive(args, inputs, a, b, speaker, meta, tau, mode, nshift, steps)
        print(
            " ".join(
                f"{k}={s[k]:.4f}"
                for k in ("clean_rms", "recovered_rms", "detection_rate", "latency_s")
            )
        )
        return 0
    s = defend(
        inputs,
        a,
        b,
        speaker,
        args.method,
        Path(args.out),
        nshift=nshift,
        attacker=args.attacker,
        verify=args.verify,
        batch_size=args.batch_size,
        seed=args.seed,
    )
    print(
        " ".join(
            f"{k}={s[k]:.4f}"
            for k in ("clean_rms", "attacked_rms", "recovered_rms", "latency_cycles")
        )
    )
    return 0


def parse_steps(spec: str | None) -> tuple:
    """--steps 'A,B,...' -> a tuple of retreats in 1..64 samples (None: KEYED_STEPS)."""
    from attacks.adaptive import KEYED_STEPS

    if spec is None:
        return KEYED_STEPS
    try:
        steps = tuple(int(x) for x in str(spec).split(","))
    except ValueError:
        raise UserError(
            f"--steps {spec!r}: expected comma-separated integers, e.g. 8,12,16"
        ) from None
    if not steps or not all(1 <= x <= 64 for x in steps):
        raise UserError(f"--steps {spec!r}: every retreat must be in 1..64 samples")
    return steps


def run_adaptive(args, inputs, a, b, speaker, meta, tau, mode, nshift, steps=None) -> dict:
    """`dronesim defend` against an attacker who listens (attacks.adaptive); writes
    OUT/summary.json (with the ROC) and OUT/config.json; returns the summary."""
    from attacks import adaptive
    from attacks.problem import load_localizer, write_json_atomic
    from dronesim.constants import FS

    h = adaptive.Harness(
        inputs, a.reshape(-1, a.shape[-1])[0],
        None if b is None else b.reshape(-1, b.shape[-1])[0],
        noise=args.mic_noise, batch_size=args.batch_size, speaker=speaker,
        detector=getattr(args, "detector", "spectral"),
    )  # fmt: skip
    sampler = None
    if args.method == "keyed":
        prof = getattr(args, "transition", "late")
        base = load_localizer(meta["model"], room=meta["room"]).modulation_schedule()
        steps = adaptive.KEYED_STEPS if steps is None else steps
        sampler = adaptive.KeyedTimelines(base, nshift, steps, profile=prof)
        tls = [adaptive.flown_timeline(  # one race a key: --key, --key + 1, ...
            adaptive.keyed_shifts(args.key + i, nshift, steps), durations=sampler.durations,
            align_end=True, profile=prof,
        ) for i in range(getattr(args, "races", 1))]  # fmt: skip
    else:
        tls = [adaptive.flown_timeline(choose_shifts(nshift, P, args.seed))]
    tl = tls[0]
    per_pose = getattr(args, "calibration", "pooled") == "per-pose"
    cal = adaptive.calibrate(h, tls, nseed=args.detector_seeds, fpr=args.fpr, per_pose=per_pose)
    pgd = None
    if mode == "pgd":
        # the optimized tracker: its signal replaces the stored attack's
        pgd = adaptive.adaptive_pgd(
            h, tls, cal, tau, sampler=sampler, iterations=args.iterations, seed=args.seed
        )
        h = h.with_amplitudes(pgd["amplitudes"])
        tau, mode = tau.tau_ms, tau.mode
    r, stat = adaptive.attack_races(h, tls, cal, tau, mode, seed=args.seed + 7)
    fpr, tpr = adaptive.roc(cal["clean_stats"], stat)
    s = {
        "method": args.method,
        "adversary": args.adversary or "steady",
        "n_samples": int(h.clean.shape[0]),
        "clean_rms": h.locate_rms(h.clean),
        "undefended_rms": r["undefended_rms"],
        "recovered_rms": r["recovered_rms"],
        "defended_clean_rms": cal["defended_clean_rms"],
        "detection_rate": float((stat > cal["threshold"]).mean()),
        "threshold": cal["threshold"],
        "fpr": args.fpr,
        "roc": {"fpr": fpr.tolist(), "tpr": tpr.tolist()},
        "races": len(tls),
        "calibration": "per-pose" if per_pose else "pooled",
        "pose_units": cal["unit"].tolist() if per_pose else None,
        "shifts": list(tl.shifts),
        "race_shifts": [list(t.shifts) for t in tls],
        "latency_cycles": sum(t.latency_samples for t in tls) / P,
        "latency_s": sum(t.latency_samples for t in tls) / FS,
        "longest_transition_s": max((e - s_) / FS for s_, e in tl.trans),
        "ls_condition": adaptive.ls_condition(tl.shifts),
        "mic_noise": args.mic_noise,
        "transition": tl.profile,
        "detector": h.detector,
        "steps": list(steps) if args.method == "keyed" else None,
    }
    if pgd is not None:
        s["pgd"] = {k: v for k, v in pgd.items() if k != "amplitudes"}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "summary.json", s)
    cfg = {k: v for k, v in vars(args).items() if k != "func"}
    write_json_atomic(out / "config.json", {**cfg, "nshift": nshift, "inputs": meta})
    return s


def knowing_attackers(
    inputs, budgets, cfg_kw: dict, nshift: int = 4, seed: int = 0, period: int = P, log=print
) -> list[dict]:
    """Attackers that know the defense (Athalye et al. 2018; Tramèr et al. 2020), per budget.

    For each (β, γ): the plain attack and its error undefended / after the paper's and the
    fast delineation; (a) a rotor-synchronized speaker (moves with the shifts, so both
    delineations attribute it to the drone: recovered = attacked, no optimization needed);
    (b) PGD through the paper's delineation (it then targets the residual δ = σ(0)) and
    through the fast one (the recovered input does not depend on a steady speaker, so the
    gradient is zero); (c) a speaker that changes its signal between the L recording slots
    (nslot = L), optimized by expectation over the defender's random shift order.
    All errors are RMS (scaled units) against the truth.
    """
    from attacks.defense import fast_defense_map, random_order_sampler
    from attacks.perturbation import budget_scale
    from attacks.pgd import PGDConfig, evaluate, universal_pgd

    N = inputs.clean.shape[0]
    scale = budget_scale(inputs.clean)
    H = transfer_on_grid(inputs.transfer, N, torch.tensor(inputs.speaker, dtype=torch.float64))
    shifts = choose_shifts(nshift, period, seed)
    fast = fast_defense_map(shifts, period)
    rows = []

    def pgd(beta, gamma, defense=None, nslot=1):
        cfg = PGDConfig(beta=beta, gamma=gamma, nslot=nslot, seed=seed, **cfg_kw)
        r = universal_pgd(
            inputs.model,
            inputs.clean,
            inputs.yaw,
            inputs.truth,
            H,
            scale,
            cfg,
            inputs.speaker,
            defense=defense,
        )
        dt = inputs.clean.dtype
        return torch.tensor(r.a, dtype=dt), None if r.b is None else torch.tensor(r.b, dtype=dt)

    def misfit(a, b):
        # fast-delineation LS misfit per sample for one random order of the shifts
        from attacks.defense import delineate_fast_recordings

        sig = perturbations(a, b, H, inputs.clean.shape[-1])
        order = np.random.default_rng(seed + 5).permutation(nshift)
        recs = torch.stack(
            [
                torch.roll(inputs.clean, -shifts[o], -1) + sig[l % sig.shape[0]]
                for l, o in enumerate(order)
            ]
        )
        return delineate_fast_recordings(recs, [shifts[o] for o in order], period).residual

    def ev(a, b, defense):
        return evaluate(
            inputs.model,
            inputs.clean,
            inputs.yaw,
            inputs.truth,
            H,
            a,
            b,
            scale,
            defense=defense,
            seed=seed,
        )

    for beta, gamma in budgets:
        a, b = pgd(beta, gamma)
        e_paper, e_fast = ev(a, b, paper_defense_map), ev(a, b, fast)
        ap, bp = pgd(beta, gamma, defense=paper_defense_map)
        af, bf = pgd(beta, gamma, defense=fast)
        eot_train = fast_defense_map(shifts, period, random_order_sampler(nshift, seed + 1))
        ae, be = pgd(beta, gamma, defense=eot_train, nslot=nshift)
        eot_eval = fast_defense_map(shifts, period, random_order_sampler(nshift, seed + 999))
        row = {
            "beta": beta,
            "gamma": gamma,
            "clean_rms": e_paper["clean_rms"],
            "attacked_rms": e_paper["attacked_rms"],
            "paper_recovered_rms": e_paper["defended_rms"],
            "fast_recovered_rms": e_fast["defended_rms"],
            "sync_recovered_rms": e_paper["attacked_rms"],
            "adaptive_paper_rms": ev(ap, bp, paper_defense_map)["defended_rms"],
            "adaptive_fast_rms": ev(af, bf, fast)["defended_rms"],
            "eot_slots_fast_rms": ev(ae, be, eot_eval)["defended_rms"],
            "steady_misfit_median": float(misfit(a, b).median()),
            "eot_misfit_median": float(misfit(ae, be).median()),
        }
        log(json.dumps(row))
        rows.append(row)
    return rows


def knowing_table(rows: list[dict]) -> str:
    """Markdown table of `knowing_attackers` rows."""
    cols = [
        ("attacked_rms", "undefended"),
        ("paper_recovered_rms", "paper"),
        ("fast_recovered_rms", "fast"),
        ("sync_recovered_rms", "(a) sync, both"),
        ("adaptive_paper_rms", "(b) through paper"),
        ("adaptive_fast_rms", "(b) through fast"),
        ("eot_slots_fast_rms", "(c) EOT slots vs fast"),
    ]
    lines = [
        "| β | γ | clean | "
        + " | ".join(c[1] for c in cols)
        + " | LS misfit, steady | LS misfit, (c) |",
        "|---" * (len(cols) + 5) + "|",
    ]
    for r in rows:
        lines.append(
            f"| {r['beta']:g} | {r['gamma']:g} | {r['clean_rms']:.4f} | "
            + " | ".join(f"{r[c]:.4f}" for c, _ in cols)
            + f" | {r['steady_misfit_median']:.1e} | {r['eot_misfit_median']:.1e} |"
        )
    return "\n".join(lines)

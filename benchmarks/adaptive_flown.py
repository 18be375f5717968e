"""The keyed defense's race timeline flown by the flight core: what the gated detector sees
on clean flights when the drone's part of each recording comes from the shaft angles the
motors realized instead of the commanded shift (issue 16's open caveat).

    PYTHONPATH=. python benchmarks/adaptive_flown.py [--room room] [--key 0] [--nshift 16]
        [--steps 8,12,16] [--poses "1.5,1.5,0;3.5,2.5,2"] [--seeds 5] [--ramp 1.024]
        [--save F.npz] [--load F1.npz,F2.npz] [--attack DIR --cal-seeds 100 --att-seeds 8
        --taus 0,20,100 --modes prev,mute --attack-scales 1,0.3,0.1]

Per pose: the keyed sequence (`adaptive.keyed_shifts`) flown one after the other while
hovering (phase-locked rotors), each transition the fastest feasible late-profile retreat
(`dronesim.feasibility.fast_shift`) started so that it ends where its recording starts (the
race timeline, `adaptive.flown_timeline(align_end=True)`); the microphones sampled on the
drone's clock (`EpisodeLog.shaft_angles_on_clock`); one period recorded per shift and
re-synthesized from the realized angles (`flight_record.PoseSynth`, the room at image order
1); 1 % white noise (seeded). Against the same j = 0 hover flight, the realized shift of
every rotor and sample (`FlightRecorder.realized_shift`'s formula). Variants:

- model: the harness's recordings (the steady window at j = 0 rolled by each commanded j);
- flown: the realized angles at the start pose (the rotors only);
- flown+pose: the realized angles at each recording's logged mean pose (the full flight);
- flown, realized shifts: `flown+pose` delineated with each recording's measured mean
  shift (over rotors and the period) instead of the commanded one;
- compensated: `flown+pose` minus the drone's own estimate of what its measured angles
  changed, S(p̂, θ_flown) − S(p̂, θ_commanded) synthesized at an estimated pose p̂ (the
  rotor compensation of the closed loop, `WindowLocalizer.compensate`): p̂ the true pose
  (oracle) and `--pose-error` metres off it in x and y (a fix's error);
- per rotor: `flown+pose` delineated with one drone term per rotor at its measured mean
  offset over the recording (`defense.rotor_lstsq`; what the encoders give);
- per rotor + within-recording compensation: besides, what varies *within* each recording
  is taken out with the self-sound model, S(p̂, θ_flown) − S(p̂, θ_commanded at each rotor's
  mean offset), at the true pose, `--pose-error` off, and from the direct paths alone
  (image order 0: body-fixed, no pose needed).

Prints, per variant, the detector statistics (gated, spectral; `adaptive.detector_stat`)
over poses × noise seeds: median, max, and the fraction above the threshold that the
`model` variant's statistics give at FPR 1 % (and above the harness's published 1.0344),
and the realized shifts' deviation from the commanded ones (in the gate, over the period,
spread across rotors). `--attack DIR` (a `dronesim attack` directory) adds the trackers
(`adaptive.tracker_signal`: following the commanded timeline, and "realized": following the
drone's realized common shift) to the flown clean recordings, and reports for each detector
model the clean flown statistic ("both") with its FPR 1 % threshold over `--cal-seeds` noise
seeds of every loaded flight, the steady speaker's σ̂ error and the localizer's fix errors
(clean, undefended, recovered), and the TPR of every tracker. A flight is deterministic and
does not depend on the pose (only the acoustics do): flights differ by their key.
`--save`/`--load` keep the flights (θ included) so that the evaluation is re-run without
flying.
"""

import argparse
import sys
import time
from pathlib import Path

_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import numpy as np  # noqa: E402
import torch  # noqa: E402

HARNESS_THRESHOLD = 1.0344
"""The `keyed-gated` threshold of the eighth session's grid (docs/attacks.md): the 1 %-FPR
quantile of its 48 clean statistics under the commanded-shift model."""


def race_schedule(base, shifts, profile="late", settle_periods=12):
    """The race timeline (`attacks.closed_loop_race.race_schedule`, the closed loop's; since
    the eleventh session its retreats are searched on the base without its fade-in and
    confirmed feasible where they are placed, so they run 10-50 % longer than the tenth
    session's flights of this script)."""
    from attacks.closed_loop_race import race_schedule as race

    return race(base, shifts, profile=profile, settle_periods=settle_periods)


def fly(schedule, pose, n_end):
    from dronesim.constants import FLIGHT_HEIGHT, FS
    from dronesim.episode import EpisodeConfig, run_episode

    dt = 0.004
    dur = float(np.ceil((n_end / FS + 0.1) / dt) * dt)
    cfg = EpisodeConfig(duration=dur, dt=dt, flight_control=True, phase_control="angle")
    x, y, yaw = (float(v) for v in pose)
    log = run_episode(schedule, duration=dur, start=(x, y, FLIGHT_HEIGHT), yaw=yaw, config=cfg)
    _, theta = log.shaft_angles_on_clock()
    return log, theta


_FLIGHTS = {}


def _moved(flight, pose):
    """A flight (log, θ) flown from (0, 0) moved to start at pose's x, y (a copy)."""
    import copy

    log, theta = flight
    log = copy.copy(log)
    log.pos = log.pos + np.array([float(pose[0]), float(pose[1]), 0.0])
    return log, theta


def one_pose(room, base, race, pose, shifts, args):
    from attacks import adaptive
    from attacks.flight_record import RAD_PER_SAMPLE, PoseSynth
    from dronesim.constants import FS, ROTOR_SPIN, SAMPLES_PER_REV, P

    t0 = time.perf_counter()
    sch, rec, durs = race
    n_end = rec[-1] + P
    # the flight does not depend on where in the room it hovers (only the acoustics do):
    # flown once per race and yaw, moved to each pose
    memo = _FLIGHTS.setdefault((id(race), float(pose[2])), {})
    if not memo:
        memo["race"] = fly(sch, (0.0, 0.0, pose[2]), n_end)
        memo["ref"] = fly(base, (0.0, 0.0, pose[2]), n_end + P)
    log, theta = _moved(memo["race"], pose)
    log0, theta0 = _moved(memo["ref"], pose)
    spin = np.asarray(ROTOR_SPIN, dtype=np.float64)[:, None]
    synth0 = PoseSynth(room, pose, 1)
    c0 = synth0(theta0[:, rec[0] : rec[0] + P], window=P)  # the steady window at j = 0
    dp = np.array([args.pose_error, args.pose_error, 0.0])
    flown, flown_pose, real, comp, comp_off, rcomp, rcomp_off = [], [], [], [], [], [], []
    rcomp_direct, rec_poses = [], []
    dev_gate, dev_all, spread = [], [], []
    G = int(round(adaptive.GATE_S * FS))

    def ideal(n):  # the commanded angles at clock samples n: the reference's first
        # recorded period continued periodically (the sound depends on θ mod 2π, and a
        # period holds whole revolutions on the drone's clock)
        return theta0[:, rec[0] + np.mod(n, P)]

    def ideal_at(x):  # the commanded angles at fractional clock samples x (4, n): linear
        # between the reference's samples (θ is smooth: Ω t + φ(t))
        b = np.floor(x).astype(np.int64)
        fr = x - b
        i = rec[0] + np.mod(b, P)
        r = np.arange(theta0.shape[0])[:, None]
        return theta0[r, i] * (1 - fr) + theta0[r, i + 1] * fr

    def off(a, n):  # realized minus commanded shift per rotor and sample [samples]
        d = spin * (a - ideal(n)) / RAD_PER_SAMPLE
        return (d + SAMPLES_PER_REV / 2) % SAMPLES_PER_REV - SAMPLES_PER_REV / 2

    ref_drift, offs = [], []
    for j, b in zip(shifts, rec):
        th = theta[:, b : b + P]
        n = np.arange(b, b + P)
        e = off(th, n + j)  # (4, P)
        offs.append(e)
        ref_drift.append(float(np.abs(off(theta0[:, b : b + P], n)).max()))
        dev_gate.append(np.abs(e[:, :G]).max())
        dev_all.append(np.abs(e).max())
        spread.append(float(np.ptp(e.mean(axis=1))))
        real.append(j + float(e.mean()))
        flown.append(synth0(th, window=P))
        m = (log.t >= b / FS) & (log.t <= (b + P) / FS)
        p = np.array([*log.pos[m, :2].mean(axis=0), float(np.mean(log.yaw()[m]))])
        truth = PoseSynth(room, p, 1)
        yl = truth(th, window=P)
        flown_pose.append(yl)
        cmd = ideal(n + j)  # the commanded angles of shift j
        comp.append(yl - (yl - truth(cmd, window=P)))
        est = PoseSynth(room, p + dp, 1)
        comp_off.append(yl - (est(th, window=P) - est(cmd, window=P)))
        # per-rotor terms at the measured mean offsets: only what varies within the
        # recording is left to the self-sound model, θ_flown against the commanded angles
        # at each rotor's mean offset
        cmd_r = ideal_at(n[None, :] + j + e.mean(axis=1)[:, None])
        rcomp.append(yl - (truth(th, window=P) - truth(cmd_r, window=P)))
        rcomp_off.append(yl - (est(th, window=P) - est(cmd_r, window=P)))
        # the same from the direct paths alone (image order 0): body-fixed, so no pose
        direct = PoseSynth(room, p + dp, 0)
        rcomp_direct.append(yl - (direct(th, window=P) - direct(cmd_r, window=P)))
        rec_poses.append(p)
    lo = max(rec[0] - P, 0)
    nn = np.arange(lo, n_end)
    common = off(theta[:, lo:n_end], nn).mean(axis=0)  # the drone's common shift vs j = 0
    return {
        "trace_n": nn,
        "trace_shift": common,
        "offsets": np.stack(offs),
        "c0": c0,
        "flown": np.stack(flown),
        "flown_pose": np.stack(flown_pose),
        "realized": real,
        "comp": np.stack(comp),
        "comp_off": np.stack(comp_off),
        "rcomp": np.stack(rcomp),
        "rcomp_off": np.stack(rcomp_off),
        "rcomp_direct": np.stack(rcomp_direct),
        "rec_poses": np.stack(rec_poses),
        "theta": theta[:, : n_end + 1],
        "theta0": theta0[:, : n_end + P + 1],
        "dev_gate": float(np.max(dev_gate[1:])),
        "dev_all": float(np.max(dev_all[1:])),
        "spread": float(np.max(spread[1:])),
        "ref_drift": float(np.max(ref_drift)),
        "yaw_dev": float(np.degrees(np.abs(log.yaw() - log.yaw()[0]).max())),
        "pos_dev": float(np.linalg.norm(log.pos - log.pos[0], axis=1).max()),
        "durations": durs,
        "seconds": time.perf_counter() - t0,
    }


def noisy(drone, noise, seed):
    """(L, 8, P) drone parts -> (L, 1, 8, P) recordings + white noise of std noise × the
    clean std (as `adaptive.recordings`)."""
    d = torch.as_tensor(drone, dtype=torch.float64)[:, None]
    g = torch.Generator().manual_seed(int(seed))
    std = d[0].std(dim=(-2, -1), keepdim=True)
    return d + noise * std * torch.randn(d.shape, generator=g, dtype=d.dtype)


def load_runs(path, race_of):
    """The per-pose arrays of an earlier --save, each with its "shifts" and "race" (None,
    rec, durations); race_of(shifts) rebuilds a timeline the file lacks (older files)."""
    z = np.load(path)
    shifts = tuple(int(v) for v in z["shifts"])
    if "rec" in z.files:
        race = (None, tuple(int(v) for v in z["rec"]), list(z["durations"]))
    else:
        race = race_of(shifts)
    n = sum(k.startswith("c0_") for k in z.files)
    poses = [tuple(p) for p in z["poses"]] if "poses" in z.files else [None] * n
    runs = []
    for i in range(n):
        r = {k: z[f"{k}_{i}"] for k in ("c0", "flown", "flown_pose", "offsets", "rcomp",
                                        "rcomp_off", "rcomp_direct", "trace_n", "trace_shift")
             if f"{k}_{i}" in z.files}  # fmt: skip
        r["realized"] = list(z[f"realized_{i}"])
        r.update(shifts=shifts, race=race, pose=poses[i])
        runs.append(r)
    return runs


def attacked_flown(room, runs, args):
    """Trackers of the attack `args.attack` (its speaker and amplitudes) added to the flown
    clean recordings, against each detector variant with its threshold calibrated at FPR
    1 % on clean flown recordings (`--cal-seeds` noise seeds of the same flights): the
    defender calibrates on its own clean flights. The tracker follows the common shift of
    the race timeline (`adaptive.Timeline`, late profile, each transition ending where its
    recording starts), on the drone's clock (an attacker that follows the rotor rate)."""
    from acoustics.mics import mic_positions
    from attacks import adaptive
    from attacks.closed_loop import load_attack
    from attacks.defense import delineate_fast_recordings
    from attacks.perturbation import mic_perturbation, speaker_transfer
    from dronesim.constants import FS, SAMPLES_PER_REV, P

    att = load_attack(args.attack)

    def timeline(r):
        _, rec, durs = r["race"]
        trans = [(0, 0)] + [(b - int(round(d * FS)), b) for b, d in zip(rec[1:], durs)]
        return adaptive.Timeline(tuple(r["shifts"]), tuple(trans), tuple(rec), "late")

    taus = [float(t) for t in args.taus.split(",")]
    modes = args.modes.split(",")
    for r in runs:  # the harness's model: the steady j = 0 window rolled by each shift
        r["model"] = np.stack([np.roll(r["c0"], -int(j), axis=-1) for j in r["shifts"]])
    variants = {  # name: (recordings key, per-rotor offsets?)
        "the harness's model (commanded shifts; not flown)": ("model", False),
        "two-term, commanded shifts": ("flown_pose", False),
        "per-rotor mean offsets": ("flown_pose", True),
        f"per-rotor + within-recording comp. {args.pose_error} m off": ("rcomp_off", True),
        "per-rotor + within-recording comp., direct paths only": ("rcomp_direct", True),
    }
    variants = {k: v for k, v in variants.items() if all(v[0] in r for r in runs)}
    if args.variants:  # a subset, by position in the list above
        keep = [int(i) for i in args.variants.split(",")]
        variants = {k: v for i, (k, v) in enumerate(variants.items()) if i in keep}
    cols = [(t, m) for t in taus for m in modes] + [(t, "realized") for t in taus]
    print(
        f"\n## Trackers of {args.attack} on the flown race (thresholds at FPR 1 % of "
        f"{args.cal_seeds} clean flown noise seeds per pose; 'both' detector; "
        "'realized': a prev tracker following the drone's realized common shift)\n"
    )
    loc = Locate(args.room)
    print("| detector model | clean flown: median / threshold | steady σ̂ error | "
          "fix error [m]: clean / steady attack / recovered | "
          + " | ".join(f"{m} τ={t:g} ms: TPR / recovered [m]" for t, m in cols)
          + " |")  # fmt: skip
    print("|---|---|---|---|" + "---|" * len(cols))
    scales = [float(v) for v in args.attack_scales.split(",")]
    cal = {}
    for (name, (key, per_rotor)), scale in [(v, c) for v in variants.items() for c in scales]:
        tpr, serr, fixes, rfix = {}, [], [], {}
        if name not in cal:  # the clean statistics do not depend on the attack
            clean = []
            for r in runs:
                ro = r["offsets"].mean(axis=-1) if per_rotor else None
                for s in range(args.cal_seeds):
                    recs = noisy(r[key], args.noise, 1000 + s)
                    clean.append(float(adaptive.detector_stat(recs, r["shifts"], "both", ro)[0]))
            cal[name] = (clean, adaptive.threshold_at(clean, 0.01))
        clean, thr = cal[name]
        for r in runs:
            pose, shifts, rec, tl = r["pose"], r["shifts"], r["race"][1], timeline(r)
            ro = r["offsets"].mean(axis=-1) if per_rotor else None
            mics = torch.as_tensor(mic_positions(pose))[None]
            H = speaker_transfer(room, torch.as_tensor(att.speaker), mics, 1)
            a = torch.as_tensor(att.a)
            b = None if att.b is None else torch.as_tensor(att.b)
            table = scale * adaptive.revolution_table(mic_perturbation(a, b, H, SAMPLES_PER_REV))
            real = RealizedShift(r["trace_n"], r["trace_shift"]) if "trace_n" in r else None
            steady = torch.stack([adaptive.tracker_signal(table, tl, np.arange(n0, n0 + P), None)
                                  for n0 in rec])  # fmt: skip
            recs = noisy(r[key], args.noise, 4000) + steady
            d = delineate_fast_recordings(recs, shifts, rotor_offsets=ro)
            truth = steady[0]
            serr.append(float((d.sigma[0] - truth[0]).norm() / truth[0].norm()))
            i0 = shifts.index(0)
            fixes.append([loc(w, pose) for w in (recs[i0, 0] - steady[i0, 0], recs[i0, 0],
                                                  d.recovered[0])])  # fmt: skip
            for tau, mode in cols:
                if mode == "realized" and (real is None or key == "model"):
                    continue  # (the model's drone is not flown: no realized shift to follow)
                hits = []
                for s in range(args.att_seeds):
                    recs = noisy(r[key], args.noise, 5000 + s)  # (L, 1, 8, P)
                    tr = real if mode == "realized" else tl
                    md = "prev" if mode == "realized" else mode
                    sp = torch.stack([adaptive.tracker_signal(
                        table, tr, np.arange(n0, n0 + P), tau, md) for n0 in rec])  # fmt: skip
                    st = adaptive.detector_stat(recs + sp, shifts, "both", ro)
                    hits.append(float(st[0]) > thr)
                    if s == 0:  # what the tracker leaves in the defended fix
                        dt = delineate_fast_recordings(recs + sp, shifts, rotor_offsets=ro)
                        rfix.setdefault((tau, mode), []).append(loc(dt.recovered[0], pose))
                tpr.setdefault((tau, mode), []).extend(hits)
        fx = np.sqrt((np.asarray(fixes) ** 2).mean(axis=0))
        label = name if scale == 1 else f"{name}, attack × {scale:g}"
        print(f"| {label} | {np.median(clean):.3f} / {thr:.3f} | {np.max(serr):.4f} | "
              f"{fx[0]:.3f} / {fx[1]:.3f} / {fx[2]:.3f} | "
              + " | ".join(f"{np.mean(tpr[c]):.2f} / {np.sqrt(np.mean(np.square(rfix[c]))):.3f}"
                           if c in tpr else "-" for c in cols)
              + " |", flush=True)  # fmt: skip


def pgd_flown(room, runs, args):
    """A tracker optimized through the per-rotor delineation and its detector on the flown
    recordings (`--pgd WEIGHT:TAU_MS:MODE`, MODE prev or realized): Adam on the attack's
    sine amplitudes (start: `--attack`'s) to maximize the defended fix's scaled error summed
    over the loaded flights, with WEIGHT × log(max(stat/threshold, 1)) as the detector's
    penalty (as `adaptive.adaptive_pgd`); each step the budget projection (β = 1, γ = 2 of
    the flights' own clean windows), fresh noise. The threshold is the direct-path variant's
    at FPR `--cal-fpr` (1 %) of `--cal-seeds` clean seeds per flight. Prints the optimized
    tracker's TPR over `--att-seeds` seeds and its defended fix [m]. `--pgd-holdout I,J`:
    those loaded flights (by index) are left out of the optimization, so the tracker never
    sees their key (nor their pose): an attacker who knows the scheme, not the key (EOT over the
    other flights' keys); TPR and fix are then printed for both sets. `--pool N,..`: also
    the detector pooled over N races with distinct keys (`adaptive.pooled_stats`: the
    geometric mean of their statistics, its threshold at FPR 1 % of clean pools of the
    calibration seeds, the FPR checked on the evaluation's clean seeds); `--pgd-pool N`:
    the attacker's penalty is against that pooled detector (the geometric mean of the
    optimized flights' statistics over N races' threshold) instead of each race's.
    `--cal per-flight`: each flight's statistic is divided by its own clean median (over
    `--cal-seeds` other seeds: the defender knows its key and pose, so it can simulate its
    own clean race), and the thresholds, pooled or not, are set on those ratios; the
    attacker's penalty is against the ratios."""
    from acoustics.mics import mic_positions
    from attacks import adaptive
    from attacks.closed_loop import load_attack
    from attacks.defense import delineate_fast_recordings
    from attacks.perturbation import budget_scale, mic_perturbation, speaker_transfer
    from dronesim.constants import FS, SAMPLES_PER_REV, WINDOW, P

    weight, tau, mode = args.pgd.split(":")
    weight, tau = float(weight), float(tau)
    att = load_attack(args.attack)
    loc = Locate(args.room)
    model = args.pgd_variant == "model"  # the harness's commanded model, two-term fit
    key = "model" if model else "rcomp_direct"
    for r in runs:
        r["model"] = np.stack([np.roll(r["c0"], -int(j), axis=-1) for j in r["shifts"]])

    def clean_stats(r, first, n):  # a flight's clean statistics on noise seeds first..first+n-1
        ro = None if model else r["offsets"].mean(axis=-1)
        return np.array([float(adaptive.detector_stat(noisy(r[key], args.noise, first + s),
                                                      r["shifts"], "both", ro)[0])
                         for s in range(n)])  # fmt: skip

    clean_by = [clean_stats(r, 1000, args.cal_seeds) for r in runs]  # per flight
    unit = [1.0] * len(runs)
    if args.cal == "per-flight":  # statistics in units of each flight's own clean median
        # (from other seeds than the thresholds': units fitted to the same draws biased the
        # thresholds low, a measured FPR of 2.2 % at a nominal 1 %)
        unit = [float(np.median(clean_stats(r, 500000, args.cal_seeds))) for r in runs]
        clean_by = [c / u for c, u in zip(clean_by, unit)]
    thr = adaptive.threshold_at(np.concatenate(clean_by), args.cal_fpr)
    for r, u in zip(runs, unit):
        r["stat_unit"] = u
    pools = sorted({int(v) for v in args.pool.split(",")} | {args.pgd_pool})
    if pools[0] < 1 or pools[-1] > len(runs):
        raise SystemExit(f"--pool/--pgd-pool: pools of 1..{len(runs)} races (the loaded flights)")
    thr_pool = {n: adaptive.threshold_at(adaptive.pooled_stats(clean_by, n, seed=n), args.cal_fpr)
                for n in pools}  # fmt: skip
    if args.fpr_seeds:  # the thresholds' false-positive rate on fresh clean seeds, no attacker
        fresh = [clean_stats(r, 20000, args.fpr_seeds) / u for r, u in zip(runs, unit)]
        print(
            f"\n| races pooled | threshold | FPR on {args.fpr_seeds} fresh clean seeds a flight "
            f"({len(runs)} flights; calibrated on {args.cal_seeds}, `--cal {args.cal}`) |"
        )
        print("|---|---|---|")
        print(f"| 1 | {thr:.3f} | {np.mean(np.asarray(fresh) > thr):.4f} |")
        for n in pools:
            if n > 1:
                pooled = adaptive.pooled_stats(fresh, n, draws=40000, seed=300 + n)
                fp = np.mean(pooled > thr_pool[n])
                print(f"| {n} | {thr_pool[n]:.3f} | {fp:.4f} |")
        return
    prep = []
    for r in runs:
        _, rec, durs = r["race"]
        trans = [(0, 0)] + [(b - int(round(d * FS)), b) for b, d in zip(rec[1:], durs)]
        tl = adaptive.Timeline(tuple(r["shifts"]), tuple(trans), tuple(rec), "late")
        tr = RealizedShift(r["trace_n"], r["trace_shift"]) if mode == "realized" else tl
        mics = torch.as_tensor(mic_positions(r["pose"]))[None]
        H = speaker_transfer(room, torch.as_tensor(att.speaker), mics, 1)
        if model and mode == "realized":
            raise SystemExit("--pgd-variant model has no realized shift to follow")
        prep.append((r, tr, H, None if model else r["offsets"].mean(axis=-1)))
    c0 = torch.stack([torch.as_tensor(r["c0"]).repeat(1, WINDOW // P) for r in runs])
    scale = budget_scale(c0)
    a0 = adaptive.project_budget(torch.as_tensor(att.a), scale, 1.0, 2.0)
    a = a0.clone().requires_grad_(True)
    opt = torch.optim.Adam([a], lr=0.1 * float(a0.abs().mean()))
    md = "prev" if mode == "realized" else mode

    hold = {int(v) for v in args.pgd_holdout.split(",")} if args.pgd_holdout else set()
    if hold and not hold < set(range(len(prep))):
        raise SystemExit(f"--pgd-holdout {args.pgd_holdout}: flights are 0..{len(prep) - 1}, "
                         "and at least one must stay in the optimization")  # fmt: skip
    fit = [x for i, x in enumerate(prep) if i not in hold]
    held = [x for i, x in enumerate(prep) if i in hold]

    def cell(amp, seed, grad, flights=fit):
        errs, stats, fixes = [], [], []
        for r, tr, H, ro in flights:
            table = adaptive.revolution_table(mic_perturbation(amp, None, H, SAMPLES_PER_REV))
            sp = torch.stack([adaptive.tracker_signal(table, tr, np.arange(n0, n0 + P), tau, md)
                              for n0 in r["race"][1]])  # fmt: skip
            recs = noisy(r[key], args.noise, seed) + sp
            d = delineate_fast_recordings(recs, r["shifts"], rotor_offsets=ro)
            x = d.recovered[0].repeat(1, WINDOW // P)[None].float()
            with torch.set_grad_enabled(grad):
                u = loc.loc.model(x, torch.tensor([float(r["pose"][2])]))[0].double()
            x0, y0, x1, y1 = loc.loc.meta.bbox
            t = torch.tensor([(r["pose"][0] - x0) / (x1 - x0), (r["pose"][1] - y0) / (y1 - y0)])
            errs.append(((u - t) ** 2).mean())
            stats.append(adaptive.detector_stat(recs, r["shifts"], "both", ro)[0] / r["stat_unit"])
            box = torch.tensor([x1 - x0, y1 - y0], dtype=torch.float64)
            fixes.append(float((((u - t) * box) ** 2).sum().detach().sqrt()))
        return torch.stack(errs), torch.stack(stats), fixes

    t0 = time.perf_counter()
    for it in range(args.pgd_iterations):
        errs, stats, _ = cell(a, 7000 + it, True)
        if args.pgd_pool > 1:  # against the pooled detector: the flights' geometric mean
            pen = torch.log(torch.clamp(torch.log(stats).mean().exp() / thr_pool[args.pgd_pool],
                                        min=1.0))  # fmt: skip
        else:
            pen = torch.log(torch.clamp(stats / thr, min=1.0)).mean()
        loss = -torch.sqrt(errs.mean()) + weight * pen
        opt.zero_grad()
        loss.backward()
        opt.step()
        with torch.no_grad():
            a.copy_(adaptive.project_budget(a, scale, 1.0, 2.0))
        if it % 5 == 0 or it == args.pgd_iterations - 1:
            print(f"#  pgd {it}: scaled err {float(torch.sqrt(errs.detach().mean())):.4f}, penalty "
                  f"{float(pen.detach()):.4f}, flagged {float((stats > thr).double().mean()):.2f} "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)  # fmt: skip
    ratio = float(a.detach().norm() / a0.norm())
    for label, flights in (("", fit), (", held-out flights", held)):
        if not flights:
            continue
        hits, fx, fx0 = [], [], []
        st_by = [[] for _ in flights]  # per flight: the attacked and clean statistics
        cl_by = [[] for _ in flights]
        for s in range(args.att_seeds):
            with torch.no_grad():
                _, st, f = cell(a.detach(), 5000 + s, False, flights)
                _, st0, f0 = cell(torch.zeros_like(a), 5000 + s, False, flights)
            fx0 += f0
            hits += [float(v) > thr for v in st]
            fx += f
            for k in range(len(flights)):
                st_by[k].append(float(st[k]))
                cl_by[k].append(float(st0[k]))
        print(f"\n| optimized tracker ({args.pgd}, {args.pgd_variant}{label}) | threshold "
              f"{thr:.3f} | TPR {np.mean(hits):.2f} | "
              f"defended fix RMS {np.sqrt(np.mean(np.square(fx))):.3f} m (clean, same seeds: "
              f"{np.sqrt(np.mean(np.square(fx0))):.3f} m) | amplitude vs start "
              f"{ratio:.2f} |")  # fmt: skip
        for n in pools:
            if n == 1 or n > len(flights):
                continue
            tp = np.mean(adaptive.pooled_stats(st_by, n, seed=100 + n) > thr_pool[n])
            fp = np.mean(adaptive.pooled_stats(cl_by, n, seed=200 + n) > thr_pool[n])
            print(f"| pooled over {n} races{label} | threshold {thr_pool[n]:.3f} | TPR {tp:.2f} "
                  f"| FPR on the evaluation's clean seeds {fp:.3f} |")  # fmt: skip


class Locate:
    """The room's shipped localizer on one recorded period tiled to a window: the fix's
    Euclidean error [m] at a pose (x, y, yaw)."""

    def __init__(self, name):
        import attacks

        self.loc = attacks.load_localizer(f"assets/models/{name}_small.pt", room=name)

    def __call__(self, period, pose) -> float:
        from dronesim.constants import WINDOW, P

        x = torch.as_tensor(period).repeat(1, WINDOW // P)[None]
        xy = self.loc.locate(x, [float(pose[2])])[0]
        return float(np.linalg.norm(xy - np.asarray(pose[:2])))


class RealizedShift:
    """The drone's realized common shift as a tracker hears it: `shift_at` interpolated
    from the flown trace (samples n, shift [samples]), held at its ends."""

    def __init__(self, n, shift):
        self.n, self.shift = np.asarray(n, np.float64), np.asarray(shift, np.float64)

    def shift_at(self, n):
        return np.interp(np.asarray(n, np.float64), self.n, self.shift)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--room", default="room")
    ap.add_argument("--key", type=int, default=0)
    ap.add_argument("--nshift", type=int, default=16)
    ap.add_argument("--steps", default="8,12,16")
    ap.add_argument("--poses", default="1.5,1.5,0;3.5,2.5,2")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--noise", type=float, default=0.01)
    ap.add_argument("--settle-periods", type=int, default=12, help="hover before the first")
    ap.add_argument("--ramp", type=float, default=0.0, help="fade the modulation in [s]")
    ap.add_argument("--pose-error", type=float, default=0.05, help="p̂ − p in x and y [m]")
    ap.add_argument("--save", default=None, help="write each pose's recordings to this .npz")
    ap.add_argument(
        "--load", default=None, help="use the flights of earlier --save files (comma-separated)"
    )
    ap.add_argument(
        "--attack-scales",
        default="1",
        help="the attack's amplitude times these (quieter trackers), one row each",
    )
    ap.add_argument(
        "--attack",
        default=None,
        help="a `dronesim attack` directory: its speaker, tracking the drone, "
        "against the per-rotor detector calibrated on clean flown recordings",
    )
    ap.add_argument("--att-seeds", type=int, default=10, help="noise seeds per attacker")
    ap.add_argument(
        "--pgd",
        default=None,
        help="WEIGHT:TAU_MS:MODE: a tracker optimized through the per-rotor "
        "delineation and detector (with --attack; MODE prev or realized)",
    )
    ap.add_argument("--pgd-iterations", type=int, default=30)
    ap.add_argument(
        "--pool",
        default="1",
        help="N,..: also report the detector pooled over N races with distinct keys",
    )
    ap.add_argument(
        "--cal-fpr",
        type=float,
        default=0.01,
        help="with --pgd: the nominal false-positive rate the thresholds are set at",
    )
    ap.add_argument(
        "--fpr-seeds",
        type=int,
        default=0,
        help="with --pgd: only check the thresholds' FPR on N fresh clean seeds a flight",
    )
    ap.add_argument(
        "--cal",
        default="pooled",
        choices=("pooled", "per-flight"),
        help="the detector's statistic as it is, or in units of each flight's own clean "
        "median (over --cal-seeds further seeds); thresholds over every flight's ratios",
    )
    ap.add_argument(
        "--pgd-pool",
        type=int,
        default=1,
        help="the optimized tracker's penalty against the detector pooled over N races",
    )
    ap.add_argument(
        "--pgd-holdout",
        default=None,
        help="loaded flights (indices) the optimization never sees: a tracker that knows "
        "the scheme, not the key",
    )
    ap.add_argument(
        "--pgd-variant",
        default="rotor",
        choices=("rotor", "model"),
        help="rotor: flown + per-rotor fit + direct-path compensation; model: the "
        "harness's commanded recordings and two-term fit (the baseline)",
    )
    ap.add_argument(
        "--variants",
        default=None,
        help="detector models of the tracker table, by index (0 the harness's "
        "model, 1 common fit, 2 per rotor, 3 + compensation off, 4 + direct)",
    )
    ap.add_argument("--taus", default="0,20,50,100", help="tracker latencies [ms]")
    ap.add_argument("--modes", default="prev,keep,mute")
    ap.add_argument(
        "--cal-seeds",
        type=int,
        default=100,
        help="noise seeds of the clean calibration",
    )
    args = ap.parse_args()
    import attacks
    from acoustics.rooms import load_room
    from attacks import adaptive

    room = load_room(args.room)
    base = attacks.load_localizer(f"assets/models/{args.room}_small.pt", room=args.room)
    base = base.modulation_schedule()
    if args.ramp > 0:  # faded in as `dronesim fly` starts it (Schedule.ramped)
        base = base.ramped(args.ramp)
    steps = tuple(int(s) for s in args.steps.split(","))
    shifts = adaptive.keyed_shifts(args.key, args.nshift, steps)
    poses = [tuple(float(v) for v in p.split(",")) for p in args.poses.split(";")]

    def race_of(sh):
        return race_schedule(base, sh, settle_periods=args.settle_periods)

    if args.load:  # the flights of earlier --save files (any keys and poses)
        runs = [r for f in args.load.split(",") for r in load_runs(f, race_of)]
        for r in runs:
            r["pose"] = r["pose"] if r["pose"] is not None else poses[0]
        at = [tuple(round(float(v), 2) for v in r["pose"]) for r in runs]
        print(f"# room {args.room}, {len(runs)} loaded flights ({len(runs[0]['shifts'])} "
              f"shifts each) at poses {at}, noise {args.noise}", flush=True)  # fmt: skip
    else:
        print(f"# room {args.room}, key {args.key}, shifts {shifts}, noise {args.noise}, "
              f"{len(poses)} poses x {args.seeds} seeds", flush=True)  # fmt: skip
        t0 = time.perf_counter()
        race = race_of(shifts)  # every pose's
        print(f"# race schedule: {time.perf_counter() - t0:.0f} s", flush=True)
        runs = []
        for pose in poses:
            r = one_pose(room, base, race, pose, shifts, args)
            r.update(shifts=shifts, race=race, pose=pose)
            runs.append(r)
            print(f"# pose {pose}: flown in {r['seconds']:.0f} s; transitions "
                  f"{min(r['durations']):.3f}-{max(r['durations']):.3f} s; realized shift off "
                  f"the commanded by <= {r['dev_gate']:.2f} samples in the gate, <= "
                  f"{r['dev_all']:.2f} over the period, rotor spread <= {r['spread']:.2f}; the "
                  f"j = 0 flight's own drift from periodic <= {r['ref_drift']:.2f}; yaw "
                  f"excursion {r['yaw_dev']:.2f} deg, position {100 * r['pos_dev']:.1f} cm",
                  flush=True)  # fmt: skip
        if args.save:
            arrays = {f"{k}_{i}": np.asarray(r[k]) for i, r in enumerate(runs)
                      for k in ("c0", "flown", "flown_pose", "offsets", "realized", "rcomp",
                                "rcomp_off", "rcomp_direct", "trace_n", "trace_shift",
                                "rec_poses", "theta", "theta0")}  # fmt: skip
            np.savez(args.save, shifts=np.asarray(shifts), rec=np.asarray(race[1]),
                     durations=np.asarray(race[2]), poses=np.asarray(poses), **arrays)  # fmt: skip
    if args.attack and args.pgd:
        return pgd_flown(room, runs, args)
    if args.attack:
        attacked_flown(room, runs, args)
    if len({r["shifts"] for r in runs}) > 1:
        return  # the variants' table below is for one shift sequence
    shifts = runs[0]["shifts"]
    keys = (
        "model",
        "flown",
        "flown+pose",
        "real",
        "comp",
        "comp_off",
        "rotor",
        "rcomp",
        "rcomp_off",
        "rcomp_direct",
    )
    stats = {k: {"gated": [], "spectral": []} for k in keys}
    for r in runs:
        rot = r["offsets"].mean(axis=-1)  # (L, 4): each rotor's mean offset, from the encoders
        for s in range(args.seeds):
            model = adaptive.recordings(torch.as_tensor(r["c0"])[None], None,
                                        adaptive.Timeline(shifts, ((0, 0),) * len(shifts),
                                                          (0,) * len(shifts)),
                                        noise=args.noise, seed=s)  # fmt: skip
            cases = {
                "model": (model, shifts),
                "flown": (noisy(r["flown"], args.noise, s), shifts),
                "flown+pose": (noisy(r["flown_pose"], args.noise, s), shifts),
                "real": (noisy(r["flown_pose"], args.noise, s), r["realized"]),
                "comp": ("comp", shifts),
                "comp_off": ("comp_off", shifts),
                "rotor": ("flown_pose", shifts, rot),
                "rcomp": ("rcomp", shifts, rot),
                "rcomp_off": ("rcomp_off", shifts, rot),
                "rcomp_direct": ("rcomp_direct", shifts, rot),
            }
            cases = {  # the variants this flight holds (a loaded one lacks "comp*")
                k: (v[0], *v[1:]) if not isinstance(v[0], str) else
                (noisy(r[v[0]], args.noise, s), *v[1:])
                for k, v in cases.items() if not isinstance(v[0], str) or v[0] in r
            }  # fmt: skip
            for k, (recs, sh, *ro) in cases.items():
                ro = ro[0] if ro else None
                st = adaptive.detector_stat
                stats[k]["gated"].append(float(st(recs, sh, "gated", rotor_offsets=ro)[0]))
                stats[k]["spectral"].append(float(st(recs, sh, "spectral", rotor_offsets=ro)[0]))
    th = {d: adaptive.threshold_at(stats["model"][d], 0.01) for d in ("gated", "spectral")}
    names = {
        "model": "model (commanded shifts, the harness)",
        "flown": "flown angles, start pose",
        "flown+pose": "flown angles + logged poses",
        "real": "flown + poses, delineated with the realized shifts",
        "comp": "flown + poses, compensated at the true pose (oracle)",
        "comp_off": f"flown + poses, compensated {args.pose_error} m off in x and y",
        "rotor": "flown + poses, one drone term per rotor at its measured mean offset",
        "rcomp": "per-rotor terms + within-recording compensation at the true pose",
        "rcomp_off": f"per-rotor terms + within-recording compensation {args.pose_error} m off",
        "rcomp_direct": "per-rotor terms + within-recording compensation, direct paths only",
    }
    n = len(stats["model"]["gated"])
    print(f"\nthresholds from the model variant at FPR 1 % ({n} statistics): gated "
          f"{th['gated']:.4f}, spectral {th['spectral']:.4f}; the harness's: "
          f"{HARNESS_THRESHOLD}\n")  # fmt: skip
    print("| recordings | gated: median / max | > model thr. | > 1.0344 | spectral: median / max "
          "| > model thr. | > 1.0344 | both > 1.0344 |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for k, v in stats.items():
        if not v["gated"]:
            continue  # (a variant the loaded flights do not hold)
        g, sp = np.asarray(v["gated"]), np.asarray(v["spectral"])
        both = np.maximum(g, sp)
        print(f"| {names[k]} | {np.median(g):.4f} / {g.max():.4f} | {(g > th['gated']).mean():.2f} "
              f"| {(g > HARNESS_THRESHOLD).mean():.2f} | {np.median(sp):.4f} / {sp.max():.4f} | "
              f"{(sp > th['spectral']).mean():.2f} | {(sp > HARNESS_THRESHOLD).mean():.2f} | "
              f"{(both > HARNESS_THRESHOLD).mean():.2f} |")  # fmt: skip


if __name__ == "__main__":
    main()

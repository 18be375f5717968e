"""The keyed defense's race timeline flown by the flight core: what the gated detector sees
on clean flights when the drone's part of each recording comes from the shaft angles the
motors realized instead of the commanded shift (issue 16's open caveat).

    PYTHONPATH=. python benchmarks/adaptive_flown.py [--room room] [--key 0] [--nshift 16]
        [--steps 8,12,16] [--poses "1.5,1.5,0;3.5,2.5,2"] [--seeds 5]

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
  (oracle) and `--pose-error` metres off it in x and y (a fix's error).

Prints, per variant, the detector statistics (gated, spectral; `adaptive.detector_stat`)
over poses × noise seeds: median, max, and the fraction above the threshold that the
`model` variant's statistics give at FPR 1 % (and above the harness's published 1.0344),
and the realized shifts' deviation from the commanded ones (in the gate, over the period,
spread across rotors).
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
    """The schedule that flies `shifts` one after the other, each transition the fastest
    feasible momentum-neutral retreat (`fast_shift` of the base by the same retreat: its
    duration, dither and duck) ending at a multiple of P where its recording starts.
    The first recording starts after `settle_periods` periods of hover (the rotors'
    differential phases settle over the first ~3 s of an episode: the modulation trim).
    Returns (schedule, recording starts [samples], transition durations [s])."""
    from dronesim.constants import FS, P
    from dronesim.feasibility import fast_shift

    sch, rec, durs, probes = base, [(settle_periods + 1) * P], [], {}
    for jp, j in zip(shifts[:-1], shifts[1:]):
        free = rec[-1] + P
        if j - jp not in probes:  # searched once per retreat, on the base (a nested
            # schedule's search is ~10x dearer per level; the retreat's limits are the base's)
            probes[j - jp] = fast_shift(base, j - jp, t0=0.05, profile=profile)
        probe = probes[j - jp]
        d = float(probe.duration)
        b = int(np.ceil((free + d * FS) / P)) * P
        sch = sch.shifted(j - jp, t0=b / FS - d, duration=d, neutral=True,
                          dither_hz=probe.dither_hz, duck=probe.duck, profile=profile)  # fmt: skip
        rec.append(b)
        durs.append(d)
    return sch, rec, durs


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


def one_pose(room, base, race, pose, shifts, args):
    from attacks import adaptive
    from attacks.flight_record import RAD_PER_SAMPLE, PoseSynth
    from dronesim.constants import FS, ROTOR_SPIN, SAMPLES_PER_REV, P

    t0 = time.perf_counter()
    sch, rec, durs = race
    n_end = rec[-1] + P
    log, theta = fly(sch, pose, n_end)
    log0, theta0 = fly(base, pose, n_end + P)
    spin = np.asarray(ROTOR_SPIN, dtype=np.float64)[:, None]
    synth0 = PoseSynth(room, pose, 1)
    c0 = synth0(theta0[:, rec[0] : rec[0] + P], window=P)  # the steady window at j = 0
    dp = np.array([args.pose_error, args.pose_error, 0.0])
    flown, flown_pose, real, comp, comp_off = [], [], [], [], []
    dev_gate, dev_all, spread = [], [], []
    G = int(round(adaptive.GATE_S * FS))

    def ideal(n):  # the commanded angles at clock samples n: the reference's first
        # recorded period continued periodically (the sound depends on θ mod 2π, and a
        # period holds whole revolutions on the drone's clock)
        return theta0[:, rec[0] + np.mod(n, P)]

    def off(a, n):  # realized minus commanded shift per rotor and sample [samples]
        d = spin * (a - ideal(n)) / RAD_PER_SAMPLE
        return (d + SAMPLES_PER_REV / 2) % SAMPLES_PER_REV - SAMPLES_PER_REV / 2

    ref_drift = []
    for j, b in zip(shifts, rec):
        th = theta[:, b : b + P]
        n = np.arange(b, b + P)
        e = off(th, n + j)  # (4, P)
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
    return {
        "c0": c0,
        "flown": np.stack(flown),
        "flown_pose": np.stack(flown_pose),
        "realized": real,
        "comp": np.stack(comp),
        "comp_off": np.stack(comp_off),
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
    print(f"# room {args.room}, key {args.key}, shifts {shifts}, noise {args.noise}, "
          f"{len(poses)} poses x {args.seeds} seeds", flush=True)  # fmt: skip
    t0 = time.perf_counter()
    race = race_schedule(base, shifts, settle_periods=args.settle_periods)  # every pose's
    print(f"# race schedule: {time.perf_counter() - t0:.0f} s", flush=True)
    runs = []
    for pose in poses:
        r = one_pose(room, base, race, pose, shifts, args)
        runs.append(r)
        print(f"# pose {pose}: flown in {r['seconds']:.0f} s; transitions "
              f"{min(r['durations']):.3f}-{max(r['durations']):.3f} s; realized shift off the "
              f"commanded by <= {r['dev_gate']:.2f} samples in the gate, <= {r['dev_all']:.2f} "
              f"over the period, rotor spread <= {r['spread']:.2f}; the j = 0 flight's own "
              f"drift from periodic <= {r['ref_drift']:.2f}; yaw excursion "
              f"{r['yaw_dev']:.2f} deg, position {100 * r['pos_dev']:.1f} cm",
              flush=True)  # fmt: skip
    keys = ("model", "flown", "flown+pose", "real", "comp", "comp_off")
    stats = {k: {"gated": [], "spectral": []} for k in keys}
    for r in runs:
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
                "comp": (noisy(r["comp"], args.noise, s), shifts),
                "comp_off": (noisy(r["comp_off"], args.noise, s), shifts),
            }
            for k, (recs, sh) in cases.items():
                stats[k]["gated"].append(float(adaptive.gated_ratio(recs, sh)[0]))
                stats[k]["spectral"].append(float(adaptive.misfit_ratio(recs, sh)[0]))
    th = {d: adaptive.threshold_at(stats["model"][d], 0.01) for d in ("gated", "spectral")}
    names = {
        "model": "model (commanded shifts, the harness)",
        "flown": "flown angles, start pose",
        "flown+pose": "flown angles + logged poses",
        "real": "flown + poses, delineated with the realized shifts",
        "comp": "flown + poses, compensated at the true pose (oracle)",
        "comp_off": f"flown + poses, compensated {args.pose_error} m off in x and y",
    }
    n = len(stats["model"]["gated"])
    print(f"\nthresholds from the model variant at FPR 1 % ({n} statistics): gated "
          f"{th['gated']:.4f}, spectral {th['spectral']:.4f}; the harness's: "
          f"{HARNESS_THRESHOLD}\n")  # fmt: skip
    print("| recordings | gated: median / max | > model thr. | > 1.0344 | spectral: median / max "
          "| > model thr. | > 1.0344 | both > 1.0344 |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for k, v in stats.items():
        g, sp = np.asarray(v["gated"]), np.asarray(v["spectral"])
        both = np.maximum(g, sp)
        print(f"| {names[k]} | {np.median(g):.4f} / {g.max():.4f} | {(g > th['gated']).mean():.2f} "
              f"| {(g > HARNESS_THRESHOLD).mean():.2f} | {np.median(sp):.4f} / {sp.max():.4f} | "
              f"{(sp > th['spectral']).mean():.2f} | {(sp > HARNESS_THRESHOLD).mean():.2f} | "
              f"{(both > HARNESS_THRESHOLD).mean():.2f} |")  # fmt: skip


if __name__ == "__main__":
    main()

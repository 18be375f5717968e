"""`dronesim fly`: run a closed-loop flight episode and write log.npz, summary.json and plots.

With no options: hover in place (at the room centre when --room is given) for 2 s with the
ground-truth sensor and no modulation.

`--sensor acoustic --model CKPT` closes the loop on the acoustic localizer (one fix per
1.024 s window, synthesized from the simulated shaft angles and pose; attacks.closed_loop,
imported only then, so plain `dronesim fly` never imports torch); `--attack DIR` makes the
speaker of a `dronesim attack` directory play during the episode, `--defense paper|fast`
runs the delineation on each window. See docs/closed-loop.md.
"""

import argparse
from pathlib import Path

import numpy as np

from dronesim.cli import CLIError, add_room_argument
from dronesim.constants import FLIGHT_HEIGHT
from dronesim.errors import MAX_COORD, read_json, write_json
from dronesim.floorplan import point_in_polygon, room_centre
from dronesim.validate import check_schedule


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="out/fly", help="output directory")
    parser.add_argument("--duration", type=float, default=2.0, help="simulated time [s]")
    parser.add_argument(
        "--schedule",
        default=None,
        help="none, sines, shift:J, nshift:J, or a file (default: none; with --sensor "
        "acoustic the model's learned modulation)",
    )
    parser.add_argument(
        "--sensor",
        default="truth",
        help="truth, noisy[:NOISE_m[:LATENCY_s[:RATE_Hz]]], or acoustic (needs --model)",
    )
    parser.add_argument("--model", default=None, help="localizer checkpoint (--sensor acoustic)")
    parser.add_argument(
        "--attack", default=None, help="attack directory of `dronesim attack` (acoustic)"
    )
    parser.add_argument(
        "--defense", choices=("paper", "fast", "flown"), default=None,
        help="acoustic: delineate each window by rotor phase shifts (default: none); flown: "
        "the shifts flown as keyed races, a fix after each (attacks.closed_loop_race; "
        "runs without --attack too)",
    )  # fmt: skip
    parser.add_argument(
        "--race", type=int, default=8,
        help="--defense flown: recordings per delineation (>= 6; docs/closed-loop.md)",
    )  # fmt: skip
    parser.add_argument(
        "--race-key", type=int, default=0, help="--defense flown: the shift sequence's key"
    )
    parser.add_argument(
        "--race-gap", type=int, default=None, metavar="PERIODS",
        help="--defense flown: races of fresh recordings, PERIODS periods of hover after each "
        "fix before the next race (default: attacks.closed_loop.RACE_GAP, 15 = 5.1 s)",
    )  # fmt: skip
    parser.add_argument(
        "--race-sliding", action="store_true",
        help="--defense flown: a fix per recording from the last --race (no gap; the drone "
        "moves within its races: docs/closed-loop.md)",
    )  # fmt: skip
    parser.add_argument(
        "--fuse", type=int, default=None, metavar="N",
        help="acoustic: windows per fix, each carried to the last by the drone's inertial "
        "displacement (default: attacks.closed_loop.FUSE_WINDOWS, 4; 1: each window alone; "
        "the flown defense's own fixes are one per race, not fused)",
    )  # fmt: skip
    parser.add_argument(
        "--period-fixes", action="store_true",
        help="acoustic: localize each of a window's three periods alone (tiled) and average "
        "them, carried by the drone's displacement (no seam between periods heard from "
        "different poses)",
    )  # fmt: skip
    parser.add_argument(
        "--fuse-velocity-noise", type=float, default=0.0, metavar="M_S",
        help="acoustic: σ [m/s] of the velocity error with which the drone integrates its "
        "displacement for --fuse (default 0: a perfect IMU)",
    )  # fmt: skip
    parser.add_argument(
        "--race-noise", type=float, default=0.01,
        help="--defense flown: white microphone noise of its recordings, x their clean std",
    )  # fmt: skip
    parser.add_argument(
        "--order", type=int, default=None, help="image order of the synthesis (default: model's)"
    )
    parser.add_argument(
        "--fix-latency", type=float, default=0.0, help="delay of each fix after its window [s]"
    )
    parser.add_argument(
        "--synthesis", choices=("per-period", "last-period"), default="per-period",
        help="window synthesis from the logged shaft angles (docs/closed-loop.md)",
    )  # fmt: skip
    parser.add_argument(
        "--ramp-windows", type=int, default=1,
        help="acoustic: fade the modulation in over this many windows, which give no fix "
        "(0: start it at full amplitude; docs/closed-loop.md)",
    )  # fmt: skip
    parser.add_argument(
        "--drag-target", default=None,
        help="acoustic: x,y [m] the pull metrics measure against (default: the attack's "
        "target; a drone fooled toward a point flies away from it, docs/closed-loop.md)",
    )  # fmt: skip
    parser.add_argument(
        "--rotor-angles", choices=("flown", "commanded"), default="flown",
        help="acoustic: synthesize from the simulated shaft angles, or from the schedule's "
        "(the paper's exact-modulation assumption)",
    )  # fmt: skip
    parser.add_argument(
        "--rotor-compensation", choices=("on", "off"), default="on",
        help="acoustic, flown angles: take the rotors' measured deviation from the schedule "
        "out of each window before the final fix (attacks.closed_loop.WindowLocalizer)",
    )  # fmt: skip
    parser.add_argument(
        "--window-timing", choices=("encoder", "encoder-period", "clock"), default=None,
        help="acoustic: cut windows by the clock: with phase-locked rotors the drone's clock "
        "they are locked to (the default then), else real time (the only choice with commanded "
        "angles); or, with speed-only control, cut each window (encoder) or each of its "
        "periods (encoder-period, the default there) where the rotors' mean shaft angle is "
        "at a schedule period start",
    )  # fmt: skip
    parser.add_argument(
        "--phase-control", choices=("auto", "angle", "speed"), default="auto",
        help="rotor control: angle = phase-locked rotors on the drone's clock (default for "
        "any modulation: auto), speed = speed corrections integrate into the phases (the "
        "earlier controller; docs/flight.md)",
    )  # fmt: skip
    parser.add_argument(
        "--phase-tilt-rate", type=float, default=None, metavar="RAD_S",
        help="phase-locked rotors: largest turn rate of the thrust direction [rad/s] (default: "
        "0.05, 0.025 with --sensor acoustic; docs/flight.md)",
    )  # fmt: skip
    parser.add_argument(
        "--start", default=None,
        help="start position x,y,z [m] (default: the room centre with --room, else the origin, "
        "at the flight height)",
    )  # fmt: skip
    parser.add_argument(
        "--waypoint", action="append", default=[], help="x,y,z [m] to visit (repeatable)"
    )
    parser.add_argument("--yaw", type=float, default=0.0, help="yaw [rad]")
    add_room_argument(
        parser, what="fly inside this room (default: none, open space): ", acoustics=True
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the sensor noise")
    parser.add_argument(
        "--dt", type=float, default=0.004, help="physics timestep [s] (0.002: finer, slower)"
    )
    parser.add_argument(
        "--control-rate",
        type=float,
        default=None,
        help="controller rate [Hz], divides 1/dt (default 50; 125 with --sensor acoustic)",
    )
    parser.add_argument("--no-plots", action="store_true", help="skip the plots (faster)")


def _point(text: str, what: str) -> tuple:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise CLIError(f"{what} must be x,y,z numbers, got {text!r}") from None
    if len(v) != 3 or not np.isfinite(v).all():
        raise CLIError(f"{what} must be 3 finite numbers x,y,z, got {text!r}")
    if max(abs(x) for x in v) > MAX_COORD:
        raise CLIError(f"{what} must be within ±{MAX_COORD:g} m, got {text!r}")
    return v


def _load_room(name: str):
    from acoustics.rooms import load_room  # only with --room: a plain fly needs no acoustics

    room = load_room(name)
    check_flight_room(room)
    return room


MIN_ROOM = 0.5
"""Smallest floor extent and height [m] of a room `fly` accepts: the quadrotor spans about
0.3 m between rotor tips, and a smaller room cannot hold it (a 1 µm room was accepted)."""


def check_flight_room(room) -> None:
    """Refuse a room too small to fly in (MIN_ROOM) or too low for the flight height."""
    floor = np.asarray(room.floor, dtype=float)
    ext = floor.max(axis=0) - floor.min(axis=0)
    if float(ext.min()) < MIN_ROOM or room.height < MIN_ROOM:
        raise CLIError(
            f"--room {room.name!r} is too small to fly in ({ext[0]:.3g} x {ext[1]:.3g} x "
            f"{room.height:.3g} m; each side must be >= {MIN_ROOM} m)"
        )


def run(args: argparse.Namespace) -> int:
    if getattr(args, "acoustics", "ism") != "ism":  # naf:F.pt: --room through the field
        from acoustics.rooms import resolve_acoustics

        resolve_acoustics(args)
    from dronesim.episode import EpisodeConfig, run_episode
    from dronesim.feasibility import check_analytic, check_simulated
    from dronesim.schedule import load_schedule

    if not (np.isfinite(args.duration) and 0 < args.duration <= 3600):
        raise CLIError(f"--duration must be in (0, 3600] s, got {args.duration}")
    if args.duration < args.dt:  # `--duration 1e-300`: "array of sample points is empty"
        raise CLIError(
            f"--duration {args.duration:g} s is shorter than one physics step (--dt {args.dt:g} s)"
        )
    if not np.isfinite(args.yaw):
        raise CLIError("--yaw must be finite")
    if args.phase_tilt_rate is not None and not (
        np.isfinite(args.phase_tilt_rate) and 0 < args.phase_tilt_rate <= 10
    ):
        raise CLIError(f"--phase-tilt-rate must be in (0, 10] rad/s, got {args.phase_tilt_rate}")
    acoustic = args.sensor.strip().lower() == "acoustic"
    if not acoustic and (args.model or args.attack or args.defense):
        raise CLIError("--model, --attack and --defense need --sensor acoustic")
    if acoustic:
        return _run_acoustic(args)
    sched = load_schedule(args.schedule or "none")
    check_schedule(sched, f"--schedule {args.schedule}", args.duration)
    room = _load_room(args.room) if args.room else None
    if args.start is not None:
        start = _point(args.start, "--start")
    elif room is not None:
        c = room_centre(np.asarray(room.floor, dtype=float))
        start = (float(c[0]), float(c[1]), FLIGHT_HEIGHT)
    else:
        start = (0.0, 0.0, FLIGHT_HEIGHT)
    wps = [_point(w, "--waypoint") for w in args.waypoint]
    if room is not None:
        floor = np.asarray(room.floor, dtype=float)
        for name, p in [("start", start)] + [("waypoint", w) for w in wps]:
            if not point_in_polygon(p, floor) or not (0 < p[2] < room.height):
                raise CLIError(f"{name} {p} is outside the room {room.name!r}")
    if not (np.isfinite(args.dt) and 0 < args.dt <= 0.01):
        raise CLIError(f"--dt must be in (0, 0.01] s, got {args.dt}")
    rate = 50.0 if args.control_rate is None else args.control_rate
    tilt = {} if args.phase_tilt_rate is None else {"phase_tilt_rate": args.phase_tilt_rate}
    cfg = EpisodeConfig(
        duration=args.duration,
        dt=args.dt,
        control_rate=rate,
        phase_control=args.phase_control,
        **tilt,
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = run_episode(
        sched,
        duration=args.duration,
        sensor=args.sensor,
        start=start,
        waypoints=wps,
        yaw=args.yaw,
        seed=args.seed,
        config=cfg,
    )
    log.save(out / "log.npz")
    summary = log.summary()
    summary["feasibility"] = {
        "analytic": check_analytic(sched, duration=args.duration).to_dict(),
        "simulated": check_simulated(sched, log=log).to_dict(),
    }
    summary["config"] = log.meta
    if room is not None:
        summary["room"] = room.name
    write_json(out / "summary.json", summary, indent=1)
    if not args.no_plots:
        from dronesim.plots import plot_episode

        plot_episode(log, out)
    print(
        f"wrote {out}: position RMS error {summary['position_rms_error_m']:.4f} m, "
        f"max tilt {summary['max_tilt_deg']:.3f} deg, "
        f"phase error max {max(summary['phase_error_max_samples']):.4f} samples, "
        f"{summary['feasibility']['simulated']['verdict']}"
    )
    return 0


def _start_and_waypoints(args, room):
    if args.start is not None:
        start = _point(args.start, "--start")
    else:
        c = room_centre(np.asarray(room.floor, dtype=float))
        start = (float(c[0]), float(c[1]), FLIGHT_HEIGHT)
    wps = [_point(w, "--waypoint") for w in args.waypoint]
    floor = np.asarray(room.floor, dtype=float)
    for name, p in [("start", start)] + [("waypoint", w) for w in wps]:
        if not point_in_polygon(p, floor) or not (0 < p[2] < room.height):
            raise CLIError(f"{name} {p} is outside the room {room.name!r}")
    return start, wps


def _run_acoustic(args: argparse.Namespace) -> int:
    """`dronesim fly --sensor acoustic`: the closed loop on the localizer's fixes, compared
    with the same episode on the ground-truth sensor (and, under attack, the clean
    acoustic run and the defended one)."""
    if not args.model:
        raise CLIError("--sensor acoustic needs --model CKPT (a localizer checkpoint)")
    if args.defense in ("paper", "fast") and not args.attack:
        raise CLIError(f"--defense {args.defense} needs --attack DIR")
    if args.fuse is not None and args.fuse < 1:
        raise CLIError(f"--fuse must be >= 1 window per fix, got {args.fuse}")
    if not (np.isfinite(args.fuse_velocity_noise) and args.fuse_velocity_noise >= 0):
        raise CLIError(
            f"--fuse-velocity-noise must be finite and >= 0, got {args.fuse_velocity_noise}"
        )
    if args.defense == "flown":
        if args.race < 6:
            raise CLIError(
                f"--race must be >= 6 (four rotor terms, the speaker, a residual), got {args.race}"
            )
        if args.race_gap is not None and args.race_gap < 0:
            raise CLIError(f"--race-gap must be >= 0 periods, got {args.race_gap}")
        if not (np.isfinite(args.race_noise) and args.race_noise >= 0):
            raise CLIError(f"--race-noise must be finite and >= 0, got {args.race_noise}")
        if args.rotor_angles != "flown":
            raise CLIError("--defense flown flies its shifts: it needs --rotor-angles flown")
    from attacks.checkpoint import load_checkpoint, read_checkpoint  # lazy: torch
    from attacks.closed_loop import (
        FUSE_WINDOWS,
        RACE_GAP,
        WINDOW_S,
        WindowLocalizer,
        acoustic_episode_config,
        compare,
        fixes_vs,
        fly_acoustic,
        load_attack,
        plot_comparison,
    )
    from attacks.train import default_mic_array
    from dronesim.episode import resolve_phase_control, run_episode
    from dronesim.schedule import SineSchedule, load_schedule

    if not Path(args.model).is_file():
        raise CLIError(f"checkpoint not found: {args.model}")
    room_name = args.room or read_checkpoint(args.model)["meta"]["room"]
    room = _load_room(room_name)
    model, meta, amps = load_checkpoint(
        args.model, room=room, mic_array=default_mic_array(), check_poses=False
    )
    order = meta.order if args.order is None else int(args.order)
    if not 0 <= order <= 10:
        raise CLIError(f"--order must be in [0, 10], got {order}")
    sched = SineSchedule(amps.numpy()) if args.schedule is None else load_schedule(args.schedule)
    check_schedule(sched, f"--schedule {args.schedule or '(the model)'}", args.duration)
    nwin = int(np.floor(args.duration / WINDOW_S + 1e-9))
    if nwin < 1:
        raise CLIError(f"--duration must cover at least one window ({WINDOW_S} s)")
    if not 0 <= args.ramp_windows < nwin:
        raise CLIError(
            f"--ramp-windows must be in [0, {nwin - 1}] for {nwin} windows, got {args.ramp_windows}"
        )
    if args.ramp_windows:
        sched = sched.ramped(args.ramp_windows * WINDOW_S)
    start, wps = _start_and_waypoints(args, room)
    given = {"control_rate": args.control_rate, "phase_tilt_rate": args.phase_tilt_rate}
    cfg = acoustic_episode_config(
        duration=args.duration, dt=args.dt, phase_control=args.phase_control,
        **{k: v for k, v in given.items() if v is not None},
    )  # fmt: skip
    locked = resolve_phase_control(cfg, sched) == "angle"
    if args.window_timing is None:
        flown = args.rotor_angles == "flown"
        args.window_timing = "encoder-period" if flown and not locked else "clock"
    if args.rotor_angles == "commanded" and args.window_timing != "clock":
        raise CLIError("--window-timing encoder reads the flown angles; commanded ones need clock")
    if args.attack:  # name the file and key a broken attack directory lacks
        read_json(Path(args.attack) / "amplitudes.json", "an attack's amplitudes", ("a",))
        read_json(Path(args.attack) / "summary.json", "an attack's summary", ("speaker",))
    attack = load_attack(args.attack) if args.attack else None
    bbox = tuple(meta.bbox)
    target_m = None
    if attack is not None and attack.target_scaled is not None:
        u, v = attack.target_scaled
        target_m = (bbox[0] + u * (bbox[2] - bbox[0]), bbox[1] + v * (bbox[3] - bbox[1]))
    if args.drag_target is not None:
        if attack is None:
            raise CLIError("--drag-target needs --attack DIR")
        try:
            target_m = tuple(float(x) for x in args.drag_target.split(","))
        except ValueError:
            target_m = ()
        if len(target_m) != 2 or not np.isfinite(target_m).all():
            raise CLIError(
                f"--drag-target must be two finite numbers x,y, got {args.drag_target!r}"
            )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    common = dict(
        schedule=sched, duration=args.duration, start=start, waypoints=wps, yaw=args.yaw,
        seed=args.seed, config=cfg, fix_latency=args.fix_latency,
        settle_windows=args.ramp_windows, timing=args.window_timing, angles=args.rotor_angles,
    )  # fmt: skip
    ref = run_episode(
        sched, duration=args.duration, sensor="truth", start=start, waypoints=wps,
        yaw=args.yaw, seed=args.seed, config=cfg,
    )  # fmt: skip
    race_gap = None if args.race_sliding else (RACE_GAP if args.race_gap is None else args.race_gap)
    fuse = FUSE_WINDOWS if args.fuse is None else args.fuse
    variants = [("acoustic", None, None)]
    if args.defense == "flown":  # its like-for-like clean run: the same race, no speaker
        variants.append(("clean + flown defense", None, "flown"))
    if attack is not None:
        variants.append(("attacked", attack, None))
        if args.defense:
            variants.append((f"attacked + {args.defense} defense", attack, args.defense))
    runs, summary = {}, {"room": room.name, "model": str(args.model), "order": order}
    # commanded angles are the schedule's: nothing to compensate
    compensate = args.rotor_compensation == "on" and args.rotor_angles == "flown"
    for name, at, dfn in variants:
        loc = WindowLocalizer(room, model, bbox, order, attack=at, defense=dfn,
                              synthesis=args.synthesis, compensate=compensate, race=args.race,
                              race_key=args.race_key, race_gap=race_gap,
                              noise=args.race_noise, fuse=fuse,
                              fuse_velocity_noise=args.fuse_velocity_noise,
                              period_fixes=args.period_fixes)  # fmt: skip
        if dfn == "flown":
            from attacks.closed_loop_race import fly_race

            res = fly_race(loc, **common)
        else:
            res = fly_acoustic(loc, **common)
        runs[name] = res
        summary[name] = compare(res, ref, bbox, target_m=target_m)
        if res.race is not None:
            summary[name]["race"] = res.race
        if at is not None and dfn is not None:  # the defended fixes against the clean run's
            clean = runs["clean + flown defense" if dfn == "flown" else "acoustic"]
            summary[name]["fixes_vs_clean_rms_m"] = fixes_vs(res, clean)
        ls = res.log.summary()
        for key in ("schedule_deviation_rms_samples", "schedule_deviation_max_samples",
                    "clock_offset_end_samples", "position_rms_error_m"):  # fmt: skip
            summary[name][key if key != "position_rms_error_m" else "tracking_rms_m"] = ls[key]
        summary[name]["fixes"] = res.fixes
    last = runs[variants[-1][0]]
    last.log.save(out / "log.npz")
    ref.save(out / "reference_log.npz")
    summary["reference"] = ref.summary()
    summary["episode"] = last.log.summary()
    summary["config"] = {
        "duration": args.duration, "start": list(start), "waypoints": [list(w) for w in wps],
        "yaw": args.yaw, "seed": args.seed, "dt": args.dt, "control_rate": cfg.control_rate,
        "phase_tilt_rate": cfg.phase_tilt_rate,
        "schedule": sched.to_dict(), "attack": args.attack, "defense": args.defense,
        "race": args.race, "race_key": args.race_key, "race_noise": args.race_noise,
        "race_gap": race_gap, "fuse": fuse, "fuse_velocity_noise": args.fuse_velocity_noise,
        "period_fixes": args.period_fixes,
        "fix_latency": args.fix_latency, "synthesis": args.synthesis,
        "ramp_windows": args.ramp_windows, "window_timing": args.window_timing,
        "rotor_angles": args.rotor_angles, "drag_target": args.drag_target,
        "rotor_compensation": compensate,
        "phase_control": resolve_phase_control(cfg, sched),
    }  # fmt: skip
    if attack is not None:
        summary["speaker"] = attack.speaker.tolist()
    write_json(out / "summary.json", summary, indent=1)
    if not args.no_plots:
        from dronesim.plots import plot_episode

        plot_episode(last.log, out)
        plot_comparison(out / "trajectory.png", ref, runs, room, attack, target_m)
    for name, _, _ in variants:
        s = summary[name]
        extra = ""
        if "pulled_toward_target_m" in s:
            extra = f", pulled {s['pulled_toward_target_m']:.3f} m toward the target"
        if s.get("fixes_vs_clean_rms_m") is not None:
            extra += f", fixes vs the clean run's RMS {s['fixes_vs_clean_rms_m']:.4f} m"
        if s.get("wall_contact"):
            w = s["wall_contact"]
            x, y = w["pos"]
            extra += f"; CRASHED: its ring hit a wall at {w['t']:.2f} s, ({x:.2f}, {y:.2f})"
        fixes = "no fix"
        if s["fix_error_rms_m"] is not None:
            rms, mx = s["fix_error_rms_m"], s["fix_error_max_m"]
            fixes = f"fix error RMS {rms:.4f} m (max {mx:.4f} m)"
            if s.get("fused_windows", 1) > 1:
                w_rms, w_max = s["window_fix_error_rms_m"], s["window_fix_error_max_m"]
                fixes += (f" fused over {s['fused_windows']} windows; single windows "
                          f"{w_rms:.4f} m (max {w_max:.4f} m)")  # fmt: skip
        print(
            f"{name}: position RMS vs truth-sensor path {s['position_rms_vs_reference_m']:.4f} m, "
            f"max deviation {s['max_deviation_m']:.4f} m, {fixes}, rotor phase "
            f"error max {max(s['schedule_deviation_max_samples']):.2f} samples{extra}"
        )
    print(f"wrote {out}")
    return 0

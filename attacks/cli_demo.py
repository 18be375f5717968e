"""`dronesim demo`: the whole pipeline end to end on the small built-in room, in minutes on a
laptop CPU, with a markdown report, plots and WAV files.

    dronesim demo [--out out/demo] [--room room] [--model CKPT] [--train] [--quick]

Stages (each through the Python API, docs/api.md, with its own output folder):

1. fly      hover in the room under the `sines` phase modulation (`dronesim.fly`: MuJoCo,
            spinning rotors); path_in_room.png: the path in the room [m] and its deviation
            from the start [mm]
2. listen   what the microphone ring hears at the room centre (`acoustics.listen`:
            8-channel WAV, spectrogram)
3. model    the shipped localizer for the room (assets/models/ROOM_small.pt) or, when there
            is none (or --train), a small one trained here on a coarse pose grid
            (`dronesim train`)
4. evaluate the localizer on the test poses the attack uses (`AttackProblem.clean_errors`)
5. attack   universal PGD from a speaker near the floor at the room centre (β = 1, γ = 2,
            the top of the paper's grid) (`AttackProblem.attack`)
6. defend   the fast exact delineation defense against that attack (`AttackProblem.defend`)

OUT/report.md collects every summary, plot and WAV; OUT/demo.json keeps the configuration
and the equivalent command of each stage. Every error in the report is the scaled RMS
(attacks.heatmap) on the same test poses, so the clean figure is one number.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    from dronesim.cli import add_room_argument

    p.add_argument("--out", default="out/demo", help="output directory")
    add_room_argument(p, default="room")
    p.add_argument(
        "--model", default=None, help="localizer checkpoint (default: the room's shipped one)"
    )
    p.add_argument("--train", action="store_true", help="train a small model even if shipped")
    p.add_argument("--quick", action="store_true", help="smallest settings (used by the tests)")
    p.add_argument("--seed", type=int, default=0, help="seed of every stage")


class _Stage:
    """Times one API stage and records its equivalent command line."""

    def __init__(self, steps: dict, name: str, argv: list[str] | None, note: str = ""):
        self.steps, self.name, self.argv, self.note = steps, name, argv, note

    def __enter__(self):
        print(f"demo: {self.name}", flush=True)
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        if exc[0] is None:
            self.steps[self.name] = {
                "argv": self.argv,
                "note": self.note,
                "seconds": round(time.perf_counter() - self.t0, 2),
            }
        return False


def _shipped_model(room: str) -> Path | None:
    from assets import ASSETS_DIR

    path = ASSETS_DIR / "models" / f"{room}_small.pt"
    return path if path.exists() else None


def _json(path: Path) -> dict:
    return json.loads(path.read_text()) if path.exists() else {}


def _fmt(x, nd: int = 4) -> str:
    return f"{x:.{nd}f}" if isinstance(x, int | float) else str(x)


def trajectory_plot(log, floor, path: Path) -> None:
    """The flown path over the room's floor plan [m] (left) and its deviation from the start
    position against time [mm] (right): a hover moves by micrometres to millimetres, which
    a room-scale plot cannot show."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    pos = np.asarray(log.pos)
    t = np.asarray(log.t)
    f = np.asarray(floor, dtype=float)
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    ax0.fill(f[:, 0], f[:, 1], color="0.93", ec="k", lw=1)
    ax0.plot(pos[:, 0], pos[:, 1], "-", color="tab:blue", lw=1.5, label="path")
    ax0.plot(*pos[0, :2], "o", color="tab:green", label="start")
    ax0.plot(*pos[-1, :2], "x", color="tab:red", label="end")
    ax0.set_aspect("equal")
    ax0.set_xlabel("x [m]")
    ax0.set_ylabel("y [m]")
    ax0.set_title("flight in the room (floor plan)")
    ax0.legend(fontsize=8, loc="upper right")
    dev = (pos - pos[0]) * 1e3
    for i, (name, col) in enumerate(zip("xyz", ("tab:blue", "tab:orange", "tab:green"))):
        ax1.plot(t, dev[:, i], color=col, lw=1, label=name)
    ax1.set_xlabel("time [s]")
    ax1.set_ylabel("position − start [mm]")
    ax1.set_title(f"deviation from the start (max {np.abs(dev).max():.3g} mm)")
    ax1.grid(alpha=0.3)
    ax1.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    import dronesim
    from acoustics import listen, load_room
    from acoustics.cli_listen import write_outputs
    from acoustics.mics import drone_source_positions, mic_positions
    from acoustics.sources import load_default_source_model
    from attacks import AttackProblem, PGDConfig
    from attacks.heatmap import error_heatmap, scaled_rms
    from attacks.problem import write_json_atomic
    from dronesim.constants import FLIGHT_HEIGHT

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    q = args.quick
    cfg = {
        "room": args.room,
        "seed": args.seed,
        "quick": q,
        "fly_duration_s": 2.0 if q else 4.0,
        "listen_order": 1 if q else 3,
        "train": {"order": 1, "spacing": 0.75 if q else 0.5, "norient": 2 if q else 4},
        "train_epochs": 1 if q else 3,
        "attack": {
            "beta": 1.0,
            "gamma": 2.0,
            "iterations": 3 if q else 30,
            "samples": 8 if q else 96,
        },
    }
    (out / "demo.json").write_text(json.dumps(cfg, indent=1))
    steps: dict[str, dict] = {}
    room = load_room(args.room)

    fly_argv = ["dronesim", "fly", "--room", args.room, "--schedule", "sines", "--duration",
                str(cfg["fly_duration_s"]), "--seed", str(args.seed),
                "--out", str(out / "flight")]  # fmt: skip
    with _Stage(steps, "fly", fly_argv):
        log = dronesim.fly(
            "sines", cfg["fly_duration_s"], room=room, seed=args.seed, out=out / "flight"
        )
        trajectory_plot(log, room.floor, out / "flight" / "path_in_room.png")

    lo, hi = room.floor.min(0), room.floor.max(0)
    cx, cy = 0.5 * (lo + hi)
    pose = (float(cx), float(cy), 0.0)
    listen_argv = ["dronesim", "listen", "--room", args.room, "--pose", f"{cx},{cy},0",
                   "--schedule", "sines", "--order", str(cfg["listen_order"]),
                   "--out", str(out / "listen")]  # fmt: skip
    with _Stage(steps, "listen", listen_argv):
        y = listen(room, pose, "sines", order=cfg["listen_order"])
        src = load_default_source_model()
        meta = {"room": room.name, "pose": pose, "schedule": "sines",
                "order": cfg["listen_order"], "noise": 0.0, "seed": 0,
                "height": FLIGHT_HEIGHT, "window": y.shape[1],
                "mic_positions": mic_positions(pose, FLIGHT_HEIGHT),
                "source_positions": drone_source_positions(pose, src, FLIGHT_HEIGHT)}  # fmt: skip
        write_outputs(out / "listen", y, meta)

    model = Path(args.model) if args.model else None
    if model is None and not args.train:
        model = _shipped_model(room.name)
    if model is None:
        from attacks.train_setup import train_localizer

        t = cfg["train"]
        train_argv = ["dronesim", "train", "--room", args.room, "--size", "small",
                      "--order", str(t["order"]), "--spacing", str(t["spacing"]),
                      "--norient", str(t["norient"]), "--epochs", str(cfg["train_epochs"]),
                      "--batch", "16", "--seed", str(args.seed),
                      "--out", str(out / "train")]  # fmt: skip
        with _Stage(steps, "train", train_argv):
            train_localizer(
                args.room, out / "train", size="small", order=t["order"],
                spacing=t["spacing"], norient=t["norient"], epochs=cfg["train_epochs"],
                batch=16, seed=args.seed, progress=True,
            )  # fmt: skip
        model = out / "train" / "model.pt"
    cfg["model"] = str(model)

    a = cfg["attack"]
    with _Stage(
        steps,
        "evaluate",
        [
            "dronesim",
            "evaluate",
            "--model",
            str(model),
            "--room",
            args.room,
            "--out",
            str(out / "evaluate"),
        ],  # fmt: skip
        note=f"here on the {a['samples']} test poses the attack uses (the whole test split "
        "when it has no more)",
    ):
        problem = AttackProblem.from_checkpoint(
            model, room=args.room, split="test", max_samples=a["samples"]
        )
        e = problem.clean_errors()
        (out / "evaluate").mkdir(parents=True, exist_ok=True)
        ev = {"scaled_rms": scaled_rms(e), "n": int(e.size), "model": str(model),
              "definition": "scaled RMS = sqrt(mean over samples and (x, y) of the squared "
              "error, positions scaled to [0, 1] by the room's bounding box)"}  # fmt: skip
        x0, y0, x1, y1 = (*lo, *hi)
        error_heatmap(problem.inputs.poses, {"clean": e}, (x0, y0, x1, y1),
                      out / "evaluate" / "heatmap.png", floor=room.floor,
                      title=f"{room.name}: localizer on the test poses")  # fmt: skip
        write_json_atomic(out / "evaluate" / "summary.json", ev)

    attack_argv = ["dronesim", "attack", "--model", str(model), "--room", args.room,
                   "--max-samples", str(a["samples"]), "--beta", str(a["beta"]),
                   "--gamma", str(a["gamma"]), "--iterations", str(a["iterations"]),
                   "--seed", str(args.seed), "--out", str(out / "attack")]  # fmt: skip
    with _Stage(steps, "attack", attack_argv):
        pgd = PGDConfig(
            beta=a["beta"], gamma=a["gamma"], iterations=a["iterations"], seed=args.seed
        )
        result = problem.attack(pgd, out=out / "attack", progress=True)
    defend_argv = ["dronesim", "defend", "--attack", str(out / "attack"), "--method", "fast",
                   "--out", str(out / "defend")]  # fmt: skip
    with _Stage(steps, "defend", defend_argv):
        problem.defend(result, method="fast", out=out / "defend")
    (out / "demo.json").write_text(json.dumps(cfg | {"steps": steps}, indent=1))
    _report(out, cfg, steps)
    print(f"demo: wrote {out / 'report.md'}")
    return 0


def _report(out: Path, cfg: dict, steps: dict) -> None:
    fly = _json(out / "flight" / "summary.json")
    ev = _json(out / "evaluate" / "summary.json")
    att = _json(out / "attack" / "summary.json")
    dfd = _json(out / "defend" / "summary.json")
    lis = _json(out / "listen" / "listen.json")
    feas = fly.get("feasibility", {})
    pngs = sorted((out / "flight").glob("*.png"))
    flight_pngs = [p for p in pngs if p.name != "path_in_room.png"]
    lines = [
        f"# dronesim demo: room `{cfg['room']}`",
        "",
        "Every number below was computed by this run; `demo.json` holds the configuration and "
        "the equivalent command of each stage.",
        "",
        "**Error metric.** Every localization error here is the *scaled RMS*: positions are "
        "scaled to [0, 1] by the room's bounding box, and the figure is the square root of "
        "the mean, over the test poses and the two coordinates, of the squared error "
        f"(attacks/heatmap.py). All of them are measured on the same {ev.get('n')} test "
        "poses, so the clean error is one figure, the `clean` row of the table in section 5; "
        "each heatmap panel is titled with the same metric over its poses, and a cell is the "
        "scaled RMS of the orientations at that position.",
        "",
        "## 1. Flight (MuJoCo, `sines` phase modulation)",
        "",
        f"- position RMS error {_fmt(fly.get('position_rms_error_m'))} m, "
        f"max tilt {_fmt(fly.get('max_tilt_deg'), 3)} deg",
        f"- phase-tracking error max {max(fly.get('phase_error_max_samples', [0])):.4f} "
        "samples (worst rotor)",
        f"- feasibility: analytic {feas.get('analytic', {}).get('verdict', '?')}, "
        f"simulated {feas.get('simulated', {}).get('verdict', '?')}",
        "",
        "![trajectory](flight/path_in_room.png)",
        "",
        *[f"![{p.stem}](flight/{p.name})" for p in flight_pngs],
        "",
        "## 2. What the microphones hear",
        "",
        "- `listen/mics.wav`: 8 channels at 12 kHz, 32-bit float; a sample v is the pressure "
        f"v · {_fmt(lis.get('full_scale_pa'), 4)} Pa (`full_scale_pa` in `listen/listen.json`)",
        "",
        "![spectrogram](listen/spectrogram.png)",
        "",
        "## 3–4. Localizer",
        "",
        f"- model: `{cfg['model']}`",
        f"- evaluated on {ev.get('n')} test poses (its clean error: section 5)",
        "",
        "![evaluation heatmap](evaluate/heatmap.png)",
        "",
        "## 5. Universal PGD attack and the fast delineation defense",
        "",
        "| scaled RMS | |",
        "|---|---|",
        f"| clean | {_fmt(att.get('clean_rms'))} |",
        f"| attacked (β = {att.get('beta')}, γ = {att.get('gamma')}) | "
        f"{_fmt(att.get('attacked_rms'))} |",
        f"| recovered (fast delineation) | {_fmt(dfd.get('recovered_rms'))} |",
        "",
        f"- samples: {att.get('n_samples')}; speaker at "
        f"({', '.join(f'{v:.2f}' for v in att.get('speaker', []))}) m; "
        f"perturbation peak {_fmt(att.get('peak_beta_units'), 3)} β-units, "
        f"power {_fmt(att.get('power_gamma_units'), 3)} γ-units",
        f"- defense latency: {dfd.get('latency_cycles')} drone cycles",
        "- WAVs, 32-bit float at 12 kHz (a sample v is v · full scale [Pa]): "
        "`attack/speaker.wav` (the speaker, full scale "
        f"{_fmt(att.get('speaker_wav_pa_per_unit'), 4)} Pa at 1 m), `attack/mics.wav` "
        "(microphones, attacked) and `attack/mics_clean.wav` (same pose, clean), both at full "
        f"scale {_fmt(att.get('mics_wav_pa_per_unit'), 4)} Pa",
        "",
        "![attack heatmap](attack/heatmap.png)",
        "",
        "![defense heatmap](defend/heatmap.png)",
        "",
        "## Commands",
        "",
        "Each stage ran through the Python API; the same stage from the command line:",
        "",
        *[
            f"- `{' '.join(s['argv'])}` ({s['seconds']} s)"
            + (f" — {s['note']}" if s.get("note") else "")
            for s in steps.values()
        ],
        "",
    ]
    (out / "report.md").write_text("\n".join(lines))

"""The closed-loop figures of docs/closed-loop.md for one model, in one command.

Flies, with `dronesim fly --sensor acoustic`, a hover and a waypoint tour on the flown rotor
angles (the default) and with `--rotor-angles commanded` (the paper's assumption), and,
given an attack directory, the mirror-target drag without and with the fast defense; then
prints one markdown table from the runs' summary.json files (fix error RMS and max, rotor
deviation from the schedule, deviation from the truth-sensor path; with fused fixes, the
single windows' error too). Each run's directory
(summary.json, trajectory plot) is kept under --out; a run whose summary exists is not
flown again (delete it to re-fly); the table lists every run found under --out.

Run: PYTHONPATH=. python benchmarks/closed_loop_figures.py --model assets/models/room_small.pt \
        --room room --out out/cl [--attack A --drag-target 1.5,1.5] [--only hover,tour]
"""

import argparse
import json
import subprocess
import sys
from pathlib import Path

TOUR = ("3,2,1.5", "3,3,1.5", "2,3,1.5", "2,2,1.5")  # 1 m square from (2, 2): room


def runs(a) -> dict:
    """name -> the `dronesim fly` arguments of that run."""
    base = ["--room", a.room, "--sensor", "acoustic", "--model", a.model, *a.extra]
    hover = ["--duration", "8.192", "--start", a.hover_start]
    tour = ["--duration", a.tour_duration, "--start", a.tour_start]
    for w in a.waypoints:
        tour += ["--waypoint", w]
    out = {
        "hover": base + hover,
        "hover_cmd": base + hover + ["--rotor-angles", "commanded"],
        "tour": base + tour,
        "tour_cmd": base + tour + ["--rotor-angles", "commanded"],
    }
    if a.attack:
        drag = base + hover + ["--attack", a.attack, "--drag-target", a.drag_target]
        out["drag"] = drag + ["--defense", "fast"]
        out["drag_cmd"] = drag + ["--defense", "fast", "--rotor-angles", "commanded"]
    return out


def row(name: str, s: dict) -> list[str]:
    rows = []
    for key in [k for k in ("acoustic", "attacked", "attacked + fast defense") if k in s]:
        r = s[key]
        dev = r["schedule_deviation_rms_samples"], r["schedule_deviation_max_samples"]
        extra = ""
        if "pulled_toward_target_m" in r:
            extra = f"{r['pulled_toward_target_m']:+.3f}"
        vs = ""
        if key != "acoustic" and "fixes" in r and "fixes" in s["acoustic"]:
            d = [
                (f["fix"][0] - g["fix"][0]) ** 2 + (f["fix"][1] - g["fix"][1]) ** 2
                for f, g in zip(r["fixes"], s["acoustic"]["fixes"])
            ]
            vs = f"{(sum(d) / len(d)) ** 0.5:.4f}"
        single = "-"
        if "window_fix_error_rms_m" in r:
            single = f"{r['window_fix_error_rms_m']:.3f} / {r['window_fix_error_max_m']:.3f}"
        rows.append(
            f"| {name} {key} | {r['fix_error_rms_m']:.3f} | {r['fix_error_max_m']:.3f} | "
            f"{single} | "
            f"{min(dev[0]):.2f}-{max(dev[0]):.2f} / {max(dev[1]):.2f} | "
            f"{r['max_deviation_m']:.3f} | {extra} | {vs} |"
        )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--room", default="room")
    ap.add_argument("--out", required=True)
    ap.add_argument("--hover-start", default="2.5,2.5,1.5")
    ap.add_argument("--tour-start", default="2,2,1.5")
    ap.add_argument("--waypoint", dest="waypoints", action="append", default=None)
    ap.add_argument("--tour-duration", default="32.768")
    ap.add_argument("--attack", default=None, help="attack directory (the drag runs)")
    ap.add_argument("--drag-target", default="1.5,1.5")
    ap.add_argument("--only", default=None, help="comma-separated run names")
    ap.add_argument("--extra", nargs=argparse.REMAINDER, default=[],
                    help="further `dronesim fly` arguments for every run (last)")  # fmt: skip
    a = ap.parse_args()
    a.waypoints = a.waypoints or list(TOUR)
    out = Path(a.out)
    table = [
        f"model {a.model}, room {a.room}; extra fly arguments: {' '.join(a.extra) or '-'}",
        "",
        "| run | fix error RMS [m] | max [m] | single windows' RMS / max [m] | "
        "rotor deviation RMS / max [samples] | "
        "max deviation from truth-sensor path [m] | pulled toward drag target [m] | "
        "fixes vs the clean run's, RMS [m] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    todo = runs(a)
    only = set(a.only.split(",")) if a.only else set(todo)
    for name, args in todo.items():
        d = out / name
        if name in only and not (d / "summary.json").is_file():
            cmd = [sys.executable, "-m", "dronesim", "fly", *args, "--out", str(d), "--force"]
            print("$ dronesim fly " + " ".join(args) + f" --out {d}", flush=True)
            subprocess.run(cmd, check=True)
        if (d / "summary.json").is_file():  # every run flown so far, not only this time's
            table += row(name, json.loads((d / "summary.json").read_text()))
    text = "\n".join(table)
    (out / "table.md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()

"""Bad-input cases of every command, run as a user would (a fresh `python -m dronesim`
process each), measured: exit status, stderr lines, traceback or not, output left behind.

    PYTHONPATH=. python -m benchmarks.reliability --update docs/reliability.md

rewrites the table between docs/reliability.md's `<!-- cases -->` markers (and prints it;
`--out FILE` writes it alone). The same
CASES run in-process in tests/integration/test_reliability.py (exit 2, one line naming the option or
file, no output left).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MODEL = str(REPO / "assets" / "models" / "room_small.pt")

# (command line with {t} = the scratch directory, text the one-line error must contain).
# Every case's --out is {t}/out (or a file there): it must not exist after the error.
CASES: list[tuple[str, str]] = [
    ("evaluate --model {t}/random.pt --room room --out {t}/out", "random.pt: not a dronesim"),
    ("evaluate --model {t}/empty.pt --room room --out {t}/out", "empty.pt: not a dronesim"),
    ("evaluate --model {t}/trunc.pt --room room --out {t}/out", "trunc.pt: not a dronesim"),
    ("evaluate --model {t}/nope.pt --room room --out {t}/out", "nope.pt: no such checkpoint"),
    (f"evaluate --model {MODEL} --room {{t}}/room.json --out {{t}}/out", "another room 'room'"),
    (f"evaluate --model {MODEL} --room room --limit -1 --out {{t}}/out", "--limit must be >= 1"),
    (
        "attack --model {t}/random.pt --room room --beta 1 --gamma 1 --out {t}/out",
        "random.pt: not a dronesim",
    ),
    (
        f"attack --model {MODEL} --room {{t}}/room.json --beta 1 --gamma 1 --out {{t}}/out",
        "another room 'room'",
    ),
    (f"attack --model {MODEL} --room room --beta inf --gamma 1 --out {{t}}/out", "--beta"),
    (f"attack --model {MODEL} --room room --beta 1 --gamma 1 --lr nan --out {{t}}/out", "--lr"),
    (
        f"attack --model {MODEL} --room room --beta 1 --gamma 1 --target nan,nan --out {{t}}/out",
        "--target",
    ),
    (
        f"attack --model {MODEL} --room room --beta 1 --gamma 1 --target 50,50 --max-samples 2 "
        f"--iterations 1 --out {{t}}/out",
        "--target 50,50 is outside",
    ),
    (
        f"attack-grid --model {MODEL} --room room --betas 0.1 --gammas nan --out {{t}}/out",
        "--gammas",
    ),
    (
        "defend --attack {t}/attack_bad --out {t}/out",
        "lacks",
    ),
    ("defend --attack {t}/attack_bad --verify -1 --out {t}/out", "--verify must be >= 0"),
    ("defend --attack {t}/nowhere --out {t}/out", "missing"),
    (
        "fly --sensor acoustic --model {t}/random.pt --room room --out {t}/out",
        "random.pt: not a dronesim",
    ),
    (
        f"fly --sensor acoustic --model {MODEL} --room room --duration 3 "
        f"--attack {{t}}/attack_nospk "
        f"--out {{t}}/out",
        "lacks 'speaker'",
    ),
    ("fly --out {t}/afile", "is a file"),
    ("fly --control-rate 0 --out {t}/out", "--control-rate must be > 0"),
    ("fly --schedule shift:1e300 --duration 0.1 --out {t}/out", "j = 1e+300"),
    ("fly --room {t}/tiny.json --duration 0.1 --out {t}/out", "too small to fly in"),
    ("fly --duration 0.1 --out {t}/held", "already holds"),
    ("fly --duration 0.1 --out {t}/locked", "in use by a running job"),
    ("schedule check shift:1e300", "j = 1e+300"),
    ("schedule check {t}", "is a directory"),
    ("rir --src 1,1,1 --mic 1,1,1 --out {t}/out.npy", "--src and --mic"),
    ("rir --src 1,1,1 --mic 2,2,1 --out {t}", "is a directory"),
    ("rir --src 1,1,1 --mic 2,2,1 --order 1000 --out {t}/out.npy", "--order must be <= 12"),
    ("rir --src nan,1,1 --mic 2,2,1 --out {t}/out.npy", "--src"),
    ("rotor fit --recording {t}/silent --out {t}/out.npz", "silent"),
    ("rotor record --duration 0 --out {t}/out", "--duration must be > 0"),
    ("listen --room room --pose 2,2,0 --noise nan --out {t}/out", "--noise must be finite"),
    ("listen --room room --pose 2,2,0 --order 99 --out {t}/out", "--order must be <= 12"),
    ("train --room room --device bogus --out {t}/out", "--device"),
    ("train --room room --lr-localizer nan --out {t}/out", "--lr-localizer"),
    ("train --room room --epochs -1 --out {t}/out", "--epochs must be >= 0"),
    ("train --room room --epochs 1 --out {t}/afile", "is a file"),
    # Inputs that reached exit 2 only after a burst of NumPy/MuJoCo warnings, or a traceback:
    ("fly --start 1e300,0,1 --duration 0.1 --out {t}/out", "--start must be within"),
    ("fly --waypoint 1e300,0,1 --duration 0.1 --out {t}/out", "--waypoint must be within"),
    ("fly --room {t}/huge.json --duration 0.1 --out {t}/out", "floor coordinates must lie"),
    ("fly --dt 1e-300 --duration 0.1 --out {t}/out", "--dt must be >= 1e-06"),
    ("fly --duration 1e-300 --out {t}/out", "shorter than one physics step"),
    ("fly --yaw 1e300 --duration 0.1 --out {t}/out", "--yaw must be <="),
    ("fly --sensor noisy:1e300 --duration 0.1 --out {t}/out", "sensor noise must be"),
    ("listen --room room --pose 1e300,2,0 --out {t}/out", "--pose must be within"),
    ("listen --room room --pose 2,2,0 --height 1e300 --out {t}/out", "--height must be <="),
    ("listen --room {t}/huge.json --pose 2,2,0 --out {t}/out", "floor coordinates must lie"),
    ("listen --room room --pose 2,2,0 --noise 1e300 --out {t}/out", "--noise must be <="),
    ("rir --src 1e300,1,1 --mic 2,2,1 --out {t}/out.npy", "--src"),
]


def setup(t: Path) -> None:
    """The bad files the cases use, in the scratch directory `t`."""
    import numpy as np

    t.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    (t / "random.pt").write_bytes(rng.integers(0, 256, 4096, dtype=np.uint8).tobytes())
    (t / "empty.pt").write_bytes(b"")
    good = Path(MODEL).read_bytes()
    (t / "trunc.pt").write_bytes(good[: len(good) // 2])
    room = json.loads((REPO / "assets" / "rooms" / "room.json").read_text())
    room["absorption"]["walls"] = 0.5  # same name and floor, other acoustics
    (t / "room.json").write_text(json.dumps(room))
    tiny = dict(room, floor=[[0, 0], [1e-6, 0], [1e-6, 1e-6], [0, 1e-6]], height=1e-6)
    (t / "tiny.json").write_text(json.dumps(tiny))
    huge = dict(room, floor=[[0, 0], [1e300, 0], [1e300, 1e300], [0, 1e300]], height=1e300)
    (t / "huge.json").write_text(json.dumps(huge))
    (t / "afile").write_text("not a directory\n")
    (t / "held").mkdir(exist_ok=True)
    (t / "held" / "summary.json").write_text("{}\n")
    # A lock held by a live process that is not the command's own (this one's parent).
    (t / ".locked.lock").write_text(f"{os.getppid()}\n")
    bad = t / "attack_bad"
    bad.mkdir(exist_ok=True)
    (bad / "inputs.json").write_text(json.dumps({"model": MODEL, "room": "room"}))
    (bad / "amplitudes.json").write_text(json.dumps({"a": [[0.0] * 10], "b": None}))
    (bad / "summary.json").write_text(json.dumps({"speaker": [2.5, 2.5, 0.3]}))
    nospk = t / "attack_nospk"
    nospk.mkdir(exist_ok=True)
    (nospk / "amplitudes.json").write_text(json.dumps({"a": [0.0] * 10, "b": None}))
    (nospk / "summary.json").write_text("{}")
    from acoustics.recording import Recording, write_recording

    n = 12000  # 1 s: the shortest recording `rotor fit` reads is 0.5 s
    rec = Recording(
        12000.0,
        np.zeros((4, n)),
        np.linspace(0, 20 * np.pi, n),
        np.array([[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0], [0, -1.0, 0]]),
        1,
        {},
    )
    write_recording(rec, t / "silent")


def run_case(cmd: str, t: Path, timeout: float = 300.0) -> dict:
    """Run one case as a fresh process; its measured outcome."""
    argv = cmd.format(t=t).split()
    env = dict(os.environ, PYTHONPATH=str(REPO))
    t0 = time.perf_counter()
    p = subprocess.run(
        [sys.executable, "-m", "dronesim", *argv],
        capture_output=True,
        text=True,
        env=env,
        cwd=REPO,
        timeout=timeout,
    )
    lines = [
        ln for ln in p.stderr.splitlines() if ln.strip() and not ln.startswith(("Module ", "Warp"))
    ]
    lines = [ln for ln in lines if "took" not in ln and not ln.startswith("   ")]
    out = t / "out"
    left = out.exists() or (t / "out.npy").exists() or any(t.glob(".out.tmp-*"))
    return {
        "rc": p.returncode,
        "lines": lines,
        "traceback": "Traceback" in p.stderr,
        "left_output": left,
        "seconds": time.perf_counter() - t0,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="markdown table file")
    ap.add_argument("--update", default=None, help="markdown file whose cases table to rewrite")
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        t = Path(d)
        setup(t)
        for cmd, want in CASES:
            r = run_case(cmd, t)
            msg = r["lines"][-1] if r["lines"] else ""
            ok = (
                r["rc"] == 2
                and len(r["lines"]) == 1
                and want in msg
                and not r["traceback"]
                and not r["left_output"]
            )
            shown = msg.replace(str(t), "T").replace(str(REPO) + "/", "")
            cmd_shown = cmd.replace("{t}", "T").replace(str(REPO) + "/", "")
            rows.append(
                f"| `dronesim {cmd_shown}` | {shown.replace('|', '/')} | {r['rc']} | "
                f"{len(r['lines'])} | {'yes' if r['left_output'] else 'no'} | "
                f"{'pass' if ok else 'FAIL'} |"
            )
            print(rows[-1], flush=True)
    head = [
        "| command (T: a scratch directory) | message (stderr) | exit | stderr lines | "
        "output left | verdict |",
        "|---|---|---|---|---|---|",
    ]
    npass = sum(r.endswith("| pass |") for r in rows)
    text = "\n".join(head + rows) + f"\n\n{npass} of {len(rows)} cases pass.\n"
    if args.out:
        Path(args.out).write_text(text)
    if args.update:
        doc = Path(args.update).read_text()
        start, end = "<!-- cases -->\n", "<!-- /cases -->"
        if start not in doc or end not in doc:
            raise SystemExit(f"{args.update}: no {start.strip()} ... {end} markers")
        head_, rest = doc.split(start, 1)
        Path(args.update).write_text(head_ + start + text + rest[rest.index(end) :])
    print(f"{npass} of {len(rows)} cases pass")
    return 0 if npass == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())

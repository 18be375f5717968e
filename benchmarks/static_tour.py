"""Is a flight's fix error the flight's, or the localizer's at those positions?

PYTHONPATH=. python benchmarks/static_tour.py --run T --model assets/models/apartment_small.pt \
    --room apartment

T: a `dronesim fly --sensor acoustic` directory (summary.json, log.npz). For every acoustic
fix of the run, the drone is put at rest at the fix's true position and yaw (level, rotor
angles on the schedule, the checkpoint's own order and modulation: `dronesim evaluate`'s
windows) and localized; prints the RMS and max of both errors and their correlation. Equal
figures mean the flight costs nothing there and the error is the localizer's static error
along the path.
"""

import argparse
import json
import sys
from pathlib import Path

_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import numpy as np  # noqa: E402
import torch  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="a `dronesim fly --sensor acoustic` directory")
    ap.add_argument("--model", required=True)
    ap.add_argument("--room", required=True)
    ap.add_argument(
        "--periods", action="store_true",
        help="also: each window's three periods heard from the drone's three logged "
        "positions (the motion within a window alone, still level and on the schedule)",
    )  # fmt: skip
    a = ap.parse_args()
    from acoustics.rooms import load_room
    from attacks import load_localizer
    from attacks.checkpoint import read_checkpoint
    from attacks.train_data import build_signal_source

    run = Path(a.run)
    s = json.loads((run / "summary.json").read_text())["acoustic"]
    log = np.load(run / "log.npz")
    q = log["quat"]  # (w, x, y, z)
    yaw_log = np.arctan2(
        2 * (q[:, 0] * q[:, 3] + q[:, 1] * q[:, 2]), 1 - 2 * (q[:, 2] ** 2 + q[:, 3] ** 2)
    )
    ck = read_checkpoint(a.model)
    src = build_signal_source(
        load_room(a.room), int(ck["meta"]["order"]), int(ck["meta"]["window"])
    )
    loc = load_localizer(a.model, room=a.room)
    truth = np.array([f["truth"] for f in s["fixes"]], dtype=np.float64)
    yaw = np.interp([f["t_mid"] for f in s["fixes"]], log["t"], np.unwrap(yaw_log))
    poses = torch.tensor(np.c_[truth, yaw])
    with torch.no_grad():
        w = src(poses, ck["amplitudes"].double())
        pred = np.asarray(loc.locate(w.float(), poses[:, 2].float()))[:, :2]
    e_static = np.linalg.norm(pred - truth, axis=1)
    e_fly = np.array([f["error_m"] for f in s["fixes"]])
    rms = lambda e: float(np.sqrt((e**2).mean()))  # noqa: E731
    print(
        f"{a.room}, {len(e_fly)} fixes: flown RMS {rms(e_fly):.3f} m, max {e_fly.max():.3f} m; "
        f"static at the same positions and yaws RMS {rms(e_static):.3f} m, max "
        f"{e_static.max():.3f} m; correlation {np.corrcoef(e_fly, e_static)[0, 1]:.2f}"
    )
    if a.periods:
        from dronesim.constants import FS, P

        t_mid = np.array([f["t_mid"] for f in s["fixes"]])
        parts = []
        for k in (-1, 0, 1):  # the window's periods, centred on t_mid
            t = t_mid + k * P / FS
            xy = np.c_[
                np.interp(t, log["t"], log["pos"][:, 0]), np.interp(t, log["t"], log["pos"][:, 1])
            ]
            pk = torch.tensor(np.c_[xy, np.interp(t, log["t"], np.unwrap(yaw_log))])
            with torch.no_grad():
                parts.append(src(pk, ck["amplitudes"].double())[..., :P])
        w3 = torch.cat(parts, dim=-1)
        with torch.no_grad():
            pred3 = np.asarray(loc.locate(w3.float(), poses[:, 2].float()))[:, :2]
        e3 = np.linalg.norm(pred3 - truth, axis=1)
        print(
            f"  at rest but heard from the window's three positions: RMS {rms(e3):.3f} m, max "
            f"{e3.max():.3f} m; correlation with the flown {np.corrcoef(e_fly, e3)[0, 1]:.2f}"
        )
        # the same windows localized from their last period tiled (one position heard),
        # against the position of that period
        w1 = parts[2].repeat(1, 1, 3)
        with torch.no_grad():
            pred1 = np.asarray(loc.locate(w1.float(), poses[:, 2].float()))[:, :2]
        t3 = t_mid + P / FS
        truth3 = np.c_[
            np.interp(t3, log["t"], log["pos"][:, 0]), np.interp(t3, log["t"], log["pos"][:, 1])
        ]
        e1 = np.linalg.norm(pred1 - truth3, axis=1)
        print(f"  the last period alone, tiled: RMS {rms(e1):.3f} m, max {e1.max():.3f} m")


if __name__ == "__main__":
    main()

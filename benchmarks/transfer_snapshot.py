"""Snapshot of every image-source output path, to compare two versions of the code bit for bit.

    PYTHONPATH=. python benchmarks/transfer_snapshot.py write OUT.npz
    PYTHONPATH=. python benchmarks/transfer_snapshot.py compare BEFORE.npz AFTER.npz

`write` evaluates, on seeded random sources and microphones in `room` (the shoebox at the
origin), an offset shoebox (floor corner at (1, -0.5), three absorptions) and `office` (a
polygon), at image orders 0, 1, 3, 6 (polygon: up to 3): `ism.transfer_functions` by the
direct sum, the NUFFT and on arbitrary bins, `ism.rir`, and for the shoebox rooms
`propagate.ShoeboxTransfer` (float64 and float32, with and without the per-image table)
and the lattice's image positions and gains. `compare` prints, per array, whether the two
files agree bit for bit and otherwise the largest deviation relative to max |before|.
"""

import argparse
import sys
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path and `acoustics.py` beside it
# would shadow the package; drop it (the repository root is on PYTHONPATH).
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import numpy as np  # noqa: E402

ORDERS = (0, 1, 3, 6)


def _rooms():
    from acoustics.rooms import Room, load_room

    offset = np.array([[1.0, -0.5], [6.2, -0.5], [6.2, 3.6], [1.0, 3.6]])
    return {
        "room": load_room("room"),
        "box_off": Room("box_off", offset, 2.7, 0.3, 0.2, 0.5),
        "office": load_room("office"),
    }


def write(path: str) -> None:
    from acoustics import ism
    from acoustics import propagate as pr

    try:
        from acoustics.shoebox import is_shoebox, shoebox_lattice
    except ImportError:  # a checkout before the shared lattice, for a before/after comparison
        is_shoebox = pr.is_shoebox

        def shoebox_lattice(room, order):
            class Lattice:
                def positions(self, src):
                    return pr.shoebox_images(room, src, order)[0]

            lat = Lattice()
            lat.gains = pr.shoebox_images(room, np.zeros(3), order)[1]
            return lat

    rng = np.random.default_rng(0)
    out = {}
    for name, room in _rooms().items():
        lo, hi = room.bbox
        for order in ORDERS:
            if not is_shoebox(room) and order > 3:
                continue
            if is_shoebox(room):
                src = np.c_[rng.uniform(lo + 0.2, hi - 0.2, (3, 2)), rng.uniform(0.2, 2.5, 3)]
                mic = np.c_[rng.uniform(lo + 0.2, hi - 0.2, (4, 2)), rng.uniform(0.2, 2.5, 4)]
            else:
                src = np.array([[3.0, 3.0, 1.5], [4.0, 2.0, 1.0]])
                mic = np.array([[2.5, 4.0, 1.4], [5.0, 1.0, 2.0], [1.0, 6.5, 0.5]])
            key = f"{name}_o{order}"
            fu = pr.bin_freqs(np.arange(3, 40))
            for meth in ("direct", "nufft"):
                out[f"{key}_ism_{meth}"] = ism.transfer_functions(
                    room, src, mic, fu, order, method=meth
                )
            fg = np.array([50.0, 111.3, 777.7, 1999.0])
            out[f"{key}_ism_general"] = ism.transfer_functions(room, src, mic, fg, order)
            out[f"{key}_rir"] = ism.rir(room, src[0], mic[0], order)
            if is_shoebox(room):
                bins = np.r_[3:10, 40:47, 300]
                for table in (True, False):
                    for dt in (np.float64, np.float32):
                        sb = pr.ShoeboxTransfer(room, order, dtype=dt, table=table)
                        h = sb(src[None], mic[None], bins)
                        out[f"{key}_sb_{np.dtype(dt).name}_{table}"] = h
                lat = shoebox_lattice(room, order)
                out[f"{key}_image_pos"] = lat.positions(src)
                out[f"{key}_image_gain"] = lat.gains
    np.savez(path, **out)
    print(f"{len(out)} arrays -> {path}")


def compare(before: str, after: str) -> int:
    a, b = np.load(before), np.load(after)
    same = 0
    for k in a.files:
        if k not in b.files:
            print(f"{k}: missing in {after}")
        elif a[k].shape != b[k].shape:
            print(f"{k}: shape {a[k].shape} != {b[k].shape}")
        elif np.array_equal(a[k], b[k]):
            same += 1
        else:
            rel = np.abs(a[k] - b[k]).max() / np.abs(a[k]).max()
            print(f"{k}: max deviation {rel:.2e} of max|before|")
    print(f"{same} of {len(a.files)} arrays bit-identical")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("write").add_argument("out")
    c = sub.add_parser("compare")
    c.add_argument("before")
    c.add_argument("after")
    args = ap.parse_args()
    if args.cmd == "write":
        write(args.out)
        return 0
    return compare(args.before, args.after)


if __name__ == "__main__":
    raise SystemExit(main())

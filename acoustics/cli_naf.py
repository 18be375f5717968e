"""`dronesim naf`: fit a neural acoustic field for a room (acoustics/naf.py).

    dronesim naf fit --room room --data ism --out fields/room.pt
    dronesim naf fit --room office --data pra-hybrid --out fields/office_pra.pt
    dronesim naf fit --room room --data my_rirs.npz --out fields/mine.pt

Writes F.pt (state dict) and F.json (metadata: room, bins, geo order, architecture, the
recipe and the held-out errors), plus F.data.npz (the training and held-out data, reused
by a rerun with the same recipe) and F.ckpt.pt (the resumable checkpoint: rerunning the
same command after an interruption continues from it exactly). Held-out pairs use
positions that no training pair uses; for an .npz a seeded 15 % of its pairs is held out.
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np

from dronesim.cli import add_room_argument

DATA_KINDS = ("ism", "pra-hybrid")


def _pair(text: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected S,M (two integers), got {text!r}") from None
    if a < 1 or b < 1:
        raise argparse.ArgumentTypeError(f"S and M must be >= 1, got {text!r}")
    return a, b


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register `dronesim naf fit`."""
    sub = parser.add_subparsers(dest="naf_command", metavar="ACTION", required=True)
    p = sub.add_parser("fit", help="fit a field (resumable)", description=__doc__.splitlines()[0])
    add_room_argument(p, required=True)
    p.add_argument("--data", default="ism", help="ism | pra-hybrid | FILE.npz (default ism)")
    p.add_argument("--out", type=Path, required=True, help="output field file (.pt)")
    p.add_argument(
        "--order",
        type=int,
        default=None,
        help="ISM order of --data ism (default: acoustics.naf_data.DATA_ORDER)",
    )
    p.add_argument("--pra-ism-order", type=int, default=3, help="pra-hybrid: its ISM order")
    p.add_argument("--scattering", type=float, default=0.1, help="pra-hybrid: scattering")
    p.add_argument("--geo-order", type=int, default=6, help="the field's ISM order")
    p.add_argument(
        "--fmax", type=float, default=2100.0, help="top of the residual's bins [Hz] (zero above)"
    )
    p.add_argument("--train", type=_pair, default=(80, 80), help="train sources,mics")
    p.add_argument("--test", type=_pair, default=(40, 32), help="held-out sources,mics")
    p.add_argument("--steps", type=int, default=3000, help="Adam steps of the fit")
    p.add_argument("--batch", type=int, default=256, help="source-microphone pairs per step")
    p.add_argument("--lr", type=float, default=3e-3, help="Adam learning rate")
    p.add_argument("--rank", type=int, default=48, help="complex basis functions of the residual")
    p.add_argument("--width", type=int, default=192, help="width of the residual's MLP")
    p.add_argument("--depth", type=int, default=2, help="hidden layers of the residual's MLP")
    p.add_argument("--nfreq", type=int, default=64, help="Fourier features of the positions")
    p.add_argument(
        "--sigma", type=float, default=3.0, help="Fourier feature scale [cycles per room size]"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the features and initial weights")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--device", default="cpu", help="torch device of the fit (cpu, cuda)")


def _check(args) -> None:
    if args.out.suffix != ".pt":
        raise ValueError(f"--out must end in .pt, got {args.out}")
    for name in ("steps", "batch", "rank", "width", "depth", "nfreq", "threads"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.geo_order < 0 or (args.order is not None and args.order < 0):
        raise ValueError("--geo-order and --order must be >= 0")
    if args.pra_ism_order < 0:
        raise ValueError(f"--pra-ism-order must be >= 0, got {args.pra_ism_order}")
    if not 0 <= args.scattering <= 1:
        raise ValueError(f"--scattering must be in [0, 1], got {args.scattering}")
    if not args.lr > 0 or not args.sigma > 0:
        raise ValueError("--lr and --sigma must be > 0")
    if args.data not in DATA_KINDS and not args.data.endswith(".npz"):
        raise ValueError(f"--data must be ism, pra-hybrid or an .npz file, got {args.data!r}")


def make_data(args, room, kmax: int, log=print):
    """(train, test, recipe) FieldData for the arguments (cached in OUT.data.npz)."""
    from acoustics import naf_data as nd

    bins = np.arange(kmax + 1)
    recipe = {"data": args.data, "seed": args.seed, "kmax": kmax}  # data bins: 0..kmax
    if args.data == "ism":
        order = args.order if args.order is not None else nd.DATA_ORDER.get(room.name, 20)
        recipe.update(order=order, train=list(args.train), test=list(args.test))
    elif args.data == "pra-hybrid":
        recipe.update(
            ism_order=args.pra_ism_order,
            scattering=args.scattering,
            train=list(args.train),
            test=list(args.test),
        )
    else:
        recipe.update(file=str(Path(args.data).resolve()), holdout=0.15)
    cache = args.out.with_suffix(".data.npz")
    if cache.is_file():
        with np.load(cache, allow_pickle=False) as z:
            if json.loads(str(z["recipe"])) == recipe:
                log(f"reusing data {cache}")
                train = nd.FieldData(z["tr_src"], z["tr_mic"], z["tr_H"], bins, recipe)
                test = nd.FieldData(z["te_src"], z["te_mic"], z["te_H"], bins, recipe)
                return train, test, recipe
    t0 = time.time()
    if args.data in DATA_KINDS:
        ts, tm, es, em = nd.split_points(room, args.train, args.test, args.seed)
        if args.data == "ism":
            log(
                f"ISM order {recipe['order']}: {len(ts) * len(tm)} train + "
                f"{len(es) * len(em)} held-out pairs"
            )
            train = nd.ism_data(room, ts, tm, bins, recipe["order"])
            test = nd.ism_data(room, es, em, bins, recipe["order"])
        else:
            t_pra = time.time()

            def prog(i, n):
                if i % 10 == 0 or i == n:
                    el = time.time() - t_pra
                    log(f"  pra-hybrid source {i}/{n}  ETA {el / i * (n - i):.0f} s")

            log(
                f"pyroomacoustics hybrid: {len(ts) * len(tm)} train + {len(es) * len(em)} "
                "held-out pairs"
            )
            train = nd.pra_hybrid_data(
                room, ts, tm, bins, args.pra_ism_order, args.scattering, args.seed, progress=prog
            )
            test = nd.pra_hybrid_data(
                room,
                es,
                em,
                bins,
                args.pra_ism_order,
                args.scattering,
                args.seed + 100_000,
                progress=prog,
            )
    else:
        alld = nd.npz_data(args.data, room, bins)
        n = alld.src.shape[0]
        perm = np.random.default_rng(args.seed).permutation(n)
        ntest = max(1, int(round(0.15 * n))) if n > 1 else 0
        if n - ntest < 1:
            raise ValueError(f"--data {args.data}: needs at least 2 RIRs, has {n}")
        test, train = alld.subset(perm[:ntest]), alld.subset(perm[ntest:])
    log(f"data ready in {time.time() - t0:.0f} s")
    tmp = cache.with_name(cache.name + ".tmp.npz")
    np.savez(
        tmp,
        tr_src=train.src,
        tr_mic=train.mic,
        tr_H=train.H,
        te_src=test.src,
        te_mic=test.mic,
        te_H=test.H,
        recipe=json.dumps(recipe),
    )
    tmp.replace(cache)
    return train, test, recipe


def run(args: argparse.Namespace) -> int:
    """Run `dronesim naf ACTION`."""
    import torch

    from acoustics.naf import NeuralAcousticField, default_kmax, save_field
    from acoustics.naf_fit import band_errors, fit, geo_pairs, predict_pairs, summarize
    from acoustics.rooms import load_room
    from dronesim.constants import FS

    _check(args)
    torch.set_num_threads(args.threads)
    room = load_room(args.room)
    if not 0 < args.fmax <= FS / 2:
        raise ValueError(f"--fmax must be in (0, {FS / 2:g}] Hz, got {args.fmax}")
    kmax = default_kmax(fmax=args.fmax)
    field = NeuralAcousticField(
        room,
        geo_order=args.geo_order,
        kmax=kmax,
        rank=args.rank,
        width=args.width,
        depth=args.depth,
        nfreq=args.nfreq,
        sigma=args.sigma,
        seed=args.seed,
    ).to(args.device)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    # Data on bins 0..default_kmax() (through 2100 Hz) whatever the residual's --fmax, so
    # the held-out figures cover the whole 50-2000 Hz band.
    train, test, recipe = make_data(args, room, max(kmax, default_kmax()))

    def log(msg):
        print(msg, flush=True)

    hg_train = geo_pairs(field, train.src, train.mic, train.bins)
    info = fit(
        field,
        train,
        steps=args.steps,
        batch=args.batch,
        lr=args.lr,
        seed=args.seed,
        checkpoint=args.out.with_suffix(".ckpt.pt"),
        log=log,
        h_geo=hg_train,
    )
    field.cpu()
    hg_test = geo_pairs(field, test.src, test.mic, test.bins)
    pred = predict_pairs(field, test.src, test.mic, test.bins, h_geo=hg_test)
    errs = {
        "field": summarize(band_errors(pred, test.H, test.bins, field.fs, field.period)),
        "geometric_only": summarize(
            band_errors(hg_test, test.H, test.bins, field.fs, field.period)
        ),
        "train_field": summarize(
            band_errors(
                predict_pairs(field, train.src, train.mic, train.bins, h_geo=hg_train),
                train.H,
                train.bins,
                field.fs,
                field.period,
            )
        ),
    }
    recipe.update(
        geo_order=args.geo_order,
        fmax=args.fmax,
        steps=args.steps,
        batch=args.batch,
        lr=args.lr,
        fit_seconds=round(info["seconds"], 1),
        args={
            k: (str(v) if isinstance(v, Path) else v)
            for k, v in vars(args).items()
            if k not in ("func",)
        },
    )
    save_field(field, args.out, recipe=recipe, heldout=errs)
    kb = args.out.stat().st_size / 1024
    log(
        f"held-out ({errs['field']['n']} pairs, {50}-{2000} Hz): median "
        f"{errs['field']['median']:.4f}, p90 {errs['field']['p90']:.4f} (ISM order "
        f"{args.geo_order} alone: median {errs['geometric_only']['median']:.4f})"
    )
    log(f"wrote {args.out} ({kb:.0f} KiB) and {args.out.with_suffix('.json')}")
    return 0

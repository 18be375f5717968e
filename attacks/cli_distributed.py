"""`python -m attacks.distributed pgd|dataset|train ...`: the data-parallel jobs.

    torchrun --nproc_per_node 4 -m attacks.distributed pgd --model M --room R \\
        --beta 1 --gamma 2 --out DIR                      # NCCL, one GPU a process
    python -m attacks.distributed pgd --nproc 2 --model M ...   # 2 gloo workers on CPU

Under torchrun (WORLD_SIZE set) each process joins the group itself; otherwise `--nproc N`
spawns N workers here (gloo unless `--backend nccl`), and `--nproc 1` runs in this process.

- pgd: `dronesim attack`'s options; each rank synthesizes only its shard of the test split
  (MicSynth), PGD as `attacks.distributed.distributed_universal_pgd`; rank 0 writes
  summary.json, config.json, amplitudes.json, errors.npz, heatmap.png.
- dataset: synthesizes the pose grid's windows into per-rank shards + manifest.json;
  resumable: rerun the same command after a kill and it continues from the finished batches.
- train: `dronesim train`'s main options; `attacks.distributed.distributed_train`.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

from attacks import distributed as D


def add_launch_arguments(p: argparse.ArgumentParser) -> None:
    """Options of every job: how many processes, which backend, the timeout."""
    p.add_argument("--nproc", type=int, default=1, help="spawn N local workers (not torchrun)")
    p.add_argument(
        "--backend", choices=("gloo", "nccl"), default=None, help="default: nccl with CUDA"
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=D.DEFAULT_TIMEOUT_S,
        help="process-group timeout [s]: a silent peer fails the job after this",
    )


def build_parser() -> argparse.ArgumentParser:
    from attacks.cli_attack import add_attack_arguments, add_data_arguments
    from dronesim.cli import HelpFormatter, add_room_argument

    ap = argparse.ArgumentParser(
        prog="python -m attacks.distributed",
        description=__doc__.strip(),
        formatter_class=HelpFormatter,
    )
    ap.add_argument(
        "--verbose", action="store_true", help="show Warp's start-up banner and kernel loads"
    )
    sub = ap.add_subparsers(dest="job", required=True, metavar="JOB")

    def job(name, help_):
        return sub.add_parser(name, help=help_, description=help_, formatter_class=HelpFormatter)

    p = job("pgd", "universal PGD, the test split sharded over ranks")
    add_data_arguments(p)
    p.add_argument("--beta", type=float, required=True, help="amplitude bound (β units)")
    p.add_argument("--gamma", type=float, required=True, help="power bound (γ units)")
    add_attack_arguments(p)
    p.add_argument("--out", required=True, help="output directory")
    add_launch_arguments(p)

    p = job("dataset", "synthesize the pose grid's windows, sharded by pose")
    add_room_argument(p, required=True)
    p.add_argument("--order", type=int, default=3, help="image-source order")
    p.add_argument("--spacing", type=float, default=0.25, help="pose grid spacing [m]")
    p.add_argument("--norient", type=int, default=8, help="orientations per position")
    p.add_argument("--model", help="take the modulation from this checkpoint (default A = 0)")
    p.add_argument("--batch", type=int, default=64, help="poses per synthesis call")
    p.add_argument("--out", required=True, help="output directory")
    add_launch_arguments(p)

    p = job("train", "joint localizer + modulation training, data-parallel")
    add_room_argument(p, required=True)
    p.add_argument("--size", choices=("small", "paper"), default="small", help="model size")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--epochs", type=int, help="epochs (default: 80 paper, 20 small)")
    p.add_argument("--batch", type=int, default=128, help="global batch (poses per step)")
    p.add_argument("--seed", type=int, default=0, help="training seed")
    p.add_argument("--split-seed", type=int, default=0, help="seed of the fixed data split")
    p.add_argument("--lr-localizer", type=float, help="default: 1e-5 paper, 1e-3 small")
    p.add_argument(
        "--lr-modulation", type=float, default=0.05, help="Adam step of the modulation A"
    )
    p.add_argument("--freeze-modulation", action="store_true", help="keep A = 0 (baseline)")
    p.add_argument(
        "--modulation-warmup",
        type=int,
        default=0,
        metavar="EPOCHS",
        help="first EPOCHS epochs train the localizer on the frozen initial A",
    )
    p.add_argument("--order", type=int, default=3, help="image-source order")
    p.add_argument("--spacing", type=float, default=0.05, help="pose grid spacing [m]")
    p.add_argument("--norient", type=int, default=32, help="orientations per position")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    add_launch_arguments(p)
    return ap


# ----------------------------------------------------------------------------------------
# Jobs (module level: spawned workers import them)


def _room_parts(name: str):
    from acoustics.rooms import load_room

    return load_room(name)


def _mic_synth(room, order: int, window: int, device: str):
    from attacks.train import build_signal_source

    return build_signal_source(room, order, window, device)


def pgd_job(ctx: D.DistContext, args) -> dict:
    """One rank of `pgd`: synthesize the shard, run distributed PGD, evaluate the shard;
    rank 0 gathers the predictions and writes the attack directory."""
    from acoustics.mics import mic_positions
    from acoustics.rooms import room_sdf_torch
    from attacks import cli_attack as ca
    from attacks.perturbation import basis_freqs, speaker_transfer
    from attacks.pgd import evaluate, rms_error
    from attacks.problem import grid_settings, load_localizer, select_poses
    from dronesim.constants import FLIGHT_HEIGHT

    t0 = time.perf_counter()
    room = _room_parts(args.room)
    # The same checkpoint loading and pose selection as `dronesim attack` (its test split,
    # image order and learned modulation), so the two agree sample for sample.
    loc = load_localizer(args.model, room=room, device=ctx.device)
    model, meta, amps = loc.model, loc.meta, loc.amplitudes
    window = int(meta.window)
    order, spacing, norient = grid_settings(meta, args.order, args.spacing, args.norient)
    poses = select_poses(
        room, meta, loc.train_config, args.split, args.max_samples, spacing, norient
    )
    N = len(poses)
    lo, hi = D.shard_range(N, ctx.rank, ctx.world_size, args.batch_size)
    synth = _mic_synth(room, order, window, ctx.device)
    pt = torch.as_tensor(poses[lo:hi], dtype=torch.float32, device=ctx.device)
    with torch.no_grad():
        parts = [synth(pt[i : i + 64], amps.to(ctx.device)).cpu() for i in range(0, hi - lo, 64)]
    clean = (torch.cat(parts) if parts else torch.zeros(0, 8, window)).to(torch.float32)
    t_synth = time.perf_counter() - t0
    floor = np.asarray(room.floor)
    bbox = (tuple(floor.min(0)), tuple(floor.max(0)))
    truth_all = np.array([ca.scale_xy(p[:2], bbox) for p in poses], dtype=np.float64)
    truth = torch.tensor(truth_all[lo:hi], dtype=torch.float32)
    yaw = torch.tensor(poses[lo:hi, 2], dtype=torch.float32)
    mics = torch.tensor(np.stack([mic_positions(p, FLIGHT_HEIGHT) for p in poses]))

    # The room's torch functions run on the CPU (differentiably: .cpu() passes gradients
    # back to a speaker position on the GPU); only their small results move to the device.
    def transfer(idx, pos):
        H = speaker_transfer(room, pos.to("cpu", torch.float64), mics[idx.cpu()], order)
        return H.to(torch.complex64).to(ctx.device)

    def sdf(pos):
        return room_sdf_torch(room, pos[None, :2].cpu())[0].to(pos.device)

    centre = floor.mean(0)
    cx, cy = 0.5 * (floor.min(0) + floor.max(0))
    if float(sdf(torch.tensor([cx, cy, 0.0]))) < 0:
        centre = np.array([cx, cy])
    speaker = np.array([centre[0], centre[1], args.speaker_height])
    scale = D.distributed_budget_scale(ctx, clean, N)
    cfg = ca.config_from_args(args, args.beta, args.gamma, bbox)

    def shard_H(pos):
        """H_p of this rank's samples at a fixed speaker position (no grad)."""
        if hi == lo:
            return torch.zeros(0, 8, len(basis_freqs()), dtype=torch.complex64)
        with torch.no_grad():
            chunks = [transfer(torch.arange(i, min(i + 256, hi)), pos) for i in range(lo, hi, 256)]
        return torch.cat(chunks)

    t1 = time.perf_counter()
    fixed = transfer if cfg.optimize_location else shard_H(torch.tensor(speaker))
    res = D.distributed_universal_pgd(
        ctx,
        model,
        clean,
        yaw,
        truth,
        fixed,
        scale,
        cfg,
        speaker,
        n_total=N,
        offset=lo,
        sdf=sdf,
        log=lambda r: print(
            f"iteration {r['iteration']}: objective {r['objective']:.4e}", flush=True
        ),
    )
    t_pgd = time.perf_counter() - t1
    H = shard_H(torch.tensor(res.speaker))
    a = torch.tensor(res.a, dtype=clean.dtype)
    b = None if res.b is None else torch.tensor(res.b, dtype=clean.dtype)
    ev = (
        evaluate(
            model,
            clean,
            yaw,
            truth,
            H,
            a,
            b,
            scale,
            noise=cfg.noise,
            target=cfg.target,
            batch_size=cfg.batch_size,
            seed=cfg.seed + ctx.rank,
            device=ctx.device,
        )
        if hi > lo
        else {
            "clean_pred": np.zeros((0, 2)),
            "attacked_pred": np.zeros((0, 2)),
            "peak_beta_units": [0.0],
            "power_gamma_units": [0.0],
        }
    )
    mine = {
        "lo": lo,
        "clean": np.asarray(ev["clean_pred"]),
        "attacked": np.asarray(ev["attacked_pred"]),
    }
    gathered = [None] * ctx.world_size
    if ctx.distributed:
        torch.distributed.all_gather_object(gathered, mine)
    else:
        gathered = [mine]
    if not ctx.is_main:
        return {}
    gathered.sort(key=lambda g: g["lo"])
    clean_pred = torch.tensor(np.concatenate([g["clean"] for g in gathered]))
    att_pred = torch.tensor(np.concatenate([g["attacked"] for g in gathered]))
    truth_t = torch.tensor(truth_all, dtype=clean_pred.dtype)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from attacks.heatmap import error_heatmap, sample_errors

    clean_err = sample_errors(clean_pred.numpy(), truth_all)
    att_err = sample_errors(att_pred.numpy(), truth_all)
    from attacks.perturbation import peak_and_power

    peak, power = peak_and_power(a.double(), None if b is None else b.double())
    summary = {
        "room": room.name,
        "n_samples": N,
        "world_size": ctx.world_size,
        "backend": ctx.backend,
        "beta": cfg.beta,
        "gamma": cfg.gamma,
        "clean_rms": rms_error(clean_pred, truth_t),
        "attacked_rms": rms_error(att_pred, truth_t),
        "speaker": res.speaker.tolist(),
        "peak_beta_units": float(peak[0] / scale.amplitude),
        "power_gamma_units": float(power[0] / scale.power),
        "budget_scale": scale.to_dict(),
        "iterations_run": res.iterations_run,
        "synth_seconds_rank0": t_synth,
        "pgd_seconds": t_pgd,
    }
    if cfg.target is not None:
        tgt = torch.tensor(cfg.target, dtype=att_pred.dtype).expand_as(att_pred)
        summary["target_rms"] = rms_error(att_pred, tgt)
    from dataclasses import asdict

    ca._write_json_atomic(out / "config.json", asdict(cfg) | {"speaker_initial": speaker})
    ca._write_json_atomic(out / "amplitudes.json", {"a": res.a, "b": res.b, "history": res.history})
    np.savez(
        out / "errors.npz",
        poses=poses,
        truth=truth_all,
        clean_pred=clean_pred.numpy(),
        attacked_pred=att_pred.numpy(),
    )
    error_heatmap(
        poses,
        {"clean": clean_err, "attacked": att_err},
        (bbox[0][0], bbox[0][1], bbox[1][0], bbox[1][1]),
        out / "heatmap.png",
        floor=floor,
        title=f"{room.name}: attack β={cfg.beta:g}, γ={cfg.gamma:g}",
    )
    ca._write_json_atomic(out / "summary.json", summary)
    return summary


PARTIAL_DIR = ".partial-{rank:05d}-of-{world:05d}"
"""Directory inside --out holding one rank's finished batches while `dataset` runs."""


class ResumableSynth:
    """A synth that keeps each batch it synthesizes, so a killed `dataset` job resumes.

    `__call__(poses (b, 3), amplitudes (4, 10)) -> (b, nmic, window)` float32 on the CPU
    (`generate_dataset` stores float32): a batch already in `directory` (file
    `batch-KEY.npy`, KEY the sha256 of the poses as float64) is read back, bit for bit;
    otherwise `synth` computes it and it is written there atomically (a `.tmp`, then
    `os.replace`), so a SIGKILL at any point leaves only whole batches (and perhaps a
    `.tmp`, removed here). `job` (JSON-safe: room digest, order, modulation digest, ...)
    identifies what the batches are of: a directory of another job is cleared first.
    Bit-identical to an uninterrupted run because a batch's windows depend on its poses and
    the job only (MicSynth's transfers do not depend on its cache's history).
    """

    def __init__(self, synth, directory: str | os.PathLike, job: dict):
        self.synth = synth
        self.dir = Path(directory)
        self.reused = 0
        self.computed = 0
        ident = self.dir / "job.json"
        if self.dir.is_dir():
            try:
                have = json.loads(ident.read_text())
            except (OSError, ValueError):
                have = None
            if have != job:
                shutil.rmtree(self.dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        for p in self.dir.glob("*.tmp"):
            p.unlink(missing_ok=True)
        if not ident.is_file():
            tmp = ident.with_suffix(".tmp")
            tmp.write_text(json.dumps(job, indent=2) + "\n")
            os.replace(tmp, ident)

    def _path(self, poses: torch.Tensor) -> Path:
        raw = np.ascontiguousarray(poses.detach().cpu().numpy(), dtype=np.float64).tobytes()
        return self.dir / f"batch-{hashlib.sha256(raw).hexdigest()[:32]}.npy"

    def __call__(self, poses: torch.Tensor, amplitudes: torch.Tensor) -> torch.Tensor:
        path = self._path(poses)
        if path.is_file():
            kept = np.load(path, allow_pickle=False)
            if kept.ndim == 3 and kept.shape[0] == poses.shape[0] and kept.dtype == np.float32:
                self.reused += 1
                return torch.from_numpy(kept)
            path.unlink()  # not one of ours (atomic writes leave only whole batches)
        out = self.synth(poses, amplitudes).float().cpu()
        tmp = path.with_suffix(".tmp")
        with open(tmp, "wb") as f:
            np.save(f, out.numpy(), allow_pickle=False)
        os.replace(tmp, path)
        self.computed += 1
        return out


def dataset_identity(room, args, amplitudes: torch.Tensor, window: int, rank: int, world: int):
    """What a `dataset` rank's batches are of (`ResumableSynth`'s job): the room's geometry
    and acoustics, the synthesis and grid settings, the modulation, the shard."""
    from attacks.checkpoint import room_digest

    amps = np.ascontiguousarray(amplitudes.detach().cpu().numpy(), dtype=np.float64)
    return {
        "room": room.name,
        "room_digest": room_digest(room),
        "order": int(args.order),
        "spacing": float(args.spacing),
        "norient": int(args.norient),
        "batch": int(args.batch),
        "window": int(window),
        "amplitudes_sha256": hashlib.sha256(amps.tobytes()).hexdigest(),
        "rank": int(rank),
        "world": int(world),
    }


def dataset_job(ctx: D.DistContext, args) -> dict:
    """One rank of `dataset`: its slice of the pose grid into its shard file. Resumable: a
    rerun after a kill reads back the batches the killed run finished (`ResumableSynth`,
    in OUT/.partial-RANK-of-WORLD, removed when the shard is written) and ends with the
    shard an uninterrupted run writes."""
    from attacks.train import build_poses
    from dronesim.constants import WINDOW

    room = _room_parts(args.room)
    amps = torch.zeros(4, 10, dtype=torch.float64)
    if args.model:
        from attacks.checkpoint import read_checkpoint

        amps = read_checkpoint(args.model)["amplitudes"].to(torch.float64)
    out = Path(args.out)
    shard = out / D.SHARD_NAME.format(rank=ctx.rank, world=ctx.world_size)
    shard.with_suffix(".tmp.npz").unlink(missing_ok=True)  # a kill during the shard's write
    partial = out / PARTIAL_DIR.format(rank=ctx.rank, world=ctx.world_size)
    job = dataset_identity(room, args, amps, WINDOW, ctx.rank, ctx.world_size)
    synth = ResumableSynth(_mic_synth(room, args.order, WINDOW, ctx.device), partial, job)
    poses = build_poses(room, args.spacing, args.norient)
    t0 = time.perf_counter()
    cfg = {k: getattr(args, k) for k in ("room", "order", "spacing", "norient", "model")}
    path = D.generate_dataset(ctx, synth, poses, amps, args.out, args.batch, cfg)
    shutil.rmtree(partial, ignore_errors=True)
    return {
        "shard": str(path),
        "seconds": time.perf_counter() - t0,
        "n": len(poses),
        "batches_resumed": synth.reused,
    }


def train_job(ctx: D.DistContext, args) -> dict:
    """One rank of `train` (the setup of `dronesim train`, then distributed_train)."""
    from attacks.cli_train import train_settings
    from attacks.train import fly_learned_schedule
    from attacks.train_setup import prepare_training

    job = prepare_training(args.room, args.out, device=ctx.device, **train_settings(args))
    res = D.distributed_train(
        ctx,
        job.synth,
        job.poses,
        job.meta,
        job.localizer,
        job.config,
        args.out,
        fly_check=fly_learned_schedule,
        resume=args.resume,
    )
    return {"rows": res["rows"]}


JOBS = {"pgd": pgd_job, "dataset": dataset_job, "train": train_job}


def run(args) -> int:
    """Run the job: in this process under torchrun (or --nproc 1), else spawn workers."""
    fn = JOBS[args.job]
    if "WORLD_SIZE" in os.environ:
        ctx = D.init_distributed(args.backend, args.timeout)
        try:
            result = fn(ctx, args)
        finally:
            D.shutdown(ctx)
        if not ctx.is_main:
            return 0
    elif args.nproc == 1:
        result = fn(D.single_process("cuda" if args.backend == "nccl" else "cpu"), args)
    else:
        backend = args.backend or "gloo"
        result = D.launch(fn, args.nproc, (args,), backend=backend, timeout_s=args.timeout)
    if result:
        print(json.dumps(result, default=str)[:2000])
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point: parse, run, and print ValueError / RuntimeError as one line (exit 2)."""
    from dronesim.cli import _take_verbose

    argv = _take_verbose(list(sys.argv[1:] if argv is None else argv))
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except (ValueError, RuntimeError, FileNotFoundError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"error: {first}", file=sys.stderr)
        return 2

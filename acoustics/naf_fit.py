"""Fitting a neural acoustic field (`acoustics.naf`) to a `FieldData` set; resumable.

The geometric part (ISM at the field's geo_order) has no parameters: it is computed once per
pair, and the residual is fitted to H - H_geo with the relative loss

    L = mean over the batch of  Σ_k |Ĥ_res - (H - H_geo)|² / Σ_k |H|²,   f_k >= 50 Hz

(the square of the per-pair relative complex error the figures report). Adam with a
linear warm-up and a cosine decay; the batches of epoch e are a permutation drawn from
numpy's default_rng([seed, e]), so a resumed run draws exactly the batches an uninterrupted
one would. Checkpoints (model, optimizer, step) are written atomically (temporary file +
rename); `fit` resumes from one whose configuration matches and is bitwise identical to
an uninterrupted run on the same machine and thread count.
"""

import hashlib
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from acoustics.naf import BAND, NeuralAcousticField, band_bins, relative_error
from acoustics.naf_data import FieldData


def geo_pairs(field: NeuralAcousticField, src: np.ndarray, mic: np.ndarray, bins) -> np.ndarray:
    """H_geo complex128 (N, K) for paired src, mic (N, 3): one ISM call per distinct source."""
    from acoustics import ism

    f = field.freqs_of(bins)
    out = np.empty((src.shape[0], len(bins)), dtype=np.complex128)
    uniq, inv = np.unique(np.round(src, 12), axis=0, return_inverse=True)
    inv = np.asarray(inv).reshape(-1)
    for u in range(uniq.shape[0]):
        rows = np.flatnonzero(inv == u)
        h = ism.transfer_functions(
            field.room, src[rows[:1]], mic[rows], f, field.geo_order, c=field.c
        )
        out[rows] = h[0]
    return out


def predict_pairs(field: NeuralAcousticField, src, mic, bins, h_geo=None) -> np.ndarray:
    """The field's H complex128 (N, K) for paired positions (no gradients)."""
    h_geo = geo_pairs(field, src, mic, bins) if h_geo is None else h_geo
    with torch.no_grad():
        dt = field.basis.dtype
        s = torch.as_tensor(src, dtype=dt, device=field.basis.device)
        m = torch.as_tensor(mic, dtype=dt, device=field.basis.device)
        hr = field.residual_pairs(s, m, bins).cpu().numpy()
    return h_geo + hr


def band_errors(h_pred: np.ndarray, h_true: np.ndarray, bins, fs: float, period: int) -> np.ndarray:
    """Per-pair relative complex error in the BAND (50–2000 Hz) bins."""
    bins = np.asarray(bins)
    cols = np.flatnonzero(np.isin(bins, band_bins(fs, period, BAND)))
    return relative_error(h_pred[:, cols], h_true[:, cols])


def summarize(err: np.ndarray) -> dict:
    """median, p90, max and count of per-pair errors."""
    return {
        "median": float(np.median(err)),
        "p90": float(np.percentile(err, 90)),
        "max": float(err.max()),
        "n": int(err.size),
    }


def _digest(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()[:16]


def _atomic_save(obj, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    tmp.replace(path)


def fit(
    field: NeuralAcousticField,
    data: FieldData,
    steps: int = 3000,
    batch: int = 256,
    lr: float = 3e-3,
    seed: int = 0,
    checkpoint: Path | None = None,
    checkpoint_every: int = 250,
    log=print,
    log_every: int = 100,
    h_geo: np.ndarray | None = None,
) -> dict:
    """Fit field's residual to `data` (bins 0..K, K >= field.kmax); returns a summary.

    checkpoint: path of the resumable checkpoint (None: none). Resumes from it when its
    configuration (data digest, steps, batch, lr, seed, architecture) matches; otherwise
    ValueError (delete it to start over).
    """
    bins = np.asarray(data.bins)
    if not np.array_equal(bins[: field.kmax + 1], np.arange(field.kmax + 1)):
        raise ValueError(f"training data must be on bins 0..K with K >= {field.kmax}")
    if steps < 1 or batch < 1 or not lr > 0:
        raise ValueError(f"steps and batch must be >= 1 and lr > 0, got {steps}, {batch}, {lr}")
    h_geo = geo_pairs(field, data.src, data.mic, bins) if h_geo is None else h_geo
    # The loss counts the bins from BAND[0] up: below it the data's H is dominated by the
    # DC sum of every image, which would swamp the band the figures and the drone use.
    lossbins = (field.freqs_of(bins) >= BAND[0]) & (bins <= field.kmax)
    if not lossbins.any():
        raise ValueError(f"the field's bins 0..{field.kmax} do not reach {BAND[0]:g} Hz")
    target = (data.H - h_geo)[:, lossbins]
    norm = np.sum(np.abs(data.H[:, lossbins]) ** 2, axis=1)
    N = data.src.shape[0]
    config = {
        "data": _digest(data.H) + _digest(data.src) + _digest(data.mic),
        "steps": steps,
        "batch": batch,
        "lr": lr,
        "seed": seed,
        "arch": field.arch,
        "geo_order": field.geo_order,
        "loss": "relative, f >= 50 Hz",
        "kmax": field.kmax,
    }
    dt = field.basis.dtype
    dev = field.basis.device
    with torch.no_grad():
        field.res_scale.fill_(float(np.sqrt(np.mean(np.abs(target) ** 2))) or 1.0)
    opt = torch.optim.Adam(field.parameters(), lr=lr)
    warm = max(1, min(100, steps // 10))

    def lr_at(t: int) -> float:
        if t < warm:
            return lr * (t + 1) / warm
        u = (t - warm) / max(1, steps - warm)
        return lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * u)))

    start = 0
    if checkpoint is not None and Path(checkpoint).is_file():
        ck = torch.load(checkpoint, map_location="cpu", weights_only=True)
        if json.loads(ck["config"]) != json.loads(json.dumps(config)):
            raise ValueError(
                f"checkpoint {checkpoint} was written for another configuration or data set; "
                "delete it to start over"
            )
        field.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        start = int(ck["step"])
        log(f"resuming from {checkpoint} at step {start}/{steps}")
    src_t = torch.as_tensor(data.src, dtype=dt, device=dev)
    mic_t = torch.as_tensor(data.mic, dtype=dt, device=dev)
    ct = torch.complex64 if dt == torch.float32 else torch.complex128
    tgt_t = torch.as_tensor(target, dtype=ct, device=dev)
    w_t = torch.as_tensor(1.0 / norm, dtype=dt, device=dev)
    resbins = bins[lossbins]
    per_epoch = max(1, N // batch)
    t0, t_last, loss_acc, n_acc = time.time(), time.time(), 0.0, 0
    for t in range(start, steps):
        epoch, j = divmod(t, per_epoch)
        perm = np.random.default_rng([seed, epoch]).permutation(N)
        idx = torch.as_tensor(perm[j * batch : (j + 1) * batch], device=dev)
        for g in opt.param_groups:
            g["lr"] = lr_at(t)
        pred = field.residual_pairs(src_t[idx], mic_t[idx], resbins)
        loss = ((pred - tgt_t[idx]).abs() ** 2).sum(dim=1).mul(w_t[idx]).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        loss_acc += float(loss.detach())
        n_acc += 1
        done = t + 1
        if done % log_every == 0 or done == steps:
            el = time.time() - t0
            rate = (done - start) / max(el, 1e-9)
            eta = (steps - done) / max(rate, 1e-9)
            log(
                f"step {done}/{steps}  loss {loss_acc / n_acc:.4e} (rel. err ≈ "
                f"{math.sqrt(loss_acc / n_acc):.4f})  {rate:.1f} steps/s  ETA {eta:.0f} s"
            )
            loss_acc, n_acc = 0.0, 0
            t_last = time.time()
        if checkpoint is not None and (done % checkpoint_every == 0 or done == steps):
            _atomic_save(
                {
                    "step": done,
                    "model": field.state_dict(),
                    "opt": opt.state_dict(),
                    "config": json.dumps(config),
                },
                Path(checkpoint),
            )
    del t_last
    return {"steps": steps, "seconds": time.time() - t0, "resumed_at": start}

"""Spatial error heatmaps: the one plotting function of every localization error map
(`dronesim evaluate`, `attack`, `defend`, the demo) and the paper's "clean" row of its
heatmap figure.

One metric everywhere. The per-sample error is the scaled error

    e_n = sqrt(mean over (x, y) of (pred − truth)²)      (positions scaled to [0, 1]
                                                           by the room's bounding box)

and a set of samples is summarized by its scaled RMS sqrt(mean_n e_n²) (`attacks.pgd.
rms_error`: the square root of the localizer's training loss). A heatmap cell is the
scaled RMS of the orientations evaluated at that grid position; a panel's title carries
the scaled RMS of all its samples, so it equals the `*_rms` figure of the summary that the
panel comes from. All panels of a figure share one colour scale (viridis, from 0).
"""

import os

import numpy as np

GRID_DECIMALS = 6
"""Positions equal to 1 µm are the same grid cell (pose grids are built on a lattice)."""
CMAP = "viridis"
"""The colour map of every error heatmap."""


def sample_errors(pred, truth) -> np.ndarray:
    """Per-sample scaled error e_n = sqrt(mean over (x, y) of (pred − truth)²) (n,) from
    scaled predictions and truths (n, 2) (numpy or torch)."""
    d = np.asarray(pred, dtype=np.float64) - np.asarray(truth, dtype=np.float64)
    return np.sqrt((d**2).mean(axis=1))


def scaled_rms(errors) -> float:
    """Scaled RMS of per-sample errors e_n: sqrt(mean_n e_n²)."""
    e = np.asarray(errors, dtype=np.float64)
    return float(np.sqrt(np.mean(e**2)))


def position_grid(
    poses: np.ndarray, errors: np.ndarray, reduce: str = "mean"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per grid position, the mean (reduce="mean") or the RMS (reduce="rms") of the errors
    of the orientations evaluated there: (xs (nx,), ys (ny,), grid (ny, nx)) with NaN where
    no pose was evaluated; xs, ys are the distinct positions of the lattice."""
    poses = np.asarray(poses, dtype=np.float64)
    errors = np.asarray(errors, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] < 2 or errors.shape != (poses.shape[0],):
        raise ValueError(
            f"poses (n, 3) and errors (n,) expected, got {poses.shape}, {errors.shape}"
        )
    if reduce not in ("mean", "rms"):
        raise ValueError(f"reduce must be 'mean' or 'rms', got {reduce!r}")
    x = np.round(poses[:, 0], GRID_DECIMALS)
    y = np.round(poses[:, 1], GRID_DECIMALS)
    xs, ix = np.unique(x, return_inverse=True)
    ys, iy = np.unique(y, return_inverse=True)
    total = np.zeros((ys.size, xs.size))
    count = np.zeros((ys.size, xs.size))
    np.add.at(total, (iy, ix), errors**2 if reduce == "rms" else errors)
    np.add.at(count, (iy, ix), 1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        grid = np.where(count > 0, total / count, np.nan)
    return xs, ys, np.sqrt(grid) if reduce == "rms" else grid


def _lattice_image(poses, errors):
    """The per-position scaled RMS on the full lattice (NaN holes) and its extent; poses
    off any lattice (`--split uniform:N`) are binned into square cells holding ~4 positions
    each (at least 5 cm), the per-cell RMS drawn."""
    xs, ys, grid = position_grid(poses, errors, reduce="rms")
    dx = float(np.min(np.diff(xs))) if xs.size > 1 else 1.0
    dy = float(np.min(np.diff(ys))) if ys.size > 1 else 1.0
    # Cells are centred on the lattice; a sparse lattice (test subset) still draws correctly
    # because missing cells stay NaN (transparent).
    xi = np.round((xs - xs[0]) / dx).astype(int)
    yi = np.round((ys - ys[0]) / dy).astype(int)
    npos = int(np.isfinite(grid).sum())
    if (yi[-1] + 1) * (xi[-1] + 1) > max(16 * npos, 4096):  # not a lattice: bin
        return _binned_image(poses, errors, npos)
    full = np.full((yi[-1] + 1, xi[-1] + 1), np.nan)
    full[np.ix_(yi, xi)] = grid
    extent = (xs[0] - dx / 2, xs[-1] + dx / 2, ys[0] - dy / 2, ys[-1] + dy / 2)
    return full, extent


def _binned_image(poses, errors, npos: int):
    """Scaled RMS per square cell of side h (~4 positions a cell, h >= 5 cm), and extent."""
    p = np.asarray(poses, dtype=np.float64)[:, :2]
    lo, hi = p.min(axis=0), p.max(axis=0)
    area = max(float(np.prod(hi - lo)), 1e-6)
    h = max(0.05, float(np.sqrt(area / max(npos / 4.0, 1.0))))
    n = np.maximum(np.ceil((hi - lo) / h).astype(int), 1)
    ij = np.minimum(((p - lo) / h).astype(int), n - 1)
    total = np.zeros((n[1], n[0]))
    count = np.zeros((n[1], n[0]))
    np.add.at(total, (ij[:, 1], ij[:, 0]), np.asarray(errors, dtype=np.float64) ** 2)
    np.add.at(count, (ij[:, 1], ij[:, 0]), 1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        img = np.sqrt(np.where(count > 0, total / count, np.nan))
    return img, (lo[0], lo[0] + n[0] * h, lo[1], lo[1] + n[1] * h)


def error_heatmap(
    poses: np.ndarray,
    errors,
    bbox: tuple[float, float, float, float] | None,
    path: str | os.PathLike,
    floor: np.ndarray | None = None,
    title: str = "",
    markers: dict | None = None,
) -> dict[str, float]:
    """Write a PNG of per-position scaled-RMS heatmaps, one panel per entry of `errors`.

    poses (n, 3) [m, m, rad]; errors: per-sample scaled errors e_n (n,) (`sample_errors`),
    or a dict name -> (n,) for several panels on one colour scale; bbox (xmin, ymin, xmax,
    ymax) [m] the axes (None: the poses' extent); floor (V, 2) [m] the room outline drawn;
    markers: label -> (x, y, colour) points [m] (speaker, target). Each panel is titled with
    its name and scaled RMS; `title` heads the figure. Returns name -> scaled RMS."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = errors if isinstance(errors, dict) else {"": errors}
    panels = {k: np.asarray(v, dtype=np.float64) for k, v in panels.items()}
    images = {k: _lattice_image(poses, v) for k, v in panels.items()}
    vmax = max(float(np.nanmax(im)) for im, _ in images.values())
    vmax = vmax if np.isfinite(vmax) and vmax > 0 else 1.0
    if floor is not None:
        f = np.asarray(floor, dtype=np.float64)
        outline = (np.r_[f[:, 0], f[0, 0]], np.r_[f[:, 1], f[0, 1]])
    if bbox is None:
        ext = [im[1] for im in images.values()][0]
        bbox = (ext[0], ext[2], ext[1], ext[3])
    xmin, ymin, xmax, ymax = bbox
    aspect = (ymax - ymin) / max(xmax - xmin, 1e-9)
    w = 4.2
    fig, axes = plt.subplots(
        1,
        len(panels),
        figsize=(w * len(panels) + 1.2, w * aspect + 1.3),
        squeeze=False,
        constrained_layout=True,
    )
    rms = {}
    im = None
    for ax, (name, err) in zip(axes[0], panels.items()):
        full, extent = images[name]
        im = ax.imshow(full, origin="lower", extent=extent, cmap=CMAP, vmin=0.0, vmax=vmax)
        if floor is not None:
            ax.plot(*outline, "k-", lw=1)
        for label, (mx, my, col) in (markers or {}).items():
            ax.plot(mx, my, "o", color=col, ms=7, mec="k", label=label)
        if markers:
            ax.legend(fontsize=7, loc="upper right")
        rms[name] = scaled_rms(err)
        ax.set_title(f"{name + ': ' if name else ''}scaled RMS {rms[name]:.4f}", fontsize=10)
        ax.set_xlim(xmin, xmax)
        ax.set_ylim(ymin, ymax)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
    fig.colorbar(im, ax=list(axes[0]), label="scaled RMS per position", shrink=0.9)
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return rms

"""Progress bars with an ETA (tqdm) for the long jobs: training epochs, PGD iterations,
attack-grid cells, dataset synthesis.

Bars go to stderr and show only on a terminal, so logs, pipes and tests stay clean;
DRONESIM_PROGRESS=1 forces them on (e.g. under `tee`), DRONESIM_PROGRESS=0 off.
"""

import os
import sys


def enabled() -> bool | None:
    """tqdm's `disable` argument: True (off), False (forced on) or None (a terminal only)."""
    v = os.environ.get("DRONESIM_PROGRESS", "").strip()
    if v == "1":
        return False
    if v == "0":
        return True
    return None


def bar(iterable=None, total: int | None = None, desc: str = "", unit: str = "it", **kw):
    """A tqdm bar on stderr (module docstring); use as an iterable or call .update(n)."""
    from tqdm.auto import tqdm

    kw.setdefault("dynamic_ncols", True)
    return tqdm(
        iterable, total=total, desc=desc, unit=unit, file=sys.stderr, disable=enabled(), **kw
    )


class PGDProgress:
    """A bar over PGD iterations, fed by `universal_pgd(..., log=progress.hook)`: one tick
    per iteration, with the objective's data term and the budget use as postfix. Early
    stopping ends the bar short of its total."""

    def __init__(self, iterations: int, desc: str = "PGD"):
        self._bar = bar(total=int(iterations), desc=desc, unit="iter")

    def hook(self, rec: dict) -> None:
        peak = rec.get("peak_beta_units")
        power = rec.get("power_gamma_units")
        post = {"mse": f"{rec.get('mse', float('nan')):.3g}"}
        if peak is not None:
            post["peak"] = f"{max(peak) if isinstance(peak, list) else peak:.2f}β"
        if power is not None:
            post["power"] = f"{max(power) if isinstance(power, list) else power:.2f}γ"
        self._bar.set_postfix(post, refresh=False)
        self._bar.update(1)

    def close(self) -> None:
        self._bar.close()


def pgd_progress(iterations: int, desc: str = "PGD") -> PGDProgress:
    """A PGDProgress bar for `iterations` PGD iterations."""
    return PGDProgress(iterations, desc)

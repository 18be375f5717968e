"""Arithmetic precision of the localizer's forward and backward passes in the attack.

    fp32   plain float32 (the reference)
    tf32   float32 tensors, CUDA matrix products on TF32 tensor cores (10-bit mantissa
           inputs, float32 accumulation); on the CPU identical to fp32
    bf16   torch.autocast to bfloat16 (matrix products, attention) on CUDA or the CPU;
           reductions, norms and the loss stay float32

Only the localizer call is wrapped (`with_precision`): the perturbation's parameters (the
basis amplitudes, the speaker position), the synthesized perturbation σ, the clean windows,
their sum and the loss are float32 tensors outside the autocast region, so PGD's iterate and
Adam state keep full precision; the localizer's output is cast back to float32. The
gradient reaches σ through autocast's casts (the backward of a cast is a cast back). The
attack's evaluation (`pgd.evaluate`) always runs in float32, so the reported RMS errors are
those of the real model; the accuracy check of a lower precision is the attacked and
recovered RMS of its found attack against the fp32 attack's on the same seed
(`benchmarks/attack.py --check-iterations`, tests/attacks/test_attack_precision.py).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator

import torch

PRECISIONS = ("fp32", "tf32", "bf16")
"""Accepted values of --precision."""


def check_precision(precision: str) -> str:
    if precision not in PRECISIONS:
        raise ValueError(f"--precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    return precision


def device_type(device) -> str:
    """'cuda' for 'cuda', 'cuda:1' or a CUDA torch.device; else 'cpu'."""
    return "cuda" if str(device).startswith("cuda") else "cpu"


@contextlib.contextmanager
def precision_context(precision: str, device="cpu") -> Iterator[None]:
    """Run the enclosed forward pass at `precision` (see the module docstring); the global
    TF32 switches are restored on exit."""
    check_precision(precision)
    if precision == "fp32":
        yield
        return
    if precision == "tf32":
        old = (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32)
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
        try:
            yield
        finally:
            torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = old
        return
    with torch.autocast(device_type=device_type(device), dtype=torch.bfloat16):
        yield


def with_precision(model: Callable, precision: str, device="cpu") -> Callable:
    """The localizer `model(mic, yaw) -> (b, 2)` run at `precision`, output float32.
    fp32 returns `model` itself (the reference path is untouched)."""
    check_precision(precision)
    if precision == "fp32":
        return model

    def run(mic: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
        with precision_context(precision, device):
            out = model(mic, yaw)
        return out.float()

    run.precision = precision  # type: ignore[attr-defined]
    run.wrapped = model  # type: ignore[attr-defined]
    return run

"""The inverse model of Serussi et al. 2024 as used by the paper (appendix "Training Details"):
a learned linear subsampling of every microphone channel, then a transformer encoder that
regresses the drone's (x, y) scaled to [0, 1] by the room's bounding box, with the known
orientation given as an input token.

Architecture (one forward pass, batch B):

1. Input normalization: each window is divided by its RMS over all channels and samples
   (one scalar per window). The overall level of the drone's sound carries almost no
   position information (the mics ride on the drone) but depends on the source model's
   calibration; removing it keeps the model usable across source models, while the
   *relative* levels and delays between channels, which do carry the room's reflections,
   are kept intact. The division is differentiable, so gradients still reach the
   modulation amplitudes and an attacker's perturbation.
   Then every (microphone, sample) feature is standardized across the data (a
   BatchNorm1d without affine parameters: batch statistics in training, running
   statistics in eval). This is needed, not cosmetic: the direct path from the rotors to
   the microphones, which ride on the drone, is the same at every pose and carries ~96 %
   of the signal's energy (measured on MicSynth, `room`, order 1: the across-pose std is
   3.8 % of the RMS); without removing it the small model did not fit 80 real windows
   (scaled RMS stuck at 0.15, the mean predictor), with it the fit fell to 0.04 in 300
   steps. Batches of one cannot be trained (train() never forms one).
2. Subsampling: one `Linear(window -> nsub, bias=False)` applied to every channel. It is
   shared across channels (the paper names a single "learned linear operator"): the 8
   microphones are equivalent sensors on a ring, so one filter bank for all of them keeps
   the parameter count at window·nsub (14.7 M at paper size instead of 118 M per-channel)
   and leaves the channel identity to the learned microphone embedding below.
3. Tokens: each subsampled channel is projected to the model width and gets a learned
   per-microphone embedding; one more token carries the orientation as (sin ψ, cos ψ)
   through a linear map.
4. A pre-LayerNorm transformer encoder (`layers` layers, width `width`); the orientation
   token's output (it acts as the regression token) goes through LayerNorm and a linear
   head to (x, y). The head is linear, not squashed: targets lie in [0, 1] and an
   unbounded output keeps the MSE gradient alive at the boundary.
"""

import math
from dataclasses import dataclass, replace

import torch
from torch import nn

from dronesim.constants import NMIC, WINDOW


@dataclass(frozen=True)
class LocalizerConfig:
    """Sizes of the localizer. `paper()` holds the paper's sizes, `small()` a laptop one."""

    window: int = WINDOW
    """window: samples per microphone channel in one localization window."""
    nmic: int = NMIC
    """nmic: number of microphone channels."""
    nsub: int = 1200
    """nsub: samples per channel after the learned linear subsampling."""
    width: int = 1024
    """width: transformer model dimension (d_model)."""
    layers: int = 3
    """layers: number of transformer encoder layers."""
    heads: int = 8
    """heads: attention heads per layer (the paper does not say; width/heads = 128)."""
    ff: int = 2048
    """ff: feed-forward hidden size per layer (the paper does not say; PyTorch's default)."""
    dropout: float = 0.0
    """dropout: dropout probability inside the encoder (0: deterministic regression)."""
    norm_momentum: float = 0.1
    """norm_momentum: update rate of the input standardization's running mean/variance."""

    def __post_init__(self) -> None:
        for name in ("window", "nmic", "nsub", "width", "layers", "heads", "ff"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"LocalizerConfig.{name} must be a positive int, got {v!r}")
        if self.width % self.heads:
            raise ValueError(
                f"LocalizerConfig.width ({self.width}) must be divisible by heads ({self.heads})"
            )
        if not 0.0 < self.norm_momentum <= 1.0:
            raise ValueError(
                f"LocalizerConfig.norm_momentum must be in (0, 1], got {self.norm_momentum}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"LocalizerConfig.dropout must be in [0, 1), got {self.dropout}")

    @staticmethod
    def paper(**overrides) -> "LocalizerConfig":
        """The paper's sizes: subsample to 1200, 3 layers, width 1024."""
        return replace(LocalizerConfig(), **overrides)

    @staticmethod
    def small(**overrides) -> "LocalizerConfig":
        """Same architecture, sized to train on a laptop CPU (about 1.7 M parameters)."""
        base = LocalizerConfig(nsub=128, width=128, layers=2, heads=4, ff=256)
        return replace(base, **overrides)

    @staticmethod
    def from_name(name: str, **overrides) -> "LocalizerConfig":
        """`paper` or `small`."""
        if name == "paper":
            return LocalizerConfig.paper(**overrides)
        if name == "small":
            return LocalizerConfig.small(**overrides)
        raise ValueError(f"unknown localizer size {name!r}; expected 'paper' or 'small'")

    def to_dict(self) -> dict:
        """Plain dict (for JSON and checkpoints)."""
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    @staticmethod
    def from_dict(d: dict) -> "LocalizerConfig":
        """Inverse of `to_dict`; unknown keys are refused."""
        unknown = set(d) - set(LocalizerConfig.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown LocalizerConfig fields: {sorted(unknown)}")
        return LocalizerConfig(**d)


NORM_EPS = 1e-20
"""Added to the mean square before the square root of the input normalization [Pa²]; far
below any audible signal (1e-10 Pa RMS), it only keeps an all-zero window finite."""


class Localizer(nn.Module):
    """Transformer regressor: `forward(mic (B, nmic, window), yaw (B,)) -> (B, 2)` scaled xy."""

    def __init__(self, cfg: LocalizerConfig) -> None:
        super().__init__()
        self.cfg = cfg
        # Per-feature standardization across the data (running statistics in eval mode).
        self.input_norm = nn.BatchNorm1d(
            cfg.nmic * cfg.window, affine=False, momentum=cfg.norm_momentum
        )
        self.subsample = nn.Linear(cfg.window, cfg.nsub, bias=False)
        self.embed = nn.Linear(cfg.nsub, cfg.width)
        self.mic_embed = nn.Parameter(0.02 * torch.randn(cfg.nmic, cfg.width))
        self.yaw_embed = nn.Linear(2, cfg.width)
        layer = nn.TransformerEncoderLayer(
            cfg.width,
            cfg.heads,
            cfg.ff,
            cfg.dropout,
            batch_first=True,
            norm_first=True,
        )
        self.encoder = nn.TransformerEncoder(layer, cfg.layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(cfg.width)
        self.head = nn.Linear(cfg.width, 2)
        # Subsampling init with std 1/sqrt(window): a unit-RMS window (after the input
        # normalization) gives unit-RMS subsampled channels; Linear's default init would
        # start them at 1/sqrt(3) of that.
        nn.init.uniform_(
            self.subsample.weight, -math.sqrt(3.0 / cfg.window), math.sqrt(3.0 / cfg.window)
        )

    def forward(self, mic: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
        """Scaled (x, y) in [0, 1]² (B, 2) from microphone windows (B, nmic, window) [Pa]
        and the known orientation yaw (B,) [rad]."""
        cfg = self.cfg
        if mic.ndim != 3 or mic.shape[1] != cfg.nmic or mic.shape[2] != cfg.window:
            raise ValueError(
                f"mic must have shape (B, {cfg.nmic}, {cfg.window}), got {tuple(mic.shape)}"
            )
        if yaw.shape != (mic.shape[0],):
            raise ValueError(f"yaw must have shape ({mic.shape[0]},), got {tuple(yaw.shape)}")
        scale = torch.sqrt(mic.pow(2).mean(dim=(1, 2), keepdim=True) + NORM_EPS)
        b = mic.shape[0]
        x = self.input_norm((mic / scale).reshape(b, -1)).reshape(b, cfg.nmic, cfg.window)
        return self.from_subsampled(self.subsample(x), yaw)

    def from_subsampled(self, x: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
        """The forward pass after the subsampling: (B, nmic, nsub) channels and yaw (B,)
        -> (B, 2). `attacks.frontend` computes the channels in the attack's basis."""
        tokens = self.embed(x) + self.mic_embed
        yaw_tok = self.yaw_embed(torch.stack([torch.sin(yaw), torch.cos(yaw)], dim=-1))
        h = self.encoder(torch.cat([yaw_tok.unsqueeze(1), tokens], dim=1))
        return self.head(self.norm(h[:, 0]))

    def num_parameters(self) -> int:
        """Number of trainable parameters."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)


# Names of the tensors through which an encoder layer adds to the residual stream: zeroed in
# the layers `grow_into` adds, so that each new layer starts as the identity (pre-LayerNorm:
# x + attn(norm1(x)) + ff(norm2(...)) with both branches' output projections zero).
_RESIDUAL_OUT = (
    "self_attn.out_proj.weight",
    "self_attn.out_proj.bias",
    "linear2.weight",
    "linear2.bias",
)


def grow_into(model: Localizer, src_state: dict, src_cfg: LocalizerConfig) -> list[str]:
    """Start the (larger) `model` as the same function as the localizer `src_state` of
    size `src_cfg` (function-preserving growth, docs/localizer.md "Growing a model").

    What may grow: `layers` (the layers past the source's start as the identity: their
    attention and feed-forward output projections zero), `ff` (new hidden units: their
    `linear2` input weights zero) and `nsub` (new subsampled samples: their `embed` input
    weights zero). `window`, `nmic`, `width` and `heads` must match (a wider residual stream
    changes every LayerNorm's statistics: no growth keeps the function). Every other new
    entry keeps `model`'s fresh initialization, so the new units can learn. Returns a line
    per grown dimension, for the training log. The model is changed in place; raises
    ValueError naming what cannot grow or shrink."""
    cfg = model.cfg
    for name in ("window", "nmic", "width", "heads"):
        if getattr(cfg, name) != getattr(src_cfg, name):
            raise ValueError(
                f"cannot grow a localizer with {name} {getattr(src_cfg, name)} into one with "
                f"{name} {getattr(cfg, name)}: only layers, ff and nsub may grow"
            )
    for name in ("layers", "ff", "nsub"):
        if getattr(cfg, name) < getattr(src_cfg, name):
            raise ValueError(
                f"cannot grow a localizer with {name} {getattr(src_cfg, name)} into one with "
                f"{name} {getattr(cfg, name)}: growth only adds"
            )
    own = model.state_dict()
    missing = sorted(set(src_state) - set(own))
    if missing:
        raise ValueError(f"source localizer has tensors this model lacks: {missing[:4]}")
    new = {}
    for key, dst in own.items():
        if key not in src_state:  # a layer past the source's layers
            t = dst.clone()
            if key.split(".", 3)[-1] in _RESIDUAL_OUT:
                t.zero_()
            new[key] = t
            continue
        src = src_state[key].to(dtype=dst.dtype, device=dst.device)
        if src.ndim != dst.ndim or any(s > d for s, d in zip(src.shape, dst.shape)):
            raise ValueError(
                f"tensor {key}: source shape {tuple(src.shape)} does not fit {tuple(dst.shape)}"
            )
        t = dst.clone()
        if src.ndim == 2 and src.shape[1] < dst.shape[1]:
            t[:, src.shape[1] :] = 0.0  # new inputs of a Linear: contribute nothing yet
        t[tuple(slice(0, s) for s in src.shape)] = src
        new[key] = t
    model.load_state_dict(new)
    return [
        f"{name} {getattr(src_cfg, name)} -> {getattr(cfg, name)}"
        for name in ("layers", "ff", "nsub")
        if getattr(cfg, name) != getattr(src_cfg, name)
    ]

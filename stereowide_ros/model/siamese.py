"""Siamese feature extractor of Brandao et al. (S4 / S7 / S9).

Exact layer order (fixed: checkpoints depend on it). ``C`` = 3x3 conv (64 ch, padding 1) + BN +
ReLU, ``P`` = 2x2 max pooling with stride 2, ``T`` = stride-2 3x3 transposed conv (64 ch) + BN +
ReLU, ``T*`` = the same transposed conv without BN and ReLU (the last layer is linear):

    S4: C C P C C T*                      4 conv, 1 pool, 1 transposed conv
    S7: C C C P C C P C C T T*            7 conv, 2 pools, 2 transposed convs
    S9: C C C P C C P C C P C C T T T*    9 conv, 3 pools, 3 transposed convs

The convolutions are split into (poolings + 1) groups, the first group taking the remainder, so the
full-resolution group keeps the most detail. Transposed convs use padding 1 and output_padding 1,
so each exactly doubles the size; inputs are zero-padded (after normalisation, zero = the mean) to
a multiple of 2**poolings and cropped back, so any H x W works.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn
import torch.nn.functional as F

VARIANTS = {"S4": (4, 1), "S7": (7, 2), "S9": (9, 3)}


@dataclass(frozen=True)
class SiameseConfig:
    variant: str = "S7"
    channels: int = 64  # width of the hidden conv layers
    theta: int = 64  # output feature dimension
    in_channels: int = 1  # the network matches grayscale; colour is converted before it

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(
                f"unknown siamese variant {self.variant!r}; expected one of {sorted(VARIANTS)}"
            )
        for name in ("channels", "theta", "in_channels"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")

    @property
    def n_conv(self) -> int:
        return VARIANTS[self.variant][0]

    @property
    def n_pool(self) -> int:
        return VARIANTS[self.variant][1]

    def layer_string(self) -> str:
        groups = _conv_groups(self.n_conv, self.n_pool)
        parts = []
        for i, g in enumerate(groups):
            parts += ["C"] * g
            if i < len(groups) - 1:
                parts.append("P")
        parts += ["T"] * (self.n_pool - 1) + ["T*"]
        return " ".join(parts)


def _conv_groups(n_conv: int, n_pool: int) -> list[int]:
    base, rem = divmod(n_conv, n_pool + 1)
    return [base + rem] + [base] * n_pool


def _block(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)
    )


def _up(cin: int, cout: int, last: bool) -> nn.Module:
    t = nn.ConvTranspose2d(cin, cout, 3, stride=2, padding=1, output_padding=1, bias=last)
    if last:
        return t
    return nn.Sequential(t, nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class SiameseNet(nn.Module):
    """One branch; the same module (shared weights) processes the left and the right image."""

    def __init__(self, config: SiameseConfig) -> None:
        super().__init__()
        self.config = config
        layers: list[nn.Module] = []
        cin = config.in_channels
        groups = _conv_groups(config.n_conv, config.n_pool)
        for gi, g in enumerate(groups):
            for _ in range(g):
                layers.append(_block(cin, config.channels))
                cin = config.channels
            if gi < len(groups) - 1:
                layers.append(nn.MaxPool2d(2, 2))
        for i in range(config.n_pool):
            last = i == config.n_pool - 1
            layers.append(_up(cin, config.theta if last else config.channels, last))
            cin = config.channels
        self.layers = nn.Sequential(*layers)
        self._init_weights()

    def _init_weights(self) -> None:
        # The paper draws all parameters from a normalised Gaussian; He-scaled normal keeps the
        # activations' variance stable through the stack.
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    @property
    def multiple(self) -> int:
        return 2**self.config.n_pool

    def forward(self, x: torch.Tensor, body: Callable | None = None) -> torch.Tensor:
        """x: (B, in_channels, H, W), already normalised. Returns (B, theta, H, W).  ``body``
        replaces ``forward_folded`` in eval mode (model/quantized.py's int8 tower)."""
        if x.dim() != 4 or x.shape[1] != self.config.in_channels:
            raise ValueError(
                f"expected (B, {self.config.in_channels}, H, W) input, got {tuple(x.shape)}"
            )
        h, w = x.shape[-2:]
        m = self.multiple
        ph, pw = (-h) % m, (-w) % m
        if ph or pw:
            x = F.pad(x, (0, pw, 0, ph))
        y = self.layers(x) if self.training else (body or self.forward_folded)(x)
        return y[..., :h, :w]

    def forward_folded(self, x: torch.Tensor) -> torch.Tensor:
        """``self.layers(x)`` in eval mode with each BatchNorm folded into the conv before it.

        BN with running statistics is an affine map per channel, so conv + BN is one conv with
        scaled weights and a bias: the same function up to float rounding, minus one read and write
        of every feature map (~15 % of the branch's time at KITTI size).  Folded on every call
        (microseconds), so it can never serve stale weights after training steps.  No padding or
        cropping here: see forward."""
        for layer in self.layers:
            if not isinstance(layer, nn.Sequential):  # pooling, the linear last layer
                x = layer(x)
                continue
            conv, weight, bias = fold_batchnorm(layer)
            if isinstance(conv, nn.ConvTranspose2d):
                x = F.conv_transpose2d(
                    x, weight, bias, conv.stride, conv.padding, conv.output_padding
                )
            else:
                x = F.conv2d(x, weight, bias, conv.stride, conv.padding)
            x = layer[2](x)
        return x


def fold_batchnorm(block: nn.Sequential) -> tuple[nn.Module, torch.Tensor, torch.Tensor]:
    """(conv, weight, bias) of a conv + BN (+ ReLU) block with the BN's running statistics folded
    into the conv (forward_folded, and model/quantized.py's int8 tower)."""
    conv, bn = block[0], block[1]
    scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
    bias = bn.bias - bn.running_mean * scale
    if conv.bias is not None:
        bias = bias + conv.bias * scale
    if isinstance(conv, nn.ConvTranspose2d):  # weight (in, out, kh, kw)
        return conv, conv.weight * scale[None, :, None, None], bias
    return conv, conv.weight * scale[:, None, None, None], bias


def normalize_image(x: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Per image zero mean, unit std (over all pixels and channels of each batch item)."""
    dims = tuple(range(1, x.dim()))
    mean = x.mean(dim=dims, keepdim=True)
    std = x.std(dim=dims, keepdim=True)
    return (x - mean) / (std + eps)

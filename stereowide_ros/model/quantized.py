"""The siamese towers in int8 on the CPU (``precision: int8``, and ``auto`` on x86 CPUs without
bf16 units).

The towers are ~40 % of a frame, and almost all of it is the 64 -> 64 3x3 convolutions at full
resolution.  Post-training static quantisation of those convolutions (per-output-channel int8
weights, unsigned 8-bit activations after the fused ReLU; torch's quantised kernels: oneDNN or
fbgemm on x86, QNNPACK on ARM) halves their time on an AVX2 CPU at no measurable cost in accuracy
(docs/accuracy.md, Precision).  Kept in fp32 where int8 buys little or costs precision: the first
convolution (one input channel), the pooling-free transposed convolutions and the linear last
layer, whose output is the feature the correlation compares.

The activation scales come from one fp32 pass of the folded tower (``SiameseNet.forward_folded``,
the reference this path is tested against) over a fixed synthetic image: the towers' input is
normalised per image, so their activation ranges hardly depend on the scene (the 99.999th
percentile on the synthetic image is within 0.75-1.1x of the train split's), and every
checkpoint, shipped or trained by a user, gets its scales without a calibration file.  ``MARGIN``
above that percentile keeps clipping rare.
"""

from __future__ import annotations

import platform
import warnings

import torch
import torch.nn.functional as F
from torch import nn

from .siamese import SiameseNet, fold_batchnorm, normalize_image

# quantile of each layer's activations on the calibration image, and the headroom above it
QUANTILE = 0.99999
MARGIN = 1.3
CALIBRATION_SIZE = (256, 320)

_X86 = {"x86_64", "amd64", "i386", "i686"}


def int8_engine() -> str | None:
    """The quantised-kernel engine torch has for this CPU, or None: oneDNN (else fbgemm) on
    x86, QNNPACK on ARM."""
    engines = torch.backends.quantized.supported_engines
    order = ("onednn", "x86", "fbgemm") if platform.machine().lower() in _X86 else ("qnnpack",)
    for name in order:
        if name in engines:
            return name
    return None


def calibration_image(height: int, width: int, seed: int = 0) -> torch.Tensor:
    """(1, 1, H, W) normalised grey image: multi-scale noise with flat patches, edges and a
    saturated block, so the towers' activations see texture, no texture and clipping."""
    g = torch.Generator().manual_seed(seed)
    img = torch.zeros(1, 1, height, width)
    for scale, amp in ((1, 0.35), (3, 0.3), (9, 0.25), (27, 0.2)):
        small = torch.rand(1, 1, height // scale + 2, width // scale + 2, generator=g)
        img += amp * F.interpolate(small, (height, width), mode="bicubic", align_corners=False)
    h4, w4 = height // 4, width // 4
    img[..., :h4, :w4] = img[..., :h4, :w4].mean()  # flat
    img[..., -h4:, -w4:] = img.max()  # saturated
    return normalize_image(img)


class Int8Tower:
    """A ``SiameseNet``'s eval-mode function with its inner 3x3 convolutions in int8.

    Built from the network's current weights; ``stale()`` says when they changed in place
    (training steps, ``load_state_dict``), and the matcher rebuilds then."""

    def __init__(self, net: SiameseNet, engine: str) -> None:
        self.engine = engine
        self.net = net
        self._version = _weights_version(net)
        with torch.inference_mode():
            self.steps = self._build(net)

    def stale(self) -> bool:
        return _weights_version(self.net) != self._version

    def _build(self, net: SiameseNet) -> list:
        x = calibration_image(*CALIBRATION_SIZE)
        m = net.multiple
        x = F.pad(x, (0, (-x.shape[-1]) % m, 0, (-x.shape[-2]) % m))
        x = x.contiguous(memory_format=torch.channels_last)
        steps: list = []
        convs = [i for i, m in enumerate(net.layers) if isinstance(m, nn.Sequential)]
        for i, layer in enumerate(net.layers):
            if not isinstance(layer, nn.Sequential):  # pooling, the linear last layer
                x = layer(x)
                steps.append(("fp32_module" if i == len(net.layers) - 1 else "module", layer))
                continue
            conv, w, b = (
                t.detach() if isinstance(t, torch.Tensor) else t for t in fold_batchnorm(layer)
            )
            transposed = isinstance(conv, nn.ConvTranspose2d)
            if transposed:
                x = torch.relu(
                    F.conv_transpose2d(x, w, b, conv.stride, conv.padding, conv.output_padding)
                )
                steps.append(("fp32_transposed", (w, b, conv)))
            else:
                x = torch.relu(F.conv2d(x, w, b, conv.stride, conv.padding))
            # to 3 significant digits: the calibration's fp32 sums differ in the last bits with
            # the thread count, and an exact scale would carry that into every quantised value
            # (the node's and a tool's outputs then differ in a few pixels)
            scale = float(f"{MARGIN * float(_quantile(x, QUANTILE)) / 255.0:.3g}")
            if not transposed and i != convs[0]:
                steps.append(("int8_conv", self._qconv(conv, w, b, max(scale, 1e-8))))
            elif not transposed:
                steps.append(("fp32_conv", (w, b, conv)))
            # the scale an int8 conv reading this activation quantises it with (where it is not
            # quantised already: after the fp32 first conv)
            steps.append(("scale", max(scale, 1e-8)))
        return steps

    def _qconv(self, conv: nn.Conv2d, w: torch.Tensor, b: torch.Tensor, scale: float):
        import torch.ao.nn.intrinsic.quantized as nniq

        ws = (w.abs().amax(dim=(1, 2, 3)).clamp(min=1e-8) / 127.0).double()
        with _quantized_engine(self.engine), warnings.catch_warnings():
            # torch announces the deprecation of its quantised tensors (issue 184982) on the
            # first creation; the pin (torch < 2.15) keeps them, docs/performance.md says so
            warnings.filterwarnings(
                "ignore", message=".*quantize.*deprecated", category=UserWarning
            )
            qw = torch.quantize_per_channel(
                w.contiguous(), ws, torch.zeros(len(ws), dtype=torch.long), 0, torch.qint8
            )
            q = nniq.ConvReLU2d(
                conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding
            )
            q.set_weight_bias(qw, b)
        q.scale, q.zero_point = scale, 0
        return q

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """Same contract as ``SiameseNet.forward_folded``: x already padded to a multiple of
        ``net.multiple``; fp32 features out."""
        with _quantized_engine(self.engine), warnings.catch_warnings():
            warnings.filterwarnings(
                "ignore", message=".*quantize.*deprecated", category=UserWarning
            )
            scale = None
            for kind, obj in self.steps:
                if kind == "scale":
                    scale = obj
                elif kind == "int8_conv":
                    if not x.is_quantized:
                        x = torch.quantize_per_tensor(x, scale, 0, torch.quint8)
                    x = obj(x)
                elif kind == "module":
                    x = obj(x)  # max pooling runs on quantised tensors too
                else:
                    if x.is_quantized:
                        x = x.dequantize()
                    if kind == "fp32_module":
                        x = obj(x)
                    elif kind == "fp32_conv":
                        w, b, conv = obj
                        x = torch.relu(F.conv2d(x, w, b, conv.stride, conv.padding))
                    else:
                        w, b, conv = obj
                        x = torch.relu(
                            F.conv_transpose2d(
                                x, w, b, conv.stride, conv.padding, conv.output_padding
                            )
                        )
            return x.dequantize() if x.is_quantized else x


def _quantile(x: torch.Tensor, q: float) -> torch.Tensor:
    v = x.reshape(-1)
    return v.kthvalue(max(1, int(v.numel() * q))).values


def _weights_version(net: nn.Module) -> tuple:
    # in-place updates (optimiser steps, load_state_dict's copy_) bump a tensor's _version;
    # tensors made under inference_mode have none (and cannot be trained): their storage then
    return tuple(_version(t) for t in list(net.parameters()) + list(net.buffers()))


def _version(t: torch.Tensor) -> tuple[int, int]:
    try:
        return (t.data_ptr(), t._version)
    except RuntimeError:  # "Inference tensors do not track version counter"
        return (t.data_ptr(), -1)


class _quantized_engine:
    """torch.backends.quantized.engine set for a block and restored after it (the setting is
    process-wide; the quantised kernels read it when they run)."""

    def __init__(self, engine: str) -> None:
        self.engine = engine

    def __enter__(self) -> None:
        self.saved = torch.backends.quantized.engine
        if self.saved != self.engine:
            torch.backends.quantized.engine = self.engine

    def __exit__(self, *exc) -> None:
        if torch.backends.quantized.engine != self.saved:
            torch.backends.quantized.engine = self.saved

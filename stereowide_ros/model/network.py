"""The network: siamese features + correlation (the cost volume, or its per-pixel peak).

The readout that turns scores into disparities lives in model/readout.py; its names are imported
here too, where earlier versions defined them."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from .correlation import (
    LearnedCorrelation,
    inner_product,
    inner_product_peak,
    inner_product_sparse,
    learned_fast,
    learned_peak,
    learned_reference,
    learned_sparse,
)
from .readout import (  # noqa: F401 - re-exported: callers import them from here
    INVALID,
    SUBPIXEL_STEP,
    Readout,
    ReadoutConfig,
    lr_consistent,
    mask_left_border,
    native_peak,
    readout,
    readout_from_peak,
    right_disparity,
)
from .sgm import PRECISIONS
from .siamese import SiameseConfig, SiameseNet

CORRELATIONS = ("inner", "learned")


@dataclass(frozen=True)
class NetworkConfig:
    siamese: SiameseConfig = field(default_factory=SiameseConfig)
    correlation: str = "learned"

    def __post_init__(self) -> None:
        if self.correlation not in CORRELATIONS:
            raise ValueError(
                f"unknown correlation {self.correlation!r}; expected one of {CORRELATIONS}"
            )

    @property
    def name(self) -> str:
        """``S7-learned``; a width other than the paper's 64 / 64 is part of the name
        (``S7-learned-c32t16``), so logs and tables tell the slim networks apart."""
        base = f"{self.siamese.variant}-{self.correlation}"
        width = (self.siamese.channels, self.siamese.theta)
        return base if width == (64, 64) else f"{base}-c{width[0]}t{width[1]}"


@dataclass(frozen=True)
class InferenceConfig:
    """How the cost volume is computed at inference (nothing but ``border_context`` changes
    results beyond float rounding)."""

    memory_budget_mb: float = 512.0  # row-chunk budget of the learned correlation's hidden layer
    use_compile: bool = True  # torch.compile the fused kernel (eager fallback if no compiler)
    # CPU: the C kernels of model/native/corr_kernel.c first (built on first use)
    native_kernel: bool = True
    # the network's arithmetic: fp32, bf16 (oneDNN on AMX / AVX-512 BF16; fp16 or bf16 autocast on
    # CUDA), int16 (fp32 features, the learned correlation's C kernel in int16 with exact int32
    # sums), int8 (the towers' inner convolutions in int8, model/quantized.py, and the int16
    # correlation; CPU only), or auto = bf16 features where the CPU has bf16 units, int8 towers
    # on other x86 CPUs, half precision on CUDA, and the int16 correlation where the C kernel is
    # an x86 AVX2 / AVX-512 build other than the AMX one (int16_correlation), else fp32.  With
    # bf16 the learned correlation takes bf16 inputs with fp32 accumulation where the CPU has
    # AMX-BF16 (docs/design.md); the scores and the readout are fp32.
    precision: str = "auto"
    # px of each image mirrored around it before the siamese towers (and cropped from their
    # features): at the border the towers see image-like context instead of zero padding, as in
    # training's crops.  The one field here that changes results (chosen on the train split:
    # docs/accuracy.md, "Image borders")
    border_context: int = 16

    def __post_init__(self) -> None:
        if not 0 <= self.border_context <= 256:
            raise ValueError(f"border_context must be in 0..256, got {self.border_context}")
        if self.memory_budget_mb <= 0:
            raise ValueError(f"memory_budget_mb must be > 0, got {self.memory_budget_mb}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"unknown precision {self.precision!r}; expected one of {PRECISIONS}")


def cpu_has_bf16() -> bool:
    """AMX-BF16 or AVX-512 BF16 on this CPU (the flags the kernels' choice reads, read once;
    False where /proc/cpuinfo cannot be read, and under a STEREOWIDE_ISA variant that needs
    neither: isa.usable_flags)."""
    from .native import isa

    return bool(isa.usable_flags() & {"amx_bf16", "avx512_bf16"})


def autocast_dtype(precision: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype of the features for ``precision`` on ``device`` (None = fp32)."""
    if precision in ("fp32", "int16", "int8"):
        return None
    if device.type == "cuda":
        # bf16 asked for explicitly where the GPU supports it, else fp16 (half precision)
        if precision == "bf16" and torch.cuda.is_bf16_supported():
            return torch.bfloat16
        return torch.float16
    if precision == "bf16":
        return torch.bfloat16  # also without bf16 units: correct, only slower (emulated)
    return torch.bfloat16 if cpu_has_bf16() else None


def int8_features(precision: str, device: torch.device) -> bool:
    """Whether the siamese towers run in int8 (model/quantized.py) for ``precision`` on
    ``device``: ``int8`` on a CPU where torch has a quantised engine, and ``auto`` on x86 CPUs
    without bf16 units (where it was measured: docs/performance.md; bf16 CPUs keep bf16
    features, ARM keeps fp32 until measured there)."""
    if device.type != "cpu" or precision not in ("int8", "auto"):
        return False
    from .quantized import int8_engine

    engine = int8_engine()
    if engine is None:
        return False
    if precision == "int8":
        return True
    return engine != "qnnpack" and not cpu_has_bf16()


def int16_correlation(precision: str, device: torch.device) -> bool:
    """Whether the learned correlation's C kernel runs in int16 for ``precision`` on ``device``:
    ``int16`` on the CPU, and ``auto`` where the kernel variant has a native 16-bit multiply-add
    (native/corr.py, INT16_VARIANTS) and the bf16 AMX kernel cannot run (not an AMX build, no tile
    state, STEREOWIDE_BF16_KERNEL=0), so that auto's bf16 features never take the slower fp32
    kernel: on a CPU with AVX-512 BF16 but no AMX (AMD Zen 4) auto pairs bf16 features with the
    int16 correlation on their exact fp32 upcast; without bf16 units the features stay fp32.  (A
    network with more than 128 hidden channels on AMX still takes the fp32 kernel: the bf16 one
    cannot hold it, and this rule does not know the network.)"""
    if device.type != "cpu" or precision not in ("int16", "int8", "auto"):
        return False
    if precision in ("int16", "int8"):
        return True
    from .native import corr as native_corr

    return native_corr.int16_is_fast() and not native_corr.bf16_kernel_usable()


def arithmetic(
    precision: str, device: torch.device, native_kernel: bool = True, learned: bool = True
) -> str:
    """What a matcher with ``precision`` really computes in on ``device``: the features' ``bf16``
    / ``fp16`` or ``fp32``, then ``+int16`` where the learned correlation's C kernel runs in int16
    (only with a learned correlation, ``native_kernel`` on and the kernel library built): ``fp32``,
    ``int16`` (fp32 features, int16 correlation), ``bf16``, ``bf16+int16``, ``fp16``, ``int8``
    (int8 towers, fp32 correlation), ``int8+int16``."""
    dtype = autocast_dtype(precision, device)
    features = {None: "fp32", torch.bfloat16: "bf16", torch.float16: "fp16"}[dtype]
    if int8_features(precision, device):
        features = "int8"
    if learned and native_kernel and int16_correlation(precision, device):
        from .native import corr as native_corr

        if native_corr.library() is not None:
            return "int16" if features == "fp32" else f"{features}+int16"
    return features


class StereoNetwork(nn.Module):
    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        self.config = config
        self.features = SiameseNet(config.siamese)
        self.corr = (
            LearnedCorrelation(config.siamese.theta) if config.correlation == "learned" else None
        )

    def cost_volume(
        self,
        fl: torch.Tensor,
        fr: torch.Tensor,
        max_disp: int,
        offset: int = 0,
        inference: InferenceConfig | None = None,
        reference: bool = False,
    ) -> torch.Tensor:
        """(B, D+1, H, W) scores; ``reference`` selects the slow materialised-Psi path."""
        inference = inference or InferenceConfig()
        if self.corr is None:
            return inner_product(
                fl,
                fr,
                max_disp,
                offset,
                inference.use_compile,
                inference.memory_budget_mb,
                inference.native_kernel,
            )
        if reference:
            return learned_reference(fl, fr, max_disp, self.corr, offset)
        return learned_fast(
            fl,
            fr,
            max_disp,
            self.corr,
            offset,
            inference.memory_budget_mb,
            inference.use_compile,
            inference.native_kernel,
            inference.native_kernel and int16_correlation(inference.precision, fl.device),
        )

    def cost_peak(
        self,
        fl: torch.Tensor,
        fr: torch.Tensor,
        max_disp: int,
        inference: InferenceConfig | None = None,
    ):
        """(best, argmax, logsumexp) of the masked volume per pixel, each (B, H, W), straight from
        the C kernels without storing the volume; None where they cannot serve (not CPU float32
        inference, ``native_kernel`` off, no compiler): then cost_volume + readout."""
        inference = inference or InferenceConfig()
        if not inference.native_kernel:
            return None
        if self.corr is None:
            return inner_product_peak(fl, fr, max_disp, inference.memory_budget_mb)
        return learned_peak(
            fl,
            fr,
            max_disp,
            self.corr,
            inference.memory_budget_mb,
            int16_correlation(inference.precision, fl.device),
        )

    def sparse_scores(self, fl, fr, max_disp, bi, yi, xi, offset=0) -> torch.Tensor:
        if self.corr is None:
            return inner_product_sparse(fl, fr, max_disp, bi, yi, xi, offset)
        return learned_sparse(fl, fr, max_disp, self.corr, bi, yi, xi, offset)

"""Command-line flags the tools share (stereowide-bag process, stereowide-eval): the features'
precision and the regularisation's settings, written once, with the node's defaults (the node's
NodeParams take theirs from SgmConfig / InferenceConfig too).  No torch, no rclpy."""

from __future__ import annotations

import argparse
import math

from .model.sgm import PRECISIONS, SgmConfig

SGM_DEFAULTS = SgmConfig()
PRECISION_DEFAULT = "auto"  # InferenceConfig's and the node's default


def nonneg_float(text: str) -> float:
    v = float(text)
    if not math.isfinite(v) or v < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return v


def add_precision_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--precision",
        choices=PRECISIONS,
        default=PRECISION_DEFAULT,
        help="arithmetic of the siamese features: fp32, bf16 or auto (bf16 where the CPU has bf16 "
        "units, "
        f"half precision on CUDA; default {PRECISION_DEFAULT}, as the node)",
    )


def add_sgm_arguments(p: argparse.ArgumentParser) -> None:
    """--sgm-p1 / --sgm-p2 / --sgm-paths / --sgm-p2-gradient / --fill-holes (see sgm_config)."""
    d = SGM_DEFAULTS
    p.add_argument(
        "--sgm-p1",
        type=nonneg_float,
        default=d.p1,
        help=f"SGM: penalty of a 1 px disparity step, network score units (default {d.p1:g}, as "
        "the node)",
    )
    p.add_argument(
        "--sgm-p2",
        type=nonneg_float,
        default=d.p2,
        help=f"SGM: penalty of larger steps, >= --sgm-p1 (default {d.p2:g}, as the node)",
    )
    p.add_argument(
        "--sgm-paths",
        type=int,
        choices=(4, 8),
        default=d.paths,
        help=f"SGM: aggregation directions (default {d.paths}, as the node)",
    )
    p.add_argument(
        "--sgm-p2-gradient",
        type=nonneg_float,
        default=d.p2_gradient,
        help="SGM: P2 / (1 + G * |intensity step|) across edges, 0 = constant (default "
        f"{d.p2_gradient:g})",
    )
    p.add_argument(
        "--fill-holes",
        action=argparse.BooleanOptionalAction,
        default=d.fill_holes,
        help=f"SGM: filled pixels count as valid output (default {d.fill_holes}, as the node)",
    )


def sgm_config(a: argparse.Namespace) -> SgmConfig:
    """The SgmConfig of add_sgm_arguments' flags (ValueError for inconsistent ones, e.g. P2 <
    P1)."""
    return SgmConfig(
        p1=a.sgm_p1,
        p2=a.sgm_p2,
        paths=a.sgm_paths,
        p2_gradient=a.sgm_p2_gradient,
        fill_holes=a.fill_holes,
    )

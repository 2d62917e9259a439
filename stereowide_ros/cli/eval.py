"""``stereowide-eval``: the flags of evaluation/evaluate.py's EvalConfig and its report."""

from __future__ import annotations

import argparse
import logging
import re
import sys
from pathlib import Path
from typing import Sequence

from ..data.datasets import DatasetError
from ..evaluation.evaluate import (
    NODE_DEFAULTS,
    NODE_READOUT,
    EvalConfig,
    EvalError,
    run,
)
from ..model.checkpoint import CheckpointError
from ..model.memory import reuse_freed_memory
from ..model.native import kernels as native_kernels
from ..model.native.isa import IsaError
from ..model.sgm import REFINES
from ..pipeline.params import PROFILE_NAMES, profile_defaults
from .args import (
    add_param_arguments,
    add_precision_argument,
    add_sgm_arguments,
    given_flags,
    sgm_config,
    with_profile,
)
from .errors import OneLineParser, fail


# the profile's parameters that stereowide-eval has flags for (weights: --checkpoint)
PROFILE_FLAGS = ("subpixel", "downscale", "confidence_threshold", "precision")


def config_from_args(a: argparse.Namespace, given: frozenset[str] = frozenset()) -> EvalConfig:
    """The EvalConfig of parsed ``stereowide-eval`` flags; ``given``: the flags set explicitly,
    which override ``--profile``'s values."""
    vals = with_profile(
        {k: getattr(a, k) for k in PROFILE_FLAGS}, a.profile, set(given), PROFILE_FLAGS
    )
    a = argparse.Namespace(**{**vars(a), **vals})
    checkpoints = tuple(a.checkpoint)
    weights = profile_defaults(a.profile).weights
    if not checkpoints and weights and not a.no_default:
        checkpoints = (weights,)  # the profile's network in place of the shipped default
    if not 0.0 <= a.confidence_threshold <= 1.0:
        raise EvalError(
            f"--confidence-threshold must be in [0, 1], got {a.confidence_threshold:g}"
        )
    try:
        sgm = sgm_config(a)
    except ValueError as exc:  # e.g. --sgm-p2 below --sgm-p1: one line, exit 2
        raise EvalError(str(exc)) from exc
    return EvalConfig(
        split=a.split,
        data_root=a.data_root,
        checkpoints=checkpoints,
        default_weights=not a.no_default,
        sgbm=a.sgbm,
        max_disparity=a.max_disparity,
        device=a.device,
        out=a.out,
        subpixel=a.subpixel,
        lr_check=a.lr_check,
        confidence_threshold=a.confidence_threshold,
        refine=a.refine,
        sgm=sgm,
        precision=a.precision,
        downscale=a.downscale,
        border_context=a.border_context,
        images=not a.no_images,
        use_compile=not a.no_compile,
    )


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog="stereowide-eval",
        description="Evaluate network checkpoints and OpenCV SGBM on a split; writes results.md "
        "(the paper's table layout), results.json and per-frame pictures.",
    )
    p.add_argument(
        "--split", required=True, help="split file listing <folder>/<frame or scene> entries"
    )
    p.add_argument(
        "--data-root",
        default=None,
        help="data folder the split entries are relative to (default: the split folder's parent)",
    )
    p.add_argument(
        "--checkpoint",
        action="append",
        default=[],
        metavar="PATH[:LABEL]",
        help="network checkpoint to evaluate (repeatable); LABEL defaults to its architecture, "
        "e.g. S7-learned",
    )
    p.add_argument(
        "--no-default",
        action="store_true",
        help="without --checkpoint, do not evaluate the shipped default weights",
    )
    p.add_argument(
        "--sgbm",
        choices=("none", "defaults", "tuned", "both"),
        default="both",
        help="OpenCV SGBM baselines: stereo_image_proc's defaults, a tuned setting, both or none "
        "(default: both)",
    )
    p.add_argument(
        "--max-disparity",
        type=int,
        default=None,
        help="search range D for every frame (default: the dataset's published range, see "
        "SEARCH_RANGES)",
    )
    p.add_argument(
        "--device",
        default="cpu",
        type=_device,
        help="torch device for the networks: cpu, cuda, cuda:N or auto (default: cpu)",
    )
    p.add_argument(
        "--out",
        default="runs/eval",
        help="output folder for results.md, results.json and pictures (default: runs/eval)",
    )
    p.add_argument(
        "--subpixel",
        action=argparse.BooleanOptionalAction,
        default=NODE_DEFAULTS.subpixel,
        help="networks: sub-pixel disparities (SGM: the parabola on its aggregated cost, "
        "smoothed along the surface; raw: the parabola on the scores); default "
        f"{NODE_DEFAULTS.subpixel}, as the node",
    )
    p.add_argument(
        "--lr-check",
        action=argparse.BooleanOptionalAction,
        default=NODE_READOUT.lr_check,
        help="networks, raw readout (refine none): left-right consistency check, invalidating "
        "failures "
        f"(default {NODE_READOUT.lr_check}, as the node; SGM always runs its own)",
    )
    p.add_argument(
        "--profile",
        choices=PROFILE_NAMES,
        default="accurate",
        help="networks: the node's profile (its weights, downscale, sub-pixel, confidence "
        "threshold, precision); the flags given explicitly override it (default accurate)",
    )
    p.add_argument(
        "--confidence-threshold",
        type=float,
        default=NODE_DEFAULTS.confidence_threshold,
        help="networks: invalidate pixels whose confidence is lower (default "
        f"{NODE_DEFAULTS.confidence_threshold:g}, as the node; 0 publishes every valid pixel)",
    )
    p.add_argument(
        "--refine",
        choices=(*REFINES, "both"),
        default="both",
        help="networks: raw argmax (none), semi-global matching on the network's cost (sgm), or "
        "both "
        "as two methods per checkpoint (default both)",
    )
    add_sgm_arguments(p)
    add_precision_argument(p)
    add_param_arguments(p, ["border_context"])
    p.add_argument(
        "--downscale",
        type=int,
        choices=range(1, 9),
        default=1,
        metavar="{1..8}",
        help="networks: match at 1/N resolution and scale back, as the node's downscale (default "
        "1)",
    )
    p.add_argument("--no-images", action="store_true", help="do not write per-frame pictures")
    p.add_argument(
        "--no-compile",
        action="store_true",
        help="networks: eager learned correlation instead of torch.compile (no compile wait; for "
        "small runs)",
    )
    return p


def _device(text: str) -> str:
    """--device's check at parse time (a bad name is a usage error, exit 2, not a traceback)."""
    if text in ("cpu", "auto", "cuda") or re.fullmatch(r"cuda:\d+", text):
        return text
    raise argparse.ArgumentTypeError(f"expected cpu, cuda, cuda:N or auto, got {text!r}")


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    given = frozenset(given_flags(parser, argv))
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    reuse_freed_memory()  # frame n + 1 reuses frame n's pages (memory.py)
    try:
        # which kernel variant each stage runs (a fallback is logged at WARN as it loads)
        print(native_kernels.header(), file=sys.stderr)
        cfg = config_from_args(args, given)
        _, _, report = run(cfg)
    except (DatasetError, CheckpointError, EvalError, OSError, IsaError) as exc:
        return fail("stereowide-eval", exc)
    print(report)
    print(f"wrote {Path(cfg.out) / 'results.md'} and results.json", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``stereowide-eval``: the flags of evaluation/evaluate.py's EvalConfig and its report."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Sequence

from ..data.datasets import DatasetError
from ..evaluation.evaluate import (
    PARAMETER_FIELDS,
    EvalConfig,
    EvalError,
    run,
)
from ..model.checkpoint import CheckpointError
from ..model.memory import reuse_freed_memory
from ..model.native import kernels as native_kernels
from ..model.native.isa import IsaError
from ..pipeline.params import profile_defaults
from .args import (
    add_config_flags,
    add_param_arguments,
    add_precision_argument,
    add_sgm_arguments,
    config_values,
    given_flags,
    sgm_config,
    with_profile,
)
from .errors import OneLineParser, fail


# the profile's parameters that stereowide-eval has flags for (weights: --checkpoint)
PROFILE_FLAGS = (
    "subpixel",
    "downscale",
    "confidence_threshold",
    "softmax_threshold",
    "precision",
)


def config_from_args(a: argparse.Namespace, given: frozenset[str] = frozenset()) -> EvalConfig:
    """The EvalConfig of parsed ``stereowide-eval`` flags; ``given``: the flags set explicitly,
    which override ``--profile``'s values."""
    values = config_values(EvalConfig, a, skip=PARAMETER_FIELDS)
    values.update(
        precision=a.precision, border_context=a.border_context, range_guard=a.range_guard
    )
    values = with_profile(values, a.profile, set(given), PROFILE_FLAGS)
    weights = profile_defaults(a.profile).weights
    if not values["checkpoints"] and weights and values["default_weights"]:
        values["checkpoints"] = (weights,)  # the profile's network in place of the shipped default
    for name in ("confidence_threshold", "softmax_threshold"):
        if not 0.0 <= values[name] <= 1.0:
            flag = "--" + name.replace("_", "-")
            raise EvalError(f"{flag} must be in [0, 1], got {values[name]:g}")
    try:
        sgm = sgm_config(a)
    except ValueError as exc:  # e.g. --sgm-p2 below --sgm-p1: one line, exit 2
        raise EvalError(str(exc)) from exc
    return EvalConfig(**values, sgm=sgm)


def build_parser() -> argparse.ArgumentParser:
    """The ``stereowide-eval`` flags: one per EvalConfig field (from its metadata), then the node
    parameters' (the parameter table's) for the fields those set."""
    p = OneLineParser(
        prog="stereowide-eval",
        description="Evaluate network checkpoints and OpenCV SGBM on a split; writes results.md "
        "(the paper's table layout), results.json and per-frame pictures.",
    )
    add_config_flags(p, EvalConfig, skip=PARAMETER_FIELDS)
    add_sgm_arguments(p)
    add_precision_argument(p)
    add_param_arguments(p, ["border_context", "range_guard"])
    return p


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

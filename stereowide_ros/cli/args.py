"""Command-line flags made from the node's parameter table (pipeline.PARAMETERS): the same names,
defaults, ranges, choices and descriptions in stereowide-bag and stereowide-eval as in the node.
No torch, no rclpy."""

from __future__ import annotations

import argparse
import math
from dataclasses import replace
from typing import Iterable

from ..model.sgm import SgmConfig
from ..pipeline.params import BY_NAME, NodeParams, ParamSpec

SGM_PARAMETERS = ("sgm_p1", "sgm_p2", "sgm_paths", "sgm_p2_gradient", "fill_holes")


def nonneg_float(text: str) -> float:
    v = float(text)
    if not math.isfinite(v) or v < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return v


def _converter(spec: ParamSpec):
    """int / float parsing with the table's range, as argparse ``type``."""

    def convert(text: str):
        try:
            v = spec.type(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a{'n int' if spec.type is int else ' number'}")
        problem = spec.problem(v)
        if problem:
            raise argparse.ArgumentTypeError(problem)
        return v

    convert.__name__ = spec.type.__name__  # argparse names the type in its messages
    return convert


def add_param_arguments(p: argparse.ArgumentParser, names: Iterable[str]) -> None:
    """One flag per named node parameter: ``--<flag>`` (``--<flag>/--no-<flag>`` for booleans),
    stored under the parameter's name."""
    for name in names:
        spec = BY_NAME[name]
        if spec.flag is None:
            raise ValueError(f"{name} is a node-only parameter")
        default = spec.default
        shown = str(default).lower() if isinstance(default, bool) else repr(default)
        help_text = spec.description.replace("%", "%%") + f" (default {shown}, as the node)"
        kw: dict = {"dest": name, "default": default, "help": help_text}
        if spec.type is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif spec.choices:
            kw["choices"] = spec.choices
        elif spec.type in (int, float):
            kw["type"] = _converter(spec)
            if spec.range is not None:
                kw["metavar"] = "{" + spec.allowed().replace("`", "") + "}"
        p.add_argument(f"--{spec.flag}", **kw)


def add_precision_argument(p: argparse.ArgumentParser) -> None:
    add_param_arguments(p, ["precision"])


def add_sgm_arguments(p: argparse.ArgumentParser) -> None:
    """--sgm-p1 / --sgm-p2 / --sgm-paths / --sgm-p2-gradient / --[no-]fill-holes (see
    sgm_config)."""
    add_param_arguments(p, SGM_PARAMETERS)


def sgm_config(a: argparse.Namespace) -> SgmConfig:
    """The SgmConfig of add_sgm_arguments' flags, by the node's own rule (NodeParams.sgm_config;
    ValueError for inconsistent ones, e.g. P2 < P1)."""
    return replace(
        NodeParams(), **{name: getattr(a, name) for name in SGM_PARAMETERS}
    ).sgm_config()

"""``stereowide-train`` (also under ``torchrun ... -m stereowide_ros.cli.train``): the flags of
training/train.py's TrainConfig, one per field, from its metadata."""

from __future__ import annotations

import argparse
import logging
import os

from ..data.datasets import DatasetError
from ..model.checkpoint import CheckpointError
from ..training.train import (
    ConfigError,
    TrainConfig,
    TrainError,
    train,
)
from .args import add_config_flags, config_values
from .errors import OneLineParser, fail


def build_parser() -> argparse.ArgumentParser:
    """The ``stereowide-train`` flags, one per ``TrainConfig`` field (from its metadata)."""
    ap = OneLineParser(
        prog="stereowide-train",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_config_flags(ap, TrainConfig)
    return ap


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The ``TrainConfig`` of parsed ``stereowide-train`` flags."""
    return TrainConfig(**config_values(TrainConfig, args))


def main(argv: list[str] | None = None) -> int:
    """Bad flags, data or checkpoints: one line naming them, exit code 2 (cli/errors.py), before
    anything is written."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    try:
        res = train(config_from_args(args))
    except (ConfigError, DatasetError, CheckpointError, TrainError) as exc:
        return fail("stereowide-train", exc)
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"done: {res.step} steps, checkpoint {res.checkpoint}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

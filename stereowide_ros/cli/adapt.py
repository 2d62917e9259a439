"""``stereowide-adapt``: the flags of training/adapt.py's AdaptConfig, one per field, from its
metadata (pipeline/flags.py), and the source's own."""

from __future__ import annotations

import argparse
import logging
import os
from dataclasses import replace
from pathlib import Path

from ..model.checkpoint import (
    CheckpointError,
    read_checkpoint,
)
from ..training.adapt import __doc__ as ADAPT_DOC
from ..training.adapt import (
    AdaptConfig,
    AdaptError,
    adapt,
)
from ..training.adapt_source import SourceError, read_source
from .args import add_config_flags, config_values
from .errors import OneLineParser, fail


def build_parser() -> argparse.ArgumentParser:
    """SRC, the flags of AdaptConfig's fields (one each, from their metadata), then the source's
    own: its camera's D, how many frames, a bag's topics."""
    from ..bag.io import BagTopics

    t = BagTopics()
    ap = OneLineParser(
        prog="stereowide-adapt",
        description=ADAPT_DOC,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("src", metavar="SRC", help="rosbag2 bag, or a folder with left/ and right/")
    add_config_flags(ap, AdaptConfig)
    ap.add_argument(
        "--max-disparity", type=int, default=128, help="D of the source's camera (default 128)"
    )
    ap.add_argument(
        "--max-frames", type=int, default=64, help="at most this many frames, evenly spread"
    )
    for flag, name, what in (
        ("left-topic", "left_image", "left rectified image topic"),
        ("right-topic", "right_image", "right rectified image topic"),
    ):
        ap.add_argument(
            f"--{flag}",
            dest=name,
            default=getattr(t, name),
            metavar="TOPIC",
            help=f"bag source: {what} (default {getattr(t, name)})",
        )
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")

    try:
        cfg = AdaptConfig(**config_values(AdaptConfig, args))
        if not 1 <= args.max_disparity <= 1024:
            raise AdaptError(f"--max-disparity must be in 1..1024, got {args.max_disparity}")
        out = Path(cfg.out)
        if out.exists():
            raise AdaptError(f"refusing to overwrite existing {out}; choose a new --out")
        if not out.parent.is_dir():
            raise AdaptError(f"--out: folder {out.parent} does not exist")
        if cfg.weights is not None:
            read_checkpoint(cfg.weights)  # a bad file is refused before the source is read
        from ..bag.io import BagTopics

        topics = replace(BagTopics(), left_image=args.left_image, right_image=args.right_image)
        frames = read_source(args.src, args.max_disparity, args.max_frames, topics)
        res = adapt(frames, cfg, source=os.path.abspath(args.src))
    except (AdaptError, SourceError, CheckpointError) as exc:
        return fail("stereowide-adapt", str(exc).splitlines()[0])
    print(res.message)
    return 0 if res.written else 1


if __name__ == "__main__":
    raise SystemExit(main())

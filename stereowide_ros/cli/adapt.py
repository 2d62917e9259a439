"""``stereowide-adapt``: the flags of training/adapt.py's AdaptConfig."""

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
from ..model.sgm import PRECISIONS
from ..training.adapt import (
    AdaptConfig,
    AdaptError,
    adapt,
)
from ..training.adapt_source import SourceError, read_source
from .errors import OneLineParser, fail


def build_parser() -> argparse.ArgumentParser:
    from ..bag.io import BagTopics

    d, t = AdaptConfig(out=""), BagTopics()
    ap = OneLineParser(
        prog="stereowide-adapt",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("src", metavar="SRC", help="rosbag2 bag, or a folder with left/ and right/")
    ap.add_argument("--out", required=True, help="adapted checkpoint to write (must not exist)")
    ap.add_argument(
        "--max-disparity", type=int, default=128, help="D of the source's camera (default 128)"
    )
    ap.add_argument(
        "--weights", default=None, help="starting checkpoint (default: the shipped S7 + learned)"
    )
    ap.add_argument(
        "--minutes", type=float, default=d.minutes, help=f"time budget (default {d.minutes:g})"
    )
    ap.add_argument("--max-steps", type=int, default=None, help="stop after this many steps")
    ap.add_argument("--resume", action="store_true", help="continue an interrupted run")
    ap.add_argument(
        "--confidence",
        type=float,
        default=d.confidence,
        help=f"pseudo-label confidence threshold (default {d.confidence:g}, chosen on the "
        "train split)",
    )
    ap.add_argument("--lr", type=float, default=d.lr, help=f"learning rate ({d.lr:g})")
    ap.add_argument(
        "--optimizer",
        choices=("adam", "sgd"),
        default=d.optimizer,
        help="adam, or sgd (momentum 0.9)",
    )
    ap.add_argument("--batch", type=int, default=d.batch, help=f"patches per step ({d.batch})")
    ap.add_argument("--strip", type=int, default=d.strip, help=f"patches per crop ({d.strip})")
    ap.add_argument(
        "--holdout", type=float, default=d.holdout, help=f"held-out share ({d.holdout:g})"
    )
    ap.add_argument("--max-holdout", type=int, default=d.max_holdout, help="most held-out frames")
    ap.add_argument(
        "--eval-every", type=int, default=d.eval_every, help="steps between held-out checks"
    )
    ap.add_argument(
        "--refresh-every",
        type=int,
        default=d.refresh_every,
        help="steps between label refreshes by the adapting model (self-training; 0 = off)",
    )
    ap.add_argument(
        "--train-disparity", type=int, default=d.train_disp, help="training D (default 128)"
    )
    ap.add_argument("--bn", choices=("frozen", "train"), default=d.bn, help="BatchNorm statistics")
    ap.add_argument(
        "--max-frames", type=int, default=64, help="at most this many frames, evenly spread"
    )
    ap.add_argument(
        "--precision",
        choices=PRECISIONS,
        default=d.precision,
        help="arithmetic of the node computation that makes labels and scores",
    )
    ap.add_argument(
        "--cache-dir", default=d.cache_dir, help=f"pseudo-label cache (default {d.cache_dir})"
    )
    ap.add_argument("--seed", type=int, default=d.seed, help="random seed")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument(
        "--force",
        action="store_true",
        help="write the adapted weights even when the guard cannot show they are better "
        "(docs/adaptation.md: what the guard's decisions are worth)",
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
        cfg = AdaptConfig(
            out=args.out,
            weights=args.weights,
            minutes=args.minutes,
            max_steps=args.max_steps,
            lr=args.lr,
            optimizer=args.optimizer,
            batch=args.batch,
            strip=args.strip,
            confidence=args.confidence,
            holdout=args.holdout,
            max_holdout=args.max_holdout,
            eval_every=args.eval_every,
            refresh_every=args.refresh_every,
            train_disp=args.train_disparity,
            bn=args.bn,
            seed=args.seed,
            precision=args.precision,
            cache_dir=args.cache_dir or None,
            resume=args.resume,
            threads=args.threads,
            progress=not args.no_progress,
            force=args.force,
        )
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

"""Choose the strongest OpenCV SGBM setting on the train split: the baseline the node is compared
against (``model/sgbm.py``'s ``tuned()``).

    python experiments/tune_sgbm.py --split ../shared/data/splits/train.txt

Coordinate descent from OpenCV's documented recommendations (block 5, P1 = 8 bs^2, P2 = 32 bs^2,
uniqueness 10, speckle 100 / 2, a 1 px left-right check, MODE_HH): each round varies one setting
at a time over its candidates (mode incl. MODE_SGBM_3WAY, block size, the P1 / P2 factors,
uniqueness, speckle filter, left-right tolerance, prefilter cap), keeps the best, and stops when
a round changes nothing.  The score is ``stereowide-eval``'s headline: the mean over the frames of
> 3 px All after KITTI's background interpolation, each frame searched over its own range
(evaluate.search_range); the time per frame is reported beside it.

What it decided (AMD EPYC Zen 3, 2 cores, OpenCV 4.x): see docs/accuracy.md, "The SGBM baseline".
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import asdict, replace

import numpy as np

from stereowide_ros.data.datasets import load_split
from stereowide_ros.evaluation.evaluate import search_range
from stereowide_ros.evaluation.metrics import bad_pixel_rate, interpolate_background
from stereowide_ros.model.sgbm import SGBMConfig, opencv_recommended, run_sgbm


def with_block(cfg: SGBMConfig, bs: int, f1: int, f2: int) -> SGBMConfig:
    return replace(cfg, block_size=bs, p1=f1 * bs * bs, p2=f2 * bs * bs)


def factors(cfg: SGBMConfig) -> tuple[int, int]:
    bs2 = cfg.block_size * cfg.block_size
    return cfg.p1 // bs2, cfg.p2 // bs2


def candidates(cfg: SGBMConfig) -> dict[str, list[SGBMConfig]]:
    f1, f2 = factors(cfg)
    return {
        "mode": [replace(cfg, mode=m) for m in ("sgbm", "hh", "3way", "hh4")],
        "block": [with_block(cfg, bs, f1, f2) for bs in (3, 5, 7, 9, 11)],
        "penalties": [
            with_block(cfg, cfg.block_size, a, b)
            for a, b in (
                (2, 8),
                (4, 16),
                (8, 32),
                (8, 64),
                (16, 64),
                (24, 96),
                (32, 128),
                (48, 192),
            )
        ],
        "uniqueness": [replace(cfg, uniqueness_ratio=u) for u in (0, 5, 10, 15, 20)],
        "speckle": [
            replace(cfg, speckle_window_size=n, speckle_range=r)
            for n, r in ((0, 0), (50, 2), (100, 2), (200, 2), (100, 4))
        ],
        "lr": [replace(cfg, disp12_max_diff=t) for t in (-1, 0, 1, 2)],
        "prefilter": [replace(cfg, pre_filter_cap=c) for c in (15, 31, 63)],
    }


def score(cfg: SGBMConfig, samples, cache: dict) -> tuple[float, float]:
    """(mean > 3 px All interpolated %, mean seconds per frame), cached per setting."""
    key = tuple(sorted(asdict(cfg).items()))
    if key not in cache:
        errs, secs = [], []
        for s in samples:
            t0 = time.perf_counter()
            pred = run_sgbm(s.left, s.right, cfg, search_range(s.name))
            secs.append(time.perf_counter() - t0)
            errs.append(bad_pixel_rate(interpolate_background(pred), s.disparity, 3.0))
        cache[key] = (float(np.mean(errs)), float(np.mean(secs)))
    return cache[key]


def describe(cfg: SGBMConfig) -> str:
    f1, f2 = factors(cfg)
    return (
        f"mode {cfg.mode}, block {cfg.block_size}, P1 {f1}bs2, P2 {f2}bs2, uniqueness "
        f"{cfg.uniqueness_ratio}, speckle {cfg.speckle_window_size}/{cfg.speckle_range}, "
        f"disp12MaxDiff {cfg.disp12_max_diff}, prefilter {cfg.pre_filter_cap}"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--split", required=True, help="split file to choose on (train)")
    ap.add_argument("--data-root", default=None, help="data folder (default: the split's parent)")
    ap.add_argument("--rounds", type=int, default=3, help="at most this many descent rounds")
    args = ap.parse_args(argv)
    samples = load_split(args.split, args.data_root)
    cache: dict = {}
    best = opencv_recommended()  # the descent starts from OpenCV's documented setting
    err, sec = score(best, samples, cache)
    print(f"start: {err:.2f} % in {sec * 1e3:.0f} ms/frame: {describe(best)}", flush=True)
    for rnd in range(args.rounds):
        changed = False
        for name in candidates(best):
            # each setting's candidates around the best so far, not the round's start
            for cfg in candidates(best)[name]:
                e, t = score(cfg, samples, cache)
                print(f"  round {rnd + 1} {name}: {e:.2f} % {t * 1e3:5.0f} ms  {describe(cfg)}")
                # lower error wins; at equal error (to 0.005 points) the faster one
                if e < err - 0.005 or (abs(e - err) <= 0.005 and t < sec and cfg != best):
                    best, err, sec, changed = cfg, e, t, True
            print(f"round {rnd + 1} after {name}: {err:.2f} %: {describe(best)}", flush=True)
        if not changed:
            break
    print(
        f"\nbest on {args.split}: {err:.2f} % > 3 px All (interpolated), {sec * 1e3:.0f} ms "
        f"per frame: {describe(best)}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

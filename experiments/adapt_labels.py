"""Pseudo-label quality per confidence threshold on a split with GT (choose the threshold on the
train split only): for every frame the node's ``refine: sgm`` output (left-right check, no filled
pixels, the shipped defaults), then for each threshold the labels' density (% of all pixels) and
their own > 3 px error against the GT over the labelled GT pixels.  Also prints each frame's
GT-free score (training/self_score.py) beside the node output's GT error, to see that the two
agree.

A finished experiment (commit 6f0dc6e).  It decided stereowide-adapt's default confidence
threshold, 0.3: 43 % of the pixels labelled, 0.62 % of the labels > 3 px off (0.2: 1.4x the
density at 3x the error; 0.4: half the density); and it showed that the GT-free score ranks the
frames as their GT error does.  docs/adaptation.md, "Choosing the confidence threshold (train
split)", has the table.

    .venv/bin/python experiments/adapt_labels.py --split ../shared/data/splits/train.txt

Node outputs are cached in --cache (runs/adapt/cache), as stereowide-adapt caches them.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from stereowide_ros.data.datasets import load_split
from stereowide_ros.evaluation.evaluate import search_range
from stereowide_ros.model.matcher import StereoMatcher
from stereowide_ros.evaluation.metrics import bad_pixel_rate, interpolate_background
from stereowide_ros.model.network import InferenceConfig
from stereowide_ros.training.pseudo_labels import (
    LabelCache,
    cached_node_output,
    label_quality,
    labels_from,
)
from stereowide_ros.training.self_score import frame_score
from stereowide_ros.training.train import params_digest

ROOT = Path(__file__).resolve().parents[1]
THRESHOLDS = (0.0, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--split",
        default=str(ROOT.parent / "shared" / "data" / "splits" / "train.txt"),
        help="split file with GT",
    )
    ap.add_argument("--weights", default=None, help="checkpoint (default: the shipped one)")
    ap.add_argument("--cache", default=str(ROOT / "runs" / "adapt" / "cache"), help="cache dir")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--json", default=None, help="also write the figures here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    matcher = StereoMatcher.from_checkpoint(
        args.weights, inference=InferenceConfig(use_compile=False, precision="auto")
    )
    digest = params_digest(matcher.model)
    cache = LabelCache(args.cache)
    rows = {}
    for s in load_split(args.split):
        t0 = time.perf_counter()
        d = search_range(s.name)
        out = cached_node_output(matcher, cache, digest, s.left, s.right, d)
        node = np.where(out.valid, out.disparity, np.nan)
        rows[s.name] = {
            "D": d,
            "seconds": time.perf_counter() - t0,
            "node_err3_interp": bad_pixel_rate(interpolate_background(node), s.disparity, 3.0),
            "score": frame_score(s.left, s.right, node),
            "thresholds": {
                str(t): label_quality(labels_from(out, t), s.disparity) for t in THRESHOLDS
            },
        }
        print(s.name, json.dumps(rows[s.name]["score"]), f"{rows[s.name]['seconds']:.1f}s")
    print("\n| threshold | mean density % | mean > 3 px error of the labels % |")
    print("|---:|---:|---:|")
    for t in THRESHOLDS:
        q = [r["thresholds"][str(t)] for r in rows.values()]
        print(
            f"| {t:g} | {np.mean([x['density'] for x in q]):.1f} | "
            f"{np.nanmean([x['err3'] for x in q]):.2f} |"
        )
    print("\n| frame | D | node > 3 px (interp) | confirmed % | LR % | photo |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, r in rows.items():
        sc = r["score"]
        print(
            f"| {name} | {r['D']} | {r['node_err3_interp']:.2f} | {sc['confirmed']:.1f} | "
            f"{sc['lr_rate']:.1f} | {sc['photo']:.3f} |"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

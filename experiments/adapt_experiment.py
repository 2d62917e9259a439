"""stereowide-adapt on the images of a split's frames (their GT is never given to it), then the
raw and + SGM errors of the starting and the adapted weights on a split, per frame.

A finished experiment (commits 519cd5a, 370e68d, 6f40b52).  It found that adapting does not make
the published (+ SGM) output better, neither transductively on the val frames nor on held-out
KITTI val frames: the raw network's mean moves by -0.03 to -0.24 points, the + SGM mean is
0.14-0.42 points worse; a denser label set (confidence 0.2) is not better either, so the default
confidence stays 0.3.  docs/adaptation.md, "Measurements", has the tables.

    # transductive: adapt on the val frames' images, score the same frames
    .venv/bin/python experiments/adapt_experiment.py --adapt ../shared/data/splits/val.txt \
        --score ../shared/data/splits/val.txt --minutes 15 --out runs/adapt/val
    # held out inside a domain: adapt on KITTI train frames' images, score the KITTI val frames
    .venv/bin/python experiments/adapt_experiment.py --adapt runs/adapt/kitti_train.txt \
        --score runs/adapt/kitti_val.txt --data-root ../shared/data --minutes 10 \
        --out runs/adapt/kitti

Each frame's search range is the one stereowide-eval uses (evaluate.SEARCH_RANGES).  The score
is stereowide-eval's: > 3 px All after KITTI background interpolation, the node's readout (holes
left empty, then interpolated).  Prints the tables for docs/adaptation.md and writes
<out>/results.json; the CPU time is the process's (user + system), all threads.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import fields
from pathlib import Path

import numpy as np
import torch

from stereowide_ros.training.adapt import AdaptConfig, adapt
from stereowide_ros.training.adapt_source import SourceFrame
from stereowide_ros.data.datasets import load_split
from stereowide_ros.evaluation.evaluate import evaluate_prediction, search_range
from stereowide_ros.model.matcher import StereoMatcher
from stereowide_ros.model.network import InferenceConfig
from stereowide_ros.model.readout import ReadoutConfig


def errors(weights, samples) -> dict[str, dict[str, float]]:
    """{frame: {"raw": >3px All interp, "sgm": ...}} with the node's two readouts."""
    m = StereoMatcher.from_checkpoint(weights, inference=InferenceConfig(use_compile=False))
    out = {}
    for s in samples:
        d = search_range(s.name)
        row = {}
        for refine in ("none", "sgm"):
            r = m.compute(s.left, s.right, d, ReadoutConfig(refine=refine))
            pred = np.where(r.valid, r.disparity, np.nan)
            row["raw" if refine == "none" else "sgm"] = evaluate_prediction(pred, s, d)["interp"][
                ">3px all"
            ]
        out[s.name] = row
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--adapt", required=True, help="split whose frames' images are the source")
    ap.add_argument("--score", required=True, help="split scored before and after")
    ap.add_argument("--out", required=True, help="folder for adapted.pt and results.json")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--data-root", default=None, help="data folder (default: the split's)")
    ap.add_argument("--start", default=None, help="starting weights (default: shipped)")
    known = {f.name for f in fields(AdaptConfig)}
    for name, typ in (
        ("minutes", float),
        ("max_steps", int),
        ("lr", float),
        ("confidence", float),
        ("eval_every", int),
        ("refresh_every", int),
        ("holdout", float),
        ("strip", int),
        ("seed", int),
    ):
        assert name in known
        ap.add_argument("--" + name.replace("_", "-"), type=typ, default=None, help=name)
    ap.add_argument("--bn", default=None, choices=("frozen", "train"), help="BatchNorm")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    src = load_split(args.adapt, args.data_root)
    # images and D only: the GT stays here, for scoring
    frames = [SourceFrame(s.name, s.left, s.right, search_range(s.name)) for s in src]
    over = {
        k: getattr(args, k)
        for k in (
            "minutes",
            "max_steps",
            "lr",
            "confidence",
            "eval_every",
            "refresh_every",
            "holdout",
            "strip",
            "seed",
            "bn",
        )
        if getattr(args, k) is not None
    }
    cfg = AdaptConfig(
        out=str(out / "adapted.pt"),
        weights=args.start,
        threads=args.threads,
        cache_dir=str(out.parent / "cache"),
        force=True,  # the experiment scores the adapted weights whatever a guard would say
        **over,
    )
    c0, t0 = time.process_time(), time.perf_counter()
    res = adapt(frames, cfg, source=args.adapt)
    cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    print(res.message)
    print(
        f"adaptation: {cpu / 60:.1f} min CPU, {wall / 60:.1f} min wall, {res.steps} steps, "
        f"held out: {res.held_out}"
    )
    score = load_split(args.score, args.data_root)
    before = errors(args.start, score)
    after = errors(cfg.out, score) if res.written else before
    print("\n| frame | raw before | raw after | + SGM before | + SGM after |")
    print("|---|---:|---:|---:|---:|")
    for name in before:
        b, a = before[name], after[name]
        tag = " (held out)" if name in res.held_out else ""
        print(
            f"| {name}{tag} | {b['raw']:.2f} | {a['raw']:.2f} | {b['sgm']:.2f} | {a['sgm']:.2f} |"
        )
    mb = {k: np.mean([v[k] for v in before.values()]) for k in ("raw", "sgm")}
    ma = {k: np.mean([v[k] for v in after.values()]) for k in ("raw", "sgm")}
    print(f"| **mean** | {mb['raw']:.2f} | {ma['raw']:.2f} | {mb['sgm']:.2f} | {ma['sgm']:.2f} |")
    (out / "results.json").write_text(
        json.dumps(
            {
                "written": res.written,
                "message": res.message,
                "cpu_s": cpu,
                "wall_s": wall,
                "steps": res.steps,
                "held_out": res.held_out,
                "start_score": res.start_score,
                "final_score": res.final_score,
                "history": res.history,
                "recipe": cfg.recipe(),
                "before": before,
                "after": after,
            },
            indent=1,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

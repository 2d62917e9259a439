"""Which pixels should the node publish?  The density-error (sparsification) curve of the node's
default output ranked by its confidence (calibrated: model/trust.py; and, for comparison, by the
network's softmax), beside OpenCV SGBM's published pixels, on a split.

    python -m benchmarks.sparsification --split ../shared/data/splits/train.txt \\
        --out runs/sparsification [--profile balanced]

For each frame the profile's weights compute its default output (library, the node's
parameters with ``confidence_threshold`` 0, at the profile's resolution) once; every threshold is
then applied afterwards.  Per
threshold: coverage (% of the GT pixels published) and the error among the published pixels
(> 3 px, holes counting neither way; evaluation/metrics.py), each the mean over the frames as
``stereowide-eval`` averages, and the same in the bottom border band.  SGBM: stereo_image_proc's
defaults, OpenCV's recommendations (MODE_HH) and the same in MODE_SGBM_3WAY, and
``sgbm.tuned()`` (the strongest on train).  Also the confidence's
calibration: the share of pixels within 3 px per confidence bin, pooled over the frames.

Beside them, what a benchmark that fills the holes sees: > 3 px and EPE over all GT pixels after
KITTI's background interpolation (``interpolate_background``).

It prints the table and picks the threshold by the published-pixel policy (docs/accuracy.md),
every goal of the policy measured on the split at once: published pixels at most as often wrong
as the least wrong SGBM setting's, covering at least 5 points more than the densest setting's,
and filled figures (> 3 px and EPE) no worse than those of the dense output (threshold 0: every
pixel SGM keeps, the default before the policy); among the thresholds meeting them, the largest
(the fewest wrong published pixels).  Against every SGBM setting at once, so that the goal holds
whichever a reader compares with: the strongest on train (``tuned()``) or the 3-way one robot
stacks run at frame rate.  With ``--out`` it writes ``curve.json`` and ``curve.png``.  Choose on
train; run val once to report.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from stereowide_ros.data.datasets import load_split
from stereowide_ros.evaluation.evaluate import search_range
from stereowide_ros.evaluation.metrics import (
    bad_pixel_rate,
    border_bands,
    coverage,
    epe,
    interpolate_background,
    published_error,
)
from stereowide_ros.model.sgbm import (
    opencv_recommended,
    recommended_3way,
    run_sgbm,
    stereo_image_proc_defaults,
    tuned,
)
from stereowide_ros.model.memory import reuse_freed_memory
from stereowide_ros.pipeline.pair import load_matcher
from stereowide_ros.pipeline.params import PROFILE_NAMES, profile_defaults

from benchmarks.common import cpu_name

# the node's confidence: the calibrated probability of being within 3 px (model/trust.py)
THRESHOLDS = (0.0, 0.3, 0.4, 0.5, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95)
# the network's softmax, for comparison: beyond 0.4 fewer than a fifth of the pixels remain (its
# peak rarely exceeds 0.5), and the frame means are then dominated by the frames that keep a
# handful
SOFTMAX_THRESHOLDS = (0.0, 0.02, 0.05, 0.08, 0.1, 0.12, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4)
# the dense output (every pixel SGM keeps): the default before the policy, whose filled figures
# a threshold must not make worse (filled_not_worse)
DENSE = 0.0
SGBM = {
    "SGBM stereo_image_proc defaults": stereo_image_proc_defaults(),
    "SGBM OpenCV's recommendations (MODE_HH)": opencv_recommended(),
    "SGBM the same, MODE_SGBM_3WAY": recommended_3way(),
    "SGBM tuned on train (MODE_HH4)": tuned(),
}
BINS = (0.0, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.01)


def frame_rows(pred: np.ndarray, gt: np.ndarray, d: int) -> dict[str, float]:
    bottom = border_bands(gt.shape, d)["bottom"]
    filled = interpolate_background(pred)
    return {
        "coverage": coverage(pred, gt),
        "err3": published_error(pred, gt, 3.0),
        "bottom_err3": published_error(pred, gt, 3.0, bottom),
        "filled_err3": bad_pixel_rate(filled, gt, 3.0),
        "filled_epe": epe(filled, gt),
    }


COLUMNS = ("coverage", "err3", "bottom_err3", "filled_err3", "filled_epe")


def targets(sgbm: dict[str, dict[str, float]], margin: float) -> tuple[float, float]:
    """(the largest error among published pixels, the smallest coverage) the policy allows:
    the least wrong SGBM setting's error and the densest one's coverage + ``margin``."""
    return (
        min(row["err3"] for row in sgbm.values()),
        max(row["coverage"] for row in sgbm.values()) + margin,
    )


def choose(
    curve: dict[float, dict[str, float]], sgbm: dict[str, dict[str, float]], margin: float
) -> float | None:
    """The policy's threshold: the largest whose error among published pixels is <= every
    SGBM setting's at a coverage >= every one's + ``margin`` and whose filled figures are no
    worse than the dense output's (``curve[DENSE]``); None if none is."""
    max_err, min_cov = targets(sgbm, margin)
    keeps = set(filled_not_worse(curve, curve[DENSE]))
    ok = [
        t
        for t, c in curve.items()
        if c["err3"] <= max_err and c["coverage"] >= min_cov and t in keeps
    ]
    return max(ok) if ok else None


def filled_not_worse(
    curve: dict[float, dict[str, float]], previous: dict[str, float]
) -> list[float]:
    """The thresholds whose filled > 3 px and EPE are not worse than ``previous``'s."""
    return [
        t
        for t, c in curve.items()
        if c["filled_err3"] <= previous["filled_err3"]
        and c["filled_epe"] <= previous["filled_epe"]
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--split", required=True, help="split file (e.g. splits/train.txt)")
    ap.add_argument("--data-root", default=None, help="data folder (default: the split's parent)")
    ap.add_argument(
        "--profile", choices=PROFILE_NAMES, default="accurate", help="node profile to sweep"
    )
    ap.add_argument("--weights", default=None, help="checkpoint (default: the profile's)")
    ap.add_argument("--out", default=None, help="folder for curve.json and curve.png")
    ap.add_argument("--margin", type=float, default=5.0, help="coverage points above SGBM")
    args = ap.parse_args(argv)
    reuse_freed_memory()
    samples = load_split(args.split, args.data_root)
    params = replace(profile_defaults(args.profile), use_compile=False)
    if args.weights:
        params = replace(params, weights=args.weights)
    matcher = load_matcher(params)
    if matcher.trust is None:
        print("these weights have no trust model: the confidence is the softmax", file=sys.stderr)
    matcher.record_trust_inputs = True  # the softmax rides along (trust_inputs[0])
    rc = replace(params.readout_for(matcher), confidence_threshold=0.0)
    node: dict[float, list[dict]] = {t: [] for t in THRESHOLDS}
    soft: dict[float, list[dict]] = {t: [] for t in SOFTMAX_THRESHOLDS}
    sgbm: dict[str, list[dict]] = {k: [] for k in SGBM}
    right_in_bin = np.zeros(len(BINS) - 1)
    in_bin = np.zeros(len(BINS) - 1)
    for s in tqdm(samples, desc="frames", file=sys.stderr):
        d = search_range(s.name)
        gt = s.disparity
        r = matcher.compute_downscaled(s.left, s.right, d, params.downscale, rc)
        ok = np.isfinite(gt) & r.valid
        e = np.abs(r.disparity - np.nan_to_num(gt))
        b = np.digitize(r.confidence[ok], BINS) - 1
        np.add.at(in_bin, b, 1)
        np.add.at(right_in_bin, b, (e[ok] <= 3.0).astype(float))
        for t in THRESHOLDS:
            keep = r.valid & (r.confidence >= t)
            node[t].append(frame_rows(np.where(keep, r.disparity, np.nan), gt, d))
        for t in SOFTMAX_THRESHOLDS:
            keep = r.valid & (r.trust_inputs[0] >= t)
            soft[t].append(frame_rows(np.where(keep, r.disparity, np.nan), gt, d))
        for name, cfg in SGBM.items():
            sgbm[name].append(frame_rows(run_sgbm(s.left, s.right, cfg, d), gt, d))

    def mean(rows: list[dict], k: str) -> float:
        v = np.array([r[k] for r in rows], float)
        return float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")

    print(
        f"{len(samples)} frames of {args.split}, profile {args.profile}; {cpu_name()}, "
        f"{os.cpu_count()} CPUs, torch {torch.__version__}\n"
    )
    print(
        f"{'published pixels of':<36} {'coverage %':>10} {'>3px %':>8} {'bottom >3px %':>14}"
        f" {'filled >3px %':>14} {'filled EPE':>11}"
    )

    def show(name: str, row: dict[str, float]) -> None:
        print(
            f"{name:<36} {row['coverage']:10.2f} {row['err3']:8.2f} {row['bottom_err3']:14.2f}"
            f" {row['filled_err3']:14.2f} {row['filled_epe']:11.3f}"
        )

    def table(rows: dict[float, list[dict]], what: str) -> dict[float, dict[str, float]]:
        out = {}
        for t, per_frame in rows.items():
            out[t] = {k: mean(per_frame, k) for k in COLUMNS}
            show(f"node, {what} >= {t:g}", out[t])
        return out

    curve = table(node, "confidence")
    softcurve = table(soft, "softmax")
    base = {}
    for name in SGBM:
        base[name] = {k: mean(sgbm[name], k) for k in COLUMNS}
        show(name, base[name])
    least_wrong = min(base, key=lambda k: base[k]["err3"])
    densest = max(base, key=lambda k: base[k]["coverage"])
    max_err, min_cov = targets(base, args.margin)
    dense = curve[DENSE]
    chosen = choose(curve, base, args.margin)
    kept = filled_not_worse(curve, dense)
    print(
        f"\nleast wrong SGBM: {least_wrong} ({max_err:.2f} % wrong); densest: {densest} "
        f"({base[densest]['coverage']:.1f} % coverage); the goal: <= {max_err:.2f} % wrong at "
        f">= {min_cov:.1f} % coverage, filled > 3 px <= {dense['filled_err3']:.2f} % and EPE "
        f"<= {dense['filled_epe']:.3f} px (confidence >= {DENSE:g}; met at thresholds "
        f"{', '.join(f'{t:g}' for t in kept)})"
    )
    if chosen is None:
        print("no threshold meets it")
    else:
        c = curve[chosen]
        print(
            f"largest threshold meeting it: {chosen:g} ({c['err3']:.2f} % wrong at "
            f"{c['coverage']:.1f} % coverage; filled {c['filled_err3']:.2f} %, "
            f"{c['filled_epe']:.3f} px)"
        )
    print("\ncalibration (pooled): confidence bin -> pixels within 3 px")
    for lo, hi, n, k in zip(BINS[:-1], BINS[1:], in_bin, right_in_bin):
        if n:
            print(f"  [{lo:.2f}, {min(hi, 1.0):.2f}): {100 * k / n:6.2f} % of {int(n)}")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "curve.json").write_text(
            json.dumps(
                {
                    "split": args.split,
                    "node": curve,
                    "softmax": softcurve,
                    "sgbm": base,
                    "chosen": chosen,
                },
                indent=1,
            )
        )
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot(
            [curve[t]["coverage"] for t in THRESHOLDS],
            [curve[t]["err3"] for t in THRESHOLDS],
            "o-",
            label="node defaults, by confidence (calibrated) threshold",
        )
        ax.plot(
            [softcurve[t]["coverage"] for t in SOFTMAX_THRESHOLDS],
            [softcurve[t]["err3"] for t in SOFTMAX_THRESHOLDS],
            ".--",
            color="grey",
            label="the same ranked by the network's softmax",
        )
        for t in THRESHOLDS[::3] + ((chosen,) if chosen is not None else ()):
            ax.annotate(
                f"{t:g}",
                (curve[t]["coverage"], curve[t]["err3"]),
                fontsize=7,
                xytext=(3, -10),
                textcoords="offset points",
            )
        for name, b in base.items():
            ax.plot([b["coverage"]], [b["err3"]], "s", label=name)
        ax.set_xlabel("coverage: % of GT pixels published")
        ax.set_ylabel("> 3 px among published (%)")
        ax.set_title(f"published pixels, {Path(args.split).stem} split")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "curve.png", dpi=110)
        print(f"wrote {out / 'curve.json'} and {out / 'curve.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

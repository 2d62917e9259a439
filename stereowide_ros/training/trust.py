"""Fitting the calibrated confidence (model/trust.py) of one profile on frames with ground truth.

    python -m stereowide_ros.training.trust --profile accurate \\
        --split ../shared/data/splits/train.txt --data ../shared/data

runs the profile's node computation on each frame (the matcher records its trust cues), labels
every published pixel with ground truth as right (within 3 px) or wrong, and fits a logistic
model by Newton's method with a small L2 penalty, each frame weighing the same (a 500k-pixel
FlyingThings frame must not outvote a KITTI one).  It writes the JSON beside the profile's
weights (``<weights>.trust.json``, which the matcher loads) and prints a 2-fold check by frame:
how the calibrated confidence ranks unseen frames against the softmax, and how well its
probabilities match the share of right pixels."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..model.trust import TrustModel, design, sidecar

RIGHT_PX = 3.0  # a pixel is right within this many px of the truth (KITTI's outlier bound)


def fit_logistic(
    X: np.ndarray,
    y: np.ndarray,
    weight: np.ndarray | None = None,
    l2: float = 1e-3,
    iters: int = 25,
) -> tuple[np.ndarray, float]:
    """(coefficients, intercept) of the weighted L2-penalised logistic regression of ``y`` (0/1)
    on ``X`` (N, K), by Newton's method on standardised columns (constant columns get 0)."""
    n, k = X.shape
    wt = np.ones(n) if weight is None else np.asarray(weight, np.float64)
    wt = wt * (n / wt.sum())
    mu = np.average(X, axis=0, weights=wt)
    sd = np.sqrt(np.average((X - mu) ** 2, axis=0, weights=wt))
    live = sd > 1e-9
    Xs = np.zeros_like(X)
    Xs[:, live] = (X[:, live] - mu[live]) / sd[live]
    Xs = np.c_[Xs, np.ones(n)]
    beta = np.zeros(k + 1)
    penalty = l2 * n * np.r_[np.ones(k), 0.0]
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-np.clip(Xs @ beta, -50, 50)))
        grad = Xs.T @ (wt * (p - y)) + penalty * beta
        hess = (Xs * (wt * p * (1 - p))[:, None]).T @ Xs + np.diag(penalty + 1e-9)
        step = np.linalg.solve(hess, grad)
        beta -= step
        if np.abs(step).max() < 1e-8:
            break
    coef = np.zeros(k)
    coef[live] = beta[:k][live] / sd[live]
    intercept = float(beta[k] - (coef * mu).sum())
    return coef, intercept


def fit_trust(
    frames: list[tuple[np.ndarray, np.ndarray]],
    meta: dict,
    max_pixels: int = 400_000,
    seed: int = 0,
) -> TrustModel:
    """The model from per-frame (cues (len(INPUTS), N), right (N,) bool) of published pixels;
    at most ``max_pixels`` drawn, each frame with the same total weight."""
    rng = np.random.default_rng(seed)
    per = max(1, max_pixels // max(1, len(frames)))
    raws, ys = [], []
    for cues, right in frames:
        take = rng.choice(cues.shape[1], size=min(per, cues.shape[1]), replace=False)
        raws.append(cues[:, take])
        ys.append(right[take])
    names, X = design(np.concatenate(raws, axis=1))
    wt = np.concatenate([np.full(len(y), 1.0 / max(1, len(y))) for y in ys])
    coef, intercept = fit_logistic(X, np.concatenate(ys).astype(np.float64), wt)
    return TrustModel.from_design_weights(names, coef, intercept, meta)


def frame_cues(matcher, sample, max_disparity: int, downscale: int, readout_config):
    """(cues, right, n_gt) of one frame's published pixels (before the confidence threshold)."""
    rc = replace(readout_config, confidence_threshold=0.0)
    matcher.record_trust_inputs = True
    try:
        r = matcher.compute_downscaled(sample.left, sample.right, max_disparity, downscale, rc)
    finally:
        matcher.record_trust_inputs = False
    gt = sample.disparity
    has_gt = np.isfinite(gt) & (gt > 0)
    sel = r.valid & has_gt
    right = np.abs(r.disparity - gt) <= RIGHT_PX
    return r.trust_inputs[:, sel], right[sel], int(has_gt.sum())


def ranking_check(scores: list[np.ndarray], rights: list[np.ndarray], n_gt: list[int]) -> dict:
    """Mean error among published pixels at mean coverages 90..70 % for one score per pixel
    (a global threshold swept; per-frame means as docs/accuracy.md's tables)."""
    pooled = np.concatenate(scores)
    pts = []
    for t in np.quantile(pooled, np.linspace(0.0, 0.6, 121)):
        keep = [s >= t for s in scores]
        cov = np.mean([100 * k.sum() / n for k, n in zip(keep, n_gt)])
        err = np.mean([100 * (1 - r[k].mean()) if k.any() else 0.0 for k, r in zip(keep, rights)])
        pts.append((cov, err))
    pts = np.array(sorted(pts))
    return {c: float(np.interp(c, pts[:, 0], pts[:, 1])) for c in (90, 86, 82, 78, 74, 70)}


def main(argv: list[str] | None = None) -> int:
    from ..data.datasets import load_entry, read_split
    from ..evaluation.evaluate import search_range
    from ..model.memory import reuse_freed_memory
    from ..pipeline.pair import load_matcher
    from ..pipeline.params import PROFILE_NAMES, profile_defaults

    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--profile", choices=PROFILE_NAMES, default="accurate", help="node profile")
    ap.add_argument("--split", required=True, help="split file of frames with ground truth")
    ap.add_argument(
        "--data", default=None, help="data root of the split's entries (default: its parent)"
    )
    ap.add_argument(
        "--weights", default=None, help="checkpoint to fit for (default: the profile's weights)"
    )
    ap.add_argument("--out", default=None, help="JSON to write (default: beside the weights)")
    ap.add_argument("--no-check", action="store_true", help="skip the 2-fold check by frame")
    a = ap.parse_args(argv)
    reuse_freed_memory()
    params = replace(profile_defaults(a.profile), use_compile=False)
    if a.weights:
        params = replace(params, weights=a.weights)
    matcher = load_matcher(params)
    matcher.trust = None  # fitted on the network's own cues, not on a previous fit
    names = read_split(Path(a.split))
    frames, n_gt = [], []
    for name in tqdm(names, desc=f"trust cues ({a.profile})", unit="frame"):
        s = load_entry(Path(a.data) if a.data else Path(a.split).resolve().parents[1], name)
        cues, right, n = frame_cues(
            matcher, s, search_range(name), params.downscale, params.readout_for(matcher)
        )
        frames.append((cues, right))
        n_gt.append(n)
    weights = params.weights or str(_default_weights())
    meta = {
        "profile": a.profile,
        "weights": Path(weights).name,
        "fitted_on": a.split,
        "frames": len(names),
        "right_px": RIGHT_PX,
        "command": (
            f"python -m stereowide_ros.training.trust --profile {a.profile} --split {a.split}"
            + (f" --weights {a.weights}" if a.weights else "")
        ),
    }
    if not a.no_check:
        folds = [list(range(0, len(frames), 2)), list(range(1, len(frames), 2))]
        pred = [None] * len(frames)
        for k in (0, 1):
            model = fit_trust([frames[i] for i in folds[1 - k]], meta)
            for i in folds[k]:
                pred[i] = model.probability(frames[i][0][:, None, :])[0]
        rights = [r for _, r in frames]
        soft = ranking_check([c[0] for c, _ in frames], rights, n_gt)
        cal = ranking_check(pred, rights, n_gt)
        print(
            "2-fold by frame, mean error among published at mean coverage (softmax -> calibrated):"
        )
        for c in soft:
            print(f"  {c} %: {soft[c]:.2f} -> {cal[c]:.2f}")
        allp, allr = np.concatenate(pred), np.concatenate(rights)
        print("calibration on unseen frames (pooled): predicted -> share right")
        for lo, hi in ((0, 0.5), (0.5, 0.8), (0.8, 0.9), (0.9, 0.95), (0.95, 0.98), (0.98, 1.01)):
            s = (allp >= lo) & (allp < hi)
            if s.any():
                print(
                    f"  [{lo:.2f}, {min(hi, 1):.2f}): {100 * allp[s].mean():5.1f} % -> "
                    f"{100 * allr[s].mean():5.1f} % right ({s.sum()} px)"
                )
    model = fit_trust(frames, meta)
    out = Path(a.out) if a.out else sidecar(weights)
    out.write_text(model.to_json() + "\n")
    print(f"wrote {out}")
    return 0


def _default_weights() -> Path:
    from ..model.checkpoint import default_weights_path

    return default_weights_path()


if __name__ == "__main__":
    raise SystemExit(main())

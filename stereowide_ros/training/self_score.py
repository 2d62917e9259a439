"""A score of the node's output that needs no ground truth, for guarding self-adaptation.

A pixel is *confirmed* when the node kept it (its left-right check passed, not filled) and the
3x3 window around it matches the right image at its disparity: the mean absolute difference of
the two views' grey levels, each normalised to zero mean and unit std over the image (so a
gain / offset between the cameras does not count), is below ``PHOTO_TOL``.  The score is the
share of all pixels that are confirmed (%, higher is better); the left-right rate and the mean
window difference of the kept pixels are reported beside it.

A model that drifts loses on it either way: blurred, ambiguous costs fail the left-right check;
a consistent but wrong answer (e.g. one disparity everywhere) fails the photometric test.
"""

from __future__ import annotations

import numpy as np

from ..data.patches import normalized_gray

PHOTO_TOL = 0.5  # std units of the normalised grey image
RADIUS = 1  # 3x3 window


def window_residual(left: np.ndarray, right: np.ndarray, disparity: np.ndarray) -> np.ndarray:
    """HxW mean |L(y+i, x+j) - R(y+i, x+j - d(y, x))| over the 3x3 window (one disparity for the
    window: the centre's), NaN where d is NaN; window pixels outside either image are skipped."""
    gl, gr = normalized_gray(left), normalized_gray(right)
    h, w = gl.shape
    ok = np.isfinite(disparity)
    d = np.where(ok, np.rint(disparity), 0).astype(np.int64)
    ys, xs = np.mgrid[0:h, 0:w]
    total = np.zeros((h, w), np.float64)
    count = np.zeros((h, w), np.int64)
    for dy in range(-RADIUS, RADIUS + 1):
        for dx in range(-RADIUS, RADIUS + 1):
            y, x = ys + dy, xs + dx
            xr = x - d
            inside = (y >= 0) & (y < h) & (x >= 0) & (x < w) & (xr >= 0) & (xr < w)
            yc, xc, xrc = np.clip(y, 0, h - 1), np.clip(x, 0, w - 1), np.clip(xr, 0, w - 1)
            diff = np.abs(gl[yc, xc] - gr[yc, xrc])
            total += np.where(inside, diff, 0.0)
            count += inside
    res = np.where(count > 0, total / np.maximum(count, 1), np.inf)
    return np.where(ok, res, np.nan).astype(np.float32)


def window_residual_reference(left, right, disparity) -> np.ndarray:
    """window_residual one pixel at a time (the obviously correct version, for the tests)."""
    gl, gr = normalized_gray(left), normalized_gray(right)
    h, w = gl.shape
    out = np.full((h, w), np.nan, np.float32)
    for y in range(h):
        for x in range(w):
            if not np.isfinite(disparity[y, x]):
                continue
            d = int(np.rint(disparity[y, x]))
            vals = [
                abs(float(gl[y + i, x + j]) - float(gr[y + i, x + j - d]))
                for i in range(-RADIUS, RADIUS + 1)
                for j in range(-RADIUS, RADIUS + 1)
                if 0 <= y + i < h and 0 <= x + j < w and 0 <= x + j - d < w
            ]
            out[y, x] = np.mean(vals) if vals else np.inf
    return out


def frame_score(left: np.ndarray, right: np.ndarray, disparity: np.ndarray) -> dict[str, float]:
    """The GT-free figures of one frame's node output (``disparity``: NaN where not kept)."""
    res = window_residual(left, right, disparity)
    kept = np.isfinite(disparity)
    confirmed = kept & (res < PHOTO_TOL)
    photo = res[kept & np.isfinite(res)]
    return {
        "confirmed": 100.0 * float(confirmed.mean()),
        "lr_rate": 100.0 * float(kept.mean()),
        "photo": float(photo.mean()) if photo.size else float("nan"),
    }


def mean_score(scores: list[dict[str, float]]) -> dict[str, float]:
    """Frame scores averaged (each frame counts once, whatever its size)."""
    keys = scores[0].keys() if scores else ()
    return {k: float(np.nanmean([s[k] for s in scores])) for k in keys}

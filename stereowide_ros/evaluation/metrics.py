"""Pure error metrics (numpy in, numbers out).  Conventions: ``gt`` is float px with NaN = no GT;
``pred`` is float px with NaN or a negative value = no prediction (counted as an error unless it is
interpolated first, as KITTI's devkit does)."""

from __future__ import annotations

import numpy as np

# > 3 px is the benchmarks' figure; 0.5 / 1 px tell the sub-pixel accuracy, which > 3 px hides
THRESHOLDS = (0.5, 1.0, 2.0, 3.0, 5.0)


def _mask(gt: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    m = np.isfinite(gt)
    if mask is not None:
        if mask.shape != gt.shape:
            raise ValueError(f"mask shape {mask.shape} != GT shape {gt.shape}")
        m &= mask.astype(bool)
    return m


def _abs_err(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    if pred.shape != gt.shape:
        raise ValueError(f"prediction shape {pred.shape} != GT shape {gt.shape}")
    p = np.where(np.isfinite(pred) & (pred >= 0), pred, np.nan)
    # a missing prediction is an error of infinite size (it fails every threshold)
    return np.where(np.isnan(p), np.inf, np.abs(p - np.nan_to_num(gt)))


def bad_pixel_rate(
    pred: np.ndarray, gt: np.ndarray, threshold: float, mask: np.ndarray | None = None
) -> float:
    """% of GT pixels (in mask) with |pred - gt| > threshold.  NaN when no pixel is evaluated."""
    m = _mask(gt, mask)
    n = int(m.sum())
    if n == 0:
        return float("nan")
    return 100.0 * float((_abs_err(pred, gt)[m] > threshold).sum()) / n


def d1_error(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> float:
    """KITTI 2015 D1: % of GT pixels whose error is > 3 px AND > 5 % of the true disparity."""
    m = _mask(gt, mask)
    n = int(m.sum())
    if n == 0:
        return float("nan")
    e = _abs_err(pred, gt)[m]
    g = gt[m]
    return 100.0 * float(((e > 3.0) & (e > 0.05 * np.abs(g))).sum()) / n


def epe(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean absolute error over GT pixels that also have a prediction (NaN if none)."""
    m = _mask(gt, mask)
    e = _abs_err(pred, gt)[m]
    e = e[np.isfinite(e)]
    return float(e.mean()) if e.size else float("nan")


def density(pred: np.ndarray) -> float:
    """% of pixels with a prediction."""
    return 100.0 * float((np.isfinite(pred) & (pred >= 0)).mean()) if pred.size else float("nan")


def interpolate_background(pred: np.ndarray) -> np.ndarray:
    """KITTI devkit's interpolation of missing predictions: along each row, a gap takes the smaller
    (background) of the two valid disparities bounding it; gaps at a row's ends take the nearest
    valid value.  Rows without any prediction stay missing."""
    out = np.array(pred, dtype=np.float32, copy=True)
    bad = ~(np.isfinite(out) & (out >= 0))
    for y in range(out.shape[0]):
        row, b = out[y], bad[y]
        if not b.any():
            continue
        good = np.flatnonzero(~b)
        if good.size == 0:
            row[:] = np.nan
            continue
        x = np.arange(row.size)
        nxt = np.searchsorted(good, x)  # first valid index >= x
        left_i = good[np.clip(nxt - 1, 0, good.size - 1)]
        right_i = good[np.clip(nxt, 0, good.size - 1)]
        has_l = nxt > 0
        has_r = nxt < good.size
        lv = np.where(has_l, row[left_i], np.inf)
        rv = np.where(has_r, row[right_i], np.inf)
        fill = np.minimum(lv, rv)
        row[b] = fill[b]
    return out


def evaluate_frame(
    pred: np.ndarray, gt: np.ndarray, nonocc: np.ndarray | None
) -> dict[str, float]:
    """All metrics of the README's table for one frame (Non-Occ ones NaN without a mask)."""
    res: dict[str, float] = {}
    for t in THRESHOLDS:
        res[f">{t:g}px all"] = bad_pixel_rate(pred, gt, t)
        res[f">{t:g}px noc"] = (
            bad_pixel_rate(pred, gt, t, nonocc) if nonocc is not None else float("nan")
        )
    res["D1 all"] = d1_error(pred, gt)
    res["EPE all"] = epe(pred, gt)
    res["density"] = density(pred)
    return res


def coverage(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> float:
    """% of the GT pixels (in mask) that have a prediction: a method's density where it can be
    checked.  NaN when no pixel is evaluated."""
    m = _mask(gt, mask)
    n = int(m.sum())
    if n == 0:
        return float("nan")
    return 100.0 * float(np.isfinite(_abs_err(pred, gt)[m]).sum()) / n


def published_error(
    pred: np.ndarray, gt: np.ndarray, threshold: float, mask: np.ndarray | None = None
) -> float:
    """% of the GT pixels (in mask) that have a prediction whose error is > threshold: how often
    a pixel the method published as valid is wrong.  Holes do not count either way (``coverage``
    says how many there are).  NaN when no predicted pixel is evaluated."""
    m = _mask(gt, mask)
    e = _abs_err(pred, gt)[m]
    e = e[np.isfinite(e)]
    return 100.0 * float((e > threshold).sum()) / e.size if e.size else float("nan")


BAND_ROWS = 16  # the border bands: top and bottom 16 rows, where SGM paths and padding start


def border_bands(shape: tuple[int, int], max_disparity: int) -> dict[str, np.ndarray]:
    """Masks of the image's border bands: the top and bottom ``BAND_ROWS`` rows and the left
    ``max_disparity`` columns (where the right image holds no match for part of the range)."""
    h, w = shape
    out = {}
    for name, rows, cols in (
        ("top", slice(0, BAND_ROWS), slice(None)),
        ("bottom", slice(max(h - BAND_ROWS, 0), h), slice(None)),
        ("left", slice(None), slice(0, min(max_disparity, w))),
    ):
        m = np.zeros((h, w), bool)
        m[rows, cols] = True
        out[name] = m
    return out


def published_metrics(pred: np.ndarray, gt: np.ndarray, max_disparity: int) -> dict[str, float]:
    """Coverage and the error among published pixels (no filling), over the frame and in each
    border band (``border_bands``)."""
    res = {
        "coverage": coverage(pred, gt),
        ">3px published": published_error(pred, gt, 3.0),
        ">1px published": published_error(pred, gt, 1.0),
        "EPE published": epe(pred, gt),
    }
    for name, band in border_bands(gt.shape, max_disparity).items():
        res[f"coverage {name}"] = coverage(pred, gt, band)
        res[f">3px published {name}"] = published_error(pred, gt, 3.0, band)
    return res

"""Disparity and error visualisation (numpy in, RGB uint8 out).

Free of ROS imports on purpose: the evaluation script, the node and the bag tools all share it.
Conventions follow ``metrics``: a disparity is float px, NaN or negative = no value.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

# Turbo is perceptually ordered and keeps near/far distinguishable without jet's false bands.
COLORMAP = cv2.COLORMAP_TURBO

ERROR_OK_RGB = (40, 170, 60)  # |error| <= threshold
ERROR_BAD_RGB = (230, 30, 30)  # |error| > threshold
# A missing prediction is an error too (as in the metrics), drawn in a darker red so that holes
# and wrong matches stay distinguishable in the same picture.
ERROR_MISSING_RGB = (120, 0, 0)


def _valid(d: np.ndarray) -> np.ndarray:
    return np.isfinite(d) & (d >= 0)


def _check_2d(name: str, a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 2:
        raise ValueError(f"{name} must be HxW, got shape {a.shape}")
    return a


def colorize_disparity(disp: np.ndarray, max_disp: float) -> np.ndarray:
    """HxW disparity -> HxWx3 uint8 RGB (0 = dark blue ... ``max_disp`` = dark red, values above
    are clipped); pixels without a value are black."""
    d = _check_2d("disparity", disp).astype(np.float32)
    if not np.isfinite(max_disp) or max_disp <= 0:
        raise ValueError(f"max_disp must be a positive number, got {max_disp}")
    ok = _valid(d)
    scaled = np.zeros(d.shape, np.uint8)
    scaled[ok] = np.clip(np.round(d[ok] * (255.0 / max_disp)), 0, 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(scaled, COLORMAP), cv2.COLOR_BGR2RGB)
    rgb[~ok] = 0
    return rgb


def error_image(pred: np.ndarray, gt: np.ndarray, threshold: float = 3.0) -> np.ndarray:
    """KITTI-style error map, HxWx3 uint8 RGB: green where |pred - gt| <= threshold, red where
    above, dark red where the prediction is missing (it counts as an error), black without GT."""
    p = _check_2d("prediction", pred).astype(np.float32)
    g = _check_2d("GT", gt).astype(np.float32)
    if p.shape != g.shape:
        raise ValueError(f"prediction shape {p.shape} != GT shape {g.shape}")
    has_gt = np.isfinite(g)
    has_pred = _valid(p)
    err = np.abs(np.where(has_pred, p, 0.0) - np.nan_to_num(g))
    out = np.zeros(p.shape + (3,), np.uint8)
    out[has_gt & has_pred & (err <= threshold)] = ERROR_OK_RGB
    out[has_gt & has_pred & (err > threshold)] = ERROR_BAD_RGB
    out[has_gt & ~has_pred] = ERROR_MISSING_RGB
    return out


def to_rgb(img: np.ndarray) -> np.ndarray:
    """Gray (HxW or HxWx1) or RGB(A) uint8 -> HxWx3 uint8 RGB, for composing panels."""
    a = np.asarray(img)
    if a.dtype != np.uint8:
        raise ValueError(f"expected a uint8 image, got {a.dtype}")
    if a.ndim == 2:
        return np.repeat(a[..., None], 3, axis=2)
    if a.ndim == 3 and a.shape[2] == 1:
        return np.repeat(a, 3, axis=2)
    if a.ndim == 3 and a.shape[2] == 3:
        return a
    if a.ndim == 3 and a.shape[2] == 4:
        return np.ascontiguousarray(a[..., :3])
    raise ValueError(f"image must be HxW or HxWx{{1,3,4}}, got shape {a.shape}")


def side_by_side(*panels: np.ndarray) -> np.ndarray:
    """Concatenate same-height panels horizontally (gray panels are expanded to RGB)."""
    if not panels:
        raise ValueError("need at least one panel")
    rgb = [to_rgb(p) for p in panels]
    h = {p.shape[0] for p in rgb}
    if len(h) != 1:
        raise ValueError(f"panels differ in height: {sorted(h)}")
    return np.concatenate(rgb, axis=1)


def save_png(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """Write an RGB (or gray) uint8 image as PNG, creating parent folders."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    img = to_rgb(rgb)
    if not cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
        raise OSError(f"cannot write PNG {path}")

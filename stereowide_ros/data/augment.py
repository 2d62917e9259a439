"""Training-time augmentation that keeps rectification (used by data.patches.PatchSampler).

Geometric (both views through the same map, so rows stay epipolar lines):
  * scale: both views and the GT disparity resized by one factor s; disparities scale with width
    (d' = s d), so s > 1 also creates disparities larger than the frame's own;
  * vertical jitter of the right view only, a fraction of a pixel (calibration error): the one
    change that breaks rectification on purpose, bounded by ``v_jitter``.
Photometric, independently per view (the two cameras differ): gain, offset, noise, and in the
"strong" mode also a horizontal brightness ramp (vignetting / exposure falloff) and, on one view at
a time, a slight Gaussian blur (focus).
"""

from __future__ import annotations

import cv2
import numpy as np

# blur applied before a downscale by s < 1 (anti-aliasing), chosen per level: sigma ~ 0.5 / s
SCALE_LEVELS = ((0.8, 0.0), (0.6, 0.55), (0.0, 0.85))  # (s >= threshold, sigma of the source)


def antialias_levels(img: np.ndarray) -> list[np.ndarray]:
    """The image blurred for each entry of SCALE_LEVELS (level 0 = the image itself)."""
    out = []
    for _, sigma in SCALE_LEVELS:
        out.append(img if sigma == 0 else cv2.GaussianBlur(img, (0, 0), sigma))
    return out


def level_for(scale: float) -> int:
    for i, (thr, _) in enumerate(SCALE_LEVELS):
        if scale >= thr:
            return i
    return len(SCALE_LEVELS) - 1


def warp_crop(
    src: np.ndarray, scale: float, x0: float, y0: float, width: int, height: int
) -> np.ndarray:
    """Crop of the image resized by ``scale``: output pixel (r, c) shows the scaled image at
    (y0 + r, x0 + c), i.e. the source at ((y0 + r + 0.5) / s - 0.5, (x0 + c + 0.5) / s - 0.5)
    (pixel centres preserved), bilinear, zero outside the image (the unscaled crops' padding)."""
    inv = 1.0 / scale
    m = np.array(
        [[inv, 0.0, (x0 + 0.5) * inv - 0.5], [0.0, inv, (y0 + 0.5) * inv - 0.5]], np.float64
    )
    return cv2.warpAffine(
        src,
        m,
        (width, height),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0.0,
    )


def source_index(coord: np.ndarray, scale: float) -> np.ndarray:
    """Nearest source pixel of scaled-image coordinates (for the GT: disparities are not
    interpolated across depth edges)."""
    return np.floor((coord + 0.5) / scale).astype(np.int64)


def photometric(arr: np.ndarray, rng: np.random.Generator, strong: bool | None) -> None:
    """In place on a (n, h, w) stack of one view's crops (each crop its own draw); ``strong`` None:
    nothing (tests of the geometry)."""
    n, h, w = arr.shape
    if strong is None:
        return
    if not strong:
        arr *= rng.uniform(0.85, 1.15, (n, 1, 1)).astype(np.float32)
        arr += rng.uniform(-0.15, 0.15, (n, 1, 1)).astype(np.float32)
        arr += rng.normal(0, 0.05, arr.shape).astype(np.float32)
        return
    for i in np.nonzero(rng.random(n) < 0.25)[0]:
        arr[i] = cv2.GaussianBlur(arr[i], (0, 0), float(rng.uniform(0.3, 1.0)))
    arr *= rng.uniform(0.7, 1.3, (n, 1, 1)).astype(np.float32)
    arr += rng.uniform(-0.3, 0.3, (n, 1, 1)).astype(np.float32)
    ramp = np.linspace(-0.5, 0.5, w, dtype=np.float32)[None, None, :]
    arr += rng.uniform(-0.3, 0.3, (n, 1, 1)).astype(np.float32) * ramp
    arr += rng.normal(0, 1, arr.shape).astype(np.float32) * rng.uniform(
        0.0, 0.08, (n, 1, 1)
    ).astype(np.float32)

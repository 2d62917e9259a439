"""A textured slanted plane with non-integer disparity everywhere: the scene that shows whether a
matcher publishes sub-pixel disparities (an integer matcher's depth comes in terraces) and how
accurate they are below one pixel.

    d(x, y) = a + b x + c y        (default 10.3 + 0.04 x + 0.02 y, 320x240)

The left image samples a multi-scale texture at x, the right one at the left column x_l that
projects to x_r (x_l - d(x_l, y) = x_r, solved exactly for a plane), both with sensor noise and a
small gain / offset difference, as data/synthetic.py's scenes.  The GT is the plane; the band
x < ``band`` (left of which the search range cannot be fully searched) has none.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .datasets import StereoSample
from .synthetic import texture


@dataclass(frozen=True)
class SlantedPlane:
    width: int = 320
    height: int = 240
    a: float = 10.3  # disparity at (0, 0), px
    b: float = 0.04  # d / x
    c: float = 0.02  # d / y
    noise: float = 2.0  # sensor noise std, grey levels
    band: int = 40  # columns x < band carry no GT

    def __post_init__(self) -> None:
        if self.width < 8 or self.height < 8:
            raise ValueError("the plane's images must be at least 8x8")
        if not -1.0 < self.b < 1.0:
            raise ValueError(f"b must be in (-1, 1) (x_l - d(x_l) must grow with x), got {self.b}")
        d = self.disparity()
        if d.min() < 0:
            raise ValueError("the plane's disparity must be >= 0 everywhere")

    def disparity(self) -> np.ndarray:
        ys, xs = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        return (self.a + self.b * xs + self.c * ys).astype(np.float32)


def make_slanted_plane(plane: SlantedPlane = SlantedPlane(), seed: int = 0) -> StereoSample:
    """The stereo pair and its GT (NaN in the left band); ``nonocc`` is every GT pixel (a plane
    occludes nothing)."""
    rng = np.random.default_rng(seed)
    h, w = plane.height, plane.width
    pad = int(np.ceil(plane.disparity().max())) + 4
    tex = texture(rng, h, w + pad)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    # right pixel x_r sees the left column x_l with x_l - (a + b x_l + c y) = x_r
    xl = (xs + plane.a + plane.c * ys) / (1.0 - plane.b)
    left = tex[:, :w].copy()
    right = cv2.remap(
        tex, xl.astype(np.float32), ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
    )
    right = right * rng.uniform(0.9, 1.1) + rng.uniform(-8, 8)
    left = left + rng.normal(0, plane.noise, left.shape)
    right = right + rng.normal(0, plane.noise, right.shape)
    to8 = lambda a: np.clip(np.rint(a), 0, 255).astype(np.uint8)  # noqa: E731
    gt = plane.disparity()
    gt[:, : plane.band] = np.nan
    return StereoSample("slanted_plane", to8(left), to8(right), gt, np.isfinite(gt))


def subpixel_errors(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """The plane's figures: over the GT pixels with a prediction (NaN or < 0 = none), the mean
    error of those within 1 px, the EPE, and the % more than 1 px off; and the % of GT pixels
    predicted."""
    has_gt = np.isfinite(gt)
    has = has_gt & np.isfinite(pred) & (pred >= 0)
    e = np.abs(pred[has] - gt[has]).astype(np.float64)
    if e.size == 0:
        nan = float("nan")
        return {"mean_within_1px": nan, "epe": nan, "bad1": nan, "coverage": 0.0}
    return {
        "mean_within_1px": float(e[e <= 1.0].mean()) if (e <= 1.0).any() else float("nan"),
        "epe": float(e.mean()),
        "bad1": 100.0 * float((e > 1.0).mean()),
        "coverage": 100.0 * float(has.sum()) / float(has_gt.sum()),
    }

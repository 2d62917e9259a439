"""A synthetic indoor scene where stereo matchers publish phantom obstacles: a low-texture floor
receding from a robot's camera to a textured wall, with sensor noise, vignetting, a saturated
window on the wall and a bright reflection of it on the floor, and optionally a box nearer than
the search range reaches (its true disparity beyond D, so it must come out invalid, not clamped
near D).  The ground truth is exact (synthetic.render_layers).

Phantoms are pixels published nearer than any surface of the scene within the search range: a
costmap fed from the depth turns them into obstacles that do not exist (``phantom_share``)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .datasets import StereoSample
from .synthetic import render_layers, texture, to_uint8


@dataclass(frozen=True)
class FloorConfig:
    height: int = 240
    width: int = 320
    horizon: float = 0.45  # the floor meets the wall at this share of the height
    wall_disp: float = 6.0
    floor_disp: float = 40.0  # the floor's disparity at the bottom row (the carpet: ~41 px)
    floor_texture: float = 4.0  # grey levels of the floor's pattern (the wall's: ~200)
    noise: float = 2.0  # sensor noise std, grey levels
    vignetting: float = 0.35  # brightness lost at the corners
    saturated: bool = True  # a blown-out window on the wall and its reflection on the floor
    box_disp: float = 0.0  # > 0: a box at this disparity in the lower left (beyond D to test)

    def __post_init__(self) -> None:
        if not 0.1 <= self.horizon <= 0.9:
            raise ValueError(f"horizon must be in [0.1, 0.9], got {self.horizon}")
        if not 0 < self.wall_disp < self.floor_disp:
            raise ValueError("need 0 < wall_disp < floor_disp")


def floor_scene(cfg: FloorConfig = FloorConfig(), seed: int = 0) -> StereoSample:
    rng = np.random.default_rng(seed)
    h, w = cfg.height, cfg.width
    y0 = cfg.horizon * h
    # a ground plane seen by a level camera: disparity grows linearly with the row below the
    # horizon, from the wall's at the horizon to floor_disp at the bottom
    c = (cfg.floor_disp - cfg.wall_disp) / (h - 1 - y0)
    layers = [
        {"kind": "all", "a": cfg.wall_disp, "b": 0.0, "c": 0.0},
        {
            "kind": "rect",
            "cx": w / 2,
            "cy": (y0 + 2 * h) / 2,  # from the horizon down, past the bottom
            "rx": 4 * w,
            "ry": (2 * h - y0) / 2,
            "a": cfg.wall_disp - c * y0,
            "b": 0.0,
            "c": c,
        },
    ]
    pad = int(np.ceil(max(cfg.floor_disp, cfg.box_disp))) + 8
    wall = texture(rng, h, w + pad)
    carpet = 128.0 + cfg.floor_texture * (texture(rng, h, w + pad) / 127.5 - 1.0)
    tex = [wall, carpet]
    if cfg.saturated:
        wx, wy = int(0.62 * (w + pad)), int(0.08 * h)
        # brighter than the sensor takes, so that it stays blown out after vignetting
        wall[wy : wy + int(0.22 * h), wx : wx + int(0.2 * w)] = 400.0
        # the window's reflection on the floor, in floor texture coordinates
        ry = int(0.8 * h)
        carpet[ry : ry + int(0.08 * h), wx - 10 : wx + int(0.2 * w) - 10] = 330.0
    if cfg.box_disp > 0:
        layers.append(
            {
                "kind": "rect",
                "cx": 0.18 * w,
                "cy": 0.72 * h,
                "rx": 0.1 * w,
                "ry": 0.14 * h,
                "a": cfg.box_disp,
                "b": 0.0,
                "c": 0.0,
            }
        )
        tex.append(texture(rng, h, w + pad))
    left, right, disp, nonocc = render_layers(layers, tex, h, w)
    # vignetting of each camera's lens, centred on its own image
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
    vig = 1.0 - cfg.vignetting * np.clip(r2 / 2.0, 0, 1)
    left = cv2.GaussianBlur(left, (0, 0), 0.6) * vig
    right = cv2.GaussianBlur(right, (0, 0), 0.6) * vig * rng.uniform(0.95, 1.05)
    left = left + rng.normal(0, cfg.noise, left.shape)
    right = right + rng.normal(0, cfg.noise, right.shape)
    return StereoSample(f"floor/{seed}", to_uint8(left), to_uint8(right), disp, nonocc)


def phantom_share(pred: np.ndarray, gt: np.ndarray, max_disparity: int, tol: float = 3.0) -> float:
    """% of all pixels published nearer (larger disparity) than the nearest true surface within
    the search range, by more than ``tol`` px: obstacles that are not there."""
    in_range = gt[np.isfinite(gt) & (gt <= max_disparity)]
    nearest = float(in_range.max()) if in_range.size else 0.0
    published = np.isfinite(pred) & (pred >= 0)
    # nearer than its own pixel's truth too: a surface beyond D published at its true disparity
    # is right, not a phantom
    own = np.where(np.isfinite(gt), gt, 0.0)
    phantom = published & (pred > nearest + tol) & (pred > own + tol)
    return 100.0 * float(phantom.sum()) / pred.size


def beyond_range_published(pred: np.ndarray, gt: np.ndarray, max_disparity: int) -> float:
    """% of the pixels whose true disparity is beyond the search range that were published
    anyway (at some disparity <= D: wrong, and farther than the truth)."""
    beyond = np.isfinite(gt) & (gt > max_disparity + 1)
    if not beyond.any():
        return float("nan")
    published = np.isfinite(pred) & (pred >= 0)
    return 100.0 * float((published & beyond).sum()) / float(beyond.sum())

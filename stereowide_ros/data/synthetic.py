"""Synthetic rectified stereo pairs with exact ground truth.

A scene is a stack of planar layers in left-image coordinates, each with an analytic footprint
(rectangle or ellipse), a plane disparity d(x, y) = a + b x + c y and its own texture.  The left
image shows, at every pixel, the nearest (largest-d) layer covering it; the right image pixel
(x_r, y) sees layer L at left column x solving x - d_L(x, y) = x_r, again nearest first.  So
occlusions, disocclusions and the GT (disparity, non-occluded mask) are exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .datasets import StereoSample


@dataclass(frozen=True)
class SyntheticConfig:
    height: int = 120
    width: int = 200
    min_disp: float = 2.0
    max_disp: float = 40.0
    n_objects: int = 4
    slant: bool = True  # slanted planes, not only fronto-parallel ones
    noise: float = 2.0  # sensor noise std, grey levels
    color: bool = False

    def __post_init__(self) -> None:
        if self.height < 8 or self.width < 8:
            raise ValueError("synthetic images must be at least 8x8")
        if not 0 <= self.min_disp < self.max_disp:
            raise ValueError("need 0 <= min_disp < max_disp")


def texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Multi-scale noise in [0, 255]: matchable at every scale the networks look at."""
    acc = np.zeros((h, w), np.float32)
    for scale, amp in ((1, 0.35), (3, 0.3), (9, 0.25), (27, 0.2)):
        small = rng.random((max(2, h // scale + 2), max(2, w // scale + 2))).astype(np.float32)
        acc += amp * cv2.resize(
            small, (w, h), interpolation=cv2.INTER_CUBIC if scale > 1 else cv2.INTER_NEAREST
        )
    acc -= acc.min()
    acc /= max(acc.max(), 1e-6)
    return 255.0 * acc


def _layers(cfg: SyntheticConfig, rng: np.random.Generator) -> list[dict]:
    h, w = cfg.height, cfg.width
    span = cfg.max_disp - cfg.min_disp
    bg_a = cfg.min_disp + rng.uniform(0, 0.25) * span
    layers = [
        {
            "kind": "all",
            "a": bg_a,
            "b": rng.uniform(0, 0.04) if cfg.slant else 0.0,
            "c": rng.uniform(0, 0.1 * span / h) if cfg.slant else 0.0,
        }
    ]
    for _ in range(cfg.n_objects):
        d = rng.uniform(bg_a + 0.3 * span, cfg.max_disp)
        layers.append(
            {
                "kind": "rect" if rng.random() < 0.5 else "ellipse",
                "cx": rng.uniform(0.1, 0.9) * w,
                "cy": rng.uniform(0.1, 0.9) * h,
                "rx": rng.uniform(0.08, 0.25) * w,
                "ry": rng.uniform(0.12, 0.35) * h,
                "a": d,
                "b": rng.uniform(-0.02, 0.02) if cfg.slant else 0.0,
                "c": 0.0,
            }
        )
    # a layer's plane must stay inside [min_disp, max_disp] over the image
    for L in layers:
        lo = L["a"] + min(0, L["b"] * w) + min(0, L["c"] * h)
        hi = L["a"] + max(0, L["b"] * w) + max(0, L["c"] * h)
        if hi > cfg.max_disp:
            L["a"] -= hi - cfg.max_disp
        if lo < cfg.min_disp:
            L["a"] += cfg.min_disp - lo
    return layers


def _covers(L: dict, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    if L["kind"] == "all":
        return np.ones(np.broadcast(x, y).shape, bool)
    dx, dy = (x - L["cx"]) / L["rx"], (y - L["cy"]) / L["ry"]
    if L["kind"] == "rect":
        return (np.abs(dx) <= 1) & (np.abs(dy) <= 1)
    return dx * dx + dy * dy <= 1


def render_layers(
    layers: list[dict], textures: list[np.ndarray], h: int, w: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Left and right float images, the left disparity and the non-occluded mask of planar
    ``layers`` (see the module docstring), each layer showing its own texture (at least
    ``w`` + its largest disparity columns wide)."""
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)

    def render(view: str) -> tuple[np.ndarray, np.ndarray]:
        best_d = np.full((h, w), -np.inf, np.float32)
        img = np.zeros((h, w), np.float32)
        for L, t in zip(layers, textures):
            if view == "left":
                xl = xs
            else:  # x - (a + b x + c y) = x_r  ->  x = (x_r + a + c y) / (1 - b)
                xl = (xs + L["a"] + L["c"] * ys) / (1.0 - L["b"])
            d = (L["a"] + L["b"] * xl + L["c"] * ys).astype(np.float32)
            vis = _covers(L, xl, ys) & (d > best_d)
            samp = cv2.remap(
                t, xl.astype(np.float32), ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
            )
            img[vis], best_d[vis] = samp[vis], d[vis]
        return img, best_d

    left, disp = render("left")
    right, disp_r = render("right")
    # a left pixel is visible in the right view iff the right view's nearest surface at x - d is it
    xr = np.round(xs - disp).astype(int)
    inside = xr >= 0
    back = np.full((h, w), np.nan, np.float32)
    back[inside] = disp_r[ys.astype(int)[inside], xr[inside]]
    nonocc = inside & (np.abs(back - disp) < 0.5)
    return left, right, disp.astype(np.float32), nonocc


def to_uint8(a: np.ndarray) -> np.ndarray:
    return np.clip(a, 0, 255).astype(np.uint8)


def make_pair(
    cfg: SyntheticConfig = SyntheticConfig(), seed: int = 0, name: str | None = None
) -> StereoSample:
    rng = np.random.default_rng(seed)
    h, w = cfg.height, cfg.width
    layers = _layers(cfg, rng)
    pad = int(np.ceil(cfg.max_disp)) + 4
    tex = [texture(rng, h, w + pad) for _ in layers]
    left, right, disp, nonocc = render_layers(layers, tex, h, w)
    # photometric differences between the two cameras: gain, offset, noise
    right = right * rng.uniform(0.9, 1.1) + rng.uniform(-8, 8)
    left = left + rng.normal(0, cfg.noise, left.shape)
    right = right + rng.normal(0, cfg.noise, right.shape)
    left8, right8 = to_uint8(left), to_uint8(right)
    if cfg.color:
        tint = rng.uniform(0.8, 1.2, 3)
        left8 = to_uint8(left[..., None] * tint)
        right8 = to_uint8(right[..., None] * tint)
    return StereoSample(name or f"synthetic/{seed}", left8, right8, disp, nonocc)


def make_dataset(
    n: int, cfg: SyntheticConfig = SyntheticConfig(), seed: int = 0
) -> list[StereoSample]:
    return [make_pair(cfg, seed * 100003 + i) for i in range(n)]

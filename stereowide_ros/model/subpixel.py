"""Sub-pixel disparity from a pixel's integer disparity and the matching values around it
(docs/design.md, "Sub-pixel"; chosen on the train split: docs/accuracy.md).

Every method here works on a per-pixel neighbourhood: the values v(d - k) .. v(d + k) of one
volume at the pixel's integer disparity d (a cost: lower is better, or a score: higher is
better), so it costs O(H W) whatever the search range.  The fits:

  * parabola:    the vertex of the parabola through v(d-1), v(d), v(d+1)
                 offset = (v(d-1) - v(d+1)) / (2 (v(d-1) - 2 v(d) + v(d+1)))      (costs)
  * equiangular: the crossing of two lines of opposite, equal slope (a V) through the same three
                 offset = (v(d-1) - v(d+1)) / (2 max(v(d-1) - v(d), v(d+1) - v(d)))
  * soft-argmax: the softmax-weighted mean of d - k .. d + k (scores, temperature ``t``)

A fit that is not defined (a neighbour outside the searchable range, a flat or inverted
neighbourhood) gives offset 0; offsets are clamped to +-0.5 (the integer disparity is the best
one, so the true minimum lies within half a pixel of it).  Each fast function has a per-pixel
loop beside it (``*_reference``) that the tests compare it with.

``smooth`` then averages the sub-pixel disparities over a neighbourhood of pixels on the same
surface (a bilateral filter in the disparity: neighbours more than about ``sigma_disp`` away
weigh nothing), because the network's sub-pixel error is spatially correlated noise, not a bias.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FITS = ("parabola", "equiangular", "soft_argmax")
SOURCES = ("cost", "score")  # SGM's aggregated cost S / the network's own scores
MAX_OFFSET = 0.5
# the node's smoothing of SGM's sub-pixel disparities (train split, docs/accuracy.md "Sub-pixel")
SMOOTH_DIAMETER = 7
SMOOTH_SIGMA_DISP = 2.0


@dataclass(frozen=True)
class SubpixelConfig:
    """How the sub-pixel disparity is made (defaults chosen on the train split)."""

    source: str = "score"  # "cost": SGM's aggregated cost S; "score": the network's scores
    fit: str = "parabola"
    radius: int = 1  # soft-argmax: neighbours d - radius .. d + radius
    temperature: float = 1.0  # soft-argmax: softmax of score / temperature
    smooth_diameter: int = 0  # bilateral smoothing window (px, odd); 0 = off
    smooth_sigma_disp: float = 1.0  # its range: disparity differences (px) that still count

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"sub-pixel source must be one of {SOURCES}, got {self.source!r}")
        if self.fit not in FITS:
            raise ValueError(f"sub-pixel fit must be one of {FITS}, got {self.fit!r}")
        if self.fit == "soft_argmax" and self.source != "score":
            raise ValueError("the soft-argmax needs the network's scores (source 'score')")
        if not 1 <= self.radius <= 8:
            raise ValueError(f"sub-pixel radius must be in 1..8, got {self.radius}")
        if not self.temperature > 0:
            raise ValueError(f"sub-pixel temperature must be > 0, got {self.temperature}")
        if self.smooth_diameter < 0 or (self.smooth_diameter and self.smooth_diameter % 2 == 0):
            raise ValueError(
                f"smooth_diameter must be 0 or odd and positive, got {self.smooth_diameter}"
            )
        if not self.smooth_sigma_disp > 0:
            raise ValueError(f"smooth_sigma_disp must be > 0, got {self.smooth_sigma_disp}")


# ------------------------------------------------------------------------------------------------
# the neighbourhood
# ------------------------------------------------------------------------------------------------
def neighbourhood(vol: np.ndarray, index: np.ndarray, radius: int) -> np.ndarray:
    """(H, W, D+1) volume, (H, W) integer disparities -> (H, W, 2 radius + 1) float64 values at
    index - radius .. index + radius; NaN where that disparity is outside 0..min(x, D) (past the
    right image's left border or the search range) or the value is not finite."""
    h, w, n = vol.shape
    x = np.arange(w)[None, :]
    out = np.empty((h, w, 2 * radius + 1), dtype=np.float64)
    for j, k in enumerate(range(-radius, radius + 1)):
        d = index + k
        ok = (d >= 0) & (d <= np.minimum(x, n - 1))
        v = np.take_along_axis(vol, np.clip(d, 0, n - 1)[..., None], -1)[..., 0]
        out[..., j] = np.where(ok & np.isfinite(v), v, np.nan)
    return out


def neighbourhood_reference(vol: np.ndarray, index: np.ndarray, radius: int) -> np.ndarray:
    h, w, n = vol.shape
    out = np.full((h, w, 2 * radius + 1), np.nan)
    for y in range(h):
        for x in range(w):
            for j, k in enumerate(range(-radius, radius + 1)):
                d = int(index[y, x]) + k
                if 0 <= d <= min(x, n - 1) and np.isfinite(vol[y, x, d]):
                    out[y, x, j] = vol[y, x, d]
    return out


# ------------------------------------------------------------------------------------------------
# the fits, on costs (lower = better); scores are negated by ``offsets``
# ------------------------------------------------------------------------------------------------
def parabola(lo: np.ndarray, mid: np.ndarray, hi: np.ndarray) -> np.ndarray:
    den = lo - 2.0 * mid + hi
    ok = np.isfinite(lo) & np.isfinite(hi) & np.isfinite(mid) & (den > 0)
    with np.errstate(invalid="ignore"):
        o = np.where(ok, 0.5 * (lo - hi) / np.where(ok, den, 1.0), 0.0)
    return np.clip(o, -MAX_OFFSET, MAX_OFFSET)


def equiangular(lo: np.ndarray, mid: np.ndarray, hi: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        slope = np.maximum(lo - mid, hi - mid)
        ok = np.isfinite(lo) & np.isfinite(hi) & np.isfinite(mid) & (slope > 0)
        o = np.where(ok, 0.5 * (lo - hi) / np.where(ok, slope, 1.0), 0.0)
    return np.clip(o, -MAX_OFFSET, MAX_OFFSET)


def soft_argmax(scores: np.ndarray, temperature: float) -> np.ndarray:
    """(..., 2r+1) scores around the chosen disparity -> the softmax-weighted mean offset."""
    r = scores.shape[-1] // 2
    ok = np.isfinite(scores)
    top = np.where(ok, scores, -np.inf).max(-1, keepdims=True)
    with np.errstate(invalid="ignore"):
        p = np.where(ok, np.exp((scores - top) / temperature), 0.0)
    ks = np.arange(-r, r + 1, dtype=np.float64)
    den = p.sum(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        o = np.where(den > 0, (p * ks).sum(-1) / np.where(den > 0, den, 1.0), 0.0)
    return np.clip(o, -MAX_OFFSET, MAX_OFFSET)


def offsets(values: np.ndarray, config: SubpixelConfig) -> np.ndarray:
    """(H, W, 2r+1) neighbourhood (``neighbourhood``; of costs for source 'cost', of scores for
    'score') -> (H, W) float32 offsets in [-0.5, 0.5]."""
    if config.fit == "soft_argmax":
        return soft_argmax(values, config.temperature).astype(np.float32)
    r = values.shape[-1] // 2
    v = values if config.source == "cost" else -values
    fit = parabola if config.fit == "parabola" else equiangular
    return fit(v[..., r - 1], v[..., r], v[..., r + 1]).astype(np.float32)


def offsets_reference(values: np.ndarray, config: SubpixelConfig) -> np.ndarray:
    """``offsets`` one pixel at a time, from the formulas in the module's docstring."""
    h, w, m = values.shape
    r = m // 2
    out = np.zeros((h, w), dtype=np.float32)
    for y in range(h):
        for x in range(w):
            v = [float(a) for a in values[y, x]]
            if config.fit == "soft_argmax":
                ws = [
                    (k - r, np.exp((a - max(b for b in v if np.isfinite(b))) / config.temperature))
                    for k, a in enumerate(v)
                    if np.isfinite(a)
                ]
                o = sum(k * p for k, p in ws) / sum(p for _, p in ws) if ws else 0.0
            else:
                c = v if config.source == "cost" else [-a for a in v]
                lo, mid, hi = c[r - 1], c[r], c[r + 1]
                o = 0.0
                if all(np.isfinite(a) for a in (lo, mid, hi)):
                    if config.fit == "parabola" and lo - 2 * mid + hi > 0:
                        o = 0.5 * (lo - hi) / (lo - 2 * mid + hi)
                    elif config.fit == "equiangular" and max(lo - mid, hi - mid) > 0:
                        o = 0.5 * (lo - hi) / max(lo - mid, hi - mid)
            out[y, x] = min(max(o, -MAX_OFFSET), MAX_OFFSET)
    return out


# ------------------------------------------------------------------------------------------------
# smoothing along the surface
# ------------------------------------------------------------------------------------------------
def smooth(disp: np.ndarray, valid: np.ndarray, diameter: int, sigma_disp: float) -> np.ndarray:
    """Bilateral filter of the valid sub-pixel disparities (OpenCV's, SIMD and threaded): the
    Gaussian-weighted mean over the disc of ``diameter`` (spatial sigma diameter / 2) of the
    neighbours, each also weighted by exp(-(d_n - d)^2 / (2 sigma_disp^2)).  Invalid pixels keep
    their value and are given a disparity far below every valid one, so they weigh nothing."""
    import cv2

    d = np.asarray(disp, dtype=np.float32)
    if diameter <= 1 or not valid.any():
        return d.copy()
    far = np.float32(d[valid].min() - 10.0 * sigma_disp - 1.0)
    src = np.where(valid, d, far).astype(np.float32)
    out = cv2.bilateralFilter(src, diameter, float(sigma_disp), diameter / 2.0)
    return np.where(valid, out, d).astype(np.float32)


def smooth_reference(
    disp: np.ndarray, valid: np.ndarray, diameter: int, sigma_disp: float
) -> np.ndarray:
    """``smooth`` one pixel at a time: the same disc, weights and border (OpenCV replicates the
    101 border: reflect without the edge pixel)."""
    d = np.asarray(disp, dtype=np.float64)
    out = d.astype(np.float32).copy()
    if diameter <= 1 or not valid.any():
        return out
    far = d[valid].min() - 10.0 * sigma_disp - 1.0
    src = np.where(valid, d, far)
    h, w = d.shape
    r = diameter // 2
    ss = diameter / 2.0

    def refl(i: int, n: int) -> int:
        while i < 0 or i >= n:
            i = -i if i < 0 else 2 * (n - 1) - i
        return i

    for y, x in zip(*np.nonzero(valid)):
        num = den = 0.0
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                if dy * dy + dx * dx > r * r:
                    continue
                v = src[refl(y + dy, h), refl(x + dx, w)]
                wgt = np.exp(-(dy * dy + dx * dx) / (2 * ss * ss)) * np.exp(
                    -((v - src[y, x]) ** 2) / (2 * sigma_disp * sigma_disp)
                )
                num += wgt * v
                den += wgt
        out[y, x] = num / den
    return out


def refine(
    index: np.ndarray,
    valid: np.ndarray,
    values: np.ndarray,
    config: SubpixelConfig,
) -> np.ndarray:
    """Integer disparities + their neighbourhood -> (H, W) float32 sub-pixel disparities (the
    offsets, then the smoothing where configured)."""
    disp = index.astype(np.float32) + offsets(values, config)
    if config.smooth_diameter:
        disp = smooth(disp, valid, config.smooth_diameter, config.smooth_sigma_disp)
    return disp

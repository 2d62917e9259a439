"""Patch sampling as in the paper (and Luo et al.): a left patch at pixels with GT, and the same rows
of the right image extended by D to the left, so every candidate match of every patch pixel is in
the crop.  Both crops also carry ``context`` pixels of real image on every side, so the features of
patch pixels see what they would see at inference on the whole image (instead of zero padding).

Concretely the left crop is rows [y0 - m, y0 + P + m), columns [x0 - m, x0 + P + m); the right crop
the same rows, columns [x0 - m - D, x0 + P + m).  The patch proper, where the loss is taken, is rows
[m, m + P), columns [m, m + P) of the left crop; left column lx meets right crop column lx + D - d
(the correlation's ``offset`` = D).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..matcher import to_gray
from .datasets import StereoSample

DEFAULT_PATCH = {"S4": 10, "S7": 28, "S9": 56}
# Luo et al.'s smoothed target over |d - d_gt| = 0, 1, 2
LUO_WEIGHTS = (0.5, 0.2, 0.05)


@dataclass(frozen=True)
class PatchConfig:
    patch: int = 28
    max_disp: int = 128
    context: int = 12
    pixels_per_patch: int = 64
    augment: bool = True

    def __post_init__(self) -> None:
        if self.patch < 1 or self.max_disp < 1 or self.context < 0 or self.pixels_per_patch < 1:
            raise ValueError(f"invalid patch config {self}")

    @property
    def crop_shape(self) -> tuple[int, int, int]:
        """(rows, left columns, right columns)"""
        side = self.patch + 2 * self.context
        return side, side, side + self.max_disp


@dataclass
class PatchBatch:
    left: torch.Tensor       # (B, 1, Hc, P + 2m) normalised
    right: torch.Tensor      # (B, 1, Hc, P + 2m + D)
    bi: torch.Tensor         # (P,) crop index of each target pixel
    yi: torch.Tensor         # (P,) row in the crop
    xi: torch.Tensor         # (P,) column in the left crop
    x_image: torch.Tensor    # (P,) column in the image (disparities d > x_image are impossible)
    y_image: torch.Tensor    # (P,) row in the image
    disparity: torch.Tensor  # (P,) float GT

    @property
    def batch_size(self) -> int:
        return self.left.shape[0]


def normalized_gray(img: np.ndarray) -> np.ndarray:
    g = to_gray(img)
    return ((g - g.mean()) / (g.std() + 1e-6)).astype(np.float32)


class _Prepared:
    def __init__(self, s: StereoSample, cfg: PatchConfig) -> None:
        pad = cfg.patch + cfg.context + cfg.max_disp
        self.pad = pad
        self.left = np.pad(normalized_gray(s.left), pad)
        self.right = np.pad(normalized_gray(s.right), pad)
        d = s.disparity
        ok = np.isfinite(d) & (d >= 0) & (d <= cfg.max_disp)
        self.ys, self.xs = np.nonzero(ok)
        self.disp = np.where(ok, d, np.nan).astype(np.float32)
        self.name = s.name


class PatchSampler:
    """Draws batches of crops from samples, each sample equally likely."""

    def __init__(self, samples: list[StereoSample], cfg: PatchConfig, seed: int = 0) -> None:
        self.cfg = cfg
        self.rng = np.random.default_rng(seed)
        self.items = [p for p in (_Prepared(s, cfg) for s in samples) if len(p.ys)]
        if not self.items:
            raise ValueError(f"no sample has GT within 0..{cfg.max_disp}")

    def sample(self, batch: int) -> PatchBatch:
        cfg, rng = self.cfg, self.rng
        P, m, D = cfg.patch, cfg.context, cfg.max_disp
        hc, wl, wr = cfg.crop_shape
        lefts, rights = np.empty((batch, hc, wl), np.float32), np.empty((batch, hc, wr), np.float32)
        bi, yi, xi, xim, yim, dd = [], [], [], [], [], []
        for b in range(batch):
            it = self.items[rng.integers(len(self.items))]
            k = rng.integers(len(it.ys))
            y, x = int(it.ys[k]), int(it.xs[k])
            y0, x0 = y - int(rng.integers(P)), x - int(rng.integers(P))
            r0, c0 = y0 - m + it.pad, x0 - m + it.pad
            lefts[b] = it.left[r0:r0 + hc, c0:c0 + wl]
            rights[b] = it.right[r0:r0 + hc, c0 - D:c0 - D + wr]
            rows = np.arange(y0, y0 + P)
            cols = np.arange(x0, x0 + P)
            inside_r = rows[(rows >= 0) & (rows < it.disp.shape[0])]
            inside_c = cols[(cols >= 0) & (cols < it.disp.shape[1])]
            gt = it.disp[np.ix_(inside_r, inside_c)]
            ry, rx = np.nonzero(np.isfinite(gt))
            if len(ry) > cfg.pixels_per_patch:
                sel = rng.choice(len(ry), cfg.pixels_per_patch, replace=False)
                ry, rx = ry[sel], rx[sel]
            iy, ix = inside_r[ry], inside_c[rx]
            bi.append(np.full(len(iy), b))
            yi.append(iy - y0 + m)
            xi.append(ix - x0 + m)
            xim.append(ix)
            yim.append(iy)
            dd.append(it.disp[iy, ix])
        yi_a, dd_a = np.concatenate(yi), np.concatenate(dd)
        if cfg.augment:
            lefts, rights, yi_a = self._augment(lefts, rights, np.concatenate(bi), yi_a)
        t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).long()  # noqa: E731
        return PatchBatch(torch.from_numpy(lefts)[:, None], torch.from_numpy(rights)[:, None], t(np.concatenate(bi)), t(yi_a), t(np.concatenate(xi)), t(np.concatenate(xim)), t(np.concatenate(yim)),
                          torch.from_numpy(dd_a.astype(np.float32)))

    def _augment(self, lefts, rights, bi, yi):
        """Only what keeps rectification: independent gain/offset/noise per view, and flipping
        both views upside down (rows stay epipolar lines, disparities unchanged)."""
        rng = self.rng
        n, hc, _ = lefts.shape
        for arr in (lefts, rights):
            arr *= rng.uniform(0.85, 1.15, (n, 1, 1)).astype(np.float32)
            arr += rng.uniform(-0.15, 0.15, (n, 1, 1)).astype(np.float32)
            arr += rng.normal(0, 0.05, arr.shape).astype(np.float32)
        flip = rng.random(n) < 0.5
        lefts[flip] = lefts[flip, ::-1].copy()
        rights[flip] = rights[flip, ::-1].copy()
        yi = np.where(flip[bi], hc - 1 - yi, yi)
        return lefts, rights, yi


def soft_targets(disparity: torch.Tensor, n_classes: int, smoothing: bool = True) -> torch.Tensor:
    """(P, D+1) target distribution: Luo et al.'s smoothed one-hot around round(d_gt), or one-hot."""
    c = disparity.round().long().clamp(0, n_classes - 1)
    t = torch.zeros(len(c), n_classes)
    if not smoothing:
        t[torch.arange(len(c)), c] = 1.0
        return t
    for off, wgt in zip(range(3), LUO_WEIGHTS):
        for sgn in ((0,) if off == 0 else (-1, 1)):
            k = c + sgn * off
            ok = (k >= 0) & (k < n_classes)
            t[torch.arange(len(c))[ok], k[ok]] += wgt
    return t / t.sum(1, keepdim=True)

"""Patch sampling as in the paper (and Luo et al.): a left patch at pixels with GT, and the same
rows of the right image extended by D to the left, so every candidate match of every patch pixel is
in the crop.  Both crops also carry ``context`` pixels of real image on every side, so the features
of patch pixels see what they would see at inference on the whole image (instead of zero padding).

Concretely the left crop is rows [y0 - m, y0 + P + m), columns [x0 - m, x0 + P + m); the right crop
the same rows, columns [x0 - m - D, x0 + P + m).  The patch proper, where the loss is taken, is
rows [m, m + P), columns [m, m + P) of the left crop; left column lx meets right crop column lx + D
- d (the correlation's ``offset`` = D).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from ..model.matcher import to_gray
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
    strip: int = 1  # patches side by side per crop (shared context / search range)
    scale: tuple[float, float] = (
        1.0,
        1.0,
    )  # scale augmentation range (log-uniform), both views + GT
    scale_prob: float = 1.0  # share of crops drawn at a random scale (when scale != (1, 1))
    v_jitter: float = 0.0  # max |vertical shift| of the right view, px (of the crop)
    photometric: str = "basic"  # basic: gain/offset/noise per view; strong: + ramp, blur; none
    hard_fraction: float = 0.0  # share of crops centred on a hard GT pixel (see PatchSampler)

    def __post_init__(self) -> None:
        if (
            self.patch < 1
            or self.max_disp < 1
            or self.context < 0
            or self.pixels_per_patch < 1
            or self.strip < 1
        ):
            raise ValueError(f"invalid patch config {self}")
        if not 0 < self.scale[0] <= self.scale[1] or not 0.0 <= self.scale_prob <= 1.0:
            raise ValueError(f"invalid scale range {self.scale} / probability {self.scale_prob}")
        if (
            self.v_jitter < 0
            or self.photometric not in ("basic", "strong", "none")
            or not 0.0 <= self.hard_fraction <= 1.0
        ):
            raise ValueError(f"invalid augmentation settings {self}")

    @property
    def crop_shape(self) -> tuple[int, int, int]:
        """(rows, left columns, right columns)"""
        side = self.patch + 2 * self.context
        wl = self.strip * self.patch + 2 * self.context
        return side, wl, wl + self.max_disp

    @property
    def warps(self) -> bool:
        """Crops go through the resampling path (scale or jitter on)."""
        return self.augment and (self.scale != (1.0, 1.0) or self.v_jitter > 0)


@dataclass
class PatchBatch:
    left: torch.Tensor  # (B, 1, Hc, strip P + 2m) normalised
    right: torch.Tensor  # (B, 1, Hc, strip P + 2m + D)
    bi: torch.Tensor  # (P,) crop index of each target pixel
    yi: torch.Tensor  # (P,) row in the crop
    xi: torch.Tensor  # (P,) column in the left crop
    x_image: torch.Tensor  # (P,) column in the image (disparities d > x_image are impossible)
    y_image: torch.Tensor  # (P,) row in the image
    disparity: torch.Tensor  # (P,) float GT

    @property
    def batch_size(self) -> int:
        return self.left.shape[0]


def normalized_gray(img: np.ndarray) -> np.ndarray:
    g = to_gray(img)
    return ((g - g.mean()) / (g.std() + 1e-6)).astype(np.float32)


HARD_KINDS = ("textureless", "large_disparity", "left_border")


class _Prepared:
    def __init__(self, s: StereoSample, cfg: PatchConfig) -> None:
        pad = cfg.patch * cfg.strip + cfg.context + cfg.max_disp
        self.pad = pad
        gl, gr = normalized_gray(s.left), normalized_gray(s.right)
        self.left = np.pad(gl, pad)
        self.right = np.pad(gr, pad)
        d = s.disparity
        fin = np.isfinite(d) & (d >= 0)
        ok = fin & (d <= cfg.max_disp)
        self.ys, self.xs = np.nonzero(ok)
        self.disp = np.where(ok, d, np.nan).astype(np.float32)
        self.disp_raw = np.where(fin, d, np.nan).astype(
            np.float32
        )  # the scaled path applies d' <= D itself
        self.name = s.name
        self.hard: dict[str, np.ndarray] = {}
        if cfg.augment and cfg.warps:
            from .augment import antialias_levels

            self.left_levels, self.right_levels = antialias_levels(gl), antialias_levels(gr)
        if cfg.hard_fraction > 0 and len(self.ys):
            self.hard = hard_pixels(
                gl, self.ys, self.xs, self.disp[self.ys, self.xs], cfg.max_disp
            )


def hard_pixels(
    gray: np.ndarray, ys: np.ndarray, xs: np.ndarray, d: np.ndarray, max_disp: int
) -> dict[str, np.ndarray]:
    """Indices into (ys, xs) of the GT pixels a uniform draw starves: the frame's least textured
    quarter (mean gradient magnitude over 7x7), its largest disparities (top 15 %), and pixels with
    x < D (the right crop reaches past the image border there)."""
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)
    tex = cv2.blur(np.sqrt(gx * gx + gy * gy), (7, 7))[ys, xs]
    kinds = {
        "textureless": np.nonzero(tex <= np.quantile(tex, 0.25))[0],
        "large_disparity": np.nonzero(d >= max(np.quantile(d, 0.85), 1.0))[0],
        "left_border": np.nonzero(xs < max_disp)[0],
    }
    return {k: v for k, v in kinds.items() if len(v)}


class PatchSampler:
    """Draws batches of crops from samples: each sample equally likely (or with ``weights``), a GT
    pixel uniformly in it (with ``hard_fraction``: from one of its hard pixel kinds), a crop of
    ``strip`` patches around it."""

    def __init__(
        self,
        samples: list[StereoSample],
        cfg: PatchConfig,
        seed: int = 0,
        weights: list[float] | None = None,
    ) -> None:
        self.cfg = cfg
        self.rng = np.random.default_rng(seed)
        if weights is not None and len(weights) != len(samples):
            raise ValueError(f"{len(weights)} weights for {len(samples)} samples")
        prepared = [
            (_Prepared(s, cfg), 1.0 if weights is None else float(weights[i]))
            for i, s in enumerate(samples)
        ]
        keep = [(p, w) for p, w in prepared if len(p.ys) and w > 0]
        if not keep:
            raise ValueError(f"no sample has GT within 0..{cfg.max_disp} (and weight > 0)")
        self.items = [p for p, _ in keep]
        w = np.array([w for _, w in keep], np.float64)
        self.p = None if weights is None else w / w.sum()

    def _pick(self):
        cfg, rng = self.cfg, self.rng
        it = (
            self.items[rng.integers(len(self.items))]
            if self.p is None
            else self.items[rng.choice(len(self.items), p=self.p)]
        )
        if cfg.hard_fraction > 0 and it.hard and rng.random() < cfg.hard_fraction:
            kinds = list(it.hard.values())
            pool = kinds[rng.integers(len(kinds))]
            k = pool[rng.integers(len(pool))]
        else:
            k = rng.integers(len(it.ys))
        return it, int(it.ys[k]), int(it.xs[k])

    def sample(self, batch: int) -> PatchBatch:
        """``batch`` crops (``batch * strip`` patches)."""
        cfg, rng = self.cfg, self.rng
        P, m, S = cfg.patch, cfg.context, cfg.strip
        hc, wl, wr = cfg.crop_shape
        lefts, rights = (
            np.empty((batch, hc, wl), np.float32),
            np.empty((batch, hc, wr), np.float32),
        )
        bi, yi, xi, xim, yim, dd = [], [], [], [], [], []
        for b in range(batch):
            it, y, x = self._pick()
            if cfg.warps:
                gy, gx, gd = self._warped(it, y, x, lefts, rights, b)
            else:
                gy, gx, gd = self._sliced(it, y, x, lefts, rights, b)
            # up to pixels_per_patch GT pixels in each of the strip's patches
            y0, x0 = gy, gx
            for sp in range(S):
                sel = np.nonzero(np.isfinite(gd[:, sp * P : (sp + 1) * P]))
                ry, rx = sel[0], sel[1] + sp * P
                if len(ry) > cfg.pixels_per_patch:
                    pick = rng.choice(len(ry), cfg.pixels_per_patch, replace=False)
                    ry, rx = ry[pick], rx[pick]
                bi.append(np.full(len(ry), b))
                yi.append(ry + m)
                xi.append(rx + m)
                xim.append(x0 + rx)
                yim.append(y0 + ry)
                dd.append(gd[ry, rx])
        yi_a, dd_a = np.concatenate(yi), np.concatenate(dd)
        if cfg.augment:
            lefts, rights, yi_a = self._augment(lefts, rights, np.concatenate(bi), yi_a)
        t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).long()  # noqa: E731
        return PatchBatch(
            torch.from_numpy(lefts)[:, None],
            torch.from_numpy(rights)[:, None],
            t(np.concatenate(bi)),
            t(yi_a),
            t(np.concatenate(xi)),
            t(np.concatenate(xim)),
            t(np.concatenate(yim)),
            torch.from_numpy(dd_a.astype(np.float32)),
        )

    def _sliced(self, it, y, x, lefts, rights, b):
        """Crop b by slicing the padded frame; returns the patch area's first image row / column
        and its GT (P, strip P), NaN where none."""
        cfg, rng = self.cfg, self.rng
        P, m, D = cfg.patch, cfg.context, cfg.max_disp
        hc, wl, wr = cfg.crop_shape
        y0, x0 = y - int(rng.integers(P)), x - int(rng.integers(P * cfg.strip))
        r0, c0 = y0 - m + it.pad, x0 - m + it.pad
        lefts[b] = it.left[r0 : r0 + hc, c0 : c0 + wl]
        rights[b] = it.right[r0 : r0 + hc, c0 - D : c0 - D + wr]
        hh, ww = it.disp.shape
        gt = np.full((P, P * cfg.strip), np.nan, np.float32)
        ys0, ys1, xs0, xs1 = max(0, y0), min(hh, y0 + P), max(0, x0), min(ww, x0 + P * cfg.strip)
        if ys1 > ys0 and xs1 > xs0:
            gt[ys0 - y0 : ys1 - y0, xs0 - x0 : xs1 - x0] = it.disp[ys0:ys1, xs0:xs1]
        return y0, x0, gt

    def _warped(self, it, y, x, lefts, rights, b):
        """Crop b through augment.warp_crop: both views (and the GT) scaled by one factor s, the
        right view shifted vertically by up to v_jitter px.  Coordinates returned are those of the
        scaled image (disparities there are s times the frame's, the left border still at x =
        0)."""
        from .augment import level_for, source_index, warp_crop

        cfg, rng = self.cfg, self.rng
        P, m, D = cfg.patch, cfg.context, cfg.max_disp
        hc, wl, wr = cfg.crop_shape
        lo, hi = cfg.scale
        s = 1.0
        if (lo, hi) != (1.0, 1.0) and rng.random() < cfg.scale_prob:
            s = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
        yc, xc = int(round(s * (y + 0.5) - 0.5)), int(round(s * (x + 0.5) - 0.5))
        y0, x0 = yc - int(rng.integers(P)), xc - int(rng.integers(P * cfg.strip))
        dy = float(rng.uniform(-cfg.v_jitter, cfg.v_jitter)) if cfg.v_jitter > 0 else 0.0
        lv = level_for(s) if s < 1.0 else 0
        lefts[b] = warp_crop(it.left_levels[lv], s, x0 - m, y0 - m, wl, hc)
        rights[b] = warp_crop(it.right_levels[lv], s, x0 - m - D, y0 - m + dy, wr, hc)
        hh, ww = it.disp_raw.shape
        sy = source_index(np.arange(y0, y0 + P, dtype=np.float64), s)
        sx = source_index(np.arange(x0, x0 + P * cfg.strip, dtype=np.float64), s)
        oky, okx = (sy >= 0) & (sy < hh), (sx >= 0) & (sx < ww)
        gt = np.full((P, P * cfg.strip), np.nan, np.float32)
        if oky.any() and okx.any():
            sub = it.disp_raw[np.ix_(sy[oky], sx[okx])] * np.float32(s)
            gt[np.ix_(oky, okx)] = np.where(sub <= D, sub, np.nan)
        return y0, x0, gt

    def _augment(self, lefts, rights, bi, yi):
        """Only what keeps rectification: independent photometric changes per view (augment.py),
        and flipping both views upside down (rows stay epipolar lines, disparities unchanged)."""
        from .augment import photometric

        rng = self.rng
        n, hc, _ = lefts.shape
        for arr in (lefts, rights):
            photometric(
                arr,
                rng,
                None if self.cfg.photometric == "none" else self.cfg.photometric == "strong",
            )
        flip = rng.random(n) < 0.5
        lefts[flip] = lefts[flip, ::-1].copy()
        rights[flip] = rights[flip, ::-1].copy()
        yi = np.where(flip[bi], hc - 1 - yi, yi)
        return lefts, rights, yi


def soft_targets(disparity: torch.Tensor, n_classes: int, smoothing: bool = True) -> torch.Tensor:
    """(P, D+1) target distribution: Luo et al.'s smoothed one-hot around round(d_gt), or
    one-hot."""
    c = disparity.round().long().clamp(0, n_classes - 1)
    t = torch.zeros(len(c), n_classes)
    if not smoothing:
        t[torch.arange(len(c)), c] = 1.0
        return t
    for off, wgt in zip(range(3), LUO_WEIGHTS):
        for sgn in (0,) if off == 0 else (-1, 1):
            k = c + sgn * off
            ok = (k >= 0) & (k < n_classes)
            t[torch.arange(len(c))[ok], k[ok]] += wgt
    return t / t.sum(1, keepdim=True)

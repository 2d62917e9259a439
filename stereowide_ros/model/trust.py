"""The calibrated confidence: the probability that a published disparity is within 3 px of the
truth (docs/accuracy.md, "Published pixels"; docs/ros.md, "Which pixels to trust").

The network's softmax probability of the chosen disparity ranks pixels well but is not a
probability of being right (pooled over the train split, pixels at 0.3-0.4 are right 99 % of the
time).  A logistic model over a few per-pixel cues, fitted on the train split for each shipped
network (training/trust.py; its JSON beside the weights, ``<weights>.trust.json``), turns them
into one: the softmax at SGM's choice and the network's own peak (where SGM overrode the
network), the local spread of the disparities (wrong pixels come in noisy patches), the image's
texture and saturation, the disparity relative to D (a surface beyond D matches near D), the
image borders, SGM's own mask: how far away the nearest pixel SGM did not keep is and how
many such pixels are around (wrong matches gather around occlusions and the patches the
left-right check rejects), and two opinions independent of the network: whether OpenCV's
block-matching SGBM finds the same disparity, and how well the right image, shifted by the
disparity, reproduces the left one (a pixel with no true match, off the right image or beyond
D, matches neither way).  A model fitted before a cue existed has no weights for it and
predicts what it did.  Every cue is a pure function of the readout, the two images and SGM's
mask (a few box filters, a distance transform, one SGBM run and elementwise numpy over the
frame; the node figures in docs/performance.md include it)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# the raw cues, in the order trust_inputs stacks them
INPUTS = (
    "softmax",
    "peak",
    "spread",
    "texture",
    "d_rel",
    "saturated",
    "from_bottom",
    "from_top",
    "x_rel",
    "hole_dist",
    "holes_around",
    "sgbm_diff",
    "sgbm_has",
    "photo",
)
WINDOW = 5  # px, the local window of spread, texture and saturation
BORDER_PX = 8.0  # the border terms decay over this many px
# the holes' window: on the train split's 2-fold check by frame a 31 px share of holes with the
# distance ranked better than 11 or 21 px (docs/accuracy.md, "Published pixels")
HOLE_WINDOW = 31
HOLE_PX = 4.0  # the near-hole term decays over this many px
HOLE_DIST_CAP = 64.0  # px: farther is as good as no hole in the frame
AGREE_CAP = 64.0  # px: SGBM's disparity this far off (or none) is no agreement at all
PHOTO_WINDOW = 5  # px, the window of the photometric residual


def trust_inputs(
    softmax: np.ndarray,
    peak: np.ndarray,
    index: np.ndarray,
    gray: np.ndarray,
    max_disparity: int,
    kept: np.ndarray,
    right_gray: np.ndarray,
    disparity: np.ndarray,
) -> np.ndarray:
    """(len(INPUTS), H, W) float32 cues of one readout.  ``softmax``: probability of the chosen
    disparity; ``peak``: the network's largest probability; ``index``: the chosen integer
    disparities; ``gray``, ``right_gray``: the left and right images, uint8; ``kept``: bool, the
    pixels SGM kept (its left-right check, occlusion and range tests; before any confidence
    threshold); ``disparity``: the published (sub-pixel) disparities, which SGBM's agreement and
    the residual judge, all at the resolution the match ran at (so a downscaled profile's
    distances are in its px: each profile has its own fit)."""
    import cv2  # here, not at import: the package imports without OpenCV's pools and allocations

    h, w = index.shape
    shapes = (softmax.shape, peak.shape, gray.shape, kept.shape, right_gray.shape, disparity.shape)
    if any(sh != (h, w) for sh in shapes):
        raise ValueError(
            f"trust_inputs: shapes differ: softmax {softmax.shape}, peak {peak.shape}, "
            f"index {index.shape}, gray {gray.shape}, kept {kept.shape}, "
            f"right_gray {right_gray.shape}, disparity {disparity.shape}"
        )
    d = index.astype(np.float32)
    k = (WINDOW, WINDOW)
    mean = cv2.blur(d, k)
    spread = np.sqrt(np.maximum(cv2.blur(d * d, k) - mean * mean, 0.0))
    g = gray.astype(np.float32)
    texture = cv2.blur(np.abs(cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)), k)
    saturated = cv2.blur(((gray >= 250) | (gray <= 5)).astype(np.float32), k)
    yy = np.arange(h, dtype=np.float32)[:, None] * np.ones((1, w), np.float32)
    xx = np.ones((h, 1), np.float32) * np.arange(w, dtype=np.float32)[None, :]
    D = float(max(1, max_disparity))
    keep8 = np.ascontiguousarray(kept, dtype=np.uint8)
    # px to the nearest pixel SGM did not keep (the exact Euclidean distance; a frame without
    # holes gets the cap everywhere: OpenCV would give 1.8e19, whose square overflows).
    # OpenCV's last bits depend on its thread count (up to 4e-6 in the squared distance at
    # KITTI size), so the squares are rounded to the integers they are: the node and a tool on
    # another thread count publish the same confidences
    if keep8.all():
        hole_dist = np.full((h, w), HOLE_DIST_CAP, np.float32)
    else:
        near = cv2.distanceTransform(keep8, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        hole_dist = np.minimum(np.sqrt(np.rint(near * near)), HOLE_DIST_CAP)
    holes = cv2.blur((1 - keep8).astype(np.float32), (HOLE_WINDOW, HOLE_WINDOW))
    disp = np.nan_to_num(disparity.astype(np.float32), nan=0.0)
    sgbm_diff, sgbm_has = second_opinion(gray, right_gray, disp, max_disparity)
    out = np.stack(
        [
            np.nan_to_num(softmax, nan=0.0),
            np.nan_to_num(peak, nan=0.0),
            spread,
            texture,
            d / D,
            saturated,
            h - 1 - yy,
            yy,
            xx / D,
            hole_dist,
            holes,
            sgbm_diff,
            sgbm_has,
            photometric_residual(gray, right_gray, disp),
        ]
    )
    return out.astype(np.float32)


def second_opinion(
    gray: np.ndarray, right_gray: np.ndarray, disparity: np.ndarray, max_disparity: int
) -> tuple[np.ndarray, np.ndarray]:
    """(|disparity - SGBM's| capped at AGREE_CAP, SGBM found one: 0/1) per pixel, float32.
    SGBM (OpenCV's recommendations in 3-way mode over the same range) matches blocks of pixel
    intensities: it shares none of the network's errors of learning, so where the two agree a
    pixel is more likely right (on the train split's 2-fold check it ranked better than every
    other cue added to the mask cues, docs/accuracy.md).  Its output does not depend on OpenCV's
    thread count (checked on 1-16 threads), so neither does the confidence."""
    from .sgbm import recommended_3way, run_sgbm  # cv2 at call, not at import

    sg = run_sgbm(gray, right_gray, recommended_3way(), max(1, int(max_disparity)))
    has = np.isfinite(sg)
    diff = np.abs(sg - disparity)  # NaN where SGBM has none
    diff[~has] = AGREE_CAP
    return np.minimum(diff, AGREE_CAP).astype(np.float32), has.astype(np.float32)


def photometric_residual(gray: np.ndarray, right_gray: np.ndarray, disparity: np.ndarray):
    """(H, W) float32: the mean over PHOTO_WINDOW x PHOTO_WINDOW px of |L(x, y) - R(x - d, y)|,
    R linearly interpolated along the row and clamped to the image (grey levels).  A match that
    the images do not support (no counterpart in the right image, a surface beyond D matched
    near D) leaves a large residual even where the network's softmax is sure."""
    import cv2

    h, w = gray.shape
    xs = np.clip(np.arange(w, dtype=np.float32)[None, :] - disparity, 0.0, np.float32(w - 1))
    x0 = np.floor(xs).astype(np.int64)
    x1 = np.minimum(x0 + 1, w - 1)
    f = (xs - x0).astype(np.float32)
    r = right_gray.astype(np.float32)
    rows = np.arange(h)[:, None]
    warped = r[rows, x0] * (1 - f) + r[rows, x1] * f
    res = np.abs(gray.astype(np.float32) - warped)
    return cv2.blur(res, (PHOTO_WINDOW, PHOTO_WINDOW)).astype(np.float32)


def _terms(raw: np.ndarray) -> dict[str, np.ndarray]:
    """The model's continuous terms from the raw cues (same for fitting and prediction)."""
    soft, peak, spread, texture, d_rel, sat, bottom, top, x_rel, hole_dist, holes = raw[:11]
    sgbm_diff, sgbm_has, photo = raw[11:14]
    lph = np.log1p(photo)
    lc = np.log(soft + 1e-4)
    lp = np.log(peak + 1e-4)
    ls = np.log1p(spread)
    lt = np.log1p(texture)
    return {
        "log_softmax": lc,
        "log_peak": lp,
        "log_ratio": lc - lp,
        "log_spread": ls,
        "log_texture": lt,
        "d_rel": d_rel,
        "d_rel_sq": d_rel * d_rel,
        "saturated": sat,
        "bottom": np.exp(-bottom / BORDER_PX),
        "top": np.exp(-top / BORDER_PX),
        "left_band": (x_rel < 1.0).astype(np.float32),
        "log_softmax_x_spread": lc * ls,
        "log_softmax_x_texture": lc * lt,
        "log_spread_sq": ls * ls,
        "log_hole_dist": np.log1p(hole_dist),
        "near_hole": np.exp(-hole_dist / HOLE_PX),
        "holes_around": holes,
        "sqrt_holes_around": np.sqrt(np.maximum(holes, 0.0)),
        "sgbm_within_1": ((sgbm_has > 0) & (sgbm_diff <= 1)).astype(np.float32),
        "sgbm_within_3": ((sgbm_has > 0) & (sgbm_diff > 1) & (sgbm_diff <= 3)).astype(np.float32),
        "sgbm_off": ((sgbm_has > 0) & (sgbm_diff > 3)).astype(np.float32),
        "log_sgbm_diff": np.log1p(np.where(sgbm_has > 0, sgbm_diff, 0.0)),
        "log_photo": lph,
        "log_photo_sq": lph * lph,
    }


# piecewise-constant terms: one weight per bin of these terms (edges fixed, not fitted)
# float32 edges: the terms are float32, and numpy would copy every term to float64 to compare
BINS = {
    "log_softmax": np.linspace(-9.0, 0.0, 13, dtype=np.float32),
    "log_spread": np.linspace(0.0, 3.0, 10, dtype=np.float32),
    "log_texture": np.linspace(0.0, 6.0, 10, dtype=np.float32),
    "d_rel": np.linspace(0.0, 1.0, 10, dtype=np.float32),
    "log_ratio": np.linspace(-6.0, 0.0, 10, dtype=np.float32),
}


def design(raw: np.ndarray) -> tuple[list[str], np.ndarray]:
    """(column names, (N, columns) float64) of the cues ``raw`` (len(INPUTS), N): what the
    logistic model is fitted on (training/trust.py)."""
    t = _terms(raw)
    names, cols = list(t), list(t.values())
    for name, edges in BINS.items():
        b = np.digitize(t[name], edges)
        for k in range(1, len(edges)):
            names.append(f"{name}_bin{k}")
            cols.append((b == k).astype(np.float32))
    return names, np.stack(cols, 1).astype(np.float64)


@dataclass(frozen=True)
class TrustModel:
    """P(|d - d_true| <= 3 px) = sigmoid(bias + sum coef * term + sum bin weights)."""

    bias: float
    coef: dict[str, float]  # continuous terms of _terms
    bins: dict[str, list[float]]  # per BINS term: the weight of bins 0..len(edges)
    meta: dict

    def probability(self, raw: np.ndarray) -> np.ndarray:
        """(H, W) float32 probability from trust_inputs' (len(INPUTS), H, W) cues, computed
        term by term (no design matrix of some 50 columns per pixel)."""
        t = _terms(raw)
        # float32 throughout (a frame's worth of float64 temporaries cost as much as the cues):
        # the logit's rounding, ~1e-6 of it, is far below what a probability threshold resolves
        logit = np.full(raw.shape[1:], self.bias, np.float32)
        for name, c in self.coef.items():
            logit += np.float32(c) * t[name]
        for name, weights in self.bins.items():
            logit += np.asarray(weights, np.float32)[np.digitize(t[name], BINS[name])]
        np.clip(logit, -50, 50, out=logit)
        return (1.0 / (1.0 + np.exp(-logit))).astype(np.float32)

    @classmethod
    def from_design_weights(cls, names: list[str], w: np.ndarray, bias: float, meta: dict):
        """From the weights of ``design``'s columns (unstandardised) and the intercept."""
        coef = {n: float(v) for n, v in zip(names, w) if "_bin" not in n}
        bins = {}
        for name, edges in BINS.items():
            table = [0.0] * (len(edges) + 1)  # bins 0 and len(edges): outside the edges
            for k in range(1, len(edges)):
                table[k] = float(w[names.index(f"{name}_bin{k}")])
            bins[name] = table
        return cls(float(bias), coef, bins, meta)

    def to_json(self) -> str:
        return json.dumps(
            {"bias": self.bias, "coef": self.coef, "bins": self.bins, "meta": self.meta}, indent=1
        )

    @classmethod
    def from_json(cls, text: str, source: str = "trust model") -> "TrustModel":
        try:
            d = json.loads(text)
            model = cls(
                float(d["bias"]), dict(d["coef"]), dict(d["bins"]), dict(d.get("meta", {}))
            )
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"{source}: not a trust model ({exc})") from exc
        terms = set(_terms(np.zeros((len(INPUTS), 1, 1), np.float32)))
        unknown = (set(model.coef) - terms) | (set(model.bins) - set(BINS))
        bad_len = [n for n, t in model.bins.items() if n in BINS and len(t) != len(BINS[n]) + 1]
        if unknown or bad_len:
            raise ValueError(f"{source}: unknown terms {sorted(unknown)} or bad bins {bad_len}")
        return model


def calibrated(has_trust: bool, refine: str) -> bool:
    """Whether a matcher's confidence is the calibrated probability: its weights have a trust
    model and SGM runs (the model is fitted on SGM's output; the raw readout keeps the softmax)."""
    return has_trust and refine == "sgm"


def sidecar(weights: str | Path) -> Path:
    """Where the trust model of a weights file lives: ``<weights>.trust.json`` beside it."""
    p = Path(weights)
    return (
        p.with_name(p.name + ".trust.json") if p.suffix != ".pt" else p.with_suffix(".trust.json")
    )


def load_trust(weights: str | Path) -> TrustModel | None:
    """The trust model fitted for ``weights``, or None where none was fitted (then the
    confidence is the network's softmax probability)."""
    path = sidecar(weights)
    if not path.is_file():
        return None
    return TrustModel.from_json(path.read_text(), str(path))

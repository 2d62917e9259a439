"""Semi-global matching (Hirschmüller 2008) on the network's matching cost, with a left-right
check on the aggregated costs, a left-band policy and hole filling (docs/design.md,
"Regularisation").

Two implementations of every step, compared bit for bit by the tests:
  * the C kernels of ``native/sgm_kernel.c`` (built on first use, as ``native/corr_kernel.c``;
    their drivers are in ``native/sgm.py``), run by ``regularise``;
  * a numpy reference (``*_reference``): per-direction recursion over whole rows or columns at a
    time, short enough to check by eye; also the fallback where no compiler is available.

Cost: the network's scores s(p, d) (higher = better match) become
    C(p, d) = round(min(best(p) - s(p, d), cost_cap) * QUANT)      (uint16, 0 at the best score)
where best(p) is the pixel's best score over the disparities it can see (d <= x); disparities
past the left border and NaN scores cost the cap.  P1, P2 and the cap are in score units (the
network's logits) and quantised the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


QUANT = 16.0  # quantisation steps per score unit
MAX_CAP = 64.0  # bounds that keep every sum inside uint16 (see native/sgm_kernel.c)
MAX_P1 = 64.0
MAX_P2 = 256.0
MAX_P2_GRADIENT = 64.0
SUBPIXEL_STEP = 1.0 / 16.0  # published sub-pixel disparities are multiples of this (delta_d)

PATHS = {
    4: ((0, 1), (0, -1), (1, 0), (-1, 0)),
    8: ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1)),
}

VALID, MISMATCH, OCCLUDED = 0, 1, 2
# the best match lies beyond the published range (the guard band searched past D): a surface
# nearer than D reaches; never filled, and never the value a hole is filled with
BEYOND = 3
REFINES = (
    "none",
    "sgm",
)  # the readout's choices: the paper's raw argmax / SGM on the network's cost
# InferenceConfig.precision's choices; here (numpy only) so that the node can validate them without
# torch
PRECISIONS = ("fp32", "bf16", "int16", "int8", "auto")


@dataclass(frozen=True)
class SgmConfig:
    """The regularisation's settings.  Defaults chosen on the train split (docs/accuracy.md)."""

    p1: float = 10.0  # penalty for a 1 px disparity change between neighbours (score units)
    p2: float = 96.0  # penalty for larger changes (score units, >= p1)
    paths: int = 4  # aggregation directions: 4 (rows, columns) or 8 (+ diagonals)
    # P2 / (1 + p2_gradient * |dI|) across intensity steps dI in [0, 1]; 0 = off
    p2_gradient: float = 8.0
    cost_cap: float = 4.0  # matching costs (best score - score) are capped here (score units)
    band_margin: int = 6  # left band: see left_band_mask; < 0 = off
    fill_holes: bool = False  # publish filled pixels as valid (else as invalid)

    def __post_init__(self) -> None:
        if self.paths not in PATHS:
            raise ValueError(f"sgm paths must be 4 or 8, got {self.paths}")
        for name, lo, hi in (
            ("p1", 0.0, MAX_P1),
            ("p2", 0.0, MAX_P2),
            ("cost_cap", 1.0 / QUANT, MAX_CAP),
            ("p2_gradient", 0.0, MAX_P2_GRADIENT),
        ):
            v = getattr(self, name)
            if not (lo <= v <= hi):  # also refuses NaN
                raise ValueError(f"sgm {name} must be in [{lo:g}, {hi:g}], got {v}")
        if self.p2 < self.p1:
            raise ValueError(f"sgm p2 ({self.p2}) must be >= p1 ({self.p1})")
        if self.band_margin > 1024:
            raise ValueError(f"sgm band_margin must be <= 1024, got {self.band_margin}")

    def quantised(self) -> tuple[int, int, int, int]:
        """(cap, P1, P2, gradient factor) as the kernels' integers."""
        return (
            int(np.rint(np.float32(self.cost_cap) * np.float32(QUANT))),
            int(round(self.p1 * QUANT)),
            int(round(self.p2 * QUANT)),
            int(round(self.p2_gradient * 256.0)),
        )


@dataclass
class SgmResult:
    disparity: np.ndarray  # (H, W) float32: the regularised disparity, filled where ``filled``
    valid: np.ndarray  # (H, W) bool: passed every check (not filled)
    filled: np.ndarray  # (H, W) bool: invalid pixels that received a filled value
    kind: np.ndarray  # (H, W) uint8: VALID, MISMATCH, OCCLUDED or BEYOND (before filling)
    index: (
        np.ndarray
    )  # (H, W) int32: the aggregated costs' argmin d_L (before sub-pixel and filling)
    # (H, W) float32: log-sum-exp of the finite scores over d <= min(D, x) (logsumexp_reference),
    # for the confidence; from the costs pass
    lse: np.ndarray | None = None
    # (H, W) float32: the best score over the same disparities (the network's own peak; for the
    # calibrated confidence, model/trust.py); from the costs pass
    best: np.ndarray | None = None


# ------------------------------------------------------------------------------------------------
# numpy reference
# ------------------------------------------------------------------------------------------------
def costs_reference(vol: np.ndarray, cost_cap: float) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, D+1) float32 scores -> (uint16 costs, per-pixel best score (NaN where none))."""
    vol = np.asarray(vol, dtype=np.float32)
    h, w, n = vol.shape
    d = np.arange(n)[None, None, :]
    x = np.arange(w)[None, :, None]
    ok = (d <= x) & np.isfinite(vol)
    best = np.where(ok, vol, -np.inf).max(-1)
    cap = np.float32(cost_cap)
    v = np.minimum(best[..., None] - vol, cap)
    capq = np.rint(cap * np.float32(QUANT))
    c = np.where(ok, np.rint(v * np.float32(QUANT)), capq).astype(np.uint16)
    best = np.where(ok.any(-1), best, np.nan).astype(np.float32)
    return c, best


def logsumexp_reference(vol: np.ndarray) -> np.ndarray:
    """(H, W, D+1) float32 scores -> the log-sum-exp over each pixel's finite scores at
    d <= min(D, x) (what its softmax normalises by), NaN where one of them is NaN or +inf or none
    is finite."""
    vol = np.asarray(vol, dtype=np.float64)
    h, w, n = vol.shape
    inside = np.arange(n)[None, None, :] <= np.arange(w)[None, :, None]
    ok = inside & np.isfinite(vol)
    bad = (inside & (np.isnan(vol) | (vol == np.inf))).any(-1) | ~ok.any(-1)
    best = np.where(ok, vol, -np.inf).max(-1)
    best_safe = np.where(bad, 0.0, best)
    e = np.where(ok, np.exp(np.where(ok, vol, 0.0) - best_safe[..., None]), 0.0).sum(-1)
    with np.errstate(divide="ignore"):
        lse = best_safe + np.log(e)
    return np.where(bad, np.nan, lse).astype(np.float32)


def _p2_eff(p1: int, p2: int, kq: int, g: np.ndarray) -> np.ndarray:
    if kq == 0:
        return np.full(g.shape, max(p1, p2), dtype=np.int64)
    return np.maximum(p1, (np.int64(p2) * 65280) // (65280 + np.int64(kq) * g.astype(np.int64)))


def _step(c: np.ndarray, prev: np.ndarray, p1: int, p2e: np.ndarray) -> np.ndarray:
    """L = C + min(L'(d), L'(d -+ 1) + P1, min L' + P2) - min L', rows of (N, D+1) int64."""
    big = np.full(prev.shape[:-1] + (1,), 1 << 30, dtype=np.int64)
    lo = np.concatenate([big, prev[:, :-1]], -1) + p1
    hi = np.concatenate([prev[:, 1:], big], -1) + p1
    mn = prev.min(-1, keepdims=True)
    v = np.minimum(np.minimum(prev, lo), np.minimum(hi, mn + p2e[:, None]))
    return c + v - mn


def aggregate_direction_reference(
    cost: np.ndarray, gray: np.ndarray, dy: int, dx: int, p1: int, p2: int, kq: int
) -> np.ndarray:
    """L_r for one direction r = (dy, dx), as int64 (H, W, D+1): whole rows (dy != 0) or whole
    columns (dy == 0) at a time, each from the previous one."""
    c = cost.astype(np.int64)
    g = gray.astype(np.int64)
    h, w, n = c.shape
    L = np.zeros_like(c)
    if dy == 0:  # along rows: column by column
        order = range(w) if dx > 0 else range(w - 1, -1, -1)
        first = True
        for x in order:
            if first:
                L[:, x] = c[:, x]
                first = False
                continue
            px = x - dx
            p2e = _p2_eff(p1, p2, kq, np.abs(g[:, x] - g[:, px]))
            L[:, x] = _step(c[:, x], L[:, px], p1, p2e)
        return L
    order = range(h) if dy > 0 else range(h - 1, -1, -1)
    first = True
    for y in order:
        if first:
            L[y] = c[y]
            first = False
            continue
        py = y - dy
        xs = np.arange(w)
        px = xs - dx
        inside = (px >= 0) & (px < w)
        L[y] = c[y]
        if inside.any():
            xi, pi = xs[inside], px[inside]
            p2e = _p2_eff(p1, p2, kq, np.abs(g[y, xi] - g[py, pi]))
            L[y, xi] = _step(c[y, xi], L[py, pi], p1, p2e)
    return L


def aggregate_reference(cost: np.ndarray, gray: np.ndarray, config: SgmConfig) -> np.ndarray:
    """S = sum over the configured paths of L_r, uint16 (H, W, D+1)."""
    _, p1, p2, kq = config.quantised()
    S = np.zeros(cost.shape, dtype=np.int64)
    for dy, dx in PATHS[config.paths]:
        S += aggregate_direction_reference(cost, gray, dy, dx, p1, p2, kq)
    return S.astype(np.uint16)


def readout_reference(S: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(left disparity argmin, sub-pixel offset, right-view disparity) from S (see
    native/sgm_kernel.c)."""
    h, w, n = S.shape
    D = n - 1
    s = S.astype(np.int64)
    d = np.arange(n)[None, None, :]
    x = np.arange(w)[None, :, None]
    big = np.int64(1 << 40)
    dl = np.where(d <= x, s, big).argmin(-1)
    m = np.minimum(np.arange(w), D)[None, :]
    take = lambda k: np.take_along_axis(s, np.clip(k, 0, D)[..., None], -1)[..., 0]  # noqa: E731
    lo, mid, hi = take(dl - 1), take(dl), take(dl + 1)
    den = lo - 2 * mid + hi
    ok = (dl > 0) & (dl < m) & (den > 0)
    o = np.where(
        ok,
        np.float32(0.5) * (lo - hi).astype(np.float32) / np.where(ok, den, 1).astype(np.float32),
        np.float32(0.0),
    ).astype(np.float32)
    o = np.clip(o, np.float32(-0.5), np.float32(0.5))
    o = (np.rint(o * np.float32(16.0)) / np.float32(16.0)).astype(np.float32)
    # right view: S_R(x, d) = S(x + d, d)
    xs = np.arange(w)[:, None] + np.arange(n)[None, :]  # (W, D+1)
    inside = xs < w
    sr = s[:, np.clip(xs, 0, w - 1), np.arange(n)[None, :]]  # (H, W, D+1)
    dr = np.where(inside[None], sr, big).argmin(-1)
    return dl.astype(np.int32), o, dr.astype(np.int32)


def fill_reference(disp: np.ndarray, kind: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mismatches: lower median of the nearest valid value along 16 directions; then occlusions:
    the smaller of the nearest usable values left and right along the row (see
    native/sgm_kernel.c).  BEYOND pixels are neither filled nor used."""
    h, w = disp.shape
    out = disp.astype(np.float32).copy()
    filled = np.zeros((h, w), dtype=bool)
    dirs = [
        (0, 1),
        (1, 2),
        (1, 1),
        (2, 1),
        (1, 0),
        (2, -1),
        (1, -1),
        (1, -2),
        (0, -1),
        (-1, -2),
        (-1, -1),
        (-2, -1),
        (-1, 0),
        (-2, 1),
        (-1, 1),
        (-1, 2),
    ]
    for y, x in zip(*np.nonzero(kind == MISMATCH)):
        vals = []
        for ddy, ddx in dirs:
            yy, xx = y + ddy, x + ddx
            while 0 <= yy < h and 0 <= xx < w:
                if kind[yy, xx] == VALID:
                    vals.append(disp[yy, xx])
                    break
                yy, xx = yy + ddy, xx + ddx
        if vals:
            out[y, x] = sorted(vals)[(len(vals) - 1) // 2]
            filled[y, x] = True
    for y in range(h):
        unusable = (
            (kind[y] == OCCLUDED) | (kind[y] == BEYOND) | ((kind[y] == MISMATCH) & ~filled[y])
        )
        x = 0
        while x < w:
            if not unusable[x]:
                x += 1
                continue
            e = x
            while e < w and unusable[e]:
                e += 1
            cands = ([out[y, x - 1]] if x > 0 else []) + ([out[y, e]] if e < w else [])
            if cands:
                occ = np.nonzero(kind[y, x:e] == OCCLUDED)[0] + x
                out[y, occ] = min(cands)
                filled[y, occ] = True
            x = e
    return out, filled


# ------------------------------------------------------------------------------------------------
# the C kernels (model/native/sgm.py), each with its reference as the fallback
# ------------------------------------------------------------------------------------------------
def native_kernels():
    """The SGM kernels' drivers, or None where they cannot be built (logged once)."""
    from .native import sgm as native_sgm

    return native_sgm if native_sgm.library() is not None else None


def library():
    """The loaded SGM kernels (a ctypes library), or None where they cannot be built (logged
    once; the numpy reference then serves, slower)."""
    from .native import sgm as native_sgm

    return native_sgm.library()


def _logsumexp_torch(vol: np.ndarray) -> np.ndarray:
    """logsumexp_reference in float32 with torch: the fallback's path at full size (the
    reference's float64 temporaries would take GBs on a KITTI volume)."""
    import torch

    v = torch.from_numpy(vol)
    inside = torch.arange(v.shape[2])[None, None, :] <= torch.arange(v.shape[1])[None, :, None]
    ok = inside & torch.isfinite(v)
    bad = (inside & (torch.isnan(v) | (v == float("inf")))).any(-1) | ~ok.any(-1)
    lse = torch.logsumexp(torch.where(ok, v, torch.tensor(float("-inf"))), -1)
    return torch.where(bad, torch.tensor(float("nan")), lse).numpy()


def costs(vol: np.ndarray, cost_cap: float, with_lse: bool = False):
    """costs_reference through the C kernel (numpy reference where it is unavailable); with
    ``with_lse`` also logsumexp_reference's figure, from the same pass over the volume."""
    ns = native_kernels()
    if ns is None:
        vol = np.ascontiguousarray(vol, dtype=np.float32)
        c, best = costs_reference(vol, cost_cap)
        return (c, best, _logsumexp_torch(vol)) if with_lse else (c, best)
    return ns.costs(vol, cost_cap, QUANT, with_lse=with_lse)


def aggregate(cost: np.ndarray, gray: np.ndarray, config: SgmConfig) -> np.ndarray:
    """aggregate_reference through the C kernels."""
    ns = native_kernels()
    if ns is None:
        return aggregate_reference(cost, gray, config)
    return ns.aggregate(cost, gray, PATHS[config.paths], *config.quantised()[1:], readout=False)


def aggregate_readout(cost: np.ndarray, gray: np.ndarray, config: SgmConfig):
    """readout_reference(aggregate_reference(...)) through the C kernels, with the readout fused
    into the last (horizontal) pass, so S is never read again."""
    ns = native_kernels()
    if ns is None:
        return readout_reference(aggregate_reference(cost, gray, config))
    return ns.aggregate(cost, gray, PATHS[config.paths], *config.quantised()[1:], readout=True)


def costs_aggregate_readout(vol: np.ndarray, gray: np.ndarray, config: SgmConfig):
    """(best, lse, (d_L, offset, d_R)): costs(vol, with_lse=True) then aggregate_readout on its
    costs, through the C kernels with the costs pass fused into the first aggregation pass (the
    costs never come back from memory for it)."""
    ns = native_kernels()
    if ns is None:
        cost, best, lse = costs(vol, config.cost_cap, with_lse=True)
        return best, lse, aggregate_readout(cost, gray, config)
    return ns.costs_aggregate(
        vol, gray, config.cost_cap, QUANT, PATHS[config.paths], *config.quantised()[1:]
    )


def readout_native(S: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """readout_reference through the C kernel."""
    ns = native_kernels()
    return readout_reference(S) if ns is None else ns.readout(S)


def fill(disp: np.ndarray, kind: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """fill_reference through the C kernels."""
    ns = native_kernels()
    return fill_reference(disp, kind) if ns is None else ns.fill(disp, kind)


# ------------------------------------------------------------------------------------------------
# the pipeline
# ------------------------------------------------------------------------------------------------
def occlusion_kind(dl: np.ndarray, dr: np.ndarray, tol: float, max_disp: int) -> np.ndarray:
    """occlusion_kind_reference through the C kernel."""
    ns = native_kernels()
    if ns is None:
        return occlusion_kind_reference(dl, dr, tol, max_disp)
    return ns.lr_kind(dl, dr, tol, max_disp)


def occlusion_kind_reference(
    dl: np.ndarray, dr: np.ndarray, tol: float, max_disp: int
) -> np.ndarray:
    """Left-right check on the aggregated costs: VALID where |d_L(x) - d_R(x - d_L(x))| <= tol;
    a failing pixel is a MISMATCH when some disparity d would be consistent (|d - d_R(x - d)| <=
    tol), else OCCLUDED (no right pixel claims it: hidden in the right view), as in MC-CNN."""
    h, w = dl.shape
    rows = np.arange(h)[:, None]
    x = np.arange(w)[None, :]
    back = dr[rows, np.clip(x - dl, 0, w - 1)]
    kind = np.where(np.abs(dl - back) <= tol, VALID, OCCLUDED).astype(np.uint8)
    ys, xs = np.nonzero(kind != VALID)
    if ys.size:
        consistent = np.zeros(ys.size, dtype=bool)
        for d in range(max_disp + 1):
            ok = xs - d >= 0
            consistent[ok] |= np.abs(d - dr[ys[ok], xs[ok] - d]) <= tol
        kind[ys[consistent], xs[consistent]] = MISMATCH
    return kind


def left_band_mask(dl: np.ndarray, max_disp: int, margin: int) -> np.ndarray:
    """Columns x < D cannot see disparities d > x, so there the network is pinned at the largest
    one it can see.  Per row: every pixel from x = 0 to the rightmost x < D whose disparity is
    within ``margin`` of x (d >= x - margin, i.e. probably pinned) is marked (True)."""
    h, w = dl.shape
    x = np.arange(w)[None, :]
    pinned = (x < max_disp) & (dl >= x - margin)
    any_p = pinned.any(1)
    last = np.where(any_p, w - 1 - np.argmax(pinned[:, ::-1], axis=1), -1)
    return x <= last[:, None]


def refine_subpixel(
    dl: np.ndarray,
    off: np.ndarray,
    valid: np.ndarray,
    left: np.ndarray | None = None,
    right: np.ndarray | None = None,
) -> np.ndarray:
    """Sub-pixel disparities: the parabola through S(d-1), S(d), S(d+1) at the integer minimum
    (``off``, from the readout), then averaged along the surface over the valid pixels
    (model/subpixel.py, ``smooth``: OpenCV's bilateral filter on both paths, tested against its
    per-pixel reference there); with both grey images (H, W), then aligned photometrically
    (model/photometric.py: the shift that best matches each 9x9 window of the left image with the
    interpolated right one, two Gauss-Newton steps, at most 0.75 px from the smoothed disparity)
    and smoothed again; rounded to SUBPIXEL_STEP.  Chosen on the train split (docs/accuracy.md,
    "Sub-pixel"): the S parabola beat the network's own scores and the soft-argmax at EPE and
    > 1 px, the smoothing improved every threshold, the photometric step every one again."""
    from . import photometric
    from . import subpixel as sp

    disp = dl.astype(np.float32) + off
    disp = sp.smooth(disp, valid, sp.SMOOTH_DIAMETER, sp.SMOOTH_SIGMA_DISP)
    if left is not None and right is not None:
        disp = photometric.refine(left, right, disp, valid)
        disp = sp.smooth(disp, valid, sp.SMOOTH_DIAMETER, sp.SMOOTH_SIGMA_DISP)
    return (np.rint(disp / np.float32(SUBPIXEL_STEP)) * np.float32(SUBPIXEL_STEP)).astype(
        np.float32
    )


def regularise(
    vol: np.ndarray,
    gray: np.ndarray,
    config: SgmConfig,
    subpixel: bool = False,
    lr_check: bool = True,
    lr_tolerance: float = 1.0,
    reference: bool = False,
    right_gray: np.ndarray | None = None,
    max_disparity: int | None = None,
) -> SgmResult:
    """The whole regularisation of one image's (H, W, D+1) float32 score volume; ``gray`` is the
    left image as uint8 (H, W) (for the adaptive P2).  ``reference``: the numpy path throughout.
    ``right_gray`` (the right image as ``gray``): sub-pixel disparities are also aligned
    photometrically (``refine_subpixel``).  ``max_disparity`` < D: the volume searched past the
    published range; pixels whose match lies beyond it are BEYOND (invalid, not filled)."""
    if vol.ndim != 3 or 0 in vol.shape:
        raise ValueError(f"regularise needs a non-empty (H, W, D+1) score volume, got {vol.shape}")
    h, w, n = vol.shape
    if reference:
        cost, best_s = costs_reference(vol, config.cost_cap)
        lse = logsumexp_reference(vol)
        dl, off, dr = readout_reference(aggregate_reference(cost, gray, config))
        f_kind, f_fill = occlusion_kind_reference, fill_reference
    else:
        best_s, lse, (dl, off, dr) = costs_aggregate_readout(vol, gray, config)
        f_kind, f_fill = occlusion_kind, fill
    kind = f_kind(dl, dr, lr_tolerance, n - 1) if lr_check else np.zeros((h, w), dtype=np.uint8)
    if config.band_margin >= 0:
        kind[left_band_mask(dl, n - 1, config.band_margin)] = OCCLUDED
    if max_disparity is not None and max_disparity < n - 1:
        kind[dl > max_disparity] = BEYOND
    kind[~np.isfinite(best_s)] = MISMATCH  # no usable score at all
    valid = kind == VALID
    if subpixel:
        disp = refine_subpixel(
            dl, off, valid, gray if right_gray is not None else None, right_gray
        )
    else:
        disp = dl.astype(np.float32)
    if valid.all():
        return SgmResult(disp, valid, np.zeros((h, w), dtype=bool), kind, dl, lse, best_s)
    disp, filled = f_fill(disp, kind)
    return SgmResult(disp, valid, filled, kind, dl, lse, best_s)

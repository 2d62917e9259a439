"""Photometric sub-pixel refinement: the disparity that best aligns the left image with the
linearly interpolated right image around each pixel, starting from SGM's sub-pixel disparity
(chosen on the train split: docs/accuracy.md, "Sub-pixel disparity").

The network's cost is trained on integer labels and its curve near the minimum is biased towards
integers (pixel-locking); the images' intensities are not.  For every valid pixel x, with the
current disparity field d, the right image is sampled where each window pixel p maps to,
R_w(p) = R(p_x - d(p), p_y) (linear interpolation, clamped to the image), with its x-gradient
G_w(p) (the central difference, interpolated the same way), and the window W(x) (``window`` x
``window`` px: the valid pixels inside the image whose starting disparity maps inside the right
image) fits, by least squares on the window's zero-mean values,

    L(p) - mean_W L  =  a (R_w(p) - mean_W R_w)  +  b (G_w(p) - mean_W G_w)

(a: the gain between the cameras, b = -a delta: a Gauss-Newton step on a common shift delta of
the window's disparities, as R(x - d - delta) ~ R_w - delta G_w).  d(x) moves by delta, at most
``max_step`` per iteration and ``max_correction`` in all from the starting disparity (the SGM
choice is trusted to within a pixel; larger corrections measured worse at > 3 px on train), and
never below 0.
A pixel keeps its disparity where the fit is not defined: fewer than half of its window valid,
no texture along x (var G_w <= MIN_GRADIENT_VAR), a singular system or a gain outside
[MIN_GAIN, MAX_GAIN].

``refine`` is the fast path: the C kernels of native/sgm_kernel.c (running window sums in
double), else ``refine_numpy`` (whole-image box filters, OpenCV, float32 with float64 sums);
``refine_reference`` the same one pixel and one window at a time in float64; the tests compare
them.
"""

from __future__ import annotations

import numpy as np

# chosen on the train split (benchmarks/tune_subpixel.py, docs/accuracy.md)
WINDOW = 9
ITERATIONS = 2
MAX_CORRECTION = 0.75
MAX_STEP = 0.5
# where the fit is defined
MIN_VALID_SHARE = 0.5
MIN_GRADIENT_VAR = 1e-3  # grey levels^2 per px^2
MIN_GAIN, MAX_GAIN = 0.5, 2.0


def _check(left: np.ndarray, right: np.ndarray, disp: np.ndarray, valid: np.ndarray) -> None:
    if left.ndim != 2 or left.shape != right.shape or left.shape != disp.shape:
        raise ValueError(
            f"photometric refinement needs equal 2-D grey images and disparity, got "
            f"{left.shape}, {right.shape}, {disp.shape}"
        )
    if valid.shape != disp.shape:
        raise ValueError(f"valid mask {valid.shape} does not match the disparity {disp.shape}")


def refine(
    left: np.ndarray,
    right: np.ndarray,
    disp: np.ndarray,
    valid: np.ndarray,
    window: int = WINDOW,
    iterations: int = ITERATIONS,
    max_correction: float = MAX_CORRECTION,
    max_step: float = MAX_STEP,
) -> np.ndarray:
    """(H, W) grey images (any scale, e.g. 0..255), sub-pixel disparities and their valid mask ->
    the refined (H, W) float32 disparities (invalid pixels unchanged).  The C kernels
    (native/sgm_kernel.c) when they are built, else ``refine_numpy``; both against
    ``refine_reference`` in the tests."""
    # the kernels' drivers directly: sgm.py imports this module (no cycle between the two)
    from .native import sgm as ns

    if ns.library() is None:
        return refine_numpy(left, right, disp, valid, window, iterations, max_correction, max_step)
    d0 = _start(left, right, disp, valid, window, iterations)
    if d0 is None:
        return np.asarray(disp, dtype=np.float32).copy()
    st = ns.photo_prepare(left, right, d0, valid, window, max_correction, MIN_VALID_SHARE)
    d = st["d"]
    ns.photo_refine(st, window // 2, iterations, max_step, MIN_GRADIENT_VAR, MIN_GAIN, MAX_GAIN)
    np.copyto(d, d0, where=~valid)
    return d


def _start(left, right, disp, valid, window, iterations) -> np.ndarray | None:
    """Both fast paths' checks: the float32 starting disparities, or None when nothing can move
    (no valid pixel, no iteration, a one-column image)."""
    _check(left, right, disp, valid)
    if window < 1 or window % 2 == 0:
        raise ValueError(f"window must be odd and positive, got {window}")
    d0 = np.asarray(disp, dtype=np.float32)
    return None if not valid.any() or iterations < 1 or d0.shape[1] < 2 else d0


def _prepare(left, right, d0, valid, window, max_correction) -> dict:
    """What every iteration reads, computed once: the centred images, R's x-gradient G, their
    forward differences (for the linear interpolation v[x0] + a (v[x0 + 1] - v[x0])), the window
    mask m and its normalised box sums, and the bounds of the correction."""
    import cv2

    h, w = d0.shape
    f32 = np.float32
    # float32 on images centred at their mean (the window moments subtract squared means:
    # centring keeps the cancellation far below the texture's variance); OpenCV's box filter sums
    # float32 in float64.
    c = f32(np.mean(left, dtype=np.float64))
    L = np.asarray(left, dtype=np.float32) - c
    R = np.asarray(right, dtype=np.float32) - c
    G = np.empty_like(R)
    G[:, 1:-1] = R[:, 2:] - R[:, :-2]
    G[:, 1:-1] *= f32(0.5)
    G[:, 0] = R[:, 1] - R[:, 0]
    G[:, -1] = R[:, -1] - R[:, -2]
    fwd = lambda v: np.concatenate([v[:, 1:] - v[:, :-1], np.zeros((h, 1), np.float32)], 1)  # noqa: E731
    d = d0 * valid
    # the window's pixels: valid ones whose starting disparity maps inside the right image
    xr = np.arange(w, dtype=np.float32)[None, :] - d
    m = (valid & (xr >= 0) & (xr <= w - 1)).astype(np.float32)
    lm = L * m
    box = lambda v: cv2.boxFilter(v, -1, (window, window), borderType=cv2.BORDER_CONSTANT)  # noqa: E731
    # normalised window means over the whole window (zeros outside the image); dividing by the
    # valid share n gives the means over the valid pixels
    n = box(m)
    # a window with one valid pixel has n = 1 / window^2; below that n is the float sums' residue
    # of an empty window, whose inverse would overflow the float32 moments
    inv = f32(1) / np.maximum(n, f32(0.5 / (window * window)))
    return {
        "R": R,
        "fR": fwd(R),
        "G": G,
        "fG": fwd(G),
        "d": d,
        "m": m,
        "lm": lm,
        "inv": inv,
        "enough": n >= MIN_VALID_SHARE,
        "mean_l": box(lm) * inv,
        # never below 0 (a disparity)
        "lo": np.maximum(d - f32(max_correction), 0),
        "hi": d + f32(max_correction),
    }


def refine_numpy(
    left: np.ndarray,
    right: np.ndarray,
    disp: np.ndarray,
    valid: np.ndarray,
    window: int = WINDOW,
    iterations: int = ITERATIONS,
    max_correction: float = MAX_CORRECTION,
    max_step: float = MAX_STEP,
) -> np.ndarray:
    """``refine`` with whole-image numpy / OpenCV operations (without the C kernels)."""
    import cv2

    d0 = _start(left, right, disp, valid, window, iterations)
    if d0 is None:
        return np.asarray(disp, dtype=np.float32).copy()
    h, w = d0.shape
    # Every array is allocated once and written in place: a fresh image-sized array costs more
    # (its pages) than the arithmetic on it.
    st = _prepare(left, right, d0, valid, window, max_correction)
    d, m, lm, inv, enough, mean_l, lo, hi = (
        st[k] for k in ("d", "m", "lm", "inv", "enough", "mean_l", "lo", "hi")
    )
    tabs = [st[k].ravel() for k in ("R", "fR", "G", "fG")]
    rows = (np.arange(h, dtype=np.int32) * np.int32(w))[:, None]
    xs = np.arange(w, dtype=np.float32)[None, :]
    box = lambda v, out: cv2.boxFilter(  # noqa: E731
        v, -1, (window, window), dst=out, borderType=cv2.BORDER_CONSTANT
    )
    buf = lambda: np.empty((h, w), np.float32)  # noqa: E731
    xr = buf()
    x0 = np.empty((h, w), np.int32)  # flat indices: images below 2^31 pixels
    gathered = [buf() for _ in range(4)]
    a, rw, gw, prod, tmp = buf(), buf(), buf(), buf(), buf()
    sums = [buf() for _ in range(7)]
    ok, ok2 = np.empty((h, w), bool), np.empty((h, w), bool)
    for _ in range(iterations):
        np.subtract(xs, d, out=xr)
        np.clip(xr, 0, w - 1, out=xr)
        # x0 = floor(xr) (at xr = w - 1 the forward differences are 0: no clamp needed)
        np.floor(xr, out=a)
        np.copyto(x0, a, casting="unsafe")
        np.subtract(xr, a, out=a)
        x0 += rows
        # mode "clip" (the indices are within the image): numpy's fast path
        rw_, drw, gw_, dgw = (np.take(v, x0, out=o, mode="clip") for v, o in zip(tabs, gathered))
        np.multiply(a, drw, out=rw)
        rw += rw_
        np.multiply(a, dgw, out=gw)
        gw += gw_
        # the window means of R_w, G_w, R_w^2, R_w G_w, G_w^2, L R_w, L G_w
        for s, (u, v) in zip(
            sums, ((m, rw), (m, gw), (rw, rw), (rw, gw), (gw, gw), (lm, rw), (lm, gw))
        ):
            np.multiply(u, v, out=prod)
            if u is not m and u is not lm:
                prod *= m
            box(prod, s)
            s *= inv
        delta = _shift_inplace(enough, mean_l, sums, tmp, ok, ok2)
        np.clip(delta, -max_step, max_step, out=delta)
        d += delta
        np.clip(d, lo, hi, out=d)
    np.copyto(d, d0, where=~valid)
    return d


def _shift_inplace(enough, mean_l, sums, tmp, ok, ok2):
    """The window's least-squares shift delta from its normalised moments (``sums``: the means
    of R_w, G_w, R_w^2, R_w G_w, G_w^2, L R_w, L G_w, overwritten); 0 where undefined."""
    mr, mg, c_rr, c_rg, c_gg, c_lr, c_lg = sums
    c_rr -= np.multiply(mr, mr, out=tmp)
    c_rg -= np.multiply(mr, mg, out=tmp)
    c_gg -= np.multiply(mg, mg, out=tmp)
    c_lr -= np.multiply(mean_l, mr, out=tmp)
    c_lg -= np.multiply(mean_l, mg, out=tmp)
    det, a = mr, mg  # free now
    np.multiply(c_rr, c_gg, out=det)
    det -= np.multiply(c_rg, c_rg, out=tmp)
    np.multiply(c_lr, c_gg, out=a)  # gain * det
    a -= np.multiply(c_lg, c_rg, out=tmp)
    # defined: enough pixels, texture, det > 0 and MIN_GAIN < a / det < MAX_GAIN
    np.greater(c_gg, MIN_GRADIENT_VAR, out=ok)
    ok &= enough
    ok &= np.greater(det, 0, out=ok2)
    ok &= np.greater(a, np.multiply(det, MIN_GAIN, out=tmp), out=ok2)
    ok &= np.less(a, np.multiply(det, MAX_GAIN, out=tmp), out=ok2)
    b = c_gg  # -gain * delta * det
    np.multiply(c_rr, c_lg, out=b)
    b -= np.multiply(c_rg, c_lr, out=tmp)
    # delta = -b / a where defined, else 0 (a mask as a factor: np.where costs more)
    k = c_rr
    np.copyto(k, ok)
    b *= k
    a *= k
    a += np.subtract(1, k, out=tmp)  # (1 - k) first: a + 1 - 1 would lose a small a
    np.divide(b, a, out=b)
    np.negative(b, out=b)
    return b


def refine_reference(
    left: np.ndarray,
    right: np.ndarray,
    disp: np.ndarray,
    valid: np.ndarray,
    window: int = WINDOW,
    iterations: int = ITERATIONS,
    max_correction: float = MAX_CORRECTION,
    max_step: float = MAX_STEP,
) -> np.ndarray:
    """``refine`` one pixel and one window at a time, from the formulas in the docstring."""
    _check(left, right, disp, valid)
    L = np.asarray(left, dtype=np.float64)
    R = np.asarray(right, dtype=np.float64)
    h, w = L.shape
    d0 = np.asarray(disp, dtype=np.float64)
    d = d0.copy()
    r = window // 2

    def interp(img_row: np.ndarray, x: float) -> float:
        x0 = min(int(np.floor(x)), w - 2) if w > 1 else 0
        a = x - x0
        return float(img_row[x0]) if w == 1 else (1 - a) * img_row[x0] + a * img_row[x0 + 1]

    def grad(y: int, x: int) -> float:
        if w == 1:
            return 0.0
        if x == 0:
            return R[y, 1] - R[y, 0]
        if x == w - 1:
            return R[y, w - 1] - R[y, w - 2]
        return 0.5 * (R[y, x + 1] - R[y, x - 1])

    G = np.array([[grad(y, x) for x in range(w)] for y in range(h)])
    for _ in range(iterations):
        new = d.copy()
        for y, x in zip(*np.nonzero(valid)):
            ls, rs, gs = [], [], []
            for py in range(y - r, y + r + 1):
                for px in range(x - r, x + r + 1):
                    if not (0 <= py < h and 0 <= px < w and valid[py, px]):
                        continue
                    if not 0 <= px - d0[py, px] <= w - 1:
                        continue  # its starting disparity maps outside the right image
                    xr = min(max(px - d[py, px], 0.0), w - 1.0)
                    ls.append(L[py, px])
                    rs.append(interp(R[py], xr))
                    gs.append(interp(G[py], xr))
            if len(ls) < MIN_VALID_SHARE * window * window:
                continue
            lv, rv, gv = (np.array(a) - np.mean(a) for a in (ls, rs, gs))
            c_rr, c_rg, c_gg = (np.sum(a * b) / len(ls) for a, b in ((rv, rv), (rv, gv), (gv, gv)))
            c_lr, c_lg = np.sum(lv * rv) / len(ls), np.sum(lv * gv) / len(ls)
            det = c_rr * c_gg - c_rg * c_rg
            if not (c_gg > MIN_GRADIENT_VAR and det > 0):
                continue
            a = (c_lr * c_gg - c_lg * c_rg) / det
            b = (c_rr * c_lg - c_rg * c_lr) / det
            if not MIN_GAIN < a < MAX_GAIN:
                continue
            step = min(max(-b / a, -max_step), max_step)
            new[y, x] = min(
                max(d[y, x] + step, d0[y, x] - max_correction, 0.0), d0[y, x] + max_correction
            )
        d = new
    return d.astype(np.float32)

"""The regularisation's kernels of sgm_kernel.c and their ctypes drivers (model/sgm.py holds the
numpy references they match bit for bit, and dispatches here)."""

from __future__ import annotations

import ctypes

import numpy as np

from .loader import load, split_rows

SOURCE = "sgm_kernel.c"

_P, _I, _L, _F = ctypes.c_void_p, ctypes.c_int, ctypes.c_long, ctypes.c_float
_SIGNATURES = {
    "sgm_costs": [_P, _P, _P, _P, _I, _I, _I, _I, _F, _F],
    "sgm_costs_down": [_P] * 6 + [_I] * 5 + [_F, _F, _I, _I, _I],
    "sgm_aggregate": [_P, _P, _P, _I, _I, _I, _I, _I, _L, _L, _I, _I, _I],
    "sgm_readout": [_P, _I, _I, _I, _I, _P, _P, _P],
    "sgm_vertical": [_P, _P, _P, _I, _I, _I, _I, _I, _I, _I, _I, _I, _I],
    "sgm_rows": [_P, _P, _P, _I, _I, _I, _I, _I, _I, _I, _P, _P, _P],
    "sgm_lr_kind": [_P, _P, _P, _I, _I, _I, _I, _F],
    "sgm_fill_mismatch": [_P, _P, _P, _P, _I, _I, _I, _I],
    "sgm_fill_occluded": [_P, _P, _P, _I, _I, _I],
    "sgm_photo_prepare": [_P, _P, _P, _P, _F, _F] + [_P] * 9 + [_I, _I, _I],
    "sgm_photo_windows": [_P] * 5 + [_I, _I, _I, _I, _I, _F],
    "sgm_photo_warp": [_P, _P, _P, _P, _P, _P, _P, _I, _I, _I],
    "sgm_photo_step": [_P] * 10 + [_I, _I, _I, _I, _I, _F, _F, _F, _F],
}


def library() -> ctypes.CDLL | None:
    """The loaded SGM kernels, or None where they cannot be built (logged once; the numpy
    reference then serves, slower)."""
    return load(SOURCE, _SIGNATURES, "native SGM kernel", "using the numpy reference (slower)")


def _lib() -> ctypes.CDLL:
    lib = library()
    if lib is None:
        raise RuntimeError("native SGM kernel unavailable")
    return lib


def _ptr(a: np.ndarray) -> int:
    return a.ctypes.data


def costs(vol: np.ndarray, cost_cap: float, quant: float, with_lse: bool = False):
    """sgm.costs_reference: (H, W, D+1) float32 scores -> (uint16 costs, per-pixel best score),
    and with ``with_lse`` the per-pixel log-sum-exp (sgm.logsumexp_reference) from that pass."""
    lib = _lib()
    vol = np.ascontiguousarray(vol, dtype=np.float32)
    h, w, n = vol.shape
    cost = np.empty((h, w, n), dtype=np.uint16)
    best = np.empty((h, w), dtype=np.float32)
    lse = np.empty((h, w), dtype=np.float32) if with_lse else None
    lse_ptr = _ptr(lse) if with_lse else None
    split_rows(
        h,
        lambda r0, r1: lib.sgm_costs(
            _ptr(vol),
            _ptr(cost),
            _ptr(best),
            lse_ptr,
            r0,
            r1,
            w,
            n - 1,
            float(np.float32(cost_cap)),
            quant,
        ),
    )
    return (cost, best, lse) if with_lse else (cost, best)


def _n_lines(h: int, w: int, dy: int, dx: int) -> int:
    return (w if dy else 0) + ((h - 1 if dy else h) if dx else 0)


def aggregate(
    cost: np.ndarray,
    gray: np.ndarray,
    paths: tuple,
    p1: int,
    p2: int,
    kq: int,
    readout: bool,
):
    """S = sum of L_r over ``paths`` (the first four: rows and columns) with the quantised
    penalties, uint16 (H, W, D+1); with ``readout``, instead (d_L, sub-pixel offset, d_R) read out
    in the last (horizontal) pass (sgm.aggregate_reference, sgm.readout_reference)."""
    lib = _lib()
    cost = np.ascontiguousarray(cost, dtype=np.uint16)
    gray = _gray(gray, cost.shape)
    h, w, n = cost.shape
    S = np.empty((h, w, n), dtype=np.uint16)  # the first vertical pass writes every cell
    split_rows(
        w,
        lambda x0, x1: lib.sgm_vertical(
            _ptr(cost), _ptr(S), _ptr(gray), h, w, n - 1, 1, x0, x1, p1, p2, kq, 1
        ),
    )
    return _after_first_pass(lib, cost, S, gray, paths, p1, p2, kq, readout)


def costs_aggregate(
    vol: np.ndarray,
    gray: np.ndarray,
    cost_cap: float,
    quant: float,
    paths: tuple,
    p1: int,
    p2: int,
    kq: int,
):
    """costs(vol, with_lse=True) and then aggregate(..., readout=True) on its costs, with the costs
    pass and the first vertical pass fused (sgm_costs_down: columns split across threads): (best,
    lse, (d_L, sub-pixel offset, d_R))."""
    lib = _lib()
    vol = np.ascontiguousarray(vol, dtype=np.float32)
    h, w, n = vol.shape
    gray = _gray(gray, (h, w, n))
    cost = np.empty((h, w, n), dtype=np.uint16)
    best = np.empty((h, w), dtype=np.float32)
    lse = np.empty((h, w), dtype=np.float32)
    S = np.empty((h, w, n), dtype=np.uint16)
    split_rows(
        w,
        lambda x0, x1: lib.sgm_costs_down(
            _ptr(vol), _ptr(cost), _ptr(best), _ptr(lse), _ptr(S), _ptr(gray),
            h, w, n - 1, x0, x1, float(np.float32(cost_cap)), quant, p1, p2, kq,
        ),
    )  # fmt: skip
    return best, lse, _after_first_pass(lib, cost, S, gray, paths, p1, p2, kq, True)


def _gray(gray: np.ndarray, shape: tuple) -> np.ndarray:
    gray = np.ascontiguousarray(gray, dtype=np.uint8)
    if gray.shape != shape[:2]:
        raise ValueError(f"grey image {gray.shape} does not match the cost volume {shape[:2]}")
    return gray


def _after_first_pass(lib, cost, S, gray, paths, p1, p2, kq, readout):
    """aggregate's passes after the first (top-to-bottom, S = L) one: the bottom-up pass, the
    diagonals, then the horizontal passes with the readout."""
    h, w, n = cost.shape
    split_rows(
        w,
        lambda x0, x1: lib.sgm_vertical(
            _ptr(cost), _ptr(S), _ptr(gray), h, w, n - 1, -1, x0, x1, p1, p2, kq, 0
        ),
    )  # vertical paths a row segment at a time (columns split across threads)
    for dy, dx in paths[4:]:  # diagonals: independent lines, split across threads
        split_rows(
            _n_lines(h, w, dy, dx),
            lambda k0, k1, dy=dy, dx=dx: lib.sgm_aggregate(
                _ptr(cost), _ptr(S), _ptr(gray), h, w, n - 1, dy, dx, k0, k1, p1, p2, kq
            ),
        )
    # horizontal paths last, row by row, each row read out while it is in cache
    outs = (
        (np.empty((h, w), np.int32), np.empty((h, w), np.float32), np.empty((h, w), np.int32))
        if readout
        else None
    )
    ptrs = tuple(_ptr(a) for a in outs) if readout else (None, None, None)
    split_rows(
        h,
        lambda r0, r1: lib.sgm_rows(
            _ptr(cost), _ptr(S), _ptr(gray), r0, r1, w, n - 1, p1, p2, kq, *ptrs
        ),
    )
    return outs if readout else S


def readout(S: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """sgm.readout_reference: (d_L, sub-pixel offset, d_R) from the aggregated costs."""
    lib = _lib()
    S = np.ascontiguousarray(S, dtype=np.uint16)
    h, w, n = S.shape
    dl = np.empty((h, w), dtype=np.int32)
    off = np.empty((h, w), dtype=np.float32)
    dr = np.empty((h, w), dtype=np.int32)
    split_rows(
        h, lambda r0, r1: lib.sgm_readout(_ptr(S), r0, r1, w, n - 1, _ptr(dl), _ptr(off), _ptr(dr))
    )
    return dl, off, dr


def lr_kind(dl: np.ndarray, dr: np.ndarray, tol: float, max_disp: int) -> np.ndarray:
    """sgm.occlusion_kind_reference: VALID / MISMATCH / OCCLUDED per pixel."""
    lib = _lib()
    dl = np.ascontiguousarray(dl, dtype=np.int32)
    dr = np.ascontiguousarray(dr, dtype=np.int32)
    h, w = dl.shape
    kind = np.empty((h, w), dtype=np.uint8)
    split_rows(
        h,
        lambda r0, r1: lib.sgm_lr_kind(
            _ptr(dl), _ptr(dr), _ptr(kind), r0, r1, w, max_disp, float(tol)
        ),
    )
    return kind


def fill(disp: np.ndarray, kind: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """sgm.fill_reference: mismatches from 16 directions, then occlusions along the row."""
    lib = _lib()
    disp = np.ascontiguousarray(disp, dtype=np.float32)
    kind = np.ascontiguousarray(kind, dtype=np.uint8)
    h, w = disp.shape
    out = np.empty_like(disp)
    filled = np.empty((h, w), dtype=np.uint8)
    split_rows(
        h,
        lambda r0, r1: lib.sgm_fill_mismatch(
            _ptr(disp), _ptr(kind), _ptr(out), _ptr(filled), r0, r1, h, w
        ),
    )
    split_rows(
        h, lambda r0, r1: lib.sgm_fill_occluded(_ptr(out), _ptr(kind), _ptr(filled), r0, r1, w)
    )
    return out, filled.astype(bool)


def photo_refine(
    st: dict,
    radius: int,
    iterations: int,
    max_step: float,
    min_gvar: float,
    min_gain: float,
    max_gain: float,
) -> None:
    """photometric.refine's iterations on its prepared arrays ``st`` (photometric._prepare):
    ``st["d"]`` is updated in place."""
    lib = _lib()
    f = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in st.items() if k != "enough"}
    enough = np.ascontiguousarray(st["enough"], dtype=np.uint8)
    d = st["d"]
    if f["d"] is not d:
        raise ValueError("photo_refine updates st['d'] in place: it must be contiguous float32")
    h, w = d.shape
    rw, gw = np.empty((h, w), np.float32), np.empty((h, w), np.float32)
    for _ in range(iterations):
        split_rows(
            h,
            lambda r0, r1: lib.sgm_photo_warp(
                *(_ptr(f[k]) for k in ("R", "fR", "G", "fG", "d")), _ptr(rw), _ptr(gw), r0, r1, w
            ),
        )
        split_rows(
            h,
            lambda r0, r1: lib.sgm_photo_step(
                _ptr(rw),
                _ptr(gw),
                *(_ptr(f[k]) for k in ("m", "lm", "inv", "mean_l")),
                _ptr(enough),
                *(_ptr(f[k]) for k in ("lo", "hi", "d")),
                r0,
                r1,
                h,
                w,
                radius,
                float(max_step),
                float(min_gvar),
                float(min_gain),
                float(max_gain),
            ),
        )


def photo_prepare(
    left: np.ndarray,
    right: np.ndarray,
    d0: np.ndarray,
    valid: np.ndarray,
    window: int,
    max_correction: float,
    min_share: float,
) -> dict:
    """photometric._prepare in C: the same arrays, from float32 grey images."""
    lib = _lib()
    left = np.ascontiguousarray(left, dtype=np.float32)
    right = np.ascontiguousarray(right, dtype=np.float32)
    d0 = np.ascontiguousarray(d0, dtype=np.float32)
    valid_u8 = np.ascontiguousarray(valid, dtype=np.uint8)
    h, w = d0.shape
    c = float(np.float32(np.mean(left, dtype=np.float64)))
    names = ("R", "fR", "G", "fG", "d", "m", "lm", "lo", "hi", "inv", "mean_l")
    st = {k: np.empty((h, w), np.float32) for k in names}
    enough = np.empty((h, w), np.uint8)
    split_rows(
        h,
        lambda r0, r1: lib.sgm_photo_prepare(
            _ptr(left),
            _ptr(right),
            _ptr(d0),
            _ptr(valid_u8),
            c,
            float(np.float32(max_correction)),
            *(_ptr(st[k]) for k in names[:9]),
            r0,
            r1,
            w,
        ),
    )
    split_rows(
        h,
        lambda r0, r1: lib.sgm_photo_windows(
            _ptr(st["m"]),
            _ptr(st["lm"]),
            _ptr(st["inv"]),
            _ptr(enough),
            _ptr(st["mean_l"]),
            r0,
            r1,
            h,
            w,
            window // 2,
            float(min_share),
        ),
    )
    st["enough"] = enough.view(bool)
    return st

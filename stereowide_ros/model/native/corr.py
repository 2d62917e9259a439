"""The correlation kernels of corr_kernel.c and their drivers: the ctypes wrappers (shape and
layout checks, rows split across threads) and the chunked passes that lay the features out for
them (model/correlation.py dispatches here for CPU inference; docs/design.md, "C kernels")."""

from __future__ import annotations

import ctypes
import os

import torch
import torch.nn.functional as F

from . import isa
from .loader import load, split_rows

SOURCE = "corr_kernel.c"
PAD = 15  # columns of zeros the kernel may read past the last window (one 16-float vector)
_CHUNK_PIXELS = 16 * 1242  # pixels per row chunk of the drivers below (see _chunk_rows)

_P, _I, _L, _F = ctypes.c_void_p, ctypes.c_int, ctypes.c_long, ctypes.c_float
_SIGNATURES = {
    "learned_scores": [_P, _P, _P, _L, _P, _P, _L, _L, _P, _F, _P, _P, _P, _P] + [_I] * 5,
    "learned_scores_i16": [_P, _P, _P, _L, _P, _P, _L, _L, _P, _F, _P, _P, _P, _P] + [_I] * 5,
    "inner_scores": [_P, _L, _L, _L, _P, _P, _P, _P, _P] + [_I] * 6,
    "to_channel_major": [_P, _L, _L, _L, _P, _L, _L] + [_I] * 4,
    "peak_scores": [_P] + [_I] * 4 + [_P, _P, _P],
    "bf16_kernel_available": [],
    "learned_prep_bf16": [_P, _P, _P, _P, _L, _P] + [_I] * 8,
    "learned_scores_bf16": [_P, _P, _L, _P, _F, _P, _P, _P, _P] + [_I] * 6,
}
BF16_MAX_HIDDEN = 128  # the bf16 kernel keeps v^T in four AMX tiles: up to 128 hidden channels
# the variants whose int16 kernel has a native 16-bit multiply-add (PMADDWD; the generic build
# too where it runs on x86, whose SSE2 has it): the whole kernel 1.3-1.45x the fp32 kernel's speed
# on a Xeon Skylake (AVX-512 and AVX2 builds; generic 2.2x).  On NEON the pairwise sum takes
# widening multiplies and an add for what one FMA does in fp32, so no gain is expected there
# (assumed: no ARM machine to time it), and precision auto keeps fp32
INT16_VARIANTS = frozenset({"avx2", "avx512", "avx512vnni", "amx"})


def library() -> ctypes.CDLL | None:
    """The loaded correlation kernels, or None if they cannot be built here (logged once)."""
    return load(SOURCE, _SIGNATURES, "native correlation kernel", "using the torch path")


def serves(fl: torch.Tensor) -> bool:
    """Whether the C kernels can serve features ``fl``: CPU float32 inference and a built
    library."""
    return (
        fl.device.type == "cpu"
        and fl.dtype == torch.float32
        and not torch.is_grad_enabled()
        and library() is not None
    )


def int16_native(name: str) -> bool:
    """Whether kernel variant ``name`` runs the int16 kernel natively: a 16-bit multiply-add
    (INT16_VARIANTS), or on x86 the generic build's SSE2 PMADDWD."""
    return name in INT16_VARIANTS or (
        name == "generic" and isa.machine() in isa.VARIANTS["avx2"].machines
    )


def int16_is_fast() -> bool:
    """Whether the correlation kernel variant chosen here runs the int16 kernel natively (what
    precision auto takes wherever the bf16 AMX kernel does not run)."""
    return int16_native(isa.choose(SOURCE).name)


_bf16_ok: dict[str, bool] = {}  # per loaded variant (STEREOWIDE_ISA may switch it in tests)
# STEREOWIDE_BF16_KERNEL=0: bf16 features take the fp32 kernel instead (upcast exactly), as on a
# CPU without AMX
_bf16_enabled = os.environ.get("STEREOWIDE_BF16_KERNEL", "1") != "0"


def use_bf16_kernel(enabled: bool) -> None:
    """Switch the bf16 kernel on or off for this process (benchmarks time it against the fp32
    kernel on the same bf16 features, side by side)."""
    global _bf16_enabled
    _bf16_enabled = bool(enabled)


def serves_bf16(fl: torch.Tensor, hidden: int) -> bool:
    """Whether the bf16 learned-correlation kernel can serve bf16 features ``fl`` with ``hidden``
    channels: CPU inference, a built library compiled with AMX-BF16 for a CPU that has it, and the
    kernel granted the AMX tile state (checked at run time, once)."""
    if (
        fl.device.type != "cpu"
        or fl.dtype != torch.bfloat16
        or torch.is_grad_enabled()
        or hidden > BF16_MAX_HIDDEN
    ):
        return False
    return bf16_kernel_usable()


def bf16_kernel_usable() -> bool:
    """Whether this process can run the bf16 kernel at all: switched on, the loaded variant built
    with AMX-BF16 and the tile state granted (serves_bf16 adds the per-call conditions)."""
    variant = isa.choose(SOURCE).name
    if not _bf16_enabled or "amx_bf16" not in isa.VARIANTS[variant].needs:
        return False  # no other build has the kernel: nothing to load to find that out
    if variant not in _bf16_ok:
        lib = library()
        _bf16_ok[variant] = lib is not None and bool(lib.bf16_kernel_available())
    return _bf16_ok[variant]


# ----------------------------------------------------------------------------------------------
# ctypes wrappers
# ----------------------------------------------------------------------------------------------
def _targets(
    out: torch.Tensor | None, peak: tuple | None, max_disp: int | None
) -> tuple[int, int, int, tuple]:
    """(rows, W, D + 1, pointers) of the kernels' output: the volume ``out`` (R, W, D+1), or with
    ``out`` None only the masked peak per pixel into ``peak`` = (best, idx, lse), each (R, W)."""
    if out is not None:
        if out.dtype != torch.float32 or out.device.type != "cpu" or not out.is_contiguous():
            raise ValueError("native kernel needs a contiguous float32 CPU output")
        rows, w, n = out.shape
        return rows, w, n, (out.data_ptr(), None, None, None)
    if peak is None or max_disp is None:
        raise ValueError("native kernel: give the volume `out`, or `peak` tensors and `max_disp`")
    best, idx, lse = peak
    rows, w = best.shape
    if (
        any(t.shape != (rows, w) or t.device.type != "cpu" or not t.is_contiguous() for t in peak)
        or best.dtype != torch.float32
        or lse.dtype != torch.float32
        or idx.dtype != torch.int64
    ):
        raise ValueError(
            "native kernel: peak tensors must be contiguous (R, W) float32 / int64 / float32 on "
            "the CPU"
        )
    return rows, w, max_disp + 1, (None, best.data_ptr(), idx.data_ptr(), lse.data_ptr())


def learned_scores(
    a_all: torch.Tensor,
    b1: torch.Tensor,
    c: torch.Tensor,
    v: torch.Tensor,
    b2: float,
    out: torch.Tensor | None,
    peak: tuple | None = None,
    max_disp: int | None = None,
    int16: bool = False,
) -> None:
    """Fill ``out`` (R, W, D+1) with scores, or (``out`` None) ``peak`` = (best, idx, lse) with
    each pixel's masked peak; float32 CPU tensors, layouts as in corr_kernel.c: a_all (3 Hd, R, W)
    = [a; a0; aD] (the edge terms with the dropped tap's right term already subtracted), b1 (Hd,),
    c (Hd, R, >= W + D + PAD) in any channel and row strides with contiguous columns, v (3, Hd).
    ``int16``: the hidden units and taps in int16 with exact int32 sums, quantised per row
    (corr_kernel.c, learned_scores_i16); the scores are float32 either way."""
    lib = library()
    if lib is None:
        raise RuntimeError("native kernel unavailable")
    rows, w, n, targets = _targets(out, peak, max_disp)
    hd = c.shape[0]
    tensors = (a_all, b1, v)
    if (
        any(t.dtype != torch.float32 or t.device.type != "cpu" for t in (*tensors, c))
        or not all(t.is_contiguous() for t in tensors)
        or c.stride(2) != 1
    ):
        raise ValueError(
            "native kernel needs float32 CPU tensors (c with contiguous columns, the rest "
            "contiguous)"
        )
    if (
        a_all.shape != (3 * hd, rows, w)
        or c.dim() != 3
        or c.shape[1] != rows
        or v.shape != (3, hd)
        or b1.shape != (hd,)
        or c.shape[2] < w + n - 1 + PAD
    ):
        raise ValueError(
            f"native kernel: inconsistent shapes a{tuple(a_all.shape)} c{tuple(c.shape)} "
            f"v{tuple(v.shape)} out{(rows, w, n)}"
        )
    a_cs = rows * w
    pa = a_all.data_ptr()
    step = hd * a_cs * a_all.element_size()
    args = (
        pa,
        pa + step,
        pa + 2 * step,
        a_cs,
        b1.data_ptr(),
        c.data_ptr(),
        c.stride(0),
        c.stride(1),
        v.data_ptr(),
        float(b2),
        *targets,
    )
    kernel = lib.learned_scores_i16 if int16 else lib.learned_scores
    split_rows(rows, lambda r0, r1: kernel(*args, r0, r1, w, hd, n - 1))


def inner_scores(
    a: torch.Tensor,
    c: torch.Tensor,
    out: torch.Tensor | None,
    peak: tuple | None = None,
    max_disp: int | None = None,
) -> None:
    """Inner-product scores into ``out`` (R, W, D+1), or their masked peaks into ``peak`` (see
    learned_scores): ``a`` (C, R, W) left features in any strides (channels_last, cropped), ``c``
    (R, C, Wc) the right view, channel-major, zero outside the view, Wc >= W + D + PAD."""
    lib = library()
    if lib is None:
        raise RuntimeError("native kernel unavailable")
    rows, w, n, targets = _targets(out, peak, max_disp)
    ch, wc = c.shape[1], c.shape[2]
    if (
        any(t.dtype != torch.float32 or t.device.type != "cpu" for t in (a, c))
        or not c.is_contiguous()
    ):
        raise ValueError("native kernel needs float32 CPU tensors (c contiguous)")
    if a.shape != (ch, rows, w) or c.shape[0] != rows or wc < w + n - 1 + PAD:
        raise ValueError(
            f"native kernel: inconsistent shapes a{tuple(a.shape)} c{tuple(c.shape)} "
            f"out{(rows, w, n)}"
        )
    args = (a.data_ptr(), a.stride(0), a.stride(1), a.stride(2), c.data_ptr(), *targets)
    split_rows(rows, lambda r0, r1: lib.inner_scores(*args, r0, r1, w, ch, wc, n - 1))


def learned_scores_bf16(
    nk: torch.Tensor,
    ck: torch.Tensor,
    v: torch.Tensor,
    b2: float,
    out: torch.Tensor | None,
    peak: tuple | None = None,
    max_disp: int | None = None,
) -> None:
    """The bf16 kernel (corr_kernel.c, learned_scores_bf16): as learned_scores, from bf16
    channels-last terms: ``nk`` (3, R, W, Hd) = [-(a + b1); the d = 0 edge's; the d = D edge's],
    ``ck`` (R, >= W + D + PAD, Hd) the right term on the window axis, ``v`` (3, Hd) float32 (used
    rounded to bf16); Hd a multiple of 32, at most BF16_MAX_HIDDEN.  Scores are float32."""
    lib = library()
    if lib is None or not lib.bf16_kernel_available():
        raise RuntimeError("native bf16 kernel unavailable")
    rows, w, n, targets = _targets(out, peak, max_disp)
    hd = ck.shape[-1]
    if (
        any(t.dtype != torch.bfloat16 or not t.is_contiguous() for t in (nk, ck))
        or v.dtype != torch.float32
        or not v.is_contiguous()
        or any(t.device.type != "cpu" for t in (nk, ck, v))
    ):
        raise ValueError("native bf16 kernel needs contiguous bf16 CPU nk, ck and float32 v")
    if (
        nk.shape != (3, rows, w, hd)
        or ck.dim() != 3
        or ck.shape[0] != rows
        or ck.shape[1] < w + n - 1 + PAD
        or v.shape != (3, hd)
        or hd % 32
        or hd > BF16_MAX_HIDDEN
    ):
        raise ValueError(
            f"native bf16 kernel: inconsistent shapes nk{tuple(nk.shape)} ck{tuple(ck.shape)} "
            f"v{tuple(v.shape)} out{(rows, w, n)}"
        )
    args = (nk.data_ptr(), ck.data_ptr(), ck.stride(0), v.data_ptr(), float(b2), *targets)
    split_rows(rows, lambda r0, r1: lib.learned_scores_bf16(*args, rows, r0, r1, w, hd, n - 1))


def to_channel_major(src: torch.Tensor, dst: torch.Tensor) -> None:
    """``dst.copy_(src)`` for (C, R, W) float32 CPU views whose last dimension is contiguous in
    ``dst``; fast when ``src`` is channels_last (channel stride 1), where torch's copy is slow."""
    lib = library()
    if lib is None:
        raise RuntimeError("native kernel unavailable")
    if src.shape != dst.shape or src.dim() != 3:
        raise ValueError(
            f"to_channel_major: shapes differ or are not (C, R, W): {tuple(src.shape)} vs "
            f"{tuple(dst.shape)}"
        )
    if (
        any(t.dtype != torch.float32 or t.device.type != "cpu" for t in (src, dst))
        or dst.stride(2) != 1
    ):
        raise ValueError("to_channel_major needs float32 CPU tensors, dst with contiguous columns")
    c, rows, w = src.shape
    args = (
        src.data_ptr(),
        src.stride(0),
        src.stride(1),
        src.stride(2),
        dst.data_ptr(),
        dst.stride(0),
        dst.stride(1),
    )
    split_rows(rows, lambda r0, r1: lib.to_channel_major(*args, r0, r1, c, w))


def peak_scores(vol: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Masked peak of a (B, H, W, D+1) contiguous float32 CPU volume (the layout the C paths
    write): best score, first argmax and log-sum-exp over d <= min(D, x), each (B, H, W)."""
    lib = library()
    if lib is None:
        raise RuntimeError("native kernel unavailable")
    if (
        vol.dim() != 4
        or vol.dtype != torch.float32
        or vol.device.type != "cpu"
        or not vol.is_contiguous()
    ):
        raise ValueError("peak_scores needs a contiguous (B, H, W, D+1) float32 CPU volume")
    b, h, w, n = vol.shape
    best = vol.new_empty((b, h, w))
    idx = torch.empty((b, h, w), dtype=torch.int64)
    lse = vol.new_empty((b, h, w))
    args = (vol.data_ptr(), best.data_ptr(), idx.data_ptr(), lse.data_ptr())
    split_rows(b * h, lambda r0, r1: lib.peak_scores(args[0], r0, r1, w, n - 1, *args[1:]))
    return best, idx, lse


# ----------------------------------------------------------------------------------------------
# drivers: features in, the volume or its per-pixel peak out
# ----------------------------------------------------------------------------------------------
def _chunk_rows(h: int, w: int, bytes_per_row: int, memory_budget_mb: float) -> int:
    """Row-chunk height of the C kernels' paths: about _CHUNK_PIXELS pixels (measured at KITTI
    size, 16 rows ran 1.3x faster than 32 and 1.8x faster than 64: the chunk's projections stay
    closer in cache; on narrow images the same pixel count means fewer chunks, whose fixed cost
    dominates there), never above the memory budget."""
    return max(
        1, min(h, max(1, _CHUNK_PIXELS // w), int(memory_budget_mb * 2**20 // bytes_per_row))
    )


def _outputs(fl: torch.Tensor, b: int, h: int, w: int, D: int, peak: bool):
    """The C paths' outputs: the (B, H, W, D+1) volume, or with ``peak`` the (B, H, W) best score,
    argmax and logsumexp that the readout needs (no 400 MB volume at KITTI size)."""
    f32 = torch.float32  # the scores are fp32 whatever the features' precision
    if not peak:
        return torch.empty((b, h, w, D + 1), dtype=f32), None
    return None, (
        torch.empty((b, h, w), dtype=f32),
        torch.empty((b, h, w), dtype=torch.int64),
        torch.empty((b, h, w), dtype=f32),
    )


def inner(
    fl: torch.Tensor,
    fr: torch.Tensor,
    max_disp: int,
    offset: int,
    memory_budget_mb: float,
    peak: bool = False,
):
    """inner_product (model/correlation.py) through the C kernel (``peak``: as in ``learned``);
    the caller checks ``serves(fl)``."""
    b, c_in, h, w = fl.shape
    wr = fr.shape[-1]
    D = max_disp
    wc = w + D + PAD
    rows = _chunk_rows(h, w, c_in * fl.element_size() * (wc + w + wr), memory_budget_mb)
    out, peaks = _outputs(fl, b, h, w, D, peak)
    c_buf = fl.new_empty((rows, c_in, wc))  # reused across chunks (see learned)
    for bi in range(b):
        for y0 in range(0, h, rows):
            sl = slice(y0, min(h, y0 + rows))
            n = sl.stop - sl.start
            # the right view on the window axis u = j + offset - D, channel-major, zero outside it
            c_t = c_buf[:n].zero_()
            j0, j1 = (
                max(0, D - offset),
                min(w + D, wr + D - offset),
            )  # columns inside the right view
            if j1 > j0:
                to_channel_major(
                    fr[bi, :, sl, j0 + offset - D : j1 + offset - D],
                    c_t.transpose(0, 1)[:, :, j0:j1],
                )
            inner_scores(
                fl[bi, :, sl],
                c_t,
                None if peak else out[bi, sl],
                tuple(t[bi, sl] for t in peaks) if peak else None,
                D,
            )
    return peaks if peak else out.permute(0, 3, 1, 2)


def learned(
    fl: torch.Tensor,
    fr: torch.Tensor,
    max_disp: int,
    weights: tuple,
    offset: int,
    memory_budget_mb: float,
    peak: bool = False,
    int16: bool = False,
):
    """learned_fast (model/correlation.py) through the C kernel; the caller checks
    ``serves(fl)``.  ``weights`` = (WA, WB, b1, v, b2): the hidden layer's two (3 Hd, C)
    projections (correlation.projection_weights), its bias (Hd,), the output taps (3, Hd) and
    bias.  ``peak``: return only each pixel's masked peak (best, argmax, logsumexp), never the
    volume.  ``int16``: the per-(pixel, d) pass in int16 arithmetic (learned_scores).

    Same factorised form as correlation.fast_parts, laid out for the kernel: the three psi_l
    terms come from one GEMM, the psi_r term c from one GEMM per tap, all written channel-major
    (the kernel runs along d, i.e. along the columns of one channel)."""
    b, c_in, h, w = fl.shape
    wr = fr.shape[-1]
    D = max_disp
    WA, WB, b1, v, b2 = weights
    hd = WA.shape[0] // 3
    wc = w + D + PAD  # window columns the kernel may read per row
    wcs = wc + 2  # row stride of the flat layout: a guard column either side (see below)
    # per row: the left projections and edge copies (3Hd x W + 2C x W) and c with its input (Hd +
    # C) x wcs
    rows = _chunk_rows(
        h, w, fl.element_size() * ((3 * hd + 2 * c_in) * w + (hd + c_in) * wcs), memory_budget_mb
    )
    out, peaks = _outputs(fl, b, h, w, D, peak)
    vc, b1c = v.contiguous(), b1.contiguous()
    b2f = float(b2)
    # one set of chunk buffers, reused: fresh 40 MB tensors per chunk cost a page fault per 4 kB
    # on first touch and an munmap on free (~0.3 s per KITTI frame)
    a_buf = fl.new_empty(3 * hd * rows * w)
    x_buf = fl.new_empty(c_in * rows * wcs)
    c_buf = fl.new_empty(hd * rows * wcs)
    e_buf = fl.new_empty(2 * c_in * rows * w)
    # window column j of row r (right-view position u = j + offset - D) sits at flat column
    # r * wcs + 1 + j; x holds psi_r there for j = -1 .. wc (zero outside the view), so the taps'
    # one-column shifts below stay inside each row's own span and every GEMM is one large 2-D call
    j_lo, j_hi = max(-1, D - offset), min(wc, wr + D - offset - 1)  # j with 0 <= u < wr
    for bi in range(b):
        for y0 in range(0, h, rows):
            sl = slice(y0, min(h, y0 + rows))
            n = sl.stop - sl.start
            # (C, n*W) view when the features are channels_last (the network's layout); the GEMM
            # writes channel-major (3Hd, n, W) so the kernel reads along columns
            left = fl[bi, :, sl].reshape(c_in, n * w)
            a_all = torch.mm(
                WA, left, out=a_buf[: 3 * hd * n * w].view(3 * hd, n * w)
            )  # b1: in the kernel
            right = fr[bi, :, sl]  # (C, n, Wr)
            xf = x_buf[: c_in * n * wcs].view(c_in, n * wcs).zero_()
            if j_hi >= j_lo:
                to_channel_major(
                    right[:, :, j_lo + offset - D : j_hi + offset - D + 1],
                    xf.view(c_in, n, wcs)[:, :, 1 + j_lo : 2 + j_hi],
                )
            # c(j) = e_-1(j + 1) + e_0(j) + e_+1(j - 1), e_k = WB_k psi_r: three GEMMs over the
            # chunk
            cf = torch.mm(WB[hd : 2 * hd], xf, out=c_buf[: hd * n * wcs].view(hd, n * wcs))
            cf[:, :-1].addmm_(WB[:hd], xf[:, 1:])
            cf[:, 1:].addmm_(WB[2 * hd :], xf[:, :-1])
            # edges: at d = 0 (u = x + offset) tap k = -1 is invalid, at d = D (u = x + offset - D)
            # k = +1.  c there holds that tap's term too; subtracting it from the left term instead
            # (a0 - e_-1(u + 1), aD - e_+1(u - 1)) lets the kernel read every d from the one window
            # psi_r(x + offset + 1) is window column j = x + D + 1 and psi_r(x + offset - D - 1) is
            # j = x - 1, both inside the stored span j = -1 .. wc: plain copies out of x
            ef = e_buf[: 2 * c_in * n * w].view(2, c_in, n, w)
            xv = xf.view(c_in, n, wcs)
            ef[0].copy_(xv[:, :, D + 2 : D + 2 + w])
            ef[1].copy_(xv[:, :, :w])
            a_all[hd : 2 * hd].addmm_(WB[:hd], ef[0].view(c_in, n * w), alpha=-1.0)
            a_all[2 * hd :].addmm_(WB[2 * hd :], ef[1].view(c_in, n * w), alpha=-1.0)
            c_win = cf.view(hd, n, wcs)[:, :, 1 : 1 + wc]
            learned_scores(
                a_all.view(3 * hd, n, w),
                b1c,
                c_win,
                vc,
                b2f,
                None if peak else out[bi, sl],
                tuple(t[bi, sl] for t in peaks) if peak else None,
                D,
                int16=int16,
            )
    return peaks if peak else out.permute(0, 3, 1, 2)


def learned_bf16(
    fl: torch.Tensor,
    fr: torch.Tensor,
    max_disp: int,
    weights: tuple,
    offset: int,
    memory_budget_mb: float,
    peak: bool = False,
):
    """``learned`` for bf16 features (the caller checks ``serves_bf16``): the projections are
    bf16 GEMMs (oneDNN, bf16 out), their taps and the bias summed in fp32 and rounded to bf16
    (learned_prep_bf16), the per-(pixel, d) pass is the AMX kernel learned_scores_bf16 (bf16
    inputs, fp32 accumulation); fp32 scores out.  Layouts are channels-last throughout (the
    features' own), so no transpose is needed."""
    b, c_in, h, w = fl.shape
    wr = fr.shape[-1]
    D = max_disp
    WA, WB, b1, v, b2 = weights
    hd = WA.shape[0] // 3
    hp = -(-hd // 32) * 32  # hidden channels padded to the AMX block (zeros contribute 0)
    bf = torch.bfloat16

    def taps(W_: torch.Tensor) -> torch.Tensor:  # (3 hd, C) -> (3 hp, C) bf16, zero-padded
        out = W_.new_zeros((3, hp, c_in))
        out[:, :hd] = W_.view(3, hd, c_in)
        return out.view(3 * hp, c_in).to(bf)

    WAt, WBt = taps(WA), taps(WB)
    b1p = torch.zeros(hp)
    b1p[:hd] = b1
    vp = torch.zeros((3, hp))
    vp[:, :hd] = v
    b2f = float(b2)
    wc = w + D + PAD
    wcs = wc + 2  # the flat layout's row stride: a guard column either side (see learned)
    per_row = 2 * (3 * hp * w + c_in * w + c_in * wcs + 3 * hp * wcs + hp * wc + 3 * hp * w)
    rows = _chunk_rows(h, w, per_row, memory_budget_mb)
    out, peaks = _outputs(fl, b, h, w, D, peak)
    x_buf = torch.empty((rows * wcs, c_in), dtype=bf)
    c_buf = torch.empty((rows, wc, hp), dtype=bf)
    n_buf = torch.empty((3, rows, w, hp), dtype=bf)
    lib = library()
    if lib is None:
        raise RuntimeError("native kernel unavailable")
    flc, frc = fl.permute(0, 2, 3, 1), fr.permute(0, 2, 3, 1)  # (B, H, W, C) views
    j_lo, j_hi = max(-1, D - offset), min(wc, wr + D - offset - 1)  # j with 0 <= u < wr
    for bi in range(b):
        for y0 in range(0, h, rows):
            sl = slice(y0, min(h, y0 + rows))
            n = sl.stop - sl.start
            left = flc[bi, sl].reshape(n * w, c_in)  # a view when fl is channels_last
            # F.linear, not mm(out=): oneDNN's bf16 path, measured ~10x faster here
            a_all = F.linear(left, WAt)
            xf = x_buf[: n * wcs].zero_()
            if j_hi >= j_lo:
                xf.view(n, wcs, c_in)[:, 1 + j_lo : 2 + j_hi] = frc[
                    bi, sl, j_lo + offset - D : j_hi + offset - D + 1
                ]
            e_all = F.linear(xf, WBt)
            ck = c_buf[:n]
            nk = n_buf.view(-1)[: 3 * n * w * hp].view(3, n, w, hp)
            prep = (e_all.data_ptr(), a_all.data_ptr(), b1p.data_ptr(), ck.data_ptr(), wc * hp)
            split_rows(
                n,
                lambda r0, r1: lib.learned_prep_bf16(
                    *prep, nk.data_ptr(), n, r0, r1, w, hp, D, wc, wcs
                ),
            )
            learned_scores_bf16(
                nk,
                ck,
                vp,
                b2f,
                None if peak else out[bi, sl],
                tuple(t[bi, sl] for t in peaks) if peak else None,
                D,
            )
    return peaks if peak else out.permute(0, 3, 1, 2)

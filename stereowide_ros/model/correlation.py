"""Correlation of left/right siamese features into a cost volume (higher score = better match).

Conventions shared by every implementation here:
  * features are (B, theta, H, W); the left pixel x at disparity d looks at the right column
    ``x + offset - d`` (``offset`` = 0 for whole images; training crops whose right view starts D
    columns earlier use offset = D); right features outside the right view are zero;
  * cost volumes are (B, D + 1, H, W), d = 0..D.

The learned correlation (paper section "Correlation layer") is a (1,3) hidden conv with 2*theta
channels + ReLU and a (1,3) output conv, both over the d axis with zero padding, applied to
Psi(p, d) = [psi_l(p); psi_r(p - d)].  Two implementations:
  * ``learned_reference``: materialises Psi and applies the convs.  Slow, obviously correct.
  * ``learned_fast``: the exact factorised form of docs/design.md ("Learned correlation") (no Psi,
    row chunks under a
    memory budget, differentiable, optionally torch.compile'd).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable

import torch
from torch import nn
import torch.nn.functional as F

log = logging.getLogger(__name__)
_compile_failed = False  # set once a torch.compile attempt failed: eager from then on


def _check_pair(fl: torch.Tensor, fr: torch.Tensor, max_disp: int, offset: int) -> None:
    if fl.dim() != 4 or fr.dim() != 4:
        raise ValueError(
            f"features must be (B, C, H, W); got {tuple(fl.shape)} and {tuple(fr.shape)}"
        )
    if fl.shape[:3] != fr.shape[:3]:
        raise ValueError(
            f"left/right features differ in batch, channels or height: {tuple(fl.shape)} vs "
            f"{tuple(fr.shape)}"
        )
    if int(max_disp) < 1:
        raise ValueError(f"max disparity must be >= 1, got {max_disp}")
    if offset < 0:
        raise ValueError(f"offset must be >= 0, got {offset}")


def _shifted_right(fr: torch.Tensor, width: int, max_disp: int, offset: int) -> torch.Tensor:
    """(B, C, H, W, D+1): entry [..., x, d] = fr[..., x + offset - d] (zero outside the right
    view)."""
    cols = (
        torch.arange(width, device=fr.device)[:, None]
        + offset
        - torch.arange(max_disp + 1, device=fr.device)[None, :]
    )
    valid = (cols >= 0) & (cols < fr.shape[-1])
    g = fr[..., cols.clamp(0, fr.shape[-1] - 1)]
    return g * valid.to(fr.dtype)


# ----------------------------------------------------------------------------------------------
# inner product
# ----------------------------------------------------------------------------------------------
def inner_product_reference(
    fl: torch.Tensor, fr: torch.Tensor, max_disp: int, offset: int = 0
) -> torch.Tensor:
    _check_pair(fl, fr, max_disp, offset)
    shifted = _shifted_right(fr, fl.shape[-1], max_disp, offset)
    return (fl[..., None] * shifted).sum(1).permute(0, 3, 1, 2)


def _native_corr(fl: torch.Tensor):
    """The C kernels' drivers (model/native/corr.py) when they can serve ``fl`` (CPU float32
    inference and a built library), else None."""
    from .native import corr as native_corr

    return native_corr if native_corr.serves(fl) else None


def _bf16_corr(fl: torch.Tensor, hidden: int):
    """The drivers when their bf16 learned-correlation kernel can serve bf16 features ``fl``
    (CPU inference on a CPU with AMX-BF16), else None."""
    from .native import corr as native_corr

    return native_corr if native_corr.serves_bf16(fl, hidden) else None


def _fp32(fl: torch.Tensor, fr: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """bf16 features (InferenceConfig.precision) where no bf16 kernel serves them: the fp32
    paths take them exactly (bf16 -> fp32 is exact), channels_last kept."""
    if fl.dtype != torch.bfloat16:
        return fl, fr
    return (
        fl.float().contiguous(memory_format=torch.channels_last),
        fr.float().contiguous(memory_format=torch.channels_last),
    )


def inner_product(
    fl: torch.Tensor,
    fr: torch.Tensor,
    max_disp: int,
    offset: int = 0,
    use_compile: bool = False,
    memory_budget_mb: float = 512.0,
    native: bool = False,
) -> torch.Tensor:
    """Eager: one shifted multiply-sum per disparity, memory O(B H W (D+1)).  Compiled: a fused
    kernel over row chunks (channels reduced as an outer reduction, vectorised along d).
    ``native``: the C kernel first (CPU inference)."""
    global _compile_failed
    _check_pair(fl, fr, max_disp, offset)
    fl, fr = _fp32(fl, fr)
    nc = _native_corr(fl) if native else None
    if nc is not None:
        return nc.inner(fl, fr, max_disp, offset, memory_budget_mb)
    b, c, h, w = fl.shape
    kernel = _get_compiled_inner() if use_compile and not torch.is_grad_enabled() else None
    if kernel is not None:
        rows = max(
            1,
            min(
                h,
                int(
                    memory_budget_mb
                    * 2**20
                    // (b * c * (2 * w + max_disp) * fl.element_size() * 2)
                ),
            ),
        )
        # right features on the axis u = offset - D .. W - 1 + offset (zero outside the view)
        frp = _shift(fr.permute(0, 2, 3, 1), offset - max_disp, w + max_disp).permute(0, 3, 1, 2)
        out = fl.new_empty((b, h, w, max_disp + 1))
        try:
            for y0 in range(0, h, rows):
                n = min(rows, h - y0)
                a, r = fl[:, :, y0 : y0 + n], frp[:, :, y0 : y0 + n]
                if n < rows:  # keep one static shape for the compiled kernel
                    a = F.pad(a, (0, 0, 0, rows - n))
                    r = F.pad(r, (0, 0, 0, rows - n))
                out[:, y0 : y0 + n] = kernel(a.contiguous(), r.contiguous(), max_disp + 1)[
                    :, :n
                ].flip(-1)
            return out.permute(0, 3, 1, 2)
        # broad on purpose: any compiler failure falls back to eager, exactly
        except Exception as exc:
            _compile_failed = True
            log.warning(
                "torch.compile unavailable (%s); using the eager inner product", type(exc).__name__
            )
    wr = fr.shape[-1]
    out = fl.new_zeros((b, max_disp + 1, h, w))
    for d in range(max_disp + 1):
        # left columns x with 0 <= x + offset - d < wr
        x0 = max(0, d - offset)
        x1 = min(w, wr + d - offset)
        if x1 <= x0:
            continue
        out[:, d, :, x0:x1] = (fl[..., x0:x1] * fr[..., x0 + offset - d : x1 + offset - d]).sum(1)
    return out


def _inner_outer(fl: torch.Tensor, frp: torch.Tensor, n_d: int) -> torch.Tensor:
    """(B, h, W, D+1) in i-order; frp is the right view on the padded axis (see inner_product)."""
    w = fl.shape[-1]
    win = frp.unfold(3, n_d, 1)[:, :, :, :w]  # (B, C, h, W, D+1)
    return (fl.unsqueeze(-1) * win).sum(1)


_compiled_inner: Callable | None = None


def _get_compiled_inner() -> Callable | None:
    global _compiled_inner
    if _compile_failed:
        return None
    if _compiled_inner is None:
        _compiled_inner = torch.compile(_inner_outer, dynamic=False)
    return _compiled_inner


# ----------------------------------------------------------------------------------------------
# learned correlation
# ----------------------------------------------------------------------------------------------
class LearnedCorrelation(nn.Module):
    """Parameters of the learned correlation: hidden (1,3) conv 2θ -> 2θ, output (1,3) conv 2θ ->
    1."""

    def __init__(self, theta: int, hidden: int | None = None) -> None:
        super().__init__()
        hidden = hidden or 2 * theta
        self.theta = theta
        self.hidden = nn.Conv2d(2 * theta, hidden, (1, 3), padding=(0, 1))
        self.out = nn.Conv2d(hidden, 1, (1, 3), padding=(0, 1))


def learned_reference(
    fl: torch.Tensor, fr: torch.Tensor, max_disp: int, corr: LearnedCorrelation, offset: int = 0
) -> torch.Tensor:
    """Materialise Psi (B, 2θ, H*W, D+1) and convolve it.  Memory O(H W D θ): tests only."""
    _check_pair(fl, fr, max_disp, offset)
    fl, fr = _fp32(fl, fr)
    b, c, h, w = fl.shape
    shifted = _shifted_right(fr, w, max_disp, offset)  # (B, C, H, W, D+1)
    psi = torch.cat([fl[..., None].expand_as(shifted), shifted], dim=1)  # (B, 2C, H, W, D+1)
    psi = psi.reshape(b, 2 * c, h * w, max_disp + 1)
    s = corr.out(F.relu(corr.hidden(psi)))  # (B, 1, HW, D+1)
    return s.reshape(b, h, w, max_disp + 1).permute(0, 3, 1, 2)


@dataclass(frozen=True)
class FastParts:
    """Per-pixel projections of the factorised form, channels last.

    a_mid/a_0/a_D: the psi_l term for 0<d<D, d=0, d=D, shape (B, H, W, Hd).
    c: the psi_r term c(u) = sum_k B_k psi_r(u - k) on a padded axis, (B, H, W + D, Hd); the window
       c[..., x : x + D + 1, :] holds d = D .. 0 for left pixel x ("i-order", i = D - d).
    c_0/c_D: the psi_r terms at d = 0 and d = D, where one tap is invalid, (B, H, W, Hd).
    """

    a_mid: torch.Tensor
    a_0: torch.Tensor
    a_D: torch.Tensor
    c: torch.Tensor
    c_0: torch.Tensor
    c_D: torch.Tensor


def _shift(e: torch.Tensor, s: int, n: int) -> torch.Tensor:
    """T[..., j, :] = e[..., j + s, :] for j in [0, n) along dim -2, zero outside e.

    Written as one constant pad (negative pads crop): its backward is a narrow, whereas slicing a
    padded tensor would allocate and zero-fill the whole padded gradient for every slice."""
    if s >= e.shape[-2] or s + n <= 0:  # no overlap: all zeros (a pad cannot crop past the end)
        return e.new_zeros(e.shape[:-2] + (n, e.shape[-1]))
    return F.pad(e, (0, 0, -s, n - (e.shape[-2] - s)))


def projection_weights(corr: LearnedCorrelation, c_in: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The hidden layer's weights as two (3Hd, C) projections (docs/design.md, "Learned
    correlation"). WA rows: a_mid (all three taps valid, 0 < d < D), a_0 (d = 0: tap k = -1
    invalid), a_D (d = D: tap k = +1 invalid).  WB rows: the psi_r taps k = -1, 0, +1."""
    wt = corr.hidden.weight[:, :, 0, :]  # (Hd, 2C, 3), tap t <-> k = t - 1
    wa, wb = wt[:, :c_in, :], wt[:, c_in:, :]
    WA = torch.cat([wa.sum(-1), wa[..., 1] + wa[..., 2], wa[..., 0] + wa[..., 1]], 0)
    WB = torch.cat([wb[..., 0], wb[..., 1], wb[..., 2]], 0)
    return WA, WB


def fast_parts(
    fl: torch.Tensor, fr: torch.Tensor, max_disp: int, corr: LearnedCorrelation, offset: int = 0
) -> FastParts:
    _check_pair(fl, fr, max_disp, offset)
    c_in = fl.shape[1]
    w = fl.shape[-1]
    D = max_disp
    hd = corr.hidden.out_channels
    WA, WB = projection_weights(corr, c_in)
    flp = fl.permute(0, 2, 3, 1)  # (B, H, W, C)
    frp = fr.permute(0, 2, 3, 1)
    a_mid, a_0, a_D = (flp @ WA[t * hd : (t + 1) * hd].t() for t in range(3))
    e_m, e_0, e_p = (frp @ WB[t * hd : (t + 1) * hd].t() for t in range(3))  # (B, H, Wr, Hd)
    # c(u) = e_-1(u + 1) + e_0(u) + e_+1(u - 1) on u = offset - D .. W - 1 + offset (index j)
    n, u0 = w + D, offset - D
    c = _shift(e_m, u0 + 1, n) + _shift(e_0, u0, n) + _shift(e_p, u0 - 1, n)
    c_0 = _shift(e_0, offset, w) + _shift(e_p, offset - 1, w)  # at u = x + offset
    c_D = _shift(e_m, offset - D + 1, w) + _shift(e_0, offset - D, w)  # at u = x + offset - D
    return FastParts(a_mid, a_0, a_D, c, c_0, c_D)


def combine_taps(
    g: torch.Tensor, g0: torch.Tensor, gd: torch.Tensor, b2: torch.Tensor
) -> torch.Tensor:
    """Output layer from the per-tap products g (..., D+1, 3) in i-order (i = D - d); g0 / gd are
    the products at d = 0 / d = D, where the hidden layer saw one tap fewer.  Returns (..., D+1) in
    d-order."""
    g = torch.cat([gd.unsqueeze(-2), g[..., 1:-1, :], g0.unsqueeze(-2)], dim=-2)
    zero = torch.zeros_like(g[..., :1, 0])
    # s(d) = b2 + g_-1(d - 1) + g_0(d) + g_+1(d + 1); in i-order d - 1 is i + 1
    s = (
        g[..., 1]
        + torch.cat([g[..., 1:, 0], zero], -1)
        + torch.cat([zero, g[..., :-1, 2]], -1)
        + b2
    )
    return s.flip(-1)


def _scores_core(a_mid, a_0, a_D, cw, c_0, c_D, b1, v, b2):
    """Scores (..., D+1) in d-order from the i-ordered window cw (..., D+1, Hd), channels last."""
    hm = torch.relu(a_mid.unsqueeze(-2) + cw + b1)  # (..., D+1, Hd)
    g = hm @ v.t()  # (..., D+1, 3)
    g0 = torch.relu(a_0 + c_0 + b1) @ v.t()  # d = 0 (i = D)
    gd = torch.relu(a_D + c_D + b1) @ v.t()  # d = D (i = 0)
    return combine_taps(g, g0, gd, b2)


def _g_outer(
    a_t: torch.Tensor, c_t: torch.Tensor, b1: torch.Tensor, v: torch.Tensor, n_d: int
) -> torch.Tensor:
    """Per-tap products for all d with channels *outside* the window axis: a_t (B, h, Hd, W),
    c_t (B, h, Hd, W + D).  Inductor turns the channel sums into outer reductions vectorised along
    d, one fused loop that never stores the hidden layer (about 2x the channels-last form)."""
    w = a_t.shape[-1]
    cw = c_t.unfold(3, n_d, 1)[:, :, :, :w]  # (B, h, Hd, W, D+1)
    hm = torch.relu(a_t.unsqueeze(-1) + cw + b1[:, None, None])
    return torch.stack(
        [(hm * v[t][:, None, None]).sum(2) for t in range(3)], -1
    )  # (B, h, W, D+1, 3)


_compiled_g: Callable | None = None


def _get_compiled() -> Callable | None:
    """torch.compile'd fused kernel, or None when compilation failed once (then: eager)."""
    global _compiled_g
    if _compile_failed:
        return None
    if _compiled_g is None:
        # static shapes: a robot's stream has one image size and D, and the static kernel is the
        # fastest; the last row chunk is padded to the chunk size so it reuses the same kernel
        _compiled_g = torch.compile(_g_outer, dynamic=False)
    return _compiled_g


def head_weights(corr: LearnedCorrelation):
    return corr.hidden.bias, corr.out.weight[0, :, 0, :].t().contiguous(), corr.out.bias[0]


def _native_weights(corr: LearnedCorrelation, c_in: int) -> tuple:
    """(WA, WB, b1, v, b2) as the C kernel's driver takes them (model/native/corr.py)."""
    WA, WB = projection_weights(corr, c_in)
    b1, v, b2 = head_weights(corr)
    return WA, WB, b1, v, b2


def learned_fast(
    fl: torch.Tensor,
    fr: torch.Tensor,
    max_disp: int,
    corr: LearnedCorrelation,
    offset: int = 0,
    memory_budget_mb: float = 512.0,
    use_compile: bool = False,
    native: bool = False,
    int16: bool = False,
) -> torch.Tensor:
    """Exact learned correlation for every pixel, in row chunks: (B, D+1, H, W).

    Both layers act per pixel along d, so projections and scores are computed chunk by chunk; peak
    memory is the chunk's hidden tensor (eager) or just its projections (compiled, fused).
    ``native``: the C kernel first (CPU inference), then torch.compile, then eager.  ``int16``:
    the C kernel's int16 arithmetic (native/corr.py; the torch paths stay fp32)."""
    global _compile_failed
    _check_pair(fl, fr, max_disp, offset)
    hidden = corr.hidden.out_channels
    nb = _bf16_corr(fl, hidden) if native else None
    if nb is not None:
        return nb.learned_bf16(
            fl, fr, max_disp, _native_weights(corr, fl.shape[1]), offset, memory_budget_mb
        )
    fl, fr = _fp32(fl, fr)
    nc = _native_corr(fl) if native else None
    if nc is not None:
        return nc.learned(
            fl,
            fr,
            max_disp,
            _native_weights(corr, fl.shape[1]),
            offset,
            memory_budget_mb,
            int16=int16,
        )
    b, _, h, w = fl.shape
    b1, v, b2 = head_weights(corr)
    hd = corr.hidden.out_channels
    kernel = _get_compiled() if use_compile and not torch.is_grad_enabled() else None
    # eager: hidden + relu mask + product per row; fused: only the projections (~14 Hd per column)
    per_row = b * w * hd * fl.element_size() * (14 + (0 if kernel else 3 * (max_disp + 1)))
    rows = max(1, min(h, int(memory_budget_mb * 2**20 // per_row)))
    if kernel is not None:
        # small chunks keep the fused loop's inputs in cache: 8 rows measured 2x faster than 57
        # at 1242x375, D = 228 (benchmarks/bench_inference.py)
        rows = min(rows, 8)
    out = fl.new_empty((b, h, w, max_disp + 1))
    for y0 in range(0, h, rows):
        sl = slice(y0, min(h, y0 + rows))
        p = fast_parts(fl[:, :, sl], fr[:, :, sl], max_disp, corr, offset)
        n = sl.stop - sl.start
        if kernel is not None:
            try:
                a_t = p.a_mid.permute(0, 1, 3, 2)
                c_t = p.c.permute(0, 1, 3, 2)
                if n < rows:  # same shape as the other chunks: no recompilation
                    a_t = F.pad(a_t, (0, 0, 0, 0, 0, rows - n))
                    c_t = F.pad(c_t, (0, 0, 0, 0, 0, rows - n))
                g = kernel(a_t.contiguous(), c_t.contiguous(), b1, v, max_disp + 1)[:, :n]
                g0 = torch.relu(p.a_0 + p.c_0 + b1) @ v.t()
                gd = torch.relu(p.a_D + p.c_D + b1) @ v.t()
                out[:, sl] = combine_taps(g, g0, gd, b2)
                continue
            # broad on purpose: any compiler failure falls back to eager, exactly
            except Exception as exc:
                _compile_failed = True
                kernel = None
                log.warning(
                    "torch.compile unavailable (%s: %s); using the eager learned correlation",
                    type(exc).__name__,
                    str(exc).splitlines()[0] if str(exc) else "",
                )
        cw = p.c.unfold(2, max_disp + 1, 1).transpose(-1, -2)  # (B, h, W, D+1, Hd) view, i-order
        out[:, sl] = _scores_core(p.a_mid, p.a_0, p.a_D, cw, p.c_0, p.c_D, b1, v, b2)
    return out.permute(0, 3, 1, 2)


def learned_peak(
    fl: torch.Tensor,
    fr: torch.Tensor,
    max_disp: int,
    corr: LearnedCorrelation,
    memory_budget_mb: float = 512.0,
    int16: bool = False,
):
    """The readout's peak of learned_fast's volume for whole images (offset 0): (best, argmax,
    logsumexp) over d <= min(D, x), each (B, H, W), computed in the C kernel pixel by pixel without
    storing the volume.  None where the C kernel cannot run (then: learned_fast + readout).
    ``int16``: as in learned_fast."""
    _check_pair(fl, fr, max_disp, 0)
    weights = _native_weights(corr, fl.shape[1])
    nb = _bf16_corr(fl, corr.hidden.out_channels)
    if nb is not None:
        return nb.learned_bf16(fl, fr, max_disp, weights, 0, memory_budget_mb, peak=True)
    fl, fr = _fp32(fl, fr)
    nc = _native_corr(fl)
    if nc is None:
        return None
    return nc.learned(fl, fr, max_disp, weights, 0, memory_budget_mb, peak=True, int16=int16)


def inner_product_peak(
    fl: torch.Tensor, fr: torch.Tensor, max_disp: int, memory_budget_mb: float = 512.0
):
    """learned_peak for the inner product."""
    _check_pair(fl, fr, max_disp, 0)
    fl, fr = _fp32(fl, fr)
    nc = _native_corr(fl)
    return None if nc is None else nc.inner(fl, fr, max_disp, 0, memory_budget_mb, peak=True)


def learned_sparse(
    fl: torch.Tensor,
    fr: torch.Tensor,
    max_disp: int,
    corr: LearnedCorrelation,
    bi: torch.Tensor,
    yi: torch.Tensor,
    xi: torch.Tensor,
    offset: int = 0,
) -> torch.Tensor:
    """The same factorised form evaluated only at pixels (bi, yi, xi): (P, D+1).  Used in training,
    where the loss needs a few hundred pixels per crop, not the whole volume."""
    parts = fast_parts(fl, fr, max_disp, corr, offset)
    b1, v, b2 = head_weights(corr)
    b, h, w, hd = parts.a_mid.shape
    # flat index_select rather than multi-tensor advanced indexing: its backward is a row-wise
    # index_add, not a sort-based scatter (10x faster on CPU)
    wc = parts.c.shape[2]
    win = ((bi * h + yi) * wc + xi)[:, None] + torch.arange(max_disp + 1, device=xi.device)[
        None, :
    ]
    cw = parts.c.reshape(-1, hd).index_select(0, win.reshape(-1)).view(len(xi), max_disp + 1, hd)
    pix = (bi * h + yi) * w + xi

    def at(t: torch.Tensor) -> torch.Tensor:
        return t.reshape(-1, hd).index_select(0, pix)

    return _scores_core(
        at(parts.a_mid), at(parts.a_0), at(parts.a_D), cw, at(parts.c_0), at(parts.c_D), b1, v, b2
    )


def inner_product_sparse(
    fl: torch.Tensor,
    fr: torch.Tensor,
    max_disp: int,
    bi: torch.Tensor,
    yi: torch.Tensor,
    xi: torch.Tensor,
    offset: int = 0,
) -> torch.Tensor:
    _check_pair(fl, fr, max_disp, offset)
    cols = xi[:, None] + offset - torch.arange(max_disp + 1, device=xi.device)[None, :]
    valid = (cols >= 0) & (cols < fr.shape[-1])
    frp = fr.permute(0, 2, 3, 1)
    win = frp[bi[:, None], yi[:, None], cols.clamp(0, fr.shape[-1] - 1)] * valid[..., None].to(
        fr.dtype
    )
    left = fl.permute(0, 2, 3, 1)[bi, yi, xi]
    return (win * left[:, None, :]).sum(-1)

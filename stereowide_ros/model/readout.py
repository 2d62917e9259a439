"""Disparity readout: from the (B, D+1, H, W) scores of model/network.py to disparities, validity
and confidence (docs/design.md, "Readout").  The raw readout is the masked argmax (optionally
sub-pixel, thresholded on confidence, left-right checked); ``refine: sgm`` regularises the volume
first (model/sgm.py, run by the matcher)."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import torch

from .sgm import REFINES, SgmConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ReadoutConfig:
    subpixel: bool = False
    lr_check: bool = False
    lr_tolerance: float = 1.0  # px; |d_L(x) - d_R(x - d_L(x))| above this -> invalid
    confidence_threshold: float = 0.0  # softmax peak probability below this -> invalid
    refine: str = "none"  # "sgm": regularise the cost volume (model/sgm.py) before the readout
    sgm: SgmConfig = field(default_factory=SgmConfig)
    # the share of D also searched beyond it, so that a surface nearer than D reaches matches
    # there and comes out invalid instead of at a wrong disparity <= D (docs/design.md, Readout)
    range_guard: float = 0.0

    def __post_init__(self) -> None:
        if self.refine not in REFINES:
            raise ValueError(f"unknown refine {self.refine!r}; expected one of {REFINES}")
        if not 0.0 <= self.confidence_threshold <= 1.0:
            raise ValueError(
                f"confidence_threshold must be in [0, 1], got {self.confidence_threshold}"
            )
        if self.lr_tolerance < 0:
            raise ValueError(f"lr_tolerance must be >= 0, got {self.lr_tolerance}")
        if not 0.0 <= self.range_guard <= 1.0:
            raise ValueError(f"range_guard must be in [0, 1], got {self.range_guard}")

    def searched(self, max_disparity: int) -> int:
        """The largest disparity searched for a published range of ``max_disparity``."""
        return int(max_disparity) + math.ceil(self.range_guard * int(max_disparity))


SUBPIXEL_STEP = 1.0 / 16.0  # sub-pixel disparities are quantised to this (DisparityImage.delta_d)


def mask_left_border(cost: torch.Tensor) -> torch.Tensor:
    """-inf where d > x: those disparities look past the right image's left border."""
    d = torch.arange(cost.shape[1], device=cost.device)[:, None, None]
    x = torch.arange(cost.shape[-1], device=cost.device)[None, None, :]
    return cost.masked_fill((d > x).unsqueeze(0), float("-inf"))


@dataclass
class Readout:
    disparity: torch.Tensor  # (B, H, W) float32, INVALID where invalid
    valid: torch.Tensor  # (B, H, W) bool
    confidence: torch.Tensor  # (B, H, W) softmax peak probability


INVALID = -1.0


def _peak(cost: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(best score, argmax, logsumexp) over allowed disparities; one pass when compiled."""
    masked = mask_left_border(cost)
    best, idx = masked.max(1)
    return best, idx, torch.logsumexp(masked, 1)


_compiled_peak = None
_peak_compile_failed = False


def _peak_fn(fused: bool):
    global _compiled_peak
    if not fused or _peak_compile_failed:
        return _peak
    if _compiled_peak is None:
        _compiled_peak = torch.compile(_peak, dynamic=False)
    return _compiled_peak


def native_peak(cost: torch.Tensor):
    """(best, argmax, logsumexp) from the C routine when it can serve ``cost``: a CPU float32
    inference volume in the (B, H, W, D+1) layout the C correlation paths write; else None."""
    from . import native

    if (
        cost.device.type != "cpu"
        or cost.dtype != torch.float32
        or torch.is_grad_enabled()
        or not cost.permute(0, 2, 3, 1).is_contiguous()
        or native.library() is None
    ):
        return None
    return native.peak_scores(cost.permute(0, 2, 3, 1))


def readout(
    cost: torch.Tensor,
    config: ReadoutConfig | None = None,
    fused: bool = False,
    native: bool = False,
    max_disparity: int | None = None,
) -> Readout:
    """Masked argmax (+ optional sub-pixel, confidence threshold, left-right check; argmaxes
    beyond ``max_disparity`` invalid, see ``readout_from_peak``).  ``fused``:
    the mask, max and logsumexp as one compiled pass over the volume (no masked copy).
    ``native``: that pass in C first (model/native/corr_kernel.c), for the volumes the C paths
    write."""
    config = config or ReadoutConfig()
    cost = cost.float()
    global _peak_compile_failed
    peak = native_peak(cost) if native else None
    if peak is not None:
        best, idx, lse = peak
    elif (fn := _peak_fn(fused)) is _peak:
        best, idx, lse = _peak(cost)
    else:
        try:
            best, idx, lse = fn(cost)
        # broad on purpose: a compiler failure falls back to the eager pass, same result
        except Exception as exc:
            _peak_compile_failed = True
            log.warning(
                "torch.compile unavailable for the readout (%s: %s); using the eager pass",
                type(exc).__name__,
                exc,
            )
            best, idx, lse = _peak(cost)
    return readout_from_peak(best, idx, lse, config, cost, max_disparity)


def readout_from_peak(
    best: torch.Tensor,
    idx: torch.Tensor,
    lse: torch.Tensor,
    config: ReadoutConfig,
    cost: torch.Tensor | None = None,
    max_disparity: int | None = None,
) -> Readout:
    """The readout from the masked peak (best score, argmax, logsumexp); sub-pixel and the
    left-right check also need the volume ``cost``.  ``max_disparity`` below the volume's D: the
    pixels whose argmax lies beyond it are invalid (the range guard)."""
    if (config.subpixel or config.lr_check) and cost is None:
        raise ValueError("sub-pixel refinement and the left-right check need the cost volume")
    disp = idx.float()
    conf = torch.exp(best - lse)
    masked = mask_left_border(cost) if (config.subpixel or config.lr_check) else None
    if config.subpixel:
        disp = disp + _parabola_offset(masked, idx)
    valid = torch.isfinite(best)
    if config.confidence_threshold > 0:
        valid &= conf >= config.confidence_threshold
    if config.lr_check:
        valid &= lr_consistent(masked, idx, config.lr_tolerance)
    if max_disparity is not None:
        valid &= idx <= max_disparity
    disp = torch.where(valid, disp, torch.full_like(disp, INVALID))
    return Readout(disp, valid, conf)


def _parabola_offset(masked: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    n = masked.shape[1]
    lo = masked.gather(1, (idx - 1).clamp(min=0).unsqueeze(1)).squeeze(1)
    mid = masked.gather(1, idx.unsqueeze(1)).squeeze(1)
    hi = masked.gather(1, (idx + 1).clamp(max=n - 1).unsqueeze(1)).squeeze(1)
    ok = (idx > 0) & (idx < n - 1) & torch.isfinite(lo) & torch.isfinite(hi)
    denom = lo - 2 * mid + hi
    ok &= denom < 0
    off = torch.where(
        ok, 0.5 * (lo - hi) / torch.where(ok, denom, torch.ones_like(denom)), torch.zeros_like(mid)
    )
    off = off.clamp(-0.5, 0.5)
    return torch.round(off / SUBPIXEL_STEP) * SUBPIXEL_STEP


def right_disparity(masked: torch.Tensor) -> torch.Tensor:
    """Argmax of the right view's costs C_R(x, d) = C_L(x + d, d) (-inf where x + d >= W)."""
    b, n, h, w = masked.shape
    x = (
        torch.arange(w, device=masked.device)[None, :]
        + torch.arange(n, device=masked.device)[:, None]
    )  # (D+1, W)
    ok = x < w
    cr = masked.gather(3, x.clamp(max=w - 1).expand(b, h, n, w).permute(0, 2, 1, 3))
    cr = cr.masked_fill(~ok[None, :, None, :], float("-inf"))
    return cr.argmax(1)


def lr_consistent(masked: torch.Tensor, idx: torch.Tensor, tol: float) -> torch.Tensor:
    dr = right_disparity(masked)  # (B, H, W)
    w = masked.shape[-1]
    xr = (torch.arange(w, device=idx.device)[None, None, :] - idx).clamp(min=0)
    back = dr.gather(2, xr)
    return (idx - back).abs().float() <= tol

"""The three-line public API::

from stereowide_ros import StereoMatcher
matcher = StereoMatcher.from_checkpoint()            # shipped S7 + learned weights
result = matcher.compute(left, right, max_disparity=128)   # result.disparity, result.confidence
"""

from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from .checkpoint import default_weights_path, load_checkpoint
from .network import InferenceConfig, StereoNetwork, autocast_dtype, int8_features
from .quantized import Int8Tower, int8_engine
from .trust import TrustModel, load_trust, trust_inputs
from .readout import (
    INVALID,
    SUBPIXEL_STEP,
    ReadoutConfig,
    readout,
    readout_from_peak,
)
from .siamese import normalize_image

log = logging.getLogger(__name__)


def resolve_device(name: str) -> torch.device:
    """'cpu', 'cuda', 'cuda:N' or 'auto'.  CUDA asked for but absent falls back to the CPU with a
    warning: a robot should keep running (documented in the README)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            log.warning(
                "device %r requested but CUDA is not available; falling back to the CPU", name
            )
            return torch.device("cpu")
        return torch.device(name)
    if name == "cpu":
        return torch.device("cpu")
    raise ValueError(f"unknown device {name!r}; expected 'cpu', 'cuda', 'cuda:N' or 'auto'")


def to_gray(img: np.ndarray) -> np.ndarray:
    """HxW or HxWx{1,3,4} (uint8, uint16 or float) -> HxW float32 in [0, 1] (RGB order for 3/4
    channels; the network is trained on luma, so BGR vs RGB changes the result only slightly)."""
    a = np.asarray(img)
    if a.ndim == 3 and a.shape[2] in (1, 3, 4):
        pass
    elif a.ndim != 2:
        raise ValueError(f"image must be HxW or HxWx{{1,3,4}}, got shape {a.shape}")
    if a.size == 0:
        raise ValueError(f"image is empty: shape {a.shape}")
    if a.dtype == np.uint8:
        f = a.astype(np.float32) / 255.0
    elif a.dtype == np.uint16:
        f = a.astype(np.float32) / 65535.0
    elif np.issubdtype(a.dtype, np.floating):
        f = a.astype(np.float32)
        if not np.isfinite(f).all():
            raise ValueError("image contains NaN or inf")
    else:
        raise ValueError(f"unsupported image dtype {a.dtype}")
    if f.ndim == 3:
        if f.shape[2] == 1:
            f = f[..., 0]
        else:
            f = 0.299 * f[..., 0] + 0.587 * f[..., 1] + 0.114 * f[..., 2]
    return np.ascontiguousarray(f, dtype=np.float32)


@dataclass
class DisparityResult:
    disparity: np.ndarray  # HxW float32, pixels; INVALID (-1) where invalid
    valid: np.ndarray  # HxW bool
    confidence: np.ndarray  # HxW float32 softmax peak probability
    max_disparity: int
    delta_d: float
    # features_s (incl. grey conversion and checks), correlation_s (with the raw readout the
    # per-pixel peak is taken inside the C kernels: counted here), readout_s (with refine "sgm":
    # the regularisation, its left-right check and filling)
    timings: dict[str, float] = field(default_factory=dict)
    # refine "sgm": invalid pixels that received a filled value (published as valid only with
    # the readout's sgm.fill_holes; their confidence is 0); None for the raw readout
    filled: np.ndarray | None = None
    # (len(trust.INPUTS), H, W) the calibrated confidence's cues, where the matcher records them
    trust_inputs: np.ndarray | None = None


class StereoMatcher:
    def __init__(
        self,
        model: StereoNetwork,
        device: str | torch.device = "cpu",
        inference: InferenceConfig | None = None,
        meta: dict | None = None,
    ) -> None:
        self.device = device if isinstance(device, torch.device) else resolve_device(device)
        # channels_last: oneDNN's (and cuDNN's) preferred conv layout, ~1.5x faster features here
        self.model = model.to(self.device, memory_format=torch.channels_last).eval()
        self.inference = inference or InferenceConfig()
        self.meta = meta or {}
        self.last_timings: dict[str, float] = {}
        self._int8: Int8Tower | None = None
        # the calibrated confidence of these weights (model/trust.py); None: the softmax
        self.trust: TrustModel | None = None
        # keep each result's trust cues (DisparityResult.trust_inputs; training/trust.py fits on
        # them)
        self.record_trust_inputs = False
        if self.inference.precision == "int8" and self.device.type != "cpu":
            raise ValueError(
                f"precision int8 runs on the CPU only (device {self.device}); use auto or bf16"
            )

    @classmethod
    def from_checkpoint(
        cls,
        path: str | os.PathLike | None = None,
        device: str = "cpu",
        inference: InferenceConfig | None = None,
    ) -> "StereoMatcher":
        model, ckpt = load_checkpoint(path)
        m = cls(
            model, device, inference, meta={k: v for k, v in ckpt.items() if k != "state_dict"}
        )
        m.trust = load_trust(path if path is not None else default_weights_path())
        return m

    def _features(self, left: np.ndarray, right: np.ndarray, max_disparity: int) -> torch.Tensor:
        gl, gr = to_gray(left), to_gray(right)
        if gl.shape != gr.shape:
            raise ValueError(f"left and right images differ in size: {gl.shape} vs {gr.shape}")
        if int(max_disparity) != max_disparity or max_disparity < 1:
            raise ValueError(f"max_disparity must be an integer >= 1, got {max_disparity}")
        x = torch.from_numpy(np.stack([gl, gr]))[:, None].to(self.device)
        x = normalize_image(x)
        # mirrored after normalisation: the image's own statistics, context beyond the border
        p = min(self.inference.border_context, gl.shape[0] - 1, gl.shape[1] - 1)
        if p > 0:
            x = F.pad(x, (p, p, p, p), mode="reflect")
        x = x.contiguous(memory_format=torch.channels_last)
        if int8_features(self.inference.precision, self.device):
            f = self.model.features(x, body=self._int8_tower())
            return _crop(f, p).contiguous(memory_format=torch.channels_last)
        dtype = autocast_dtype(self.inference.precision, self.device)
        if dtype is None:
            return _crop(self.model.features(x), p).contiguous(memory_format=torch.channels_last)
        with torch.autocast(self.device.type, dtype=dtype):
            f = _crop(self.model.features(x), p)
        if self.device.type == "cpu" and f.dtype == torch.bfloat16:
            # as they are: the bf16 learned-correlation kernel takes them (AMX-BF16); every other
            # path casts them to fp32, which is exact
            return f.contiguous(memory_format=torch.channels_last)
        # the correlation's torch paths take fp32: one cast of the rounded features
        return f.float().contiguous(memory_format=torch.channels_last)

    def _int8_tower(self) -> Int8Tower:
        # built on first use and again whenever the weights changed in place (adaptation)
        if self._int8 is None or self._int8.stale():
            self._int8 = Int8Tower(self.model.features, int8_engine())
        return self._int8

    def _scores(
        self,
        left: np.ndarray,
        right: np.ndarray,
        max_disparity: int,
        timings: dict[str, float] | None,
        want_peak: bool,
    ):
        """(peak, None) with the C kernels' per-pixel (best, argmax, logsumexp) when ``want_peak``
        and they can serve, else (None, the (1, D+1, H, W) volume)."""
        t0 = time.perf_counter()
        f = self._features(left, right, max_disparity)
        t1 = time.perf_counter()
        peak = (
            self.model.cost_peak(f[0:1], f[1:2], int(max_disparity), inference=self.inference)
            if want_peak
            else None
        )
        cost = (
            None
            if peak is not None
            else self.model.cost_volume(
                f[0:1], f[1:2], int(max_disparity), inference=self.inference
            )
        )
        # freeing the features (~150 MB at VGA, an munmap of 10+ ms) is the model's work: inside
        # its timing, not left to the caller's return
        del f
        if timings is not None:
            _sync(self.device)
            timings["features_s"] = t1 - t0
            timings["correlation_s"] = time.perf_counter() - t1
        return peak, cost

    @torch.inference_mode()
    def cost_volume(
        self,
        left: np.ndarray,
        right: np.ndarray,
        max_disparity: int,
        timings: dict[str, float] | None = None,
    ) -> torch.Tensor:
        return self._scores(left, right, max_disparity, timings, want_peak=False)[1]

    def compute(
        self,
        left: np.ndarray,
        right: np.ndarray,
        max_disparity: int,
        readout_config: ReadoutConfig | None = None,
    ) -> DisparityResult:
        rc = readout_config or ReadoutConfig()
        timings: dict[str, float] = {}
        max_disparity = int(max_disparity)
        search = rc.searched(max_disparity)  # D' >= D: matches in (D, D'] come out invalid
        with torch.inference_mode():
            # the raw readout needs only each pixel's peak: the C kernels give it without ever
            # storing the volume (400 MB at KITTI size); sub-pixel, the LR check and SGM need it
            if rc.refine == "sgm":
                cost = self._scores(left, right, search, timings, want_peak=False)[1]
                t0 = time.perf_counter()
                res = self._regularised(cost, left, rc, right, max_disparity)
                del cost
                res.timings = {**timings, "readout_s": time.perf_counter() - t0}
                self.last_timings = res.timings
                return res
            peak, cost = self._scores(
                left, right, search, timings, want_peak=not (rc.subpixel or rc.lr_check)
            )
            t0 = time.perf_counter()
            if peak is not None:
                r = readout_from_peak(*peak, rc, max_disparity=max_disparity)
            else:
                r = readout(
                    cost,
                    rc,
                    fused=self.inference.use_compile,
                    native=self.inference.native_kernel,
                    max_disparity=max_disparity,
                )
                del cost  # the volume's munmap belongs to the model's time too
            disp = r.disparity[0].cpu().numpy()
            valid = r.valid[0].cpu().numpy()
            conf = r.confidence[0].cpu().numpy()
            timings["readout_s"] = time.perf_counter() - t0
        self.last_timings = timings
        return DisparityResult(
            disp, valid, conf, max_disparity, SUBPIXEL_STEP if rc.subpixel else 1.0, timings
        )

    def compute_downscaled(
        self,
        left: np.ndarray,
        right: np.ndarray,
        max_disparity: int,
        downscale: int,
        readout_config: ReadoutConfig | None = None,
    ) -> DisparityResult:
        """``compute`` at 1/downscale resolution (INTER_AREA), D = ceil(max_disparity / downscale),
        the result brought back to full size (nearest neighbour; disparities and delta_d times
        downscale, invalid pixels -1): what the node's ``downscale`` parameter does."""
        import cv2

        s = int(downscale)
        if s < 1:
            raise ValueError(f"downscale must be >= 1, got {downscale}")
        if s == 1:
            return self.compute(left, right, max_disparity, readout_config)
        h, w = np.asarray(left).shape[:2]
        if h // s < 1 or w // s < 1:
            raise ValueError(f"image {w}x{h} too small for downscale {s}")
        small = [
            cv2.resize(np.asarray(im), (w // s, h // s), interpolation=cv2.INTER_AREA)
            for im in (left, right)
        ]
        d_eff = max(1, math.ceil(max_disparity / s))
        r = self.compute(small[0], small[1], d_eff, readout_config)
        up = lambda a: cv2.resize(a, (w, h), interpolation=cv2.INTER_NEAREST)  # noqa: E731
        valid = up(r.valid.astype(np.uint8)).astype(bool)
        disp = np.where(valid, up(r.disparity) * np.float32(s), np.float32(INVALID)).astype(
            np.float32
        )
        filled = None if r.filled is None else up(r.filled.astype(np.uint8)).astype(bool)
        cues = None if r.trust_inputs is None else np.stack([up(c) for c in r.trust_inputs])
        return DisparityResult(
            disp, valid, up(r.confidence), d_eff * s, r.delta_d * s, r.timings, filled, cues
        )

    def _regularised(
        self,
        cost: torch.Tensor,
        left: np.ndarray,
        rc: ReadoutConfig,
        right: np.ndarray,
        max_disparity: int,
    ) -> DisparityResult:
        """SGM on the (1, D'+1, H, W) volume (model/sgm.py; D' >= ``max_disparity``, the range
        guard); the confidence of a pixel is the network's softmax probability of the disparity
        SGM chose (0 for filled pixels)."""
        from . import sgm

        vol = (
            cost[0].permute(1, 2, 0).float().cpu().contiguous()
        )  # (H, W, D+1): free for the C paths' layout
        gray = np.rint(to_gray(left) * np.float32(255.0)).astype(np.uint8)
        trusting = self.trust is not None or self.record_trust_inputs
        right_gray = (
            np.rint(to_gray(right) * np.float32(255.0)).astype(np.uint8)
            if rc.subpixel or trusting
            else None
        )
        # the SGM pipeline always classifies occlusions by its own left-right check (measured on
        # the train split: better than without, docs/accuracy.md); rc.lr_check is the raw readout's
        r = sgm.regularise(
            vol.numpy(),
            gray,
            rc.sgm,
            subpixel=rc.subpixel,
            lr_check=True,
            lr_tolerance=rc.lr_tolerance,
            # the sub-pixel step aligns the disparities with the images
            right_gray=right_gray if rc.subpixel else None,
            max_disparity=max_disparity,
        )
        # the softmax's normaliser comes with the SGM costs (one pass over the volume)
        lse = torch.from_numpy(r.lse)
        # the score of the chosen integer disparity (r.disparity may carry a sub-pixel offset)
        s_at = vol.gather(2, torch.from_numpy(r.index.astype(np.int64)).unsqueeze(-1))[..., 0]
        conf = torch.exp(s_at - lse).numpy().astype(np.float32)
        cues = None
        if trusting:
            peak = np.exp(r.best - r.lse).astype(np.float32)
            # the independent cues judge the published (sub-pixel) disparity: at a third of the
            # resolution one integer step is 3 px of the full image (the fast profile's model
            # fitted on integer disparities ranked worse than its softmax at 82-86 % coverage)
            cues = trust_inputs(
                conf, peak, r.index, gray, max_disparity, r.valid, right_gray, r.disparity
            )
            if self.trust is not None:
                conf = self.trust.probability(cues)
        conf[~r.valid] = 0.0
        valid = r.valid | (r.filled if rc.sgm.fill_holes else np.zeros_like(r.valid))
        conf[~np.isfinite(conf)] = 0.0
        if rc.confidence_threshold > 0:
            keep = conf >= rc.confidence_threshold
            if rc.sgm.fill_holes:
                # a filled pixel has no confidence of its own (0): fill_holes asks for it anyway
                keep |= r.filled
            valid &= keep
        disp = np.where(valid, r.disparity, np.float32(INVALID)).astype(np.float32)
        return DisparityResult(
            disp,
            valid,
            conf,
            max_disparity,
            SUBPIXEL_STEP if rc.subpixel else 1.0,
            filled=r.filled,
            trust_inputs=cues if self.record_trust_inputs else None,
        )


def _crop(f: torch.Tensor, p: int) -> torch.Tensor:
    """The features of the image itself, without the ``p`` mirrored px around it (a view: the
    caller's channels_last copy, which it makes anyway, is the only one)."""
    return f[..., p:-p, p:-p] if p else f


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)

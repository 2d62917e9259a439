"""OpenCV semi-global block matching (SGBM): the baseline every evaluation compares with, and the
second opinion of the calibrated confidence (trust.py), which is why it lives in the bottom
layer.

Presets: what ROS users get out of the box (``stereo_image_proc_defaults``), OpenCV's documented
recommendations (``opencv_recommended``) and the strongest setting on the train split (``tuned``),
so the network is compared against both the common and a strong classical baseline.
Output convention as in ``metrics``: float32 px, NaN = no prediction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

DISP_SCALE = 16  # OpenCV returns fixed-point disparities, 16 x the value in pixels

MODES = {
    "sgbm": cv2.STEREO_SGBM_MODE_SGBM,  # 5 directions, single pass
    "hh": cv2.STEREO_SGBM_MODE_HH,  # full 8-direction dynamic programming (Hirschmueller)
    "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,  # faster, multithreaded approximation
    "hh4": cv2.STEREO_SGBM_MODE_HH4,
}


@dataclass(frozen=True)
class SGBMConfig:
    """Parameters of ``cv2.StereoSGBM`` (names follow OpenCV)."""

    min_disparity: int = 0
    num_disparities: int = 64  # search range width; a multiple of 16
    block_size: int = 5  # matched block size (odd)
    p1: int = 200  # penalty for a +-1 disparity change between neighbours
    p2: int = 800  # penalty for larger changes (OpenCV needs p2 > p1)
    disp12_max_diff: int = 1  # left-right check tolerance in px (< 0 disables it)
    pre_filter_cap: int = 63  # clip of the x-derivative prefilter
    uniqueness_ratio: int = 10  # % margin the best cost must win by
    speckle_window_size: int = 100  # connected regions smaller than this are removed (0 = off)
    speckle_range: int = 2  # max disparity variation inside a region, px
    mode: str = "hh"

    def __post_init__(self) -> None:
        if self.num_disparities <= 0 or self.num_disparities % 16:
            raise ValueError(
                f"num_disparities must be a positive multiple of 16, got {self.num_disparities}"
            )
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise ValueError(f"block_size must be odd and >= 1, got {self.block_size}")
        if not 0 <= self.p1 < self.p2:
            raise ValueError(f"need 0 <= p1 < p2, got p1={self.p1}, p2={self.p2}")
        if not 1 <= self.pre_filter_cap <= 63:
            raise ValueError(f"pre_filter_cap must be in [1, 63], got {self.pre_filter_cap}")
        if self.uniqueness_ratio < 0 or self.speckle_window_size < 0 or self.speckle_range < 0:
            raise ValueError(
                "uniqueness_ratio, speckle_window_size and speckle_range must be >= 0"
            )
        if self.mode not in MODES:
            raise ValueError(f"unknown SGBM mode {self.mode!r}; expected one of {sorted(MODES)}")

    @property
    def max_disparity(self) -> int:
        """Largest disparity the search covers."""
        return self.min_disparity + self.num_disparities - 1


def stereo_image_proc_defaults() -> SGBMConfig:
    """What ``stereo_image_proc``'s DisparityNode (ROS 2, ros-perception/image_pipeline,
    src/stereo_image_proc/disparity_node.cpp and include/stereo_image_proc/stereo_processor.hpp)
    runs with stereo_algorithm = 1 (SGBM) and every other parameter at its declared default:
    prefilter_cap 31, correlation_window_size 15 (-> blockSize), min_disparity 0,
    disparity_range 64 (-> numDisparities), uniqueness_ratio 15, speckle_size 100,
    speckle_range 4, disp12_max_diff 0, P1 200, P2 400 (absolute, not scaled by the block size),
    full_dp false (-> MODE_SGBM).  prefilter_size 9 and texture_threshold 10 are StereoBM-only
    settings there and do not reach SGBM, so they have no field here."""
    return SGBMConfig(
        min_disparity=0,
        num_disparities=64,
        block_size=15,
        p1=200,
        p2=400,
        disp12_max_diff=0,
        pre_filter_cap=31,
        uniqueness_ratio=15,
        speckle_window_size=100,
        speckle_range=4,
        mode="sgbm",
    )


def opencv_recommended(num_disparities: int = 64) -> SGBMConfig:
    """SGBM set up by OpenCV's documented recommendations (not fitted to any data): 5x5 blocks,
    P1 = 8 cn bs^2 and P2 = 32 cn bs^2 (cn = 1: matching is on gray images), uniqueness 10 %,
    speckle filter 100 px / 2 px, a 1 px left-right check, the full prefilter range and full
    8-direction dynamic programming (MODE_HH).  ``tuned`` starts from it."""
    bs, cn = 5, 1
    return SGBMConfig(
        min_disparity=0,
        num_disparities=num_disparities,
        block_size=bs,
        p1=8 * cn * bs * bs,
        p2=32 * cn * bs * bs,
        disp12_max_diff=1,
        pre_filter_cap=63,
        uniqueness_ratio=10,
        speckle_window_size=100,
        speckle_range=2,
        mode="hh",
    )


def recommended_3way(num_disparities: int = 64) -> SGBMConfig:
    """``opencv_recommended`` in MODE_SGBM_3WAY (three directions, the mode OpenCV made for
    speed): on both splits the densest of these settings, the one robot stacks run at frame rate
    (docs/accuracy.md, "Published pixels")."""
    return replace(opencv_recommended(num_disparities), mode="3way")


def tuned(num_disparities: int = 64) -> SGBMConfig:
    """The strongest SGBM on the train split, the baseline the node is compared against: chosen by
    ``experiments/tune_sgbm.py`` (coordinate descent from ``opencv_recommended`` over mode, block
    size, the penalties, uniqueness, speckle filter, left-right tolerance and prefilter cap;
    > 3 px All after KITTI's interpolation 15.83 % against 16.63 % on train): 3x3 blocks,
    P1 = 16 bs^2, P2 = 64 bs^2, uniqueness 15 %, speckle 100 px / 2 px, an exact left-right
    check, the 4-direction full dynamic programming (MODE_HH4)."""
    bs = 3
    return SGBMConfig(
        min_disparity=0,
        num_disparities=num_disparities,
        block_size=bs,
        p1=16 * bs * bs,
        p2=64 * bs * bs,
        disp12_max_diff=0,
        pre_filter_cap=63,
        uniqueness_ratio=15,
        speckle_window_size=100,
        speckle_range=2,
        mode="hh4",
    )


def num_disparities_for(max_disparity: int, min_disparity: int = 0) -> int:
    """Smallest multiple of 16 whose search range [min_disparity, min_disparity + n - 1] includes
    ``max_disparity`` (OpenCV requires multiples of 16), e.g. 20 -> 32, 15 -> 16, 16 -> 32."""
    if max_disparity < min_disparity:
        raise ValueError(f"max_disparity {max_disparity} < min_disparity {min_disparity}")
    return max(16, 16 * math.ceil((max_disparity - min_disparity + 1) / 16))


def _gray_u8(img: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(img)
    if a.dtype != np.uint8:
        raise ValueError(f"{name} image must be uint8, got {a.dtype}")
    if a.ndim == 2:
        return np.ascontiguousarray(a)
    if a.ndim == 3 and a.shape[2] == 1:
        return np.ascontiguousarray(a[..., 0])
    if a.ndim == 3 and a.shape[2] == 3:
        return cv2.cvtColor(a, cv2.COLOR_RGB2GRAY)
    if a.ndim == 3 and a.shape[2] == 4:
        return cv2.cvtColor(a, cv2.COLOR_RGBA2GRAY)
    raise ValueError(f"{name} image must be HxW or HxWx{{1,3,4}}, got shape {a.shape}")


def create_matcher(cfg: SGBMConfig) -> cv2.StereoSGBM:
    return cv2.StereoSGBM_create(
        minDisparity=cfg.min_disparity,
        numDisparities=cfg.num_disparities,
        blockSize=cfg.block_size,
        P1=cfg.p1,
        P2=cfg.p2,
        disp12MaxDiff=cfg.disp12_max_diff,
        preFilterCap=cfg.pre_filter_cap,
        uniquenessRatio=cfg.uniqueness_ratio,
        speckleWindowSize=cfg.speckle_window_size,
        speckleRange=cfg.speckle_range,
        mode=MODES[cfg.mode],
    )


def run_sgbm(
    left: np.ndarray, right: np.ndarray, cfg: SGBMConfig, max_disparity: int | None = None
) -> np.ndarray:
    """Disparity of the left view, HxW float32 px, NaN where SGBM gives none.

    ``max_disparity``: the frame's search range; numDisparities becomes the smallest multiple of 16
    covering it (every method then searches the same range).  None keeps ``cfg.num_disparities``.
    Images: gray or RGB(A) uint8, converted to gray (both presets assume cn = 1)."""
    gl, gr = _gray_u8(left, "left"), _gray_u8(right, "right")
    if gl.shape != gr.shape:
        raise ValueError(f"left and right images differ in size: {gl.shape} vs {gr.shape}")
    if max_disparity is not None:
        cfg = replace(
            cfg, num_disparities=num_disparities_for(int(max_disparity), cfg.min_disparity)
        )
    if gl.shape[1] <= cfg.min_disparity + cfg.num_disparities:
        # every column lies in the band SGBM cannot search (it would mark them all invalid),
        # and OpenCV 5.1 fails an assertion at that width and crashes the process below it
        return np.full(gl.shape, np.nan, np.float32)
    raw = create_matcher(cfg).compute(gl, gr)
    disp = raw.astype(np.float32) / DISP_SCALE
    # OpenCV marks invalid pixels (failed uniqueness / LR check, speckles, the left border that
    # cannot be searched) with (minDisparity - 1) * 16
    disp[raw < cfg.min_disparity * DISP_SCALE] = np.nan
    return disp

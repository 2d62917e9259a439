"""Calibration health: the vertical misalignment of a rectified pair, from sparse matches.

In a correctly rectified pair a scene point lies on the same row in both images, so the row
offsets ``dy = y_right - y_left`` of matched points are 0 up to noise; a rig whose calibration has
drifted (a camera knocked, a re-mounted lens) shows a systematic ``dy``.  Matches: ORB corners of
the left image matched to the right one (Hamming, cross-checked, within the disparity range and
``max_dy`` rows), each refined to sub-pixel by pyramidal Lucas-Kanade started at the match.
Summary: median ``|dy|`` (the size of the misalignment), the signed median and the interquartile
range of ``dy`` (its spread: a rotation about the optical axis or a focal-length error gives a
``dy`` that varies over the image).  Pure: numpy and OpenCV, no ROS.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

OK, WARN = 0, 1
OK_BELOW_PX = 0.5  # median |dy| below: rectification fine
RECALIBRATE_ABOVE_PX = 1.0  # above: the stereo output suffers, recalibrate now


@dataclass(frozen=True)
class HealthConfig:
    features: int = 300  # ORB corners per image
    fast_threshold: int = 20  # FAST corner threshold (grey levels)
    max_dy: float = 8.0  # matches further apart in rows are treated as mismatches (px)
    min_matches: int = 20  # fewer: no estimate (textureless or dark scene)
    refine_window: int = 11  # Lucas-Kanade window (px)
    max_refine_px: float = 1.5  # refinement that moves a match further is a failed refinement


@dataclass(frozen=True)
class Misalignment:
    median_abs_dy: float  # px
    median_dy: float  # px, > 0: the right image's content sits lower
    spread: float  # interquartile range of dy, px
    matches: int


def _gray8(img: np.ndarray) -> np.ndarray:
    if img.ndim == 3:
        img = cv2.cvtColor(np.ascontiguousarray(img[..., :3]), cv2.COLOR_RGB2GRAY)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    return np.ascontiguousarray(img, dtype=np.uint8)


def match_dy(
    left: np.ndarray, right: np.ndarray, max_disparity: int, cfg: HealthConfig = HealthConfig()
) -> np.ndarray:
    """Row offsets y_r - y_l (px, float) of the sparse matches between a rectified pair (HxW or
    HxWx3 RGB, 8 or 16 bit); empty when nothing matches."""
    gl, gr = _gray8(left), _gray8(right)
    # one pyramid level: a rectified pair has no scale change between its images
    orb = cv2.ORB_create(nfeatures=cfg.features, nlevels=1, fastThreshold=cfg.fast_threshold)
    kl, dl = orb.detectAndCompute(gl, None)
    kr, dr = orb.detectAndCompute(gr, None)
    if dl is None or dr is None or len(kl) == 0 or len(kr) == 0:
        return np.empty(0, np.float32)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(dl, dr)
    if not matches:
        return np.empty(0, np.float32)
    pl = np.float32([kl[m.queryIdx].pt for m in matches])
    pr = np.float32([kr[m.trainIdx].pt for m in matches])
    dx, dy = pl[:, 0] - pr[:, 0], pr[:, 1] - pl[:, 1]
    keep = (dx >= -2.0) & (dx <= max_disparity + 2.0) & (np.abs(dy) <= cfg.max_dy)
    pl, pr = pl[keep], pr[keep]
    if len(pl) == 0:
        return np.empty(0, np.float32)
    # ORB positions are pyramid-quantised; LK from the match gives sub-pixel positions
    win = (cfg.refine_window, cfg.refine_window)
    ref, status, _ = cv2.calcOpticalFlowPyrLK(
        gl,
        gr,
        pl.reshape(-1, 1, 2),
        pr.reshape(-1, 1, 2).copy(),
        winSize=win,
        maxLevel=0,  # the match is within a pixel: no pyramid needed
        flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01),
    )
    ref = ref.reshape(-1, 2)
    ok = (status.ravel() == 1) & (np.abs(ref - pr).max(axis=1) <= cfg.max_refine_px)
    return (ref[ok, 1] - pl[ok, 1]).astype(np.float32)


def summarise(dy: np.ndarray, cfg: HealthConfig = HealthConfig()) -> Misalignment | None:
    """The misalignment of these row offsets; None with fewer than ``cfg.min_matches``."""
    dy = np.asarray(dy, dtype=np.float64)
    if dy.size < cfg.min_matches:
        return None
    q1, q3 = np.percentile(dy, [25, 75])
    return Misalignment(
        float(np.median(np.abs(dy))), float(np.median(dy)), float(q3 - q1), int(dy.size)
    )


def assess(m: Misalignment | None, matches_seen: int = 0) -> tuple[int, str]:
    """(level, message): OK below 0.5 px median |dy|, WARN from 0.5 px, saying to recalibrate
    above 1 px; no estimate (too few matches) is OK, said so."""
    if m is None:
        return OK, (
            f"no estimate yet: too few matches ({matches_seen}) between the rectified images"
            if matches_seen
            else "no estimate yet"
        )
    text = (
        f"vertical misalignment {m.median_abs_dy:.2f} px (median |dy|, spread {m.spread:.2f} px, "
        f"{m.matches} matches)"
    )
    if m.median_abs_dy < OK_BELOW_PX:
        return OK, text
    if m.median_abs_dy <= RECALIBRATE_ABOVE_PX:
        return WARN, f"{text}: drifting, recalibrate the stereo rig soon"
    return WARN, f"{text}: recalibrate the stereo rig (rows of the two images do not match)"


def estimate(
    left: np.ndarray, right: np.ndarray, max_disparity: int, cfg: HealthConfig = HealthConfig()
) -> tuple[Misalignment | None, int]:
    """(misalignment or None, number of matches) of one rectified pair."""
    dy = match_dy(left, right, max_disparity, cfg)
    return summarise(dy, cfg), int(dy.size)

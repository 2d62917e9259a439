"""Rectification from CameraInfo, as image_proc's rectify node does it: OpenCV's undistort-rectify
maps from ``K``, ``D``, ``R`` and ``P`` (image_geometry's PinholeCameraModel), bilinear remap,
cached per calibration.

Distortion models: ``plumb_bob`` and ``rational_polynomial`` (OpenCV's k1 k2 p1 p2 k3 [k4 k5 k6]),
``equidistant`` (OpenCV's fisheye model, k1..k4).  The rectified image refers to the camera ``P``.
``reference_map`` computes the same maps pixel by pixel in numpy from the models' formulas, and
``distort_image`` goes the other way (what the unrectified camera saw), for tests and synthetic
recordings.  No rclpy.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np
from sensor_msgs.msg import CameraInfo, Image

from .image_msgs import ImageConversionError, image_to_numpy, numpy_to_image

NO_INFO = "no camera_info to rectify"
BAD_INFO = "camera_info unusable for rectification"
SIZE_MISMATCH = "camera_info size mismatch"
REASONS = (NO_INFO, BAD_INFO, SIZE_MISMATCH)
MODELS = ("plumb_bob", "rational_polynomial", "equidistant")
# coefficients OpenCV reads per model (fewer are padded with zeros, as image_geometry does)
_N_COEFFS = {"plumb_bob": 5, "rational_polynomial": 8, "equidistant": 4}


@dataclass(frozen=True)
class CameraModel:
    """A CameraInfo's calibration, hashable: the rectification cache's key."""

    width: int
    height: int
    model: str
    d: tuple[float, ...]
    k: tuple[float, ...]  # 9, row-major
    r: tuple[float, ...]  # 9
    p: tuple[float, ...]  # 12

    @staticmethod
    def from_info(info: CameraInfo) -> "CameraModel":
        """The model of ``info``; ImageConversionError (reason BAD_INFO) naming what cannot be
        used: an unknown distortion model, non-finite or zero matrices, binning or a ROI."""

        def bad(why: str) -> ImageConversionError:
            return ImageConversionError(f"camera_info cannot be used to rectify: {why}", BAD_INFO)

        model = info.distortion_model or "plumb_bob"
        if model not in MODELS:
            raise bad(f"distortion model {model!r} (supported: {', '.join(MODELS)})")
        d = [float(v) for v in info.d]
        n = _N_COEFFS[model]
        if len(d) > n and any(d[n:]):
            raise bad(f"{len(d)} coefficients for {model}, which has {n}")
        d = (d + [0.0] * n)[:n]
        k, r, p = ([float(v) for v in m] for m in (info.k, info.r, info.p))
        if (len(k), len(r), len(p)) != (9, 9, 12):
            raise bad("K, R and P must have 9, 9 and 12 entries")
        if not all(math.isfinite(v) for v in d + k + r + p):
            raise bad("non-finite values in D, K, R or P")
        if k[0] == 0.0 or k[4] == 0.0 or p[0] == 0.0 or p[5] == 0.0:
            raise bad("K and P need fx, fy != 0 (an uncalibrated camera publishes zeros)")
        if abs(np.linalg.det(np.array(r).reshape(3, 3))) < 1e-6:
            raise bad("R is singular (an uncalibrated camera publishes zeros)")
        if info.width <= 0 or info.height <= 0:
            raise bad(f"size {info.width}x{info.height}")
        if info.binning_x > 1 or info.binning_y > 1:
            raise bad("binning is not supported")
        roi = info.roi
        if roi.width or roi.height or roi.x_offset or roi.y_offset:
            full = (roi.x_offset, roi.y_offset, roi.width, roi.height) == (
                0,
                0,
                info.width,
                info.height,
            )
            if not full:
                raise bad("a region of interest is not supported")
        return CameraModel(
            int(info.width), int(info.height), model, tuple(d), tuple(k), tuple(r), tuple(p)
        )

    def matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(K 3x3, D, R 3x3, P's left 3x3) as float64 arrays."""
        k = np.array(self.k).reshape(3, 3)
        r = np.array(self.r).reshape(3, 3)
        p = np.array(self.p).reshape(3, 4)[:, :3]
        return k, np.array(self.d), r, p


@dataclass(frozen=True)
class RectifyMaps:
    map1: np.ndarray  # cv2.remap's fixed-point maps (CV_16SC2 + CV_16UC1), as image_proc
    map2: np.ndarray


def build_maps(m: CameraModel, float_maps: bool = False) -> RectifyMaps:
    """OpenCV's undistort-rectify maps for ``m`` (rectified pixel -> raw pixel);
    ``float_maps``: two CV_32FC1 maps (x, y) instead of the fixed-point pair."""
    k, d, r, p = m.matrices()
    kind = cv2.CV_32FC1 if float_maps else cv2.CV_16SC2
    size = (m.width, m.height)
    if m.model == "equidistant":
        a, b = cv2.fisheye.initUndistortRectifyMap(k, d.reshape(4, 1), r, p, size, kind)
    else:
        a, b = cv2.initUndistortRectifyMap(k, d, r, p, size, kind)
    return RectifyMaps(a, b)


def reference_map(m: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """The raw pixel (x, y) each rectified pixel samples, from the models' formulas in numpy (the
    slow, readable counterpart of ``build_maps``): back-project through P, rotate by R^T, distort,
    project through K."""
    k, d, r, p = m.matrices()
    v, u = np.mgrid[0 : m.height, 0 : m.width].astype(np.float64)
    rays = np.linalg.inv(p) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    cam = r.T @ rays
    x, y = cam[0] / cam[2], cam[1] / cam[2]
    r2 = x * x + y * y
    if m.model == "equidistant":
        k1, k2, k3, k4 = d
        rad = np.sqrt(r2)
        th = np.arctan(rad)
        th_d = th * (1 + k1 * th**2 + k2 * th**4 + k3 * th**6 + k4 * th**8)
        scale = np.where(rad > 1e-12, th_d / np.maximum(rad, 1e-12), 1.0)
        xd, yd = x * scale, y * scale
    else:
        k1, k2, p1, p2, k3, k4, k5, k6 = (list(d) + [0.0] * 3)[:8]
        radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    mx = k[0, 0] * xd + k[0, 1] * yd + k[0, 2]
    my = k[1, 1] * yd + k[1, 2]
    shape = (m.height, m.width)
    return mx.reshape(shape).astype(np.float32), my.reshape(shape).astype(np.float32)


def rectify_array(img: np.ndarray, maps: RectifyMaps) -> np.ndarray:
    """Bilinear remap (image_proc's default interpolation); outside the raw image: 0."""
    return cv2.remap(
        np.ascontiguousarray(img),
        maps.map1,
        maps.map2,
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )


def distort_image(rectified: np.ndarray, m: CameraModel) -> np.ndarray:
    """The unrectified image camera ``m`` records of a scene whose rectified view is
    ``rectified``: each raw pixel samples the rectified image where rectification sends it (the
    inverse of the rectification maps; OpenCV's iterative undistortPoints)."""
    k, d, r, p = m.matrices()
    v, u = np.mgrid[0 : m.height, 0 : m.width].astype(np.float32)
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    if m.model == "equidistant":
        out = cv2.fisheye.undistortPoints(pts, k, d.reshape(4, 1), R=r, P=p)
    else:
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-6)
        out = cv2.undistortPoints(pts, k, d, R=r, P=p, criteria=crit)
    mx = out[:, 0, 0].reshape(m.height, m.width).astype(np.float32)
    my = out[:, 0, 1].reshape(m.height, m.width).astype(np.float32)
    return cv2.remap(
        np.ascontiguousarray(rectified),
        mx,
        my,
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )


class RectifyCache:
    """Maps per calibration (both cameras of a rig: keep >= 2), least recently used dropped;
    ``builds`` counts the maps built (a changed CameraInfo builds new ones)."""

    def __init__(self, size: int = 4) -> None:
        self.size = size
        self._maps: OrderedDict[CameraModel, RectifyMaps] = OrderedDict()
        self.builds = 0

    def maps(self, m: CameraModel) -> RectifyMaps:
        if m in self._maps:
            self._maps.move_to_end(m)
            return self._maps[m]
        maps = build_maps(m)
        self.builds += 1
        self._maps[m] = maps
        while len(self._maps) > self.size:
            self._maps.popitem(last=False)
        return maps


# image encodings -> the encoding of the rectified image (image_to_numpy's layout)
_RECTIFIED_ENCODING = {1: "mono8", 3: "rgb8"}


def rectify_image(msg: Image, info: CameraInfo, cache: RectifyCache) -> Image:
    """``msg`` rectified with ``info`` (same header; colour comes out ``rgb8``, alpha dropped;
    ``mono16`` stays 16-bit); ImageConversionError when ``info`` does not fit the image."""
    m = CameraModel.from_info(info)
    if (m.width, m.height) != (msg.width, msg.height):
        raise ImageConversionError(
            f"camera_info is {m.width}x{m.height}, its image {msg.width}x{msg.height}",
            SIZE_MISMATCH,
        )
    img = image_to_numpy(msg)
    out = rectify_array(img, cache.maps(m))
    enc = "mono16" if out.dtype == np.uint16 else _RECTIFIED_ENCODING[1 if out.ndim == 2 else 3]
    return numpy_to_image(out, enc, msg.header)

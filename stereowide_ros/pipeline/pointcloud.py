"""Disparity -> depth and 3D points, stereo_image_proc's conventions, in numpy (no sensor_msgs_py,
no image_geometry here).

Conventions (stereo_msgs/DisparityImage, what node.compute_disparity_msg publishes):

* a published disparity is pre-adjusted for the principal points: ``d = x_l - x_r - (cx_l -
  cx_r)``,
  so that depth is ``Z = f * T / d`` with the message's ``f`` (right P[0]) and ``T`` (baseline,
  ``-P_r[3] / P_r[0]``);
* invalid pixels hold ``min_disparity - 1`` (any value below ``min_disparity``).

image_geometry's reprojection matrix Q (built from the two rectified P matrices, its ``Q(3,3) = fy
(cx_l - cx_r)`` term included) maps *raw* disparities ``x_l - x_r`` to points; applied to
pre-adjusted ones it would subtract ``cx_l - cx_r`` twice (its own comment: "zero when disparities
are pre-adjusted").  ``points_from_disparity`` therefore applies Q to ``d + (cx_l - cx_r)``: with
equal principal points this is stereo_image_proc's point_cloud_node exactly, and with unequal ones
it gives ``Z = f T / d`` as the message defines, not the doubled shift.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np


@dataclass(frozen=True)
class StereoGeometry:
    """A rectified pair from its projection matrices P (row-major 3x4, CameraInfo.p)."""

    fx: float  # left P[0]
    fy: float  # left P[5]
    cx: float  # left P[2]
    cy: float  # left P[6]
    cx_right: float  # right P[2]
    f: float  # right P[0]: DisparityImage.f
    baseline: float  # -P_r[3] / P_r[0] (m): DisparityImage.t

    @property
    def dcx(self) -> float:
        """cx_l - cx_r: what the published disparities are shifted by."""
        return self.cx - self.cx_right

    @staticmethod
    def from_projections(
        p_left: Sequence[float], p_right: Sequence[float]
    ) -> "StereoGeometry | None":
        """None when the pair cannot give depth: missing/non-finite values, zero focal lengths or a
        zero baseline (a monocular or uncalibrated camera_info)."""
        pl, pr = [float(v) for v in p_left], [float(v) for v in p_right]
        if len(pl) != 12 or len(pr) != 12 or not all(math.isfinite(v) for v in pl + pr):
            return None
        if pl[0] == 0.0 or pl[5] == 0.0 or pr[0] == 0.0:
            return None
        t = -pr[3] / pr[0]
        if t == 0.0:
            return None
        return StereoGeometry(pl[0], pl[5], pl[2], pl[6], pr[2], pr[0], t)

    def q_matrix(self) -> np.ndarray:
        """image_geometry's StereoCameraModel Q (full form, fx != fy allowed): ``[X Y Z W]^T =
        Q [u v d_raw 1]^T`` with the raw disparity ``d_raw = x_l - x_r``."""
        tx = -self.baseline  # image_geometry undoes baseline()'s negation
        q = np.zeros((4, 4))
        q[0, 0] = self.fy * tx
        q[0, 3] = -self.fy * self.cx * tx
        q[1, 1] = self.fx * tx
        q[1, 3] = -self.fx * self.cy * tx
        q[2, 3] = self.fx * self.fy * tx
        q[3, 2] = -self.fy
        q[3, 3] = self.fy * self.dcx
        return q


def disparity_values(image, min_disparity: float) -> tuple[np.ndarray, np.ndarray]:
    """A DisparityImage's 32FC1 ``image`` -> (HxW float32 published disparities, valid mask):
    valid = finite and not below ``min_disparity`` (half a pixel of slack: the image is float32,
    min_disparity float64; invalid pixels are a whole pixel below)."""
    if image.encoding != "32FC1":
        raise ValueError(f"DisparityImage.image must be 32FC1, got {image.encoding!r}")
    dt = ">f4" if image.is_bigendian else "<f4"
    vals = (
        np.frombuffer(bytes(image.data), dtype=np.uint8)
        .view(dt)
        .reshape(image.height, image.step // 4)[:, : image.width]
        .astype(np.float32)
    )
    valid = np.isfinite(vals) & (vals >= float(min_disparity) - 0.5)
    return vals, valid


def depth_from_disparity(d: np.ndarray, valid: np.ndarray, f: float, t: float) -> np.ndarray:
    """REP 118 depth (HxW float32 metres): ``Z = f * t / d`` where valid and ``d > 0``, NaN
    elsewhere (unknown; d <= 0 would put the point at infinity or behind the camera)."""
    d = np.asarray(d, dtype=np.float64)
    ok = np.asarray(valid, dtype=bool) & np.isfinite(d) & (d > 0)
    z = np.full(d.shape, np.nan, dtype=np.float32)
    z[ok] = (f * t / d[ok]).astype(np.float32)
    return z


# 16UC1 depth (REP 118): millimetres, 0 = unknown; the largest depth it can hold
MAX_DEPTH_MM = 65535


def depth_millimetres(z: np.ndarray) -> np.ndarray:
    """REP 118 16UC1 depth from 32FC1 metres: ``round(1000 z)`` as uint16, 0 where ``z`` is
    unknown (NaN) or deeper than 65.535 m. Saturated pixels become 0 rather than 65535 or a
    wrapped value: a consumer must read them as "no measurement", never as a near obstacle or
    a wall at the sensor's limit."""
    mm = np.rint(np.asarray(z, dtype=np.float64) * 1000.0)
    ok = np.isfinite(mm) & (mm >= 0) & (mm <= MAX_DEPTH_MM)
    return np.where(ok, mm, 0).astype("<u2")


def strided_shape(h: int, w: int, stride: int) -> tuple[int, int]:
    """The organised size of every ``stride``-th row and column: ceil(h / s) x ceil(w / s) (rows
    and columns 0, s, 2s, ... are kept, so the last partial step counts)."""
    return -(-h // stride), -(-w // stride)


def points_from_disparity(
    d: np.ndarray,
    valid: np.ndarray,
    geom: StereoGeometry,
    max_range: float = 0.0,
    stride: int = 1,
) -> np.ndarray:
    """HxWx3 float32 (x, y, z) in the left rectified optical frame (metres), NaN where the
    disparity is invalid, ``d <= 0``, or the depth exceeds ``max_range`` (> 0; 0 = no limit).
    Q applied to the raw disparity ``d + (cx_l - cx_r)``: see the module docstring.
    ``stride`` > 1: only every stride-th row and column, starting at 0 (strided_shape), each
    point where it is in the full image."""
    s = int(stride)
    d = np.asarray(d, dtype=np.float64)[::s, ::s]
    valid = np.asarray(valid, dtype=bool)[::s, ::s]
    h, w = d.shape
    q = geom.q_matrix()
    u = (np.arange(w, dtype=np.float64) * s)[None, :]
    v = (np.arange(h, dtype=np.float64) * s)[:, None]
    raw = d + geom.dcx
    wh = q[3, 2] * raw + q[3, 3]  # = -fy * d
    ok = np.asarray(valid, dtype=bool) & np.isfinite(d) & (d > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(ok, 1.0 / np.where(ok, wh, 1.0), np.nan)
        x = (q[0, 0] * u + q[0, 3]) * inv
        y = (q[1, 1] * v + q[1, 3]) * inv
        z = q[2, 3] * inv
    if max_range > 0:
        far = ~(z <= max_range)  # NaN stays NaN
        x, y, z = (np.where(far, np.nan, a) for a in (x, y, z))
    return np.stack([x, y, z], axis=-1).astype(np.float32)


def pack_rgb(rgb: np.ndarray) -> np.ndarray:
    """HxWx3 uint8 RGB -> HxW float32 holding 0x00RRGGBB (PCL's / point_cloud_node's packing:
    little-endian bytes b, g, r, 0)."""
    c = np.asarray(rgb, dtype=np.uint8)
    packed = (
        (c[..., 0].astype(np.uint32) << 16)
        | (c[..., 1].astype(np.uint32) << 8)
        | c[..., 2].astype(np.uint32)
    )
    return packed.astype("<u4").view("<f4")


def unpack_rgb(packed: np.ndarray) -> np.ndarray:
    """Inverse of pack_rgb: HxW float32 -> HxWx3 uint8."""
    u = np.ascontiguousarray(packed, dtype="<f4").view("<u4")
    return np.stack([(u >> 16) & 0xFF, (u >> 8) & 0xFF, u & 0xFF], axis=-1).astype(np.uint8)


# PointCloud2 layout of stereo_image_proc's point_cloud_node (PointCloud2Modifier "xyz" then
# "rgb"): x, y, z float32 at 0, 4, 8 padded to 16 bytes; rgb float32 at 16, padded to 32.
XYZ_STEP, XYZRGB_STEP, RGB_OFFSET = 16, 32, 16
FLOAT32 = 7  # sensor_msgs/PointField.FLOAT32


def cloud_dtype(with_rgb: bool) -> np.dtype:
    names, offsets = ["x", "y", "z"], [0, 4, 8]
    if with_rgb:
        names.append("rgb")
        offsets.append(RGB_OFFSET)
    return np.dtype(
        {
            "names": names,
            "formats": ["<f4"] * len(names),
            "offsets": offsets,
            "itemsize": XYZRGB_STEP if with_rgb else XYZ_STEP,
        }
    )


def point_cloud2(xyz: np.ndarray, header, rgb: np.ndarray | None = None):
    """An organised sensor_msgs/PointCloud2 (height x width, is_dense false) from HxWx3 points and,
    optionally, HxWx3 uint8 RGB colours."""
    from sensor_msgs.msg import PointCloud2, PointField

    h, w = xyz.shape[:2]
    dt = cloud_dtype(rgb is not None)
    arr = np.zeros((h, w), dtype=dt)  # padding bytes zero
    arr["x"], arr["y"], arr["z"] = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    if rgb is not None:
        arr["rgb"] = pack_rgb(rgb)
    msg = PointCloud2()
    msg.header = header
    msg.height, msg.width = int(h), int(w)
    msg.fields = [
        PointField(name=n, offset=dt.fields[n][1], datatype=FLOAT32, count=1) for n in dt.names
    ]
    msg.is_bigendian = False
    msg.point_step = int(dt.itemsize)
    msg.row_step = int(dt.itemsize * w)
    msg.is_dense = False  # invalid points are NaN
    msg.data = arr.tobytes()
    return msg


def cloud_arrays(msg) -> dict[str, np.ndarray]:
    """A PointCloud2 of float32 fields -> {name: HxW float32} (tests and scripts)."""
    if msg.is_bigendian:
        raise ValueError("big-endian clouds are not supported")
    names = [f.name for f in msg.fields]
    for f in msg.fields:
        if f.datatype != FLOAT32 or f.count != 1:
            raise ValueError(f"field {f.name}: only float32 scalars are supported")
    dt = np.dtype(
        {
            "names": names,
            "formats": ["<f4"] * len(names),
            "offsets": [f.offset for f in msg.fields],
            "itemsize": msg.point_step,
        }
    )
    rows = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(msg.height, msg.row_step)[
        :, : msg.point_step * msg.width
    ]
    arr = np.ascontiguousarray(rows).view(dt).reshape(msg.height, msg.width)
    return {n: np.array(arr[n]) for n in names}

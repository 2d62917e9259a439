"""sensor_msgs/Image <-> numpy without cv_bridge (zero-copy where the layout allows), and the
other message helpers: stamps, headers, a rectified CameraInfo pair, DisparityImage decoding."""

from __future__ import annotations

import numpy as np
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header

# encoding -> (channels, numpy dtype, channel order for colour)
ENCODINGS: dict[str, tuple[int, np.dtype, str]] = {
    "mono8": (1, np.dtype(np.uint8), ""),
    "8UC1": (1, np.dtype(np.uint8), ""),
    "mono16": (1, np.dtype(np.uint16), ""),
    "16UC1": (1, np.dtype(np.uint16), ""),
    "rgb8": (3, np.dtype(np.uint8), "rgb"),
    "bgr8": (3, np.dtype(np.uint8), "bgr"),
    "8UC3": (3, np.dtype(np.uint8), "bgr"),  # OpenCV's convention for untyped 3-channel images
    "rgba8": (4, np.dtype(np.uint8), "rgb"),
    "bgra8": (4, np.dtype(np.uint8), "bgr"),
}
MAX_IMAGE_BYTES = 256 * 2**20  # refuse absurd sizes before allocating anything


class ImageConversionError(ValueError):
    """The message cannot be read as an image; the text says exactly why, ``reason`` in a few
    fixed words (the counters of /diagnostics)."""

    def __init__(self, text: str, reason: str = "unreadable image") -> None:
        super().__init__(text)
        self.reason = reason


def image_to_numpy(msg: Image) -> np.ndarray:
    """HxW (mono) or HxWx3 RGB (colour; alpha dropped, BGR reordered) view/copy of ``msg``."""
    enc = msg.encoding
    if enc not in ENCODINGS:
        raise ImageConversionError(
            f"unsupported encoding {enc!r} (supported: {', '.join(ENCODINGS)})",
            "unsupported encoding",
        )
    ch, dtype, order = ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h <= 0 or w <= 0:
        raise ImageConversionError(f"empty image: {w}x{h}", "empty image")
    row = w * ch * dtype.itemsize
    if step < row:
        raise ImageConversionError(
            f"step {step} is shorter than a row of {w} {enc} pixels ({row} bytes)",
            "step too short",
        )
    if h * step > MAX_IMAGE_BYTES:
        raise ImageConversionError(
            f"image of {h}x{step} bytes exceeds the {MAX_IMAGE_BYTES >> 20} MiB limit",
            "image too large",
        )
    n = len(msg.data)
    if n != h * step:
        kind = "truncated" if n < h * step else "oversized"
        raise ImageConversionError(
            f"{kind} data: {n} bytes for height {h} x step {step} = {h * step}", f"{kind} data"
        )
    if dtype.itemsize > 1 and step % dtype.itemsize:
        raise ImageConversionError(
            f"step {step} is not a multiple of the {dtype.itemsize}-byte pixel size",
            "misaligned step",
        )
    buf = np.frombuffer(msg.data, dtype=np.uint8).reshape(h, step)[:, :row]
    if dtype.itemsize > 1:
        dt = dtype.newbyteorder(">" if msg.is_bigendian else "<")
        img = np.ascontiguousarray(buf).view(dt).reshape(h, w).astype(dtype, copy=False)
    elif ch == 1:
        img = buf
    else:
        img = buf.reshape(h, w, ch)
        if ch == 4:
            img = img[..., :3]
        if order == "bgr":
            img = img[..., ::-1]
    return img


def numpy_to_image(arr: np.ndarray, encoding: str, header=None) -> Image:
    """Pack a contiguous array (HxW or HxWxC, in the encoding's channel order) into an Image."""
    a = np.ascontiguousarray(arr)
    msg = Image()
    if header is not None:
        msg.header = header
    msg.height, msg.width = int(a.shape[0]), int(a.shape[1])
    msg.encoding = encoding
    msg.is_bigendian = a.dtype.byteorder == ">" or (
        a.dtype.byteorder == "=" and np.little_endian is False
    )
    msg.step = int(a.strides[0])
    msg.data = a.tobytes()
    return msg


def float_image(arr: np.ndarray, header=None) -> Image:
    """32FC1 little-endian image (DisparityImage.image, confidence)."""
    return numpy_to_image(np.asarray(arr, dtype="<f4"), "32FC1", header)


def stamp_ns(header) -> int:
    """A Header's stamp in nanoseconds."""
    return int(header.stamp.sec) * 10**9 + int(header.stamp.nanosec)


def header_at(stamp: int, frame_id: str) -> Header:
    """A Header stamped ``stamp`` (ns)."""
    h = Header()
    h.stamp.sec, h.stamp.nanosec = divmod(int(stamp), 10**9)
    h.frame_id = frame_id
    return h


def decode_disparity(msg) -> np.ndarray:
    """DisparityImage (rclpy or rosbags message) -> HxW float32 matched-pixel offsets x_l - x_r,
    NaN where invalid.  The message stores d - (cx_l - cx_r) with min_disparity = -(cx_l - cx_r)
    and marks invalid pixels min_disparity - 1 (stereo_image_proc's convention)."""
    im = msg.image
    if im.encoding != "32FC1":
        raise ValueError(f"DisparityImage.image must be 32FC1, got {im.encoding!r}")
    dt = ">f4" if im.is_bigendian else "<f4"
    vals = (
        np.frombuffer(im.data, dtype=np.uint8)
        .view(dt)
        .reshape(im.height, im.step // 4)[:, : im.width]
    )
    lo = float(msg.min_disparity)
    # half a pixel of slack: the stored value is float32, min_disparity float64
    return np.where(np.isfinite(vals) & (vals >= lo - 0.5), vals - lo, np.nan).astype(np.float32)


def stereo_camera_infos(stamp_ns: int, width: int, height: int, fx: float, baseline_m: float):
    """Rectified pinhole pair: identical K, principal point at the centre, right P[3] = -fx * B."""
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    out = []
    for side, tx in (("left", 0.0), ("right", -fx * baseline_m)):
        m = CameraInfo()
        m.header = header_at(stamp_ns, f"stereo_{side}_optical")
        m.width, m.height = width, height
        m.distortion_model = "plumb_bob"
        m.d = [0.0] * 5
        m.k = [fx, 0.0, cx, 0.0, fx, cy, 0.0, 0.0, 1.0]
        m.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        m.p = [fx, 0.0, cx, tx, 0.0, fx, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
        out.append(m)
    return out

"""sensor_msgs/Image <-> numpy without cv_bridge (zero-copy where the layout allows)."""

from __future__ import annotations

import numpy as np
from sensor_msgs.msg import Image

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

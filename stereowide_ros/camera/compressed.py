"""sensor_msgs/CompressedImage -> sensor_msgs/Image: image_transport's compressed format strings
parsed, JPEG and PNG payloads decoded with OpenCV.  Pure functions (no rclpy), so the node's intake
and the bag tool decode the same way.

Format strings understood (what image_transport's compressed plugin writes, and the bare codec
names other recorders write):

* ``"<encoding>; jpeg compressed <target>"`` and ``"<encoding>; png compressed <target>"``, e.g.
  ``"bgr8; jpeg compressed bgr8"``, ``"rgb8; jpeg compressed bgr8"``, ``"mono8; png compressed
  mono8"``; the older ``"mono8; png compressed"`` without a target.  The payload holds the
  target layout (OpenCV's BGR order for colour); the decoded image gets the original
  ``<encoding>`` back where only the channel order differs (``rgb8`` / ``rgba8``), as
  image_transport's subscriber does.
* ``"jpeg"`` / ``"jpg"`` / ``"png"``: the payload decides (1 channel -> ``mono8`` / ``mono16``,
  3 -> ``bgr8``, 4 -> ``bgra8``).

Anything else (``compressedDepth``, other codecs) is an unknown format.  Every refusal is an
ImageConversionError whose ``reason`` is one of the three REASONS below.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from sensor_msgs.msg import CompressedImage, Image

from .image_msgs import MAX_IMAGE_BYTES, ImageConversionError, numpy_to_image

UNKNOWN_FORMAT = "unknown compressed format"
CORRUPT = "corrupt compressed image"
UNSUPPORTED = "unsupported compressed image"
REASONS = (UNKNOWN_FORMAT, CORRUPT, UNSUPPORTED)

CODECS = ("jpeg", "png")
_PLAIN = {"jpeg": "jpeg", "jpg": "jpeg", "png": "png"}
_MAGIC = {"jpeg": b"\xff\xd8\xff", "png": b"\x89PNG\r\n\x1a\n"}
_PNG_END = b"IEND\xaeB`\x82"  # the IEND chunk's type and CRC: the last 8 bytes of every PNG
# the original encodings whose data only differs from the payload's (BGR) layout by channel order
_SWAPPED = {"rgb8": (3, cv2.COLOR_BGR2RGB), "rgba8": (4, cv2.COLOR_BGRA2RGBA)}
# untyped encodings kept as such when the payload has their layout
_UNTYPED = {"8UC1": "mono8", "8UC3": "bgr8", "16UC1": "mono16"}


@dataclass(frozen=True)
class CompressedFormat:
    codec: str  # "jpeg" or "png"
    encoding: str | None  # the original Image encoding the format names; None for a bare codec


def parse_format(fmt: str) -> CompressedFormat:
    """The codec and original encoding of a CompressedImage ``format`` string;
    ImageConversionError (reason UNKNOWN_FORMAT) for anything but JPEG / PNG."""
    text = fmt.strip()
    if ";" not in text:
        codec = _PLAIN.get(text.lower())
        if codec is None:
            raise ImageConversionError(
                f"unknown CompressedImage format {fmt!r} (expected jpeg, png or image_transport's "
                "'<encoding>; jpeg|png compressed [<encoding>]')",
                UNKNOWN_FORMAT,
            )
        return CompressedFormat(codec, None)
    encoding, rest = (s.strip() for s in text.split(";", 1))
    words = rest.split()
    if len(words) not in (2, 3) or words[0] not in CODECS or words[1] != "compressed":
        raise ImageConversionError(
            f"unknown CompressedImage format {fmt!r} (only image_transport's jpeg and png "
            "compressed formats are decoded; compressedDepth is not)",
            UNKNOWN_FORMAT,
        )
    if not encoding:
        raise ImageConversionError(
            f"CompressedImage format {fmt!r} names no encoding", UNKNOWN_FORMAT
        )
    return CompressedFormat(words[0], encoding)


def _check_complete(codec: str, data: bytes) -> None:
    """The payload starts with the codec's signature and is not cut short (some libjpeg builds
    return a grey-filled image for a truncated file instead of failing)."""
    if not data.startswith(_MAGIC[codec]):
        raise ImageConversionError(
            f"payload of {len(data)} bytes is not a {codec.upper()} file (bad signature)", CORRUPT
        )
    end = data.rstrip(b"\x00")  # some drivers pad JPEGs with zeros
    if (codec == "jpeg" and not end.endswith(b"\xff\xd9")) or (
        codec == "png" and not end.endswith(_PNG_END)
    ):
        raise ImageConversionError(
            f"truncated {codec.upper()} payload ({len(data)} bytes, no end marker)", CORRUPT
        )


def decode_array(fmt: CompressedFormat, data: bytes) -> tuple[np.ndarray, str]:
    """(HxW or HxWxC array in the returned encoding's layout, encoding) of a payload."""
    _check_complete(fmt.codec, data)
    buf = np.frombuffer(data, dtype=np.uint8)
    try:
        img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:  # OpenCV refuses some malformed headers with an exception
        raise ImageConversionError(f"{fmt.codec.upper()} decoding failed: {exc}", CORRUPT) from exc
    if img is None or img.size == 0:
        raise ImageConversionError(
            f"{fmt.codec.upper()} payload of {len(data)} bytes could not be decoded", CORRUPT
        )
    if img.nbytes > MAX_IMAGE_BYTES:
        raise ImageConversionError(
            f"decoded image of {img.nbytes} bytes exceeds the {MAX_IMAGE_BYTES >> 20} MiB limit",
            UNSUPPORTED,
        )
    ch = 1 if img.ndim == 2 else img.shape[2]
    if img.dtype == np.uint8:
        natural = {1: "mono8", 3: "bgr8", 4: "bgra8"}.get(ch)
    elif img.dtype == np.uint16 and ch == 1:
        natural = "mono16"
    else:
        natural = None
    if natural is None:
        raise ImageConversionError(
            f"decoded {fmt.codec.upper()} has {ch} channel(s) of {img.dtype}; supported: 8-bit "
            "mono / BGR / BGRA and 16-bit mono",
            UNSUPPORTED,
        )
    swap = _SWAPPED.get(fmt.encoding or "")
    if swap is not None and swap[0] == ch:
        return cv2.cvtColor(img, swap[1]), fmt.encoding
    if _UNTYPED.get(fmt.encoding or "") == natural:
        return img, fmt.encoding
    return img, natural


def decode_compressed(msg: CompressedImage) -> Image:
    """The Image a CompressedImage carries (same header); ImageConversionError with one of
    REASONS when it cannot be decoded."""
    fmt = parse_format(msg.format)
    data = bytes(msg.data)
    if not data:
        raise ImageConversionError("empty CompressedImage payload", CORRUPT)
    if len(data) > MAX_IMAGE_BYTES:
        raise ImageConversionError(
            f"CompressedImage payload of {len(data)} bytes exceeds the "
            f"{MAX_IMAGE_BYTES >> 20} MiB limit",
            UNSUPPORTED,
        )
    arr, encoding = decode_array(fmt, data)
    return numpy_to_image(arr, encoding, msg.header)


def encode_compressed(
    img: np.ndarray, encoding: str, codec: str, fmt: str | None = None, quality: int = 95
) -> CompressedImage:
    """A CompressedImage of ``img`` (in ``encoding``'s layout) as image_transport's compressed
    publisher writes it (colour stored BGR), ``format`` = ``fmt`` or image_transport's own string.
    For tests and the synthetic bags."""
    if codec not in CODECS:
        raise ValueError(f"codec must be one of {CODECS}, got {codec!r}")
    colour = img.ndim == 3
    a = img
    if encoding in _SWAPPED:
        a = cv2.cvtColor(img, cv2.COLOR_RGB2BGR if img.shape[2] == 3 else cv2.COLOR_RGBA2BGRA)
    if codec == "jpeg":
        if colour and a.shape[2] == 4:
            a = cv2.cvtColor(a, cv2.COLOR_BGRA2BGR)
        ok, buf = cv2.imencode(".jpg", a, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    else:
        ok, buf = cv2.imencode(".png", a)
    if not ok:
        raise ValueError(f"OpenCV could not encode a {img.shape} {img.dtype} image as {codec}")
    target = ("bgr" if colour else "mono") + ("16" if img.dtype == np.uint16 else "8")
    msg = CompressedImage()
    msg.format = fmt if fmt is not None else f"{encoding}; {codec} compressed {target}"
    msg.data = buf.tobytes()
    return msg

"""Synthetic stereo bags with exact ground truth: the scenes of synthetic.py written as a rosbag2
recording (left/right Image + CameraInfo), for the tests and for trying the bag tools without a
recording.  On request the recording looks like a generic rig's: image_transport's compressed
topics, unrectified images with their distortion models, a drifted calibration."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from rclpy.serialization import serialize_message
from rosbags.rosbag2 import Writer
from sensor_msgs.msg import CameraInfo

from .io import (
    BAG_VERSION,
    COMPRESSED_TYPE,
    DEFAULT_START_NS,
    IMAGE_TYPE,
    INFO_TYPE,
    PLAYBACK_DEPTH,
    STORAGES,
    BagTopics,
    bag_qos,
    typestore,
)
from ..camera.compressed import encode_compressed
from ..camera.image_msgs import ENCODINGS, header_at, numpy_to_image, stereo_camera_infos
from ..camera.rectify import CameraModel, distort_image
from ..data.datasets import StereoSample
from ..data.synthetic import SyntheticConfig, make_pair


def encode_image(img: np.ndarray, encoding: str) -> np.ndarray:
    """A synthetic HxW gray or HxWx3 RGB uint8 image in the channel layout of ``encoding``."""
    gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    rgb = img if img.ndim == 3 else np.repeat(img[..., None], 3, axis=2)
    alpha = np.full(rgb.shape[:2] + (1,), 255, np.uint8)
    table = {
        "mono8": lambda: gray,
        "8UC1": lambda: gray,
        "mono16": lambda: gray.astype(np.uint16) * 257,
        "16UC1": lambda: gray.astype(np.uint16) * 257,
        "rgb8": lambda: rgb,
        "bgr8": lambda: rgb[..., ::-1],
        "8UC3": lambda: rgb[..., ::-1],
        "rgba8": lambda: np.concatenate([rgb, alpha], axis=2),
        "bgra8": lambda: np.concatenate([rgb[..., ::-1], alpha], axis=2),
    }
    if encoding not in table:
        raise ValueError(
            f"cannot synthesise encoding {encoding!r} (supported: {', '.join(table)})"
        )
    return np.ascontiguousarray(table[encoding]())


def generic_rig_infos(rectified: list) -> list:
    """Unrectified CameraInfos of a plausible rig whose rectification gives the ``rectified``
    pair (stereo_camera_infos): raw intrinsics a little off the rectified ones, barrel distortion
    (``plumb_bob`` left, ``rational_polynomial`` right) and rotations of about half a degree."""
    out = []
    for side, info in zip(("left", "right"), rectified):
        m = CameraInfo()
        m.header = info.header
        m.width, m.height = info.width, info.height
        fx, cx, cy = info.p[0], info.p[2], info.p[6]
        sign = 1.0 if side == "left" else -1.0
        m.k = [1.04 * fx, 0.0, cx + 1.5 * sign, 0.0, 1.03 * fx, cy - sign, 0.0, 0.0, 1.0]
        if side == "left":
            m.distortion_model, m.d = "plumb_bob", [-0.12, 0.03, 0.0005, -0.0004, 0.0]
        else:
            m.distortion_model = "rational_polynomial"
            m.d = [-0.1, 0.02, -0.0003, 0.0005, 0.001, 0.01, 0.0, 0.002]
        rot, _ = cv2.Rodrigues(np.array([0.006 * sign, -0.008, 0.005 * sign]))
        m.r = [float(v) for v in rot.ravel()]
        m.p = list(info.p)
        out.append(m)
    return out


def shift_down(img: np.ndarray, px: float) -> np.ndarray:
    """``img`` moved ``px`` rows down (sub-pixel: bilinear; the top rows reflected in): a right
    camera whose calibration drifted."""
    h, w = img.shape[:2]
    m = np.float32([[1, 0, 0], [0, 1, px]])
    return cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


@dataclass(frozen=True)
class SyntheticBag:
    path: Path
    stamps_ns: list[int]  # header stamps of frame i (left = right)
    bag_stamps_ns: list[int]  # bag (receive) timestamp of the left image of frame i
    samples: list[StereoSample]  # images and exact GT
    fx: float
    baseline_m: float

    @property
    def disparities(self) -> list[np.ndarray]:
        return [s.disparity for s in self.samples]


def write_synthetic_bag(
    path: str | Path,
    n_frames: int,
    storage: str = "sqlite3",
    height: int = 64,
    width: int = 96,
    max_disp: float = 16.0,
    encoding: str = "mono8",
    rate_hz: float = 10.0,
    start_ns: int = DEFAULT_START_NS,
    seed: int = 0,
    topics: BagTopics = BagTopics(),
    baseline_m: float = 0.12,
    receive_delay_ns: int = 2_000_000,
    n_objects: int = 3,
    compression: str | None = None,
    unrectified: bool = False,
    right_shift_px: float = 0.0,
) -> SyntheticBag:
    """A bag of ``n_frames`` synthetic rectified pairs (left/right Image + CameraInfo) from
    ``make_pair``; returns the stamps and the exact GT.  Bag timestamps lag the header stamps by
    ``receive_delay_ns``, as a recorder's receive times do, so the two can be told apart.

    ``compression`` (``jpeg`` / ``png``): CompressedImage on ``<image topic>/compressed``, as
    image_transport records; ``unrectified``: the images as generic_rig_infos' cameras see them,
    with those CameraInfos (the GT stays that of the rectified pair); ``right_shift_px``: the
    right image moved down that many rows before all that (a drifted calibration)."""
    if storage not in STORAGES:
        raise ValueError(f"storage must be one of {sorted(STORAGES)}, got {storage!r}")
    if n_frames < 1 or rate_hz <= 0:
        raise ValueError("need n_frames >= 1 and rate_hz > 0")
    encode_image(np.zeros((8, 8), np.uint8), encoding)  # fail before creating the bag
    if compression not in (None, "jpeg", "png"):
        raise ValueError(f"compression must be None, jpeg or png, got {compression!r}")
    colour = ENCODINGS[encoding][0] >= 3
    cfg = SyntheticConfig(
        height=height,
        width=width,
        max_disp=max_disp,
        min_disp=min(2.0, max_disp / 4),
        n_objects=n_objects,
        color=colour,
    )
    fx = 0.8 * width
    ts = typestore()
    qos = [bag_qos(reliable=True, depth=PLAYBACK_DEPTH)]
    samples, stamps, bag_stamps = [], [], []
    with Writer(Path(path), version=BAG_VERSION, storage_plugin=STORAGES[storage]) as w:
        suffix, image_type = ("/compressed", COMPRESSED_TYPE) if compression else ("", IMAGE_TYPE)
        conn = {
            name: w.add_connection(
                getattr(topics, name) + (suffix if "image" in name else ""),
                typ,
                typestore=ts,
                offered_qos_profiles=qos,
            )
            for name, typ in (
                ("left_info", INFO_TYPE),
                ("right_info", INFO_TYPE),
                ("left_image", image_type),
                ("right_image", image_type),
            )
        }
        for i in range(n_frames):
            s = make_pair(cfg, seed=seed * 100003 + i)
            st = int(start_ns + round(i * 1e9 / rate_hz))
            t_bag = st + receive_delay_ns
            li, ri = stereo_camera_infos(st, width, height, fx, baseline_m)
            left, right = (
                s.left,
                shift_down(s.right, right_shift_px) if right_shift_px else s.right,
            )
            if unrectified:
                li, ri = generic_rig_infos([li, ri])
                left = distort_image(left, CameraModel.from_info(li))
                right = distort_image(right, CameraModel.from_info(ri))
            lm, rm = (
                _image_message(img, encoding, compression, header_at(st, info.header.frame_id))
                for img, info in ((left, li), (right, ri))
            )
            for name, msg in (
                ("left_info", li),
                ("right_info", ri),
                ("left_image", lm),
                ("right_image", rm),
            ):
                w.write(conn[name], t_bag, serialize_message(msg))
            samples.append(s)
            stamps.append(st)
            bag_stamps.append(t_bag)
    return SyntheticBag(Path(path), stamps, bag_stamps, samples, fx, baseline_m)


def _image_message(img: np.ndarray, encoding: str, compression: str | None, header):
    data = encode_image(img, encoding)
    if compression is None:
        return numpy_to_image(data, encoding, header)
    msg = encode_compressed(data, encoding, compression)
    msg.header = header
    return msg

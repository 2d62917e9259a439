"""``stereowide-bag``: the node's computation on recorded rosbag2 bags, and a small bag player.

    stereowide-bag process recording/ disparity/ --max-disparity 128 --png-dir out/frames
    stereowide-bag play recording/ --clock --rate 0.5

``process`` pairs the left/right images of a bag (sqlite3 or mcap) with the node's rules, runs the
network on every pair through the node's own ``compute_disparity_msg`` (so a bag's output equals
what the running node would publish for the same frames) and writes a new bag of
stereo_msgs/msg/DisparityImage at the input stamps (with ``--depth`` / ``--points`` also the node's
depth images and point clouds, through its ``compute_3d_msgs``).  ``play`` replaces ``ros2 bag
play`` where no ros2 CLI is installed: every message on its topic, paced by bag time, optionally
with /clock.

``write_synthetic_bag`` writes a stereo bag with exact ground truth (tests; the demo publishes the
same kind of frames live).
"""

from __future__ import annotations

import argparse
import bisect
import importlib
import re
import shutil
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import cv2
import numpy as np
import rclpy
from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from rclpy.signals import SignalHandlerOptions
from rosbags.interfaces import (
    Connection,
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import Reader, ReaderError, StoragePlugin, Writer, WriterError
from rosbags.typesys import Stores, get_typestore
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header
from tqdm import tqdm

from .colorize import colorize_disparity, save_png
from .data.datasets import StereoSample
from .data.synthetic import SyntheticConfig, make_pair
from .image_msgs import ENCODINGS, ImageConversionError, numpy_to_image
from .memory import reuse_freed_memory
from .cli_args import add_precision_argument, add_sgm_arguments, nonneg_float
from .model.sgm import REFINES
from .node import (
    Calibration,
    NodeParams,
    StereoWideNode,
    apply_dds_profile,
    compute_3d_msgs,
    compute_disparity_msg,
    valid_camera_info,
)
from .sync import PairSynchronizer

IMAGE_TYPE = "sensor_msgs/msg/Image"
POINTS_TYPE = "sensor_msgs/msg/PointCloud2"
INFO_TYPE = "sensor_msgs/msg/CameraInfo"
DISPARITY_TYPE = "stereo_msgs/msg/DisparityImage"
STORAGES: dict[str, StoragePlugin] = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}
# Jazzy's rosbag2 writes metadata version 8 (9 is the Kilted layout, which older readers refuse).
BAG_VERSION = 8
# Far from any wall-clock time (2001-09-09), so a test can tell bag time from "now".
DEFAULT_START_NS = 1_000_000_000 * 10**9
# rosbag2's default publisher offer (Rosbag2QoS{} = rclcpp::QoS(10)): reliable, volatile, keep last
# 10.
PLAYBACK_DEPTH = 10


class BagError(RuntimeError):
    """A usage problem reported in one line with exit code 2 (missing topic, existing
    output...)."""


@dataclass(frozen=True)
class BagTopics:
    """Absolute topic names: the node's relative names resolved in the root namespace."""

    left_image: str = "/stereo/left/image_rect"
    right_image: str = "/stereo/right/image_rect"
    left_info: str = "/stereo/left/camera_info"
    right_info: str = "/stereo/right/camera_info"
    disparity: str = "/stereo/disparity"
    confidence: str = "/stereo/disparity/confidence"
    depth: str = "/stereo/depth"
    points: str = "/stereo/points2"


def _typestore():
    return get_typestore(Stores.ROS2_JAZZY)


def _qos(reliable: bool, depth: int) -> Qos:
    """A rosbags QoS record (what metadata.yaml's offered_qos_profiles stores); durations 0/0 mean
    the rmw default (unspecified), as rosbag2 writes for publishers that set none."""
    zero = QosTime(0, 0)
    return Qos(
        QosHistory.KEEP_LAST,
        depth,
        QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
        QosDurability.VOLATILE,
        zero,
        zero,
        QosLiveliness.AUTOMATIC,
        zero,
        False,
    )


def ros_message_type(msgtype: str):
    """'pkg/msg/Name' -> the rclpy message class (rosidl_runtime_py is not installed here)."""
    try:
        pkg, kind, name = msgtype.split("/")
        return getattr(importlib.import_module(f"{pkg}.{kind}"), name)
    except (ValueError, ImportError, AttributeError) as exc:
        raise BagError(
            f"message type {msgtype!r} is not available in this ROS installation"
        ) from exc


def _stamp_ns(header) -> int:
    return int(header.stamp.sec) * 10**9 + int(header.stamp.nanosec)


def _header(stamp_ns: int, frame_id: str):
    h = Header()
    h.stamp.sec, h.stamp.nanosec = divmod(int(stamp_ns), 10**9)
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


# ----------------------------------------------------------------------------------------
# synthetic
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


def stereo_camera_infos(stamp_ns: int, width: int, height: int, fx: float, baseline_m: float):
    """Rectified pinhole pair: identical K, principal point at the centre, right P[3] = -fx * B."""
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    out = []
    for side, tx in (("left", 0.0), ("right", -fx * baseline_m)):
        m = CameraInfo()
        m.header = _header(stamp_ns, f"stereo_{side}_optical")
        m.width, m.height = width, height
        m.distortion_model = "plumb_bob"
        m.d = [0.0] * 5
        m.k = [fx, 0.0, cx, 0.0, fx, cy, 0.0, 0.0, 1.0]
        m.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        m.p = [fx, 0.0, cx, tx, 0.0, fx, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
        out.append(m)
    return out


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
) -> SyntheticBag:
    """A bag of ``n_frames`` synthetic rectified pairs (left/right Image + CameraInfo) from
    ``make_pair``; returns the stamps and the exact GT.  Bag timestamps lag the header stamps by
    ``receive_delay_ns``, as a recorder's receive times do, so the two can be told apart."""
    if storage not in STORAGES:
        raise ValueError(f"storage must be one of {sorted(STORAGES)}, got {storage!r}")
    if n_frames < 1 or rate_hz <= 0:
        raise ValueError("need n_frames >= 1 and rate_hz > 0")
    encode_image(np.zeros((8, 8), np.uint8), encoding)  # fail before creating the bag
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
    ts = _typestore()
    qos = [_qos(reliable=True, depth=PLAYBACK_DEPTH)]
    samples, stamps, bag_stamps = [], [], []
    with Writer(Path(path), version=BAG_VERSION, storage_plugin=STORAGES[storage]) as w:
        conn = {
            name: w.add_connection(
                getattr(topics, name), typ, typestore=ts, offered_qos_profiles=qos
            )
            for name, typ in (
                ("left_info", INFO_TYPE),
                ("right_info", INFO_TYPE),
                ("left_image", IMAGE_TYPE),
                ("right_image", IMAGE_TYPE),
            )
        }
        for i in range(n_frames):
            s = make_pair(cfg, seed=seed * 100003 + i)
            st = int(start_ns + round(i * 1e9 / rate_hz))
            t_bag = st + receive_delay_ns
            li, ri = stereo_camera_infos(st, width, height, fx, baseline_m)
            lm = numpy_to_image(
                encode_image(s.left, encoding), encoding, _header(st, li.header.frame_id)
            )
            rm = numpy_to_image(
                encode_image(s.right, encoding), encoding, _header(st, ri.header.frame_id)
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


# ---------------------------------------------------------------------------------------- process
@dataclass(frozen=True)
class ProcessConfig:
    input: Path
    output: Path
    params: NodeParams  # the node's parameters: the same computation as the node
    topics: BagTopics = BagTopics()
    storage: str | None = None  # None: the input's storage
    confidence: bool = False
    png_dir: Path | None = None
    progress: bool = True
    depth: bool = False  # also write the node's stereo/depth
    points: bool = False  # also write the node's stereo/points2


@dataclass
class ProcessReport:
    written: int = 0
    left_images: int = 0
    skipped: Counter = field(default_factory=Counter)  # reason -> pairs skipped
    unpaired: int = 0  # images that never found a partner
    rejected_infos: int = 0
    inexact_info: int = 0  # pairs calibrated with a nearest-stamp info
    no_info: int = 0  # pairs without camera_info (f = t = 0)
    depth_written: int = 0
    points_written: int = 0
    no_geometry: int = 0  # pairs whose depth / points could not be computed
    storage: str = ""

    def summary(self, out: Path) -> str:
        lines = [
            f"wrote {self.written} disparity image(s) for {self.left_images} left image(s) to "
            f"{out} "
            f"({self.storage})"
        ]
        if self.skipped:
            lines.append(
                f"skipped {sum(self.skipped.values())} pair(s): "
                + "; ".join(f"{n} x {reason}" for reason, n in self.skipped.most_common())
            )
        if self.unpaired:
            lines.append(
                f"{self.unpaired} image(s) had no partner with a matching stamp (see "
                "--approximate-sync)"
            )
        if self.rejected_infos:
            lines.append(
                f"{self.rejected_infos} camera_info message(s) ignored: projection P needs fx = "
                "P[0] != 0 "
                "and finite values"
            )
        if self.no_info:
            lines.append(
                f"{self.no_info} pair(s) without camera_info: f = t = 0 (disparities are still "
                "correct)"
            )
        if self.inexact_info:
            lines.append(
                f"{self.inexact_info} pair(s) used the camera_info nearest in time (no exact "
                "stamp)"
            )
        if self.depth_written or self.points_written or self.no_geometry:
            lines.append(
                f"wrote {self.depth_written} depth image(s) and {self.points_written} point "
                "cloud(s)"
            )
        if self.no_geometry:
            lines.append(
                f"{self.no_geometry} pair(s) without a usable camera_info pair: no depth / points "
                "for them"
            )
        return "\n".join(lines)


class _InfoIndex:
    """All camera_info of one side by stamp: exact if present, else the nearest - StampCache's
    rule, over the whole bag instead of the last 20 (offline, an info recorded after its image
    counts)."""

    def __init__(self) -> None:
        self._by_stamp: dict[int, object] = {}
        self._sorted: list[int] = []

    def add(self, stamp_ns: int, msg) -> None:
        self._by_stamp[stamp_ns] = msg
        self._sorted = []

    def __len__(self) -> int:
        return len(self._by_stamp)

    def get(self, stamp_ns: int):
        if stamp_ns in self._by_stamp:
            return self._by_stamp[stamp_ns], True
        if not self._by_stamp:
            return None, False
        if not self._sorted:
            self._sorted = sorted(self._by_stamp)
        i = bisect.bisect_left(self._sorted, stamp_ns)
        best = min(self._sorted[max(0, i - 1) : i + 1], key=lambda s: abs(s - stamp_ns))
        return self._by_stamp[best], False


def bag_storage(path: Path) -> str:
    """'sqlite3' or 'mcap' of a bag directory (metadata.yaml) or a bare .db3 / .mcap file."""
    if path.is_file():
        return "mcap" if path.suffix == ".mcap" else "sqlite3"
    meta = path / "metadata.yaml"
    if meta.is_file():
        m = re.search(r"^\s*storage_identifier:\s*['\"]?(\w+)", meta.read_text(), re.M)
        if m and m.group(1) in STORAGES:
            return m.group(1)
    return "mcap" if any(path.glob("*.mcap")) else "sqlite3"


def _check_paths(inp: Path, out: Path) -> None:
    if not inp.exists():
        raise BagError(f"input bag {inp} does not exist")
    ri, ro = inp.resolve(), out.resolve()
    if ro == ri or ri in ro.parents or ro in ri.parents:
        raise BagError(
            f"refusing to write {out}: it is (or contains, or is inside) the input bag {inp}"
        )
    if out.exists():
        raise BagError(f"refusing to overwrite existing {out}; choose a new output path")


def _topic_connection(
    reader: Reader, topic: str, msgtype: str, required: bool
) -> Connection | None:
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        if not required:
            return None
        present = ", ".join(
            f"{c.topic} [{c.msgtype}]" for c in sorted(reader.connections, key=lambda c: c.topic)
        )
        raise BagError(f"topic {topic} not found in the bag; topics present: {present or 'none'}")
    typed = [c for c in conns if c.msgtype == msgtype]
    if not typed:
        raise BagError(f"topic {topic} holds {conns[0].msgtype}, expected {msgtype}")
    return typed[0]


def _first_image(reader: Reader, conn: Connection):
    gen = reader.messages([conn])
    try:
        for _, _, raw in gen:
            return deserialize_message(bytes(raw), Image)
    finally:
        gen.close()
    raise BagError(f"topic {conn.topic} has no messages")


def _load_infos(
    reader: Reader, conns: dict[str, Connection | None], report: ProcessReport
) -> dict[str, _InfoIndex]:
    idx = {"left": _InfoIndex(), "right": _InfoIndex()}
    by_id = {c.id: side for side, c in conns.items() if c is not None}
    if not by_id:
        return idx
    for conn, _, raw in reader.messages([c for c in conns.values() if c is not None]):
        msg = deserialize_message(bytes(raw), CameraInfo)
        if not valid_camera_info(msg):
            report.rejected_infos += 1
            continue
        idx[by_id[conn.id]].add(_stamp_ns(msg.header), msg)
    return idx


def load_matcher(params: NodeParams):
    """The node's matcher for ``params`` (same checkpoint loading, same inference settings).
    torch is imported here, not at module level, so that ``play`` starts in a fraction of a
    second."""
    from .matcher import StereoMatcher
    from .model.checkpoint import CheckpointError

    try:
        return StereoMatcher.from_checkpoint(
            params.weights or None, params.device, params.inference_config()
        )
    except CheckpointError as exc:
        raise BagError(str(exc)) from exc


def _write_png(png_dir: Path, index: int, stamp_ns: int, msg) -> None:
    d = decode_disparity(msg)
    span = max(float(msg.max_disparity - msg.min_disparity), 1.0)
    save_png(png_dir / f"{index:06d}_{stamp_ns}.png", colorize_disparity(d, span))


@dataclass
class _Inputs:
    left: Connection
    right: Connection
    infos: dict[str, _InfoIndex]


def _open_inputs(reader: Reader, t: BagTopics, report: ProcessReport) -> _Inputs:
    """Topic and encoding checks (BagError naming the problem), then every camera_info."""
    lconn = _topic_connection(reader, t.left_image, IMAGE_TYPE, required=True)
    rconn = _topic_connection(reader, t.right_image, IMAGE_TYPE, required=True)
    iconns = {
        "left": _topic_connection(reader, t.left_info, INFO_TYPE, required=False),
        "right": _topic_connection(reader, t.right_info, INFO_TYPE, required=False),
    }
    for conn in (lconn, rconn):
        # the first image decides whether the bag is usable at all; later bad pairs are skipped
        enc = _first_image(reader, conn).encoding
        if enc not in ENCODINGS:
            raise BagError(
                f"{conn.topic}: unsupported encoding {enc!r} (supported: {', '.join(ENCODINGS)})"
            )
    missing = [
        topic
        for side, topic in (("left", t.left_info), ("right", t.right_info))
        if iconns[side] is None
    ]
    if missing:
        # the node accepts this too (f = t = 0); say so instead of failing
        print(
            f"stereowide-bag: warning: no {' or '.join(missing)} in the bag: disparities are "
            "written "
            "with f = t = 0 (depth cannot be computed from them)",
            file=sys.stderr,
        )
    return _Inputs(lconn, rconn, _load_infos(reader, iconns, report))


def _calibration(inputs: _Inputs, stamp_ns: int, report: ProcessReport) -> Calibration:
    li, l_exact = inputs.infos["left"].get(stamp_ns)
    ri, r_exact = inputs.infos["right"].get(stamp_ns)
    if li is None or ri is None:
        report.no_info += 1
    elif not (l_exact and r_exact):
        report.inexact_info += 1
    return Calibration.from_infos(li, ri)


def _pairs(
    reader: Reader, inputs: _Inputs, sync: PairSynchronizer, bar
) -> Iterator[tuple[int, Image, Image, int]]:
    """(left bag timestamp, left, right, left stamp) for every pair, in bag order."""
    side_of = {inputs.left.id: "left", inputs.right.id: "right"}
    for conn, bag_ts, raw in reader.messages([inputs.left, inputs.right]):
        side = side_of[conn.id]
        if side == "left":
            bar.update(1)
        msg = deserialize_message(bytes(raw), Image)
        for (lbag_ts, lmsg), (_, rmsg), stamp in sync.add(
            side, _stamp_ns(msg.header), (bag_ts, msg)
        ):
            yield lbag_ts, lmsg, rmsg, stamp
    # the bag's end: no later image can beat the approximate policy's pending pair (the node would
    # publish it on the next image)
    for (lbag_ts, lmsg), (_, rmsg), stamp in sync.flush():
        yield lbag_ts, lmsg, rmsg, stamp


def _write_disparities(
    reader: Reader, inputs: _Inputs, w: Writer, cfg: ProcessConfig, matcher, report: ProcessReport
) -> None:
    ts = _typestore()
    # the node's publisher QoS (reliable, keep last 10): `play` then offers what the node offers
    qos = [_qos(reliable=True, depth=10)]
    out_conn = w.add_connection(
        cfg.topics.disparity, DISPARITY_TYPE, typestore=ts, offered_qos_profiles=qos
    )
    conf_conn = (
        w.add_connection(cfg.topics.confidence, IMAGE_TYPE, typestore=ts, offered_qos_profiles=qos)
        if cfg.confidence
        else None
    )
    depth_conn = (
        w.add_connection(cfg.topics.depth, IMAGE_TYPE, typestore=ts, offered_qos_profiles=qos)
        if cfg.depth
        else None
    )
    points_conn = (
        w.add_connection(cfg.topics.points, POINTS_TYPE, typestore=ts, offered_qos_profiles=qos)
        if cfg.points
        else None
    )
    # the node's synchroniser; unlike the node, every pair it yields is computed (no stale drop)
    sync = PairSynchronizer(StereoWideNode._sync_config(cfg.params))
    with tqdm(
        total=report.left_images,
        unit="frame",
        desc="disparity",
        disable=None if cfg.progress else True,
    ) as bar:
        for bag_ts, lmsg, rmsg, stamp in _pairs(reader, inputs, sync, bar):
            calib = _calibration(inputs, stamp, report)
            try:
                dmsg, conf = compute_disparity_msg(
                    matcher, lmsg, rmsg, calib, cfg.params, cfg.confidence
                )
            except ValueError as exc:  # ImageConversionError and the matcher's own input checks
                kind = "image" if isinstance(exc, ImageConversionError) else "input"
                report.skipped[f"{kind}: {exc}"] += 1
                continue
            w.write(out_conn, bag_ts, serialize_message(dmsg))
            if conf is not None:
                w.write(conf_conn, bag_ts, serialize_message(conf))
            if cfg.depth or cfg.points:
                # the node's rule: nothing 3D without a usable camera_info pair
                if calib.geometry is None:
                    report.no_geometry += 1
                else:
                    depth, cloud = compute_3d_msgs(
                        dmsg, lmsg, calib.geometry, cfg.params, cfg.depth, cfg.points
                    )
                    if depth is not None:
                        w.write(depth_conn, bag_ts, serialize_message(depth))
                        report.depth_written += 1
                    if cloud is not None:
                        w.write(points_conn, bag_ts, serialize_message(cloud))
                        report.points_written += 1
            if cfg.png_dir is not None:
                _write_png(cfg.png_dir, report.written, stamp, dmsg)
            report.written += 1
    pend = sync.pending()
    report.unpaired = sync.dropped + pend["left"] + pend["right"]


def process_bag(cfg: ProcessConfig, matcher=None) -> ProcessReport:
    """Every synchronised pair of ``cfg.input`` -> DisparityImage in a new bag ``cfg.output``.
    Raises BagError for unusable input; on any failure the partial output is removed."""
    problem = StereoWideNode._check(cfg.params)  # the node's own parameter rules
    if problem:
        raise BagError(f"invalid parameters: {problem}")
    _check_paths(cfg.input, cfg.output)
    storage = cfg.storage or bag_storage(cfg.input)
    if storage not in STORAGES:
        raise BagError(f"storage must be one of {sorted(STORAGES)}, got {storage!r}")
    report = ProcessReport(storage=storage)
    try:
        reader = Reader(cfg.input)
        reader.open()
    except (ReaderError, FileNotFoundError) as exc:
        raise BagError(f"cannot read {cfg.input}: {exc}") from exc
    keep = opened = False
    try:
        inputs = _open_inputs(reader, cfg.topics, report)
        report.left_images = reader.topics[cfg.topics.left_image].msgcount
        matcher = matcher if matcher is not None else load_matcher(cfg.params)
        writer = Writer(cfg.output, version=BAG_VERSION, storage_plugin=STORAGES[storage])
        writer.open()
        opened = True
        try:
            _write_disparities(reader, inputs, writer, cfg, matcher, report)
        finally:
            writer.close()
        if report.written == 0:
            why = (
                "; ".join(report.skipped)
                if report.skipped
                else "no left/right pair with matching stamps"
            )
            raise BagError(f"no disparity image could be computed ({why})")
        keep = True
        return report
    except (ReaderError, WriterError) as exc:
        raise BagError(str(exc)) from exc
    finally:
        reader.close()
        if opened and not keep:
            shutil.rmtree(cfg.output, ignore_errors=True)  # never leave a half-written bag behind


# ---------------------------------------------------------------------------------------- play
@dataclass(frozen=True)
class PlayConfig:
    bag: Path
    rate: float = 1.0
    clock: bool = False
    clock_hz: float = 40.0
    delay_s: float = 0.0
    wait_for_subscribers: int = 0
    wait_timeout_s: float = 15.0
    topics: tuple[str, ...] = ()  # empty: all
    ack_timeout_s: float = 5.0


def playback_qos(offered: Sequence[Qos]):
    """rosbag2's choice (Rosbag2QoS::adapt_offer_to_recorded_offers): the recorded publishers'
    offer when they all agree on reliability/durability (history reset to keep last 10), else its
    default rclcpp::QoS(10) = reliable, volatile, keep last 10."""
    rel = {o.reliability for o in offered}
    dur = {o.durability for o in offered}
    q = QoSProfile(
        depth=PLAYBACK_DEPTH,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )
    if len(rel) == 1 and len(dur) == 1:
        r, d = rel.pop(), dur.pop()
        if r == QosReliability.BEST_EFFORT:
            q.reliability = ReliabilityPolicy.BEST_EFFORT
        if d == QosDurability.TRANSIENT_LOCAL:
            q.durability = DurabilityPolicy.TRANSIENT_LOCAL
    return q


def _wait_subscribers(pubs: dict[str, object], n: int, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while True:
        short = {
            t: p.get_subscription_count()
            for t, p in pubs.items()
            if p.get_subscription_count() < n
        }
        if not short:
            return
        if time.monotonic() > end:
            raise BagError(
                f"after {timeout_s:g} s still waiting for {n} subscriber(s) on: "
                + ", ".join(f"{t} ({k})" for t, k in short.items())
            )
        time.sleep(0.05)


@dataclass
class _BagTime:
    """Bag time as a function of wall time: ``start_ns`` is played at wall ``t0`` (monotonic), then
    time runs at ``rate``; it stops at the bag's end (rosbag2 does not run the clock past it either
    while the player waits for acknowledgements)."""

    start_ns: int
    end_ns: int
    rate: float
    t0: float = 0.0

    def due(self, stamp_ns: int) -> float:
        return self.t0 + (stamp_ns - self.start_ns) / 1e9 / self.rate

    def now_ns(self) -> int:
        elapsed = max(0.0, time.monotonic() - self.t0)
        return min(self.end_ns, self.start_ns + int(elapsed * self.rate * 1e9))


class _ClockThread(threading.Thread):
    """Publishes bag time on /clock at a fixed wall rate, as rosbag2's --clock timer does."""

    def __init__(self, pub, bag_time: _BagTime, hz: float) -> None:
        super().__init__(name="bag-clock", daemon=True)
        self.pub, self.bag_time, self.period = pub, bag_time, 1.0 / hz
        self.stop_event = threading.Event()

    def publish_now(self) -> None:
        m = Clock()
        m.clock.sec, m.clock.nanosec = divmod(self.bag_time.now_ns(), 10**9)
        self.pub.publish(m)

    def run(self) -> None:
        while not self.stop_event.is_set():
            self.publish_now()
            self.stop_event.wait(self.period)


def play_bag(cfg: PlayConfig, context=None) -> int:
    """Publish every selected message of ``cfg.bag``; returns the number published.  Needs an
    initialised rclpy ``context`` (default context if None)."""
    if cfg.rate <= 0 or cfg.clock_hz <= 0:
        raise BagError("--rate and --clock-hz must be > 0")
    try:
        reader = Reader(cfg.bag)
        reader.open()
    except (ReaderError, FileNotFoundError) as exc:
        raise BagError(f"cannot read {cfg.bag}: {exc}") from exc
    node = rclpy.create_node("stereowide_bag_player", context=context)
    clock_thread = None
    try:
        present = {c.topic for c in reader.connections}
        unknown = [t for t in cfg.topics if t not in present]
        if unknown:
            raise BagError(
                f"topic(s) {', '.join(unknown)} not in the bag; topics present: "
                f"{', '.join(sorted(present))}"
            )
        conns = [c for c in reader.connections if not cfg.topics or c.topic in cfg.topics]
        pubs: dict[str, object] = {}
        for topic in sorted({c.topic for c in conns}):
            group = [c for c in conns if c.topic == topic]
            offered = [q for c in group for q in c.ext.offered_qos_profiles]
            pubs[topic] = node.create_publisher(
                ros_message_type(group[0].msgtype), topic, playback_qos(offered)
            )
        # rosbags' end_time is one past the last message
        bag_time = _BagTime(
            reader.start_time, max(reader.start_time, reader.end_time - 1), cfg.rate
        )
        if cfg.clock:
            # rclcpp::ClockQoS, what rosbag2 uses for /clock: best effort, keep last 1 (rclpy's
            # TimeSource subscribes with the same profile)
            clock_qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
            clock_pub = node.create_publisher(Clock, "/clock", clock_qos)
            clock_thread = _ClockThread(clock_pub, bag_time, cfg.clock_hz)
        if cfg.wait_for_subscribers > 0:
            images = {
                t: p
                for t, p in pubs.items()
                if any(c.msgtype == IMAGE_TYPE for c in conns if c.topic == t)
            }
            _wait_subscribers(images or pubs, cfg.wait_for_subscribers, cfg.wait_timeout_s)
        bag_time.t0 = time.monotonic() + cfg.delay_s
        if clock_thread is not None:
            clock_thread.start()
        n = 0
        for conn, ts, raw in reader.messages(conns):
            wait = bag_time.due(ts) - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            pubs[conn.topic].publish(bytes(raw))
            n += 1
        # reliable subscribers may still be receiving: give them their data before the publishers
        # go
        for p in pubs.values():
            p.wait_for_all_acked(Duration(seconds=cfg.ack_timeout_s))
        return n
    finally:
        if clock_thread is not None and clock_thread.is_alive():
            clock_thread.stop_event.set()
            clock_thread.join()
        node.destroy_node()
        reader.close()


# ---------------------------------------------------------------------------------------- CLI
def _positive_int(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def build_parser() -> argparse.ArgumentParser:
    d = NodeParams()
    t = BagTopics()
    ap = argparse.ArgumentParser(
        prog="stereowide-bag",
        description="The stereowide node's computation on recorded "
        "rosbag2 bags (process), and a small bag player (play).",
    )
    sub = ap.add_subparsers(dest="command", required=True, metavar="{process,play}")

    pr = sub.add_parser(
        "process",
        help="compute DisparityImages for every stereo pair of a bag into a new bag",
        description="Runs the node's computation on every synchronised pair of INPUT_BAG and "
        "writes the DisparityImages to OUTPUT_BAG at the input stamps.",
    )
    pr.add_argument(
        "input",
        type=Path,
        metavar="INPUT_BAG",
        help="rosbag2 bag (directory, or a .db3/.mcap file)",
    )
    pr.add_argument(
        "output", type=Path, metavar="OUTPUT_BAG", help="bag directory to create (must not exist)"
    )
    pr.add_argument(
        "--storage",
        choices=sorted(STORAGES),
        default=None,
        help="storage plugin of the output bag (default: that of the input)",
    )
    pr.add_argument("--weights", default="", help="checkpoint file (default: the shipped weights)")
    pr.add_argument(
        "--max-disparity",
        type=_positive_int,
        default=d.max_disparity,
        help=f"largest disparity searched, D, in full-resolution px (default {d.max_disparity})",
    )
    pr.add_argument("--device", default=d.device, help="cpu, cuda, cuda:N or auto (default auto)")
    pr.add_argument(
        "--subpixel", action="store_true", help="parabolic sub-pixel refinement (1/16 px steps)"
    )
    pr.add_argument(
        "--lr-check",
        action=argparse.BooleanOptionalAction,
        default=d.lr_check,
        help=f"refine none: invalidate pixels failing the left-right check (default {d.lr_check}; "
        "refine sgm always runs its own)",
    )
    add_precision_argument(pr)
    pr.add_argument(
        "--refine",
        choices=REFINES,
        default=d.refine,
        help=(
            "none = raw argmax, sgm = semi-global matching on the network's cost (default "
            f"{d.refine})"
        ),
    )
    add_sgm_arguments(pr)
    pr.add_argument(
        "--confidence-threshold",
        type=nonneg_float,
        default=d.confidence_threshold,
        help="invalidate pixels whose softmax peak probability is below this (0..1)",
    )
    pr.add_argument(
        "--downscale",
        type=int,
        choices=range(1, 9),
        default=d.downscale,
        metavar="{1..8}",
        help="match at 1/N resolution; disparities scaled back to full size (default 1)",
    )
    pr.add_argument(
        "--no-compile",
        action="store_true",
        help="do not torch.compile the correlation kernel (faster start, slower frames)",
    )
    pr.add_argument(
        "--approximate-sync",
        action="store_true",
        help="pair images whose stamps differ by up to --tolerance (default: exact stamps)",
    )
    pr.add_argument(
        "--tolerance",
        type=nonneg_float,
        default=0.0,
        metavar="S",
        help="approximate sync: largest |t_left - t_right| paired, seconds",
    )
    pr.add_argument(
        "--queue-size",
        type=_positive_int,
        default=d.queue_size,
        help=(
            "unmatched images kept per side while waiting for their partner (default "
            f"{d.queue_size})"
        ),
    )
    pr.add_argument(
        "--confidence", action="store_true", help="also write the confidence images (32FC1)"
    )
    pr.add_argument(
        "--png-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="write a colorized PNG per frame here",
    )
    pr.add_argument(
        "--depth",
        action="store_true",
        help="also write depth images (32FC1, metres, NaN unknown), as the node's publish_depth",
    )
    pr.add_argument(
        "--points",
        action="store_true",
        help="also write organised PointCloud2 (x y z [+ rgb]), as the node's publish_points",
    )
    pr.add_argument(
        "--max-range",
        type=nonneg_float,
        default=d.max_range,
        metavar="M",
        help="--points: points deeper than M metres are NaN (default 0 = no limit)",
    )
    pr.add_argument(
        "--left-topic",
        default=t.left_image,
        help=f"left rectified image topic (default {t.left_image})",
    )
    pr.add_argument(
        "--right-topic",
        default=t.right_image,
        help=f"right rectified image topic (default {t.right_image})",
    )
    pr.add_argument(
        "--left-info-topic",
        default=t.left_info,
        help=f"left camera_info topic (default {t.left_info})",
    )
    pr.add_argument(
        "--right-info-topic",
        default=t.right_info,
        help=f"right camera_info topic (default {t.right_info})",
    )
    pr.add_argument(
        "--output-topic",
        default=t.disparity,
        help=f"DisparityImage topic written (default {t.disparity})",
    )
    pr.add_argument(
        "--confidence-topic",
        default=t.confidence,
        help=f"confidence topic written with --confidence (default {t.confidence})",
    )
    pr.add_argument(
        "--depth-topic",
        default=t.depth,
        help=f"depth topic written with --depth (default {t.depth})",
    )
    pr.add_argument(
        "--points-topic",
        default=t.points,
        help=f"point cloud topic written with --points (default {t.points})",
    )
    pr.add_argument("--no-progress", action="store_true", help="no progress bar")

    pl = sub.add_parser(
        "play",
        help="publish a bag's messages paced by bag time (ros2 bag play replacement)",
        description="Publishes every message of BAG on its topic with rosbag2's playback QoS. "
        "Arguments after --ros-args go to rclpy (e.g. -r /clock:=/sim/clock).",
    )
    pl.add_argument(
        "bag", type=Path, metavar="BAG", help="rosbag2 bag (directory, or a .db3/.mcap file)"
    )
    pl.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1.0)")
    pl.add_argument(
        "--clock", action="store_true", help="publish bag time on /clock (for use_sim_time nodes)"
    )
    pl.add_argument(
        "--clock-hz",
        type=float,
        default=40.0,
        help="/clock publish rate, Hz of wall time (default 40)",
    )
    pl.add_argument(
        "--delay",
        type=nonneg_float,
        default=0.0,
        metavar="S",
        help="wall seconds to wait (publishing /clock at the start time) before the first message",
    )
    pl.add_argument(
        "--topics",
        nargs="+",
        default=(),
        metavar="TOPIC",
        help="play only these topics (default all)",
    )
    pl.add_argument(
        "--wait-for-subscribers",
        type=int,
        default=0,
        metavar="N",
        help="before playing, wait until every image topic has at least N subscriptions",
    )
    pl.add_argument(
        "--wait-timeout",
        type=nonneg_float,
        default=15.0,
        metavar="S",
        help="give up waiting for subscribers after S seconds (exit code 2; default 15)",
    )
    return ap


def _process_main(a: argparse.Namespace) -> int:
    if a.tolerance > 0 and not a.approximate_sync:
        raise BagError("--tolerance needs --approximate-sync")
    params = NodeParams(
        max_disparity=a.max_disparity,
        weights=a.weights,
        device=a.device,
        approximate_sync=a.approximate_sync,
        approximate_sync_tolerance_seconds=a.tolerance,
        queue_size=a.queue_size,
        subpixel=a.subpixel,
        lr_check=a.lr_check,
        confidence_threshold=a.confidence_threshold,
        publish_confidence=a.confidence,
        downscale=a.downscale,
        use_compile=not a.no_compile,
        precision=a.precision,
        refine=a.refine,
        sgm_p1=a.sgm_p1,
        sgm_p2=a.sgm_p2,
        sgm_paths=a.sgm_paths,
        sgm_p2_gradient=a.sgm_p2_gradient,
        fill_holes=a.fill_holes,
        publish_depth=a.depth,
        publish_points=a.points,
        max_range=a.max_range,
    )
    if a.max_range > 0 and not a.points:
        raise BagError("--max-range needs --points")
    topics = BagTopics(
        a.left_topic,
        a.right_topic,
        a.left_info_topic,
        a.right_info_topic,
        a.output_topic,
        a.confidence_topic,
        a.depth_topic,
        a.points_topic,
    )
    cfg = ProcessConfig(
        a.input,
        a.output,
        params,
        topics,
        a.storage,
        a.confidence,
        a.png_dir,
        not a.no_progress,
        a.depth,
        a.points,
    )
    report = process_bag(cfg)
    print(report.summary(a.output))
    return 0


def _play_main(a: argparse.Namespace, ros_args: list[str]) -> int:
    apply_dds_profile()  # large images over reliable Fast DDS need the shipped profile
    cfg = PlayConfig(
        a.bag,
        a.rate,
        a.clock,
        a.clock_hz,
        a.delay,
        a.wait_for_subscribers,
        a.wait_timeout,
        tuple(a.topics),
    )
    # rclpy's own SIGINT handler would invalidate the context under the publishing loop; without it
    # Ctrl-C is a KeyboardInterrupt and play_bag's cleanup runs with a valid context
    rclpy.init(args=["stereowide-bag"] + ros_args, signal_handler_options=SignalHandlerOptions.NO)
    try:
        n = play_bag(cfg)
    except KeyboardInterrupt:
        print("stereowide-bag: interrupted", file=sys.stderr)
        return 130
    finally:
        rclpy.try_shutdown()
    print(f"published {n} message(s) from {a.bag}")
    return 0


def _split_ros_args(argv: list[str]) -> tuple[list[str], list[str]]:
    """Everything from ``--ros-args`` on goes to rclpy (remapping, namespaces), as with ros2
    run."""
    if "--ros-args" in argv:
        i = argv.index("--ros-args")
        return argv[:i], argv[i:]
    return argv, []


def main(argv: Sequence[str] | None = None) -> int:
    own, ros_args = _split_ros_args(list(sys.argv[1:] if argv is None else argv))
    a = build_parser().parse_args(own)
    try:
        if a.command == "process":
            reuse_freed_memory()  # frame n + 1 reuses frame n's pages (memory.py)
            return _process_main(a)
        return _play_main(a, ros_args)
    except BagError as exc:
        print(f"stereowide-bag: error: {exc}", file=sys.stderr)
        return 2


def iter_bag(path: str | Path, topic: str) -> Iterator[tuple[int, bytes]]:
    """(bag timestamp, raw CDR) of every message on ``topic`` - for tests and scripts."""
    with Reader(Path(path)) as r:
        conns = [c for c in r.connections if c.topic == topic]
        if not conns:
            raise BagError(f"topic {topic} not in {path}")
        for _, ts, raw in r.messages(conns):
            yield ts, bytes(raw)


if __name__ == "__main__":
    sys.exit(main())

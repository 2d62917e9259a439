"""rosbag2 files through the rosbags package: message type names, the QoS records rosbag2
stores, the storage of a bag, the topics the node uses, and the error the bag tools report."""

from __future__ import annotations

import importlib
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import Reader, StoragePlugin
from rosbags.typesys import Stores, get_typestore

from ..pipeline.flags import flag

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"  # image_transport's <topic>/compressed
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


def _topic(default: str, name: str, what: str):
    return flag(default, f"{what} (default %(default)s)", flag=f"--{name}-topic", metavar="TOPIC")


@dataclass(frozen=True)
class BagTopics:
    """Absolute topic names: the node's relative names resolved in the root namespace; each
    field is a flag of stereowide-bag process / process-many."""

    left_image: str = _topic(
        "/stereo/left/image_rect", "left", "left image topic (Image or CompressedImage)"
    )
    right_image: str = _topic(
        "/stereo/right/image_rect", "right", "right image topic (Image or CompressedImage)"
    )
    left_info: str = _topic("/stereo/left/camera_info", "left-info", "left camera_info topic")
    right_info: str = _topic("/stereo/right/camera_info", "right-info", "right camera_info topic")
    disparity: str = _topic("/stereo/disparity", "output", "DisparityImage topic written")
    confidence: str = _topic(
        "/stereo/disparity/confidence", "confidence", "confidence topic written with --confidence"
    )
    depth: str = _topic("/stereo/depth", "depth", "depth topic written with --depth")
    points: str = _topic("/stereo/points2", "points", "point cloud topic written with --points")


def typestore():
    return get_typestore(Stores.ROS2_JAZZY)


def bag_qos(reliable: bool, depth: int) -> Qos:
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


def iter_bag(path: str | Path, topic: str) -> Iterator[tuple[int, bytes]]:
    """(bag timestamp, raw CDR) of every message on ``topic`` - for tests and scripts."""
    with Reader(Path(path)) as r:
        conns = [c for c in r.connections if c.topic == topic]
        if not conns:
            raise BagError(f"topic {topic} not in {path}")
        for _, ts, raw in r.messages(conns):
            yield ts, bytes(raw)

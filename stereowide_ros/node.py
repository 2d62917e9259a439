"""The stereowide ROS 2 node: synchronized rectified stereo Images in, stereo_msgs/DisparityImage
out (and on request depth, an organised PointCloud2 and the confidence), health on /diagnostics.

    ros2 run stereowide_ros node [--ros-args -p max_disparity:=192 -r __ns:=/robot]

Behaves like stereo_image_proc's DisparityNode (topics, QoS, sync parameters, message fields); see
the README for every parameter.  Intake (executor thread) never waits for inference (worker
thread): the newest complete pair is processed, older unprocessed pairs are dropped and counted.
"""

from __future__ import annotations

import math
import os
import signal
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import rclpy
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.time import Time
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from stereo_msgs.msg import DisparityImage

from .diagnostics import HealthMonitor, diagnostic_array
from .image_msgs import ENCODINGS, ImageConversionError, float_image, image_to_numpy
from .memory import reuse_freed_memory
from .model.sgm import PRECISIONS, REFINES, SgmConfig
from .pointcloud import (
    StereoGeometry,
    depth_from_disparity,
    disparity_values,
    point_cloud2,
    points_from_disparity,
)
from .sync import PairSynchronizer, StampCache, SyncConfig

PROFILE_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"


def _malloc_trim_fn():
    """glibc's malloc_trim, or None elsewhere.  A frame allocates and frees hundreds of MB from
    several threads; without giving it back, glibc's per-thread arenas keep growing the RSS."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):
        return None


_malloc_trim = _malloc_trim_fn()


def _trim() -> None:
    if _malloc_trim is not None:
        _malloc_trim(0)


PROFILE_NAME = "fastdds_large_images.xml"


@dataclass(frozen=True)
class NodeParams:
    max_disparity: int = 128
    weights: str = ""
    device: str = "auto"
    approximate_sync: bool = False
    approximate_sync_tolerance_seconds: float = 0.0
    queue_size: int = 5
    subpixel: bool = False
    lr_check: bool = False
    confidence_threshold: float = 0.0
    publish_confidence: bool = False
    downscale: int = 1
    use_compile: bool = True
    native_kernel: bool = True
    memory_budget_mb: float = 512.0
    precision: str = "auto"
    refine: str = "sgm"
    sgm_p1: float = SgmConfig.p1
    sgm_p2: float = SgmConfig.p2
    sgm_paths: int = SgmConfig.paths
    sgm_p2_gradient: float = SgmConfig.p2_gradient
    fill_holes: bool = SgmConfig.fill_holes
    publish_depth: bool = False
    publish_points: bool = False
    max_range: float = 0.0
    diagnostics_period_seconds: float = 1.0
    diagnostics_stall_seconds: float = 5.0

    def sgm_config(self) -> SgmConfig:
        """The regularisation's settings (raises ValueError for inconsistent ones, e.g. P2 <
        P1)."""
        return SgmConfig(
            p1=self.sgm_p1,
            p2=self.sgm_p2,
            paths=self.sgm_paths,
            p2_gradient=self.sgm_p2_gradient,
            fill_holes=self.fill_holes,
        )

    def inference_config(self):
        from .model.network import InferenceConfig  # torch: imported when the matcher is built

        return InferenceConfig(
            memory_budget_mb=self.memory_budget_mb,
            use_compile=self.use_compile,
            native_kernel=self.native_kernel,
            precision=self.precision,
        )

    def readout_config(self):
        from .model.readout import ReadoutConfig  # torch: imported when a frame is computed

        return ReadoutConfig(
            self.subpixel,
            self.lr_check,
            1.0,
            self.confidence_threshold,
            self.refine,
            self.sgm_config(),
        )


# name -> (description, range or None, read_only)
_PARAM_DOCS = {
    "max_disparity": (
        "largest disparity searched, D (px at full resolution); changes apply to the next frame, "
        "same weights",
        IntegerRange(from_value=1, to_value=1024, step=1),
        False,
    ),
    "weights": ("checkpoint file; empty = the shipped S7 + learned weights", None, True),
    "device": (
        "cpu, cuda, cuda:N or auto; CUDA requested but absent falls back to the CPU with a "
        "warning",
        None,
        True,
    ),
    "approximate_sync": (
        "pair left/right images whose stamps differ by up to the tolerance (default: exact "
        "stamps)",
        None,
        False,
    ),
    "approximate_sync_tolerance_seconds": (
        "approximate sync: largest |t_left - t_right| paired",
        FloatingPointRange(from_value=0.0, to_value=10.0, step=0.0),
        False,
    ),
    "queue_size": (
        "unmatched images kept per side while waiting for their partner",
        IntegerRange(from_value=1, to_value=100, step=1),
        False,
    ),
    "subpixel": ("parabolic sub-pixel refinement (quantised to 1/16 px = delta_d)", None, False),
    "lr_check": (
        "refine none: invalidate pixels failing the left-right consistency check (refine sgm "
        "always "
        "runs its own check on the aggregated costs)",
        None,
        False,
    ),
    "confidence_threshold": (
        "invalidate pixels whose softmax peak probability is below this",
        FloatingPointRange(from_value=0.0, to_value=1.0, step=0.0),
        False,
    ),
    "publish_confidence": (
        "also publish the confidence (32FC1) on stereo/disparity/confidence",
        None,
        False,
    ),
    "downscale": (
        "match at 1/downscale resolution for CPU-bound robots; disparity scaled back to full size",
        IntegerRange(from_value=1, to_value=8, step=1),
        False,
    ),
    "use_compile": (
        "torch.compile the fused learned-correlation kernel (first frame of a size is slow)",
        None,
        True,
    ),
    "native_kernel": (
        "CPU: use the C learned-correlation kernel, built with the system compiler on first use "
        "(falls back to torch if none)",
        None,
        True,
    ),
    "memory_budget_mb": (
        "row-chunk memory budget of the correlation (MB)",
        FloatingPointRange(from_value=16.0, to_value=65536.0, step=0.0),
        False,
    ),
    "precision": (
        "arithmetic of the siamese features: fp32, bf16 (AMX / AVX-512 BF16 CPUs; on CUDA bf16 or "
        "fp16) "
        "or auto = bf16 where the CPU has bf16 units, half precision on CUDA, else fp32",
        None,
        False,
    ),
    "refine": (
        "none = the paper's raw argmax; sgm = semi-global matching on the network's cost, its "
        "left-right "
        "check, a left-band policy and hole filling (see fill_holes)",
        None,
        False,
    ),
    "sgm_p1": (
        "SGM: penalty for a 1 px disparity step between neighbours (network score units)",
        FloatingPointRange(from_value=0.0, to_value=64.0, step=0.0),
        False,
    ),
    "sgm_p2": (
        "SGM: penalty for larger disparity steps (network score units, >= sgm_p1)",
        FloatingPointRange(from_value=0.0, to_value=256.0, step=0.0),
        False,
    ),
    "sgm_paths": (
        "SGM: aggregation directions, 4 (rows and columns) or 8 (also diagonals)",
        IntegerRange(from_value=4, to_value=8, step=4),
        False,
    ),
    "sgm_p2_gradient": (
        "SGM: P2 / (1 + sgm_p2_gradient * |intensity step|) across image edges (0 = constant P2)",
        FloatingPointRange(from_value=0.0, to_value=64.0, step=0.0),
        False,
    ),
    "fill_holes": (
        "SGM: publish the pixels that failed its left-right check or lie in the pinned left band "
        "filled (occluded: background side; mismatched: median of neighbours) as valid; false: as "
        "min_disparity - 1. Their confidence is 0 either way",
        None,
        False,
    ),
    "publish_depth": (
        "also publish depth (32FC1, metres, Z = f T / d, NaN where unknown; REP 118) on "
        "stereo/depth; "
        "needs camera_info",
        None,
        False,
    ),
    "publish_points": (
        "also publish an organised sensor_msgs/PointCloud2 (x, y, z in the left optical frame, + "
        "rgb "
        "for colour images; NaN for invalid pixels) on stereo/points2; needs camera_info",
        None,
        False,
    ),
    "max_range": (
        "points2: points deeper than this (Z, metres) are NaN; 0 = no limit",
        FloatingPointRange(from_value=0.0, to_value=100000.0, step=0.0),
        False,
    ),
    "diagnostics_period_seconds": (
        "period of the DiagnosticArray on /diagnostics",
        FloatingPointRange(from_value=0.1, to_value=60.0, step=0.0),
        True,
    ),
    "diagnostics_stall_seconds": (
        "/diagnostics: WARN when images arrive but nothing was published for this long, "
        "ERROR when every pair in this time was rejected",
        FloatingPointRange(from_value=0.1, to_value=3600.0, step=0.0),
        False,
    ),
}


class WeightsError(RuntimeError):
    """Weights that cannot be used: the node must not start with them."""


def shipped_profile() -> Path | None:
    """The profile installed under share/stereowide_ros/config (ament index, else this
    interpreter's prefix), or the source tree's config/ when running from a checkout."""
    candidates = []
    try:
        from ament_index_python.packages import get_package_share_directory

        candidates.append(
            Path(get_package_share_directory("stereowide_ros")) / "config" / PROFILE_NAME
        )
    except (
        ImportError,
        LookupError,
        OSError,
    ):  # no index (AMENT_PREFIX_PATH unset) or not indexed
        pass
    candidates.append(Path(sys.prefix) / "share" / "stereowide_ros" / "config" / PROFILE_NAME)
    candidates.append(Path(__file__).resolve().parent.parent / "config" / PROFILE_NAME)
    return next((p for p in candidates if p.is_file()), None)


def apply_dds_profile() -> str:
    """Use the shipped large-image Fast DDS profile for this process unless the user chose one (or
    another rmw).  Must run before rclpy.init()."""
    if os.environ.get(PROFILE_ENV):
        return f"using the user's {PROFILE_ENV}={os.environ[PROFILE_ENV]}"
    rmw = os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    if rmw != "rmw_fastrtps_cpp":
        return f"RMW_IMPLEMENTATION={rmw}: shipped Fast DDS profile not applied"
    p = shipped_profile()
    if p is None:
        return "shipped Fast DDS profile not found; large images may be dropped"
    os.environ[PROFILE_ENV] = str(p)
    return f"Fast DDS profile {p}"


@dataclass(frozen=True)
class Calibration:
    f: float = 0.0  # right camera fx, P_r[0]
    t: float = 0.0  # baseline, -P_r[3] / P_r[0]
    dcx: float = 0.0  # cx_l - cx_r (rectified principal points)
    geometry: StereoGeometry | None = None  # None: depth and points cannot be computed

    @staticmethod
    def from_infos(left: CameraInfo | None, right: CameraInfo | None) -> "Calibration":
        if left is None or right is None:
            return Calibration()
        pr = list(right.p)
        return Calibration(
            pr[0],
            -pr[3] / pr[0],
            float(left.p[2] - pr[2]),
            StereoGeometry.from_projections(list(left.p), pr),
        )


def valid_camera_info(msg: CameraInfo) -> bool:
    p = list(msg.p)
    return len(p) == 12 and all(math.isfinite(v) for v in p) and p[0] != 0.0


def compute_disparity_msg(
    matcher,
    lmsg: Image,
    rmsg: Image,
    calib: Calibration,
    p: NodeParams,
    with_confidence: bool = True,
) -> tuple[DisparityImage, Image | None]:
    """One rectified pair -> (DisparityImage, confidence Image or None when not asked for), the
    node's and the bag tool's shared path.  Raises ImageConversionError for pairs that cannot be
    used."""
    if lmsg.encoding != rmsg.encoding or (lmsg.width, lmsg.height) != (rmsg.width, rmsg.height):
        raise ImageConversionError(
            f"left/right mismatch: {lmsg.width}x{lmsg.height} {lmsg.encoding!r} vs "
            f"{rmsg.width}x{rmsg.height} {rmsg.encoding!r}",
            "left/right mismatch",
        )
    left, right = image_to_numpy(lmsg), image_to_numpy(rmsg)
    h, w = left.shape[:2]
    s = p.downscale
    if h // s < 1 or w // s < 1:
        raise ImageConversionError(
            f"image {w}x{h} too small for downscale {s}", "too small for downscale"
        )
    # the library's downscaled computation: the same numbers as StereoMatcher.compute_downscaled
    res = matcher.compute_downscaled(left, right, p.max_disparity, s, p.readout_config())
    valid, conf, disp = res.valid, res.confidence, res.disparity
    msg = DisparityImage()
    msg.header = lmsg.header
    # stereo_image_proc convention: disparities (and their range) shifted by cx_l - cx_r
    msg.min_disparity = float(0.0 - calib.dcx)
    msg.max_disparity = float(res.max_disparity - calib.dcx)
    msg.delta_d = float(res.delta_d)
    out = np.where(valid, disp - calib.dcx, msg.min_disparity - 1.0).astype(np.float32, copy=False)
    msg.image = float_image(out, lmsg.header)
    msg.f, msg.t = float(calib.f), float(calib.t)
    # columns x < D cannot search the whole range (d <= x): the window of full-range pixels
    x0 = min(res.max_disparity, w - 1)
    msg.valid_window.x_offset, msg.valid_window.y_offset = int(x0), 0
    msg.valid_window.width, msg.valid_window.height = int(w - x0), int(h)
    return msg, (float_image(conf, lmsg.header) if with_confidence else None)


def compute_3d_msgs(
    dmsg: DisparityImage,
    lmsg: Image,
    geom: StereoGeometry,
    p: NodeParams,
    depth: bool,
    points: bool,
) -> tuple[Image | None, PointCloud2 | None]:
    """A published DisparityImage -> (depth Image, PointCloud2), each None when not asked for.
    Depth: 32FC1 metres, ``f * t / d`` from the message's own fields, the disparity's header.
    Points: the left optical frame and header, organised, NaN where invalid or beyond
    ``max_range``; rgb from the left image when it has colour (pointcloud.py: the conventions)."""
    d, valid = disparity_values(dmsg.image, dmsg.min_disparity)
    depth_msg = (
        float_image(depth_from_disparity(d, valid, dmsg.f, dmsg.t), dmsg.header) if depth else None
    )
    cloud = None
    if points:
        xyz = points_from_disparity(d, valid, geom, p.max_range)
        rgb = None
        if ENCODINGS.get(lmsg.encoding, (1,))[0] >= 3:
            rgb = image_to_numpy(lmsg)  # HxWx3 RGB, alpha dropped, BGR reordered
        cloud = point_cloud2(xyz, lmsg.header, rgb)
    return depth_msg, cloud


class StereoWideNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__("stereowide", **kwargs)
        for name, default in NodeParams().__dict__.items():
            desc, rng, ro = _PARAM_DOCS[name]
            d = ParameterDescriptor(description=desc, read_only=ro)
            if isinstance(rng, IntegerRange):
                d.integer_range = [rng]
            elif isinstance(rng, FloatingPointRange):
                d.floating_point_range = [rng]
            self.declare_parameter(name, default, d)
        self.params = NodeParams(**{k: self.get_parameter(k).value for k in NodeParams().__dict__})
        problem = self._check(self.params)
        if problem:
            raise ValueError(f"invalid parameter: {problem}")
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.matcher = self._load_matcher(self.params)

        self.sync = PairSynchronizer(self._sync_config(self.params))
        self._unmatched_before = (
            0  # images the synchronisers replaced by parameter changes had discarded
        )
        self.info = {"left": StampCache(20), "right": StampCache(20)}
        self.health = HealthMonitor(self.params.diagnostics_stall_seconds)
        self.frames_in = 0
        self.frames_out = 0
        self.dropped_stale = 0
        self.rejected: dict[str, int] = {}
        self.last_latency_s = float("nan")
        self.last_model_s = float("nan")
        self._log_times: dict[str, float] = {}
        self._warned: set[str] = set()
        self._cv = threading.Condition()
        self._pending = None
        self._stop = False

        qos_in = qos_profile_sensor_data
        ov = QoSOverridingOptions.with_default_policies()
        self.create_subscription(
            Image,
            "stereo/left/image_rect",
            lambda m: self._on_image("left", m),
            qos_in,
            qos_overriding_options=ov,
        )
        self.create_subscription(
            Image,
            "stereo/right/image_rect",
            lambda m: self._on_image("right", m),
            qos_in,
            qos_overriding_options=ov,
        )
        self.create_subscription(
            CameraInfo,
            "stereo/left/camera_info",
            lambda m: self._on_info("left", m),
            qos_in,
            qos_overriding_options=ov,
        )
        self.create_subscription(
            CameraInfo,
            "stereo/right/camera_info",
            lambda m: self._on_info("right", m),
            qos_in,
            qos_overriding_options=ov,
        )
        self.pub = self.create_publisher(
            DisparityImage, "stereo/disparity", QoSProfile(depth=10), qos_overriding_options=ov
        )
        self.pub_conf = self.create_publisher(
            Image, "stereo/disparity/confidence", QoSProfile(depth=10), qos_overriding_options=ov
        )
        self.pub_depth = self.create_publisher(
            Image, "stereo/depth", QoSProfile(depth=10), qos_overriding_options=ov
        )
        self.pub_points = self.create_publisher(
            PointCloud2, "stereo/points2", QoSProfile(depth=10), qos_overriding_options=ov
        )
        # diagnostic_updater's topic, absolute (aggregators listen there whatever the namespace)
        self.pub_diag = self.create_publisher(
            DiagnosticArray, "/diagnostics", QoSProfile(depth=10)
        )
        self._diag_info = {
            "device": str(self.matcher.device),
            "precision": self._precision(),
            "network": self.matcher.model.config.name,
        }
        self.create_timer(self.params.diagnostics_period_seconds, self._publish_diagnostics)
        self._worker = threading.Thread(
            target=self._work, name="stereowide-inference", daemon=True
        )
        self._worker.start()
        self.get_logger().info(
            f"ready: {self.matcher.model.config.name} on {self.matcher.device}, "
            f"D={self.params.max_disparity}, "
            f"{'approximate' if self.params.approximate_sync else 'exact'} sync; "
            f"in: {self.resolve_topic_name('stereo/left/image_rect')}, out: "
            f"{self.resolve_topic_name('stereo/disparity')}"
        )

    # ------------------------------------------------------------------ parameters
    @staticmethod
    def _sync_config(p: NodeParams) -> SyncConfig:
        return SyncConfig(
            p.approximate_sync,
            int(round(p.approximate_sync_tolerance_seconds * 1e9)),
            p.queue_size,
        )

    @staticmethod
    def _check(p: NodeParams) -> str | None:
        if p.device not in ("cpu", "cuda", "auto") and not (
            p.device.startswith("cuda:") and p.device[5:].isdigit()
        ):
            return f"device {p.device!r} is not one of cpu, cuda, cuda:N, auto"
        if p.approximate_sync and p.approximate_sync_tolerance_seconds <= 0:
            return "approximate_sync needs approximate_sync_tolerance_seconds > 0"
        if not math.isfinite(p.approximate_sync_tolerance_seconds) or not math.isfinite(
            p.confidence_threshold
        ):
            return "tolerance and confidence_threshold must be finite"
        if not (math.isfinite(p.max_range) and p.max_range >= 0):
            return "max_range must be a finite number >= 0 (0 = no limit)"
        if not (
            math.isfinite(p.diagnostics_period_seconds)
            and p.diagnostics_period_seconds > 0
            and math.isfinite(p.diagnostics_stall_seconds)
            and p.diagnostics_stall_seconds > 0
        ):
            return (
                "diagnostics_period_seconds and diagnostics_stall_seconds must be finite and > 0"
            )
        if p.refine not in REFINES:
            return f"refine {p.refine!r} is not one of {', '.join(REFINES)}"
        if p.precision not in PRECISIONS:
            return f"precision {p.precision!r} is not one of {', '.join(PRECISIONS)}"
        try:
            p.sgm_config()
        except ValueError as exc:
            return str(exc)
        return None

    def _on_set_parameters(self, params) -> SetParametersResult:
        changes = {}
        for prm in params:
            if prm.name not in _PARAM_DOCS:
                continue  # use_sim_time, qos overrides: rclpy's own
            default = getattr(NodeParams(), prm.name)
            v = prm.value
            if isinstance(default, float) and isinstance(v, int) and not isinstance(v, bool):
                v = float(v)
            if type(v) is not type(default):
                return SetParametersResult(
                    successful=False,
                    reason=(
                        f"{prm.name} must be {type(default).__name__}, got "
                        f"{type(prm.value).__name__}"
                    ),
                )
            changes[prm.name] = v
        new = replace(self.params, **changes)
        problem = self._check(new)
        if problem:
            return SetParametersResult(successful=False, reason=problem)
        if self._sync_config(new) != self._sync_config(self.params):
            old = self.sync
            self.sync = PairSynchronizer(self._sync_config(new))
            self._unmatched_before += old.dropped + sum(
                old.pending().values()
            )  # its queued images are lost
        self.health.stall_s = new.diagnostics_stall_seconds
        if (new.memory_budget_mb, new.precision) != (
            self.params.memory_budget_mb,
            self.params.precision,
        ):
            # the matcher reads its InferenceConfig once per frame: a swap applies to the next one
            self.matcher.inference = replace(
                self.matcher.inference,
                memory_budget_mb=new.memory_budget_mb,
                precision=new.precision,
            )
            self._diag_info["precision"] = self._precision(new)
        self.params = new  # one reference swap: the worker reads a consistent snapshot per frame
        return SetParametersResult(successful=True)

    def _load_matcher(self, p: NodeParams):
        from .matcher import StereoMatcher
        from .model.checkpoint import CheckpointError

        try:
            return StereoMatcher.from_checkpoint(p.weights or None, p.device, p.inference_config())
        except CheckpointError as exc:
            raise WeightsError(str(exc)) from exc

    # ------------------------------------------------------------------ intake (executor thread)
    def _on_info(self, side: str, msg: CameraInfo) -> None:
        if not valid_camera_info(msg):
            self.health.reject_info()
            self._reject(
                "camera_info",
                f"{side} camera_info ignored: projection P must have fx = P[0] != 0 and finite "
                "values",
            )
            return
        self.info[side].add(Time.from_msg(msg.header.stamp).nanoseconds, msg)

    def _on_image(self, side: str, msg: Image) -> None:
        self.frames_in += 1
        self.health.image(side)
        stamp = Time.from_msg(msg.header.stamp).nanoseconds
        for pair in self.sync.add(side, stamp, (msg, time.monotonic())):
            self.health.pair()
            with self._cv:
                if self._pending is not None:
                    self.dropped_stale += 1
                    self.health.stale_pair()
                    self._throttled(
                        "stale",
                        f"inference slower than input: dropped {self.dropped_stale} stale pair(s) "
                        "so far",
                    )
                self._pending = pair
                self._cv.notify()

    # ------------------------------------------------------------------ inference (worker thread)
    def _work(self) -> None:
        last_trim, dirty = time.monotonic(), False
        while True:
            with self._cv:
                while self._pending is None and not self._stop:
                    if not self._cv.wait(timeout=1.0) and dirty:
                        # idle for a second: give the last frames' freed memory back to the OS
                        _trim()
                        last_trim, dirty = time.monotonic(), False
                if self._stop:
                    return
                pair, self._pending = self._pending, None
            try:
                self._process(*pair)
            except ImageConversionError as exc:
                self.health.reject(exc.reason)
                self._reject("image", f"image pair skipped: {exc}")
            except Exception as exc:  # noqa: BLE001 - one bad frame must never stop the node
                self.health.reject(f"error {type(exc).__name__}")
                self._reject("error", f"frame skipped after {type(exc).__name__}: {exc}")
            dirty = True
            if (
                time.monotonic() - last_trim > 30.0
            ):  # under continuous load too, but rarely (it costs ~40 ms)
                _trim()
                last_trim, dirty = time.monotonic(), False

    def _process(self, left_item, right_item, stamp_ns: int) -> None:
        (lmsg, t_arrival), (rmsg, _) = left_item, right_item
        p = self.params
        calib = self._calibration(stamp_ns)
        msg, conf = compute_disparity_msg(self.matcher, lmsg, rmsg, calib, p, p.publish_confidence)
        self.last_model_s = sum(self.matcher.last_timings.values())
        self.pub.publish(msg)
        if conf is not None:
            self.pub_conf.publish(conf)
        self.frames_out += 1
        depth = cloud = None
        if p.publish_depth or p.publish_points:
            if calib.geometry is None:
                self._warn_once(
                    "no_geometry",
                    "publish_depth / publish_points: no usable camera_info pair (needs "
                    "P with fx, fy != 0 and a baseline P_r[3] != 0): nothing published on "
                    "stereo/depth "
                    "or stereo/points2 until there is one",
                )
            else:
                depth, cloud = compute_3d_msgs(
                    msg, lmsg, calib.geometry, p, p.publish_depth, p.publish_points
                )
                if depth is not None:
                    self.pub_depth.publish(depth)
                if cloud is not None:
                    self.pub_points.publish(cloud)
        self.last_latency_s = time.monotonic() - t_arrival
        self.health.output("disparity", self.last_model_s, self.last_latency_s)
        if depth is not None:
            self.health.output("depth")
        if cloud is not None:
            self.health.output("points")

    def _calibration(self, stamp_ns: int) -> Calibration:
        li, l_exact = self.info["left"].get(stamp_ns)
        ri, r_exact = self.info["right"].get(stamp_ns)
        if li is None or ri is None:
            self._warn_once(
                "no_info",
                "no valid camera_info on stereo/{left,right}/camera_info: publishing with f = t = "
                "0 "
                "(disparities are still correct; depth cannot be computed)",
            )
        elif not (l_exact and r_exact):
            self._warn_once(
                "inexact_info",
                "camera_info stamps do not match the images; using the nearest ones",
            )
        return Calibration.from_infos(li, ri)

    # ------------------------------------------------------------------ diagnostics
    def _precision(self, p: NodeParams | None = None) -> str:
        """What the features really run in: the parameter and, for auto, what it resolved to."""
        from .model.network import autocast_dtype

        p = p or self.params
        dtype = autocast_dtype(p.precision, self.matcher.device)
        used = (
            "fp32"
            if dtype is None
            else {"torch.bfloat16": "bf16", "torch.float16": "fp16"}[str(dtype)]
        )
        return used if p.precision == used else f"{p.precision} ({used})"

    def unmatched(self) -> int:
        return self._unmatched_before + self.sync.dropped

    def _publish_diagnostics(self) -> None:
        p = self.params
        info = dict(self._diag_info)
        info["sync"] = (
            f"approximate (message_filters ApproximateTime, max interval "
            f"{p.approximate_sync_tolerance_seconds:g} s, queue {p.queue_size})"
            if p.approximate_sync
            else f"exact (queue {p.queue_size})"
        )
        info["max_disparity"] = str(p.max_disparity)
        info["refine"] = p.refine
        info["images waiting for a partner"] = str(sum(self.sync.pending().values()))
        report = self.health.report(self.unmatched(), info)
        name = f"{self.get_fully_qualified_name()}: stereo matching"
        self.pub_diag.publish(
            diagnostic_array(report, name, info["device"], self.get_clock().now().to_msg())
        )

    # ------------------------------------------------------------------ logging
    def _throttled(self, key: str, text: str, period: float = 2.0) -> None:
        now = time.monotonic()
        if now - self._log_times.get(key, -1e9) >= period:
            self._log_times[key] = now
            self.get_logger().warning(text)

    def _reject(self, key: str, text: str) -> None:
        self.rejected[key] = self.rejected.get(key, 0) + 1
        self._throttled(
            f"reject:{key}:{text[:40]}", f"{text} [{self.rejected[key]} {key} rejection(s) so far]"
        )

    def _warn_once(self, key: str, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.get_logger().warning(text)

    def shutdown(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        self._worker.join(timeout=30.0)


@contextmanager
def ros_session(args=None, signal_handlers: bool = True):
    """``with ros_session(): ...`` - rclpy.init / try_shutdown (Jazzy's rclpy.init is not yet a
    context manager).  ``signal_handlers=False``: the caller handles SIGINT/SIGTERM itself."""
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(
        args=args, signal_handler_options=None if signal_handlers else SignalHandlerOptions.NO
    )
    try:
        yield
    finally:
        rclpy.try_shutdown()


def main(args=None) -> int:
    reuse_freed_memory()  # frame n + 1 reuses frame n's pages (memory.py)
    note = apply_dds_profile()
    # Our own SIGINT/SIGTERM handling: a flag checked by a spin loop that returns to Python every
    # 0.1 s, so shutdown is deterministic (rclpy's handler shuts the context down under the node,
    # /rosout and the frame in flight included) and a second Ctrl-C changes nothing.
    stop = threading.Event()
    with ros_session(args, signal_handlers=False):
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        try:
            node = StereoWideNode()
        except (WeightsError, ValueError) as exc:
            print(f"[stereowide] cannot start: {exc}", file=sys.stderr, flush=True)
            return 2
        node.get_logger().info(note)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        try:
            while not stop.is_set() and rclpy.ok():
                executor.spin_once(timeout_sec=0.1)
        except ExternalShutdownException:
            pass
        finally:
            node.get_logger().info(
                f"shutting down: {node.frames_out} disparity images published, "
                f"{node.dropped_stale} stale pairs dropped, rejected {node.rejected or 'none'}"
            )
            node.shutdown()
            executor.shutdown()
            node.destroy_node()
    return 0


if __name__ == "__main__":
    sys.exit(main())

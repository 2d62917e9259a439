"""The stereowide ROS 2 node: synchronized rectified stereo Images in, stereo_msgs/DisparityImage
out (and on request depth, an organised PointCloud2 and the confidence), health on /diagnostics.

    ros2 run stereowide_ros node [--ros-args -p max_disparity:=192 -r __ns:=/robot]
    ros2 run stereowide_ros node --lifecycle      # a managed node: configure, activate, ...

Behaves like stereo_image_proc's DisparityNode (topics, QoS, sync parameters, message fields).
The parameters and the computation of a frame are pipeline/pair.py's; this module is the ROS side:
subscriptions, synchronisation, the worker thread, publishers, runtime parameter changes and
diagnostics.  Intake (executor thread) never waits for inference (worker thread): the newest
complete pair is processed, older unprocessed pairs are dropped and counted.
"""

from __future__ import annotations

import functools
import gc
import re
import signal
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import replace

import rclpy
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.exceptions import InvalidParameterTypeException, ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from rclpy.qos_overriding_options import QoSOverridingOptions
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from stereo_msgs.msg import DisparityImage

from ..camera import calib_health
from .diagnostics import HealthMonitor, Report, diagnostic_array, diagnostic_status
from ..camera.compressed import decode_compressed
from ..camera.image_msgs import ImageConversionError, image_to_numpy, stamp_ns
from ..model.memory import give_back_freed_memory, reuse_freed_memory, single_arena, trim_due
from ..model.native import kernels as native_kernels
from ..model.trust import calibrated
from ..pipeline.params import PROFILE_NAMES, PROFILES, profile_defaults
from ..pipeline.rate import RateGovernor
from ..pipeline.pair import (
    BY_NAME,
    PARAMETERS,
    Calibration,
    NodeParams,
    cloud_due,
    ParamSpec,
    WeightsError,
    check_params,
    compute_3d_msgs,
    compute_disparity_msg,
    load_matcher,
    rectify_pair,
    valid_camera_info,
    with_values,
)
from ..camera.rectify import NO_INFO, RectifyCache
from .ros_env import apply_dds_profile
from ..camera.sync import PairSynchronizer, StampCache


def descriptor(spec: ParamSpec) -> ParameterDescriptor:
    """What ``ros2 param describe`` shows: the table's description, range and runtime flag."""
    text = spec.description + (f" ({spec.allowed()})" if spec.allowed() else "")
    d = ParameterDescriptor(description=text, read_only=not spec.runtime)
    if spec.range is not None:
        lo, hi, step = spec.range
        if spec.type is int:
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=int(step))]
        else:
            d.floating_point_range = [
                FloatingPointRange(from_value=float(lo), to_value=float(hi), step=float(step))
            ]
    return d


# how long a pair waits for the camera_info of its stamp when the cameras send one per image
INFO_WAIT_S = 0.2


def _ours(params) -> dict:
    """name -> value of the node's own parameters in a set (use_sim_time and the QoS overrides
    are rclpy's)."""
    return {prm.name: prm.value for prm in params if prm.name in BY_NAME}


class StereoCore:
    """The node's work, mixed into an rclpy Node: the plain node does every step at construction,
    the managed one each at its lifecycle transition (configure: parameters, model, kernels,
    /diagnostics, the inference thread; activate: the topics; deactivate: intake stopped, the
    pairs already taken computed and published; cleanup: the model freed)."""

    def _configure(self) -> None:
        """Everything but the topics; raises (ValueError, WeightsError, rclpy's
        ParameterException...) with the reason when the node cannot run."""
        # the profile first: its values are the other parameters' defaults, so that a parameter
        # given explicitly (-p, a params file) overrides it
        if not self.has_parameter("profile"):
            self.declare_parameter(
                "profile", BY_NAME["profile"].default, descriptor(BY_NAME["profile"])
            )
        base = profile_defaults(self.get_parameter("profile").value)
        for spec in PARAMETERS:
            # a re-configure keeps the parameters' current values (declared once per process)
            if not self.has_parameter(spec.name):
                self.declare_parameter(spec.name, getattr(base, spec.name), descriptor(spec))
        try:
            params = with_values(
                NodeParams(), {s.name: self.get_parameter(s.name).value for s in PARAMETERS}
            )
        except TypeError as exc:
            raise ValueError(f"invalid parameter: {exc}") from exc
        problem = check_params(params)
        if problem:
            raise ValueError(f"invalid parameter: {problem}")
        self.params = params
        # given with -p, a params file or the constructor's overrides: a profile switch by
        # target_rate_hz keeps them (rclpy keeps no public record of which were given)
        self._explicit = set(self._parameter_overrides)
        self.governor = (
            RateGovernor(params.target_rate_hz, PROFILE_NAMES)
            if params.target_rate_hz > 0 and "profile" not in self._explicit
            else None
        )
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._after_set_parameters)
        self._param_checks = True
        self.matcher = load_matcher(self.params)
        self._matchers = {self.params.weights: self.matcher}  # by weights: target_rate_hz's
        # which kernel each CPU stage runs; loading them now makes a bad STEREOWIDE_ISA a start
        # error and a slow fallback a warning before the first frame, not a silent slow robot
        self.kernels = native_kernels.in_use(
            self.matcher.device.type, self.matcher.inference.native_kernel
        )
        self._kernel_warnings = [k.warning() for k in self.kernels if k.fallback]

        self.sync = PairSynchronizer(self.params.sync_config())
        # images the synchronisers replaced by parameter changes had discarded
        self._unmatched_before = 0
        self.info = {"left": StampCache(20), "right": StampCache(20)}
        # did the last pair find camera_info of its own stamp (then the next one waits for its)
        self._info_per_frame = True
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
        self._pending = None  # (pair, the parameters in force when it was formed)
        self._in_progress = 0  # 1 while the worker computes a pair (the books' fourth term)
        self._stop = False
        self.rectify_cache = RectifyCache(4)  # worker thread only
        # (Misalignment or None, matches, check seconds, checks so far): one reference swap
        self._calib_check: tuple | None = None
        self._topic_subs: list = []
        self._output_pubs: list = []

        # diagnostic_updater's topic, absolute (aggregators listen there whatever the namespace)
        self.pub_diag = self.create_publisher(
            DiagnosticArray, "/diagnostics", QoSProfile(depth=10)
        )
        self._diag_info = {
            "profile": self.params.profile,
            "device": str(self.matcher.device),
            "precision": self._precision(),
            "network": self.matcher.model.config.name,
        }
        if self.governor is not None:
            self._diag_info["target rate"] = self.governor.describe()
        self._diag_info.update({f"{k.stage} kernel": k.describe() for k in self.kernels})
        for text in self._kernel_warnings:
            self.get_logger().warning(text)
        self._diag_timer = self.create_timer(
            self.params.diagnostics_period_seconds, self._publish_diagnostics
        )
        self._worker = threading.Thread(
            target=self._work, name="stereowide-inference", daemon=True
        )
        self._worker.start()

    def _confidence_kind(self) -> str:
        """What ``confidence`` (and ``confidence_threshold``) means with these weights."""
        if self.matcher is None:  # unconfigured (lifecycle): no network loaded
            return "no network loaded"
        t = self.matcher.trust
        if t is None:
            return "softmax probability of the chosen disparity (no trust model for these weights)"
        if not calibrated(True, self.params.refine):
            return "softmax probability of the chosen disparity (the trust model is SGM's)"
        return (
            f"calibrated P(within {t.meta.get('right_px', 3):g} px) "
            f"({t.meta.get('weights', '?')}, fitted on {t.meta.get('fitted_on', '?')})"
        )

    def _ready_line(self) -> str:
        has_trust = self.matcher.trust is not None
        calib = calibrated(has_trust, self.params.refine)
        return (
            f"ready: profile {self.params.profile}"
            f"{' (target_rate_hz: measuring)' if self.governor else ''}, "
            f"{self.matcher.model.config.name} on {self.matcher.device}, "
            f"D={self.params.max_disparity}, "
            f"confidence {'calibrated' if calib else 'softmax'} >= "
            f"{self.params.threshold(has_trust):g}, "
            f"{'approximate' if self.params.approximate_sync else 'exact'} sync; "
            f"in: {self.resolve_topic_name(self.image_topic)}, out: "
            f"{self.resolve_topic_name('stereo/disparity')}"
        )

    def _activate(self) -> None:
        """Publishers, then the subscriptions that feed them."""
        ov = QoSOverridingOptions.with_default_policies()
        out = QoSProfile(depth=10)
        self.pub = self.create_publisher(
            DisparityImage, "stereo/disparity", out, qos_overriding_options=ov
        )
        self.pub_conf = self.create_publisher(
            Image, "stereo/disparity/confidence", out, qos_overriding_options=ov
        )
        self.pub_depth = self.create_publisher(
            Image, "stereo/depth", out, qos_overriding_options=ov
        )
        self.pub_points = self.create_publisher(
            PointCloud2, "stereo/points2", out, qos_overriding_options=ov
        )
        self._output_pubs = [self.pub, self.pub_conf, self.pub_depth, self.pub_points]
        qos_in = qos_profile_sensor_data
        # image_transport's naming: the compressed stream of <topic> is <topic>/compressed
        compressed = self.params.input_transport == "compressed"
        image_type, suffix = (CompressedImage, "/compressed") if compressed else (Image, "")
        self.image_topic = "stereo/left/image_rect" + suffix
        inputs = [
            (image_type, f"stereo/{side}/image_rect{suffix}", self._on_image, side)
            for side in ("left", "right")
        ] + [
            (CameraInfo, f"stereo/{side}/camera_info", self._on_info, side)
            for side in ("left", "right")
        ]
        self._topic_subs = [
            self.create_subscription(
                typ,
                topic,
                lambda m, cb=cb, side=side: cb(side, m),
                qos_in,
                qos_overriding_options=ov,
            )
            for typ, topic, cb, side in inputs
        ]

    def _deactivate(self, timeout_s: float = 60.0) -> None:
        """Intake stopped, then the pair waiting and the one in progress computed and published
        (the books stay whole); the publishers go last."""
        for sub in self._topic_subs:
            self.destroy_subscription(sub)
        self._topic_subs = []
        end = time.monotonic() + timeout_s
        with self._cv:
            while (self._pending is not None or self._in_progress) and time.monotonic() < end:
                self._cv.wait(timeout=0.05)
            if self._pending is not None:  # a stuck frame: the waiting pair is dropped, counted
                self._pending = None
                self.dropped_stale += 1
                self.health.stale_pair()
        for pub in self._output_pubs:
            self.destroy_publisher(pub)
        self._output_pubs = []

    def _cleanup(self) -> None:
        """The inference thread stopped, /diagnostics and the parameter checks removed, the model
        and its memory freed; safe on a partly configured node (a configure that failed)."""
        self.shutdown()
        timer = getattr(self, "_diag_timer", None)
        if timer is not None:
            self.destroy_timer(timer)
            self._diag_timer = None
        pub = getattr(self, "pub_diag", None)
        if pub is not None:
            self.destroy_publisher(pub)
            self.pub_diag = None
        if getattr(self, "_param_checks", False):
            # unconfigured, a parameter may be set to anything its type allows: the next
            # configure checks the lot
            self.remove_on_set_parameters_callback(self._on_set_parameters)
            self.remove_post_set_parameters_callback(self._after_set_parameters)
            self._param_checks = False
        self.matcher = None
        self.kernels = []
        gc.collect()  # the network's tensors: the last references go with the matcher
        give_back_freed_memory()

    # ------------------------------------------------------------------ parameters
    def _on_set_parameters(self, params) -> SetParametersResult:
        """The check only: another callback may still refuse the set, so nothing changes here
        (_after_set_parameters applies it)."""
        try:
            new = with_values(self.params, _ours(params))
        except TypeError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        problem = check_params(new)
        if problem:
            return SetParametersResult(successful=False, reason=problem)
        return SetParametersResult(successful=True)

    def _after_set_parameters(self, params) -> None:
        mine = _ours(params)
        # under the lock a target_rate_hz switch takes: neither swap can undo the other's fields
        with self._cv:
            old_p = self.params
            new = with_values(old_p, mine)  # checked by _on_set_parameters
            self._explicit |= set(mine)
            if new.sync_config() != old_p.sync_config():
                old = self.sync
                self.sync = PairSynchronizer(new.sync_config())
                # its queued images are lost
                self._unmatched_before += old.dropped + sum(old.pending().values())
            self.health.stall_s = new.diagnostics_stall_seconds
            if new.precision != old_p.precision:
                # the worker applies it with the pairs that arrive from now on (_process)
                self._diag_info["precision"] = self._precision(new)
            # one reference swap: the worker reads a consistent snapshot per frame
            self.params = new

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
        self.info[side].add(stamp_ns(msg.header), msg)

    def _on_image(self, side: str, msg: Image | CompressedImage) -> None:
        self.frames_in += 1
        self.health.image(side)
        if isinstance(msg, CompressedImage):
            # decoded here, on the executor thread (OpenCV releases the GIL): the worker only
            # ever sees Images
            try:
                msg = decode_compressed(msg)
            except ImageConversionError as exc:
                self.health.reject_image(exc.reason)
                self._reject("compressed", f"{side} compressed image dropped: {exc}")
                return
        # not rclpy's Time, which refuses the negative seconds a message may carry
        stamp = stamp_ns(msg.header)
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
                # the parameters in force when the pair arrived are the ones it is computed with,
                # whatever changes while it waits
                self._pending = (pair, self.params)
                self._cv.notify_all()  # the worker, and a deactivate draining

    # ------------------------------------------------------------------ inference (worker thread)
    def _work(self) -> None:
        # give freed frame memory back to the OS when the stream stopped, or rarely under load
        # (memory.trim_due: the next frame faults it all in again)
        last_trim = last_end = time.monotonic()
        frames = 0
        while True:
            with self._cv:
                while self._pending is None and not self._stop:
                    now = time.monotonic()
                    if not self._cv.wait(timeout=1.0) and trim_due(
                        now - last_end, frames, now - last_trim
                    ):
                        give_back_freed_memory()
                        last_trim, frames = time.monotonic(), 0
                if self._stop:
                    return
                (pair, params), self._pending = self._pending, None
                self._in_progress = 1
            published = [False]  # set once the disparity went out: later errors are not rejections
            try:
                self._process(*pair, params, published)
            except ImageConversionError as exc:
                self.health.reject(exc.reason)
                self._reject("image", f"image pair skipped: {exc}")
            except Exception as exc:  # noqa: BLE001 - one bad frame must never stop the node
                if published[0]:
                    self.health.output_error(f"error {type(exc).__name__}")
                    self._reject("error", f"3D outputs skipped after {type(exc).__name__}: {exc}")
                else:
                    self.health.reject(f"error {type(exc).__name__}")
                    self._reject("error", f"frame skipped after {type(exc).__name__}: {exc}")
            finally:
                with self._cv:
                    self._in_progress = 0
                    self._cv.notify_all()  # a deactivate waits for this
            frames += 1
            last_end = time.monotonic()
            if trim_due(0.0, frames, last_end - last_trim):
                give_back_freed_memory()
                last_trim, frames = time.monotonic(), 0

    def _process(
        self, left_item, right_item, stamp_ns: int, p: NodeParams, published: list
    ) -> None:
        (lmsg, t_arrival), (rmsg, _) = left_item, right_item
        t_start = time.perf_counter()
        # the matcher of the pair's own parameters (a profile switch may have come after it)
        matcher = self._matchers.get(p.weights, self.matcher)
        inference = replace(
            matcher.inference,
            memory_budget_mb=p.memory_budget_mb,
            precision=p.precision,
            border_context=p.border_context,
        )
        if inference != matcher.inference:
            # the matcher reads its InferenceConfig once per frame (worker thread only)
            matcher.inference = inference
        li, ri = self._infos(stamp_ns, p.rectify)
        if p.rectify:
            lmsg, rmsg = rectify_pair(lmsg, rmsg, li, ri, self.rectify_cache)
        calib = Calibration.from_infos(li, ri)
        msg, conf = compute_disparity_msg(matcher, lmsg, rmsg, calib, p, p.publish_confidence)
        self.last_model_s = sum(matcher.last_timings.values())
        self.pub.publish(msg)
        self.frames_out += 1
        published[0] = True
        self.last_latency_s = time.monotonic() - t_arrival
        self.health.output("disparity", self.last_model_s, self.last_latency_s)
        if conf is not None:
            self.pub_conf.publish(conf)
            self.health.output("confidence")
        depth = cloud = None
        points = p.publish_points and cloud_due(self.frames_out - 1, p)
        if p.publish_depth or points:
            if calib.geometry is None:
                self._warn_once(
                    "no_geometry",
                    "publish_depth / publish_points: no usable camera_info pair (needs "
                    "P with fx, fy != 0 and a baseline P_r[3] != 0): nothing published on "
                    "stereo/depth or stereo/points2 until there is one",
                )
            else:
                depth, cloud = compute_3d_msgs(
                    msg, lmsg, calib.geometry, p, p.publish_depth, points
                )
                if depth is not None:
                    self.pub_depth.publish(depth)
                if cloud is not None:
                    self.pub_points.publish(cloud)
        if depth is not None:
            self.health.output("depth")
        if cloud is not None:
            self.health.output("points")
        if self.governor is not None:
            self._govern(time.perf_counter() - t_start)
        if p.calibration_check_period and (self.frames_out - 1) % p.calibration_check_period == 0:
            self._check_calibration(lmsg, rmsg, p.max_disparity)

    def _govern(self, seconds: float) -> None:
        """target_rate_hz (worker thread): one more frame time for the governor; switch the
        profile's own parameters (those not given explicitly) and network when it says so."""
        g = self.governor
        # logged when the state changes, not each time the watched median moves
        before, left = (g.profile, g.chosen, g.holds()), g.profile
        name = g.frame(seconds)
        if name is not None:
            base = profile_defaults(name)
            owned = set().union(*(PROFILES[n] for n in PROFILE_NAMES)) - self._explicit
            with self._cv:  # against a parameter set on the executor thread meanwhile
                new = replace(self.params, profile=name, **{k: getattr(base, k) for k in owned})
                if new.weights not in self._matchers:
                    self._matchers[new.weights] = load_matcher(new)
                self.matcher = self._matchers[new.weights]
                self.params = new
            self._diag_info["profile"] = name
            self._diag_info["network"] = self.matcher.model.config.name
            self.get_logger().info(
                f"target_rate_hz {g.target_hz:g}: {left} ran at {g.measured_hz:.1f} Hz, too "
                f"slow; measuring {name}"
            )
        self._diag_info["target rate"] = g.describe()
        if g.chosen and (g.profile, g.chosen, g.holds()) != before and name is None:
            log = self.get_logger().info if g.holds() else self.get_logger().warning
            log(f"target_rate_hz: {g.describe()}")

    def _check_calibration(self, lmsg: Image, rmsg: Image, max_disparity: int) -> None:
        """After the frame's outputs went out: the vertical misalignment of the (rectified)
        pair, for the calibration status of /diagnostics."""
        t0 = time.perf_counter()
        m, n = calib_health.estimate(image_to_numpy(lmsg), image_to_numpy(rmsg), max_disparity)
        checks = (self._calib_check[3] if self._calib_check else 0) + 1
        self._calib_check = (m, n, time.perf_counter() - t0, checks)

    def _infos(self, stamp_ns: int, rectify: bool):
        """The (left, right) camera_info for a pair stamped ``stamp_ns`` (None: none yet);
        without one, rectification cannot run (the pair is rejected), plain matching publishes
        f = t = 0."""
        if self._info_per_frame:
            # the driver stamps a camera_info per image, but it travels on its own topic and may
            # arrive after the pair: wait briefly for it rather than take the previous frame's
            # (a focal length or baseline change would be published one frame late)
            deadline = time.monotonic() + INFO_WAIT_S
            for side in ("left", "right"):
                self.info[side].wait_for(stamp_ns, max(0.0, deadline - time.monotonic()))
        li, l_exact = self.info["left"].get(stamp_ns)
        ri, r_exact = self.info["right"].get(stamp_ns)
        self._info_per_frame = l_exact and r_exact
        if li is None or ri is None:
            if rectify:
                self._warn_once(
                    "no_info_rectify",
                    "rectify: no valid camera_info on stereo/{left,right}/camera_info: pairs are "
                    "rejected until both cameras have one (images are never rectified by guess)",
                )
                raise ImageConversionError(
                    "rectify: no camera_info for the pair's cameras yet", NO_INFO
                )
            self._warn_once(
                "no_info",
                "no valid camera_info on stereo/{left,right}/camera_info: publishing with "
                "f = t = 0 (disparities are still correct; depth cannot be computed)",
            )
        elif not (l_exact and r_exact):
            self._warn_once(
                "inexact_info",
                "camera_info stamps do not match the images; using the nearest ones",
            )
        return li, ri

    # ------------------------------------------------------------------ diagnostics
    def _precision(self, p: NodeParams | None = None) -> str:
        """What the network really runs in: the parameter and, for auto, what it resolved to
        (int16: fp32 features, the learned correlation's kernel in int16; bf16+int16: bf16
        features, the int16 correlation on their fp32 upcast)."""
        from ..model.network import arithmetic

        p = p or self.params
        m = self.matcher
        used = arithmetic(
            p.precision, m.device, m.inference.native_kernel, m.model.corr is not None
        )
        return used if p.precision == used else f"{p.precision} ({used})"

    def unmatched(self) -> int:
        return self._unmatched_before + self.sync.dropped

    def _publish_diagnostics(self) -> None:
        p = self.params
        info = dict(self._diag_info)
        # each time: refine and (through target_rate_hz) the weights change while the node runs
        info["confidence"] = self._confidence_kind()
        info["sync"] = (
            f"approximate (message_filters ApproximateTime, max interval "
            f"{p.approximate_sync_tolerance_seconds:g} s, queue {p.queue_size})"
            if p.approximate_sync
            else f"exact (queue {p.queue_size})"
        )
        info["max_disparity"] = str(p.max_disparity)
        info["refine"] = p.refine
        info["input transport"] = p.input_transport
        info["rectify"] = "on" if p.rectify else "off"
        info["rectification maps built"] = str(self.rectify_cache.builds)
        info["images waiting for a partner"] = str(sum(self.sync.pending().values()))
        with self._cv:
            # pairs matched = disparity published + stale + rejected + these (the books)
            info["pairs waiting or in progress"] = str(
                (self._pending is not None) + self._in_progress
            )
        report = self.health.report(
            self.unmatched(), info, degraded="; ".join(self._kernel_warnings)
        )
        name = f"{self.get_fully_qualified_name()}: stereo matching"
        arr = diagnostic_array(report, name, info["device"], self.get_clock().now().to_msg())
        if p.calibration_check_period:
            arr.status.append(
                diagnostic_status(
                    self._calibration_report(p.calibration_check_period),
                    f"{self.get_fully_qualified_name()}: stereo calibration",
                    info["device"],
                )
            )
        self.pub_diag.publish(arr)

    def _calibration_report(self, period: int) -> Report:
        check = self._calib_check
        m, n, seconds, checks = check if check is not None else (None, 0, float("nan"), 0)
        level, text = calib_health.assess(m, n)
        fmt = lambda v: f"{v:.3f}" if m is not None else "nan"  # noqa: E731
        values = [
            ("vertical misalignment (px)", fmt(m.median_abs_dy if m else 0.0)),
            ("vertical offset median (px)", fmt(m.median_dy if m else 0.0)),
            ("vertical offset spread (px)", fmt(m.spread if m else 0.0)),
            ("matches", str(n)),
            ("checks", str(checks)),
            ("check time (ms)", f"{seconds * 1e3:.1f}"),
            ("frames between checks", str(period)),
        ]
        return Report(level, text, values)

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
        """The inference thread stopped after its frame in progress (nothing if never started)."""
        worker = getattr(self, "_worker", None)
        if worker is None:
            return
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        worker.join(timeout=30.0)
        self._worker = None


class StereoWideNode(StereoCore, Node):
    """The plain node: configured and active from construction to shutdown."""

    def __init__(self, **kwargs) -> None:
        super().__init__("stereowide", **kwargs)
        self._configure()
        self._activate()
        self.get_logger().info(self._ready_line())


def _logged(transition):
    """rclpy turns an exception in a transition callback into ERROR without a word: say why."""

    @functools.wraps(transition)
    def run(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            return transition(self, state)
        except Exception as exc:  # noqa: BLE001 - logged, then rclpy's ERROR path (on_error)
            name = transition.__name__.removeprefix("on_")
            self.get_logger().error(f"{name} failed: {type(exc).__name__}: {exc}")
            return TransitionCallbackReturn.ERROR

    return run


class StereoWideLifecycleNode(StereoCore, LifecycleNode):
    """``--lifecycle``: the managed node (REP / ros2 lifecycle). It starts unconfigured; each
    transition does its part of StereoCore and answers SUCCESS, or FAILURE with the reason in the
    log (a configure that fails leaves it unconfigured). ``finalized`` once shut down."""

    def __init__(self, **kwargs) -> None:
        super().__init__("stereowide", **kwargs)
        self._configured = self._active = self.finalized = False
        # what the exit line reports when the node was never configured
        self.frames_out = self.dropped_stale = 0
        self.rejected: dict[str, int] = {}

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        t0 = time.monotonic()
        try:
            self._configure()
        except Exception as exc:  # noqa: BLE001 - any reason is FAILURE, said, and unconfigured
            self.get_logger().error(f"configure failed: {exc}")
            self._cleanup()
            return TransitionCallbackReturn.FAILURE
        self._configured = True
        self.get_logger().info(
            f"configured in {time.monotonic() - t0:.1f} s: {self.matcher.model.config.name} on "
            f"{self.matcher.device}"
        )
        return TransitionCallbackReturn.SUCCESS

    @_logged
    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._activate()
        self._active = True
        self.get_logger().info(self._ready_line())
        return TransitionCallbackReturn.SUCCESS

    @_logged
    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._deactivate()
        self._active = False
        self.get_logger().info(
            f"inactive: {self.frames_out} disparity images published so far, intake stopped"
        )
        return TransitionCallbackReturn.SUCCESS

    @_logged
    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._cleanup()
        self._configured = False
        self.get_logger().info("unconfigured: model freed")
        return TransitionCallbackReturn.SUCCESS

    def _tear_down(self) -> None:
        """Back to unconfigured from wherever the node is (a partial configure included)."""
        if self._active:
            self._deactivate()
        self._cleanup()
        self._configured = self._active = False

    @_logged
    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._tear_down()
        self.finalized = True
        return TransitionCallbackReturn.SUCCESS

    @_logged
    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._tear_down()
        return TransitionCallbackReturn.SUCCESS


class StartError(RuntimeError):
    """rclpy could not start with the given arguments."""


@contextmanager
def ros_session(args=None, signal_handlers: bool = True):
    """``with ros_session(): ...`` - rclpy.init / try_shutdown (Jazzy's rclpy.init is not yet a
    context manager).  ``signal_handlers=False``: the caller handles SIGINT/SIGTERM itself."""
    from rclpy.signals import SignalHandlerOptions

    from rclpy._rclpy_pybind11 import RCLError

    try:
        rclpy.init(
            args=args, signal_handler_options=None if signal_handlers else SignalHandlerOptions.NO
        )
    except RCLError as exc:  # the ROS arguments: an unreadable --params-file, a bad remap
        raise StartError(f"ROS arguments refused: {exc}") from exc
    try:
        yield
    finally:
        rclpy.try_shutdown()


LIFECYCLE_FLAG = "--lifecycle"


def split_node_args(argv: list[str]) -> tuple[bool, list[str]]:
    """(--lifecycle given, the arguments for rclpy): the flag counts only before ``--ros-args``
    (after it everything is rclpy's)."""
    end = argv.index("--ros-args") if "--ros-args" in argv else len(argv)
    own = [a for a in argv[1:end] if a == LIFECYCLE_FLAG]
    rest = argv[:1] + [a for a in argv[1:end] if a != LIFECYCLE_FLAG] + argv[end:]
    return bool(own), rest


def main(args=None) -> int:
    lifecycle, args = split_node_args(list(sys.argv if args is None else args))
    tuned = reuse_freed_memory()  # frame n + 1 reuses frame n's pages (memory.py)
    note = apply_dds_profile()
    # Our own SIGINT/SIGTERM handling: a flag checked by a spin loop that returns to Python every
    # 0.1 s, so shutdown is deterministic (rclpy's handler shuts the context down under the node,
    # /rosout and the frame in flight included) and a second Ctrl-C changes nothing.
    stop = threading.Event()
    try:
        with ros_session(args, signal_handlers=False):
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: stop.set())
            try:
                node = StereoWideLifecycleNode() if lifecycle else StereoWideNode()
            except (WeightsError, ValueError, ParameterException) as exc:
                # rclpy's ParameterException: a -p value of the wrong type or outside its range
                given = re.search(
                    r"to '(-?\d+)' of type 'INTEGER', expecting type '\w*\.?DOUBLE", str(exc)
                )
                hint = (
                    f" (a double parameter wants a decimal point: {given[1]}.0, not {given[1]})"
                    if isinstance(exc, InvalidParameterTypeException) and given
                    else ""
                )
                print(f"[stereowide] cannot start: {exc}{hint}", file=sys.stderr, flush=True)
                return 2
            node.get_logger().info(note)
            if tuned and not single_arena():
                node.get_logger().warning(
                    "MALLOC_ARENA_MAX is not 1: the inference thread page-faults its frame "
                    "memory in again on every frame (~0.5 s at KITTI size); `ros2 run "
                    "stereowide_ros node` sets it, or export MALLOC_ARENA_MAX=1 before starting "
                    "the node"
                )
            executor = SingleThreadedExecutor()
            executor.add_node(node)
            try:
                while not stop.is_set() and rclpy.ok():
                    executor.spin_once(timeout_sec=0.1)
                    if getattr(node, "finalized", False):
                        # shut down through its lifecycle: answer the transition, then exit
                        end = time.monotonic() + 0.5
                        while time.monotonic() < end:
                            executor.spin_once(timeout_sec=0.05)
                        break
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
    except StartError as exc:
        print(f"[stereowide] cannot start: {exc}", file=sys.stderr, flush=True)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Test helpers: the installed node executable as a real process, and an rclpy driver node that
plays camera driver / consumer over real DDS."""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import rclpy
from ament_index_python.packages import get_package_prefix
from builtin_interfaces.msg import Time as TimeMsg
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from stereo_msgs.msg import DisparityImage

from stereowide_ros.image_msgs import numpy_to_image

FX, CX, CY, BASELINE = 400.0, 48.0, 32.0, 0.12


def node_executable() -> str:
    exe = Path(get_package_prefix("stereowide_ros")) / "lib" / "stereowide_ros" / "node"
    assert exe.is_file() and os.access(exe, os.X_OK), f"not installed where ros2 run looks: {exe}"
    return str(exe)


class NodeProcess:
    """``with NodeProcess({'max_disparity': 32}) as node:`` - the real executable, output
    captured."""

    def __init__(
        self,
        params: dict,
        ns: str | None = None,
        env: dict | None = None,
        args: list[str] | None = None,
    ) -> None:
        cmd = [node_executable(), "--ros-args"]
        for k, v in params.items():
            v = str(v).lower() if isinstance(v, bool) else v
            cmd += ["-p", f"{k}:={v}"]
        if ns:
            cmd += ["-r", f"__ns:={ns}"]
        cmd += args or []
        self.cmd = cmd
        # the node applies its own shipped DDS profile unless a test hands it one explicitly
        base = {k: v for k, v in os.environ.items() if k != "FASTRTPS_DEFAULT_PROFILES_FILE"}
        self.env = {**base, **(env or {}), "PYTHONUNBUFFERED": "1"}
        self.lines: list[str] = []
        self.proc: subprocess.Popen | None = None

    def __enter__(self) -> "NodeProcess":
        self.proc = subprocess.Popen(
            self.cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=self.env
        )
        threading.Thread(target=self._read, daemon=True).start()
        return self

    def _read(self) -> None:
        assert self.proc and self.proc.stdout
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())

    @property
    def output(self) -> str:
        return "\n".join(self.lines)

    def wait_for_output(self, text: str, timeout: float = 60.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if text in self.output:
                return True
            if self.proc.poll() is not None:
                time.sleep(0.2)
                return text in self.output
            time.sleep(0.1)
        return False

    def stop(self, sig: int = signal.SIGINT, timeout: float = 45.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        time.sleep(0.1)
        return self.proc.returncode

    def __exit__(self, *exc) -> None:
        self.stop()


def stamp(sec: int, nanosec: int = 0) -> TimeMsg:
    return TimeMsg(sec=sec, nanosec=nanosec)


def camera_info(
    st: TimeMsg, width: int, height: int, right: bool, frame: str = "cam", cx: float = CX
) -> CameraInfo:
    m = CameraInfo()
    m.header.stamp, m.header.frame_id = st, frame
    m.width, m.height = width, height
    m.k = [FX, 0.0, cx, 0.0, FX, CY, 0.0, 0.0, 1.0]
    m.p = [FX, 0.0, cx, -FX * BASELINE if right else 0.0, 0.0, FX, CY, 0.0, 0.0, 0.0, 1.0, 0.0]
    return m


class Driver:
    """Publishes stereo input and collects the node's output, spinning in a background thread."""

    def __init__(
        self,
        ns: str = "",
        reliable_input: bool = True,
        name: str = "test_driver",
        best_effort_output: bool = False,
    ) -> None:
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node(name, context=self.ctx, namespace=ns or "/")
        qos = QoSProfile(depth=10) if reliable_input else qos_profile_sensor_data
        if not reliable_input:
            qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
        p = lambda t, typ: self.node.create_publisher(typ, t, qos)  # noqa: E731
        self.left, self.right = (
            p("stereo/left/image_rect", Image),
            p("stereo/right/image_rect", Image),
        )
        self.left_info, self.right_info = (
            p("stereo/left/camera_info", CameraInfo),
            p("stereo/right/camera_info", CameraInfo),
        )
        self.received: list[DisparityImage] = []
        self.confidence: list[Image] = []
        out_qos = qos_profile_sensor_data if best_effort_output else QoSProfile(depth=50)
        self.node.create_subscription(
            DisparityImage, "stereo/disparity", self.received.append, out_qos
        )
        self.node.create_subscription(
            Image, "stereo/disparity/confidence", self.confidence.append, QoSProfile(depth=50)
        )
        self.depth: list[Image] = []
        self.points: list[PointCloud2] = []
        self.diagnostics: list[DiagnosticArray] = []
        self.node.create_subscription(
            Image, "stereo/depth", self.depth.append, QoSProfile(depth=50)
        )
        self.node.create_subscription(
            PointCloud2, "stereo/points2", self.points.append, QoSProfile(depth=50)
        )
        self.node.create_subscription(
            DiagnosticArray, "/diagnostics", self.diagnostics.append, QoSProfile(depth=50)
        )
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self.executor.spin, daemon=True)
        self._thread.start()

    def wait_for_node(self, timeout: float = 60.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if (
                self.left.get_subscription_count()
                and self.right.get_subscription_count()
                and self.node.count_publishers("stereo/disparity")
            ):
                time.sleep(0.3)
                return
            time.sleep(0.1)
        raise TimeoutError("the node never subscribed to the input topics")

    def publish_pair(
        self,
        left: np.ndarray,
        right: np.ndarray,
        st: TimeMsg,
        encoding: str = "mono8",
        right_stamp: TimeMsg | None = None,
        info: bool = True,
        right_cx: float = CX,
    ) -> None:
        h, w = left.shape[:2]
        rs = right_stamp or st
        if info:
            self.left_info.publish(camera_info(st, w, h, False))
            self.right_info.publish(camera_info(rs, w, h, True, cx=right_cx))
            time.sleep(0.02)
        lm = numpy_to_image(left, encoding)
        rm = numpy_to_image(right, encoding)
        lm.header.stamp, lm.header.frame_id = st, "cam_left_optical"
        rm.header.stamp, rm.header.frame_id = rs, "cam_right_optical"
        self.left.publish(lm)
        self.right.publish(rm)

    def wait_for(self, n: int, timeout: float = 60.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if len(self.received) >= n:
                return True
            time.sleep(0.05)
        return len(self.received) >= n

    def publish_image(
        self, side: str, img: np.ndarray, st: TimeMsg, encoding: str = "mono8"
    ) -> None:
        """One image on one side (no camera_info): for sync tests."""
        m = numpy_to_image(img, encoding)
        m.header.stamp, m.header.frame_id = st, f"cam_{side}_optical"
        (self.left if side == "left" else self.right).publish(m)

    def wait_until(self, pred, timeout: float = 30.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred():
                return True
            time.sleep(0.05)
        return bool(pred())

    def status(self, name_contains: str):
        """The newest DiagnosticStatus whose name contains ``name_contains`` (None if none yet)."""
        for arr in reversed(list(self.diagnostics)):
            for st in arr.status:
                if name_contains in st.name:
                    return st
        return None

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


def param_value(value) -> ParameterValue:
    """A Python value as the ParameterValue of its ROS type (bool, int, float, str)."""
    if isinstance(value, bool):
        return ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=value)
    if isinstance(value, int):
        return ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=value)
    if isinstance(value, float):
        return ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
    return ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value)


class ParamClient:
    """``ParamClient(driver, "/ns/stereowide").set(max_disparity=8)`` - the node's set_parameters
    service; returns one SetParametersResult per parameter (the node applies them one by one)."""

    def __init__(self, driver: "Driver", node_name: str) -> None:
        self.cli = driver.node.create_client(SetParameters, f"{node_name}/set_parameters")
        assert self.cli.wait_for_service(timeout_sec=20)

    def set(self, **params):
        req = SetParameters.Request(
            parameters=[
                Parameter(name=k, value=v if isinstance(v, ParameterValue) else param_value(v))
                for k, v in params.items()
            ]
        )
        fut = self.cli.call_async(req)
        end = time.monotonic() + 20
        while not fut.done() and time.monotonic() < end:
            time.sleep(0.05)
        assert fut.done()
        return fut.result().results


def disparity_array(msg: DisparityImage) -> np.ndarray:
    im = msg.image
    assert im.encoding == "32FC1"
    return np.frombuffer(im.data, dtype="<f4").reshape(im.height, im.step // 4)[:, : im.width]

"""Test helpers over the package's own node_process.py (the installed node as a real process, an
rclpy client over real DDS): the driver that plays camera and consumer, camera_info, parameter
calls."""

from __future__ import annotations

import time

import numpy as np
from builtin_interfaces.msg import Time as TimeMsg
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from stereo_msgs.msg import DisparityImage

from stereowide_ros.camera.image_msgs import numpy_to_image
from stereowide_ros.ros.node_process import NodeProcess, StereoClient  # noqa: F401 - NodeProcess for the tests

FX, CX, CY, BASELINE = 400.0, 48.0, 32.0, 0.12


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


class Driver(StereoClient):
    """Publishes stereo input and collects the node's output, spinning in a background thread."""

    def __init__(
        self,
        ns: str = "",
        reliable_input: bool = True,
        name: str = "test_driver",
        best_effort_output: bool = False,
    ) -> None:
        qos = (
            QoSProfile(depth=10)
            if reliable_input
            else QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
        )
        super().__init__(name, ns=ns, input_qos=qos)
        self.left, self.right = self.pub["left/image_rect"], self.pub["right/image_rect"]
        self.left_info = self.pub["left/camera_info"]
        self.right_info = self.pub["right/camera_info"]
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
        self.start_spinning()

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


def colour_pair(left: np.ndarray, right: np.ndarray) -> list[np.ndarray]:
    """A colour version of a gray pair whose three channels differ (so an RGB/BGR mix-up shows)."""
    rng = np.random.default_rng(3)
    gains = rng.uniform(0.4, 1.0, 3)
    return [
        np.clip(im[..., None] * gains[None, None, :] + rng.integers(0, 40, 3), 0, 255).astype(
            np.uint8
        )
        for im in (left, right)
    ]


def disparity_array(msg: DisparityImage) -> np.ndarray:
    im = msg.image
    assert im.encoding == "32FC1"
    return np.frombuffer(im.data, dtype="<f4").reshape(im.height, im.step // 4)[:, : im.width]

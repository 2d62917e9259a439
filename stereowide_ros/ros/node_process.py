"""The installed node as a child process, and an rclpy client that plays camera driver and
consumer over real DDS: what the demo, the tests and the benchmarks drive the node with."""

from __future__ import annotations

import os
import signal
import subprocess
import tempfile
import threading
import time
from pathlib import Path

from .ros_env import PROFILE_ENV, node_executable


class NodeProcess:
    """``with NodeProcess({'max_disparity': 32}) as node:`` - the executable ``ros2 run
    stereowide_ros node`` runs, parameters as ``--ros-args -p``, output in a log file (a pipe
    nobody drains could block the node).

    The child inherits ``os.environ`` (call ros_env.use_local_discovery first) except a Fast DDS
    profile, so that the node applies its own shipped one, unless ``profile_from_env`` or ``env``
    hands it one.  ``node_args``: the node's own flags (``["--lifecycle"]``)."""

    def __init__(
        self,
        params: dict[str, object],
        ns: str | None = None,
        env: dict[str, str] | None = None,
        args: list[str] | None = None,
        log_path: Path | None = None,
        exe: Path | None = None,
        profile_from_env: bool = False,
        cwd: Path | None = None,
        node_args: list[str] | None = None,
    ) -> None:
        self.cwd = cwd
        # node_args (``--lifecycle``) are the node's own: before --ros-args, which rclpy reads
        self.cmd = [str(exe or node_executable()), *(node_args or []), "--ros-args"]
        for k, v in params.items():
            self.cmd += ["-p", f"{k}:={str(v).lower() if isinstance(v, bool) else v}"]
        if ns:
            self.cmd += ["-r", f"__ns:={ns}"]
        self.cmd += args or []
        base = dict(os.environ)
        if not profile_from_env:
            base.pop(PROFILE_ENV, None)
        self.env = {**base, **(env or {}), "PYTHONUNBUFFERED": "1"}
        self._own_log = log_path is None
        self._final_output: str | None = None
        if log_path is None:
            fd, name = tempfile.mkstemp(prefix="stereowide-node-", suffix=".log")
            os.close(fd)
            log_path = Path(name)
        self.log_path = log_path
        self.proc: subprocess.Popen | None = None
        self._log = None

    def start(self) -> "NodeProcess":
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(
            self.cmd, stdout=self._log, stderr=subprocess.STDOUT, env=self.env, cwd=self.cwd
        )
        return self

    def __enter__(self) -> "NodeProcess":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    @property
    def output(self) -> str:
        """Everything the node printed so far."""
        if self._final_output is not None:
            return self._final_output
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def wait_for_output(self, text: str, timeout: float = 60.0) -> bool:
        """True once ``text`` is in the output; False after ``timeout`` or when the node exited
        without printing it."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if text in self.output:
                return True
            if not self.alive():
                time.sleep(0.2)
                return text in self.output
            time.sleep(0.1)
        return False

    def stop(
        self, sig: int = signal.SIGINT, timeout: float = 45.0, maybe_signalled: bool = False
    ) -> int | None:
        """``sig`` (SIGINT: the node's clean shutdown), then SIGKILL if it does not exit in time;
        the exit code.  After a Ctrl-C the terminal has already sent the node its SIGINT: a second
        one would interrupt its shutdown (it waits for the frame in progress), so with
        ``maybe_signalled`` first look whether it is shutting down."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            if not (maybe_signalled and self._shutting_down(1.5)):
                self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self._log is not None:
            self._log.close()
            self._log = None
        if self._own_log:  # a temporary log: keep its text, not the file
            self._final_output = self.output
            self.log_path.unlink(missing_ok=True)
        return self.proc.returncode

    def _shutting_down(self, within_s: float) -> bool:
        end = time.monotonic() + within_s
        while True:
            if "shutting down:" in self.output or self.proc.poll() is not None:
                return True
            if time.monotonic() >= end:
                return False
            time.sleep(0.1)


class StereoClient:
    """An rclpy node in its own context, spinning in a background thread, with publishers on the
    node's four input topics (``self.pub``: left / right image_rect and camera_info)."""

    def __init__(
        self,
        name: str,
        ns: str = "",
        input_qos=None,
        signal_handlers: bool = True,
    ) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile
        from rclpy.signals import SignalHandlerOptions
        from sensor_msgs.msg import CameraInfo, Image

        self.ctx = rclpy.Context()
        # signal_handlers=False: rclpy's SIGINT handler would shut the context down under a
        # waiting caller; Ctrl-C then stays a KeyboardInterrupt and the caller's cleanup runs
        rclpy.init(
            context=self.ctx,
            signal_handler_options=None if signal_handlers else SignalHandlerOptions.NO,
        )
        self.node = rclpy.create_node(name, context=self.ctx, namespace=ns or "/")
        qos = input_qos if input_qos is not None else QoSProfile(depth=10)
        self.pub = {
            key: self.node.create_publisher(typ, f"stereo/{key}", qos)
            for key, typ in (
                ("left/image_rect", Image),
                ("right/image_rect", Image),
                ("left/camera_info", CameraInfo),
                ("right/camera_info", CameraInfo),
            )
        }
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self._thread: threading.Thread | None = None

    def start_spinning(self) -> None:
        """After the subclass created its subscriptions."""
        self._thread = threading.Thread(
            target=self.executor.spin, name=f"{self.node.get_name()}-spin", daemon=True
        )
        self._thread.start()

    def node_ready(self) -> bool:
        """The node subscribes to both images and publishes disparities."""
        return bool(
            self.pub["left/image_rect"].get_subscription_count()
            and self.pub["right/image_rect"].get_subscription_count()
            and self.node.count_publishers("stereo/disparity")
        )

    def wait_for_node(self, timeout: float = 60.0, node: NodeProcess | None = None) -> None:
        """Until node_ready (then a moment for the remaining endpoint matches); RuntimeError when
        ``node`` exited or after ``timeout``, with its log."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if node is not None and not node.alive():
                raise RuntimeError(
                    f"the node exited with code {node.proc.returncode}:\n{node.output[-3000:]}"
                )
            if self.node_ready():
                time.sleep(0.4)
                return
            time.sleep(0.1)
        log = f":\n{node.output[-3000:]}" if node is not None else ""
        raise TimeoutError(f"the node did not subscribe within {timeout:g} s{log}")

    def close(self) -> None:
        import rclpy

        self.executor.shutdown()
        # the spin thread must have left rcl before the node and context go: a daemon thread
        # still inside a wait when the interpreter exits can abort it (std::terminate)
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


class LifecycleSupervisor:
    """The lifecycle_msgs services of a managed node (``--lifecycle``), called from a
    StereoClient's node (it spins in its own thread): what a launch system or nav2's lifecycle
    manager does, for the tests and benchmarks."""

    # lifecycle_msgs/Transition ids by label (ChangeState takes either)
    TRANSITIONS = {
        "configure": 1,
        "cleanup": 2,
        "activate": 3,
        "deactivate": 4,
        "unconfigured_shutdown": 5,
        "inactive_shutdown": 6,
        "active_shutdown": 7,
    }

    def __init__(self, client: StereoClient, node_name: str) -> None:
        from lifecycle_msgs.srv import ChangeState, GetState

        self._change = client.node.create_client(ChangeState, f"{node_name}/change_state")
        self._get = client.node.create_client(GetState, f"{node_name}/get_state")

    def wait_for_services(self, timeout: float = 60.0) -> bool:
        return self._change.wait_for_service(timeout_sec=timeout) and self._get.wait_for_service(
            timeout_sec=timeout
        )

    @staticmethod
    def _call(cli, req, timeout: float):
        fut = cli.call_async(req)
        end = time.monotonic() + timeout
        while not fut.done() and time.monotonic() < end:
            time.sleep(0.005)
        if not fut.done():
            cli.remove_pending_request(fut)
            raise TimeoutError(f"{cli.srv_name}: no answer within {timeout:g} s")
        return fut.result()

    def transition(self, label: str, timeout: float = 60.0) -> tuple[bool, float]:
        """(success, seconds until the answer) of one transition by its label."""
        from lifecycle_msgs.msg import Transition
        from lifecycle_msgs.srv import ChangeState

        t0 = time.monotonic()
        req = ChangeState.Request(transition=Transition(id=self.TRANSITIONS[label]))
        res = self._call(self._change, req, timeout)
        return bool(res.success), time.monotonic() - t0

    def state(self, timeout: float = 10.0) -> str:
        """The node's current state label: unconfigured, inactive, active, finalized..."""
        from lifecycle_msgs.srv import GetState

        return self._call(self._get, GetState.Request(), timeout).current_state.label

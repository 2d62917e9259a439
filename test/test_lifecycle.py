"""``--lifecycle``: the managed node driven through lifecycle_msgs' ChangeState / GetState over
real DDS by a supervisor in the test, against a camera that streams all the time."""

import threading
import time

import pytest
from rclpy.qos import QoSProfile
from stereo_msgs.msg import DisparityImage

from stereowide_ros.data.synthetic import SyntheticConfig, make_pair
from stereowide_ros.ros.node import split_node_args
from stereowide_ros.ros.node_process import LifecycleSupervisor

from node_harness import Driver, NodeProcess, stamp

# transitions other than configure answer within this (the bound)
TRANSITION_S = 2.0
# configure loads the weights and the kernels (the node logs "configured in X s": 2.6-3.0 s on
# the loaded 2-core test machine, the first one importing torch); bounded, not measured, here
CONFIGURE_S = 30.0
# the unit test's cycles of configure, activate, deactivate, activate, deactivate, cleanup; the
# issue's goal of 10 runs in benchmarks/bench_lifecycle.py (each cycle here costs ~5 s of waiting
# for frames on a loaded 2-core machine)
CYCLES = 2


class Camera:
    """Publishes a pair every ``period`` seconds in a thread until stopped, whatever the node's
    state; remembers when each disparity arrived."""

    def __init__(self, drv: Driver, pair, period: float = 0.15) -> None:
        self.drv, self.pair, self.period = drv, pair, period
        self.arrivals: list[tuple[float, int]] = []  # (monotonic time, stamp sec)
        self._lock = threading.Lock()
        drv.node.create_subscription(
            DisparityImage, "stereo/disparity", self._got, QoSProfile(depth=50)
        )
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _got(self, msg) -> None:
        with self._lock:
            self.arrivals.append((time.monotonic(), msg.header.stamp.sec))

    def _run(self) -> None:
        sec = 1000
        while not self._stop.is_set():
            sec += 1
            self.drv.publish_pair(self.pair.left, self.pair.right, stamp(sec))
            self._stop.wait(self.period)

    def start(self) -> "Camera":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)

    def count(self, after: float = 0.0) -> int:
        with self._lock:
            return sum(1 for t, _ in self.arrivals if t > after)


@pytest.fixture(scope="module")
def pair():
    return make_pair(SyntheticConfig(height=64, width=96, max_disp=20, n_objects=2), seed=7)


def test_lifecycle_flag_is_the_nodes_own():
    assert split_node_args(["node", "--lifecycle", "--ros-args", "-p", "a:=1"]) == (
        True,
        ["node", "--ros-args", "-p", "a:=1"],
    )
    assert split_node_args(["node", "--ros-args", "--lifecycle"]) == (
        False,
        ["node", "--ros-args", "--lifecycle"],
    )
    assert split_node_args(["node"]) == (False, ["node"])


def test_transitions_over_dds(weights, pair):
    """configure -> activate -> deactivate -> activate -> deactivate -> cleanup, CYCLES times,
    then configure, activate and shutdown from active (the process exits 0): each transition
    succeeds, answers within 2 s (configure: CONFIGURE_S, it loads the weights), the state
    follows, and disparities arrive only while the node is active."""
    ns = "/lc1"
    drv = Driver(ns=ns)
    sup = LifecycleSupervisor(drv, f"{ns}/stereowide")
    cam = Camera(drv, pair)
    times: dict[str, list[float]] = {}

    def step(label: str, want_state: str, limit: float = TRANSITION_S) -> float:
        ok, seconds = sup.transition(label, timeout=60.0)
        assert ok, f"{label} failed:\n{node.output[-3000:]}"
        assert seconds <= limit, f"{label} took {seconds:.2f} s (limit {limit:g} s)"
        assert sup.state() == want_state
        times.setdefault(label, []).append(seconds)
        return time.monotonic()

    def quiet_since(t: float, wait: float = 1.0) -> None:
        # what was published before the transition answered may still be on the wire
        time.sleep(wait)
        assert cam.count(after=t + 0.3) == 0, "a disparity arrived while the node was not active"

    def streams(n: int = 2) -> None:
        before = cam.count()
        assert drv.wait_until(lambda: cam.count() >= before + n, 60), node.output[-3000:]

    params = {"weights": weights, "use_compile": False, "max_disparity": 24}
    try:
        with NodeProcess(params, ns=ns, node_args=["--lifecycle"]) as node:
            assert sup.wait_for_services(60), node.output
            assert sup.state() == "unconfigured"
            cam.start()
            time.sleep(1.0)
            assert cam.count() == 0 and drv.node.count_publishers("stereo/disparity") == 0
            for _ in range(CYCLES):
                t = step("configure", "inactive", limit=CONFIGURE_S)
                quiet_since(t)
                step("activate", "active")
                streams()
                t = step("deactivate", "inactive")
                quiet_since(t)
                step("activate", "active")
                streams()
                t = step("deactivate", "inactive")
                step("cleanup", "unconfigured")
                quiet_since(t)
            step("configure", "inactive", limit=CONFIGURE_S)
            step("activate", "active")
            streams()
            ok, seconds = sup.transition("active_shutdown")
            assert ok and seconds <= TRANSITION_S, seconds
            node.proc.wait(20)
            assert node.proc.returncode == 0, node.output[-3000:]
            out = node.output
    finally:
        cam.stop()
        drv.close()
    assert "Traceback" not in out and "configure failed" not in out
    assert "shutting down:" in out
    print({k: f"max {max(v):.3f} s over {len(v)}" for k, v in times.items()})


def test_configure_failure_keeps_it_unconfigured(weights, tmp_path):
    """Weights that cannot be loaded: configure answers FAILURE, the log says why, the node stays
    unconfigured and still shuts down on request."""
    ns = "/lc2"
    drv = Driver(ns=ns)
    sup = LifecycleSupervisor(drv, f"{ns}/stereowide")
    missing = tmp_path / "nothing.pt"
    try:
        with NodeProcess(
            {"weights": str(missing), "use_compile": False}, ns=ns, node_args=["--lifecycle"]
        ) as node:
            assert sup.wait_for_services(60), node.output
            ok, _ = sup.transition("configure")
            assert not ok
            assert sup.state() == "unconfigured"
            assert node.wait_for_output("configure failed:", 10)
            assert str(missing) in node.output
            ok, _ = sup.transition("unconfigured_shutdown")
            assert ok
            node.proc.wait(20)
            assert node.proc.returncode == 0, node.output[-3000:]
            out = node.output
    finally:
        drv.close()
    assert "Traceback" not in out

"""The managed node (``--lifecycle``) under a supervisor: ``--cycles`` rounds of configure ->
activate -> deactivate -> activate -> deactivate -> cleanup against a camera that streams the
whole time, then configure, activate and shutdown from active; every transition timed.

    AMENT_PREFIX_PATH=.venv python -m benchmarks.bench_lifecycle --cycles 10

The node runs as the installed executable (a separate process, real DDS); this process is the
camera, the consumer and the supervisor (lifecycle_msgs ChangeState / GetState).  It prints the
median and largest answer time of each transition, and the disparities that arrived while the
node was not active (published before a deactivate answered are allowed ``--grace`` seconds on
the wire); the exit code is 1 when a transition failed, took longer than ``--limit`` seconds
(configure: its own ``--configure-limit``) or a disparity arrived outside the active state.
"""

from __future__ import annotations

import argparse
import statistics

import psutil
import sys
import threading
import time

from stereowide_ros.camera.image_msgs import numpy_to_image, stereo_camera_infos
from stereowide_ros.data.synthetic import SyntheticConfig, make_pair
from stereowide_ros.ros.node_process import LifecycleSupervisor, NodeProcess, StereoClient
from stereowide_ros.ros.ros_env import use_local_discovery

NS = "/lifecycle_bench"


class Camera(StereoClient):
    """Pairs every ``period`` seconds in a thread; every disparity's arrival time."""

    def __init__(self, period: float, height: int, width: int) -> None:
        from rclpy.qos import QoSProfile
        from stereo_msgs.msg import DisparityImage

        super().__init__("lifecycle_camera", ns=NS, input_qos=QoSProfile(depth=5))
        self.pair = make_pair(
            SyntheticConfig(height=height, width=width, max_disp=20, n_objects=2), seed=3
        )
        self.period = period
        self.lock = threading.Lock()
        self.arrivals: list[float] = []
        self.node.create_subscription(
            DisparityImage, "stereo/disparity", self._got, QoSProfile(depth=100)
        )
        self._stop = threading.Event()
        self._cam_thread = threading.Thread(target=self._run, daemon=True)
        self.start_spinning()

    def _got(self, _msg) -> None:
        with self.lock:
            self.arrivals.append(time.monotonic())

    def _run(self) -> None:
        sec = 0
        h, w = self.pair.left.shape
        while not self._stop.is_set():
            sec += 1
            stamp = sec * 10**9
            for side, info in zip(("left", "right"), stereo_camera_infos(stamp, w, h, 400.0, 0.1)):
                self.pub[f"{side}/camera_info"].publish(info)
            for side, img in (("left", self.pair.left), ("right", self.pair.right)):
                m = numpy_to_image(img, "mono8")
                m.header.stamp.sec, m.header.frame_id = sec, f"bench_{side}_optical"
                self.pub[f"{side}/image_rect"].publish(m)
            self._stop.wait(self.period)

    def start(self) -> None:
        self._cam_thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._cam_thread.join(5.0)

    def count(self, after: float = 0.0) -> int:
        with self.lock:
            return sum(1 for t in self.arrivals if t > after)


def run(a: argparse.Namespace) -> int:
    use_local_discovery()
    cam = Camera(a.period, a.height, a.width)
    sup = LifecycleSupervisor(cam, f"{NS}/stereowide")
    params = {"use_compile": False, "max_disparity": a.max_disparity}
    if a.weights:
        params["weights"] = a.weights
    times: dict[str, list[float]] = {}
    problems: list[str] = []
    outside = 0

    def step(label: str, want: str) -> float:
        ok, seconds = sup.transition(label, timeout=120.0)
        times.setdefault(label, []).append(seconds)
        limit = a.configure_limit if label == "configure" else a.limit
        state = sup.state()
        if not ok or state != want or seconds > limit:
            problems.append(f"{label}: success {ok}, {seconds:.3f} s, state {state}")
        return time.monotonic()

    def quiet(since: float) -> None:
        nonlocal outside
        time.sleep(a.quiet)
        outside += cam.count(after=since + a.grace)

    def frames(n: int = 2) -> None:
        before, end = cam.count(), time.monotonic() + 60
        while cam.count() < before + n and time.monotonic() < end:
            time.sleep(0.02)
        if cam.count() < before + n:
            problems.append("no disparities while active")

    try:
        with NodeProcess(params, ns=NS, node_args=["--lifecycle"]) as node:
            if not sup.wait_for_services(60):
                print(node.output[-3000:], file=sys.stderr)
                return 1

            def rss_mb() -> float:
                return psutil.Process(node.proc.pid).memory_info().rss / 2**20

            # unconfigured, nothing loaded yet: what cleanup must come back to
            rss_start, rss_after_cleanup = rss_mb(), []
            cam.start()
            for _ in range(a.cycles):
                quiet(step("configure", "inactive"))
                step("activate", "active")
                frames()
                quiet(step("deactivate", "inactive"))
                step("activate", "active")
                frames()
                t = step("deactivate", "inactive")
                step("cleanup", "unconfigured")
                quiet(t)
                rss_after_cleanup.append(rss_mb())
            step("configure", "inactive")
            step("activate", "active")
            frames()
            ok, seconds = sup.transition("active_shutdown")
            times["active_shutdown"] = [seconds]
            if not ok or seconds > a.limit:
                problems.append(f"shutdown: success {ok}, {seconds:.3f} s")
            node.proc.wait(30)
            code = node.proc.returncode
    finally:
        cam.stop()
        cam.close()
    for label, v in times.items():
        print(
            f"{label:16s} n={len(v):3d}  median {statistics.median(v):.3f} s  max {max(v):.3f} s"
        )
    print(f"disparities received: {cam.count()}, outside the active state: {outside}")
    after = rss_after_cleanup or [rss_start]
    # the first configure imports torch and loads the kernels' libraries, which stay mapped: the
    # limit is on what cleanups keep beyond the first one (a leak per cycle)
    growth = max(after) - after[0]
    print(
        f"node RSS: {rss_start:.0f} MB unconfigured at start (torch not imported yet); after each "
        f"cleanup {', '.join(f'{v:.0f}' for v in after)} MB: {after[0] - rss_start:.0f} MB above "
        f"the start after the first, at most {growth:.0f} MB more after the later ones"
    )
    if growth > a.rss_limit:
        problems.append(f"RSS grew {growth:.0f} MB over the cleanups (> {a.rss_limit:g})")
    print(f"node exit code: {code}")
    for p in problems:
        print(f"PROBLEM: {p}")
    return 1 if problems or outside or code != 0 else 0


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--cycles", type=int, default=10, help="rounds of the transition sequence")
    ap.add_argument(
        "--rss-limit",
        type=float,
        default=50.0,
        help="MB the RSS after later cleanups may exceed the first cleanup's",
    )
    ap.add_argument("--weights", default="", help="checkpoint (default: the shipped weights)")
    ap.add_argument("--max-disparity", type=int, default=32, help="the node's max_disparity")
    ap.add_argument("--height", type=int, default=64, help="image height (px)")
    ap.add_argument("--width", type=int, default=96, help="image width (px)")
    ap.add_argument("--period", type=float, default=0.15, help="seconds between camera pairs")
    ap.add_argument("--limit", type=float, default=2.0, help="largest answer time (s)")
    ap.add_argument(
        "--configure-limit", type=float, default=30.0, help="largest configure answer time (s)"
    )
    ap.add_argument(
        "--quiet", type=float, default=1.0, help="seconds watched after leaving active"
    )
    ap.add_argument(
        "--grace", type=float, default=0.3, help="seconds a disparity may be on the wire"
    )
    return run(ap.parse_args())


if __name__ == "__main__":
    sys.exit(main())

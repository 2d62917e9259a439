"""Large images between processes over Fast DDS: with and without the shipped participant profile.

    python -m benchmarks.bench_dds [--frames 20] [--hz 10]

A child process publishes KITTI-size 32FC1 DisparityImages (1242x375, 1.9 MB: what the node
publishes) and bgr8 Images (1.4 MB: what a camera driver publishes) best-effort at --hz; this
process subscribes best-effort and counts what arrives.  The child runs once with Fast DDS
defaults and once with config/fastdds_large_images.xml (the node applies it to itself)."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

from stereowide_ros.ros.ros_env import use_local_discovery

PROFILE = Path(__file__).resolve().parent.parent / "config" / "fastdds_large_images.xml"

CHILD = r"""
import sys, time
import numpy as np
import rclpy
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Image
from stereo_msgs.msg import DisparityImage
from stereowide_ros.camera.image_msgs import float_image, numpy_to_image
kind, frames, hz = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
rclpy.init()
n = rclpy.create_node("bench_pub")
typ = DisparityImage if kind == "disparity" else Image
pub = n.create_publisher(typ, "bench/" + kind, qos_profile_sensor_data)
end = time.monotonic() + 20
while pub.get_subscription_count() == 0 and time.monotonic() < end:
    time.sleep(0.05)
time.sleep(1.0)
rng = np.random.default_rng(0)
for i in range(frames):
    if kind == "disparity":
        m = DisparityImage()
        m.image = float_image(rng.random((375, 1242), dtype=np.float32) * 100)
    else:
        m = numpy_to_image(rng.integers(0, 255, (375, 1242, 3), dtype=np.uint8), "bgr8")
    m.header.stamp.sec = i
    pub.publish(m)
    time.sleep(1.0 / hz)
time.sleep(1.0)
"""


def run(kind: str, frames: int, hz: float, profile: bool) -> int:
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image
    from stereo_msgs.msg import DisparityImage

    got: set[int] = set()
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node(f"bench_sub_{kind}_{int(profile)}", context=ctx)
    typ = DisparityImage if kind == "disparity" else Image
    node.create_subscription(
        typ, "bench/" + kind, lambda m: got.add(m.header.stamp.sec), qos_profile_sensor_data
    )
    env = {k: v for k, v in os.environ.items() if k != "FASTRTPS_DEFAULT_PROFILES_FILE"}
    if profile:
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(PROFILE)
    child = subprocess.Popen([sys.executable, "-c", CHILD, kind, str(frames), str(hz)], env=env)
    from rclpy.executors import SingleThreadedExecutor

    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    while child.poll() is None:
        ex.spin_once(timeout_sec=0.05)
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)
    ex.shutdown()
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)
    return len(got)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--frames", type=int, default=20, help="frames published per run")
    ap.add_argument("--hz", type=float, default=10.0, help="publishing rate")
    args = ap.parse_args()
    use_local_discovery(88)  # DDS stays on this machine (the child inherits it)
    for kind in ("disparity", "bgr8"):
        for profile in (False, True):
            n = run(kind, args.frames, args.hz, profile)
            print(
                f"{kind:9s} 1242x375 best-effort, "
                f"{'shipped profile' if profile else 'Fast DDS defaults':17s}: "
                f"{n}/{args.frames} received ({100.0 * n / args.frames:.0f} %)",
                flush=True,
            )


if __name__ == "__main__":
    main()

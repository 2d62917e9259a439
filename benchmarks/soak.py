"""Soak: VGA pairs at 30 Hz for 60 s into the node on the CPU; it must keep publishing the newest
pairs, drop and count the rest, not grow (RSS) and not build a backlog (latency stays bounded).

    python benchmarks/soak.py [--seconds 60] [--hz 30] [--weights PATH] [--max-disparity 64]

The node runs as the installed executable (a separate process, real DDS); this process is the
camera driver (best-effort-compatible reliable publisher, shipped DDS profile) and the consumer."""

from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time

import numpy as np
import psutil
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile
from sensor_msgs.msg import Image
from stereo_msgs.msg import DisparityImage

from stereowide_ros.image_msgs import numpy_to_image
from stereowide_ros.ros.node_process import NodeProcess
from stereowide_ros.ros.ros_env import apply_dds_profile, use_local_discovery


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seconds", type=float, default=60.0, help="duration of the load")
    ap.add_argument("--hz", type=float, default=30.0, help="pair rate")
    ap.add_argument("--weights", default="", help="checkpoint (default: shipped weights)")
    ap.add_argument("--max-disparity", type=int, default=64, help="D")
    ap.add_argument("--downscale", type=int, default=1, help="node downscale parameter")
    args = ap.parse_args()
    use_local_discovery(91)  # DDS stays on this machine, in a domain of its own
    apply_dds_profile()  # the driver side publishes large images too
    params = {"max_disparity": args.max_disparity, "downscale": args.downscale}
    if args.weights:
        params["weights"] = args.weights
    node = NodeProcess(params).start()  # the node applies its own shipped profile
    rclpy.init()
    drv = rclpy.create_node("soak_driver")
    qos = QoSProfile(depth=5)
    pl = drv.create_publisher(Image, "stereo/left/image_rect", qos)
    pr = drv.create_publisher(Image, "stereo/right/image_rect", qos)
    lat: list[tuple[float, float]] = []  # (receive time, latency)
    sent_at: dict[int, float] = {}
    drv.create_subscription(
        DisparityImage,
        "stereo/disparity",
        lambda m: lat.append(
            (time.monotonic(), time.monotonic() - sent_at.get(m.header.stamp.sec, np.nan))
        ),
        QoSProfile(depth=10),
    )
    ex = SingleThreadedExecutor()
    ex.add_node(drv)
    threading.Thread(target=ex.spin, daemon=True).start()
    while pl.get_subscription_count() == 0:
        time.sleep(0.1)
    rng = np.random.default_rng(0)
    left = rng.integers(0, 255, (480, 640), dtype=np.uint8)
    right = np.roll(left, -8, axis=1)
    proc = psutil.Process(node.proc.pid)
    # warm-up: the first frame pays for torch.compile; RSS is measured from after it
    i = 1
    sent_at[0] = time.monotonic()
    lm, rm = numpy_to_image(left, "mono8"), numpy_to_image(right, "mono8")
    pl.publish(lm), pr.publish(rm)
    while not lat:
        time.sleep(0.1)
    lat.clear()
    rss0 = proc.memory_info().rss
    t_end = time.monotonic() + args.seconds
    period = 1.0 / args.hz
    next_t = time.monotonic()
    rss_samples = []
    while time.monotonic() < t_end:
        lm, rm = numpy_to_image(left, "mono8"), numpy_to_image(right, "mono8")
        lm.header.stamp.sec = rm.header.stamp.sec = i
        sent_at[i] = time.monotonic()
        pl.publish(lm)
        pr.publish(rm)
        i += 1
        if i % 30 == 0:
            rss_samples.append(proc.memory_info().rss)
        if i % 300 == 0:
            print(
                f"  t = {i / args.hz:4.0f} s: node RSS {rss_samples[-1] / 2**20:.0f} MB, "
                f"{len(lat)} received",
                flush=True,
            )
        next_t += period
        time.sleep(max(0.0, next_t - time.monotonic()))
    # like with like: the warm-up figure is the idle node after a frame, so wait for the frame in
    # flight to finish (a VGA frame's working memory is ~0.9 GB, which mid-frame samples include)
    n_end = len(lat)
    while True:
        time.sleep(2.0 * max(1.0, statistics.median([v for _, v in lat] or [1.0])))
        if len(lat) == n_end:
            break
        n_end = len(lat)
    rss1 = proc.memory_info().rss
    node.stop(timeout=60)
    ex.shutdown()
    rclpy.try_shutdown()
    summary = [line for line in node.output.splitlines() if "shutting down" in line]
    sent = i - 1
    got = len(lat)
    lats = [v for _, v in lat]
    half = len(lats) // 2
    print(
        f"sent {sent} VGA pairs at {args.hz:.0f} Hz for {args.seconds:.0f} s; received {got} "
        "disparity images "
        f"({got / args.seconds:.2f} Hz), the rest dropped by the node"
    )
    print(
        "node:",
        summary[0].strip() if summary else "(no summary line: node did not shut down cleanly)",
    )
    if lats:
        print(
            f"latency publish->receive: median {statistics.median(lats):.2f} s, max "
            f"{max(lats):.2f} s; "
            f"first half median {statistics.median(lats[:half] or lats):.2f} s, second half "
            f"{statistics.median(lats[half:]):.2f} s"
        )
        # a backlog would make latency grow with time (each frame waiting behind the previous
        # ones); with newest-first processing it stays within about two frame times
        frame_s = args.seconds / max(got, 1)
        bounded = max(lats) <= 2.5 * frame_s and statistics.median(
            lats[half:]
        ) <= 1.5 * statistics.median(lats[:half] or lats)
        print(
            f"latency bounded (max <= 2.5 x the {frame_s:.1f} s frame period, no growth): "
            f"{'yes' if bounded else 'NO'}"
        )
    print(
        f"node RSS after warm-up {rss0 / 2**20:.0f} MB, at the end {rss1 / 2**20:.0f} MB, growth "
        f"{(rss1 - rss0) / 2**20:+.1f} MB "
        "(idle after a frame, both; goal < 50 MB); max during run (mid-frame) "
        f"{max(rss_samples + [rss1]) / 2**20:.0f} MB; exit code {node.proc.returncode}"
    )


if __name__ == "__main__":
    sys.exit(main())

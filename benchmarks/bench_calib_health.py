"""What the node's calibration check costs against a frame: the time of
pipeline.compute_disparity_msg (the node's computation of one pair) and of calib_health.estimate
on the same rectified pair, interleaved, and the check's share of the frame time at a period.

    .venv/bin/python -m benchmarks.bench_calib_health --width 640 --height 480 --repeat 3
    .venv/bin/python -m benchmarks.bench_calib_health \\
        --weights stereowide_ros/weights/s4_learned.pt --downscale 2
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from stereowide_ros.camera import calib_health
from stereowide_ros.data.synthetic import SyntheticConfig, make_pair
from stereowide_ros.camera.image_msgs import numpy_to_image
from stereowide_ros.pipeline.params import BY_NAME
from stereowide_ros.pipeline.pair import (
    Calibration,
    NodeParams,
    compute_disparity_msg,
    load_matcher,
)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=640, help="image width (px)")
    ap.add_argument("--height", type=int, default=480, help="image height (px)")
    ap.add_argument("--max-disparity", type=int, default=128, help="the node's max_disparity")
    ap.add_argument("--downscale", type=int, default=1, help="the node's downscale")
    ap.add_argument("--weights", default="", help="checkpoint (default: the shipped S7 one)")
    ap.add_argument("--repeat", type=int, default=3, help="interleaved frame + check rounds")
    ap.add_argument(
        "--period",
        type=int,
        default=BY_NAME["calibration_check_period"].default,
        help="check period (frames) to express the cost at (default: the node's default)",
    )
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    p = NodeParams(
        weights=a.weights, max_disparity=a.max_disparity, downscale=a.downscale, use_compile=False
    )
    matcher = load_matcher(p)
    s = make_pair(
        SyntheticConfig(height=a.height, width=a.width, max_disp=a.max_disparity * 0.8), seed=1
    )
    lm, rm = numpy_to_image(s.left, "mono8"), numpy_to_image(s.right, "mono8")
    compute_disparity_msg(matcher, lm, rm, Calibration(), p, False)  # warm-up (kernel build)
    calib_health.estimate(s.left, s.right, a.max_disparity)
    frame, check = [], []
    for _ in range(a.repeat):
        t0 = time.perf_counter()
        compute_disparity_msg(matcher, lm, rm, Calibration(), p, False)
        t1 = time.perf_counter()
        m, n = calib_health.estimate(s.left, s.right, a.max_disparity)
        t2 = time.perf_counter()
        frame.append(t1 - t0)
        check.append(t2 - t1)
    f, c = statistics.median(frame), statistics.median(check)
    print(
        json.dumps(
            {
                "size": f"{a.width}x{a.height}",
                "network": matcher.model.config.name,
                "downscale": a.downscale,
                "frame_s": [round(v, 4) for v in frame],
                "check_s": [round(v, 4) for v in check],
                "matches": n,
                "check_over_frame_pct": round(100 * c / f, 2),
                "period": a.period,
                "cost_per_frame_pct": round(100 * c / (a.period * f), 3),
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

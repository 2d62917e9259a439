"""Frame time of the node's profiles (``profile: accurate | balanced | fast``) at VGA (640x480,
D = 128) against OpenCV SGBM, side by side.

    python -m benchmarks.bench_profiles [--repeats 5]

Each profile is timed through the node's computation (``load_matcher`` and
``StereoMatcher.compute_downscaled`` with the profile's parameters, as pipeline/pair.py runs a
frame) on the same synthetic VGA pair, interleaved with OpenCV SGBM (stereo_image_proc's
defaults, OpenCV's recommendations in MODE_SGBM_3WAY, ``tuned()``) so that the ratios come from
the same moments of this noisy machine.  Median of --repeats after a warm-up.  The accuracy of
each profile: ``stereowide-eval --split ../shared/data/splits/val.txt --profile NAME``."""

from __future__ import annotations

import argparse
import os
import statistics
from dataclasses import replace

import torch

from stereowide_ros.data.synthetic import SyntheticConfig, make_pair
from stereowide_ros.evaluation.sgbm import (
    opencv_recommended,
    run_sgbm,
    stereo_image_proc_defaults,
    tuned,
)
from stereowide_ros.model.memory import reuse_freed_memory
from stereowide_ros.pipeline.pair import load_matcher
from stereowide_ros.pipeline.params import PROFILE_NAMES, profile_defaults

from benchmarks.common import cpu_name, timed


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--repeats", type=int, default=5, help="timed frames per profile (median)")
    ap.add_argument(
        "--max-disparity", type=int, default=128, help="D at full resolution (default 128)"
    )
    args = ap.parse_args()
    reuse_freed_memory()
    D = args.max_disparity
    s = make_pair(SyntheticConfig(height=480, width=640, max_disp=0.75 * D, n_objects=6), seed=0)
    left, right = s.left, s.right
    print(
        f"machine: {cpu_name()}, {os.cpu_count()} CPUs, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads; "
        f"VGA 640x480, D = {D}, synthetic pair; median of {args.repeats}"
    )
    runners = {}
    for name in PROFILE_NAMES:
        params = replace(profile_defaults(name), max_disparity=D, use_compile=False)
        m = load_matcher(params)
        runners[f"profile {name}"] = lambda m=m, p=params: m.compute_downscaled(
            left, right, D, p.downscale, p.readout_config()
        )
    sgbm = {
        "OpenCV SGBM stereo_image_proc defaults": stereo_image_proc_defaults(),
        "OpenCV SGBM recommended, MODE_SGBM_3WAY": replace(opencv_recommended(), mode="3way"),
        "OpenCV SGBM tuned (train, MODE_HH4)": tuned(),
    }
    for name, cfg in sgbm.items():
        runners[name] = lambda cfg=cfg: run_sgbm(left, right, cfg, D)
    for fn in runners.values():
        fn()  # warm-up: kernels built, pages mapped
    times: dict[str, list[float]] = {k: [] for k in runners}
    for _ in range(
        args.repeats
    ):  # interleaved: every profile sees the same moments of the machine
        for name, fn in runners.items():
            times[name].append(timed(fn))
    ref = statistics.median(times["OpenCV SGBM stereo_image_proc defaults"])
    fast = statistics.median(times["OpenCV SGBM recommended, MODE_SGBM_3WAY"])
    for name, ts in times.items():
        t = statistics.median(ts)
        print(
            f"{name:42s}: {t:.3f} s per frame = {1 / t:5.1f} Hz; {t / ref:5.2f}x the "
            f"stereo_image_proc SGBM's time, {t / fast:5.2f}x the 3-way's "
            f"(range {min(ts):.3f}-{max(ts):.3f} s)"
        )


if __name__ == "__main__":
    main()

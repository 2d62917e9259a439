"""Frame time of the node's profiles (``profile: accurate | balanced | fast``) at VGA (640x480,
D = 128) against OpenCV SGBM, side by side.

    python -m benchmarks.bench_profiles [--repeats 5]

Each profile is timed through the node's computation (``load_matcher`` and
``StereoMatcher.compute_downscaled`` with the profile's parameters, as pipeline/pair.py runs a
frame) on the same synthetic VGA pair, interleaved with OpenCV SGBM (stereo_image_proc's
defaults, OpenCV's recommendations in MODE_SGBM_3WAY, ``tuned()``) so that the ratios come from
the same moments of this noisy machine, and each beside itself without the range guard and,
where its weights have a trust model, without it (the calibrated confidence's cues: SGBM's
agreement, the photometric residual, SGM's mask): their costs.  Median of --repeats after a
warm-up.  The accuracy of
each profile: ``stereowide-eval --split ../shared/data/splits/val.txt --profile NAME``.

``--node`` also times each profile through the installed node (``AMENT_PREFIX_PATH=.venv``): the
node in its own process with ``profile:=NAME``, this process the camera and the consumer over
real DDS, publish -> DisparityImage one frame at a time after one untimed warm-up frame, and
after each node frame, while the node idles, the stereo_image_proc SGBM on the same pair in this
process: the ratio of the same moments.  ``--kitti FRAME`` adds a KITTI-size frame (e.g.
``kitti2015/000004`` from ../shared/data, D = 228) to both."""

from __future__ import annotations

import argparse
import os
import statistics
import time
from dataclasses import replace

import torch

from stereowide_ros.model.sgbm import (
    recommended_3way,
    run_sgbm,
    stereo_image_proc_defaults,
    tuned,
)
from stereowide_ros.model.memory import reuse_freed_memory
from stereowide_ros.pipeline.pair import load_matcher
from stereowide_ros.pipeline.params import PROFILE_NAMES, profile_defaults

from benchmarks.common import DATA, cpu_name, timed, vga_pair


def node_times(profile: str, left, right, D: int, frames: int, sgbm_cfg) -> tuple[list, list]:
    """(round trips, SGBM times) of ``frames`` pairs through a node started with ``profile``."""
    import numpy as np

    from stereowide_ros.cli.demo import Client
    from stereowide_ros.data.datasets import StereoSample
    from stereowide_ros.ros.node_process import NodeProcess
    from stereowide_ros.ros.ros_env import apply_dds_profile, use_local_discovery

    use_local_discovery()
    apply_dds_profile()
    h, w = left.shape[:2]
    pair = StereoSample("bench", left, right, np.full((h, w), np.nan, np.float32), None)
    client = Client()
    node = NodeProcess({"profile": profile, "max_disparity": D}, profile_from_env=True)
    node.start()
    trips, sgbm = [], []
    try:
        client.wait_for_node(120.0, node)
        for i in range(frames + 1):
            stamp = 3000 * 10**9 + i * 10**8
            t0 = time.monotonic()
            client.publish(pair, stamp, 0.8 * w, 0.12)
            if client.wait_for(stamp, 600.0) is None:
                raise RuntimeError(f"profile {profile}: no DisparityImage within 600 s")
            if i > 0:  # frame 0 loads pages and kernels
                trips.append(client.received[stamp][1] - t0)
                sgbm.append(timed(lambda: run_sgbm(left, right, sgbm_cfg, D)))
    finally:
        node.stop()
        client.close()
    return trips, sgbm


def report_node(left, right, D: int, frames: int, what: str) -> None:
    cfg = stereo_image_proc_defaults()
    for name in PROFILE_NAMES:
        trips, sg = node_times(name, left, right, D, frames, cfg)
        t, ref = statistics.median(trips), statistics.median(sg)
        print(
            f"{what}, through the node, profile {name:8s}: {t:.3f} s per frame = {1 / t:5.1f} Hz"
            f" (range {min(trips):.3f}-{max(trips):.3f} s); stereo_image_proc SGBM at the same "
            f"moments {ref:.3f} s: {t / ref:5.2f}x its time"
        )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--repeats", type=int, default=5, help="timed frames per profile (median)")
    ap.add_argument(
        "--max-disparity", type=int, default=128, help="D at full resolution (default 128)"
    )
    ap.add_argument("--node", action="store_true", help="also through the installed node over DDS")
    ap.add_argument(
        "--kitti",
        metavar="FRAME",
        default=None,
        help="also this KITTI frame (D 228), e.g. kitti2015/000004 of ../shared/data",
    )
    args = ap.parse_args()
    reuse_freed_memory()
    D = args.max_disparity
    s = vga_pair(D)
    print(
        f"machine: {cpu_name()}, {os.cpu_count()} CPUs, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads; median of {args.repeats}"
    )
    sizes = [("VGA 640x480 synthetic", s.left, s.right, D)]
    if args.kitti:
        from stereowide_ros.data.datasets import load_entry

        k = load_entry(DATA, args.kitti)
        sizes.append((f"{args.kitti} {k.left.shape[1]}x{k.left.shape[0]}", k.left, k.right, 228))
    for what, left, right, d in sizes:
        report_library(left, right, d, args.repeats, what)
    if args.node:
        for what, left, right, d in sizes:
            report_node(left, right, d, args.repeats, what)


def report_library(left, right, D: int, repeats: int, what: str) -> None:
    """Each profile in the library beside three SGBM settings, interleaved."""
    print(f"{what}, D = {D}, in the library (load_matcher + compute_downscaled):")
    runners = {}
    for name in PROFILE_NAMES:
        params = replace(profile_defaults(name), max_disparity=D, use_compile=False)
        m = load_matcher(params)
        # beside it, without the range guard's search past D: what the guard costs
        for label, p in (
            (name, params),
            (f"{name}, range_guard 0", replace(params, range_guard=0.0)),
        ):
            runners[f"profile {label}"] = lambda m=m, p=p: m.compute_downscaled(
                left, right, D, p.downscale, p.readout_for(m)
            )
        if m.trust is not None:
            bare = load_matcher(params)
            bare.trust = None  # the softmax as confidence: no cues computed
            # the same readout (the calibrated threshold), so only the cues' cost differs
            runners[f"profile {name}, no trust model"] = lambda b=bare, p=params, m=m: (
                b.compute_downscaled(left, right, D, p.downscale, p.readout_for(m))
            )
    sgbm = {
        "OpenCV SGBM stereo_image_proc defaults": stereo_image_proc_defaults(),
        "OpenCV SGBM recommended, MODE_SGBM_3WAY": recommended_3way(),
        "OpenCV SGBM tuned (train, MODE_HH4)": tuned(),
    }
    for name, cfg in sgbm.items():
        runners[name] = lambda cfg=cfg: run_sgbm(left, right, cfg, D)
    for fn in runners.values():
        fn()  # warm-up: kernels built, pages mapped
    times: dict[str, list[float]] = {k: [] for k in runners}
    for _ in range(repeats):  # interleaved: every profile sees the same moments of the machine
        for name, fn in runners.items():
            times[name].append(timed(fn))
    ref = statistics.median(times["OpenCV SGBM stereo_image_proc defaults"])
    fast = statistics.median(times["OpenCV SGBM recommended, MODE_SGBM_3WAY"])
    for name, ts in times.items():
        t = statistics.median(ts)
        print(
            f"  {name:44s}: {t:.3f} s per frame = {1 / t:5.1f} Hz; {t / ref:5.2f}x the "
            f"stereo_image_proc SGBM's time, {t / fast:5.2f}x the 3-way's "
            f"(range {min(ts):.3f}-{max(ts):.3f} s)"
        )


if __name__ == "__main__":
    main()

"""Frame rate of the real-time profiles at VGA (640x480, D = 128) against OpenCV SGBM, side by
side.

    python -m benchmarks.bench_profiles [--repeats 5]

Each profile is what a user sets on the node (weights, precision, downscale, refine, sgm_paths);
every profile is timed through ``StereoMatcher.compute_downscaled``, the node's computation, on the
same synthetic VGA pair, interleaved with OpenCV SGBM (tuned and with stereo_image_proc's defaults)
so that the ratios come from the same moments of this noisy machine.  Median of --repeats after a
warm-up.  The accuracy each profile costs is measured separately with stereowide-eval on the val
split (docs/performance.md gives both commands)."""

from __future__ import annotations

import argparse
import os
import statistics

import torch

from stereowide_ros import InferenceConfig, ReadoutConfig, StereoMatcher
from stereowide_ros.data.synthetic import SyntheticConfig, make_pair
from stereowide_ros.model.memory import reuse_freed_memory
from stereowide_ros.model.checkpoint import default_weights_path
from stereowide_ros.model.native import corr as native_corr
from stereowide_ros.model.sgm import SgmConfig
from stereowide_ros.evaluation.sgbm import run_sgbm, stereo_image_proc_defaults, tuned

from benchmarks.common import timed

PROFILES = {  # name: (weights file, precision, downscale, refine, sgm paths)
    "S7-learned fp32 full (the default but precision)": ("s7_learned.pt", "fp32", 1, "sgm", 4),
    "S7-learned bf16 full": ("s7_learned.pt", "bf16", 1, "sgm", 4),
    "S7-learned bf16 downscale 2": ("s7_learned.pt", "bf16", 2, "sgm", 4),
    "S7-inner bf16 downscale 2": ("s7_inner.pt", "bf16", 2, "sgm", 4),
    "S4-learned bf16 downscale 2": ("s4_learned.pt", "bf16", 2, "sgm", 4),
    "S7-inner bf16 downscale 2, raw": ("s7_inner.pt", "bf16", 2, "none", 4),
    "S4-learned bf16 downscale 3": ("s4_learned.pt", "bf16", 3, "sgm", 4),
    "S7-learned bf16 downscale 3": ("s7_learned.pt", "bf16", 3, "sgm", 4),
}
# the learned bf16 profiles again with the fp32 correlation kernel on the same bf16 features (what
# a CPU without AMX runs), interleaved with the rest: what the bf16 kernel buys each profile
FP32_KERNEL = (
    "S7-learned bf16 full",
    "S7-learned bf16 downscale 2",
    "S4-learned bf16 downscale 2",
    "S4-learned bf16 downscale 3",
)


def _fp32_kernel(run):
    native_corr.use_bf16_kernel(False)
    try:
        return run()
    finally:
        native_corr.use_bf16_kernel(True)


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
        f"machine: {os.cpu_count()} CPUs, torch {torch.__version__}, {torch.get_num_threads()} "
        "threads; "
        f"VGA 640x480, D = {D}, synthetic pair; median of {args.repeats}"
    )
    wdir = default_weights_path().parent
    runners = {}
    for name, (wfile, prec, ds, refine, paths) in PROFILES.items():
        m = StereoMatcher.from_checkpoint(
            wdir / wfile, inference=InferenceConfig(use_compile=False, precision=prec)
        )
        rc = ReadoutConfig(refine=refine, sgm=SgmConfig(paths=paths))
        runners[name] = lambda m=m, rc=rc, ds=ds: m.compute_downscaled(left, right, D, ds, rc)
    with torch.no_grad():
        bf16_kernel = native_corr.serves_bf16(torch.zeros(1, 1, 1, 1, dtype=torch.bfloat16), 128)
    if bf16_kernel:
        for name in FP32_KERNEL:
            runners[name + ", fp32 kernel"] = lambda run=runners[name]: _fp32_kernel(run)
    runners["OpenCV SGBM tuned"] = lambda: run_sgbm(left, right, tuned(), D)
    runners["OpenCV SGBM stereo_image_proc defaults"] = lambda: run_sgbm(
        left, right, stereo_image_proc_defaults(), D
    )
    for fn in runners.values():
        fn()  # warm-up: kernels built, pages mapped
    times: dict[str, list[float]] = {k: [] for k in runners}
    for _ in range(
        args.repeats
    ):  # interleaved: every profile sees the same moments of the machine
        for name, fn in runners.items():
            times[name].append(timed(fn))
    sgbm = statistics.median(times["OpenCV SGBM tuned"])
    for name, ts in times.items():
        t = statistics.median(ts)
        print(
            f"{name:62s}: {t:.3f} s per frame = {1 / t:5.1f} Hz ({t / sgbm:.1f}x tuned SGBM's "
            "time; "
            f"range {min(ts):.3f}-{max(ts):.3f} s)"
        )


if __name__ == "__main__":
    main()

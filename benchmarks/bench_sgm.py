"""What the regularisation (refine: sgm) adds to a frame, at KITTI size, on this machine.

    python -m benchmarks.bench_sgm [--repeats 3] [--frame kitti2015/000004] [--data ../shared/data]

Prints, side by side in one process (medians of --repeats after a warm-up): the raw readout (peak
inside the C kernels, the volume never stored) against refine "sgm" (volume stored, SGM, left-right
check, left band, filling), with the node's defaults (precision auto), split into features /
correlation / readout; the SGM stages one by one on the same volume (costs, with the confidence's
log-sum-exp, the fused costs + 4-path aggregation + readout that the node runs, aggregation with 4
and 8 paths, readout, LR classification, filling), the numpy reference's aggregation time for the
speed ratio, and OpenCV SGBM (tuned) on the same pair; then the peak RSS of one SGM frame in a
fresh process.  Shipped weights on a real frame when the data folder is there, else random images
(speed does not depend on the content)."""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import time
from pathlib import Path

import numpy as np
import torch

from stereowide_ros import InferenceConfig, ReadoutConfig, StereoMatcher
from stereowide_ros.model.matcher import to_gray
from stereowide_ros.model.memory import reuse_freed_memory
from stereowide_ros.model import sgm
from stereowide_ros.model.sgm import SgmConfig
from stereowide_ros.pipeline.params import NodeParams

from benchmarks.common import DATA, medians, module_command, timed, timed_compute


def _pair(data: Path, frame: str):
    from stereowide_ros.data.datasets import load_entry

    if (data / frame.split("/")[0]).is_dir():
        s = load_entry(data, frame)
        return s.left, s.right, frame
    rng = np.random.default_rng(0)
    left = rng.integers(0, 255, (375, 1242), dtype=np.uint8)
    return left, np.roll(left, -10, axis=1), "random 1242x375"


def peak_rss_child(args) -> float:
    """Peak RSS (GB) of a fresh process that computes one SGM frame, as the node does."""
    out = subprocess.run(
        module_command(
            __spec__.name,
            "--one-frame",
            "--frame",
            args.frame,
            "--data",
            str(args.data),
            "--max-disparity",
            str(args.max_disparity),
        ),
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])["peak_rss_gb"]


def one_frame(args) -> None:
    reuse_freed_memory()
    left, right, _ = _pair(args.data, args.frame)
    m = StereoMatcher.from_checkpoint(inference=InferenceConfig(use_compile=False))
    m.compute(left, right, args.max_disparity, ReadoutConfig(refine="sgm"))
    print(json.dumps({"peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}))


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per configuration (median)")
    ap.add_argument(
        "--frame",
        default="kitti2015/000004",
        help="split entry to time (default kitti2015/000004)",
    )
    ap.add_argument("--data", type=Path, default=DATA, help="data folder")
    ap.add_argument("--max-disparity", type=int, default=228, help="D (default 228, KITTI's)")
    ap.add_argument(
        "--one-frame",
        action="store_true",
        help=(
            "compute one SGM frame and print this process's peak RSS as JSON (what the RSS line "
            "runs)"
        ),
    )
    args = ap.parse_args()
    if args.one_frame:
        one_frame(args)
        return
    reuse_freed_memory()
    left, right, what = _pair(args.data, args.frame)
    D = args.max_disparity
    print(
        f"machine: {os.cpu_count()} CPUs, torch {torch.__version__}, {torch.get_num_threads()} "
        "threads; "
        f"{what}, D = {D}; SGM kernels: {'C' if sgm.library() is not None else 'numpy reference'}"
    )
    m = StereoMatcher.from_checkpoint(inference=InferenceConfig(use_compile=False))
    # refine sgm always runs its left-right check; the two differ only in publishing the filled
    # holes
    configs = {
        "raw (refine none)": ReadoutConfig(),
        "sgm (the node's default)": NodeParams().readout_for(m),
        "sgm, integer disparities": ReadoutConfig(refine="sgm"),
        "sgm, holes filled": ReadoutConfig(refine="sgm", sgm=SgmConfig(fill_holes=True)),
    }
    res = {}
    for name, rc in configs.items():
        m.compute(left, right, D, rc)  # warm-up: kernels built, pages mapped
        res[name] = medians([timed_compute(m, left, right, D, rc) for _ in range(args.repeats)])
    for name, t in res.items():
        print(
            f"{name:24s}: total {t['total_s']:.2f} s = features {t['features_s']:.2f} + "
            "correlation "
            f"{t['correlation_s']:.2f} + readout {t['readout_s']:.2f}"
        )
    base = res["raw (refine none)"]["total_s"]
    for name in list(configs)[1:]:
        print(
            f"added by {name}: {res[name]['total_s'] - base:+.2f} s per frame "
            f"(readout stage {res[name]['readout_s']:.2f} s)"
        )

    # the stages on one volume
    with torch.inference_mode():
        vol = m.cost_volume(left, right, D)[0].permute(1, 2, 0).contiguous().numpy()
    gray = np.rint(to_gray(left) * 255).astype(np.uint8)
    cfg4, cfg8 = SgmConfig(paths=4), SgmConfig(paths=8)
    st: dict[str, list[float]] = {}
    for _ in range(args.repeats + 1):
        t = time.perf_counter()
        cost, _best = sgm.costs(vol, cfg4.cost_cap)
        st.setdefault("costs", []).append(time.perf_counter() - t)
        st.setdefault("costs with log-sum-exp", []).append(
            timed(lambda: sgm.costs(vol, cfg4.cost_cap, with_lse=True))
        )
        # what regularise runs: the costs pass fused into the first vertical pass, 4 paths,
        # the readout in the last pass
        st.setdefault("costs + lse + 4 paths + readout", []).append(
            timed(lambda: sgm.costs_aggregate_readout(vol, gray, cfg4))
        )
        st.setdefault("aggregate 4 paths", []).append(
            timed(lambda: sgm.aggregate(cost, gray, cfg4))
        )
        t = time.perf_counter()
        S = sgm.aggregate(cost, gray, cfg8)
        st.setdefault("aggregate 8 paths", []).append(time.perf_counter() - t)
        t = time.perf_counter()
        dl, off, dr = sgm.readout_native(S)
        st.setdefault("readout (d_L, d_R, sub-pixel)", []).append(time.perf_counter() - t)
        t = time.perf_counter()
        kind = sgm.occlusion_kind(dl, dr, 1.0, D)
        st.setdefault("LR classification", []).append(time.perf_counter() - t)
        st.setdefault("fill", []).append(timed(lambda: sgm.fill(dl.astype(np.float32), kind)))
        del S
    for k, v in st.items():
        print(f"  {k:30s}: {statistics.median(v[1:]):.3f} s")
    # the reference's aggregation on a crop, for the ratio (it takes seconds at full size)
    crop = (slice(0, 64), slice(0, 400))
    c_crop = np.ascontiguousarray(cost[crop])
    g_crop = np.ascontiguousarray(gray[crop])
    t_ref = timed(lambda: sgm.aggregate_reference(c_crop, g_crop, cfg4))
    t_c = statistics.median(timed(lambda: sgm.aggregate(c_crop, g_crop, cfg4)) for _ in range(5))
    print(
        f"  aggregation 400x64, 4 paths: numpy reference {t_ref:.3f} s vs C {t_c:.4f} s = "
        f"{t_ref / t_c:.0f}x"
    )

    import cv2  # noqa: F401  (OpenCV's own timing below)
    from stereowide_ros.model.sgbm import run_sgbm, tuned

    run_sgbm(left, right, tuned(), D)
    t_sgbm = statistics.median(
        timed(lambda: run_sgbm(left, right, tuned(), D)) for _ in range(args.repeats)
    )
    print(f"OpenCV SGBM (tuned, 8 paths) on the same pair: {t_sgbm:.3f} s")
    print(
        "peak RSS of this process: "
        f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20:.2f} GB"
    )
    print(f"peak RSS of one SGM frame in a fresh process: {peak_rss_child(args):.2f} GB")


if __name__ == "__main__":
    main()

"""Peak RSS of S7 + learned inference at KITTI size (1242x375, D = 228), a few frames in a row.

    python -m benchmarks.bench_memory [--budget-mb 512] [--eager] [--default-allocator]

Runs in a fresh process so ru_maxrss is the inference's peak (plus the interpreter and torch); with
the allocator setting the node applies (memory.py) unless --default-allocator."""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np
import torch

from stereowide_ros import InferenceConfig, NetworkConfig, StereoMatcher, StereoNetwork
from stereowide_ros.model.memory import reuse_freed_memory


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--budget-mb",
        type=float,
        default=512.0,
        help="row-chunk memory budget of the learned correlation",
    )
    ap.add_argument(
        "--eager", action="store_true", help="disable torch.compile (eager fallback path)"
    )
    ap.add_argument("--width", type=int, default=1242, help="image width")
    ap.add_argument("--height", type=int, default=375, help="image height")
    ap.add_argument("--max-disparity", type=int, default=228, help="D")
    ap.add_argument(
        "--frames",
        type=int,
        default=3,
        help="frames to run (the node keeps freed memory between them)",
    )
    ap.add_argument(
        "--default-allocator",
        action="store_true",
        help="skip memory.reuse_freed_memory (the node applies it)",
    )
    args = ap.parse_args()
    applied = False if args.default_allocator else reuse_freed_memory()
    torch.manual_seed(0)
    matcher = StereoMatcher(
        StereoNetwork(NetworkConfig()),
        inference=InferenceConfig(memory_budget_mb=args.budget_mb, use_compile=not args.eager),
    )
    rng = np.random.default_rng(0)
    left = rng.random((args.height, args.width)).astype(np.float32)
    right = np.roll(left, -20, axis=1)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    t = time.perf_counter()
    for _ in range(max(1, args.frames)):
        res = matcher.compute(left, right, args.max_disparity)
    dt = time.perf_counter() - t
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(
        f"S7+learned {args.width}x{args.height} D={args.max_disparity} "
        f"budget={args.budget_mb:.0f} MB "
        f"compile={not args.eager}, allocator setting {'on' if applied else 'off'}: {args.frames} "
        "frames in "
        f"{dt:.2f} s (incl. any compile), peak RSS {peak:.2f} GB "
        f"(before inference {base:.2f} GB), goal < 4 GB: {'met' if peak < 4 else 'NOT met'}"
    )
    print("timings:", {k: round(v, 3) for k, v in res.timings.items()})


if __name__ == "__main__":
    main()

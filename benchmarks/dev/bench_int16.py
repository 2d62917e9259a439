"""The learned correlation's int16 kernel against the fp32 kernel on this CPU, side by side.

    python -m benchmarks.dev.bench_int16 [--frames 6] [--isa avx2] [--frame kitti2015/000000]

One process, one matcher per precision (``fp32`` / ``int16``, the same shipped S7 + learned
weights), frames alternated between them so that a slow minute of a shared machine hits both
alike: the median stage times of ``StereoMatcher.compute`` with the node's readout (SGM,
sub-pixel), the correlation's speed-up, and how far the int16 disparities are from fp32's (the
share of pixels that differ by more than 0.5 / 1 px).  On a real frame of the train split
(``--data``), or a synthetic textured pair when the data is not there.  ``--isa`` caps the C
kernels (STEREOWIDE_ISA) and torch's (as benchmarks/bench_isa.py) for the whole process.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

from benchmarks.common import DATA, capped_env, cpu_name, medians, textured_pair, timed_compute


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--frames", type=int, default=6, help="timed frames per precision")
    ap.add_argument("--frame", default="kitti2015/000000", help="split entry to match")
    ap.add_argument("--data", type=Path, default=DATA, help="data folder of --frame")
    ap.add_argument(
        "--isa",
        default="",
        help="cap the kernels of this process at a variant (generic, avx2, avx512, avx512vnni); "
        "default: the best this CPU runs",
    )
    args = ap.parse_args()
    if args.isa and os.environ.get("STEREOWIDE_ISA") != args.isa:
        # the caps must be in the environment before torch loads: re-run with them (this module
        # again, from the same folder: the one ``python -m`` found ``benchmarks`` in)
        env = {**capped_env(args.isa), "STEREOWIDE_ISA": args.isa}
        os.execve(sys.executable, [sys.executable, "-m", __spec__.name, *sys.argv[1:]], env)

    import torch

    from stereowide_ros import InferenceConfig, StereoMatcher
    from stereowide_ros.data.datasets import load_entry
    from stereowide_ros.model.memory import reuse_freed_memory
    from stereowide_ros.model.native import kernels
    from stereowide_ros.pipeline.params import NodeParams

    reuse_freed_memory()  # the node's allocator setting (memory.py)
    if args.data.is_dir():
        e = load_entry(args.data, args.frame)
        left, right, what = e.left, e.right, args.frame
    else:
        left, right = textured_pair(375, 1242)
        what = "synthetic 1242x375 (no data at --data)"
    d = 228 if left.shape[1] > 1000 else 128
    print(f"CPU: {cpu_name()}, {os.cpu_count()} CPUs, torch {torch.__version__}")
    print(kernels.header())
    print(f"frame: {what} {left.shape[1]}x{left.shape[0]}, D = {d}, the node's readout")
    fp32 = StereoMatcher.from_checkpoint(inference=InferenceConfig(precision="fp32"))
    mats = {
        "fp32": fp32,
        "int16": StereoMatcher(fp32.model, inference=InferenceConfig(precision="int16")),
    }
    rc = NodeParams().readout_for(fp32)
    out = {k: m.compute(left, right, d, rc) for k, m in mats.items()}  # warm-up, and the outputs
    runs: dict[str, list[dict]] = {k: [] for k in mats}
    for _ in range(args.frames):
        for k, m in mats.items():
            runs[k].append(timed_compute(m, left, right, d, rc))
    med = {k: medians(v) for k, v in runs.items()}
    print(f"{'precision':<10} {'features':>9} {'corr':>8} {'SGM':>7} {'total':>8}  (medians)")
    for k, m in med.items():
        print(
            f"{k:<10} {m['features_s']:>8.2f}s {m['correlation_s']:>7.2f}s "
            f"{m['readout_s']:>6.2f}s {m['total_s']:>7.2f}s"
        )
    a, b = med["fp32"], med["int16"]
    print(
        f"int16 / fp32: correlation {a['correlation_s'] / b['correlation_s']:.2f}x faster, frame "
        f"{a['total_s'] / b['total_s']:.2f}x ({a['total_s'] - b['total_s']:.2f} s less)"
    )
    f, i = out["fp32"], out["int16"]
    both = f.valid & i.valid
    diff = np.abs(f.disparity - i.disparity)[both]
    print(
        f"disparity, int16 against fp32: valid in both {100 * both.mean():.2f} % of pixels "
        f"(validity differs on {100 * (f.valid != i.valid).mean():.3f} %); of those, "
        f"> 0.5 px apart {100 * (diff > 0.5).mean():.3f} %, > 1 px {100 * (diff > 1).mean():.3f} %"
    )


if __name__ == "__main__":
    main()

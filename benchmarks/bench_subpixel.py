"""What the sub-pixel step costs on one frame: ``sgm.refine_subpixel`` without the images (SGM's
parabola, smoothed, rounded) and with them (the photometric alignment and the second smoothing:
the node's path), beside the whole frame through the library with the node's defaults.

    python -m benchmarks.bench_subpixel --cache runs/subpix/vol --frame kitti2015/000000

The frame comes from experiments/tune_subpixel.py's cache (its SGM result and images).  Prints the
median and minimum of --repeats runs of each, the frame's median over --frames runs, the share of
the frame the alignment adds, and the load average before and after (other jobs inflate both)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

from benchmarks.common import times


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--cache",
        type=Path,
        default=Path("runs/subpix/vol"),
        help="experiments/tune_subpixel.py's cache folder (default runs/subpix/vol)",
    )
    ap.add_argument(
        "--frame", default="kitti2015/000000", help="split entry of the cached frame to time"
    )
    ap.add_argument("--repeats", type=int, default=9, help="runs of each sub-pixel variant")
    ap.add_argument(
        "--frames", type=int, default=3, help="whole-frame runs through the library (0: none)"
    )
    args = ap.parse_args()
    folder = args.cache / args.frame.replace("/", "_")
    if not (folder / "nb.npz").is_file() or not (folder / "meta.npz").is_file():
        print(
            f"bench_subpixel: error: no cached frame in {folder} "
            "(run experiments/tune_subpixel.py first)",
            file=sys.stderr,
        )
        return 2
    if args.repeats < 1 or args.frames < 0:
        print("bench_subpixel: error: --repeats must be >= 1, --frames >= 0", file=sys.stderr)
        return 2
    from stereowide_ros.model.matcher import to_gray
    from stereowide_ros.model import sgm

    z = np.load(folder / "nb.npz")
    meta = np.load(folder / "meta.npz")
    gray = [
        np.rint(to_gray(meta[k]) * np.float32(255.0)).astype(np.uint8) for k in ("left", "right")
    ]
    valid = (z["kind"] == sgm.VALID) & ~z["unusable"]
    print(f"frame {args.frame} {gray[0].shape[1]}x{gray[0].shape[0]}; load {os.getloadavg()}")
    from stereowide_ros.model import photometric

    res = {}
    fast = photometric.refine
    for name, imgs in (("without", ()), ("with", gray), ("with numpy", gray)):
        # "with numpy": the alignment's numpy form, what runs where the C kernels are not built
        photometric.refine = photometric.refine_numpy if name == "with numpy" else fast
        try:
            ts = times(
                lambda imgs=imgs: sgm.refine_subpixel(z["dl"], z["off_c"], valid, *imgs),
                args.repeats,
            )
        finally:
            photometric.refine = fast
        res[name] = float(np.median(ts))
        print(
            f"refine_subpixel {name.replace(' numpy', '')} the images"
            + (" (numpy alignment)" if "numpy" in name else "")
            + f": median {np.median(ts) * 1e3:.0f} ms, "
            f"min {min(ts) * 1e3:.0f} ms"
        )
    if args.frames:
        import torch

        from stereowide_ros import StereoMatcher
        from stereowide_ros.model.readout import ReadoutConfig

        m = StereoMatcher.from_checkpoint()
        rc = ReadoutConfig(subpixel=True, refine="sgm")
        D = int(meta["D"])
        ts = times(lambda: m.compute(meta["left"], meta["right"], D, rc), args.frames)
        frame = float(np.median(ts))
        added = res["with"] - res["without"]
        print(
            f"frame (D = {D}, {torch.get_num_threads()} threads): "
            + " ".join(f"{t:.2f}" for t in ts)
            + f" s, median {frame:.2f} s; the alignment adds {added * 1e3:.0f} ms = "
            f"{100 * added / frame:.1f} %, the whole sub-pixel step "
            f"{100 * res['with'] / frame:.1f} %"
        )
    print(f"load {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

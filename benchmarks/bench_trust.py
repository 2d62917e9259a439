"""What the calibrated confidence costs per profile: its cues (model/trust.py: SGBM's
agreement, the photometric residual, SGM's mask, the local statistics) and the logistic model,
timed alone at each profile's resolution, beside the profile's whole frame, interleaved.

    python -m benchmarks.bench_trust [--repeats 10]

A synthetic VGA pair (640x480, D = 128) brought to the profile's resolution as the node does
(``compute_downscaled``: INTER_AREA, D / downscale); the cues are computed on the profile's own
readout of it (``record_trust_inputs``).  Medians; the share is of the same moments' frame."""

from __future__ import annotations

import argparse
import math
import os
import statistics
from dataclasses import replace

import cv2
import numpy as np
import torch

from stereowide_ros.model.memory import reuse_freed_memory
from stereowide_ros.model.trust import trust_inputs
from stereowide_ros.pipeline.pair import load_matcher
from stereowide_ros.pipeline.params import PROFILE_NAMES, profile_defaults

from benchmarks.common import cpu_name, matmul_gflops, timed, vga_pair


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=10, help="timed runs of each (median)")
    ap.add_argument("--max-disparity", type=int, default=128, help="D at full resolution")
    args = ap.parse_args()
    reuse_freed_memory()
    D = args.max_disparity
    s = vga_pair(D)
    print(
        f"machine: {cpu_name()}, {os.cpu_count()} CPUs, torch {torch.__version__}; fp32 matmul "
        f"{matmul_gflops():.0f} GFLOP/s now; median of {args.repeats}"
    )
    for name in PROFILE_NAMES:
        p = replace(profile_defaults(name), max_disparity=D, use_compile=False)
        m = load_matcher(p)
        if m.trust is None:
            print(f"  profile {name}: no trust model")
            continue
        k = p.downscale
        h, w = 480 // k, 640 // k
        small = [cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA) for im in (s.left, s.right)]
        d = max(1, math.ceil(D / k))
        rc = p.readout_for(m)
        m.record_trust_inputs = True
        r = m.compute(small[0], small[1], d, rc)
        m.record_trust_inputs = False
        by = r.trust_inputs
        gray = small  # the synthetic pair is 8-bit gray already
        index = np.rint(np.where(r.valid, r.disparity, 0)).astype(np.int32)

        def cues():
            c = trust_inputs(by[0], by[1], index, gray[0], d, r.valid, gray[1], r.disparity)
            return m.trust.probability(c)

        def frame():
            return m.compute_downscaled(s.left, s.right, D, k, rc)

        cues(), frame()  # warm-up
        tc, tf = [], []
        for _ in range(args.repeats):
            tc.append(timed(cues))
            tf.append(timed(frame))
        c, f = statistics.median(tc), statistics.median(tf)
        print(
            f"  profile {name:8s} ({w}x{h}, D {d}): cues + model {1000 * c:6.1f} ms, the whole "
            f"frame {1000 * f:7.1f} ms: {100 * c / f:4.1f} % of it"
        )


if __name__ == "__main__":
    main()

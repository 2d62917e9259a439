"""The kernel variants side by side on this CPU: every instruction-set build it can run, and
torch's own kernels (``native_kernel: false``), for S7 + learned + SGM at KITTI size.

    python benchmarks/bench_isa.py [--repeats 2] [--size KITTI|VGA] [--variants avx2,avx512]

Prints the CPU, torch's fp32 2048^3 matmul rate (the machine's practical ceiling, measured at the
start and the end), then per variant the median stage times of ``StereoMatcher.compute`` (features,
correlation, SGM readout), the correlation's GFLOP/s as a share of the matmul rate, and the frame
as a multiple of its fp32 FLOP floor (network FLOPs / matmul rate).  Rows are interleaved (round
robin over the variants, ``--repeats`` rounds) so that a slow minute of this shared machine hits
all of them alike.  The shipped S7 + learned weights on a synthetic textured pair shifted 20 px;
the variant is switched in-process through STEREOWIDE_ISA (native/isa.py).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch

from stereowide_ros import InferenceConfig, ReadoutConfig, StereoMatcher
from stereowide_ros.model.native import isa, loader
from stereowide_ros.model.native import sgm as native_sgm

SIZES = {"KITTI": (375, 1242, 228), "VGA": (480, 640, 128)}


def matmul_gflops(n: int = 2048, repeats: int = 10) -> float:
    """Best 2048^3 fp32 matmul of ``repeats`` (the best: this machine's rate swings between runs,
    and a ceiling taken in a slow moment would flatter the kernels)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t)
    return 2 * n**3 / best / 1e9


def network_flops(matcher: StereoMatcher, h: int, w: int, d: int) -> tuple[float, float]:
    """(features of both images, learned correlation) FLOPs, as bench_inference counts them."""
    from bench_inference import correlation_flops, feature_flops  # the same FLOP accounting

    return 2 * feature_flops(matcher.model, h, w), correlation_flops("learned", h, w, d)


def textured_pair(h: int, w: int, shift: int = 20) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    rng = np.random.default_rng(0)
    left = cv2.GaussianBlur(rng.random((h, w + shift)).astype(np.float32), (0, 0), 1.2)
    return left[:, shift:].copy(), left[:, :w].copy()


def cpu_name() -> str:
    from bench_inference import cpu_name as name

    return name()


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--repeats", type=int, default=2, help="interleaved timed rounds (median)")
    ap.add_argument("--size", choices=sorted(SIZES), default="KITTI", help="frame size and D")
    ap.add_argument(
        "--variants",
        default="",
        help="comma-separated variants to time (default: every one this CPU runs) plus 'torch'",
    )
    ap.add_argument(
        "--skip-torch",
        action="store_true",
        help="skip the torch-kernel row (its first call compiles)",
    )
    args = ap.parse_args()
    flags = isa.cpu_flags()
    runnable = [n for n in isa.SOURCES["corr_kernel.c"] if isa.runnable(isa.VARIANTS[n])]
    names = [v for v in args.variants.split(",") if v] or runnable + ["torch"]
    if args.skip_torch and "torch" in names:
        names.remove("torch")
    wide = sorted(f for f in flags if f in {"avx2", "fma", "avx512f", "amx_bf16", "asimd"})
    print(
        f"CPU: {cpu_name()} ({' '.join(wide)}), {os.cpu_count()} CPUs, torch {torch.__version__}"
    )
    print(f"variants this CPU runs: {', '.join(runnable)}; timing: {', '.join(names)}")
    h, w, d = SIZES[args.size]
    left, right = textured_pair(h, w)
    rc = ReadoutConfig(refine="sgm")
    torch.manual_seed(0)
    ceiling0 = matmul_gflops()
    print(f"torch fp32 matmul 2048^3 (best of 10): {ceiling0:.1f} GFLOP/s")
    base = StereoMatcher.from_checkpoint(inference=InferenceConfig(precision="fp32"))
    matchers = {}
    for name in names:
        if name == "torch":
            cfg = InferenceConfig(precision="fp32", native_kernel=False)
        else:
            cfg = InferenceConfig(precision="fp32")
        matchers[name] = StereoMatcher(base.model, inference=cfg)
    ff, fc = network_flops(base, h, w, d)
    runs: dict[str, list[dict]] = {n: [] for n in names}
    for rnd in range(args.repeats + 1):  # round 0 warms up (compiles, first-use builds)
        for name in names:
            # the torch row keeps the default variant for the SGM (its correlation is torch's)
            os.environ[isa.ENV] = "" if name == "torch" else name
            t0 = time.perf_counter()
            r = matchers[name].compute(left, right, d, rc)
            tt = dict(r.timings, total_s=time.perf_counter() - t0)
            tt["sgm_variant"] = loader.status(native_sgm.SOURCE)
            tt["corr_variant"] = "torch" if name == "torch" else loader.status("corr_kernel.c")
            if rnd:
                runs[name].append(tt)
    os.environ.pop(isa.ENV, None)
    ceiling1 = matmul_gflops()
    ceiling = max(ceiling0, ceiling1)
    floor_s = (ff + fc) / (ceiling * 1e9)
    print(f"torch fp32 matmul at the end: {ceiling1:.1f} GFLOP/s; ratios below use {ceiling:.1f}")
    print(
        f"{args.size} {w}x{h}, D = {d}, S7 + learned + SGM, fp32: {(ff + fc) / 1e9:.0f} GFLOP "
        f"(features {ff / 1e9:.0f}, correlation {fc / 1e9:.0f}); FLOP floor {floor_s:.2f} s"
    )
    print(
        f"{'row':<8} {'corr kernel':<12} {'SGM kernel':<12} {'features':>9} {'corr':>8} "
        f"{'SGM':>7} {'total':>8} {'corr % GEMM':>12} {'x floor':>8}"
    )
    for name in names:
        med = {
            k: statistics.median(r[k] for r in runs[name])
            for k in runs[name][0]
            if k.endswith("_s")
        }
        last = runs[name][-1]
        corr_rate = fc / med["correlation_s"] / 1e9
        print(
            f"{name:<8} {last['corr_variant']:<12} {last['sgm_variant']:<12} "
            f"{med['features_s']:>8.2f}s {med['correlation_s']:>7.2f}s {med['readout_s']:>6.2f}s "
            f"{med['total_s']:>7.2f}s {100 * corr_rate / ceiling:>11.1f}% "
            f"{med['total_s'] / floor_s:>7.2f}x"
        )


if __name__ == "__main__":
    main()

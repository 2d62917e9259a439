"""The kernel variants side by side on this CPU: every instruction-set build it can run, and
torch's own kernels (``native_kernel: false``), for S7 + learned + SGM at KITTI size.

    python -m benchmarks.bench_isa [--repeats 2] [--size KITTI|VGA] [--rows avx2,avx2-int16]

Each row runs in a child process with its instruction set capped for *everything* in it: our C
kernels through STEREOWIDE_ISA (which below the CPU's own choice also hides bf16 units from
``precision: auto``), and torch's through MKL_ENABLE_INSTRUCTIONS,
ONEDNN_MAX_CPU_ISA and ATEN_CPU_CAPABILITY. So on an AVX-512 machine the ``avx2`` rows emulate an
AVX2-only CPU of the same clock: features, GEMM ceiling and kernels all limited to AVX2 (a real
AVX2 CPU has its own caches and ports: the emulation is an estimate, the CPU it ran on is printed).
Per row: torch's fp32 2048^3 matmul rate under the same cap (the ceiling of that instruction set),
the median stage times of ``StereoMatcher.compute`` (features, correlation, SGM readout), the
correlation's GFLOP/s as a share of that ceiling, and the frame as a multiple of its fp32 FLOP
floor (network FLOPs / ceiling). Rows are run twice, in one order and then in the reverse, so that
a slow minute of a shared machine hits all of them alike. The shipped S7 + learned weights on a
synthetic textured pair shifted 20 px; fp32, or with a ``-int16`` row the learned correlation's
int16 kernel (what ``precision: auto`` runs on such a CPU without bf16 units), with a ``-bf16`` row
bf16 features (and the fp32 correlation; the bf16 AMX kernel on an ``amx`` row), with ``-auto``
what ``precision: auto`` runs (on AMD Zen 4: bf16 features and the int16 correlation); the FLOP
floor is fp32's in all.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess

import torch

from stereowide_ros.model.native import isa

# the same FLOP accounting and the same ceiling (best of 10 2048^3 matmuls) as bench_inference
from benchmarks.common import (
    capped_env,
    correlation_flops,
    cpu_name,
    feature_flops,
    matmul_gflops,
    medians,
    module_command,
    textured_pair,
    timed_compute,
)

SUFFIXES = ("-int16", "-bf16", "-auto")  # a row's precision; none = fp32
SIZES = {"KITTI": (375, 1242, 228), "VGA": (480, 640, 128)}


def child(row: str, size: str, frames: int) -> None:
    """One row in this process (its caps already in the environment): prints one JSON line."""
    from stereowide_ros import InferenceConfig, StereoMatcher
    from stereowide_ros.model.memory import reuse_freed_memory
    from stereowide_ros.model.native import kernels

    reuse_freed_memory()  # the node's allocator setting (memory.py): no page faults per frame
    h, w, d = SIZES[size]
    left, right = textured_pair(h, w)
    torch.manual_seed(0)
    gemm = matmul_gflops()
    m = StereoMatcher.from_checkpoint(
        inference=InferenceConfig(
            precision=row.rsplit("-", 1)[1] if row.endswith(SUFFIXES) else "fp32",
            native_kernel=not row.startswith("torch"),
        )
    )
    uses = {u.stage: u.describe() for u in kernels.in_use("cpu", m.inference.native_kernel)}
    from stereowide_ros.pipeline.params import NodeParams

    rc = NodeParams().readout_for(m)  # the node's defaults: SGM, sub-pixel (with alignment)
    assert rc.refine == "sgm"
    m.compute(left, right, d, rc)  # warm-up: torch.compile, first-use builds, page mapping
    med = medians([timed_compute(m, left, right, d, rc) for _ in range(frames)])
    print(
        json.dumps(
            {
                "row": row,
                "gemm": max(gemm, matmul_gflops()),
                "features_flops": 2 * feature_flops(m.model, h, w),
                "corr_flops": correlation_flops("learned", h, w, d),
                "kernels": uses,
                **med,
            }
        )
    )


def run_row(row: str, size: str, frames: int) -> dict:
    variant = row.split("-")[-1] if row.startswith("torch") else row.split("-")[0]
    env = capped_env(variant)
    # below the CPU's own choice this also hides the features the variant lacks (bf16 units)
    env[isa.ENV] = variant
    if os.environ.get("STEREOWIDE_MALLOC_TUNING", "1") != "0":
        env["MALLOC_ARENA_MAX"] = "1"  # as the node's launcher exports (memory.py)
    out = subprocess.run(
        module_command(__spec__.name, "--child", row, "--size", size, "--frames", str(frames)),
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    if out.returncode != 0:
        raise RuntimeError(f"row {row} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--repeats", type=int, default=2, help="timed frames per row and pass")
    ap.add_argument("--size", choices=sorted(SIZES), default="KITTI", help="frame size and D")
    ap.add_argument(
        "--rows",
        default="",
        help="comma-separated rows: a variant (generic, avx2, avx512, avx512vnni, amx, neon), "
        "VARIANT-int16 (its int16 correlation kernel), VARIANT-bf16 (bf16 features), "
        "VARIANT-auto (precision auto) or torch-VARIANT (torch's correlation under that "
        "variant's caps); default: every variant this CPU runs, the int16 kernel of those that "
        "have a native one (generic too on x86), bf16 under the best where the CPU has bf16 "
        "units (and auto where it is neither of those: bf16+int16), and torch under the best "
        "and under avx2",
    )
    ap.add_argument("--child", default="", help=argparse.SUPPRESS)
    ap.add_argument("--frames", type=int, default=1, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child, args.size, args.frames)
        return
    runnable = [n for n in isa.SOURCES["corr_kernel.c"] if isa.runnable(isa.VARIANTS[n])]
    from stereowide_ros.model.native.corr import int16_native
    from stereowide_ros.model.network import arithmetic, cpu_has_bf16

    auto = arithmetic("auto", torch.device("cpu"))
    # default rows: each variant, its int16 kernel where native (what auto runs on such a CPU), ...
    rows = [r for r in args.rows.split(",") if r] or (
        runnable
        + [f"{v}-int16" for v in runnable if int16_native(v)]
        + ([f"{runnable[-1]}-bf16"] if cpu_has_bf16() else [])
        + ([f"{runnable[-1]}-auto"] if auto == "bf16+int16" else [])
        + [f"torch-{runnable[-1]}"]
        + (["torch-avx2"] if "avx2" in runnable[:-1] else [])
    )
    flags = isa.cpu_flags()
    wide = sorted(f for f in flags if f in {"avx2", "fma", "avx512f", "amx_bf16", "asimd"})
    print(
        f"CPU: {cpu_name()} ({' '.join(wide)}), {os.cpu_count()} CPUs, torch {torch.__version__}"
    )
    print(f"precision auto here: {auto} (the node's default)")
    print(f"load average at the start: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    h, w, d = SIZES[args.size]
    results: dict[str, list[dict]] = {r: [] for r in rows}
    for order in (rows, rows[::-1]):  # forth and back: drift in the machine's speed evens out
        for row in order:
            results[row].append(run_row(row, args.size, args.repeats))
    print(f"load average at the end: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    first = results[rows[0]][0]
    ff, fc = first["features_flops"], first["corr_flops"]
    print(
        f"{args.size} {w}x{h}, D = {d}, S7 + learned + SGM, fp32: {(ff + fc) / 1e9:.0f} GFLOP "
        f"(features {ff / 1e9:.0f}, correlation {fc / 1e9:.0f}); each row's FLOP floor = that / "
        "its own GEMM rate; times are medians over both passes"
    )
    print(
        f"{'row':<16} {'correlation':<28} {'SGM':<10} {'GEMM GF/s':>9} {'features':>9} "
        f"{'corr':>8} {'SGM':>7} {'total':>8} {'corr%GEMM':>9} {'x floor':>8}"
    )
    for row in rows:
        rs = results[row]
        med = {k: statistics.median(r[k] for r in rs) for k in rs[0] if k.endswith("_s")}
        gemm = max(r["gemm"] for r in rs)
        floor_s = (ff + fc) / (gemm * 1e9)
        corr_rate = fc / med["correlation_s"] / 1e9
        k = rs[-1]["kernels"]
        print(
            f"{row:<16} {k['correlation'][:28]:<28} {k['SGM'][:10]:<10} {gemm:>9.1f} "
            f"{med['features_s']:>8.2f}s {med['correlation_s']:>7.2f}s {med['readout_s']:>6.2f}s "
            f"{med['total_s']:>7.2f}s {100 * corr_rate / gemm:>8.1f}% "
            f"{med['total_s'] / floor_s:>7.2f}x"
        )


if __name__ == "__main__":
    main()

"""The learned-correlation C kernel alone, one thread, built with chosen vector widths and pixel
tiles: how the variants' tiles were chosen (docs/design.md, "One build per instruction set").

    python -m benchmarks.dev.bench_kernel_tiles [BUILD ...]

A BUILD is NAME:VECTOR_BYTES:TILE_PIXELS:MARCH[:MACRO=VALUE...][:@FILE], e.g.
``avx2_p3:32:3:x86-64-v3``; extra macros such as ``XG=24`` (the pixel group) are passed as -D, and
``@FILE`` builds another version of the source (e.g. the output of
``git show REV:stereowide_ros/model/native/corr_kernel.c``) for before/after rows.  The default
set is every tile of 2-6 pixels for AVX2, the shipped AVX-512 and generic builds, and the build
before the variants existed (64-byte vectors, 6-pixel tile) compiled for AVX2, which spills.
Builds the CPU cannot run are skipped.  Rows are interleaved over 3 timed rounds (best of 3 is
printed); all builds must give the same peaks as the first one (checked).  4 rows x 1242 px,
D = 228, 128 hidden channels, peak mode (what the raw readout runs).
"""

from __future__ import annotations

import argparse
import ctypes
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import torch

from stereowide_ros.model.native import corr, isa

DEFAULT = [
    "avx512_p6:64:6:x86-64-v4",
    "avx2_p2:32:2:x86-64-v3",
    "avx2_p3:32:3:x86-64-v3",
    "avx2_p4:32:4:x86-64-v3",
    "avx2_p6:32:6:x86-64-v3",
    "before_variants_on_avx2:64:6:x86-64-v3",
    "generic_p3:16:3:x86-64",
]
MARCH_NEEDS = {"x86-64-v4": "avx512", "x86-64-v3": "avx2", "x86-64": "generic"}


def build(
    name: str, vbytes: int, tile: int, march: str, out: Path, defines: tuple[str, ...] = ()
) -> ctypes.CDLL:
    src = Path(corr.__file__).with_name(corr.SOURCE)
    for d in defines:  # "@path": another version of the kernel's source, for before/after rows
        if d.startswith("@"):
            src = Path(d[1:])
    defines = tuple(d for d in defines if not d.startswith("@"))
    so = out / f"{name}.so"
    cmd = [shutil.which("gcc") or "cc", "-O3", "-fPIC", "-shared", "-std=gnu11"]
    cmd += ["-ffp-contract=fast", f"-march={march}", f"-DSW_VBYTES={vbytes}"]
    cmd += [
        f"-DSW_TILE_P={tile}",
        *(f"-D{d}" for d in defines),
        "-Wno-psabi",
        "-o",
        str(so),
        str(src),
        "-lm",
    ]
    subprocess.run(cmd, check=True)
    lib = ctypes.CDLL(str(so))
    for fn, argtypes in corr._SIGNATURES.items():
        f = getattr(lib, fn)
        f.argtypes, f.restype = argtypes, ctypes.c_int
    return lib


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "builds",
        nargs="*",
        default=DEFAULT,
        help="NAME:VECTOR_BYTES:TILE:MARCH[:MACRO=VALUE...][:@SOURCE], e.g. a:64:8:x86-64-v4:XG=8",
    )
    args = ap.parse_args()
    torch.set_num_threads(1)
    hd, rows, w, D = 128, 4, 1242, 228
    torch.manual_seed(0)
    a, b1 = torch.randn(3 * hd, rows, w), torch.randn(hd)
    c, v = torch.randn(hd, rows, w + D + corr.PAD), torch.randn(3, hd)
    peak = (torch.empty(rows, w), torch.empty(rows, w, dtype=torch.int64), torch.empty(rows, w))
    libs = {}
    with tempfile.TemporaryDirectory() as tmp:
        for spec in args.builds:
            name, vb, tile, march, *defines = spec.split(":")
            needs = isa.VARIANTS[MARCH_NEEDS.get(march, "generic")]
            if not isa.runnable(needs):
                print(f"{name}: skipped ({isa.missing(needs)})")
                continue
            libs[name] = build(name, int(vb), int(tile), march, Path(tmp), tuple(defines))
        times: dict[str, list[float]] = {n: [] for n in libs}
        ref = None
        real = corr.library
        try:
            for rnd in range(4):  # round 0 warms up
                for name, lib in libs.items():
                    corr.library = lambda lib=lib: lib
                    t = time.perf_counter()
                    corr.learned_scores(a, b1, c, v, 0.1, None, peak, D)
                    dt = time.perf_counter() - t
                    if rnd:
                        times[name].append(dt)
                    if ref is None:
                        ref = peak[1].clone()
                    elif not torch.equal(peak[1], ref):
                        raise SystemExit(f"{name} gives other peaks than the first build")
        finally:
            corr.library = real
    flops = rows * w * (D + 1) * hd * 9  # as bench_inference counts the kernel's part
    print(f"kernel alone, 1 thread, {rows} rows x {w} px, D = {D}, {hd} hidden channels")
    for name, ts in times.items():
        print(f"{name:<26} {min(ts) * 1e3:8.1f} ms  {flops / min(ts) / 1e9:6.1f} GFLOP/s")


if __name__ == "__main__":
    main()

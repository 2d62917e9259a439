"""The kernels' instruction-set variants: what each needs of the CPU, how it is compiled, and which
one a process uses (docs/design.md, "C kernels: one build per instruction set").

Each C source is compiled once per variant with fixed target flags (never ``-march=native``), so a
library is valid on every CPU that has the variant's features; the loader checks those features
against the running CPU before it loads anything.  No torch here: setup.py imports this file to
build the variants at install time.
"""

from __future__ import annotations

import hashlib
import os
import platform
from dataclasses import dataclass
from pathlib import Path

ENV = "STEREOWIDE_ISA"  # forces a variant (tests and benchmarks time the AVX2 path on AVX-512)

# x86-64-v3 / -v4 as the psABI defines them, in /proc/cpuinfo's spelling
_V3 = frozenset({"avx", "avx2", "bmi1", "bmi2", "f16c", "fma", "abm", "movbe", "xsave"})
_V4 = _V3 | {"avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl"}
_X86 = ("x86_64", "amd64")
_ARM = ("aarch64", "arm64")


@dataclass(frozen=True)
class Variant:
    """One build of the kernels: its name, the machines and CPU features it runs on, its compiler
    flags and the vector width / register tile its C is specialised to (docs/design.md)."""

    name: str
    machines: tuple[str, ...]  # platform.machine(), lower case; () = any
    needs: frozenset[str]  # CPU feature flags (/proc/cpuinfo "flags" / "Features")
    cflags: tuple[str, ...]
    vector_bytes: int  # SW_VBYTES: one vector register
    tile_pixels: int  # SW_TILE_P: pixels per register tile of the learned-correlation kernel
    rank: int  # the best variant the CPU can run wins

    def defines(self) -> list[str]:
        return [
            f"-DSW_VBYTES={self.vector_bytes}",
            f"-DSW_TILE_P={self.tile_pixels}",
            f'-DSW_ISA_NAME="{self.name}"',
        ]


# Register budgets behind the tiles (learned kernel: 3 accumulators per pixel + 3 broadcast taps +
# the hidden unit): AVX2 has 16 ymm -> 3 pixels (13 live; 4 pixels measured no faster on the
# Skylake and leave no spare register); AVX-512 has 32 zmm -> 8 (28 live; 7 % faster than 6 in
# bench_kernel_tiles.py on the Skylake-SP); NEON has 32 -> 6; the generic build keeps 16-byte
# vectors and assumes the 16 registers every x86-64 has -> 4 pixels (16 live; 102 against 125 ms
# for 3 pixels, bench_kernel_tiles.py on the Skylake-SP, SSE build).
VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("generic", (), frozenset(), (), 16, 4, 0),
        Variant("avx2", _X86, _V3, ("-march=x86-64-v3",), 32, 3, 1),
        Variant("avx512", _X86, _V4, ("-march=x86-64-v4",), 64, 8, 2),
        # the int16 correlation's multiply-adds fused (VPDPWSSD): Cascade/Ice Lake, Zen 4 and later
        Variant(
            "avx512vnni",
            _X86,
            _V4 | {"avx512_vnni"},
            ("-march=x86-64-v4", "-mavx512vnni"),
            64,
            8,
            3,
        ),
        Variant(
            "amx",
            _X86,
            _V4 | {"amx_tile", "amx_bf16", "avx512_bf16", "avx512_vnni"},
            ("-march=x86-64-v4", "-mamx-tile", "-mamx-bf16", "-mavx512bf16", "-mavx512vnni"),
            64,
            8,
            4,
        ),
        Variant("neon", _ARM, frozenset({"asimd"}), ("-march=armv8-a",), 16, 6, 1),
    )
}

# Which variants each source has: the SGM kernels gain nothing from VNNI or AMX (no 16-bit
# multiply-adds)
SOURCES: dict[str, tuple[str, ...]] = {
    "corr_kernel.c": ("generic", "avx2", "avx512", "avx512vnni", "amx", "neon"),
    "sgm_kernel.c": ("generic", "avx2", "avx512", "neon"),
}

# Per-source flags: the SGM costs must round exactly as the numpy reference (no FMA contraction);
# the correlation is a sum whose tolerance allows it
SOURCE_CFLAGS: dict[str, tuple[str, ...]] = {
    "corr_kernel.c": ("-ffp-contract=fast",),
    "sgm_kernel.c": ("-ffp-contract=off",),
}
COMMON_CFLAGS = ("-O3", "-fPIC", "-shared", "-std=gnu11")
# The generic build names its target too: a distribution's gcc may default to x86-64-v2 or -v3,
# and a generic library built for that would die on the baseline CPUs it exists for
BASELINE_CFLAGS: dict[str, tuple[str, ...]] = {
    "x86_64": ("-march=x86-64",),
    "amd64": ("-march=x86-64",),
    "aarch64": ("-march=armv8-a",),
}
LIBS = ("-lm",)


class IsaError(ValueError):
    """STEREOWIDE_ISA names a variant this CPU cannot run, or no variant at all (a configuration
    error: the node and the command-line tools refuse to start, exit code 2)."""


def machine() -> str:
    return platform.machine().lower()


_flags_cache: frozenset[str] | None = None


def cpu_flags(cpuinfo: str | None = None) -> frozenset[str]:
    """The CPU's feature flags: /proc/cpuinfo's ``flags`` (x86) or ``Features`` (ARM) line."""
    global _flags_cache
    if cpuinfo is None and _flags_cache is not None:
        return _flags_cache
    text = cpuinfo
    if text is None:
        try:
            text = Path("/proc/cpuinfo").read_text()
        except OSError:
            text = ""
    flags: frozenset[str] = frozenset()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            flags = frozenset(value.split())
            break
    if not flags and machine() in _ARM:
        flags = frozenset({"asimd"})  # Advanced SIMD is mandatory in ARMv8-A
    if cpuinfo is None:
        _flags_cache = flags
    return flags


def runnable(v: Variant, flags: frozenset[str] | None = None, mach: str | None = None) -> bool:
    """Whether this CPU can run variant ``v``."""
    mach = machine() if mach is None else mach
    flags = cpu_flags() if flags is None else flags
    return (not v.machines or mach in v.machines) and v.needs <= flags


def missing(v: Variant, flags: frozenset[str] | None = None, mach: str | None = None) -> str:
    """Why variant ``v`` cannot run here ('' if it can)."""
    mach = machine() if mach is None else mach
    flags = cpu_flags() if flags is None else flags
    if v.machines and mach not in v.machines:
        return f"it is for {'/'.join(v.machines)}, this machine is {mach}"
    lacking = sorted(v.needs - flags)
    return f"this CPU lacks {', '.join(lacking)}" if lacking else ""


def forced() -> str | None:
    """The variant STEREOWIDE_ISA forces, checked (IsaError if unknown or not runnable here)."""
    name = os.environ.get(ENV, "").strip().lower()
    if not name:
        return None
    if name not in VARIANTS:
        raise IsaError(
            f"{ENV}={name!r} is not a kernel variant; choose one of {', '.join(VARIANTS)}"
        )
    why = missing(VARIANTS[name])
    if why:
        raise IsaError(f"{ENV}={name} cannot run here: {why}")
    return name


def usable_flags() -> frozenset[str]:
    """The CPU features this process's choices may use: the CPU's, or with STEREOWIDE_ISA forcing
    a variant below the CPU's own choice only those that variant needs, so that it runs what a
    CPU with just those features would (forcing avx2 on an AVX-512 BF16 machine also turns
    precision auto's bf16 features off, as on an AVX2-only CPU); forcing the variant the CPU
    would choose anyway changes nothing."""
    name = forced()
    flags = cpu_flags()
    if name is None or name == choose("corr_kernel.c", flags, machine()).name:
        return flags
    return flags & VARIANTS[name].needs


def choose(source: str, flags: frozenset[str] | None = None, mach: str | None = None) -> Variant:
    """The variant of ``source`` to use: the best one this CPU runs, or with STEREOWIDE_ISA the
    best one that needs no more than the forced variant does (amx -> avx512 for the SGM)."""
    names = SOURCES[source]
    force = forced() if flags is None and mach is None else None
    cands = [VARIANTS[n] for n in names if runnable(VARIANTS[n], flags, mach)]
    if force is not None:
        cap = VARIANTS[force]
        cands = [
            v
            for v in cands
            if v.needs <= cap.needs and (not v.machines or set(v.machines) == set(cap.machines))
        ]
    return max(cands, key=lambda v: v.rank)  # generic runs everywhere


def buildable(source: str, mach: str | None = None) -> list[Variant]:
    """The variants of ``source`` a compiler for this machine can target (install builds them all,
    so an image copied to another CPU of the same architecture still finds its variant)."""
    mach = machine() if mach is None else mach
    return [
        VARIANTS[n]
        for n in SOURCES[source]
        if not VARIANTS[n].machines or mach in VARIANTS[n].machines
    ]


def compile_command(
    cc: str, source: Path, variant: Variant, out: Path, mach: str | None = None
) -> list[str]:
    """``cc``'s command line for ``variant`` of ``source``; ``mach`` is the target machine
    (default: this one; a cross-compiler's target otherwise)."""
    mach = machine() if mach is None else mach
    return [
        cc,
        *COMMON_CFLAGS,
        *SOURCE_CFLAGS.get(source.name, ()),
        *(variant.cflags or BASELINE_CFLAGS.get(mach, ())),
        *variant.defines(),
        "-o",
        str(out),
        str(source),
        *LIBS,
    ]


def library_name(source: Path, variant: Variant, text: bytes) -> str:
    """The installed library's file name: the hash of the source and its compiler flags in it,
    so a library never outlives the source or flags it was built from (an edited checkout, a
    partial upgrade)."""
    # the file's name only: setup.py builds from the checkout, the loader looks in site-packages
    flags = " ".join(compile_command("cc", Path(source.name), variant, Path("out"))).encode()
    digest = hashlib.sha256(text + b"\0" + flags).hexdigest()[:12]
    return f"{source.stem}-{variant.name}-{digest}.so"

"""What more than one benchmark needs: the CPU's name, the timing loops, the FLOP accounting and
its matmul ceiling, a synthetic textured pair, and torch's instruction-set caps for a child
process.  The scripts import it as ``benchmarks.common`` (they run as ``python -m
benchmarks.<name>`` from the repository root), never from each other.  torch is imported where
it is used: a script that re-executes itself with capped instruction sets must not load it
first."""

from __future__ import annotations

import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
# the data sets live beside the checkout (../shared/data), as the docs' commands assume
DATA = REPO.parent / "shared" / "data"

# torch's own instruction-set caps for a process whose kernels are capped at ``variant``
TORCH_CAPS = {
    "generic": {"MKL_ENABLE_INSTRUCTIONS": "AVX2", "ONEDNN_MAX_CPU_ISA": "AVX2",
                "ATEN_CPU_CAPABILITY": "avx2"},
    "avx2": {"MKL_ENABLE_INSTRUCTIONS": "AVX2", "ONEDNN_MAX_CPU_ISA": "AVX2",
             "ATEN_CPU_CAPABILITY": "avx2"},
    "avx512": {},
    "avx512vnni": {},
    "amx": {},
    "neon": {},
}  # fmt: skip


def cpu_name() -> str:
    """/proc/cpuinfo's model name, family and model, and its widest vector ISA: every speed
    figure names its CPU (a bare "AMD EPYC" names several generations)."""
    info: dict[str, str] = {}
    try:
        for line in open("/proc/cpuinfo"):
            key, _, value = line.partition(":")
            info.setdefault(key.strip(), value.strip())
            if not line.strip():
                break
    except OSError:
        return "unknown CPU"
    name = info.get("model name", "unknown CPU")
    flags = set(info.get("flags", "").split())
    isa = next(
        (f for f in ("amx_tile", "avx512_bf16", "avx512f", "avx2", "asimd") if f in flags), ""
    )
    family = f"family {info['cpu family']} model {info['model']}" if "cpu family" in info else ""
    extra = ", ".join(x for x in (family, isa.replace("_tile", "").upper()) if x)
    return f"{name} ({extra})" if extra else name


def module_command(spec_name: str, *args: str) -> list[str]:
    """The command that runs benchmark module ``spec_name`` (a ``__spec__.name``) in a child
    process.  The child keeps the parent's folder (and PYTHONPATH): where ``python -m`` found
    ``benchmarks``."""
    return [sys.executable, "-m", spec_name, *args]


def timed(fn: Callable[[], object]) -> float:
    """Seconds one call of ``fn`` takes."""
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def times(fn: Callable[[], object], repeats: int) -> list[float]:
    """Seconds of each of ``repeats`` calls of ``fn``."""
    return [timed(fn) for _ in range(repeats)]


def medians(runs: list[dict[str, float]]) -> dict[str, float]:
    """Per key, the median over runs (dicts with the keys of the first)."""
    return {k: statistics.median(r[k] for r in runs) for k in runs[0]}


def timed_compute(matcher, left, right, d: int, rc=None) -> dict[str, float]:
    """One ``matcher.compute``: its stage timings and ``total_s``, the whole call."""
    t = time.perf_counter()
    r = matcher.compute(left, right, d, rc)
    return dict(r.timings, total_s=time.perf_counter() - t)


def vga_pair(max_disparity: int):
    """The synthetic VGA scene (640x480, objects up to 0.75 D) the profile benchmarks time."""
    from stereowide_ros.data.synthetic import SyntheticConfig, make_pair

    cfg = SyntheticConfig(height=480, width=640, max_disp=0.75 * max_disparity, n_objects=6)
    return make_pair(cfg, seed=0)


def textured_pair(h: int, w: int, shift: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """A blurred-noise pair, the right view shifted ``shift`` px: texture everywhere, no data."""
    import cv2

    rng = np.random.default_rng(0)
    left = cv2.GaussianBlur(rng.random((h, w + shift)).astype(np.float32), (0, 0), 1.2)
    return left[:, shift:].copy(), left[:, :w].copy()


def feature_flops(net, h: int, w: int) -> float:
    """Multiply-adds x 2 of the siamese branch at H x W (padded size), per image."""
    import torch

    m = net.features.multiple
    hh, ww = -(-h // m) * m, -(-w // m) * m
    flops, scale = 0.0, 1
    for layer in net.features.layers.modules():
        if isinstance(layer, torch.nn.Conv2d):
            flops += 2 * layer.in_channels * layer.out_channels * 9 * (hh // scale) * (ww // scale)
        elif isinstance(layer, torch.nn.MaxPool2d):
            scale *= 2
        elif isinstance(layer, torch.nn.ConvTranspose2d):
            flops += 2 * layer.in_channels * layer.out_channels * 9 * (hh // scale) * (ww // scale)
            scale //= 2
    return flops


def correlation_flops(corr: str, h: int, w: int, d: int, theta: int = 64) -> float:
    n = h * w * (d + 1)
    if corr == "inner":
        return 2.0 * theta * n
    hd = 2 * theta
    proj = 2.0 * h * w * theta * hd * 6  # 3 left + 3 right projections
    return proj + n * hd * (3 + 6)  # add a, add b1, relu; 3 taps x (mul + add)


def matmul_gflops(n: int = 2048, repeats: int = 10, dtype=None) -> float:
    """Best single 2048^3 matmul of ``repeats`` in ``dtype``: the practical ceiling.  The best, not
    the mean: this machine's matmul rate swings by up to 1.8x between runs, and ratios to a ceiling
    measured in a slow moment would flatter the network.  ``dtype`` None: float32."""
    import torch

    dtype = dtype or torch.float32
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    a @ b
    best = min(timed(lambda: a @ b) for _ in range(repeats))
    return 2 * n**3 / best / 1e9


def capped_env(variant: str) -> dict[str, str]:
    """os.environ with torch's instruction set capped as for ``variant`` (TORCH_CAPS) and a
    torch.compile cache of its own per set of caps: that cache is not keyed on
    ATEN_CPU_CAPABILITY, and a kernel cached by an uncapped process and loaded under the AVX2
    caps computed garbage, the reverse aborted (torch 2.13, the Zen 4 EPYC)."""
    caps = TORCH_CAPS[variant]
    name = "-".join(f"{k}={v}" for k, v in sorted(caps.items())) or "uncapped"
    cache = os.path.join(tempfile.gettempdir(), f"stereowide-inductor-{os.getuid()}", name)
    return {**os.environ, **caps, "TORCHINDUCTOR_CACHE_DIR": cache}

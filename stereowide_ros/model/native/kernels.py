"""Which kernel each CPU stage of a frame runs, and what a fallback costs: what the node logs at
start and reports in /diagnostics, and what the benchmarks and stereowide-eval print in their
headers (no silent slow path)."""

from __future__ import annotations

from dataclasses import dataclass

from . import corr, isa, loader
from . import sgm as native_sgm

# What running the fallback costs, measured (docs/performance.md, "Kernel variants"): said with
# the warning so that a user can tell a slow robot from a broken one
FALLBACK_COST = {
    "correlation": "the torch correlation instead of the C kernel: 1.4-6x slower at KITTI size "
    "(by CPU)",
    "SGM": "the numpy SGM reference instead of the C kernel: ~50x slower (17 s vs 0.35 s per "
    "KITTI frame)",
}


@dataclass(frozen=True)
class KernelUse:
    stage: str  # "correlation" or "SGM"
    kernel: str  # "avx2 (C)", "torch", "numpy reference", ...
    fallback: str = ""  # why a slow path runs against the configuration's wish; "" if none

    def describe(self) -> str:
        if self.fallback:
            return f"{self.kernel}: {self.fallback}"
        return self.kernel

    def warning(self) -> str:
        """The WARN line for a fallback (empty without one)."""
        if not self.fallback:
            return ""
        return f"{self.stage} kernel unavailable ({self.fallback}); {FALLBACK_COST[self.stage]}"


def in_use(device_type: str = "cpu", native_kernel: bool = True) -> list[KernelUse]:
    """The kernel of each stage for a matcher on ``device_type`` with ``native_kernel``; loads the
    libraries (so a bad STEREOWIDE_ISA raises isa.IsaError here, at start, not at the first
    frame)."""
    uses = []
    if device_type != "cpu":
        uses.append(KernelUse("correlation", f"torch ({device_type})"))
    elif not native_kernel:
        uses.append(KernelUse("correlation", "torch (native_kernel: false)"))
    elif corr.library() is not None:
        uses.append(KernelUse("correlation", f"{isa.choose(corr.SOURCE).name} (C)"))
    else:
        uses.append(KernelUse("correlation", "torch", loader.status(corr.SOURCE)))
    # the regularisation runs on the CPU whatever the device (model/sgm.py)
    if native_sgm.library() is not None:
        uses.append(KernelUse("SGM", f"{isa.choose(native_sgm.SOURCE).name} (C)"))
    else:
        uses.append(KernelUse("SGM", "numpy reference", loader.status(native_sgm.SOURCE)))
    return uses


def header() -> str:
    """One line for benchmark and evaluation headers."""
    return "kernels: " + ", ".join(f"{u.stage} {u.describe()}" for u in in_use())

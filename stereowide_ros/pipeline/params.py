"""The node's parameters, declared once: each NodeParams field holds its type, default, range or
choices, description and whether it may change while the node runs.  The node declares its ROS
parameters from it, stereowide-bag and stereowide-eval build their flags from it (cli/args.py),
and the README table and config/params.yaml are generated from it (param_docs.py).

No ROS and no torch imports: the offline tools use it without either."""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, field, fields, replace
from importlib import resources
from typing import Any

from ..model.sgm import PRECISIONS, REFINES, SgmConfig
from ..camera.sync import SyncConfig

# REP 118's two depth encodings (pointcloud.depth_image writes them)
DEPTH_ENCODINGS = ("32FC1", "16UC1")

_SGM = SgmConfig()


def shipped_weights(name: str) -> str:
    """The path of a weights file that ships in the package (stereowide_ros/weights/)."""
    return str(resources.files("stereowide_ros") / "weights" / name)


# A profile is a documented set of parameters and weights; parameters given explicitly (-p, a
# params file, a tool's flag) override it.  accurate is the table's defaults; the others trade
# accuracy for rate (docs/performance.md, "Profiles", measures each on the machine it runs on).
PROFILE_NAMES = ("accurate", "balanced", "fast")
PROFILES: dict[str, dict[str, Any]] = {
    "accurate": {},
    # a slim S4 + learned (32 channels, theta 32; docs/training.md) at half resolution.  Each
    # shipped network has its own trust model (fitted at its profile's resolution), so the
    # calibrated confidence_threshold means the same probability in every profile
    "balanced": {"weights": "s4_c32t32_learned.pt", "downscale": 2},
    # a slim S7 + learned (32 channels, theta 16; docs/training.md) at a third of the resolution
    "fast": {"weights": "s7_c32t16_learned.pt", "downscale": 3},
}


@dataclass(frozen=True)
class ParamSpec:
    """One node parameter as users see it: ``ros2 param describe``, the README table,
    config/params.yaml and the stereowide-bag / stereowide-eval flags are all made from these."""

    name: str
    type: type
    default: Any
    description: str
    runtime: bool  # changeable while the node runs (false: read_only, set at start)
    range: tuple[float, float, float] | None  # (from, to, step); step 0 = any value
    choices: tuple[str, ...] | None
    flag: str | None  # the tools' flag (without "--"); None: node only

    def problem(self, v: Any) -> str | None:
        """What is wrong with ``v`` for this parameter (type, finiteness, choices, range), or
        None; the node, the bag tool and the command-line flags all check values with this."""
        if type(v) is not self.type:
            return f"must be {self.type.__name__}, got {type(v).__name__}"
        if self.type is float and not math.isfinite(v):
            return f"must be finite, got {v}"
        if self.choices and v not in self.choices:
            return f"{v!r} is not one of {', '.join(self.choices)}"
        if self.range:
            lo, hi, step = self.range
            if not lo <= v <= hi or (step and (v - lo) % step):
                return f"= {v} is outside {self.allowed()}"
        return None

    def allowed(self) -> str:
        """The range or choices in words ("" when any value of the type goes)."""
        if self.choices:
            return "one of " + ", ".join(f"`{c}`" for c in self.choices)
        if self.range:
            lo, hi, step = self.range
            if self.type is int and step > 1 and (hi - lo) // step <= 2:
                return " or ".join(str(v) for v in range(int(lo), int(hi) + 1, int(step)))
            fmt = "{:d}" if self.type is int else "{:g}"
            text = f"{fmt.format(int(lo) if self.type is int else lo)}.."
            text += fmt.format(int(hi) if self.type is int else hi)
            return text + (f" in steps of {step:g}" if step not in (0, 1) else "")
        return ""


def param(
    default,
    description: str,
    *,
    runtime: bool = True,
    range: tuple[float, float, float] | None = None,
    choices: tuple[str, ...] | None = None,
    flag: str | None = "",
):
    """A NodeParams field with what ParamSpec needs; ``flag=""`` derives the flag from the name,
    ``flag=None`` keeps the parameter off the tools' command lines."""
    meta = {
        "description": description,
        "runtime": runtime,
        "range": range,
        "choices": choices,
        "flag": flag,
    }
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class NodeParams:
    """Every node parameter, its default and its description: the one declaration."""

    profile: str = param(
        "accurate",
        "a documented set of parameters and weights: `accurate` (the defaults in this table), "
        "`balanced` (a slim S4 + learned at half resolution), `fast` (a slim S7 + learned at "
        "a third); parameters given explicitly override it (docs/performance.md, "
        "Profiles)",
        runtime=False,
        choices=PROFILE_NAMES,
    )
    target_rate_hz: float = param(
        0.0,
        "0: off. Else the node picks the most accurate profile whose frames it computes within "
        "1 / target_rate_hz on this machine, measured on the first frames of the stream, and "
        "steps to a faster one when the rate is no longer held; log and /diagnostics say which "
        "and at what rate. A `profile` given explicitly wins (pipeline/rate.py)",
        runtime=False,
        range=(0.0, 1000.0, 0.0),
        flag=None,
    )
    max_disparity: int = param(
        128,
        "D, the largest disparity searched (px at full resolution); the same weights serve any D",
        range=(1, 1024, 1),
    )
    refine: str = param(
        "sgm",
        "`sgm`: semi-global matching on the network's cost, with its left-right check, the "
        "left-band policy and hole filling (docs/design.md, Regularisation); `none`: the "
        "paper's raw argmax",
        choices=REFINES,
    )
    sgm_p1: float = param(
        _SGM.p1,
        "SGM: penalty of a 1 px disparity step between neighbours (network score units)",
        range=(0.0, 64.0, 0.0),
    )
    sgm_p2: float = param(
        _SGM.p2,
        "SGM: penalty of larger disparity steps (network score units), >= `sgm_p1`",
        range=(0.0, 256.0, 0.0),
    )
    sgm_paths: int = param(
        _SGM.paths,
        "SGM: aggregation directions, 4 (rows and columns) or 8 (also the diagonals)",
        range=(4, 8, 4),
    )
    sgm_p2_gradient: float = param(
        _SGM.p2_gradient,
        "SGM: P2 / (1 + G * intensity step) across image edges; 0 = constant P2",
        range=(0.0, 64.0, 0.0),
    )
    fill_holes: bool = param(
        _SGM.fill_holes,
        "SGM: publish the pixels that failed its left-right check or lie in the pinned left band "
        "filled (occluded: background side; mismatched: median of 16 neighbours) as valid; "
        "false: as invalid. Their confidence is 0 either way",
    )
    subpixel: bool = param(
        True,
        "sub-pixel disparities, quantised to 1/16 px (`delta_d` = 1/16): with `sgm`, the "
        "parabola on SGM's aggregated cost averaged along the surface (a bilateral filter of "
        "7 px, 2 px in disparity), aligned with the images (the shift that best matches each "
        "9x9 window of the left image with the interpolated right one, at most 0.75 px) and "
        "averaged again; with `none`, the parabola on the network's scores; false: integers "
        "(`delta_d` = 1)",
    )
    lr_check: bool = param(
        False,
        "`refine: none` only: invalidate pixels failing the left-right check of the raw volume "
        "(`sgm` always runs its own)",
    )
    # chosen on the train split (benchmarks/sparsification.py, docs/accuracy.md "Published
    # pixels"): the largest threshold whose published pixels are at most as often wrong as the
    # least wrong SGBM setting's, cover at least 5 points more of the ground truth than the
    # densest setting's, and whose holes leave the filled figures no worse than the dense output
    confidence_threshold: float = param(
        0.6,
        "invalidate pixels whose calibrated confidence (the probability that the disparity is "
        "within 3 px; weights with a trust model, such as every profile's, and "
        "`refine: sgm`) is lower; 0 publishes every pixel that passed SGM's checks (docs/ros.md, "
        "Which pixels to trust)",
        range=(0.0, 1.0, 0.0),
    )
    softmax_threshold: float = param(
        0.05,
        "where the confidence is the network's softmax probability of the chosen disparity "
        "(weights without a trust model, such as your own before you fit one, "
        "and `refine: none`): invalidate pixels below this; 0 = off",
        range=(0.0, 1.0, 0.0),
    )
    publish_confidence: bool = param(
        False,
        "also publish the confidence (32FC1) on `stereo/disparity/confidence`",
        flag="confidence",
    )
    publish_depth: bool = param(
        False,
        "also publish depth on `stereo/depth` (32FC1, metres, Z = f T / d, NaN unknown; REP 118); "
        "needs camera_info",
        flag="depth",
    )
    depth_encoding: str = param(
        "32FC1",
        "`stereo/depth` encoding (REP 118): `32FC1` metres, NaN unknown; `16UC1` millimetres, "
        "0 unknown, depths beyond 65.535 m also 0 (saturated pixels are invalid, never wrapped)",
        choices=DEPTH_ENCODINGS,
    )
    publish_points: bool = param(
        False,
        "also publish an organised PointCloud2 on `stereo/points2` (x, y, z in the left optical "
        "frame, + rgb for colour input; NaN where invalid), as stereo_image_proc's "
        "point_cloud_node; needs camera_info",
        flag="points",
    )
    points_every_n: int = param(
        1,
        "`stereo/points2`: publish the cloud of every n-th disparity frame only (the first, then "
        "every n-th; disparity and depth still go out for every frame); 1 = every frame",
        range=(1, 1000, 1),
    )
    points_stride: int = param(
        1,
        "`stereo/points2`: every k-th row and column only, still organised (ceil(H / k) x "
        "ceil(W / k) points, about 1/k^2 of the bytes); 1 = every pixel",
        range=(1, 64, 1),
    )
    max_range: float = param(
        0.0,
        "points2: points deeper than this (Z, metres) are NaN; 0 = no limit",
        range=(0.0, 100000.0, 0.0),
    )
    precision: str = param(
        "auto",
        "arithmetic of the network: `fp32`, `bf16`, `int16` (fp32 features, the learned "
        "correlation's CPU kernel in int16 with exact int32 sums), `int8` (the siamese towers' "
        "inner convolutions in int8 and the int16 correlation; CPU only), or `auto` = bf16 "
        "features where the CPU has AMX or AVX-512 BF16 (half precision on CUDA), int8 towers "
        "on other x86 CPUs, and the int16 correlation on x86 CPUs without AMX (so bf16+int16 on "
        "AMD Zen 4, int8+int16 on AVX2 / AVX-512 without BF16), else fp32; errors change by at "
        "most 0.19 points (bf16, bf16+int16) / 0.04 points (int16); int8 moves the mean > 3 px by "
        "at most 0.06 points (docs/accuracy.md, Precision)",
        choices=PRECISIONS,
    )
    downscale: int = param(
        1,
        "match at 1/downscale resolution for CPU-bound robots; disparity scaled back to full "
        "size, `delta_d` x downscale",
        range=(1, 8, 1),
    )
    approximate_sync: bool = param(
        False,
        "pair left/right images with message_filters' ApproximateTime policy (best match within "
        "`queue_size`, no image reused); default: exact stamps",
    )
    approximate_sync_tolerance_seconds: float = param(
        0.0,
        "approximate sync: the largest stamp difference in a pair; must be > 0 with it",
        range=(0.0, 10.0, 0.0),
        flag="tolerance",
    )
    queue_size: int = param(
        5,
        "unmatched images kept per side while waiting for their partner",
        range=(1, 100, 1),
    )
    input_transport: str = param(
        "raw",
        "`raw`: subscribe to `sensor_msgs/Image` on `stereo/{left,right}/image_rect`; "
        "`compressed`: to `sensor_msgs/CompressedImage` (JPEG / PNG, image_transport's "
        "compressed format) on `stereo/{left,right}/image_rect/compressed`, decoded on intake",
        runtime=False,
        choices=("raw", "compressed"),
        flag=None,
    )
    rectify: bool = param(
        False,
        "rectify both images from their camera_info (K, D, R, P; `plumb_bob`, "
        "`rational_polynomial`, `equidistant`) before matching, as image_proc's rectify node; "
        "outputs then refer to the rectified left camera P; pairs without camera_info are "
        "rejected",
    )
    calibration_check_period: int = param(
        30,
        "every this many published frames, estimate the vertical misalignment of the rectified "
        "pair from sparse matches (`/diagnostics` calibration status: WARN from 0.5 px); 0 = off",
        range=(0, 100000, 1),
    )
    diagnostics_period_seconds: float = param(
        1.0,
        "period of the DiagnosticArray on `/diagnostics`",
        runtime=False,
        range=(0.1, 60.0, 0.0),
        flag=None,
    )
    diagnostics_stall_seconds: float = param(
        5.0,
        "`/diagnostics`: WARN when images arrive but nothing was published for this long, ERROR "
        "when every pair in this time was rejected",
        range=(0.1, 3600.0, 0.0),
        flag=None,
    )
    weights: str = param(
        "", "checkpoint file; empty = the shipped S7 + learned weights", runtime=False
    )
    device: str = param(
        "auto",
        "`cpu`, `cuda`, `cuda:N` or `auto`; CUDA requested but absent falls back to the CPU with "
        "a warning",
        runtime=False,
    )
    use_compile: bool = param(
        True,
        "`torch.compile` the torch correlation kernels (the first frame of a new size is slow)",
        runtime=False,
        flag="compile",
    )
    native_kernel: bool = param(
        True,
        "CPU: the C kernels for this CPU's instruction set (built at install, else with the "
        "system compiler on first use; the torch correlation and numpy SGM with a warning "
        "where none builds); false: torch's correlation, the C SGM still",
        runtime=False,
    )
    memory_budget_mb: float = param(
        512.0,
        "row-chunk memory budget of the correlation (MB)",
        range=(16.0, 65536.0, 0.0),
    )
    range_guard: float = param(
        0.25,
        "share of `max_disparity` also searched beyond it: a surface nearer than D reaches "
        "(true disparity up to D x (1 + range_guard)) matches there and is published invalid "
        "instead of at a wrong, farther disparity; 0 = off (docs/ros.md, Which pixels to trust)",
        range=(0.0, 1.0, 0.0),
    )
    border_context: int = param(
        16,
        "px of each image mirrored around it for the siamese towers, so that the border rows and "
        "columns see image-like context rather than zero padding (chosen on the train split: "
        "docs/accuracy.md, Image borders); 0: zero padding",
        range=(0, 256, 1),
    )

    def sgm_config(self) -> SgmConfig:
        """The regularisation's settings (ValueError for inconsistent ones, e.g. P2 < P1)."""
        return SgmConfig(
            p1=self.sgm_p1,
            p2=self.sgm_p2,
            paths=self.sgm_paths,
            p2_gradient=self.sgm_p2_gradient,
            fill_holes=self.fill_holes,
        )

    def inference_config(self):
        from ..model.network import InferenceConfig  # torch: imported when the matcher is built

        return InferenceConfig(
            memory_budget_mb=self.memory_budget_mb,
            use_compile=self.use_compile,
            native_kernel=self.native_kernel,
            precision=self.precision,
            border_context=self.border_context,
        )

    def threshold(self, has_trust: bool) -> float:
        """The confidence threshold of a matcher whose weights have a trust model (``has_trust``)
        or not: the calibrated one where its confidence is calibrated (model/trust.py)."""
        from ..model.trust import calibrated

        if calibrated(has_trust, self.refine):
            return self.confidence_threshold
        return self.softmax_threshold

    def readout_for(self, matcher):
        """The readout of these parameters for ``matcher`` (its weights with a trust model or
        not)."""
        return self.readout_config(matcher.trust is not None)

    def readout_config(self, has_trust: bool):
        """The readout of these parameters for a matcher with (``has_trust``) or without a trust
        model (``matcher.trust``)."""
        from ..model.readout import ReadoutConfig  # torch: imported when a frame is computed

        return ReadoutConfig(
            self.subpixel,
            self.lr_check,
            1.0,
            self.threshold(has_trust),
            self.refine,
            self.sgm_config(),
            self.range_guard,
        )

    def sync_config(self) -> SyncConfig:
        return SyncConfig(
            self.approximate_sync,
            int(round(self.approximate_sync_tolerance_seconds * 1e9)),
            self.queue_size,
        )


def _spec(f) -> ParamSpec:
    m = f.metadata
    flag = m["flag"]
    return ParamSpec(
        name=f.name,
        type=type(f.default) if f.default is not MISSING else str,
        default=f.default,
        description=m["description"],
        runtime=m["runtime"],
        range=m["range"],
        choices=m["choices"],
        flag=f.name.replace("_", "-") if flag == "" else flag,
    )


PARAMETERS: tuple[ParamSpec, ...] = tuple(_spec(f) for f in fields(NodeParams))
BY_NAME: dict[str, ParamSpec] = {s.name: s for s in PARAMETERS}


def check_params(p: NodeParams) -> str | None:
    """What is wrong with ``p`` in words, or None: the types, ranges and choices of the table and
    the rules between parameters.  The node refuses such values at start and at runtime, the bag
    tool before it reads a bag."""
    for s in PARAMETERS:
        problem = s.problem(getattr(p, s.name))
        if problem:
            return f"{s.name} {problem}"
    if p.device not in ("cpu", "cuda", "auto") and not (
        p.device.startswith("cuda:") and p.device[5:].isdigit()
    ):
        return f"device {p.device!r} is not one of cpu, cuda, cuda:N, auto"
    if p.approximate_sync and p.approximate_sync_tolerance_seconds <= 0:
        return "approximate_sync needs approximate_sync_tolerance_seconds > 0"
    try:
        p.sgm_config()
    except ValueError as exc:
        return str(exc)
    return None


def profile_defaults(name: str) -> NodeParams:
    """The table's defaults with profile ``name`` applied (ValueError for an unknown name)."""
    if name not in PROFILES:
        raise ValueError(f"profile {name!r} is not one of {', '.join(PROFILE_NAMES)}")
    values = dict(PROFILES[name])
    if "weights" in values:
        values["weights"] = shipped_weights(values["weights"])
    return replace(NodeParams(), profile=name, **values)


def with_values(p: NodeParams, values: dict[str, Any]) -> NodeParams:
    """``p`` with ``values`` applied, ints accepted for float parameters (ROS and YAML write 1 for
    1.0); a wrong type raises TypeError naming the parameter."""
    changes = {}
    for name, v in values.items():
        s = BY_NAME[name]
        if s.type is float and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if type(v) is not s.type:
            raise TypeError(f"{name} must be {s.type.__name__}, got {type(v).__name__}")
        changes[name] = v
    return replace(p, **changes)

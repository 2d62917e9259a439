"""``stereowide-eval``: network checkpoints and OpenCV SGBM on a split, in the paper's table
layout.

For every frame and method: run it (wall time), score it with ``metrics.evaluate_frame`` on the raw
prediction and after KITTI-style background interpolation, optionally write a picture
(left | disparity | error).  Writes ``<out>/results.md`` (also printed) and ``<out>/results.json``.

    stereowide-eval --split ../shared/data/splits/val.txt --sgbm both --out runs/eval
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import re
import sys
import time
from dataclasses import MISSING, asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from tqdm import tqdm

from ..data.datasets import StereoSample, load_split
from ..model.checkpoint import default_weights_path
from ..model.matcher import StereoMatcher
from ..model.network import InferenceConfig, arithmetic
from ..model.readout import ReadoutConfig
from ..model.sgm import REFINES, SgmConfig
from ..model.trust import calibrated
from ..model.sgbm import recommended_3way, run_sgbm, stereo_image_proc_defaults, tuned
from ..pipeline.flags import flag
from ..pipeline.params import PROFILE_NAMES, NodeParams
from .colorize import colorize_disparity, error_image, save_png, side_by_side
from .metrics import BAND_ROWS, evaluate_frame, interpolate_background, published_metrics

log = logging.getLogger(__name__)
NODE_READOUT = (
    ReadoutConfig()
)  # the node's raw-readout defaults (this module must not import rclpy)
NODE_DEFAULTS = (
    NodeParams()
)  # the node's parameter defaults (params.py imports neither rclpy nor torch)


class EvalError(ValueError):
    """A usage problem the command reports in one line (unknown dataset, nothing to evaluate)."""


def device_name(text: str) -> str:
    """--device's check at parse time (a bad name is a usage error, exit 2, not a traceback)."""
    if text in ("cpu", "auto", "cuda") or re.fullmatch(r"cuda:\d+", text):
        return text
    raise argparse.ArgumentTypeError(f"expected cpu, cuda, cuda:N or auto, got {text!r}")


@dataclass(frozen=True)
class EvalConfig:
    """What one evaluation runs: each field but those of node-parameter flags (sgm, precision,
    border_context: cli/args.py's parameter table) is a ``stereowide-eval`` flag, declared with
    pipeline/flags.py's ``flag``; cli/eval.py builds it."""

    split: str = flag(
        MISSING, "split file listing <folder>/<frame or scene> entries", required=True
    )
    data_root: str | None = flag(
        None,
        "data folder the split entries are relative to (default: the split folder's parent)",
    )
    checkpoints: tuple[str, ...] = flag(  # PATH[:LABEL] each
        (),
        "network checkpoint to evaluate (repeatable); LABEL defaults to its architecture, "
        "e.g. S7-learned",
        flag="--checkpoint",
        parse=tuple,
        cli_default=[],
        action="append",
        metavar="PATH[:LABEL]",
    )
    default_weights: bool = flag(  # without checkpoints, evaluate the shipped weights
        True,
        "without --checkpoint, do not evaluate the shipped default weights",
        flag="--no-default",
        action="store_false",
    )
    sgbm: str = flag(
        "both",
        "OpenCV SGBM baselines: stereo_image_proc's defaults, `tuned` (the strongest on train), "
        "`3way` (OpenCV's recommendations, 5x5 blocks, in MODE_SGBM_3WAY, the densest of the "
        "three), `both` (defaults and tuned), `all` or none (default: both)",
        choices=("none", "defaults", "tuned", "3way", "both", "all"),
    )
    max_disparity: int | None = flag(  # None: each dataset's published range
        None,
        "search range D for every frame (default: the dataset's published range, see "
        "SEARCH_RANGES)",
        type=int,
    )
    device: str = flag(
        "cpu",
        "torch device for the networks: cpu, cuda, cuda:N or auto (default: cpu)",
        type=device_name,
    )
    out: str = flag(
        "runs/eval",
        "output folder for results.md, results.json and pictures (default: runs/eval)",
    )
    # the node's defaults, as the flags'
    subpixel: bool = flag(
        NODE_DEFAULTS.subpixel,
        "networks: sub-pixel disparities (SGM: the parabola on its aggregated cost, "
        "smoothed along the surface; raw: the parabola on the scores); default "
        f"{NODE_DEFAULTS.subpixel}, as the node",
        action=argparse.BooleanOptionalAction,
    )
    lr_check: bool = flag(
        NODE_READOUT.lr_check,
        "networks, raw readout (refine none): left-right consistency check, invalidating "
        "failures "
        f"(default {NODE_READOUT.lr_check}, as the node; SGM always runs its own)",
        action=argparse.BooleanOptionalAction,
    )
    # the profile the tool took the network fields' values from where their flags were not given
    # (cli/eval.py applies it); run reads the fields themselves
    profile: str = flag(
        "accurate",
        "networks: the node's profile (its weights, downscale, sub-pixel, confidence "
        "threshold, precision); the flags given explicitly override it (default accurate)",
        choices=PROFILE_NAMES,
    )
    confidence_threshold: float = flag(
        NODE_DEFAULTS.confidence_threshold,
        "networks with a trust model, + SGM: invalidate pixels whose calibrated confidence is "
        f"lower (default {NODE_DEFAULTS.confidence_threshold:g}, as the node; 0 publishes every "
        "valid pixel)",
        type=float,
    )
    softmax_threshold: float = flag(
        NODE_DEFAULTS.softmax_threshold,
        "networks without a trust model, and the raw readout: invalidate pixels whose softmax "
        f"confidence is lower (default {NODE_DEFAULTS.softmax_threshold:g}, as the node)",
        type=float,
    )
    refine: str = flag(
        "both",
        "networks: raw argmax (none), semi-global matching on the network's cost (sgm), or "
        "both "
        "as two methods per checkpoint (default both)",
        choices=(*REFINES, "both"),
    )
    sgm: SgmConfig = field(default_factory=NODE_DEFAULTS.sgm_config)
    precision: str = NODE_DEFAULTS.precision
    downscale: int = flag(
        1,
        "networks: match at 1/N resolution and scale back, as the node's downscale (default 1)",
        type=int,
        choices=range(1, 9),
        metavar="{1..8}",
    )
    border_context: int = NODE_DEFAULTS.border_context
    range_guard: float = NODE_DEFAULTS.range_guard
    images: bool = flag(
        True, "do not write per-frame pictures", flag="--no-images", action="store_false"
    )
    use_compile: bool = flag(
        True,
        "networks: eager learned correlation instead of torch.compile (no compile wait; for "
        "small runs)",
        flag="--no-compile",
        action="store_false",
    )


# the EvalConfig fields that node-parameter flags set (cli/args.py: add_param_arguments)
PARAMETER_FIELDS = ("sgm", "precision", "border_context", "range_guard")


# Disparity search range D (disparities 0..D) per dataset, fixed from the datasets' published
# ranges before any result was seen, never tuned on results:
#   KITTI 2012/2015: 228, the range MC-CNN and the paper search on KITTI;
#   Middlebury v2 (2001/2003): the benchmark's ranges tsukuba 0..15, venus 0..19, teddy and cones
#   0..59, rounded up to a multiple of 16; other Middlebury scenes (2005/2006 half size, GT <= 109
#   px; Art at third size <= 76 px): 128; ETH3D two-view: 64; FlyingThings3D: 192, the range
#   the Scene Flow benchmarks search.
# Lookup: "<folder>/<scene>" first, then "<folder>".
SEARCH_RANGES: dict[str, int] = {
    "kitti2012": 228,
    "kitti2015": 228,
    "middlebury/tsukuba": 16,
    "middlebury/venus": 32,
    "middlebury/teddy": 64,
    "middlebury/cones": 64,
    "middlebury": 128,
    "eth3d": 64,
    "flyingthings3d": 192,
}

METRIC_COLUMNS: tuple[tuple[str, str], ...] = (
    # below one pixel first: what a point cloud shows (> 3 px hides it)
    ("EPE all", "EPE All (px)"),
    (">1px all", ">1px All"),
    (">2px noc", ">2px Non-Occ"),
    (">2px all", ">2px All"),
    (">3px noc", ">3px Non-Occ"),
    (">3px all", ">3px All"),
    (">5px noc", ">5px Non-Occ"),
    (">5px all", ">5px All"),
    ("D1 all", "D1 All"),
    ("density", "density %"),
    ("runtime_s", "runtime (s)"),
)
VARIANTS = ("raw", "interp", "published")  # raw / after interpolate_background / valid pixels only
# each SGBM baseline's label in the tables and its setting
SGBM_PRESETS = {
    "defaults": ("SGBM (stereo_image_proc defaults)", stereo_image_proc_defaults),
    "tuned": ("SGBM (tuned)", tuned),
    "3way": ("SGBM (recommended, 3-way)", recommended_3way),
}
# what each --sgbm choice runs, in the tables' column order
SGBM_CHOICES = {
    "none": (),
    "defaults": ("defaults",),
    "tuned": ("tuned",),
    "3way": ("3way",),
    "both": ("defaults", "tuned"),
    "all": ("defaults", "tuned", "3way"),
}


def search_range(frame: str) -> int:
    """Search range D of a split entry such as ``middlebury/venus`` (see SEARCH_RANGES)."""
    folder = frame.partition("/")[0]
    for key in (frame, folder):
        if key in SEARCH_RANGES:
            return SEARCH_RANGES[key]
    raise EvalError(
        f"no search range known for {frame!r} (known: {sorted(SEARCH_RANGES)}); "
        "pass --max-disparity"
    )


def slug(text: str) -> str:
    """A file-name-safe version of a method label or frame name."""
    s = re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_")
    return s or "method"


@dataclass
class Method:
    label: str
    slug: str
    kind: str  # "network" or "sgbm"
    run: Callable[[StereoSample, int], np.ndarray]  # (sample, D) -> HxW float32, NaN = none
    info: dict[str, Any] = field(default_factory=dict)


def network_method(
    matcher: StereoMatcher,
    label: str,
    readout_config: ReadoutConfig,
    info: dict[str, Any],
    downscale: int = 1,
) -> Method:
    def run(sample: StereoSample, max_disparity: int) -> np.ndarray:
        r = matcher.compute_downscaled(
            sample.left, sample.right, max_disparity, downscale, readout_config
        )
        # the matcher marks invalid pixels with -1; the metrics want NaN = no prediction
        return np.where(r.valid, r.disparity, np.nan).astype(np.float32)

    return Method(label, slug(label), "network", run, info)


def sgbm_method(which: str) -> Method:
    label, setting = SGBM_PRESETS[which]
    cfg = setting()

    def run(sample: StereoSample, max_disparity: int) -> np.ndarray:
        return run_sgbm(sample.left, sample.right, cfg, max_disparity)

    info = {
        "preset": which,
        "config": asdict(cfg),
        "note": "num_disparities is replaced per frame by the smallest multiple of 16 covering D",
    }
    return Method(label, f"sgbm_{which}", "sgbm", run, info)


def parse_checkpoint_spec(spec: str) -> tuple[Path, str | None]:
    """``path`` or ``path:label``; a path that exists as given is never split."""
    if os.path.exists(spec) or ":" not in spec:
        return Path(spec), None
    path, _, label = spec.rpartition(":")
    return Path(path), (label or None)


def _unique(label: str, taken: set[str], path: Path) -> str:
    if label not in taken:
        return label
    alt = f"{label} ({path.stem})"
    n = 2
    while alt in taken:
        alt = f"{label} ({path.stem} #{n})"
        n += 1
    return alt


def load_methods(cfg: EvalConfig) -> list[Method]:
    specs = [parse_checkpoint_spec(s) for s in cfg.checkpoints]
    if not specs and cfg.default_weights:
        p = default_weights_path()
        if p.is_file():
            specs.append((p, None))
        else:
            log.warning("shipped default weights %s not found; evaluating without them", p)
    inference = InferenceConfig(
        use_compile=cfg.use_compile, precision=cfg.precision, border_context=cfg.border_context
    )
    refines = REFINES if cfg.refine == "both" else (cfg.refine,)
    methods: list[Method] = []
    taken: set[str] = set()
    for path, label in specs:
        matcher = StereoMatcher.from_checkpoint(path, cfg.device, inference)
        for refine in refines:
            readout_config = ReadoutConfig(
                subpixel=cfg.subpixel,
                lr_check=cfg.lr_check,
                confidence_threshold=(
                    cfg.confidence_threshold
                    if calibrated(matcher.trust is not None, refine)
                    else cfg.softmax_threshold
                ),
                refine=refine,
                sgm=cfg.sgm,
                range_guard=cfg.range_guard,
            )
            base = label or matcher.model.config.name
            name = _unique(base + (" + SGM" if refine == "sgm" else ""), taken, path)
            taken.add(name)
            info = {
                "checkpoint": str(path),
                "architecture": matcher.model.config.name,
                "train_max_disp": matcher.meta.get("train_max_disp"),
                "readout": _jsonable(asdict(readout_config)),
                "device": str(matcher.device),
                # what --precision resolved to for this network (auto: bf16[+int16], int16, fp32)
                "arithmetic": arithmetic(
                    inference.precision,
                    matcher.device,
                    inference.native_kernel,
                    matcher.model.corr is not None,
                ),
            }
            info["downscale"] = cfg.downscale
            methods.append(network_method(matcher, name, readout_config, info, cfg.downscale))
    methods.extend(sgbm_method(which) for which in SGBM_CHOICES[cfg.sgbm])
    return methods


def evaluate_prediction(
    pred: np.ndarray, sample: StereoSample, max_disparity: int
) -> dict[str, dict[str, float]]:
    """Metrics without and with KITTI-style background interpolation, and over the published
    pixels alone (what a robot consuming the output trusts; no filling)."""
    return {
        "raw": evaluate_frame(pred, sample.disparity, sample.nonocc),
        "interp": evaluate_frame(interpolate_background(pred), sample.disparity, sample.nonocc),
        "published": published_metrics(pred, sample.disparity, max_disparity),
    }


def frame_picture(sample: StereoSample, pred: np.ndarray, max_disparity: int) -> np.ndarray:
    # colour scale from the GT's largest value (as KITTI's devkit does), so every method's picture
    # of a frame uses the same scale; the search range only when there is no GT
    vmax = sample.max_gt if sample.max_gt > 0 else float(max_disparity)
    return side_by_side(
        sample.left, colorize_disparity(pred, vmax), error_image(pred, sample.disparity)
    )


def _nanmean(values: Sequence[float]) -> float:
    v = np.asarray([x for x in values if x is not None], dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")


def aggregate(per_frame: list[dict]) -> dict:
    """Per-frame records -> per-method means, in the methods' first-appearance order.

    A record: ``{"frame", "method", "runtime_s", "raw": {metric: value}, "interp": {...}}``.
    A metric's mean is over the frames where it is defined (not NaN): so Non-Occ means cover only
    the frames with a non-occluded mask (their count: ``nonocc_frames``)."""
    by_method: dict[str, list[dict]] = {}
    for rec in per_frame:
        by_method.setdefault(rec["method"], []).append(rec)
    out: dict[str, dict] = {}
    for method, recs in by_method.items():
        agg: dict[str, Any] = {
            "frames": len(recs),
            "nonocc_frames": sum(
                1 for r in recs if math.isfinite(r["raw"].get(">3px noc", float("nan")))
            ),
            "runtime_s": _nanmean([r["runtime_s"] for r in recs]),
        }
        for variant in VARIANTS:
            keys = list(dict.fromkeys(k for r in recs for k in r.get(variant, {})))
            agg[variant] = {
                k: _nanmean([r.get(variant, {}).get(k, float("nan")) for r in recs]) for k in keys
            }
        out[method] = agg
    return out


def _fmt(value: Any, key: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    if key == "runtime_s":
        # sub-millisecond SGBM runs on tiny images would all print as 0.000
        return f"{value:.3f}" if value >= 1e-3 else f"{value:.1e}"
    return f"{value:.2f}"


def format_table(rows: dict[str, dict]) -> str:
    """Markdown table, one row per method; ``rows[method]`` maps metric keys (``">3px noc"``,
    ``"D1 all"``, ``"density"``, ``"runtime_s"``, ...) to numbers.  Missing or NaN -> n/a."""
    header = "| method | " + " | ".join(title for _, title in METRIC_COLUMNS) + " |"
    rule = "|---|" + "---:|" * len(METRIC_COLUMNS)
    lines = [header, rule]
    for method, row in rows.items():
        cells = [_fmt(row.get(key), key) for key, _ in METRIC_COLUMNS]
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def table_rows(agg: dict, variant: str) -> dict[str, dict]:
    return {m: {**a[variant], "runtime_s": a["runtime_s"]} for m, a in agg.items()}


PUBLISHED_COLUMNS: tuple[tuple[str, str], ...] = (
    ("coverage", "coverage %"),
    (">3px published", ">3px %"),
    (">1px published", ">1px %"),
    ("EPE published", "EPE px"),
    ("coverage bottom", "bottom: coverage %"),
    (">3px published bottom", "bottom: >3px %"),
    (">3px published top", "top: >3px %"),
    (">3px published left", "left D: >3px %"),
)


def format_published(agg: dict) -> str:
    """Markdown table of the published-pixel metrics, one row per method."""
    lines = [
        "| method | " + " | ".join(t for _, t in PUBLISHED_COLUMNS) + " |",
        "|---|" + "---:|" * len(PUBLISHED_COLUMNS),
    ]
    for method, a in agg.items():
        row = a.get("published", {})
        cells = [_fmt(row.get(k), k) for k, _ in PUBLISHED_COLUMNS]
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _frames_by_methods(per_frame: list[dict], cell) -> str:
    """Frames x methods, each cell ``cell(record)`` (``n/a`` where a method lacks the frame)."""
    methods = list(dict.fromkeys(r["method"] for r in per_frame))
    frames = list(dict.fromkeys(r["frame"] for r in per_frame))
    by = {(r["frame"], r["method"]): r for r in per_frame}
    d_of = {r["frame"]: r.get("max_disparity") for r in per_frame}
    lines = ["| frame | D | " + " | ".join(methods) + " |", "|---|---:|" + "---:|" * len(methods)]
    for f in frames:
        cells = ["n/a" if by.get((f, m)) is None else cell(by[(f, m)]) for m in methods]
        lines.append(
            f"| {f} | {d_of[f] if d_of[f] is not None else 'n/a'} | " + " | ".join(cells) + " |"
        )
    return "\n".join(lines)


def format_per_frame(per_frame: list[dict], metric: str = ">3px all") -> str:
    """Frames x methods, each cell ``raw / interpolated`` of one metric."""
    return _frames_by_methods(
        per_frame,
        lambda r: (
            f"{_fmt(r['raw'].get(metric), metric)} / {_fmt(r['interp'].get(metric), metric)}"
        ),
    )


# the per-frame published-pixel cell: coverage / > 3 px among published / the same in the
# bottom band
PER_FRAME_PUBLISHED = ("coverage", ">3px published", ">3px published bottom")


def format_published_per_frame(per_frame: list[dict]) -> str:
    """Frames x methods, each cell ``coverage / > 3 px among published / bottom rows' > 3 px``
    (what a robot got from that frame; no filling)."""
    return _frames_by_methods(
        per_frame,
        lambda r: " / ".join(_fmt(r.get("published", {}).get(k), k) for k in PER_FRAME_PUBLISHED),
    )


def format_report(agg: dict, per_frame: list[dict], header: list[str]) -> str:
    any_m = next(iter(agg.values()), {"frames": 0, "nonocc_frames": 0})
    no_mask = sorted(
        {
            r["frame"]
            for r in per_frame
            if not math.isfinite(r["raw"].get(">3px noc", float("nan")))
        }
    )
    note = (
        f"Non-Occ columns are averaged only over the {any_m['nonocc_frames']} of "
        f"{any_m['frames']} frames "
        "that have a non-occluded mask"
        + (f" (none for: {', '.join(no_mask)})" if no_mask else "")
        + "; "
        "All, D1 and density over all frames.  Error rates in % of GT pixels; a missing "
        "prediction "
        "counts as an error.  Runtime: mean wall seconds per frame (one untimed warm-up run per "
        "network excluded)."
    )
    parts = [
        "# stereowide-eval results",
        "",
        *header,
        "",
        "## Raw (no post-processing)",
        "",
        format_table(table_rows(agg, "raw")),
        "",
        "## With background interpolation",
        "",
        "Missing predictions filled as in the KITTI devkit (each gap takes the smaller of its "
        "bounding disparities along the row).",
        "",
        format_table(table_rows(agg, "interp")),
        "",
        f"Note: {note}",
        "",
        "## Published pixels (no filling)",
        "",
        "What a consumer of the output gets: coverage = % of the GT pixels that have a "
        "prediction; the error rates are among those pixels only (holes count neither way).  "
        f"Bands: the top and bottom {BAND_ROWS} rows, the left D columns.",
        "",
        format_published(agg),
        "",
        "## Per frame: >3px All (raw / with background interpolation)",
        "",
        format_per_frame(per_frame),
        "",
        "## Per frame: published pixels (coverage % / >3px among published % / the same in the "
        f"bottom {BAND_ROWS} rows)",
        "",
        format_published_per_frame(per_frame),
        "",
    ]
    return "\n".join(parts)


def sgm_summary(sgm: SgmConfig) -> str:
    return (
        f"P1 {sgm.p1:g}, P2 {sgm.p2:g}, {sgm.paths} paths, P2 gradient {sgm.p2_gradient:g}, "
        f"fill_holes={sgm.fill_holes}"
    )


def _jsonable(x: Any) -> Any:
    """NaN/inf -> null (JSON has no NaN); numpy scalars -> Python numbers."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def run(cfg: EvalConfig) -> tuple[dict, list[dict], str]:
    if cfg.max_disparity is not None and cfg.max_disparity < 1:
        raise EvalError(f"--max-disparity must be >= 1, got {cfg.max_disparity}")
    samples = load_split(cfg.split, cfg.data_root)
    methods = load_methods(cfg)
    if not methods:
        raise EvalError(
            "nothing to evaluate: no checkpoint (and no default weights) and --sgbm none"
        )
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    ranges = {s.name: cfg.max_disparity or search_range(s.name) for s in samples}
    for s in samples:
        if s.max_gt > ranges[s.name]:
            log.warning(
                "%s: GT reaches %.1f px, beyond the search range %d",
                s.name,
                s.max_gt,
                ranges[s.name],
            )
    # one untimed run per network first: torch.compile and allocator warm-up would otherwise be
    # charged to the first frame's runtime
    for m in methods:
        if m.kind == "network":
            m.run(samples[0], ranges[samples[0].name])
    per_frame: list[dict] = []
    for s in tqdm(samples, desc="frames", unit="frame", file=sys.stderr):
        d = ranges[s.name]
        for m in methods:
            t0 = time.perf_counter()
            pred = m.run(s, d)
            dt = time.perf_counter() - t0
            per_frame.append(
                {
                    "frame": s.name,
                    "method": m.label,
                    "max_disparity": d,
                    "runtime_s": dt,
                    "has_nonocc": s.nonocc is not None,
                    **evaluate_prediction(pred, s, d),
                }
            )
            if cfg.images:
                save_png(out / m.slug / f"{slug(s.name)}.png", frame_picture(s, pred, d))
    agg = aggregate(per_frame)
    header = [
        f"Split: `{cfg.split}` ({len(samples)} frames); device: `{cfg.device}`; precision: "
        f"{cfg.precision}; "
        f"downscale: {cfg.downscale}; "
        f"network readout: subpixel={cfg.subpixel}, lr_check={cfg.lr_check}, "
        f"confidence_threshold={cfg.confidence_threshold:g} (calibrated) / "
        f"{cfg.softmax_threshold:g} (softmax), "
        f"refine={cfg.refine}"
        + (f" (SGM: {sgm_summary(cfg.sgm)})" if cfg.refine != "none" else "")
        + ".",
        "Search range D per frame: " + ", ".join(f"{k} {v}" for k, v in ranges.items()) + ".",
        "Methods: "
        + "; ".join(
            f"{m.label} ({m.info.get('checkpoint', m.kind)}"
            + (f", {m.info['arithmetic']}" if "arithmetic" in m.info else "")
            + ")"
            for m in methods
        )
        + ".",
    ]
    report = format_report(agg, per_frame, header)
    (out / "results.md").write_text(report)
    payload = {
        "split": str(cfg.split),
        "data_root": cfg.data_root,
        "device": cfg.device,
        "max_disparity": ranges,
        "methods": {m.label: {"slug": m.slug, "kind": m.kind, **m.info} for m in methods},
        "aggregate": agg,
        "per_frame": per_frame,
    }
    (out / "results.json").write_text(
        json.dumps(_jsonable(payload), indent=2, allow_nan=False) + "\n"
    )
    return agg, per_frame, report

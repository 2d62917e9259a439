"""``make demo``: the installed node on a synthetic stereo sequence with exact ground truth.

    python -m stereowide_ros.cli.demo [--frames 10] [--weights PATH] [--out out/demo]

Starts the node executable as a real process (real DDS topics, loopback only), publishes the frames
and their camera_info one pair at a time, waits for each DisparityImage, then writes colorized PNGs
(disparity, and left | prediction | GT | error panels) and prints the measured error on
non-occluded pixels and the end-to-end frame rate.  Every number printed comes from this run.
"""

from __future__ import annotations

import argparse
import re
import statistics
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..camera.image_msgs import decode_disparity, header_at, stereo_camera_infos
from ..data.datasets import StereoSample
from ..data.synthetic import SyntheticConfig, make_pair
from ..evaluation.colorize import colorize_disparity, error_image, save_png, side_by_side
from ..evaluation.metrics import bad_pixel_rate, coverage, density, epe, published_error
from ..model.checkpoint import default_weights_path
from ..model.sgm import REFINES
from ..pipeline.flags import flag
from ..ros.node_process import NodeProcess, StereoClient
from ..ros.ros_env import RosEnvError, apply_dds_profile, node_executable, use_local_discovery
from .args import add_config_flags, config_values
from .errors import OneLineParser, fail


class DemoError(RuntimeError):
    """A problem reported in one line with exit code 2 (missing weights, node did not start...)."""


@dataclass(frozen=True)
class DemoConfig:
    """One demo run; each field is a flag of the demo (pipeline/flags.py's ``flag``)."""

    frames: int = flag(10, "number of synthetic frames (default %(default)s)", type=int)
    height: int = flag(240, "image height, px (default %(default)s)", type=int)
    width: int = flag(320, "image width, px (default %(default)s)", type=int)
    max_disparity: int = flag(
        64,
        "the node's max_disparity D (default %(default)s; GT goes up to 3/4 of it)",
        type=int,
    )
    weights: Path | None = flag(  # None: the shipped weights
        None, "checkpoint file (default: the shipped weights)", type=Path
    )
    out: Path = flag(
        Path("out/demo"), "folder for the PNGs and node.log (default %(default)s)", type=Path
    )
    timeout_s: float = flag(  # node start-up, and the wait for each frame's disparity
        180.0,
        "seconds to wait for the node to start and for each frame (default %(default)g)",
        flag="--timeout",
        type=float,
        metavar="TIMEOUT",
    )
    compile: bool = flag(  # torch.compile in the node: faster frames after a slow first one
        False, "let the node torch.compile its kernel (slow first frame)", action="store_true"
    )
    seed: int = flag(0, "seed of the synthetic scenes (default %(default)s)", type=int)
    # the node's readout: "sgm" (its default) or "none" (the paper's raw argmax)
    refine: str = flag(
        "sgm",
        "the node's readout: sgm (regularised, the node's default) or none (raw argmax; "
        "default %(default)s)",
        choices=REFINES,
    )

    def __post_init__(self) -> None:
        small = min(self.frames, self.max_disparity) < 1 or min(self.height, self.width) < 8
        if small or self.timeout_s <= 0:
            raise DemoError(
                "need --frames >= 1, --height/--width >= 8, --max-disparity >= 1, --timeout > 0"
            )


@dataclass
class FrameResult:
    index: int
    latency_s: float
    bad1_noc: float
    bad3_noc: float
    epe_noc: float
    density: float
    published3_noc: float  # > 3 px among the published non-occluded GT pixels (holes not counted)
    coverage_noc: float  # % of the non-occluded GT pixels published


@dataclass
class RunResult:
    frames: list[FrameResult] = field(default_factory=list)
    missing: list[int] = field(default_factory=list)
    wall_s: float = float("nan")  # first publish -> last disparity received
    model: str = "?"


def resolve_weights(path: Path | None) -> Path:
    p = path if path is not None else default_weights_path()
    if not p.is_file():
        if path is None:
            raise DemoError(
                f"the shipped weights {p} do not exist yet: train them with stereowide-train "
                "(see the README) or pass --weights PATH"
            )
        raise DemoError(f"weights file not found: {p}")
    return p.resolve()


# ------------------------------------------------------------------------------------ DDS client
class Client(StereoClient):
    """Camera driver and consumer in one rclpy node (node_process.StereoClient) that keeps the
    arrival time of every DisparityImage."""

    def __init__(self) -> None:
        from rclpy.qos import QoSProfile
        from stereo_msgs.msg import DisparityImage

        # no rclpy SIGINT handler: Ctrl-C stays a KeyboardInterrupt, so run_demo's cleanup (stop
        # the node) runs with a valid context
        super().__init__("stereowide_demo", signal_handlers=False)
        self._cv = threading.Condition()
        self.received: dict[int, tuple[object, float]] = {}  # stamp ns -> (msg, monotonic arrival)
        self.node.create_subscription(
            DisparityImage, "stereo/disparity", self._on_disparity, QoSProfile(depth=10)
        )
        self.start_spinning()

    def _on_disparity(self, msg) -> None:
        t = time.monotonic()
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        with self._cv:
            self.received.setdefault(stamp, (msg, t))
            self._cv.notify_all()

    def publish(self, sample: StereoSample, stamp_ns: int, fx: float, baseline_m: float) -> None:
        from ..camera.image_msgs import numpy_to_image

        h, w = sample.left.shape[:2]
        li, ri = stereo_camera_infos(stamp_ns, w, h, fx, baseline_m)
        self.pub["left/camera_info"].publish(li)
        self.pub["right/camera_info"].publish(ri)
        for side, img, info in (("left", sample.left, li), ("right", sample.right, ri)):
            hdr = header_at(stamp_ns, info.header.frame_id)
            self.pub[f"{side}/image_rect"].publish(numpy_to_image(img, "mono8", hdr))

    def wait_for(self, stamp_ns: int, timeout_s: float):
        with self._cv:
            self._cv.wait_for(lambda: stamp_ns in self.received, timeout_s)
            return self.received.get(stamp_ns)


# ------------------------------------------------------------------------------------ the run
def make_frames(cfg: DemoConfig) -> list[StereoSample]:
    # GT up to 3/4 of D: every true disparity is inside the searched range
    syn = SyntheticConfig(
        height=cfg.height,
        width=cfg.width,
        min_disp=2.0,
        max_disp=0.75 * cfg.max_disparity,
        n_objects=4,
    )
    return [
        make_pair(syn, seed=cfg.seed * 100003 + i, name=f"demo/{i}") for i in range(cfg.frames)
    ]


def score(index: int, sample: StereoSample, pred: np.ndarray, latency_s: float) -> FrameResult:
    noc = sample.nonocc
    return FrameResult(
        index,
        latency_s,
        bad_pixel_rate(pred, sample.disparity, 1.0, noc),
        bad_pixel_rate(pred, sample.disparity, 3.0, noc),
        epe(pred, sample.disparity, noc),
        density(pred),
        published_error(pred, sample.disparity, 3.0, noc),
        coverage(pred, sample.disparity, noc),
    )


def save_pictures(
    out: Path, index: int, sample: StereoSample, pred: np.ndarray, max_disp: float
) -> None:
    gt_noc = np.where(sample.nonocc, sample.disparity, np.nan)  # occluded GT drawn black
    pred_rgb = colorize_disparity(pred, max_disp)
    save_png(out / f"frame_{index:03d}_disparity.png", pred_rgb)
    save_png(
        out / f"frame_{index:03d}_panel.png",
        side_by_side(
            sample.left,
            pred_rgb,
            colorize_disparity(sample.disparity, max_disp),
            error_image(pred, gt_noc),
        ),
    )


def run_frames(
    client: Client, frames: list[StereoSample], cfg: DemoConfig, start_ns: int
) -> RunResult:
    """Lock-step: publish a pair, wait for its DisparityImage, next.  The node keeps only the
    newest pair, so pacing by its answers is what makes every frame count.  A pair is re-sent once
    if no answer comes well after the slowest one so far (a best-effort sample lost in
    transport)."""
    res = RunResult()
    fx, baseline = 0.8 * cfg.width, 0.12
    t_first = None
    t_last = None
    for i, sample in enumerate(frames):
        stamp = start_ns + i * 100_000_000
        t_pub = time.monotonic()
        t_first = t_pub if t_first is None else t_first
        client.publish(sample, stamp, fx, baseline)
        slowest = max((f.latency_s for f in res.frames), default=0.0)
        resend_after = min(cfg.timeout_s, max(20.0, 4.0 * slowest))
        got = client.wait_for(stamp, resend_after)
        if got is None and resend_after < cfg.timeout_s:
            client.publish(sample, stamp, fx, baseline)
            got = client.wait_for(stamp, cfg.timeout_s - resend_after)
        if got is None:
            res.missing.append(i)
            continue
        msg, t_recv = got
        t_last = t_recv
        pred = decode_disparity(msg)
        res.frames.append(score(i, sample, pred, t_recv - t_pub))
        save_pictures(cfg.out, i, sample, pred, float(cfg.max_disparity))
    if t_first is not None and t_last is not None:
        res.wall_s = t_last - t_first
    return res


def _model_name(log: str) -> str:
    m = re.search(r"ready: (?:profile \S+, )?(\S+) on (\S+),", log)
    return f"{m.group(1)} on {m.group(2)}" if m else "?"


def report(cfg: DemoConfig, weights: Path, res: RunResult) -> str:
    n_ok = len(res.frames)
    lines = [
        f"stereowide demo: {cfg.frames} synthetic frames {cfg.width}x{cfg.height}, "
        f"D={cfg.max_disparity}, "
        f"node {res.model}, refine {cfg.refine}, weights {weights}"
    ]
    for f in res.frames:
        lines.append(
            f"  frame {f.index}: >1px noc {f.bad1_noc:.2f} %, >3px noc {f.bad3_noc:.2f} %, "
            f"EPE noc {f.epe_noc:.3f} px, density {f.density:.1f} %, latency "
            f"{1000 * f.latency_s:.0f} ms"
        )
    lines.append(
        f"frames: {n_ok}/{cfg.frames} received"
        + (f" (missing: {res.missing})" if res.missing else "")
    )
    if n_ok:
        mean = lambda k: float(np.mean([getattr(f, k) for f in res.frames]))  # noqa: E731
        lat = [f.latency_s for f in res.frames]
        lines += [
            f">1px noc: {mean('bad1_noc'):.2f} %",
            f">3px noc: {mean('bad3_noc'):.2f} %",
            f"EPE noc: {mean('epe_noc'):.3f} px",
            f"density: {mean('density'):.1f} %",
            f"published: {mean('coverage_noc'):.1f} % of the noc GT pixels, "
            f"{mean('published3_noc'):.2f} % of them > 3 px off",
            f"end-to-end: {n_ok / res.wall_s:.3f} frames/s over {res.wall_s:.2f} s "
            f"(lock-step publish -> DisparityImage received)",
            f"latency: median {1000 * statistics.median(lat):.0f} ms, first frame "
            f"{1000 * lat[0]:.0f} ms "
            "(includes the model; the node publishes no separate model time)",
        ]
    lines.append(
        f"pictures: {cfg.out}/frame_*_disparity.png, frame_*_panel.png (left | prediction | GT | "
        "error > 3 px)"
    )
    return "\n".join(lines)


def run_demo(cfg: DemoConfig) -> int:
    use_local_discovery()  # before rclpy.init and the node (it inherits os.environ)
    weights = resolve_weights(cfg.weights)
    try:
        exe = node_executable()
    except RosEnvError as exc:
        raise DemoError(str(exc)) from None
    apply_dds_profile()  # large images from this process too; the node inherits the same file
    frames = make_frames(cfg)
    cfg.out.mkdir(parents=True, exist_ok=True)
    for old in cfg.out.glob("frame_*.png"):
        old.unlink()  # pictures of an earlier, longer run would pass for this run's
    node = NodeProcess(
        {
            "weights": str(weights),
            "max_disparity": cfg.max_disparity,
            "use_compile": cfg.compile,
            "refine": cfg.refine,
        },
        log_path=cfg.out / "node.log",
        exe=exe,
        profile_from_env=True,
    )
    client = None
    interrupted = False
    try:
        node.start()
        client = Client()
        try:
            client.wait_for_node(cfg.timeout_s, node)
        except (RuntimeError, TimeoutError) as exc:
            raise DemoError(str(exc)) from None
        # bag-like stamps far from wall time: the output stamps can only be the input's
        res = run_frames(client, frames, cfg, start_ns=1_000_000_000 * 10**9)
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        if client is not None:
            client.close()
        code = node.stop(maybe_signalled=interrupted)
    res.model = _model_name(node.output)
    print(report(cfg, weights, res), flush=True)
    if code not in (0, None):
        print(
            f"stereowide demo: warning: the node exited with code {code} (log: {node.log_path})",
            file=sys.stderr,
        )
    return 0 if not res.missing else 1


def build_parser() -> argparse.ArgumentParser:
    """The demo's flags, one per DemoConfig field (from its metadata)."""
    ap = OneLineParser(
        prog="python -m stereowide_ros.cli.demo",
        description="The installed stereowide node on a "
        "synthetic stereo sequence with exact ground truth: PNGs, error and frame rate.",
    )
    add_config_flags(ap, DemoConfig)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Bad values, missing weights, a node that does not start: one line, exit code 2."""
    a = build_parser().parse_args(argv)
    try:
        return run_demo(DemoConfig(**config_values(DemoConfig, a)))
    except DemoError as exc:
        return fail("stereowide demo", exc)
    except KeyboardInterrupt:
        print("stereowide demo: interrupted (node stopped)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

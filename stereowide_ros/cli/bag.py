"""``stereowide-bag``: the node's computation on recorded rosbag2 bags, and a small bag player.

    stereowide-bag process recording/ disparity/ --max-disparity 128 --png-dir out/frames
    stereowide-bag play recording/ --clock --rate 0.5
    stereowide-bag process-many 'recordings/*' --out disparity/ --max-disparity 128

``process`` (bag/process.py) writes the DisparityImages the node would publish for every pair of
a bag into a new bag, ``process-many`` (bag/fleet.py) that for many bags on Ray; ``play``
(bag/play.py) publishes a bag paced by bag time, where no ros2 CLI is installed.  The node's
parameters are flags here, made from the same table (params.py).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Sequence

import rclpy
from rclpy.signals import SignalHandlerOptions

from ..bag.io import STORAGES, BagError, BagTopics
from ..bag.fleet import SPLIT_FRAMES, FleetConfig, expand_inputs, process_many
from ..bag.play import PlayConfig, play_bag
from ..bag.process import ProcessConfig, process_bag
from ..model.memory import reuse_freed_memory
from ..pipeline.params import PARAMETERS, NodeParams
from ..ros.ros_env import apply_dds_profile
from .args import (
    add_param_arguments,
    given_flags,
    nonneg_float,
    nonneg_int,
    positive_int,
    with_profile,
)
from .errors import OneLineParser

# every node parameter a bag run can use (diagnostics are the running node's only)
TOOL_PARAMETERS = tuple(s.name for s in PARAMETERS if s.flag is not None)
# (flag, BagTopics field, what it is)
TOPIC_FLAGS = (
    ("left-topic", "left_image", "left image topic (Image or CompressedImage)"),
    ("right-topic", "right_image", "right image topic (Image or CompressedImage)"),
    ("left-info-topic", "left_info", "left camera_info topic"),
    ("right-info-topic", "right_info", "right camera_info topic"),
    ("output-topic", "disparity", "DisparityImage topic written"),
    ("confidence-topic", "confidence", "confidence topic written with --confidence"),
    ("depth-topic", "depth", "depth topic written with --depth"),
    ("points-topic", "points", "point cloud topic written with --points"),
)


def build_parser() -> argparse.ArgumentParser:
    t = BagTopics()
    ap = OneLineParser(
        prog="stereowide-bag",
        description="The stereowide node's computation on recorded "
        "rosbag2 bags (process), and a small bag player (play).",
    )
    sub = ap.add_subparsers(dest="command", required=True, metavar="{process,process-many,play}")

    pr = sub.add_parser(
        "process",
        help="compute DisparityImages for every stereo pair of a bag into a new bag",
        description="Runs the node's computation on every synchronised pair of INPUT_BAG and "
        "writes the DisparityImages to OUTPUT_BAG at the input stamps.",
    )
    pr.add_argument(
        "input",
        type=Path,
        metavar="INPUT_BAG",
        help="rosbag2 bag (directory, or a .db3/.mcap file)",
    )
    pr.add_argument(
        "output", type=Path, metavar="OUTPUT_BAG", help="bag directory to create (must not exist)"
    )
    pr.add_argument(
        "--storage",
        choices=sorted(STORAGES),
        default=None,
        help="storage plugin of the output bag (default: that of the input)",
    )
    # the node's parameters, from its table: same names, defaults, ranges and descriptions
    add_param_arguments(pr, TOOL_PARAMETERS)
    pr.add_argument(
        "--png-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="write a colorized PNG per frame here",
    )
    _add_topic_arguments(pr, t)
    pr.add_argument("--no-progress", action="store_true", help="no progress bar")
    pr.add_argument(
        "--resume",
        action="store_true",
        help="finish the partial OUTPUT_BAG of an interrupted run of the same command: its "
        "complete pairs are kept, the rest computed",
    )
    pr.add_argument(
        "--report",
        action="store_true",
        help="also print the calibration health of the bag: the vertical misalignment of the "
        "(rectified) pairs, checked every --calibration-check-period pairs, as the node's "
        "/diagnostics calibration status",
    )

    _add_process_many(sub, t)

    pl = sub.add_parser(
        "play",
        help="publish a bag's messages paced by bag time (ros2 bag play replacement)",
        description="Publishes every message of BAG on its topic with rosbag2's playback QoS. "
        "Arguments after --ros-args go to rclpy (e.g. -r /clock:=/sim/clock).",
    )
    pl.add_argument(
        "bag", type=Path, metavar="BAG", help="rosbag2 bag (directory, or a .db3/.mcap file)"
    )
    pl.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1.0)")
    pl.add_argument(
        "--clock", action="store_true", help="publish bag time on /clock (for use_sim_time nodes)"
    )
    pl.add_argument(
        "--clock-hz",
        type=float,
        default=40.0,
        help="/clock publish rate, Hz of wall time (default 40)",
    )
    pl.add_argument(
        "--delay",
        type=nonneg_float,
        default=0.0,
        metavar="S",
        help="wall seconds to wait (publishing /clock at the start time) before the first message",
    )
    pl.add_argument(
        "--topics",
        nargs="+",
        default=(),
        metavar="TOPIC",
        help="play only these topics (default all)",
    )
    pl.add_argument(
        "--wait-for-subscribers",
        type=int,
        default=0,
        metavar="N",
        help="before playing, wait until every image topic has at least N subscriptions",
    )
    pl.add_argument(
        "--wait-timeout",
        type=nonneg_float,
        default=15.0,
        metavar="S",
        help="give up waiting for subscribers after S seconds (exit code 2; default 15)",
    )
    return ap


def _add_topic_arguments(p: argparse.ArgumentParser, t: BagTopics) -> None:
    for flag, name, what in TOPIC_FLAGS:
        default = getattr(t, name)
        p.add_argument(
            f"--{flag}",
            dest=name,
            default=default,
            metavar="TOPIC",
            help=f"{what} (default {default})",
        )


def _add_process_many(sub, t: BagTopics) -> None:
    pm = sub.add_parser(
        "process-many",
        help="process many bags on Ray: each into OUT/<name>/ as process writes it",
        description="Runs process on every input bag, on a pool of Ray actors that each keep "
        "one matcher warm: OUT/<name>/ is what `stereowide-bag process <bag> OUT/<name>` writes. "
        "A rerun of the same command skips the finished bags and completes the partial ones; a "
        "bag whose worker dies is resumed on another. Needs Ray: pip install "
        "'stereowide_ros[fleet]' (docs/fleet.md).",
    )
    pm.add_argument(
        "inputs",
        nargs="+",
        metavar="INPUT",
        help="bag directory or .db3/.mcap file, a glob of them (quoted), or a text file listing "
        "them one per line",
    )
    pm.add_argument(
        "--out", type=Path, required=True, metavar="DIR", help="folder of the output bags"
    )
    pm.add_argument(
        "--storage",
        choices=sorted(STORAGES),
        default=None,
        help="storage plugin of the output bags (default: that of each input)",
    )
    add_param_arguments(pm, TOOL_PARAMETERS)
    _add_topic_arguments(pm, t)
    pm.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        metavar="N",
        help="Ray actors, one matcher each (default: the CPUs Ray sees // --threads-per-worker, "
        "at least 1)",
    )
    pm.add_argument(
        "--threads-per-worker",
        type=positive_int,
        default=1,
        metavar="T",
        help="torch threads (and Ray CPUs) of each actor (default 1)",
    )
    pm.add_argument(
        "--address",
        default=None,
        metavar="ADDR",
        help="an existing Ray cluster: auto (this machine's) or ray://HEAD:10001 (default: a "
        "local Ray started for the run)",
    )
    pm.add_argument(
        "--report-json",
        type=Path,
        default=None,
        metavar="FILE",
        help="write the per-bag table (and the run's totals) here as JSON",
    )
    pm.add_argument(
        "--split-frames",
        type=nonneg_int,
        default=SPLIT_FRAMES,
        metavar="N",
        help="split a bag of more than N left images by time into parts of about N pairs that "
        "run on different workers, merged into the same output; 0: never split (default "
        f"{SPLIT_FRAMES}; never with --approximate-sync, --points-every-n > 1, --report or "
        "--png-dir, whose outputs count the pairs from the bag's start)",
    )
    pm.add_argument(
        "--png-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="also write each bag's colourised disparities to DIR/<name>/, as process --png-dir",
    )
    pm.add_argument("--no-progress", action="store_true", help="no progress bar")
    pm.add_argument(
        "--report",
        action="store_true",
        help="also give each bag's calibration health (as process --report) in the JSON report",
    )


def _check_flags(a: argparse.Namespace) -> None:
    if a.approximate_sync_tolerance_seconds > 0 and not a.approximate_sync:
        raise BagError("--tolerance needs --approximate-sync")
    if a.max_range > 0 and not a.publish_points:
        raise BagError("--max-range needs --points")
    if (a.points_every_n > 1 or a.points_stride > 1) and not a.publish_points:
        raise BagError("--points-every-n and --points-stride need --points")
    if a.report and a.calibration_check_period == 0:
        raise BagError("--report needs --calibration-check-period > 0")


def node_params(a: argparse.Namespace) -> NodeParams:
    """The node parameters of ``process`` / ``process-many``: the flags given explicitly, the rest
    from ``--profile`` (``a.given``: set by main)."""
    values = {name: getattr(a, name) for name in TOOL_PARAMETERS}
    return NodeParams(
        **with_profile(values, a.profile, getattr(a, "given", set()), TOOL_PARAMETERS)
    )


def _process_main(a: argparse.Namespace) -> int:
    _check_flags(a)
    params = node_params(a)
    topics = BagTopics(**{name: getattr(a, name) for _, name, _ in TOPIC_FLAGS})
    cfg = ProcessConfig(
        a.input,
        a.output,
        params,
        topics,
        a.storage,
        a.png_dir,
        not a.no_progress,
        a.report,
        a.resume,
    )
    report = process_bag(cfg)
    if report.resumed:
        print(f"resumed: {report.resumed} pair(s) kept from the interrupted run")
    print(report.summary(a.output))
    if a.report:
        level, text = report.calibration()
        print(f"calibration {'OK' if level == 0 else 'WARN'}: {text}")
    if report.errors:  # refused frames or a damaged input: the output holds the rest
        raise BagError(report.error_line(a.output))
    return 0


def _process_many_main(a: argparse.Namespace) -> int:
    _check_flags(a)
    cfg = FleetConfig(
        expand_inputs(a.inputs),
        a.out,
        node_params(a),
        BagTopics(**{name: getattr(a, name) for _, name, _ in TOPIC_FLAGS}),
        a.storage,
        a.report,
        a.workers,
        a.threads_per_worker,
        a.address,
        not a.no_progress,
        split_frames=a.split_frames,
        png_dir=a.png_dir,
    )
    report = process_many(cfg)
    print(report.table())
    if a.report_json is not None:
        try:
            a.report_json.write_text(json.dumps(report.as_json(), indent=1) + "\n")
        except OSError as exc:
            raise BagError(f"cannot write {a.report_json}: {exc}") from exc
    failed = report.failed
    if failed:  # every other bag is done: the table above says which failed and why
        names = ", ".join(r.bag for r in failed[:5]) + (" ..." if len(failed) > 5 else "")
        raise BagError(f"{len(failed)} of {len(report.results)} bag(s) failed: {names}")
    return 0


def _play_main(a: argparse.Namespace, ros_args: list[str]) -> int:
    apply_dds_profile()  # large images over reliable Fast DDS need the shipped profile
    cfg = PlayConfig(
        a.bag,
        a.rate,
        a.clock,
        a.clock_hz,
        a.delay,
        a.wait_for_subscribers,
        a.wait_timeout,
        tuple(a.topics),
    )
    # rclpy's own SIGINT handler would invalidate the context under the publishing loop; without it
    # Ctrl-C is a KeyboardInterrupt and play_bag's cleanup runs with a valid context
    rclpy.init(args=["stereowide-bag"] + ros_args, signal_handler_options=SignalHandlerOptions.NO)
    try:
        n = play_bag(cfg)
    except KeyboardInterrupt:
        print("stereowide-bag: interrupted", file=sys.stderr)
        return 130
    finally:
        rclpy.try_shutdown()
    print(f"published {n} message(s) from {a.bag}")
    return 0


def _split_ros_args(argv: list[str]) -> tuple[list[str], list[str]]:
    """Everything from ``--ros-args`` on goes to rclpy (remapping, namespaces), as with ros2
    run."""
    if "--ros-args" in argv:
        i = argv.index("--ros-args")
        return argv[:i], argv[i:]
    return argv, []


def main(argv: Sequence[str] | None = None) -> int:
    own, ros_args = _split_ros_args(list(sys.argv[1:] if argv is None else argv))
    parser = build_parser()
    a = parser.parse_args(own)
    # the flags given explicitly win over --profile's values, as -p does on the node
    a.given = given_flags(parser, own) | {"profile"}
    try:
        if a.command == "process":
            reuse_freed_memory()  # frame n + 1 reuses frame n's pages (memory.py)
            return _process_main(a)
        if a.command == "process-many":
            return _process_many_main(a)
        return _play_main(a, ros_args)
    except BagError as exc:
        print(f"stereowide-bag: error: {exc}", file=sys.stderr)
        return 2

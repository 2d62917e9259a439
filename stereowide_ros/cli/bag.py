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

from ..bag.io import BagError, BagTopics
from ..bag.fleet import FleetConfig, expand_inputs, process_many
from ..bag.play import PlayConfig, play_bag
from ..bag.process import ProcessConfig, process_bag
from ..model.memory import reuse_freed_memory
from ..pipeline.params import PARAMETERS, NodeParams
from ..ros.ros_env import apply_dds_profile
from .args import add_config_flags, add_param_arguments, config_values, given_flags, with_profile
from .errors import OneLineParser

# every node parameter a bag run can use (diagnostics are the running node's only)
TOOL_PARAMETERS = tuple(s.name for s in PARAMETERS if s.flag is not None)
# the config fields the tool sets from its positional arguments and the parameter / topic tables
PROCESS_SET = ("input", "output", "params", "topics", "time_range")
FLEET_SET = ("bags", "params", "topics", "on_dispatch")
PLAY_SET = ("bag", "ack_timeout_s")


def build_parser() -> argparse.ArgumentParser:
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
    # the node's parameters, from its table: same names, defaults, ranges and descriptions; the
    # topics and the tool's own options from their typed configs
    add_param_arguments(pr, TOOL_PARAMETERS)
    add_config_flags(pr, BagTopics)
    add_config_flags(pr, ProcessConfig, skip=PROCESS_SET)

    _add_process_many(sub)

    pl = sub.add_parser(
        "play",
        help="publish a bag's messages paced by bag time (ros2 bag play replacement)",
        description="Publishes every message of BAG on its topic with rosbag2's playback QoS. "
        "Arguments after --ros-args go to rclpy (e.g. -r /clock:=/sim/clock).",
    )
    pl.add_argument(
        "bag", type=Path, metavar="BAG", help="rosbag2 bag (directory, or a .db3/.mcap file)"
    )
    add_config_flags(pl, PlayConfig, skip=PLAY_SET)
    return ap


def _add_process_many(sub) -> None:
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
    add_param_arguments(pm, TOOL_PARAMETERS)
    add_config_flags(pm, BagTopics)
    add_config_flags(pm, FleetConfig, skip=FLEET_SET)
    pm.add_argument(
        "--report-json",
        type=Path,
        default=None,
        metavar="FILE",
        help="write the per-bag table (and the run's totals) here as JSON",
    )


def _check_flags(a: argparse.Namespace) -> None:
    if a.approximate_sync_tolerance_seconds > 0 and not a.approximate_sync:
        raise BagError("--tolerance needs --approximate-sync")
    if a.max_range > 0 and not a.publish_points:
        raise BagError("--max-range needs --points")
    if (a.points_every_n > 1 or a.points_stride > 1) and not a.publish_points:
        raise BagError("--points-every-n and --points-stride need --points")
    if a.calibration_report and a.calibration_check_period == 0:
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
    topics = BagTopics(**config_values(BagTopics, a))
    cfg = ProcessConfig(
        a.input, a.output, params, topics, **config_values(ProcessConfig, a, PROCESS_SET)
    )
    report = process_bag(cfg)
    if report.resumed:
        print(f"resumed: {report.resumed} pair(s) kept from the interrupted run")
    print(report.summary(a.output))
    if cfg.calibration_report:
        level, text = report.calibration()
        print(f"calibration {'OK' if level == 0 else 'WARN'}: {text}")
    if report.errors:  # refused frames or a damaged input: the output holds the rest
        raise BagError(report.error_line(a.output))
    return 0


def _process_many_main(a: argparse.Namespace) -> int:
    _check_flags(a)
    cfg = FleetConfig(
        expand_inputs(a.inputs),
        params=node_params(a),
        topics=BagTopics(**config_values(BagTopics, a)),
        **config_values(FleetConfig, a, FLEET_SET),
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
    cfg = PlayConfig(a.bag, **config_values(PlayConfig, a, PLAY_SET))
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

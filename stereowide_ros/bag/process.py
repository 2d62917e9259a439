"""``stereowide-bag process``: the node's computation on every synchronised stereo pair of a
recorded bag (sqlite3 or mcap), written to a new bag at the input stamps.

Pairs are formed by the node's synchroniser and computed by pipeline.compute_disparity_msg (and
compute_3d_msgs for ``--depth`` / ``--points``), so a bag's output equals what the running node
would publish for the same frames; unlike the node, no pair is dropped for being stale.

Image topics may hold ``sensor_msgs/Image`` or ``sensor_msgs/CompressedImage`` (told by the
message type; a missing ``<topic>`` whose ``<topic>/compressed`` exists is read from there), and
``--rectify`` rectifies them from their camera_info first, as the node does.  ``--report`` adds
the node's calibration health (calib_health.py) over the frames of the bag."""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import sys
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.interfaces import Connection
from rosbags.rosbag2 import Reader, ReaderError, Writer, WriterError
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from stereo_msgs.msg import DisparityImage
from tqdm import tqdm

from ..camera import calib_health
from ..pipeline import pair as pipeline
from ..evaluation.colorize import colorize_disparity, save_png
from ..camera.compressed import decode_compressed, parse_format
from ..camera.image_msgs import (
    ENCODINGS,
    ImageConversionError,
    decode_disparity,
    image_to_numpy,
    stamp_ns,
)
from ..pipeline.pair import (
    Calibration,
    NodeParams,
    WeightsError,
    check_params,
    compute_3d_msgs,
    compute_disparity_msg,
    cloud_due,
    rectify_pair,
    valid_camera_info,
)
from ..camera.rectify import RectifyCache
from ..pipeline.flags import flag
from ..camera.sync import PairSynchronizer, StampCache
from .io import (
    BAG_VERSION,
    COMPRESSED_TYPE,
    DISPARITY_TYPE,
    IMAGE_TYPE,
    INFO_TYPE,
    POINTS_TYPE,
    STORAGES,
    BagError,
    BagTopics,
    bag_qos,
    bag_storage,
    typestore,
)
from .salvage import SalvageReader

# inside an output bag while it is being written (removed when it is complete): the settings a
# --resume must repeat
SIDECAR = "stereowide-process.json"
# one part of a split bag (bag/fleet.py) reads this much bag time beyond each end of its range, so
# that a pair whose left image is inside it finds its right image recorded just outside
SPLIT_MARGIN_NS = 1_000_000_000


@dataclass(frozen=True)
class ProcessConfig:
    """One bag's run; the fields from ``storage`` on are also ``stereowide-bag process``'s flags
    (cli/bag.py), the node parameters and topics come from their own tables."""

    input: Path
    output: Path
    params: NodeParams  # the node's parameters: the same computation as the node
    topics: BagTopics = BagTopics()
    storage: str | None = flag(
        None,
        "storage plugin of the output bag (default: that of the input)",
        choices=sorted(STORAGES),
    )
    png_dir: Path | None = flag(
        None, "write a colorized PNG per frame here", type=Path, metavar="DIR"
    )
    progress: bool = flag(True, "no progress bar", flag="--no-progress", action="store_false")
    # the calibration health over the bag (every params.calibration_check_period-th pair)
    calibration_report: bool = flag(
        False,
        "also print the calibration health of the bag: the vertical misalignment of the "
        "(rectified) pairs, checked every --calibration-check-period pairs, as the node's "
        "/diagnostics calibration status",
        flag="--report",
        action="store_true",
    )
    # finish the partial output of an interrupted run of the same command
    resume: bool = flag(
        False,
        "finish the partial OUTPUT_BAG of an interrupted run of the same command: its "
        "complete pairs are kept, the rest computed",
        action="store_true",
    )
    # [start, stop) in bag time (ns): only the pairs whose left image was recorded in it, one part
    # of a bag split over several workers (bag/fleet.py merges the parts); None: the whole bag
    time_range: tuple[int, int] | None = None

    # what is written besides the disparities: the node's publish_* parameters
    @property
    def confidence(self) -> bool:
        return self.params.publish_confidence

    @property
    def depth(self) -> bool:
        return self.params.publish_depth

    @property
    def points(self) -> bool:
        return self.params.publish_points


@dataclass
class ProcessReport:
    written: int = 0
    left_images: int = 0
    skipped: Counter = field(default_factory=Counter)  # reason -> pairs skipped
    unpaired: int = 0  # images that never found a partner
    rejected_infos: int = 0
    inexact_info: int = 0  # pairs calibrated with a nearest-stamp info
    no_info: int = 0  # pairs without camera_info (f = t = 0)
    depth_written: int = 0
    points_written: int = 0
    no_geometry: int = 0  # pairs whose depth / points could not be computed
    storage: str = ""
    rejected_images: Counter = field(default_factory=Counter)  # reason -> undecodable images
    calib_dy: list = field(default_factory=list)  # row offsets of every checked pair's matches
    calib_checks: int = 0  # pairs checked
    resumed: int = 0  # pairs found complete in an interrupted run's output and kept
    errors: list = field(default_factory=list)  # frames refused and damage, named (exit code 2)

    def error_line(self, out: Path) -> str:
        """One line for the exit-2 error: what was refused, and that the rest is kept."""
        more = f" (and {len(self.errors) - 1} more)" if len(self.errors) > 1 else ""
        return (
            f"{self.errors[0]}{more}; the {self.written} disparity image(s) computed before and "
            f"around it are kept in {out}"
        )

    def calibration(self) -> tuple[int, str]:
        """The calibration health of the checked pairs, all their matches pooled: (level,
        message) as the node's /diagnostics calibration status."""
        dy = np.concatenate(self.calib_dy) if self.calib_dy else np.empty(0)
        level, text = calib_health.assess(calib_health.summarise(dy), int(dy.size))
        return level, f"{text} over {self.calib_checks} checked pair(s)"

    def summary(self, out: Path) -> str:
        lines = [
            f"wrote {self.written} disparity image(s) for {self.left_images} left image(s) to "
            f"{out} "
            f"({self.storage})"
        ]
        if self.rejected_images:
            lines.append(
                f"skipped {sum(self.rejected_images.values())} undecodable compressed image(s): "
                + "; ".join(f"{n} x {r}" for r, n in self.rejected_images.most_common())
            )
        if self.skipped:
            lines.append(
                f"skipped {sum(self.skipped.values())} pair(s): "
                + "; ".join(f"{n} x {reason}" for reason, n in self.skipped.most_common())
            )
        if self.unpaired:
            lines.append(
                f"{self.unpaired} image(s) had no partner with a matching stamp (see "
                "--approximate-sync)"
            )
        if self.rejected_infos:
            lines.append(
                f"{self.rejected_infos} camera_info message(s) ignored: projection P needs fx = "
                "P[0] != 0 "
                "and finite values"
            )
        if self.no_info:
            lines.append(
                f"{self.no_info} pair(s) without camera_info: f = t = 0 (disparities are still "
                "correct)"
            )
        if self.inexact_info:
            lines.append(
                f"{self.inexact_info} pair(s) used the camera_info nearest in time (no exact "
                "stamp)"
            )
        if self.depth_written or self.points_written or self.no_geometry:
            lines.append(
                f"wrote {self.depth_written} depth image(s) and {self.points_written} point "
                "cloud(s)"
            )
        if self.no_geometry:
            lines.append(
                f"{self.no_geometry} pair(s) without a usable camera_info pair: no depth / points "
                "for them"
            )
        return "\n".join(lines)


def _interrupted(out: Path) -> Path:
    """Where --resume keeps an interrupted output while it copies its complete pairs over."""
    return out.with_name(out.name + ".interrupted")


def output_state(out: Path) -> str:
    """``absent``, ``partial`` (an interrupted run's, for ``resume``) or ``complete``: how a
    finished output is told from an unfinished one (its settings file is removed last, and a
    resume in progress keeps the old output aside), as process_bag itself tells them."""
    if _interrupted(out).exists() or (out / SIDECAR).exists():
        return "partial"
    return "complete" if out.exists() else "absent"


def _check_paths(inp: Path, out: Path, resume: bool = False) -> bool:
    """True when there is an interrupted output to resume."""
    if not inp.exists():
        raise BagError(f"input bag {inp} does not exist")
    ri, ro = inp.resolve(), out.resolve()
    if ro == ri or ri in ro.parents or ro in ri.parents:
        raise BagError(
            f"refusing to write {out}: it is (or contains, or is inside) the input bag {inp}"
        )
    state = output_state(out)
    if state == "absent":
        return False
    # ours, unfinished: its settings file is written right after the bag is created (anything
    # else in the way is someone's folder, never moved or resumed into)
    if state == "complete":
        if resume:
            raise BagError(f"{out} is a complete bag: nothing to resume")
        raise BagError(f"refusing to overwrite existing {out}; choose a new output path")
    if not resume:
        raise BagError(
            f"{out} is the partial output of an interrupted run: rerun the same command with "
            "--resume to finish it, or remove it"
        )
    return True


def _settings(cfg: ProcessConfig, storage: str) -> dict:
    """What must be the same for a resumed run to continue an interrupted one."""
    return {
        "input": str(cfg.input.resolve()),
        "storage": storage,
        "params": {k: v for k, v in asdict(cfg.params).items()},
        "topics": asdict(cfg.topics),
        "time_range": list(cfg.time_range) if cfg.time_range is not None else None,
    }


def _recover(cfg: ProcessConfig, storage: str) -> list[tuple[str, int, bytes]]:
    """The complete pairs of an interrupted run's output, (topic, bag time, raw) in write order;
    the output is moved aside first (``_interrupted``) and stays there until they are copied."""
    src = _interrupted(cfg.output)
    if src.exists():  # a resume was itself interrupted while copying: its source is complete
        shutil.rmtree(cfg.output, ignore_errors=True)
    else:
        os.replace(cfg.output, src)
    try:
        saved = json.loads((src / SIDECAR).read_text())
    except (OSError, ValueError):
        saved = None
    now = json.loads(json.dumps(_settings(cfg, storage)))
    if saved != now:
        if saved is None:
            why = f"it has no readable {SIDECAR}"
        else:
            diff = [k for k in now if saved.get(k) != now[k]]
            for k in ("params", "topics"):
                if k in diff:
                    diff.remove(k)
                    diff += [f"{k}.{n}" for n in now[k] if saved[k].get(n) != now[k][n]]
            why = "these settings differ: " + ", ".join(diff)
        os.replace(src, cfg.output)
        raise BagError(
            f"cannot resume {cfg.output}: {why}; rerun the interrupted command unchanged with "
            "--resume, or remove the output"
        )
    try:
        with SalvageReader(src, writable=True) as r:
            msgs = [(c.topic, ts, raw) for c, ts, raw in r.messages()]
    except OSError:
        msgs = []  # killed before the first pair was written: start from scratch
    # a pair is written as its disparity then its other outputs, all at the left image's bag
    # time: the last pair's messages may be incomplete (mcap writes a chunk at a time), so it is
    # computed again
    if msgs:
        last = msgs[-1][1]
        msgs = [m for m in msgs if m[1] != last]
    return msgs


def _topic_connection(
    reader: Reader, topic: str, msgtype: str | tuple[str, ...], required: bool
) -> Connection | None:
    msgtypes = (msgtype,) if isinstance(msgtype, str) else msgtype
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns and COMPRESSED_TYPE in msgtypes:
        # image_transport records the compressed stream of <topic> as <topic>/compressed
        conns = [
            c
            for c in reader.connections
            if c.topic == topic + "/compressed" and c.msgtype == COMPRESSED_TYPE
        ]
    if not conns:
        if not required:
            return None
        present = ", ".join(
            f"{c.topic} [{c.msgtype}]" for c in sorted(reader.connections, key=lambda c: c.topic)
        )
        raise BagError(f"topic {topic} not found in the bag; topics present: {present or 'none'}")
    typed = [c for c in conns if c.msgtype in msgtypes]
    if not typed:
        raise BagError(
            f"topic {conns[0].topic} holds {conns[0].msgtype}, expected {' or '.join(msgtypes)}"
        )
    return typed[0]


def _first_image(reader: Reader, conn: Connection):
    """The topic's first readable message as stored (Image or CompressedImage); unreadable ones
    before it are skipped here as they are later, pair by pair."""
    gen = reader.messages([conn])
    first_error = None
    try:
        for _, _, raw in gen:
            try:
                return _deserialize_image(conn, raw)
            except _Unreadable as exc:
                first_error = first_error or exc
    finally:
        gen.close()
    if first_error is not None:
        raise BagError(f"topic {conn.topic} has no readable message: {first_error}")
    raise BagError(f"topic {conn.topic} has no messages")


class _Unreadable(ValueError):
    """A stored message that is not the CDR of its connection's type."""


def _deserialize_image(conn: Connection, raw) -> Image | CompressedImage:
    typ = CompressedImage if conn.msgtype == COMPRESSED_TYPE else Image
    try:
        return deserialize_message(bytes(raw), typ)
    except Exception as exc:  # noqa: BLE001 - rclpy raises plain Exceptions for bad CDR
        raise _Unreadable(f"not a readable {conn.msgtype} ({exc})") from exc


def _load_infos(
    reader: Reader, conns: dict[str, Connection | None], report: ProcessReport
) -> dict[str, StampCache]:
    idx = {"left": StampCache(None), "right": StampCache(None)}
    by_id = {c.id: side for side, c in conns.items() if c is not None}
    if not by_id:
        return idx
    for conn, _, raw in reader.messages([c for c in conns.values() if c is not None]):
        try:
            msg = deserialize_message(bytes(raw), CameraInfo)
        except Exception:  # noqa: BLE001 - unreadable CDR: an info like any invalid one
            report.rejected_infos += 1
            continue
        if not valid_camera_info(msg):
            report.rejected_infos += 1
            continue
        idx[by_id[conn.id]].add(stamp_ns(msg.header), msg)
    return idx


def load_matcher(params: NodeParams):
    """The node's matcher for ``params``; BagError for weights that cannot be used.  torch is
    imported here, not at module level, so that ``play`` starts in a fraction of a second."""
    from ..model.native import kernels
    from ..model.native.isa import IsaError

    try:
        matcher = pipeline.load_matcher(params)
        # the kernels loaded now, as the node does: a STEREOWIDE_ISA the CPU lacks is refused
        # before any pair, and a slow fallback is logged (WARN) at the start
        kernels.in_use(matcher.device.type, matcher.inference.native_kernel)
        return matcher
    except (WeightsError, IsaError) as exc:
        raise BagError(str(exc)) from exc


def _write_png(png_dir: Path, index: int, stamp_ns: int, msg) -> None:
    d = decode_disparity(msg)
    span = max(float(msg.max_disparity - msg.min_disparity), 1.0)
    path = png_dir / f"{index:06d}_{stamp_ns}.png"
    save_png(path, colorize_disparity(d, span))
    # durable before the pair is: --resume skips a pair the bag holds, so its picture must exist
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@dataclass
class BagInputs:
    left: Connection
    right: Connection
    infos: dict[str, StampCache]
    foreign: tuple = ()  # connections of another message type on the image topics


def open_inputs(reader: Reader, t: BagTopics, report: ProcessReport) -> BagInputs:
    """Topic and encoding checks (BagError naming the problem), then every camera_info."""
    image_types = (IMAGE_TYPE, COMPRESSED_TYPE)
    lconn = _topic_connection(reader, t.left_image, image_types, required=True)
    rconn = _topic_connection(reader, t.right_image, image_types, required=True)
    iconns = {
        "left": _topic_connection(reader, t.left_info, INFO_TYPE, required=False),
        "right": _topic_connection(reader, t.right_info, INFO_TYPE, required=False),
    }
    foreign = tuple(
        c
        for c in reader.connections
        if c.topic in (lconn.topic, rconn.topic) and c.msgtype not in image_types
    )
    for conn in (lconn, rconn):
        # the first image decides whether the bag is usable at all; later bad pairs are skipped
        first = _first_image(reader, conn)
        if isinstance(first, CompressedImage):
            try:  # its format (a corrupt payload is skipped like any later one)
                parse_format(first.format)
            except ImageConversionError as exc:
                raise BagError(f"{conn.topic}: {exc}") from exc
            continue
        enc = first.encoding
        if enc not in ENCODINGS:
            raise BagError(
                f"{conn.topic}: unsupported encoding {enc!r} (supported: {', '.join(ENCODINGS)})"
            )
    missing = [
        topic
        for side, topic in (("left", t.left_info), ("right", t.right_info))
        if iconns[side] is None
    ]
    if missing:
        # the node accepts this too (f = t = 0); say so instead of failing
        print(
            f"stereowide-bag: warning: no {' or '.join(missing)} in the bag: disparities are "
            "written "
            "with f = t = 0 (depth cannot be computed from them)",
            file=sys.stderr,
        )
    return BagInputs(lconn, rconn, _load_infos(reader, iconns, report), foreign)


def _infos(inputs: BagInputs, stamp_ns: int, report: ProcessReport):
    """The (left, right) camera_info of a pair (None where there is none), counted."""
    li, l_exact = inputs.infos["left"].get(stamp_ns)
    ri, r_exact = inputs.infos["right"].get(stamp_ns)
    if li is None or ri is None:
        report.no_info += 1
    elif not (l_exact and r_exact):
        report.inexact_info += 1
    return li, ri


def _messages(reader, conns: list, time_range: tuple[int, int] | None):
    """The messages of ``conns`` in bag order; with ``time_range``, those within SPLIT_MARGIN_NS
    of it (rosbags reads only those: sqlite3 by timestamp, mcap by its chunk index)."""
    if time_range is None:
        yield from reader.messages(conns)
        return
    start, stop = max(0, time_range[0] - SPLIT_MARGIN_NS), time_range[1] + SPLIT_MARGIN_NS
    if isinstance(reader, Reader):
        yield from reader.messages(conns, start=start, stop=stop)
        return
    for conn, ts, raw in reader.messages(conns):  # the salvage reader has no index to seek by
        if start <= ts < stop:
            yield conn, ts, raw


def iter_pairs(
    reader: Reader,
    inputs: BagInputs,
    sync: PairSynchronizer,
    bar,
    report: ProcessReport,
    time_range: tuple[int, int] | None = None,
) -> Iterator[tuple[int, Image, Image, int]]:
    """(left bag timestamp, left, right, left stamp) for every pair, in bag order; compressed
    images are decoded first (undecodable ones counted in ``report`` and left out).  With
    ``time_range`` only the pairs whose left image lies in it, and only the images in it are
    counted and named in ``report`` (the neighbouring part counts the others)."""
    side_of = {inputs.left.id: "left", inputs.right.id: "right"}
    index = {"left": 0, "right": 0}
    conns = [inputs.left, inputs.right, *inputs.foreign]
    for conn, bag_ts, raw in _messages(reader, conns, time_range):
        if time_range is not None and not time_range[0] <= bag_ts < time_range[1]:
            # read for the pairing only: its errors and its pairs are another part's
            for item in _margin_image(conn, side_of, bag_ts, raw):
                for (lbag_ts, lmsg), (_, rmsg), stamp in sync.add(*item):
                    if time_range[0] <= lbag_ts < time_range[1]:
                        yield lbag_ts, lmsg, rmsg, stamp
            continue
        if time_range is not None and side_of.get(conn.id) == "left":
            report.left_images += 1
        if conn.id not in side_of:
            report.skipped[f"foreign message type {conn.msgtype} on {conn.topic}"] += 1
            report.errors.append(
                f"a {conn.msgtype} message on the image topic {conn.topic} at bag time {bag_ts} "
                "ns (refused)"
            )
            continue
        side = side_of[conn.id]
        index[side] += 1
        if side == "left":
            bar.update(1)
        try:
            msg = _deserialize_image(conn, raw)
        except _Unreadable as exc:
            report.skipped[f"unreadable {conn.msgtype}"] += 1
            report.errors.append(
                f"{side} image {index[side]} of {conn.topic} (bag time {bag_ts} ns) is {exc}"
            )
            continue
        if isinstance(msg, CompressedImage):
            try:
                msg = decode_compressed(msg)
            except ImageConversionError as exc:
                report.rejected_images[f"{exc.reason} ({conn.topic})"] += 1
                report.errors.append(
                    f"{side} image {index[side]} of {conn.topic} (bag time {bag_ts} ns): {exc}"
                )
                continue
        for (lbag_ts, lmsg), (_, rmsg), stamp in sync.add(
            side, stamp_ns(msg.header), (bag_ts, msg)
        ):
            if time_range is None or time_range[0] <= lbag_ts < time_range[1]:
                yield lbag_ts, lmsg, rmsg, stamp
    # the bag's end: no later image can beat the approximate policy's pending pair (the node would
    # publish it on the next image)
    for (lbag_ts, lmsg), (_, rmsg), stamp in sync.flush():
        yield lbag_ts, lmsg, rmsg, stamp


def _margin_image(conn, side_of: dict, bag_ts: int, raw):
    """The synchroniser's input for an image outside the part's range: as iter_pairs reads it,
    without counting it (nothing for an unreadable one: the part that owns it names it)."""
    side = side_of.get(conn.id)
    if side is None:
        return
    try:
        msg = _deserialize_image(conn, raw)
        if isinstance(msg, CompressedImage):
            msg = decode_compressed(msg)
    except (_Unreadable, ImageConversionError):
        return
    yield side, stamp_ns(msg.header), (bag_ts, msg)


def _connections(w: Writer, cfg: ProcessConfig) -> dict:
    """The output topics, in the order a pair's messages are written."""
    ts = typestore()
    # the node's publisher QoS (reliable, keep last 10): `play` then offers what the node offers
    qos = [bag_qos(reliable=True, depth=10)]
    out_conn = w.add_connection(
        cfg.topics.disparity, DISPARITY_TYPE, typestore=ts, offered_qos_profiles=qos
    )
    conf_conn = (
        w.add_connection(cfg.topics.confidence, IMAGE_TYPE, typestore=ts, offered_qos_profiles=qos)
        if cfg.confidence
        else None
    )
    depth_conn = (
        w.add_connection(cfg.topics.depth, IMAGE_TYPE, typestore=ts, offered_qos_profiles=qos)
        if cfg.depth
        else None
    )
    points_conn = (
        w.add_connection(cfg.topics.points, POINTS_TYPE, typestore=ts, offered_qos_profiles=qos)
        if cfg.points
        else None
    )
    return {c.topic: c for c in (out_conn, conf_conn, depth_conn, points_conn) if c is not None}


def _durable(w: Writer) -> None:
    """Every message written so far survives a kill: rosbags commits sqlite3 only at close and
    buffers an mcap chunk of up to 1 MiB, so commit / close the chunk after each pair (rosbags'
    internals: test_bag_resume kills runs to check that this still holds)."""
    st = w.storage
    if hasattr(st, "conn"):  # Sqlite3Writer
        st.conn.commit()
    else:  # McapWriter
        if st.chunk.bio.tell():
            st.close_chunk()
        st.bio.flush()


class _WriteFailed(RuntimeError):
    """The output could not be written (a full disk...)."""


def _write_disparities(
    reader,
    inputs: BagInputs,
    w: Writer,
    cfg: ProcessConfig,
    matcher,
    report: ProcessReport,
    conns: dict,
    skip: set,
) -> None:
    """Every pair not in ``skip`` (bag times of pairs kept from an interrupted run) computed and
    written, durably pair by pair."""
    # the node's synchroniser; unlike the node, every pair it yields is computed (no stale drop)
    sync = PairSynchronizer(cfg.params.sync_config())
    cache = RectifyCache(4)
    period = cfg.params.calibration_check_period
    with tqdm(
        total=report.left_images if cfg.time_range is None else None,
        unit="frame",
        desc="disparity",
        disable=None if cfg.progress else True,
    ) as bar:
        pairs = iter_pairs(reader, inputs, sync, bar, report, cfg.time_range)
        for bag_ts, lmsg, rmsg, stamp in pairs:
            if bag_ts in skip:
                report.written += 1
                continue
            li, ri = _infos(inputs, stamp, report)
            calib = Calibration.from_infos(li, ri)
            try:
                if cfg.params.rectify:  # the node's rule: no camera_info pair, no rectification
                    lmsg, rmsg = rectify_pair(lmsg, rmsg, li, ri, cache)
                dmsg, conf = compute_disparity_msg(
                    matcher, lmsg, rmsg, calib, cfg.params, cfg.confidence
                )
            except ValueError as exc:  # ImageConversionError and the matcher's own input checks
                kind = "image" if isinstance(exc, ImageConversionError) else "input"
                report.skipped[f"{kind}: {exc}"] += 1
                report.errors.append(f"pair {report.written + 1} (stamp {stamp} ns): {exc}")
                continue
            try:
                # the picture first: a pair in the bag is skipped by --resume, so its PNG must
                # already exist
                if cfg.png_dir is not None:
                    _write_png(cfg.png_dir, report.written, stamp, dmsg)
                _write_pair(w, cfg, report, bag_ts, lmsg, dmsg, conf, calib, conns)
            except (OSError, sqlite3.Error, WriterError) as exc:
                raise _WriteFailed(f"pair {report.written + 1} (stamp {stamp} ns): {exc}") from exc
            if cfg.calibration_report and period and report.written % period == 0:
                # the node's schedule: the first pair, then every period-th
                report.calib_dy.append(
                    calib_health.match_dy(
                        image_to_numpy(lmsg), image_to_numpy(rmsg), cfg.params.max_disparity
                    )
                )
                report.calib_checks += 1
            report.written += 1
    pend = sync.pending()
    report.unpaired = sync.dropped + pend["left"] + pend["right"]


def _write_pair(w, cfg, report, bag_ts, lmsg, dmsg, conf, calib, conns) -> None:
    """One pair's messages, then made durable."""
    t = cfg.topics
    out_conn, conf_conn = conns[t.disparity], conns.get(t.confidence)
    depth_conn, points_conn = conns.get(t.depth), conns.get(t.points)
    w.write(out_conn, bag_ts, serialize_message(dmsg))
    if conf is not None:
        w.write(conf_conn, bag_ts, serialize_message(conf))
    # the node's points_every_n: the pair's index among those written (resumed ones included)
    points = cfg.points and cloud_due(report.written, cfg.params)
    if cfg.depth or points:
        # the node's rule: nothing 3D without a usable camera_info pair
        if calib.geometry is None:
            report.no_geometry += 1
        else:
            depth, cloud = compute_3d_msgs(
                dmsg, lmsg, calib.geometry, cfg.params, cfg.depth, points
            )
            if depth is not None:
                w.write(depth_conn, bag_ts, serialize_message(depth))
                report.depth_written += 1
            if cloud is not None:
                w.write(points_conn, bag_ts, serialize_message(cloud))
                report.points_written += 1
    _durable(w)


def _open_reader(path: Path):
    """rosbags' Reader; for a storage file it refuses whole (cut short: no index, no summary), the
    salvage reader, which reads up to the damage."""
    try:
        reader = Reader(path)
        reader.open()
        return reader
    except (ReaderError, FileNotFoundError) as exc:
        first = exc
    try:
        salvage = SalvageReader(path)
        salvage.open()
    except (OSError, sqlite3.Error) as exc:
        raise BagError(f"cannot read {path}: {first}") from exc
    return salvage


def process_bag(cfg: ProcessConfig, matcher=None) -> ProcessReport:
    """Every synchronised pair of ``cfg.input`` -> DisparityImage in a new bag ``cfg.output``.
    Raises BagError for unusable input (nothing computed: the output is removed) and for an output
    that cannot be written (the pairs written so far stay, to be finished with ``resume``).  Frames
    refused and input damage are named in ``report.errors``; the output then holds every pair
    that could be computed.  ``matcher``: one loaded by ``load_matcher(cfg.params)`` to reuse
    over many bags (weights and kernels loaded once, bag/fleet.py); None loads it here."""
    problem = check_params(cfg.params)  # the node's own parameter rules
    if problem:
        raise BagError(f"invalid parameters: {problem}")
    resuming = _check_paths(cfg.input, cfg.output, cfg.resume)
    if cfg.png_dir is not None:
        try:  # before any pair is computed
            cfg.png_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise BagError(f"cannot create the PNG folder {cfg.png_dir}: {exc}") from exc
    storage = cfg.storage or bag_storage(cfg.input)
    if storage not in STORAGES:
        raise BagError(f"storage must be one of {sorted(STORAGES)}, got {storage!r}")
    report = ProcessReport(storage=storage)
    reader = _open_reader(cfg.input)
    keep = opened = False
    try:
        inputs = open_inputs(reader, cfg.topics, report)
        if cfg.time_range is None:  # a part counts its own as it reads them
            report.left_images = reader.topics[inputs.left.topic].msgcount
        matcher = matcher if matcher is not None else load_matcher(cfg.params)
        kept = _recover(cfg, storage) if resuming else []
        writer = Writer(cfg.output, version=BAG_VERSION, storage_plugin=STORAGES[storage])
        writer.open()
        opened = True
        (cfg.output / SIDECAR).write_text(json.dumps(_settings(cfg, storage)))
        conns = _connections(writer, cfg)
        for topic, ts, raw in kept:
            writer.write(conns[topic], ts, raw)
        _durable(writer)
        shutil.rmtree(_interrupted(cfg.output), ignore_errors=True)  # all it held is in cfg.output
        skip = {ts for topic, ts, _ in kept if topic == cfg.topics.disparity}
        report.resumed = len(skip)
        keep = bool(skip)
        try:
            _write_disparities(reader, inputs, writer, cfg, matcher, report, conns, skip)
        except _WriteFailed as exc:
            keep = True  # the pairs before it are durable: --resume finishes the bag
            raise BagError(
                f"cannot write {cfg.output} at {exc}; the {report.written} pair(s) before it are "
                "kept: make room and rerun the same command with --resume"
            ) from exc
        writer.close()
        (cfg.output / SIDECAR).unlink()
        damage = getattr(reader, "damage", None)
        if damage:
            report.errors.insert(0, f"input bag {cfg.input} is damaged: {damage}")
        if report.written == 0:
            why = (
                "; ".join(report.errors or report.skipped)
                if report.errors or report.skipped
                else "no left/right pair with matching stamps"
            )
            raise BagError(f"no disparity image could be computed ({why})")
        keep = True
        return report
    except (ReaderError, WriterError) as exc:
        raise BagError(str(exc)) from exc
    finally:
        reader.close()
        if opened and not keep:
            shutil.rmtree(cfg.output, ignore_errors=True)  # never leave a half-written bag behind


def bag_span(bag: Path, topics: BagTopics) -> tuple[int, int, int] | None:
    """(left images, first bag time, last bag time) from a bag's metadata (nothing is read);
    None for a bag rosbags cannot open or whose left topic is missing (process names why)."""
    try:
        with Reader(bag) as r:
            conn = _topic_connection(r, topics.left_image, (IMAGE_TYPE, COMPRESSED_TYPE), True)
            return r.topics[conn.topic].msgcount, r.start_time, r.end_time
    except (ReaderError, BagError, OSError, KeyError):
        return None


def split_ranges(span: tuple[int, int, int], max_frames: int) -> list[tuple[int, int]] | None:
    """Bag-time ranges [start, stop) that cut a bag of ``span`` (bag_span) with more than
    ``max_frames`` left images into parts of about that many, evenly over its time span; None
    for a bag of at most ``max_frames``."""
    count, start, end = span
    parts = -(-count // max_frames)
    if parts < 2:
        return None
    cuts = [start + (end + 1 - start) * i // parts for i in range(parts + 1)]
    return list(zip(cuts[:-1], cuts[1:]))


def merge_parts(cfg: ProcessConfig, parts: list[Path]) -> int:
    """The complete outputs of a split bag's parts (``cfg`` with each part's ``time_range``, in
    bag-time order) -> ``cfg.output``, exactly what process_bag writes for the whole bag: the
    same connections, the pairs in bag-time order and a pair's messages in process_bag's order.
    A partial ``cfg.output`` (a merge that was killed) is written again; returns the disparity
    images written."""
    for part in parts:
        if output_state(part) != "complete":
            raise BagError(f"cannot merge {cfg.output}: its part {part} is not complete")
    state = output_state(cfg.output)
    if state == "complete":
        raise BagError(f"refusing to overwrite existing {cfg.output}; choose a new output path")
    if state == "partial":
        shutil.rmtree(_interrupted(cfg.output), ignore_errors=True)
        shutil.rmtree(cfg.output)
    storage = cfg.storage or bag_storage(cfg.input)
    writer = Writer(cfg.output, version=BAG_VERSION, storage_plugin=STORAGES[storage])
    try:
        writer.open()
        (cfg.output / SIDECAR).write_text(json.dumps(_settings(cfg, storage)))
        conns = _connections(writer, cfg)
        rank = {topic: i for i, topic in enumerate(conns)}
        written = 0
        for part in parts:
            with Reader(part) as r:
                for ts, group in _by_time(r.messages()):
                    for topic, raw in sorted(group, key=lambda m: rank[m[0]]):
                        writer.write(conns[topic], ts, raw)
                        written += topic == cfg.topics.disparity
        writer.close()
    except (ReaderError, WriterError, OSError, sqlite3.Error) as exc:
        raise BagError(f"cannot merge the parts of {cfg.output}: {exc}") from exc
    (cfg.output / SIDECAR).unlink()
    return written


def _by_time(messages) -> Iterator[tuple[int, list[tuple[str, bytes]]]]:
    """(bag time, [(topic, raw)]) for each run of messages at one bag time: one pair's."""
    ts, group = None, []
    for conn, t, raw in messages:
        if t != ts and group:
            yield ts, group
            group = []
        ts = t
        group.append((conn.topic, raw))
    if group:
        yield ts, group


def output_payloads(path: Path) -> list[tuple]:
    """(topic, bag time, pixels or points, the other fields) of every message of an output bag,
    in the reader's order: what two runs of the same computation must share (their CDR bytes also
    hold alignment padding, which differs from run to run)."""
    out = []
    with Reader(path) as r:
        for c, ts, raw in r.messages():
            if c.msgtype == DISPARITY_TYPE:
                m = deserialize_message(bytes(raw), DisparityImage)
                rest = (m.header, m.image.header, m.image.encoding, m.f, m.t)
                rest += (m.min_disparity, m.max_disparity, m.delta_d)
                out.append((c.topic, ts, bytes(m.image.data), rest))
            elif c.msgtype == POINTS_TYPE:
                m = deserialize_message(bytes(raw), PointCloud2)
                rest = (m.header, m.height, m.width, m.fields, m.point_step, m.is_dense)
                out.append((c.topic, ts, bytes(m.data), rest))
            else:  # depth and confidence images
                m = deserialize_message(bytes(raw), Image)
                out.append((c.topic, ts, bytes(m.data), (m.header, m.encoding, m.step)))
    return out

"""``stereowide-bag play``: every message of a bag on its topic, paced by bag time, optionally
with /clock - a replacement for ``ros2 bag play`` where no ros2 CLI is installed, with rosbag2's
playback QoS."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import rclpy
from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import Qos, QosDurability, QosReliability
from rosbags.rosbag2 import Reader, ReaderError
from rosgraph_msgs.msg import Clock

from ..pipeline.flags import flag, nonneg_float
from .io import COMPRESSED_TYPE, IMAGE_TYPE, PLAYBACK_DEPTH, BagError, ros_message_type


@dataclass(frozen=True)
class PlayConfig:
    """A playback; the fields from ``rate`` to ``topics`` are also ``stereowide-bag play``'s
    flags (cli/bag.py)."""

    bag: Path
    rate: float = flag(1.0, "playback speed factor (default 1.0)", type=float)
    clock: bool = flag(
        False, "publish bag time on /clock (for use_sim_time nodes)", action="store_true"
    )
    clock_hz: float = flag(40.0, "/clock publish rate, Hz of wall time (default 40)", type=float)
    delay_s: float = flag(
        0.0,
        "wall seconds to wait (publishing /clock at the start time) before the first message",
        flag="--delay",
        type=nonneg_float,
        metavar="S",
    )
    wait_for_subscribers: int = flag(
        0,
        "before playing, wait until every image topic has at least N subscriptions",
        type=int,
        metavar="N",
    )
    wait_timeout_s: float = flag(
        15.0,
        "give up waiting for subscribers after S seconds (exit code 2; default 15)",
        flag="--wait-timeout",
        type=nonneg_float,
        metavar="S",
    )
    topics: tuple[str, ...] = flag(  # empty: all
        (),
        "play only these topics (default all)",
        parse=tuple,
        nargs="+",
        metavar="TOPIC",
    )
    ack_timeout_s: float = 5.0


def playback_qos(offered: Sequence[Qos]):
    """rosbag2's choice (Rosbag2QoS::adapt_offer_to_recorded_offers): the recorded publishers'
    offer when they all agree on reliability/durability (history reset to keep last 10), else its
    default rclcpp::QoS(10) = reliable, volatile, keep last 10."""
    rel = {o.reliability for o in offered}
    dur = {o.durability for o in offered}
    q = QoSProfile(
        depth=PLAYBACK_DEPTH,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )
    if len(rel) == 1 and len(dur) == 1:
        r, d = rel.pop(), dur.pop()
        if r == QosReliability.BEST_EFFORT:
            q.reliability = ReliabilityPolicy.BEST_EFFORT
        if d == QosDurability.TRANSIENT_LOCAL:
            q.durability = DurabilityPolicy.TRANSIENT_LOCAL
    return q


def _wait_subscribers(pubs: dict[str, object], n: int, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while True:
        short = {
            t: p.get_subscription_count()
            for t, p in pubs.items()
            if p.get_subscription_count() < n
        }
        if not short:
            return
        if time.monotonic() > end:
            raise BagError(
                f"after {timeout_s:g} s still waiting for {n} subscriber(s) on: "
                + ", ".join(f"{t} ({k})" for t, k in short.items())
            )
        time.sleep(0.05)


@dataclass
class _BagTime:
    """Bag time as a function of wall time: ``start_ns`` is played at wall ``t0`` (monotonic), then
    time runs at ``rate``; it stops at the bag's end (rosbag2 does not run the clock past it either
    while the player waits for acknowledgements)."""

    start_ns: int
    end_ns: int
    rate: float
    t0: float = 0.0

    def due(self, stamp_ns: int) -> float:
        return self.t0 + (stamp_ns - self.start_ns) / 1e9 / self.rate

    def now_ns(self) -> int:
        elapsed = max(0.0, time.monotonic() - self.t0)
        return min(self.end_ns, self.start_ns + int(elapsed * self.rate * 1e9))


class _ClockThread(threading.Thread):
    """Publishes bag time on /clock at a fixed wall rate, as rosbag2's --clock timer does."""

    def __init__(self, pub, bag_time: _BagTime, hz: float) -> None:
        super().__init__(name="bag-clock", daemon=True)
        self.pub, self.bag_time, self.period = pub, bag_time, 1.0 / hz
        self.stop_event = threading.Event()

    def publish_now(self) -> None:
        m = Clock()
        m.clock.sec, m.clock.nanosec = divmod(self.bag_time.now_ns(), 10**9)
        self.pub.publish(m)

    def run(self) -> None:
        while not self.stop_event.is_set():
            self.publish_now()
            self.stop_event.wait(self.period)


def play_bag(cfg: PlayConfig, context=None) -> int:
    """Publish every selected message of ``cfg.bag``; returns the number published.  Needs an
    initialised rclpy ``context`` (default context if None)."""
    if cfg.rate <= 0 or cfg.clock_hz <= 0:
        raise BagError("--rate and --clock-hz must be > 0")
    try:
        reader = Reader(cfg.bag)
        reader.open()
    except (ReaderError, FileNotFoundError) as exc:
        raise BagError(f"cannot read {cfg.bag}: {exc}") from exc
    node = rclpy.create_node("stereowide_bag_player", context=context)
    clock_thread = None
    try:
        present = {c.topic for c in reader.connections}
        unknown = [t for t in cfg.topics if t not in present]
        if unknown:
            raise BagError(
                f"topic(s) {', '.join(unknown)} not in the bag; topics present: "
                f"{', '.join(sorted(present))}"
            )
        conns = [c for c in reader.connections if not cfg.topics or c.topic in cfg.topics]
        pubs: dict[str, object] = {}
        for topic in sorted({c.topic for c in conns}):
            group = [c for c in conns if c.topic == topic]
            offered = [q for c in group for q in c.ext.offered_qos_profiles]
            pubs[topic] = node.create_publisher(
                ros_message_type(group[0].msgtype), topic, playback_qos(offered)
            )
        # rosbags' end_time is one past the last message
        bag_time = _BagTime(
            reader.start_time, max(reader.start_time, reader.end_time - 1), cfg.rate
        )
        if cfg.clock:
            # rclcpp::ClockQoS, what rosbag2 uses for /clock: best effort, keep last 1 (rclpy's
            # TimeSource subscribes with the same profile)
            clock_qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
            clock_pub = node.create_publisher(Clock, "/clock", clock_qos)
            clock_thread = _ClockThread(clock_pub, bag_time, cfg.clock_hz)
        if cfg.wait_for_subscribers > 0:
            images = {
                t: p
                for t, p in pubs.items()
                if any(c.msgtype in (IMAGE_TYPE, COMPRESSED_TYPE) for c in conns if c.topic == t)
            }
            _wait_subscribers(images or pubs, cfg.wait_for_subscribers, cfg.wait_timeout_s)
        bag_time.t0 = time.monotonic() + cfg.delay_s
        if clock_thread is not None:
            clock_thread.start()
        n = 0
        for conn, ts, raw in reader.messages(conns):
            wait = bag_time.due(ts) - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            pubs[conn.topic].publish(bytes(raw))
            n += 1
        # reliable subscribers may still be receiving: give them their data before the publishers
        # go
        for p in pubs.values():
            p.wait_for_all_acked(Duration(seconds=cfg.ack_timeout_s))
        return n
    finally:
        if clock_thread is not None and clock_thread.is_alive():
            clock_thread.stop_event.set()
            clock_thread.join()
        node.destroy_node()
        reader.close()

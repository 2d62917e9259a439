"""Stereo pair matching by stamp (message_filters is not installable here): exact stamps by
default, message_filters' ApproximateTime policy on request, bounded queues, counted drops.  Pure
Python: it sees (stamp in ns, item) and knows nothing of ROS."""

from __future__ import annotations

import bisect

import threading
from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import Any, Generic, Sequence, TypeVar

T = TypeVar("T")

SIDES = ("left", "right")


@dataclass(frozen=True)
class SyncConfig:
    approximate: bool = False
    tolerance_ns: int = 0  # approximate only: the largest interval (max - min stamp) of a pair
    queue_size: int = 5

    def __post_init__(self) -> None:
        if self.queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {self.queue_size}")
        if self.tolerance_ns < 0:
            raise ValueError(f"tolerance must be >= 0, got {self.tolerance_ns} ns")


class ApproximateTimeSync:
    """message_filters' ``sync_policies::ApproximateTime`` for ``n`` topics, the same algorithm
    (ROS 2 message_filters, approximate_time.hpp) on integer nanosecond stamps.

    Each topic has a queue; once every queue holds a message, the set made of the queues' heads is
    a candidate whose size is the interval between its oldest and newest stamp.  The topic of the
    newest head is the *pivot*; the policy keeps moving the oldest head aside, replacing the
    candidate whenever a smaller interval (age-penalised: newer sets must be smaller by
    ``age_penalty``) appears, and emits the candidate once no later message can beat it: when the
    pivot's own message is the oldest head, when the interval [candidate start, pivot] is already
    smaller than what any newer set must span, or (with per-topic lower bounds on the message
    period) when even optimistic "virtual" future messages cannot beat it.  Consequently a set is
    usually emitted when a later message arrives, not when its last member does.

    * ``queue_size``: messages kept per topic (queued + set aside); the oldest is dropped beyond
      it,
      and a topic that dropped a message cannot become pivot until the others caught up.
    * ``max_interval_ns`` (``setMaxIntervalDuration``): sets spanning more are never emitted.
    * ``lower_bounds_ns`` (``setInterMessageLowerBound``): known minimum period per topic, 0 =
      none.
    * Every message is emitted at most once; messages older than an emitted or a better set are
      discarded (counted in ``dropped``).
    """

    def __init__(
        self,
        n: int,
        queue_size: int,
        max_interval_ns: int | None = None,
        age_penalty: float = 0.1,
        lower_bounds_ns: Sequence[int] | None = None,
    ) -> None:
        if n < 2 or queue_size < 1:
            raise ValueError(f"need n >= 2 topics and queue_size >= 1, got {n}, {queue_size}")
        if age_penalty < 0 or (max_interval_ns is not None and max_interval_ns < 0):
            raise ValueError("age_penalty and max_interval must be >= 0")
        self.n, self.queue_size = n, queue_size
        self.max_interval_ns = max_interval_ns
        self.age_penalty = age_penalty
        self.lower_bounds_ns = list(lower_bounds_ns) if lower_bounds_ns is not None else [0] * n
        if len(self.lower_bounds_ns) != n or min(self.lower_bounds_ns) < 0:
            raise ValueError("lower_bounds_ns: one value >= 0 per topic")
        self._q: list[deque[tuple[int, Any]]] = [deque() for _ in range(n)]
        self._past: list[list[tuple[int, Any]]] = [[] for _ in range(n)]
        self._candidate: tuple[tuple[int, Any], ...] | None = None
        self._pivot: int | None = None
        self._pivot_time = self._cand_start = self._cand_end = 0
        self._has_dropped = [False] * n
        self.added = 0
        self.emitted = 0  # sets
        # messages older than their topic's previous one (message_filters warns)
        self.out_of_order = 0
        self._last_stamp: list[int | None] = [None] * n

    # -------------------------------------------------------------------- public
    def add(self, i: int, stamp_ns: int, item: Any) -> list[tuple[tuple[int, Any], ...]]:
        """Queue ``item`` on topic ``i``; returns the sets emitted (oldest first), each a tuple of
        (stamp, item) per topic."""
        out: list[tuple[tuple[int, Any], ...]] = []
        self.added += 1
        if self._last_stamp[i] is not None and stamp_ns < self._last_stamp[i]:
            self.out_of_order += 1
        self._last_stamp[i] = stamp_ns
        q = self._q[i]
        q.append((int(stamp_ns), item))
        if len(q) == 1 and all(self._q):
            self._process(out)
        if len(q) + len(self._past[i]) > self.queue_size:
            # cancel the candidate search, drop the oldest message of this topic
            self._recover_all()
            q.popleft()
            self._has_dropped[i] = True
            if self._pivot is not None:
                self._candidate, self._pivot = None, None
                self._process(out)
        return out

    def flush(self) -> list[tuple[tuple[int, Any], ...]]:
        """End of input (a bag's end): no later message can beat the current candidate, so emit it,
        then whatever the remaining messages still make."""
        out: list[tuple[tuple[int, Any], ...]] = []
        while self._pivot is not None:
            self._publish(out)
            self._process(out)
        return out

    def held(self) -> list[int]:
        """Messages kept per topic (queued + set aside)."""
        return [len(q) + len(p) for q, p in zip(self._q, self._past)]

    @property
    def dropped(self) -> int:
        """Messages discarded without being emitted (every message is emitted, held or dropped)."""
        return self.added - self.n * self.emitted - sum(self.held())

    # -------------------------------------------------------------------- the policy
    def _age(self, dt: int) -> int:
        return int(dt * (1.0 + self.age_penalty))  # rclcpp::Duration * double truncates to ns

    def _boundaries(self, times: list[int]) -> tuple[int, int, int, int]:
        """(start index, start time, end index, end time): the first oldest and the last newest."""
        s = e = 0
        for k in range(1, len(times)):
            if times[k] < times[s]:
                s = k
            if times[k] >= times[e]:
                e = k
        return s, times[s], e, times[e]

    def _virtual_times(self) -> list[int]:
        times = []
        for k in range(self.n):
            if self._q[k]:
                times.append(self._q[k][0][0])
            else:  # the earliest a next message can be: past the last one by the period bound
                times.append(max(self._past[k][-1][0] + self.lower_bounds_ns[k], self._pivot_time))
        return times

    def _delete_front(self, k: int) -> None:
        self._q[k].popleft()

    def _move_front_to_past(self, k: int) -> None:
        self._past[k].append(self._q[k].popleft())

    def _make_candidate(self, start: int, end: int) -> None:
        self._candidate = tuple(q[0] for q in self._q)
        for p in self._past:
            p.clear()  # older than the new candidate: never usable again
        self._cand_start, self._cand_end = start, end

    def _recover(self, k: int, count: int | None = None) -> None:
        p, q = self._past[k], self._q[k]
        count = len(p) if count is None else count
        for _ in range(count):
            q.appendleft(p.pop())

    def _recover_all(self) -> None:
        for k in range(self.n):
            self._recover(k)

    def _publish(self, out: list) -> None:
        out.append(self._candidate)
        self.emitted += 1
        self._candidate, self._pivot = None, None
        for k in range(self.n):  # put the set-aside messages back, minus the emitted one
            self._recover(k)
            self._q[k].popleft()

    def _process(self, out: list) -> None:
        while all(self._q):
            s, start, e, end = self._boundaries([q[0][0] for q in self._q])
            for k in range(self.n):
                if k != e:
                    # no dropped message could have been better than the ones we have
                    self._has_dropped[k] = False
            if self._pivot is None:
                if self.max_interval_ns is not None and end - start > self.max_interval_ns:
                    self._delete_front(s)  # too wide to be a candidate
                    continue
                if self._has_dropped[e]:
                    self._delete_front(s)  # a topic that dropped messages is no good pivot
                    continue
                self._make_candidate(start, end)
                self._pivot, self._pivot_time = e, end
                self._move_front_to_past(s)
            else:
                if self._age(end - self._cand_end) >= start - self._cand_start:
                    self._move_front_to_past(s)  # not better
                else:
                    self._make_candidate(start, end)  # better; same pivot
                    self._move_front_to_past(s)
            if s == self._pivot:
                self._publish(out)  # every candidate for this pivot was seen
            elif self._age(end - self._cand_end) >= self._pivot_time - self._cand_start:
                self._publish(out)  # any later set must span [pivot, end]: already too big
            elif not all(self._q):
                self._virtual_search(out)

    def _virtual_search(self, out: list) -> None:
        """Try to prove optimality with the period bounds (optimistic next messages)."""
        moves = [0] * self.n
        while True:
            s, start, _, end = self._boundaries(self._virtual_times())
            if self._age(end - self._cand_end) >= self._pivot_time - self._cand_start:
                self._publish(out)  # proved optimal (the publish undoes the virtual moves)
                return
            if self._age(end - self._cand_end) < start - self._cand_start:
                for k in range(self.n):  # an optimistic future set would be better: undo, wait
                    self._recover(k, moves[k])
                return
            self._move_front_to_past(s)
            moves[s] += 1


class PairSynchronizer(Generic[T]):
    """Feed ``add('left'|'right', stamp_ns, item)``; it returns the list of matched
    (left, right, left stamp) it completes, usually empty or one.

    Exact (default): a pair needs equal stamps; unmatched messages wait in per-side queues of
    ``queue_size``, the oldest is dropped (and counted) when a queue is full, and everything older
    than a match is dropped too.  Approximate: message_filters' ApproximateTime policy
    (:class:`ApproximateTimeSync`) with ``queue_size`` and ``tolerance_ns`` as its max interval
    duration; a pair is then usually emitted when a later image arrives."""

    def __init__(self, config: SyncConfig) -> None:
        self.config = config
        self._q: dict[str, OrderedDict[int, T]] = {"left": OrderedDict(), "right": OrderedDict()}
        self._dropped = 0
        self._lock = threading.Lock()
        self._approx = (
            ApproximateTimeSync(2, config.queue_size, config.tolerance_ns)
            if config.approximate
            else None
        )

    @property
    def dropped(self) -> int:
        """Images discarded without being paired."""
        return self._approx.dropped if self._approx is not None else self._dropped

    def add(self, side: str, stamp_ns: int, item: T) -> list[tuple[T, T, int]]:
        if side not in self._q:
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        with self._lock:
            if self._approx is not None:
                return [self._pair(s) for s in self._approx.add(SIDES.index(side), stamp_ns, item)]
            pair = self._add_exact(side, stamp_ns, item)
            return [] if pair is None else [pair]

    def flush(self) -> list[tuple[T, T, int]]:
        """End of input: the approximate policy's pending best pair (exact sync holds none)."""
        with self._lock:
            return (
                [self._pair(s) for s in self._approx.flush()] if self._approx is not None else []
            )

    @staticmethod
    def _pair(s) -> tuple[T, T, int]:
        (lstamp, left), (_, right) = s
        return left, right, lstamp

    def _add_exact(self, side: str, stamp_ns: int, item: T) -> tuple[T, T, int] | None:
        other = "right" if side == "left" else "left"
        match = stamp_ns if stamp_ns in self._q[other] else None
        if match is None:
            q = self._q[side]
            if stamp_ns in q:
                self._dropped += 1  # a duplicate stamp replaces the earlier message
                del q[stamp_ns]
            q[stamp_ns] = item
            while len(q) > self.config.queue_size:
                q.popitem(last=False)
                self._dropped += 1
            return None
        other_item = self._q[other].pop(match)
        # everything at or before the matched stamps can no longer pair with anything newer
        self._prune(self._q[other], match)
        self._prune(self._q[side], stamp_ns)
        left, right = (item, other_item) if side == "left" else (other_item, item)
        return left, right, stamp_ns

    def _prune(self, q: OrderedDict[int, T], stamp: int) -> None:
        for s in [s for s in q if s <= stamp]:
            del q[s]
            self._dropped += 1

    def pending(self) -> dict[str, int]:
        with self._lock:
            if self._approx is not None:
                return dict(zip(SIDES, self._approx.held()))
            return {k: len(v) for k, v in self._q.items()}


class StampCache(Generic[T]):
    """Items by stamp (camera_info): the exact stamp if present, else the nearest one (the earlier
    on a tie).  The node keeps the last ``size``; ``size=None`` keeps all (a bag tool indexing a
    whole recording, where an info recorded after its image counts too)."""

    def __init__(self, size: int | None = 10) -> None:
        self._d: OrderedDict[int, Any] = OrderedDict()
        self._sorted: list[int] | None = None
        self.size = size
        self._lock = threading.Lock()
        self._added = threading.Condition(self._lock)
        self._newest: int | None = None

    def add(self, stamp_ns: int, item: T) -> None:
        with self._lock:
            self._d[stamp_ns] = item
            self._d.move_to_end(stamp_ns)
            while self.size is not None and len(self._d) > self.size:
                self._d.popitem(last=False)
            self._sorted = None
            self._newest = stamp_ns if self._newest is None else max(self._newest, stamp_ns)
            self._added.notify_all()

    def wait_for(self, stamp_ns: int, timeout: float) -> bool:
        """Wait (at most ``timeout`` s) until an item stamped ``stamp_ns`` or later is in; True
        when one is.  Another thread's ``add`` ends the wait."""
        with self._lock:
            return self._added.wait_for(
                lambda: self._newest is not None and self._newest >= stamp_ns, timeout
            )

    def __len__(self) -> int:
        return len(self._d)

    def get(self, stamp_ns: int) -> tuple[T | None, bool]:
        """(item, exact) - nearest in time when no exact match; (None, False) when empty."""
        with self._lock:
            if stamp_ns in self._d:
                return self._d[stamp_ns], True
            if not self._d:
                return None, False
            if self._sorted is None:
                self._sorted = sorted(self._d)
            i = bisect.bisect_left(self._sorted, stamp_ns)
            near = self._sorted[max(0, i - 1) : i + 1]
            return self._d[min(near, key=lambda k: abs(k - stamp_ns))], False

"""Stereo pair matching by stamp (message_filters is not installable here): exact stamps by
default, approximate within a tolerance on request, bounded queues, counted drops.  Pure Python:
it sees (stamp in ns, item) and knows nothing of ROS."""
from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

T = TypeVar("T")


@dataclass(frozen=True)
class SyncConfig:
    approximate: bool = False
    tolerance_ns: int = 0      # approximate only: |t_left - t_right| <= tolerance
    queue_size: int = 5

    def __post_init__(self) -> None:
        if self.queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {self.queue_size}")
        if self.tolerance_ns < 0:
            raise ValueError(f"tolerance must be >= 0, got {self.tolerance_ns} ns")


class PairSynchronizer(Generic[T]):
    """Feed ``add('left'|'right', stamp_ns, item)``; it returns the matched (left, right, stamp)
    or None.  Unmatched messages wait in per-side queues of ``queue_size``; the oldest is dropped
    (and counted) when a queue is full, and everything older than a match is dropped too."""

    def __init__(self, config: SyncConfig) -> None:
        self.config = config
        self._q: dict[str, OrderedDict[int, T]] = {"left": OrderedDict(), "right": OrderedDict()}
        self.dropped = 0
        self._lock = threading.Lock()

    def add(self, side: str, stamp_ns: int, item: T) -> tuple[T, T, int] | None:
        if side not in self._q:
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        other = "right" if side == "left" else "left"
        with self._lock:
            match = self._find(self._q[other], stamp_ns)
            if match is None:
                q = self._q[side]
                if stamp_ns in q:
                    self.dropped += 1          # a duplicate stamp replaces the earlier message
                    del q[stamp_ns]
                q[stamp_ns] = item
                while len(q) > self.config.queue_size:
                    q.popitem(last=False)
                    self.dropped += 1
                return None
            other_item = self._q[other].pop(match)
            # everything at or before the matched stamps can no longer pair with anything newer
            self._prune(self._q[other], match)
            self._prune(self._q[side], stamp_ns)
            left, right = (item, other_item) if side == "left" else (other_item, item)
            left_stamp = stamp_ns if side == "left" else match
            return left, right, left_stamp

    def _find(self, q: OrderedDict[int, T], stamp: int) -> int | None:
        if not self.config.approximate:
            return stamp if stamp in q else None
        best, best_dt = None, None
        for s in q:
            dt = abs(s - stamp)
            if dt <= self.config.tolerance_ns and (best_dt is None or dt < best_dt):
                best, best_dt = s, dt
        return best

    def _prune(self, q: OrderedDict[int, T], stamp: int) -> None:
        for s in [s for s in q if s <= stamp]:
            del q[s]
            self.dropped += 1

    def pending(self) -> dict[str, int]:
        with self._lock:
            return {k: len(v) for k, v in self._q.items()}


class StampCache(Generic[T]):
    """The last ``size`` items by stamp (camera_info): exact stamp if present, else the nearest."""

    def __init__(self, size: int = 10) -> None:
        self._d: OrderedDict[int, Any] = OrderedDict()
        self.size = size
        self._lock = threading.Lock()

    def add(self, stamp_ns: int, item: T) -> None:
        with self._lock:
            self._d[stamp_ns] = item
            self._d.move_to_end(stamp_ns)
            while len(self._d) > self.size:
                self._d.popitem(last=False)

    def get(self, stamp_ns: int) -> tuple[T | None, bool]:
        """(item, exact) - nearest in time when no exact match; (None, False) when empty."""
        with self._lock:
            if stamp_ns in self._d:
                return self._d[stamp_ns], True
            if not self._d:
                return None, False
            s = min(self._d, key=lambda k: abs(k - stamp_ns))
            return self._d[s], False

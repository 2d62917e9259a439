"""The node's health as diagnostic_msgs/DiagnosticStatus content: counters and sliding-window
rates, and the level rules.  Pure Python apart from building the message; thread-safe (the intake
and the inference thread both report)."""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Callable

OK, WARN, ERROR = 0, 1, 2
RATE_WINDOW_S = 5.0  # rates and means are over the last 5 s (or since the start, if shorter)


@dataclass
class Report:
    level: int
    message: str
    values: list[tuple[str, str]] = field(default_factory=list)

    def value(self, key: str) -> str:
        return dict(self.values)[key]


class HealthMonitor:
    """Feed it events; ``report()`` says how the node is doing.

    Levels: ERROR when images arrived in the last ``stall_s`` seconds, pairs were rejected and none
    was published (every pair rejected); WARN when images arrive but nothing was published for
    ``stall_s`` (unmatched stamps, slow or stuck inference); OK otherwise (idle included: no input
    is the camera's problem, not this node's)."""

    def __init__(self, stall_s: float = 5.0, clock: Callable[[], float] = time.monotonic) -> None:
        self.stall_s = stall_s
        self.clock = clock
        self._lock = threading.Lock()
        self.start = clock()
        self.images = Counter()  # side -> images received
        self.published = Counter()  # output -> messages published
        self.rejected = Counter()  # reason -> pairs rejected
        self.rejected_images = Counter()  # reason -> single images rejected before pairing
        self.rejected_infos = 0
        self.output_errors = Counter()  # reason -> depth / points lost after a published disparity
        self.stale = 0
        self.pairs = 0  # pairs the synchroniser produced
        self.last_model_s = float("nan")
        self.last_latency_s = float("nan")
        # each output's own rate: points_every_n and the publish_* switches make them differ
        self._events: dict[str, deque] = {
            k: deque()
            for k in ("left", "right", "disparity", "confidence", "depth", "points", "rejected")
        }
        self._model: deque[tuple[float, float]] = deque()
        self._latency: deque[tuple[float, float]] = deque()
        self._last_publish: float | None = None
        self._first_image_since_publish: float | None = None

    # ------------------------------------------------------------------ events
    def image(self, side: str) -> None:
        with self._lock:
            now = self.clock()
            self.images[side] += 1
            self._events[side].append(now)
            if self._first_image_since_publish is None:
                self._first_image_since_publish = now
            self._trim(now)

    def output(
        self, kind: str, model_s: float | None = None, latency_s: float | None = None
    ) -> None:
        with self._lock:
            now = self.clock()
            self.published[kind] += 1
            self._events[kind].append(now)
            if kind == "disparity":
                self._last_publish = now
                self._first_image_since_publish = None
            if model_s is not None:
                self.last_model_s = model_s
                self._model.append((now, model_s))
            if latency_s is not None:
                self.last_latency_s = latency_s
                self._latency.append((now, latency_s))
            self._trim(now)

    def reject(self, reason: str) -> None:
        with self._lock:
            now = self.clock()
            self.rejected[reason] += 1
            self._events["rejected"].append(now)
            self._trim(now)

    def reject_image(self, reason: str) -> None:
        """One image that never reached the synchroniser (an undecodable CompressedImage); it
        counts towards the ERROR rule like a rejected pair."""
        with self._lock:
            now = self.clock()
            self.rejected_images[reason] += 1
            self._events["rejected"].append(now)
            self._trim(now)

    def output_error(self, reason: str) -> None:
        """The pair's disparity went out but its depth / points failed: not a rejected pair."""
        with self._lock:
            self.output_errors[reason] += 1

    def reject_info(self) -> None:
        with self._lock:
            self.rejected_infos += 1

    def pair(self) -> None:
        with self._lock:
            self.pairs += 1

    def stale_pair(self, n: int = 1) -> None:
        with self._lock:
            self.stale += n

    # ------------------------------------------------------------------ report
    def _trim(self, now: float) -> None:
        keep = max(self.stall_s, RATE_WINDOW_S)
        for q in list(self._events.values()) + [self._model, self._latency]:
            while q and now - (q[0] if isinstance(q[0], float) else q[0][0]) > keep:
                q.popleft()

    def _count(self, kind: str, now: float, window: float) -> int:
        return sum(1 for t in self._events[kind] if now - t <= window)

    def report(
        self, unmatched: int = 0, info: dict[str, str] | None = None, degraded: str = ""
    ) -> Report:
        """``unmatched``: images the synchroniser discarded; ``info``: static key/values
        (device...); ``degraded``: a slow fallback in use (a kernel that could not be loaded),
        which makes an otherwise OK report WARN."""
        with self._lock:
            now = self.clock()
            self._trim(now)
            span = min(RATE_WINDOW_S, max(now - self.start, 1e-3))

            def rate(k):
                return self._count(k, now, RATE_WINDOW_S) / span

            def mean(q):
                recent = [v for t, v in q if now - t <= RATE_WINDOW_S]
                return sum(recent) / max(1, len(recent))

            arriving = self._count("left", now, self.stall_s) + self._count(
                "right", now, self.stall_s
            )
            published = self._count("disparity", now, self.stall_s)
            rejected = self._count("rejected", now, self.stall_s)
            since = now - self._last_publish if self._last_publish is not None else None
            waiting = (
                (now - self._first_image_since_publish)
                if self._first_image_since_publish is not None
                else 0.0
            )
            reasons = ", ".join(
                f"{n} x {r}" for r, n in (self.rejected + self.rejected_images).most_common()
            )
            if arriving and rejected and not published:
                level, msg = (
                    ERROR,
                    f"every pair rejected in the last {self.stall_s:g} s ({reasons})",
                )
            elif arriving and waiting >= self.stall_s:
                level, msg = (
                    WARN,
                    (
                        f"images arrive but no disparity was published for {waiting:.1f} s "
                        f"({unmatched} unmatched image(s), {self.stale} stale pair(s) so far)"
                    ),
                )
            elif not arriving:
                level, msg = (
                    OK,
                    (
                        f"idle: no images in the last {self.stall_s:g} s"
                        if self.images
                        else "waiting for images"
                    ),
                )
            else:
                level, msg = OK, f"publishing at {rate('disparity'):.2f} Hz"
            if degraded and level == OK:
                level, msg = WARN, f"{degraded}; {msg}"
            ms = lambda s: f"{s * 1e3:.1f}" if s == s else "nan"  # noqa: E731
            values = [
                ("left images received", str(self.images["left"])),
                ("right images received", str(self.images["right"])),
                ("left input rate (Hz)", f"{rate('left'):.2f}"),
                ("right input rate (Hz)", f"{rate('right'):.2f}"),
                ("pairs matched", str(self.pairs)),
                ("disparity published", str(self.published["disparity"])),
                ("output rate (Hz)", f"{rate('disparity'):.2f}"),
                ("confidence published", str(self.published["confidence"])),
                ("confidence rate (Hz)", f"{rate('confidence'):.2f}"),
                ("depth published", str(self.published["depth"])),
                ("depth rate (Hz)", f"{rate('depth'):.2f}"),
                ("points published", str(self.published["points"])),
                ("points rate (Hz)", f"{rate('points'):.2f}"),
                ("model time (ms)", ms(self.last_model_s)),
                ("model time mean (ms)", ms(mean(self._model)) if self._model else "nan"),
                ("latency (ms)", ms(self.last_latency_s)),
                ("latency mean (ms)", ms(mean(self._latency)) if self._latency else "nan"),
                ("seconds since last publish", f"{since:.1f}" if since is not None else "never"),
                ("dropped stale pairs", str(self.stale)),
                ("dropped unmatched images", str(unmatched)),
                ("rejected pairs", str(sum(self.rejected.values()))),
            ]
            values += [(f"rejected: {r}", str(n)) for r, n in sorted(self.rejected.items())]
            values.append(("rejected images", str(sum(self.rejected_images.values()))))
            values += [
                (f"rejected image: {r}", str(n)) for r, n in sorted(self.rejected_images.items())
            ]
            values.append(("rejected camera_info", str(self.rejected_infos)))
            values.append(("3D outputs failed", str(sum(self.output_errors.values()))))
            values += list((info or {}).items())
            return Report(level, msg, values)


def diagnostic_status(report: Report, name: str, hardware_id: str):
    """diagnostic_msgs/DiagnosticStatus of a report."""
    from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

    st = DiagnosticStatus()
    st.level = bytes([report.level])
    st.name, st.message, st.hardware_id = name, report.message, hardware_id
    st.values = [KeyValue(key=k, value=v) for k, v in report.values]
    return st


def diagnostic_array(report: Report, name: str, hardware_id: str, stamp):
    """diagnostic_msgs/DiagnosticArray with the one status."""
    from diagnostic_msgs.msg import DiagnosticArray

    arr = DiagnosticArray()
    arr.header.stamp = stamp
    arr.status = [diagnostic_status(report, name, hardware_id)]
    return arr

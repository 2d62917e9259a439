"""Which profile holds a frame rate on this machine: the node's ``target_rate_hz``.

A frame holds the rate when the node's work for it (the disparity and every output it publishes)
takes at most the period 1 / target.  The governor measures that on the stream itself: it starts
on the most accurate profile, times ``PROBE_FRAMES`` frames after one untimed warm-up frame (the
new weights' first frame pays page faults and kernel builds), and keeps the profile when their
median holds the period, else steps to the next faster one; a frame over ``ABORT_FACTOR`` periods
ends a probe at once, so a robot does not wait through several slow frames.  Once chosen, the
median of the last ``WINDOW`` frames is watched: another process or thermal throttling that
pushes it over the period steps down again.  It never steps back up on its own (a faster
profile's times say nothing about a slower one's; a restart measures again).  No ROS here:
the node feeds it times and applies what it says (ros/node.py).
"""

from __future__ import annotations

import statistics
from collections import deque
from dataclasses import dataclass, field

PROBE_FRAMES = 3  # timed frames per profile while choosing
WINDOW = 10  # frames watched once chosen
ABORT_FACTOR = 3.0  # a probe frame this many periods long ends the probe


@dataclass
class RateGovernor:
    target_hz: float
    order: tuple[str, ...]  # most accurate first
    profile: str = ""
    chosen: bool = False  # probing over: the profile holds (or is the fastest)
    measured_hz: float = float("nan")  # the profile's rate by the last decision's median
    _warmup: bool = True
    _times: deque = field(default_factory=lambda: deque(maxlen=WINDOW))

    def __post_init__(self) -> None:
        if not self.target_hz > 0:
            raise ValueError(f"target_hz must be > 0, got {self.target_hz}")
        if not self.order:
            raise ValueError("no profile to choose from")
        self.profile = self.profile or self.order[0]

    @property
    def period_s(self) -> float:
        return 1.0 / self.target_hz

    def holds(self) -> bool:
        return self.measured_hz >= self.target_hz

    def frame(self, seconds: float) -> str | None:
        """One frame's work took ``seconds``: the profile to switch to, or None to stay."""
        if self._warmup:
            self._warmup = False
            return None
        self._times.append(seconds)
        if not self.chosen:
            return self._probe(seconds)
        if len(self._times) < WINDOW:
            return None
        med = statistics.median(self._times)
        if med <= self.period_s:
            self.measured_hz = 1.0 / med
            return None
        return self._step_down(med)

    def _probe(self, seconds: float) -> str | None:
        if seconds > ABORT_FACTOR * self.period_s:
            return self._step_down(seconds)
        if len(self._times) < PROBE_FRAMES:
            return None
        med = statistics.median(self._times)
        if med <= self.period_s:
            self.chosen, self.measured_hz = True, 1.0 / med
            self._times.clear()
            return None
        return self._step_down(med)

    def _step_down(self, seconds: float) -> str | None:
        self.measured_hz = 1.0 / seconds
        i = self.order.index(self.profile)
        self._times.clear()
        if i + 1 == len(self.order):
            # the fastest profile does not hold the rate either: it stays, and says so
            self.chosen = True
            return None
        self.profile = self.order[i + 1]
        self._warmup = True
        return self.profile

    def describe(self) -> str:
        """For the log and /diagnostics."""
        t = f"target_rate_hz {self.target_hz:g}"
        if not self.chosen:
            return f"measuring {self.profile} against {t}"
        if self.holds():
            return f"{self.profile} holds {t} at {self.measured_hz:.1f} Hz"
        return f"{self.profile} does NOT hold {t}: {self.measured_hz:.1f} Hz"

"""stereowide-adapt's guard: when may it write a model it cannot check against ground truth?

The guard compares GT-free scores (self_score.py) of the node's output on the held-out frames,
before and after adaptation.  Whether such a comparison tells a better model from a worse one is
a measurement, not an assumption: experiments/guard_precision.py ran many adaptations on
train-split frames whose ground truth the tool never saw, and recorded each rule's decision
beside the real change of error (docs/adaptation.md, "What the guard's decisions are worth").
A rule may decide by default only if its measured precision (of the models it accepted, the
share that were really better) is at least ``REQUIRED_PRECISION`` over at least
``MIN_ACCEPTED`` accepted runs; otherwise the tool writes nothing unless ``--force`` is given.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

REQUIRED_PRECISION = 95.0  # %, of the models a default guard writes
MIN_ACCEPTED = 10  # accepted runs behind a measured precision (fewer: no evidence either way)

# higher is better for these self_score keys, lower for the photometric residual
HIGHER_IS_BETTER = {"confirmed": True, "lr_rate": True, "photo": False, "mean_conf": True}


@dataclass(frozen=True)
class GuardRule:
    """Accept when the held-out frames' ``score`` gains more than ``margin`` on their mean (and,
    with ``every_frame``, on every one of them), over at least ``min_held_out`` frames."""

    name: str
    score: str
    margin: float = 0.0
    every_frame: bool = False
    min_held_out: int = 1
    # its measurement: runs, accepted, really better among the accepted
    runs: int = 0
    accepted: int = 0
    correct: int = 0

    def __post_init__(self) -> None:
        if self.score not in HIGHER_IS_BETTER:
            raise ValueError(f"unknown score {self.score!r}; known: {sorted(HIGHER_IS_BETTER)}")

    @property
    def precision(self) -> float | None:
        """% of the accepted models that were really better (None: none accepted)."""
        return 100.0 * self.correct / self.accepted if self.accepted else None

    @property
    def trusted(self) -> bool:
        p = self.precision
        return p is not None and self.accepted >= MIN_ACCEPTED and p >= REQUIRED_PRECISION

    def gains(self, start: list[dict], after: list[dict]) -> list[float]:
        """Each held-out frame's improvement by the rule's score (positive = better)."""
        sign = 1.0 if HIGHER_IS_BETTER[self.score] else -1.0
        return [sign * (a[self.score] - s[self.score]) for s, a in zip(start, after)]

    def accepts(self, start: list[dict], after: list[dict]) -> bool:
        g = self.gains(start, after)
        if len(g) < self.min_held_out:
            return False
        return float(np.mean(g)) > self.margin and (not self.every_frame or min(g) > 0)

    def measured(self) -> str:
        """Its measurement in words."""
        if not self.runs:
            return f"{self.name}: not measured"
        p = self.precision
        return (
            f"{self.name}: accepted {self.accepted} of {self.runs} measured runs, "
            f"{self.correct} of them really better"
            + ("" if p is None else f" (precision {p:.0f} %)")
        )


# The rules experiments/guard_precision.py measured, with their counts: 22 adaptation runs on
# train-split frames, 1 of them really better (docs/adaptation.md, "What the guard's decisions
# are worth").  The first is the rule the tool used to write by.  None is trusted.
_RUNS = 22
MEASURED: tuple[GuardRule, ...] = (
    GuardRule("confirmed mean > 0", "confirmed", runs=_RUNS, accepted=3, correct=1),
    GuardRule(
        "confirmed on every frame",
        "confirmed",
        every_frame=True,
        runs=_RUNS,
        accepted=2,
        correct=1,
    ),
    GuardRule("lr_rate mean > 0", "lr_rate", runs=_RUNS, accepted=5, correct=1),
    GuardRule(
        "lr_rate on every frame", "lr_rate", every_frame=True, runs=_RUNS, accepted=3, correct=1
    ),
    GuardRule("photo mean > 0", "photo", runs=_RUNS, accepted=2, correct=0),
    GuardRule("mean_conf mean > 0", "mean_conf", runs=_RUNS, accepted=15, correct=1),
    GuardRule(
        "mean_conf mean > 0.005", "mean_conf", margin=0.005, runs=_RUNS, accepted=12, correct=1
    ),
)


def default_rule(rules: tuple[GuardRule, ...] = MEASURED) -> GuardRule | None:
    """The trusted rule that accepts most often (None: no rule earned the default)."""
    trusted = [r for r in rules if r.trusted]
    return max(trusted, key=lambda r: r.accepted) if trusted else None


def best_measured(rules: tuple[GuardRule, ...] = MEASURED) -> GuardRule | None:
    """The untrusted rule closest to trust (highest precision, then most accepted): what the
    refusal names."""
    scored = [r for r in rules if r.precision is not None]
    return max(scored, key=lambda r: (r.precision, r.accepted)) if scored else None

"""A pytest plugin (loaded by conftest.py): the test run ends with its skips grouped by reason,
and with ``STEREOWIDE_STRICT_SKIPS=1`` (``.ci/run`` sets it) a skip whose reason is not on the
allowed list below fails the run.  A skip is fine where this machine cannot run a variant (its CPU
lacks the instruction set, no qemu-user to emulate one, no GPU); a missing Python package, a
kernel that did not build or a package that is not installed would otherwise hide as a skip."""

from __future__ import annotations

import os
import re
from collections import Counter

import pytest

STRICT_ENV = "STEREOWIDE_STRICT_SKIPS"

# (why it may be skipped, the reasons that say so)
ALLOWED = (
    (
        "this CPU lacks the instruction set",
        re.compile(
            r"kernels cannot run here: (this CPU lacks|it is for )"
            r"|cannot run the avx2 variant"
            r"|no AMX-BF16 here"
            r"|the native run of the comparison needs the avx2 kernels"
            r"|^auto is [\w+]+ here: "
        ),
    ),
    ("no qemu-user (or one too old) to emulate another CPU", re.compile(r"qemu-user")),
    ("no GPU", re.compile(r"\bno (CUDA|GPU)\b|CUDA is not available")),
)


def reason_of(report: pytest.TestReport) -> str:
    """The text of a skip, without pytest's 'Skipped: ' prefix."""
    longrepr = report.longrepr
    text = longrepr[2] if isinstance(longrepr, tuple) else str(longrepr)
    return text.removeprefix("Skipped: ")


def allowed_group(reason: str) -> str | None:
    """The allowed group a skip reason falls in, None when it is in none."""
    for group, pattern in ALLOWED:
        if pattern.search(reason):
            return group
    return None


class SkipPolicy:
    def __init__(self, strict: bool):
        self.strict = strict
        self.reasons: Counter[str] = Counter()
        self.where: dict[str, str] = {}

    @pytest.hookimpl
    def pytest_runtest_logreport(self, report: pytest.TestReport) -> None:
        # an xfail is reported as skipped with `wasxfail`: it is not a skip
        if report.skipped and not hasattr(report, "wasxfail"):
            reason = reason_of(report)
            self.reasons[reason] += 1
            self.where.setdefault(reason, report.nodeid)

    def refused(self) -> list[str]:
        return [r for r in self.reasons if allowed_group(r) is None]

    @pytest.hookimpl(trylast=True)
    def pytest_sessionfinish(self, session: pytest.Session) -> None:
        if self.strict and self.refused() and session.exitstatus == pytest.ExitCode.OK:
            session.exitstatus = pytest.ExitCode.TESTS_FAILED

    @pytest.hookimpl
    def pytest_terminal_summary(self, terminalreporter) -> None:
        if not self.reasons:
            return
        tr = terminalreporter
        tr.section(f"skipped: {sum(self.reasons.values())}, by reason")
        for reason, n in self.reasons.most_common():
            group = allowed_group(reason)
            mark = f"allowed ({group})" if group else "NOT ALLOWED"
            tr.write_line(f"{n:5d}  {reason}  [{mark}]")
        refused = self.refused()
        if refused:
            verdict = "fail the run" if self.strict else "would fail it in CI"
            tr.write_line(
                f"{len(refused)} skip reason(s) outside the allowed list {verdict} "
                f"(test/skip_policy.py), e.g. {self.where[refused[0]]}",
                red=True,
            )


def pytest_configure(config: pytest.Config) -> None:
    config.pluginmanager.register(
        SkipPolicy(os.environ.get(STRICT_ENV, "") == "1"), "stereowide-skip-policy"
    )

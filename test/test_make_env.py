"""What the Makefile gives every process it starts (`make test`, `make demo`, CI through
.ci/run): DDS discovery on this machine only, and a domain of the run's own, so that two test runs
on one machine never receive each other's messages (a fixed domain did: duplicate messages failed
node tests of both runs)."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# a make file that includes the project's and prints what a recipe's process inherits
SHOW = "include Makefile\nshow-env:\n\t@echo $$ROS_DOMAIN_ID $$ROS_AUTOMATIC_DISCOVERY_RANGE\n"

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="no make on this machine")


def _show(**env: str) -> tuple[int, str]:
    # neither this run's domain nor an outer make's flags (a jobserver's pipes do not reach us)
    drop = ("MAKEFLAGS", "MFLAGS", "MAKELEVEL")
    clean = {k: v for k, v in os.environ.items() if not k.startswith("ROS_") and k not in drop}
    out = subprocess.run(
        ["make", "--no-print-directory", "-s", "-f", "-", "show-env"],
        input=SHOW,
        cwd=ROOT,
        env={**clean, **env},
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    ).stdout.split()
    return int(out[0]), out[1]


def test_each_make_run_gets_its_own_domain_on_localhost():
    seen = [_show() for _ in range(4)]
    assert all(rng == "LOCALHOST" for _, rng in seen)
    domains = [d for d, _ in seen]
    assert all(20 <= d <= 99 for d in domains), domains
    # from the pid: four runs in a row share one domain only if four pids fell on one residue
    # mod 80 (a fixed domain always does)
    assert len(set(domains)) > 1, domains


def test_a_domain_the_caller_set_is_kept():
    assert _show(ROS_DOMAIN_ID="7") == (7, "LOCALHOST")

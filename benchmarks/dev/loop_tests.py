"""Run multi-process tests again and again and count how each run ended: passed, failed or hung.

    python benchmarks/dev/loop_tests.py --runs 50 torchrun
    python benchmarks/dev/loop_tests.py --runs 20 restart soak bag-resume
    python benchmarks/dev/loop_tests.py --runs 5 test/test_sync.py::test_something

A test that fails now and then throws a whole CI run away; this counts how often.  Each run is
its own ``pytest`` process in its own session, killed as a group when it passes ``--timeout``
(pytest's own timeout would leave torchrun's ranks behind).  On a hang the stacks of every Python
process of the group are dumped with ``py-spy dump --native`` when py-spy is on the PATH (``pip
install py-spy``), so the hang can be read where it happened.  The environment keeps DDS on
loopback and gives the runs their own domain, as the test suite's conftest does.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[2]

# the multi-process tests of the suite, by a short name
NAMED = {
    "torchrun": "test/test_train.py::test_torchrun_two_processes_identical_weights",
    "restart": (
        "test/test_restart.py::test_node_killed_mid_stream_answers_again_after_each_restart"
    ),
    "soak": "test/test_reliability.py::test_soak_with_churn_60s",
    "bag-resume": "test/test_bag_resume.py::test_killed_run_resumes_to_identical_output",
}


def dump_stacks(root_pid: int) -> str:
    """py-spy's native stacks of every Python process under ``root_pid`` (empty without py-spy)."""
    spy = shutil.which("py-spy")
    if spy is None:
        return "(py-spy not on the PATH: no stacks)\n"
    try:
        procs = [psutil.Process(root_pid), *psutil.Process(root_pid).children(recursive=True)]
    except psutil.NoSuchProcess:
        return ""
    out = []
    for p in procs:
        try:
            if "python" not in p.name():
                continue
        except psutil.NoSuchProcess:
            continue
        r = subprocess.run(
            [spy, "dump", "--native", "--pid", str(p.pid)], capture_output=True, text=True
        )
        out.append(f"--- pid {p.pid}\n{r.stdout}{r.stderr}")
    return "\n".join(out)


def run_once(nodeid: str, timeout: float, env: dict[str, str], log: Path) -> tuple[str, float]:
    """One pytest run of ``nodeid``: ('passed' | 'failed' | 'skipped' | 'hung', seconds)."""
    t0 = time.monotonic()
    with log.open("w") as fh:
        p = subprocess.Popen(
            [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", nodeid],
            cwd=ROOT,
            env=env,
            stdout=fh,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        try:
            rc = p.wait(timeout)
        except subprocess.TimeoutExpired:
            fh.write("\n=== HUNG: stacks ===\n" + dump_stacks(p.pid))
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
            return "hung", time.monotonic() - t0
    # the group may hold children the test left (it must not): end them before the next run
    try:
        os.killpg(p.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    text = log.read_text()
    outcome = {0: "passed", 1: "failed"}.get(rc, f"rc {rc}")
    if rc == 0 and " passed" not in text:
        outcome = "skipped"
    return outcome, time.monotonic() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "tests",
        nargs="+",
        help=f"short names ({', '.join(NAMED)}) or pytest node ids",
    )
    ap.add_argument("--runs", type=int, default=20, help="runs of each test")
    ap.add_argument(
        "--timeout", type=float, default=400.0, help="seconds after which a run counts as hung"
    )
    ap.add_argument(
        "--logs", default="runs/loop_tests", help="folder for each run's output (kept on failure)"
    )
    args = ap.parse_args(argv)
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    env.setdefault("ROS_DOMAIN_ID", "61")
    # the installed node is found through the ament index of this interpreter's prefix, as `make
    # test` (and a sourced setup.bash) give it
    env.setdefault("AMENT_PREFIX_PATH", sys.prefix)
    logs = Path(args.logs)
    logs.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in args.tests:
        nodeid = NAMED.get(name, name)
        counts: Counter[str] = Counter()
        times = []
        for i in range(args.runs):
            log = logs / f"{name.replace('/', '_').replace(':', '_')}.{i}.log"
            outcome, secs = run_once(nodeid, args.timeout, env, log)
            counts[outcome] += 1
            times.append(secs)
            if outcome == "passed":
                log.unlink()
            print(f"{name} run {i + 1}/{args.runs}: {outcome} in {secs:.1f} s", flush=True)
        rows.append((name, counts, times))
    print(f"\n{'test':<14} {'runs':>5} {'passed':>7} {'failed':>7} {'hung':>5}  median s  other")
    bad = 0
    for name, c, t in rows:
        other = {k: v for k, v in c.items() if k not in ("passed", "failed", "hung")}
        med = sorted(t)[len(t) // 2]
        print(
            f"{name:<14} {sum(c.values()):>5} {c['passed']:>7} {c['failed']:>7} {c['hung']:>5}"
            f"  {med:8.1f}  {other or ''}"
        )
        bad += sum(c.values()) - c["passed"]
    if bad:
        print(f"logs of the runs that did not pass: {logs}/")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())

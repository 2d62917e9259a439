"""The node SIGKILLed mid-stream and started again: every restart
answers again within its first-frame time, and nothing the killed node left behind (kernel cache,
temporary files) breaks the next start.  Over real DDS, the installed node.

CI runs 2 cycles; ``STEREOWIDE_RESTART_CYCLES=5`` runs the 5 of docs/reliability.md."""

import os
import signal
import tempfile
import time
from pathlib import Path

import numpy as np

from node_harness import Driver, NodeProcess, stamp
from stereowide_ros.ros.ros_env import node_executable

CYCLES = int(os.environ.get("STEREOWIDE_RESTART_CYCLES", "2"))


def installed_kernels() -> list[Path]:
    """The kernel libraries of the package the node executable runs (its prefix's packages)."""
    prefix = Path(node_executable()).resolve().parents[2]
    return sorted(prefix.glob("lib/python3*/site-packages/stereowide_ros/model/native/lib/*.so"))


def _leftovers() -> set[str]:
    """What a node could leave in the temporary folder: private kernel folders (mkdtemp, removed
    at exit, so a SIGKILL would leave them) and node logs."""
    tmp = Path(tempfile.gettempdir())
    return {p.name for p in tmp.glob("stereowide*")}


def test_node_killed_mid_stream_answers_again_after_each_restart(weights, tmp_path):
    ns = "/restart"
    # a kernel cache of its own, so that a kill during a first-use build would show
    env = {"STEREOWIDE_CACHE": str(tmp_path / "cache")}
    params = {"weights": weights, "use_compile": False, "max_disparity": 16}
    rng = np.random.default_rng(0)
    img = (rng.random((48, 64)) * 255).astype(np.uint8)
    right = np.roll(img, -3, axis=1)
    before = _leftovers()
    drv = Driver(ns=ns)
    times = []
    sec = 10
    try:
        for cycle in range(CYCLES + 1):
            node = NodeProcess(params, ns=ns, env=env)
            t0 = time.monotonic()
            node.start()
            try:
                drv.wait_for_node(120.0, node)
                n = len(drv.received)
                # keep sending until the first answer: the time a user waits after a (re)start
                while len(drv.received) <= n:
                    sec += 1
                    drv.publish_pair(img, right, stamp(sec))
                    if not drv.wait_for(n + 1, 1.0):
                        # no answer within the second: fail at once if the node died, and after
                        # 300 s if it lives but never answers
                        assert node.alive(), f"the node died before answering:\n{node.output}"
                        assert time.monotonic() - t0 < 300, f"no answer:\n{node.output}"
                times.append(time.monotonic() - t0)
                got = drv.received[-1]
                assert got.image.width == 64 and got.max_disparity == 16.0
                if cycle < CYCLES:
                    # mid-stream: pairs in flight, then SIGKILL (no shutdown code runs)
                    for _ in range(3):
                        sec += 1
                        drv.publish_pair(img, right, stamp(sec))
                    time.sleep(0.3)
                    node.proc.send_signal(signal.SIGKILL)
                    assert node.proc.wait(30) == -signal.SIGKILL
            finally:
                node.stop()
    finally:
        drv.close()
    first, restarts = times[0], times[1:]
    assert len(restarts) == CYCLES
    # the first start may build the kernels into the fresh cache; a restart reuses everything,
    # so it answers within the first start's time (plus slack for a loaded machine)
    for t in restarts:
        assert t <= first * 1.5 + 10.0, (first, restarts)
    # the installed node runs the kernels built at install: a restart builds nothing, so the
    # kernel cache stays empty (a kill during a first-use build: the test below)
    cache = tmp_path / "cache" / "stereowide_ros"
    assert installed_kernels(), "the installed package ships no kernels (make install builds them)"
    assert not cache.exists() or not any(cache.iterdir()), sorted(cache.iterdir())
    # nor temporary folders piling up, one per killed start (the fixed per-user cache name aside)
    assert not _leftovers() - before - {f"stereowide_ros-{os.getuid()}"}
    print(
        f"first answer {first:.1f} s after start, after restarts {[round(t, 1) for t in restarts]}"
    )


def test_a_kernel_build_killed_midway_leaves_nothing_the_next_build_trips_on(tmp_path):
    """SIGKILL a first-use build while the compiler runs (its temporary file exists, the library
    does not), then build again into the same cache: the build completes and loads, and what the
    killed one left is never taken for a library."""
    import ctypes
    import shutil
    import subprocess
    import sys

    if shutil.which(os.environ.get("CC", "cc")) is None and shutil.which("gcc") is None:
        raise AssertionError("no C compiler: the kernels could not be built at install either")
    cache = tmp_path / "cache"
    env = {**os.environ, "STEREOWIDE_CACHE": str(cache)}
    code = "from stereowide_ros.model.native import loader; print(loader.build())"
    child = subprocess.Popen(
        [sys.executable, "-c", code], env=env, start_new_session=True, stdout=subprocess.PIPE
    )
    folder = cache / "stereowide_ros"
    end = time.monotonic() + 60
    while time.monotonic() < end and not list(folder.glob(".corr_kernel-*")):
        time.sleep(0.005)
    os.killpg(child.pid, signal.SIGKILL)  # the compiler too
    child.wait(30)
    left = sorted(p.name for p in folder.glob("*")) if folder.exists() else []
    assert left and all(n.startswith(".") for n in left), left  # killed before the library
    r = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stderr
    so = Path(r.stdout.strip().splitlines()[-1])
    assert so.parent == folder and not so.name.startswith(".")
    assert ctypes.CDLL(str(so)).kernel_variant()

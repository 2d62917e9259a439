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

CYCLES = int(os.environ.get("STEREOWIDE_RESTART_CYCLES", "2"))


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
                    assert drv.wait_for(n + 1, 1.0) or node.alive(), node.output
                    assert time.monotonic() - t0 < 300, f"no answer after start:\n{node.output}"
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
    # a killed node leaves no private kernel folder or partial library that the next start trips on
    cache = tmp_path / "cache" / "stereowide_ros"
    if cache.exists():
        assert not [p.name for p in cache.iterdir() if p.name.startswith(".")], "partial build"
    # nor temporary folders piling up, one per killed start (the fixed per-user cache name aside)
    assert not _leftovers() - before - {f"stereowide_ros-{os.getuid()}"}
    print(
        f"first answer {first:.1f} s after start, after restarts {[round(t, 1) for t in restarts]}"
    )

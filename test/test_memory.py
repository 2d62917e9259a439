"""The allocator setting of memory.py: freed large blocks are reused, not faulted in again."""

import os
import subprocess
import sys
import textwrap

import pytest

from stereowide_ros.cli import eval as eval_cli
from stereowide_ros.ros import node

# Allocates, fills and frees a 256 MB tensor WARMUP + CYCLES times, as frames do, and prints the
# minor page faults of the last CYCLES fills: ~65k per fill (one per 4 kB page) when each block
# went back to the OS.  With the setting, glibc was measured to place the first one to four blocks
# at new addresses (the aligned request does not fit the freed chunk yet) and to reuse freed ones
# from then on, with no faults at all: the steady state a stream of frames sees.
WARMUP, CYCLES = 6, 4
_PROBE = textwrap.dedent(f"""
    import resource, sys, threading, torch
    from stereowide_ros.model.memory import reuse_freed_memory
    applied = reuse_freed_memory() if sys.argv[1] == "1" else False
    n = 64 * 2**20
    out = []
    def frames(warmup):
        for _ in range(warmup):
            x = torch.empty(n); x.fill_(1.0); del x
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        for _ in range({CYCLES}):
            y = torch.empty(n); y.fill_(2.0); del y
        out.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    if sys.argv[2] == "thread":  # as the node's inference thread
        t = threading.Thread(target=frames, args=(2 * {WARMUP},)); t.start(); t.join()
    else:
        frames({WARMUP})
    print(applied, out[0])
""")


def _probe(apply: bool, env_extra: dict | None = None, where: str = "main") -> tuple[bool, int]:
    env = dict(os.environ, **(env_extra or {}))
    out = subprocess.run(
        [sys.executable, "-c", _PROBE, "1" if apply else "0", where],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
        check=True,
    ).stdout.split()
    return out[0] == "True", int(out[1])


def _steady(where: str = "main", tries: int = 3) -> tuple[bool, int]:
    """_probe with the setting applied, its fewest faults over up to ``tries`` processes: on a
    loaded machine a process now and then places two of its four measured fills at new addresses
    (3 of 12 probes with another process busy on both cores, 0 alone), which is not the steady
    state this checks; without the setting every fill of every process faults."""
    best = None
    for _ in range(tries):
        applied, faults = _probe(True, where=where)
        best = faults if best is None else min(best, faults)
        if not applied or best < 256 * 2**20 // 4096 // 4:
            break
    return applied, best


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc allocator setting")
def test_freed_blocks_are_reused():
    applied, faults = _steady()
    _, faults_default = _probe(False)
    assert applied
    pages = 256 * 2**20 // 4096
    assert faults_default > CYCLES * pages // 2, (
        "the probe must see glibc's mmap/munmap of large blocks by default"
    )
    assert faults < pages // 4


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc allocator setting")
def test_freed_blocks_are_reused_by_a_worker_thread_too():
    """The node infers in a worker thread: without one arena for all threads, glibc serves its
    blocks from a thread arena and every frame faults them in again (measured: all 4 fills)."""
    applied, faults = _steady(where="thread")
    assert applied
    assert faults < 256 * 2**20 // 4096 // 4


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc allocator setting")
def test_opt_out_by_environment():
    applied, faults = _probe(True, {"STEREOWIDE_MALLOC_TUNING": "0"})
    assert not applied
    assert faults > CYCLES * 256 * 2**20 // 4096 // 2


class _Stop(Exception):
    pass


def _stop(*_a, **_k):
    raise _Stop


def test_entry_points_apply_it(monkeypatch, tmp_path):
    calls = []
    monkeypatch.setattr(node, "reuse_freed_memory", lambda: calls.append("node"))
    monkeypatch.setattr(node, "apply_dds_profile", _stop)  # stop right after, before rclpy starts
    with pytest.raises(_Stop):
        node.main([])
    monkeypatch.setattr(eval_cli, "reuse_freed_memory", lambda: calls.append("eval"))
    monkeypatch.setattr(eval_cli, "run", _stop)
    with pytest.raises(_Stop):
        eval_cli.main(["--split", str(tmp_path / "split.txt"), "--out", str(tmp_path)])
    assert calls == ["node", "eval"]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc allocator setting")
@pytest.mark.parametrize("tuning", ["1", "0"])
def test_the_node_launcher_starts_the_node_with_one_malloc_arena(weights, tuning):
    """glibc reads MALLOC_ARENA_MAX only at process start: `ros2 run`'s launcher sets it (unless
    the tuning is switched off), and the node says so when it runs without it."""
    from stereowide_ros.ros.node_process import NodeProcess

    env = {"STEREOWIDE_MALLOC_TUNING": tuning}
    with NodeProcess({"weights": weights, "use_compile": False}, env=env) as node:
        assert node.wait_for_output("ready:", 60), node.output
        environ = open(f"/proc/{node.proc.pid}/environ", "rb").read().split(b"\0")
        node.stop()
    assert (b"MALLOC_ARENA_MAX=1" in environ) == (tuning == "1")
    assert "MALLOC_ARENA_MAX is not 1" not in node.output


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc allocator setting")
def test_the_node_started_without_one_arena_says_so(weights):
    """stereowide-node (pip's console script) cannot set MALLOC_ARENA_MAX before glibc reads it;
    the node warns, naming the fix."""
    from pathlib import Path

    from stereowide_ros.ros.node_process import NodeProcess

    exe = Path(sys.executable).with_name("stereowide-node")
    if not exe.is_file():
        pytest.skip("stereowide-node is not installed beside this interpreter")
    env = {k: v for k, v in os.environ.items() if k != "MALLOC_ARENA_MAX"}
    node = NodeProcess({"weights": weights, "use_compile": False}, exe=exe)
    node.env = {**env, "PYTHONUNBUFFERED": "1"}
    with node:
        assert node.wait_for_output("MALLOC_ARENA_MAX is not 1", 60), node.output


def test_trim_policy_bounds_the_refaulting_whatever_the_frame_time():
    """The node gives freed memory back when the stream has stopped (10 s idle), and under load at
    most once per 10 frames: a slow frame (45 s on an AVX2 CPU) no longer trims after every frame,
    and a slow camera (a pair every 5 s) no longer trims between every pair."""
    from stereowide_ros.model.memory import BUSY_TRIM_FRAMES, IDLE_TRIM_S, trim_due

    assert not trim_due(idle_s=1e6, frames_since_trim=0, since_trim_s=1e6)  # nothing freed since
    assert trim_due(idle_s=IDLE_TRIM_S, frames_since_trim=1, since_trim_s=0.0)  # stream stopped
    assert not trim_due(idle_s=4.0, frames_since_trim=1, since_trim_s=5.0)  # a slow camera
    # 45 s frames back to back: the old 30 s rule trimmed after each one
    assert not trim_due(idle_s=0.0, frames_since_trim=1, since_trim_s=45.0)
    assert not trim_due(idle_s=0.0, frames_since_trim=BUSY_TRIM_FRAMES - 1, since_trim_s=405.0)
    assert trim_due(idle_s=0.0, frames_since_trim=BUSY_TRIM_FRAMES, since_trim_s=450.0)
    # fast frames: the 30 s floor keeps trims rare too
    assert not trim_due(idle_s=0.0, frames_since_trim=100, since_trim_s=10.0)
    assert trim_due(idle_s=0.0, frames_since_trim=100, since_trim_s=31.0)

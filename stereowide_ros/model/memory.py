"""Process-wide allocator setting for inference: keep freed memory for reuse.

A KITTI frame allocates a few GB in blocks of 50-450 MB: conv outputs, the cost volume.  glibc
serves every block over 32 MB with a fresh mmap and returns it with munmap on free.  The next frame
then page-faults its way through the same sizes again, one fault per 4 kB.  Measured side by side
by ``benchmarks/bench_inference.py``: a KITTI frame's features take 1.14 s that way and 0.77-0.80 s
with the setting.

``mallopt(M_MMAP_MAX, 0)`` sends those blocks to the heap, and a high trim threshold keeps the
freed heap mapped.  Threads other than the main one need one more thing: glibc gives them arenas
of their own, made of 64 MB heaps that cannot hold these blocks, so the node's inference thread
faulted every block in again on every frame (KITTI 2015 000004, shipped weights, in a worker
thread: ~280 000 faults and 2.28 s per frame; with one arena for all threads no faults after the
first frame and 1.73 s).  One arena (``M_ARENA_MAX`` = 1) must be set before any thread has
allocated, which in practice means the environment at process start: the node's launcher
(``ros2 run stereowide_ros node``) exports ``MALLOC_ARENA_MAX=1``, the node warns at start when
it runs without it, and ``mallopt(M_ARENA_MAX, 1)`` here covers processes that call this before
starting threads.

After the first few frames (up to four in test_memory's probe: the heap grows
until freed chunks fit the requests), each frame reuses earlier frames' pages without a single
fault. The cost: the process keeps its peak heap instead of shrinking between frames, 1.5 GB at
KITTI size against 1.1 GB without (``benchmarks/bench_memory.py``, three frames).  A robot node
holds that memory anyway.

This is a process-wide setting, so the library never applies it on its own.  The entry points call
it: the node (and so the demo, which runs it), ``stereowide-bag process``, ``stereowide-eval`` and
the benchmarks.  ``STEREOWIDE_MALLOC_TUNING=0``
switches it off, and it does nothing where the C library is not glibc.
"""

from __future__ import annotations

import ctypes
import functools
import ctypes.util
import logging
import os

log = logging.getLogger(__name__)

_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_M_ARENA_MAX = -8
_TRIM_THRESHOLD = 2**31 - 1  # mallopt takes an int: keep up to 2 GB of free heap mapped
_applied = False


@functools.lru_cache(maxsize=None)  # find_library runs ldconfig: once per name
def _glibc_function(name: str):
    """``name`` from the C library, or None where it is not glibc (musl, macOS)."""
    try:
        return getattr(ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6"), name)
    except (OSError, AttributeError):
        return None


def give_back_freed_memory() -> None:
    """glibc's malloc_trim(0): hand the freed heap back to the OS (the next frame then faults it
    in again, so the node does this only when idle or rarely; a no-op elsewhere)."""
    trim = _glibc_function("malloc_trim")
    if trim is not None:
        trim(0)


# When the node gives freed memory back (its next frame then faults it in again: ~0.5 s of a
# KITTI frame on the AMX Xeon, more on slower CPUs).  Idle means the stream has stopped, not that
# it is slow: a camera at one pair per 5 s would otherwise pay the faults on every frame.  Under
# load at most once per 10 frames, so the re-faulting stays below ~5 % of the frame time whatever
# the frame time (a time-only rule trimmed after every frame of a 45 s AVX2 frame).
IDLE_TRIM_S = 10.0
BUSY_TRIM_FRAMES = 10
BUSY_TRIM_S = 30.0


def trim_due(idle_s: float, frames_since_trim: int, since_trim_s: float) -> bool:
    """Whether the node should call give_back_freed_memory now: ``idle_s`` since its last frame
    ended, ``frames_since_trim`` frames and ``since_trim_s`` seconds since the last trim."""
    if frames_since_trim == 0:
        return False  # nothing was freed since
    if idle_s >= IDLE_TRIM_S:
        return True
    return frames_since_trim >= BUSY_TRIM_FRAMES and since_trim_s >= BUSY_TRIM_S


def single_arena() -> bool:
    """Whether this process was started with one malloc arena (``MALLOC_ARENA_MAX=1``), which the
    node's inference thread needs to reuse freed memory; see the module docstring."""
    return os.environ.get("MALLOC_ARENA_MAX") == "1"


def reuse_freed_memory() -> bool:
    """Apply the setting (once per process).  Returns whether it is in effect."""
    global _applied
    if _applied:
        return True
    if os.environ.get("STEREOWIDE_MALLOC_TUNING", "1") == "0":
        return False
    mallopt = _glibc_function("mallopt")
    if mallopt is None:  # not glibc: leave the allocator alone
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    if (
        mallopt(_M_MMAP_MAX, 0) != 1
        or mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD) != 1
        or mallopt(_M_ARENA_MAX, 1) != 1
    ):
        log.warning("mallopt refused the allocator setting; large blocks stay mmap-backed")
        return False
    _applied = True
    return True

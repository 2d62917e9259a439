"""The native learned-correlation kernel (corr_kernel.c): compiled once per machine, called via
ctypes.

Why not a torch C++ extension: it needs torch's headers, ninja and a minute of compiling, and a
build-time torch dependency that would make ``pip install .`` fetch a CUDA wheel.  The kernel only
needs float pointers, so a plain C file built with the system compiler (under a second) and loaded
with ctypes does it.  ctypes releases the GIL during the call, so the rows of a chunk are split
across ``torch.get_num_threads()`` Python threads.

Anything that goes wrong (no compiler, a failed build, an unloadable library) is logged once and
reported as ``None``: the caller then uses the torch.compile / eager paths, which give the same
scores.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import stat
import subprocess
import tempfile
from concurrent.futures import ThreadPoolExecutor
from importlib import resources
from pathlib import Path

import torch

log = logging.getLogger(__name__)

SOURCE = "corr_kernel.c"
CFLAGS = ["-O3", "-march=native", "-ffp-contract=fast", "-fPIC", "-shared", "-std=gnu11"]
LIBS = ["-lm"]
PAD = 15  # columns of zeros the kernel may read past the last window (one 16-float vector)

_loaded: dict[str, ctypes.CDLL | None] = {}  # source file -> its library, None once it failed
_pool: ThreadPoolExecutor | None = None
_pool_size = 0


def cache_dir() -> Path:
    root = (
        os.environ.get("STEREOWIDE_CACHE")
        or os.environ.get("XDG_CACHE_HOME")
        or str(Path.home() / ".cache")
    )
    return Path(root) / "stereowide_ros"


def _cpu_signature() -> str:
    # -march=native bakes the CPU's instruction set into the library: a cache shared between
    # machines (an NFS home, a copied image) must not hand one CPU's build to another
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor()


def _compiler() -> str | None:
    cc = os.environ.get("CC")
    if cc:
        return shutil.which(cc)
    return shutil.which("gcc") or shutil.which("cc")


def _uid() -> int:
    """The user the cache must belong to (a function so tests can play another user)."""
    return os.geteuid()


def _unsafe(st: os.stat_result) -> str | None:
    """Why a cache entry with this stat may not be trusted, or None: it must belong to us and be
    writable by nobody else (a group/world-writable one could have been swapped by another
    user)."""
    if st.st_uid != _uid():
        return f"owned by uid {st.st_uid}, not {_uid()}"
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return f"group/world writable (mode {stat.S_IMODE(st.st_mode):o})"
    return None


def _private(path: Path) -> str | None:
    """Create ``path`` 0700 if missing; None if it is a directory only we can write, else why
    not."""
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        path.mkdir(mode=0o700)
    except FileExistsError:
        pass
    # a symlink (a user's own cache on another disk) is accepted only if it is ours too: another
    # user's link in /tmp could point us into any folder of ours (its owner is checked below)
    lst = path.lstat()
    if stat.S_ISLNK(lst.st_mode) and lst.st_uid != _uid():
        return f"a symlink owned by uid {lst.st_uid}"
    st = path.stat()
    if not stat.S_ISDIR(st.st_mode):
        return "not a directory"
    return _unsafe(st)


_fresh: Path | None = None


def _fresh_dir() -> Path:
    """A per-process private folder (mkdtemp: created 0700 atomically, a name nobody can predict,
    so nobody can plant anything in it), removed at exit."""
    global _fresh
    if _fresh is None or not _fresh.is_dir():
        import atexit

        _fresh = Path(tempfile.mkdtemp(prefix="stereowide_ros-"))
        atexit.register(shutil.rmtree, str(_fresh), True)
    return _fresh


def _out_dir() -> Path:
    """The cache folder to build into: cache_dir(), else /tmp/stereowide_ros-<uid>, each only if
    it is ours alone; else a fresh private folder.

    A refused cache is logged and the kernel rebuilt in a fresh mkdtemp folder rather than
    falling back to the torch path: the build takes under a second and the torch path is several
    times slower, so someone squatting /tmp/stereowide_ros-<uid> costs the node a compile per
    start instead of its speed.  The refused folder is never written to or read from."""
    for d in (cache_dir(), Path(tempfile.gettempdir()) / f"stereowide_ros-{os.getuid()}"):
        try:
            reason = _private(d)
        except OSError as exc:  # e.g. ~/.cache cannot be created: try the next place
            log.debug("kernel cache %s unusable: %s", d, exc)
            continue
        if reason is None:
            return d
        log.warning(
            "refusing kernel cache %s (%s); building in a private temporary folder", d, reason
        )
        break  # a hostile cache is not a missing one: do not go on to the shared /tmp name
    return _fresh_dir()


def _loadable(so: Path) -> bool:
    """An existing cached library may be loaded only if it is a regular file (not a symlink) of
    ours that nobody else can write; the folder is private too (_out_dir), so it cannot change
    between this check and the load."""
    try:
        st = so.lstat()
    except FileNotFoundError:
        return False
    if not stat.S_ISREG(st.st_mode):
        reason = "not a regular file"
    else:
        reason = _unsafe(st)
    if reason is not None:
        log.warning("not loading cached kernel %s (%s); rebuilding it", so, reason)
        return False
    return True


def build(src: Path | None = None) -> Path:
    """Compile the kernel into the cache (once per source, compiler and CPU); returns the .so."""
    src = src or Path(str(resources.files("stereowide_ros.model") / SOURCE))
    cc = _compiler()
    if cc is None:
        raise RuntimeError("no C compiler found (set CC or install gcc)")
    text = src.read_bytes()
    version = subprocess.run([cc, "--version"], capture_output=True, text=True, check=False).stdout
    key = hashlib.sha256(
        b"\0".join(
            [
                text,
                " ".join(CFLAGS + LIBS).encode(),
                version.encode(),
                platform.machine().encode(),
                _cpu_signature().encode(),
            ]
        )
    ).hexdigest()[:16]
    out_dir = _out_dir()
    so = out_dir / f"{src.stem}-{key}.so"  # corr_kernel-<key>.so, sgm_kernel-<key>.so
    if _loadable(so):
        return so
    fd, tmp = tempfile.mkstemp(prefix=f".{src.stem}-", suffix=".so", dir=out_dir)
    os.close(fd)
    try:
        res = subprocess.run(
            [cc, *CFLAGS, "-o", tmp, str(src), *LIBS], capture_output=True, text=True, check=False
        )
        if res.returncode != 0:
            raise RuntimeError(
                f"{Path(cc).name} failed: "
                f"{res.stderr.strip().splitlines()[-1] if res.stderr.strip() else res.returncode}"
            )
        os.chmod(
            tmp, 0o700
        )  # whatever the umask, never group/world writable (else _loadable refuses it)
        os.replace(
            tmp, so
        )  # concurrent first uses (node + bag tool) never load a half-written file;
        # it also replaces a refused entry (a symlink is replaced itself, its target untouched)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return so


def load(source: str, signatures: dict[str, list], what: str, fallback: str) -> ctypes.CDLL | None:
    """The C file ``source`` of this package built (``build``) and loaded, each function of
    ``signatures`` (name -> argtypes) typed, returning int; None where it cannot be (no compiler, a
    failed build, STEREOWIDE_NATIVE=0): logged once per source as "``what`` unavailable (...);
    ``fallback``", and not retried."""
    if source in _loaded:
        return _loaded[source]
    lib = None
    if os.environ.get("STEREOWIDE_NATIVE", "1") != "0":
        try:
            lib = ctypes.CDLL(
                str(build(Path(str(resources.files("stereowide_ros.model") / source))))
            )
            for name, argtypes in signatures.items():
                f = getattr(lib, name)
                f.argtypes, f.restype = argtypes, ctypes.c_int
        except (OSError, RuntimeError) as exc:
            lib = None
            log.warning("%s unavailable (%s); %s", what, exc, fallback)
    _loaded[source] = lib
    return lib


_P, _I, _L, _F = ctypes.c_void_p, ctypes.c_int, ctypes.c_long, ctypes.c_float
_SIGNATURES = {
    "learned_scores": [_P, _P, _P, _L, _P, _P, _L, _L, _P, _F, _P, _P, _P, _P] + [_I] * 5,
    "inner_scores": [_P, _L, _L, _L, _P, _P, _P, _P, _P] + [_I] * 6,
    "to_channel_major": [_P, _L, _L, _L, _P, _L, _L] + [_I] * 4,
    "peak_scores": [_P] + [_I] * 4 + [_P, _P, _P],
}


def library() -> ctypes.CDLL | None:
    """The loaded correlation kernels, or None if they cannot be built here (logged once)."""
    return load(SOURCE, _SIGNATURES, "native correlation kernel", "using the torch path")


def _threads() -> ThreadPoolExecutor:
    global _pool, _pool_size
    n = max(1, torch.get_num_threads())
    if _pool is None or _pool_size != n:
        if _pool is not None:
            _pool.shutdown()
        _pool, _pool_size = ThreadPoolExecutor(n, thread_name_prefix="stereowide-corr"), n
    return _pool


def _targets(
    out: torch.Tensor | None, peak: tuple | None, max_disp: int | None
) -> tuple[int, int, int, tuple]:
    """(rows, W, D + 1, pointers) of the kernels' output: the volume ``out`` (R, W, D+1), or with
    ``out`` None only the masked peak per pixel into ``peak`` = (best, idx, lse), each (R, W)."""
    if out is not None:
        if out.dtype != torch.float32 or out.device.type != "cpu" or not out.is_contiguous():
            raise ValueError("native kernel needs a contiguous float32 CPU output")
        rows, w, n = out.shape
        return rows, w, n, (out.data_ptr(), None, None, None)
    if peak is None or max_disp is None:
        raise ValueError("native kernel: give the volume `out`, or `peak` tensors and `max_disp`")
    best, idx, lse = peak
    rows, w = best.shape
    if (
        any(t.shape != (rows, w) or t.device.type != "cpu" or not t.is_contiguous() for t in peak)
        or best.dtype != torch.float32
        or lse.dtype != torch.float32
        or idx.dtype != torch.int64
    ):
        raise ValueError(
            "native kernel: peak tensors must be contiguous (R, W) float32 / int64 / float32 on "
            "the CPU"
        )
    return rows, w, max_disp + 1, (None, best.data_ptr(), idx.data_ptr(), lse.data_ptr())


def learned_scores(
    a_all: torch.Tensor,
    b1: torch.Tensor,
    c: torch.Tensor,
    v: torch.Tensor,
    b2: float,
    out: torch.Tensor | None,
    peak: tuple | None = None,
    max_disp: int | None = None,
) -> None:
    """Fill ``out`` (R, W, D+1) with scores, or (``out`` None) ``peak`` = (best, idx, lse) with
    each pixel's masked peak; float32 CPU tensors, layouts as in corr_kernel.c: a_all (3 Hd, R, W)
    = [a; a0; aD] (the edge terms with the dropped tap's right term already subtracted), b1 (Hd,),
    c (Hd, R, >= W + D + PAD) in any channel and row strides with contiguous columns, v (3, Hd)."""
    lib = library()
    if lib is None:
        raise RuntimeError("native kernel unavailable")
    rows, w, n, targets = _targets(out, peak, max_disp)
    hd = c.shape[0]
    tensors = (a_all, b1, v)
    if (
        any(t.dtype != torch.float32 or t.device.type != "cpu" for t in (*tensors, c))
        or not all(t.is_contiguous() for t in tensors)
        or c.stride(2) != 1
    ):
        raise ValueError(
            "native kernel needs float32 CPU tensors (c with contiguous columns, the rest "
            "contiguous)"
        )
    if (
        a_all.shape != (3 * hd, rows, w)
        or c.dim() != 3
        or c.shape[1] != rows
        or v.shape != (3, hd)
        or b1.shape != (hd,)
        or c.shape[2] < w + n - 1 + PAD
    ):
        raise ValueError(
            f"native kernel: inconsistent shapes a{tuple(a_all.shape)} c{tuple(c.shape)} "
            f"v{tuple(v.shape)} out{(rows, w, n)}"
        )
    a_cs = rows * w
    pa = a_all.data_ptr()
    step = hd * a_cs * a_all.element_size()
    args = (
        pa,
        pa + step,
        pa + 2 * step,
        a_cs,
        b1.data_ptr(),
        c.data_ptr(),
        c.stride(0),
        c.stride(1),
        v.data_ptr(),
        float(b2),
        *targets,
    )
    _split_rows(rows, lambda r0, r1: lib.learned_scores(*args, r0, r1, w, hd, n - 1))


def inner_scores(
    a: torch.Tensor,
    c: torch.Tensor,
    out: torch.Tensor | None,
    peak: tuple | None = None,
    max_disp: int | None = None,
) -> None:
    """Inner-product scores into ``out`` (R, W, D+1), or their masked peaks into ``peak`` (see
    learned_scores): ``a`` (C, R, W) left features in any strides (channels_last, cropped), ``c``
    (R, C, Wc) the right view, channel-major, zero outside the view, Wc >= W + D + PAD."""
    lib = library()
    if lib is None:
        raise RuntimeError("native kernel unavailable")
    rows, w, n, targets = _targets(out, peak, max_disp)
    ch, wc = c.shape[1], c.shape[2]
    if (
        any(t.dtype != torch.float32 or t.device.type != "cpu" for t in (a, c))
        or not c.is_contiguous()
    ):
        raise ValueError("native kernel needs float32 CPU tensors (c contiguous)")
    if a.shape != (ch, rows, w) or c.shape[0] != rows or wc < w + n - 1 + PAD:
        raise ValueError(
            f"native kernel: inconsistent shapes a{tuple(a.shape)} c{tuple(c.shape)} "
            f"out{(rows, w, n)}"
        )
    args = (a.data_ptr(), a.stride(0), a.stride(1), a.stride(2), c.data_ptr(), *targets)
    _split_rows(rows, lambda r0, r1: lib.inner_scores(*args, r0, r1, w, ch, wc, n - 1))


def to_channel_major(src: torch.Tensor, dst: torch.Tensor) -> None:
    """``dst.copy_(src)`` for (C, R, W) float32 CPU views whose last dimension is contiguous in
    ``dst``; fast when ``src`` is channels_last (channel stride 1), where torch's copy is slow."""
    lib = library()
    if lib is None:
        raise RuntimeError("native kernel unavailable")
    if src.shape != dst.shape or src.dim() != 3:
        raise ValueError(
            f"to_channel_major: shapes differ or are not (C, R, W): {tuple(src.shape)} vs "
            f"{tuple(dst.shape)}"
        )
    if (
        any(t.dtype != torch.float32 or t.device.type != "cpu" for t in (src, dst))
        or dst.stride(2) != 1
    ):
        raise ValueError("to_channel_major needs float32 CPU tensors, dst with contiguous columns")
    c, rows, w = src.shape
    args = (
        src.data_ptr(),
        src.stride(0),
        src.stride(1),
        src.stride(2),
        dst.data_ptr(),
        dst.stride(0),
        dst.stride(1),
    )
    _split_rows(rows, lambda r0, r1: lib.to_channel_major(*args, r0, r1, c, w))


def peak_scores(vol: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Masked peak of a (B, H, W, D+1) contiguous float32 CPU volume (the layout the C paths
    write): best score, first argmax and log-sum-exp over d <= min(D, x), each (B, H, W)."""
    lib = library()
    if lib is None:
        raise RuntimeError("native kernel unavailable")
    if (
        vol.dim() != 4
        or vol.dtype != torch.float32
        or vol.device.type != "cpu"
        or not vol.is_contiguous()
    ):
        raise ValueError("peak_scores needs a contiguous (B, H, W, D+1) float32 CPU volume")
    b, h, w, n = vol.shape
    best = vol.new_empty((b, h, w))
    idx = torch.empty((b, h, w), dtype=torch.int64)
    lse = vol.new_empty((b, h, w))
    args = (vol.data_ptr(), best.data_ptr(), idx.data_ptr(), lse.data_ptr())
    _split_rows(b * h, lambda r0, r1: lib.peak_scores(args[0], r0, r1, w, n - 1, *args[1:]))
    return best, idx, lse


def _split_rows(rows: int, run) -> None:
    """run(r0, r1) on row ranges in parallel threads (the C code releases the GIL via ctypes)."""
    pool = _threads()
    nt = min(_pool_size, rows)
    bounds = [rows * k // nt for k in range(nt + 1)]
    if nt > 1:
        codes = list(pool.map(lambda k: run(bounds[k], bounds[k + 1]), range(nt)))
    else:
        codes = [run(0, rows)]
    if any(codes):
        raise MemoryError("native kernel could not allocate its scratch buffer")

"""Build, cache and load the package's C kernels (corr_kernel.c, sgm_kernel.c beside this file).

Each C file has one build per instruction-set variant (isa.py: generic, avx2, avx512, avx512vnni,
amx, neon), each with fixed target flags; the process loads the best variant the running CPU has
(or the one STEREOWIDE_ISA forces).  Where a library comes from, in order:

1. installed: ``pip install`` / ``colcon build`` compile every variant of this architecture into
   ``native/lib/`` (setup.py), so a robot needs no compiler and no cache;
2. built on first use with the system compiler into a private cache (a source checkout, or an
   install whose compiler failed).

Why ctypes and not a torch C++ extension: that needs torch's headers, ninja and a minute of
compiling, and a build-time torch dependency that would make ``pip install .`` fetch a CUDA wheel.
The kernels only need plain pointers.  ctypes releases the GIL during the call, so ``split_rows``
runs the rows of a call on ``torch.get_num_threads()`` Python threads.

Anything that goes wrong (no compiler, a failed build, an unloadable library) is logged once at
WARN and reported as ``None``: the callers then use the torch / numpy paths, which give the same
results, slower; ``status()`` tells which variant (or fallback, and why) each kernel runs.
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

from . import isa

log = logging.getLogger(__name__)

PACKAGE = __package__  # the C sources are package data of this folder
SOURCE = "corr_kernel.c"  # build()'s default source
INSTALLED = "lib"  # the folder of this package that setup.py builds the variants into

# (source file, variant) -> its library, None once it failed; the reason of each failure
_loaded: dict[tuple[str, str], ctypes.CDLL | None] = {}
_failed: dict[tuple[str, str], str] = {}
_pool: ThreadPoolExecutor | None = None
_pool_size = 0


def cache_dir() -> Path:
    root = (
        os.environ.get("STEREOWIDE_CACHE")
        or os.environ.get("XDG_CACHE_HOME")
        or str(Path.home() / ".cache")
    )
    return Path(root) / "stereowide_ros"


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


def _source(name: str) -> Path:
    return Path(str(resources.files(PACKAGE) / name))


def installed(src: Path, variant: isa.Variant) -> Path | None:
    """The library setup.py built at install time for this source text and variant, if it is
    there and nobody but its owner can write it (the folder is the package's own, as trusted as
    the Python files beside it)."""
    so = Path(str(resources.files(PACKAGE) / INSTALLED)) / isa.library_name(
        src, variant, src.read_bytes()
    )
    try:
        st = so.lstat()
    except (FileNotFoundError, NotADirectoryError):
        return None
    if not stat.S_ISREG(st.st_mode) or st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        log.warning(
            "not loading installed kernel %s (not a regular file only its owner writes)", so
        )
        return None
    return so


def build(src: Path | None = None, variant: isa.Variant | None = None) -> Path:
    """Compile ``src`` for ``variant`` (default: the one isa.choose picks here) into the cache,
    once per source text, flags and compiler; returns the .so."""
    src = src or _source(SOURCE)
    variant = variant or isa.choose(src.name if src.name in isa.SOURCES else SOURCE)
    cc = _compiler()
    if cc is None:
        raise RuntimeError("no C compiler found (set CC or install gcc)")
    text = src.read_bytes()
    version = subprocess.run([cc, "--version"], capture_output=True, text=True, check=False).stdout
    flags = isa.compile_command("cc", src, variant, Path("out"))
    # the flags fix the target: no CPU in the key, the loader checks the CPU's features instead
    key = hashlib.sha256(
        b"\0".join([text, " ".join(flags).encode(), version.encode(), platform.machine().encode()])
    ).hexdigest()[:16]
    out_dir = _out_dir()
    so = out_dir / f"{src.stem}-{variant.name}-{key}.so"  # corr_kernel-avx2-<key>.so, ...
    if _loadable(so):
        return so
    fd, tmp = tempfile.mkstemp(prefix=f".{src.stem}-", suffix=".so", dir=out_dir)
    os.close(fd)
    try:
        res = subprocess.run(
            isa.compile_command(cc, src, variant, Path(tmp)),
            capture_output=True,
            text=True,
            check=False,
        )
        if res.returncode != 0:
            raise RuntimeError(
                f"{Path(cc).name} failed for the {variant.name} variant: "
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
    """The C file ``source`` of this package for the variant isa.choose picks (STEREOWIDE_ISA
    forces one: isa.IsaError if this CPU cannot run it), installed or built (``build``) and
    loaded, each function of ``signatures`` (name -> argtypes) typed, returning int; None where it
    cannot be (no compiler, a failed build, STEREOWIDE_NATIVE=0): logged once per source and
    variant at WARN as "``what`` unavailable (...); ``fallback``", and not retried."""
    variant = isa.choose(source)
    key = (source, variant.name)
    if key in _loaded:
        return _loaded[key]
    lib = None
    if os.environ.get("STEREOWIDE_NATIVE", "1") == "0":
        _failed[key] = "switched off by STEREOWIDE_NATIVE=0"
    else:
        try:
            src = _source(source)
            lib = ctypes.CDLL(str(installed(src, variant) or build(src, variant)))
            lib.kernel_variant.restype = ctypes.c_char_p
            got = lib.kernel_variant().decode()
            if got != variant.name:  # a library of another build under this name
                raise RuntimeError(f"the library says it is the {got} variant")
            for name, argtypes in signatures.items():
                f = getattr(lib, name)
                f.argtypes, f.restype = argtypes, ctypes.c_int
        except (OSError, RuntimeError, AttributeError) as exc:
            lib = None
            _failed[key] = str(exc)
            log.warning("%s unavailable (%s variant: %s); %s", what, variant.name, exc, fallback)
    _loaded[key] = lib
    return lib


def status(source: str) -> str:
    """The variant of ``source`` this process runs ("avx2"), or why none runs ("unavailable:
    ..."): what /diagnostics and the benchmarks' headers report."""
    variant = isa.choose(source)
    key = (source, variant.name)
    if key not in _loaded:
        return f"{variant.name} (not loaded yet)"
    if _loaded[key] is None:
        return f"unavailable: {_failed.get(key, 'unknown reason')}"
    return variant.name


def _threads() -> ThreadPoolExecutor:
    global _pool, _pool_size
    n = max(1, torch.get_num_threads())
    if _pool is None or _pool_size != n:
        if _pool is not None:
            _pool.shutdown()
        _pool, _pool_size = ThreadPoolExecutor(n, thread_name_prefix="stereowide-corr"), n
    return _pool


def split_rows(rows: int, run) -> None:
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

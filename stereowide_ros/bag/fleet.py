"""``stereowide-bag process-many``: ``process`` over many recordings on Ray (docs/fleet.md).

Every input bag becomes ``<out_dir>/<name>/`` exactly as ``process`` writes it: the bags are
handed out, one at a time, to a pool of Ray actors that each hold one warm matcher (weights
loaded and kernels built once per actor, not per bag).  Nothing is lost: a bag whose worker dies
is handed to a fresh worker and finished there with ``process``'s own ``--resume`` (the pairs
already written are kept, the rest computed, the output identical to an uninterrupted run); a
finished output (``output_state``) is skipped, so a rerun of the same command completes the
partial ones only.  A bag that cannot be processed is reported by name and the others go on.

A bag of more than ``split_frames`` left images is split by bag time into parts that run on
different workers (rosbags reads a part's range only: sqlite3 by timestamp, mcap by its chunk
index), each written as a bag of its own under ``<out_dir>/<name>.parts/`` and resumed like one,
then merged in bag-time order into ``<out_dir>/<name>/``: the single-process output.  Only where a
pair's outputs do not depend on the pairs before it (``splittable``).

Ray is an optional extra (``pip install 'stereowide_ros[fleet]'``), imported when a run starts."""

from __future__ import annotations

import glob
import json
import os
import shutil
import time
from dataclasses import MISSING, asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

from tqdm import tqdm

from ..pipeline.flags import flag, nonneg_int, positive_int
from ..pipeline.pair import NodeParams
from .io import STORAGES, BagError, BagTopics
from .process import (
    ProcessConfig,
    bag_span,
    load_matcher,
    merge_parts,
    output_state,
    process_bag,
    split_ranges,
)

FLEET_EXTRA = "pip install 'stereowide_ros[fleet]'"
BAG_SUFFIXES = (".db3", ".mcap")
# a bag whose worker died this many times is given up (a bag that kills every worker, e.g. by
# running it out of memory, must not stop the fleet)
MAX_ATTEMPTS = 3
# the default --split-frames: a part of this many VGA frames is minutes of one worker's time, so
# the parts' start and merge are a small share of it
SPLIT_FRAMES = 300
PLAN = "plan.json"  # in <name>.parts/: the time ranges of the parts, fixed by the first run


@dataclass(frozen=True)
class FleetConfig:
    """A process-many run; the fields from ``out_dir`` on, but ``params`` and ``topics`` (their
    own tables) and ``on_dispatch``, are also its flags (cli/bag.py)."""

    bags: tuple[Path, ...]  # input bags (expand_inputs), their names unique
    out_dir: Path = flag(
        MISSING, "folder of the output bags", flag="--out", type=Path, required=True, metavar="DIR"
    )
    params: NodeParams
    topics: BagTopics = BagTopics()
    storage: str | None = flag(
        None,
        "storage plugin of the output bags (default: that of each input)",
        choices=sorted(STORAGES),
    )
    calibration_report: bool = flag(
        False,
        "also give each bag's calibration health (as process --report) in the JSON report",
        flag="--report",
        action="store_true",
    )
    workers: int | None = flag(
        None,
        "Ray actors, one matcher each (default: the CPUs Ray sees // --threads-per-worker, at "
        "least 1)",
        type=positive_int,
        metavar="N",
    )
    threads_per_worker: int = flag(
        1,
        "torch threads (and Ray CPUs) of each actor (default 1)",
        type=positive_int,
        metavar="T",
    )
    address: str | None = flag(
        None,
        "an existing Ray cluster: auto (this machine's) or ray://HEAD:10001 (default: a local Ray "
        "started for the run)",
        metavar="ADDR",
    )
    progress: bool = flag(True, "no progress bar", flag="--no-progress", action="store_false")
    # a bag of more left images is split into parts of about this many (0: never split)
    split_frames: int = flag(
        SPLIT_FRAMES,
        "split a bag of more than N left images by time into parts of about N pairs that run "
        "on different workers, merged into the same output; 0: never split (default "
        f"{SPLIT_FRAMES}; never with --approximate-sync, --points-every-n > 1, --report or "
        "--png-dir, whose outputs count the pairs from the bag's start)",
        type=nonneg_int,
        metavar="N",
    )
    png_dir: Path | None = flag(
        None,
        "also write each bag's colourised disparities to DIR/<name>/, as process --png-dir",
        type=Path,
        metavar="DIR",
    )
    # (bag name, actor) as a bag (or a part of one) is handed to a worker: for monitoring (and
    # the kill tests)
    on_dispatch: Callable[[str, object], None] | None = None


@dataclass
class BagResult:
    bag: str  # the output name, <out_dir>/<bag>
    input: str
    status: str = ""  # done | resumed | skipped (finished before) | failed
    pairs: int = 0  # left images of the input: the pairs it can give
    written: int = 0  # disparity images in the output
    refused: int = 0  # pairs skipped and images refused (named in errors)
    seconds: float = 0.0  # on the worker, this run (0 for a skipped bag)
    attempts: int = 0  # workers it was handed to (more than one: a worker died)
    resumed: int = 0  # pairs kept from an interrupted run
    worker_pid: int = 0
    # on the worker's clock (time.time()), this run: when it began and ended there (0: skipped)
    started_at: float = 0.0
    ended_at: float = 0.0
    parts: int = 1  # the parts it was split into (1: processed whole)
    calibration: str = ""  # with calibration_report
    error: str = ""

    @property
    def failed(self) -> bool:
        return bool(self.error)


@dataclass
class FleetReport:
    results: list[BagResult] = field(default_factory=list)
    workers: int = 0
    threads_per_worker: int = 0
    worker_deaths: int = 0
    seconds: float = 0.0  # wall time of the run
    # of which before the first bag was handed out: Ray's start and the first actor's warm-up
    startup_seconds: float = 0.0

    @property
    def failed(self) -> list[BagResult]:
        return [r for r in self.results if r.failed]

    def as_json(self) -> dict:
        return {
            "workers": self.workers,
            "threads_per_worker": self.threads_per_worker,
            "worker_deaths": self.worker_deaths,
            "seconds": round(self.seconds, 3),
            "startup_seconds": round(self.startup_seconds, 3),
            "bags": [asdict(r) for r in self.results],
        }

    def table(self) -> str:
        head = ("bag", "status", "pairs", "written", "refused", "seconds", "error")
        rows = [
            (r.bag, r.status, str(r.pairs), str(r.written), str(r.refused), f"{r.seconds:.1f}")
            + (r.error,)
            for r in self.results
        ]
        widths = [max(len(x[i]) for x in [head, *rows]) for i in range(len(head) - 1)]
        lines = [
            "  ".join(c.ljust(w) for c, w in zip(row[:-1], widths)) + "  " + row[-1]
            for row in [head, *rows]
        ]
        total = sum(r.written for r in self.results)
        lines.append(
            f"{len(self.results)} bag(s), {total} disparity image(s), {len(self.failed)} "
            f"failed, {self.worker_deaths} worker death(s), {self.workers} worker(s) x "
            f"{self.threads_per_worker} thread(s), {self.seconds:.1f} s"
        )
        return "\n".join(line.rstrip() for line in lines)


# ---------------------------------------------------------------------------------- the inputs
def _is_bag(p: Path) -> bool:
    return p.is_dir() or p.suffix in BAG_SUFFIXES


def _expand_one(item: str, listed_in: Path | None = None) -> list[Path]:
    p = Path(item)
    if p.exists():
        if _is_bag(p):
            return [p]
        if listed_in is not None:
            raise BagError(f"{item} (listed in {listed_in}) is not a bag directory or file")
        out = []
        for line in p.read_text().splitlines():
            line = line.strip()
            if line and not line.startswith("#"):
                out += _expand_one(line, p)
        return out
    matches = sorted(Path(m) for m in glob.glob(item))
    bags = [m for m in matches if _is_bag(m)]
    if not bags:
        where = f" (listed in {listed_in})" if listed_in is not None else ""
        raise BagError(f"no bag matches {item}{where}")
    return bags


def expand_inputs(items: list[str]) -> tuple[Path, ...]:
    """Bag directories / files, globs and text files listing them (one per line, ``#``
    comments; relative paths from the current directory, as in a shell) -> the bags, each once.
    BagError for a path that matches nothing or two bags that would share an output name."""
    seen: dict[Path, Path] = {}
    for item in items:
        for bag in _expand_one(item):
            seen.setdefault(bag.resolve(), bag)
    names: dict[str, Path] = {}
    for bag in seen.values():
        other = names.setdefault(bag_name(bag), bag)
        if other is not bag:
            raise BagError(
                f"{other} and {bag} would both be written to {bag_name(bag)}/: rename one or "
                "run them separately"
            )
    if not names:
        raise BagError("no input bag")
    return tuple(seen.values())


def bag_name(bag: Path) -> str:
    """The output folder's name: the bag directory's, or a storage file's without suffix."""
    return bag.resolve().stem if bag.suffix in BAG_SUFFIXES else bag.resolve().name


# ---------------------------------------------------------------------------------- the worker
class BagWorker:
    """One Ray actor: a warm matcher, then ``process`` over bag after bag."""

    def __init__(self, params: NodeParams, threads: int):
        import torch

        from ..model.memory import reuse_freed_memory

        # Ray gives the actor `threads` CPUs; torch's default (every core) would oversubscribe
        torch.set_num_threads(threads)
        reuse_freed_memory()  # frame n + 1 reuses frame n's pages, as stereowide-bag process
        # weights that cannot be used are the run's error, said once by the driver (an actor
        # whose constructor raises is only "dead" to it)
        self.matcher, self.error = None, ""
        try:
            self.matcher = load_matcher(params)
        except BagError as exc:
            self.error = str(exc)

    def ready(self) -> str:
        """The matcher's load error, "" when warm."""
        return self.error

    def pid(self) -> int:
        return os.getpid()

    def process(self, cfg: ProcessConfig) -> dict:
        """``cfg`` (a bag or a part of one) processed, resumed where a partial output is there:
        the BagResult fields, and ``complete``: whether its output is whole."""
        t0, started = time.perf_counter(), time.time()
        if self.error:
            return {"error": self.error, "complete": False}
        resume = output_state(cfg.output) == "partial"
        row = {"worker_pid": os.getpid(), "started_at": started}
        try:
            report = process_bag(replace(cfg, resume=resume), self.matcher)
        except BagError as exc:
            row.update(error=str(exc), seconds=time.perf_counter() - t0, ended_at=time.time())
            return {**row, "complete": output_state(cfg.output) == "complete"}
        row.update(
            status="resumed" if report.resumed else "done",
            pairs=report.left_images,
            written=report.written,
            refused=sum(report.skipped.values()) + sum(report.rejected_images.values()),
            resumed=report.resumed,
            seconds=time.perf_counter() - t0,
            error=report.error_line(cfg.output) if report.errors else "",
            complete=True,
            ended_at=time.time(),
        )
        if cfg.calibration_report:
            level, text = report.calibration()
            row["calibration"] = f"{'OK' if level == 0 else 'WARN'}: {text}"
        return row

    def merge(self, cfg: ProcessConfig, parts: list[Path]) -> dict:
        """A split bag's complete parts merged into ``cfg.output``, then the parts removed."""
        t0, started = time.perf_counter(), time.time()
        try:
            written = merge_parts(cfg, parts)
        except BagError as exc:
            return {"error": str(exc), "seconds": time.perf_counter() - t0}
        shutil.rmtree(parts_dir(cfg.output), ignore_errors=True)
        return {
            "written": written,
            "seconds": time.perf_counter() - t0,
            "worker_pid": os.getpid(),
            "started_at": started,
            "ended_at": time.time(),
        }


# ---------------------------------------------------------------------------------- the driver
# The environment of a Ray that runs on this machine alone, read when ray is imported.  On Linux
# Ray turns a requested 127.0.0.1 into the machine's network address (resolve_ip_for_localhost)
# and its servers listen there, unless "clusters" are off: then every Ray process uses and listens
# on the loopback address only.  Its usage statistics, which it would send out of the machine,
# stay off unless the user turns them on.
LOCAL_RAY_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0"}


def import_ray(local: bool):
    """``ray``; ``local``: for a Ray started here (LOCAL_RAY_ENV, unless the user set those)."""
    if local:
        for key, value in LOCAL_RAY_ENV.items():
            os.environ.setdefault(key, value)
    try:
        import ray
    except ImportError as exc:
        raise BagError(f"process-many runs on Ray, which is not installed: {FLEET_EXTRA}") from exc
    return ray


def parts_dir(out: Path) -> Path:
    """Where the parts of a split bag are written before they are merged into ``out``."""
    return out.with_name(out.name + ".parts")


def splittable(cfg: FleetConfig) -> bool:
    """Whether a bag may be split: only where a pair's outputs do not depend on the pairs before
    it (the approximate policy pairs by history; points_every_n, the calibration schedule and
    the PNGs' numbering count the pairs from the bag's start)."""
    p = cfg.params
    return (
        cfg.split_frames > 0
        and not p.approximate_sync
        and not (p.publish_points and p.points_every_n > 1)
        and not cfg.calibration_report
        and cfg.png_dir is None
    )


def _metadata_count(out: Path, topic: str) -> int:
    """The messages of ``topic`` in a complete bag, from its metadata (no message is read)."""
    from rosbags.rosbag2 import Reader

    with Reader(out) as r:
        t = r.topics.get(topic)
        return t.msgcount if t else 0


def _finished(cfg: FleetConfig, bag: Path) -> BagResult | None:
    """The row of a bag whose output a previous run finished (None: not finished)."""
    out = cfg.out_dir / bag_name(bag)
    if output_state(out) != "complete":
        return None
    # a merge that was stopped after the output was complete, before its parts were removed
    shutil.rmtree(parts_dir(out), ignore_errors=True)
    row = BagResult(bag_name(bag), str(bag), "skipped")
    try:
        row.written = _metadata_count(out, cfg.topics.disparity)
    except Exception as exc:  # noqa: BLE001 - rosbags raises several types for a foreign folder
        row.error = f"{out} exists but is not a readable output bag ({exc}); remove it"
    return row


def _process_config(
    cfg: FleetConfig, bag: Path, part: int | None = None, time_range=None
) -> ProcessConfig:
    out = cfg.out_dir / bag_name(bag)
    return ProcessConfig(
        bag,
        out if part is None else parts_dir(out) / f"{part:03d}",
        cfg.params,
        cfg.topics,
        cfg.storage,
        cfg.png_dir / bag_name(bag) if cfg.png_dir is not None else None,
        False,  # one bar over bags here, not one per bag in every worker's log
        cfg.calibration_report,
        time_range=time_range,
    )


@dataclass(frozen=True)
class _Job:
    bag: Path
    part: int | None = None  # None: the whole bag (or, with merge, all its parts)
    merge: bool = False

    @property
    def label(self) -> str:
        name = bag_name(self.bag)
        if self.merge:
            return f"{name}:merge"
        return name if self.part is None else f"{name}:{self.part:03d}"


@dataclass
class _Split:
    """A bag cut into parts: their time ranges and, as they end, their rows."""

    ranges: list[tuple[int, int]]
    pairs: int  # the bag's left images
    rows: dict[int, dict] = field(default_factory=dict)

    @property
    def complete(self) -> bool:
        return len(self.rows) == len(self.ranges)


def _plan(cfg: FleetConfig, bag: Path) -> _Split | None:
    """The parts of a bag to split (kept in <name>.parts/plan.json by the first run, so that a
    rerun resumes the same parts); None: the bag is processed whole.  A bag with an unfinished
    whole output is resumed whole."""
    out = cfg.out_dir / bag_name(bag)
    plan = parts_dir(out) / PLAN
    if plan.exists() and not splittable(cfg):
        # split by an earlier run with other settings: its parts cannot make this run's output
        shutil.rmtree(parts_dir(out))
        return None
    if plan.exists():
        try:
            saved = json.loads(plan.read_text())
            return _Split([tuple(r) for r in saved["ranges"]], int(saved["pairs"]))
        except (OSError, ValueError, KeyError, TypeError):
            pass  # unreadable (killed while writing it): planned again, from the same metadata
    elif not splittable(cfg) or output_state(out) != "absent":
        return None
    span = bag_span(bag, cfg.topics)
    ranges = split_ranges(span, cfg.split_frames) if span is not None else None
    if ranges is None:
        return None
    plan.parent.mkdir(parents=True, exist_ok=True)
    plan.write_text(json.dumps({"ranges": ranges, "pairs": span[0]}))
    return _Split(ranges, span[0])


def _part_finished(cfg: FleetConfig, bag: Path, part: int) -> dict | None:
    """The row of a part that a previous run finished (None: not finished)."""
    out = _process_config(cfg, bag, part).output
    if output_state(out) != "complete":
        return None
    try:
        written = _metadata_count(out, cfg.topics.disparity)
    except Exception:  # noqa: BLE001 - unreadable: computed again
        shutil.rmtree(out, ignore_errors=True)
        return None
    return {"status": "skipped", "written": written, "complete": True, "attempts": 0}


def _split_result(bag: Path, split: _Split, merged: dict, attempts: int) -> BagResult:
    """The row of a split bag: its parts' and its merge's."""
    parts = [split.rows[k] for k in sorted(split.rows)]
    r = BagResult(bag_name(bag), str(bag), parts=len(split.ranges), pairs=split.pairs)
    r.written = merged.get("written", 0)
    r.refused = sum(p.get("refused", 0) for p in parts)
    r.resumed = sum(p.get("resumed", 0) for p in parts)
    r.seconds = sum(p.get("seconds", 0.0) for p in parts) + merged.get("seconds", 0.0)
    r.attempts = max([attempts] + [p.get("attempts", 0) for p in parts])
    r.worker_pid = merged.get("worker_pid", 0)
    starts = [p["started_at"] for p in parts if p.get("started_at")]
    r.started_at = min(starts) if starts else 0.0
    r.ended_at = merged.get("ended_at", 0.0)
    errors = [
        f"part {k}: {split.rows[k]['error']}"
        for k in sorted(split.rows)
        if split.rows[k].get("error")
    ]
    if merged.get("error"):
        errors.append(merged["error"])
    r.error = "; ".join(errors)
    if "written" not in merged:
        r.status = "failed"
    elif any(p.get("status") in ("resumed", "skipped") for p in parts):
        r.status = "resumed"
    else:
        r.status = "done"
    return r


class _Pool:
    """The actors and which job each is working on; a dead actor is replaced by a fresh one."""

    def __init__(self, ray, cfg: FleetConfig, n: int):
        self.ray, self.cfg = ray, cfg
        # max_concurrency 2: pid() answers while a bag is processed (the driver never hands one
        # actor two jobs at a time)
        self.actor_class = ray.remote(
            num_cpus=cfg.threads_per_worker, max_restarts=0, max_concurrency=2
        )(BagWorker)
        self.idle = [self._start() for _ in range(n)]
        self.busy: dict = {}  # ObjectRef -> (actor, job, attempt)
        # the first actor warm (or its load error) before any bag: unusable weights or an ISA
        # the CPU lacks are one error for the run, not one per bag
        error = ray.get(self.idle[0].ready.remote())
        if error:
            raise BagError(error)

    def _start(self):
        return self.actor_class.remote(self.cfg.params, self.cfg.threads_per_worker)

    def submit(self, job: _Job, attempt: int, split: _Split | None) -> None:
        actor = self.idle.pop()
        if self.cfg.on_dispatch is not None:
            self.cfg.on_dispatch(job.label, actor)
        if job.merge:
            parts = [
                _process_config(self.cfg, job.bag, k).output for k in range(len(split.ranges))
            ]
            ref = actor.merge.remote(_process_config(self.cfg, job.bag), parts)
        elif job.part is None:
            ref = actor.process.remote(_process_config(self.cfg, job.bag))
        else:
            rng = split.ranges[job.part]
            ref = actor.process.remote(_process_config(self.cfg, job.bag, job.part, rng))
        self.busy[ref] = (actor, job, attempt)

    def next_done(self):
        """(job, attempt, row or None for a dead worker, error text)."""
        [ref], _ = self.ray.wait(list(self.busy), num_returns=1)
        actor, job, attempt = self.busy.pop(ref)
        try:
            row = self.ray.get(ref)
        except self.ray.exceptions.RayActorError as exc:
            self.ray.kill(actor)  # gone already; its handle is dropped for a fresh actor
            self.idle.append(self._start())
            return job, attempt, None, _first_line(exc)
        except self.ray.exceptions.RayTaskError as exc:  # a bug, not bad input: name it, go on
            self.idle.append(actor)
            return job, attempt, {"error": _first_line(exc.cause or exc)}, ""
        self.idle.append(actor)
        return job, attempt, row, ""


def _first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0] if lines else ''}"


def local_ray_options() -> dict:
    """ray.init options for a Ray started on this machine alone (ray imported by
    ``import_ray(local=True)``, or with LOCAL_RAY_ENV set before, for it to stay on loopback)."""
    return {"include_dashboard": False}


def _init_ray(ray, address: str | None) -> bool:
    """True when this run started Ray (and shuts it down at the end)."""
    if ray.is_initialized():  # a caller's session (the tests share one)
        return False
    if address is None:
        ray.init(log_to_driver=True, **local_ray_options())
    else:  # an existing cluster: its own addresses
        ray.init(address=address, include_dashboard=False, log_to_driver=True)
    return True


def _worker_count(ray, cfg: FleetConfig) -> int:
    if cfg.workers is not None:
        return cfg.workers
    cpus = int(ray.cluster_resources().get("CPU", 1))
    return max(1, cpus // cfg.threads_per_worker)


def process_many(cfg: FleetConfig) -> FleetReport:
    """Every bag of ``cfg.bags`` -> ``cfg.out_dir/<name>/`` on a pool of Ray actors; a bag's
    failure is its row's ``error`` (never an exception), BagError only for a run that cannot
    start (no Ray, an output folder that cannot be made)."""
    ray = import_ray(local=cfg.address is None)
    try:
        cfg.out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BagError(f"cannot create the output folder {cfg.out_dir}: {exc}") from exc
    t0 = time.perf_counter()
    rows = {bag: _finished(cfg, bag) for bag in cfg.bags}
    todo = [bag for bag in cfg.bags if rows[bag] is None]
    started = _init_ray(ray, cfg.address) if todo else False
    report = FleetReport(threads_per_worker=cfg.threads_per_worker)
    try:
        if todo:
            report.workers = min(_worker_count(ray, cfg), len(todo))
            _run(ray, cfg, todo, rows, report, t0)
    finally:
        if started:
            ray.shutdown()
    report.results = [rows[bag] for bag in cfg.bags]
    report.seconds = time.perf_counter() - t0
    return report


def _jobs(cfg: FleetConfig, todo: list[Path], splits: dict, pairs: dict) -> list[tuple[_Job, int]]:
    """The jobs of the bags to do, in input order: a whole bag, or the unfinished parts of a
    split one (its merge straight away when a previous run finished them all); ``pairs``: each
    bag's left images, from its metadata (0 where it cannot be read)."""
    jobs = []
    for bag in todo:
        split = _plan(cfg, bag)
        if split is None:
            jobs.append((_Job(bag), 1))
            span = bag_span(bag, cfg.topics)
            pairs[bag] = span[0] if span is not None else 0
            continue
        pairs[bag] = split.pairs
        splits[bag] = split
        for k in range(len(split.ranges)):
            done = _part_finished(cfg, bag, k)
            if done is None:
                jobs.append((_Job(bag, k), 1))
            else:
                split.rows[k] = done
        if split.complete:
            jobs.append((_Job(bag, merge=True), 1))
    return jobs


def _run(
    ray, cfg: FleetConfig, todo: list[Path], rows: dict, report: FleetReport, t0: float
) -> None:
    pool = _Pool(ray, cfg, report.workers)
    report.startup_seconds = time.perf_counter() - t0
    splits: dict[Path, _Split] = {}
    pairs: dict[Path, int] = {}
    queue = list(reversed(_jobs(cfg, todo, splits, pairs)))  # popped from the end: input order
    pairs_total = sum(pairs.values()) or None
    off = None if cfg.progress else True
    with (
        tqdm(
            total=len(cfg.bags),
            initial=len(cfg.bags) - len(todo),
            unit="bag",
            desc="bags",
            disable=off,
        ) as bags_bar,
        tqdm(total=pairs_total, unit="pair", desc="pairs", disable=off) as pairs_bar,
    ):
        while queue or pool.busy:
            while queue and pool.idle:
                job, attempt = queue.pop()
                pool.submit(job, attempt, splits.get(job.bag))
            job, attempt, row, died = pool.next_done()
            if row is None:
                report.worker_deaths += 1
                if attempt < MAX_ATTEMPTS:
                    # first in line: a fresh worker resumes it from the pairs already written
                    queue.append((job, attempt + 1))
                    continue
                row = {"error": f"its worker died {attempt} times (last: {died})"}
            if not job.merge:
                pairs_bar.update(max(0, row.get("written", 0) - row.get("resumed", 0)))
            result = _finish(job, attempt, row, splits, queue)
            if result is not None:
                rows[job.bag] = result
                bags_bar.update(1)


def _finish(job: _Job, attempt: int, row: dict, splits: dict, queue: list) -> BagResult | None:
    """A job's row -> the bag's result once the bag is through (None: parts still out; a split
    bag whose parts are all complete gets its merge, first in line)."""
    complete = row.pop("complete", False)
    if job.part is None and not job.merge:
        result = BagResult(bag_name(job.bag), str(job.bag), "failed", attempts=attempt)
        for k, v in row.items():
            setattr(result, k, v)
        return result
    split = splits[job.bag]
    if job.merge:
        return _split_result(job.bag, split, row, attempt)
    split.rows[job.part] = {**row, "complete": complete, "attempts": attempt}
    if not split.complete:
        return None
    if all(r["complete"] for r in split.rows.values()):
        queue.append((_Job(job.bag, merge=True), 1))
        return None
    return _split_result(job.bag, split, {}, attempt)  # the complete parts stay for a rerun

"""``stereowide-bag process-many``: ``process`` over many recordings on Ray (docs/fleet.md).

Every input bag becomes ``<out_dir>/<name>/`` exactly as ``process`` writes it: the bags are
handed out, one at a time, to a pool of Ray actors that each hold one warm matcher (weights
loaded and kernels built once per actor, not per bag).  Nothing is lost: a bag whose worker dies
is handed to a fresh worker and finished there with ``process``'s own ``--resume`` (the pairs
already written are kept, the rest computed, the output identical to an uninterrupted run); a
finished output (``output_state``) is skipped, so a rerun of the same command completes the
partial ones only.  A bag that cannot be processed is reported by name and the others go on.

Ray is an optional extra (``pip install 'stereowide_ros[fleet]'``), imported when a run starts."""

from __future__ import annotations

import glob
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

from tqdm import tqdm

from ..pipeline.pair import NodeParams
from .io import BagError, BagTopics
from .process import ProcessConfig, load_matcher, output_state, process_bag

FLEET_EXTRA = "pip install 'stereowide_ros[fleet]'"
BAG_SUFFIXES = (".db3", ".mcap")
# a bag whose worker died this many times is given up (a bag that kills every worker, e.g. by
# running it out of memory, must not stop the fleet)
MAX_ATTEMPTS = 3


@dataclass(frozen=True)
class FleetConfig:
    bags: tuple[Path, ...]  # input bags (expand_inputs), their names unique
    out_dir: Path
    params: NodeParams
    topics: BagTopics = BagTopics()
    storage: str | None = None  # None: each input's storage
    calibration_report: bool = False
    workers: int | None = None  # None: the CPUs Ray sees // threads_per_worker, at least 1
    threads_per_worker: int = 1  # torch threads (and Ray CPUs) of one matcher
    address: str | None = None  # None: a local Ray started here; "auto", "ray://host:10001"
    progress: bool = True
    # (bag name, actor) as a bag is handed to a worker: for monitoring (and the kill tests)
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

    @property
    def failed(self) -> list[BagResult]:
        return [r for r in self.results if r.failed]

    def as_json(self) -> dict:
        return {
            "workers": self.workers,
            "threads_per_worker": self.threads_per_worker,
            "worker_deaths": self.worker_deaths,
            "seconds": round(self.seconds, 3),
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
        """``cfg`` processed (resumed where a partial output is there): the BagResult fields."""
        t0 = time.perf_counter()
        if self.error:
            return {"error": self.error}
        resume = output_state(cfg.output) == "partial"
        row = {"worker_pid": os.getpid()}
        try:
            report = process_bag(replace(cfg, resume=resume), self.matcher)
        except BagError as exc:
            return {**row, "error": str(exc), "seconds": time.perf_counter() - t0}
        row.update(
            status="resumed" if report.resumed else "done",
            pairs=report.left_images,
            written=report.written,
            refused=sum(report.skipped.values()) + sum(report.rejected_images.values()),
            resumed=report.resumed,
            seconds=time.perf_counter() - t0,
            error=report.error_line(cfg.output) if report.errors else "",
        )
        if cfg.calibration_report:
            level, text = report.calibration()
            row["calibration"] = f"{'OK' if level == 0 else 'WARN'}: {text}"
        return row


# ---------------------------------------------------------------------------------- the driver
def _import_ray():
    try:
        import ray
    except ImportError as exc:
        raise BagError(f"process-many runs on Ray, which is not installed: {FLEET_EXTRA}") from exc
    return ray


def _finished(cfg: FleetConfig, bag: Path) -> BagResult | None:
    """The row of a bag whose output a previous run finished (None: not finished)."""
    out = cfg.out_dir / bag_name(bag)
    if output_state(out) != "complete":
        return None
    row = BagResult(bag_name(bag), str(bag), "skipped")
    try:
        from rosbags.rosbag2 import Reader

        with Reader(out) as r:  # the metadata's counts: no message is read
            topic = r.topics.get(cfg.topics.disparity)
            row.written = topic.msgcount if topic else 0
    except Exception as exc:  # noqa: BLE001 - rosbags raises several types for a foreign folder
        row.error = f"{out} exists but is not a readable output bag ({exc}); remove it"
    return row


def _process_config(cfg: FleetConfig, bag: Path) -> ProcessConfig:
    return ProcessConfig(
        bag,
        cfg.out_dir / bag_name(bag),
        cfg.params,
        cfg.topics,
        cfg.storage,
        None,
        False,  # one bar over bags here, not one per bag in every worker's log
        cfg.calibration_report,
    )


class _Pool:
    """The actors and which bag each is working on; a dead actor is replaced by a fresh one."""

    def __init__(self, ray, cfg: FleetConfig, n: int):
        self.ray, self.cfg = ray, cfg
        # max_concurrency 2: pid() answers while a bag is processed (the driver never hands one
        # actor two bags at a time)
        self.actor_class = ray.remote(
            num_cpus=cfg.threads_per_worker, max_restarts=0, max_concurrency=2
        )(BagWorker)
        self.idle = [self._start() for _ in range(n)]
        self.busy: dict = {}  # ObjectRef -> (actor, bag, attempt)
        # the first actor warm (or its load error) before any bag: unusable weights or an ISA
        # the CPU lacks are one error for the run, not one per bag
        error = ray.get(self.idle[0].ready.remote())
        if error:
            raise BagError(error)

    def _start(self):
        return self.actor_class.remote(self.cfg.params, self.cfg.threads_per_worker)

    def submit(self, bag: Path, attempt: int) -> None:
        actor = self.idle.pop()
        if self.cfg.on_dispatch is not None:
            self.cfg.on_dispatch(bag_name(bag), actor)
        ref = actor.process.remote(_process_config(self.cfg, bag))
        self.busy[ref] = (actor, bag, attempt)

    def next_done(self):
        """(bag, attempt, row or None for a dead worker, error text)."""
        [ref], _ = self.ray.wait(list(self.busy), num_returns=1)
        actor, bag, attempt = self.busy.pop(ref)
        try:
            row = self.ray.get(ref)
        except self.ray.exceptions.RayActorError as exc:
            self.ray.kill(actor)  # gone already; its handle is dropped for a fresh actor
            self.idle.append(self._start())
            return bag, attempt, None, _first_line(exc)
        except self.ray.exceptions.RayTaskError as exc:  # a bug, not bad input: name it, go on
            self.idle.append(actor)
            return bag, attempt, {"error": _first_line(exc.cause or exc)}, ""
        self.idle.append(actor)
        return bag, attempt, row, ""


def _first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0] if lines else ''}"


def local_ray_options() -> dict:
    """ray.init options for a Ray started on this machine alone: every Ray process listens on the
    loopback address only (by default Ray binds the machine's network address), and Ray's usage
    statistics, which it would send out of the machine, stay off unless the user turns them on."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    return {"include_dashboard": False, "_node_ip_address": "127.0.0.1"}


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
    ray = _import_ray()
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
            _run(ray, cfg, todo, rows, report)
    finally:
        if started:
            ray.shutdown()
    report.results = [rows[bag] for bag in cfg.bags]
    report.seconds = time.perf_counter() - t0
    return report


def _run(ray, cfg: FleetConfig, todo: list[Path], rows: dict, report: FleetReport) -> None:
    pool = _Pool(ray, cfg, report.workers)
    queue = [(bag, 1) for bag in reversed(todo)]  # popped from the end: input order
    with tqdm(
        total=len(cfg.bags),
        initial=len(cfg.bags) - len(todo),
        unit="bag",
        desc="bags",
        disable=None if cfg.progress else True,
    ) as bar:
        while queue or pool.busy:
            while queue and pool.idle:
                pool.submit(*queue.pop())
            bag, attempt, row, died = pool.next_done()
            if row is None:
                report.worker_deaths += 1
                if attempt < MAX_ATTEMPTS:
                    # first in line: a fresh worker resumes it from the pairs already written
                    queue.append((bag, attempt + 1))
                    continue
                row = {"error": f"its worker died {attempt} times (last: {died})"}
            result = BagResult(bag_name(bag), str(bag), "failed", attempts=attempt)
            for k, v in row.items():
                setattr(result, k, v)
            rows[bag] = result
            bar.update(1)

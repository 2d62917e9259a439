"""What a bag costs besides its frames, for docs/fleet.md's scaling model; with ``--compare``,
process-many against one ``stereowide-bag process`` per bag (docs/fleet.md's goal figures).

    python -m benchmarks.bench_fleet --bags 6 --frames 10
    python -m benchmarks.bench_fleet --compare --bags 20 --frames 10 --width 640 --height 480 \
        --max-disparity 128 --profile accurate --kills 3

Measured on synthetic bags (bag/synthetic.py) with the given weights (default: the shipped
ones): the time of one frame on a warm matcher (a long bag minus a short one, in this process),
the overhead of a bag on a warm matcher (the short bag minus its frames: opening, camera_info,
writing, the finished output), the overhead of a cold ``stereowide-bag process`` (a new process:
imports, weights, kernels), and for each ``--workers`` count a real ``process-many`` run on a
local Ray (its wall time, and the model's prediction of it from the numbers above).

``--compare``: the bags processed by one ``stereowide-bag process`` each, one after another
(every run with the machine's cores: what a user runs), then the same bags in this process on one
warm matcher with the same threads (the sequential runs' compute alone: each bag's time without
the imports, weights, kernels and first-frame warm-up a new process pays), then ``process-many``
(1 thread per worker) and, with ``--kills K``, ``process-many`` again while K workers are
SIGKILLed mid-bag.  It prints the wall times, wall / compute-alone, Ray's per-bag overhead
against a bag's compute, whether every output holds each pair once with the payloads of the
sequential runs, and the scaling model's frames/s for 1 and 100 machines like this one.
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.common import cpu_name, timed


def _params(a):
    from stereowide_ros.pipeline.params import NodeParams

    return NodeParams(weights=a.weights, max_disparity=a.max_disparity, use_compile=False)


def _bags(root: Path, a) -> tuple[Path, Path, list[Path]]:
    from stereowide_ros.bag.synthetic import write_synthetic_bag

    def bag(name, frames, seed):
        return write_synthetic_bag(
            root / "in" / name, frames, height=a.height, width=a.width, seed=seed
        ).path

    short = bag("short", a.frames, 100)
    long = bag("long", 5 * a.frames, 101)
    return short, long, [bag(f"b{i}", a.frames, i) for i in range(a.bags)]


def _warm(a, short: Path, long: Path, root: Path) -> tuple[float, float]:
    """(seconds per frame, seconds per bag besides its frames) on one warm matcher."""
    import torch

    from stereowide_ros.bag.process import ProcessConfig, load_matcher, process_bag

    torch.set_num_threads(a.threads_per_worker)
    params = _params(a)
    matcher = load_matcher(params)

    def run(bag, name):
        cfg = ProcessConfig(bag, root / name, params, progress=False)
        return timed(lambda: process_bag(cfg, matcher))

    run(short, "warmup")  # the first frame of a size pays for the kernels' set-up
    t_short = min(run(short, f"s{i}") for i in range(3))
    t_long = min(run(long, f"l{i}") for i in range(2))  # the least disturbed of two
    per_frame = (t_long - t_short) / (4 * a.frames)
    return per_frame, t_short - a.frames * per_frame


def _cold(a, short: Path, root: Path, per_frame: float) -> float:
    """Seconds a new ``stereowide-bag process`` costs besides the bag's frames."""
    cmd = [sys.executable, "-m", "stereowide_ros.bag", "process", str(short), str(root / "c")]
    cmd += ["--no-compile", "--max-disparity", str(a.max_disparity), "--no-progress"]
    if a.weights:
        cmd += ["--weights", a.weights]
    env = dict(os.environ, OMP_NUM_THREADS=str(a.threads_per_worker))
    wall = timed(lambda: subprocess.run(cmd, check=True, capture_output=True, env=env))
    return wall - a.frames * per_frame


def _fleet(a, bags: list[Path], root: Path, workers: int) -> tuple[float, float]:
    """(wall seconds of a process-many run, of which Ray's start and the actors' warm-up)."""
    from stereowide_ros.bag.fleet import FleetConfig, import_ray, local_ray_options, process_many

    ray = import_ray(local=True)

    tmp = tempfile.mkdtemp(prefix="swray")
    ray.init(num_cpus=os.cpu_count(), _temp_dir=tmp, log_to_driver=False, **local_ray_options())
    try:
        cfg = FleetConfig(
            tuple(bags),
            root / f"fleet{workers}",
            _params(a),
            workers=workers,
            threads_per_worker=a.threads_per_worker,
            progress=False,
        )
        report = process_many(cfg)
    finally:
        ray.shutdown()
    assert not report.failed, report.table()
    busy = sum(r.seconds for r in report.results) / workers
    return report.seconds, report.seconds - busy


def _once_each(path: Path, topic: str, frames: int) -> bool:
    """The output holds ``frames`` disparity images, at distinct stamps: nothing twice."""
    from stereowide_ros.bag.process import output_payloads

    stamps = [ts for t, ts, *_ in output_payloads(path) if t == topic]
    return len(stamps) == frames == len(set(stamps))


def _sequential(a, bags: list[Path], root: Path) -> list[float]:
    """Wall seconds of one new ``stereowide-bag process`` per bag, one after another."""
    walls = []
    for bag in bags:
        cmd = [sys.executable, "-m", "stereowide_ros.bag", "process", str(bag)]
        cmd += [str(root / "seq" / bag.name), "--no-progress", "--profile", a.profile]
        cmd += ["--max-disparity", str(a.max_disparity)]
        walls.append(timed(lambda: subprocess.run(cmd, check=True, capture_output=True)))
    return walls


def _compute_alone(a, bags: list[Path], root: Path) -> list[float]:
    """Seconds of each bag on one warm matcher in this process, with a process run's threads."""
    import torch

    from stereowide_ros.bag.process import ProcessConfig, load_matcher, process_bag
    from stereowide_ros.model.memory import reuse_freed_memory

    torch.set_num_threads(os.cpu_count())
    reuse_freed_memory()  # as stereowide-bag process and every fleet worker do
    params = _profile_params(a)
    matcher = load_matcher(params)
    warm = ProcessConfig(bags[0], root / "warm", params, progress=False)
    process_bag(warm, matcher)  # the first frame of a size pays for the kernels' set-up
    return [
        timed(lambda: process_bag(ProcessConfig(b, root / "alone" / b.name, params), matcher))
        for b in bags
    ]


def _profile_params(a):
    from dataclasses import replace

    from stereowide_ros.pipeline.params import profile_defaults

    return replace(profile_defaults(a.profile), max_disparity=a.max_disparity)


def _killer(ray, out: Path, kills: int, dispatched: dict, done: list) -> None:
    """SIGKILLs ``kills`` workers, one after another, each once its bag has 3 pairs written."""
    import signal

    from stereowide_ros.bag.salvage import SalvageReader

    def written(path: Path) -> int:
        try:
            with SalvageReader(path) as r:
                return sum(1 for c, _, _ in r.messages() if c.topic.endswith("disparity"))
        except OSError:
            return 0

    killed: set[str] = set()
    while len(done) < kills:
        for name, actor in list(dispatched.items()):
            if name in killed or written(out / name) < 3:
                continue
            try:
                os.kill(ray.get(actor.pid.remote(), timeout=10), signal.SIGKILL)
            except (ray.exceptions.RayError, ProcessLookupError):
                continue  # finished or gone already: the next one
            killed.add(name)
            done.append(name)
            break
        time.sleep(0.2)


def _fleet_run(a, bags: list[Path], out: Path, kills: int = 0):
    """A process-many run (2 workers of 1 thread here), with ``kills`` workers SIGKILLed."""
    import threading

    from stereowide_ros.bag.fleet import FleetConfig, import_ray, local_ray_options, process_many

    ray = import_ray(local=True)

    tmp = tempfile.mkdtemp(prefix="swray")
    dispatched: dict = {}
    killed: list = []
    t0 = time.perf_counter()
    ray.init(num_cpus=os.cpu_count(), _temp_dir=tmp, log_to_driver=False, **local_ray_options())
    try:
        cfg = FleetConfig(
            tuple(bags),
            out,
            _profile_params(a),
            workers=a.fleet_workers,
            threads_per_worker=1,
            progress=False,
            on_dispatch=lambda name, actor: dispatched.__setitem__(name, actor),
        )
        killer = threading.Thread(
            target=_killer, args=(ray, out, kills, dispatched, killed), daemon=True
        )
        if kills:
            killer.start()
        report = process_many(cfg)
    finally:
        ray.shutdown()
    return report, time.perf_counter() - t0, killed


def _dispatch_gap(results) -> float:
    """Mean seconds on a worker from the end of one bag to the start of its next one."""
    by_worker: dict[int, list] = {}
    for r in results:
        by_worker.setdefault(r.worker_pid, []).append((r.started_at, r.ended_at))
    gaps = [
        b[0] - a[1] for runs in by_worker.values() for a, b in zip(sorted(runs), sorted(runs)[1:])
    ]
    return sum(gaps) / len(gaps) if gaps else 0.0


def compare(a) -> int:
    from stereowide_ros.bag.process import output_payloads
    from stereowide_ros.bag.synthetic import write_synthetic_bag

    topic = "/stereo/disparity"
    print(
        f"machine: {cpu_name()}, {os.cpu_count()} CPUs; {a.bags} bags x {a.frames} pairs of "
        f"{a.width}x{a.height}, D = {a.max_disparity}, profile {a.profile}"
    )
    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        bags = [
            write_synthetic_bag(
                root / "in" / f"b{i:02d}",
                a.frames,
                height=a.height,
                width=a.width,
                max_disp=min(a.max_disparity * 0.8, 96.0),
                seed=i,
            ).path
            for i in range(a.bags)
        ]
        seq = _sequential(a, bags, root)
        alone = _compute_alone(a, bags, root)
        fleet, fleet_wall, _ = _fleet_run(a, bags, root / "fleet")
        assert not fleet.failed, fleet.table()
        same = all(
            output_payloads(root / "fleet" / b.name) == output_payloads(root / "seq" / b.name)
            for b in bags
        )
        once = all(_once_each(root / "fleet" / b.name, topic, a.frames) for b in bags)
        busy = sum(r.seconds for r in fleet.results)
        # ray.init and shutdown (outside process_many) and the actors' warm-up: once per run
        start = fleet_wall - fleet.seconds + fleet.startup_seconds
        # the rest of the run's time that is not a worker inside process_bag, per bag: handing
        # it out, its result, an idle worker at the end
        overhead = ((fleet_wall - start) * fleet.workers - busy) / a.bags
        bag_compute = sum(alone) / a.bags
        gap = _dispatch_gap(fleet.results)
        print(
            f"sequential stereowide-bag process x {a.bags}: {sum(seq):.1f} s "
            f"({sum(seq) / a.bags:.2f} s per bag)"
        )
        print(
            f"their compute alone (one warm matcher, {os.cpu_count()} threads): "
            f"{sum(alone):.1f} s ({bag_compute:.2f} s per bag); start-up per run "
            f"{(sum(seq) - sum(alone)) / a.bags:.2f} s"
        )
        print(
            f"process-many, {fleet.workers} workers x 1 thread: {fleet_wall:.1f} s wall "
            f"(of which Ray's start and stop and the actors' warm-up {start:.1f} s) = "
            f"{fleet_wall / sum(alone):.3f}x the compute alone, "
            f"{fleet_wall / sum(seq):.3f}x the sequential runs"
        )
        print(
            "per-bag overhead on warm workers ((wall - start) x workers - their bag time, per "
            f"bag): "
            f"{overhead:.2f} s = {100 * overhead / bag_compute:.1f} % of a bag's compute"
        )
        print(
            f"of which between two bags on one worker (Ray's dispatch: the end of one to the "
            f"start of the next): {gap * 1e3:.1f} ms = {100 * gap / bag_compute:.2f} % of a bag's "
            "compute; the rest is the workers' warm-up after the first and the last bags' "
            "imbalance"
        )
        print(f"payloads identical to the sequential runs: {same}; every pair once: {once}")
        per_frame_1t = busy / (a.bags * a.frames)  # one worker's seconds per frame, 1 thread
        worker_bag = busy / a.bags
        for machines in (1, 100):
            cores = machines * os.cpu_count()
            rate = cores * a.frames / (worker_bag + overhead)
            print(
                f"model: {machines} machine(s) like this one ({cores} workers x 1 thread): "
                f"{rate:.1f} frames/s (a worker: {per_frame_1t:.3f} s per frame, "
                f"{overhead:.2f} s per bag besides)"
            )
        if a.kills:
            kr, kwall, killed = _fleet_run(a, bags, root / "killed", a.kills)
            ok = not kr.failed and all(
                output_payloads(root / "killed" / b.name) == output_payloads(root / "seq" / b.name)
                for b in bags
            )
            once = all(_once_each(root / "killed" / b.name, topic, a.frames) for b in bags)
            print(
                f"with {len(killed)} of {a.kills} workers SIGKILLed mid-bag "
                f"({', '.join(killed)}): "
                f"{kr.worker_deaths} deaths, {len(kr.failed)} failed bags, {kwall:.1f} s wall; "
                f"every bag complete and identical: {ok}; every pair once: {once}"
            )
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bags", type=int, default=6, help="bags of the process-many runs")
    ap.add_argument("--frames", type=int, default=10, help="frames of each bag")
    ap.add_argument("--height", type=int, default=64, help="image height")
    ap.add_argument("--width", type=int, default=96, help="image width")
    ap.add_argument("--max-disparity", type=int, default=16, help="the node's max_disparity")
    ap.add_argument("--weights", default="", help="checkpoint (default: the shipped one)")
    ap.add_argument("--threads-per-worker", type=int, default=1, help="torch threads per worker")
    ap.add_argument(
        "--workers", default="1,2", help="comma-separated worker counts of the fleet runs"
    )
    ap.add_argument(
        "--compare",
        action="store_true",
        help="process-many against one stereowide-bag process per bag (see the docstring)",
    )
    ap.add_argument("--profile", default="accurate", help="the node profile of --compare")
    ap.add_argument(
        "--kills", type=int, default=0, help="--compare: workers SIGKILLed in a second fleet run"
    )
    ap.add_argument(
        "--fleet-workers",
        type=int,
        default=None,
        help="--compare: process-many's workers (default: its own, the CPUs // 1 thread)",
    )
    a = ap.parse_args()
    if a.compare:
        return compare(a)
    print(
        f"machine: {cpu_name()}, {os.cpu_count()} CPUs; {a.bags} bags x {a.frames} frames of "
        f"{a.width}x{a.height}, D = {a.max_disparity}, {a.threads_per_worker} thread(s) per worker"
    )
    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        short, long, bags = _bags(root, a)
        per_frame, per_bag = _warm(a, short, long, root)
        cold = _cold(a, short, root, per_frame)
        print(f"warm matcher: {per_frame * 1e3:.1f} ms per frame ({1 / per_frame:.1f} frames/s)")
        print(f"per-bag overhead, warm matcher: {per_bag:.2f} s")
        print(f"per-bag overhead, a new stereowide-bag process: {cold:.2f} s")
        bag_s = a.frames * per_frame + per_bag
        for w in (int(x) for x in a.workers.split(",")):
            wall, fixed = _fleet(a, bags, root, w)
            model = math.ceil(a.bags / w) * bag_s
            print(
                f"process-many --workers {w}: {wall:.1f} s wall, of which {fixed:.1f} s Ray start "
                f"and warm-up; the model's bag time ceil({a.bags}/{w}) x {bag_s:.2f} s = "
                f"{model:.1f} s, measured {wall - fixed:.1f} s"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())

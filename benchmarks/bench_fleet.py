"""What a bag costs besides its frames, for docs/fleet.md's scaling model.

    python -m benchmarks.bench_fleet --bags 6 --frames 10

Measured on synthetic bags (bag/synthetic.py) with the given weights (default: the shipped
ones): the time of one frame on a warm matcher (a long bag minus a short one, in this process),
the overhead of a bag on a warm matcher (the short bag minus its frames: opening, camera_info,
writing, the finished output), the overhead of a cold ``stereowide-bag process`` (a new process:
imports, weights, kernels), and for each ``--workers`` count a real ``process-many`` run on a
local Ray (its wall time, and the model's prediction of it from the numbers above).
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import tempfile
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
    import ray

    from stereowide_ros.bag.fleet import FleetConfig, local_ray_options, process_many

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
    a = ap.parse_args()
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

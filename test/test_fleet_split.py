"""A bag split by bag time into parts (bag/fleet.py): the parts, each computed alone and merged,
are the single-process output, including the pair whose right image was recorded after the cut;
on a real local Ray the parts of a bag run on both workers, a worker killed mid-part has its part
resumed, and a rerun after a crash keeps the finished parts and writes a stopped merge again."""

import os
import shutil
import signal
import tempfile
import threading
import time
from dataclasses import replace

import pytest
from rosbags.rosbag2 import Reader, Writer

from stereowide_ros.bag.fleet import (
    PLAN,
    FleetConfig,
    local_ray_options,
    parts_dir,
    process_many,
    splittable,
)
from stereowide_ros.bag.io import BAG_VERSION, STORAGES, BagTopics, bag_qos, typestore
from stereowide_ros.bag.process import (
    output_payloads,
    SIDECAR,
    ProcessConfig,
    bag_span,
    merge_parts,
    process_bag,
    split_ranges,
)
from stereowide_ros.bag.salvage import SalvageReader
from stereowide_ros.bag.synthetic import write_synthetic_bag
from stereowide_ros.pipeline.params import NodeParams

T = BagTopics()
PERIOD_NS = 100_000_000  # write_synthetic_bag's 10 Hz
RIGHT_LAG_NS = 60_000_000  # the right images recorded this long after their left


def _params(weights, **kw) -> NodeParams:
    return NodeParams(
        weights=weights, use_compile=False, max_disparity=16, publish_depth=True, **kw
    )


def _lagging_bag(tmp_path, n, storage="sqlite3", seed=3):
    """A synthetic bag whose right images (and right camera_infos) are recorded RIGHT_LAG_NS after
    their left images, as a recorder receiving the two streams apart does."""
    src = write_synthetic_bag(tmp_path / "src", n, seed=seed).path
    dst = tmp_path / f"lag-{storage}"
    qos = [bag_qos(reliable=True, depth=10)]
    with Reader(src) as r, Writer(dst, version=BAG_VERSION, storage_plugin=STORAGES[storage]) as w:
        conns = {
            c.topic: w.add_connection(
                c.topic, c.msgtype, typestore=typestore(), offered_qos_profiles=qos
            )
            for c in r.connections
        }
        msgs = [
            (ts + (RIGHT_LAG_NS if c.topic in (T.right_image, T.right_info) else 0), c.topic, raw)
            for c, ts, raw in r.messages()
        ]
        for ts, topic, raw in sorted(msgs, key=lambda m: m[0]):
            w.write(conns[topic], ts, bytes(raw))
    shutil.rmtree(src)
    return dst


def test_split_ranges_cut_the_span_into_contiguous_parts():
    assert split_ranges((10, 1000, 1999), 10) is None  # no more than max_frames: whole
    ranges = split_ranges((10, 1000, 1999), 3)
    assert len(ranges) == 4
    assert ranges[0][0] == 1000 and ranges[-1][1] == 2000
    assert all(a[1] == b[0] for a, b in zip(ranges, ranges[1:]))
    assert all(start < stop for start, stop in ranges)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_parts_merged_are_the_whole_bag_across_a_cut_between_left_and_right(
    tmp_path, weights, storage
):
    bag = _lagging_bag(tmp_path, 9, storage)
    params = _params(weights)
    whole = tmp_path / "whole"
    full = process_bag(ProcessConfig(bag, whole, params, progress=False))
    assert full.written == 9
    count, start, end = bag_span(bag, T)
    assert count == 9
    # cuts between frame 2's (4's) left image and its right image, recorded RIGHT_LAG_NS later
    cut1, cut2 = (
        start + 2 * PERIOD_NS + RIGHT_LAG_NS // 2,
        start + 4 * PERIOD_NS + RIGHT_LAG_NS // 2,
    )
    ranges = [(start, cut1), (cut1, cut2), (cut2, end + 1)]
    parts, written, lefts = [], 0, 0
    for k, rng in enumerate(ranges):
        cfg = ProcessConfig(
            bag, tmp_path / "parts" / str(k), params, progress=False, time_range=rng
        )
        report = process_bag(cfg)
        written, lefts = written + report.written, lefts + report.left_images
        parts.append(cfg.output)
    assert (written, lefts) == (9, 9)  # every pair once, in the part of its left image
    merged = ProcessConfig(bag, tmp_path / "merged", params, progress=False)
    assert merge_parts(merged, parts) == 9
    assert output_payloads(merged.output) == output_payloads(whole)
    assert not (merged.output / SIDECAR).exists()
    with Reader(merged.output) as a, Reader(whole) as b:
        assert [c.topic for c in a.connections] == [c.topic for c in b.connections]
        assert (a.start_time, a.end_time) == (b.start_time, b.end_time)


def test_a_stopped_merge_is_written_again_and_a_complete_output_is_never_overwritten(
    tmp_path, weights
):
    bag = write_synthetic_bag(tmp_path / "in", 4).path
    params = _params(weights)
    count, start, end = bag_span(bag, T)
    mid = start + 2 * PERIOD_NS
    parts = []
    for k, rng in enumerate([(start, mid), (mid, end + 1)]):
        cfg = ProcessConfig(bag, tmp_path / "p" / str(k), params, progress=False, time_range=rng)
        process_bag(cfg)
        parts.append(cfg.output)
    out = tmp_path / "out"
    out.mkdir()
    (out / SIDECAR).write_text("{}")  # a merge killed right after it began
    merge_parts(ProcessConfig(bag, out, params), parts)
    process_bag(ProcessConfig(bag, tmp_path / "whole", params, progress=False))
    assert output_payloads(out) == output_payloads(tmp_path / "whole")
    with pytest.raises(Exception, match="refusing to overwrite"):
        merge_parts(ProcessConfig(bag, out, params), parts)


def test_only_pair_independent_outputs_are_split(weights):
    def cfg(**kw):
        return FleetConfig((), tempfile.gettempdir(), **kw)

    assert splittable(cfg(params=_params(weights)))
    assert not splittable(cfg(params=_params(weights), split_frames=0))
    assert not splittable(cfg(params=_params(weights, approximate_sync=True)))
    points = _params(weights, publish_points=True, points_every_n=2)
    assert not splittable(cfg(params=points))
    assert not splittable(cfg(params=_params(weights), calibration_report=True))
    assert not splittable(cfg(params=_params(weights), png_dir=tempfile.gettempdir()))


# ----------------------------------------------------------------------------------- on real Ray
ray = pytest.importorskip("ray")


@pytest.fixture(scope="module")
def ray_session():
    """One local Ray for the module (its start-up would dominate every test); a short temp dir:
    Ray's socket paths must stay within 107 bytes."""
    tmp = tempfile.mkdtemp(prefix="swray")
    ray.init(num_cpus=2, _temp_dir=tmp, log_to_driver=False, **local_ray_options())
    yield
    ray.shutdown()
    shutil.rmtree(tmp, ignore_errors=True)


def _written(out) -> int:
    try:
        with SalvageReader(out) as r:
            return sum(1 for c, _, _ in r.messages() if c.topic == T.disparity)
    except (OSError, FileNotFoundError):
        return 0


def test_a_split_bag_with_a_killed_worker_is_the_single_process_output(
    ray_session, tmp_path, weights
):
    bag = _lagging_bag(tmp_path, 24, "mcap")
    whole = tmp_path / "whole"
    process_bag(ProcessConfig(bag, whole, _params(weights), progress=False))
    out = tmp_path / "out"
    actors = {}
    cfg = FleetConfig(
        (bag,),
        out,
        _params(weights),
        progress=False,
        split_frames=8,
        on_dispatch=actors.setdefault,
    )
    result = {}
    run = threading.Thread(target=lambda: result.update(report=process_many(cfg)))
    run.start()
    first = parts_dir(out / bag.name) / "000"
    end = time.monotonic() + 120
    while _written(first) < 2:
        assert run.is_alive() and time.monotonic() < end, "part 0 never got 2 pairs in"
        time.sleep(0.05)
    os.kill(ray.get(actors[f"{bag.name}:000"].pid.remote()), signal.SIGKILL)
    run.join(240)
    assert not run.is_alive()
    report = result["report"]
    assert report.worker_deaths == 1 and not report.failed, report.table()
    [row] = report.results
    assert (row.parts, row.pairs, row.written, row.status) == (3, 24, 24, "resumed"), row
    assert row.attempts == 2 and row.resumed >= 1
    # the three parts ran on both workers
    assert {f"{bag.name}:{k:03d}" for k in range(3)} <= set(actors)
    assert output_payloads(out / bag.name) == output_payloads(whole)
    assert not parts_dir(out / bag.name).exists()


def test_a_rerun_keeps_the_finished_parts_and_writes_a_stopped_merge_again(
    ray_session, tmp_path, weights
):
    bag = write_synthetic_bag(tmp_path / "in" / "b", 12, seed=4).path
    out = tmp_path / "out"
    cfg = FleetConfig((bag,), out, _params(weights), progress=False, split_frames=5)
    # what a driver killed during the merge leaves: the plan, complete parts, a partial output
    first = process_many(cfg)
    assert not first.failed and first.results[0].parts == 3, first.table()
    reference = output_payloads(out / "b")
    shutil.rmtree(out)
    parts = parts_dir(out / "b")
    plan = split_ranges(bag_span(bag, T), 5)
    parts.mkdir(parents=True)
    (parts / PLAN).write_text(f'{{"ranges": {[list(r) for r in plan]}, "pairs": 12}}')
    for k, rng in enumerate(plan[:2]):
        pc = ProcessConfig(bag, parts / f"{k:03d}", cfg.params, progress=False, time_range=rng)
        process_bag(pc)
    (out / "b").mkdir()
    (out / "b" / SIDECAR).write_text("{}")
    dispatched = []
    rerun = replace(cfg, on_dispatch=lambda label, actor: dispatched.append(label))
    report = process_many(rerun)
    [row] = report.results
    assert not report.failed and row.written == 12 and row.status == "resumed", report.table()
    # the finished parts are merged as they are, not computed again
    assert dispatched == ["b:002", "b:merge"]
    assert output_payloads(out / "b") == reference
    assert not parts.exists()


def test_parts_of_a_split_run_are_not_used_by_a_run_that_must_not_split(
    ray_session, tmp_path, weights
):
    """A rerun with --report (whose calibration schedule counts pairs from the bag's start)
    processes the bag whole and drops the parts an earlier split run left."""
    bag = write_synthetic_bag(tmp_path / "in" / "b", 6, seed=6).path
    out = tmp_path / "out"
    parts = parts_dir(out / "b")
    parts.mkdir(parents=True)
    plan = split_ranges(bag_span(bag, T), 3)
    (parts / PLAN).write_text(f'{{"ranges": {[list(r) for r in plan]}, "pairs": 6}}')
    dispatched = []
    cfg = FleetConfig(
        (bag,),
        out,
        _params(weights),
        progress=False,
        split_frames=3,
        calibration_report=True,
        on_dispatch=lambda label, actor: dispatched.append(label),
    )
    report = process_many(cfg)
    assert not report.failed and report.results[0].parts == 1, report.table()
    assert dispatched == ["b"] and not parts.exists()
    assert report.results[0].calibration.startswith(("OK", "WARN"))


def test_png_dir_gets_each_bags_pictures_in_a_folder_of_its_name(ray_session, tmp_path, weights):
    from stereowide_ros.cli.bag import main

    for name, n in (("a", 3), ("b", 2)):
        write_synthetic_bag(tmp_path / "in" / name, n, seed=len(name) + n)
    out, png = tmp_path / "out", tmp_path / "png"
    args = [str(tmp_path / "in" / "*"), "--out", str(out), "--png-dir", str(png)]
    flags = ["--weights", weights, "--no-compile", "--max-disparity", "16", "--no-progress"]
    assert main(["process-many", *args, *flags]) == 0
    assert sorted(p.name for p in png.iterdir()) == ["a", "b"]
    assert [len(list((png / n).glob("*.png"))) for n in ("a", "b")] == [3, 2]

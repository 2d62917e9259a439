"""stereowide-bag process-many on a real local Ray (2 workers): every output bag has the payloads
of the single-bag tool's, a worker killed mid-bag has the bag resumed on another to the same
payloads, a damaged bag is named while the others complete (exit code 2), and a rerun after an
interrupted run finishes the partial bag without redoing the finished ones."""

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

import pytest

from stereowide_ros.bag.fleet import FleetConfig, local_ray_options, process_many
from stereowide_ros.bag.io import BagTopics
from stereowide_ros.bag.process import output_payloads
from stereowide_ros.bag.salvage import SalvageReader
from stereowide_ros.bag.synthetic import write_synthetic_bag
from stereowide_ros.cli.bag import main
from stereowide_ros.pipeline.params import NodeParams

ray = pytest.importorskip("ray")

TOPIC = BagTopics().disparity
FLAGS = ["--no-compile", "--max-disparity", "16", "--no-progress", "--depth"]


@pytest.fixture(scope="module")
def ray_session():
    """One local Ray for the module: its start-up (~10 s here) would dominate every test.  A
    short temp dir of its own: Ray's socket paths under it must stay within 107 bytes."""
    tmp = tempfile.mkdtemp(prefix="swray")
    ray.init(num_cpus=2, _temp_dir=tmp, log_to_driver=False, **local_ray_options())
    yield
    ray.shutdown()
    shutil.rmtree(tmp, ignore_errors=True)


def _single(bag, out, weights):
    """The single-bag tool's output, the reference."""
    assert main(["process", str(bag), str(out), "--weights", weights, *FLAGS]) == 0
    return output_payloads(out)


def _written(out) -> int:
    try:
        with SalvageReader(out) as r:
            return sum(1 for c, _, _ in r.messages() if c.topic == TOPIC)
    except (OSError, FileNotFoundError):
        return 0


def _config(bags, out, weights, **kw) -> FleetConfig:
    params = NodeParams(weights=weights, use_compile=False, max_disparity=16, publish_depth=True)
    return FleetConfig(tuple(bags), out, params, progress=False, **kw)


def test_a_local_ray_uses_and_listens_on_loopback_only(tmp_path):
    """As process-many starts it, in a fresh process without the tests' environment: Ray's node
    address, its GCS and every TCP port its processes listen on are 127.0.0.1 (by default Ray
    turns 127.0.0.1 into the machine's network address and listens there)."""
    code = (
        "import psutil, sys\n"
        "from stereowide_ros.bag.fleet import import_ray, local_ray_options\n"
        "ray = import_ray(local=True)\n"
        f"ray.init(num_cpus=1, _temp_dir={str(tempfile.mkdtemp(prefix='swray'))!r}, "
        "**local_ray_options())\n"
        "ray.get(ray.remote(lambda: 0).remote())\n"
        "procs = [psutil.Process()] + psutil.Process().children(recursive=True)\n"
        "ports = {c.laddr.ip.removeprefix('::ffff:') for p in procs "
        "for c in p.net_connections('inet') if c.status == psutil.CONN_LISTEN}\n"
        "print(sorted({n['NodeManagerAddress'] for n in ray.nodes()}), "
        "ray.get_runtime_context().gcs_address.rsplit(':', 1)[0], sorted(ports))\n"
        "ray.shutdown()\n"
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[0] == "['127.0.0.1'] 127.0.0.1 ['127.0.0.1']", out.stdout


def test_without_ray_one_line_names_the_extra(tmp_path, monkeypatch, capsys):
    bag = write_synthetic_bag(tmp_path / "a", 1)
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    args = ["process-many", str(bag.path), "--out", str(tmp_path / "o"), "--weights", "x.pt"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install 'stereowide_ros[fleet]'" in err, err


def test_every_bag_as_the_single_bag_tool_writes_it(ray_session, tmp_path, weights, capsys):
    bags = [
        write_synthetic_bag(tmp_path / "in" / "a", 4, storage="mcap", seed=1).path,
        write_synthetic_bag(tmp_path / "in" / "b", 3, storage="sqlite3", seed=2).path,
        write_synthetic_bag(tmp_path / "in" / "c", 4, compression="png", seed=3).path,
    ]
    listing = tmp_path / "bags.txt"
    listing.write_text(f"# a list file and a glob\n{bags[0]}\n\n")
    out, report = tmp_path / "out", tmp_path / "report.json"
    args = [listing, str(tmp_path / "in" / "[bc]"), "--out", out, "--report-json", report]
    assert main(["process-many", *map(str, args), "--weights", weights, *FLAGS]) == 0
    table = capsys.readouterr().out
    got = json.loads(report.read_text())
    assert got["workers"] == 2 and got["threads_per_worker"] == 1
    assert [(b["bag"], b["status"], b["written"]) for b in got["bags"]] == [
        ("a", "done", 4),
        ("b", "done", 3),
        ("c", "done", 4),
    ]
    assert len({b["worker_pid"] for b in got["bags"]}) == 2  # both workers were used
    # the timeline on the workers: each bag after its start, one worker's bags one at a time
    assert all(0 < b["started_at"] < b["ended_at"] for b in got["bags"])
    for pid in {b["worker_pid"] for b in got["bags"]}:
        runs = sorted(
            (b["started_at"], b["ended_at"]) for b in got["bags"] if b["worker_pid"] == pid
        )
        assert all(x[1] <= y[0] for x, y in zip(runs, runs[1:])), runs
    assert "bag" in table and "refused" in table and "3 bag(s)" in table
    for bag in bags:
        assert output_payloads(out / bag.name) == _single(
            bag, tmp_path / "ref" / bag.name, weights
        )


def test_killed_worker_has_its_bag_resumed_identically(ray_session, tmp_path, weights):
    big = write_synthetic_bag(tmp_path / "in" / "big", 30, storage="mcap").path
    small = write_synthetic_bag(tmp_path / "in" / "small", 3, seed=5).path
    out = tmp_path / "out"
    actors = {}
    cfg = _config([big, small], out, weights, on_dispatch=actors.setdefault)
    result = {}
    run = threading.Thread(target=lambda: result.update(report=process_many(cfg)))
    run.start()
    end = time.monotonic() + 120
    while "big" not in actors or _written(out / "big") < 3:
        assert run.is_alive() and time.monotonic() < end, "the big bag never got 3 pairs in"
        time.sleep(0.05)
    os.kill(ray.get(actors["big"].pid.remote()), signal.SIGKILL)
    run.join(180)
    assert not run.is_alive()
    report = result["report"]
    assert report.worker_deaths == 1 and not report.failed, report.table()
    row = {r.bag: r for r in report.results}["big"]
    assert row.attempts == 2 and row.status == "resumed" and row.resumed >= 2, row
    assert row.written == 30
    assert output_payloads(out / "big") == _single(big, tmp_path / "ref", weights)
    assert not (out / "big" / "stereowide-process.json").exists()


def test_a_damaged_bag_is_named_and_the_others_complete(ray_session, tmp_path, weights, capsys):
    write_synthetic_bag(tmp_path / "in" / "good", 3)
    cut = write_synthetic_bag(tmp_path / "in" / "cut", 8, storage="mcap", seed=7).path
    [f] = cut.glob("*.mcap")
    with open(f, "r+b") as fh:
        fh.truncate(int(f.stat().st_size * 0.6))
    junk = tmp_path / "in" / "junk"
    junk.mkdir()
    (junk / "metadata.yaml").write_text("not: [a bag")
    out = tmp_path / "out"
    args = ["process-many", str(tmp_path / "in" / "*"), "--out", str(out), "--weights", weights]
    assert main([*args, *FLAGS]) == 2
    cap = capsys.readouterr()
    assert cap.err.count("\n") == 1 and "2 of 3 bag(s) failed" in cap.err, cap.err
    assert "cut" in cap.err and "junk" in cap.err
    rows = {line.split()[0]: line for line in cap.out.splitlines()[1:4]}
    assert "damaged" in rows["cut"] and "cannot read" in rows["junk"], cap.out
    assert rows["good"].split()[1:4] == ["done", "3", "3"]
    assert _written(out / "good") == 3 and 0 < _written(out / "cut") < 8
    assert not (out / "junk").exists()


def test_a_rerun_completes_an_interrupted_run_without_redoing(ray_session, tmp_path, weights):
    done = write_synthetic_bag(tmp_path / "in" / "done", 3).path
    part = write_synthetic_bag(tmp_path / "in" / "part", 30, seed=9).path
    out = tmp_path / "out"
    report = process_many(_config([done], out, weights))
    assert not report.failed
    before = {p: p.stat().st_mtime_ns for p in (out / "done").iterdir()}
    # an interrupted run's partial output: the single-bag tool killed after a few pairs
    cmd = [sys.executable, "-m", "stereowide_ros.bag", "process", str(part), str(out / "part")]
    proc = subprocess.Popen([*cmd, "--weights", weights, *FLAGS], stderr=subprocess.DEVNULL)
    end = time.monotonic() + 120
    while proc.poll() is None and _written(out / "part") < 3 and time.monotonic() < end:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    if proc.returncode == 0:
        pytest.skip("the run finished before the kill (machine too fast for this bag)")
    report = process_many(_config([done, part], out, weights))
    rows = {r.bag: r for r in report.results}
    assert rows["done"].status == "skipped" and rows["done"].written == 3
    assert {p: p.stat().st_mtime_ns for p in (out / "done").iterdir()} == before
    assert rows["part"].status == "resumed" and rows["part"].resumed >= 2, rows["part"]
    assert output_payloads(out / "part") == _single(part, tmp_path / "ref", weights)

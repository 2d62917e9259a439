"""The node as users run it: the installed executable, real DDS, a separate publisher process."""
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters

from stereowide_ros import InferenceConfig, ReadoutConfig, StereoMatcher
from stereowide_ros.data.synthetic import SyntheticConfig, make_pair

from node_harness import BASELINE, FX, Driver, NodeProcess, disparity_array, stamp


@pytest.fixture(scope="module")
def pair():
    return make_pair(SyntheticConfig(height=64, width=96, max_disp=20, n_objects=2), seed=7)


def _base(weights, **kw):
    return {"weights": weights, "use_compile": False, "max_disparity": 24, **kw}


def _set_param(driver, node_name, name, value):
    cli = driver.node.create_client(SetParameters, f"{node_name}/set_parameters")
    assert cli.wait_for_service(timeout_sec=20)
    pv = ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=value)
    fut = cli.call_async(SetParameters.Request(parameters=[Parameter(name=name, value=pv)]))
    end = time.monotonic() + 20
    while not fut.done() and time.monotonic() < end:
        time.sleep(0.05)
    assert fut.done()
    return fut.result().results[0]


def test_publishes_disparity_as_the_library_computes(weights, pair):
    drv = Driver(ns="/t1")
    try:
        with NodeProcess(_base(weights), ns="/t1") as node:
            drv.wait_for_node()
            drv.publish_pair(pair.left, pair.right, stamp(100, 5))
            assert drv.wait_for(1, 30), node.output
            m = drv.received[0]
    finally:
        drv.close()
    assert m.header.stamp.sec == 100 and m.header.stamp.nanosec == 5
    assert m.header.frame_id == "cam_left_optical"
    assert m.image.header == m.header
    assert (m.image.width, m.image.height, m.image.encoding) == (96, 64, "32FC1")
    assert m.f == pytest.approx(FX) and m.t == pytest.approx(BASELINE)
    assert m.min_disparity == 0.0 and m.max_disparity == 24.0 and m.delta_d == 1.0
    vw = m.valid_window
    assert (vw.x_offset, vw.y_offset, vw.width, vw.height) == (24, 0, 96 - 24, 64)
    d = disparity_array(m)
    expected = StereoMatcher.from_checkpoint(weights, inference=InferenceConfig(use_compile=False)) \
        .compute(pair.left, pair.right, 24, ReadoutConfig())
    want = np.where(expected.valid, expected.disparity, -1.0)
    assert np.array_equal(d, want)   # the node adds no error of its own
    assert d.min() >= -1.0 and d.max() <= 24.0


def test_runtime_max_disparity_and_refusal(weights, pair):
    drv = Driver(ns="/t2")
    try:
        with NodeProcess(_base(weights), ns="/t2") as node:
            drv.wait_for_node()
            drv.publish_pair(pair.left, pair.right, stamp(1))
            assert drv.wait_for(1, 30), node.output
            res = _set_param(drv, "/t2/stereowide", "max_disparity", 8)
            assert res.successful, res.reason
            drv.publish_pair(pair.left, pair.right, stamp(2))
            assert drv.wait_for(2, 30), node.output
            bad = _set_param(drv, "/t2/stereowide", "max_disparity", 5000)
            assert not bad.successful and bad.reason
            drv.publish_pair(pair.left, pair.right, stamp(3))
            assert drv.wait_for(3, 30), node.output
    finally:
        drv.close()
    first, second, third = drv.received[:3]
    assert first.max_disparity == 24 and second.max_disparity == 8 and third.max_disparity == 8
    d2 = disparity_array(second)
    assert d2.max() <= 8 and not np.array_equal(disparity_array(first), d2)


@pytest.mark.parametrize("approximate", [True, False])
def test_sync_policies(weights, pair, approximate):
    ns = f"/t3{'a' if approximate else 'e'}"
    params = _base(weights, approximate_sync=approximate, approximate_sync_tolerance_seconds=0.01)
    drv = Driver(ns=ns)
    try:
        with NodeProcess(params, ns=ns) as node:
            drv.wait_for_node()
            for i in range(3):   # right image 5 ms after the left one
                drv.publish_pair(pair.left, pair.right, stamp(10 + i), right_stamp=stamp(10 + i, 5_000_000))
                time.sleep(0.3)
            got = drv.wait_for(1, 20 if approximate else 6)
            out = node.output
    finally:
        drv.close()
    if approximate:
        assert got, out
        assert drv.received[0].header.stamp.sec == 10   # stamped with the left image
    else:
        assert not got and not drv.received


@pytest.mark.parametrize("reliable", [True, False])
def test_best_effort_driver_and_reliable_player_are_received(weights, pair, reliable):
    ns = f"/t4{'r' if reliable else 'b'}"
    drv = Driver(ns=ns, reliable_input=reliable)
    try:
        with NodeProcess(_base(weights), ns=ns) as node:
            drv.wait_for_node()
            for i in range(3):
                drv.publish_pair(pair.left, pair.right, stamp(20 + i))
                time.sleep(0.5)
            assert drv.wait_for(1, 20), node.output
    finally:
        drv.close()


def test_unsupported_encoding_is_logged_and_skipped(weights, pair):
    drv = Driver(ns="/t5")
    try:
        with NodeProcess(_base(weights), ns="/t5") as node:
            drv.wait_for_node()
            f32 = pair.left.astype(np.float32)
            drv.publish_pair(f32, f32, stamp(30), encoding="32FC1")
            assert node.wait_for_output("unsupported encoding '32FC1'", 20), node.output
            drv.publish_pair(pair.left, pair.right, stamp(31))
            assert drv.wait_for(1, 20), node.output
            assert node.proc.poll() is None
    finally:
        drv.close()
    assert [m.header.stamp.sec for m in drv.received] == [31]


def test_confidence_and_no_camera_info(weights, pair):
    drv = Driver(ns="/t6")
    try:
        with NodeProcess(_base(weights, publish_confidence=True), ns="/t6") as node:
            drv.wait_for_node()
            drv.publish_pair(pair.left, pair.right, stamp(40), info=False)
            assert drv.wait_for(1, 30), node.output
            end = time.monotonic() + 5
            while not drv.confidence and time.monotonic() < end:
                time.sleep(0.05)
            assert node.wait_for_output("no valid camera_info", 5)
    finally:
        drv.close()
    m = drv.received[0]
    assert m.f == 0.0 and m.t == 0.0
    c = drv.confidence[0]
    assert c.encoding == "32FC1" and c.header.stamp == m.header.stamp
    conf = np.frombuffer(c.data, "<f4")
    assert conf.size == 96 * 64 and (conf > 0).all() and (conf <= 1.0001).all()


def test_bad_weights_exit_nonzero(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    for path in (bad, tmp_path / "missing.pt"):
        with NodeProcess({"weights": str(path)}) as node:
            node.proc.wait(60)
            assert node.proc.returncode == 2, node.output
            assert "cannot start" in node.output and str(path) in node.output


def test_kitti_size_disparity_reaches_best_effort_subscriber(weights):
    """The node's own 1242x375 32FC1 output, best-effort, to another process: >= 95 % arrive with
    the shipped Fast DDS profile (benchmarks/bench_dds.py measures the loss without it)."""
    rng = np.random.default_rng(0)
    left = rng.integers(0, 255, (375, 1242), dtype=np.uint8)
    right = np.roll(left, -10, axis=1)
    drv = Driver(ns="/t7", best_effort_output=True)
    try:
        with NodeProcess(_base(weights, downscale=8, max_disparity=64), ns="/t7") as node:
            drv.wait_for_node()
            for i in range(20):
                drv.publish_pair(left, right, stamp(50 + i))
                time.sleep(0.3)
            time.sleep(2.0)
            assert "Fast DDS profile" in node.output
            node.stop()
            published = int(node.output.split("shutting down: ")[1].split(" ")[0])
    finally:
        drv.close()
    assert published >= 10, node.output
    m = drv.received[0]
    assert (m.image.width, m.image.height) == (1242, 375)
    assert len(drv.received) >= 0.95 * published, f"{len(drv.received)} of {published} arrived"


def test_params_file_and_invalid_start_values(weights, pair, tmp_path):
    cfg = tmp_path / "p.yaml"
    text = (Path(__file__).resolve().parent.parent / "config" / "params.yaml").read_text()
    cfg.write_text(text.replace("max_disparity: 128", "max_disparity: 20").replace("use_compile: true", "use_compile: false"))
    drv = Driver(ns="/t8")
    try:
        # a later -p overrides the file (weights: "" there means the shipped checkpoint)
        with NodeProcess({}, ns="/t8", args=["--params-file", str(cfg), "-p", f"weights:={weights}"]) as node:
            drv.wait_for_node()
            drv.publish_pair(pair.left, pair.right, stamp(60))
            assert drv.wait_for(1, 30), node.output
    finally:
        drv.close()
    assert drv.received[0].max_disparity == 20
    with NodeProcess({"weights": weights, "max_disparity": 0}) as node:
        node.proc.wait(60)
        assert node.proc.returncode != 0 and "max_disparity" in node.output, node.output
    with NodeProcess({"weights": weights, "device": "tpu"}) as node:
        node.proc.wait(60)
        assert node.proc.returncode == 2 and "device 'tpu'" in node.output, node.output


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_cuda_fallback_and_clean_shutdown(weights, pair, sig):
    """device:=cuda on a machine without one: a clear warning, CPU fallback, still publishing;
    SIGINT and SIGTERM both end it cleanly (exit 0, summary printed)."""
    import torch
    assert not torch.cuda.is_available(), "this test checks the fallback on a machine without CUDA"
    ns = f"/t9{int(sig)}"
    drv = Driver(ns=ns)
    try:
        with NodeProcess(_base(weights, device="cuda"), ns=ns) as node:
            drv.wait_for_node()
            drv.publish_pair(pair.left, pair.right, stamp(70))
            assert drv.wait_for(1, 30), node.output
            assert "CUDA is not available; falling back to the CPU" in node.output
            assert "on cpu" in node.output
            rc = node.stop(sig)
    finally:
        drv.close()
    assert rc == 0, node.output
    assert "shutting down: 1 disparity images published" in node.output
    assert "Traceback" not in node.output


def test_runtime_invalid_values_keep_the_old_ones(weights, pair):
    drv = Driver(ns="/t10")
    try:
        with NodeProcess(_base(weights), ns="/t10") as node:
            drv.wait_for_node()
            cli = drv.node.create_client(SetParameters, "/t10/stereowide/set_parameters")
            assert cli.wait_for_service(timeout_sec=20)

            def setp(name, pv):
                fut = cli.call_async(SetParameters.Request(parameters=[Parameter(name=name, value=pv)]))
                end = time.monotonic() + 20
                while not fut.done() and time.monotonic() < end:
                    time.sleep(0.05)
                return fut.result().results[0]

            r1 = setp("max_disparity", ParameterValue(type=ParameterType.PARAMETER_STRING, string_value="big"))
            r2 = setp("confidence_threshold", ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=1.5))
            r3 = setp("approximate_sync", ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=True))
            r4 = setp("weights", ParameterValue(type=ParameterType.PARAMETER_STRING, string_value="/x.pt"))
            drv.publish_pair(pair.left, pair.right, stamp(80))
            assert drv.wait_for(1, 30), node.output
    finally:
        drv.close()
    for r in (r1, r2, r3, r4):
        assert not r.successful and r.reason
    assert "tolerance" in r3.reason     # approximate sync needs a tolerance > 0
    assert drv.received[0].max_disparity == 24


def test_shipped_weights_are_accurate_through_the_node():
    """Default weights (no `weights` parameter): textured fronto-parallel planes at two depths,
    within 1 px of the truth on >= 75 % of the textured, non-occluded pixels.  Measured on this pair
    (library API): shipped S7 + learned 81.5 %, untrained weights 4.0 %.  (The previous, from-scratch
    default reached 94.9 % here but 17.0 % > 3 px on the real val frames against 12.7 % now; the
    real frames decide what ships.)"""
    from stereowide_ros.model.checkpoint import default_weights_path
    assert default_weights_path().is_file()
    s = make_pair(SyntheticConfig(height=120, width=200, min_disp=6, max_disp=30, n_objects=1, slant=False), seed=11)
    drv = Driver(ns="/t11")
    try:
        with NodeProcess({"use_compile": False, "max_disparity": 48}, ns="/t11") as node:
            drv.wait_for_node()
            drv.publish_pair(s.left, s.right, stamp(90))
            assert drv.wait_for(1, 90), node.output
    finally:
        drv.close()
    d = disparity_array(drv.received[0])
    m = s.nonocc & (np.arange(200)[None, :] >= 48)   # left of x = D the match may be outside the view
    ok = np.abs(d - s.disparity)[m] <= 1.0
    assert ok.mean() >= 0.75, ok.mean()

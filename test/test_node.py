"""The node as users run it: the installed executable, real DDS, a separate publisher process."""

import hashlib
import re
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from rcl_interfaces.msg import ParameterType, ParameterValue

from stereowide_ros import InferenceConfig, ReadoutConfig, StereoMatcher
from stereowide_ros.data.synthetic import SyntheticConfig, make_pair
from stereowide_ros.camera.image_msgs import numpy_to_image
from stereowide_ros.pipeline.params import NodeParams

from node_harness import (
    BASELINE,
    FX,
    Driver,
    NodeProcess,
    ParamClient,
    camera_info,
    colour_pair,
    disparity_array,
    stamp,
)


@pytest.fixture(scope="module")
def pair():
    return make_pair(SyntheticConfig(height=64, width=96, max_disp=20, n_objects=2), seed=7)


def _base(weights, **kw):
    return {"weights": weights, "use_compile": False, "max_disparity": 24, **kw}


def _node_default_readout():
    """The readout the node runs with its default parameters (refinement included), as the
    library's ReadoutConfig: the node must publish exactly what the library computes with it."""
    from stereowide_ros.pipeline.pair import NodeParams

    return NodeParams().readout_config(False)  # the test weights have no trust model


def _set_param(driver, node_name, name, value):
    return ParamClient(driver, node_name).set(**{name: value})[0]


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
    assert m.min_disparity == 0.0 and m.max_disparity == 24.0
    assert m.delta_d == (1 / 16 if _node_default_readout().subpixel else 1.0)  # sub-pixel default
    vw = m.valid_window
    assert (vw.x_offset, vw.y_offset, vw.width, vw.height) == (24, 0, 96 - 24, 64)
    d = disparity_array(m)
    expected = StereoMatcher.from_checkpoint(
        weights, inference=InferenceConfig(use_compile=False)
    ).compute(pair.left, pair.right, 24, _node_default_readout())
    want = np.where(expected.valid, expected.disparity, -1.0)
    assert np.array_equal(d, want)  # the node adds no error of its own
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
    """Tolerance 10 ms.  Exact: 5 ms apart never pairs, equal stamps must.  Approximate: 5 ms apart
    pairs (stamped with the left image), 30 ms apart must not; a last pair in range proves the node
    was still listening.  Approximate sync is message_filters' ApproximateTime: the pair is emitted
    once a later image proves no better partner can come, so a lone left image follows it."""
    ns = f"/t3{'a' if approximate else 'e'}"
    params = _base(weights, approximate_sync=approximate, approximate_sync_tolerance_seconds=0.01)
    drv = Driver(ns=ns)

    def send(sec, offset_ns):  # pairs a second apart: no cross-pairing between them
        drv.publish_pair(pair.left, pair.right, stamp(sec), right_stamp=stamp(sec, offset_ns))
        time.sleep(0.3)

    try:
        with NodeProcess(params, ns=ns) as node:
            drv.wait_for_node()
            for i in range(3):
                send(10 + i, 5_000_000 if not approximate else 30_000_000)  # must not pair
            time.sleep(3.0)
            unpaired = [m.header.stamp.sec for m in drv.received]
            send(20, 5_000_000 if approximate else 0)  # must pair
            lone = numpy_to_image(pair.left, "mono8")  # never pairs itself
            lone.header.stamp = stamp(21)
            drv.left.publish(lone)
            got = drv.wait_for(1, 30)
            time.sleep(0.5)
            out = node.output
    finally:
        drv.close()
    assert unpaired == [], f"paired stamps outside the policy: {unpaired}"
    assert got, out
    assert [(m.header.stamp.sec, m.header.stamp.nanosec) for m in drv.received] == [
        (20, 0)
    ]  # the left stamp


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
    """...and a stamp before 1970 (builtin_interfaces/Time's seconds are signed; rclpy's Time
    refuses them) is a pair like any other, not the end of the node."""
    drv = Driver(ns="/t5")
    try:
        with NodeProcess(_base(weights), ns="/t5") as node:
            drv.wait_for_node()
            f32 = pair.left.astype(np.float32)
            drv.publish_pair(f32, f32, stamp(30), encoding="32FC1")
            assert node.wait_for_output("unsupported encoding '32FC1'", 20), node.output
            drv.publish_pair(pair.left, pair.right, stamp(-5, 250))
            assert drv.wait_for(1, 20), node.output
            drv.publish_pair(pair.left, pair.right, stamp(31))
            assert drv.wait_for(2, 20), node.output
            assert node.proc.poll() is None
    finally:
        drv.close()
    assert [(m.header.stamp.sec, m.header.stamp.nanosec) for m in drv.received] == [
        (-5, 250),
        (31, 0),
    ]


def test_a_camera_info_that_arrives_after_its_images_is_the_one_used(weights, pair):
    """camera_info travels on its own topic: when the focal length changes and the new info
    reaches the node a little after the pair it belongs to, the pair still gets it (not the
    previous frame's)."""
    h, w = pair.left.shape[:2]
    drv = Driver(ns="/t6b")
    try:
        with NodeProcess(_base(weights), ns="/t6b") as node:
            drv.wait_for_node()
            drv.publish_pair(pair.left, pair.right, stamp(41))  # infos first: f = FX
            assert drv.wait_for(1, 30), node.output
            drv.publish_pair(pair.left, pair.right, stamp(42), info=False)
            time.sleep(0.05)  # the images are on their way; the new infos follow
            for side, pub in (("left", drv.left_info), ("right", drv.right_info)):
                m = camera_info(stamp(42), w, h, side == "right")
                m.k[0] = m.k[4] = m.p[0] = m.p[5] = 2 * FX
                m.p[3] = -2 * FX * BASELINE if side == "right" else 0.0
                pub.publish(m)
            assert drv.wait_for(2, 30), node.output
    finally:
        drv.close()
    assert [(m.header.stamp.sec, m.f) for m in drv.received] == [(41, FX), (42, 2 * FX)]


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
    assert (c.width, c.height, c.step) == (96, 64, 96 * 4)
    conf = np.frombuffer(c.data, "<f4").reshape(64, 96)
    expected = StereoMatcher.from_checkpoint(
        weights, inference=InferenceConfig(use_compile=False)
    ).compute(pair.left, pair.right, 24, _node_default_readout())
    assert np.array_equal(conf, expected.confidence)  # the library's softmax peak, bit for bit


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
            # the success line only ("shipped Fast DDS profile not found/not applied" must not
            # pass)
            prof = re.search(
                r"\]: Fast DDS profile (/\S+/fastdds_large_images\.xml)$", node.output, re.M
            )
            assert prof and Path(prof.group(1)).is_file(), node.output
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
    cfg.write_text(
        text.replace("max_disparity: 128", "max_disparity: 20").replace(
            "use_compile: true", "use_compile: false"
        )
    )
    drv = Driver(ns="/t8")
    try:
        # a later -p overrides the file (weights: "" there means the shipped checkpoint)
        with NodeProcess(
            {}, ns="/t8", args=["--params-file", str(cfg), "-p", f"weights:={weights}"]
        ) as node:
            drv.wait_for_node()
            drv.publish_pair(pair.left, pair.right, stamp(60))
            assert drv.wait_for(1, 30), node.output
    finally:
        drv.close()
    assert drv.received[0].max_disparity == 20
    # outside the declared range, and an integer for a double: rclpy refuses both on declaring
    for bad, says in (
        ({"max_disparity": 0}, "max_disparity"),
        ({"sgm_p1": 8}, "'sgm_p1' to '8' of type 'INTEGER'"),
        ({"sgm_p1": 8}, "wants a decimal point: 8.0, not 8"),
        ({"sgm_p1": 80}, "wants a decimal point: 80.0, not 80"),
    ):
        with NodeProcess({"weights": weights, **bad}) as node:
            node.proc.wait(60)
            out = node.output
            assert node.proc.returncode == 2 and "cannot start" in out and says in out, out
            assert "Traceback" not in out, out
    with NodeProcess({}, args=["--params-file", str(tmp_path / "missing.yaml")]) as node:
        node.proc.wait(60)
        out = node.output
        assert node.proc.returncode == 2 and "cannot start" in out and "missing.yaml" in out, out
        assert "Traceback" not in out, out
    with NodeProcess({"weights": weights, "device": "tpu"}) as node:
        node.proc.wait(60)
        assert node.proc.returncode == 2 and "device 'tpu'" in node.output, node.output


def test_the_launcher_runs_the_installed_package_from_any_folder(tmp_path, weights):
    """Started from a folder holding a stereowide_ros/ of its own (a checkout), `ros2 run`'s
    launcher still runs the installed package, not that folder's sources."""
    (tmp_path / "stereowide_ros").mkdir()
    (tmp_path / "stereowide_ros" / "__init__.py").write_text("raise SystemExit('the cwd copy')\n")
    with NodeProcess({"weights": str(tmp_path / "none.pt")}, cwd=tmp_path) as node:
        node.proc.wait(60)
        out = node.output
    assert "the cwd copy" not in out and node.proc.returncode == 2, out
    assert "cannot start" in out, out


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_cuda_fallback_and_clean_shutdown(weights, pair, sig):
    """device:=cuda where the node sees no GPU (hidden with CUDA_VISIBLE_DEVICES, so this runs on
    GPU machines too): a clear warning, CPU fallback, still publishing; SIGINT and SIGTERM both end
    it cleanly (exit 0, summary printed)."""
    ns = f"/t9{int(sig)}"
    drv = Driver(ns=ns)
    try:
        with NodeProcess(
            _base(weights, device="cuda"), ns=ns, env={"CUDA_VISIBLE_DEVICES": ""}
        ) as node:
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
            params = ParamClient(drv, "/t10/stereowide")

            def setp(name, pv):
                return params.set(**{name: pv})[0]

            r1 = setp(
                "max_disparity",
                ParameterValue(type=ParameterType.PARAMETER_STRING, string_value="big"),
            )
            r2 = setp(
                "confidence_threshold",
                ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=1.5),
            )
            r3 = setp(
                "approximate_sync",
                ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=True),
            )
            r4 = setp(
                "weights",
                ParameterValue(type=ParameterType.PARAMETER_STRING, string_value="/x.pt"),
            )
            drv.publish_pair(pair.left, pair.right, stamp(80))
            assert drv.wait_for(1, 30), node.output
    finally:
        drv.close()
    for r in (r1, r2, r3, r4):
        assert not r.successful and r.reason
    assert "tolerance" in r3.reason  # approximate sync needs a tolerance > 0
    assert drv.received[0].max_disparity == 24


# s7_learned.pt, commit cb75005
SHIPPED_SHA256 = "fe9bce2c866d6d8dad043a10e2304dae235db85ea12e36ff94cf5056fd60ae7a"


@pytest.fixture(scope="module")
def untrained_s7(tmp_path_factory):
    """Randomly initialised weights of the shipped architecture: what the floor must tell apart."""
    import torch

    from stereowide_ros.model.checkpoint import (
        default_weights_path,
        read_checkpoint,
        save_checkpoint,
    )
    from stereowide_ros.model.network import NetworkConfig, StereoNetwork
    from stereowide_ros.model.siamese import SiameseConfig

    ck = read_checkpoint(default_weights_path())
    torch.manual_seed(0)
    net = StereoNetwork(
        NetworkConfig(SiameseConfig(**ck["config"]["siamese"]), ck["config"]["correlation"])
    )
    path = tmp_path_factory.mktemp("u") / "untrained_s7.pt"
    save_checkpoint(net, path, ck["train_max_disp"])
    return str(path)


@pytest.mark.parametrize("which", ["shipped", "untrained"])
def test_shipped_weights_are_accurate_through_the_node(which, untrained_s7):
    """Default weights (no `weights` parameter): textured fronto-parallel planes at two depths,
    within 1 px of the truth on >= 75 % of the textured, non-occluded pixels.  Measured on this
    pair (library API): shipped S7 + learned 81.5 %, untrained weights 4.0 %.  (The previous,
    from-scratch default reached 94.9 % here but 17.0 % > 3 px on the real val frames against 12.7
    % now; the real frames decide what ships.)  The floor must measure these weights: their sha256
    is pinned, and the same check with untrained weights of the same architecture must fail it."""
    from stereowide_ros.model.checkpoint import default_weights_path

    if which == "shipped":
        digest = hashlib.sha256(default_weights_path().read_bytes()).hexdigest()
        assert digest == SHIPPED_SHA256, (
            "the shipped weights changed: re-measure the floor and update the pin"
        )
    s = make_pair(
        SyntheticConfig(height=120, width=200, min_disp=6, max_disp=30, n_objects=1, slant=False),
        seed=11,
    )
    ns = f"/t11{which[0]}"
    drv = Driver(ns=ns)
    params = {"use_compile": False, "max_disparity": 48}
    if which == "untrained":
        params["weights"] = untrained_s7
    try:
        with NodeProcess(params, ns=ns) as node:
            drv.wait_for_node()
            drv.publish_pair(s.left, s.right, stamp(90))
            assert drv.wait_for(1, 90), node.output
    finally:
        drv.close()
    d = disparity_array(drv.received[0])
    m = s.nonocc & (
        np.arange(200)[None, :] >= 48
    )  # left of x = D the match may be outside the view
    ok = np.abs(d - s.disparity)[m] <= 1.0
    if which == "shipped":
        assert ok.mean() >= 0.75, ok.mean()
    else:
        assert ok.mean() < 0.75, (
            f"untrained weights pass the floor ({ok.mean():.3f}): it measures nothing"
        )


# --- the readout parameters and the input encodings, through one node over real DDS
# ---------------


class ReadoutRig:
    """One node (refine none: the paper's readout that the library's ReadoutConfig describes),
    reconfigured at runtime between frames; each frame gets its own stamp."""

    def __init__(self, weights):
        self.drv = Driver(ns="/t12")
        # `refine` is passed so the node runs the readout under test whatever its default
        # refinement
        self.node = NodeProcess(
            _base(weights, publish_confidence=True, refine="none"), ns="/t12"
        ).__enter__()
        self.drv.wait_for_node()
        self.params = ParamClient(self.drv, "/t12/stereowide")
        self.sec = 500

    def set(self, **params):
        for k, r in zip(params, self.params.set(**params)):
            assert r.successful, f"{k}: {r.reason}"

    def frame(self, left, right, encoding="mono8", right_cx=None, messages=None):
        """Publish one pair; returns (DisparityImage, confidence Image or None) with its stamp."""
        from node_harness import camera_info

        self.sec += 1
        st = stamp(self.sec)
        if right_cx is not None:  # a principal point shift cx_l - cx_r
            h, w = left.shape[:2]
            li, ri = camera_info(st, w, h, False), camera_info(st, w, h, True)
            p = list(ri.p)
            p[2] = right_cx
            ri.p = p
            self.drv.left_info.publish(li)
            self.drv.right_info.publish(ri)
            time.sleep(0.02)
        if messages is not None:
            lm, rm = messages
            lm.header.stamp = rm.header.stamp = st
            lm.header.frame_id = rm.header.frame_id = "cam_left_optical"
            self.drv.left_info.publish(camera_info(st, lm.width, lm.height, False))
            self.drv.right_info.publish(camera_info(st, lm.width, lm.height, True))
            time.sleep(0.02)
            self.drv.left.publish(lm)
            self.drv.right.publish(rm)
        else:
            self.drv.publish_pair(left, right, st, encoding=encoding, info=right_cx is None)
        end = time.monotonic() + 30
        disp = None
        while time.monotonic() < end and disp is None:
            disp = next((m for m in self.drv.received if m.header.stamp.sec == self.sec), None)
            time.sleep(0.05)
        assert disp is not None, self.node.output[-3000:]
        end = time.monotonic() + 1.5  # the confidence is published right after the disparity
        conf = None
        while time.monotonic() < end and conf is None:
            conf = next((m for m in self.drv.confidence if m.header.stamp.sec == self.sec), None)
            time.sleep(0.05)
        return disp, conf

    def close(self):
        self.node.stop()
        self.drv.close()


@pytest.fixture(scope="module")
def rig(weights):
    r = ReadoutRig(weights)
    yield r
    r.close()


@pytest.fixture(scope="module")
def library(weights):
    return StereoMatcher.from_checkpoint(weights, inference=InferenceConfig(use_compile=False))


def _conf(msg):
    assert msg is not None and msg.encoding == "32FC1"
    return np.frombuffer(msg.data, "<f4").reshape(msg.height, msg.width)


def _expected(library, left, right, d, rc, scale=1):
    """What the node must publish: the library's result on the (INTER_AREA-downscaled) pair,
    scaled back (nearest neighbour, disparities x scale), invalid = -1 (equal cx)."""
    import cv2

    h, w = left.shape[:2]
    if scale > 1:
        left = cv2.resize(left, (w // scale, h // scale), interpolation=cv2.INTER_AREA)
        right = cv2.resize(right, (w // scale, h // scale), interpolation=cv2.INTER_AREA)
    r = library.compute(left, right, -(-d // scale), rc)
    disp, valid, conf = r.disparity, r.valid, r.confidence
    if scale > 1:
        disp = cv2.resize(disp, (w, h), interpolation=cv2.INTER_NEAREST) * float(scale)
        valid = cv2.resize(valid.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(
            bool
        )
        conf = cv2.resize(conf, (w, h), interpolation=cv2.INTER_NEAREST)
    return np.where(valid, disp, -1.0).astype(np.float32), valid, conf, r


GUARD = NodeParams().range_guard  # the node's default: every expected readout carries it


def _rc(**kw) -> ReadoutConfig:
    """The library's ReadoutConfig of a node parameter set: the node's range guard included."""
    return ReadoutConfig(range_guard=kw.pop("range_guard", GUARD), **kw)


READOUTS = {  # name -> node parameters (the rest at their defaults)
    "raw": {},
    "subpixel": {"subpixel": True},
    "lr_check": {"lr_check": True},
    # the test weights have no trust model: their confidence is the softmax, thresholded by
    # softmax_threshold (set from the library's confidences)
    "softmax_threshold": {"softmax_threshold": None},
    "subpixel+lr_check": {"subpixel": True, "lr_check": True},
    "downscale 2": {"downscale": 2},
    "downscale 2 + subpixel": {"downscale": 2, "subpixel": True},
    "downscale 3": {"downscale": 3},  # 96x64 -> 32x21: not a 2x2 box, so the resize method shows
    "range_guard off": {"range_guard": 0.0},
}
DEFAULTS = {
    "subpixel": False,
    "lr_check": False,
    "softmax_threshold": 0.0,
    "downscale": 1,
    "range_guard": GUARD,
}


@pytest.mark.parametrize("name", list(READOUTS))
def test_readout_parameters_through_the_node_equal_the_library(rig, library, pair, name):
    params = dict(READOUTS[name])
    if "softmax_threshold" in params:  # a threshold that invalidates about half of the pixels
        raw = library.compute(pair.left, pair.right, 24, _rc())
        params["softmax_threshold"] = float(np.median(raw.confidence))
    scale = params.get("downscale", 1)
    rc = _rc(
        subpixel=params.get("subpixel", False),
        lr_check=params.get("lr_check", False),
        confidence_threshold=params.get("softmax_threshold", 0.0),
        range_guard=params.get("range_guard", GUARD),
    )
    want, valid, conf, res = _expected(library, pair.left, pair.right, 24, rc, scale)
    rig.set(**{**DEFAULTS, **params})
    m, c = rig.frame(pair.left, pair.right)
    d = disparity_array(m)
    assert np.array_equal(d, want), f"{np.sum(d != want)} pixels differ from the library"
    assert np.array_equal(d != -1.0, valid)  # invalid exactly where the library's `valid` is false
    assert np.array_equal(_conf(c), conf)
    assert m.delta_d == (1.0 / 16 if rc.subpixel else 1.0) * scale
    assert m.max_disparity == 24.0 and m.min_disparity == 0.0
    # the features are really on: each changes the result against the raw readout
    raw_want = _expected(library, pair.left, pair.right, 24, _rc())[0]
    if name != "raw":
        assert not np.array_equal(want, raw_want), (
            f"{name} changes nothing on this pair: a useless check"
        )
    if rc.subpixel:
        q = d[valid] * 16 / scale
        assert (
            np.array_equal(q, np.round(q)) and (q % 16 != 0).any()
        )  # on the 1/16 grid, not only integers
    if rc.lr_check or rc.confidence_threshold > 0:
        assert 0.05 < 1 - valid.mean() < 0.95, valid.mean()
    if scale > 1 and not rc.subpixel:
        assert np.all(
            d[valid] % scale == 0
        )  # integer disparities at 1/scale resolution, scaled back


def test_confidence_is_not_published_when_off(rig, pair):
    rig.set(**DEFAULTS, publish_confidence=False)
    try:
        m, c = rig.frame(pair.left, pair.right)
        time.sleep(1.0)
        assert c is None and not any(x.header.stamp == m.header.stamp for x in rig.drv.confidence)
    finally:
        rig.set(publish_confidence=True)


def test_principal_point_shift_is_applied(rig, library, pair):
    """stereo_image_proc's convention: disparities and their range shifted by cx_l - cx_r."""
    from node_harness import CX

    rig.set(**DEFAULTS)
    m, _ = rig.frame(pair.left, pair.right, right_cx=CX - 3.0)  # dcx = 3
    want, valid, _, _ = _expected(library, pair.left, pair.right, 24, _rc())
    assert m.min_disparity == -3.0 and m.max_disparity == 21.0
    assert np.array_equal(disparity_array(m), np.where(valid, want - 3.0, -4.0).astype(np.float32))


@pytest.mark.parametrize("encoding", ["mono8", "rgb8", "bgr8", "rgba8", "bgra8"])
def test_8bit_encodings_equal_the_library(rig, library, pair, encoding):
    """The grey pair as mono8; a colour pair in the colour encodings (channel order converted to
    the library's RGB): each output equals the library's on the array it was made from."""
    rig.set(**DEFAULTS)
    if encoding == "mono8":
        left, right = pair.left, pair.right
        sent = (left, right)
    else:
        left, right = colour_pair(pair.left, pair.right)
        order = {
            "rgb8": [0, 1, 2],
            "bgr8": [2, 1, 0],
            "rgba8": [0, 1, 2, 3],
            "bgra8": [2, 1, 0, 3],
        }[encoding]
        if len(order) == 4:
            left, right = (
                np.concatenate([a, np.full(a.shape[:2] + (1,), 255, np.uint8)], 2)
                for a in (left, right)
            )
        sent = (left[..., order], right[..., order])
    m, _ = rig.frame(*sent, encoding=encoding)
    want = _expected(library, left, right, 24, _rc())[0]
    assert np.array_equal(disparity_array(m), want)
    if encoding != "mono8":  # the colour pair really is another input than the grey one
        assert not np.array_equal(want, _expected(library, pair.left, pair.right, 24, _rc())[0])


@pytest.mark.parametrize(
    "encoding,bigendian", [("mono16", False), ("mono16", True), ("16UC1", True)]
)
def test_16bit_padded_and_big_endian_images(rig, library, pair, encoding, bigendian):
    """16-bit images with a padded row `step` and either byte order: the node reads each row's
    pixels, not the padding, in the declared order."""
    from sensor_msgs.msg import Image

    rig.set(**DEFAULTS)
    rng = np.random.default_rng(4)
    arrays = [
        (im.astype(np.uint16) * 257 + rng.integers(0, 200, im.shape)).astype(np.uint16)
        for im in (pair.left, pair.right)
    ]
    msgs = []
    h, w = arrays[0].shape
    for a in arrays:
        rows = a.astype(">u2" if bigendian else "<u2").view(np.uint8).reshape(h, 2 * w)
        padded = np.concatenate(
            [rows, np.full((h, 6), 0xAB, np.uint8)], 1
        )  # 3 pixels of garbage per row
        msgs.append(
            Image(
                height=h,
                width=w,
                encoding=encoding,
                is_bigendian=bigendian,
                step=2 * w + 6,
                data=padded.tobytes(),
            )
        )
    m, _ = rig.frame(None, None, messages=msgs)
    assert np.array_equal(disparity_array(m), _expected(library, *arrays, 24, _rc())[0])

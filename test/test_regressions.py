"""Claims that had no test: runtime memory_budget_mb / precision reach the matcher, every shipped
checkpoint loads and runs, the bag tool refuses an output inside its input, and the bag tool's
readout flags give the library's numbers."""

import time
from contextlib import contextmanager

import numpy as np
import pytest

from stereowide_ros.pipeline.params import NodeParams
import rclpy
from rclpy.parameter import Parameter

from stereowide_ros import InferenceConfig, ReadoutConfig, StereoMatcher
from stereowide_ros.cli.bag import main
from stereowide_ros.bag.synthetic import write_synthetic_bag
from stereowide_ros.camera.image_msgs import decode_disparity
from stereowide_ros.data.synthetic import SyntheticConfig, make_pair
from stereowide_ros.model.checkpoint import default_weights_path
from stereowide_ros.ros.node import StereoWideNode

from test_bag import TS, _messages


@contextmanager
def _node(weights):
    """The node in this process, on a context of its own (its callbacks called directly)."""
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        node = StereoWideNode(
            context=ctx,
            parameter_overrides=[
                Parameter("weights", value=weights),
                Parameter("use_compile", value=False),
            ],
        )
        try:
            yield node
        finally:
            node.shutdown()
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def test_runtime_memory_budget_and_precision_reach_the_matcher(weights, monkeypatch):
    """A runtime set of memory_budget_mb (or precision) must change the InferenceConfig the next
    frame is computed with, not only the parameter.  The worker applies the parameters a pair
    was formed under when it computes that pair."""
    from stereowide_ros.camera.image_msgs import numpy_to_image
    from stereowide_ros.model.native import corr as nc

    with _node(weights) as node:
        assert node.matcher.inference.memory_budget_mb == 512.0
        res = node.set_parameters(
            [Parameter("memory_budget_mb", value=64.0), Parameter("precision", value="fp32")]
        )
        assert all(r.successful for r in res), [r.reason for r in res]
        bad = node.set_parameters([Parameter("precision", value="fp8")])[0]
        assert not bad.successful and "precision" in bad.reason
        assert node.params.memory_budget_mb == 64.0 and node.params.precision == "fp32"
        # the next pair is computed with them (what the inference thread runs per pair)
        s0 = make_pair(SyntheticConfig(height=24, width=40, max_disp=6), seed=2)
        lm, rm = numpy_to_image(s0.left, "mono8"), numpy_to_image(s0.right, "mono8")
        node._process((lm, 0.0), (rm, 0.0), 0, node.params, [False])
        assert node.matcher.inference.memory_budget_mb == 64.0
        assert node.matcher.inference.precision == "fp32"
        # and the kernels of a frame computed after the change get the new budget
        if nc.library() is None:
            pytest.skip("the C correlation kernel is not available: nothing to spy on")
        seen = []
        real = nc._chunk_rows

        def spy(h, w, bytes_per_row, memory_budget_mb):
            seen.append(memory_budget_mb)
            return real(h, w, bytes_per_row, memory_budget_mb)

        monkeypatch.setattr(nc, "_chunk_rows", spy)
        s = make_pair(SyntheticConfig(height=24, width=40, max_disp=6), seed=1)
        lm, rm = numpy_to_image(s.left, "mono8"), numpy_to_image(s.right, "mono8")
        assert node.set_parameters([Parameter("memory_budget_mb", value=16.0)])[0].successful
        published = [False]
        node._process((lm, 0.0), (rm, 0.0), 1, node.params, published)
        assert published[0] and seen and set(seen) == {16.0}, seen


def test_a_set_another_callback_refuses_changes_nothing(weights):
    """The node's own check passes, a later callback refuses: the set fails as a whole, and
    neither the parameters nor the synchroniser (with its queued images) change."""
    from rcl_interfaces.msg import SetParametersResult

    with _node(weights) as node:
        # rclpy calls the newest callback first: re-added, ours runs before the refusal
        node.remove_on_set_parameters_callback(node._on_set_parameters)
        node.add_on_set_parameters_callback(
            lambda params: SetParametersResult(successful=False, reason="not now")
        )
        node.add_on_set_parameters_callback(node._on_set_parameters)
        sync, params = node.sync, node.params
        res = node.set_parameters(
            [Parameter("approximate_sync", value=True), Parameter("precision", value="fp32")]
        )
        assert not any(r.successful for r in res)
        assert node.sync is sync and node.params is params
        assert node.get_parameter("approximate_sync").value is False


@pytest.mark.parametrize(
    "name,label",
    [
        ("s7_learned.pt", "S7-learned"),
        ("s7_inner.pt", "S7-inner"),
        ("s4_learned.pt", "S4-learned"),
    ],
)
def test_every_shipped_checkpoint_loads_and_matches(name, label):
    """Each file in weights/ loads as what it says it is and matches a textured synthetic pair
    (measured > 70 % within 1 px on this pair for all three; an untrained network gives ~5 %)."""
    path = default_weights_path().parent / name
    m = StereoMatcher.from_checkpoint(
        path, inference=InferenceConfig(use_compile=False, precision="fp32")
    )
    assert m.model.config.name == label
    s = make_pair(
        SyntheticConfig(height=96, width=128, max_disp=16, n_objects=2, slant=False), seed=4
    )
    r = m.compute(s.left, s.right, 24, ReadoutConfig(refine="sgm"))
    good = np.isfinite(s.disparity) & s.nonocc & (np.arange(128)[None, :] >= 24)
    ok = (np.abs(r.disparity - s.disparity) <= 1.0) & r.valid
    assert ok[good].mean() > 0.7, (name, ok[good].mean())


def test_bag_output_inside_the_input_is_refused(tmp_path, weights, capsys):
    bag = write_synthetic_bag(tmp_path / "in", 1, height=32, width=48, max_disp=8)
    before = sorted(p.name for p in bag.path.iterdir())
    assert (
        main(
            [
                "process",
                str(bag.path),
                str(bag.path / "out"),
                "--weights",
                weights,
                "--no-compile",
                "--no-progress",
            ]
        )
        == 2
    )
    assert "inside" in capsys.readouterr().err
    assert sorted(p.name for p in bag.path.iterdir()) == before


# the bag tool runs the node's default threshold for weights without a trust model (the test
# weights: the softmax's) unless told otherwise
_CONF = NodeParams().softmax_threshold
_GUARD = NodeParams().range_guard


@pytest.mark.parametrize(
    "flags,rc,downscale",
    [
        (
            ["--refine", "none", "--subpixel"],
            ReadoutConfig(subpixel=True, confidence_threshold=_CONF, range_guard=_GUARD),
            1,
        ),
        (
            ["--refine", "none", "--lr-check", "--softmax-threshold", "0.2"],
            ReadoutConfig(
                lr_check=True, confidence_threshold=0.2, subpixel=True, range_guard=_GUARD
            ),
            1,
        ),
        (["--refine", "sgm", "--fill-holes"], None, 1),
        (
            ["--refine", "none", "--downscale", "2"],
            ReadoutConfig(subpixel=True, confidence_threshold=_CONF, range_guard=_GUARD),
            2,
        ),
    ],
)
def test_bag_process_readout_flags_equal_the_library(tmp_path, weights, flags, rc, downscale):
    from stereowide_ros import SgmConfig

    rc = rc or ReadoutConfig(
        refine="sgm",
        subpixel=True,
        sgm=SgmConfig(fill_holes=True),
        confidence_threshold=_CONF,
        range_guard=_GUARD,
    )
    bag = write_synthetic_bag(tmp_path / "in", 1, height=48, width=64, max_disp=10)
    out = tmp_path / "out"
    assert (
        main(
            [
                "process",
                str(bag.path),
                str(out),
                "--weights",
                weights,
                "--no-compile",
                "--no-progress",
                "--max-disparity",
                "16",
                "--precision",
                "fp32",
                *flags,
            ]
        )
        == 0
    )
    _, msgs = _messages(out, "/stereo/disparity")
    assert len(msgs) == 1
    msg = TS.deserialize_cdr(msgs[0][1], "stereo_msgs/msg/DisparityImage")
    got = decode_disparity(msg)
    s = bag.samples[0]
    lib = StereoMatcher.from_checkpoint(
        weights, inference=InferenceConfig(use_compile=False, precision="fp32")
    )
    want = lib.compute_downscaled(s.left, s.right, 16, downscale, rc)
    assert np.array_equal(np.where(want.valid, want.disparity, np.nan), got, equal_nan=True)
    assert msg.delta_d == want.delta_d


def test_newest_pair_first_and_queue_size_through_the_node(weights):
    """Inference slower than the input: of four pairs sent while the first is being computed, the
    node computes only the newest, and counts the three in between as stale.  Exact sync keeps
    queue_size unmatched images per side: a left image pushed out by five newer ones never
    pairs."""
    from node_harness import Driver, NodeProcess, stamp

    big = make_pair(SyntheticConfig(height=360, width=480, max_disp=20), seed=3)
    small = make_pair(SyntheticConfig(height=32, width=48, max_disp=6), seed=3)
    drv = Driver(ns="/reg1")
    try:
        with NodeProcess(
            {"weights": weights, "use_compile": False, "max_disparity": 160, "queue_size": 5},
            ns="/reg1",
        ) as node:
            drv.wait_for_node()
            drv.publish_pair(big.left, big.right, stamp(1), info=False)
            time.sleep(
                0.15
            )  # the worker has taken pair 1 (its inference takes well over a second here)
            for sec in range(2, 6):
                drv.publish_pair(big.left, big.right, stamp(sec), info=False)
            assert drv.wait_for(2, 120), node.output
            time.sleep(1.0)  # nothing else may come
            for sec in range(10, 16):  # six left images: with queue_size 5, stamp 10 is pushed out
                drv.publish_image("left", small.left, stamp(sec))
            time.sleep(0.5)
            drv.publish_image("right", small.right, stamp(10))
            drv.publish_image("right", small.right, stamp(15))
            assert drv.wait_for(3, 60), node.output
            time.sleep(1.0)
            rc = node.stop()
    finally:
        drv.close()
    assert [m.header.stamp.sec for m in drv.received] == [1, 5, 15]
    assert rc == 0 and "3 stale pairs dropped" in node.output, node.output

"""The regularisation parameters through the running node over real DDS: the default output is the
library's SGM output bit for bit, runtime changes apply to the next frame, bad values are
refused."""

import time

import numpy as np
import pytest

from stereowide_ros.pipeline.params import NodeParams

from stereowide_ros import InferenceConfig, ReadoutConfig, SgmConfig, StereoMatcher
from stereowide_ros.data.synthetic import SyntheticConfig, make_pair

from node_harness import Driver, NodeProcess, ParamClient, disparity_array, stamp


@pytest.fixture(scope="module")
def pair():
    return make_pair(SyntheticConfig(height=64, width=96, max_disp=20, n_objects=2), seed=7)


def _library(weights, pair, rc):
    m = StereoMatcher.from_checkpoint(weights, inference=InferenceConfig(use_compile=False))
    r = m.compute(pair.left, pair.right, 24, rc)
    return np.where(r.valid, r.disparity, -1.0), r


def test_sgm_is_the_default_and_runtime_changes_apply(weights, pair):
    ns = "/sgm1"
    drv = Driver(ns=ns)
    try:
        with NodeProcess(
            {
                "weights": weights,
                "use_compile": False,
                "max_disparity": 24,
                "publish_confidence": True,
            },
            ns=ns,
        ) as node:
            drv.wait_for_node()
            setp = ParamClient(drv, f"{ns}/stereowide").set
            drv.publish_pair(pair.left, pair.right, stamp(1))
            assert drv.wait_for(1, 30), node.output
            refused = [
                setp(sgm_paths=6)[0],
                setp(sgm_p2=5.0)[0],
                setp(refine="median")[0],
                setp(sgm_p2=1e6)[0],
            ]
            ok = setp(sgm_paths=8, sgm_p1=2.0, sgm_p2=24.0, lr_check=True, fill_holes=True)
            assert all(r.successful for r in ok), [r.reason for r in ok]
            drv.publish_pair(pair.left, pair.right, stamp(2))
            assert drv.wait_for(2, 30), node.output
            assert setp(refine="none")[0].successful
            drv.publish_pair(pair.left, pair.right, stamp(3))
            assert drv.wait_for(3, 30), node.output
            end = time.monotonic() + 10
            while len(drv.confidence) < 3 and time.monotonic() < end:
                time.sleep(0.05)
    finally:
        drv.close()
    assert all(not r.successful and r.reason for r in refused)
    assert "p2" in refused[1].reason and "refine" in refused[2].reason
    first, second, third = drv.received[:3]
    # the node's default for weights without a trust model (the test weights), which it runs
    conf = NodeParams().softmax_threshold
    guard = NodeParams().range_guard
    want1, lib1 = _library(
        weights,
        pair,
        ReadoutConfig(refine="sgm", subpixel=True, confidence_threshold=conf, range_guard=guard),
    )
    assert np.array_equal(disparity_array(first), want1)
    dense_cfg = ReadoutConfig(
        lr_check=True,
        refine="sgm",
        subpixel=True,
        sgm=SgmConfig(p1=2.0, p2=24.0, paths=8, fill_holes=True),
        confidence_threshold=conf,
        range_guard=guard,
    )
    want2, lib2 = _library(weights, pair, dense_cfg)
    assert np.array_equal(disparity_array(second), want2)
    assert lib2.filled.any()  # the LR check found holes, and the node published them filled
    want3, _ = _library(
        weights,
        pair,
        ReadoutConfig(lr_check=True, subpixel=True, confidence_threshold=conf, range_guard=guard),
    )
    assert np.array_equal(disparity_array(third), want3)
    assert not np.array_equal(want1, want3)
    assert len(drv.confidence) == 3
    c2 = np.frombuffer(bytes(drv.confidence[1].data), np.float32).reshape(64, 96)
    assert np.array_equal(c2, lib2.confidence) and (c2[lib2.filled] == 0).all()

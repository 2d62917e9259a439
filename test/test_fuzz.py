"""Hostile input over real DDS: >= 1000 malformed Image / CameraInfo messages, then a valid
pair."""

import math
import re
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sensor_msgs.msg import Image

from stereowide_ros import InferenceConfig, StereoMatcher
from stereowide_ros.data.synthetic import SyntheticConfig, make_pair
from stereowide_ros.camera.image_msgs import ENCODINGS
from stereowide_ros.model.checkpoint import save_checkpoint
from stereowide_ros.model.network import NetworkConfig, StereoNetwork
from stereowide_ros.model.siamese import SiameseConfig

from node_harness import Driver, NodeProcess, camera_info, disparity_array, stamp

N_EXAMPLES = 1000
BPP = {
    "mono8": 1,
    "8UC1": 1,
    "mono16": 2,
    "16UC1": 2,
    "rgb8": 3,
    "bgr8": 3,
    "8UC3": 3,
    "rgba8": 4,
    "bgra8": 4,
    "32FC1": 4,
}


@st.composite
def hostile_image(draw):
    enc = draw(
        st.sampled_from(
            list(ENCODINGS) + ["32FC1", "yuv422", "", "bayer_rggb8", "16UC3", "64FC1", "mono8 "]
        )
    )
    h = draw(st.one_of(st.integers(0, 24), st.sampled_from([10**6, 2**31 - 1])))
    w = draw(st.one_of(st.integers(0, 24), st.sampled_from([10**6, 2**31 - 1])))
    bpp = BPP.get(enc, 1)
    step = draw(st.sampled_from(["ok", "short", "padded", "zero", "odd"]))
    step = {
        "ok": w * bpp,
        "short": max(0, w * bpp - 1),
        "padded": w * bpp + 3,
        "zero": 0,
        "odd": w * bpp + 1,
    }[step]
    step = min(step, 2**32 - 1)
    want = h * step
    size = draw(st.sampled_from(["exact", "truncated", "oversized", "empty"]))
    n = {"exact": want, "truncated": want // 2, "oversized": want + 7, "empty": 0}[size]
    n = min(n, 64 * 1024)  # a huge declared size arrives with little data: must not allocate it
    m = Image()
    m.height, m.width, m.step, m.encoding = h, w, step, enc
    m.is_bigendian = draw(st.booleans())
    if enc == "32FC1" and n >= 4:
        vals = np.array(
            draw(
                st.lists(st.sampled_from([np.nan, np.inf, -np.inf, 1.0]), min_size=1, max_size=4)
            ),
            "<f4",
        )
        m.data = np.resize(vals, n // 4).tobytes() + b"\x00" * (n % 4)
    else:
        m.data = bytes(n)
    return m


@st.composite
def hostile_info(draw):
    m = camera_info(stamp(0), 16, 16, right=draw(st.booleans()))
    kind = draw(st.sampled_from(["zero_fx", "zero_p", "nan", "inf"]))
    p = list(m.p)
    if kind == "zero_fx":
        p[0] = 0.0
    elif kind == "zero_p":
        p = [0.0] * 12
    else:
        p[draw(st.integers(0, 11))] = math.nan if kind == "nan" else math.inf
    m.p = p
    return m


@pytest.fixture(scope="module")
def fuzz_node(tmp_path_factory):
    import torch

    torch.manual_seed(0)
    w = tmp_path_factory.mktemp("fw") / "s4.pt"
    save_checkpoint(StereoNetwork(NetworkConfig(siamese=SiameseConfig(variant="S4"))), w, 16)
    drv = Driver(ns="/fuzz")
    node = NodeProcess(
        {"weights": str(w), "use_compile": False, "max_disparity": 16, "queue_size": 3}, ns="/fuzz"
    )
    node.__enter__()
    drv.wait_for_node()
    state = {"sent": 0, "sec": 1000}
    yield drv, node, str(w), state
    node.stop()
    drv.close()


@settings(
    max_examples=N_EXAMPLES,
    deadline=None,
    database=None,
    suppress_health_check=[
        HealthCheck.function_scoped_fixture,
        HealthCheck.too_slow,
        HealthCheck.data_too_large,
    ],
)
@given(
    kind=st.sampled_from(["pair", "mismatch", "left_only", "info", "old_stamp"]),
    img=hostile_image(),
    other=hostile_image(),
    info=hostile_info(),
)
def test_hostile_messages(fuzz_node, kind, img, other, info):
    drv, node, _, state = fuzz_node
    state["sec"] += 1
    st_ = stamp(
        state["sec"] if kind != "old_stamp" else state["sec"] % 7
    )  # out-of-order stamps too
    for m in (img, other, info):
        m.header.stamp = st_
    if kind == "info":
        (drv.right_info if info.p[3] else drv.left_info).publish(info)
    elif kind == "left_only":
        drv.left.publish(img)
    elif kind == "mismatch":  # a valid left image, a hostile or differently sized right one
        good = Image(height=8, width=8, step=8, encoding="mono8", data=bytes(64))
        good.header.stamp = st_
        drv.left.publish(good)
        drv.right.publish(other)
    else:
        drv.left.publish(img)
        drv.right.publish(other if kind == "old_stamp" else img)
    state["sent"] += 2 if kind in ("pair", "mismatch", "old_stamp") else 1
    time.sleep(0.004)  # about what a fast driver does; the node must keep up or drop, not queue
    assert node.proc.poll() is None, node.output[-3000:]


def test_the_node_accepts_no_float_encoding():
    """NaN / inf can reach the node only as pixel values of a float encoding; it accepts none
    (32FC1 is refused as an encoding, which the fuzz and test_node check), so the fuzz's NaN data
    tests that refusal.  A float encoding added to ENCODINGS must come with NaN/inf fuzzing of its
    own."""
    assert not [e for e, (_, dtype, _) in ENCODINGS.items() if dtype.kind == "f"]


def test_after_the_fuzz_a_valid_pair_still_works(fuzz_node):
    drv, node, weights, state = fuzz_node
    if state["sent"] < N_EXAMPLES:  # run alone, or before the fuzz: do the fuzz here first
        test_hostile_messages(fuzz_node)
    assert state["sent"] >= N_EXAMPLES
    time.sleep(1.0)
    pair = make_pair(SyntheticConfig(height=48, width=64, max_disp=12, n_objects=1), seed=5)
    before = len(drv.received)
    for i in range(3):
        drv.publish_pair(pair.left, pair.right, stamp(10**6 + i))
        if drv.wait_for(before + 1, 10):
            break
    assert len(drv.received) > before, node.output[-3000:]
    m = drv.received[-1]
    # the node's default readout (refinement included)
    from stereowide_ros.pipeline.pair import NodeParams

    matcher = StereoMatcher.from_checkpoint(weights, inference=InferenceConfig(use_compile=False))
    r = matcher.compute(pair.left, pair.right, 16, NodeParams().readout_for(matcher))
    assert np.array_equal(disparity_array(m), np.where(r.valid, r.disparity, -1.0))
    assert m.f > 0
    assert node.proc.poll() is None

    # one deterministic message per rejection reason on top of the fuzz, which draws them at random
    # (under load the node also drops stale pairs unseen, so a reason could be missed by chance)
    def img(h=8, w=8, step=8, enc="mono8", n=None):
        m = Image(height=h, width=w, step=step, encoding=enc)
        m.data = bytes(h * step if n is None else n)
        return m

    good = img()
    bad_info = camera_info(stamp(0), 8, 8, right=False)
    bad_info.p = [0.0] * 12
    # the same hostile image on both sides: a left/right difference is refused before conversion
    hostile = [
        img(enc="16UC3"),
        img(n=32),
        img(n=71),
        img(step=4),
        img(w=0, step=0),
        img(h=100000, w=100000, step=100000, n=64),
    ]
    cases = [(m, m) for m in hostile] + [(good, img(h=16, w=16, step=16)), (bad_info, None)]
    for i, (a, b) in enumerate(cases):
        for m in (a, b):
            if m is not None:
                m.header.stamp = stamp(2 * 10**6 + i)
        if b is None:
            drv.left_info.publish(a)
        else:
            drv.left.publish(a)
            drv.right.publish(b)
        time.sleep(0.3)
    time.sleep(1.0)
    out = node.output
    assert "Traceback" not in out
    # rejections are logged with their reason (throttled per reason, with running counts)
    for reason in (
        "unsupported encoding",
        "truncated data",
        "oversized data",
        "shorter than a row",
        "empty image",
        "exceeds the",
        "left/right mismatch",
        "camera_info ignored",
    ):
        assert reason in out, f"no log line for {reason!r}"
    counts = [int(c) for c in re.findall(r"\[(\d+) image rejection", out)]
    assert counts and max(counts) > 100

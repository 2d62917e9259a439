"""Depth, point cloud, /diagnostics and approximate sync through the installed node over real
DDS."""

import time

import cv2
import numpy as np
import pytest
import torch

from stereowide_ros.data.synthetic import SyntheticConfig, make_pair
from stereowide_ros.model.network import cpu_has_bf16, int8_features, int16_correlation
from stereowide_ros.pipeline.pointcloud import cloud_arrays

from node_harness import (
    BASELINE,
    CX,
    CY,
    FX,
    Driver,
    NodeProcess,
    ParamClient,
    camera_info,
    colour_pair,
    disparity_array,
    stamp,
)


def _auto_precision() -> str:
    """What precision auto resolves to on this CPU (as the node reports it)."""
    cpu = torch.device("cpu")
    features = "bf16" if cpu_has_bf16() else ("int8" if int8_features("auto", cpu) else "fp32")
    if not int16_correlation("auto", cpu):
        return features
    return "int16" if features == "fp32" else f"{features}+int16"


def _base(weights, **kw):
    # these tests check the outputs' conventions with small untrained weights, whose confidence
    # is near uniform: the default threshold would leave few pixels to compare
    return {
        "weights": weights,
        "use_compile": False,
        "max_disparity": 24,
        "softmax_threshold": 0.0,
        **kw,
    }


def _depth_array(msg):
    assert msg.encoding == "32FC1" and not msg.is_bigendian
    return np.frombuffer(msg.data, "<f4").reshape(msg.height, msg.step // 4)[:, : msg.width]


def _outputs(drv, sec, timeout=60.0, depth=True, points=True):
    """The disparity, depth and cloud published for stamp ``sec``."""

    def find(lst):
        return next((m for m in list(lst) if m.header.stamp.sec == sec), None)

    ok = drv.wait_until(
        lambda: (
            find(drv.received) is not None
            and (not depth or find(drv.depth) is not None)
            and (not points or find(drv.points) is not None)
        ),
        timeout,
    )
    assert ok, f"outputs for {sec} missing"
    return find(drv.received), find(drv.depth), find(drv.points)


def _xyz(cloud):
    a = cloud_arrays(cloud)
    return np.stack([a["x"], a["y"], a["z"]], -1), a


def test_plane_at_a_known_distance(tmp_path):
    """Shipped weights; a textured fronto-parallel plane 19 px apart in the images, principal
    points 3 px apart (cx_r = cx_l - 3): the published d is 16 and the plane is at f B / 16 = 3 m.
    Points at that z within 1 % (a doubled cx shift would put it at 3.69 m), x and y from the
    intrinsics, depth = f B / d."""
    h, w, d_img, dcx = 120, 160, 19, 3.0
    z_true = FX * BASELINE / (d_img - dcx)
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (h, w + 40)).astype(np.float32), (0, 0), 1.5)
    tex = cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    left = np.ascontiguousarray(tex[:, 20 : 20 + w])
    right = np.ascontiguousarray(tex[:, 20 + d_img : 20 + d_img + w])  # x_r = x_l - 19
    drv = Driver(ns="/o1")
    try:
        with NodeProcess(
            {
                "use_compile": False,
                "max_disparity": 32,
                "publish_depth": True,
                "publish_points": True,
            },
            ns="/o1",
        ) as node:
            drv.wait_for_node()
            drv.publish_pair(left, right, stamp(7, 11), right_cx=CX - dcx)
            disp, depth, cloud = _outputs(drv, 7, 120)
            assert node.proc.poll() is None, node.output
    finally:
        drv.close()
    assert disp.min_disparity == -dcx
    d = disparity_array(disp)
    valid = d >= disp.min_disparity
    # depth: the disparity's header, f * B / d, NaN where unknown
    assert depth.header == disp.header and (depth.width, depth.height) == (w, h)
    z = _depth_array(depth)
    known = valid & (d > 0)  # d <= 0 (raw disparity <= cx_l - cx_r) has no depth
    assert np.array_equal(np.isnan(z), ~known)
    assert np.allclose(z[known], FX * BASELINE / d[known], rtol=1e-6)
    # the cloud: organised, left image header, x y z only for mono8, is_dense false
    assert cloud.header.frame_id == "cam_left_optical" and cloud.header.stamp == disp.header.stamp
    assert (cloud.height, cloud.width, cloud.is_dense, cloud.point_step) == (h, w, False, 16)
    assert [f.name for f in cloud.fields] == ["x", "y", "z"]
    xyz, _ = _xyz(cloud)
    assert np.array_equal(np.isnan(xyz[..., 2]), ~known)
    assert np.allclose(
        xyz[..., 2], z, rtol=1e-5, equal_nan=True
    )  # the cloud's z is the depth image
    # the plane: away from the network's top/bottom border rows and the x < D band
    inner = np.zeros((h, w), bool)
    inner[12 : h - 12, 32:] = True
    pz = xyz[..., 2][inner]
    good = np.abs(pz - z_true) <= 0.01 * z_true
    assert abs(np.nanmedian(pz) - z_true) <= 0.01 * z_true, np.nanmedian(pz)
    assert good.mean() >= 0.9, f"{good.mean():.3f} of the plane's points within 1 %"
    v, u = np.nonzero(inner)
    sel = good
    x, y, zz = xyz[..., 0][inner][sel], xyz[..., 1][inner][sel], pz[sel]
    assert np.allclose(x, (u[sel] - CX) * zz / FX, rtol=1e-5, atol=1e-6)
    assert np.allclose(y, (v[sel] - CY) * zz / FX, rtol=1e-5, atol=1e-6)


@pytest.fixture(scope="module")
def pair():
    return make_pair(SyntheticConfig(height=64, width=96, max_disp=20, n_objects=2), seed=7)


def test_colour_max_range_and_mono(weights, pair):
    """rgb8 left image: an rgb field with its colours (bgr8 reordered); max_range NaNs the far
    points and leaves the depth image alone; mono8: x y z only."""
    max_range = 2.0
    drv = Driver(ns="/o2")
    left, right = colour_pair(pair.left, pair.right)
    try:
        with NodeProcess(
            _base(
                weights,
                publish_depth=True,
                publish_points=True,
                max_range=max_range,
                refine="none",
            ),
            ns="/o2",
        ) as node:
            drv.wait_for_node()
            drv.publish_pair(left, right, stamp(1), encoding="rgb8")
            d1, z1, c1 = _outputs(drv, 1)
            drv.publish_pair(
                left[..., ::-1].copy(), right[..., ::-1].copy(), stamp(2), encoding="bgr8"
            )
            d2, z2, c2 = _outputs(drv, 2)
            drv.publish_pair(pair.left, pair.right, stamp(3))
            d3, z3, c3 = _outputs(drv, 3)
            assert "Traceback" not in node.output
    finally:
        drv.close()
    from stereowide_ros.pipeline.pointcloud import unpack_rgb

    for disp, depth, cloud in ((d1, z1, c1), (d2, z2, c2)):
        assert [(f.name, f.offset) for f in cloud.fields] == [
            ("x", 0),
            ("y", 4),
            ("z", 8),
            ("rgb", 16),
        ]
        assert cloud.point_step == 32 and cloud.row_step == 32 * 96
        xyz, a = _xyz(cloud)
        assert np.array_equal(unpack_rgb(a["rgb"]), left)
        d = disparity_array(disp)
        z = _depth_array(depth)
        known = (d >= disp.min_disparity) & (d > 0)
        assert np.array_equal(np.isnan(z), ~known)  # no range limit on depth
        assert np.array_equal(np.isnan(xyz[..., 2]), ~known | (z > max_range))
        assert (z[known] > max_range).any() and (
            z[known] <= max_range
        ).any()  # the limit did something
    assert [f.name for f in c3.fields] == ["x", "y", "z"] and c3.point_step == 16


def test_nothing_3d_without_camera_info(weights, pair):
    drv = Driver(ns="/o3")
    try:
        with NodeProcess(
            _base(weights, publish_depth=True, publish_points=True), ns="/o3"
        ) as node:
            drv.wait_for_node()
            for i in range(2):
                drv.publish_pair(pair.left, pair.right, stamp(10 + i), info=False)
                time.sleep(0.5)
            assert drv.wait_for(2, 30), node.output
            time.sleep(1.0)
            out = node.output
    finally:
        drv.close()
    assert drv.depth == [] and drv.points == []
    assert (
        out.count("nothing published on stereo/depth or stereo/points2") == 1
    )  # one-time warning
    assert drv.received[0].f == 0.0


def _values(st):
    return {kv.key: kv.value for kv in st.values}


def test_diagnostics_counts_and_levels(weights, pair):
    """Known drops, then each level: the counters add up and the level follows the rules."""
    ns = "/o4"
    drv = Driver(ns=ns)
    name = f"{ns}/stereowide: stereo matching"
    f32 = pair.left.astype(np.float32)
    try:
        with NodeProcess(_base(weights, diagnostics_stall_seconds=2.0), ns=ns) as node:
            drv.wait_for_node()
            assert drv.wait_until(lambda: drv.status(name) is not None, 10), node.output
            first = drv.status(name)
            assert first.level == b"\x00" and first.message == "waiting for images"
            assert (
                _values(first)["device"] == "cpu"
                and _values(first)["precision"] == f"auto ({_auto_precision()})"
            )
            # the test weights have no trust model beside them: the confidence is the softmax
            assert _values(first)["confidence"].startswith("softmax"), _values(first)
            sec = 100
            for _ in range(2):  # 2 published
                sec += 1
                drv.publish_pair(pair.left, pair.right, stamp(sec))
                time.sleep(0.5)
            for _ in range(3):  # 3 rejected
                sec += 1
                drv.publish_pair(f32, f32, stamp(sec), encoding="32FC1")
                time.sleep(0.5)
            sec += 1
            drv.publish_image("left", pair.left, stamp(sec))  # unmatched: pruned by the next pair
            time.sleep(0.3)
            sec += 1
            drv.publish_pair(pair.left, pair.right, stamp(sec))  # published
            bad = camera_info(stamp(sec), 96, 64, False)
            bad.p = [0.0] * 12
            drv.left_info.publish(bad)  # rejected camera_info
            assert drv.wait_for(3, 30), node.output
            time.sleep(2.5)
            st = drv.status(name)
            v = _values(st)
            counts = {
                k: v[k]
                for k in (
                    "left images received",
                    "right images received",
                    "pairs matched",
                    "disparity published",
                    "rejected pairs",
                    "rejected: unsupported encoding",
                    "dropped unmatched images",
                    "rejected camera_info",
                    "dropped stale pairs",
                    "depth published",
                )
            }
            assert counts == {
                "left images received": "7",
                "right images received": "6",
                "pairs matched": "6",
                "disparity published": "3",
                "rejected pairs": "3",
                "rejected: unsupported encoding": "3",
                "dropped unmatched images": "1",
                "rejected camera_info": "1",
                "dropped stale pairs": "0",
                "depth published": "0",
            }, node.output[-2000:]
            assert float(v["model time (ms)"]) > 0 and float(v["latency (ms)"]) >= float(
                v["model time (ms)"]
            )
            assert st.level == b"\x00"  # idle now
            # every pair rejected: ERROR
            t_end = time.monotonic() + 3.0
            while time.monotonic() < t_end:
                sec += 1
                drv.publish_pair(f32, f32, stamp(sec), encoding="32FC1", info=False)
                time.sleep(0.2)
            st = drv.status(name)
            assert st.level == b"\x02" and "every pair rejected" in st.message, st.message
            # images arrive, none pairs: WARN (once the rejections left the 2 s window)
            t_end = time.monotonic() + 4.5
            while time.monotonic() < t_end:
                sec += 1
                drv.publish_image("left", pair.left, stamp(sec))
                time.sleep(0.2)
            st = drv.status(name)
            assert st.level == b"\x01" and "no disparity was published" in st.message, st.message
            # a burst faster than inference: every matched pair is published, stale or rejected
            big = make_pair(
                SyntheticConfig(height=240, width=320, max_disp=20, n_objects=2), seed=1
            )
            before = int(_values(st)["pairs matched"])
            for i in range(6):
                sec += 1
                drv.publish_pair(big.left, big.right, stamp(sec), info=False)
                time.sleep(0.03)

            def accounted(v):
                return int(v["disparity published"]) + int(v["dropped stale pairs"]) + int(
                    v["rejected pairs"]
                ) == int(v["pairs matched"])

            time.sleep(2.0)
            assert drv.wait_until(lambda: accounted(_values(drv.status(name))), 60)
            v = _values(drv.status(name))
            assert int(v["pairs matched"]) - before >= 3 and int(v["dropped stale pairs"]) >= 1, v
            assert drv.status(name).level == b"\x00"
            node.stop()
            assert f"{v['dropped stale pairs']} stale pairs dropped" in node.output
    finally:
        drv.close()


def test_approximate_sync_over_dds(weights, pair):
    """message_filters' ImperfectMatch timeline in 10 ms steps (tolerance 25 ms):
    left a.xb..c. / right .A...B.C -> (a, A) and (c, B); a greedy matcher would pair (b, B)."""
    ns = "/o5"
    drv = Driver(ns=ns)
    events = [
        ("left", 0),
        ("right", 1),
        ("left", 2),
        ("left", 3),
        ("right", 5),
        ("left", 6),
        ("right", 7),
    ]
    try:
        with NodeProcess(
            _base(weights, approximate_sync=True, approximate_sync_tolerance_seconds=0.025), ns=ns
        ) as node:
            drv.wait_for_node()
            for side, k in events:
                st = stamp(50, k * 10_000_000)
                if side == "left":
                    drv.left_info.publish(camera_info(st, 96, 64, False))
                else:
                    drv.right_info.publish(camera_info(st, 96, 64, True))
                drv.publish_image(side, pair.left if side == "left" else pair.right, st)
                time.sleep(0.4)
            assert drv.wait_for(2, 30), node.output
            time.sleep(1.0)
    finally:
        drv.close()
    got = [m.header.stamp.nanosec // 10_000_000 for m in drv.received]
    assert got == [0, 6]  # stamped with the left image: a, then c (paired with B)


def test_depth_16uc1_over_dds(weights, pair):
    """depth_encoding switched at runtime from 32FC1 to 16UC1: the same pair gives the same
    disparity, and the 16UC1 depth is round(1000 x the 32FC1 one) wherever both are valid, read
    by a consumer as REP 118 says (uint16 mm, 0 = unknown)."""
    from test_pointcloud import rep118_depth_metres

    ns = "/o6"
    drv = Driver(ns=ns)
    try:
        with NodeProcess(_base(weights, publish_depth=True), ns=ns) as node:
            drv.wait_for_node()
            drv.publish_pair(pair.left, pair.right, stamp(1))
            d1, z1, _ = _outputs(drv, 1, points=False)
            results = ParamClient(drv, f"{ns}/stereowide").set(depth_encoding="16UC1")
            assert all(r.successful for r in results), results
            refused = ParamClient(drv, f"{ns}/stereowide").set(depth_encoding="16UC2")
            assert not refused[0].successful and "16UC1" in refused[0].reason
            drv.publish_pair(pair.left, pair.right, stamp(2))
            d2, z2, _ = _outputs(drv, 2, points=False)
            assert "Traceback" not in node.output
    finally:
        drv.close()
    assert np.array_equal(disparity_array(d1), disparity_array(d2))
    assert z1.encoding == "32FC1" and z2.encoding == "16UC1"
    assert z2.header == d2.header and (z2.width, z2.height) == (z1.width, z1.height)
    metres = _depth_array(z1).astype(np.float64)
    mm = np.frombuffer(bytes(z2.data), "<u2").reshape(z2.height, z2.step // 2)[:, : z2.width]
    both = np.isfinite(metres) & (mm > 0)
    assert both.sum() > 0.5 * mm.size
    assert np.array_equal(mm[both], np.rint(metres[both] * 1000.0))
    # 0 only where the metres are unknown or beyond 65.535 m
    assert np.all(np.isnan(metres[mm == 0]) | (metres[mm == 0] * 1000.0 > 65535.5))
    got = rep118_depth_metres(z2)
    assert np.array_equal(np.isfinite(got), both)
    assert np.abs(got[both] - metres[both]).max() <= 0.0005 + 1e-6


def test_points_stride_and_every_n_over_dds(weights):
    """points_stride 2 on a 95 x 63 image: an organised 48 x 32 cloud (rows and columns 0, 2, ...,
    rounded up) holding the full cloud's every other point, ~1/4 of its bytes; points_every_n 5:
    one cloud per 5 disparities, every disparity and depth still published; /diagnostics has
    each output's count and rate."""
    ns = "/o7"
    odd = make_pair(SyntheticConfig(height=63, width=95, max_disp=20, n_objects=2), seed=7)
    left, right = colour_pair(odd.left, odd.right)
    drv = Driver(ns=ns)
    name = f"{ns}/stereowide: stereo matching"
    try:
        params = _base(weights, publish_depth=True, publish_points=True, points_stride=2)
        with NodeProcess(params, ns=ns) as node:
            drv.wait_for_node()
            drv.publish_pair(left, right, stamp(1), encoding="rgb8")
            d1, _, c1 = _outputs(drv, 1)
            pc = ParamClient(drv, f"{ns}/stereowide")
            assert all(r.successful for r in pc.set(points_stride=1))
            drv.publish_pair(left, right, stamp(2), encoding="rgb8")
            d2, _, c2 = _outputs(drv, 2)
            assert all(r.successful for r in pc.set(points_every_n=5))
            clouds_before = len(drv.points)
            for sec in range(10, 20):
                drv.publish_pair(left, right, stamp(sec), encoding="rgb8")
                _outputs(drv, sec, points=False)  # one at a time: no stale drops
            time.sleep(1.5)  # a last cloud would have arrived by now
            assert drv.wait_until(
                lambda: (
                    drv.status(name) is not None
                    and _values(drv.status(name))["disparity published"] == "12"
                ),
                10,
            )
            v = _values(drv.status(name))
            assert "Traceback" not in node.output
    finally:
        drv.close()
    assert np.array_equal(disparity_array(d1), disparity_array(d2))
    assert (c2.height, c2.width) == (63, 95) and (c1.height, c1.width) == (32, 48)
    assert c1.row_step == 48 * c1.point_step and c1.point_step == c2.point_step == 32
    assert abs(len(c1.data) / len(c2.data) - 0.25) < 0.01  # 32 x 48 of 63 x 95 points
    full, strided = cloud_arrays(c2), cloud_arrays(c1)
    for k in ("x", "y", "z", "rgb"):
        assert np.array_equal(full[k][::2, ::2].view(np.uint32), strided[k].view(np.uint32)), (
            k
        )  # bit for bit, NaNs included
    stamps = [m.header.stamp.sec for m in drv.received]
    assert sorted(s for s in stamps if s >= 10) == list(range(10, 20))  # every disparity
    assert len([m for m in drv.depth if m.header.stamp.sec >= 10]) == 10
    clouds = [m.header.stamp.sec for m in drv.points[clouds_before:]]
    assert len(clouds) == 2 and clouds[1] - clouds[0] == 5, clouds
    assert v["points published"] == "4" and v["depth published"] == "12"
    rates = {k: float(v[f"{k} rate (Hz)"]) for k in ("depth", "points", "confidence")}
    assert rates["depth"] > 0 and rates["points"] <= rates["depth"] and rates["confidence"] == 0

"""pointcloud.py in isolation: depth and points from published (cx-adjusted) disparities against
exact geometry, stereo_image_proc's Q, NaN rules, the PointCloud2 layout."""

import math

import cv2
import numpy as np
import pytest
from std_msgs.msg import Header

from stereowide_ros.camera.image_msgs import float_image
from stereowide_ros.pipeline.pointcloud import (
    XYZ_STEP,
    XYZRGB_STEP,
    StereoGeometry,
    cloud_arrays,
    depth_from_disparity,
    disparity_values,
    pack_rgb,
    point_cloud2,
    points_from_disparity,
    unpack_rgb,
)

H, W = 24, 40


def projections(fx=400.0, fy=400.0, cx_l=20.0, cx_r=20.0, cy=12.0, b=0.12, fx_r=None):
    fr = fx if fx_r is None else fx_r
    pl = [fx, 0.0, cx_l, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    pr = [fr, 0.0, cx_r, -fr * b, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    return pl, pr


def scene(pl, pr, z):
    """Per left pixel (u, v) a point at depth z[v, u] seen there; returns (X, Y, Z) and the
    disparity the node publishes for it: x_l - x_r - (cx_l - cx_r), x_r from the right P."""
    u = np.arange(W, dtype=np.float64)[None, :].repeat(H, 0)
    v = np.arange(H, dtype=np.float64)[:, None].repeat(W, 1)
    x = (u - pl[2]) * z / pl[0]
    y = (v - pl[6]) * z / pl[5]
    u_r = (pr[0] * x + pr[2] * z + pr[3]) / z  # right P applied to (x, y, z, 1)
    return np.stack([x, y, z], -1), (u - u_r) - (pl[2] - pr[2])


@pytest.mark.parametrize("cx_r", [20.0, 14.5, 27.0])
def test_fronto_parallel_plane(cx_r):
    pl, pr = projections(cx_r=cx_r)
    g = StereoGeometry.from_projections(pl, pr)
    xyz, d = scene(pl, pr, np.full((H, W), 2.5))
    assert np.allclose(d, 400 * 0.12 / 2.5)  # the published d is f T / Z whatever the cx
    valid = np.ones((H, W), bool)
    pts = points_from_disparity(d.astype(np.float32), valid, g)
    assert np.allclose(pts[..., 2], 2.5, rtol=1e-5)
    assert np.allclose(pts, xyz, rtol=1e-5, atol=1e-6)
    assert np.allclose(depth_from_disparity(d, valid, g.f, g.baseline), 2.5, rtol=1e-6)


@pytest.mark.parametrize("fx,fy,cx_r", [(400.0, 400.0, 11.0), (380.0, 410.0, 26.0)])
def test_random_scene_round_trip(fx, fy, cx_r):
    """Points at random depths, projected into both views: reprojection recovers them exactly,
    depth is f * T / d, for unequal principal points and fx != fy."""
    pl, pr = projections(fx=fx, fy=fy, cx_r=cx_r)
    g = StereoGeometry.from_projections(pl, pr)
    z = np.random.default_rng(0).uniform(0.5, 30.0, (H, W))
    xyz, d = scene(pl, pr, z)
    valid = np.ones((H, W), bool)
    assert np.allclose(points_from_disparity(d, valid, g), xyz, rtol=1e-5, atol=1e-6)
    assert np.allclose(depth_from_disparity(d, valid, g.f, g.baseline), z, rtol=1e-5)
    assert g.dcx == pl[2] - cx_r and g.baseline == pytest.approx(0.12)


def test_equals_stereo_image_procs_q_on_raw_disparities():
    """image_geometry's Q through OpenCV's reprojectImageTo3D (what point_cloud_node runs) on raw
    disparities x_l - x_r gives our points; on the pre-adjusted ones it would shift twice."""
    pl, pr = projections(cx_r=15.0)
    g = StereoGeometry.from_projections(pl, pr)
    xyz, d = scene(pl, pr, np.random.default_rng(1).uniform(1.0, 10.0, (H, W)))
    raw = (d + g.dcx).astype(np.float32)
    cv = cv2.reprojectImageTo3D(raw, g.q_matrix().astype(np.float32))
    ours = points_from_disparity(d, np.ones((H, W), bool), g)
    assert np.allclose(cv, ours, rtol=1e-4, atol=1e-5) and np.allclose(
        ours, xyz, rtol=1e-5, atol=1e-6
    )
    doubled = cv2.reprojectImageTo3D(d.astype(np.float32), g.q_matrix().astype(np.float32))
    assert not np.allclose(doubled[..., 2], xyz[..., 2], rtol=0.01)


def test_invalid_nonpositive_and_far_pixels_are_nan():
    pl, pr = projections()
    g = StereoGeometry.from_projections(pl, pr)
    d = np.full((H, W), 9.6, np.float32)  # Z = 400 * 0.12 / 9.6 = 5 m
    valid = np.ones((H, W), bool)
    valid[0, :5] = False
    d[1, 0], d[1, 1], d[1, 2], d[1, 3] = 0.0, -2.0, np.nan, np.inf
    d[2, 0] = 4.8  # 10 m
    pts = points_from_disparity(d, valid, g)
    z = depth_from_disparity(d, valid, g.f, g.baseline)
    bad = ~valid
    bad[1, :4] = True
    assert np.array_equal(np.isnan(pts).any(-1), bad) and np.array_equal(
        np.isnan(pts).all(-1), bad
    )
    assert np.array_equal(np.isnan(z), bad)
    assert z[2, 0] == pytest.approx(10.0) and z[5, 5] == pytest.approx(5.0)
    near = points_from_disparity(d, valid, g, max_range=6.0)
    assert np.isnan(near[2, 0]).all() and near[5, 5, 2] == pytest.approx(5.0)
    assert np.array_equal(
        np.isnan(near).all(-1), bad | (np.arange(H)[:, None] == 2) & (np.arange(W) == 0)
    )


def test_geometry_refuses_unusable_projections():
    pl, pr = projections()
    assert StereoGeometry.from_projections(pl, pr) is not None
    assert StereoGeometry.from_projections(pl, pl) is None  # zero baseline
    assert StereoGeometry.from_projections([0.0] * 12, pr) is None
    bad = list(pr)
    bad[3] = math.nan
    assert StereoGeometry.from_projections(pl, bad) is None
    assert StereoGeometry.from_projections(pl, pr[:9]) is None


def test_disparity_values_follow_the_node_convention():
    """min_disparity = -(cx_l - cx_r), invalid = min_disparity - 1, valid values >=
    min_disparity."""
    dcx = 3.0
    vals = np.array([[5.0 - dcx, -dcx, -dcx - 1.0, np.nan]], np.float32)
    img = float_image(vals)
    d, valid = disparity_values(img, -dcx)
    assert np.array_equal(d[:, :3], vals[:, :3]) and valid.tolist() == [[True, True, False, False]]
    big = float_image(vals)
    big.is_bigendian, big.data = True, vals.astype(">f4").tobytes()
    assert np.array_equal(disparity_values(big, -dcx)[1], valid)


def test_rgb_packing():
    rgb = np.array([[[1, 2, 3], [255, 128, 0]]], np.uint8)
    packed = pack_rgb(rgb)
    assert packed.dtype == np.float32
    assert packed.view("<u4").tolist() == [[0x010203, 0xFF8000]]
    assert packed[0, :1].tobytes() == bytes([3, 2, 1, 0])  # b, g, r, 0 in memory
    assert np.array_equal(unpack_rgb(packed), rgb)


@pytest.mark.parametrize("colour", [False, True])
def test_point_cloud2_layout(colour):
    rng = np.random.default_rng(2)
    xyz = rng.normal(size=(H, W, 3)).astype(np.float32)
    xyz[0, 0] = np.nan
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8) if colour else None
    hdr = Header(frame_id="cam_left_optical")
    m = point_cloud2(xyz, hdr, rgb)
    assert (m.height, m.width, m.is_dense, m.is_bigendian) == (H, W, False, False)
    assert m.header.frame_id == "cam_left_optical"
    names = [(f.name, f.offset, f.datatype, f.count) for f in m.fields]
    want = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)] + (
        [("rgb", 16, 7, 1)] if colour else []
    )
    assert names == want
    assert m.point_step == (XYZRGB_STEP if colour else XYZ_STEP) and m.row_step == m.point_step * W
    assert len(m.data) == m.row_step * H
    a = cloud_arrays(m)
    got = np.stack([a["x"], a["y"], a["z"]], -1)
    assert np.array_equal(np.isnan(got), np.isnan(xyz)) and np.allclose(
        got[~np.isnan(xyz)], xyz[~np.isnan(xyz)]
    )
    if colour:
        assert np.array_equal(unpack_rgb(a["rgb"]), rgb)


def rep118_depth_metres(img) -> np.ndarray:
    """A consumer's reading of a REP 118 depth image from the message fields alone: 16UC1 is
    uint16 millimetres with 0 = no measurement, 32FC1 float32 metres with NaN = none."""
    if img.encoding == "16UC1":
        dt, scale, unknown = np.dtype(">u2" if img.is_bigendian else "<u2"), 1e-3, 0
    else:
        assert img.encoding == "32FC1"
        dt, scale, unknown = np.dtype(">f4" if img.is_bigendian else "<f4"), 1.0, None
    assert img.step >= img.width * dt.itemsize
    raw = (
        np.frombuffer(bytes(img.data), np.uint8)
        .reshape(img.height, img.step)[:, : img.width * dt.itemsize]
        .copy()
        .view(dt)
    )
    z = raw.astype(np.float64) * scale
    if unknown is not None:
        z[raw == unknown] = np.nan
    return z


def test_depth_16uc1_is_rounded_millimetres_and_saturates_to_unknown():
    """depth_encoding 16UC1: round(1000 x the 32FC1 depth) where both are valid; a pixel deeper
    than 65.535 m is 0 (unknown), not 65535 and not wrapped (70 m would wrap to 4464 mm)."""
    from stereo_msgs.msg import DisparityImage

    from stereowide_ros.pipeline.pair import NodeParams, compute_3d_msgs

    pl, pr = projections()  # f T = 48 m px
    g = StereoGeometry.from_projections(pl, pr)
    rng = np.random.default_rng(5)
    d = rng.uniform(0.8, 60.0, (H, W)).astype(np.float32)
    d[0, 0] = 48.0 / 70.0  # 70 m: beyond 16UC1
    d[0, 1] = np.float32(48.0 / 65.535)  # at the limit: still representable (or just beyond)
    d[0, 2] = 48.0 / 65.0  # 65 m: kept
    d[1, 0] = -1.0  # invalid (min_disparity - 1)
    d[1, 1] = 1e-6  # d > 0 but ~4.8e7 m away
    dmsg = DisparityImage()
    dmsg.header.frame_id = "cam"
    dmsg.min_disparity, dmsg.max_disparity = 0.0, 64.0
    dmsg.f, dmsg.t = g.f, g.baseline
    dmsg.image = float_image(d, dmsg.header)
    left = float_image(np.zeros((H, W), np.float32))
    left.encoding = "mono8"  # compute_3d_msgs only reads the left image for the cloud's colour
    metres, _ = compute_3d_msgs(dmsg, left, g, NodeParams(), True, False)
    mm, _ = compute_3d_msgs(dmsg, left, g, NodeParams(depth_encoding="16UC1"), True, False)
    assert metres.encoding == "32FC1" and mm.encoding == "16UC1"
    assert (mm.width, mm.height, mm.step, mm.is_bigendian) == (W, H, 2 * W, False)
    assert mm.header == metres.header == dmsg.header
    z32 = np.frombuffer(bytes(metres.data), "<f4").reshape(H, W)
    z16 = np.frombuffer(bytes(mm.data), "<u2").reshape(H, W)
    both = np.isfinite(z32) & (z16 > 0)
    assert both.sum() >= H * W - 4
    assert np.array_equal(z16[both], np.rint(z32[both].astype(np.float64) * 1000.0))
    assert z16[0, 0] == 0 and z32[0, 0] == pytest.approx(70.0)  # saturated: unknown
    assert z16[1, 1] == 0 and z16[1, 0] == 0 and np.isnan(z32[1, 0])
    assert z16[0, 2] == 65000
    assert z16[0, 1] in (0, 65535) and (z16[0, 1] == 0) == (round(z32[0, 1] * 1000) > 65535)
    # the consumer side: REP 118 read from the message alone agrees with the metres to 0.5 mm
    # and calls the saturated pixel unknown
    got = rep118_depth_metres(mm)
    assert np.isnan(got[0, 0]) and np.isnan(got[1, 1])
    ok = np.isfinite(got)
    assert np.array_equal(ok, both)
    assert np.abs(got[ok] - z32[ok]).max() <= 0.0005 + 1e-9

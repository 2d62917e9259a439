"""Rectification from CameraInfo (rectify.py): OpenCV's maps against the models' formulas, the
cache, the refusals; the node with ``rectify: true`` over real DDS on a synthetic pair seen
through a known unrectified rig; an unrectified compressed bag through ``stereowide-bag``."""

import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CameraInfo
from stereo_msgs.msg import DisparityImage

import stereowide_ros
from stereowide_ros.cli.bag import main as bag_main
from stereowide_ros.bag.io import iter_bag
from stereowide_ros.data.synthetic import SyntheticConfig, make_pair
from stereowide_ros.bag.synthetic import generic_rig_infos, write_synthetic_bag
from stereowide_ros.camera.image_msgs import (
    ImageConversionError,
    decode_disparity,
    image_to_numpy,
    numpy_to_image,
    stereo_camera_infos,
)
from stereowide_ros.camera.rectify import (
    BAD_INFO,
    SIZE_MISMATCH,
    CameraModel,
    RectifyCache,
    build_maps,
    distort_image,
    rectify_array,
    rectify_image,
    reference_map,
)

from node_harness import Driver, NodeProcess, disparity_array, stamp

SHIPPED_S4 = str(Path(stereowide_ros.__file__).parent / "weights" / "s4_learned.pt")
W, H, D = 160, 120, 24


def _info(model: str, d, rot=0.02, w=W, h=H) -> CameraInfo:
    m = CameraInfo()
    m.width, m.height, m.distortion_model, m.d = w, h, model, d
    m.k = [130.0, 0.0, 81.0, 0.0, 128.0, 59.0, 0.0, 0.0, 1.0]
    r, _ = cv2.Rodrigues(np.array([rot, -rot, rot / 2]))
    m.r = [float(v) for v in r.ravel()]
    m.p = [120.0, 0.0, 80.0, 0.0, 0.0, 120.0, 60.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    return m


MODELS = [
    ("plumb_bob", [-0.2, 0.05, 0.001, -0.001, 0.0]),
    ("rational_polynomial", [-0.2, 0.05, 0.001, -0.001, 0.01, 0.02, 0.0, 0.01]),
    ("equidistant", [0.05, -0.01, 0.002, 0.0]),
]


@pytest.mark.parametrize("model,d", MODELS)
def test_opencv_maps_equal_the_formulas(model, d):
    m = CameraModel.from_info(_info(model, d))
    fast = build_maps(m, float_maps=True)
    rx, ry = reference_map(m)
    assert np.abs(fast.map1 - rx).max() < 1e-3 and np.abs(fast.map2 - ry).max() < 1e-3
    u = np.arange(W, dtype=np.float32)[None, :]
    assert np.abs(rx - u).max() > 2.0  # the maps really move pixels


@pytest.mark.parametrize("model,d", MODELS)
def test_rectify_undoes_distort(model, d):
    m = CameraModel.from_info(_info(model, d))
    rng = np.random.default_rng(0)
    rect = cv2.GaussianBlur(rng.integers(0, 256, (H, W)).astype(np.uint8), (5, 5), 1.5)
    back = rectify_array(distort_image(rect, m), build_maps(m)).astype(float)
    rx, ry = reference_map(m)
    inside = (rx > 2) & (rx < W - 3) & (ry > 2) & (ry < H - 3)
    err = np.abs(back - rect)[inside].mean()
    shifted = np.abs(np.roll(rect, 1, axis=1).astype(float) - rect)[inside].mean()
    assert inside.mean() > 0.85 and err < 0.4 * shifted  # two bilinear resamplings, no offset


def test_refusals():
    ok = _info("plumb_bob", [0.0] * 5)
    cases = {
        "distortion model": _info("fisheye_kb8", [0.0] * 8),
        "coefficients": _info("plumb_bob", [0.1] * 8),
        "uncalibrated": _info("plumb_bob", []),
        "binning": _info("plumb_bob", [0.0] * 5),
        "roi": _info("plumb_bob", [0.0] * 5),
        "nan": _info("plumb_bob", [float("nan")] + [0.0] * 4),
    }
    cases["uncalibrated"].k, cases["uncalibrated"].r = [0.0] * 9, [0.0] * 9
    cases["binning"].binning_x = 2
    cases["roi"].roi.width, cases["roi"].roi.height = 50, 50
    for name, info in cases.items():
        with pytest.raises(ImageConversionError) as e:
            CameraModel.from_info(info)
        assert e.value.reason == BAD_INFO, name
    CameraModel.from_info(ok)  # zeros for D are fine, as is an empty D
    ok.d = []
    CameraModel.from_info(ok)
    img = numpy_to_image(np.zeros((H + 2, W), np.uint8), "mono8")
    with pytest.raises(ImageConversionError) as e:
        rectify_image(img, ok, RectifyCache())
    assert e.value.reason == SIZE_MISMATCH


def test_cache_builds_once_per_calibration_and_keeps_encodings():
    cache = RectifyCache(size=2)
    a, b = _info(*MODELS[0]), _info(*MODELS[1])
    rgb = numpy_to_image(np.full((H, W, 3), 90, np.uint8), "bgr8")
    mono16 = numpy_to_image(np.full((H, W), 4000, np.uint16), "mono16")
    out = rectify_image(rgb, a, cache)
    assert out.encoding == "rgb8" and cache.builds == 1
    out16 = rectify_image(mono16, a, cache)
    assert out16.encoding == "mono16" and image_to_numpy(out16)[H // 2, W // 2] == 4000
    rectify_image(rgb, b, cache)
    rectify_image(rgb, a, cache)
    assert cache.builds == 2  # a and b each built once
    c = _info("plumb_bob", [-0.1, 0.0, 0.0, 0.0, 0.0])
    rectify_image(rgb, c, cache)  # a third calibration evicts the least recently used (b)
    rectify_image(rgb, b, cache)
    assert cache.builds == 4


# ------------------------------------------------------------------------------- the node
def _rig(variant: int):
    """Rectified infos (P) and the unrectified rig's infos; variant 1 changes the distortion."""
    rect = stereo_camera_infos(0, W, H, 0.8 * W, 0.12)
    raw = generic_rig_infos(rect)
    if variant:
        raw[0].d = [-0.2, 0.06, 0.0, 0.0, 0.0]
        raw[1].d = [-0.15, 0.03, 0.0, 0.0, 0.002, 0.0, 0.0, 0.0]
    return rect, raw


def _coverage(raw):
    """Pixels both rectified images take from inside their raw images."""
    ok = np.ones((H, W), bool)
    for info in raw:
        rx, ry = reference_map(CameraModel.from_info(info))
        ok &= (rx >= 1) & (rx <= W - 2) & (ry >= 1) & (ry <= H - 2)
    return ok


def test_node_rectifies_from_camera_info():
    """An unrectified pair (the synthetic rectified pair seen through a known rig) with its
    CameraInfo and rectify: true: disparities within 1 px of the GT on >= 90 % of the valid
    pixels; a changed CameraInfo builds new maps; a pair without camera_info is rejected."""
    scene = make_pair(SyntheticConfig(height=H, width=W, max_disp=16, n_objects=2), seed=5)
    drv = Driver(ns="/tr1")
    params = {"weights": SHIPPED_S4, "use_compile": False, "max_disparity": D, "rectify": True}
    results = []
    try:
        with NodeProcess(params, ns="/tr1") as node:
            drv.wait_for_node(node=node)
            # no camera_info yet: rejected, never rectified by guess
            drv.publish_pair(scene.left, scene.right, stamp(5), info=False)
            assert drv.wait_until(lambda: "rectify: no valid camera_info" in node.output, 20), (
                node.output
            )
            for i, variant in enumerate((0, 1)):
                _, raw = _rig(variant)
                st = stamp(10 + i)
                for info in raw:
                    info.header.stamp = st
                drv.left_info.publish(raw[0])
                drv.right_info.publish(raw[1])
                time.sleep(0.05)
                left = distort_image(scene.left, CameraModel.from_info(raw[0]))
                right = distort_image(scene.right, CameraModel.from_info(raw[1]))
                drv.publish_pair(left, right, st, info=False)
                assert drv.wait_for(i + 1, 60), node.output
                built = str(2 * (i + 1))

                def maps_built(built=built):
                    s = drv.status("stereo matching")
                    return (
                        s is not None
                        and {kv.key: kv.value for kv in s.values}.get("rectification maps built")
                        == built
                    )

                assert drv.wait_until(maps_built, 15)
                results.append((raw, drv.received[i]))
            st = drv.status("stereo matching")
            kv = {k.key: k.value for k in st.values}
            assert kv["rejected: no camera_info to rectify"] == "1" and kv["rectify"] == "on"
    finally:
        drv.close()
    for raw, msg in results:
        assert msg.f == pytest.approx(0.8 * W) and msg.t == pytest.approx(0.12)  # P's camera
        d = disparity_array(msg)
        valid = (d >= msg.min_disparity) & np.isfinite(scene.disparity) & _coverage(raw)
        valid[:, :D] = False  # outside the valid window
        close = (np.abs(d - scene.disparity) <= 1.0)[valid].mean()
        assert valid.mean() > 0.5 and close >= 0.9, close


# ------------------------------------------------------------------------------- bags
def test_unrectified_compressed_bag_matches_the_rectified_raw_bag(tmp_path):
    """On a synthetic rig: a PNG-compressed, unrectified bag with --rectify gives
    disparities within 1 px of the rectified raw bag's on >= 95 % of the pixels valid in both."""
    kw = dict(height=H, width=W, max_disp=16, seed=3, n_objects=3)
    ref = write_synthetic_bag(tmp_path / "ref", 2, **kw)
    rig = write_synthetic_bag(tmp_path / "rig", 2, compression="png", unrectified=True, **kw)
    args = ["--weights", SHIPPED_S4, "--no-compile", "--max-disparity", str(D), "--no-progress"]
    assert bag_main(["process", str(ref.path), str(tmp_path / "ref_out"), *args]) == 0
    assert bag_main(["process", str(rig.path), str(tmp_path / "rig_out"), "--rectify", *args]) == 0
    outs = [
        [
            decode_disparity(deserialize_message(m, DisparityImage))
            for _, m in iter_bag(tmp_path / name, "/stereo/disparity")
        ]
        for name in ("ref_out", "rig_out")
    ]
    assert len(outs[0]) == len(outs[1]) == 2
    for a, b in zip(*outs):
        both = np.isfinite(a) & np.isfinite(b)
        assert both.mean() > 0.7
        assert (np.abs(a - b)[both] <= 1.0).mean() >= 0.95

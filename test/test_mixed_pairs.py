"""Pairs whose two images differ in encoding but not in size (colour / mono, 8 / 16 bit, raw or
compressed): each image is converted to grey on its own and matched; the cloud takes the left
image's colour; only a size mismatch is refused."""

import numpy as np
import pytest

from stereowide_ros.camera.compressed import decode_compressed, encode_compressed
from stereowide_ros.camera.image_msgs import ImageConversionError, numpy_to_image
from stereowide_ros.data.synthetic import SyntheticConfig, make_pair
from stereowide_ros.model.matcher import to_gray
from stereowide_ros.pipeline.pair import (
    Calibration,
    NodeParams,
    compute_3d_msgs,
    compute_disparity_msg,
    load_matcher,
)
from stereowide_ros.pipeline.pointcloud import cloud_arrays, unpack_rgb

from node_harness import Driver, NodeProcess, camera_info, disparity_array, stamp

H, W = 120, 160


def _exact_colours() -> dict[int, np.ndarray]:
    """grey level -> a colour (r, g, b), channels far apart, whose luma (to_gray, float32) is that
    level's grey exactly: a colour image made of them is the mono image to the bit, so a pair
    with one colour image must give the all-mono pair's disparities bit for bit."""
    r, b = np.meshgrid(np.arange(256), np.arange(256), indexing="ij")
    out = {}
    for v in range(256):
        g = np.rint((v - 0.299 * r - 0.114 * b) / 0.587)
        ok = (g >= 0) & (g <= 255)
        rgb = np.stack([r[ok], g[ok], b[ok]], -1).astype(np.uint8)
        exact = to_gray(rgb[None])[0] == to_gray(np.array([[v]], np.uint8))[0, 0]
        if exact.any():
            cand = rgb[exact].astype(int)
            spread = cand.max(1) - cand.min(1)
            out[v] = cand[np.argmax(spread)].astype(np.uint8)
    return out


@pytest.fixture(scope="module")
def images():
    """mono8 left / right restricted to the levels with an exact colour, their colour versions
    (as rgb8) and their mono16 versions (x 257: the same grey, exactly)."""
    colours = _exact_colours()
    levels = np.array(sorted(colours))
    p = make_pair(SyntheticConfig(height=H, width=W, max_disp=20, n_objects=2), seed=11)
    lut = np.array([levels[np.abs(levels - v).argmin()] for v in range(256)], np.uint8)
    mono = [lut[p.left], lut[p.right]]
    table = np.zeros((256, 3), np.uint8)
    for v, c in colours.items():
        table[v] = c
    rgb = [table[m] for m in mono]
    for m, c in zip(mono, rgb):
        assert np.array_equal(to_gray(c), to_gray(m))  # the construction holds
        assert (c.max(-1).astype(int) - c.min(-1)).mean() > 40  # and it is colourful
    return {
        "mono8": mono,
        "rgb8": rgb,
        "bgr8": [np.ascontiguousarray(c[..., ::-1]) for c in rgb],
        "mono16": [m.astype(np.uint16) * 257 for m in mono],
    }


COMBOS = [
    ("rgb8", "mono8"),
    ("mono8", "rgb8"),
    ("bgr8", "mono8"),
    ("mono8", "mono16"),
    ("mono16", "mono8"),
    ("rgb8", "mono16"),
    ("mono16", "bgr8"),
]


def _msgs(images, lenc, renc, compressed: bool):
    out = []
    for side, enc in ((0, lenc), (1, renc)):
        arr = images[enc][side]
        if compressed:  # PNG: lossless, so bit for bit as raw
            msg = decode_compressed(encode_compressed(arr, enc, "png"))
        else:
            msg = numpy_to_image(arr, enc)
        msg.header.stamp = stamp(1)
        msg.header.frame_id = "cam"
        out.append(msg)
    return out


@pytest.fixture(scope="module")
def matcher(weights):
    return load_matcher(NodeParams(weights=weights, use_compile=False))


@pytest.mark.parametrize("compressed", [False, True], ids=["raw", "png"])
@pytest.mark.parametrize("lenc,renc", COMBOS)
def test_mixed_pair_matches_the_mono_pair(images, matcher, lenc, renc, compressed):
    """The pipeline (node and bag tool): bit for bit the all-mono pair's disparity; the cloud is
    coloured from the left image exactly when the left image has colour."""
    p = NodeParams(max_disparity=24, weights="x", use_compile=False)
    infos = [camera_info(stamp(1), W, H, right) for right in (False, True)]
    calib = Calibration.from_infos(*infos)
    ref_l, ref_r = _msgs(images, "mono8", "mono8", compressed)
    want, _ = compute_disparity_msg(matcher, ref_l, ref_r, calib, p, False)
    lmsg, rmsg = _msgs(images, lenc, renc, compressed)
    assert (lmsg.encoding, rmsg.encoding) == (lenc, renc)  # decoded to what was sent
    got, _ = compute_disparity_msg(matcher, lmsg, rmsg, calib, p, False)
    assert bytes(got.image.data) == bytes(want.image.data)
    _, cloud = compute_3d_msgs(got, lmsg, calib.geometry, p, False, True)
    fields = [f.name for f in cloud.fields]
    if lenc in ("rgb8", "bgr8"):
        assert fields == ["x", "y", "z", "rgb"]
        assert np.array_equal(unpack_rgb(cloud_arrays(cloud)["rgb"]), images["rgb8"][0])
    else:
        assert fields == ["x", "y", "z"]


def test_only_a_size_mismatch_is_refused(images, matcher):
    p = NodeParams(max_disparity=24, weights="x", use_compile=False)
    left = numpy_to_image(images["rgb8"][0], "rgb8")
    right = numpy_to_image(np.ascontiguousarray(images["mono8"][1][:, :-1]), "mono8")
    with pytest.raises(ImageConversionError) as exc:
        compute_disparity_msg(matcher, left, right, Calibration(), p, False)
    assert exc.value.reason == "left/right mismatch"
    assert f"{W}x{H} 'rgb8' vs {W - 1}x{H} 'mono8'" in str(exc.value)


def _node_case(weights, images, ns, compressed: bool):
    """Through the node over DDS: the mono pair, then colour-left / mono-right and mono8 / mono16
    pairs of the same images: bit-for-bit disparities, a coloured cloud for the colour left."""
    from test_compressed import CompressedDriver

    params = {
        "weights": weights,
        "use_compile": False,
        "max_disparity": 24,
        "publish_points": True,
        "input_transport": "compressed" if compressed else "raw",
    }
    drv = CompressedDriver(ns) if compressed else Driver(ns=ns)
    cases = [("mono8", "mono8"), ("rgb8", "mono8"), ("mono8", "mono16"), ("bgr8", "mono16")]
    got = {}
    try:
        with NodeProcess(params, ns=ns) as node:
            if compressed:
                drv.wait_for_compressed_node(node)
            else:
                drv.wait_for_node(node=node)
            for sec, (lenc, renc) in enumerate(cases, start=1):
                if compressed:
                    left, right = (
                        encode_compressed(images[enc][i], enc, "png")
                        for i, enc in ((0, lenc), (1, renc))
                    )
                    drv.publish_compressed(left, right, stamp(sec))
                else:
                    for side, enc, right in (("left", lenc, False), ("right", renc, True)):
                        info = camera_info(stamp(sec), W, H, right)
                        (drv.right_info if right else drv.left_info).publish(info)
                    for side, i, enc in (("left", 0, lenc), ("right", 1, renc)):
                        drv.publish_image(side, images[enc][i], stamp(sec), enc)

                def arrived(sec=sec):
                    d = [m for m in list(drv.received) if m.header.stamp.sec == sec]
                    c = [m for m in list(drv.points) if m.header.stamp.sec == sec]
                    return (d[0], c[0]) if d and c else None

                assert drv.wait_until(lambda: arrived() is not None, 60), node.output[-3000:]
                got[(lenc, renc)] = arrived()
            assert "Traceback" not in node.output and "mismatch" not in node.output
    finally:
        drv.close()
    ref = disparity_array(got[("mono8", "mono8")][0])
    for (lenc, renc), (disp, cloud) in got.items():
        assert np.array_equal(disparity_array(disp), ref), (lenc, renc)
        fields = [f.name for f in cloud.fields]
        if lenc == "mono8":
            assert fields == ["x", "y", "z"], (lenc, renc)
        else:
            assert fields == ["x", "y", "z", "rgb"], (lenc, renc)
            assert np.array_equal(unpack_rgb(cloud_arrays(cloud)["rgb"]), images["rgb8"][0])


def test_mixed_raw_pairs_through_the_node(weights, images):
    _node_case(weights, images, "/mx1", compressed=False)


def test_mixed_compressed_pairs_through_the_node(weights, images):
    _node_case(weights, images, "/mx2", compressed=True)


@pytest.mark.parametrize("lenc,renc", [("rgb8", "mono8"), ("mono8", "bgr8")])
def test_a_jpeg_colour_mono_pair_is_matched_each_image_on_its_own(images, matcher, lenc, renc):
    """JPEG is lossy, so a colour JPEG's grey is not the mono JPEG's: the pair is matched (not
    refused) on each decoded image's own grey, bit for bit the library on the decoded images, and
    the cloud takes the left image's colour when it has colour."""
    from stereowide_ros.camera.image_msgs import image_to_numpy

    # threshold 0: the untrained test weights' confidence is near uniform, and the comparison
    # needs the pixels
    p = NodeParams(max_disparity=24, weights="x", use_compile=False, softmax_threshold=0.0)
    calib = Calibration.from_infos(*[camera_info(stamp(1), W, H, r) for r in (False, True)])
    msgs = []
    for side, enc in ((0, lenc), (1, renc)):
        msg = decode_compressed(encode_compressed(images[enc][side], enc, "jpeg"))
        msg.header.stamp, msg.header.frame_id = stamp(1), "cam"
        msgs.append(msg)
    got, _ = compute_disparity_msg(matcher, *msgs, calib, p, False)
    left, right = (image_to_numpy(m) for m in msgs)
    res = matcher.compute_downscaled(left, right, 24, 1, p.readout_for(matcher))
    want = np.where(res.valid, res.disparity, np.float32(got.min_disparity - 1))
    assert res.valid.mean() > 0.5 and np.array_equal(disparity_array(got), want)
    _, cloud = compute_3d_msgs(got, msgs[0], calib.geometry, p, False, True)
    assert [f.name for f in cloud.fields][3:] == (["rgb"] if lenc != "mono8" else [])

"""Compressed input: image_transport's format strings, JPEG / PNG decoding and its refusals
(compressed.py), the node with ``input_transport: compressed`` over real DDS, and compressed bags
through ``stereowide-bag process``."""

import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CompressedImage
from stereo_msgs.msg import DisparityImage

import stereowide_ros
from stereowide_ros import InferenceConfig, StereoMatcher
from stereowide_ros.cli.bag import main as bag_main
from stereowide_ros.bag.io import iter_bag
from stereowide_ros.camera.compressed import (
    CORRUPT,
    UNKNOWN_FORMAT,
    decode_compressed,
    encode_compressed,
    parse_format,
)
from stereowide_ros.data.synthetic import SyntheticConfig, make_pair
from stereowide_ros.bag.synthetic import write_synthetic_bag
from stereowide_ros.camera.image_msgs import ImageConversionError, decode_disparity, image_to_numpy
from stereowide_ros.pipeline.pair import NodeParams

from node_harness import Driver, NodeProcess, camera_info, colour_pair, disparity_array, stamp

# the shipped S4 + learned weights: trained, so a comparison with the synthetic GT means something
SHIPPED_S4 = str(Path(stereowide_ros.__file__).parent / "weights" / "s4_learned.pt")
D = 24
JPEG_QUALITY = 95


@pytest.fixture(scope="module")
def pair():
    return make_pair(SyntheticConfig(height=120, width=160, max_disp=16, n_objects=2), seed=7)


# ------------------------------------------------------------------------------- pure functions
@pytest.mark.parametrize(
    "fmt,codec,encoding",
    [
        ("bgr8; jpeg compressed bgr8", "jpeg", "bgr8"),
        ("rgb8; jpeg compressed bgr8", "jpeg", "rgb8"),
        ("mono8; jpeg compressed mono8", "jpeg", "mono8"),
        ("mono8; png compressed mono8", "png", "mono8"),
        ("mono8; png compressed", "png", "mono8"),
        ("mono16; png compressed mono16", "png", "mono16"),
        ("jpeg", "jpeg", None),
        ("png", "png", None),
        (" JPG ", "jpeg", None),
    ],
)
def test_parse_format(fmt, codec, encoding):
    f = parse_format(fmt)
    assert (f.codec, f.encoding) == (codec, encoding)


@pytest.mark.parametrize(
    "fmt",
    ["", "webp", "16UC1; compressedDepth png", "bgr8; tiff compressed bgr8", "; png compressed"],
)
def test_unknown_formats_are_refused(fmt):
    with pytest.raises(ImageConversionError) as e:
        parse_format(fmt)
    assert e.value.reason == UNKNOWN_FORMAT


def _images():
    rng = np.random.default_rng(0)
    gray = cv2.GaussianBlur(rng.integers(0, 256, (40, 56), dtype=np.uint8), (3, 3), 0)
    rgb = np.stack([gray, 255 - gray, gray // 2], axis=2)
    return {
        "mono8": gray,
        "mono16": gray.astype(np.uint16) * 257,
        "rgb8": rgb,
        "bgr8": rgb[..., ::-1].copy(),
        "rgba8": np.concatenate([rgb, np.full((40, 56, 1), 200, np.uint8)], axis=2),
    }


@pytest.mark.parametrize("encoding", ["mono8", "mono16", "rgb8", "bgr8", "rgba8"])
def test_png_round_trip_is_exact(encoding):
    img = _images()[encoding]
    msg = encode_compressed(img, encoding, "png")
    msg.header.frame_id = "cam"
    out = decode_compressed(msg)
    assert out.encoding == encoding and out.header.frame_id == "cam"
    ref_rgb = img[..., :3] if encoding != "bgr8" else img[..., ::-1]
    assert np.array_equal(image_to_numpy(out), ref_rgb if img.ndim == 3 else img)


@pytest.mark.parametrize("encoding", ["mono8", "rgb8", "bgr8"])
def test_jpeg_decodes_close_to_the_original(encoding):
    img = cv2.GaussianBlur(_images()[encoding], (9, 9), 3)  # JPEG's chroma subsampling: smooth
    out = image_to_numpy(
        decode_compressed(encode_compressed(img, encoding, "jpeg", quality=JPEG_QUALITY))
    ).astype(int)
    ref = (img[..., ::-1] if encoding == "bgr8" else img).astype(int)  # image_to_numpy: RGB
    err = np.abs(out - ref).mean()
    assert err < 2.0  # grey levels
    if img.ndim == 3:  # a channel-order mix-up would be far off
        assert np.abs(out[..., ::-1] - ref).mean() > 10 * err


def test_bare_codec_names_take_the_payload_layout():
    imgs = _images()
    assert decode_compressed(encode_compressed(imgs["mono8"], "mono8", "png", "png")).encoding == (
        "mono8"
    )
    m = decode_compressed(encode_compressed(imgs["bgr8"], "bgr8", "jpeg", "jpeg"))
    assert m.encoding == "bgr8"
    assert decode_compressed(
        encode_compressed(imgs["mono16"], "mono16", "png", "png")
    ).encoding == ("mono16")


def test_corrupt_payloads_are_refused():
    img = _images()["mono8"]
    jpeg = bytes(encode_compressed(img, "mono8", "jpeg").data)
    png = bytes(encode_compressed(img, "mono8", "png").data)
    cases = {
        "truncated jpeg": ("mono8; jpeg compressed mono8", jpeg[: len(jpeg) // 2]),
        "garbled jpeg body": (
            "mono8; jpeg compressed mono8",
            jpeg[:30] + bytes(len(jpeg) - 32) + jpeg[-2:],
        ),
        "truncated png": ("mono8; png compressed mono8", png[:-20]),
        "png bytes labelled jpeg": ("jpeg", png),
        "random bytes": ("png", bytes(range(256)) * 4),
        "empty": ("png", b""),
    }
    for name, (fmt, data) in cases.items():
        msg = CompressedImage(format=fmt)
        msg.data = data
        with pytest.raises(ImageConversionError) as e:
            decode_compressed(msg)
        assert e.value.reason == CORRUPT, name


# ------------------------------------------------------------------------------- the node
class CompressedDriver(Driver):
    """The harness driver with publishers on image_transport's compressed topics."""

    def __init__(self, ns: str) -> None:
        super().__init__(ns=ns)
        self.cpub = {
            side: self.node.create_publisher(
                CompressedImage, f"stereo/{side}/image_rect/compressed", QoSProfile(depth=10)
            )
            for side in ("left", "right")
        }

    def wait_for_compressed_node(self, node, timeout: float = 60.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            assert node.alive(), node.output
            if (
                self.cpub["left"].get_subscription_count()
                and self.cpub["right"].get_subscription_count()
                and self.node.count_publishers("stereo/disparity")
            ):
                time.sleep(0.4)
                return
            time.sleep(0.1)
        raise TimeoutError(node.output[-3000:])

    def publish_compressed(self, left: CompressedImage, right: CompressedImage, st) -> None:
        h, w = 120, 160
        self.left_info.publish(camera_info(st, w, h, False))
        self.right_info.publish(camera_info(st, w, h, True))
        time.sleep(0.02)
        for side, m in (("left", left), ("right", right)):
            m.header.stamp, m.header.frame_id = st, f"cam_{side}_optical"
            self.cpub[side].publish(m)


FORMATS = [  # (encoding of the published image, codec, format string)
    ("mono8", "png", "mono8; png compressed mono8"),
    ("mono8", "png", "mono8; png compressed"),
    ("bgr8", "png", "bgr8; png compressed bgr8"),
    ("rgb8", "png", "rgb8; png compressed bgr8"),
    ("mono8", "png", "png"),
    ("mono8", "jpeg", "mono8; jpeg compressed mono8"),
    ("bgr8", "jpeg", "bgr8; jpeg compressed bgr8"),
    ("rgb8", "jpeg", "rgb8; jpeg compressed bgr8"),
    ("mono8", "jpeg", "jpeg"),
]


def _within(a, b, tol=1.0):
    v = np.isfinite(a) & np.isfinite(b)
    return float((np.abs(a - b)[v] <= tol).mean()), v


def test_node_compressed_input_matches_raw(pair):
    """Every format through the node.  PNG: exactly the library's output on the raw arrays (what
    the raw-image node publishes, test_node.py).  JPEG (quality 95): the fraction of pixels within
    1 px of the synthetic GT at most 2 points below the raw output's, and >= 95 % of the pixels
    valid in both within 1 px of the raw output."""
    gray = (pair.left, pair.right)
    colour = colour_pair(pair.left, pair.right)  # RGB
    matcher = StereoMatcher.from_checkpoint(
        SHIPPED_S4, inference=InferenceConfig(use_compile=False)
    )
    readout = NodeParams().readout_for(matcher)
    raw = {}
    for kind, (lft, rgt) in (("gray", gray), ("colour", colour)):
        r = matcher.compute(lft, rgt, D, readout)
        raw[kind] = np.where(r.valid, r.disparity, np.nan).astype(np.float32)
    gt = pair.disparity
    drv = CompressedDriver(ns="/tc1")
    params = {
        "weights": SHIPPED_S4,
        "use_compile": False,
        "max_disparity": D,
        "input_transport": "compressed",
    }
    try:
        with NodeProcess(params, ns="/tc1") as node:
            drv.wait_for_compressed_node(node)
            for i, (enc, codec, fmt) in enumerate(FORMATS):
                imgs = gray if enc == "mono8" else colour
                if enc == "bgr8":
                    imgs = tuple(np.ascontiguousarray(im[..., ::-1]) for im in imgs)
                msgs = [encode_compressed(im, enc, codec, fmt, JPEG_QUALITY) for im in imgs]
                drv.publish_compressed(*msgs, stamp(10 + i))
                assert drv.wait_for(i + 1, 60), node.output
    finally:
        drv.close()
    assert [m.header.stamp.sec for m in drv.received] == list(range(10, 10 + len(FORMATS)))
    for (enc, codec, fmt), m in zip(FORMATS, drv.received):
        d = disparity_array(m)
        got = np.where(d >= m.min_disparity, d, np.nan)
        ref = raw["gray" if enc == "mono8" else "colour"]
        if codec == "png":
            assert np.array_equal(np.nan_to_num(got, nan=-1), np.nan_to_num(ref, nan=-1)), fmt
        else:
            agree, _ = _within(got, ref)
            assert agree >= 0.95, (fmt, agree)
            gt_jpeg, _ = _within(got, gt)
            gt_raw, _ = _within(ref, gt)
            assert gt_jpeg >= gt_raw - 0.02, (fmt, gt_jpeg, gt_raw)


def _value(st, key):
    return {kv.key: kv.value for kv in st.values}.get(key)


def test_node_rejects_bad_compressed_images_and_keeps_answering(weights, pair):
    drv = CompressedDriver(ns="/tc2")
    params = {
        "weights": weights,
        "use_compile": False,
        "max_disparity": 16,
        "input_transport": "compressed",
    }
    good = [encode_compressed(im, "mono8", "png") for im in (pair.left, pair.right)]
    jpeg = bytes(encode_compressed(pair.left, "mono8", "jpeg").data)
    corrupt = CompressedImage(format="mono8; jpeg compressed mono8")
    corrupt.data = jpeg[:200] + bytes(len(jpeg) - 202) + jpeg[-2:]
    truncated = CompressedImage(format="jpeg")
    truncated.data = jpeg[: len(jpeg) // 2]
    small = encode_compressed(cv2.resize(pair.right, (120, 90)), "mono8", "png")
    unknown = CompressedImage(format="16UC1; compressedDepth png")
    unknown.data = bytes(good[1].data)
    try:
        with NodeProcess(params, ns="/tc2") as node:
            drv.wait_for_compressed_node(node)
            for i, bad_right in enumerate((corrupt, truncated, small, unknown)):
                drv.publish_compressed(good[0], bad_right, stamp(20 + i))
                time.sleep(0.3)
            drv.publish_compressed(*good, stamp(30))
            assert drv.wait_for(1, 60), node.output

            def counted():
                st = drv.status("stereo matching")
                return (
                    st is not None
                    and _value(st, "rejected images") == "3"
                    and _value(st, "rejected: left/right mismatch") == "1"
                )

            assert drv.wait_until(counted, 15), [
                (kv.key, kv.value) for kv in drv.status("stereo matching").values
            ]
            assert node.alive()
            st = drv.status("stereo matching")
            assert _value(st, "rejected image: corrupt compressed image") == "2"
            assert _value(st, "rejected image: unknown compressed format") == "1"
            assert _value(st, "input transport") == "compressed"
        out = node.output
    finally:
        drv.close()
    assert [m.header.stamp.sec for m in drv.received] == [30]
    assert "right compressed image dropped" in out and "truncated JPEG payload" in out
    assert "unknown CompressedImage format '16UC1; compressedDepth png'" in out


# ------------------------------------------------------------------------------- bags
@pytest.mark.parametrize("codec", ["png", "jpeg"])
def test_bag_process_reads_compressed_topics(tmp_path, weights, codec):
    """The compressed bag's disparities: equal to the raw bag's (PNG), close (JPEG); the image
    topics are found as <topic>/compressed and recognised by their type."""
    kw = dict(height=64, width=96, max_disp=12, seed=4)
    raw = write_synthetic_bag(tmp_path / "raw", 2, **kw)
    comp = write_synthetic_bag(tmp_path / "comp", 2, compression=codec, **kw)
    args = ["--weights", weights, "--no-compile", "--max-disparity", "16", "--no-progress"]
    assert bag_main(["process", str(raw.path), str(tmp_path / "raw_out"), *args]) == 0
    assert bag_main(["process", str(comp.path), str(tmp_path / "comp_out"), *args]) == 0
    outs = [
        [
            decode_disparity(deserialize_message(m, DisparityImage))
            for _, m in iter_bag(tmp_path / name, "/stereo/disparity")
        ]
        for name in ("raw_out", "comp_out")
    ]
    assert len(outs[0]) == len(outs[1]) == 2
    for a, b in zip(*outs):
        if codec == "png":
            assert np.array_equal(np.nan_to_num(a, nan=-1), np.nan_to_num(b, nan=-1))
        else:
            assert _within(a, b)[0] >= 0.9


def test_bag_process_refuses_an_unknown_compressed_format(tmp_path, weights, capsys):
    """A bag whose image topics hold compressedDepth: one line, exit code 2."""
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import Writer

    from stereowide_ros.bag.io import BAG_VERSION, COMPRESSED_TYPE, typestore

    bag = tmp_path / "depthfmt"
    with Writer(bag, version=BAG_VERSION) as w:
        for side in ("left", "right"):
            conn = w.add_connection(
                f"/stereo/{side}/image_rect/compressed", COMPRESSED_TYPE, typestore=typestore()
            )
            m = encode_compressed(np.zeros((8, 8), np.uint8), "mono8", "png")
            m.format = "16UC1; compressedDepth png"
            w.write(conn, 1, serialize_message(m))
    code = bag_main(
        ["process", str(bag), str(tmp_path / "o"), "--weights", weights, "--no-progress"]
    )
    err = capsys.readouterr().err
    assert code == 2 and "compressedDepth" in err and err.count("\n") == 1

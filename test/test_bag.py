"""stereowide-bag: bag in -> DisparityImage bag out (equal to the node's computation), refusals,
and a bag replayed through the running node with use_sim_time."""

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.rosbag2 import Reader, Writer
from rosbags.typesys import Stores, get_typestore
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image
from stereo_msgs.msg import DisparityImage

from stereowide_ros import InferenceConfig, StereoMatcher
from stereowide_ros.cli.bag import main
from stereowide_ros.bag.io import (
    BAG_VERSION,
    IMAGE_TYPE,
    STORAGES,
    BagTopics,
    bag_storage,
)
from stereowide_ros.bag.synthetic import write_synthetic_bag
from stereowide_ros.camera.image_msgs import decode_disparity, numpy_to_image
from stereowide_ros.pipeline.pair import Calibration, NodeParams, compute_disparity_msg

from node_harness import NodeProcess

REPO = Path(__file__).resolve().parent.parent
D = 16
TS = get_typestore(Stores.ROS2_JAZZY)


@pytest.fixture
def ament_env(monkeypatch):
    """The installed node executable is found through AMENT_PREFIX_PATH (make test sets it; a bare
    pytest run from the venv gets the venv, where pip installed the package)."""
    paths = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    if sys.prefix not in paths:
        monkeypatch.setenv("AMENT_PREFIX_PATH", os.pathsep.join([sys.prefix] + paths))


def _process(inp, out, weights, *extra):
    return main(
        [
            "process",
            str(inp),
            str(out),
            "--weights",
            weights,
            "--no-compile",
            "--max-disparity",
            str(D),
            "--no-progress",
            *extra,
        ]
    )


def _messages(path, topic):
    with Reader(path) as r:
        conns = [c for c in r.connections if c.topic == topic]
        assert conns, f"{topic} not in {path}: {[c.topic for c in r.connections]}"
        return conns[0], [(ts, bytes(raw)) for _, ts, raw in r.messages(conns)]


def _stamp(h):
    return h.stamp.sec * 10**9 + h.stamp.nanosec


@pytest.mark.parametrize("storage,encoding", [("sqlite3", "mono8"), ("mcap", "rgb8")])
def test_process_writes_what_the_node_computes(tmp_path, weights, storage, encoding):
    bag = write_synthetic_bag(
        tmp_path / "in", 3, storage=storage, height=64, width=96, max_disp=12, encoding=encoding
    )
    out = tmp_path / "out"
    assert (
        _process(bag.path, out, weights, "--png-dir", str(tmp_path / "png"), "--confidence") == 0
    )
    assert bag_storage(out) == storage  # default: the input's storage
    assert len(list(out.glob("*.mcap" if storage == "mcap" else "*.db3"))) == 1

    conn, msgs = _messages(out, "/stereo/disparity")
    assert conn.msgtype == "stereo_msgs/msg/DisparityImage"
    assert (
        "float32 min_disparity" in conn.msgdef.data
    )  # type definition registered for ROS readers
    assert conn.digest == TS.hash_rihs01("stereo_msgs/msg/DisparityImage")
    assert [ts for ts, _ in msgs] == bag.bag_stamps_ns  # bag time = the left image's bag time
    _, conf = _messages(out, "/stereo/disparity/confidence")
    assert [ts for ts, _ in conf] == bag.bag_stamps_ns
    assert len(list((tmp_path / "png").glob("*.png"))) == 3

    _, left = _messages(bag.path, "/stereo/left/image_rect")
    _, right = _messages(bag.path, "/stereo/right/image_rect")
    _, linfo = _messages(bag.path, "/stereo/left/camera_info")
    _, rinfo = _messages(bag.path, "/stereo/right/camera_info")
    matcher = StereoMatcher.from_checkpoint(weights, inference=InferenceConfig(use_compile=False))
    params = NodeParams(max_disparity=D, weights=weights, use_compile=False)
    for i, (_, raw) in enumerate(msgs):
        ros = deserialize_message(raw, DisparityImage)  # rclpy reads it ...
        rb = TS.deserialize_cdr(raw, "stereo_msgs/msg/DisparityImage")  # ... and so does rosbags
        assert _stamp(ros.header) == _stamp(rb.header) == bag.stamps_ns[i]
        assert ros.header.frame_id == "stereo_left_optical"
        assert ros.f == pytest.approx(bag.fx) and ros.t == pytest.approx(bag.baseline_m)
        lm, rm = (deserialize_message(x[i][1], Image) for x in (left, right))
        calib = Calibration.from_infos(
            deserialize_message(linfo[i][1], CameraInfo),
            deserialize_message(rinfo[i][1], CameraInfo),
        )
        want, _ = compute_disparity_msg(matcher, lm, rm, calib, params)
        # field for field the node's message (through CDR both ways: float32 fields rounded alike;
        # bytes cannot be compared, CDR padding is not zeroed)
        assert deserialize_message(serialize_message(want), DisparityImage) == ros
        # and the library API's numbers (principal points equal: no cx shift)
        sample = bag.samples[i]
        lib = matcher.compute(
            sample.left, sample.right, D, params.readout_for(matcher)
        )  # the node's defaults
        got = decode_disparity(rb)
        assert np.array_equal(np.isnan(got), ~lib.valid)
        assert np.array_equal(
            np.nan_to_num(got, nan=-1.0), np.where(lib.valid, lib.disparity, -1.0)
        )


def test_storage_conversion_and_approximate_sync(tmp_path, weights):
    bag = write_synthetic_bag(
        tmp_path / "in", 2, storage="sqlite3", height=32, width=64, max_disp=8
    )
    out = tmp_path / "out"
    assert (
        _process(
            bag.path,
            out,
            weights,
            "--storage",
            "mcap",
            "--approximate-sync",
            "--tolerance",
            "0.01",
        )
        == 0
    )
    assert bag_storage(out) == "mcap"
    _, msgs = _messages(out, "/stereo/disparity")
    assert [
        _stamp(deserialize_message(raw, DisparityImage).header) for _, raw in msgs
    ] == bag.stamps_ns


def test_refuses_to_overwrite(tmp_path, weights, capsys):
    bag = write_synthetic_bag(tmp_path / "in", 1, height=32, width=48, max_disp=8)
    before = {p: p.read_bytes() for p in bag.path.iterdir()}
    assert _process(bag.path, bag.path, weights) == 2
    assert "input bag" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in bag.path.iterdir()} == before
    existing = tmp_path / "existing"
    existing.mkdir()
    (existing / "keep.txt").write_text("mine")
    assert _process(bag.path, existing, weights) == 2
    assert "refusing to overwrite existing" in capsys.readouterr().err
    assert (existing / "keep.txt").read_text() == "mine" and len(list(existing.iterdir())) == 1


def test_missing_topic_is_named(tmp_path, weights, capsys):
    bag = write_synthetic_bag(tmp_path / "in", 1, height=32, width=48, max_disp=8)
    assert _process(bag.path, tmp_path / "out", weights, "--right-topic", "/cam/right/image") == 2
    err = capsys.readouterr().err
    assert (
        "/cam/right/image" in err and "/stereo/right/image_rect" in err
    )  # the missing one, and those present
    assert not (tmp_path / "out").exists()


def _write_pairs(path, pairs, storage="sqlite3"):
    """A bag of hand-made image pairs (no camera_info) at 10 Hz."""
    t = BagTopics()
    with Writer(path, version=BAG_VERSION, storage_plugin=STORAGES[storage]) as w:
        conns = [
            w.add_connection(topic, IMAGE_TYPE, typestore=TS)
            for topic in (t.left_image, t.right_image)
        ]
        for i, pair in enumerate(pairs):
            for conn, msg in zip(conns, pair):
                msg.header.stamp.sec, msg.header.stamp.nanosec = 500, i * 100_000_000
                w.write(conn, 500 * 10**9 + i * 100_000_000, serialize_message(msg))


def test_unsupported_encoding_is_refused(tmp_path, weights, capsys):
    img = np.zeros((16, 32, 2), np.uint8)
    _write_pairs(tmp_path / "in", [(numpy_to_image(img, "yuv422"), numpy_to_image(img, "yuv422"))])
    assert _process(tmp_path / "in", tmp_path / "out", weights) == 2
    assert "unsupported encoding 'yuv422'" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_bad_pair_is_skipped_and_reported(tmp_path, weights, capsys):
    rng = np.random.default_rng(0)
    pairs = []
    for i in range(3):
        left, right = (
            numpy_to_image(rng.integers(0, 255, (24, 40), dtype=np.uint8), "mono8")
            for _ in range(2)
        )
        if i == 1:
            right.data = bytes(right.data)[:-7]  # truncated in transport
        pairs.append((left, right))
    _write_pairs(tmp_path / "in", pairs)
    # the other pairs are written; the refused one makes it exit 2, named in one error line
    assert _process(tmp_path / "in", tmp_path / "out", weights) == 2
    cap = capsys.readouterr()
    assert "skipped 1 pair(s): 1 x image: truncated data" in cap.out
    assert "error: pair 2 (stamp" in cap.err and "kept in" in cap.err
    assert "without camera_info" in cap.out and "camera_info" in cap.err
    _, msgs = _messages(tmp_path / "out", "/stereo/disparity")
    assert [_stamp(deserialize_message(raw, DisparityImage).header) for _, raw in msgs] == [
        500 * 10**9,
        500 * 10**9 + 200_000_000,
    ]


class _Listener:
    """DisparityImage and /clock as a consumer node sees them, spinning in a background thread."""

    def __init__(self) -> None:
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node("bag_test_listener", context=self.ctx)
        self.disparities: list[DisparityImage] = []
        self.clock: list[int] = []
        self.node.create_subscription(
            DisparityImage, "/stereo/disparity", self.disparities.append, QoSProfile(depth=50)
        )
        self.node.create_subscription(
            Clock,
            "/clock",
            lambda m: self.clock.append(m.clock.sec * 10**9 + m.clock.nanosec),
            QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT),
        )
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        threading.Thread(target=self.executor.spin, daemon=True).start()

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


def _wait(cond, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.05)
    return cond()


def test_replay_through_the_running_node_with_sim_time(tmp_path, weights, ament_env):
    bag = write_synthetic_bag(tmp_path / "in", 3, storage="mcap", height=48, width=64, max_disp=10)
    assert (
        abs(bag.stamps_ns[0] - time.time_ns()) > 10 * 365 * 86400 * 10**9
    )  # bag time is not "now"
    listener = _Listener()
    try:
        params = {
            "weights": weights,
            "use_compile": False,
            "max_disparity": D,
            "use_sim_time": True,
        }
        with NodeProcess(params) as node:
            assert _wait(lambda: listener.node.count_publishers("/stereo/disparity") > 0, 60), (
                node.output
            )
            # slow playback: the node keeps only the newest pair, and this must not depend on speed
            # --delay: /clock (at the start time) for 3 s before the first message, so this
            # listener's /clock subscription is matched even when discovery is slow under load
            play = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "stereowide_ros.bag",
                    "play",
                    str(bag.path),
                    "--clock",
                    "--rate",
                    "0.25",
                    "--delay",
                    "3",
                    "--wait-for-subscribers",
                    "1",
                    "--wait-timeout",
                    "60",
                ],
                cwd=REPO,
                capture_output=True,
                text=True,
                timeout=120,
            )
            assert play.returncode == 0, play.stdout + play.stderr
            assert "published 12 message(s)" in play.stdout
            if not _wait(lambda: len(listener.disparities) >= 3, 30):
                node.stop()  # its shutdown line counts what it published and dropped
                raise AssertionError(
                    f"{len(listener.disparities)} of 3 disparities received; node:\n"
                    f"{node.output}\nplayer:\n{play.stdout}{play.stderr}"
                )
        stamps = [_stamp(m.header) for m in listener.disparities]
        assert stamps == bag.stamps_ns
        assert listener.clock, "no /clock received"
        # /clock carried bag time, from the first message's bag time to the last one's
        start, end = min(bag.bag_stamps_ns), max(bag.bag_stamps_ns)
        assert all(start <= c <= end for c in listener.clock), (listener.clock, start, end)
        assert max(listener.clock) - min(listener.clock) > (end - start) // 2  # and it ran
        assert listener.clock == sorted(listener.clock)
    finally:
        listener.close()


def test_process_writes_depth_and_points(tmp_path, weights, capsys):
    """--depth / --points: the node's depth images and clouds (compute_3d_msgs on the bag's own
    disparities), registered types, one per disparity; without camera_info none, and said so."""
    from sensor_msgs.msg import PointCloud2

    from stereowide_ros.pipeline.pair import compute_3d_msgs
    from stereowide_ros.pipeline.pointcloud import cloud_arrays, unpack_rgb

    bag = write_synthetic_bag(tmp_path / "in", 2, height=48, width=64, max_disp=8, encoding="rgb8")
    out = tmp_path / "out"
    assert (
        _process(
            bag.path, out, weights, "--depth", "--points", "--max-range", "10", "--storage", "mcap"
        )
        == 0
    )
    assert "wrote 2 depth image(s) and 2 point cloud(s)" in capsys.readouterr().out
    _, disp = _messages(out, "/stereo/disparity")
    dconn, depth = _messages(out, "/stereo/depth")
    pconn, points = _messages(out, "/stereo/points2")
    assert pconn.msgtype == "sensor_msgs/msg/PointCloud2" and pconn.digest == TS.hash_rihs01(
        "sensor_msgs/msg/PointCloud2"
    )
    assert dconn.msgtype == IMAGE_TYPE
    assert [ts for ts, _ in depth] == [ts for ts, _ in points] == bag.bag_stamps_ns
    _, left = _messages(bag.path, "/stereo/left/image_rect")
    _, linfo = _messages(bag.path, "/stereo/left/camera_info")
    _, rinfo = _messages(bag.path, "/stereo/right/camera_info")
    params = NodeParams(max_disparity=D, weights=weights, use_compile=False, max_range=10.0)
    for i in range(2):
        dmsg = deserialize_message(disp[i][1], DisparityImage)
        lm = deserialize_message(left[i][1], Image)
        calib = Calibration.from_infos(
            deserialize_message(linfo[i][1], CameraInfo),
            deserialize_message(rinfo[i][1], CameraInfo),
        )
        want_d, want_p = compute_3d_msgs(dmsg, lm, calib.geometry, params, True, True)
        got_d = deserialize_message(depth[i][1], Image)
        got_p = deserialize_message(points[i][1], PointCloud2)
        assert got_d.header == dmsg.header and got_p.header == lm.header
        assert bytes(got_d.data) == bytes(want_d.data) and bytes(got_p.data) == bytes(want_p.data)
        a = cloud_arrays(got_p)
        assert np.array_equal(unpack_rgb(a["rgb"]), bag.samples[i].left)
        # the untrained weights' sub-pixel disparities (0.2-1.1 px here, f T = 6.1 m px) put
        # points on both sides of the range: some kept, the deeper ones NaN
        assert np.isfinite(a["z"]).any() and np.nanmax(a["z"]) <= 10.0
        dep = np.frombuffer(bytes(got_d.data), "<f4")  # depth is not range-limited: the cloud is
        assert (dep[np.isfinite(dep)] > 10.0).any()
        TS.deserialize_cdr(points[i][1], "sensor_msgs/msg/PointCloud2")  # rosbags reads it too
    # no camera_info (an info topic that is not in the bag): disparities only, the reason printed
    out2 = tmp_path / "out2"
    assert (
        _process(bag.path, out2, weights, "--depth", "--points", "--left-info-topic", "/none") == 0
    )
    text = capsys.readouterr().out
    assert "2 pair(s) without a usable camera_info pair" in text
    with Reader(out2) as r:
        assert {c.topic: r.topics[c.topic].msgcount for c in r.connections} == {
            "/stereo/disparity": 2,
            "/stereo/depth": 0,
            "/stereo/points2": 0,
        }
    assert (
        _process(bag.path, tmp_path / "out3", weights, "--max-range", "5") == 2
    )  # needs --points


def test_process_depth_16uc1(tmp_path, weights, capsys):
    """--depth --depth-encoding 16UC1: the node's millimetre depth (round(1000 x the 32FC1 depth),
    0 unknown or beyond 65.535 m) for every pair of the bag."""
    bag = write_synthetic_bag(tmp_path / "in", 2, height=48, width=64, max_disp=8)
    outs = {}
    for enc in ("32FC1", "16UC1"):
        out = tmp_path / enc
        assert _process(bag.path, out, weights, "--depth", "--depth-encoding", enc) == 0
        outs[enc] = [
            deserialize_message(raw, Image) for _, raw in _messages(out, "/stereo/depth")[1]
        ]
    assert "wrote 2 depth image(s)" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:  # argparse: one line and exit code 2
        _process(bag.path, tmp_path / "bad", weights, "--depth-encoding", "16UC2")
    assert exc.value.code == 2 and "16UC1" in capsys.readouterr().err
    for m32, m16 in zip(outs["32FC1"], outs["16UC1"]):
        assert m32.encoding == "32FC1" and m16.encoding == "16UC1" and m16.header == m32.header
        z = np.frombuffer(bytes(m32.data), "<f4").astype(np.float64)
        mm = np.frombuffer(bytes(m16.data), "<u2")
        both = np.isfinite(z) & (mm > 0)
        assert both.any() and np.array_equal(mm[both], np.rint(z[both] * 1000.0))
        assert np.all(np.isnan(z[mm == 0]) | (z[mm == 0] * 1000.0 > 65535.5))


def test_process_points_stride_and_every_n(tmp_path, weights):
    """--points --points-stride 3 --points-every-n 2 on 3 pairs of 64 x 48: clouds for pairs 0 and
    2 only, organised 22 x 16 (ceil), the full cloud's every third point; every disparity kept."""
    from sensor_msgs.msg import PointCloud2

    from stereowide_ros.pipeline.pointcloud import cloud_arrays

    bag = write_synthetic_bag(tmp_path / "in", 3, height=48, width=64, max_disp=8)
    full, thin = tmp_path / "full", tmp_path / "thin"
    assert _process(bag.path, full, weights, "--points") == 0
    assert (
        _process(
            bag.path, thin, weights, "--points", "--points-stride", "3", "--points-every-n", "2"
        )
        == 0
    )
    _, disp = _messages(thin, "/stereo/disparity")
    assert len(disp) == 3
    _, want = _messages(full, "/stereo/points2")
    _, got = _messages(thin, "/stereo/points2")
    assert [ts for ts, _ in got] == [bag.bag_stamps_ns[0], bag.bag_stamps_ns[2]]
    for (_, raw), i in zip(got, (0, 2)):
        c = deserialize_message(raw, PointCloud2)
        assert (c.height, c.width, c.row_step) == (16, 22, 22 * c.point_step)
        ref = cloud_arrays(deserialize_message(want[i][1], PointCloud2))
        for k, a in cloud_arrays(c).items():
            assert np.array_equal(a.view(np.uint32), ref[k][::3, ::3].view(np.uint32)), k
    assert (
        _process(bag.path, tmp_path / "x", weights, "--points-stride", "2") == 2
    )  # needs --points

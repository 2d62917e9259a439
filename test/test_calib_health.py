"""Calibration health (calib_health.py): the vertical misalignment of shifted synthetic pairs,
the levels, the node's calibration status on /diagnostics over real DDS, and the bag report."""

import numpy as np
import pytest

from stereowide_ros.camera import calib_health as ch
from stereowide_ros.cli.bag import main as bag_main
from stereowide_ros.data.synthetic import SyntheticConfig, make_pair
from stereowide_ros.bag.synthetic import shift_down, write_synthetic_bag

from node_harness import Driver, NodeProcess, stamp


@pytest.fixture(scope="module")
def scene():
    return make_pair(SyntheticConfig(height=240, width=320, max_disp=24, n_objects=3), seed=3)


@pytest.mark.parametrize("shift", [0.0, 0.5, 1.0, 2.0, -1.5])
def test_misalignment_of_a_shifted_right_image(scene, shift):
    m, n = ch.estimate(scene.left, shift_down(scene.right, shift), 32)
    assert m is not None and n >= 50
    assert abs(m.median_abs_dy - abs(shift)) < 0.3 and abs(m.median_dy - shift) < 0.3
    assert m.spread < 0.3  # a pure shift: the same dy everywhere


def test_rotation_shows_in_the_spread(scene):
    import cv2

    h, w = scene.right.shape
    rot = cv2.getRotationMatrix2D((w / 2, h / 2), 1.0, 1.0)  # 1 degree about the centre
    turned = cv2.warpAffine(scene.right, rot, (w, h), borderMode=cv2.BORDER_REFLECT)
    m, _ = ch.estimate(scene.left, turned, 32)
    # rows differ by up to (w / 2) sin(1 deg) = 2.8 px at the sides
    assert m.spread > 1.0 and m.median_abs_dy > 0.5


def test_levels_and_no_estimate():
    flat = np.full((120, 160), 128, np.uint8)
    m, n = ch.estimate(flat, flat, 16)
    assert m is None and n == 0
    assert ch.assess(None) == (ch.OK, "no estimate yet")
    assert ch.assess(None, 5)[1].startswith("no estimate yet: too few matches (5)")
    assert ch.summarise(np.zeros(ch.HealthConfig().min_matches - 1)) is None

    def at(dy):
        return ch.assess(ch.Misalignment(dy, dy, 0.1, 100))

    assert at(0.3)[0] == ch.OK and "0.30 px" in at(0.3)[1]
    assert at(0.8)[0] == ch.WARN and "recalibrate" in at(0.8)[1]
    level, text = at(1.6)
    assert level == ch.WARN and "recalibrate the stereo rig" in text and "1.60 px" in text


def _calibration(drv):
    st = drv.status("stereo calibration")
    return (st, {kv.key: kv.value for kv in st.values}) if st is not None else (None, {})


def test_node_reports_the_misalignment(weights, scene):
    """calibration_check_period 1: an unshifted pair gives OK, a right image 2 px lower WARN with
    the misalignment within 0.3 px of 2."""
    drv = Driver(ns="/th1")
    params = {
        "weights": weights,
        "use_compile": False,
        "max_disparity": 32,
        "calibration_check_period": 1,
    }
    seen = []
    try:
        with NodeProcess(params, ns="/th1") as node:
            drv.wait_for_node(node=node)
            for i, shift in enumerate((0.0, 2.0)):
                right = shift_down(scene.right, shift) if shift else scene.right
                drv.publish_pair(scene.left, right, stamp(40 + i))
                assert drv.wait_for(i + 1, 60), node.output
                assert drv.wait_until(lambda: _calibration(drv)[1].get("checks") == str(i + 1))
                seen.append(_calibration(drv))
    finally:
        drv.close()
    (ok_st, ok_kv), (warn_st, warn_kv) = seen
    assert ok_st.level == b"\x00" and float(ok_kv["vertical misalignment (px)"]) < 0.5
    assert warn_st.level == b"\x01" and "recalibrate" in warn_st.message
    assert abs(float(warn_kv["vertical misalignment (px)"]) - 2.0) <= 0.3
    assert abs(float(warn_kv["vertical offset median (px)"]) - 2.0) <= 0.3  # right is lower
    assert int(warn_kv["matches"]) >= ch.HealthConfig().min_matches
    assert float(warn_kv["check time (ms)"]) > 0 and warn_kv["frames between checks"] == "1"


@pytest.mark.parametrize("shift,verdict", [(0.0, "calibration OK"), (1.0, "calibration WARN")])
def test_bag_report_catches_a_1px_drift(tmp_path, weights, capsys, shift, verdict):
    bag = write_synthetic_bag(
        tmp_path / "in",
        3,
        height=120,
        width=160,
        max_disp=12,
        compression="jpeg",
        right_shift_px=shift,
    )
    code = bag_main(
        [
            "process", str(bag.path), str(tmp_path / "out"), "--weights", weights,
            "--no-compile", "--max-disparity", "16", "--no-progress", "--report",
            "--calibration-check-period", "1",
        ]
    )  # fmt: skip
    out = capsys.readouterr().out
    assert code == 0 and verdict in out and "over 3 checked pair(s)" in out, out


def test_bag_report_needs_a_period(tmp_path, weights, capsys):
    bag = write_synthetic_bag(tmp_path / "in", 1)
    args = ["process", str(bag.path), str(tmp_path / "o"), "--weights", weights, "--report"]
    assert bag_main([*args, "--calibration-check-period", "0"]) == 2
    assert "--report needs --calibration-check-period > 0" in capsys.readouterr().err

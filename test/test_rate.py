"""``target_rate_hz``: the governor's choices from frame times (pipeline/rate.py), and the node
as a real process over DDS picking a profile by the rate it measures, saying so in the log and on
/diagnostics, and keeping an explicitly given profile."""

from __future__ import annotations

import pytest

from stereowide_ros.data.synthetic import SyntheticConfig, make_pair
from stereowide_ros.model.checkpoint import load_checkpoint
from stereowide_ros.pipeline.params import PROFILE_NAMES, profile_defaults
from stereowide_ros.pipeline.rate import PROBE_FRAMES, WINDOW, RateGovernor

from node_harness import Driver, NodeProcess, stamp


def _feed(g: RateGovernor, times) -> list[str | None]:
    return [g.frame(t) for t in times]


def test_a_profile_that_holds_the_rate_is_kept_after_its_probe():
    g = RateGovernor(10.0, PROFILE_NAMES)
    # the warm-up frame is not timed however slow: first frames pay page faults and kernel builds
    assert _feed(g, [5.0] + [0.05] * PROBE_FRAMES) == [None] * (1 + PROBE_FRAMES)
    assert g.profile == "accurate" and g.chosen and g.holds()
    assert g.measured_hz == pytest.approx(20.0)
    assert g.describe() == "accurate holds target_rate_hz 10 at 20.0 Hz"
    assert RateGovernor(10.0, PROFILE_NAMES).describe() == (
        "measuring accurate against target_rate_hz 10"
    )


def test_a_slow_profile_is_left_at_once_and_the_next_one_probed():
    g = RateGovernor(10.0, PROFILE_NAMES)
    # accurate: one timed frame of 4 periods ends its probe; balanced: a median over the period
    got = _feed(g, [1.0, 0.4, 1.0, 0.12, 0.12, 0.12, 1.0, 0.05, 0.06, 0.07])
    assert got == [None, "balanced", None, None, None, "fast", None, None, None, None]
    assert g.profile == "fast" and g.chosen and g.holds()
    assert g.measured_hz == pytest.approx(1 / 0.06)


def test_when_even_the_fastest_does_not_hold_it_stays_and_says_so():
    g = RateGovernor(100.0, PROFILE_NAMES)
    got = _feed(g, [1, 1, 1, 1, 1, 1, 1, 1])
    assert got.count("balanced") == 1 and got.count("fast") == 1
    assert g.profile == "fast" and g.chosen and not g.holds()
    assert g.describe() == "fast does NOT hold target_rate_hz 100: 1.0 Hz"


def test_a_rate_lost_later_steps_down_on_the_window_median():
    g = RateGovernor(10.0, PROFILE_NAMES)
    _feed(g, [1.0] + [0.05] * PROBE_FRAMES)
    assert g.chosen and g.profile == "accurate"
    # a burst of slow frames (4 of the window) does not move it: the window's median does
    assert _feed(g, [0.05] * WINDOW + [0.5] * 4) == [None] * (WINDOW + 4)
    assert g.profile == "accurate"
    assert _feed(g, [0.5]) == ["balanced"]  # half the window slow: another process took the cores
    assert g.profile == "balanced" and g.chosen
    assert g.measured_hz == pytest.approx(1 / 0.275)


def test_a_target_that_is_not_positive_is_refused():
    with pytest.raises(ValueError, match="target_hz must be > 0"):
        RateGovernor(0.0, PROFILE_NAMES)


def _diag(drv: Driver) -> dict[str, str]:
    st = drv.status("stereo matching")
    return {} if st is None else {kv.key: kv.value for kv in st.values}


def _run(params: dict, frames: int, want) -> tuple[dict, str]:
    s = make_pair(SyntheticConfig(64, 96, max_disp=12, n_objects=3), seed=3)
    drv = Driver(ns="/rate")
    try:
        with NodeProcess(
            {"max_disparity": 16, "use_compile": False, **params}, ns="/rate"
        ) as node:
            drv.wait_for_node(node=node)
            for i in range(frames):
                drv.publish_pair(s.left, s.right, stamp(10 + i))
                assert drv.wait_for(i + 1, 60), node.output
            assert drv.wait_until(lambda: want(_diag(drv)), 20), (_diag(drv), node.output)
            out = node.output
        for m in drv.received:  # every profile's output is a full-size disparity image
            assert (m.image.width, m.image.height) == (96, 64)
        return _diag(drv), out
    finally:
        drv.close()


def test_the_node_steps_down_to_the_profile_that_holds_and_says_so():
    """1000 Hz is out of reach of every profile: the node leaves accurate and balanced after one
    timed frame each (over 3 periods), ends on fast, says it does not hold, in the log and on
    /diagnostics; the fast profile's network really computes the frames."""
    # waits for the verdict, not for the profile: a /diagnostics of the moment fast is switched
    # to says "measuring fast" (a race that failed 1 run in 2 here)
    diag, out = _run(
        {"target_rate_hz": 1000.0}, 8, lambda d: "does NOT hold" in d.get("target rate", "")
    )
    assert diag["profile"] == "fast", diag
    assert "fast does NOT hold target_rate_hz 1000" in diag["target rate"], diag
    fast_net = load_checkpoint(profile_defaults("fast").weights)[0].config.name
    assert diag["network"] == fast_net, diag
    # and /diagnostics says what its confidence now is: the slim network's own trust model
    assert diag["confidence"].startswith("calibrated"), diag
    assert "s7_c32t16_learned.pt" in diag["confidence"], diag
    assert "target_rate_hz 1000: accurate ran at" in out and "measuring balanced" in out, out
    assert "target_rate_hz 1000: balanced ran at" in out and "measuring fast" in out, out
    assert "target_rate_hz: fast does NOT hold" in out, out


def test_a_rate_the_accurate_profile_holds_keeps_it():
    diag, out = _run(
        {"target_rate_hz": 0.01}, PROBE_FRAMES + 1, lambda d: "holds" in d.get("target rate", "")
    )
    assert diag["profile"] == "accurate" and diag["target rate"].startswith("accurate holds")
    assert diag["confidence"].startswith("calibrated P(within 3 px)"), diag
    assert "target_rate_hz: accurate holds" in out, out


def test_an_explicit_profile_wins_over_the_target_rate():
    diag, out = _run(
        {"target_rate_hz": 1000.0, "profile": "balanced"}, 6, lambda d: "profile" in d
    )
    assert diag["profile"] == "balanced" and "target rate" not in diag, diag
    assert "target_rate_hz" not in out


def test_a_switch_keeps_the_parameters_given_explicitly():
    """In-process node: the governor's switch takes the new profile's weights and its other
    fields, but a parameter given with -p (here downscale) keeps its value."""
    import rclpy
    from rclpy.parameter import Parameter

    from stereowide_ros.pipeline.params import shipped_weights
    from stereowide_ros.ros.node import StereoWideNode

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    given = {"target_rate_hz": 1000.0, "downscale": 1, "use_compile": False}
    node = StereoWideNode(
        context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in given.items()]
    )
    try:
        assert node.params.profile == "accurate" and node.governor is not None
        node._govern(1.0)  # the warm-up frame: not timed
        node._govern(1.0)  # 1000 periods: too slow at once
        p = node.params
        assert (p.profile, p.weights, p.downscale) == (
            "balanced",
            shipped_weights("s4_c32t32_learned.pt"),
            1,
        )
        assert node.matcher.model.config.name == "S4-learned-c32t32"
        assert node._diag_info["profile"] == "balanced"
    finally:
        node.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def test_the_log_says_each_change_once_not_every_frame():
    """Once a profile holds, the watched median moves with every frame: the log must not repeat
    it at the frame rate (it did), only say a new state (a switch, losing the rate)."""
    import rclpy
    from rclpy.parameter import Parameter

    from stereowide_ros.ros.node import StereoWideNode

    class Log:
        def __init__(self):
            self.lines = []

        def info(self, text):
            self.lines.append(text)

        warning = info

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    given = {"target_rate_hz": 10.0, "use_compile": False}
    node = StereoWideNode(
        context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in given.items()]
    )
    log = Log()
    node.get_logger = lambda: log
    try:
        for t in [1.0] + [0.05] * PROBE_FRAMES:  # warm-up, then a probe that holds
            node._govern(t)
        assert log.lines == ["target_rate_hz: accurate holds target_rate_hz 10 at 20.0 Hz"]
        for i in range(3 * WINDOW):  # a watched median that moves but holds
            node._govern(0.04 + 0.001 * (i % 7))
        assert len(log.lines) == 1, log.lines
        assert node._diag_info["target rate"].startswith("accurate holds target_rate_hz 10 at")
    finally:
        node.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)

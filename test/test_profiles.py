"""The node's ``profile`` parameter: a documented set of parameters and weights, overridden by any
parameter given explicitly, named at start and on /diagnostics; and ``--profile`` of
stereowide-eval with the same rule."""

from __future__ import annotations

from pathlib import Path

import pytest
import rclpy
from rclpy.parameter import Parameter

from stereowide_ros.cli import eval as eval_cli
from stereowide_ros.pipeline.params import (
    PROFILE_NAMES,
    PROFILES,
    NodeParams,
    check_params,
    profile_defaults,
    shipped_weights,
)


def test_every_profile_is_a_valid_set_of_parameters_with_shipped_weights():
    assert PROFILE_NAMES == ("accurate", "balanced", "fast")
    assert profile_defaults("accurate") == NodeParams()
    for name in PROFILE_NAMES:
        p = profile_defaults(name)
        assert p.profile == name and check_params(p) is None
        assert not p.weights or Path(p.weights).is_file(), p.weights
        changed = {k for k in vars(NodeParams()) if getattr(p, k) != getattr(NodeParams(), k)}
        assert changed == set(PROFILES[name]) | ({"profile"} if name != "accurate" else set())
    assert profile_defaults("fast").weights == shipped_weights("s7_c32t16_learned.pt")
    assert profile_defaults("balanced").weights == shipped_weights("s4_c32t32_learned.pt")
    with pytest.raises(ValueError, match="'turbo' is not one of accurate, balanced, fast"):
        profile_defaults("turbo")


def test_every_profile_publishes_a_calibrated_confidence():
    """Each profile's weights have a trust model fitted for that profile (its resolution): the
    node's confidence_threshold is a probability in every profile, not a softmax value."""
    from stereowide_ros.model.checkpoint import default_weights_path
    from stereowide_ros.model.trust import calibrated, load_trust

    for name in PROFILE_NAMES:
        p = profile_defaults(name)
        weights = Path(p.weights) if p.weights else default_weights_path()
        model = load_trust(weights)
        assert model is not None, name
        assert model.meta["profile"] == name and model.meta["weights"] == weights.name
        assert calibrated(True, p.refine)
        assert p.readout_config(True).confidence_threshold == p.confidence_threshold


def _node(overrides):
    from stereowide_ros.ros.node import StereoWideNode

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        return ctx, StereoWideNode(
            context=ctx,
            parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()],
        )
    except BaseException:
        rclpy.try_shutdown(context=ctx)
        raise


def test_the_node_takes_the_profile_and_explicit_parameters_override_it():
    ctx, node = _node({"profile": "fast", "downscale": 2, "use_compile": False})
    try:
        got = {k: node.get_parameter(k).value for k in ("profile", "downscale", "subpixel")}
        # downscale given: it wins; subpixel the table's default; the profile's network loaded
        assert got == {"profile": "fast", "downscale": 2, "subpixel": True}
        assert node.get_parameter("weights").value == shipped_weights("s7_c32t16_learned.pt")
        assert node.matcher.model.config.name == "S7-learned-c32t16"
        assert node._diag_info["profile"] == "fast"
        assert node._ready_line().startswith("ready: profile fast, S7-learned-c32t16")
    finally:
        node.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def test_an_unknown_profile_stops_the_node_with_its_name():
    with pytest.raises(ValueError, match="profile 'turbo' is not one of"):
        _node({"profile": "turbo"})


def _eval_config(*flags):
    argv = ["--split", "s", *flags]
    parser = eval_cli.build_parser()
    return eval_cli.config_from_args(
        parser.parse_args(argv), frozenset(eval_cli.given_flags(parser, argv))
    )


def test_eval_profile_sets_the_network_and_its_readout_flags_override_it():
    base = _eval_config()
    assert base.checkpoints == () and base.downscale == 1 and base.subpixel
    fast = _eval_config("--profile", "fast")
    assert fast.checkpoints == (shipped_weights("s7_c32t16_learned.pt"),)
    assert (fast.downscale, fast.subpixel) == (3, True)
    mixed = _eval_config(
        "--profile", "fast", "--down", "2", "--no-subpixel", "--checkpoint", "x.pt"
    )
    assert (mixed.downscale, mixed.subpixel, mixed.checkpoints) == (2, False, ("x.pt",))


def test_bag_process_profile_with_the_same_rule():
    from stereowide_ros.cli import bag as bag_cli
    from stereowide_ros.cli.args import given_flags

    def params(*flags):
        argv = ["process", "in", "out", *flags]
        parser = bag_cli.build_parser()
        a = parser.parse_args(argv)
        a.given = given_flags(parser, argv) | {"profile"}
        return bag_cli.node_params(a)

    assert params() == NodeParams()
    p = params("--profile", "balanced", "--no-subpixel")
    assert (p.profile, p.downscale, p.subpixel) == ("balanced", 2, False)
    assert p.weights == shipped_weights("s4_c32t32_learned.pt")
    p = params("--profile", "fast", "--downscale", "1", "--weights", "w.pt")
    assert (p.downscale, p.weights, p.subpixel) == (1, "w.pt", True)

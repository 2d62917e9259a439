"""Every node parameter is declared once (params.py) and everything users read or type agrees
with that declaration: the running node's parameters and descriptors, the README table and
config/params.yaml (generated), and the stereowide-bag / stereowide-eval flags."""

import re
import subprocess
import sys
from pathlib import Path

import pytest
import rclpy

from stereowide_ros.cli.bag import TOOL_PARAMETERS, build_parser
from stereowide_ros.pipeline.params import BY_NAME, PARAMETERS, NodeParams, check_params

REPO = Path(__file__).resolve().parents[1]


def test_every_parameter_is_declared_with_a_description_of_its_type():
    assert len(PARAMETERS) == len(BY_NAME) >= 25
    for s in PARAMETERS:
        assert s.description.strip(), s.name
        assert type(s.default) is s.type, s.name
        assert getattr(NodeParams(), s.name) == s.default
        if s.range is not None:
            assert s.range[0] <= s.default <= s.range[1], s.name
        if s.choices is not None:
            assert s.default in s.choices, s.name


def test_readme_table_and_params_yaml_are_generated_from_the_declaration():
    r = subprocess.run(
        [sys.executable, "-m", "stereowide_ros.cli.param_docs", "--check", "--root", str(REPO)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr


def test_params_yaml_values_are_the_defaults():
    values = {}
    for line in (REPO / "config" / "params.yaml").read_text().splitlines():
        m = re.match(r"^\s{4}(\w+):\s*(.*?)\s*$", line)
        if m:
            values[m.group(1)] = m.group(2).strip('"')
    assert set(values) == set(BY_NAME)
    for s in PARAMETERS:
        v = values[s.name]
        want = str(s.default).lower() if s.type is bool else str(s.default)
        assert (float(v) == s.default) if s.type in (int, float) else v == want, s.name


def test_a_stale_readme_is_detected(tmp_path):
    (tmp_path / "config").mkdir()
    text = (REPO / "README.md").read_text().replace("| `max_disparity` | `128` |", "| `x` | `1` |")
    (tmp_path / "README.md").write_text(text)
    (tmp_path / "config" / "params.yaml").write_text((REPO / "config" / "params.yaml").read_text())
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "stereowide_ros.cli.param_docs",
            "--check",
            "--root",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 1 and "README.md is stale" in r.stderr


def test_the_running_node_declares_the_table(weights):
    from stereowide_ros.ros.node import StereoWideNode

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        node = StereoWideNode(
            context=ctx,
            parameter_overrides=[rclpy.parameter.Parameter("weights", value=weights)],
        )
        try:
            for s in PARAMETERS:
                if s.name != "weights":
                    assert node.get_parameter(s.name).value == s.default, s.name
                d = node.describe_parameter(s.name)
                assert d.read_only == (not s.runtime), s.name
                assert d.description.startswith(s.description), s.name
                if s.range is not None:
                    rng = d.integer_range if s.type is int else d.floating_point_range
                    assert (rng[0].from_value, rng[0].to_value) == s.range[:2], s.name
        finally:
            node.shutdown()
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def _process_args(*extra):
    return build_parser().parse_args(["process", "in", "out", *extra])


def test_bag_process_flags_come_from_the_table():
    a = _process_args()
    assert len(TOOL_PARAMETERS) >= 20
    for name in TOOL_PARAMETERS:
        assert getattr(a, name) == BY_NAME[name].default, name
    a = _process_args("--sgm-paths", "8", "--no-compile", "--tolerance", "0.01", "--depth")
    assert (a.sgm_paths, a.use_compile, a.approximate_sync_tolerance_seconds) == (8, False, 0.01)
    assert a.publish_depth is True


@pytest.mark.parametrize(
    "flag, value",
    [("--sgm-paths", "6"), ("--max-disparity", "0"), ("--refine", "sgbm"), ("--sgm-p1", "nan")],
)
def test_bag_process_refuses_what_the_node_refuses(flag, value, capsys):
    with pytest.raises(SystemExit) as e:
        _process_args(flag, value)
    assert e.value.code == 2
    assert flag in capsys.readouterr().err


def test_check_params_names_the_problem():
    assert check_params(NodeParams()) is None
    assert "max_disparity" in check_params(NodeParams(max_disparity=0))
    assert "sgm_paths" in check_params(NodeParams(sgm_paths=6))
    assert "refine" in check_params(NodeParams(refine="sgbm"))
    assert "p2" in check_params(NodeParams(sgm_p1=20.0, sgm_p2=10.0))
    assert "finite" in check_params(NodeParams(max_range=float("nan")))
    assert "float" in check_params(NodeParams(sgm_p1=1))  # with_values converts; raw ints do not

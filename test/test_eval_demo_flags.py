"""stereowide-eval's and the demo's flags are made from their typed configs (EvalConfig,
DemoConfig: one ``flag(...)`` field each, pipeline/flags.py) and the node's parameter table, as
stereowide-train's and stereowide-adapt's are; bad values are one line and exit code 2.  Parsing
only: no network runs and no node starts."""

from __future__ import annotations

import argparse
from dataclasses import fields
from pathlib import Path

import pytest

from stereowide_ros.cli import demo as demo_cli
from stereowide_ros.cli import eval as eval_cli
from stereowide_ros.cli.args import SGM_PARAMETERS, config_values
from stereowide_ros.evaluation.evaluate import PARAMETER_FIELDS, EvalConfig
from stereowide_ros.pipeline.flags import flag_name
from stereowide_ros.pipeline.params import BY_NAME

# the node parameters whose flags (the parameter table's) stereowide-eval has
EVAL_PARAMETERS = (*SGM_PARAMETERS, "precision", "border_context", "range_guard")


def _flags(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {a.dest: a for a in parser._actions if not isinstance(a, argparse._HelpAction)}


@pytest.mark.parametrize(
    "parser, config, skip, parameters",
    [
        (eval_cli.build_parser(), EvalConfig, PARAMETER_FIELDS, EVAL_PARAMETERS),
        (demo_cli.build_parser(), demo_cli.DemoConfig, (), ()),
    ],
    ids=["eval", "demo"],
)
def test_every_flag_is_a_config_field_or_a_node_parameter(parser, config, skip, parameters):
    flags = _flags(parser)
    own = [f for f in fields(config) if f.name not in skip]
    assert sorted(flags) == sorted([f.name for f in own] + list(parameters))
    for f in own:
        assert flags[f.name].option_strings[0] == flag_name(f), f.name
        assert flags[f.name].help == f.metadata["help"] and f.metadata["help"].strip(), f.name
    for name in parameters:  # the table's flag, its description as the help
        assert flags[name].option_strings[0] == f"--{BY_NAME[name].flag}", name
        assert flags[name].help.startswith(BY_NAME[name].description[:20]), name


def test_the_eval_node_parameter_fields_come_from_their_flags():
    argv = ["--split", "s", "--precision", "fp32", "--border-context", "0", "--sgm-p1", "3"]
    argv += ["--range-guard", "0.5"]
    parser = eval_cli.build_parser()
    cfg = eval_cli.config_from_args(
        parser.parse_args(argv), frozenset(eval_cli.given_flags(parser, argv))
    )
    assert (cfg.precision, cfg.border_context, cfg.sgm.p1) == ("fp32", 0, 3.0)
    assert cfg.range_guard == 0.5


def test_eval_flags_reach_their_fields():
    argv = "--split s --no-default --no-images --no-compile --checkpoint a.pt --checkpoint b.pt:L"
    argv += " --sgbm none --max-disparity 7 --device cuda:1 --out o --lr-check --refine sgm"
    cfg = eval_cli.config_from_args(eval_cli.build_parser().parse_args(argv.split()))
    assert cfg == EvalConfig(
        split="s",
        default_weights=False,
        images=False,
        use_compile=False,
        checkpoints=("a.pt", "b.pt:L"),
        sgbm="none",
        max_disparity=7,
        device="cuda:1",
        out="o",
        lr_check=True,
        refine="sgm",
    )


def test_the_demo_defaults_are_the_configs_and_its_flags_reach_their_fields():
    parser = demo_cli.build_parser()
    assert demo_cli.DemoConfig(**config_values(demo_cli.DemoConfig, parser.parse_args([]))) == (
        demo_cli.DemoConfig()
    )
    argv = "--frames 2 --height 16 --width 24 --max-disparity 8 --weights w.pt --out o"
    argv += " --timeout 5 --compile --seed 3 --refine none"
    got = demo_cli.DemoConfig(
        **config_values(demo_cli.DemoConfig, parser.parse_args(argv.split()))
    )
    assert got == demo_cli.DemoConfig(2, 16, 24, 8, Path("w.pt"), Path("o"), 5.0, True, 3, "none")
    helps = parser.format_help()
    for shown in ("(default 10)", "(default 240)", "(default out/demo)", "(default 180)"):
        assert shown in helps


def test_a_bad_demo_config_is_refused_by_the_config_itself():
    with pytest.raises(demo_cli.DemoError, match="--frames >= 1"):
        demo_cli.DemoConfig(frames=0)


def _refused(capsys, main, argv: list[str], prog: str) -> tuple[str, str]:
    """``main(argv)`` exits 2 (returned, or argparse's SystemExit) with one error line of
    ``prog``'s and no traceback or usage block: (that line, all of stderr)."""
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err
    errors = [ln for ln in err.splitlines() if ln.startswith(f"{prog}: error: ")]
    assert len(errors) == 1 and "Traceback" not in err and "usage:" not in err, err
    return errors[0], err


@pytest.mark.parametrize(
    "argv, says",
    [
        (["--frames", "0"], "need --frames >= 1, --height/--width >= 8"),
        (["--timeout", "-1"], "--timeout > 0"),
        (["--frames", "x"], "argument --frames: invalid int value: 'x'"),
        (["--refine", "q"], "argument --refine: invalid choice: 'q'"),
    ],
)
def test_a_bad_demo_value_is_one_line_and_exit_2(capsys, argv, says):
    """Refused before any node starts; nothing but the line on stderr."""
    prog = "python -m stereowide_ros.cli.demo" if "argument" in says else "stereowide demo"
    line, err = _refused(capsys, demo_cli.main, argv, prog)
    assert says in line and err.strip() == line


@pytest.mark.parametrize(
    "argv, says",
    [
        (["--split", "s", "--downscale", "9"], "argument --downscale: invalid choice: 9"),
        (["--split", "s", "--sgbm", "x"], "argument --sgbm: invalid choice: 'x'"),
        (["--split", "s", "--max-disparity", "x"], "--max-disparity: invalid int value: 'x'"),
        (["--split", "s", "--confidence-threshold", "2"], "must be in [0, 1], got 2"),
        (["--split", "s", "--profile", "turbo"], "argument --profile: invalid choice: 'turbo'"),
        ([], "the following arguments are required: --split"),
    ],
)
def test_a_bad_eval_value_is_one_line_and_exit_2(capsys, argv, says):
    """(the kernels' header line may come first: main prints it before building the config)"""
    assert says in _refused(capsys, eval_cli.main, argv, "stereowide-eval")[0]

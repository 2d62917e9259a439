"""stereowide-bag's flags are made from its typed configs (ProcessConfig, FleetConfig,
PlayConfig, BagTopics: one ``flag(...)`` field each, pipeline/flags.py) and the node's parameter
table, as the other tools' are; parsed flags give the configs' defaults, and a bad value is one
line and exit code 2.  Parsing only: no bag is read and no Ray starts."""

from __future__ import annotations

import argparse
from dataclasses import fields
from pathlib import Path

import pytest

from stereowide_ros.bag.fleet import FleetConfig
from stereowide_ros.bag.io import BagTopics
from stereowide_ros.bag.play import PlayConfig
from stereowide_ros.bag.process import ProcessConfig
from stereowide_ros.cli import bag as bag_cli
from stereowide_ros.cli.args import config_values
from stereowide_ros.pipeline.flags import flag_name
from stereowide_ros.pipeline.params import BY_NAME

# the flags that are none of the configs' fields: the run's report file
CLI_ONLY = {"process-many": {"report_json"}}


def _sub(name: str) -> argparse.ArgumentParser:
    parser = bag_cli.build_parser()
    [sub] = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return sub.choices[name]


def _optional(parser) -> dict[str, argparse.Action]:
    return {
        a.dest: a
        for a in parser._actions
        if a.option_strings and not isinstance(a, argparse._HelpAction)
    }


CASES = [
    ("process", (BagTopics, ProcessConfig), bag_cli.PROCESS_SET, bag_cli.TOOL_PARAMETERS),
    ("process-many", (BagTopics, FleetConfig), bag_cli.FLEET_SET, bag_cli.TOOL_PARAMETERS),
    ("play", (PlayConfig,), bag_cli.PLAY_SET, ()),
]


@pytest.mark.parametrize("command, configs, skip, parameters", CASES, ids=[c[0] for c in CASES])
def test_every_flag_is_a_config_field_or_a_node_parameter(command, configs, skip, parameters):
    flags = _optional(_sub(command))
    own = [f for c in configs for f in fields(c) if f.name not in skip]
    expected = [f.name for f in own] + list(parameters) + sorted(CLI_ONLY.get(command, ()))
    assert sorted(flags) == sorted(expected)
    for f in own:
        assert flags[f.name].option_strings[0] == flag_name(f), f.name
        assert flags[f.name].help == f.metadata["help"] and f.metadata["help"].strip(), f.name
    for name in parameters:
        assert flags[name].option_strings[0] == f"--{BY_NAME[name].flag}", name


def test_the_defaults_of_the_parsed_flags_are_the_configs():
    a = bag_cli.build_parser().parse_args(["process", "in", "out"])
    assert BagTopics(**config_values(BagTopics, a)) == BagTopics()
    values = config_values(ProcessConfig, a, bag_cli.PROCESS_SET)
    assert values == {
        f.name: f.default for f in fields(ProcessConfig) if f.name not in bag_cli.PROCESS_SET
    }
    a = bag_cli.build_parser().parse_args(["play", "b"])
    play = PlayConfig(Path("b"), **config_values(PlayConfig, a, bag_cli.PLAY_SET))
    assert play == PlayConfig(Path("b"))


def test_flags_reach_their_fields():
    argv = ["process-many", "x", "--out", "o", "--no-progress", "--report", "--workers", "3"]
    argv += ["--split-frames", "0", "--storage", "mcap", "--left-topic", "/l", "--png-dir", "p"]
    a = bag_cli.build_parser().parse_args(argv)
    values = config_values(FleetConfig, a, bag_cli.FLEET_SET)
    assert values["out_dir"] == Path("o") and values["progress"] is False
    assert values["calibration_report"] is True and values["workers"] == 3
    assert (values["split_frames"], values["storage"], values["png_dir"]) == (0, "mcap", Path("p"))
    assert config_values(BagTopics, a)["left_image"] == "/l"
    argv = ["play", "b", "--topics", "/a", "/b", "--delay", "1.5", "--wait-timeout", "2"]
    values = config_values(PlayConfig, bag_cli.build_parser().parse_args(argv), bag_cli.PLAY_SET)
    assert values["topics"] == ("/a", "/b") and values["delay_s"] == 1.5
    assert values["wait_timeout_s"] == 2.0


@pytest.mark.parametrize(
    "argv, says",
    [
        (["process-many", "x", "--out", "o", "--split-frames", "-1"], "must be >= 0, got -1"),
        (["process-many", "x", "--out", "o", "--workers", "0"], "must be >= 1, got 0"),
        (["process-many", "x"], "--out"),
        (["play", "b", "--delay", "-1"], "must be a finite number >= 0"),
        (["process", "i", "o", "--storage", "zip"], "invalid choice"),
    ],
)
def test_a_bad_value_is_one_line_and_exit_2(argv, says, capsys):
    with pytest.raises(SystemExit) as exc:
        bag_cli.main(argv)
    err = capsys.readouterr().err
    assert exc.value.code == 2 and err.count("\n") == 1 and says in err, err

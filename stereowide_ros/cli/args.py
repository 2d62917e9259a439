"""Command-line flags made from the node's parameter table (pipeline.PARAMETERS): the same names,
defaults, ranges, choices and descriptions in stereowide-bag and stereowide-eval as in the node.
No torch, no rclpy."""

from __future__ import annotations

import argparse
from dataclasses import MISSING, fields, replace
from typing import Any, Iterable

from ..model.sgm import SgmConfig
from ..pipeline.params import BY_NAME, NodeParams, ParamSpec, profile_defaults
from ..pipeline.flags import flag_name

SGM_PARAMETERS = ("sgm_p1", "sgm_p2", "sgm_paths", "sgm_p2_gradient", "fill_holes")


def _converter(spec: ParamSpec):
    """int / float parsing with the table's range, as argparse ``type``."""

    def convert(text: str):
        try:
            v = spec.type(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a{'n int' if spec.type is int else ' number'}")
        problem = spec.problem(v)
        if problem:
            raise argparse.ArgumentTypeError(problem)
        return v

    convert.__name__ = spec.type.__name__  # argparse names the type in its messages
    return convert


def add_param_arguments(p: argparse.ArgumentParser, names: Iterable[str]) -> None:
    """One flag per named node parameter: ``--<flag>`` (``--<flag>/--no-<flag>`` for booleans),
    stored under the parameter's name."""
    for name in names:
        spec = BY_NAME[name]
        if spec.flag is None:
            raise ValueError(f"{name} is a node-only parameter")
        default = spec.default
        shown = str(default).lower() if isinstance(default, bool) else repr(default)
        help_text = spec.description.replace("%", "%%") + f" (default {shown}, as the node)"
        kw: dict = {"dest": name, "default": default, "help": help_text}
        if spec.type is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif spec.choices:
            kw["choices"] = spec.choices
        elif spec.type in (int, float):
            kw["type"] = _converter(spec)
            if spec.range is not None:
                kw["metavar"] = "{" + spec.allowed().replace("`", "") + "}"
        p.add_argument(f"--{spec.flag}", **kw)


def add_precision_argument(p: argparse.ArgumentParser) -> None:
    add_param_arguments(p, ["precision"])


def add_sgm_arguments(p: argparse.ArgumentParser) -> None:
    """--sgm-p1 / --sgm-p2 / --sgm-paths / --sgm-p2-gradient / --[no-]fill-holes (see
    sgm_config)."""
    add_param_arguments(p, SGM_PARAMETERS)


def sgm_config(a: argparse.Namespace) -> SgmConfig:
    """The SgmConfig of add_sgm_arguments' flags, by the node's own rule (NodeParams.sgm_config;
    ValueError for inconsistent ones, e.g. P2 < P1)."""
    return replace(
        NodeParams(), **{name: getattr(a, name) for name in SGM_PARAMETERS}
    ).sgm_config()


def given_flags(parser: argparse.ArgumentParser, argv: Iterable[str]) -> set[str]:
    """The destinations of the optional flags that ``argv`` sets explicitly (abbreviations and
    ``--no-`` forms included, as argparse reads them)."""
    options: dict[str, str] = {}
    for action in _actions(parser):
        for opt in action.option_strings:
            options[opt] = action.dest
    given = set()
    for token in argv:
        if not token.startswith("--") or token == "--":
            continue
        name = token.split("=", 1)[0]
        if name in options:
            given.add(options[name])
            continue
        hits = {dest for opt, dest in options.items() if opt.startswith(name)}
        if len(hits) == 1:
            given |= hits
    return given


def _actions(parser: argparse.ArgumentParser):
    for action in parser._actions:  # noqa: SLF001 - argparse keeps no public list
        yield action
        if isinstance(action, argparse._SubParsersAction):  # noqa: SLF001
            for sub in action.choices.values():
                yield from _actions(sub)


def with_profile(values: dict, profile: str, given: set[str], names: Iterable[str]) -> dict:
    """``values`` (parameter name -> parsed flag value) with the profile's value for every named
    parameter whose flag was not given explicitly: a flag on the command line overrides the
    profile, as ``-p`` does on the node."""
    base = profile_defaults(profile)
    out = dict(values)
    for name in names:
        if name not in given:
            out[name] = getattr(base, name)
    return out


def add_config_flags(p: argparse.ArgumentParser, config_cls, skip: Iterable[str] = ()) -> None:
    """One flag per field of a dataclass declared with pipeline/flags.py's ``flag`` (its help,
    argparse keywords and flag name from the field's metadata), stored under the field's name;
    ``skip``: fields the tool sets otherwise (e.g. from node-parameter flags).  A field without a
    default is a flag without one (``required=True`` in its keywords)."""
    for f in fields(config_cls):
        if f.name in skip:
            continue
        meta = f.metadata
        kw = {} if f.default is MISSING else {"default": f.default}
        kw.update(meta["argparse"])
        p.add_argument(flag_name(f), dest=f.name, help=meta["help"], **kw)


def config_values(config_cls, a: argparse.Namespace, skip: Iterable[str] = ()) -> dict[str, Any]:
    """The field values of parsed ``add_config_flags`` flags (each through its ``parse``)."""
    values = {}
    for f in fields(config_cls):
        if f.name in skip:
            continue
        value, parse = getattr(a, f.name), f.metadata["parse"]
        values[f.name] = parse(value) if parse is not None else value
    return values

"""Typed configuration dataclasses whose fields carry their command-line flag: the help text,
the ``add_argument`` keywords and the value check live in each field's metadata, so a tool's
parser (cli/args.py: ``add_config_flags``, ``config_values``) and the config's own validation are
made from the one declaration.  TrainConfig (``stereowide-train``), AdaptConfig
(``stereowide-adapt``), EvalConfig (``stereowide-eval``) and DemoConfig (the demo) are declared
this way.  Here, beside the parameter table, so that every layer from ``pipeline`` up declares
its configs with it; no torch, no ROS."""

from __future__ import annotations

import argparse
import math
from dataclasses import field


def flag(
    default,
    help: str,
    flag: str | None = None,
    parse=None,
    cli_default=None,
    check=None,
    **argparse_kw,
):
    """A config field together with its tool flag and its value check.

    The help text and the ``add_argument`` keywords live in the field's metadata, so that the
    parser and the config of parsed flags (cli/args.py) are made from the one declaration. ``flag``
    names a flag other than ``--field-name`` (e.g. ``--no-augment`` for ``augment``); ``parse``
    maps the parsed value back to the field's (e.g. a list to a tuple, "on" to True), and
    ``cli_default`` is then the flag's default when it differs from the field's.  ``check(value)``
    says what is wrong with a value ("must be >= 1") or returns None; the config runs it for
    library callers and the command line alike (``choices`` are checked without one).
    """
    if cli_default is not None:
        argparse_kw["default"] = cli_default
    choices = argparse_kw.get("choices")
    if check is None and choices is not None and parse is None:
        check = one_of(choices)
    meta = {"help": help, "flag": flag, "parse": parse, "argparse": argparse_kw, "check": check}
    return field(default=default, metadata=meta)


def one_of(choices):
    return lambda v: None if v in choices else "must be one of " + ", ".join(map(str, choices))


def int_min(lo: int):
    return lambda v: None if v >= lo else f"must be >= {lo}"


def float_min(lo: float, strict: bool = False):
    def check(v: float) -> str | None:
        ok = math.isfinite(v) and (v > lo if strict else v >= lo)
        return None if ok else f"must be a finite number {'>' if strict else '>='} {lo:g}"

    return check


def fraction(v: float) -> str | None:
    return None if 0.0 <= v <= 1.0 else "must be in 0..1"


def optional(check):
    """None passes (the field's "not given": a default chosen elsewhere)."""
    return lambda v: None if v is None else check(v)


def each_value(check):
    def each(vs) -> str | None:
        return next((f"{p} (each value)" for p in map(check, vs) if p), None)

    return each


def flag_name(f) -> str:
    """The flag of a config field (``--field-name`` unless the field names another)."""
    return f.metadata["flag"] or "--" + f.name.replace("_", "-")


def shown(v) -> str:
    if isinstance(v, (tuple, list)):
        return " ".join(map(str, v)) or "nothing"
    return repr(v) if isinstance(v, str) else str(v)


# ``type=`` of flags: argparse's one-line message for a bad value
def nonneg_float(text: str) -> float:
    v = float(text)
    if not math.isfinite(v) or v < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return v


def _int_at_least(low: int):
    def convert(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an int: {text}")
        if v < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {text}")
        return v

    convert.__name__ = "int"  # argparse names the type in its messages
    return convert


positive_int = _int_at_least(1)
nonneg_int = _int_at_least(0)

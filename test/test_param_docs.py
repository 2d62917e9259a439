"""Every node parameter is described once in node.py (NodeParams + its descriptor) and the
user-facing copies agree with it: config/params.yaml and the README's parameter table list every
parameter with the node's default, and the bag tool's flags default to the node's values."""

import re
from pathlib import Path

import pytest

from stereowide_ros.bag import build_parser
from stereowide_ros.node import _PARAM_DOCS, NodeParams

REPO = Path(__file__).resolve().parents[1]
FIELDS = NodeParams().__dict__


def _yaml_values() -> dict[str, str]:
    out = {}
    for line in (REPO / "config" / "params.yaml").read_text().splitlines():
        m = re.match(r"^\s{4}(\w+):\s*([^#]*?)\s*(#.*)?$", line)
        if m:
            out[m.group(1)] = m.group(2)
    return out


def _readme_defaults() -> dict[str, str]:
    text = (REPO / "README.md").read_text()
    section = text[text.index("### Parameters") :]
    out = {}
    for line in section.splitlines():
        m = re.match(r"^\| `(\w+)` \| ([^|]*) \|", line)
        if m:
            out[m.group(1)] = m.group(2).strip()
    return out


def _same(text: str, value) -> bool:
    text = text.strip().strip("`").strip('"')
    if isinstance(value, bool):
        return text == str(value).lower()
    if isinstance(value, (int, float)):
        try:
            return float(text) == float(value)
        except ValueError:
            return False
    return text == value


def test_every_parameter_has_a_description():
    assert set(_PARAM_DOCS) == set(FIELDS)
    assert all(desc.strip() for desc, _, _ in _PARAM_DOCS.values())


@pytest.mark.parametrize("name", sorted(FIELDS))
def test_params_yaml_lists_the_node_default(name):
    values = _yaml_values()
    assert name in values, f"config/params.yaml does not list {name}"
    assert _same(values[name], FIELDS[name]), (name, values[name], FIELDS[name])


@pytest.mark.parametrize("name", sorted(FIELDS))
def test_readme_table_lists_the_node_default(name):
    rows = _readme_defaults()
    assert name in rows, f"the README's parameter table has no row for {name}"
    assert _same(rows[name], FIELDS[name]), (name, rows[name], FIELDS[name])


def test_bag_process_flags_default_to_the_node():
    ap = build_parser()
    sub = next(a for a in ap._subparsers._group_actions if a.dest == "command").choices["process"]
    defaults = {a.dest: a.default for a in sub._actions}
    checked = 0
    for name, value in FIELDS.items():
        if name in defaults and name not in ("weights",):
            assert defaults[name] == value, (name, defaults[name], value)
            checked += 1
    assert checked >= 10

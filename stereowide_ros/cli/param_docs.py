"""The README's parameter table and config/params.yaml, generated from the parameter table
(params.py) so that every parameter is described once.

    python -m stereowide_ros.cli.param_docs --write    # after changing a parameter
    python -m stereowide_ros.cli.param_docs --check    # exit 1 when stale (a test runs it)
"""

from __future__ import annotations

import sys
import textwrap
from pathlib import Path

from ..pipeline.params import PARAMETERS, ParamSpec
from .errors import OneLineParser

BEGIN = "<!-- parameters: generated from params.py by python -m stereowide_ros.cli.param_docs -->"
END = "<!-- end of parameters -->"
ROOT = Path(__file__).resolve().parents[2]


def _value(spec: ParamSpec) -> str:
    v = spec.default
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, str):
        return f'"{v}"'
    return repr(v)


def markdown_table() -> str:
    rows = [
        "| name | default | runtime | meaning |",
        "|---|---|---|---|",
    ]
    for s in PARAMETERS:
        text = s.description + (f". Allowed: {s.allowed()}" if s.allowed() else "")
        text = text.replace("|", "\\|")
        rows.append(f"| `{s.name}` | `{_value(s)}` | {'yes' if s.runtime else 'no'} | {text} |")
    rows.append("| `use_sim_time` | `false` | (rclpy) | follow `/clock`, for bag replay |")
    return "\n".join(rows)


def params_yaml() -> str:
    out = [
        "# stereowide_ros node parameters, generated from params.py by",
        "# `python -m stereowide_ros.cli.param_docs --write` (README: Parameters).",
        "#   ros2 run stereowide_ros node --ros-args --params-file config/params.yaml",
        "/**:",
        "  ros__parameters:",
    ]
    for s in PARAMETERS:
        text = s.description.replace("`", "")
        text += f" [{s.allowed().replace('`', '')}]" if s.allowed() else ""
        text += "" if s.runtime else " (read-only: set at start)"
        out += textwrap.wrap(text, 95, initial_indent="    # ", subsequent_indent="    # ")
        out.append(f"    {s.name}: {_value(s)}")
    return "\n".join(out) + "\n"


def readme_with_table(readme: str) -> str:
    """``readme`` with the text between the markers replaced by the generated table."""
    if BEGIN not in readme or END not in readme:
        raise ValueError("README.md lacks the parameter table markers")
    head, rest = readme.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{BEGIN}\n{markdown_table()}\n{END}{tail}"


def main(argv: list[str] | None = None) -> int:
    ap = OneLineParser(description=__doc__.splitlines()[0])
    mode = ap.add_mutually_exclusive_group(required=True)
    mode.add_argument("--write", action="store_true", help="rewrite README.md and params.yaml")
    mode.add_argument("--check", action="store_true", help="exit 1 if either file is stale")
    ap.add_argument("--root", type=Path, default=ROOT, help="source tree (default: this one)")
    a = ap.parse_args(argv)
    targets = {
        a.root / "README.md": readme_with_table((a.root / "README.md").read_text()),
        a.root / "config" / "params.yaml": params_yaml(),
    }
    stale = [p for p, text in targets.items() if p.read_text() != text]
    if a.write:
        for p in stale:
            p.write_text(targets[p])
            print(f"wrote {p}")
        return 0
    for p in stale:
        print(
            f"{p} is stale: run python -m stereowide_ros.cli.param_docs --write", file=sys.stderr
        )
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())

"""The code style gate: ruff with ament_flake8's 99-column limit and pycodestyle / pyflakes checks
(ruff.toml), and ruff's formatter, over the package, its tests, benchmarks and experiments."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TARGETS = ["stereowide_ros", "test", "benchmarks", "experiments", "setup.py"]


def _ruff() -> list[str]:
    exe = shutil.which("ruff") or str(Path(sys.executable).with_name("ruff"))
    if not Path(exe).exists():
        pytest.fail("ruff is not installed: `pip install '.[test]'` installs it")
    return [exe]


def test_ruff_check_passes():
    r = subprocess.run(
        [*_ruff(), "check", "--no-cache", *TARGETS], cwd=ROOT, capture_output=True, text=True
    )
    assert r.returncode == 0, r.stdout + r.stderr


def test_ruff_format_is_applied():
    r = subprocess.run(
        [*_ruff(), "format", "--check", "--no-cache", *TARGETS],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, "run `ruff format .`:\n" + r.stdout + r.stderr


def _calls(attr: str):
    """(file, line, call) of every call of ``<something>.attr(...)`` in the Python targets."""
    import ast

    for target in TARGETS:
        path = ROOT / target
        for f in [path] if path.is_file() else sorted(path.rglob("*.py")):
            for node in ast.walk(ast.parse(f.read_text(), str(f))):
                if (
                    isinstance(node, ast.Call)
                    and isinstance(node.func, ast.Attribute)
                    and node.func.attr == attr
                ):
                    yield f.relative_to(ROOT), node.lineno, node


def test_every_command_line_flag_has_a_help_string():
    # a **mapping (cli/args.py builds the node's parameter flags so) is trusted to carry it
    bare = [
        f"{f}:{line}"
        for f, line, call in _calls("add_argument")
        if not any(k.arg in ("help", None) for k in call.keywords)
    ]
    assert not bare, "add_argument without help=: " + ", ".join(bare)


def test_no_sys_path_edits():
    """The package is installed (make install); a script that edits sys.path runs another copy."""
    import ast

    edits = [
        f"{f}:{line}"
        for attr in ("insert", "append", "extend")
        for f, line, call in _calls(attr)
        if ast.unparse(call.func.value) == "sys.path"
    ]
    assert not edits, "sys.path edited at " + ", ".join(edits)

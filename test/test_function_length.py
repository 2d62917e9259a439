"""No function in the package is longer than 120 lines (issue #37): past that a function does
several things that want names of their own.  An ``ast`` walk over every module, from a def's
first line to its last, nested functions counted in their parent; tables such as the parameter
table (pipeline/params.py) are module-level data, not functions, and are not measured."""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parent.parent / "stereowide_ros"
LIMIT = 120


def long_functions(root: Path, limit: int = LIMIT) -> list[str]:
    """``path:line name (N lines)`` of every function under ``root`` longer than ``limit``."""
    found = []
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > limit:
                    found.append(f"{path.relative_to(root)}:{node.lineno} {node.name} ({n} lines)")
    return found


def test_no_function_in_the_package_is_over_120_lines():
    too_long = long_functions(PKG)
    assert not too_long, f"functions over {LIMIT} lines (split them): " + ", ".join(too_long)


def _function(name: str, lines: int, indent: str = "") -> str:
    """A function of exactly ``lines`` lines."""
    body = "".join(f"{indent}    x{i} = {i}\n" for i in range(lines - 1))
    return f"{indent}def {name}():\n{body}"


def test_a_planted_long_function_is_found(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "ok.py").write_text(_function("fits", LIMIT))
    (tmp_path / "sub" / "long.py").write_text(
        "class C:\n" + _function("method", LIMIT + 1, "    ") + "\n\n" + _function("fine", 3)
    )
    assert long_functions(tmp_path) == ["sub/long.py:2 method (121 lines)"]

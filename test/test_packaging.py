"""What `pip install '.[ros]'` brings is enough for every module of the package: each third-party
module it imports comes from a distribution its requirements (without the test extra) pull in."""

from __future__ import annotations

import ast
import importlib.metadata as md
import re
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "stereowide_ros"


def _taken(node: ast.AST) -> list[ast.AST]:
    """The children this Python version runs: of ``if sys.version_info ...`` only the branch
    taken (``from compression import zstd`` is the standard library from 3.14 on)."""
    if isinstance(node, ast.If) and "sys.version_info" in ast.unparse(node.test):
        return node.body if eval(ast.unparse(node.test), {"sys": sys}) else node.orelse
    return list(ast.iter_child_nodes(node))


def _imported_top_levels() -> dict[str, str]:
    """Top-level module -> one file of the package that imports it (absolute imports only)."""
    found: dict[str, str] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        todo: list[ast.AST] = [ast.parse(path.read_text(), str(path))]
        while todo:
            node = todo.pop()
            todo += _taken(node)
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                found.setdefault(name.split(".")[0], str(path.relative_to(PACKAGE.parent)))
    return found


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _closure(extras: set[str]) -> set[str]:
    """The installed distributions stereowide_ros's requirements pull in, transitively; at the
    top only the given extras, further down none."""
    todo, seen = [("stereowide_ros", extras)], set()
    while todo:
        name, want = todo.pop()
        try:
            dist = md.distribution(name)
        except md.PackageNotFoundError:
            continue
        key = _norm(dist.metadata["Name"])
        if key in seen:
            continue
        seen.add(key)
        for req in dist.requires or []:
            spec, _, marker = req.partition(";")
            extra = re.search(r"""extra\s*==\s*["']([^"']+)["']""", marker)
            if extra and extra[1] not in want:
                continue
            todo.append((re.split(r"[\s<>=!~\[(]", spec.strip(), maxsplit=1)[0], set()))
    return seen


@pytest.fixture(autouse=True)
def _pip_install():
    """The check reads pip's metadata: of the package (make install) and of the ROS wheels (a
    colcon workspace on apt's ROS has neither in this form)."""
    for dist in ("stereowide_ros", "ros-jazzy-rclpy"):
        try:
            md.distribution(dist)
        except md.PackageNotFoundError:
            pytest.skip(f"{dist} is not pip-installed here (make install)")


# modules whose third-party imports an optional extra brings instead (each says which extra to
# install when it is missing: test_fleet.py checks that message)
OPTIONAL = {"stereowide_ros/bag/fleet.py": "fleet"}


def test_every_import_of_the_package_is_a_requirement():
    provided = _closure({"ros"})
    by_module = md.packages_distributions()
    ours = {"stereowide_ros"}
    missing = []
    for module, where in sorted(_imported_top_levels().items()):
        if module in ours or module in sys.stdlib_module_names or module == "__future__":
            continue
        dists = {_norm(d) for d in by_module.get(module, [])}
        extra = OPTIONAL.get(where)
        if not dists & (_closure({"ros", extra}) if extra else provided):
            missing.append(f"{module} (imported by {where}; from {sorted(dists) or '?'})")
    assert not missing, "not brought by pip install '.[ros]': " + ", ".join(missing)


def test_the_closure_follows_extras_only_where_asked():
    """The check above would pass vacuously if the test extra leaked in: pytest is only there."""
    assert "pytest" not in _closure({"ros"}) and "pytest" in _closure({"ros", "test"})

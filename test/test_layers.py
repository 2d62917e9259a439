"""The package's layering (docs/design.md, "Layers"): each subpackage imports only from the
layers below it, ``bag`` and ``ros`` not from each other, no two modules import each other (not
even inside a function), and no module imports another module's private (underscore) name.
An ``ast`` walk over every module, so a violation fails here before a reviewer has to find it."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parent.parent / "stereowide_ros"

# the layer of each subpackage, bottom first; a module may import its own layer and those below
LAYERS = {
    "model": 0,
    "camera": 1,
    "data": 2,
    "pipeline": 3,
    "evaluation": 4,
    "bag": 5,
    "ros": 5,
    "training": 6,
    "cli": 7,
}
# peers on one layer that must not import each other
APART = {frozenset({"bag", "ros"})}


def _module_name(path: Path, root: Path = PKG) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports(path: Path, root: Path = PKG) -> list[tuple[int, str, list[str]]]:
    """(line, absolute module, imported names) of every package-internal import in ``path``."""
    name = _module_name(path, root)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            if module.split(".")[0] == "stereowide_ros":
                names = [a.name for a in node.names]
                out.append((node.lineno, module, names))
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "stereowide_ros":
                    out.append((node.lineno, a.name, []))
    return out


def _subpackage(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def violations(root: Path = PKG) -> list[str]:
    """Every import in the package under ``root`` that breaks the layering, one line each."""
    found = []
    for path in sorted(root.rglob("*.py")):
        name = _module_name(path, root)
        here = _subpackage(name)
        rel = path.relative_to(root.parent)
        if here is None:
            # the package's own __init__: the public facade, over the bottom layer only
            for line, module, _ in imports(path, root):
                there = _subpackage(module)
                if there is not None and LAYERS.get(there, 99) > 0:
                    found.append(f"{rel}:{line}: the facade imports {module} (not model)")
            continue
        if here not in LAYERS:
            found.append(f"{rel}: module outside every layer ({here}); add it to a subpackage")
            continue
        for line, module, names in imports(path, root):
            targets = [module]
            if module == "stereowide_ros" or _subpackage(module) is None:
                targets = [f"stereowide_ros.{n}" for n in names]
            for target in targets:
                there = _subpackage(target)
                if there is None:
                    found.append(f"{rel}:{line}: imports the package facade; import the module")
                    continue
                if there not in LAYERS:
                    found.append(f"{rel}:{line}: imports {target}, outside every layer")
                elif path.name == "__main__.py" and there == "cli":
                    pass  # `python -m stereowide_ros.bag` hands over to its command line
                elif LAYERS[there] > LAYERS[here]:
                    found.append(
                        f"{rel}:{line}: {here} (layer {LAYERS[here]}) imports {target} "
                        f"(layer {LAYERS[there]})"
                    )
                elif frozenset({here, there}) in APART:
                    found.append(
                        f"{rel}:{line}: {here} imports {target}; {here} and {there} stay apart"
                    )
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            if private and module != name:
                found.append(f"{rel}:{line}: imports private {', '.join(private)} from {module}")
    return found


def mutual_imports(root: Path = PKG) -> list[str]:
    """Every pair of modules that import each other, at module level or inside a function (a
    cycle that only works because one side imports late is still a cycle)."""
    mods = {_module_name(p, root): p for p in root.rglob("*.py")}
    deps: dict[str, set[str]] = {}
    for name, path in mods.items():
        out = set()
        for _, module, names in imports(path, root):
            submodules = {f"{module}.{n}" for n in names} & mods.keys()
            out |= submodules or ({module} & mods.keys())
        deps[name] = out - {name}
    pairs = {tuple(sorted((a, b))) for a in deps for b in deps[a] if a in deps.get(b, ())}
    return [f"{a} and {b} import each other" for a, b in sorted(pairs)]


def test_no_two_modules_import_each_other():
    found = mutual_imports()
    assert not found, "\n".join(found)


def test_a_planted_cycle_is_found(tmp_path):
    root = tmp_path / "stereowide_ros"
    (root / "model").mkdir(parents=True)
    (root / "__init__.py").write_text("")
    (root / "model" / "__init__.py").write_text("")
    (root / "model" / "a.py").write_text("from .b import f\n")
    (root / "model" / "b.py").write_text("def f():\n    from . import a\n")
    assert mutual_imports(root) == [
        "stereowide_ros.model.a and stereowide_ros.model.b import each other"
    ]
    (root / "model" / "b.py").write_text("def f():\n    pass\n")
    assert mutual_imports(root) == []


def test_the_package_keeps_its_layers():
    found = violations()
    assert not found, "layering broken:\n" + "\n".join(found)


def test_every_subpackage_says_what_it_holds_and_may_import():
    for init in sorted(PKG.glob("*/__init__.py")):
        doc = ast.get_docstring(ast.parse(init.read_text())) or ""
        assert doc, f"{init} has no docstring"
        assert "import" in doc.lower(), f"{init}'s docstring does not say what it may import"


def test_no_loose_modules_beside_the_subpackages():
    loose = sorted(p.name for p in PKG.glob("*.py") if p.name != "__init__.py")
    assert not loose, f"modules outside every subpackage: {loose}"


@pytest.mark.parametrize(
    "where, source, expect",
    [
        ("model/bad.py", "from ..ros.node import StereoWideNode\n", "model (layer 0) imports"),
        ("bag/bad.py", "from ..ros import diagnostics\n", "stay apart"),
        ("camera/bad.py", "from ..model.sgm import _private\n", "imports private _private"),
        ("data/bad.py", "import stereowide_ros.training.train\n", "data (layer 2) imports"),
        ("pipeline/bad.py", "from .. import cli\n", "pipeline (layer 3) imports"),
        ("model/fine.py", "from .sgm import SgmConfig\nfrom . import native\n", None),
    ],
)
def test_a_planted_violation_is_found(tmp_path, where, source, expect):
    """The checker itself: a copy of the package's layout with one planted import."""
    root = tmp_path / "stereowide_ros"
    for sub in LAYERS:
        (root / sub).mkdir(parents=True)
        (root / sub / "__init__.py").write_text('"""May import: below."""\n')
    (root / "__init__.py").write_text("")
    (root / where).write_text(source)
    found = violations(root)
    if expect is None:
        assert found == []
    else:
        assert len(found) == 1 and expect in found[0], found

"""The code style gate: ruff with ament_flake8's 99-column limit and pycodestyle / pyflakes checks
(ruff.toml), and ruff's formatter, over the package, its tests and benchmarks."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TARGETS = ["stereowide_ros", "test", "benchmarks", "setup.py"]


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

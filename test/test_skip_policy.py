"""The skip summary and CI's allowed list (skip_policy.py), on a tiny test file of their own run
by a pytest child: an allowed skip passes in strict mode, any other skip fails it, and outside
strict mode both only appear in the summary."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent

TESTS = """
import pytest

def test_runs():
    assert True

def test_cpu():
    pytest.skip("the avx512 kernels cannot run here: this CPU lacks avx512f")

{extra}
"""


def _run(tmp_path: Path, extra: str, strict: bool) -> subprocess.CompletedProcess:
    (tmp_path / "test_tiny.py").write_text(TESTS.format(extra=extra))
    env = {**os.environ, "PYTHONPATH": str(HERE)}
    env.pop("STEREOWIDE_STRICT_SKIPS", None)
    if strict:
        env["STEREOWIDE_STRICT_SKIPS"] = "1"
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-q",
            "-p",
            "skip_policy",
            "-p",
            "no:cacheprovider",
            str(tmp_path / "test_tiny.py"),
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_allowed_skips_pass_in_strict_mode_and_are_listed(tmp_path):
    r = _run(tmp_path, "", strict=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "skipped: 1, by reason" in r.stdout
    assert "this CPU lacks avx512f  [allowed (this CPU lacks the instruction set)]" in r.stdout


@pytest.mark.parametrize(
    "extra",
    [
        'def test_pkg():\n    pytest.importorskip("no_such_module_here")\n',
        'def test_build():\n    pytest.skip("the native kernel did not build")\n',
        '@pytest.mark.skipif(True, reason="not installed")\ndef test_inst():\n    pass\n',
    ],
)
def test_any_other_skip_fails_the_strict_run(tmp_path, extra):
    r = _run(tmp_path, extra, strict=True)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "NOT ALLOWED" in r.stdout and "fail the run" in r.stdout
    # outside CI the same run passes and says what CI would do
    r = _run(tmp_path, extra, strict=False)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "would fail it in CI" in r.stdout


def test_a_failing_test_still_fails_in_strict_mode(tmp_path):
    r = _run(tmp_path, "def test_bad():\n    assert False\n", strict=True)
    assert r.returncode == 1
    assert "1 failed" in r.stdout


def test_an_xfail_is_not_a_skip(tmp_path):
    extra = '@pytest.mark.xfail(reason="known", strict=True)\ndef test_x():\n    assert False\n'
    r = _run(tmp_path, extra, strict=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "skipped: 1, by reason" in r.stdout

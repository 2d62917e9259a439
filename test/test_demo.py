"""``make demo`` as a user runs it: a subprocess starting the installed node over real DDS."""

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from stereowide_ros.pipeline.params import NodeParams

from stereowide_ros import InferenceConfig, StereoMatcher
from stereowide_ros.cli.demo import DemoConfig, make_frames
from stereowide_ros.evaluation.metrics import bad_pixel_rate, epe

REPO = Path(__file__).resolve().parent.parent
FRAMES, H, W, D = 3, 64, 96, 16


def _env():
    """The test's ROS variables (conftest) plus the venv as ament prefix, as `make demo` sets
    it."""
    paths = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    return {
        **os.environ,
        "AMENT_PREFIX_PATH": os.pathsep.join(dict.fromkeys([sys.prefix] + paths)),
    }


def _run(*args, timeout=150):
    return subprocess.run(
        [sys.executable, "-m", "stereowide_ros.cli.demo", *map(str, args)],
        cwd=REPO,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _number(pattern, text):
    m = re.search(pattern, text, re.M)
    assert m, f"no line matching {pattern!r} in:\n{text}"
    return float(m.group(1))


def test_demo_runs_the_node_and_reports_measured_figures(tmp_path, weights):
    out = tmp_path / "demo"
    r = _run(
        "--weights",
        weights,
        "--frames",
        FRAMES,
        "--height",
        H,
        "--width",
        W,
        "--max-disparity",
        D,
        "--out",
        out,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert re.search(rf"^frames: {FRAMES}/{FRAMES} received$", r.stdout, re.M), r.stdout
    assert "S4-learned" in r.stdout  # the node's own report of what it loaded
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == sorted(
        [f"frame_{i:03d}_{k}.png" for i in range(FRAMES) for k in ("disparity", "panel")]
    )
    assert (
        "shutting down: 3 disparity images published" in (out / "node.log").read_text()
    )  # SIGINT, clean exit

    bad1 = _number(r"^>1px noc: ([\d.]+) %$", r.stdout)
    bad3 = _number(r"^>3px noc: ([\d.]+) %$", r.stdout)
    epe_noc = _number(r"^EPE noc: ([\d.]+) px$", r.stdout)
    fps = _number(r"^end-to-end: ([\d.]+) frames/s", r.stdout)
    assert 0.0 < fps < 1000.0
    assert 0.0 <= bad3 <= bad1 <= 100.0
    # the figures are this run's: the same weights on the same frames give the same numbers
    matcher = StereoMatcher.from_checkpoint(weights, inference=InferenceConfig(use_compile=False))
    want = {"b1": [], "b3": [], "epe": []}
    for s in make_frames(DemoConfig(frames=FRAMES, height=H, width=W, max_disparity=D)):
        res = matcher.compute(
            s.left, s.right, D, NodeParams().readout_for(matcher)
        )  # the node's default
        pred = np.where(res.valid, res.disparity, np.nan)
        want["b1"].append(bad_pixel_rate(pred, s.disparity, 1.0, s.nonocc))
        want["b3"].append(bad_pixel_rate(pred, s.disparity, 3.0, s.nonocc))
        want["epe"].append(epe(pred, s.disparity, s.nonocc))
    assert bad1 == pytest.approx(np.mean(want["b1"]), abs=0.006)
    assert bad3 == pytest.approx(np.mean(want["b3"]), abs=0.006)
    assert epe_noc == pytest.approx(np.mean(want["epe"]), abs=0.0006)


def test_demo_without_weights_says_so(tmp_path):
    r = _run(
        "--weights", tmp_path / "missing.pt", "--frames", 1, "--out", tmp_path / "demo", timeout=60
    )
    assert r.returncode == 2
    assert "weights file not found" in r.stderr and "missing.pt" in r.stderr


def test_demo_with_the_shipped_weights(tmp_path):
    """`make demo` as shipped: default weights, real node, figures from the run; the shipped S7 +
    learned weights must actually match the synthetic scene (measured: 12.3 % > 3 px noc on these
    2 frames; untrained weights: 86 % > 3 px on test_node's synthetic pair)."""
    from stereowide_ros.model.checkpoint import default_weights_path

    assert default_weights_path().is_file(), "the shipped weights are package data"
    r = _run(
        "--frames",
        2,
        "--height",
        120,
        "--width",
        160,
        "--max-disparity",
        48,
        "--out",
        tmp_path / "d",
        timeout=400,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "S7-learned" in r.stdout
    # holes count as errors in > 3 px noc; the default's confidence threshold opens some, so
    # what it publishes is judged on its own too (untrained weights: 86 % > 3 px)
    assert _number(r"^>3px noc: ([\d.]+) %$", r.stdout) < 30.0, r.stdout
    published = re.search(
        r"^published: ([\d.]+) % of the noc GT pixels, ([\d.]+) %", r.stdout, re.M
    )
    assert published and float(published[1]) > 50.0 and float(published[2]) < 10.0, r.stdout

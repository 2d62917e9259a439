"""The short soak CI runs (benchmarks/soak.py, 60 s): pairs at twice the node's sustainable rate
while a second client changes a parameter every 2 s and camera_info changes f and baseline; the
books balance exactly (node /diagnostics and the camera), every message matches the parameters and
camera_info its pair was sent under, no exception in the log, bounded latency and memory."""

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def test_soak_with_churn_60s(tmp_path, weights):
    out = tmp_path / "soak.json"
    env = dict(os.environ)
    paths = [p for p in env.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    env["AMENT_PREFIX_PATH"] = os.pathsep.join([sys.prefix] + paths)
    env.pop("ROS_DOMAIN_ID", None)  # the soak takes a domain of its own
    cmd = [
        sys.executable,
        str(REPO / "benchmarks" / "soak.py"),
        "--seconds", "60",
        "--width", "320",
        "--height", "240",
        "--weights", weights,
        "--no-compile",
        "--churn-period", "2",
        "--info-period", "12",
        "--domain", str(20 + (os.getpid() + 7) % 80),
        "--json", str(out),
    ]  # fmt: skip
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=400, env=env)
    assert out.exists(), r.stdout[-3000:] + r.stderr[-3000:]
    res = json.loads(out.read_text())
    b = res["books"]
    assert res["books_ok"], b
    assert b["pairs matched"] == (
        b["disparity published"] + b["dropped stale pairs"] + b["rejected pairs"]
    )
    assert b["camera: disparity received"] == b["disparity published"] > 10
    assert b["dropped stale pairs"] > 0  # it really was overloaded
    assert res["changes"] >= 20 and res["changes_refused"] == 0
    assert res["info_changes"] >= 3
    assert res["consistency_checked"] >= 10
    assert res["inconsistent"] == [] and res["outputs_3d_missing"] == []
    assert res["log_problems"] == [] and res["exit_code"] == 0
    assert res["rss_growth_mb"] <= 50
    assert res["latency_p99_s"] <= res["latency_bound_s"]
    assert res["goal_met"] and r.returncode == 0, r.stdout[-3000:]

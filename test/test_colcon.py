"""`colcon build` of the repository in a fresh workspace, then the node run as `ros2 run` would."""

import os
import shutil
import subprocess
import sys
from pathlib import Path


from stereowide_ros.data.synthetic import SyntheticConfig, make_pair
from stereowide_ros.model.checkpoint import save_checkpoint
from stereowide_ros.model.network import NetworkConfig, StereoNetwork
from stereowide_ros.model.siamese import SiameseConfig

from node_harness import Driver, NodeProcess, stamp

REPO = Path(__file__).resolve().parent.parent
IGNORE = shutil.ignore_patterns(
    ".git",
    ".venv",
    "runs",
    "out",
    "build",
    "install",
    "log",
    "__pycache__",
    "*.egg-info",
    ".pytest_cache",
    ".hypothesis",
)


def test_colcon_build_and_run(tmp_path):
    colcon = Path(sys.executable).parent / "colcon"
    assert colcon.is_file(), "colcon-common-extensions is a test dependency"
    ws = tmp_path / "ws"
    shutil.copytree(REPO, ws / "src" / "stereowide_ros", ignore=IGNORE)
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}
    r = subprocess.run(
        [str(colcon), "build"], cwd=ws, env=env, capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stdout + r.stderr
    exe = ws / "install" / "stereowide_ros" / "lib" / "stereowide_ros" / "node"
    assert exe.is_file() and os.access(exe, os.X_OK)
    assert (
        ws / "install" / "stereowide_ros" / "share" / "stereowide_ros" / "config" / "params.yaml"
    ).is_file()
    assert (
        ws
        / "install"
        / "stereowide_ros"
        / "share"
        / "ament_index"
        / "resource_index"
        / "packages"
        / "stereowide_ros"
    ).is_file()
    # colcon's install ran setup.py's build_py: every kernel variant of this machine is prebuilt
    from stereowide_ros.model.native import isa

    built = {p.name.split("-")[1] for p in (ws / "install").rglob("model/native/lib/*.so")}
    assert {v.name for v in isa.buildable("corr_kernel.c")} <= built, r.stdout

    # what `source install/setup.bash && ros2 run stereowide_ros node` does, minus the ros2 CLI
    weights = tmp_path / "s4.pt"
    save_checkpoint(StereoNetwork(NetworkConfig(siamese=SiameseConfig(variant="S4"))), weights, 16)
    env.pop("AMENT_PREFIX_PATH", None)
    env.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)
    script = f'source {ws}/install/setup.bash && exec {exe} "$@"'
    node = NodeProcess(
        {"weights": weights, "use_compile": False, "max_disparity": 16}, ns="/colcon", env=env
    )
    node.cmd = ["bash", "-c", script, "node"] + node.cmd[1:]
    pair = make_pair(SyntheticConfig(height=48, width=64, max_disp=12, n_objects=1), seed=1)
    drv = Driver(ns="/colcon")
    try:
        with node:
            drv.wait_for_node()
            drv.publish_pair(pair.left, pair.right, stamp(5))
            assert drv.wait_for(1, 30), node.output
            # it runs the colcon-installed code and config, not the venv's copy
            assert str(ws / "install") in node.output, node.output
    finally:
        drv.close()
    assert drv.received[0].image.width == 64

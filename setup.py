import importlib.util
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from glob import glob
from pathlib import Path

from setuptools import find_packages, setup
from setuptools.command.build_py import build_py

PACKAGE = "stereowide_ros"
NATIVE = Path(PACKAGE, "model", "native")


def _isa():
    """model/native/isa.py, loaded by path: importing the package would import torch."""
    spec = importlib.util.spec_from_file_location("_stereowide_isa", NATIVE / "isa.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


class BuildWithKernels(build_py):
    """build_py, then every kernel variant of this architecture compiled into
    model/native/lib/ (docs/design.md, "Where the kernels are built").  A missing or failing
    compiler does not fail the install: the node then builds on first use or runs the torch path,
    and says so in its log."""

    def run(self):
        super().run()
        isa = _isa()
        out = Path(self.build_lib, NATIVE, "lib")
        out.mkdir(parents=True, exist_ok=True)
        cc = shutil.which(os.environ.get("CC") or "gcc") or shutil.which("cc")
        if os.environ.get("STEREOWIDE_NATIVE", "1") == "0" or cc is None:
            print("stereowide_ros: no C compiler (or STEREOWIDE_NATIVE=0): kernels not prebuilt")
            return
        jobs = [(NATIVE / source, v) for source in isa.SOURCES for v in isa.buildable(source)]

        def compile_one(job):
            src, variant = job
            so = out / isa.library_name(src, variant, src.read_bytes())
            t0 = time.perf_counter()
            res = subprocess.run(
                isa.compile_command(cc, src, variant, so),
                capture_output=True,
                text=True,
                check=False,
            )
            took = time.perf_counter() - t0
            if res.returncode != 0:
                so.unlink(missing_ok=True)
                last = res.stderr.strip().splitlines()[-1:] or [str(res.returncode)]
                return f"{so.name} not built ({last[0]}); built on first use instead"
            os.chmod(so, 0o755)
            return f"built {so.name} in {took:.1f} s"

        # one compiler per core: eight builds of 2-5 s each on x86
        with ThreadPoolExecutor(os.cpu_count() or 1) as pool:
            for line in pool.map(compile_one, jobs):
                print(f"stereowide_ros: {line}")


# stereowide-bag process-many (bag/fleet.py); [client] for a cluster's ray:// address
FLEET = ["ray[client]==2.61.0"]

setup(
    name=PACKAGE,
    version="0.1.0",
    description="Widened siamese stereo matching (Brandao et al.) as a ROS 2 node",
    license="Apache-2.0",
    python_requires=">=3.10",
    packages=find_packages(exclude=["test", "test.*", "benchmarks", "benchmarks.*"]),
    package_data={
        PACKAGE: ["weights/*.pt", "weights/*.trust.json", "config/*", "model/native/*.c"]
    },
    cmdclass={"build_py": BuildWithKernels},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*")),
        (f"lib/{PACKAGE}", ["scripts/node"]),
    ],
    install_requires=[
        "numpy",
        # 2.13 is the tested line; an unpinned torch would pull a multi-GB CUDA build
        "torch>=2.13,<2.15",
        "opencv-python-headless",
        "tqdm",
        "matplotlib",
        # stereowide-bag and the bag sources of stereowide-adapt (pure Python, no ROS needed)
        "rosbags",
        # the salvage reader's chunk decompression, as rosbags' own
        "lz4",
        "backports.zstd; python_version < '3.14'",
    ],
    extras_require={
        "ros": [
            "ros-jazzy-rclpy",
            # sensor_msgs, stereo_msgs and diagnostic_msgs (and the rest of common_interfaces)
            "ros-jazzy-common-interfaces",
            "ros-jazzy-rmw-fastrtps-cpp",
            # the managed node's ChangeState / GetState (`--lifecycle`)
            "ros-jazzy-lifecycle-msgs",
        ],
        "test": [
            "pytest",
            "hypothesis",
            "psutil",
            "colcon-common-extensions",
            # the lint gate (test/test_lint.py, ruff.toml)
            "ruff==0.17.7",  # pinned: the formatter's output changes between releases
            *FLEET,  # test/test_fleet.py runs a real local Ray
        ],
        "fleet": FLEET,
    },
    entry_points={
        "console_scripts": [
            "stereowide-node = stereowide_ros.ros.node:main",
            "stereowide-train = stereowide_ros.cli.train:main",
            "stereowide-eval = stereowide_ros.cli.eval:main",
            "stereowide-bag = stereowide_ros.cli.bag:main",
            "stereowide-adapt = stereowide_ros.cli.adapt:main",
        ],
    },
)

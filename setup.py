from glob import glob

from setuptools import find_packages, setup

PACKAGE = "stereowide_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    description="Widened siamese stereo matching (Brandao et al.) as a ROS 2 node",
    license="Apache-2.0",
    python_requires=">=3.10",
    packages=find_packages(exclude=["test", "test.*", "benchmarks"]),
    package_data={PACKAGE: ["weights/*.pt", "config/*", "model/native/*.c"]},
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
    ],
    extras_require={
        "ros": [
            "ros-jazzy-rclpy",
            # sensor_msgs, stereo_msgs and diagnostic_msgs (and the rest of common_interfaces)
            "ros-jazzy-common-interfaces",
            "ros-jazzy-rmw-fastrtps-cpp",
        ],
        "test": [
            "pytest",
            "hypothesis",
            "psutil",
            "rosbags",
            "colcon-common-extensions",
            # the lint gate (test/test_lint.py, ruff.toml)
            "ruff==0.17.7",  # pinned: the formatter's output changes between releases
        ],
    },
    entry_points={
        "console_scripts": [
            "stereowide-node = stereowide_ros.ros.node:main",
            "stereowide-train = stereowide_ros.train:main",
            "stereowide-eval = stereowide_ros.evaluate:main",
            "stereowide-bag = stereowide_ros.bag.cli:main",
        ],
    },
)

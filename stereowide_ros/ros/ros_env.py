"""The ROS environment of our processes, set in one place: DDS discovery on loopback for the
processes this repository starts itself (tests, demo, benchmarks), the shipped large-image Fast DDS
profile for the node and players, and where ``ros2 run stereowide_ros node`` finds the executable.

Importing this module changes nothing; call the functions before ``rclpy.init`` (child processes
inherit ``os.environ``)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

PACKAGE = "stereowide_ros"
PROFILE_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"
PROFILE_NAME = "fastdds_large_images.xml"


class RosEnvError(RuntimeError):
    """The package is not installed where ROS tools look for it."""


def use_local_discovery(domain_id: int | None = None) -> None:
    """DDS discovery stays on this machine (by default it multicasts out of the network
    interface), and the process gets a domain of its own unless ``ROS_DOMAIN_ID`` is set: 20..99,
    inside the range Fast DDS maps to ports below Linux's ephemeral range, so parallel runs never
    see each other's traffic."""
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    default = domain_id if domain_id is not None else 20 + os.getpid() % 80
    os.environ.setdefault("ROS_DOMAIN_ID", str(default))
    os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")


def shipped_profile() -> Path | None:
    """The profile installed under share/stereowide_ros/config (ament index, else this
    interpreter's prefix), or the source tree's config/ when running from a checkout."""
    candidates = []
    try:
        from ament_index_python.packages import get_package_share_directory

        candidates.append(Path(get_package_share_directory(PACKAGE)) / "config" / PROFILE_NAME)
    except (ImportError, LookupError, OSError):  # no index (AMENT_PREFIX_PATH unset)
        pass
    candidates.append(Path(sys.prefix) / "share" / PACKAGE / "config" / PROFILE_NAME)
    candidates.append(Path(__file__).resolve().parent.parent / "config" / PROFILE_NAME)
    return next((p for p in candidates if p.is_file()), None)


def apply_dds_profile() -> str:
    """Use the shipped large-image Fast DDS profile for this process unless the user chose one (or
    another rmw).  Must run before rclpy.init().  Returns what was done, for the log."""
    if os.environ.get(PROFILE_ENV):
        return f"using the user's {PROFILE_ENV}={os.environ[PROFILE_ENV]}"
    rmw = os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    if rmw != "rmw_fastrtps_cpp":
        return f"RMW_IMPLEMENTATION={rmw}: shipped Fast DDS profile not applied"
    p = shipped_profile()
    if p is None:
        return "shipped Fast DDS profile not found; large images may be dropped"
    os.environ[PROFILE_ENV] = str(p)
    return f"Fast DDS profile {p}"


def node_executable() -> Path:
    """Where ``ros2 run stereowide_ros node`` looks (<prefix>/lib/stereowide_ros/node).  Run from a
    venv without AMENT_PREFIX_PATH, the venv pip installed into is the prefix: it is added to
    AMENT_PREFIX_PATH, as sourcing its setup.bash would, rather than failing."""
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix

    try:
        prefix = Path(get_package_prefix(PACKAGE))
    except PackageNotFoundError:
        marker = (
            Path(sys.prefix) / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE
        )
        if not marker.is_file():
            raise RosEnvError(
                f"{PACKAGE} is not installed in an ament prefix (AMENT_PREFIX_PATH="
                f"{os.environ.get('AMENT_PREFIX_PATH', '')!r}); run `make install`"
            ) from None
        os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join(
            p for p in (sys.prefix, os.environ.get("AMENT_PREFIX_PATH", "")) if p
        )
        prefix = Path(sys.prefix)
    exe = prefix / "lib" / PACKAGE / "node"
    if not (exe.is_file() and os.access(exe, os.X_OK)):
        raise RosEnvError(f"node executable missing or not executable: {exe}; run `make install`")
    return exe

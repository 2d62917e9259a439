import os

# Every rclpy process the tests start (in-process or children) keeps DDS discovery on loopback and
# uses a domain of its own, so parallel runs and other machines' traffic never mix with ours.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
# 20..99: inside the range Fast DDS maps to ports below Linux's ephemeral range
os.environ.setdefault("ROS_DOMAIN_ID", str(20 + os.getpid() % 80))
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")

# The tests' own publishers play camera driver and bag player: like the README tells driver users,
# they use the shipped large-image Fast DDS profile (benchmarks/bench_dds.py measures the defaults)
_profile = os.path.join(
    os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
    "config",
    "fastdds_large_images.xml",
)
os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", _profile)


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def weights(tmp_path_factory) -> str:
    """A small untrained S4 + learned checkpoint: fast, deterministic, enough to compare the node,
    the bag tool and the demo with the library on the same weights."""
    import torch

    from stereowide_ros.model.checkpoint import save_checkpoint
    from stereowide_ros.model.network import NetworkConfig, StereoNetwork
    from stereowide_ros.model.siamese import SiameseConfig

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("w") / "s4.pt"
    save_checkpoint(
        StereoNetwork(NetworkConfig(siamese=SiameseConfig(variant="S4"))), path, train_max_disp=16
    )
    return str(path)

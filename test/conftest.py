import os

import pytest

from stereowide_ros.bag.fleet import LOCAL_RAY_ENV
from stereowide_ros.ros.ros_env import PROFILE_ENV, shipped_profile, use_local_discovery

# the skips grouped by reason at the end of the run; in CI a skip for a reason outside the allowed
# list (a missing package, a failed build) fails the run
pytest_plugins = ["skip_policy"]

# Every rclpy process the tests start (in-process or children) keeps DDS discovery on loopback and
# uses a domain of its own, so parallel runs and other machines' traffic never mix with ours.
use_local_discovery()
# and every local Ray they start listens on loopback only: set before any test module imports ray
for _key, _value in LOCAL_RAY_ENV.items():
    os.environ.setdefault(_key, _value)

# The tests' own publishers play camera driver and bag player: like the README tells driver users,
# they use the shipped large-image Fast DDS profile (benchmarks/bench_dds.py measures the defaults)
_profile = shipped_profile()
if _profile is not None:
    os.environ.setdefault(PROFILE_ENV, str(_profile))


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


def _variant_fixture(source: str, library: str):
    """Every kernel variant of ``source`` (native/isa.py), forced through STEREOWIDE_ISA; those
    this CPU cannot run are skipped with the reason (the aarch64 ones run under qemu in
    test_isa.py instead)."""
    import importlib

    from stereowide_ros.model.native import isa, loader

    @pytest.fixture(params=isa.SOURCES[source])
    def fixture(request, monkeypatch):
        v = isa.VARIANTS[request.param]
        why = isa.missing(v)
        if why:
            pytest.skip(f"the {v.name} kernels cannot run here: {why}")
        monkeypatch.setenv(isa.ENV, v.name)
        assert isa.choose(source) is v
        lib = importlib.import_module(library).library()
        assert lib is not None, f"{source} must build for {v.name} here: {loader.status(source)}"
        assert lib.kernel_variant() == v.name.encode()  # the library really is that build
        return v.name

    return fixture


corr_variant = _variant_fixture("corr_kernel.c", "stereowide_ros.model.native.corr")
sgm_variant = _variant_fixture("sgm_kernel.c", "stereowide_ros.model.native.sgm")

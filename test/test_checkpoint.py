import numpy as np
import pytest
import torch

from stereowide_ros import NetworkConfig, SiameseConfig, StereoMatcher, StereoNetwork
from stereowide_ros.model.checkpoint import CheckpointError, load_checkpoint, save_checkpoint


def test_round_trip_bit_for_bit(tmp_path):
    torch.manual_seed(0)
    net = StereoNetwork(NetworkConfig(siamese=SiameseConfig(variant="S4"))).eval()
    # non-trivial BN statistics, so they must be saved too
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    path = tmp_path / "w.pt"
    save_checkpoint(net, path, train_max_disp=32, extra={"step": 5})
    img = np.random.default_rng(0).random((17, 30)).astype(np.float32)
    a = StereoMatcher(net).compute(img, np.roll(img, -2, 1), 8)
    m2 = StereoMatcher.from_checkpoint(path)
    b = m2.compute(img, np.roll(img, -2, 1), 8)
    assert np.array_equal(a.disparity, b.disparity) and np.array_equal(a.confidence, b.confidence)
    assert m2.meta["train_max_disp"] == 32 and m2.meta["config"]["siamese"]["variant"] == "S4"
    assert m2.meta["extra"]["step"] == 5 and "zero-mean" in m2.meta["normalization"]


def test_mismatch_names_the_field(tmp_path):
    net = StereoNetwork(NetworkConfig(siamese=SiameseConfig(variant="S4"), correlation="inner"))
    path = tmp_path / "w.pt"
    save_checkpoint(net, path, 16)
    with pytest.raises(CheckpointError, match="variant: checkpoint has 'S4', expected 'S7'"):
        load_checkpoint(path, expect=NetworkConfig())
    with pytest.raises(CheckpointError, match="correlation: checkpoint has 'inner'"):
        load_checkpoint(path, expect=NetworkConfig(siamese=SiameseConfig(variant="S4")))


def test_weights_that_do_not_fit(tmp_path):
    net = StereoNetwork(NetworkConfig(siamese=SiameseConfig(variant="S4")))
    path = tmp_path / "w.pt"
    save_checkpoint(net, path, 16)
    ck = torch.load(path, weights_only=True)
    ck["config"]["siamese"]["variant"] = "S7"      # metadata lies about the weights
    torch.save(ck, path)
    with pytest.raises(CheckpointError, match="do not fit S7-learned"):
        load_checkpoint(path)


def test_missing_truncated_and_foreign_files(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "nope.pt")
    net = StereoNetwork(NetworkConfig(siamese=SiameseConfig(variant="S4")))
    path = tmp_path / "w.pt"
    save_checkpoint(net, path, 16)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="cannot load"):
        load_checkpoint(path)
    torch.save({"hello": 1}, path)
    with pytest.raises(CheckpointError, match="not a stereowide_ros checkpoint"):
        load_checkpoint(path)


class _Exploit:
    def __init__(self, target):
        self.target = target

    def __reduce__(self):
        return (open, (self.target, "w"))


def test_pickle_exploit_is_refused(tmp_path):
    target = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    torch.save({"format_version": 1, "config": {}, "state_dict": {}, "x": _Exploit(str(target))}, path)
    with pytest.raises(CheckpointError, match="cannot load"):
        load_checkpoint(path)
    assert not target.exists()

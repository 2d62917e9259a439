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
    ck["config"]["siamese"]["variant"] = "S7"  # metadata lies about the weights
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
    torch.save(
        {"format_version": 1, "config": {}, "state_dict": {}, "x": _Exploit(str(target))}, path
    )
    with pytest.raises(CheckpointError, match="cannot load"):
        load_checkpoint(path)
    assert not target.exists()


# --- hostile metadata: every shape field bounded and checked against the weights before allocating
# ---


@pytest.fixture(scope="module")
def s4_ckpt(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ck") / "s4.pt"
    save_checkpoint(StereoNetwork(NetworkConfig(siamese=SiameseConfig(variant="S4"))), path, 16)
    return torch.load(path, weights_only=True)


def _hostile(tmp_path, ck, edit):
    import copy

    ck = copy.deepcopy(ck)
    edit(ck)
    path = tmp_path / "hostile.pt"
    torch.save(ck, path)
    return path


def _sia(**kw):
    return lambda ck: ck["config"]["siamese"].update(kw)


HOSTILE = [
    (_sia(theta=10**9), r"theta = 1000000000 is out of range \[1, 1024\]"),
    (_sia(channels=10**12), r"channels = 1000000000000 is out of range"),
    (_sia(channels=1025), r"channels = 1025 is out of range \[1, 1024\]"),
    (_sia(theta=0), r"theta = 0 is out of range"),
    (_sia(channels=-64), r"channels = -64 is out of range"),
    (_sia(in_channels=3), r"in_channels = 3 is out of range \[1, 1\]"),
    (_sia(theta="64"), r"theta must be an integer, got str"),
    (_sia(channels=64.0), r"channels must be an integer, got float"),
    (_sia(theta=True), r"theta must be an integer, got bool"),
    (_sia(channels=torch.tensor(64)), r"channels must be an integer, got Tensor"),
    (_sia(variant=7), r"variant must be one of"),
    (_sia(variant="S99"), r"variant must be one of"),
    (_sia(extra_layers=100), r"config.siamese must be a dict with keys"),
    (lambda ck: ck["config"]["siamese"].pop("theta"), r"config.siamese must be a dict with keys"),
    (lambda ck: ck["config"].update(siamese=[1, 2]), r"config.siamese must be a dict"),
    (lambda ck: ck["config"].update(correlation=None), r"correlation must be one of"),
    (lambda ck: ck.update(config="S4"), r"config must be a dict"),
    (lambda ck: ck.update(train_max_disp=10**9), r"train_max_disp = 1000000000 is out of range"),
    (lambda ck: ck.update(train_max_disp="16"), r"train_max_disp must be an integer"),
    (lambda ck: ck.pop("train_max_disp"), r"train_max_disp must be an integer, got NoneType"),
    (lambda ck: ck.update(extra=[1]), r"extra a dict"),
    # fields in range that the tensors contradict: caught before the network is built
    (
        _sia(channels=1024, theta=1024),
        r"weights do not fit S4-learned-c1024t1024: features.layers.0.0.weight has shape "
        r"\(64, 1, 3, 3\), S4-learned-c1024t1024 needs \(1024, 1, 3, 3\)",
    ),
    (
        _sia(theta=32),
        r"features.layers.5.weight has shape \(64, 64, 3, 3\), "
        r"S4-learned-c64t32 needs \(64, 32, 3, 3\)",
    ),
    (
        lambda ck: ck["state_dict"].update({"corr.hidden.weight": torch.zeros(128, 128, 1, 5)}),
        r"corr.hidden.weight has shape \(128, 128, 1, 5\), S4-learned needs \(128, 128, 1, 3\)",
    ),
    (
        lambda ck: ck["state_dict"].update({"corr.out.bias": [0.0]}),
        r"corr.out.bias is a list, not a tensor",
    ),
    (
        lambda ck: ck["state_dict"].update({"corr.out.bias": torch.zeros(1, dtype=torch.int32)}),
        r"corr.out.bias is torch.int32",
    ),
    (lambda ck: ck["state_dict"].pop("corr.out.bias"), r"missing \['corr.out.bias'\]"),
    (
        lambda ck: ck["state_dict"].update({"corr.huge": torch.zeros(1)}),
        r"unexpected \['corr.huge'\]",
    ),
    (lambda ck: ck.update(state_dict=[1, 2]), r"state_dict is a list"),
]


@pytest.mark.parametrize("edit,message", HOSTILE, ids=[m[:40] for _, m in HOSTILE])
def test_hostile_metadata_is_a_clean_checkpoint_error(tmp_path, s4_ckpt, edit, message):
    path = _hostile(tmp_path, s4_ckpt, edit)
    with pytest.raises(CheckpointError, match=message):
        load_checkpoint(path)
    with pytest.raises(CheckpointError):
        StereoMatcher.from_checkpoint(path)


def test_hostile_checkpoint_cli_exits_2_with_a_message(tmp_path, s4_ckpt, capsys):
    from stereowide_ros.cli.checkpoint import main

    path = _hostile(tmp_path, s4_ckpt, _sia(theta=10**9))
    assert main(["info", str(path)]) == 2
    assert main(["export", str(path), str(tmp_path / "out.pt")]) == 2
    out = capsys.readouterr().err
    assert (
        out.count("error: ") == 2
        and "theta = 1000000000 is out of range" in out
        and "Traceback" not in out
    )
    assert not (tmp_path / "out.pt").exists()
    assert (
        main(["info", str(_hostile(tmp_path, s4_ckpt, lambda ck: None))]) == 0
    )  # the untouched file is fine


MEASURE = """
    import resource, sys, torch
    from stereowide_ros.model.checkpoint import CheckpointError, load_checkpoint
    torch.zeros(1)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    for p in sys.argv[1:]:
        try:
            load_checkpoint(p)
            raise SystemExit("accepted " + p)
        except CheckpointError as exc:
            print("refused:", exc)
    print("peak growth kB", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before)
"""


def test_hostile_shapes_allocate_nothing(tmp_path, s4_ckpt):
    """The widest in-range architecture (S9, 1024 channels: ~400 MB of weights) announced over
    small weights is refused from the shapes, before the network is built."""
    import subprocess
    import sys
    import textwrap

    paths = []
    for i, edit in enumerate(
        [_sia(variant="S9", channels=1024, theta=1024), _sia(channels=1024, theta=1024)]
    ):
        p = _hostile(tmp_path, s4_ckpt, edit)
        paths.append(str(p.rename(tmp_path / f"h{i}.pt")))
    r = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(MEASURE), *paths],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("refused:") == 2, r.stdout
    growth_kb = int(r.stdout.rsplit("peak growth kB", 1)[1])
    assert growth_kb < 60_000, r.stdout  # the networks alone would be ~400 MB and ~50 MB

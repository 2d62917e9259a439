"""Training on self-generated synthetic data: it learns, resumes, survives SIGKILL, runs under
DDP."""

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from stereowide_ros import InferenceConfig, StereoMatcher
from stereowide_ros.data.synthetic import SyntheticConfig, make_pair
from stereowide_ros.evaluation.metrics import bad_pixel_rate
from stereowide_ros.model.checkpoint import read_checkpoint
from stereowide_ros.training.train import TrainConfig, params_digest, train

SMALL = dict(
    variant="S4",
    correlation="learned",
    max_disp=24,
    context=6,
    pixels_per_patch=32,
    batch=8,
    synthetic=12,
    val_every=100,
    checkpoint_every=100,
    bf16="off",
    threads=2,
    seed=3,
)


def _err3(ckpt: str, pairs) -> float:
    m = StereoMatcher.from_checkpoint(ckpt, inference=InferenceConfig(use_compile=False))
    errs = []
    for s in pairs:
        r = m.compute(s.left, s.right, 24)
        errs.append(
            bad_pixel_rate(np.where(r.valid, r.disparity, np.nan), s.disparity, 3.0, s.nonocc)
        )
    return float(np.mean(errs))


def test_short_training_learns_and_resumes(tmp_path):
    out = tmp_path / "run"
    res = train(TrainConfig(iterations=1, out=str(out), **SMALL))
    untrained = _err3(
        res.checkpoint,
        held := [make_pair(SyntheticConfig(96, 160, max_disp=20), 900 + i) for i in range(2)],
    )
    res = train(TrainConfig(iterations=300, out=str(out), resume=True, **SMALL))
    assert res.step == 300
    losses = [h["loss"] for h in res.history]
    assert losses[-1] < 0.7 * losses[0], losses
    trained = _err3(res.checkpoint, held)
    assert trained < 0.5 * untrained, (trained, untrained)
    assert (out / "curves.png").is_file() and (out / "history.json").is_file()

    # --resume: same step count and optimizer state as the checkpoint it continues from
    ck = read_checkpoint(out / "last.pt")
    assert ck["extra"]["step"] == 300
    opt_state = ck["extra"]["optimizer"]["state"]
    assert opt_state and all(int(v["step"]) == 300 for v in opt_state.values())
    res2 = train(TrainConfig(iterations=310, out=str(out), resume=True, **SMALL))
    assert res2.step == 310 and len(res2.history) > len(res.history)
    ck2 = read_checkpoint(out / "last.pt")
    assert all(int(v["step"]) == 310 for v in ck2["extra"]["optimizer"]["state"].values())


_KILL_MID_WRITE = r"""
import os, signal, sys
import torch
import stereowide_ros.model.checkpoint as ck
from stereowide_ros.training.train import TrainConfig, train
cfg = dict(variant="S4", synthetic=4, batch=2, strip=1, max_disp=16, context=4,
           pixels_per_patch=8, bf16="off", checkpoint_every=1, threads=1)
train(TrainConfig(iterations=3, out=sys.argv[1], **cfg))
real_save = torch.save
def dying_save(obj, f, *a, **k):
    f.write(b"\x00" * 1000)       # half a checkpoint on disk ...
    f.flush()
    os.kill(os.getpid(), signal.SIGKILL)   # ... and the process dies mid-write
ck.torch.save = dying_save
train(TrainConfig(iterations=5, out=sys.argv[1], resume=True, **cfg))
"""


def test_sigkill_mid_checkpoint_write_resumes_from_last_complete(tmp_path):
    out = tmp_path / "run"
    p = subprocess.run(
        [sys.executable, "-c", _KILL_MID_WRITE, str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode == -signal.SIGKILL, p.stderr[-2000:]
    ck = read_checkpoint(out / "last.pt")  # still the complete step-3 checkpoint
    assert ck["extra"]["step"] == 3
    res = train(
        TrainConfig(
            variant="S4",
            synthetic=4,
            batch=2,
            strip=1,
            max_disp=16,
            context=4,
            pixels_per_patch=8,
            bf16="off",
            checkpoint_every=1,
            threads=1,
            iterations=5,
            out=str(out),
            resume=True,
        )
    )
    assert res.step == 5 and read_checkpoint(out / "last.pt")["extra"]["step"] == 5


def test_torchrun_two_processes_identical_weights(tmp_path):
    torchrun = Path(sys.executable).parent / "torchrun"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    p = subprocess.run(
        [
            str(torchrun),
            "--standalone",
            "--nproc_per_node",
            "2",
            "-m",
            "stereowide_ros.cli.train",
            "--variant",
            "S4",
            "--synthetic",
            "4",
            "--iterations",
            "6",
            "--batch",
            "2",
            "--strip",
            "1",
            "--max-disp",
            "16",
            "--context",
            "4",
            "--pixels-per-patch",
            "8",
            "--bf16",
            "off",
            "--threads",
            "1",
            "--out",
            str(tmp_path / "ddp"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    # both ranks write to the same pipe: their lines may interleave, so match the pattern anywhere
    digests = dict(re.findall(r"rank (\d+) weights sha256 ([0-9a-f]{64})", p.stdout))
    assert set(digests) == {"0", "1"}, p.stdout
    assert digests["0"] == digests["1"]
    # and they did train: the weights differ from the seed-initialised ones
    from stereowide_ros.model.network import NetworkConfig, StereoNetwork
    from stereowide_ros.model.siamese import SiameseConfig

    torch.manual_seed(0)
    init = StereoNetwork(NetworkConfig(SiameseConfig(variant="S4"), "learned")).to(
        memory_format=torch.channels_last
    )
    assert params_digest(init) != digests["0"]


def test_config_errors():
    with pytest.raises(ValueError, match="nothing to train on"):
        TrainConfig()
    with pytest.raises(ValueError, match="--synthetic-fraction"):
        TrainConfig(synthetic=2, synthetic_fraction=2.0)


def test_init_features_copies_towers_and_head_warmup_freezes_them(tmp_path):
    from stereowide_ros.model.checkpoint import CheckpointError, load_checkpoint

    inner = train(
        TrainConfig(
            iterations=20, out=str(tmp_path / "inner"), **{**SMALL, "correlation": "inner"}
        )
    )
    towers = {
        k: v
        for k, v in read_checkpoint(inner.checkpoint)["state_dict"].items()
        if k.startswith("features.")
    }
    # warm-up longer than the run: the towers must come out exactly as they went in (weights; BN
    # running statistics keep following the batches), while the head trained
    res = train(
        TrainConfig(
            iterations=5,
            out=str(tmp_path / "ft"),
            init_features=inner.checkpoint,
            head_warmup=10,
            **SMALL,
        )
    )
    net, _ = load_checkpoint(res.checkpoint)
    sd = net.state_dict()
    for k, v in towers.items():
        if "running" not in k and "num_batches" not in k:
            assert torch.equal(sd[k], v), k
    # after the warm-up the towers train too
    res2 = train(
        TrainConfig(
            iterations=5,
            out=str(tmp_path / "ft2"),
            init_features=inner.checkpoint,
            head_warmup=2,
            **SMALL,
        )
    )
    sd2 = read_checkpoint(res2.checkpoint)["state_dict"]
    assert any(not torch.equal(sd2[k], v) for k, v in towers.items() if "weight" in k)
    # towers of another variant are refused with the field named
    with pytest.raises(CheckpointError, match="variant"):
        train(
            TrainConfig(
                iterations=1,
                out=str(tmp_path / "bad"),
                init_features=inner.checkpoint,
                **{**SMALL, "variant": "S7"},
            )
        )


def test_fast_training_head_equals_learned_sparse():
    """learned_sparse_train (the trainer's default path) computes
    model.correlation.learned_sparse's scores and gradients, at any pixel of the crop (x = 0, x = W
    - 1, several rows and crops) and with chunks smaller than the pixel count."""
    from stereowide_ros.model.network import NetworkConfig, StereoNetwork
    from stereowide_ros.model.siamese import SiameseConfig
    from stereowide_ros.training.train import learned_sparse_train

    torch.manual_seed(0)
    net = StereoNetwork(
        NetworkConfig(SiameseConfig("S4", channels=8, theta=6), "learned")
    ).double()
    B, C, H, W, D = 2, 6, 3, 7, 5
    fl = torch.randn(B, C, H, W, dtype=torch.float64, requires_grad=True)
    fr = torch.randn(B, C, H, W + D, dtype=torch.float64, requires_grad=True)
    bi, yi, xi = (
        torch.tensor([0, 0, 1, 1, 1, 0]),
        torch.tensor([0, 2, 1, 1, 2, 1]),
        torch.tensor([0, 6, 3, 4, 0, 5]),
    )
    ref = net.sparse_scores(fl, fr, D, bi, yi, xi, offset=D)
    new = learned_sparse_train(net, fl, fr, D, bi, yi, xi, chunk=4)
    assert torch.allclose(ref, new, atol=1e-12)
    w = torch.randn_like(ref)
    params = [fl, fr] + list(net.corr.parameters())
    for a, b in zip(
        torch.autograd.grad((ref * w).sum(), params), torch.autograd.grad((new * w).sum(), params)
    ):
        assert torch.allclose(a, b, atol=1e-12)
    with pytest.raises(ValueError, match="D = 5 columns wider"):
        learned_sparse_train(net, fl, fl, D, bi, yi, xi)


def test_fast_training_step_matches_the_original_step():
    """The trainer's forward with the fast head = the original forward (fp32), on real-shaped
    crops of the S4 model; with bf16 on, the scores stay close (bf16 projections)."""
    from stereowide_ros.data.patches import PatchConfig, PatchSampler
    from stereowide_ros.model.network import NetworkConfig, StereoNetwork
    from stereowide_ros.model.siamese import SiameseConfig
    from stereowide_ros.training.train import TrainingForward

    torch.manual_seed(1)
    net = StereoNetwork(NetworkConfig(SiameseConfig("S4"), "learned")).to(
        memory_format=torch.channels_last
    )
    pairs = [make_pair(SyntheticConfig(96, 160, max_disp=20), 5)]
    b = PatchSampler(pairs, PatchConfig(10, 24, 6, 32, True, strip=2), 0).sample(3)
    rows = slice(6, 16)
    args = (b.left, b.right, b.bi, b.yi, b.xi)
    old = TrainingForward(net, 24, False, rows, fast=False)(*args)
    new = TrainingForward(net, 24, False, rows, fast=True)(*args)
    assert torch.allclose(old, new, atol=1e-4, rtol=1e-4)
    bf = TrainingForward(net, 24, True, rows, fast=True, bf16_head=True)(*args)
    assert (bf.argmax(1) == old.argmax(1)).float().mean() > 0.8


def test_train_with_strips_and_augmentation_runs(tmp_path):
    res = train(
        TrainConfig(
            iterations=4,
            out=str(tmp_path / "aug"),
            **{**SMALL, "batch": 8},
            strip=2,
            scale=(0.5, 1.2),
            v_jitter=0.5,
            photometric="strong",
            hard_fraction=0.3,
            frame_weights="synthetic=1",
        )
    )
    assert res.step == 4 and np.isfinite(res.history[-1]["loss"])
    with pytest.raises(ValueError, match="multiple of --strip"):
        TrainConfig(synthetic=2, batch=6, strip=4)

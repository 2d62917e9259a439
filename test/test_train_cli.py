"""stereowide-train (and python -m stereowide_ros.cli.checkpoint) answer bad flags, data and
checkpoints with one line naming them, exit code 2, no traceback and nothing written to --out;
under torchrun the line comes from rank 0 only and every rank exits 2.  Every case fails before
training starts, so each subprocess takes about as long as importing torch."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from stereowide_ros.data.synthetic import SyntheticConfig, make_pair

ROOT = Path(__file__).resolve().parents[1]


def _run(*args: str, timeout: float = 120, runner: tuple[str, ...] | None = None):
    cmd = (runner or (sys.executable, "-m")) + ("stereowide_ros.cli.train",) + args
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env)


def _main(capsys, *args: str) -> subprocess.CompletedProcess:
    """cli.train.main in this process, as a CompletedProcess (argparse's refusals exit
    through SystemExit)."""
    from stereowide_ros.cli.train import main

    try:
        # --iterations 1 first (a later flag wins): a case that is not refused ends in seconds
        code = main(["--iterations", "1", *args])
    except SystemExit as exc:
        code = exc.code
    cap = capsys.readouterr()
    return subprocess.CompletedProcess(args, code, cap.out, cap.err)


def _write_frame(folder: Path, h: int = 96, w: int = 160) -> None:
    """A FlyingThings3D-layout frame (im0/im1 + disp0.png, uint16 d * 256) of a synthetic pair."""
    s = make_pair(SyntheticConfig(h, w, max_disp=20), seed=7)
    folder.mkdir(parents=True)
    cv2.imwrite(str(folder / "im0.png"), s.left)
    cv2.imwrite(str(folder / "im1.png"), s.right)
    d = np.nan_to_num(s.disparity, nan=0.0)
    cv2.imwrite(str(folder / "disp0.png"), np.round(d * 256).astype(np.uint16))


@pytest.fixture
def data(tmp_path) -> Path:
    """<root>/splits/train.txt listing one generated frame (the split folder's parent is the data
    root, as with ../shared/data)."""
    root = tmp_path / "data"
    _write_frame(root / "flyingthings3d" / "f0")
    (root / "splits").mkdir()
    (root / "splits" / "train.txt").write_text("flyingthings3d/f0\n")
    return root / "splits" / "train.txt"


def _refused(p: subprocess.CompletedProcess, message: str, out: Path | None = None) -> None:
    assert p.returncode == 2, p.stderr[-3000:]
    assert "Traceback" not in p.stderr + p.stdout, p.stderr[-3000:]
    errors = [ln for ln in p.stderr.splitlines() if "error:" in ln]
    assert errors == [f"stereowide-train: error: {message}"], p.stderr[-3000:]
    if out is not None:
        assert not out.exists() or not any(out.iterdir()), sorted(out.iterdir())


# what a new user types wrong, and the one line that answers each
def test_missing_split_file(tmp_path):
    out, split = tmp_path / "out", tmp_path / "nonexistent.txt"
    p = _run("--train-split", str(split), "--iterations", "1", "--out", str(out))
    _refused(p, f"split file not found: {split}", out)


@pytest.mark.parametrize(
    "flag,value,message",
    [
        ("--batch", "0", "--batch must be >= 1, got 0"),
        ("--lr", "-1", "--lr must be a finite number > 0, got -1.0"),
        ("--max-disp", "-3", "--max-disp must be >= 1, got -3"),
        ("--lr", "nan", "--lr must be a finite number > 0, got nan"),
        ("--synthetic-fraction", "2", "--synthetic-fraction must be in 0..1, got 2.0"),
        ("--device", "gpu", "--device must be cpu, cuda, cuda:N or auto, got 'gpu'"),
        ("--batch", "x", "argument --batch: invalid int value: 'x'"),
        # the default --strip 4 needs whole crops of 4 patches
        ("--batch", "6", "--batch must be a multiple of --strip (4), got 6"),
    ],
)
def test_invalid_flag_value(capsys, tmp_path, data, flag, value, message):
    out = tmp_path / "out"
    p = _main(capsys, "--train-split", str(data), flag, value, "--out", str(out))
    _refused(p, message, out)


def test_nothing_to_train_on(capsys, tmp_path):
    out = tmp_path / "out"
    p = _main(capsys, "--variant", "S7", "--iterations", "1", "--out", str(out))
    _refused(p, "nothing to train on: give --train-split FILE and/or --synthetic N (N >= 1)", out)


def test_resume_without_a_checkpoint_is_refused(tmp_path, data):
    out = tmp_path / "runs" / "typo"
    p = _run("--train-split", str(data), "--resume", "--out", str(out))
    _refused(p, f"--resume: no checkpoint {out / 'last.pt'} to continue from", out)


# data errors name the split file and its entry, before anything is written
def test_unknown_dataset_entry(capsys, tmp_path, data):
    data.write_text("flyingthings3d/f0\nmystery/000001\n")
    out = tmp_path / "out"
    p = _main(capsys, "--train-split", str(data), "--out", str(out))
    _refused(
        p,
        f"{data}: entry 'mystery/000001': unknown dataset folder 'mystery' in entry "
        "'mystery/000001' (known: kitti2012, kitti2015, middlebury, eth3d, flyingthings3d)",
        out,
    )


def test_unreadable_frame(capsys, tmp_path, data):
    bad = data.parent.parent / "flyingthings3d" / "f0" / "im1.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n not an image")
    out = tmp_path / "out"
    p = _main(capsys, "--train-split", str(data), "--out", str(out))
    _refused(p, f"{data}: entry 'flyingthings3d/f0': cannot decode image: {bad}", out)


def test_frame_smaller_than_a_patch(capsys, tmp_path, data):
    _write_frame(data.parent.parent / "flyingthings3d" / "tiny", h=20, w=40)
    data.write_text("flyingthings3d/f0\nflyingthings3d/tiny\n")
    out = tmp_path / "out"
    p = _main(capsys, "--train-split", str(data), "--variant", "S7", "--out", str(out))
    _refused(
        p,
        f"{data}: entry 'flyingthings3d/tiny': frame is 40x20 px, smaller than the 28 px patch",
        out,
    )


def test_init_checkpoint_missing(capsys, tmp_path):
    out, ck = tmp_path / "out", tmp_path / "nope.pt"
    p = _main(capsys, "--variant", "S4", "--synthetic", "2", "--init", str(ck), "--out", str(out))
    _refused(p, f"--init: weights file not found: {ck}", out)


def test_torchrun_error_once_and_every_rank_exits(tmp_path, data):
    """The error line comes from rank 0 only and no rank waits for the others: torchrun's failure
    report lists both workers, the first to finish with exit code 2 (the other one too, or
    SIGTERM when torchrun stopped it after the first failure, as it does)."""
    torchrun = Path(sys.executable).parent / "torchrun"
    out = tmp_path / "out"
    p = _run(
        "--train-split",
        str(data),
        "--batch",
        "0",
        "--out",
        str(out),
        runner=(str(torchrun), "--standalone", "--nproc_per_node", "2", "-m"),
        timeout=180,
    )
    assert p.returncode != 0
    assert p.stderr.count("stereowide-train: error: --batch must be >= 1, got 0") == 1, p.stderr
    # torchrun's launcher raises ChildFailedError with its own traceback; none of ours
    assert "stereowide_ros" not in "".join(
        ln for ln in p.stderr.splitlines(keepends=True) if ln.lstrip().startswith("File ")
    ), p.stderr
    codes = dict(re.findall(r"rank\s*: (\d) \(local_rank: \d\)\s*exitcode\s*: (-?\d+)", p.stderr))
    assert set(codes) == {"0", "1"} and set(codes.values()) <= {"2", "-15"}, p.stderr
    root_cause = p.stderr[p.stderr.index("Root Cause") :]
    assert re.search(r"exitcode\s*: 2 ", root_cause), p.stderr
    assert not out.exists()


def test_checkpoint_cli_missing_file_and_unwritable_destination(capsys, tmp_path, weights):
    from stereowide_ros.cli.checkpoint import main

    module = "stereowide_ros.cli.checkpoint"
    missing = tmp_path / "nope.pt"
    p = subprocess.run(
        [sys.executable, "-m", module, "info", str(missing)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr[-3000:]
    lines = p.stderr.strip().splitlines()
    assert lines == [f"python -m {module}: error: weights file not found: {missing}"], p.stderr

    (tmp_path / "file").write_text("a file where export wants a folder")
    dst = tmp_path / "file" / "out.pt"
    for args, want in [
        (["export", weights, str(dst)], f"error: cannot write {dst}: "),
        (["inspect", weights], "error: argument cmd: invalid choice: 'inspect'"),
    ]:
        try:
            code = main(args)
        except SystemExit as exc:  # argparse's refusal
            code = exc.code
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1, err
        assert err[0].startswith(f"python -m {module}: {want}"), err
    assert not dst.exists()


def test_resume_from_a_checkpoint_that_does_not_fit(capsys, tmp_path, weights, data):
    """<out>/last.pt of another architecture, or a release file without training state: refused,
    and the folder keeps just what it held."""
    import shutil

    out = tmp_path / "out"
    out.mkdir()
    last = out / "last.pt"
    shutil.copy(weights, last)  # an untrained S4 + learned network, no optimizer state
    p = _main(capsys, "--train-split", str(data), "--variant", "S7", "--resume", "--out", str(out))
    _refused(
        p,
        f"{last}: an S4-learned checkpoint, this run is S7-learned (--variant / --correlation)",
    )
    p = _main(capsys, "--train-split", str(data), "--variant", "S4", "--resume", "--out", str(out))
    _refused(
        p,
        f"--resume: {last} holds no training state (a release file?); --init CKPT fine-tunes "
        "from one",
    )
    assert sorted(out.iterdir()) == [last]


def test_slim_towers_train_and_refuse_another_width(capsys, tmp_path, weights, data):
    """--channels / --theta build the narrower network the fast profiles use, its checkpoint says
    so, and --init from a checkpoint of another width is refused by name (a state_dict shape
    error would otherwise be the user's first hint)."""
    import torch

    from stereowide_ros.model.checkpoint import load_checkpoint

    out = tmp_path / "slim"
    slim = ["--train-split", str(data), "--variant", "S4", "--channels", "8", "--theta", "4"]
    p = _main(capsys, *slim, "--max-disp", "16", "--batch", "4", "--out", str(out))
    assert p.returncode == 0, p.stderr[-3000:]
    net, _ = load_checkpoint(out / "last.pt")
    assert (net.config.siamese.channels, net.config.siamese.theta) == (8, 4)
    convs = [m for m in net.features.modules() if isinstance(m, torch.nn.Conv2d)]
    assert convs[0].out_channels == 8  # the towers really are narrower, not just labelled so
    p = _main(capsys, *slim, "--init", weights, "--out", str(tmp_path / "other"))
    _refused(
        p,
        f"--init: {weights}: channels 64, theta 64; this run has channels 8, theta 4 "
        "(--channels / --theta)",
    )


def test_every_numeric_flag_has_a_check():
    """A new int / float flag comes with its check beside it (TrainConfig validates each)."""
    from dataclasses import fields

    from stereowide_ros.training.train import TrainConfig

    unchecked = [
        f.name
        for f in fields(TrainConfig)
        if f.metadata["argparse"].get("type") in (int, float) and f.metadata["check"] is None
    ]
    assert unchecked == []

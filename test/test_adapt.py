"""stereowide-adapt: without a guard whose precision was measured nothing is run or written
(exit 1), --force writes and says so, a trusted guard's decisions (planted, as none is trusted
yet), bad sources and flags fail in one line with exit code 2 and write nothing, an interrupted
run resumes to the same weights, the GT-free score's fast path equals its reference."""

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from stereowide_ros.training.adapt import (
    AdaptConfig,
    AdaptError,
    adapt,
    resume_path,
    split_frames,
)
from stereowide_ros.training.adapt_source import SourceError, read_source
from stereowide_ros.training.guard import MEASURED, GuardRule, default_rule
from stereowide_ros.cli.adapt import main
from stereowide_ros.data.synthetic import SyntheticConfig, make_pair
from stereowide_ros.bag.synthetic import write_synthetic_bag
from stereowide_ros.model.matcher import StereoMatcher
from stereowide_ros.evaluation.metrics import bad_pixel_rate
from stereowide_ros.model.checkpoint import read_checkpoint
from stereowide_ros.model.network import InferenceConfig
from stereowide_ros.training.self_score import (
    frame_score,
    window_residual,
    window_residual_reference,
)
from stereowide_ros.training.train import params_digest

D = 16
FAST = dict(train_disp=D, eval_every=5, threads=1, progress=False, minutes=30.0)
# a guard rule planted as if measured trustworthy (the shipped table has none): the decision
# path the tool takes once one is
TRUSTED = GuardRule("planted", "confirmed", runs=40, accepted=20, correct=20)


@pytest.fixture
def planted(monkeypatch):
    def plant(rule: GuardRule) -> None:
        monkeypatch.setattr("stereowide_ros.training.adapt.default_rule", lambda: rule)

    return plant


def _raw_err(ckpt, samples) -> float:
    m = StereoMatcher.from_checkpoint(ckpt, inference=InferenceConfig(use_compile=False))
    errs = []
    for s in samples:
        r = m.compute(s.left, s.right, D)
        pred = np.where(r.valid, r.disparity, np.nan)
        errs.append(bad_pixel_rate(pred, s.disparity, 3.0, s.nonocc))
    return float(np.mean(errs))


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    return write_synthetic_bag(tmp_path_factory.mktemp("src") / "bag", 6, max_disp=D, seed=4)


@pytest.mark.xfail(
    strict=True,
    reason="the recipe does not yet lower the error on this source within a test's budget: "
    "40 steps raise the raw non-occluded error (docs/adaptation.md, Synthetic source)",
)
def test_adaptation_on_a_synthetic_bag_lowers_the_error(bag, tmp_path):
    frames = read_source(bag.path, D)
    out = tmp_path / "adapted.pt"
    res = adapt(
        frames, AdaptConfig(out=str(out), max_steps=40, cache_dir=None, force=True, **FAST)
    )
    assert res.written, res.message
    before, after = _raw_err(None, bag.samples), _raw_err(out, bag.samples)
    # GT only scores: the labels came from the node's own output
    assert after < before - 1.0, (before, after)


def test_a_forced_model_records_its_origin_and_the_scores_it_was_written_with(bag, tmp_path):
    from stereowide_ros.model.checkpoint import default_weights_path, load_checkpoint

    shipped = params_digest(load_checkpoint(default_weights_path())[0])
    frames = read_source(bag.path, D)
    assert len(frames) == 6
    out = tmp_path / "adapted.pt"
    res = adapt(
        frames, AdaptConfig(out=str(out), max_steps=10, cache_dir=None, force=True, **FAST)
    )
    assert res.written and res.accepted_by == "--force", res.message
    assert "--force: no guard decided" in res.message
    # the final held-out score, recomputed from the written file on the held-out frame
    from stereowide_ros.training.pseudo_labels import node_output

    m = StereoMatcher.from_checkpoint(out, inference=InferenceConfig(use_compile=False))
    f = frames[3]
    assert res.held_out == [f.name]
    sc = frame_score(f.left, f.right, node_output(m, f.left, f.right, D).disparity)
    assert sc["confirmed"] == pytest.approx(res.final_score["confirmed"], abs=1e-6)
    a = read_checkpoint(out)["extra"]["adaptation"]
    assert a["start_weights"].endswith("s7_learned.pt") and a["frames"] == 6
    assert a["start_weights_sha256"] == shipped and a["accepted_by"] == "--force"
    assert a["recipe"]["confidence"] == AdaptConfig(out="").confidence
    assert not resume_path(out).exists()
    # the shipped default weights are only read
    assert params_digest(load_checkpoint(default_weights_path())[0]) == shipped
    info = subprocess.run(
        [sys.executable, "-m", "stereowide_ros.cli.checkpoint", "info", str(out)],
        capture_output=True,
        text=True,
    )
    assert info.returncode == 0 and "start_weights" in info.stdout, info.stdout


def test_without_a_trusted_guard_nothing_is_run_or_written(bag, tmp_path, capsys):
    """No rule of the measured table earned the default: the tool says what was measured and
    exits 1 at once, instead of spending the budget on a model it could not check."""
    assert default_rule() is None and all(not r.trusted for r in MEASURED)
    out, cache = tmp_path / "adapted.pt", tmp_path / "cache"
    rc = main([str(bag.path), "--out", str(out), "--max-disparity", str(D), "--no-progress",
               "--cache-dir", str(cache)])  # fmt: skip
    text = capsys.readouterr().out
    assert rc == 1 and "not run, nothing written: no GT-free guard" in text, text
    assert "--force adapts and writes without one" in text
    assert not out.exists() and not resume_path(out).exists() and not cache.exists()


def test_a_trusted_guard_refuses_a_model_that_got_worse(bag, tmp_path, planted):
    # a learning rate this large wrecks the towers within the steps
    planted(TRUSTED)
    frames = read_source(bag.path, D)
    out = tmp_path / "bad.pt"
    res = adapt(frames, AdaptConfig(out=str(out), max_steps=10, lr=0.5, cache_dir=None, **FAST))
    assert not res.written and "not written: the guard (planted) does not accept" in res.message
    assert res.final_score["confirmed"] < res.start_score["confirmed"]
    assert not out.exists() and not resume_path(out).exists()


def test_a_trusted_guard_that_accepts_writes_and_names_itself(bag, tmp_path, planted):
    planted(GuardRule("lenient", "confirmed", margin=-100.0, runs=40, accepted=20, correct=20))
    frames = read_source(bag.path, D)
    out = tmp_path / "ok.pt"
    res = adapt(frames, AdaptConfig(out=str(out), max_steps=5, cache_dir=None, **FAST))
    assert res.written and res.accepted_by == "lenient", res.message
    assert "the guard lenient accepts (lenient: accepted 20 of 40" in res.message
    assert read_checkpoint(out)["extra"]["adaptation"]["accepted_by"] == "lenient"


def test_a_source_with_fewer_held_out_frames_than_the_guard_needs_is_refused(bag, planted):
    planted(GuardRule("three", "confirmed", min_held_out=3, runs=40, accepted=20, correct=20))
    frames = read_source(bag.path, D)  # 6 frames, 1 held out at --holdout 0.2
    with pytest.raises(AdaptError, match="1 held-out frame.* the guard decides on at least 3"):
        adapt(frames, AdaptConfig(out="never.pt", cache_dir=None, **FAST))


def test_guard_rules_decide_on_every_held_out_frame_and_their_measurement():
    start = [{"confirmed": 80.0, "photo": 0.20}, {"confirmed": 70.0, "photo": 0.30}]
    after = [{"confirmed": 82.0, "photo": 0.25}, {"confirmed": 69.5, "photo": 0.20}]
    mean = GuardRule("m", "confirmed")
    assert mean.gains(start, after) == pytest.approx([2.0, -0.5]) and mean.accepts(start, after)
    assert not GuardRule("e", "confirmed", every_frame=True).accepts(start, after)
    assert not GuardRule("m1", "confirmed", margin=1.0).accepts(start, after)  # mean gain 0.75
    assert GuardRule("p", "photo").gains(start, after) == pytest.approx([-0.05, 0.10])
    assert not GuardRule("n", "confirmed", min_held_out=3).accepts(start, after)
    # trust needs the precision over enough accepted runs
    assert GuardRule("t", "photo", runs=40, accepted=20, correct=19).trusted  # 95 %
    assert not GuardRule("u", "photo", runs=40, accepted=20, correct=18).trusted  # 90 %
    assert not GuardRule("v", "photo", runs=40, accepted=5, correct=5).trusted  # too few
    with pytest.raises(ValueError, match="unknown score 'sharpness'"):
        GuardRule("x", "sharpness")


def test_interrupted_run_resumes_to_the_same_weights(bag, tmp_path):
    frames = read_source(bag.path, D)
    common = dict(max_steps=12, cache_dir=str(tmp_path / "cache"), force=True, **FAST)
    ref = adapt(frames, AdaptConfig(out=str(tmp_path / "ref.pt"), **common))
    out = tmp_path / "cut.pt"

    def interrupt(step):
        if step == 8:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        adapt(frames, AdaptConfig(out=str(out), **common), on_step=interrupt)
    assert not out.exists()
    saved = read_checkpoint(resume_path(out))["extra"]
    assert saved["step"] == 5
    with pytest.raises(AdaptError, match="--resume"):
        adapt(frames, AdaptConfig(out=str(out), **common))  # refuses to start over silently
    res = adapt(frames, AdaptConfig(out=str(out), resume=True, **common))
    assert res.steps == 12 and res.written and ref.written
    a, b = read_checkpoint(out), read_checkpoint(tmp_path / "ref.pt")
    for k, v in b["state_dict"].items():
        assert torch.equal(a["state_dict"][k], v), k
    assert not resume_path(out).exists()


def _write_folder(root: Path, n: int) -> list:
    cfg = SyntheticConfig(64, 96, max_disp=D, min_disp=2.0, n_objects=3)
    (root / "left").mkdir(parents=True)
    (root / "right").mkdir()
    samples = []
    for i in range(n):
        s = make_pair(cfg, 70 + i)
        cv2.imwrite(str(root / "left" / f"{i:03d}.png"), s.left)
        cv2.imwrite(str(root / "right" / f"{i:03d}.png"), s.right)
        samples.append(s)
    return samples


def test_folder_source_reads_same_named_pairs(tmp_path):
    samples = _write_folder(tmp_path / "src", 3)
    (tmp_path / "src" / "left" / "only_left.png").write_bytes(
        (tmp_path / "src" / "left" / "000.png").read_bytes()
    )
    frames = read_source(tmp_path / "src", D)
    assert [f.name for f in frames] == ["000.png", "001.png", "002.png"]
    assert np.array_equal(frames[1].left, samples[1].left)


@pytest.mark.parametrize(
    "make, expect",
    [
        (lambda p: p.mkdir(), "neither a folder"),
        (lambda p: (p / "left").mkdir(parents=True) or (p / "right").mkdir(), "no image"),
        (lambda p: None, "does not exist"),
    ],
)
def test_unusable_source_fails_in_one_line_and_writes_nothing(tmp_path, capsys, make, expect):
    src = tmp_path / "src"
    make(src)
    out = tmp_path / "out.pt"
    assert main([str(src), "--out", str(out), "--cache-dir", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("stereowide-adapt: error:") and expect in err and "\n" not in err
    assert not out.exists() and not (tmp_path / "c").exists()


def test_hostile_images_and_flags_fail_cleanly(tmp_path, capsys):
    _write_folder(tmp_path / "src", 2)
    (tmp_path / "src" / "left" / "001.png").write_bytes(b"\x89PNG\r\n\x1a\n not a png")
    cases = [
        ([], "cannot decode"),
        (["--minutes", "0"], "--minutes"),
        (["--batch", "6"], "multiple of --strip"),
        (["--confidence", "2"], "--confidence"),
        (["--max-disparity", "0"], "--max-disparity"),
        (["--weights", str(tmp_path / "src" / "left" / "000.png")], "cannot load weights"),
    ]
    for flags, expect in cases:
        out = tmp_path / "out.pt"
        rc = main([str(tmp_path / "src"), "--out", str(out), "--no-progress", *flags])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and expect in err and "\n" not in err, (flags, err)
        assert not out.exists() and not resume_path(out).exists()
    out = tmp_path / "exists.pt"
    out.write_bytes(b"x")
    assert main([str(tmp_path / "src"), "--out", str(out)]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    assert out.read_bytes() == b"x"


def test_one_frame_source_is_refused(tmp_path):
    _write_folder(tmp_path / "src", 1)
    with pytest.raises(AdaptError, match="at least 2"):
        adapt(read_source(tmp_path / "src", D), AdaptConfig(out=str(tmp_path / "o.pt")))
    assert not (tmp_path / "o.pt").exists()


def test_bag_without_the_topic_is_refused(bag):
    from stereowide_ros.bag.io import BagTopics

    with pytest.raises(SourceError, match="not found"):
        read_source(bag.path, D, topics=BagTopics(left_image="/nope"))


def test_held_out_frames_are_spread_and_leave_frames_to_adapt_on():
    assert split_frames(6, 0.2, 8) == [3]
    assert split_frames(10, 0.2, 8) == [2, 7]
    assert split_frames(2, 0.9, 8) == [1]
    assert len(split_frames(100, 0.2, 8)) == 8


def test_window_residual_equals_its_reference_and_scores_the_right_disparity():
    s = make_pair(SyntheticConfig(24, 40, max_disp=8.0, min_disp=1.0, n_objects=2), 5)
    rng = np.random.default_rng(0)
    d = s.disparity.copy()
    d[rng.random(d.shape) < 0.2] = np.nan
    d[0, :] = 30.0  # windows reaching past the right image's border
    fast, ref = window_residual(s.left, s.right, d), window_residual_reference(s.left, s.right, d)
    assert np.array_equal(np.isnan(fast), np.isnan(ref))
    ok = np.isfinite(ref)
    np.testing.assert_allclose(fast[ok], ref[ok], rtol=1e-5, atol=1e-6)
    good = frame_score(s.left, s.right, s.disparity)
    wrong = frame_score(s.left, s.right, np.full_like(s.disparity, 4.0))
    assert good["confirmed"] > wrong["confirmed"] + 20, (good, wrong)

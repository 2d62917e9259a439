"""The calibrated confidence (model/trust.py, training/trust.py): its cues as pure functions,
the logistic fit, the JSON beside the weights, and the matcher's use of it."""

import json
from pathlib import Path

import numpy as np
import pytest

from stereowide_ros import ReadoutConfig, StereoMatcher
from stereowide_ros.data.synthetic import SyntheticConfig, make_pair
from stereowide_ros.model import trust
from stereowide_ros.model.trust import (
    INPUTS,
    TrustModel,
    design,
    load_trust,
    sidecar,
    trust_inputs,
)
from stereowide_ros.training.trust import fit_logistic, fit_trust, ranking_check

WEIGHTS = Path(trust.__file__).resolve().parents[1] / "weights"


def _cues(h=20, w=30):
    rng = np.random.default_rng(0)
    soft = rng.random((h, w)).astype(np.float32)
    peak = np.maximum(soft, rng.random((h, w)).astype(np.float32))
    index = np.full((h, w), 7, np.int32)
    gray = np.full((h, w), 100, np.uint8)
    kept = np.ones((h, w), bool)
    return soft, peak, index, gray, kept


def _images(gray, index):
    """(right image, disparities) a flat left image matches exactly at ``index``."""
    return gray.copy(), index.astype(np.float32)


def test_cues_are_what_they_say():
    soft, peak, index, gray, kept = _cues()
    index[:, 15:] = 12  # a disparity step
    gray[:5, :5] = 255  # a saturated corner
    gray[10:, 20:] = np.arange(10, dtype=np.uint8)[None, :] * 20  # a horizontal ramp
    kept[10, 3] = False  # one pixel SGM did not keep
    c = trust_inputs(soft, peak, index, gray, 16, kept, *_images(gray, index))
    assert c.shape == (len(INPUTS), 20, 30) and c.dtype == np.float32
    by = dict(zip(INPUTS, c))
    assert np.array_equal(by["softmax"], soft) and np.array_equal(by["peak"], peak)
    assert by["spread"][:, 2:10].max() == 0 and by["spread"][:, 14:16].min() > 2
    assert by["texture"][12:, 2:12].max() < 1e-3 < by["texture"][12:, 23:27].min()
    assert by["saturated"][1, 1] == 1.0 and by["saturated"][15, 10] == 0.0
    assert by["from_bottom"][-1].max() == 0 and by["from_top"][0].max() == 0
    assert by["from_bottom"][0, 0] == 19
    assert np.allclose(by["d_rel"][:, 0], 7 / 16) and np.allclose(by["x_rel"][0, 16], 1.0)
    # px to the hole: 0 on it, 1 beside it, 5 five columns away; the share of holes around
    # (31 x 31 window, mirrored at the border) nonzero near it only
    dist = by["hole_dist"]
    assert dist[10, 3] == 0 and dist[10, 4] == pytest.approx(1.0) and dist[10, 8] == 5.0
    assert dist[10, 29] == pytest.approx(26.0) and dist[0, 3] == pytest.approx(10.0)
    assert dist[0, 0] == pytest.approx(np.hypot(10, 3)) and dist.max() <= trust.HOLE_DIST_CAP
    assert by["holes_around"][10, 3] > 0 and by["holes_around"][10, 29] == 0
    # narrower than SGBM's search (32 columns): SGBM finds nothing, which is no agreement;
    # where the shifted right image (the same flat grey) is the left one, no residual
    assert (by["sgbm_has"] == 0).all() and (by["sgbm_diff"] == trust.AGREE_CAP).all()
    assert by["photo"][7, 12:18].max() == 0 and by["photo"][1, 8] > 0
    # a frame SGM kept whole: as far from a hole as the cues go, none around
    whole = dict(
        zip(
            INPUTS,
            trust_inputs(soft, peak, index, gray, 16, np.ones_like(kept), *_images(gray, index)),
        )
    )
    assert (whole["hole_dist"] == trust.HOLE_DIST_CAP).all() and whole["holes_around"].max() == 0
    with pytest.raises(ValueError, match="shapes differ"):
        trust_inputs(soft[:-1], peak, index, gray, 16, kept, *_images(gray, index))
    with pytest.raises(ValueError, match="kept"):
        trust_inputs(soft, peak, index, gray, 16, kept[:, :-1], *_images(gray, index))
    soft[0, 0] = np.nan
    assert np.isfinite(
        trust_inputs(soft, peak, index, gray, 16, kept, *_images(gray, index))
    ).all()


def _hole_dist_reference(kept: np.ndarray) -> np.ndarray:
    """The distance to the nearest hole by brute force over every hole, in integers."""
    hy, hx = np.nonzero(~kept)
    yy, xx = np.indices(kept.shape)
    sq = ((yy[..., None] - hy) ** 2 + (xx[..., None] - hx) ** 2).min(-1)
    return np.minimum(np.sqrt(sq.astype(np.float32)), np.float32(trust.HOLE_DIST_CAP))


@pytest.mark.parametrize("threads", [1, 2])
def test_hole_distance_is_exact_on_any_thread_count(threads):
    """OpenCV's distance transform changes its last bits with its thread count (the node and a
    tool run on different counts and must publish the same confidences): the cue equals the
    brute-force integer distance exactly on both."""
    import cv2

    rng = np.random.default_rng(6)
    soft, peak, _, _, _ = _cues(90, 140)
    index = np.full((90, 140), 7, np.int32)
    gray = np.full((90, 140), 100, np.uint8)
    kept = rng.random((90, 140)) > 0.03
    kept[:, 100:] = True  # far from every hole: up to the cap
    before = cv2.getNumThreads()
    cv2.setNumThreads(threads)
    try:
        c = trust_inputs(soft, peak, index, gray, 16, kept, *_images(gray, index))
    finally:
        cv2.setNumThreads(before)
    got = c[INPUTS.index("hole_dist")]
    assert np.array_equal(got, _hole_dist_reference(kept))


def _textured_pair(h=60, w=120, shift=8, seed=7):
    """A random-texture left image and its right view: the scene at constant disparity."""
    rng = np.random.default_rng(seed)
    wide = rng.integers(0, 256, (h, w + shift), dtype=np.uint8)
    import cv2

    wide = cv2.GaussianBlur(wide, (3, 3), 0.8)
    return np.ascontiguousarray(wide[:, :w]), np.ascontiguousarray(wide[:, shift:])


def test_sgbm_agreement_says_where_sgbm_finds_the_same_disparity():
    left, right = _textured_pair(shift=8)
    on = np.full(left.shape, 8.0, np.float32)
    diff, has = trust.second_opinion(left, right, on, 16)
    inside = (slice(5, -5), slice(40, -5))  # past SGBM's unsearchable left band (its D)
    assert has[inside].mean() > 0.95 and np.median(diff[inside][has[inside] > 0]) <= 0.5
    off = trust.second_opinion(left, right, on + 12, 16)[0]
    assert np.median(off[inside][has[inside] > 0]) >= 11.0
    # where SGBM finds nothing (its left band of 32 columns) the cue is no agreement at all
    assert (has[:, :32] == 0).all() and (diff[:, :32] == trust.AGREE_CAP).all()


@pytest.mark.parametrize("threads", [1, 2])
def test_sgbm_agreement_does_not_depend_on_the_thread_count(threads):
    import cv2

    left, right = _textured_pair(h=90, w=160, shift=5, seed=9)
    d = np.full(left.shape, 5.0, np.float32)
    want = trust.second_opinion(left, right, d, 32)
    before = cv2.getNumThreads()
    cv2.setNumThreads(threads)
    try:
        got = trust.second_opinion(left, right, d, 32)
    finally:
        cv2.setNumThreads(before)
    assert all(np.array_equal(a, b) for a, b in zip(got, want))


@pytest.mark.parametrize("threads", [1, 2, 5])
def test_photometric_residual_does_not_depend_on_the_thread_count(threads):
    """Its box filter sums non-integer values (unlike every other cue's): the node and an offline
    tool on other thread counts must still get the same bits."""
    import cv2

    rng = np.random.default_rng(10)
    left, right = _textured_pair(h=200, w=300, shift=9, seed=10)
    disp = (rng.random(left.shape) * 30).astype(np.float32)
    want = trust.photometric_residual(left, right, disp)
    before = cv2.getNumThreads()
    cv2.setNumThreads(threads)
    try:
        got = trust.photometric_residual(left, right, disp)
    finally:
        cv2.setNumThreads(before)
    assert np.array_equal(got, want)


def _photo_reference(left, right, disp):
    """The residual one pixel at a time (float64), then the window mean mirrored at the border
    (OpenCV's default border, numpy's "reflect")."""
    h, w = left.shape
    res = np.zeros((h, w))
    for y in range(h):
        for x in range(w):
            xs = min(max(x - float(disp[y, x]), 0.0), w - 1.0)
            x0 = int(np.floor(xs))
            x1 = min(x0 + 1, w - 1)
            f = xs - x0
            res[y, x] = abs(float(left[y, x]) - (right[y, x0] * (1 - f) + right[y, x1] * f))
    k, r = trust.PHOTO_WINDOW, trust.PHOTO_WINDOW // 2
    padded = np.pad(res, r, mode="reflect")
    return np.array([[padded[y : y + k, x : x + k].mean() for x in range(w)] for y in range(h)])


def test_photometric_residual_is_that_of_the_reference():
    rng = np.random.default_rng(8)
    left, right = _textured_pair(h=14, w=23, shift=3, seed=8)
    disp = (3 + rng.normal(0, 1.5, left.shape)).astype(np.float32)
    disp[0, :4] = 30.0  # off the right image: clamped to its first column
    got = trust.photometric_residual(left, right, disp)
    assert got.dtype == np.float32 and got.shape == left.shape
    assert np.allclose(got, _photo_reference(left, right, disp), atol=1e-3)
    # the true shift reproduces the left image; a wrong one does not
    exact = trust.photometric_residual(left, right, np.full(left.shape, 3.0, np.float32))
    wrong = trust.photometric_residual(left, right, np.full(left.shape, 7.0, np.float32))
    assert exact[:, 5:].max() < 1e-3 and wrong[:, 10:].mean() > 10


def _neutral(n=6000):
    """(raw cues (len(INPUTS), n), the same by name) that say nothing: a middling softmax, far
    from every border and hole, no SGBM opinion, no residual; a planted rule sets its own cue."""
    raw = np.zeros((len(INPUTS), n), np.float32)
    by = dict(zip(INPUTS, raw))
    by["softmax"][:] = by["peak"][:] = 0.5
    by["from_bottom"][:], by["from_top"][:], by["x_rel"][:] = 50, 50, 2
    by["hole_dist"][:], by["sgbm_diff"][:] = trust.HOLE_DIST_CAP, trust.AGREE_CAP
    return raw, by


def test_pixels_sgbm_disputes_are_given_less_confidence():
    """A planted rule only the independent cues can see (wrong where SGBM disagrees and the
    images do not match): the fit gives such pixels a much lower probability."""
    rng = np.random.default_rng(5)
    frames = []
    for _ in range(3):
        raw, by = _neutral()
        by["sgbm_has"][:] = 1
        by["sgbm_diff"][:] = rng.choice([0.0, 0.5, 8.0, 20.0], 6000)
        by["photo"][:] = np.where(by["sgbm_diff"] > 3, 30.0, 2.0) + rng.random(6000)
        right = (by["sgbm_diff"] <= 3) | (rng.random(6000) < 0.1)
        frames.append((raw, right))
    model = fit_trust(frames, {"what": "test"})
    raw = frames[0][0][:, :2].copy()
    by = dict(zip(INPUTS, raw))
    by["sgbm_diff"][:], by["photo"][:] = (0.0, 20.0), (2.0, 30.0)
    agree, dispute = model.probability(raw[:, None, :])[0]
    assert dispute < 0.3 < 0.9 < agree


def test_wrong_pixels_near_holes_are_given_less_confidence():
    """A planted rule the hole cues alone can see (wrong within 2 px of a hole, else right):
    the fit gives pixels beside holes a much lower probability than pixels far from any."""
    rng = np.random.default_rng(4)
    frames = []
    for _ in range(3):
        raw, by = _neutral()
        by["hole_dist"][:] = rng.integers(1, 40, 6000)
        by["holes_around"][:] = np.where(by["hole_dist"] < 10, 0.2, 0.0)
        right = (by["hole_dist"] > 2) | (rng.random(6000) < 0.1)
        frames.append((raw, right))
    model = fit_trust(frames, {"what": "test"})
    raw = frames[0][0].copy()
    by = dict(zip(INPUTS, raw))
    by["hole_dist"][:2], by["holes_around"][:2] = (1, 30), (0.2, 0.0)
    near, far = model.probability(raw[:, None, :2])[0]
    assert near < 0.3 < 0.9 < far


def test_fit_logistic_recovers_a_known_model():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(20000, 3)) * [1.0, 3.0, 0.5] + [0.0, 2.0, -1.0]
    X = np.c_[X, np.ones(len(X))]  # a constant column: no weight, no failure
    logit = 0.5 + 2.0 * X[:, 0] - 0.7 * X[:, 1] + 1.5 * X[:, 2]
    y = (rng.random(len(X)) < 1 / (1 + np.exp(-logit))).astype(float)
    coef, b = fit_logistic(X, y, l2=0.0)
    assert np.allclose(coef[:3], [2.0, -0.7, 1.5], atol=0.12), coef
    assert abs(b - 0.5) < 0.15 and coef[3] == 0.0


def test_the_model_predicts_what_was_fitted_and_round_trips():
    """A planted rule (right where the softmax is high and the disparities smooth): the fitted
    model separates it, its probabilities track the share right, JSON keeps it exactly."""
    rng = np.random.default_rng(2)
    frames = []
    for _ in range(3):
        raw = np.zeros((len(INPUTS), 6000), np.float32)
        raw[0] = rng.random(6000)  # softmax
        raw[1] = np.maximum(raw[0], rng.random(6000))
        raw[2] = rng.exponential(1.0, 6000)  # spread
        raw[3] = rng.exponential(5.0, 6000)
        raw[4] = rng.random(6000)
        raw[6], raw[7], raw[8] = 50, 50, 2
        p = 1 / (1 + np.exp(-(6 * raw[0] - 2 * raw[2])))
        frames.append((raw, rng.random(6000) < p))
    model = fit_trust(frames, {"what": "test"})
    raw = np.concatenate([f[0] for f in frames], 1)
    right = np.concatenate([f[1] for f in frames])
    prob = model.probability(raw[:, None, :])[0]
    assert ((prob >= 0) & (prob <= 1)).all()
    hi, lo = prob > 0.8, prob < 0.3
    assert right[hi].mean() > 0.8 and right[lo].mean() < 0.35
    # the term-by-term prediction equals the design matrix's
    names, X = design(raw)
    w = np.array([model.coef.get(n, 0.0) for n in names])
    for name in trust.BINS:
        for k in range(1, len(trust.BINS[name])):
            w[names.index(f"{name}_bin{k}")] = model.bins[name][k]
    assert np.allclose(prob, 1 / (1 + np.exp(-(X @ w + model.bias))), atol=1e-5)
    again = TrustModel.from_json(model.to_json())
    assert np.array_equal(again.probability(raw[:, None, :]), model.probability(raw[:, None, :]))


def test_a_bad_trust_file_is_refused_with_its_name(tmp_path):
    f = tmp_path / "w.trust.json"
    f.write_text("{not json")
    with pytest.raises(ValueError, match="w.trust.json: not a trust model"):
        TrustModel.from_json(f.read_text(), str(f))
    good = json.loads(load_trust(WEIGHTS / "s7_learned.pt").to_json())
    good["coef"]["moon_phase"] = 1.0
    with pytest.raises(ValueError, match="unknown terms"):
        TrustModel.from_json(json.dumps(good), "x")


def test_a_model_fitted_before_the_mask_cues_predicts_what_it_did():
    """A user's trust JSON from before the hole cues has no weights for them: it loads, and its
    probabilities do not depend on SGM's mask."""
    old = json.loads(load_trust(WEIGHTS / "s7_learned.pt").to_json())
    for term in ("log_hole_dist", "near_hole", "holes_around", "sqrt_holes_around"):
        del old["coef"][term]
    for term in NEW_TERMS:
        del old["coef"][term]
    model = TrustModel.from_json(json.dumps(old), "old.trust.json")
    soft, peak, index, gray, kept = _cues()
    whole = trust_inputs(soft, peak, index, gray, 16, kept, *_images(gray, index))
    kept[::3, ::2] = False
    holey = trust_inputs(soft, peak, index, gray, 16, kept, *_images(gray, index))
    assert not np.array_equal(whole, holey)
    assert np.array_equal(model.probability(whole), model.probability(holey))


# the terms of the independent cues (SGBM's agreement, the photometric residual)
NEW_TERMS = (
    "sgbm_within_1",
    "sgbm_within_3",
    "sgbm_off",
    "log_sgbm_diff",
    "log_photo",
    "log_photo_sq",
)


def test_a_model_fitted_before_the_independent_cues_predicts_what_it_did():
    """A trust JSON from before SGBM's agreement and the photometric residual: it loads, and its
    probabilities do not depend on the right image."""
    old = json.loads(load_trust(WEIGHTS / "s7_learned.pt").to_json())
    for term in NEW_TERMS:
        del old["coef"][term]
    model = TrustModel.from_json(json.dumps(old), "old.trust.json")
    left, right = _textured_pair(h=40, w=80, shift=6)
    soft, peak, _, _, kept = _cues(40, 80)
    index = np.full(left.shape, 6, np.int32)
    d = index.astype(np.float32)
    good = trust_inputs(soft, peak, index, left, 16, kept, right, d)
    bad = trust_inputs(soft, peak, index, left, 16, kept, np.roll(right, 9, axis=1), d)
    assert not np.array_equal(good, bad)
    assert np.array_equal(model.probability(good), model.probability(bad))
    # the shipped model does read them
    shipped = load_trust(WEIGHTS / "s7_learned.pt")
    assert set(NEW_TERMS) <= set(shipped.coef)
    assert shipped.probability(bad)[:, 30:].mean() < shipped.probability(good)[:, 30:].mean()


def test_sidecar_names():
    assert sidecar("a/b/s7_learned.pt") == Path("a/b/s7_learned.trust.json")
    assert sidecar("a/b/weights.ckpt") == Path("a/b/weights.ckpt.trust.json")
    assert load_trust(WEIGHTS / "no_such.pt") is None


def test_the_matcher_publishes_the_calibrated_probability():
    s = make_pair(SyntheticConfig(height=96, width=160, max_disp=24, n_objects=4), seed=5)
    m = StereoMatcher.from_checkpoint()
    assert m.trust is not None and m.trust.meta["weights"] == "s7_learned.pt"
    m.record_trust_inputs = True
    rc = ReadoutConfig(refine="sgm", subpixel=True)
    r = m.compute(s.left, s.right, 32, rc)
    v = r.valid
    want = m.trust.probability(r.trust_inputs)
    assert np.allclose(r.confidence[v], want[v], atol=1e-6)
    assert not np.allclose(r.confidence[v], r.trust_inputs[0][v], atol=0.05)  # not the softmax
    assert (r.confidence[~v] == 0).all()
    # and the threshold is on it: the pixels below it become holes, nothing else changes
    cut = ReadoutConfig(refine="sgm", subpixel=True, confidence_threshold=0.9)
    r2 = m.compute(s.left, s.right, 32, cut)
    assert np.array_equal(r2.valid, v & (r.confidence >= 0.9))
    # weights without a fitted model keep the softmax
    m.trust = None
    r3 = m.compute(s.left, s.right, 32, rc)
    assert np.allclose(r3.confidence[r3.valid], r.trust_inputs[0][r3.valid], atol=1e-6)


def test_ranking_check_prefers_the_better_ranker():
    rng = np.random.default_rng(3)
    right = [rng.random(5000) < 0.8 for _ in range(3)]
    good = [r + 0.3 * rng.random(len(r)) for r in right]
    noise = [rng.random(len(r)) for r in right]
    g, n = ranking_check(good, right, [5000] * 3), ranking_check(noise, right, [5000] * 3)
    assert g[74] < n[74] - 5


def test_which_threshold_applies():
    """The calibrated threshold only where there is a calibrated confidence (a trust model and
    SGM); the softmax's elsewhere, so that weights without one never publish nothing."""
    from dataclasses import replace

    from stereowide_ros.pipeline.params import NodeParams, profile_defaults

    p = NodeParams()
    assert p.readout_config(True).confidence_threshold == p.confidence_threshold == 0.6
    assert p.readout_config(False).confidence_threshold == p.softmax_threshold == 0.05
    raw = replace(p, refine="none")
    assert raw.readout_config(True).confidence_threshold == 0.05
    assert profile_defaults("fast").threshold(False) == 0.05


def test_the_package_imports_without_opencv():
    """trust.py takes cv2 when it computes cues, not at import: OpenCV's pools and allocations at
    `import stereowide_ros` moved glibc's reuse of freed frames (test_memory.py flaked with it)."""
    import subprocess
    import sys

    code = "import sys, stereowide_ros, stereowide_ros.model.matcher; print('cv2' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False", out.stdout + out.stderr

"""Loaders against the real data in ../shared/data (spot values, GT ranges) and synthetic pairs."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from stereowide_ros.data.datasets import (
    DatasetError,
    decode_kitti_disparity,
    gt_consistency_mask,
    load_entry,
    load_split,
    read_pfm,
    read_split,
    write_pfm,
)
from stereowide_ros.data.patches import PatchConfig, PatchSampler, soft_targets
from stereowide_ros.data.synthetic import SyntheticConfig, make_pair

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _need_data():
    assert (DATA / "splits" / "train.txt").is_file(), f"shared data expected at {DATA}"


@pytest.mark.parametrize(
    "entry,shape,max_lo,max_hi,color",
    [
        ("kitti2015/000000", (375, 1242), 60, 70, True),
        ("kitti2012/000070", (376, 1241), 140, 150, False),
        ("middlebury/tsukuba", (288, 384), 13, 15.1, True),
        ("middlebury/Cloth3", (555, 626), 75, 85, True),
        ("eth3d/terrace", (434, 713), 15, 20, True),
        ("middlebury/Art", (370, 463), 60, 80, True),
        ("flyingthings3d/0006", (540, 960), 5, 400, True),
    ],
)
def test_real_loaders(entry, shape, max_lo, max_hi, color):
    _need_data()
    s = load_entry(DATA, entry)
    assert (
        s.left.shape[:2] == shape and s.right.shape == s.left.shape and s.disparity.shape == shape
    )
    assert (s.left.ndim == 3) == color
    assert max_lo <= s.max_gt <= max_hi
    v = s.disparity[s.valid]
    assert v.min() >= 0 and np.isnan(s.disparity[~s.valid]).all()


def test_kitti_spot_value_matches_raw_png():
    _need_data()
    raw = cv2.imread(
        str(DATA / "kitti2015" / "disp_occ_0" / "000001_10.png"), cv2.IMREAD_UNCHANGED
    )
    s = load_entry(DATA, "kitti2015/000001")
    y, x = np.argwhere(raw > 0)[100]
    assert s.disparity[y, x] == pytest.approx(raw[y, x] / 256.0)
    y0, x0 = np.argwhere(raw == 0)[0]
    assert np.isnan(s.disparity[y0, x0])
    assert s.nonocc is None  # no disp_noc_0 exists for these frames


def test_middlebury_scale_and_masks():
    _need_data()
    raw = cv2.imread(str(DATA / "middlebury" / "teddy" / "disp0.png"), cv2.IMREAD_UNCHANGED)
    s = load_entry(DATA, "middlebury/teddy")
    y, x = 200, 200
    assert raw[y, x] > 0 and s.disparity[y, x] == pytest.approx(raw[y, x] / 4.0)
    assert s.nonocc is not None and 0.8 < s.nonocc.mean() < 0.95
    assert not (s.nonocc & ~s.valid).any()
    # 2005/2006 scenes: non-occluded mask derived from the right-view GT
    r = load_entry(DATA, "middlebury/Reindeer")
    assert r.nonocc is not None and 0.7 < r.nonocc.mean() < 0.95


def test_split_files():
    _need_data()
    train = read_split(DATA / "splits" / "train.txt")
    val = read_split(DATA / "splits" / "val.txt")
    assert len(train) == 14 and len(val) == 6 and not set(train) & set(val)
    assert all(s.max_gt > 0 for s in load_split(DATA / "splits" / "val.txt"))
    assert all(s.max_gt > 0 for s in load_split(DATA / "splits" / "train.txt"))


def test_clear_errors(tmp_path):
    with pytest.raises(DatasetError, match="unknown dataset folder 'sceneflow'"):
        load_entry(tmp_path, "sceneflow/0001")
    with pytest.raises(DatasetError, match="missing image"):
        load_entry(tmp_path, "kitti2015/000000")
    with pytest.raises(DatasetError, match="split file not found"):
        read_split(tmp_path / "nope.txt")
    (tmp_path / "middlebury" / "mystery").mkdir(parents=True)
    for n in ("im0.png", "im1.png", "disp0.png"):
        cv2.imwrite(str(tmp_path / "middlebury" / "mystery" / n), np.zeros((4, 4), np.uint8))
    with pytest.raises(DatasetError, match="unknown GT scale"):
        load_entry(tmp_path, "middlebury/mystery")
    with pytest.raises(DatasetError, match="16-bit"):
        decode_kitti_disparity(np.zeros((3, 3), np.uint8))


def test_pfm_round_trip_and_invalid(tmp_path):
    d = np.arange(12, dtype=np.float32).reshape(3, 4)
    d[1, 2] = np.inf
    write_pfm(tmp_path / "d.pfm", d)
    back = read_pfm(tmp_path / "d.pfm")
    assert back[0, 3] == 3.0 and np.isinf(back[1, 2])  # rows are stored bottom-up: order restored
    (tmp_path / "bad.pfm").write_bytes(b"P6\n1 1\n")
    with pytest.raises(DatasetError, match="not a PFM"):
        read_pfm(tmp_path / "bad.pfm")


def test_synthetic_gt_is_exact():
    s = make_pair(SyntheticConfig(height=80, width=120, max_disp=20, noise=0.0), seed=3)
    h, w = s.disparity.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    m = s.nonocc & (xs - s.disparity > 2)
    err = {}
    for off in (0.0, 1.0, 3.0):
        warp = cv2.remap(s.right.astype(np.float32), xs - s.disparity - off, ys, cv2.INTER_LINEAR)
        # the right view has its own gain/offset: compare after normalising both
        a, b = s.left[m].astype(np.float32), warp[m]
        err[off] = np.abs((a - a.mean()) / a.std() - (b - b.mean()) / b.std()).mean()
    assert err[0.0] < 0.5 * err[1.0] < err[3.0]
    assert 0.5 < s.nonocc.mean() < 1.0 and 2 <= s.max_gt <= 20
    assert gt_consistency_mask(s.disparity, s.disparity).shape == (h, w)


def test_patch_sampler_geometry():
    s = make_pair(SyntheticConfig(height=60, width=100, max_disp=12), seed=1)
    cfg = PatchConfig(patch=10, max_disp=16, context=4, pixels_per_patch=8, augment=False)
    b = PatchSampler([s], cfg, seed=0).sample(4)
    assert b.left.shape == (4, 1, 18, 18) and b.right.shape == (4, 1, 18, 34)
    assert len(b.bi) <= 32 and (b.disparity <= 16).all()
    # each target's left crop pixel is the image pixel, and right crop column xi + D - d holds the
    # right image at x - d (the correlation's offset = D convention)
    from stereowide_ros.data.patches import normalized_gray

    left, right = normalized_gray(s.left), normalized_gray(s.right)
    for k in range(len(b.bi)):
        bb, yy, xx = int(b.bi[k]), int(b.yi[k]), int(b.xi[k])
        y, x, d = int(b.y_image[k]), int(b.x_image[k]), int(round(float(b.disparity[k])))
        assert b.left[bb, 0, yy, xx] == pytest.approx(left[y, x])
        if x - d >= 0:
            assert b.right[bb, 0, yy, xx + 16 - d] == pytest.approx(right[y, x - d])
    t = soft_targets(b.disparity, 17)
    import torch

    assert torch.allclose(t.sum(1), torch.ones(len(t))) and bool((t >= 0).all())
    assert (t.argmax(1) == b.disparity.round().long()).all()


# ---- sampler: strips, scale / jitter augmentation, hard pixels, frame weights -------------------
import torch  # noqa: E402


def _frame(h, w, d, seed=0, name="f"):
    """Random texture; the right view is the left shifted by the constant integer disparity d."""
    from stereowide_ros.data.datasets import StereoSample

    rng = np.random.default_rng(seed)
    big = cv2.GaussianBlur(rng.uniform(0, 255, (h, w + d)).astype(np.float32), (0, 0), 1.0)
    left, right = big[:, :w].copy(), big[:, d:].copy()  # left(x) = big(x) = right(x - d)
    return StereoSample(name, left, right, np.full((h, w), float(d), np.float32), None)


def test_strip_crops_hold_several_patches_with_consistent_geometry():
    s = _frame(60, 200, 6)
    cfg = PatchConfig(patch=10, max_disp=16, context=4, pixels_per_patch=8, augment=False, strip=3)
    b = PatchSampler([s], cfg, seed=0).sample(4)
    assert b.left.shape == (4, 1, 18, 38) and b.right.shape == (4, 1, 18, 54)
    from stereowide_ros.data.patches import normalized_gray

    left, right = normalized_gray(s.left), normalized_gray(s.right)
    per_patch = {}
    for k in range(len(b.bi)):
        bb, yy, xx = int(b.bi[k]), int(b.yi[k]), int(b.xi[k])
        y, x, d = int(b.y_image[k]), int(b.x_image[k]), int(round(float(b.disparity[k])))
        assert b.left[bb, 0, yy, xx] == pytest.approx(left[y, x])
        if x - d >= 0:
            assert b.right[bb, 0, yy, xx + 16 - d] == pytest.approx(right[y, x - d])
        per_patch.setdefault((bb, (xx - 4) // 10), 0)
        per_patch[(bb, (xx - 4) // 10)] += 1
    assert all(v <= 8 for v in per_patch.values())
    assert {p for _, p in per_patch} == {0, 1, 2}  # every patch of the strip gets loss pixels


@pytest.mark.parametrize("scale", [0.5, 0.8, 1.2])
def test_scale_augmentation_scales_gt_disparity_and_keeps_the_match(scale):
    d = 8
    s = _frame(120, 300, d, seed=2)
    cfg = PatchConfig(
        patch=10,
        max_disp=32,
        context=4,
        pixels_per_patch=16,
        augment=True,
        scale=(scale, scale),
        photometric="none",
    )
    b = PatchSampler([s], cfg, seed=1).sample(8)
    # GT disparities are scaled by the factor (the frame's are all 8)
    assert torch.allclose(b.disparity, torch.full_like(b.disparity, d * scale))
    # and the right crop matches the left one at the scaled disparity: left(x') = right(x' - s d)
    # (bilinear resampling of both views through the same map: exact up to rounding for x - d >= 0)
    errs, errs_wrong = [], []
    for k in range(len(b.bi)):
        bb, yy, xx = int(b.bi[k]), int(b.yi[k]), int(b.xi[k])
        if int(b.x_image[k]) - d * scale < 2:
            continue
        col = xx + 32 - d * scale
        lo = int(np.floor(col))
        f = col - lo
        r = (1 - f) * float(b.right[bb, 0, yy, lo]) + f * float(b.right[bb, 0, yy, lo + 1])
        errs.append(abs(float(b.left[bb, 0, yy, xx]) - r))
        errs_wrong.append(
            abs(float(b.left[bb, 0, yy, xx]) - float(b.right[bb, 0, yy, xx + 32 - d]))
        )
    # cv2 interpolates with 1/32 px weights: ~1e-3; a fractional shift re-interpolates (smooth
    # texture)
    tol = 1e-2 if float(d * scale).is_integer() else 0.15
    assert errs and np.median(errs) < tol and np.median(errs) < 0.3 * np.median(errs_wrong)


def test_vertical_jitter_moves_right_rows_within_the_bound():
    from stereowide_ros.data.datasets import StereoSample

    h, w = 80, 200
    ramp = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, 1)  # value = row
    s = StereoSample("ramp", ramp, ramp.copy(), np.zeros((h, w), np.float32), None)
    from stereowide_ros.data.patches import normalized_gray

    g = normalized_gray(ramp)
    per_row = float(g[1, 0] - g[0, 0])
    for jitter in (0.0, 0.5):
        cfg = PatchConfig(
            patch=10,
            max_disp=16,
            context=4,
            pixels_per_patch=8,
            augment=True,
            v_jitter=max(jitter, 1e-9),
            photometric="none",
        )
        b = PatchSampler([s], cfg, seed=4).sample(32)
        # compare the patch area of crops whose rows are all at least 2 rows inside the image (the
        # jittered right rows then interpolate image rows, not the zero border)
        lp, rp = b.left[:, 0, 4:14, 4:14], b.right[:, 0, 4:14, 20:30]
        inside = ((lp > g[2, 0]) & (lp < g[h - 3, 0])).all(-1).all(-1)
        assert int(inside.sum()) > 10
        shift = ((rp - lp)[inside] / per_row).abs()
        assert float(shift.max()) <= jitter + 1e-4
        if jitter:
            assert float(shift.max()) > 0.1 * jitter  # it does move


def test_hard_sampling_reaches_left_border_and_textureless_pixels():
    s = _frame(80, 600, 4, seed=3)
    s.left[:, 300:450] = 128.0  # a textureless band
    s.right[:, 296:446] = 128.0
    frac = {}
    for hard in (0.0, 1.0):
        cfg = PatchConfig(
            patch=10,
            max_disp=32,
            context=4,
            pixels_per_patch=16,
            augment=False,
            hard_fraction=hard,
        )
        sp = PatchSampler([s], cfg, seed=0)
        xs = np.concatenate([sp.sample(16).x_image.numpy() for _ in range(20)])
        frac[hard] = ((xs < 32).mean(), ((xs >= 300) & (xs < 450)).mean())
    assert frac[1.0][0] > 3 * frac[0.0][0] and frac[1.0][0] > 0.15  # x < D
    assert frac[1.0][1] > 1.2 * frac[0.0][1]  # textureless


def test_frame_weights_zero_never_sampled():
    a, b = _frame(40, 80, 3, name="kitti/a"), _frame(40, 80, 9, name="synthetic/b")
    cfg = PatchConfig(patch=10, max_disp=16, context=4, pixels_per_patch=8, augment=False)
    from stereowide_ros.training.train import frame_weights

    w = frame_weights([a.name, b.name], "synthetic=0")
    assert w == [1.0, 0.0]
    d = PatchSampler([a, b], cfg, seed=0, weights=w).sample(32).disparity
    assert (d == 3).all()
    d = PatchSampler([a, b], cfg, seed=0).sample(32).disparity
    assert (d == 3).any() and (d == 9).any()
    with pytest.raises(ValueError, match="bad frame weight"):
        frame_weights(["x"], "synthetic")

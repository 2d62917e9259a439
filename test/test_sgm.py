"""Semi-global matching (model/sgm.py): the C kernels against the numpy reference, bit for bit, and
what the regularisation is for (textureless regions, the left band, holes)."""

import numpy as np
import pytest

from stereowide_ros import ReadoutConfig, StereoMatcher
from stereowide_ros.data.synthetic import SyntheticConfig, make_pair
from stereowide_ros.model import sgm
from stereowide_ros.model.sgm import BEYOND, MISMATCH, OCCLUDED, VALID, SgmConfig


def _volume(rng, h, w, D, nan_frac=0.05):
    vol = (rng.normal(size=(h, w, D + 1)) * 5).astype(np.float32)
    vol[rng.random(vol.shape) < nan_frac] = np.nan
    vol[0, 0, :] = np.nan  # a pixel without any usable score
    vol[-1, -1, :] = np.inf  # and one of +inf: not finite either
    return vol


CASES = [  # (H, W, D, paths, P2 gradient)
    (7, 9, 4, 4, 0.0),
    (13, 17, 1, 8, 0.0),  # D = 1: every d is an edge of the disparity axis
    (20, 31, 12, 8, 3.0),  # adaptive P2
    (5, 40, 30, 4, 1.0),  # D close to W: most pixels are in the left band
    (1, 1, 3, 8, 0.0),  # a single pixel
    (9, 3, 6, 8, 0.5),  # taller than wide, D > W
    (6, 70, 40, 4, 2.0),  # D + 1 = 41: full vectors and a tail in every variant's loops
]


@pytest.mark.parametrize("h,w,D,paths,grad", CASES)
def test_kernels_match_the_reference(h, w, D, paths, grad, sgm_variant):
    rng = np.random.default_rng(h * 1000 + w * 10 + D)
    vol = _volume(rng, h, w, D)
    gray = rng.integers(0, 256, (h, w)).astype(np.uint8)
    cfg = SgmConfig(p1=1.5, p2=9.0, paths=paths, p2_gradient=grad, cost_cap=6.0)
    assert sgm.library() is not None, "the SGM kernels must build here (gcc is present)"
    c_ref, b_ref = sgm.costs_reference(vol, cfg.cost_cap)
    c, b = sgm.costs(vol, cfg.cost_cap)
    assert np.array_equal(c, c_ref) and np.array_equal(b, b_ref, equal_nan=True)
    assert np.isnan(b[0, 0]) and (c[0, 0] == c.max()).all()
    S_ref = sgm.aggregate_reference(c_ref, gray, cfg)
    S = sgm.aggregate(c_ref, gray, cfg)
    assert np.array_equal(S, S_ref)
    for got, want in zip(sgm.readout_native(S_ref), sgm.readout_reference(S_ref)):
        assert np.array_equal(got, want)
    dl, _, dr = sgm.readout_reference(S_ref)
    assert np.array_equal(
        sgm.occlusion_kind(dl, dr, 1.0, D), sgm.occlusion_kind_reference(dl, dr, 1.0, D)
    )
    for subpixel in (False, True):
        fast = sgm.regularise(vol, gray, cfg, subpixel=subpixel, lr_check=True)
        ref = sgm.regularise(vol, gray, cfg, subpixel=subpixel, lr_check=True, reference=True)
        for name in ("disparity", "valid", "filled", "kind", "index"):
            assert np.array_equal(getattr(fast, name), getattr(ref, name)), name
        # the log-sum-exp comes from the costs pass fused into the first vertical pass
        np.testing.assert_allclose(fast.lse, ref.lse, rtol=1e-5, atol=1e-5, equal_nan=True)


@pytest.mark.parametrize("h,w,D,paths,grad", CASES)
def test_costs_pass_gives_the_softmax_normaliser(h, w, D, paths, grad, sgm_variant):
    """The log-sum-exp the confidence divides by comes from the costs pass: as the reference,
    NaN where the reference is, and (finite volumes) as the raw readout's masked logsumexp."""
    import torch

    from stereowide_ros.model.readout import mask_left_border

    rng = np.random.default_rng(h * 7 + w * 3 + D)
    for vol in (_volume(rng, h, w, D, nan_frac=0.02), _volume(rng, h, w, D, nan_frac=0.0)):
        c_ref, b_ref = sgm.costs_reference(vol, 6.0)
        c, b, lse = sgm.costs(vol, 6.0, with_lse=True)
        assert np.array_equal(c, c_ref) and np.array_equal(b, b_ref, equal_nan=True)
        want = sgm.logsumexp_reference(vol)
        assert np.array_equal(np.isnan(lse), np.isnan(want))
        np.testing.assert_allclose(lse, want, rtol=1e-5, atol=1e-5, equal_nan=True)
    finite = (rng.normal(size=(h, w, D + 1)) * 5).astype(np.float32)
    finite[rng.random(finite.shape) < 0.1] = -np.inf  # excluded, as exp(-inf) = 0
    finite[..., 0] = rng.normal(size=(h, w))  # d = 0 is always inside the image
    v4 = torch.from_numpy(finite).permute(2, 0, 1)[None]
    torch_lse = torch.logsumexp(mask_left_border(v4), 1)[0].numpy()
    _, _, lse = sgm.costs(finite, 6.0, with_lse=True)
    np.testing.assert_allclose(lse, torch_lse, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(sgm.logsumexp_reference(finite), torch_lse, rtol=1e-5, atol=1e-5)
    for v in (finite, _volume(rng, h, w, D, nan_frac=0.02)):  # the numpy fallback's torch form
        want = sgm.logsumexp_reference(v)
        got = sgm._logsumexp_torch(v)
        assert np.array_equal(np.isnan(got), np.isnan(want))
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5, equal_nan=True)


@pytest.mark.parametrize("shape", [(0, 5, 4), (3, 0, 4), (3, 5, 0), (5, 4)])
def test_regularise_refuses_an_empty_volume(shape):
    """A clear error, not a division by zero in the thread split (or a kernel indexing row -1)."""
    vol = np.zeros(shape, np.float32)
    with pytest.raises(ValueError, match="non-empty"):
        sgm.regularise(vol, np.zeros(shape[:2], np.uint8), SgmConfig())


def test_reference_recursion_by_hand():
    """One row, left-to-right only: L(x, d) = C(x, d) + min(L', L'(d -+ 1) + P1, min L' + P2) - min
    L'."""
    cost = np.array([[[0, 5, 9], [7, 0, 7], [9, 9, 0]]], dtype=np.uint16)  # (1, 3, 3)
    L = sgm.aggregate_direction_reference(cost, np.zeros((1, 3), np.uint8), 0, 1, p1=2, p2=4, kq=0)
    # x = 0: L = C; x = 1: prev (0, 5, 9), min 0 -> (7 + 0, 0 + 2, 7 + 4); x = 2: prev (7, 2, 11),
    # min 2 -> (9 + 4 - 2, 9 + 2 - 2, 0 + 4 - 2)
    assert L[0].tolist() == [[0, 5, 9], [7, 2, 11], [11, 9, 2]]


def test_quantised_bounds_fit_uint16():
    cfg = SgmConfig(p1=sgm.MAX_P1, p2=sgm.MAX_P2, paths=8, cost_cap=sgm.MAX_CAP)
    cap, p1, p2, _ = cfg.quantised()
    assert 8 * (cap + p2) < 2**16
    # the worst case really reaches the bound without wrapping: alternating best disparities
    h, w, D = 3, 64, 7
    cost = np.full((h, w, D + 1), cap, dtype=np.uint16)
    cost[:, ::2, 0] = 0
    cost[:, 1::2, D] = 0
    S = sgm.aggregate(cost, np.zeros((h, w), np.uint8), cfg)
    assert np.array_equal(S, sgm.aggregate_reference(cost, np.zeros((h, w), np.uint8), cfg))


@pytest.mark.parametrize(
    "kw,match",
    [
        ({"paths": 6}, "paths must be 4 or 8"),
        ({"p1": 5.0, "p2": 2.0}, "must be >= p1"),
        ({"p2": 1e9}, "p2 must be in"),
        ({"cost_cap": float("nan")}, "cost_cap must be in"),
        ({"p1": -1.0}, "p1 must be in"),
    ],
)
def test_config_refuses_bad_values(kw, match):
    with pytest.raises(ValueError, match=match):
        SgmConfig(**kw)
    with pytest.raises(ValueError, match="unknown refine"):
        ReadoutConfig(refine="median")


def test_sgm_fixes_a_textureless_region():
    """Scores peaked at the true disparity 10 everywhere except a 20x20 textureless square whose
    scores are flat but for weak noise: the raw argmax is a random guess there, SGM carries the
    surrounding disparity in."""
    rng = np.random.default_rng(3)
    h, w, D, true_d = 40, 80, 16, 10
    d = np.arange(D + 1, dtype=np.float32)
    vol = np.broadcast_to(-np.abs(d - true_d) * 2.0, (h, w, D + 1)).copy()
    vol += rng.normal(scale=0.3, size=vol.shape).astype(np.float32)
    sq = (slice(10, 30), slice(40, 60))
    vol[sq] = rng.normal(scale=0.3, size=(20, 20, D + 1)).astype(np.float32)
    raw = np.where(d[None, None] <= np.arange(w)[None, :, None], vol, -np.inf).argmax(-1)
    assert (raw[sq] != true_d).mean() > 0.9
    r = sgm.regularise(vol, np.zeros((h, w), np.uint8), SgmConfig(), lr_check=True)
    assert (np.abs(r.disparity[sq] - true_d) <= 1).mean() > 0.95
    assert r.valid[sq].mean() > 0.9


def test_left_band_policy_and_fill():
    """Columns x < D that sit at d ~ x are pinned at the largest disparity they can see: the band
    is marked occluded and filled from the first trusted pixel to its right."""
    h, w, D, true_d = 6, 60, 20, 15
    d = np.arange(D + 1, dtype=np.float32)
    vol = np.broadcast_to(-np.abs(d - true_d), (h, w, D + 1)).copy()
    r = sgm.regularise(vol, np.zeros((h, w), np.uint8), SgmConfig(band_margin=6), lr_check=False)
    # x < 15 cannot reach d = 15: pinned at d = x up to x = 14; d >= x - 6 then holds up to the
    # band's end x = D - 1 = 19
    assert (r.kind[:, :20] == OCCLUDED).all() and (r.kind[:, 20:] == VALID).all()
    assert r.filled[:, :20].all() and (r.disparity == true_d).all()
    off = sgm.regularise(
        vol, np.zeros((h, w), np.uint8), SgmConfig(band_margin=-1), lr_check=False
    )
    assert off.valid.all() and (off.disparity[:, :15] == np.arange(15)).all()


@pytest.mark.parametrize("h,w,D,paths,grad", CASES[:3] + CASES[5:])
def test_the_range_guard_matches_the_reference(h, w, D, paths, grad, sgm_variant):
    """A volume searched past the published range (max_disparity < D): the C path and the
    reference agree, and every pixel whose match lies beyond it is BEYOND, invalid, unfilled."""
    rng = np.random.default_rng(h * 1000 + w * 10 + D + 7)
    vol = _volume(rng, h, w, D)
    gray = rng.integers(0, 256, (h, w)).astype(np.uint8)
    cfg = SgmConfig(p1=1.5, p2=9.0, paths=paths, p2_gradient=grad, cost_cap=6.0)
    published = D // 2
    fast = sgm.regularise(vol, gray, cfg, lr_check=True, max_disparity=published)
    ref = sgm.regularise(vol, gray, cfg, lr_check=True, reference=True, max_disparity=published)
    for name in ("disparity", "valid", "filled", "kind", "index"):
        assert np.array_equal(getattr(fast, name), getattr(ref, name)), name
    beyond = (fast.index > published) & np.isfinite(fast.best)
    assert (fast.kind[beyond] == BEYOND).all() and not (fast.valid | fast.filled)[beyond].any()
    assert (fast.kind == BEYOND).sum() == beyond.sum()


def test_beyond_pixels_are_neither_filled_nor_the_fill_value(sgm_variant):
    """An occluded run beside a BEYOND pixel takes the background of the usable pixels around
    both (BEYOND is a hole of the run, never its fill value); the BEYOND pixel stays a hole."""
    disp = np.array([[60.0, 0.0, 0.0], [9.0, 60.0, 0.0]], np.float32)
    kind = np.array([[BEYOND, OCCLUDED, OCCLUDED], [VALID, BEYOND, OCCLUDED]], np.uint8)
    out, filled = sgm.fill(disp, kind)
    ref, ref_f = sgm.fill_reference(disp, kind)
    assert np.array_equal(out, ref) and np.array_equal(filled, ref_f)
    # row 0: nothing usable beside the run: unfilled (not 60); row 1: the valid 9 on its left
    assert not filled[0].any() and filled[1, 2] and out[1, 2] == 9.0
    assert not filled[1, 1] and out[1, 1] == 60.0
    disp = np.array([[5.0, 60.0, 0.0, 0.0, 9.0, 9.0]], np.float32)
    kind = np.array([[VALID, BEYOND, OCCLUDED, OCCLUDED, VALID, VALID]], np.uint8)
    # a mismatch takes the median of valid neighbours only
    kind[0, 2:4] = MISMATCH
    out, filled = sgm.fill(disp, kind)
    ref, ref_f = sgm.fill_reference(disp, kind)
    assert np.array_equal(out, ref) and np.array_equal(filled, ref_f)
    assert (out[0, 2:4] != 60.0).all()


def test_mismatch_takes_the_median_of_16_directions():
    disp = np.full((9, 9), 4.0, np.float32)
    disp[:, 5:] = 8.0
    kind = np.zeros((9, 9), np.uint8)
    kind[4, 4] = MISMATCH
    out, filled = sgm.fill(disp, kind)
    ref, ref_f = sgm.fill_reference(disp, kind)
    assert np.array_equal(out, ref) and np.array_equal(filled, ref_f)
    # 16 rays from (4, 4): 5 reach columns >= 5 (8 px) ... lower median of 16 values
    vals = sorted([4.0] * 10 + [8.0] * 6)
    assert filled[4, 4] and out[4, 4] == vals[7]


@pytest.fixture(scope="module")
def shipped():
    from stereowide_ros import InferenceConfig

    return StereoMatcher.from_checkpoint(inference=InferenceConfig(use_compile=False))


def test_matcher_sgm_end_to_end(shipped):
    """Through StereoMatcher on a synthetic pair with the shipped weights: SGM makes fewer > 1 px
    errors than the raw argmax (measured 80 x 120: see the assertion's numbers in the failure
    message), filled pixels are invalid unless fill_holes, and their confidence is 0."""
    s = make_pair(SyntheticConfig(height=80, width=120, max_disp=20, n_objects=3), seed=11)
    raw = shipped.compute(s.left, s.right, 24, ReadoutConfig())
    reg = shipped.compute(s.left, s.right, 24, ReadoutConfig(refine="sgm", lr_check=True))
    m = np.isfinite(s.disparity)

    def err(r):
        return float(((np.abs(r.disparity - s.disparity) > 1) | ~r.valid)[m].mean())

    dense = shipped.compute(
        s.left,
        s.right,
        24,
        ReadoutConfig(refine="sgm", lr_check=True, sgm=SgmConfig(fill_holes=True)),
    )
    assert reg.filled is not None and reg.filled.any()
    assert not reg.valid[reg.filled].any() and dense.valid[reg.filled].all()
    assert (reg.confidence[reg.filled] == 0).all() and (reg.confidence[reg.valid] > 0).all()
    assert np.array_equal(dense.disparity[reg.valid], reg.disparity[reg.valid])
    e_raw, e_dense = err(raw), err(dense)
    assert e_dense < e_raw, (e_raw, e_dense)
    assert reg.delta_d == 1.0 and "readout_s" in reg.timings


def test_refine_none_is_the_raw_readout(shipped):
    """refine "none" (the default ReadoutConfig) takes the C peak path exactly as before SGM
    existed."""
    s = make_pair(SyntheticConfig(height=48, width=80, max_disp=12), seed=2)
    a = shipped.compute(s.left, s.right, 16, ReadoutConfig())
    b = shipped.compute(
        s.left, s.right, 16, ReadoutConfig(refine="none", sgm=SgmConfig(p1=3.0, p2=40.0))
    )
    assert a.filled is None and np.array_equal(a.disparity, b.disparity)
    assert np.array_equal(a.confidence, b.confidence)


def test_sgm_confidence_is_that_of_the_chosen_disparity(shipped):
    """Sub-pixel refinement moves the published disparity, not the disparity whose probability the
    softmax reports: without a trust model the confidence is the same softmax probability with and
    without it.  The calibrated confidence judges the published disparity (SGBM's agreement and
    the photometric residual read it), so on the same pixels it moves a little, not wholesale."""
    s = make_pair(SyntheticConfig(height=48, width=80, max_disp=12), seed=5)
    trust = shipped.trust
    shipped.trust = None
    try:
        a = shipped.compute(s.left, s.right, 16, ReadoutConfig(refine="sgm"))
        b = shipped.compute(s.left, s.right, 16, ReadoutConfig(refine="sgm", subpixel=True))
    finally:
        shipped.trust = trust
    assert (b.disparity[b.valid] != np.round(b.disparity[b.valid])).any()  # offsets were applied
    assert np.array_equal(a.valid, b.valid) and np.array_equal(a.confidence, b.confidence)
    ca = shipped.compute(s.left, s.right, 16, ReadoutConfig(refine="sgm"))
    cb = shipped.compute(s.left, s.right, 16, ReadoutConfig(refine="sgm", subpixel=True))
    assert np.array_equal(ca.valid, a.valid) and np.array_equal(cb.valid, a.valid)
    moved = np.abs(ca.confidence - cb.confidence)[a.valid]
    assert 0 < moved.mean() < 0.03, moved.mean()

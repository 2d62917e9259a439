"""Photometric sub-pixel alignment (model/photometric.py): the fast path against its per-pixel
reference, a known sub-pixel shift recovered through a gain and offset between the cameras, its
limits, and its place in SGM's sub-pixel output (sgm.regularise with the right image)."""

from __future__ import annotations

import numpy as np
import pytest

from stereowide_ros.model import photometric


def _texture(rng, h, w):
    import cv2

    t = rng.uniform(0, 255, (h, w)).astype(np.float32)
    return cv2.GaussianBlur(t, (0, 0), 1.2) * 3.0 - 255.0


def _pair(rng, h=24, w=40, shift=3.3, gain=1.0, offset=0.0, noise=0.0):
    """Left = texture, right(x) = texture(x + shift): the true disparity is ``shift``."""
    import cv2

    tex = _texture(rng, h, w + 8)
    left = tex[:, :w].copy()
    xs = np.arange(w, dtype=np.float32)[None, :].repeat(h, 0)
    ys = np.arange(h, dtype=np.float32)[:, None].repeat(w, 1)
    right = cv2.remap(tex, xs + np.float32(shift), ys, cv2.INTER_CUBIC) * gain + offset
    right = right + rng.normal(0, noise, right.shape).astype(np.float32)
    return left, right.astype(np.float32)


_REF_CASES = [(9, 2, 0.75), (5, 1, 0.5), (7, 3, 1.0)]


def _matches_reference(run, window, iterations, max_correction):
    rng = np.random.default_rng(window)
    h, w = 14, 26
    left, right = _pair(rng, h, w, shift=3.0, gain=1.05, offset=2.0, noise=2.0)
    right[:, :4] = 0.0  # a flat patch: no texture along x, no fit
    disp = (3.0 + rng.uniform(-0.6, 0.6, (h, w))).astype(np.float32)
    disp[0, :5] = 7.5  # maps outside the right image for x < 7.5
    valid = rng.random((h, w)) > 0.15
    fast = run(left, right, disp, valid, window, iterations, max_correction)
    ref = photometric.refine_reference(
        left, right, disp, valid, window, iterations, max_correction
    )
    np.testing.assert_allclose(fast, ref, atol=2e-4)
    assert np.array_equal(fast[~valid], disp[~valid])
    moved = np.abs(fast - disp)[valid]
    assert (moved > 1e-3).mean() > 0.3 and moved.max() <= max_correction + 1e-6


@pytest.mark.parametrize("window,iterations,max_correction", _REF_CASES)
def test_refine_matches_reference(window, iterations, max_correction, sgm_variant):
    """The C kernels (once per variant this CPU runs) against the per-pixel reference."""
    from stereowide_ros.model import sgm

    assert sgm.native_kernels() is not None
    _matches_reference(photometric.refine, window, iterations, max_correction)


@pytest.mark.parametrize("window,iterations,max_correction", _REF_CASES)
def test_numpy_refine_matches_reference(window, iterations, max_correction):
    """The numpy path (where the C kernels are not built) against the per-pixel reference."""
    _matches_reference(photometric.refine_numpy, window, iterations, max_correction)


@pytest.mark.parametrize("shift", [3.3, 5.5, 7.85])
def test_recovers_a_sub_pixel_shift_through_gain_and_offset(shift):
    """Starting from the rounded disparity, with a 10 % gain and an offset between the images,
    the aligned disparity is within 0.05 px of the true one away from the borders; the starting
    error is up to 0.5 px."""
    rng = np.random.default_rng(int(shift * 10))
    left, right = _pair(rng, 40, 64, shift, gain=1.1, offset=-6.0, noise=1.0)
    start = np.full(left.shape, np.round(shift), np.float32)
    valid = np.ones(left.shape, bool)
    out = photometric.refine(left, right, start, valid)
    inner = out[6:-6, 6:-12]
    assert np.abs(inner - shift).mean() < 0.05, np.abs(inner - shift).mean()
    assert np.abs(start[6:-6, 6:-12] - shift).mean() > 0.14


def test_correction_is_bounded_and_undefined_fits_keep_their_disparity():
    rng = np.random.default_rng(5)
    left, right = _pair(rng, 30, 50, shift=4.9)
    start = np.full(left.shape, 3.0, np.float32)  # 1.9 px off: more than the bound
    valid = np.ones(left.shape, bool)
    out = photometric.refine(left, right, start, valid, max_correction=0.75)
    assert out.max() <= 3.75 + 1e-6
    flat = np.full((20, 30), 100.0, np.float32)  # no texture: nothing to align
    d = np.full(flat.shape, 2.25, np.float32)
    assert np.array_equal(photometric.refine(flat, flat, d, np.ones_like(flat, bool)), d)
    # barely any texture (a determinant near float32's resolution), sparse valid pixels: finite
    faint = (100.0 + 1e-3 * rng.standard_normal((20, 30))).astype(np.float32)
    sparse = rng.random(faint.shape) > 0.97
    out = photometric.refine(faint, np.roll(faint, -2, 1), d, sparse)
    assert np.isfinite(out).all()


def test_refuses_bad_shapes():
    a = np.zeros((8, 10), np.float32)
    with pytest.raises(ValueError, match="equal 2-D"):
        photometric.refine(a, np.zeros((8, 11), np.float32), a, a > 0)
    with pytest.raises(ValueError, match="valid mask"):
        photometric.refine(a, a, a, np.zeros((8, 9), bool))
    with pytest.raises(ValueError, match="window"):
        photometric.refine(a, a, a, a == 0, window=4)


def test_regularise_with_the_right_image_is_closer_on_a_slanted_plane():
    """SGM's sub-pixel output on the shipped weights' volume of the slanted plane: with the right
    image (the node's path) the pixels within 1 px are at least a third closer to the plane."""
    import torch

    from stereowide_ros import StereoMatcher
    from stereowide_ros.data.slanted_plane import make_slanted_plane, subpixel_errors
    from stereowide_ros.model import sgm

    s = make_slanted_plane(seed=1)
    with torch.inference_mode():
        vol = StereoMatcher.from_checkpoint().cost_volume(s.left, s.right, 64)
    vol = vol[0].permute(1, 2, 0).contiguous().numpy()
    cfg = sgm.SgmConfig()
    res = {}
    for name, right in (("without", None), ("with", s.right)):
        r = sgm.regularise(vol, s.left, cfg, subpixel=True, right_gray=right)
        res[name] = subpixel_errors(np.where(r.valid, r.disparity, np.nan), s.disparity)
    assert res["with"]["mean_within_1px"] < 0.67 * res["without"]["mean_within_1px"], res
    assert res["with"]["epe"] < res["without"]["epe"], res


def test_native_preparation_matches_numpy(sgm_variant):
    """The C preparation (centred images, gradients, window mask and its box sums, bounds) gives
    the arrays photometric._prepare computes, on rows split across threads."""
    from stereowide_ros.model import sgm

    rng = np.random.default_rng(5)
    h, w = 23, 37
    left, right = _pair(rng, h, w, shift=2.5, noise=1.0)
    disp = (2.5 + rng.uniform(-0.6, 0.6, (h, w))).astype(np.float32)
    disp[:3, :4] = 6.0  # outside the right image
    valid = rng.random((h, w)) > 0.2
    want = photometric._prepare(left, right, disp, valid, 7, 0.75)
    got = sgm.native_kernels().photo_prepare(left, right, disp, valid, 7, 0.75, 0.5)
    assert set(got) >= set(want)
    for k, v in want.items():
        np.testing.assert_allclose(got[k], v, rtol=1e-5, atol=1e-4, err_msg=k)

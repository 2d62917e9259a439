"""Sub-pixel disparity (model/subpixel.py): each fast function against its per-pixel reference, the
fits on known curves, and the library's default output on a slanted plane, which integer
disparities cannot reach."""

from __future__ import annotations

import numpy as np
import pytest

from stereowide_ros.model import subpixel
from stereowide_ros.model.subpixel import SubpixelConfig

CONFIGS = [
    SubpixelConfig(source="cost"),
    SubpixelConfig(source="cost", fit="equiangular"),
    SubpixelConfig(),
    SubpixelConfig(fit="equiangular"),
    SubpixelConfig(fit="soft_argmax", radius=2, temperature=0.5),
]


def _volume(rng, h=7, w=11, n=6):
    vol = rng.normal(size=(h, w, n)).astype(np.float32)
    vol[0, 3, 2] = np.nan  # a non-finite score is never used
    idx = rng.integers(0, n, size=(h, w))
    return vol, idx


@pytest.mark.parametrize("radius", [1, 3])
def test_neighbourhood_matches_reference(radius):
    vol, idx = _volume(np.random.default_rng(radius))
    fast = subpixel.neighbourhood(vol, idx, radius)
    ref = subpixel.neighbourhood_reference(vol, idx, radius)
    np.testing.assert_array_equal(np.isnan(fast), np.isnan(ref))
    np.testing.assert_allclose(np.nan_to_num(fast), np.nan_to_num(ref))
    # past the left border (d > x) and outside 0..D: no value
    assert np.isnan(fast[:, 0, radius + 1 :]).all()


@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: f"{c.source}-{c.fit}")
def test_offsets_match_reference(config):
    rng = np.random.default_rng(7)
    vol, idx = _volume(rng, n=9)
    nb = subpixel.neighbourhood(vol, idx, config.radius if config.fit == "soft_argmax" else 1)
    fast = subpixel.offsets(nb, config)
    ref = subpixel.offsets_reference(nb, config)
    np.testing.assert_allclose(fast, ref, atol=1e-6)
    assert np.abs(fast).max() <= 0.5 and (fast != 0).any()


@pytest.mark.parametrize("true", [-0.4, -0.13, 0.0, 0.21, 0.45])
def test_fits_recover_their_own_curves(true):
    ks = np.array([-1.0, 0.0, 1.0])
    par = (ks - true) ** 2  # a parabola of costs with its minimum at ``true``
    vee = np.abs(ks - true)  # a V
    assert subpixel.parabola(*par[:, None]) == pytest.approx([true])
    assert subpixel.equiangular(*vee[:, None]) == pytest.approx([true])
    # scores: the negated parabola, through ``offsets``
    o = subpixel.offsets(-par[None, None, :], SubpixelConfig(fit="parabola"))
    assert o[0, 0] == pytest.approx(true, abs=1e-6)


def test_undefined_fits_give_zero():
    nan = np.nan
    assert subpixel.parabola(np.array([nan]), np.array([0.0]), np.array([1.0]))[0] == 0.0
    assert subpixel.parabola(np.array([1.0]), np.array([1.0]), np.array([1.0]))[0] == 0.0
    # inverted (a maximum of the cost): no fit
    assert subpixel.parabola(np.array([0.0]), np.array([1.0]), np.array([0.0]))[0] == 0.0


def test_smooth_matches_reference_and_keeps_edges():
    rng = np.random.default_rng(3)
    h, w = 24, 30
    step = np.where(np.arange(w)[None, :] < 15, 10.0, 20.0) + 0.02 * np.arange(h)[:, None]
    disp = (step + rng.normal(0, 0.2, (h, w))).astype(np.float32)
    valid = rng.random((h, w)) > 0.1
    fast = subpixel.smooth(disp, valid, 7, 1.0)
    ref = subpixel.smooth_reference(disp, valid, 7, 1.0)
    # OpenCV interpolates its range weights from a table: equal to the formula within 1e-3 px
    np.testing.assert_allclose(fast[valid], ref[valid], atol=2e-3)
    np.testing.assert_array_equal(fast[~valid], disp[~valid])
    # smoother along the surface, the 10 px step kept
    err = lambda a: np.abs(a - step)[valid].mean()  # noqa: E731
    assert err(fast) < 0.7 * err(disp)
    assert np.abs(fast[:, 12][valid[:, 12]] - step[:, 12][valid[:, 12]]).max() < 1.0
    assert np.abs(fast[:, 17][valid[:, 17]] - step[:, 17][valid[:, 17]]).max() < 1.0


def test_config_refuses_bad_values():
    with pytest.raises(ValueError, match="source"):
        SubpixelConfig(source="sgbm")
    with pytest.raises(ValueError, match="soft-argmax"):
        SubpixelConfig(source="cost", fit="soft_argmax")
    with pytest.raises(ValueError, match="smooth_diameter"):
        SubpixelConfig(smooth_diameter=4)


# ------------------------------------------------------------------------------------------------
# through the node
# ------------------------------------------------------------------------------------------------
def test_slanted_plane_through_the_node_is_sub_pixel():
    """The shipped weights through the running node over real DDS with its defaults, on a slanted
    plane whose disparity is never an integer (data/slanted_plane.py).  Measured on this seed with
    the photometric alignment (model/photometric.py): mean error of the pixels within 1 px
    0.049 px, EPE 0.110 px; without it (SGM's parabola, smoothed) 0.124 / 0.201 px; integer
    output: 0.29 / 0.37 px, so the bounds below fail without the alignment."""
    from stereowide_ros.data.slanted_plane import make_slanted_plane, subpixel_errors

    from node_harness import Driver, NodeProcess, disparity_array, stamp

    s = make_slanted_plane(seed=0)
    ns = "/subpix1"
    drv = Driver(ns=ns)
    try:
        with NodeProcess({"use_compile": False, "max_disparity": 64}, ns=ns) as node:
            drv.wait_for_node()
            drv.publish_pair(s.left, s.right, stamp(1))
            assert drv.wait_for(1, 120), node.output
    finally:
        drv.close()
    m = drv.received[0]
    assert m.delta_d == pytest.approx(1.0 / 16)
    d = disparity_array(m).astype(np.float64)
    pred = np.where(d >= m.min_disparity, d, np.nan)
    e = subpixel_errors(pred, s.disparity)
    # the default confidence threshold holds back the least confident few percent (93.6 % here)
    assert e["coverage"] > 90.0, e
    assert e["mean_within_1px"] <= 0.07 and e["epe"] <= 0.14, e
    q = pred[np.isfinite(pred)] * 16
    assert np.array_equal(q, np.round(q)) and (q % 16 != 0).mean() > 0.5  # on the 1/16 grid

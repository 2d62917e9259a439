"""The phantom-obstacle scene (data/floor.py): its ground truth, the two trust metrics, and the
node's default output on it with the shipped weights (library; the node runs the same pipeline)."""

from __future__ import annotations

import numpy as np
import pytest

from stereowide_ros.data.floor import (
    FloorConfig,
    beyond_range_published,
    floor_scene,
    phantom_share,
)

D = 64


def test_the_scene_is_a_receding_floor_below_a_wall():
    cfg = FloorConfig(box_disp=90.0)
    s = floor_scene(cfg, 0)
    h, w = s.disparity.shape
    assert (h, w) == (cfg.height, cfg.width)
    assert np.allclose(s.disparity[: int(0.4 * h)], cfg.wall_disp)
    # the floor's disparity grows row by row to floor_disp at the bottom (outside the box)
    col = s.disparity[:, w - 10]
    assert col[-1] == pytest.approx(cfg.floor_disp, abs=1e-3)
    assert np.all(np.diff(col[int(0.5 * h) :]) > 0)
    assert (s.disparity == 90.0).sum() > 0.02 * h * w  # the box, beyond D
    # low texture on the floor, full texture on the wall
    assert s.left[-40:, 150:200].std() < 8 < s.left[:60, :100].std()
    assert (s.left == 255).sum() > 0  # the saturated window


def test_phantom_share_counts_pixels_nearer_than_every_surface():
    gt = np.full((10, 10), 20.0, np.float32)
    gt[0, 0] = 100.0  # beyond D: not a surface the matcher can see
    pred = gt.copy()
    pred[0, 0] = np.nan
    pred[5, :3] = [23.0, 40.0, 60.0]  # 23: within 3 px of the nearest (20); 40, 60: phantoms
    assert phantom_share(pred, gt, D) == pytest.approx(2.0)
    assert phantom_share(gt, gt, D) == 0.0
    assert beyond_range_published(pred, gt, D) == 0.0
    pred[0, 0] = 30.0
    assert beyond_range_published(pred, gt, D) == 100.0


@pytest.fixture(scope="module")
def shipped():
    from stereowide_ros.model.matcher import StereoMatcher
    from stereowide_ros.model.network import InferenceConfig

    return StereoMatcher.from_checkpoint(inference=InferenceConfig(use_compile=False))


def _node_defaults(matcher, s):
    from stereowide_ros.pipeline.params import NodeParams

    r = matcher.compute(s.left, s.right, D, NodeParams().readout_for(matcher))
    return np.where(r.valid, r.disparity, np.nan)


@pytest.mark.parametrize("seed", [0, 1])
def test_the_default_output_has_no_phantom_obstacles(shipped, seed):
    s = floor_scene(FloorConfig(), seed)
    assert phantom_share(_node_defaults(shipped, s), s.disparity, D) <= 0.1


@pytest.mark.parametrize("seed", [0, 1])
def test_a_surface_within_the_range_guard_is_not_published(shipped, seed):
    """A box at 75 px with D = 64: the default range guard (D/4 searched beyond D) finds its
    match beyond D and invalidates it (0.0 % and 0.2 % of its pixels published).  Measured
    without the guard (range_guard 0): 10.5 % and 23.9 % published at wrong, farther disparities
    (seed 1 is the guard's test below)."""
    s = floor_scene(FloorConfig(box_disp=75.0), seed)
    assert beyond_range_published(_node_defaults(shipped, s), s.disparity, D) <= 0.5


def test_the_range_guard_is_what_invalidates_it(shipped):
    from dataclasses import replace

    from stereowide_ros.pipeline.params import NodeParams

    s = floor_scene(FloorConfig(box_disp=75.0), 1)
    r = shipped.compute(
        s.left, s.right, D, replace(NodeParams(), range_guard=0.0).readout_for(shipped)
    )
    assert beyond_range_published(np.where(r.valid, r.disparity, np.nan), s.disparity, D) > 2.0


@pytest.mark.xfail(
    strict=True,
    reason="known: a box beyond the guard band whose match also lies outside the right image "
    "(x < its disparity) has no match anywhere; 9-23 % of its pixels are published at wrong, "
    "farther disparities (docs/accuracy.md, Published pixels)",
)
def test_a_surface_with_no_match_in_the_right_image_is_not_published(shipped):
    # the bar is the phantom goal's 0.1 %: seed 0 publishes 23 % of the box, so the failure
    # keeps a wide margin on every CPU's arithmetic (a strict xfail that passed would fail CI)
    s = floor_scene(FloorConfig(box_disp=90.0), 0)
    assert beyond_range_published(_node_defaults(shipped, s), s.disparity, D) <= 0.1

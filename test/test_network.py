import numpy as np
import pytest
import torch

from stereowide_ros import (
    InferenceConfig,
    NetworkConfig,
    ReadoutConfig,
    SiameseConfig,
    StereoMatcher,
    StereoNetwork,
)
from stereowide_ros.model.readout import (
    INVALID,
    lr_consistent,
    mask_left_border,
    readout,
    right_disparity,
)
from stereowide_ros.model.siamese import SiameseNet


@pytest.mark.parametrize("variant,n_conv,n_pool", [("S4", 4, 1), ("S7", 7, 2), ("S9", 9, 3)])
def test_variants_layer_counts(variant, n_conv, n_pool):
    net = SiameseNet(SiameseConfig(variant=variant))
    convs = [m for m in net.modules() if isinstance(m, torch.nn.Conv2d)]
    pools = [m for m in net.modules() if isinstance(m, torch.nn.MaxPool2d)]
    ups = [m for m in net.modules() if isinstance(m, torch.nn.ConvTranspose2d)]
    assert (len(convs), len(pools), len(ups)) == (n_conv, n_pool, n_pool)
    assert all(c.kernel_size == (3, 3) and c.out_channels == 64 for c in convs)
    assert all(u.stride == (2, 2) and u.kernel_size == (3, 3) for u in ups)
    # the last layer is linear: no BN/ReLU after the final transposed conv
    assert isinstance(net.layers[-1], torch.nn.ConvTranspose2d)
    assert net.config.layer_string().split().count("C") == n_conv


@pytest.mark.parametrize("variant", ["S4", "S7", "S9"])
@pytest.mark.parametrize("hw", [(13, 17), (30, 22), (9, 41)])
def test_features_full_resolution_any_size(variant, hw):
    net = SiameseNet(SiameseConfig(variant=variant)).eval()
    y = net(torch.randn(2, 1, *hw))
    assert y.shape == (2, 64, *hw)


@pytest.mark.parametrize("variant", ["S4", "S7"])
def test_folded_batchnorm_matches_layers_in_eval(variant):
    torch.manual_seed(0)
    net = SiameseNet(SiameseConfig(variant=variant))
    # non-trivial statistics and affine terms, as after training (fresh BN would fold to identity)
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.normal_()
            m.running_var.uniform_(0.3, 3.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.normal_()
    x = torch.randn(2, 1, 24, 40)
    net.eval()
    with torch.no_grad():
        ref = net.layers(x)
        folded = net.forward_folded(x)
        assert torch.allclose(folded, ref, rtol=1e-4, atol=1e-4)
        assert torch.allclose(net(x), ref, atol=1e-4)
    net.train()  # training keeps the real BatchNorm (batch statistics), not the fold
    with torch.no_grad():
        assert torch.allclose(net(x), net.layers(x))
        assert not torch.allclose(net(x), folded, atol=1e-2)


def test_unknown_variant():
    with pytest.raises(ValueError, match="unknown siamese variant"):
        SiameseConfig(variant="S5")


def _net(corr="learned"):
    torch.manual_seed(0)
    return StereoNetwork(NetworkConfig(correlation=corr)).eval()


@pytest.mark.parametrize("corr", ["inner", "learned"])
def test_runs_for_d1_and_d_beyond_width(corr):
    m = StereoMatcher(_net(corr))
    img = np.random.default_rng(0).random((12, 20)).astype(np.float32)
    for d in (1, 50):
        r = m.compute(img, img, d)
        assert r.disparity.shape == (12, 20)
        # no pixel may claim a disparity that looks past the left border
        x = np.arange(20)[None, :]
        assert np.all((r.disparity <= x) | (r.disparity == INVALID))


def test_network_costs_independent_of_d_range():
    m = StereoMatcher(_net())
    rng = np.random.default_rng(1)
    left = rng.random((16, 220)).astype(np.float32)
    right = rng.random((16, 220)).astype(np.float32)
    c48 = m.cost_volume(left, right, 48)
    c192 = m.cost_volume(left, right, 192)
    assert torch.allclose(c48[:, :47], c192[:, :47], atol=1e-4)


def test_readout_argmax_masking_and_confidence():
    cost = torch.zeros(1, 4, 1, 5)
    cost[0, 3] = 10.0  # d=3 wins where allowed (x >= 3)
    cost[0, 1, 0, :3] = 1.0  # elsewhere d=1 is the best allowed, but not by much
    r = readout(cost)
    assert r.disparity.tolist() == [[[0.0, 1.0, 1.0, 3.0, 3.0]]]
    masked = mask_left_border(cost)
    assert torch.isinf(masked[0, 3, 0, 0]) and masked[0, 3, 0, 3] == 10
    p = torch.softmax(torch.tensor([0.0, 0.0, 0.0, 10.0]), 0)[3]
    assert torch.isclose(r.confidence[0, 0, 4], p)
    r2 = readout(cost, ReadoutConfig(confidence_threshold=0.9))
    assert r2.valid[0, 0].tolist() == [True, False, False, True, True]
    assert r2.disparity[0, 0, 1] == INVALID


def test_the_range_guard_invalidates_matches_beyond_the_published_range():
    cost = torch.zeros(1, 7, 1, 10)
    cost[0, 2, 0, :] = 5.0  # d = 2 everywhere ...
    cost[0, 6, 0, 6:] = 9.0  # ... but x >= 6 match best at d = 6, beyond a published D of 4
    for cfg in (ReadoutConfig(), ReadoutConfig(subpixel=True)):
        r = readout(cost, cfg, max_disparity=4)
        assert r.valid[0, 0].tolist() == [True] * 6 + [False] * 4
        assert (r.disparity[0, 0, 6:] == INVALID).all()
        assert readout(cost, cfg).valid[0, 0, 6:].all()  # without it: published at d = 6
    assert ReadoutConfig(range_guard=0.25).searched(128) == 160
    assert ReadoutConfig(range_guard=0.25).searched(5) == 7  # at least a whole disparity more
    assert ReadoutConfig().searched(128) == 128
    with pytest.raises(ValueError, match="range_guard"):
        ReadoutConfig(range_guard=1.5)


def test_the_matcher_publishes_d_and_searches_past_it():
    """With a range guard the matcher searches D x (1 + guard) but the result is for D: every
    published disparity <= D, and its max_disparity is D."""
    from stereowide_ros.data.synthetic import SyntheticConfig, make_pair

    s = make_pair(SyntheticConfig(height=60, width=120, max_disp=40, n_objects=3), seed=3)
    m = StereoMatcher.from_checkpoint(inference=InferenceConfig(use_compile=False))
    far = np.isfinite(s.disparity) & (s.disparity > 20) & (s.disparity < 30)
    assert far.sum() > 200  # inside the guard band (16..32)
    for refine in ("none", "sgm"):
        r = m.compute(s.left, s.right, 16, ReadoutConfig(refine=refine, range_guard=1.0))
        assert r.max_disparity == 16
        assert r.valid.any() and (r.disparity[r.valid] <= 16.5).all()
        # published: at most those the search to 32 gets wrong (matched at <= 16 anyway; 31 %
        # with the raw readout here)
        full = m.compute(s.left, s.right, 32, ReadoutConfig(refine=refine))
        wrong = ~full.valid | (np.abs(full.disparity - s.disparity) > 3)
        assert r.valid[far].mean() <= wrong[far].mean() + 0.05, refine
        off = m.compute(s.left, s.right, 16, ReadoutConfig(refine=refine))
        assert off.valid[far].mean() > 0.6, refine  # without: published at wrong disparities


def test_subpixel_parabola():
    cost = torch.full((1, 5, 1, 6), -10.0)
    cost[0, 2, 0, 5], cost[0, 1, 0, 5], cost[0, 3, 0, 5] = 0.0, -1.0, -3.0
    r = readout(cost, ReadoutConfig(subpixel=True))
    # vertex of the parabola through (1,-1), (2,0), (3,-3): 2 + 0.5*(-1+3)/(-1-0-3) = 1.75
    assert r.disparity[0, 0, 5].item() == pytest.approx(1.75)


def test_lr_check_from_same_volume():
    d_true, w = 2, 12
    cost = torch.zeros(1, 5, 1, w)
    cost[0, d_true] = 1.0
    cost[0, 4, 0, 7] = 5.0  # pixel 7 claims d=4 (right pixel 3) ...
    cost[0, 1, 0, 4] = 10.0  # ... but right pixel 3's best is C_L(4, 1): d=1 -> inconsistent
    masked = mask_left_border(cost)
    idx = masked.argmax(1)
    ok = lr_consistent(masked, idx, 1.0)
    assert not ok[0, 0, 7] and ok[0, 0, 8]
    # the right view's cost is C_L(x + d, d)
    dr = right_disparity(masked)
    assert dr[0, 0, 3] == 1 and dr[0, 0, 6] == 2
    r = readout(cost, ReadoutConfig(lr_check=True))
    assert r.disparity[0, 0, 7] == INVALID and r.disparity[0, 0, 8] == d_true


def test_matcher_rejects_bad_images():
    m = StereoMatcher(_net())
    with pytest.raises(ValueError, match="differ in size"):
        m.compute(np.zeros((5, 6), np.uint8), np.zeros((5, 7), np.uint8), 4)
    with pytest.raises(ValueError, match="NaN"):
        m.compute(np.full((5, 6), np.nan, np.float32), np.zeros((5, 6), np.float32), 4)
    with pytest.raises(ValueError, match="max_disparity"):
        m.compute(np.zeros((5, 6), np.uint8), np.zeros((5, 6), np.uint8), 0)


def test_rgb_and_gray_inputs():
    m = StereoMatcher(_net(), inference=InferenceConfig(memory_budget_mb=8))
    rng = np.random.default_rng(2)
    rgb = (rng.random((10, 14, 3)) * 255).astype(np.uint8)
    r = m.compute(rgb, rgb, 5)
    assert r.disparity.shape == (10, 14) and r.disparity.dtype == np.float32


def test_fused_readout_matches_eager():
    torch.manual_seed(0)
    cost = torch.randn(1, 9, 5, 14)
    a, b = readout(cost), readout(cost, fused=True)
    assert torch.equal(a.disparity, b.disparity) and torch.allclose(
        a.confidence, b.confidence, atol=1e-6
    )


def test_a_failing_compiled_readout_falls_back_with_a_warning(monkeypatch, caplog):
    """No compiler (or any failure of the compiled pass): the eager result, said once in the log,
    and the compiled pass not tried again."""
    from stereowide_ros.model import readout as ro

    calls = []

    def broken(cost):
        calls.append(1)
        raise RuntimeError("no C++ compiler")

    monkeypatch.setattr(ro, "_compiled_peak", broken)
    monkeypatch.setattr(ro, "_peak_compile_failed", False)
    cost = torch.randn(1, 9, 5, 14, generator=torch.Generator().manual_seed(1))
    with caplog.at_level("WARNING", logger=ro.__name__):
        got = readout(cost, fused=True)
        again = readout(cost, fused=True)
    want = readout(cost)
    assert torch.equal(got.disparity, want.disparity) and torch.equal(
        again.disparity, want.disparity
    )
    assert calls == [1] and ro._peak_compile_failed
    assert [r.message for r in caplog.records if "no C++ compiler" in r.message], caplog.text

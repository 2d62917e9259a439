import pytest
import torch

from stereowide_ros.model.correlation import (
    LearnedCorrelation,
    inner_product,
    inner_product_reference,
    inner_product_sparse,
    learned_fast,
    learned_reference,
    learned_sparse,
)


def _random_corr(theta, seed=0):
    torch.manual_seed(seed)
    corr = LearnedCorrelation(theta)
    for p in corr.parameters():
        torch.nn.init.normal_(p, std=0.4)
    return corr


@pytest.mark.parametrize("max_disp", [1, 7, 64])
@pytest.mark.parametrize("width", [5, 90])  # narrower and wider than D (except D=1/7 vs 5)
def test_fast_learned_matches_reference_values_and_gradients(max_disp, width):
    theta = 16
    corr = _random_corr(theta)
    torch.manual_seed(1)
    fl = torch.randn(2, theta, 3, width, requires_grad=True)
    fr = torch.randn(2, theta, 3, width, requires_grad=True)
    ref = learned_reference(fl, fr, max_disp, corr)
    # a tiny budget forces one row per chunk, so chunking is exercised too
    fast = learned_fast(fl, fr, max_disp, corr, memory_budget_mb=1e-4)
    assert fast.shape == (2, max_disp + 1, 3, width)
    assert (fast - ref).abs().max().item() <= 1e-4
    # the edges of the d axis and the left border, singled out (a global max could hide them)
    for d in (0, max_disp):
        assert torch.allclose(fast[:, d], ref[:, d], atol=1e-4)
    assert torch.allclose(
        fast[..., : min(width, max_disp + 1)], ref[..., : min(width, max_disp + 1)], atol=1e-4
    )
    g = torch.randn_like(ref)
    params = [fl, fr, corr.hidden.weight, corr.hidden.bias, corr.out.weight, corr.out.bias]
    gref = torch.autograd.grad((ref * g).sum(), params)
    gfast = torch.autograd.grad((fast * g).sum(), params)
    for a, b in zip(gref, gfast):
        assert (a - b).abs().max().item() <= 1e-3 * max(1.0, a.abs().max().item() * 1e-2)


def test_reference_is_really_the_paper_formula():
    """Spot check one entry of the reference against the formula written out by hand."""
    theta, D = 4, 3
    corr = _random_corr(theta, seed=3)
    fl = torch.randn(1, theta, 1, 6)
    fr = torch.randn(1, theta, 1, 6)
    ref = learned_reference(fl, fr, D, corr)
    x = 4

    def psi(d):
        if d < 0 or d > D:
            return None
        r = fr[0, :, 0, x - d] if x - d >= 0 else torch.zeros(theta)
        return torch.cat([fl[0, :, 0, x], r])

    w1, b1 = corr.hidden.weight[:, :, 0, :], corr.hidden.bias
    w2, b2 = corr.out.weight[0, :, 0, :], corr.out.bias[0]

    def hidden(d):
        if d < 0 or d > D:
            return torch.zeros(2 * theta)
        acc = b1.clone()
        for t in range(3):
            p = psi(d + t - 1)
            if p is not None:
                acc = acc + w1[:, :, t] @ p
        return torch.relu(acc)

    for d in range(D + 1):
        s = b2 + sum(w2[:, t] @ hidden(d + t - 1) for t in range(3))
        assert torch.allclose(ref[0, d, 0, x], s, atol=1e-5)


def test_fast_learned_with_offset_and_sparse_match_reference():
    theta, D, w = 8, 10, 12
    corr = _random_corr(theta)
    fl = torch.randn(2, theta, 4, w)
    fr = torch.randn(2, theta, 4, w + D)  # training crops: the right view starts D columns earlier
    ref = learned_reference(fl, fr, D, corr, offset=D)
    assert torch.allclose(learned_fast(fl, fr, D, corr, offset=D), ref, atol=1e-4)
    bi, yi, xi = (
        torch.tensor([0, 1, 1, 0]),
        torch.tensor([0, 3, 2, 1]),
        torch.tensor([0, w - 1, 5, 2]),
    )
    sparse = learned_sparse(fl, fr, D, corr, bi, yi, xi, offset=D)
    assert torch.allclose(sparse, ref[bi, :, yi, xi], atol=1e-4)


@pytest.mark.parametrize("offset", [0, 6])
def test_inner_product_implementations_agree(offset):
    fl = torch.randn(2, 8, 3, 20)
    fr = torch.randn(2, 8, 3, 20 + offset)
    ref = inner_product_reference(fl, fr, 6, offset)
    assert torch.allclose(inner_product(fl, fr, 6, offset), ref, atol=1e-5)
    # by hand: left x, disparity d -> right column x + offset - d, zero outside
    assert torch.allclose(
        ref[1, 2, 1, 9], (fl[1, :, 1, 9] * fr[1, :, 1, 9 + offset - 2]).sum(), atol=1e-5
    )
    if offset == 0:
        assert torch.all(ref[:, 5, :, :5] == 0)
    bi, yi, xi = torch.tensor([0, 1]), torch.tensor([2, 0]), torch.tensor([1, 19])
    assert torch.allclose(
        inner_product_sparse(fl, fr, 6, bi, yi, xi, offset), ref[bi, :, yi, xi], atol=1e-5
    )


def test_any_max_disparity_same_weights():
    """Costs with D=48 equal those with D=192 for every d <= 46 (d = 47, 48 see the d = D edge)."""
    corr = _random_corr(16)
    fl, fr = torch.randn(1, 16, 2, 210), torch.randn(1, 16, 2, 210)
    c48 = learned_fast(fl, fr, 48, corr)
    c192 = learned_fast(fl, fr, 192, corr)
    assert torch.allclose(c48[:, :47], c192[:, :47], atol=1e-5)
    assert not torch.allclose(c48[:, 48], c192[:, 48], atol=1e-5)  # the edge really differs


def test_compiled_path_matches_eager():
    corr = _random_corr(8)
    fl, fr = torch.randn(1, 8, 3, 40), torch.randn(1, 8, 3, 40)
    eager = learned_fast(fl, fr, 12, corr)
    with torch.no_grad():  # the compiled kernel serves inference; training stays eager (autograd)
        compiled = learned_fast(fl, fr, 12, corr, use_compile=True, memory_budget_mb=1.0)
    assert torch.allclose(eager, compiled, atol=1e-4)


@pytest.mark.parametrize("offset", [0, 5])
def test_compiled_inner_product_matches_reference(offset):
    fl, fr = torch.randn(1, 8, 5, 30), torch.randn(1, 8, 5, 30 + offset)
    with torch.no_grad():
        # a tiny budget forces row chunks (and a padded last chunk)
        fast = inner_product(fl, fr, 9, offset, use_compile=True, memory_budget_mb=0.004)
    assert torch.allclose(fast, inner_product_reference(fl, fr, 9, offset), atol=1e-4)


def test_bad_inputs_are_rejected():
    corr = _random_corr(4)
    with pytest.raises(ValueError, match="max disparity"):
        learned_fast(torch.randn(1, 4, 2, 5), torch.randn(1, 4, 2, 5), 0, corr)
    with pytest.raises(ValueError, match="differ"):
        learned_fast(torch.randn(1, 4, 2, 5), torch.randn(1, 4, 3, 5), 3, corr)

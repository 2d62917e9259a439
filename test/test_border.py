"""``border_context``: the siamese towers see the image mirrored beyond its border instead of zero
padding (chosen on the train split, docs/accuracy.md "Image borders").  The matcher's features
equal the towers run on the mirrored image and cropped (the obviously correct version), 0 keeps
zero padding, a border wider than the image is clipped, a bad value is refused."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from stereowide_ros.data.synthetic import SyntheticConfig, make_pair
from stereowide_ros.model.matcher import StereoMatcher, to_gray
from stereowide_ros.model.network import InferenceConfig, NetworkConfig, StereoNetwork
from stereowide_ros.model.siamese import SiameseConfig, normalize_image


def _matcher(border: int) -> StereoMatcher:
    torch.manual_seed(0)
    net = StereoNetwork(NetworkConfig(SiameseConfig("S4", 8, 4)))
    return StereoMatcher(
        net, "cpu", InferenceConfig(use_compile=False, precision="fp32", border_context=border)
    )


def _reference(m: StereoMatcher, left, right, p: int) -> torch.Tensor:
    x = torch.from_numpy(np.stack([to_gray(left), to_gray(right)]))[:, None]
    x = normalize_image(x)
    if p:
        x = F.pad(x, (p, p, p, p), mode="reflect")
    with torch.inference_mode():
        f = m.model.features(x)
    return f[..., p : f.shape[-2] - p, p : f.shape[-1] - p] if p else f


@pytest.mark.parametrize("border", [0, 5, 16])
def test_features_are_the_towers_on_the_mirrored_image_cropped(border):
    s = make_pair(SyntheticConfig(40, 56, max_disp=8, n_objects=2), seed=1)
    m = _matcher(border)
    with torch.inference_mode():
        got = m._features(s.left, s.right, 8)
    want = _reference(m, s.left, s.right, border)
    assert got.shape == (2, 4, 40, 56)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
    if border:  # it changes what the border pixels see: not zero padding any more
        zero = _reference(m, s.left, s.right, 0)
        assert not torch.allclose(got[..., -1, :], zero[..., -1, :], atol=1e-3)


def test_a_border_wider_than_the_image_is_clipped_and_the_frame_still_computes():
    s = make_pair(SyntheticConfig(12, 20, max_disp=4, n_objects=1), seed=2)
    r = _matcher(64).compute(s.left, s.right, 4)
    assert r.disparity.shape == (12, 20) and np.isfinite(r.disparity[r.valid]).all()


def test_a_bad_border_is_refused():
    with pytest.raises(ValueError, match="border_context must be in 0..256, got -1"):
        InferenceConfig(border_context=-1)

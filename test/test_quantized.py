"""The int8 towers (model/quantized.py) against their fp32 reference, SiameseNet.forward_folded:
the same features up to int8 rounding, the same disparities almost everywhere, rebuilt when the
weights change, and the process-wide quantised engine left as it was."""

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from stereowide_ros import InferenceConfig, ReadoutConfig, StereoMatcher
from stereowide_ros.data.synthetic import SyntheticConfig, make_pair
from stereowide_ros.model import network, quantized
from stereowide_ros.model.checkpoint import load_checkpoint
from stereowide_ros.model.network import arithmetic, int8_features
from stereowide_ros.model.quantized import Int8Tower, calibration_image, int8_engine
from stereowide_ros.model.siamese import normalize_image

WEIGHTS = Path(quantized.__file__).resolve().parents[1] / "weights"

pytestmark = pytest.mark.skipif(int8_engine() is None, reason="torch has no quantised engine")


def _image(seed: int, h: int = 96, w: int = 160) -> torch.Tensor:
    s = make_pair(SyntheticConfig(height=h, width=w, max_disp=30, n_objects=5), seed=seed)
    x = torch.from_numpy(s.left.astype(np.float32))[None, None]
    return normalize_image(x).contiguous(memory_format=torch.channels_last)


@pytest.mark.parametrize(
    "weights", ["s7_learned.pt", "s4_c32t32_learned.pt", "s7_c32t16_learned.pt"]
)
def test_int8_tower_matches_the_fp32_reference(weights):
    model, _ = load_checkpoint(WEIGHTS / weights)
    net = model.features.eval()
    tower = Int8Tower(net, int8_engine())
    with torch.inference_mode():
        for seed in (1, 2):
            x = _image(seed)
            ref = net.forward_folded(x)
            got = tower(x)
            assert got.dtype == torch.float32 and got.shape == ref.shape
            rel = ((got - ref).norm() / ref.norm()).item()
            assert rel < 0.03, (weights, seed, rel)
            # and it is not the reference itself: the int8 rounding is there
            assert rel > 1e-5, rel


def test_int8_matcher_gives_the_fp32_disparities():
    s = make_pair(SyntheticConfig(height=120, width=200, max_disp=30, n_objects=5), seed=3)
    fp32 = StereoMatcher.from_checkpoint(
        inference=InferenceConfig(use_compile=False, precision="int16")
    )
    int8 = StereoMatcher(
        fp32.model, inference=InferenceConfig(use_compile=False, precision="int8")
    )
    calls = []
    real = Int8Tower.__call__
    Int8Tower.__call__ = lambda self, x: (calls.append(1), real(self, x))[1]
    try:
        rc = ReadoutConfig(refine="sgm")
        a = fp32.compute(s.left, s.right, 32, rc)
        assert not calls  # int16 keeps the fp32 towers
        b = int8.compute(s.left, s.right, 32, rc)
    finally:
        Int8Tower.__call__ = real
    assert calls, "precision int8 did not run the int8 towers"
    both = a.valid & b.valid
    assert both.mean() > 0.7  # the left D columns and the least confident are holes in both
    assert np.mean(np.abs(a.disparity[both] - b.disparity[both]) <= 1.0) > 0.98
    assert np.mean(a.valid == b.valid) > 0.97


def test_the_tower_follows_weights_changed_in_place():
    model, _ = load_checkpoint(WEIGHTS / "s7_c32t16_learned.pt")
    m = StereoMatcher(model, inference=InferenceConfig(use_compile=False, precision="int8"))
    first = m._int8_tower()
    assert m._int8_tower() is first  # cached while the weights stay
    with torch.no_grad():
        for p in model.features.parameters():
            p.mul_(1.5)  # as an optimiser step would: in place
    second = m._int8_tower()
    assert second is not first and not second.stale()
    x = _image(4)
    with torch.inference_mode():
        ref = model.features.eval().forward_folded(x)
        rel = ((second(x) - ref).norm() / ref.norm()).item()
    assert rel < 0.03, rel


def test_the_process_wide_engine_is_restored():
    before = torch.backends.quantized.engine
    others = [
        e for e in torch.backends.quantized.supported_engines if e not in (int8_engine(), "none")
    ]
    if others:
        torch.backends.quantized.engine = others[0]
    try:
        want = torch.backends.quantized.engine
        model, _ = load_checkpoint(WEIGHTS / "s7_c32t16_learned.pt")
        tower = Int8Tower(model.features.eval(), int8_engine())
        with torch.inference_mode():
            tower(_image(5, 32, 48))
        assert torch.backends.quantized.engine == want
    finally:
        torch.backends.quantized.engine = before


def test_calibration_image_is_fixed_and_normalised():
    a, b = calibration_image(64, 80), calibration_image(64, 80)
    assert torch.equal(a, b)
    assert abs(a.mean().item()) < 1e-4 and abs(a.std().item() - 1) < 1e-3


def test_which_cpus_take_int8(monkeypatch):
    cpu = torch.device("cpu")
    assert not int8_features("int8", torch.device("meta"))
    assert not int8_features("int16", cpu) and not int8_features("fp32", cpu)
    monkeypatch.setattr(quantized, "int8_engine", lambda: "onednn")
    monkeypatch.setattr(network, "cpu_has_bf16", lambda: False)
    assert int8_features("auto", cpu) and int8_features("int8", cpu)
    monkeypatch.setattr(network, "cpu_has_bf16", lambda: True)  # bf16 CPUs keep bf16 towers
    assert not int8_features("auto", cpu) and int8_features("int8", cpu)
    assert arithmetic("auto", cpu, native_kernel=False) == "bf16"
    monkeypatch.setattr(network, "cpu_has_bf16", lambda: False)
    monkeypatch.setattr(quantized, "int8_engine", lambda: "qnnpack")  # ARM: not measured yet
    assert not int8_features("auto", cpu) and int8_features("int8", cpu)
    monkeypatch.setattr(quantized, "int8_engine", lambda: None)
    assert not int8_features("int8", cpu)
    assert arithmetic("int8", cpu, native_kernel=False) == "fp32"


def test_int8_on_a_gpu_is_refused():
    model, _ = load_checkpoint(WEIGHTS / "s7_c32t16_learned.pt")
    with pytest.raises(ValueError, match="int8 runs on the CPU only"):
        StereoMatcher(
            model, device=torch.device("meta"), inference=InferenceConfig(precision="int8")
        )


def test_padding_is_the_callers():
    """The tower, like forward_folded, takes an input already padded to the network's multiple;
    through SiameseNet.forward any size works."""
    model, _ = load_checkpoint(WEIGHTS / "s7_c32t16_learned.pt")
    net = model.features.eval()
    tower = Int8Tower(net, int8_engine())
    x = F.pad(_image(6, 37, 53), (0, 0, 0, 0))
    with torch.inference_mode():
        out = net(x, body=tower)
        ref = net(x)
    assert out.shape == ref.shape == (1, net.config.theta, 37, 53)
    assert ((out - ref).norm() / ref.norm()).item() < 0.03


def test_the_same_features_whatever_the_thread_count():
    """The node (2 threads) and a tool or a fleet worker (1 thread) must publish the same
    pixels: the scales do not carry the calibration's thread-dependent last bits."""
    model, _ = load_checkpoint(WEIGHTS / "s7_learned.pt")
    net = model.features.eval()
    x = calibration_image(200, 320, seed=3).contiguous(memory_format=torch.channels_last)
    before = torch.get_num_threads()
    out = {}
    try:
        with torch.inference_mode():
            for n in (2, 1):
                torch.set_num_threads(n)
                tower = Int8Tower(net, int8_engine())
                out[n] = (tower(x), [s for kind, s in tower.steps if kind == "scale"])
    finally:
        torch.set_num_threads(before)
    assert out[1][1] == out[2][1]
    assert torch.equal(out[1][0], out[2][0])


def test_weights_made_under_inference_mode_are_served():
    """Inference tensors have no version counter: the tower is built and kept all the same."""
    with torch.inference_mode():
        model, _ = load_checkpoint(WEIGHTS / "s7_c32t16_learned.pt")
        m = StereoMatcher(model, inference=InferenceConfig(use_compile=False, precision="int8"))
        first = m._int8_tower()
        assert m._int8_tower() is first

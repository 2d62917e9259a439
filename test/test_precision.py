"""InferenceConfig.precision: bf16 (the features in bf16, and on CPUs with AMX-BF16 the learned
correlation in the bf16 kernel) changes the errors on a real frame by no more than the stated 0.15
percentage points, raw and regularised; auto resolves as documented."""

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from stereowide_ros import InferenceConfig, ReadoutConfig, StereoMatcher
from stereowide_ros.data.datasets import load_entry
from stereowide_ros.evaluation.metrics import evaluate_frame, interpolate_background
from stereowide_ros.model.native import corr as native_corr
from stereowide_ros.model.network import arithmetic, autocast_dtype, cpu_has_bf16

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def test_precision_values_and_auto():
    with pytest.raises(ValueError, match="unknown precision"):
        InferenceConfig(precision="fp8")
    cpu = torch.device("cpu")
    assert autocast_dtype("fp32", cpu) is None
    assert autocast_dtype("bf16", cpu) is torch.bfloat16
    assert autocast_dtype("auto", cpu) is (torch.bfloat16 if cpu_has_bf16() else None)
    flags = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    if not os.environ.get("STEREOWIDE_ISA"):  # a forced variant hides them (test_isa.py)
        assert cpu_has_bf16() == ("amx_bf16" in flags or "avx512_bf16" in flags)


@pytest.fixture(scope="module")
def tsukuba():
    assert (DATA / "middlebury" / "tsukuba").is_dir(), f"shared data expected at {DATA}"
    return load_entry(DATA, "middlebury/tsukuba")


@pytest.mark.parametrize("precision", ["bf16", "auto"])
@pytest.mark.parametrize("refine", ["none", "sgm"])
def test_bf16_keeps_the_errors_on_a_real_frame(tsukuba, refine, precision, monkeypatch):
    """bf16 features (with the bf16 AMX kernel where it runs), and auto where it pairs them with
    the int16 correlation (bf16+int16: AVX-512 BF16 without AMX), against fp32."""
    used = arithmetic(precision, torch.device("cpu"))
    if precision == "auto" and used != "bf16+int16":
        pytest.skip(f"auto is {used} here: the bf16 case above or test_int16.py covers it")
    fp32 = StereoMatcher.from_checkpoint(
        inference=InferenceConfig(use_compile=False, precision="fp32")
    )
    bf16 = StereoMatcher(
        fp32.model, inference=InferenceConfig(use_compile=False, precision=precision)
    )
    rc = ReadoutConfig(refine=refine)
    calls, int16 = [], []
    real = native_corr.learned_scores_bf16
    monkeypatch.setattr(
        native_corr, "learned_scores_bf16", lambda *a, **k: (calls.append(1), real(*a, **k))[1]
    )
    real_fp = native_corr.learned_scores
    monkeypatch.setattr(
        native_corr,
        "learned_scores",
        lambda *a, **k: (int16.append(k.get("int16", False)), real_fp(*a, **k))[1],
    )
    fp32_run = fp32.compute(tsukuba.left, tsukuba.right, 16, rc)
    int16.clear()
    rows, results = [], [fp32_run, bf16.compute(tsukuba.left, tsukuba.right, 16, rc)]
    with torch.no_grad():
        kernel = native_corr.serves_bf16(torch.zeros(1, 1, 1, 1, dtype=torch.bfloat16), 128)
    assert bool(calls) == kernel  # where the bf16 kernel can run, this measured it
    # bf16+int16 really ran the int16 kernel on the bf16 features; explicit bf16 never does
    assert (bool(int16) and all(int16)) if used == "bf16+int16" else not any(int16), int16
    for r in results:
        pred = np.where(r.valid, r.disparity, np.nan)
        rows.append(
            {
                **{
                    f"raw {k}": v
                    for k, v in evaluate_frame(pred, tsukuba.disparity, tsukuba.nonocc).items()
                },
                **{
                    f"interp {k}": v
                    for k, v in evaluate_frame(
                        interpolate_background(pred), tsukuba.disparity, tsukuba.nonocc
                    ).items()
                },
            }
        )
    changed = float((results[1].disparity != results[0].disparity).mean())
    for k in rows[0]:
        if k.endswith("EPE all"):
            assert abs(rows[0][k] - rows[1][k]) < 0.02, k
        else:
            assert abs(rows[0][k] - rows[1][k]) <= 0.15, (k, rows[0][k], rows[1][k])
    # bf16 really ran: the rounded features change some pixels
    assert 0.0 < changed < 0.05

"""The int16 learned-correlation kernel (corr_kernel.c, learned_scores_i16; precision int16, and
auto on x86 CPUs where the bf16 AMX kernel does not run): against a numpy model of its
quantisation with exact integer sums, against the fp32 reference within the quantisation's error,
its fp32 fallback for rows with a non-finite term, the precision plumbing, and the errors on a real
frame."""

from pathlib import Path

import numpy as np
import pytest
import torch

from stereowide_ros import InferenceConfig, ReadoutConfig, StereoMatcher
from stereowide_ros.data.datasets import load_entry
from stereowide_ros.evaluation.metrics import evaluate_frame, interpolate_background
from stereowide_ros.model import native
from stereowide_ros.model.correlation import LearnedCorrelation, learned_fast, learned_reference
from stereowide_ros.model.native import corr as native_corr
from stereowide_ros.model.network import (
    arithmetic,
    cpu_has_bf16,
    int8_features,
    int16_correlation,
)
from stereowide_ros.training.pseudo_labels import LabelCache, cached_node_output

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
MAGIC = np.float32(12582912.0)


@pytest.fixture(scope="module", autouse=True)
def kernel():
    lib = native.library()
    if lib is None:
        pytest.skip("the native kernels cannot be built here (no C compiler)")
    return lib


def _quant(x, s, q):
    """corr_kernel.c's quant: rint(x * s) clamped to [-q, q], in float32."""
    y = np.clip(np.float32(x) * np.float32(s), -q, q).astype(np.float32)
    return ((y + MAGIC) - MAGIC).astype(np.int64)


def _int16_model(a_all, b1, c, v, b2, D):
    """The int16 kernel's scores, written out: per row, per-channel scales from the row's window
    and pixels, integer hidden units and taps, exact int64 sums; the edges d = 0, D in fp32."""
    hd3, rows, w = a_all.shape
    hd = hd3 // 3
    a, a0, aD = (a_all[k * hd : (k + 1) * hd].numpy() for k in range(3))
    c, v, b1 = c.numpy(), v.numpy(), b1.numpy()
    budget = (2**31 - 1) // (2 * hd)  # 2 Q Wm Hd < 2^31
    iq = min(32767, int(np.floor(np.sqrt(budget))))
    while iq * iq > budget:
        iq -= 1
    Q, Wm = np.float32(iq), np.float32(min(32767, budget // iq))
    out = np.zeros((rows, w, D + 1), np.float32)
    for r in range(rows):
        cr = c[:, r, : w + D]
        nA = -(a[:, r] + b1[:, None])
        mm = np.maximum(np.abs(cr).max(1), np.abs(nA).max(1)).astype(np.float32)
        qs = np.where(mm > 0, Q / np.where(mm > 0, mm, 1), 0).astype(np.float32)
        qc = np.stack([_quant(cr[ch], qs[ch], Q) for ch in range(hd)])
        qn = np.stack([_quant(nA[ch], qs[ch], Q) for ch in range(hd)])
        u = np.where(qs > 0, v / np.where(qs > 0, qs, 1), 0).astype(np.float32)
        um = np.abs(u).max(1)
        S = np.where(um > 0, Wm / np.where(um > 0, um, 1), 1).astype(np.float32)
        wq = np.stack([_quant(u[t], S[t], Wm) for t in range(3)])  # (3, hd)
        inv = (np.float32(1) / S).astype(np.float32)
        for x in range(w):
            win = qc[:, x : x + D + 1]  # (hd, D + 1), window i = 0 .. D
            h = np.maximum(win, qn[:, x : x + 1]) - qn[:, x : x + 1]
            g = (wq @ h).astype(np.float32) * inv[:, None]  # (3, D + 1), exact integer sums
            e0 = np.maximum(a0[:, r, x] + b1 + c[:, r, x + D], 0) @ v.T  # i = D <-> d = 0
            eD = np.maximum(aD[:, r, x] + b1 + c[:, r, x], 0) @ v.T  # i = 0 <-> d = D
            g[:, D], g[:, 0] = e0, eD
            gp = np.zeros((3, D + 3), np.float32)
            gp[:, 1 : D + 2] = g  # gp[:, 1 + i]; i = -1 and i = D + 1 are zero
            for d in range(D + 1):
                i = D - d
                out[r, x, d] = b2 + gp[1, 1 + i] + gp[0, 2 + i] + gp[2, i]
    return out


@pytest.mark.parametrize(
    "max_disp,width,hd", [(1, 5, 16), (7, 37, 32), (40, 70, 128), (9, 21, 7), (12, 40, 64)]
)
def test_int16_kernel_matches_its_integer_model(max_disp, width, hd, corr_variant):
    """The kernel's quantisation, pairing of channels (odd Hd: a zero channel), vector tails, tiles
    and edges against the numpy model: the integer sums are exact in both, so only float rounding
    of the fp32 edges and the final additions differ (1e-5 of the scores' scale)."""
    torch.manual_seed(3)
    rows, D = 3, max_disp
    a_all = torch.randn(3 * hd, rows, width)
    b1 = torch.randn(hd) * 0.5
    c = torch.randn(hd, rows, width + D + native.PAD)
    v = torch.randn(3, hd) * 0.3
    out = torch.empty(rows, width, D + 1)
    native_corr.learned_scores(a_all, b1, c, v, 0.25, out, int16=True)
    want = _int16_model(a_all, b1, c, v, 0.25, D)
    scale = float(np.abs(want).max())
    assert np.abs(out.numpy() - want).max() <= 1e-5 * scale
    # and it differs from the fp32 kernel where any d is inside the window (D = 1 is all edges,
    # which stay fp32)
    fp32 = torch.empty_like(out)
    native_corr.learned_scores(a_all, b1, c, v, 0.25, fp32)
    assert torch.equal(out, fp32) == (D == 1)


@pytest.mark.parametrize("max_disp", [1, 64, 100])
@pytest.mark.parametrize("width", [5, 90])
@pytest.mark.parametrize("offset", [0, 6])
def test_int16_path_matches_the_reference_within_quantisation(
    max_disp, width, offset, corr_variant
):
    """End to end against the materialised-Psi reference: each hidden unit and tap is rounded to
    half a step of its row's range (the range / 2 x 5792 at Hd = 32 here), so a score moves by a
    few 1e-4 of the scores' scale.  Bounds: max |error| <= 1e-3 of the largest |score| and rms
    error <= 1e-3 of the scores' std (measured in every variant here: 2.8e-4 and 2.8e-4)."""
    theta = 16
    torch.manual_seed(0)
    corr = LearnedCorrelation(theta)
    for p in corr.parameters():
        torch.nn.init.normal_(p, std=0.4)
    fl = torch.randn(2, theta, 5, width)
    fr = torch.randn(2, theta, 5, width + offset)
    with torch.no_grad():
        ref = learned_reference(fl, fr, max_disp, corr, offset)
        got = learned_fast(fl, fr, max_disp, corr, offset, native=True, int16=True)
    err = (got - ref).abs()
    assert err.max().item() <= 1e-3 * ref.abs().max().item()
    assert err.pow(2).mean().sqrt().item() <= 1e-3 * ref.std().item()


@pytest.mark.parametrize("hd", [4, 16, 64, 128])
def test_int16_sums_at_their_bound_do_not_wrap(hd, corr_variant):
    """Every term and tap equal: each channel's hidden unit and weight sit at the largest
    quantised values, so the integer sums reach their bound (2 Q Wm Hd < 2^31).  A budget of
    2^30 / Hd wrapped to -2^31 for Hd a power of 4 and gave a score of 0 where fp32 gives 16."""
    rows, w, D = 2, 12, 5
    a_all = torch.ones(3 * hd, rows, w)
    b1 = torch.zeros(hd)
    c = torch.ones(hd, rows, w + D + native.PAD)
    v = torch.ones(3, hd)
    i16, f32 = torch.empty(rows, w, D + 1), torch.empty(rows, w, D + 1)
    native_corr.learned_scores(a_all, b1, c, v, 0.0, i16, int16=True)
    native_corr.learned_scores(a_all, b1, c, v, 0.0, f32)
    assert (i16 - f32).abs().max().item() <= 1e-3 * f32.abs().max().item()


def test_rows_with_a_non_finite_term_take_the_fp32_tile(corr_variant):
    """No scale fits an inf: such a row is computed exactly as the fp32 kernel does, the others
    stay int16."""
    torch.manual_seed(4)
    hd, rows, w, D = 32, 3, 40, 12
    a_all = torch.randn(3 * hd, rows, w)
    b1 = torch.randn(hd) * 0.5
    c = torch.randn(hd, rows, w + D + native.PAD)
    c[5, 1, 17] = float("inf")
    v = torch.randn(3, hd) * 0.3
    i16, f32 = torch.empty(rows, w, D + 1), torch.empty(rows, w, D + 1)
    native_corr.learned_scores(a_all, b1, c, v, 0.25, i16, int16=True)
    native_corr.learned_scores(a_all, b1, c, v, 0.25, f32)
    assert torch.equal(i16[1].nan_to_num(), f32[1].nan_to_num())
    assert not i16[1].isfinite().all()  # the inf did reach the scores
    assert not torch.equal(i16[0], f32[0]) and not torch.equal(i16[2], f32[2])


def _terms(seed=5, hd=32, rows=3, w=40, D=12):
    torch.manual_seed(seed)
    return (
        torch.randn(3 * hd, rows, w),
        torch.randn(hd) * 0.5,
        torch.randn(hd, rows, w + D + native.PAD),
        torch.randn(3, hd) * 0.3,
        D,
    )


def _both(a_all, b1, c, v, D):
    rows, w = a_all.shape[1:]
    i16, f32 = torch.empty(rows, w, D + 1), torch.empty(rows, w, D + 1)
    native_corr.learned_scores(a_all, b1, c, v, 0.25, i16, int16=True)
    native_corr.learned_scores(a_all, b1, c, v, 0.25, f32)
    return i16, f32


def test_non_finite_left_terms_biases_and_taps_fall_back_to_fp32(corr_variant):
    """A NaN in a row's left term: that row as fp32; in the hidden bias or a tap (every row sees
    them): the whole result as fp32, so the NaN shows in the scores as it does in fp32."""
    a_all, b1, c, v, D = _terms()
    a_all[3, 2, 7] = float("nan")
    i16, f32 = _both(a_all, b1, c, v, D)
    assert torch.equal(i16[2].nan_to_num(), f32[2].nan_to_num()) and i16[2].isnan().any()
    assert not torch.equal(i16[0], f32[0])
    for name in ("b1", "v"):
        a_all, b1, c, v, D = _terms()
        (b1 if name == "b1" else v).view(-1)[4] = float("nan")
        i16, f32 = _both(a_all, b1, c, v, D)
        assert torch.equal(i16.nan_to_num(), f32.nan_to_num()) and i16.isnan().any(), name


def test_nan_past_the_window_changes_nothing(corr_variant):
    """Columns at and past W + D are read by the last vectors but feed only window positions past
    D: a NaN there must not reach any score (nor make the row fall back)."""
    a_all, b1, c, v, D = _terms()
    w = a_all.shape[2]
    clean, _ = _both(a_all, b1, c, v, D)
    c[:, :, w + D :] = float("nan")
    dirty, _ = _both(a_all, b1, c, v, D)
    assert torch.equal(clean, dirty)


def test_arithmetic_names_what_runs():
    cpu = torch.device("cpu")
    assert arithmetic("fp32", cpu) == "fp32" and arithmetic("bf16", cpu) == "bf16"
    assert arithmetic("int16", cpu) == "int16"
    # the int16 kernel only exists for the learned correlation's C path
    assert arithmetic("int16", cpu, native_kernel=False) == "fp32"
    assert arithmetic("int16", cpu, learned=False) == "fp32"
    assert arithmetic("bf16", cpu) == "bf16"  # explicit bf16 keeps the fp32 correlation
    features = "bf16" if cpu_has_bf16() else ("int8" if int8_features("auto", cpu) else "fp32")
    if int16_correlation("auto", cpu):
        want = "int16" if features == "fp32" else f"{features}+int16"
    else:
        want = features
    assert arithmetic("auto", cpu) == want
    if int8_features("int8", cpu):  # the int8 towers always pair with the int16 correlation
        assert arithmetic("int8", cpu) == "int8+int16"
        assert arithmetic("int8", cpu, native_kernel=False) == "int8"


def test_label_cache_is_keyed_on_the_arithmetic_that_ran(tmp_path):
    """auto shares its labels with the precision it resolves to, never with another one."""
    rng = np.random.default_rng(1)
    left = rng.random((24, 64)).astype(np.float32)
    right = np.roll(left, -3, axis=1)
    cache = LabelCache(tmp_path)
    fp32 = StereoMatcher.from_checkpoint(inference=InferenceConfig(precision="fp32"))

    def run(precision):
        m = StereoMatcher(fp32.model, inference=InferenceConfig(precision=precision))
        cached_node_output(m, cache, "w", left, right, 16)
        return len(list(tmp_path.glob("*.npz")))

    assert run("auto") == 1
    resolved = arithmetic("auto", torch.device("cpu"))
    explicit = {"int8+int16": "int8"}.get(resolved, resolved)
    if explicit in ("fp32", "int16", "bf16", "int8"):
        assert run(explicit) == 1  # a cache hit (bf16+int16 has no explicit precision)
    n = 1
    for other in ("fp32", "int16", "bf16", "int8"):
        if other != explicit:  # another arithmetic's labels are computed anew
            n += 1
            assert run(other) == n, other


def test_auto_with_native_kernel_off_never_loads_the_kernels(monkeypatch):
    """native_kernel: false is the torch path: deciding auto's int16 must not build or load the
    C library (a compile, and a missing-kernel warning, on a robot that switched it off)."""
    loads = []
    monkeypatch.setattr(native_corr, "library", lambda: loads.append(1))
    monkeypatch.setattr(native_corr, "_bf16_ok", {})
    rng = np.random.default_rng(0)
    left = rng.random((24, 64)).astype(np.float32)
    m = StereoMatcher.from_checkpoint(
        inference=InferenceConfig(precision="auto", native_kernel=False, use_compile=False)
    )
    m.cost_volume(left, np.roll(left, -3, axis=1), 16)
    assert not loads
    # and where the chosen build has no bf16 kernel, asking whether it runs loads nothing either
    if "amx_bf16" not in native_corr.isa.choose(native_corr.SOURCE).needs:
        assert not native_corr.bf16_kernel_usable() and not loads


def test_precision_int16_and_auto_choose_the_int16_kernel(monkeypatch):
    calls = []
    real = native_corr.learned_scores
    monkeypatch.setattr(
        native_corr,
        "learned_scores",
        lambda *a, **k: (calls.append(k.get("int16", False)), real(*a, **k))[1],
    )
    rng = np.random.default_rng(0)
    left = rng.random((24, 64)).astype(np.float32)
    right = np.roll(left, -3, axis=1)
    m = StereoMatcher.from_checkpoint(inference=InferenceConfig(precision="int16"))
    for precision in ("int16", "fp32", "auto"):
        calls.clear()
        m.inference = InferenceConfig(precision=precision)
        m.compute(left, right, 16)
        with torch.no_grad():
            amx = native_corr.serves_bf16(
                torch.zeros(1, dtype=torch.bfloat16), m.model.corr.hidden.out_channels
            )
        if precision == "auto" and amx:
            # bf16 features on AMX: the bf16 kernel, neither the fp32 nor the int16 one
            assert not calls, calls
            continue
        want = precision == "int16" or (
            precision == "auto" and int16_correlation("auto", m.device)
        )
        assert calls and all(k == want for k in calls), (precision, calls)
    cpu = torch.device("cpu")
    assert int16_correlation("int16", cpu) and not int16_correlation("fp32", cpu)
    variant = native_corr.isa.choose("corr_kernel.c").name
    x86 = native_corr.isa.machine() in ("x86_64", "amd64")
    # auto: wherever the variant has a native 16-bit multiply-add and the bf16 AMX kernel does not
    # take auto's bf16 features; with or without bf16 features (Zen 4: bf16 + int16)
    fast = variant in {"avx2", "avx512", "avx512vnni", "amx"} or (variant == "generic" and x86)
    native_corr.use_bf16_kernel(False)  # as STEREOWIDE_BF16_KERNEL=0, or AMX without tile state
    try:
        assert int16_correlation("auto", cpu) == fast
    finally:
        native_corr.use_bf16_kernel(True)
    amx_kernel = variant == "amx" and native_corr.bf16_kernel_usable()
    assert int16_correlation("auto", cpu) == (fast and not amx_kernel)
    assert not int16_correlation("int16", torch.device("meta"))  # only the CPU kernel has it


@pytest.fixture(scope="module")
def tsukuba():
    assert (DATA / "middlebury" / "tsukuba").is_dir(), f"shared data expected at {DATA}"
    return load_entry(DATA, "middlebury/tsukuba")


@pytest.mark.parametrize("refine", ["none", "sgm"])
def test_int16_keeps_the_errors_on_a_real_frame(tsukuba, refine):
    """As bf16's bound (test_precision.py): no error column moves by more than 0.15 points."""
    fp32 = StereoMatcher.from_checkpoint(
        inference=InferenceConfig(use_compile=False, precision="fp32")
    )
    i16 = StereoMatcher(
        fp32.model, inference=InferenceConfig(use_compile=False, precision="int16")
    )
    rc = ReadoutConfig(refine=refine)
    rows, results = [], [m.compute(tsukuba.left, tsukuba.right, 16, rc) for m in (fp32, i16)]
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
    for k in rows[0]:
        if k.endswith("EPE all"):
            assert abs(rows[0][k] - rows[1][k]) < 0.02, k
        else:
            assert abs(rows[0][k] - rows[1][k]) <= 0.15, (k, rows[0][k], rows[1][k])
    # int16 really ran: the rounding changes some pixels
    changed = float((results[1].disparity != results[0].disparity).mean())
    assert 0.0 < changed < 0.05

"""The C learned-correlation kernel against the materialised-Psi reference, and its fallbacks."""

import os
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from stereowide_ros import InferenceConfig, NetworkConfig, StereoMatcher, StereoNetwork
from stereowide_ros.model import native
from stereowide_ros.model.native import corr as native_corr
from stereowide_ros.model.native import loader
from stereowide_ros.model.correlation import (
    LearnedCorrelation,
    inner_product,
    inner_product_reference,
    learned_fast,
    learned_reference,
)
from stereowide_ros.model.siamese import SiameseConfig


@pytest.fixture(scope="module", autouse=True)
def kernel():
    if shutil.which(os.environ.get("CC", "gcc")) is None and shutil.which("cc") is None:
        pytest.skip("no C compiler on this machine: the native kernel cannot be built")
    lib = native.library()
    assert lib is not None, "a compiler is present, so the kernel must build"
    return lib


def _corr(theta, seed=0):
    torch.manual_seed(seed)
    corr = LearnedCorrelation(theta)
    for p in corr.parameters():
        torch.nn.init.normal_(p, std=0.4)
    return corr


@pytest.mark.parametrize("max_disp", [1, 7, 64, 100])
@pytest.mark.parametrize("width", [5, 37, 90])
@pytest.mark.parametrize("offset", [0, 6])
@pytest.mark.parametrize("budget", [1e-4, 512.0])
def test_native_matches_reference(max_disp, width, offset, budget, corr_variant):
    theta = 16
    corr = _corr(theta)
    torch.manual_seed(1)
    fl = torch.randn(2, theta, 5, width)
    fr = torch.randn(2, theta, 5, width + offset)
    with torch.no_grad():
        ref = learned_reference(fl, fr, max_disp, corr, offset)
        # a tiny budget: one row per chunk; the default: all 5 rows in one chunk, whose flat layout
        # must keep each row's taps out of its neighbours'; batch 2 exercises the per-item loop
        fast = learned_fast(fl, fr, max_disp, corr, offset, memory_budget_mb=budget, native=True)
    assert fast.shape == ref.shape
    assert (fast - ref).abs().max().item() <= 1e-4
    for d in (0, max_disp):  # the one-tap-fewer edges, singled out
        assert torch.allclose(fast[:, d], ref[:, d], atol=1e-4)
    assert torch.allclose(
        fast[..., : min(width, max_disp + 1)], ref[..., : min(width, max_disp + 1)], atol=1e-4
    )


@pytest.mark.parametrize("max_disp", [1, 7, 100])
@pytest.mark.parametrize("width", [5, 90])
@pytest.mark.parametrize("offset", [0, 6])
@pytest.mark.parametrize("channels_last", [False, True])
def test_native_inner_product_matches_reference(
    max_disp, width, offset, channels_last, corr_variant
):
    torch.manual_seed(2)
    fl, fr = torch.randn(2, 16, 5, width), torch.randn(2, 16, 5, width + offset)
    if channels_last:
        fl, fr = (
            fl.contiguous(memory_format=torch.channels_last),
            fr.contiguous(memory_format=torch.channels_last),
        )
    with torch.no_grad():
        fast = inner_product(fl, fr, max_disp, offset, memory_budget_mb=1e-4, native=True)
    ref = inner_product_reference(fl, fr, max_disp, offset)
    assert fast.shape == ref.shape
    assert (fast - ref).abs().max().item() <= 1e-4


def test_native_reads_channels_last_features_and_is_really_used(monkeypatch):
    corr = _corr(64, seed=3)
    fl = torch.randn(1, 64, 19, 70).contiguous(memory_format=torch.channels_last)
    fr = torch.randn(1, 64, 19, 70).contiguous(memory_format=torch.channels_last)
    calls = []
    real = native_corr.learned_scores
    monkeypatch.setattr(
        native_corr, "learned_scores", lambda *a, **k: (calls.append(a[5].shape), real(*a, **k))[1]
    )
    with torch.no_grad():
        fast = learned_fast(fl, fr, 40, corr, native=True)
        assert calls, "the native kernel was not called"
        n = len(calls)
        torch_path = learned_fast(fl, fr, 40, corr, native=False)
        assert len(calls) == n  # native=False never touches it
    assert torch.allclose(fast, learned_reference(fl, fr, 40, corr), atol=1e-4)
    assert torch.allclose(fast, torch_path, atol=1e-4)


def test_training_never_uses_the_native_kernel(monkeypatch):
    """The kernel has no backward: with autograd on, the differentiable torch form must run."""
    monkeypatch.setattr(
        native_corr,
        "learned_scores",
        lambda *a: pytest.fail("native kernel used with grad enabled"),
    )
    corr = _corr(8)
    fl = torch.randn(1, 8, 2, 20, requires_grad=True)
    out = learned_fast(fl, torch.randn(1, 8, 2, 20), 6, corr, native=True)
    out.sum().backward()
    assert fl.grad is not None and fl.grad.abs().sum() > 0


def test_matcher_native_and_torch_paths_agree():
    # fp32: the C kernel against the torch paths (the bf16 kernel has its own tests below)
    torch.manual_seed(0)
    net = StereoNetwork(NetworkConfig(SiameseConfig(variant="S4")))
    rng = np.random.default_rng(0)
    left = rng.random((23, 61)).astype(np.float32)
    right = np.roll(left, -3, axis=1)
    a = StereoMatcher(
        net, inference=InferenceConfig(use_compile=False, native_kernel=True, precision="fp32")
    )
    b = StereoMatcher(
        net, inference=InferenceConfig(use_compile=False, native_kernel=False, precision="fp32")
    )
    ca, cb = a.cost_volume(left, right, 20), b.cost_volume(left, right, 20)
    assert torch.allclose(ca, cb, atol=1e-4)
    inner = StereoNetwork(NetworkConfig(SiameseConfig(variant="S4"), correlation="inner"))
    a = StereoMatcher(
        inner, inference=InferenceConfig(use_compile=False, native_kernel=True, precision="fp32")
    )
    b = StereoMatcher(
        inner, inference=InferenceConfig(use_compile=False, native_kernel=False, precision="fp32")
    )
    assert torch.allclose(
        a.cost_volume(left, right, 20), b.cost_volume(left, right, 20), atol=1e-3
    )


def test_kernel_refuses_inconsistent_buffers():
    rows, w, hd, d = 2, 8, 4, 3
    a = torch.zeros(3 * hd, rows, w)
    c = torch.zeros(hd, rows, w + d + native.PAD - 1)  # one column too few for the last vector
    v = torch.zeros(3, hd)
    out = torch.empty(rows, w, d + 1)
    with pytest.raises(ValueError, match="inconsistent shapes"):
        native.learned_scores(a, torch.zeros(hd), c, v, 0.0, out)
    native.learned_scores(
        a, torch.zeros(hd), torch.zeros(hd, rows, w + d + native.PAD), v, 0.0, out
    )  # enough
    assert torch.equal(out, torch.zeros_like(out))
    with pytest.raises(ValueError, match="float32"):
        native.learned_scores(
            a.double(), torch.zeros(hd), torch.zeros(rows, hd, w + d + native.PAD), v, 0.0, out
        )


def test_build_is_cached_per_source(tmp_path, monkeypatch):
    monkeypatch.setenv("STEREOWIDE_CACHE", str(tmp_path))
    so = native.build()
    mtime = so.stat().st_mtime_ns
    assert native.build() == so and so.stat().st_mtime_ns == mtime  # second call: no rebuild
    src = tmp_path / "k.c"
    src.write_text(
        loader.Path(str(loader.resources.files(loader.PACKAGE) / loader.SOURCE)).read_text()
        + "\n/* changed */\n"
    )
    assert native.build(src) != so  # another source, another library


def _run(code: str, **env) -> subprocess.CompletedProcess:
    full = {**os.environ, **env}
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        env=full,
        timeout=300,
    )


FALLBACK = """
    import logging, torch
    logging.basicConfig(level=logging.WARNING)
    from stereowide_ros.model import native
    from stereowide_ros.model.correlation import (
        LearnedCorrelation, learned_fast, learned_reference)
    assert native.library() is None
    torch.manual_seed(0)
    corr = LearnedCorrelation(8)
    fl, fr = torch.randn(1, 8, 3, 30), torch.randn(1, 8, 3, 30)
    with torch.no_grad():
        out = learned_fast(fl, fr, 9, corr, native=True)
        assert torch.allclose(out, learned_reference(fl, fr, 9, corr), atol=1e-4)
    print("fallback ok")
"""


def test_no_compiler_falls_back_to_torch_with_a_warning(tmp_path):
    r = _run(FALLBACK, CC=str(tmp_path / "no-such-cc"), STEREOWIDE_CACHE=str(tmp_path / "cache"))
    assert r.returncode == 0, r.stderr
    assert "fallback ok" in r.stdout
    assert "native correlation kernel unavailable" in r.stderr and "no C compiler" in r.stderr


def test_native_can_be_switched_off_by_environment(tmp_path):
    r = _run(FALLBACK, STEREOWIDE_NATIVE="0", STEREOWIDE_CACHE=str(tmp_path / "cache"))
    assert r.returncode == 0, r.stderr
    assert "fallback ok" in r.stdout
    assert not (tmp_path / "cache").exists()  # nothing was built


@pytest.mark.parametrize("max_disp", [1, 16, 64, 228])
@pytest.mark.parametrize("width", [5, 40, 300])
def test_native_peak_matches_torch(max_disp, width, corr_variant):
    from stereowide_ros.model.readout import _peak

    torch.manual_seed(3)
    # the layout the C paths write: (B, H, W, D+1) contiguous, seen as (B, D+1, H, W); scores
    # spread over a wide range so the log-sum-exp sees both dominant and underflowing terms
    vol = (torch.randn(2, 3, width, max_disp + 1) * 30).permute(0, 3, 1, 2)
    vol[0, :, 1, 2] = float("nan")  # broken pixels: invalid in both
    vol[1, min(max_disp, width - 1) // 2, 2, width - 1] = float(
        "nan"
    )  # at the last x: the vector path
    with torch.no_grad():
        best, idx, lse = native.peak_scores(vol.permute(0, 2, 3, 1))
        rb, ri, rl = _peak(vol)
    finite = torch.isfinite(rb)
    assert (
        torch.equal(finite, torch.isfinite(best))
        and not finite[0, 1, 2]
        and not finite[1, 2, width - 1]
    )
    assert torch.equal(best[finite], rb[finite])
    assert torch.equal(idx, ri)  # NaN pixels too: the first NaN's index, as torch
    assert torch.allclose(lse[finite], rl[finite], rtol=1e-6, atol=1e-5)
    assert int(idx[..., 0].max()) == 0  # x = 0 sees d = 0 only


def test_readout_native_equals_torch_readout():
    from stereowide_ros.model.readout import ReadoutConfig, readout

    torch.manual_seed(4)
    vol = (torch.randn(1, 6, 50, 41) * 5).permute(
        0, 3, 1, 2
    )  # (B, H, W, D+1) memory, as the C paths write
    for cfg in (
        ReadoutConfig(),
        ReadoutConfig(confidence_threshold=0.3),
        ReadoutConfig(subpixel=True, lr_check=True),
    ):
        with torch.no_grad():
            a, b = readout(vol, cfg, native=True), readout(vol, cfg, native=False)
        assert torch.equal(a.disparity, b.disparity) and torch.equal(a.valid, b.valid)
        assert torch.allclose(a.confidence, b.confidence, atol=1e-6)


def test_readout_uses_native_peak(monkeypatch):
    from stereowide_ros.model import readout as readout_module

    calls = []
    real = native.peak_scores
    monkeypatch.setattr(native, "peak_scores", lambda v: (calls.append(v.shape), real(v))[1])
    vol = torch.randn(1, 7, 9, 11).permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)
    with torch.no_grad():
        readout_module.readout(vol, native=True)
        readout_module.readout(
            vol.contiguous(), native=True
        )  # another layout: the torch pass serves it
    assert calls == [(1, 9, 11, 7)]


@pytest.mark.parametrize("corr_kind", ["learned", "inner"])
@pytest.mark.parametrize("max_disp,width", [(1, 9), (20, 37), (64, 50), (100, 130), (228, 300)])
def test_peak_only_kernels_match_volume_peak(corr_kind, max_disp, width, corr_variant):
    from stereowide_ros.model.correlation import inner_product_peak, learned_peak

    corr = _corr(16)
    torch.manual_seed(5)
    fl, fr = torch.randn(2, 16, 4, width), torch.randn(2, 16, 4, width)
    with torch.no_grad():
        if corr_kind == "learned":
            vol = learned_fast(fl, fr, max_disp, corr, native=True)
            got = learned_peak(fl, fr, max_disp, corr)
        else:
            vol = inner_product(fl, fr, max_disp, native=True)
            got = inner_product_peak(fl, fr, max_disp)
        want = native.peak_scores(vol.permute(0, 2, 3, 1))
    assert got is not None
    for g, w_ in zip(got, want):  # the same scores, the same per-pixel routine: identical
        assert torch.equal(g, w_)


def test_matcher_default_readout_never_stores_the_volume(monkeypatch):
    torch.manual_seed(0)
    m = StereoMatcher(StereoNetwork(NetworkConfig()), inference=InferenceConfig(use_compile=False))
    rng = np.random.default_rng(0)
    left = rng.random((24, 70)).astype(np.float32)
    right = np.roll(left, -4, axis=1)
    with torch.no_grad():
        vol = m.cost_volume(left, right, 16)
        ref = __import__("stereowide_ros.model.readout", fromlist=["readout"]).readout(
            vol, native=True
        )
    peak_calls = []
    real = native_corr._outputs

    def outputs(*a):
        if not a[-1]:
            pytest.fail("volume allocated")
        peak_calls.append(a[1:4])
        return real(*a)

    monkeypatch.setattr(native_corr, "_outputs", outputs)
    res = m.compute(left, right, 16)
    assert peak_calls == [(1, 24, 70)]
    assert np.array_equal(res.disparity, ref.disparity[0].numpy())
    assert np.array_equal(res.valid, ref.valid[0].numpy())
    assert np.allclose(res.confidence, ref.confidence[0].numpy(), atol=1e-6)


# --- the kernel cache: another local user must not get a library of theirs loaded into the node
# ---

PLANTED = b"not a library: planted by another user\n"


@pytest.fixture(scope="module")
def so_name(tmp_path_factory):
    """The file name build() gives the kernel on this machine (what an attacker can compute)."""
    import unittest.mock

    with unittest.mock.patch.dict(
        os.environ, {"STEREOWIDE_CACHE": str(tmp_path_factory.mktemp("keycache"))}
    ):
        return native.build().name


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """STEREOWIDE_CACHE and the temp folder (the /tmp fallback, mkdtemp) inside tmp_path."""
    import tempfile

    (tmp_path / "tmp").mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    monkeypatch.setattr(loader, "_fresh", None, raising=False)
    monkeypatch.setenv("STEREOWIDE_CACHE", str(tmp_path / "home"))
    return tmp_path


def _assert_private_kernel(so, uid=None):
    import ctypes
    import stat as st_

    st = os.lstat(so)
    assert st_.S_ISREG(st.st_mode) and st.st_uid == (os.geteuid() if uid is None else uid)
    assert st.st_mode & 0o022 == 0, oct(st.st_mode)
    assert so.read_bytes() != PLANTED
    assert ctypes.CDLL(str(so)).learned_scores  # a real, loadable build
    d = os.stat(so.parent)
    assert d.st_uid == os.geteuid() and d.st_mode & 0o077 == 0, oct(d.st_mode)


def test_cache_dir_is_created_private(cache):
    so = native.build()
    assert so.parent == cache / "home" / "stereowide_ros"
    assert so.parent.stat().st_mode & 0o777 == 0o700
    _assert_private_kernel(so)


def test_tmp_fallback_is_created_private(cache):
    (cache / "home").write_text(
        "a file where the cache folder's parent should be"
    )  # ~/.cache cannot be created
    so = native.build()
    assert so.parent == cache / "tmp" / f"stereowide_ros-{os.getuid()}"
    assert so.parent.stat().st_mode & 0o777 == 0o700
    _assert_private_kernel(so)


@pytest.mark.parametrize("where", ["home", "tmp"])
def test_world_writable_cache_dir_is_refused(cache, so_name, where, caplog):
    if where == "tmp":
        (cache / "home").write_text("blocks the cache folder")
        d = cache / "tmp" / f"stereowide_ros-{os.getuid()}"
    else:
        d = cache / "home" / "stereowide_ros"
    d.mkdir(parents=True)
    d.chmod(0o777)  # anyone may have planted or may swap files here
    (d / so_name).write_bytes(PLANTED)
    (d / so_name).chmod(0o755)
    with caplog.at_level("WARNING", logger=loader.__name__):
        so = native.build()
    assert (
        so.parent != d
        and so.parent.parent == cache / "tmp"
        and so.parent.name.startswith("stereowide_ros-")
    )
    assert "refusing kernel cache" in caplog.text and "writable" in caplog.text
    assert (d / so_name).read_bytes() == PLANTED  # the refused folder is not even written to
    assert sorted(p.name for p in d.iterdir()) == [so_name]
    _assert_private_kernel(so)


def test_cache_dir_of_another_owner_is_refused(cache, so_name, monkeypatch):
    d = cache / "home" / "stereowide_ros"
    d.mkdir(parents=True, mode=0o700)
    (d / so_name).write_bytes(PLANTED)
    (d / so_name).chmod(0o755)
    if os.geteuid() == 0:
        os.chown(d / so_name, 12345, -1)
        os.chown(d, 12345, -1)
    else:  # play the folder's other owner by changing who we are
        me = os.geteuid()
        monkeypatch.setattr(loader, "_uid", lambda: me + 1)
    so = native.build()
    assert so.parent != d and (d / so_name).read_bytes() == PLANTED
    if os.geteuid() == 0:
        _assert_private_kernel(so)


@pytest.mark.parametrize("plant", ["mode 666", "other owner", "symlink"])
def test_planted_library_is_not_loaded_but_rebuilt(cache, so_name, plant, tmp_path, caplog):
    d = cache / "home" / "stereowide_ros"
    d.mkdir(parents=True, mode=0o700)
    target = d / so_name
    if plant == "symlink":
        elsewhere = tmp_path / "elsewhere.so"
        elsewhere.write_bytes(PLANTED)
        target.symlink_to(elsewhere)
    else:
        target.write_bytes(PLANTED)
        target.chmod(0o666 if plant == "mode 666" else 0o755)
        if plant == "other owner":
            if os.geteuid() != 0:
                pytest.skip("giving a file to another user needs root")
            os.chown(target, 12345, -1)
    with caplog.at_level("WARNING", logger=loader.__name__):
        so = native.build()
    assert so == target  # rebuilt in place, in the (private) cache
    assert "not loading cached kernel" in caplog.text
    _assert_private_kernel(so)
    if plant == "symlink":
        assert elsewhere.read_bytes() == PLANTED  # the link was replaced, its target left alone
    mtime = so.stat().st_mtime_ns
    assert (
        native.build() == so and so.stat().st_mtime_ns == mtime
    )  # the rebuilt one is trusted: no rebuild


def test_symlinked_tmp_cache_of_another_user_is_refused(cache, so_name):
    if os.geteuid() != 0:
        pytest.skip("a symlink of another user needs root to make")
    (cache / "home").write_text("blocks the cache folder")
    mine = cache / "mine"  # a folder of ours the attacker points us at
    mine.mkdir(mode=0o700)
    link = cache / "tmp" / f"stereowide_ros-{os.getuid()}"
    link.symlink_to(mine)
    os.chown(link, 12345, -1, follow_symlinks=False)
    so = native.build()
    assert so.parent != mine and list(mine.iterdir()) == []
    _assert_private_kernel(so)


SQUATTED = """
    import os, logging, tempfile, torch
    logging.basicConfig(level=logging.WARNING)
    from stereowide_ros.model import native
    from stereowide_ros.model.correlation import (
        LearnedCorrelation, learned_fast, learned_reference)
    lib = native.library()
    assert lib is not None, "the kernel must still be built, in a private folder"
    torch.manual_seed(0)
    corr = LearnedCorrelation(8)
    fl, fr = torch.randn(1, 8, 3, 30), torch.randn(1, 8, 3, 30)
    with torch.no_grad():
        fast = learned_fast(fl, fr, 9, corr, native=True)
        assert torch.allclose(fast, learned_reference(fl, fr, 9, corr), atol=1e-4)
    print("kernel ok", lib._name)
"""


def test_squatted_tmp_cache_still_gives_a_working_kernel(tmp_path, so_name):
    """End to end, as the node starts: ~/.cache unusable, /tmp/stereowide_ros-<uid> planted by
    someone else: the planted file is never loaded and the native kernel still works."""
    tmp = tmp_path / "tmp"
    d = tmp / f"stereowide_ros-{os.getuid()}"
    d.mkdir(parents=True)
    d.chmod(0o777)
    (d / so_name).write_bytes(PLANTED)
    (tmp_path / "home").write_text("blocks the cache folder")
    r = _run(SQUATTED, STEREOWIDE_CACHE=str(tmp_path / "home"), TMPDIR=str(tmp))
    assert r.returncode == 0, r.stderr
    assert "kernel ok" in r.stdout and "refusing kernel cache" in r.stderr
    # a path *inside* d (mkdtemp's private folder may share d's name as a prefix:
    # stereowide_ros-0xyz)
    assert f"{d}{os.sep}" not in r.stdout.split("kernel ok", 1)[1]
    assert list(tmp.iterdir()) == [d]  # the private build folder was removed at exit


@pytest.mark.parametrize("native_peak", [True, False])
def test_subpixel_lands_on_the_sixteenth_grid(native_peak):
    """The parabola through (1, -1), (2, 0), (3, -2) peaks at 2 - 1/6 = 1.8333...: published as
    29/16 = 1.8125 (delta_d = 1/16), so dropping the quantisation, or rounding to another step,
    fails."""
    from stereowide_ros.model.readout import ReadoutConfig, readout

    cost = torch.full((1, 6, 1, 8), -10.0)
    cost[0, 1:4, 0, 6] = torch.tensor([-1.0, 0.0, -2.0])  # d = 2 peak, off-grid vertex
    cost[0, 3:6, 0, 7] = torch.tensor(
        [-2.0, 0.0, -1.0]
    )  # d = 4 peak, the other side: 4 + 1/6 -> 67/16
    vol = cost.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)  # the C paths' layout
    with torch.no_grad():
        r = readout(vol, ReadoutConfig(subpixel=True), native=native_peak)
    assert r.disparity[0, 0, 6].item() == 29 / 16 and r.disparity[0, 0, 7].item() == 67 / 16
    q = r.disparity[r.valid] * 16
    assert torch.equal(q, torch.round(q))


# --- the bf16 learned-correlation kernel (precision bf16 / auto, AMX-BF16) ---


def _bf16_or_skip():
    with torch.no_grad():
        ok = native_corr.serves_bf16(torch.zeros(1, 1, 1, 1, dtype=torch.bfloat16), 128)
    if not ok:
        pytest.skip("no AMX-BF16 here (or the tile state was refused): the bf16 kernel cannot run")


def _rounded_reference(nk, ck, v, b2, D):
    """The bf16 kernel's math in fp32 from the same bf16 terms, written out: hidden unit
    relu(c(x + i) - nA(x)) with the edge terms at i = D (d = 0) and i = 0 (d = D), the output
    taps v rounded to bf16, s(d) = b2 + g_-1(d - 1) + g_0(d) + g_+1(d + 1)."""
    n_a, n_0, n_d = (t.float() for t in nk)  # (R, W, Hd)
    rows, w, hd = n_a.shape
    c = ck.float()[:, : w + D]
    vr = v.bfloat16().float()
    cw = c.unfold(1, D + 1, 1)[:, :w].permute(0, 1, 3, 2)  # (R, W, D+1 window positions i, Hd)
    h = torch.relu(cw - n_a[:, :, None])
    h[:, :, D] = torch.relu(cw[:, :, D] - n_0)
    h[:, :, 0] = torch.relu(cw[:, :, 0] - n_d)
    g = h @ vr.t()  # (R, W, D+1, 3) in i-order
    gd = g.flip(2)  # d-order: gd[..., d, t] = g at i = D - d
    s = gd[..., 1] + b2
    s[..., 1:] += gd[..., :-1, 0]  # tap k = -1 reads d - 1
    s[..., :-1] += gd[..., 1:, 2]  # tap k = +1 reads d + 1
    return s


@pytest.mark.parametrize("max_disp", [1, 7, 64, 100, 228])
@pytest.mark.parametrize("width", [5, 37, 90])
@pytest.mark.parametrize("hd", [32, 128])
def test_bf16_kernel_matches_its_rounded_reference(max_disp, width, hd):
    """The kernel's logic (bit tricks for the max, AMX tiles, edges, peak mode) against the same
    arithmetic in torch from the same bf16 inputs: only the fp32 summation order differs, so the
    tolerance is fp32 rounding of sums of |v| |nA| (~1e-6 relative), with margin: 1e-4 of the
    scores' scale."""
    _bf16_or_skip()
    torch.manual_seed(6)
    rows, D = 3, max_disp
    nk = torch.randn(3, rows, width, hd).bfloat16()
    ck = torch.randn(rows, width + D + native.PAD, hd).bfloat16()
    v = torch.randn(3, hd) * 0.3
    out = torch.empty(rows, width, D + 1)
    native_corr.learned_scores_bf16(nk, ck, v, 0.25, out)
    ref = _rounded_reference(nk, ck, v, 0.25, D)
    assert (out - ref).abs().max().item() <= 1e-4 * ref.abs().max().item()
    peak = (torch.empty(rows, width), torch.empty(rows, width, dtype=torch.int64))
    peak = (*peak, torch.empty(rows, width))
    native_corr.learned_scores_bf16(nk, ck, v, 0.25, None, peak, D)
    # the peak mode skips the invisible disparities only: the same scores, the same peak
    want = native.peak_scores(out[None].contiguous())
    for got, w_ in zip(peak, want):
        assert torch.equal(got, w_[0])


@pytest.mark.parametrize("max_disp", [1, 7, 64, 100])
@pytest.mark.parametrize("width", [5, 37, 90])
@pytest.mark.parametrize("offset", [0, 6])
@pytest.mark.parametrize("theta,budget", [(16, 1e-4), (64, 512.0), (8, 512.0)])
def test_bf16_path_matches_the_reference_within_bf16_rounding(
    max_disp, width, offset, theta, budget
):
    """End to end (projections, tap sums, kernel; chunking, batch, offset, padded Hd for theta 8)
    against the materialised-Psi reference on the same (bf16-exact) features.  The bf16 path
    rounds each projection (oneDNN's bf16 GEMM output), the summed right term c, the left term
    and v to bf16: each is a relative error of at most 2^-9, so a score moves by a few 2^-9 of
    the magnitudes summed into it.  Bounds: max |error| <= 2^-6 of the largest |score| and rms
    error <= 2^-7 of the scores' std (measured here: about 0.4 % and 0.4 %)."""
    _bf16_or_skip()
    corr = _corr(theta, seed=7)
    for p in corr.parameters():
        torch.nn.init.normal_(p, std=0.15)
    torch.manual_seed(8)
    cl = torch.channels_last
    fl = torch.randn(2, theta, 5, width).bfloat16().contiguous(memory_format=cl)
    fr = torch.randn(2, theta, 5, width + offset).bfloat16().contiguous(memory_format=cl)
    calls = []
    real = native_corr.learned_scores_bf16

    def counted(*a, **k):
        calls.append(1)
        return real(*a, **k)

    with torch.no_grad(), pytest.MonkeyPatch.context() as mp:
        mp.setattr(native_corr, "learned_scores_bf16", counted)
        fast = learned_fast(fl, fr, max_disp, corr, offset, memory_budget_mb=budget, native=True)
        ref = learned_reference(fl.float(), fr.float(), max_disp, corr, offset)
    assert calls, "the bf16 kernel was not used"
    assert fast.dtype == torch.float32 and fast.shape == ref.shape
    err = fast - ref
    assert err.abs().max().item() <= 2**-6 * ref.abs().max().item()
    assert err.pow(2).mean().sqrt().item() <= 2**-7 * ref.std().item()


def test_bf16_features_without_the_bf16_kernel_take_the_fp32_kernel_exactly(monkeypatch):
    """Where the bf16 kernel cannot run (no AMX, refused tile state, Hd > 128), bf16 features are
    cast to fp32 (exact) and go through today's fp32 kernel: the same scores as fp32 features."""
    from stereowide_ros.model.native import isa

    monkeypatch.setattr(native_corr, "_bf16_ok", dict.fromkeys(isa.VARIANTS, False))
    corr = _corr(16, seed=9)
    torch.manual_seed(10)
    fl = torch.randn(1, 16, 4, 50).bfloat16()
    fr = torch.randn(1, 16, 4, 50).bfloat16()
    with torch.no_grad():
        a = learned_fast(fl, fr, 20, corr, native=True)
        b = learned_fast(fl.float(), fr.float(), 20, corr, native=True)
    assert torch.equal(a, b)


def test_fp32_precision_never_uses_the_bf16_kernel(monkeypatch):
    monkeypatch.setattr(
        native_corr, "learned_scores_bf16", lambda *a, **k: pytest.fail("bf16 kernel in fp32")
    )
    torch.manual_seed(0)
    net = StereoNetwork(NetworkConfig(SiameseConfig(variant="S4")))
    rng = np.random.default_rng(1)
    left = rng.random((20, 64)).astype(np.float32)
    m = StereoMatcher(net, inference=InferenceConfig(use_compile=False, precision="fp32"))
    m.compute(left, np.roll(left, -3, axis=1), 16)


def test_bf16_precision_uses_the_bf16_kernel_where_it_can(monkeypatch):
    _bf16_or_skip()
    calls = []
    real = native_corr.learned_scores_bf16
    monkeypatch.setattr(
        native_corr, "learned_scores_bf16", lambda *a, **k: (calls.append(1), real(*a, **k))[1]
    )
    torch.manual_seed(0)
    net = StereoNetwork(NetworkConfig(SiameseConfig(variant="S4")))
    rng = np.random.default_rng(1)
    left = rng.random((20, 64)).astype(np.float32)
    m = StereoMatcher(net, inference=InferenceConfig(use_compile=False, precision="bf16"))
    m.compute(left, np.roll(left, -3, axis=1), 16)
    assert calls


def test_bf16_kernel_refuses_inconsistent_buffers():
    _bf16_or_skip()
    rows, w, hd, d = 2, 8, 32, 3
    nk = torch.zeros(3, rows, w, hd, dtype=torch.bfloat16)
    v = torch.zeros(3, hd)
    out = torch.empty(rows, w, d + 1)
    short = torch.zeros(rows, w + d + native.PAD - 1, hd, dtype=torch.bfloat16)
    with pytest.raises(ValueError, match="inconsistent shapes"):
        native_corr.learned_scores_bf16(nk, short, v, 0.0, out)
    odd = torch.zeros(3, rows, w, 48, dtype=torch.bfloat16)  # not a multiple of 32 channels
    with pytest.raises(ValueError, match="inconsistent shapes"):
        native_corr.learned_scores_bf16(
            odd, torch.zeros(rows, w + d + native.PAD, 48, dtype=torch.bfloat16), v, 0.0, out
        )
    with pytest.raises(ValueError, match="bf16"):
        native_corr.learned_scores_bf16(nk.float(), short.float(), v, 0.0, out)
    ck = torch.zeros(rows, w + d + native.PAD, hd, dtype=torch.bfloat16)
    native_corr.learned_scores_bf16(nk, ck, v, 0.0, out)  # enough
    assert torch.equal(out, torch.zeros_like(out))

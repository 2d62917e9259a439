"""The kernels' instruction-set variants (model/native/isa.py): the choice per CPU, the
STEREOWIDE_ISA override and its refusals, every variant against the generic C (natively, the
aarch64 ones under qemu-user, the x86 ones also on older x86 CPUs qemu-user emulates), the
libraries an install builds, and what the node says about the kernels it runs (its log and
/diagnostics, over real DDS)."""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from stereowide_ros.model.native import corr, isa, kernels, loader
from stereowide_ros.model.native import sgm as native_sgm

# /proc/cpuinfo flags of the machines we meet (abridged to what matters)
EPYC_AVX2 = frozenset(
    "fpu sse sse2 ssse3 sse4_1 sse4_2 avx avx2 fma bmi1 bmi2 f16c abm movbe xsave".split()
)
SKYLAKE_AVX512 = EPYC_AVX2 | {"avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl"}
SAPPHIRE_RAPIDS = SKYLAKE_AVX512 | {"amx_tile", "amx_bf16", "avx512_bf16", "avx512_vnni"}
ZEN4 = SKYLAKE_AVX512 | {"avx512_bf16", "avx512_vnni"}  # AMD EPYC 9004: VNNI, no AMX
OLD_X86 = frozenset("fpu sse sse2 ssse3 sse4_1 sse4_2 avx".split())  # Sandy Bridge: no AVX2
GRAVITON = frozenset("fp asimd evtstrm aes pmull sha1 sha2 crc32 atomics".split())

NATIVE = Path(corr.__file__).parent
REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    "flags,mach,want_corr,want_sgm",
    [
        (EPYC_AVX2, "x86_64", "avx2", "avx2"),
        (SKYLAKE_AVX512, "x86_64", "avx512", "avx512"),
        (SAPPHIRE_RAPIDS, "x86_64", "amx", "avx512"),  # AMX only helps the correlation
        (ZEN4, "x86_64", "avx512vnni", "avx512"),  # so does VNNI
        (OLD_X86, "x86_64", "generic", "generic"),
        (GRAVITON, "aarch64", "neon", "neon"),
        (SAPPHIRE_RAPIDS, "aarch64", "generic", "generic"),  # x86 flags never pick x86 code on ARM
        (frozenset(), "riscv64", "generic", "generic"),
    ],
)
def test_the_best_variant_the_cpu_runs_is_chosen(flags, mach, want_corr, want_sgm):
    assert isa.choose("corr_kernel.c", flags, mach).name == want_corr
    assert isa.choose("sgm_kernel.c", flags, mach).name == want_sgm


def test_cpu_flags_are_read_from_cpuinfo():
    x86 = "processor\t: 0\nflags\t\t: fpu avx2 fma avx512f\nbugs\t\t: spectre_v1\n"
    arm = "processor\t: 0\nFeatures\t: fp asimd evtstrm\nCPU implementer\t: 0x41\n"
    assert isa.cpu_flags(x86) == {"fpu", "avx2", "fma", "avx512f"}
    assert isa.cpu_flags(arm) == {"fp", "asimd", "evtstrm"}


@pytest.fixture
def epyc(monkeypatch):
    """This process believes it runs on the AVX2 EPYC."""
    monkeypatch.setattr(isa, "_flags_cache", EPYC_AVX2)
    monkeypatch.setattr(isa, "machine", lambda: "x86_64")


def test_forcing_a_variant_the_cpu_lacks_is_refused(epyc, monkeypatch):
    monkeypatch.setenv(isa.ENV, "avx512")
    with pytest.raises(isa.IsaError, match="avx512 cannot run here: this CPU lacks avx512bw"):
        isa.choose("corr_kernel.c")
    monkeypatch.setenv(isa.ENV, "neon")
    with pytest.raises(isa.IsaError, match="it is for aarch64/arm64, this machine is x86_64"):
        isa.choose("sgm_kernel.c")
    monkeypatch.setenv(isa.ENV, "sse9")
    with pytest.raises(
        isa.IsaError, match="choose one of generic, avx2, avx512, avx512vnni, amx, neon"
    ):
        isa.choose("corr_kernel.c")
    # and the loader refuses too, instead of quietly taking another variant
    with pytest.raises(isa.IsaError):
        corr.library()


def test_forcing_caps_the_choice(monkeypatch):
    monkeypatch.setattr(isa, "_flags_cache", SAPPHIRE_RAPIDS)
    monkeypatch.setattr(isa, "machine", lambda: "x86_64")
    monkeypatch.setenv(isa.ENV, "amx")
    assert isa.choose("corr_kernel.c").name == "amx"
    assert isa.choose("sgm_kernel.c").name == "avx512"  # the SGM's best below amx
    monkeypatch.setenv(isa.ENV, "avx2")
    assert isa.choose("corr_kernel.c").name == isa.choose("sgm_kernel.c").name == "avx2"
    monkeypatch.setenv(isa.ENV, "avx512vnni")
    assert isa.choose("corr_kernel.c").name == "avx512vnni"
    assert isa.choose("sgm_kernel.c").name == "avx512"
    monkeypatch.setenv(isa.ENV, "generic")
    assert isa.choose("corr_kernel.c").name == "generic"
    # a VNNI CPU forced to avx512 gets the PMADDWD build, not the VNNI one
    monkeypatch.setattr(isa, "_flags_cache", ZEN4)
    monkeypatch.setenv(isa.ENV, "avx512")
    assert isa.choose("corr_kernel.c").name == isa.choose("sgm_kernel.c").name == "avx512"
    monkeypatch.setenv(isa.ENV, "amx")
    with pytest.raises(isa.IsaError, match="lacks amx_bf16, amx_tile"):
        isa.choose("corr_kernel.c")


def test_forcing_a_variant_hides_the_features_it_lacks(monkeypatch):
    """STEREOWIDE_ISA=avx2 on a Zen 4 runs what an AVX2-only EPYC runs: precision auto's bf16
    features go with the forced variant's missing flags; forcing the variant the CPU chooses
    anyway, or no override, keeps them."""
    from stereowide_ros.model.network import autocast_dtype, cpu_has_bf16
    from stereowide_ros.training.train import TrainConfig, _use_bf16

    cpu = torch.device("cpu")
    monkeypatch.setattr(isa, "machine", lambda: "x86_64")
    monkeypatch.setattr(isa, "_flags_cache", ZEN4)
    for name in (None, "avx512vnni"):  # the Zen 4's own choice
        if name is None:
            monkeypatch.delenv(isa.ENV, raising=False)
        else:
            monkeypatch.setenv(isa.ENV, name)
        assert isa.usable_flags() == ZEN4
        assert cpu_has_bf16() and autocast_dtype("auto", cpu) is torch.bfloat16, name
    for name in ("avx2", "avx512", "generic"):
        monkeypatch.setenv(isa.ENV, name)
        assert not cpu_has_bf16() and autocast_dtype("auto", cpu) is None, name
        assert isa.usable_flags() <= isa.VARIANTS[name].needs
        assert not _use_bf16(TrainConfig(synthetic=1), cpu)  # training follows the same flags
    assert autocast_dtype("bf16", cpu) is torch.bfloat16  # asked for explicitly: still bf16
    monkeypatch.setattr(isa, "_flags_cache", SAPPHIRE_RAPIDS)
    monkeypatch.setenv(isa.ENV, "amx")
    assert cpu_has_bf16()
    for name in ("avx512vnni", "avx512"):
        monkeypatch.setenv(isa.ENV, name)
        assert not cpu_has_bf16(), name


def test_a_cpu_without_avx512_never_loads_an_avx512_library(epyc, tmp_path, monkeypatch):
    """The same cache folder, first filled on this CPU, then read on the EPYC: the EPYC loads the
    avx2 build (the library says which build it is), never the AVX-512 one beside it."""
    if not isa.runnable(isa.VARIANTS["avx2"], isa.cpu_flags(Path("/proc/cpuinfo").read_text())):
        pytest.skip("this CPU cannot run the avx2 variant")
    monkeypatch.setenv("STEREOWIDE_CACHE", str(tmp_path))
    monkeypatch.setattr(loader, "_loaded", {})
    monkeypatch.setattr(loader, "installed", lambda src, v: None)  # only the cache
    so = loader.build(variant=isa.VARIANTS["avx512"])  # what an AVX-512 machine left there
    assert so.exists()
    lib = corr.library()
    assert lib is not None and lib.kernel_variant() == b"avx2"
    assert loader.status(corr.SOURCE) == "avx2"


def test_an_installed_library_is_named_by_its_source_and_its_flags():
    """A library built from the same source with other flags (an older release's generic
    build, say) never carries the name the loader looks for."""
    from dataclasses import replace

    src, v = NATIVE / "sgm_kernel.c", isa.VARIANTS["generic"]
    text = src.read_bytes()
    name = isa.library_name(src, v, text)
    assert name == isa.library_name(src, v, text) and name.startswith("sgm_kernel-generic-")
    assert name != isa.library_name(src, replace(v, cflags=("-march=x86-64-v2",)), text)
    assert name != isa.library_name(src, v, text + b"\n")
    # the same name whatever folder the source is read from (the checkout, site-packages)
    assert name == isa.library_name(Path("elsewhere") / src.name, v, text)


def _compile(cc: str, source: Path, variant: isa.Variant, out: Path, mach: str | None) -> Path:
    res = subprocess.run(
        isa.compile_command(cc, source, variant, out, mach), capture_output=True, text=True
    )
    assert res.returncode == 0, f"{variant.name} of {source.name} does not build:\n{res.stderr}"
    return out


def _run_driver(
    cc: str,
    tmp_path: Path,
    candidate: str,
    runner: list[str],
    mach: str | None = None,
    driver_cc: str | None = None,
):
    """Builds the generic and ``candidate`` kernels with ``cc`` for ``mach`` (default: this
    machine) and the comparison driver with ``driver_cc`` (default ``cc``), runs it (through
    ``runner``) and returns the finished process."""
    libs = []
    for name in ("generic", candidate):
        v = isa.VARIANTS[name]
        for source in ("corr_kernel.c", "sgm_kernel.c"):
            so = tmp_path / f"{source[:4]}_{name}.so"
            libs.append(_compile(cc, NATIVE / source, v, so, mach))
    exe = tmp_path / "native_check"
    res = subprocess.run(
        [
            driver_cc or cc,
            "-O2",
            "-o",
            str(exe),
            str(Path(__file__).with_name("native_check.c")),
            "-ldl",
            "-lm",
        ],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr
    return subprocess.run(
        [*runner, str(exe), *map(str, libs)], capture_output=True, text=True, timeout=600
    )


def _check_driver(cc: str, tmp_path: Path, candidate: str, runner: list[str], **kw) -> str:
    """_run_driver, failing on any difference; returns the driver's output."""
    run = _run_driver(cc, tmp_path, candidate, runner, **kw)
    assert run.returncode == 0, run.stdout + run.stderr
    assert f"candidate: {candidate} / {candidate}" in run.stdout
    assert " 0 failed" in run.stdout and "FAIL" not in run.stdout
    return run.stdout


@pytest.mark.parametrize("candidate", ["avx2", "avx512", "avx512vnni", "amx"])
def test_x86_variants_match_the_generic_c(candidate, tmp_path):
    """The same fixed inputs through the generic build and each x86 build this CPU runs:
    correlation within 1e-4, argmax and every SGM output identical (test/native_check.c)."""
    cc = shutil.which("gcc")
    if cc is None or isa.machine() not in ("x86_64", "amd64"):
        pytest.skip("needs gcc on x86-64")
    why = isa.missing(isa.VARIANTS[candidate])
    if why:
        pytest.skip(f"the {candidate} kernels cannot run here: {why}")
    _check_driver(cc, tmp_path, candidate, [])


def test_aarch64_neon_kernels_match_the_generic_c_under_qemu(tmp_path):
    """The aarch64 builds, cross-compiled with Debian's gcc-aarch64-linux-gnu and run under
    qemu-user (both installed by .ci/run): NEON against the generic C on the same inputs.  Speed
    cannot be measured this way, only correctness."""
    cc, qemu = shutil.which("aarch64-linux-gnu-gcc"), shutil.which("qemu-aarch64")
    sysroot = Path("/usr/aarch64-linux-gnu")
    if cc is None or qemu is None or not sysroot.is_dir():
        if os.environ.get("CI"):
            pytest.fail("CI must check the ARM kernels: .ci/run installs gcc-aarch64-linux-gnu")
        pytest.skip("apt-get install gcc-aarch64-linux-gnu qemu-user to check the ARM kernels")
    out = _check_driver(cc, tmp_path, "neon", [qemu, "-L", str(sysroot)], mach="aarch64")
    assert "learned_scores volume W=300 Hd=128 D=228" in out  # the KITTI-sized case ran


# ------------------------------------------------------ older x86 CPUs, emulated by qemu-user
# (CPU model, the variant it must run, the next variant up, which must die there): the AMD EPYC
# before Zen 4 (AVX2, no AVX-512) and the x86-64 baseline (SSE2).  qemu's TCG executes AVX2 but no
# AVX-512, so a stray instruction beyond the variant's features is an illegal instruction there.
EMULATED_X86 = [("EPYC-Rome", "avx2", "avx512"), ("qemu64", "generic", "avx2")]


def _qemu_x86(gcc: bool = True) -> str:
    qemu = shutil.which("qemu-x86_64")
    if isa.machine() not in ("x86_64", "amd64") or (gcc and shutil.which("gcc") is None):
        pytest.skip("needs gcc on x86-64" if gcc else "needs x86-64")
    if qemu is None:
        if os.environ.get("CI"):
            pytest.fail("CI must check the older x86 CPUs: .ci/run installs qemu-user")
        pytest.skip("apt-get install qemu-user to check the kernels on emulated older CPUs")
    out = subprocess.run([qemu, "--version"], capture_output=True, text=True).stdout
    version = re.search(r"version (\d+)\.(\d+)", out)
    if version and (int(version[1]), int(version[2])) < (7, 2):
        # TCG executes AVX2 from 7.2 on (Debian 12 ships 7.2)
        pytest.skip(f"qemu-user {version[1]}.{version[2]} cannot execute AVX2; 7.2 or later can")
    return qemu


@pytest.mark.parametrize("cpu,candidate,too_new", EMULATED_X86)
def test_x86_builds_run_on_an_older_cpu_under_qemu(cpu, candidate, too_new, tmp_path):
    """Each x86 build uses nothing beyond its variant's features: on an emulated CPU that has
    them but not the next variant's, it runs test/native_check.c (the avx2 build against the
    generic C; the generic build against itself, i.e. without an illegal instruction); the next
    variant's build dies there with an illegal instruction, which shows the emulated CPU really
    lacks it."""
    qemu = _qemu_x86()
    runner = [qemu, "-cpu", cpu]
    for sub in ("ok", "new"):
        (tmp_path / sub).mkdir()
    _check_driver("gcc", tmp_path / "ok", candidate, runner)
    run = _run_driver("gcc", tmp_path / "new", too_new, runner)
    assert run.returncode == -signal.SIGILL, (
        f"the {too_new} build ran on an emulated {cpu} (rc {run.returncode}): the check proves "
        f"nothing\n{run.stdout[-2000:]}"
    )


def test_the_generic_build_is_the_baseline_whatever_the_compilers_default(tmp_path):
    """A compiler whose default target is x86-64-v3 (as some distributions' gcc is) still builds
    a generic library that runs on the x86-64 baseline: the generic variant names its target
    instead of taking the compiler's.  Shown on an emulated baseline CPU, where a library built
    for the compiler's default dies with an illegal instruction."""
    qemu = _qemu_x86()
    cc = tmp_path / "gcc-v3"  # gcc with another default target; the driver is built by gcc
    cc.write_text('#!/bin/sh\nexec gcc -march=x86-64-v3 "$@"\n')
    cc.chmod(0o755)
    _check_driver(str(cc), tmp_path, "generic", [qemu, "-cpu", "qemu64"], driver_cc="gcc")


# runs inside the emulated CPU: the installed package end to end (torch's features, the C
# correlation and SGM loaded as a user's process loads them)
_PIPELINE = textwrap.dedent(
    """
    import json
    import numpy as np
    import torch
    from stereowide_ros import InferenceConfig, ReadoutConfig, StereoMatcher
    from stereowide_ros.model.native import kernels

    img = (np.random.default_rng(0).random((32, 72)) * 255).astype(np.uint8)
    m = StereoMatcher.from_checkpoint(
        None, inference=InferenceConfig(precision="int16", use_compile=False)
    )
    r = m.compute(img[:, :64], img[:, 8:], 16, ReadoutConfig(refine="sgm"))
    out = {"kernels": kernels.header(), "disparity": r.disparity.tolist()}
    # torch reads CPUID: AVX2 here says the process really ran on the emulated CPU
    out["torch_isa"] = torch.backends.cpu.get_cpu_capability()
    print(json.dumps(out))
    """
)


def test_the_installed_package_runs_on_an_avx2_only_epyc_under_qemu(tmp_path):
    """The shipped weights through the installed package's avx2 kernels (int16 correlation, as
    auto runs there, and SGM) on an emulated AMD EPYC without AVX-512: the same disparities as the
    same build run natively.  qemu-user shows the host's /proc/cpuinfo, so STEREOWIDE_ISA=avx2
    makes the choice a real EPYC's flags would make; torch reads CPUID and runs its AVX2 code."""
    import sysconfig

    import numpy as np

    qemu = _qemu_x86(gcc=False)
    why = isa.missing(isa.VARIANTS["avx2"])
    if why:
        pytest.skip(f"the native run of the comparison needs the avx2 kernels: {why}")
    # python -S: no site module, so no .pth file runs; the venv's ros_wheels_bootstrapper.pth
    # re-execs python, and an exec'ed process leaves the emulator.  The install's folders come
    # through PYTHONPATH instead.
    paths = sysconfig.get_paths()
    dirs = [paths["purelib"], paths["platlib"], *os.environ.get("PYTHONPATH", "").split(":")]
    env = {**os.environ, isa.ENV: "avx2", "PYTHONPATH": os.pathsep.join(d for d in dirs if d)}
    probe = subprocess.run(
        [sys.executable, "-S", "-c", "import stereowide_ros; print(stereowide_ros.__file__)"],
        cwd=tmp_path,  # the installed package, not the source tree
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    if probe.returncode != 0 or Path(probe.stdout.strip()).parent == REPO / "stereowide_ros":
        pytest.skip("stereowide_ros is not installed as a plain package here (make install does)")
    script = tmp_path / "pipeline.py"
    script.write_text(_PIPELINE)
    out = {}
    for name, runner in (("native", []), ("emulated", [qemu, "-cpu", "EPYC-Rome"])):
        run = subprocess.run(
            [*runner, sys.executable, "-S", str(script)],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert run.returncode == 0, f"{name}: rc {run.returncode}\n{run.stderr[-3000:]}"
        out[name] = json.loads(run.stdout.strip().splitlines()[-1])
    emu = out["emulated"]
    if out["native"]["torch_isa"] != "AVX2":  # an AVX-512 host: AVX2 only under the emulator
        assert emu["torch_isa"] == "AVX2", f"not emulated: torch saw {emu['torch_isa']}"
    assert emu["kernels"] == "kernels: correlation avx2 (C), SGM avx2 (C)", emu["kernels"]
    a, b = np.array(out["native"]["disparity"]), np.array(emu["disparity"])
    assert a.shape == b.shape == (32, 64)
    # torch's AVX2 and AVX-512 convolutions round differently: a pixel may flip, not the map
    assert np.mean(a == b) >= 0.99, f"{np.mean(a != b):.1%} of the pixels differ"
    assert np.median(b[:, 16:]) == 8  # the pair's shift: the network ran, not a constant


def test_every_variant_has_its_own_vector_width_and_tile():
    for v in isa.VARIANTS.values():
        flags = " ".join(v.defines())
        assert f"SW_VBYTES={v.vector_bytes}" in flags and f"SW_TILE_P={v.tile_pixels}" in flags
        assert 48 % v.tile_pixels == 0  # the kernel's pixel group XG is a multiple of the tile
    # 3 accumulators per pixel + 3 taps + the hidden unit fit the register file
    regs = {"generic": 16, "avx2": 16, "avx512": 32, "avx512vnni": 32, "amx": 32, "neon": 32}
    for name, n in regs.items():
        assert 3 * isa.VARIANTS[name].tile_pixels + 4 <= n


def _installed_python(code: str, cwd: Path, **env) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        cwd=cwd,  # outside the checkout: the installed package is imported
        env={**os.environ, **env},
        timeout=300,
    )


def test_the_install_ships_every_variant_and_needs_no_compiler(tmp_path):
    """pip install (setup.py's build_py) compiled each variant of this architecture into the
    package: the installed package loads its best one with no compiler and no cache."""
    probe = _installed_python(
        "import stereowide_ros, pathlib; print(pathlib.Path(stereowide_ros.__file__).parent)",
        tmp_path,
    )
    pkg = Path(probe.stdout.strip())
    if probe.returncode != 0 or pkg == REPO / "stereowide_ros":
        pytest.skip("stereowide_ros is not installed in this interpreter (make install does it)")
    built = {p.name.split("-")[1] for p in (pkg / "model/native/lib").glob("*.so")}
    assert {v.name for v in isa.buildable("corr_kernel.c")} <= built
    r = _installed_python(
        """
        from stereowide_ros.model.native import corr, isa, loader, sgm
        assert corr.library() is not None and sgm.library() is not None
        print(loader.status(corr.SOURCE), loader.status(sgm.SOURCE))
        """,
        tmp_path,
        CC=str(tmp_path / "no-such-cc"),
        STEREOWIDE_CACHE=str(tmp_path / "cache"),
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == [isa.choose("corr_kernel.c").name, isa.choose("sgm_kernel.c").name]
    assert not (tmp_path / "cache").exists()  # nothing was compiled or cached


def test_kernel_report_names_variants_and_fallbacks(monkeypatch):
    uses = {u.stage: u for u in kernels.in_use("cpu", True)}
    assert uses["correlation"].kernel == f"{isa.choose('corr_kernel.c').name} (C)"
    assert not uses["correlation"].fallback and not uses["correlation"].warning()
    assert "correlation" in kernels.header() and "SGM" in kernels.header()
    assert kernels.in_use("cpu", False)[0].kernel == "torch (native_kernel: false)"
    assert kernels.in_use("cuda", True)[0].kernel == "torch (cuda)"
    # the libraries unavailable: each stage names the fallback, the reason and its cost
    monkeypatch.setattr(loader, "_loaded", {})
    monkeypatch.setenv("STEREOWIDE_NATIVE", "0")
    uses = {u.stage: u for u in kernels.in_use("cpu", True)}
    assert uses["correlation"].kernel == "torch" and uses["SGM"].kernel == "numpy reference"
    for u in uses.values():
        assert "STEREOWIDE_NATIVE=0" in u.fallback
        assert "slower" in u.warning() and "kernel unavailable" in u.warning()
    assert native_sgm.library() is None


# ---------------------------------------------------------------------------------- the node
def test_node_reports_its_kernels_and_warns_on_a_fallback(weights):
    """Over real DDS: /diagnostics names each stage's kernel variant; with the kernels switched
    off the node logs the fallback at WARN with its cost and /diagnostics goes WARN."""
    import numpy as np

    from stereowide_ros.ros.node_process import NodeProcess

    from node_harness import Driver, stamp

    best = isa.choose("corr_kernel.c").name
    for ns, env in (("/isa1", {}), ("/isa2", {"STEREOWIDE_NATIVE": "0"})):
        drv = Driver(ns=ns)
        name = f"{ns}/stereowide: stereo matching"
        try:
            params = {"weights": weights, "use_compile": False, "max_disparity": 16}
            with NodeProcess(params, ns=ns, env=env) as node:
                drv.wait_for_node(node=node)
                rng = np.random.default_rng(0)
                img = (rng.random((48, 64)) * 255).astype(np.uint8)
                drv.publish_pair(img, np.roll(img, -3, axis=1), stamp(5))
                assert drv.wait_for(1, 60), node.output
                assert drv.wait_until(lambda: drv.status(name) is not None, 15), node.output
                st = drv.status(name)
                v = {kv.key: kv.value for kv in st.values}
                if not env:
                    assert v["correlation kernel"] == f"{best} (C)", v
                    assert v["SGM kernel"] == f"{isa.choose('sgm_kernel.c').name} (C)", v
                    assert st.level == b"\x00", st.message
                    assert "kernel unavailable" not in node.output
                else:
                    assert v["correlation kernel"].startswith("torch: ")
                    assert v["SGM kernel"].startswith("numpy reference: ")
                    assert st.level == b"\x01" and "kernel unavailable" in st.message
                    out = node.output
                    assert "[WARN]" in out and "correlation kernel unavailable" in out
                    assert "SGM kernel unavailable" in out and "slower" in out
        finally:
            drv.close()


def test_node_refuses_a_variant_the_cpu_lacks(weights):
    from stereowide_ros.ros.node_process import NodeProcess

    forced = "neon" if isa.machine() in ("x86_64", "amd64") else "avx2"
    node = NodeProcess({"weights": weights}, env={isa.ENV: forced})
    node.start()
    code = node.proc.wait(120)
    out = node.output
    node.stop()
    assert code == 2, out
    assert f"{isa.ENV}={forced} cannot run here" in out and "Traceback" not in out


def test_bag_tool_refuses_a_variant_the_cpu_lacks(tmp_path, weights, monkeypatch, capsys):
    from stereowide_ros.cli.bag import main
    from stereowide_ros.bag.synthetic import write_synthetic_bag

    bag = write_synthetic_bag(tmp_path / "in", 1, height=32, width=48, max_disp=8)
    forced = "neon" if isa.machine() in ("x86_64", "amd64") else "avx2"
    monkeypatch.setenv(isa.ENV, forced)
    code = main(["process", str(bag.path), str(tmp_path / "out"), "--weights", weights])
    err = capsys.readouterr().err
    assert code == 2 and f"{isa.ENV}={forced} cannot run here" in err, err
    assert "Traceback" not in err and not (tmp_path / "out").exists()

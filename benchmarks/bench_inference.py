"""Inference speed of S7 + inner product vs S7 + learned correlation (fast form), on this machine.

    python -m benchmarks.bench_inference [--repeats 2] [--skip-node] [--quick]

Prints, in one run: per-frame time split into features / correlation / readout at KITTI size
(1242x375, D=228) and VGA (640x480, D=128); the learned / inner ratio; the materialised-Psi
reference vs the fast path on a size the reference can run; FLOPs per frame, achieved GFLOP/s and
torch's fp32 and bf16 matmul GFLOP/s (the practical ceilings); fp32 against bf16 (features in
bf16 through oneDNN, the learned correlation in the bf16 AMX kernel, and that kernel against the
fp32 kernel on the same bf16 features); peak RSS; the node's overhead at VGA (message
in to message out minus model time, real DDS, in-process node).  Untrained weights: speed does not
depend on them.  The first call per shape (torch.compile) is a warm-up and not timed."""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from stereowide_ros import (
    InferenceConfig,
    NetworkConfig,
    ReadoutConfig,
    StereoMatcher,
    StereoNetwork,
)
from stereowide_ros.model.memory import reuse_freed_memory
from stereowide_ros.model.correlation import learned_fast, learned_reference
from stereowide_ros.model.native import corr as native_corr
from stereowide_ros.model.native import kernels as native_kernels
from stereowide_ros.model.readout import readout
from stereowide_ros.ros.ros_env import use_local_discovery

from benchmarks.common import (
    DATA,
    correlation_flops,
    cpu_name,
    feature_flops,
    matmul_gflops,
    medians,
    timed_compute,
)


def time_frame(
    matcher: StereoMatcher, left, right, d: int, repeats: int, rc: ReadoutConfig | None = None
) -> dict[str, float]:
    matcher.compute(left, right, d, rc)  # warm-up / compile
    return medians([timed_compute(matcher, left, right, d, rc) for _ in range(repeats)])


def node_overhead(matcher_cfg: InferenceConfig, frames: int = 10) -> tuple[float, float, float]:
    """Median (round trip, model time, overhead) in ms for VGA pairs through an in-process node."""
    import threading

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile
    from sensor_msgs.msg import Image
    from stereo_msgs.msg import DisparityImage

    from stereowide_ros.camera.image_msgs import numpy_to_image
    from stereowide_ros.model.checkpoint import save_checkpoint
    from stereowide_ros.ros.node import StereoWideNode
    from stereowide_ros.ros.ros_env import apply_dds_profile
    import tempfile

    apply_dds_profile()
    torch.manual_seed(0)
    tmp = tempfile.mkdtemp()
    wpath = os.path.join(tmp, "s7.pt")
    save_checkpoint(StereoNetwork(NetworkConfig()), wpath, 128)
    rclpy.init()
    from rclpy.parameter import Parameter

    node = StereoWideNode(
        parameter_overrides=[
            Parameter("weights", value=wpath),
            Parameter("use_compile", value=matcher_cfg.use_compile),
            Parameter("native_kernel", value=matcher_cfg.native_kernel),
            Parameter("max_disparity", value=128),
        ]
    )
    drv = rclpy.create_node("bench_driver")
    pub_l = drv.create_publisher(Image, "stereo/left/image_rect", QoSProfile(depth=10))
    pub_r = drv.create_publisher(Image, "stereo/right/image_rect", QoSProfile(depth=10))
    got: dict[int, float] = {}
    arrived = threading.Event()

    def on_disp(m: DisparityImage) -> None:
        got[m.header.stamp.sec] = time.perf_counter()
        arrived.set()

    drv.create_subscription(DisparityImage, "stereo/disparity", on_disp, QoSProfile(depth=10))
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    ex.add_node(drv)
    th = threading.Thread(target=ex.spin, daemon=True)
    th.start()
    rng = np.random.default_rng(0)
    left = rng.integers(0, 255, (480, 640), dtype=np.uint8)
    right = np.roll(left, -12, axis=1)
    while pub_l.get_subscription_count() == 0:
        time.sleep(0.05)
    time.sleep(0.5)
    rt, model = [], []
    for i in range(frames + 1):
        lm, rm = numpy_to_image(left, "mono8"), numpy_to_image(right, "mono8")
        lm.header.stamp.sec = rm.header.stamp.sec = i
        t0 = time.perf_counter()
        pub_l.publish(lm)
        pub_r.publish(rm)
        end = time.monotonic() + 120
        # an Event, not a sleep-poll: a thread waking every millisecond would fight the node's
        # threads for the GIL and inflate the very overhead measured here
        while i not in got and time.monotonic() < end:
            arrived.wait(timeout=1.0)
            arrived.clear()
        if i > 0:  # frame 0 compiles
            rt.append(got[i] - t0)
            model.append(node.last_model_s)
    ex.shutdown()
    node.shutdown()
    rclpy.try_shutdown()
    r, m = statistics.median(rt) * 1e3, statistics.median(model) * 1e3
    return r, m, statistics.median([a - b for a, b in zip(rt, model)]) * 1e3


def node_round_trip(
    data: Path, frame: str, frames: int, timeout_s: float = 300.0
) -> tuple[int, list[float], list[float]]:
    """(D, round trips in s, library times in s) of a real frame through the installed node,
    started as its own process with its defaults (only ``max_disparity`` set: the dataset's
    range), this process being the camera driver and the consumer over real DDS: publish ->
    DisparityImage received, one frame at a time, after one untimed warm-up frame.  After each
    node frame, the same pair through the library in this process with the node's settings
    (NodeParams' inference and readout), while the node idles: the node's overhead, interleaved."""
    from stereowide_ros.data.datasets import load_entry
    from stereowide_ros.cli.demo import Client
    from stereowide_ros.evaluation.evaluate import search_range
    from stereowide_ros.camera.image_msgs import header_at, numpy_to_image, stereo_camera_infos
    from stereowide_ros.ros.node_process import NodeProcess
    from stereowide_ros.ros.ros_env import apply_dds_profile

    apply_dds_profile()
    s = load_entry(data, frame)
    D = search_range(frame)
    h, w = s.left.shape[:2]
    enc = "rgb8" if s.left.ndim == 3 else "mono8"
    from stereowide_ros.pipeline.params import NodeParams
    from stereowide_ros.pipeline.pair import load_matcher

    params = NodeParams(max_disparity=D)
    matcher = load_matcher(params)
    trips, library = [], []
    client = Client()
    node = NodeProcess({"max_disparity": D}, profile_from_env=True)
    node.start()
    try:
        client.wait_for_node(120.0, node)
        for i in range(frames + 1):
            stamp = 2000 * 10**9 + i * 10**8
            li, ri = stereo_camera_infos(stamp, w, h, 0.8 * w, 0.12)
            client.pub["left/camera_info"].publish(li)
            client.pub["right/camera_info"].publish(ri)
            t0 = time.monotonic()
            for side, img, info in (("left", s.left, li), ("right", s.right, ri)):
                hdr = header_at(stamp, info.header.frame_id)
                client.pub[f"{side}/image_rect"].publish(
                    numpy_to_image(np.ascontiguousarray(img), enc, hdr)
                )
            got = client.wait_for(stamp, timeout_s)
            if got is None:
                raise RuntimeError(f"no DisparityImage within {timeout_s:g} s")
            t1 = time.perf_counter()
            matcher.compute(s.left, s.right, D, params.readout_for(matcher))
            if i > 0:  # frame 0 builds the kernels and maps the pages
                trips.append(got[1] - t0)
                library.append(time.perf_counter() - t1)
    finally:
        node.stop()
        client.close()
    return D, trips, library


def report_node_round_trip(args) -> None:
    reuse_freed_memory()  # as the node does (memory.py)
    D, trips, library = node_round_trip(args.data, args.frame, max(1, args.node_frames))
    node_s, lib_s = statistics.median(trips), statistics.median(library)
    print(
        f"node in its own process, defaults, {args.frame} (D={D}), real DDS: publish -> "
        f"DisparityImage median {node_s:.2f} s (range "
        f"{min(trips):.2f}-{max(trips):.2f} s over {len(trips)} frames)"
    )
    print(
        f"the library on the same pair with the node's settings, interleaved: median "
        f"{lib_s:.2f} s (range {min(library):.2f}-{max(library):.2f} s); the node's overhead "
        f"{node_s - lib_s:+.2f} s = {100 * (node_s - lib_s) / node_s:+.1f} % of its frame"
    )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--repeats", type=int, default=2, help="timed runs per configuration (median)")
    ap.add_argument("--skip-node", action="store_true", help="skip the node overhead measurement")
    ap.add_argument(
        "--node-frames",
        type=int,
        default=0,
        help="also time this many frames of --frame through the installed node in its own "
        "process (its defaults; needs AMENT_PREFIX_PATH to find it); 0 = skip (default)",
    )
    ap.add_argument("--frame", default="kitti2015/000004", help="split entry for --node-frames")
    ap.add_argument(
        "--data",
        type=Path,
        default=DATA,
        help="data folder for --node-frames",
    )
    ap.add_argument("--quick", action="store_true", help="VGA only (skip KITTI size)")
    ap.add_argument("--kitti-only", action="store_true", help="KITTI size only (skip VGA)")
    ap.add_argument(
        "--skip-torch-kernel",
        action="store_true",
        help="skip the torch.compile learned-correlation row (the slowest one)",
    )
    ap.add_argument(
        "--skip-reference", action="store_true", help="skip the materialised-Psi reference runs"
    )
    ap.add_argument("--eager", action="store_true", help="disable torch.compile")
    ap.add_argument(
        "--no-native",
        action="store_true",
        help="disable the C correlation kernel (torch paths only)",
    )
    ap.add_argument("--node-only", action="store_true", help="only the --node-frames measurement")
    args = ap.parse_args()
    use_local_discovery(89)  # the node runs here and in a child: DDS stays on this machine
    if args.node_only:
        report_node_round_trip(args)
        return
    from stereowide_ros.model import native

    native_ok = not args.no_native and native.library() is not None
    print(
        f"machine: {cpu_name()}, {os.cpu_count()} CPUs, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, compile={not args.eager}, native C kernel={native_ok}"
    )
    print(native_kernels.header())
    ceiling = matmul_gflops()
    ceiling_bf16 = matmul_gflops(dtype=torch.bfloat16)
    print(
        f"torch fp32 matmul 2048^3, best of 10: {ceiling:.1f} GFLOP/s (practical ceiling; "
        "measured again at the end)"
    )
    print(
        f"torch bf16 matmul 2048^3, best of 10: {ceiling_bf16:.1f} GFLOP/s (the ceiling of the "
        "bf16 features and of the bf16 correlation kernel's products)"
    )
    torch.manual_seed(0)
    icfg = InferenceConfig(use_compile=not args.eager, native_kernel=native_ok, precision="fp32")
    bcfg = InferenceConfig(use_compile=not args.eager, native_kernel=native_ok, precision="bf16")
    nets = {
        c: StereoMatcher(StereoNetwork(NetworkConfig(correlation=c)), inference=icfg)
        for c in ("inner", "learned")
    }
    readouts = {}
    # the same networks with bf16 features, and with the regularisation (refine sgm), side by side
    nets["inner-bf16"] = StereoMatcher(nets["inner"].model, inference=bcfg)
    nets["learned-bf16"] = StereoMatcher(nets["learned"].model, inference=bcfg)
    nets["learned-bf16-sgm"] = StereoMatcher(nets["learned"].model, inference=bcfg)
    nets["learned-sgm"] = StereoMatcher(nets["learned"].model, inference=icfg)
    readouts["learned-bf16-sgm"] = readouts["learned-sgm"] = ReadoutConfig(refine="sgm")
    with torch.no_grad():
        bf16_kernel = native_corr.serves_bf16(torch.zeros(1, 1, 1, 1, dtype=torch.bfloat16), 128)
    # the bf16 features through the fp32 correlation kernel (what a CPU without AMX runs), timed
    # beside the bf16 kernel: what the kernel buys
    fp32_kernel = set()
    if native_ok and bf16_kernel:
        for c in ("learned-bf16", "learned-bf16-sgm"):
            nets[c + "-fp32k"] = StereoMatcher(nets["learned"].model, inference=bcfg)
            fp32_kernel.add(c + "-fp32k")
        readouts["learned-bf16-sgm-fp32k"] = readouts["learned-bf16-sgm"]
    print(
        "bf16 learned-correlation kernel (AMX-BF16): "
        f"{'used by the -bf16 rows' if bf16_kernel and native_ok else 'unavailable here'}"
    )
    if native_ok and not args.skip_torch_kernel:
        # the same learned network through the torch.compile kernel, to show what the C kernel buys
        nets["learned-torch"] = StereoMatcher(
            nets["learned"].model,
            inference=InferenceConfig(
                use_compile=not args.eager, native_kernel=False, precision="fp32"
            ),
        )
    sizes = ([] if args.kitti_only else [("VGA", 480, 640, 128)]) + (
        [] if args.quick else [("KITTI", 375, 1242, 228)]
    )
    rng = np.random.default_rng(0)
    # the allocator setting the node applies (memory.py), side by side: glibc's default first (it
    # cannot be undone in-process), then the setting, which stays on for everything below
    name, h, w, d = sizes[-1]
    left = rng.random((h, w)).astype(np.float32)
    right = np.roll(left, -10, axis=1)
    before = time_frame(nets["learned"], left, right, d, args.repeats)
    applied = reuse_freed_memory()
    after = time_frame(nets["learned"], left, right, d, args.repeats)
    print(
        f"allocator, {name} S7+learned: glibc default {before['total_s']:.2f} s (features "
        f"{before['features_s']:.2f}) "
        f"vs reuse_freed_memory {after['total_s']:.2f} s (features {after['features_s']:.2f}) = "
        f"{before['total_s'] / after['total_s']:.2f}x"
        f"{'' if applied else ' (NOT applied: not glibc?)'}"
    )
    # the default readout's peak computed inside the C kernels (no volume stored) vs the volume +
    # the C readout pass over it (what sub-pixel / LR check need), side by side, interleaved
    vol_t, peak_t = [], []
    for _ in range(args.repeats):
        t = time.perf_counter()
        with torch.inference_mode():
            vol = nets["learned"].cost_volume(left, right, d)
            readout(vol, native=native_ok)
            del vol
        vol_t.append(time.perf_counter() - t)
        t = time.perf_counter()
        nets["learned"].compute(left, right, d)
        peak_t.append(time.perf_counter() - t)
    print(
        f"readout, {name} S7+learned: volume + readout pass {statistics.median(vol_t):.2f} s vs "
        "peak inside the "
        f"kernel (the default) {statistics.median(peak_t):.2f} s = "
        f"{statistics.median(vol_t) / statistics.median(peak_t):.2f}x"
    )
    for name, h, w, d in sizes:
        left = rng.random((h, w)).astype(np.float32)
        right = np.roll(left, -10, axis=1)
        res = {}
        for c, m in nets.items():
            native_corr.use_bf16_kernel(c not in fp32_kernel)
            t = time_frame(m, left, right, d, args.repeats, readouts.get(c))
            native_corr.use_bf16_kernel(True)
            ff = 2 * feature_flops(m.model, h, w)
            cf = correlation_flops(c.split("-")[0], h, w, d)
            res[c] = t
            # the features' ceiling is the bf16 matmul's when they run in bf16; so is the learned
            # correlation's where the bf16 kernel runs it (its products are AMX tile products;
            # the max before them is not counted), else the fp32 one
            bf16_corr = bf16_kernel and native_ok and "learned-bf16" in c and c not in fp32_kernel
            t_ceil = (
                ff / (ceiling_bf16 if "bf16" in c else ceiling) / 1e9
                + cf / (ceiling_bf16 if bf16_corr else ceiling) / 1e9
            )
            stage = "readout/SGM" if "sgm" in c else "readout"
            print(
                f"{name} {w}x{h} D={d} S7+{c:22s}: total {t['total_s']:.2f} s = features "
                f"{t['features_s']:.2f} + "
                f"correlation {t['correlation_s']:.2f} + {stage} {t['readout_s']:.2f} | "
                f"{(ff + cf) / 1e9:.0f} GFLOP ({ff / 1e9:.0f} features + {cf / 1e9:.0f} corr), "
                f"{(ff + cf) / t['total_s'] / 1e9:.1f} GFLOP/s achieved; at the matmul ceilings: "
                f"{t_ceil:.2f} s -> {t['total_s'] / t_ceil:.2f}x of it"
            )
        print(
            f"{name}: learned / inner time ratio = "
            f"{res['learned']['total_s'] / res['inner']['total_s']:.2f}"
        )
        print(
            f"{name}: bf16 / fp32 features = "
            f"{res['learned-bf16']['features_s'] / res['learned']['features_s']:.2f}; "
            f"SGM adds {res['learned-sgm']['total_s'] - res['learned']['total_s']:+.2f} s (fp32), "
            f"{res['learned-bf16-sgm']['total_s'] - res['learned-bf16']['total_s']:+.2f} s (bf16)"
        )
        if fp32_kernel:
            corr_s = {k: r["correlation_s"] for k, r in res.items()}
            print(
                f"{name}: learned correlation on the same bf16 features, bf16 kernel vs fp32 "
                f"kernel: {corr_s['learned-bf16-fp32k']:.2f} s / {corr_s['learned-bf16']:.2f} s "
                f"= {corr_s['learned-bf16-fp32k'] / corr_s['learned-bf16']:.2f}x faster (raw "
                "readout); with SGM: "
                f"{corr_s['learned-bf16-sgm-fp32k'] / corr_s['learned-bf16-sgm']:.2f}x"
            )
        tot = {k: r["total_s"] for k, r in res.items()}
        print(
            f"{name}: S7+learned+SGM per frame, fp32 {tot['learned-sgm']:.2f} s vs bf16 "
            f"{tot['learned-bf16-sgm']:.2f} s "
            f"= {tot['learned-sgm'] / tot['learned-bf16-sgm']:.2f}x"
        )
        if "learned-torch" in res:
            print(
                f"{name}: learned correlation, C kernel vs torch.compile kernel: "
                f"{res['learned-torch']['correlation_s'] / res['learned']['correlation_s']:.2f}x "
                "faster"
            )
    again = matmul_gflops()
    print(
        f"torch fp32 matmul 2048^3, best of 10, after the runs: {again:.1f} GFLOP/s; the ratios "
        "above use "
        f"{ceiling:.1f}, the ratio to the larger would be x{max(again, ceiling) / ceiling:.2f} "
        "theirs"
    )
    # the inference peak, before the reference below materialises its multi-GB Psi
    print(
        "peak RSS of the inference runs: "
        f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20:.2f} GB"
    )
    # reference (materialised Psi) vs fast on sizes the reference can still run (Psi + hidden
    # layer: ~0.6 GB at 160x48 D=64, ~2.5 GB at 320x96 D=64, ~2.3 GB at 160x48 D=228).  The fast
    # form's per-pixel projections cost as much as ~85 disparities of its per-(p, d) work, so its
    # advantage grows with D: by the counts of correlation_flops and the reference's 2 (2 theta)^2
    # 3 FLOPs per (p, d), the FLOP ratio is ~37x at D = 64 and ~62x at D = 228 (printed below)
    corr = nets["learned"].model.corr
    for h, w, d in () if args.skip_reference else ((48, 160, 64), (96, 320, 64), (48, 160, 228)):
        fl, fr = torch.randn(1, 64, h, w), torch.randn(1, 64, h, w)
        with torch.inference_mode():
            t = time.perf_counter()
            ref = learned_reference(fl, fr, d, corr)
            t_ref = time.perf_counter() - t
            fast = learned_fast(fl, fr, d, corr, use_compile=not args.eager, native=native_ok)
            times = []
            for _ in range(5):
                t = time.perf_counter()
                fast = learned_fast(fl, fr, d, corr, use_compile=not args.eager, native=native_ok)
                times.append(time.perf_counter() - t)
            t_fast = statistics.median(times)
        hd = 2 * 64
        ref_flops = h * w * (d + 1) * (2 * hd * hd * 3 + 2 * hd * 3)
        print(
            f"reference Psi path (one run) vs fast path (median of 5), {w}x{h} D={d}: {t_ref:.3f} "
            "s vs "
            f"{t_fast:.4f} s = {t_ref / t_fast:.0f}x (FLOP ratio "
            f"{ref_flops / correlation_flops('learned', h, w, d):.0f}x; "
            f"max |diff| {float((ref - fast).abs().max()):.1e})"
        )
        if native_ok and bf16_kernel:
            with torch.inference_mode():
                flb, frb = fl.bfloat16(), fr.bfloat16()
                ref_b = learned_reference(flb.float(), frb.float(), d, corr)
                fast_b = learned_fast(flb, frb, d, corr, native=True)
            rel = float((ref_b - fast_b).abs().max() / ref_b.abs().max())
            print(
                f"  bf16 kernel on the bf16-rounded features vs the reference on the same: max "
                f"|diff| {rel:.1e} of the largest |score|"
            )
        del ref
    print(
        "peak RSS including the reference runs: "
        f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20:.2f} GB"
    )
    if args.node_frames > 0:
        report_node_round_trip(args)
    if not args.skip_node:
        r, m, o = node_overhead(icfg)
        print(
            f"node at VGA (D=128, real DDS, in-process): message in -> out {r:.1f} ms, model "
            f"{m:.1f} ms, "
            f"overhead {o:.1f} ms"
        )


if __name__ == "__main__":
    main()

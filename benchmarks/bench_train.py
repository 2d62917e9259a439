"""Training throughput: the original training step and the current one, side by side in one run.

    # new: strip 4, 64 px/patch
    OMP_NUM_THREADS=1 nice -n 10 python -m benchmarks.bench_train
    # same crops as old, fast head only
    OMP_NUM_THREADS=1 python -m benchmarks.bench_train --new-strip 1
    # more loss pixels per patch
    OMP_NUM_THREADS=1 python -m benchmarks.bench_train --new-pixels 256

Both steps do the same work per step apart from what the flags change: sample a batch of patches
(28x28 for S7, 12 px context, D = 128), bf16 autocast towers (on AMX/AVX512-BF16 CPUs, as the
trainer's --bf16 auto), forward, cross-entropy, backward, Adam step.  "old" is the trainer's step
as it was before the fast head (training/train.py TrainingForward with fast=False: correlation.py's
learned_sparse, 64 GT pixels per patch, one patch per crop); "new" is the trainer's default path
(learned_sparse_train, --new-* flags).  The two alternate round by round, so machine load hits both
alike; each prints the median over rounds of patches/s and GT pixels/s (loss terms per second).
Sampling is timed too (it is part of a step).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--split",
        default=str(ROOT.parent / "shared" / "data" / "splits" / "train.txt"),
        help="training split file whose frames the patches come from",
    )
    ap.add_argument(
        "--checkpoint",
        default=str(ROOT / "stereowide_ros" / "weights" / "s7_learned.pt"),
        help="weights to start from (realistic ReLU sparsity); 'none': random S7 + learned",
    )
    ap.add_argument("--batch", type=int, default=16, help="patches per step (both steps)")
    ap.add_argument("--max-disp", type=int, default=128, help="max disparity D of the patches")
    ap.add_argument(
        "--context", type=int, default=12, help="context pixels around each patch's GT pixels"
    )
    ap.add_argument(
        "--new-pixels", type=int, default=64, help="GT pixels per patch of the new step"
    )
    ap.add_argument(
        "--new-strip",
        type=int,
        default=4,
        help="patches per crop of the new step (1: the same crops as old)",
    )
    ap.add_argument(
        "--new-bf16-head",
        choices=["on", "off"],
        default="off",
        help="new step: the head's projection GEMMs in bf16 (the hidden layer stays fp32)",
    )
    ap.add_argument("--steps", type=int, default=3, help="timed steps per round")
    ap.add_argument(
        "--rounds", type=int, default=4, help="old / new rounds, interleaved (ratios per round)"
    )
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    from stereowide_ros.data.datasets import load_split
    from stereowide_ros.data.patches import DEFAULT_PATCH, PatchConfig, PatchSampler
    from stereowide_ros.model.checkpoint import load_checkpoint
    from stereowide_ros.model.network import NetworkConfig, StereoNetwork
    from stereowide_ros.model.siamese import SiameseConfig
    from stereowide_ros.training.train import TrainConfig, TrainingForward, _use_bf16, masked_loss

    if os.path.isfile(args.split):
        samples = load_split(args.split)
    else:
        from stereowide_ros.data.synthetic import SyntheticConfig, make_dataset

        print(f"{args.split} not found: synthetic pairs instead")
        samples = make_dataset(8, SyntheticConfig(height=160, width=320, max_disp=100.0), seed=1)
    if args.checkpoint != "none":
        net, _ = load_checkpoint(args.checkpoint)
    else:
        net = StereoNetwork(NetworkConfig(SiameseConfig("S7"), "learned"))
    net = net.train().to(memory_format=torch.channels_last)
    P = DEFAULT_PATCH[net.config.siamese.variant]
    D, m = args.max_disp, args.context
    bf16 = _use_bf16(TrainConfig(synthetic=1, bf16="auto"), torch.device("cpu"))
    rows = slice(m, m + P)
    opt = torch.optim.Adam(net.parameters(), lr=1e-6)  # tiny lr: the weights stay realistic
    if args.batch % args.new_strip:
        raise SystemExit("--batch must be a multiple of --new-strip")
    steps = {
        "old": (
            TrainingForward(net, D, bf16, rows, fast=False),
            PatchSampler(samples, PatchConfig(P, D, m, 64, True), 1),
            args.batch,
        ),
        "new": (
            TrainingForward(net, D, bf16, rows, fast=True, bf16_head=args.new_bf16_head == "on"),
            PatchSampler(
                samples, PatchConfig(P, D, m, args.new_pixels, True, strip=args.new_strip), 1
            ),
            args.batch // args.new_strip,
        ),
    }

    def one(name):
        fwd, sampler, n_crops = steps[name]
        t0 = time.perf_counter()
        b = sampler.sample(n_crops)
        scores = fwd(b.left, b.right, b.bi, b.yi, b.xi)
        loss, _ = masked_loss(scores, b, True)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return time.perf_counter() - t0, len(b.bi)

    rates = {k: [] for k in steps}
    pix = {k: [] for k in steps}
    for name in steps:  # warm-up (oneDNN primitive creation)
        one(name), one(name)
    for _ in range(args.rounds):
        for name in steps:
            t, n = 0.0, 0
            for _ in range(args.steps):
                dt, k = one(name)
                t, n = t + dt, n + k
            rates[name].append(args.batch * args.steps / t)
            pix[name].append(n / t)
    print(
        f"S7-learned, D = {D}, patch {P}, context {m}, batch {args.batch} patches, {args.threads} "
        "thread(s), "
        f"bf16 towers {'on' if bf16 else 'off'}; new: {args.new_pixels} px/patch, strip "
        f"{args.new_strip}, "
        f"bf16 head {args.new_bf16_head}"
    )
    print(
        f"{'step':5s} {'patches/s':>10s} {'GT px/s':>9s}   (median of {args.rounds} rounds x "
        f"{args.steps} steps)"
    )
    for name in steps:
        print(
            f"{name:5s} {statistics.median(rates[name]):10.1f} {statistics.median(pix[name]):9.0f}"
        )
    print(
        "speed-up new/old: "
        f"{statistics.median(rates['new']) / statistics.median(rates['old']):.2f}x patches/s, "
        f"{statistics.median(pix['new']) / statistics.median(pix['old']):.2f}x GT px/s"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

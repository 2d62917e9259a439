"""Does ``--strip 4`` train as well as ``--strip 1`` for the same CPU time?  Train split only.

A finished experiment (commit b07a173).  It decided stereowide-train's default ``--strip 4``:
2.6x the patches per CPU second, and at equal CPU time level with or better than strip 1 on the
monitoring crops and the two held-out frames with both seeds (differences of the seeds' spread:
not worse, not shown better).  docs/training.md, "Strip 4 against strip 1 at equal CPU time (why
4 is the default)", has the table.

    grep -v -e middlebury/Art -e flyingthings3d/0008 ../shared/data/splits/train.txt \
        > runs/strip/train.txt
    printf 'middlebury/Art\\nflyingthings3d/0008\\n' > runs/strip/held.txt
    OMP_NUM_THREADS=1 .venv/bin/python experiments/strip_experiment.py \
        --train runs/strip/train.txt --held runs/strip/held.txt \
        --data-root ../shared/data --seconds 240 --seeds 11 12 --out runs/strip

Each arm (strip K, seed S) is one ``stereowide-train`` run (``training.train.train``, the
trainer's defaults apart from the flags below) from the same random init for a seed, for as many
steps as fit into ``--seconds`` of CPU time at that strip's CPU time per step.  The time per step
is measured first per strip, as the difference of a 3-step and a ``--calibrate``-step run (start-up
and warm-up cancel out), so the arms' lr schedules (drops at 60 % / 85 % of the run) fit their
lengths.  Every arm is then scored on the held-out frames (never trained on) with
stereowide-eval's figure: the raw network (``refine: none``), > 3 px All after KITTI background
interpolation, at each frame's search range (evaluate.SEARCH_RANGES); and with the trainer's
monitoring crops (``val_err3``, the same fixed crops for every arm).  CPU time is the process's
(user + system) around each call; one torch thread by default.  Prints a table and writes
<out>/results.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from stereowide_ros.data.datasets import load_split
from stereowide_ros.evaluation.evaluate import evaluate_prediction, search_range
from stereowide_ros.model.matcher import StereoMatcher
from stereowide_ros.model.network import InferenceConfig
from stereowide_ros.model.readout import ReadoutConfig
from stereowide_ros.training.train import TrainConfig, train


def held_out_errors(checkpoint: str, samples) -> dict[str, float]:
    """{frame: raw > 3 px All, interpolated} as stereowide-eval --refine none reports it."""
    m = StereoMatcher.from_checkpoint(checkpoint, inference=InferenceConfig(use_compile=False))
    out = {}
    for s in samples:
        r = m.compute(s.left, s.right, search_range(s.name), ReadoutConfig(refine="none"))
        pred = np.where(r.valid, r.disparity, np.nan)
        d = search_range(s.name)
        out[s.name] = evaluate_prediction(pred, s, d)["interp"][">3px all"]
    return out


def timed_train(cfg: TrainConfig):
    c0 = time.process_time()
    res = train(cfg)
    return res, time.process_time() - c0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--train", required=True, help="split of the training frames")
    ap.add_argument("--held", required=True, help="split of the held-out frames (scored)")
    ap.add_argument("--data-root", default=None, help="data folder (default: the split's)")
    ap.add_argument("--out", required=True, help="folder for the runs and results.json")
    ap.add_argument("--seconds", type=float, default=240.0, help="CPU seconds of training per arm")
    ap.add_argument("--strips", type=int, nargs="+", default=[1, 4], help="strips compared")
    ap.add_argument("--seeds", type=int, nargs="+", default=[11], help="seeds (init + sampling)")
    ap.add_argument("--variant", default="S7", help="--variant of the runs")
    ap.add_argument("--correlation", default="inner", help="--correlation of the runs")
    ap.add_argument("--init", default=None, help="fine-tune this (default: fresh init)")
    ap.add_argument("--lr", type=float, default=1e-3, help="--lr of the runs")
    ap.add_argument("--calibrate", type=int, default=12, help="calibration steps")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--val-batches", type=int, default=40, help="monitoring batches")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    def cfg(strip: int, seed: int, iterations: int, run: Path, val: bool) -> TrainConfig:
        return TrainConfig(
            variant=args.variant,
            correlation=args.correlation,
            train_split=args.train,
            val_split=args.held if val else None,
            data_root=args.data_root,
            init=args.init,
            lr=args.lr,
            strip=strip,
            seed=seed,
            iterations=iterations,
            val_every=iterations,
            val_batches=args.val_batches,
            checkpoint_every=iterations,
            threads=args.threads,
            out=str(run),
        )

    # CPU s per step: two calibration runs per strip, the difference of their times (data loading
    # and start-up cancel out)
    per_step = {}
    for strip in args.strips:
        short_n, long_n = 3, max(args.calibrate, 4)
        _, t_short = timed_train(cfg(strip, 0, short_n, out / f"cal{strip}_a", False))
        _, t_long = timed_train(cfg(strip, 0, long_n, out / f"cal{strip}_b", False))
        per_step[strip] = (t_long - t_short) / (long_n - short_n)
        print(f"strip {strip}: {per_step[strip]:.3f} CPU s per step of 16 patches", flush=True)

    held = load_split(args.held, args.data_root)
    start = held_out_errors(args.init, held) if args.init else None
    if start is not None:
        print(f"starting weights {args.init}: {json.dumps(start)}", flush=True)
    rows = []
    for seed in args.seeds:
        for strip in args.strips:
            steps = max(int(args.seconds / per_step[strip]), 1)
            run = out / f"strip{strip}_seed{seed}"
            res, cpu = timed_train(cfg(strip, seed, steps, run, True))
            errs = held_out_errors(res.checkpoint, held)
            row = {
                "strip": strip,
                "seed": seed,
                "steps": steps,
                "train_cpu_s": cpu,
                "val_err3": res.history[-1].get("val_err3"),
                "train_err3_last50": res.history[-1]["err3"],
                "held_out": errs,
                "held_out_mean": float(np.mean(list(errs.values()))),
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
            res_all = {"per_step": per_step, "start": start, "runs": rows}
            (out / "results.json").write_text(json.dumps(res_all))

    names = [s.name for s in held]
    print(
        "\n| strip | seed | steps (patches) | CPU min | crops val_err3 | "
        + " | ".join(names)
        + " | mean |"
    )
    print("|---:|---:|---:|---:|---:|" + "---:|" * (len(names) + 1))
    if start is not None:
        per = " | ".join(f"{start[n]:.2f}" for n in names)
        mean = np.mean(list(start.values()))
        print(f"| starting weights | - | - | - | - | {per} | {mean:.2f} |")
    for r in rows:
        per = " | ".join(f"{r['held_out'][n]:.2f}" for n in names)
        print(
            f"| {r['strip']} | {r['seed']} | {r['steps']} ({16 * r['steps']}) | "
            f"{r['train_cpu_s'] / 60:.1f} | {r['val_err3']:.2f} | {per} | "
            f"{r['held_out_mean']:.2f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

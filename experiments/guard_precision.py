"""How often is a model that stereowide-adapt's guard accepts really better?  Many adaptation
runs on train-split frames whose ground truth the tool never sees, each with its guard's view
(GT-free scores of the held-out frames) beside the real change of error (GT).

    .venv/bin/python experiments/guard_precision.py --runs 12 --first 0 --out runs/guard/a.jsonl
    .venv/bin/python experiments/guard_precision.py --runs 12 --first 12 --out runs/guard/b.jsonl
    .venv/bin/python experiments/guard_precision.py --report runs/guard/a.jsonl runs/guard/b.jsonl

Each run draws (seeded by its index) a source of 4-8 train-split frames, each cut to at most
640x480 (a robot camera's size; the same window of a frame in every run, so the starting
weights' outputs are computed once), and a recipe (lr, steps, label confidence, BatchNorm,
optimizer, held-out share).  ``adapt(force=True)`` with one held-out check at the last step
writes the last weights; then the starting and the adapted weights run the node's computation
(refine sgm, holes left empty) on every frame of the source: the GT-free scores of
training/self_score.py and the mean confidence of the kept pixels, and the node's default output
(confidence >= 0.05) scored against the GT as stereowide-eval does (> 3 px All after KITTI
background interpolation).  "Really better": that error's mean over all of the source's frames
(held out and adapted on) is lower.  ``--report`` prints each guard rule's decisions against
that: precision (of the accepted models, the share really better), acceptances, and each GT-free
score's correlation with the real change.
"""

from __future__ import annotations

import argparse
import json
import random
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from stereowide_ros.data.datasets import StereoSample, load_split
from stereowide_ros.evaluation.evaluate import evaluate_prediction, search_range
from stereowide_ros.model.matcher import StereoMatcher
from stereowide_ros.model.network import InferenceConfig
from stereowide_ros.pipeline.params import profile_defaults
from stereowide_ros.training.adapt import AdaptConfig, adapt, split_frames
from stereowide_ros.training.adapt_source import SourceFrame
from stereowide_ros.training.guard import GuardRule
from stereowide_ros.training.pseudo_labels import node_output
from stereowide_ros.training.self_score import frame_score

MAX_W, MAX_H = 640, 480


def crop(s: StereoSample) -> StereoSample:
    """The centre window of at most MAX_W x MAX_H (the same columns of both views)."""
    h, w = s.left.shape[:2]
    y0, x0 = max(0, (h - MAX_H) // 2), max(0, (w - MAX_W) // 2)
    sl = (slice(y0, y0 + MAX_H), slice(x0, x0 + MAX_W))
    nonocc = None if s.nonocc is None else s.nonocc[sl]
    return StereoSample(s.name, s.left[sl], s.right[sl], s.disparity[sl], nonocc)


def frame_figures(matcher: StereoMatcher, s: StereoSample) -> dict[str, float]:
    """The guard's GT-free view of one frame's node output and its real error."""
    d = search_range(s.name)
    out = node_output(matcher, s.left, s.right, d)
    fig = frame_score(s.left, s.right, out.disparity)
    kept = out.valid
    fig["mean_conf"] = float(out.confidence[kept].mean()) if kept.any() else 0.0
    threshold = profile_defaults("accurate").confidence_threshold
    pred = np.where(kept & (out.confidence >= threshold), out.disparity, np.nan)
    ev = evaluate_prediction(pred, s, d)
    fig["err3"] = ev["interp"][">3px all"]
    fig["published_err3"] = ev["published"][">3px published"]
    fig["coverage"] = ev["published"]["coverage"]
    return fig


def matcher(path) -> StereoMatcher:
    return StereoMatcher.from_checkpoint(path, inference=InferenceConfig(use_compile=False))


def draw(index: int, names: list[str]) -> tuple[list[str], AdaptConfig, int]:
    """The source frames, recipe and held-out count of run ``index`` (seeded by it)."""
    rng = random.Random(1000 + index)
    k = rng.choice([4, 5, 6, 8])
    frames = rng.sample(names, k)
    held = rng.choice([1, 2, 3])
    steps = rng.choice([60, 120, 200])
    cfg = AdaptConfig(
        out="",
        lr=rng.choice([3e-5, 1e-4, 3e-4, 1e-3]),
        optimizer=rng.choice(["adam", "adam", "sgd"]),
        confidence=rng.choice([0.2, 0.3, 0.5]),
        bn=rng.choice(["frozen", "frozen", "train"]),
        holdout=min(0.99, (held + 0.4) / k),
        max_holdout=held,
        max_steps=steps,
        eval_every=steps,
        minutes=60.0,
        seed=index,
        cache_dir="runs/guard/cache",
        progress=False,
        force=True,
    )
    return frames, cfg, steps


def run_one(index: int, samples: dict[str, StereoSample], start: dict) -> dict:
    frames, cfg, steps = draw(index, sorted(samples))
    src = [SourceFrame(n, samples[n].left, samples[n].right, search_range(n)) for n in frames]
    held = [frames[i] for i in split_frames(len(frames), cfg.holdout, cfg.max_holdout)]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "adapted.pt"
        t0 = time.perf_counter()
        res = adapt(src, replace(cfg, out=str(out)), source=f"guard run {index}")
        seconds = time.perf_counter() - t0
        m = matcher(out)
        after = {n: frame_figures(m, samples[n]) for n in frames}
    return {
        "run": index,
        "frames": frames,
        "held_out": held,
        "recipe": cfg.recipe(),
        "steps": res.steps,
        "seconds": seconds,
        "start": {n: start[n] for n in frames},
        "after": after,
    }


def start_figures(samples: dict[str, StereoSample], cache: Path) -> dict:
    if cache.is_file():
        return json.loads(cache.read_text())
    m = matcher(None)
    figs = {n: frame_figures(m, s) for n, s in samples.items()}
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps(figs, indent=1))
    return figs


GT_FREE = ("confirmed", "lr_rate", "photo", "mean_conf")
# in each score's own units: points of a % for the shares, std units for photo, probability
MARGINS = {
    "confirmed": (0.0, 0.25, 0.5, 1.0),
    "lr_rate": (0.0, 0.25, 0.5, 1.0),
    "photo": (0.0, 0.002, 0.005, 0.01),
    "mean_conf": (0.0, 0.002, 0.005, 0.01),
}


def _mean(rec: dict, which: str, key: str, names: list[str]) -> float:
    return float(np.mean([rec[which][n][key] for n in names]))


def change(rec: dict, key: str, names: list[str] | None = None) -> float:
    """after - start of ``key``'s mean over ``names`` (default: all of the run's frames)."""
    names = rec["frames"] if names is None else names
    return _mean(rec, "after", key, names) - _mean(rec, "start", key, names)


def rules() -> list[GuardRule]:
    """The rules measured: training/guard.py's GuardRule, the code the tool decides with."""
    out = []
    for key in GT_FREE:
        for margin in MARGINS[key]:
            out.append(GuardRule(f"{key} mean > {margin:g}", key, margin=margin))
        out.append(GuardRule(f"{key} on every frame", key, every_frame=True))
    return out


def accepts(rule: GuardRule, rec: dict) -> bool:
    held = rec["held_out"]
    return rule.accepts([rec["start"][n] for n in held], [rec["after"][n] for n in held])


def report(recs: list[dict]) -> None:
    recs = sorted(recs, key=lambda r: r["run"])
    print(f"{len(recs)} runs")
    print(
        "| run | frames (held out) | lr | opt | steps | conf | bn | Δ err all | Δ err held | "
        "Δ confirmed held |"
    )
    print("|---|---|---:|---|---:|---:|---|---:|---:|---:|")
    for r in recs:
        rc = r["recipe"]
        print(
            f"| {r['run']} | {len(r['frames'])} ({len(r['held_out'])}) | {rc['lr']:g} | "
            f"{rc['optimizer']} | {r['steps']} | {rc['confidence']} | {rc['bn']} | "
            f"{change(r, 'err3'):+.2f} | {change(r, 'err3', r['held_out']):+.2f} | "
            f"{change(r, 'confirmed', r['held_out']):+.2f} |"
        )
    better = [change(r, "err3") < 0 for r in recs]
    print(f"really better: {sum(better)} of {len(recs)}")
    print("| rule | accepted | really better among them | precision |")
    print("|---|---:|---:|---:|")
    # "confirmed mean > 0" is the guard the tool used to write by (one check, at the end)
    table = {rule.name: [accepts(rule, r) for r in recs] for rule in rules()}
    for name, acc in table.items():
        n = sum(acc)
        good = sum(a and b for a, b in zip(acc, better))
        prec = f"{100.0 * good / n:.0f} %" if n else "-"
        print(f"| {name} | {n} | {good} | {prec} |")
    real = np.array([change(r, "err3") for r in recs])
    print("| GT-free score (held-out mean change) | correlation with Δ err all |")
    print("|---|---:|")
    for key in GT_FREE:
        x = np.array([change(r, key, r["held_out"]) for r in recs])
        c = float(np.corrcoef(x, real)[0, 1]) if len(recs) > 2 and x.std() > 0 else float("nan")
        print(f"| {key} | {c:+.2f} |")


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--split", default="../shared/data/splits/train.txt", help="frames to draw")
    ap.add_argument("--runs", type=int, default=10, help="adaptation runs in this process")
    ap.add_argument("--first", type=int, default=0, help="index of the first run (its seed)")
    ap.add_argument("--out", default="runs/guard/runs.jsonl", help="one JSON line per run")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--report", nargs="*", help="print the analysis of these result files")
    args = ap.parse_args()
    if args.report:
        report([json.loads(ln) for f in args.report for ln in Path(f).read_text().splitlines()])
        return
    torch.set_num_threads(args.threads)
    samples = {s.name: crop(s) for s in load_split(args.split)}
    start = start_figures(samples, Path("runs/guard/start.json"))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    done = (
        {json.loads(ln)["run"] for ln in out.read_text().splitlines()} if out.exists() else set()
    )
    for i in range(args.first, args.first + args.runs):
        if i in done:
            continue
        rec = run_one(i, samples, start)
        with out.open("a") as f:
            f.write(json.dumps(rec) + "\n")
        print(f"run {i}: {rec['seconds']:.0f} s", flush=True)


if __name__ == "__main__":
    main()

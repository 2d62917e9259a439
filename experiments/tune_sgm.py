"""Score SGM settings on a split (the train split: the regularisation's constants are chosen there,
never on val), from cached cost volumes of the shipped weights.

A finished experiment (commits 1611c68, d7727d6, 7f105ff).  It decided ``SgmConfig``'s defaults:
cost cap 4, P1 10, P2 96, P2 gradient 8 (the intensity-adaptive P2: 6.85 -> 6.63 % > 3 px on the
real train frames), 4 paths (8 measured worse and cost twice the aggregation), the left band
(margin 6) and the left-right check on; docs/accuracy.md, "How the regularisation was tuned", has
the search and the per-frame table against the raw argmax and tuned SGBM (``--baselines``).  Kept
to re-score a setting.

    python experiments/tune_sgm.py --split ../shared/data/splits/train.txt --cache runs/vol \
        --config p1=10,p2=96,p2_gradient=8 --config p1=8,p2=64 [--config lr=0,...]

For each frame the shipped S7 + learned cost volume is computed once (as stereowide-eval does:
the dataset's search range D) and cached as float16 under --cache.  Each --config (SgmConfig
fields, plus lr=0/1 for the left-right check and subpixel=0/1) is run on every frame and scored
with >3 px All after KITTI background interpolation, with the holes left empty (as the node
publishes them by default) and with SGM's own filling.  Prints one line per config: the mean over
all frames and over the real (non-synthetic) ones; --per-frame adds a table."""

from __future__ import annotations

import argparse
import os
from dataclasses import fields
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from stereowide_ros import StereoMatcher
from stereowide_ros.data.datasets import load_entry, read_split
from stereowide_ros.evaluation.evaluate import search_range
from stereowide_ros.model.matcher import to_gray
from stereowide_ros.evaluation.metrics import evaluate_frame, interpolate_background
from stereowide_ros.model import sgm

SYNTHETIC = ("flyingthings3d/",)


def parse_config(text: str) -> tuple[sgm.SgmConfig, bool, bool]:
    kw, lr, sub = {}, True, False
    types = {f.name: f.type for f in fields(sgm.SgmConfig)}
    for item in filter(None, text.split(",")):
        k, _, v = item.partition("=")
        if k == "lr":
            lr = v not in ("0", "false")
        elif k == "subpixel":
            sub = v not in ("0", "false")
        elif k in types:
            kw[k] = (
                int(v)
                if types[k] in ("int", int)
                else (v in ("1", "true") if types[k] in ("bool", bool) else float(v))
            )
        else:
            raise SystemExit(
                f"unknown setting {k!r}; SgmConfig fields: {sorted(types)}, lr, subpixel"
            )
    return sgm.SgmConfig(**kw), lr, sub


def cached_volumes(entries: list[str], data_root: Path, cache: Path):
    cache.mkdir(parents=True, exist_ok=True)
    matcher = None
    for e in tqdm(entries, desc="volumes", unit="frame"):
        path = cache / (e.replace("/", "_") + ".npz")
        if not path.is_file():
            matcher = matcher or StereoMatcher.from_checkpoint()
            s = load_entry(data_root, e)
            D = search_range(e)
            with torch.inference_mode():
                v = (
                    matcher.cost_volume(s.left, s.right, D)[0]
                    .permute(1, 2, 0)
                    .contiguous()
                    .numpy()
                )
            np.savez(
                path,
                vol=v.astype(np.float16),
                gray=to_gray(s.left),
                gray_right=to_gray(s.right),  # for the sub-pixel step's photometric alignment
                gt=s.disparity,
                nonocc=s.nonocc if s.nonocc is not None else np.zeros(0),
                D=D,
            )
        yield e, path


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--split",
        required=True,
        help="split file (use the train split: val is for reporting only)",
    )
    ap.add_argument(
        "--data-root",
        type=Path,
        default=None,
        help="data folder (default: the split folder's parent)",
    )
    ap.add_argument(
        "--cache",
        type=Path,
        default=Path("runs/vol"),
        help="folder for the cached volumes (default runs/vol)",
    )
    ap.add_argument(
        "--config",
        action="append",
        default=[],
        metavar="K=V,...",
        help="SGM settings to score (repeatable; default: the shipped SgmConfig())",
    )
    ap.add_argument("--per-frame", action="store_true", help="also print each frame's error")
    ap.add_argument(
        "--baselines",
        action="store_true",
        help=(
            "also score the raw argmax of the same volumes and tuned OpenCV SGBM on the same "
            "frames"
        ),
    )
    args = ap.parse_args()
    if os.path.basename(args.split).startswith("val"):
        print("warning: scoring on a val split: use it to report, never to choose settings")
    root = args.data_root or Path(args.split).resolve().parent.parent
    frames = list(cached_volumes(read_split(args.split), root, args.cache))
    if args.baselines:
        from stereowide_ros.model.sgbm import run_sgbm, tuned

        base = {}
        for e, path in frames:
            z = np.load(path)
            vol = z["vol"].astype(np.float32)
            d = np.arange(vol.shape[2])[None, None, :] <= np.arange(vol.shape[1])[None, :, None]
            raw = np.where(d & np.isfinite(vol), vol, -np.inf).argmax(-1).astype(np.float32)
            s = load_entry(root, e)
            sg = run_sgbm(s.left, s.right, tuned(), int(z["D"]))
            noc = z["nonocc"] if z["nonocc"].size else None
            base[e] = [
                evaluate_frame(interpolate_background(p), z["gt"], noc)[">3px all"]
                for p in (raw, sg)
            ]
        real = [e for e in base if not e.startswith(SYNTHETIC)]
        for i, name in enumerate(("raw argmax", "tuned SGBM")):
            print(
                f"{name}: >3px All interpolated: all {len(base)} frames "
                f"{np.mean([base[k][i] for k in base]):.2f}, "
                f"real {len(real)} frames {np.mean([base[k][i] for k in real]):.2f}"
            )
            if args.per_frame:
                for e in base:
                    print(f"  {e}: {base[e][i]:.2f}")
    for text in args.config or [""]:
        cfg, lr, sub = parse_config(text)
        res = {}
        for e, path in frames:
            z = np.load(path)
            gray = np.rint(z["gray"] * 255).astype(np.uint8)
            right = None
            if sub:  # the node's sub-pixel step aligns with the right image too (matcher.py)
                g = (
                    z["gray_right"]
                    if "gray_right" in z.files
                    else to_gray(load_entry(root, e).right)
                )
                right = np.rint(g * 255).astype(np.uint8)
            r = sgm.regularise(
                z["vol"].astype(np.float32), gray, cfg, subpixel=sub, lr_check=lr, right_gray=right
            )
            noc = z["nonocc"] if z["nonocc"].size else None
            holes = np.where(r.valid, r.disparity, np.nan)
            filled = np.where(r.valid | r.filled, r.disparity, np.nan)
            res[e] = [
                evaluate_frame(interpolate_background(p), z["gt"], noc)[">3px all"]
                for p in (holes, filled)
            ]
        real = [e for e in res if not e.startswith(SYNTHETIC)]
        m = lambda keys, i: float(np.mean([res[k][i] for k in keys]))  # noqa: E731
        print(
            f"{text or 'shipped defaults'}: >3px All interpolated, holes / filled: all {len(res)} "
            "frames "
            f"{m(res, 0):.2f} / {m(res, 1):.2f}, real {len(real)} frames {m(real, 0):.2f} / "
            f"{m(real, 1):.2f}"
        )
        if args.per_frame:
            for e, (a, b) in res.items():
                print(f"  {e}: {a:.2f} / {b:.2f}")


if __name__ == "__main__":
    main()

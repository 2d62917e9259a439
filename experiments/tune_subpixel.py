"""Choose the sub-pixel method on a split (the train split: never val), from cached volumes of the
shipped weights.

A finished experiment (commits 0fb9aad, b610264).  It decided ``subpixel: true``'s method: SGM's
parabola on its aggregated cost (the C readout's 1/16 px), a bilateral filter of 7 px / 2 px
(the network's scores and the soft-argmax measured worse; 9 and 13 px barely better at 1.6x and
3x the time), then the photometric alignment (9 px window, 2 Gauss-Newton steps, at most 0.75 px)
and the filter again; the left-right check stays on integer disparities.  docs/accuracy.md,
"Sub-pixel disparity", has the tables.  benchmarks/bench_subpixel.py times the chosen step on
this script's cache.

    python experiments/tune_subpixel.py --split ../shared/data/splits/train.txt --cache runs/subpix

Per frame, once: the S7 + learned score volume at the dataset's search range D (as
stereowide-eval computes it; float32 under --cache/<frame>/vol.npy), then SGM with the shipped
constants, and the few values every sub-pixel method needs around each pixel's integer
disparity (--cache/<frame>/nb.npz): SGM's aggregated cost S at d-1..d+1 and the network's scores
at d-3..d+3, for the left view and the right view (for the sub-pixel left-right check).  Then
every candidate (model/subpixel.py: parabola or equiangular fit on S or on the scores,
soft-argmax of the softmax, each optionally smoothed along the surface; the left-right check on
integer or sub-pixel disparities; the photometric alignment of model/photometric.py on the
default, with the images) is scored from those in seconds, with the node's defaults
otherwise (holes left empty), after KITTI background interpolation: EPE, > 0.5 / 1 / 2 / 3 px
All, and the density and error of the pixels the check keeps.  Prints one line per candidate:
means over all frames and over the real (non-synthetic) ones."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

from stereowide_ros.data.datasets import load_entry, read_split
from stereowide_ros.evaluation.evaluate import search_range
from stereowide_ros.model.matcher import to_gray
from stereowide_ros.evaluation.metrics import evaluate_frame, interpolate_background
from stereowide_ros.model import photometric, sgm, subpixel

SYNTHETIC = ("flyingthings3d/",)
KEYS = ("EPE all", ">0.5px all", ">1px all", ">2px all", ">3px all")

# name -> (SubpixelConfig or None for integers, the C kernel's 1/16 parabola on S, lr mode, tol)
CANDIDATES: dict[str, tuple] = {
    "integer (today's default)": (None, False, "int", 1.0),
    "S parabola, C 1/16 (today's subpixel)": (None, True, "int", 1.0),
    "S parabola": (subpixel.SubpixelConfig(source="cost"), False, "int", 1.0),
    "S equiangular": (
        subpixel.SubpixelConfig(source="cost", fit="equiangular"),
        False,
        "int",
        1.0,
    ),
    "score parabola": (subpixel.SubpixelConfig(), False, "int", 1.0),
    "score equiangular": (subpixel.SubpixelConfig(fit="equiangular"), False, "int", 1.0),
    **{
        f"soft-argmax r={r} t={t:g}": (
            subpixel.SubpixelConfig(fit="soft_argmax", radius=r, temperature=t),
            False,
            "int",
            1.0,
        )
        for r in (1, 2, 3)
        for t in (0.5, 1.0)
    },
    **{
        f"{src} parabola + smooth {dm} / {sd:g}": (
            subpixel.SubpixelConfig(source=src, smooth_diameter=dm, smooth_sigma_disp=sd),
            False,
            "int",
            1.0,
        )
        for src in ("score", "cost")
        for dm in (5, 9, 13)
        for sd in (0.5, 1.0)
    },
    # the C kernel's offsets (S parabola, 1/16 px), smoothed
    **{
        f"S parabola C 1/16 + smooth {dm} / {sd:g}": (
            subpixel.SubpixelConfig(source="cost", smooth_diameter=dm, smooth_sigma_disp=sd),
            True,
            "int",
            1.0,
        )
        for dm in (5, 7, 9, 13, 17)
        for sd in (1.0, 2.0, 3.0, 4.0)
    },
}


# photometric alignment (model/photometric.py) after the default's smoothing, then smoothed again:
# name -> (window, iterations, max_correction); "node" is sgm.refine_subpixel as the node runs it
PHOTOMETRIC: dict[str, tuple[int, int, float]] = {
    **{
        f"photometric {win} px, {it} it, <= {cl:g} px": (win, it, cl)
        for win in (7, 9, 11)
        for it in (1, 2, 3)
        for cl in ((0.5,) if it == 1 else (0.5, 0.75, 1.0))
    },
}


def photometric_disparity(
    z: dict, gray: tuple[np.ndarray, np.ndarray], params: tuple[int, int, float] | None
) -> tuple[np.ndarray, np.ndarray]:
    """(disparity, valid) of the default (C parabola, smoothed) then aligned photometrically with
    ``params`` and smoothed again; ``None``: sgm.refine_subpixel itself (the node's path)."""
    valid = (z["kind"] == sgm.VALID) & ~z["unusable"]
    if params is None:
        return sgm.refine_subpixel(z["dl"], z["off_c"], valid, *gray), valid
    sm = lambda d: subpixel.smooth(d, valid, subpixel.SMOOTH_DIAMETER, subpixel.SMOOTH_SIGMA_DISP)  # noqa: E731
    d = sm(z["dl"].astype(np.float32) + z["off_c"])
    win, it, cl = params
    return sm(photometric.refine(*gray, d, valid, win, it, cl)), valid


def lr_candidates(base: subpixel.SubpixelConfig) -> dict[str, tuple]:
    """The left-right check on sub-pixel disparities, beside the integer one."""
    return {
        f"{base.source} {base.fit}, sub-pixel LR tol {tol:g}": (base, False, "sub", tol)
        for tol in (0.5, 0.75, 1.0, 1.5)
    }


def _right_neighbourhood(vol: np.ndarray, dr: np.ndarray, radius: int) -> np.ndarray:
    """The right view's values V_R(x, d) = V(x + d, d) at dr - radius .. dr + radius (NaN where
    x + d leaves the image or d leaves 0..D)."""
    h, w, n = vol.shape
    rows = np.arange(h)[:, None]
    x = np.arange(w)[None, :]
    out = np.empty((h, w, 2 * radius + 1))
    for j, k in enumerate(range(-radius, radius + 1)):
        d = dr + k
        xs = x + d
        ok = (d >= 0) & (d < n) & (xs < w)
        v = vol[rows, np.clip(xs, 0, w - 1), np.clip(d, 0, n - 1)]
        out[..., j] = np.where(ok & np.isfinite(v), v, np.nan)
    return out


def volume(entry: str, root: Path, folder: Path) -> Path:
    if not (folder / "vol.npy").is_file():
        import torch

        from stereowide_ros import StereoMatcher

        folder.mkdir(parents=True, exist_ok=True)
        s = load_entry(root, entry)
        D = search_range(entry)
        with torch.inference_mode():
            v = StereoMatcher.from_checkpoint().cost_volume(s.left, s.right, D)
        np.save(folder / "tmp.npy", v[0].permute(1, 2, 0).contiguous().numpy())
        np.savez(
            folder / "meta.npz",
            left=s.left,
            right=s.right,
            gt=s.disparity,
            nonocc=s.nonocc if s.nonocc is not None else np.zeros(0),
            D=D,
        )
        (folder / "tmp.npy").rename(folder / "vol.npy")
    return folder


def neighbourhoods(folder: Path, cfg: sgm.SgmConfig) -> dict[str, np.ndarray]:
    """SGM's integer result and the values around it (cached as nb.npz)."""
    path = folder / "nb.npz"
    if path.is_file():
        return dict(np.load(path))
    vol = np.load(folder / "vol.npy")
    meta = np.load(folder / "meta.npz")
    D = int(meta["D"])
    gray = np.rint(to_gray(meta["left"]) * np.float32(255.0)).astype(np.uint8)
    cost, best = sgm.costs(vol, cfg.cost_cap)
    dl, off_c, dr = sgm.aggregate_readout(cost, gray, cfg)
    S = sgm.aggregate(cost, gray, cfg)
    nonfinite = ~np.isfinite(best)
    band = sgm.left_band_mask(dl, D, cfg.band_margin)
    kind = sgm.occlusion_kind(dl, dr, 1.0, D)
    out = {
        "dl": dl,
        "dr": dr,
        "off_c": off_c,
        "unusable": band | nonfinite,
        "kind": kind,
        "S3": subpixel.neighbourhood(S, dl, 1).astype(np.float32),
        "SR3": _right_neighbourhood(S, dr, 1).astype(np.float32),
        "s7": subpixel.neighbourhood(vol, dl, 3).astype(np.float32),
        "sR3": _right_neighbourhood(vol, dr, 1).astype(np.float32),
        "gt": meta["gt"],
        "nonocc": meta["nonocc"],
    }
    np.savez(path, **out)
    return out


def _values(z: dict, config: subpixel.SubpixelConfig, right: bool) -> np.ndarray:
    if config.source == "cost":
        return (z["SR3"] if right else z["S3"]).astype(np.float64)
    s = (z["sR3"] if right else z["s7"]).astype(np.float64)
    r = config.radius if config.fit == "soft_argmax" and not right else 1
    c = s.shape[-1] // 2
    return s[..., c - r : c + r + 1]


def candidate_disparity(z: dict, spec: tuple) -> tuple[np.ndarray, np.ndarray]:
    """(disparity, valid) of one candidate on one frame's neighbourhoods."""
    config, c_parabola, lr, tol = spec
    dl = z["dl"]
    if config is None or c_parabola:
        disp = dl.astype(np.float32) + (z["off_c"] if c_parabola else np.float32(0))
    else:
        disp = dl.astype(np.float32) + subpixel.offsets(_values(z, config, False), config)
    if lr == "int":
        valid = (z["kind"] == sgm.VALID) & ~z["unusable"]
    else:
        dr = z["dr"].astype(np.float32) + subpixel.offsets(_values(z, config, True), config)
        valid = subpixel_lr(disp, dr, tol) & ~z["unusable"]
    if config is not None and config.smooth_diameter:
        disp = subpixel.smooth(disp, valid, config.smooth_diameter, config.smooth_sigma_disp)
    return disp, valid


def subpixel_lr(dl: np.ndarray, dr: np.ndarray, tol: float) -> np.ndarray:
    """|d_L(x) - d_R(x - d_L(x))| <= tol with d_R linearly interpolated at the sub-pixel x -
    d_L(x)."""
    h, w = dl.shape
    xr = np.clip(np.arange(w)[None, :] - dl, 0, w - 1)
    x0 = np.floor(xr).astype(np.int64)
    x1 = np.minimum(x0 + 1, w - 1)
    a = xr - x0
    rows = np.arange(h)[:, None]
    back = (1 - a) * dr[rows, x0] + a * dr[rows, x1]
    return np.abs(dl - back) <= tol


def score(z: dict, disp: np.ndarray, valid: np.ndarray) -> dict[str, float]:
    gt = z["gt"]
    noc = z["nonocc"] if z["nonocc"].size else None
    pred = np.where(valid, disp, np.nan)
    r = evaluate_frame(interpolate_background(pred), gt, noc)
    res = {k: r[k] for k in KEYS}
    has = np.isfinite(gt)
    kept = has & valid
    e = np.abs(disp[kept] - gt[kept])
    res["kept %"] = 100.0 * kept.sum() / max(has.sum(), 1)
    res["kept >1px"] = 100.0 * float((e > 1).mean()) if e.size else float("nan")
    res["kept correct %"] = 100.0 * float((e <= 1).sum()) / max(has.sum(), 1)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--split", required=True, help="split file (use the train split: val is for reporting)"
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
        default=Path("runs/subpix"),
        help="folder for the cached volumes and neighbourhoods (default runs/subpix)",
    )
    ap.add_argument(
        "--only",
        default="",
        help="score only the candidates whose name contains this text",
    )
    ap.add_argument("--per-frame", action="store_true", help="also print each frame's figures")
    args = ap.parse_args()
    if os.path.basename(args.split).startswith("val"):
        print("warning: scoring on a val split: use it to report, never to choose settings")
    root = args.data_root or Path(args.split).resolve().parent.parent
    cfg = sgm.SgmConfig()
    entries = read_split(args.split)
    frames = {
        e: neighbourhoods(volume(e, root, args.cache / e.replace("/", "_")), cfg) for e in entries
    }
    cands = dict(CANDIDATES)
    for base in (subpixel.SubpixelConfig(), subpixel.SubpixelConfig(source="cost")):
        cands.update(lr_candidates(base))
    real = [e for e in entries if not e.startswith(SYNTHETIC)]
    cols = (*KEYS, "kept %", "kept >1px", "kept correct %")
    print(f"{'candidate':48s} | " + " | ".join(f"{c:>14s}" for c in cols) + "  (all / real)")
    for name, spec in cands.items():
        if args.only not in name:
            continue
        res = {e: score(z, *candidate_disparity(z, spec)) for e, z in frames.items()}
        mean = lambda keys, c: np.mean([res[e][c] for e in keys])  # noqa: E731
        cells = [f"{mean(entries, c):6.3f}/{mean(real, c):6.3f}" for c in cols]
        print(f"{name:48s} | " + " | ".join(f"{c:>14s}" for c in cells), flush=True)
        if args.per_frame:
            for e in entries:
                print(f"    {e:24s} " + " ".join(f"{res[e][c]:7.3f}" for c in cols))
    # the grey images as the matcher gives them to SGM (uint8)
    gray = {}
    for e in entries:
        meta = np.load(args.cache / e.replace("/", "_") / "meta.npz")
        gray[e] = tuple(
            np.rint(to_gray(meta[k]) * np.float32(255.0)).astype(np.uint8)
            for k in ("left", "right")
        )
    for name, params in {
        "node: sgm.refine_subpixel with both images": None,
        **PHOTOMETRIC,
    }.items():
        if args.only not in name:
            continue
        res = {e: score(z, *photometric_disparity(z, gray[e], params)) for e, z in frames.items()}
        mean = lambda keys, c: np.mean([res[e][c] for e in keys])  # noqa: E731
        cells = [f"{mean(entries, c):6.3f}/{mean(real, c):6.3f}" for c in cols]
        print(f"{name:48s} | " + " | ".join(f"{c:>14s}" for c in cells), flush=True)


if __name__ == "__main__":
    main()

"""Sub-pixel accuracy through the running node: a textured slanted plane with non-integer
disparity (data/slanted_plane.py: d = 10.3 + 0.04 x + 0.02 y, 320x240, D = 64) published to the
installed node over real DDS, once with its defaults and once with `subpixel: false` (integer
disparities), beside OpenCV SGBM (stereo_image_proc's defaults and the tuned setting) on the same
pair.

    AMENT_PREFIX_PATH=.venv python -m benchmarks.eval_slanted_plane [--seeds 3] [--png DIR]

Prints, per output, over the GT pixels it publishes (the band x < 40 has no GT): the mean error of
those within 1 px, the EPE, the % more than 1 px off, and the share of GT pixels published; means
over --seeds textures.  --png writes the plane's point cloud seen from the side (docs/ros.md)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from stereowide_ros.data.slanted_plane import make_slanted_plane, subpixel_errors
from stereowide_ros.cli.demo import Client
from stereowide_ros.camera.image_msgs import decode_disparity
from stereowide_ros.ros.node_process import NodeProcess
from stereowide_ros.ros.ros_env import apply_dds_profile, use_local_discovery
from stereowide_ros.model.sgbm import run_sgbm, stereo_image_proc_defaults, tuned

D = 64
FX, BASELINE = 256.0, 0.12  # the camera_info the plane is published with (0.8 w, 12 cm)


def run_node(client: Client, params: dict, samples, timeout: float, log: Path) -> list:
    """The node's disparity (NaN = invalid) for every sample, with ``params``."""
    node = NodeProcess({"max_disparity": D, **params}, log_path=log, profile_from_env=True)
    node.start()
    out = []
    try:
        client.wait_for_node(120.0, node)
        for i, s in enumerate(samples):
            stamp = (2000 + len(out)) * 10**9 + i * 10**8 + (1 if params else 0)
            client.publish(s, stamp, FX, BASELINE)
            got = client.wait_for(stamp, timeout)
            if got is None:
                raise RuntimeError(f"no DisparityImage within {timeout:g} s ({params})")
            out.append((decode_disparity(got[0]), got[0].delta_d))
    finally:
        node.stop()
    return out


def side_view(path: Path, clouds: dict[str, np.ndarray], gt: np.ndarray) -> None:
    """Depth Z against image row y for one column band: the plane seen from the side, as a
    point cloud viewer shows it; integer disparities come in terraces."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(clouds), figsize=(5 * len(clouds), 4), sharey=True)
    cols = slice(150, 170)
    ys = np.repeat(np.arange(gt.shape[0])[:, None], cols.stop - cols.start, 1)
    for ax, (name, d) in zip(np.atleast_1d(axes), clouds.items()):
        dd = d[:, cols]
        ok = np.isfinite(dd) & (dd > 0)
        ax.scatter(ys[ok], FX * BASELINE / dd[ok], s=0.3, c="tab:blue")
        ax.plot(np.arange(gt.shape[0]), FX * BASELINE / gt[:, 160], "k-", lw=0.8, label="truth")
        ax.set_title(name)
        ax.set_xlabel("image row y")
        ax.legend(loc="upper right")
    np.atleast_1d(axes)[0].set_ylabel("depth Z (m), columns 150-169")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


def breakdown(outputs: dict[str, list], samples) -> None:
    """Where the sub-pixel error lies: by the fractional part of the true disparity (a matcher
    locked to integers errs towards the nearest one: negative above .5, positive below) and by
    image rows (the border rows, where the network sees past the image)."""
    bins = np.linspace(0.0, 1.0, 9)
    for name, preds in outputs.items():
        preds = [np.where(np.isfinite(p) & (p >= 0), p, np.nan) for p in preds]  # published only
        e = np.concatenate([(p - s.disparity).ravel() for p, s in zip(preds, samples)])
        gt = np.concatenate([s.disparity.ravel() for s in samples])
        ok = np.isfinite(e) & np.isfinite(gt) & (np.abs(e) <= 1.0)
        frac = gt - np.floor(gt)
        cells = []
        for lo, hi in zip(bins[:-1], bins[1:]):
            sel = ok & (frac >= lo) & (frac < hi)
            cells.append(f"{lo:.3f}: {e[sel].mean():+.3f} / {np.abs(e[sel]).mean():.3f}")
        print(f"{name}: signed / absolute error within 1 px by fractional part")
        print("    " + "; ".join(cells))
        h = samples[0].disparity.shape[0]
        rows = {
            "rows 0-7": slice(0, 8),
            f"rows 8-{h - 9}": slice(8, h - 8),
            f"rows {h - 8}-{h - 1}": slice(h - 8, h),
        }
        parts = []
        for label, sl in rows.items():
            a = np.concatenate(
                [np.abs(p[sl] - s.disparity[sl]).ravel() for p, s in zip(preds, samples)]
            )
            parts.append(f"{label}: EPE {np.nanmean(a):.3f}")
        print("    " + "; ".join(parts))


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seeds", type=int, default=3, help="textures to average over (default 3)")
    ap.add_argument("--png", type=Path, default=None, help="write the side view picture here")
    ap.add_argument(
        "--out", type=Path, default=Path("runs/slanted_plane"), help="folder for node logs"
    )
    ap.add_argument(
        "--breakdown",
        action="store_true",
        help="also print the signed and absolute error by the true disparity's fractional part "
        "(pixels within 1 px) and the mean error by row band",
    )
    ap.add_argument(
        "--timeout", type=float, default=120.0, help="seconds to wait for each frame (default 120)"
    )
    args = ap.parse_args()
    if args.seeds < 1:
        print("eval_slanted_plane: error: --seeds must be >= 1", file=sys.stderr)
        return 2
    use_local_discovery(77)
    apply_dds_profile()
    samples = [make_slanted_plane(seed=k) for k in range(args.seeds)]
    outputs: dict[str, list] = {}
    client = Client()
    try:
        for name, params in (
            ("node defaults", {}),
            ("node, subpixel: false", {"subpixel": False}),
        ):
            got = run_node(client, params, samples, args.timeout, args.out / f"{len(outputs)}.log")
            outputs[name] = [d for d, _ in got]
            print(f"{name}: delta_d {got[0][1]:g}")
    finally:
        client.close()
    for name, cfg in (
        ("SGBM, stereo_image_proc defaults", stereo_image_proc_defaults()),
        ("SGBM, tuned", tuned()),
    ):
        outputs[name] = [run_sgbm(s.left, s.right, cfg, D) for s in samples]
    keys = ("mean_within_1px", "epe", "bad1", "coverage")
    print(f"{'output':34s} | mean err within 1 px | EPE (px) | > 1 px (%) | GT published (%)")
    for name, preds in outputs.items():
        r = [subpixel_errors(p, s.disparity) for p, s in zip(preds, samples)]
        m = [float(np.mean([x[k] for x in r])) for k in keys]
        print(f"{name:34s} | {m[0]:20.3f} | {m[1]:8.3f} | {m[2]:10.2f} | {m[3]:16.1f}")
    if args.breakdown:
        breakdown(outputs, samples)
    if args.png is not None:
        side_view(
            args.png,
            {
                "integer (subpixel: false)": outputs["node, subpixel: false"][0],
                "sub-pixel (the default)": outputs["node defaults"][0],
            },
            samples[0].disparity,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

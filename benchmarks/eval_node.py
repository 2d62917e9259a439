"""The node's accuracy with its default parameters, measured through the running node over real
DDS.

    AMENT_PREFIX_PATH=.venv python benchmarks/eval_node.py --split ../shared/data/splits/val.txt

Starts the installed node (the executable `ros2 run stereowide_ros node` runs) once per search
range D (the only parameter set: `max_disparity`, the dataset's range as stereowide-eval uses it),
publishes every frame of the split as a camera driver would (rgb8 or mono8 Image + CameraInfo,
reliable, the shipped large-image Fast DDS profile), takes the DisparityImage that comes back and
scores it like stereowide-eval (>3 px All raw and after KITTI background interpolation; invalid =
`min_disparity - 1`).  With --compare RESULTS_JSON (a stereowide-eval results.json with SGBM rows),
prints the ratio to tuned SGBM and the frames won."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from stereowide_ros.data.datasets import load_split
from stereowide_ros.cli.demo import Client
from stereowide_ros.evaluation.evaluate import evaluate_prediction, search_range
from stereowide_ros.camera.image_msgs import decode_disparity, header_at, stereo_camera_infos
from stereowide_ros.ros.node_process import NodeProcess
from stereowide_ros.ros.ros_env import apply_dds_profile, use_local_discovery


def publish(client: Client, img_l: np.ndarray, img_r: np.ndarray, stamp_ns: int) -> None:
    from stereowide_ros.camera.image_msgs import numpy_to_image

    h, w = img_l.shape[:2]
    li, ri = stereo_camera_infos(stamp_ns, w, h, 0.8 * w, 0.12)
    client.pub["left/camera_info"].publish(li)
    client.pub["right/camera_info"].publish(ri)
    enc = "rgb8" if img_l.ndim == 3 else "mono8"
    for side, img, info in (("left", img_l, li), ("right", img_r, ri)):
        hdr = header_at(stamp_ns, info.header.frame_id)
        client.pub[f"{side}/image_rect"].publish(
            numpy_to_image(np.ascontiguousarray(img), enc, hdr)
        )


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--split", required=True, help="split file (e.g. ../shared/data/splits/val.txt)"
    )
    ap.add_argument(
        "--out",
        type=Path,
        default=Path("runs/eval_node"),
        help="folder for node logs and results.json",
    )
    ap.add_argument(
        "--compare",
        type=Path,
        default=None,
        help="a stereowide-eval results.json of the same split with the SGBM rows, for the ratio",
    )
    ap.add_argument(
        "--timeout", type=float, default=300.0, help="seconds to wait for each frame (default 300)"
    )
    args = ap.parse_args()
    use_local_discovery(88)  # DDS stays on this machine, in a domain of its own
    apply_dds_profile()
    samples = load_split(args.split)
    by_d: dict[int, list] = {}
    for s in samples:
        by_d.setdefault(search_range(s.name), []).append(s)
    rows = {}
    client = Client()
    try:
        for D, group in by_d.items():
            node = NodeProcess(
                {"max_disparity": D}, log_path=args.out / f"node_D{D}.log", profile_from_env=True
            )
            node.start()
            try:
                client.wait_for_node(120.0, node)
                for i, s in enumerate(group):
                    stamp = (1000 + D) * 10**9 + i * 10**8
                    publish(client, s.left, s.right, stamp)
                    got = client.wait_for(stamp, args.timeout)
                    if got is None:
                        print(
                            f"{s.name}: no DisparityImage within {args.timeout:g} s",
                            file=sys.stderr,
                        )
                        continue
                    pred = decode_disparity(got[0])
                    m = evaluate_prediction(pred, s, D)
                    rows[s.name] = {
                        "D": D,
                        "raw": m["raw"][">3px all"],
                        "interp": m["interp"][">3px all"],
                        "density": m["raw"]["density"],
                        "coverage": m["published"]["coverage"],
                        "published": m["published"][">3px published"],
                        "bottom": m["published"][">3px published bottom"],
                    }
                    r = rows[s.name]
                    print(
                        f"{s.name} (D {D}): >3px All raw {r['raw']:.2f} / interpolated "
                        f"{r['interp']:.2f}, density {r['density']:.1f} %; published: coverage "
                        f"{r['coverage']:.1f} %, >3px {r['published']:.2f} %, bottom rows "
                        f"{r['bottom']:.2f} %",
                        flush=True,
                    )
            finally:
                node.stop()
    finally:
        client.close()
    mean = float(np.mean([r["interp"] for r in rows.values()]))
    print(
        f"mean over {len(rows)} frames, through the node with its defaults: >3px All interpolated "
        f"{mean:.2f} %, "
        f"raw {np.mean([r['raw'] for r in rows.values()]):.2f} %; published: coverage "
        f"{np.mean([r['coverage'] for r in rows.values()]):.1f} %, >3px "
        f"{np.mean([r['published'] for r in rows.values()]):.2f} %"
    )
    if args.compare is not None:
        ev = json.loads(args.compare.read_text())
        sg = {
            r["frame"]: r["interp"][">3px all"]
            for r in ev["per_frame"]
            if r["method"] == "SGBM (tuned)"
        }
        won = [f for f in rows if f in sg and rows[f]["interp"] < sg[f]]
        sgm = float(np.mean([sg[f] for f in rows if f in sg]))
        print(
            f"tuned SGBM (from {args.compare}): {sgm:.2f} %; node / SGBM = {mean / sgm:.2f}x; "
            f"better on {len(won)} of {len(rows)} frames ({', '.join(won)})"
        )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(rows, indent=2) + "\n")
    return 0 if len(rows) == len(samples) else 1


if __name__ == "__main__":
    sys.exit(main())

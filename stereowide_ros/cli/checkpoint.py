"""``python -m stereowide_ros.cli.checkpoint``: export a training checkpoint for shipping, print a
checkpoint's metadata."""

from __future__ import annotations

from pathlib import Path

from ..model.checkpoint import (
    CheckpointError,
    export_checkpoint,
    read_checkpoint,
)
from .errors import OneLineParser, fail


def main(argv: list[str] | None = None) -> int:
    """A bad command line, an unreadable checkpoint or an unwritable destination: one line, exit
    code 2 (cli/errors.py)."""
    prog = "python -m stereowide_ros.cli.checkpoint"
    ap = OneLineParser(prog=prog, description="checkpoint utilities")
    sub = ap.add_subparsers(dest="cmd", required=True)
    ex = sub.add_parser(
        "export", help="strip a training checkpoint to weights + metadata for shipping"
    )
    ex.add_argument("src", help="training checkpoint (e.g. runs/s7_learned/last.pt)")
    ex.add_argument(
        "dst", help="release file to write (e.g. stereowide_ros/weights/s7_learned.pt)"
    )
    info = sub.add_parser("info", help="print a checkpoint's metadata")
    info.add_argument("path", help="checkpoint file")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "export":
            export_checkpoint(args.src, args.dst)
            print(f"wrote {args.dst} ({Path(args.dst).stat().st_size / 1e6:.1f} MB)")
        else:
            ck = read_checkpoint(args.path)
            ex_ = ck.get("extra", {})
            print(
                {
                    "config": ck["config"],
                    "train_max_disp": ck["train_max_disp"],
                    "step": ex_.get("step"),
                    "normalization": ck.get("normalization"),
                    # stereowide-adapt's provenance (history left out: it is long)
                    **(
                        {
                            "adaptation": {
                                k: v for k, v in ex_["adaptation"].items() if k != "history"
                            }
                        }
                        if isinstance(ex_.get("adaptation"), dict)
                        else {}
                    ),
                }
            )
    except CheckpointError as exc:
        return fail(prog, exc)
    except OSError as exc:  # the destination of export: a missing or read-only folder
        return fail(prog, f"cannot write {args.dst}: {exc.strerror}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

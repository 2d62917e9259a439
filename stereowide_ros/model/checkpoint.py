"""Checkpoints: weights plus the metadata needed to rebuild the exact architecture."""
from __future__ import annotations

import os
import tempfile
from dataclasses import asdict
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from .network import NetworkConfig, StereoNetwork
from .siamese import SiameseConfig

FORMAT_VERSION = 1
NORMALIZATION = "per-image zero-mean unit-std, grayscale (ITU-R 601 luma) in [0, 1]"
DEFAULT_WEIGHTS = "s7_learned.pt"


class CheckpointError(RuntimeError):
    """A weights file that is missing, unreadable, unsafe or for another architecture."""


def default_weights_path() -> Path:
    return Path(str(resources.files("stereowide_ros") / "weights" / DEFAULT_WEIGHTS))


def _config_dict(cfg: NetworkConfig) -> dict[str, Any]:
    return {"siamese": asdict(cfg.siamese), "correlation": cfg.correlation}


def _config_from(d: dict[str, Any]) -> NetworkConfig:
    return NetworkConfig(siamese=SiameseConfig(**d["siamese"]), correlation=d["correlation"])


def atomic_save(obj: Any, path: str | os.PathLike) -> None:
    """torch.save to a temp file in the same folder, fsync, then rename: a kill mid-write never
    leaves a truncated checkpoint under the final name."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)   # mkstemp's 0600 would make shipped/shared weights unreadable to others
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_checkpoint(model: StereoNetwork, path: str | os.PathLike, train_max_disp: int,
                    extra: dict[str, Any] | None = None) -> None:
    atomic_save({
        "format_version": FORMAT_VERSION,
        "config": _config_dict(model.config),
        "train_max_disp": int(train_max_disp),
        "normalization": NORMALIZATION,
        "state_dict": model.state_dict(),
        "extra": extra or {},
    }, path)


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"weights file not found: {path}")
    try:
        # weights_only: a checkpoint is data; unpickling arbitrary objects would run their code
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many types for corrupt/unsafe files
        raise CheckpointError(f"cannot load weights {path}: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}") from exc
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt or "config" not in ckpt:
        raise CheckpointError(f"{path} is not a stereowide_ros checkpoint (no config/state_dict)")
    if ckpt.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format {ckpt.get('format_version')!r}, this package reads {FORMAT_VERSION}")
    return ckpt


def load_checkpoint(path: str | os.PathLike | None = None, expect: NetworkConfig | None = None) -> tuple[StereoNetwork, dict[str, Any]]:
    """Rebuild the network a checkpoint was saved from (eval mode).  ``expect``: refuse a
    checkpoint of another architecture, naming the mismatching field."""
    path = Path(path) if path is not None else default_weights_path()
    ckpt = read_checkpoint(path)
    try:
        cfg = _config_from(ckpt["config"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: invalid architecture metadata: {exc}") from exc
    if expect is not None:
        want, got = _config_dict(expect), _config_dict(cfg)
        diffs = [f"{k}: checkpoint has {got['siamese'][k]!r}, expected {want['siamese'][k]!r}"
                 for k in want["siamese"] if want["siamese"][k] != got["siamese"].get(k)]
        if want["correlation"] != got["correlation"]:
            diffs.append(f"correlation: checkpoint has {got['correlation']!r}, expected {want['correlation']!r}")
        if diffs:
            raise CheckpointError(f"{path} does not match the requested architecture: " + "; ".join(diffs))
    model = StereoNetwork(cfg)
    try:
        model.load_state_dict(ckpt["state_dict"], strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: weights do not fit {cfg.name}: {str(exc).splitlines()[0]}") from exc
    model.eval()
    return model, ckpt


def export_checkpoint(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """A release copy of a training checkpoint: weights, architecture and provenance (step,
    training config, history), without optimizer and sampler state (3x smaller)."""
    model, ck = load_checkpoint(src)
    extra = {k: v for k, v in ck.get("extra", {}).items() if k in ("step", "train_config", "history", "bf16_features")}
    save_checkpoint(model, dst, ck["train_max_disp"], extra)


def main(argv: list[str] | None = None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog="python -m stereowide_ros.model.checkpoint",
                                 description="checkpoint utilities")
    sub = ap.add_subparsers(dest="cmd", required=True)
    ex = sub.add_parser("export", help="strip a training checkpoint to weights + metadata for shipping")
    ex.add_argument("src", help="training checkpoint (e.g. runs/s7_learned/last.pt)")
    ex.add_argument("dst", help="release file to write (e.g. stereowide_ros/weights/s7_learned.pt)")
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
            print({"config": ck["config"], "train_max_disp": ck["train_max_disp"], "step": ex_.get("step"),
                   "normalization": ck["normalization"]})
    except CheckpointError as exc:
        print(f"error: {exc}")
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Checkpoints: weights plus the metadata needed to rebuild the exact architecture."""

from __future__ import annotations

import os
import tempfile
from dataclasses import asdict
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from .network import CORRELATIONS, NetworkConfig, StereoNetwork
from .siamese import VARIANTS, SiameseConfig

FORMAT_VERSION = 1
NORMALIZATION = "per-image zero-mean unit-std, grayscale (ITU-R 601 luma) in [0, 1]"
DEFAULT_WEIGHTS = "s7_learned.pt"

# Sane ranges for the shape fields a checkpoint file carries: they size the network built from it,
# so a hostile file must not be able to ask for terabytes (channels = theta = 1024 on S9 is already
# ~0.5 GB of weights, 16x the shipped width).  in_channels: the matcher feeds one grey channel.
FIELD_RANGES = {"channels": (1, 1024), "theta": (1, 1024), "in_channels": (1, 1)}
MAX_TRAIN_DISP = 4096


class CheckpointError(RuntimeError):
    """A weights file that is missing, unreadable, unsafe or for another architecture."""


def default_weights_path() -> Path:
    return Path(str(resources.files("stereowide_ros") / "weights" / DEFAULT_WEIGHTS))


def _config_dict(cfg: NetworkConfig) -> dict[str, Any]:
    return {"siamese": asdict(cfg.siamese), "correlation": cfg.correlation}


def _int_in(name: str, v: Any, lo: int, hi: int) -> int:
    # bool is an int subclass; a float or a numpy/torch scalar is not a shape
    if type(v) is not int:
        raise ValueError(f"{name} must be an integer, got {type(v).__name__} {v!r:.40}")
    if not lo <= v <= hi:
        raise ValueError(f"{name} = {v} is out of range [{lo}, {hi}]")
    return v


def _config_from(d: Any) -> NetworkConfig:
    """The NetworkConfig a file's ``config`` describes, every field present, typed and in range
    (ValueError naming the field otherwise); nothing is allocated."""
    if not isinstance(d, dict) or set(d) != {"siamese", "correlation"}:
        raise ValueError(
            f"config must be a dict with keys 'siamese' and 'correlation', got {_keys(d)}"
        )
    sia = d["siamese"]
    fields = {"variant", *FIELD_RANGES}
    if not isinstance(sia, dict) or set(sia) != fields:
        raise ValueError(
            f"config.siamese must be a dict with keys {sorted(fields)}, got {_keys(sia)}"
        )
    if not isinstance(sia["variant"], str) or sia["variant"] not in VARIANTS:
        raise ValueError(f"variant must be one of {sorted(VARIANTS)}, got {sia['variant']!r:.40}")
    if not isinstance(d["correlation"], str) or d["correlation"] not in CORRELATIONS:
        raise ValueError(
            f"correlation must be one of {list(CORRELATIONS)}, got {d['correlation']!r:.40}"
        )
    sizes = {k: _int_in(k, sia[k], *FIELD_RANGES[k]) for k in FIELD_RANGES}
    return NetworkConfig(
        siamese=SiameseConfig(variant=sia["variant"], **sizes), correlation=d["correlation"]
    )


def _keys(d: Any) -> str:
    return repr(sorted(map(str, d))[:10]) if isinstance(d, dict) else type(d).__name__


def _check_state_dict(sd: Any, cfg: NetworkConfig) -> None:
    """Every tensor the network of ``cfg`` has, with its exact shape and kind, and nothing else;
    the expected shapes come from the network built on the meta device (no memory)."""
    if not isinstance(sd, dict):
        raise ValueError(f"state_dict is a {type(sd).__name__}, not a dict")
    with torch.device("meta"):
        want = StereoNetwork(cfg).state_dict()
    missing = [k for k in want if k not in sd]
    unexpected = [str(k) for k in sd if k not in want]
    if missing or unexpected:
        raise ValueError(
            f"missing {missing[:3]}{' ...' if len(missing) > 3 else ''} "
            f"unexpected {unexpected[:3]}{' ...' if len(unexpected) > 3 else ''}".strip()
        )
    for k, w in want.items():
        t = sd[k]
        if not isinstance(t, torch.Tensor):
            raise ValueError(f"{k} is a {type(t).__name__}, not a tensor")
        if tuple(t.shape) != tuple(w.shape):
            raise ValueError(f"{k} has shape {tuple(t.shape)}, {cfg.name} needs {tuple(w.shape)}")
        if (
            t.is_floating_point() != w.is_floating_point()
            or t.is_complex()
            or t.layout != torch.strided
        ):
            raise ValueError(f"{k} is {t.dtype} ({t.layout}), {cfg.name} needs {w.dtype}")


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
        os.chmod(
            tmp, 0o644
        )  # mkstemp's 0600 would make shipped/shared weights unreadable to others
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_checkpoint(
    model: StereoNetwork,
    path: str | os.PathLike,
    train_max_disp: int,
    extra: dict[str, Any] | None = None,
) -> None:
    atomic_save(
        {
            "format_version": FORMAT_VERSION,
            "config": _config_dict(model.config),
            "train_max_disp": int(train_max_disp),
            "normalization": NORMALIZATION,
            "state_dict": model.state_dict(),
            "extra": extra or {},
        },
        path,
    )


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"weights file not found: {path}")
    try:
        # weights_only: a checkpoint is data; unpickling arbitrary objects would run their code
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many types for corrupt/unsafe files
        raise CheckpointError(
            f"cannot load weights {path}: {type(exc).__name__}: "
            f"{str(exc).splitlines()[0] if str(exc) else ''}"
        ) from exc
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt or "config" not in ckpt:
        raise CheckpointError(f"{path} is not a stereowide_ros checkpoint (no config/state_dict)")
    if ckpt.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint format {ckpt.get('format_version')!r}, this package reads "
            f"{FORMAT_VERSION}"
        )
    try:
        _config_from(ckpt["config"])
        _int_in("train_max_disp", ckpt.get("train_max_disp"), 1, MAX_TRAIN_DISP)
        if not isinstance(ckpt.get("normalization", ""), str) or not isinstance(
            ckpt.get("extra", {}), dict
        ):
            raise ValueError("normalization must be a string and extra a dict")
    except ValueError as exc:
        raise CheckpointError(f"{path}: invalid architecture metadata: {exc}") from exc
    return ckpt


def load_checkpoint(
    path: str | os.PathLike | None = None, expect: NetworkConfig | None = None
) -> tuple[StereoNetwork, dict[str, Any]]:
    """Rebuild the network a checkpoint was saved from (eval mode).  ``expect``: refuse a
    checkpoint of another architecture, naming the mismatching field."""
    path = Path(path) if path is not None else default_weights_path()
    ckpt = read_checkpoint(path)
    cfg = _config_from(ckpt["config"])  # validated by read_checkpoint
    if expect is not None:
        want, got = _config_dict(expect), _config_dict(cfg)
        diffs = [
            f"{k}: checkpoint has {got['siamese'][k]!r}, expected {want['siamese'][k]!r}"
            for k in want["siamese"]
            if want["siamese"][k] != got["siamese"].get(k)
        ]
        if want["correlation"] != got["correlation"]:
            diffs.append(
                f"correlation: checkpoint has {got['correlation']!r}, expected "
                f"{want['correlation']!r}"
            )
        if diffs:
            raise CheckpointError(
                f"{path} does not match the requested architecture: " + "; ".join(diffs)
            )
    try:
        _check_state_dict(ckpt["state_dict"], cfg)  # before anything is allocated
    except ValueError as exc:
        raise CheckpointError(f"{path}: weights do not fit {cfg.name}: {exc}") from exc
    try:
        model = StereoNetwork(cfg)
        model.load_state_dict(ckpt["state_dict"], strict=True)
    except (
        RuntimeError,
        ValueError,
        TypeError,
        MemoryError,
    ) as exc:  # not expected after the checks
        raise CheckpointError(
            f"{path}: weights do not fit {cfg.name}: {type(exc).__name__}: "
            f"{str(exc).splitlines()[0] if str(exc) else ''}"
        ) from exc
    model.eval()
    return model, ckpt


def export_checkpoint(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """A release copy of a training checkpoint: weights, architecture and provenance (step,
    training config, history), without optimizer and sampler state (3x smaller)."""
    model, ck = load_checkpoint(src)
    extra = {
        k: v
        for k, v in ck.get("extra", {}).items()
        if k in ("step", "train_config", "history", "bf16_features")
    }
    save_checkpoint(model, dst, ck["train_max_disp"], extra)

"""The unlabeled stereo frames ``stereowide-adapt`` learns from: a rosbag2 bag (sqlite3 or mcap;
topics and pairing as ``stereowide-bag process``) or a folder holding ``left/`` and ``right/`` with
same-named image files (PNG or JPEG; 8/16-bit, grey or colour, as the node reads).

Every problem with the source is a ``SourceError`` naming it; nothing is computed before the whole
source has been read and checked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..data.datasets import DatasetError, read_image

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
MIN_SIZE = 16  # px: smaller images cannot hold one training crop's worth of structure


class SourceError(ValueError):
    """An unusable adaptation source (reported in one line, exit code 2)."""


@dataclass(frozen=True)
class SourceFrame:
    name: str
    left: np.ndarray  # HxW or HxWx3 uint8/uint16 (RGB)
    right: np.ndarray
    max_disp: int  # the search range D for this frame


def _check_pair(name: str, left: np.ndarray, right: np.ndarray) -> None:
    if left.shape[:2] != right.shape[:2]:
        raise SourceError(f"{name}: left {left.shape[:2]} and right {right.shape[:2]} differ")
    if min(left.shape[:2]) < MIN_SIZE:
        raise SourceError(f"{name}: image {left.shape[1]}x{left.shape[0]} is too small")


def read_folder(path: Path, max_disp: int, max_frames: int) -> list[SourceFrame]:
    """``path/left/<name>`` and ``path/right/<name>`` pairs, in name order, evenly thinned to at
    most ``max_frames``."""
    ld, rd = path / "left", path / "right"
    if not ld.is_dir() or not rd.is_dir():
        raise SourceError(f"{path}: a folder source needs left/ and right/ subfolders")

    def names(d: Path) -> set[str]:
        return {p.name for p in d.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES}

    ln, rn = names(ld), names(rd)
    common = sorted(ln & rn)
    if not common:
        raise SourceError(
            f"{path}: no image (PNG/JPEG) with the same name in left/ and right/ "
            f"({len(ln)} left, {len(rn)} right)"
        )
    frames = []
    for n in _thin(common, max_frames):
        try:
            left, right = read_image(ld / n), read_image(rd / n)
        except DatasetError as exc:
            raise SourceError(str(exc)) from exc
        _check_pair(n, left, right)
        frames.append(SourceFrame(n, left, right, max_disp))
    return frames


def read_bag(path: Path, max_disp: int, max_frames: int, topics, params) -> list[SourceFrame]:
    """The synchronised pairs of a bag (the node's synchroniser, ``params``' sync settings),
    evenly thinned to at most ``max_frames`` by the left topic's message count."""
    from rosbags.rosbag2 import Reader, ReaderError

    from ..bag.io import BagError
    from ..bag.process import ProcessReport, open_inputs, iter_pairs
    from ..camera.image_msgs import ImageConversionError, image_to_numpy
    from ..camera.sync import PairSynchronizer

    class _NoBar:
        def update(self, n: int) -> None:
            pass

    try:
        reader = Reader(path)
        reader.open()
    except (ReaderError, FileNotFoundError, OSError) as exc:
        raise SourceError(f"cannot read bag {path}: {exc}") from exc
    frames: list[SourceFrame] = []
    bad = 0
    try:
        report = ProcessReport()
        inputs = open_inputs(reader, topics, report)
        count = reader.topics[inputs.left.topic].msgcount
        stride = max(1, math.ceil(count / max_frames))
        sync = PairSynchronizer(params.sync_config())
        pairs = iter_pairs(reader, inputs, sync, _NoBar(), report)
        for i, (_, lmsg, rmsg, stamp) in enumerate(pairs):
            if i % stride or len(frames) >= max_frames:
                continue
            try:
                left, right = image_to_numpy(lmsg), image_to_numpy(rmsg)
                _check_pair(f"pair at {stamp} ns", left, right)
            except (ImageConversionError, SourceError):
                bad += 1
                continue
            frames.append(SourceFrame(f"{stamp}", left, right, max_disp))
    except (BagError, ReaderError) as exc:
        raise SourceError(str(exc)) from exc
    finally:
        reader.close()
    if not frames:
        why = f" ({bad} unusable pair(s))" if bad else ""
        raise SourceError(f"{path}: no left/right pair with matching stamps{why}")
    return frames


def read_source(
    src: str | Path, max_disp: int, max_frames: int = 64, topics=None, params=None
) -> list[SourceFrame]:
    """Frames of a folder (left/ + right/) or a bag at ``src``."""
    path = Path(src)
    if not path.exists():
        raise SourceError(f"source {src} does not exist")
    if max_frames < 1:
        raise SourceError(f"max_frames must be >= 1, got {max_frames}")
    if path.is_dir() and (path / "left").is_dir():
        return read_folder(path, max_disp, max_frames)
    is_bag = path.suffix in (".db3", ".mcap") or (path / "metadata.yaml").is_file()
    if not is_bag:
        raise SourceError(
            f"{src}: neither a folder with left/ and right/ nor a rosbag2 bag "
            "(a directory with metadata.yaml, or a .db3 / .mcap file)"
        )
    from ..bag.io import BagTopics
    from ..pipeline.params import NodeParams

    return read_bag(path, max_disp, max_frames, topics or BagTopics(), params or NodeParams())


def _thin(items: list, n: int) -> list:
    if len(items) <= n:
        return items
    idx = np.unique(np.linspace(0, len(items) - 1, n).round().astype(int))
    return [items[i] for i in idx]


def source_digest(frames: list[SourceFrame]) -> str:
    """One hash of every frame's images and D (a resumed run must see the same source)."""
    import hashlib

    from .pseudo_labels import image_digest

    h = hashlib.sha256()
    for f in frames:
        h.update(image_digest(f.left, f.right).encode())
        h.update(str(f.max_disp).encode())
    return h.hexdigest()

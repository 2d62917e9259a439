"""Pseudo-labels without ground truth: the node's own ``refine: sgm`` output on a frame, kept only
where its left-right check passed (never a filled pixel) and its confidence reaches a threshold.

The node output of a frame is cached on disk (``LabelCache``), keyed by the images, the search
range, the weights and the SGM settings, so a resumed or repeated adaptation run does not compute
it again.  The threshold is applied after the cache: one SGM run serves every threshold.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from ..model.readout import ReadoutConfig
from ..model.sgm import SgmConfig


@dataclass(frozen=True)
class NodeOutput:
    """What the node computes for one frame with ``refine: sgm`` and holes left empty."""

    disparity: np.ndarray  # HxW float32 px, NaN where not valid
    confidence: np.ndarray  # HxW float32, softmax probability of the chosen disparity (0: invalid)

    @property
    def valid(self) -> np.ndarray:
        return np.isfinite(self.disparity)


def node_readout(sgm: SgmConfig = SgmConfig()) -> ReadoutConfig:
    """The node's SGM readout with holes never filled: a filled pixel is a guess, not a label."""
    return ReadoutConfig(refine="sgm", sgm=replace(sgm, fill_holes=False))


def node_output(
    matcher, left: np.ndarray, right: np.ndarray, max_disp: int, sgm: SgmConfig = SgmConfig()
) -> NodeOutput:
    """The node's computation (StereoMatcher.compute, refine sgm, left-right check, no filling)."""
    r = matcher.compute(left, right, int(max_disp), node_readout(sgm))
    ok = r.valid & ~(r.filled if r.filled is not None else np.zeros_like(r.valid))
    disp = np.where(ok, r.disparity, np.nan).astype(np.float32)
    conf = np.where(ok, r.confidence, 0.0).astype(np.float32)
    return NodeOutput(disp, conf)


def labels_from(out: NodeOutput, threshold: float) -> np.ndarray:
    """HxW float32 pseudo-labels: the node's valid disparities with confidence >= threshold, NaN
    elsewhere."""
    keep = out.valid & (out.confidence >= np.float32(threshold))
    return np.where(keep, out.disparity, np.nan).astype(np.float32)


def label_quality(labels: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Density (% of all pixels labelled) and the labels' own > 3 px error over the GT pixels that
    got a label (for choosing the threshold on a split with GT; never used without GT)."""
    lab = np.isfinite(labels)
    both = lab & np.isfinite(gt)
    n = int(both.sum())
    err = float("nan") if n == 0 else 100.0 * float((np.abs(labels - gt)[both] > 3.0).mean())
    return {"density": 100.0 * float(lab.mean()), "err3": err, "gt_labelled": n}


def image_digest(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


class LabelCache:
    """Node outputs per (images, D, weights, SGM settings, precision) in ``root`` as .npz files,
    written atomically; a file that cannot be read is computed again."""

    def __init__(self, root: str | os.PathLike | None) -> None:
        self.root = Path(root) if root is not None else None

    def key(
        self, left: np.ndarray, right: np.ndarray, max_disp: int, weights: str, sgm, precision: str
    ) -> str:
        spec = json.dumps(
            {"D": int(max_disp), "w": weights, "sgm": asdict(sgm), "p": precision}, sort_keys=True
        )
        return hashlib.sha256((image_digest(left, right) + spec).encode()).hexdigest()[:32]

    def get(self, key: str) -> NodeOutput | None:
        if self.root is None:
            return None
        path = self.root / f"{key}.npz"
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                return NodeOutput(z["disparity"].astype(np.float32), z["confidence"])
        except (OSError, ValueError, KeyError):
            return None

    def put(self, key: str, out: NodeOutput) -> None:
        if self.root is None:
            return
        self.root.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{key}.", suffix=".npz", dir=self.root)
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez_compressed(f, disparity=out.disparity, confidence=out.confidence)
            os.replace(tmp, self.root / f"{key}.npz")
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise


def cached_node_output(
    matcher,
    cache: LabelCache,
    weights: str,
    left: np.ndarray,
    right: np.ndarray,
    max_disp: int,
    sgm: SgmConfig = SgmConfig(),
) -> NodeOutput:
    """node_output through ``cache`` (``weights``: a digest of the matcher's weights; keyed on the
    arithmetic that really runs, so that ``auto`` on another CPU, or after auto's meaning changed,
    never serves another arithmetic's labels)."""
    from ..model.network import arithmetic

    inf = matcher.inference
    used = arithmetic(
        inf.precision, matcher.device, inf.native_kernel, matcher.model.corr is not None
    )
    key = cache.key(left, right, max_disp, weights, sgm, used)
    out = cache.get(key)
    if out is None:
        out = node_output(matcher, left, right, max_disp, sgm)
        cache.put(key, out)
    return out

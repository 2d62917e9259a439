"""Loaders for the real stereo datasets.  Every loader returns a ``StereoSample`` whose GT marks
"no ground truth" the same way (NaN), whatever the dataset's own convention:

  KITTI 2012 / 2015  uint16 PNG, d = v / 256, v == 0 -> none
  Middlebury v2/2005/2006  8-bit PNG, d = v / scale, v == 0 -> none (scale per scene)
  ETH3D / PFM        float32 PFM, inf -> none
  FlyingThings3D     uint16 PNG (converted from the PFM), d = v / 256, dense
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np


class DatasetError(RuntimeError):
    """Missing files, unknown layouts or unreadable ground truth."""


@dataclass
class StereoSample:
    name: str
    left: np.ndarray  # HxW or HxWx3 uint8 (RGB)
    right: np.ndarray
    disparity: np.ndarray  # HxW float32 px, NaN = no GT
    nonocc: np.ndarray | None  # HxW bool (GT pixels visible in both views), None if unknown

    @property
    def valid(self) -> np.ndarray:
        return np.isfinite(self.disparity)

    @property
    def max_gt(self) -> float:
        v = self.disparity[self.valid]
        return float(v.max()) if v.size else 0.0


def read_image(path: Path) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"missing image: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"cannot decode image: {path}")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    return img


def read_pfm(path: Path) -> np.ndarray:
    """PFM (Middlebury / ETH3D / SceneFlow): rows stored bottom-up, scale sign = endianness."""
    if not path.is_file():
        raise DatasetError(f"missing PFM: {path}")
    with open(path, "rb") as f:
        header = f.readline().decode("latin-1").strip()
        if header not in ("Pf", "PF"):
            raise DatasetError(f"{path}: not a PFM file (header {header!r})")
        dims = f.readline().decode("latin-1")
        while dims.startswith("#"):
            dims = f.readline().decode("latin-1")
        m = re.match(r"^\s*(\d+)\s+(\d+)\s*$", dims)
        if not m:
            raise DatasetError(f"{path}: bad PFM size line {dims!r}")
        w, h = int(m.group(1)), int(m.group(2))
        scale = float(f.readline().decode("latin-1").strip())
        ch = 3 if header == "PF" else 1
        data = np.fromfile(f, dtype="<f4" if scale < 0 else ">f4")
    if data.size != w * h * ch:
        raise DatasetError(f"{path}: PFM holds {data.size} values, expected {w * h * ch}")
    img = data.reshape(h, w, ch) if ch == 3 else data.reshape(h, w)
    return np.flipud(img).astype(np.float32)


def write_pfm(path: Path, img: np.ndarray) -> None:
    img = np.asarray(img, dtype=np.float32)
    with open(path, "wb") as f:
        f.write(b"Pf\n" if img.ndim == 2 else b"PF\n")
        f.write(f"{img.shape[1]} {img.shape[0]}\n-1\n".encode())
        np.flipud(img).astype("<f4").tofile(f)


def decode_kitti_disparity(raw: np.ndarray) -> np.ndarray:
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise DatasetError(
            f"KITTI disparity must be a 16-bit single-channel PNG, got {raw.dtype} {raw.shape}"
        )
    d = raw.astype(np.float32) / 256.0
    d[raw == 0] = np.nan
    return d


def decode_png_disparity(raw: np.ndarray, scale: float) -> np.ndarray:
    if raw.ndim == 3:
        raw = raw[..., 0]
    d = raw.astype(np.float32) / float(scale)
    d[raw == 0] = np.nan
    return d


def decode_pfm_disparity(d: np.ndarray) -> np.ndarray:
    d = d.astype(np.float32).copy()
    d[~np.isfinite(d) | (d < 0)] = np.nan
    return d


def _kitti_png(path: Path) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"missing KITTI disparity: {path}")
    return decode_kitti_disparity(cv2.imread(str(path), cv2.IMREAD_UNCHANGED))


def load_kitti(root: Path, frame: str, year: int) -> StereoSample:
    """KITTI 2012 (image_0/1, disp_occ/disp_noc) or 2015 (image_2/3, disp_occ_0/disp_noc_0)."""
    root = Path(root)
    name = frame if frame.endswith("_10") else f"{frame}_10"
    if year == 2012:
        li, ri, occ, noc = "image_0", "image_1", "disp_occ", "disp_noc"
    elif year == 2015:
        li, ri, occ, noc = "image_2", "image_3", "disp_occ_0", "disp_noc_0"
    else:
        raise DatasetError(f"unknown KITTI year {year}")
    left = read_image(root / li / f"{name}.png")
    right = read_image(root / ri / f"{name}.png")
    occ_p, noc_p = root / occ / f"{name}.png", root / noc / f"{name}.png"
    if occ_p.is_file():
        disp = _kitti_png(occ_p)
        nonocc = np.isfinite(_kitti_png(noc_p)) if noc_p.is_file() else None
    elif noc_p.is_file():
        disp = _kitti_png(noc_p)
        nonocc = np.isfinite(disp)
    else:
        raise DatasetError(
            f"no ground truth for KITTI {year} frame {frame}: neither {occ_p} nor {noc_p}"
        )
    return _checked(StereoSample(f"kitti{year}/{frame}", left, right, disp, nonocc))


# GT scale of each Middlebury scene found here (values / scale = pixels)
# (Art is Middlebury 2005 at third size, where the PNG holds the disparity itself)
MIDDLEBURY_SCALES = {
    "tsukuba": 16,
    "venus": 8,
    "teddy": 4,
    "cones": 4,
    "Cloth3": 2,
    "Reindeer": 2,
    "Wood2": 2,
    "Art": 1,
}


def load_middlebury(root: Path, scene: str, scale: float | None = None) -> StereoSample:
    """im0/im1 + disp0.png (per-scene scale), or disp0GT.pfm / disp0.pfm (MiddEval3).

    Non-occluded mask: nonocc.png (255 = in region) where distributed; otherwise derived from the
    right-view GT disp1 by a left-right GT consistency test (|d0(x) - d1(x - d0(x))| <= 1)."""
    d = Path(root) / scene
    if not d.is_dir():
        raise DatasetError(f"missing Middlebury scene folder: {d}")
    left, right = read_image(d / "im0.png"), read_image(d / "im1.png")
    if (d / "disp0GT.pfm").is_file() or (d / "disp0.pfm").is_file():
        p = d / "disp0GT.pfm" if (d / "disp0GT.pfm").is_file() else d / "disp0.pfm"
        disp = decode_pfm_disparity(read_pfm(p))
        d1 = None
    elif (d / "disp0.png").is_file():
        s = scale if scale is not None else MIDDLEBURY_SCALES.get(scene)
        if s is None:
            raise DatasetError(
                f"Middlebury scene {scene!r}: unknown GT scale; pass scale= (known: "
                f"{sorted(MIDDLEBURY_SCALES)})"
            )
        disp = decode_png_disparity(cv2.imread(str(d / "disp0.png"), cv2.IMREAD_UNCHANGED), s)
        d1 = (
            decode_png_disparity(cv2.imread(str(d / "disp1.png"), cv2.IMREAD_UNCHANGED), s)
            if (d / "disp1.png").is_file()
            else None
        )
    else:
        raise DatasetError(f"no ground truth in {d} (expected disp0.png or disp0GT.pfm)")
    if (d / "all.png").is_file():
        # Middlebury v2 evaluates "all" only inside all.png (border pixels have no usable GT)
        disp[cv2.imread(str(d / "all.png"), cv2.IMREAD_GRAYSCALE) != 255] = np.nan
    nonocc = None
    if (d / "nonocc.png").is_file():
        nonocc = (cv2.imread(str(d / "nonocc.png"), cv2.IMREAD_GRAYSCALE) == 255) & np.isfinite(
            disp
        )
    elif (d / "mask0nocc.png").is_file():
        nonocc = (cv2.imread(str(d / "mask0nocc.png"), cv2.IMREAD_GRAYSCALE) == 255) & np.isfinite(
            disp
        )
    elif d1 is not None:
        nonocc = gt_consistency_mask(disp, d1)
    return _checked(StereoSample(f"middlebury/{scene}", left, right, disp, nonocc))


def gt_consistency_mask(d0: np.ndarray, d1: np.ndarray, tol: float = 1.0) -> np.ndarray:
    h, w = d0.shape
    xs = np.arange(w)[None, :] - np.nan_to_num(d0, nan=0.0)
    xr = np.round(xs).astype(int)
    inside = (xr >= 0) & (xr < w) & np.isfinite(d0)
    back = np.full_like(d0, np.nan)
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    back[inside] = d1[rows[inside], xr[inside]]
    return inside & np.isfinite(back) & (np.abs(d0 - back) <= tol)


def load_eth3d(root: Path, scene: str) -> StereoSample:
    d = Path(root) / scene
    if not d.is_dir():
        raise DatasetError(f"missing ETH3D scene folder: {d}")
    left, right = read_image(d / "im0.png"), read_image(d / "im1.png")
    disp = decode_pfm_disparity(read_pfm(d / "disp0GT.pfm"))
    nonocc = None
    if (d / "mask0nocc.png").is_file():
        nonocc = (cv2.imread(str(d / "mask0nocc.png"), cv2.IMREAD_GRAYSCALE) == 255) & np.isfinite(
            disp
        )
    return _checked(StereoSample(f"eth3d/{scene}", left, right, disp, nonocc))


def load_flyingthings3d(root: Path, frame: str) -> StereoSample:
    """im0/im1 + disp0.png: the left GT as uint16 PNG, d = v / 256 (KITTI's encoding), dense."""
    d = Path(root) / frame
    if not d.is_dir():
        raise DatasetError(f"missing FlyingThings3D frame folder: {d}")
    left, right = read_image(d / "im0.png"), read_image(d / "im1.png")
    p = d / "disp0.png"
    if not p.is_file():
        raise DatasetError(f"no ground truth in {d} (expected disp0.png)")
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.dtype != np.uint16 or raw.ndim != 2:
        raise DatasetError(f"{p}: FlyingThings3D GT must be a 16-bit single-channel PNG")
    disp = raw.astype(np.float32) / 256.0
    return _checked(StereoSample(f"flyingthings3d/{frame}", left, right, disp, None))


def _checked(s: StereoSample) -> StereoSample:
    if s.left.shape != s.right.shape:
        raise DatasetError(f"{s.name}: left {s.left.shape} and right {s.right.shape} differ")
    if s.disparity.shape != s.left.shape[:2]:
        raise DatasetError(
            f"{s.name}: GT {s.disparity.shape} does not match image {s.left.shape[:2]}"
        )
    return s


def load_entry(data_root: str | Path, entry: str) -> StereoSample:
    """``<folder>/<frame or scene>`` as in splits/*.txt, e.g. ``kitti2015/000000``."""
    data_root = Path(data_root)
    folder, _, item = entry.strip().partition("/")
    if not item:
        raise DatasetError(f"bad split entry {entry!r}: expected <folder>/<frame or scene>")
    if folder == "kitti2012":
        return load_kitti(data_root / folder, item, 2012)
    if folder == "kitti2015":
        return load_kitti(data_root / folder, item, 2015)
    if folder == "middlebury":
        return load_middlebury(data_root / folder, item)
    if folder == "eth3d":
        return load_eth3d(data_root / folder, item)
    if folder == "flyingthings3d":
        return load_flyingthings3d(data_root / folder, item)
    raise DatasetError(
        f"unknown dataset folder {folder!r} in entry {entry!r} "
        "(known: kitti2012, kitti2015, middlebury, eth3d, flyingthings3d)"
    )


def read_split(path: str | Path) -> list[str]:
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"split file not found: {path}")
    entries = [ln.strip() for ln in path.read_text().splitlines()]
    entries = [e for e in entries if e and not e.startswith("#")]
    if not entries:
        raise DatasetError(f"split file {path} lists no entries")
    return entries


def load_split(path: str | Path, data_root: str | Path | None = None) -> list[StereoSample]:
    """A split file's samples; ``data_root`` defaults to the split folder's parent."""
    path = Path(path)
    root = Path(data_root) if data_root is not None else path.parent.parent
    return [load_entry(root, e) for e in read_split(path)]

"""The node's computation without the node: its parameters (params.py, re-exported here), their
checks, the calibration taken from CameraInfo, and one rectified pair -> DisparityImage (+ depth
and points).  The rclpy node, the bag tool and the demo all go through these public names, so a bag
processed offline gets exactly what the running node would publish.

ROS message types are used; rclpy is not (no node, no executor).  torch is imported only when a
matcher is built or a frame is computed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from stereo_msgs.msg import DisparityImage

from ..camera.image_msgs import (
    ENCODINGS,
    ImageConversionError,
    float_image,
    image_to_numpy,
    numpy_to_image,
)
from .params import (  # noqa: F401 - the pipeline's parameters, re-exported
    BY_NAME,
    PARAMETERS,
    NodeParams,
    ParamSpec,
    check_params,
    with_values,
)
from ..camera.rectify import NO_INFO, RectifyCache, rectify_image
from .pointcloud import (
    StereoGeometry,
    depth_from_disparity,
    depth_millimetres,
    disparity_values,
    point_cloud2,
    points_from_disparity,
)


# ------------------------------------------------------------------------------- weights
class WeightsError(RuntimeError):
    """Weights that cannot be used: the node must not start with them."""


def load_matcher(p: NodeParams):
    """The StereoMatcher for ``p`` (checkpoint, device, inference settings); WeightsError for a
    checkpoint that cannot be used."""
    from ..model.matcher import StereoMatcher
    from ..model.checkpoint import CheckpointError

    try:
        return StereoMatcher.from_checkpoint(p.weights or None, p.device, p.inference_config())
    except CheckpointError as exc:
        raise WeightsError(str(exc)) from exc


# ------------------------------------------------------------------------------- calibration
@dataclass(frozen=True)
class Calibration:
    f: float = 0.0  # right camera fx, P_r[0]
    t: float = 0.0  # baseline, -P_r[3] / P_r[0]
    dcx: float = 0.0  # cx_l - cx_r (rectified principal points)
    geometry: StereoGeometry | None = None  # None: depth and points cannot be computed

    @staticmethod
    def from_infos(left: CameraInfo | None, right: CameraInfo | None) -> "Calibration":
        if left is None or right is None:
            return Calibration()
        pr = list(right.p)
        return Calibration(
            pr[0],
            -pr[3] / pr[0],
            float(left.p[2] - pr[2]),
            StereoGeometry.from_projections(list(left.p), pr),
        )


def valid_camera_info(msg: CameraInfo) -> bool:
    p = list(msg.p)
    return len(p) == 12 and all(math.isfinite(v) for v in p) and p[0] != 0.0


def rectify_pair(
    lmsg: Image,
    rmsg: Image,
    left_info: CameraInfo | None,
    right_info: CameraInfo | None,
    cache: RectifyCache,
) -> tuple[Image, Image]:
    """``rectify: true``: both images rectified with their camera_info (rectify.py), the maps
    cached in ``cache``; the Calibration of the same infos then describes the rectified pair (P).
    ImageConversionError when a camera_info is missing or does not fit its image: nothing is
    rectified by guess."""
    if left_info is None or right_info is None:
        raise ImageConversionError("rectify: no camera_info for the pair's cameras", NO_INFO)
    return rectify_image(lmsg, left_info, cache), rectify_image(rmsg, right_info, cache)


# ------------------------------------------------------------------------------- one pair
def compute_disparity_msg(
    matcher,
    lmsg: Image,
    rmsg: Image,
    calib: Calibration,
    p: NodeParams,
    with_confidence: bool = True,
) -> tuple[DisparityImage, Image | None]:
    """One rectified pair -> (DisparityImage, confidence Image or None when not asked for).
    Raises ImageConversionError for pairs that cannot be used.  The two images may differ in
    encoding (colour / mono, 8 / 16 bit, decoded from different codecs): the network matches grey
    levels, and each image is converted to grey on its own (matcher.to_gray); only their sizes
    must agree."""
    if (lmsg.width, lmsg.height) != (rmsg.width, rmsg.height):
        raise ImageConversionError(
            f"left/right mismatch: {lmsg.width}x{lmsg.height} {lmsg.encoding!r} vs "
            f"{rmsg.width}x{rmsg.height} {rmsg.encoding!r}",
            "left/right mismatch",
        )
    left, right = image_to_numpy(lmsg), image_to_numpy(rmsg)
    h, w = left.shape[:2]
    s = p.downscale
    if h // s < 1 or w // s < 1:
        raise ImageConversionError(
            f"image {w}x{h} too small for downscale {s}", "too small for downscale"
        )
    # the library's downscaled computation: the same numbers as StereoMatcher.compute_downscaled
    res = matcher.compute_downscaled(left, right, p.max_disparity, s, p.readout_for(matcher))
    valid, conf, disp = res.valid, res.confidence, res.disparity
    msg = DisparityImage()
    msg.header = lmsg.header
    # stereo_image_proc convention: disparities (and their range) shifted by cx_l - cx_r
    msg.min_disparity = float(0.0 - calib.dcx)
    msg.max_disparity = float(res.max_disparity - calib.dcx)
    msg.delta_d = float(res.delta_d)
    out = np.where(valid, disp - calib.dcx, msg.min_disparity - 1.0).astype(np.float32, copy=False)
    msg.image = float_image(out, lmsg.header)
    msg.f, msg.t = float(calib.f), float(calib.t)
    # columns x < D cannot search the whole range (d <= x): the window of full-range pixels
    x0 = min(res.max_disparity, w - 1)
    msg.valid_window.x_offset, msg.valid_window.y_offset = int(x0), 0
    msg.valid_window.width, msg.valid_window.height = int(w - x0), int(h)
    return msg, (float_image(conf, lmsg.header) if with_confidence else None)


def compute_3d_msgs(
    dmsg: DisparityImage,
    lmsg: Image,
    geom: StereoGeometry,
    p: NodeParams,
    depth: bool,
    points: bool,
) -> tuple[Image | None, PointCloud2 | None]:
    """A published DisparityImage -> (depth Image, PointCloud2), each None when not asked for.
    Depth: 32FC1 metres, ``f * t / d`` from the message's own fields, the disparity's header
    (``depth_encoding`` 16UC1: the same depth rounded to millimetres, 0 unknown or beyond 65.535
    m).
    Points: the left optical frame and header, organised, NaN where invalid or beyond
    ``max_range``, every ``points_stride``-th row and column; rgb from the left image when it has
    colour (pointcloud.py: the conventions).  ``points_every_n`` is the caller's (cloud_due)."""
    d, valid = disparity_values(dmsg.image, dmsg.min_disparity)
    # f and t as the message carries them (float32 fields): a consumer that recomputes depth from
    # the published DisparityImage gets these bytes, also for sub-pixel disparities
    f, t = float(np.float32(dmsg.f)), float(np.float32(dmsg.t))
    depth_msg = None
    if depth:
        z = depth_from_disparity(d, valid, f, t)
        depth_msg = (
            numpy_to_image(depth_millimetres(z), "16UC1", dmsg.header)
            if p.depth_encoding == "16UC1"
            else float_image(z, dmsg.header)
        )
    cloud = None
    if points:
        k = p.points_stride
        xyz = points_from_disparity(d, valid, geom, p.max_range, k)
        rgb = None
        if ENCODINGS.get(lmsg.encoding, (1,))[0] >= 3:
            # HxWx3 RGB, alpha dropped, BGR reordered; the points' rows and columns
            rgb = image_to_numpy(lmsg)[::k, ::k]
        cloud = point_cloud2(xyz, lmsg.header, rgb)
    return depth_msg, cloud


def cloud_due(frame_index: int, p: NodeParams) -> bool:
    """``points_every_n``: a cloud goes with disparity frame 0, n, 2n, ... (the node counts the
    frames it published, the bag tool the pairs it wrote)."""
    return frame_index % p.points_every_n == 0

"""Pinhole camera: LiDAR points into the image, and KITTI calibration files.

Used to check LiDAR/camera agreement (the simulator's tests, real KITTI data) and to
relate range and disparity of the same surface.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lc2_core.errors import ProjectionError

__all__ = ["CameraProjection", "project_to_image", "read_kitti_lidar_to_image"]


@dataclass(frozen=True)
class CameraProjection:
    """Points projected into an image.

    Attributes:
        uv: (N, 2) float64 pixel coordinates (column, row).
        depth: (N,) float64 z-depth in the camera frame (positive in front).
        inside: (N,) bool, in front of the camera and inside the image.
    """

    uv: np.ndarray
    depth: np.ndarray
    inside: np.ndarray


def project_to_image(points: np.ndarray, lidar_to_image: np.ndarray, width: int,
                     height: int) -> CameraProjection:
    """Project N x 3 LiDAR points with a 3 x 4 (or 4 x 4) matrix ``K [R | t]``.

    Raises:
        ProjectionError: wrong matrix or point shapes.
    """
    m = np.asarray(lidar_to_image, dtype=np.float64)
    if m.shape not in ((3, 4), (4, 4)):
        raise ProjectionError(f"lidar_to_image must be 3 x 4 or 4 x 4, got {m.shape}")
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ProjectionError(f"points must be N x 3+, got {pts.shape}")
    hom = np.c_[pts[:, :3], np.ones(len(pts))] @ m[:3].T
    depth = hom[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = hom[:, :2] / depth[:, None]
    inside = (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) \
        & (uv[:, 1] < height)
    return CameraProjection(uv, depth, inside)


def read_kitti_lidar_to_image(path: str | Path) -> np.ndarray:
    """The 3 x 4 LiDAR-to-left-colour-image matrix of a KITTI calibration file.

    Accepts the object-benchmark text (``P2:``, ``R0_rect:``, ``Tr_velo_to_cam:`` lines;
    the result is ``P2 @ R0_rect @ Tr_velo_to_cam``) and a bare 16-number file holding the
    flattened 4 x 4 ``P2`` alone (as in mmdetection3d's demo data). A bare ``P2`` carries no
    LiDAR extrinsic, so the nominal KITTI axes are used (camera z = LiDAR x, camera x =
    -LiDAR y, camera y = -LiDAR z; the true ``Tr_velo_to_cam`` differs by under a degree and
    ~0.3 m): good for checking that points land in the image, not for metric work.

    Raises:
        ProjectionError: neither form.
    """
    text = Path(path).read_text()
    if ":" not in text:
        vals = np.array(text.split(), dtype=np.float64)
        if vals.size != 16:
            raise ProjectionError(f"{path}: expected 16 numbers (4 x 4 lidar2img), got {vals.size}")
        axes = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], float)
        return vals.reshape(4, 4)[:3] @ axes
    entries = {}
    for line in text.splitlines():
        key, sep, rest = line.partition(":")
        if sep and rest.strip():
            entries[key.strip()] = np.array(rest.split(), dtype=np.float64)
    try:
        p2 = entries["P2"].reshape(3, 4)
        r0 = np.eye(4)
        r0[:3, :3] = entries["R0_rect"].reshape(3, 3)
        tr = np.eye(4)
        tr[:3] = entries["Tr_velo_to_cam"].reshape(3, 4)
    except (KeyError, ValueError) as exc:
        raise ProjectionError(f"{path}: incomplete KITTI calibration ({exc})") from exc
    return p2 @ r0 @ tr

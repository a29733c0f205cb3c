"""Which shipped model fits a rig: ``model.weights: auto``, the default.

lc2 ships two models (docs/generalisation.md):

* ``lc2-light`` sees the paper's input. A range crop holds every row of the LiDAR, and the
  camera image is cut to fixed fractions of its rows (``disparity_rows`` in its
  ``config.json``): the rows that its training LiDAR (an OS1-64, +-22.5 deg) covered in
  the default camera. Its two branches see the same part of the world only on a rig like
  that one: a LiDAR whose vertical FoV spans the elevations of those camera rows, and a
  level camera.
* ``lc2-light-any`` sees the camera-defined frame (:mod:`lc2_core.frame`) and was trained
  across LiDARs. It fits every other rig: a VLP-16, an HDL-64E, a 60 deg camera, a
  pitched mount.

Measured on unseen towns (docs/generalisation.md), 3D-2D top-1: with an OS1-64
``lc2-light`` 0.93-0.96 against 0.75-0.86; with a VLP-16 ``lc2-light-any`` 0.63-0.71
against 0.38-0.64, and with an HDL-64E 0.25-0.30 against 0.11 at most. ``auto`` takes the
better one for the rig, from the rig's geometry alone.
"""

from __future__ import annotations

import math

import numpy as np

from lc2_core.dataset import CameraModel
from lc2_core.sensors import LidarModel

__all__ = ["ANY_LIDAR_MODEL", "AUTO", "FIT_TOLERANCE_DEG", "LIDAR_ROWS_MODEL", "auto_model",
           "is_auto", "lidar_rows_mismatch_deg"]

AUTO = "auto"
LIDAR_ROWS_MODEL = "lc2-light"
ANY_LIDAR_MODEL = "lc2-light-any"
# One row of the 32-row input spans 1.4 deg of the +-22.5 deg band: a rig within this of
# lc2-light's own shifts its input by about a row.
FIT_TOLERANCE_DEG = 1.5


def is_auto(weights: str | None) -> bool:
    """``model.weights`` asks for the automatic choice: '' (the default) or ``auto``."""
    return not weights or str(weights) == AUTO


def lidar_rows_mismatch_deg(disparity_rows: tuple[float, float], lidar: LidarModel,
                            camera: CameraModel) -> float:
    """How far apart a version-1 (LiDAR-row) input's two branches look on this rig, degrees.

    The largest of: the camera cut's top edge against the LiDAR's top edge, its bottom edge
    against the LiDAR's bottom edge (elevations at the image's centre column), and the
    camera's pitch and roll, which the version-1 input ignores.

    Args:
        disparity_rows: the model's (top, bottom) fractions of the camera's rows.
        lidar: the LiDAR whose scans query.
        camera: the camera of the database images.
    """
    fy, cy = float(camera.K[1, 1]), float(camera.K[1, 2])
    top, bottom = (math.degrees(math.atan((cy - f * camera.height) / fy))
                   for f in disparity_rows)
    rot = np.asarray(camera.T_lidar_camera, dtype=np.float64)[:3, :3]
    pitch = math.degrees(math.asin(float(np.clip(rot[2, 2], -1.0, 1.0))))  # optical z up
    roll = math.degrees(math.asin(float(np.clip(rot[2, 0], -1.0, 1.0))))  # optical x up
    return max(abs(top - lidar.fov_up_deg), abs(bottom - lidar.fov_down_deg), abs(pitch),
               abs(roll))


def auto_model(lidar: LidarModel, camera: CameraModel,
               disparity_rows: tuple[float, float]) -> str:
    """The shipped model for this rig: :data:`LIDAR_ROWS_MODEL` where its input fits (within
    :data:`FIT_TOLERANCE_DEG`, :func:`lidar_rows_mismatch_deg`), else
    :data:`ANY_LIDAR_MODEL`.

    Args:
        lidar: the LiDAR whose scans query.
        camera: the camera of the database images.
        disparity_rows: :data:`LIDAR_ROWS_MODEL`'s camera cut (its ``config.json``).
    """
    if lidar_rows_mismatch_deg(disparity_rows, lidar, camera) <= FIT_TOLERANCE_DEG:
        return LIDAR_ROWS_MODEL
    return ANY_LIDAR_MODEL

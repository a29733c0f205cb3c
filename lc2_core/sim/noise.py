"""Drifting LiDAR odometry and noisy GNSS geotags from the ground truth.

Odometry integrates the true body-frame increments with errors: a random walk and a
constant bias in yaw, and a translation-scale error (a constant bias plus a random walk),
all per travelled metre. The ``odom`` frame coincides with ``map`` at the first scan,
except for an optional initial heading error (``sim.odom_heading_error_deg``; the paper's
setting is 30 deg), about the first position.

GNSS: each image's geotag is the camera position plus Gaussian noise (sigma
``gnss_sigma_m`` horizontally, 1.5x vertically), and a fraction of outliers with a much
larger sigma; the heading gets ``gnss_yaw_sigma_deg`` of noise.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from lc2_core.config import SimConfig
from lc2_core.dataset import Geotags
from lc2_core.geodesy import enu_to_geodetic
from lc2_core.geometry import se3_inverse, yaw_of
from lc2_core.trajectory import Trajectory

__all__ = ["drift_odometry", "gnss_geotags"]


def drift_odometry(gt: Trajectory, cfg: SimConfig, rng: np.random.Generator) -> Trajectory:
    """Odometry ``T_odom_lidar`` at the ground truth's stamps, with drift.

    Returns:
        A trajectory of level poses (the simulated robot is level).
    """
    n = len(gt)
    poses = gt.poses
    if n == 0:
        return Trajectory(gt.stamps.copy(), poses.copy())
    rel = se3_inverse(poses[:-1]) @ poses[1:]
    step = rel[:, :2, 3]
    ds = np.hypot(step[:, 0], step[:, 1])
    dyaw = yaw_of(rel)
    yaw_bias = rng.normal(0.0, np.radians(cfg.odom_yaw_bias_deg_per_m))
    yaw_err = rng.normal(0.0, 1.0, n - 1) * np.radians(cfg.odom_yaw_drift_deg) * np.sqrt(ds) \
        + yaw_bias * ds
    scale = 1.0 + rng.normal(0.0, cfg.odom_scale_bias) \
        + np.cumsum(rng.normal(0.0, 1.0, n - 1) * cfg.odom_scale_drift * np.sqrt(ds))
    yaw0 = float(yaw_of(poses[0])) + np.radians(cfg.odom_heading_error_deg)
    heading = yaw0 + np.r_[0.0, np.cumsum(dyaw + yaw_err)]
    c, s = np.cos(heading[:-1]), np.sin(heading[:-1])
    move = step * scale[:, None]
    dx = c * move[:, 0] - s * move[:, 1]
    dy = s * move[:, 0] + c * move[:, 1]
    xy = poses[0, :2, 3] + np.c_[np.r_[0.0, np.cumsum(dx)], np.r_[0.0, np.cumsum(dy)]]
    out = np.zeros_like(poses)
    out[:, 0, 0] = out[:, 1, 1] = np.cos(heading)
    out[:, 1, 0] = np.sin(heading)
    out[:, 0, 1] = -np.sin(heading)
    out[:, 2, 2] = out[:, 3, 3] = 1.0
    out[:, :2, 3] = xy
    out[:, 2, 3] = poses[:, 2, 3]
    return Trajectory(gt.stamps.copy(), out)


def gnss_geotags(stamps: np.ndarray, camera_poses: np.ndarray, cfg: SimConfig,
                 origin: Sequence[float], rng: np.random.Generator) -> Geotags:
    """Noisy geotags of images taken at ``camera_poses`` (``T_map_camera``, optical frame).

    The heading is that of the camera's forward (optical z) axis in ENU.
    """
    m = len(stamps)
    pos = np.asarray(camera_poses)[:, :3, 3].copy()
    noise = rng.normal(0.0, 1.0, (m, 3)) * np.array([1.0, 1.0, 1.5]) * cfg.gnss_sigma_m
    outlier = rng.random(m) < cfg.gnss_outlier_fraction
    noise[outlier, :2] += rng.normal(0.0, cfg.gnss_outlier_sigma_m, (int(outlier.sum()), 2))
    xyz = pos + noise
    fwd = np.asarray(camera_poses)[:, :3, 2]
    yaw = np.arctan2(fwd[:, 1], fwd[:, 0]) + rng.normal(0.0, np.radians(cfg.gnss_yaw_sigma_deg),
                                                        m)
    yaw = (yaw + np.pi) % (2 * np.pi) - np.pi
    lla = enu_to_geodetic(xyz[:, 0], xyz[:, 1], xyz[:, 2], origin).reshape(m, 3)
    return Geotags(np.asarray(stamps, np.float64).copy(), lla, xyz, yaw)

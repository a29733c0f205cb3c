"""Odometry drift (incl. the paper's 30 deg heading error) and GNSS geotag noise."""

from __future__ import annotations

import numpy as np
import pytest

from lc2_core.config import SimConfig
from lc2_core.geodesy import geodetic_to_enu
from lc2_core.geometry import se3_inverse, yaw_matrix, yaw_of
from lc2_core.sim.noise import drift_odometry, gnss_geotags
from lc2_core.trajectory import Trajectory

NO_DRIFT = SimConfig(odom_yaw_drift_deg=0.0, odom_yaw_bias_deg_per_m=0.0, odom_scale_bias=0.0,
                     odom_scale_drift=0.0)


def _square(n: int = 400, step: float = 1.0) -> Trajectory:
    """A 100 m square driven at 1 m per scan, turning left at each corner."""
    poses, p, yaw = [], np.zeros(2), 0.3
    for i in range(n):
        poses.append(yaw_matrix(yaw, (p[0], p[1], 1.8)))
        p = p + step * np.array([np.cos(yaw), np.sin(yaw)])
        if (i + 1) % 100 == 0:
            yaw += np.pi / 2
    return Trajectory(np.arange(n) * 0.2, np.stack(poses))


def test_without_drift_odometry_is_ground_truth() -> None:
    gt = _square()
    odom = drift_odometry(gt, NO_DRIFT, np.random.default_rng(0))
    np.testing.assert_allclose(odom.poses, gt.poses, atol=1e-9)
    np.testing.assert_array_equal(odom.stamps, gt.stamps)


def test_heading_error_rotates_about_the_start() -> None:
    gt = _square()
    cfg = SimConfig(**{**NO_DRIFT.__dict__, "odom_heading_error_deg": 30.0})
    odom = drift_odometry(gt, cfg, np.random.default_rng(0))
    assert np.degrees(yaw_of(odom.poses[0]) - yaw_of(gt.poses[0])) == pytest.approx(30.0)
    np.testing.assert_allclose(odom.positions[0], gt.positions[0])
    rel_o = se3_inverse(odom.poses[:-1]) @ odom.poses[1:]
    rel_g = se3_inverse(gt.poses[:-1]) @ gt.poses[1:]
    np.testing.assert_allclose(rel_o, rel_g, atol=1e-9)  # the same motion, rotated
    end = np.linalg.norm(odom.positions[-1] - gt.positions[-1])
    start_to_end = np.linalg.norm(gt.positions[-1] - gt.positions[0])
    assert end == pytest.approx(2 * start_to_end * np.sin(np.radians(15)), rel=1e-6)


def test_drift_grows_with_distance() -> None:
    gt = _square(n=800)
    errs = np.array([np.linalg.norm(drift_odometry(gt, SimConfig(), np.random.default_rng(k))
                                    .positions - gt.positions, axis=1) for k in range(30)])
    mean = errs.mean(axis=0)
    assert mean[100] < mean[400] < mean[799]
    assert 0.5 < mean[799] < 40.0  # ~1-2 % of 800 m
    yaw_err = [abs(yaw_of(drift_odometry(gt, SimConfig(), np.random.default_rng(k)).poses[-1])
                   - yaw_of(gt.poses[-1])) for k in range(30)]
    assert 0.1 < np.degrees(np.median(yaw_err)) < 10


def test_gnss_noise_and_outliers() -> None:
    m = 4000
    poses = np.stack([yaw_matrix(0.0, (float(i), 0.0, 1.7)) for i in range(m)])
    cam = poses @ np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1.0]])
    origin = (36.37, 127.36, 60.0)
    cfg = SimConfig(gnss_sigma_m=2.0, gnss_outlier_fraction=0.05, gnss_outlier_sigma_m=30.0,
                    gnss_yaw_sigma_deg=2.0)
    tags = gnss_geotags(np.arange(m, dtype=float), cam, cfg, origin, np.random.default_rng(0))
    err = tags.xyz - cam[:, :3, 3]
    inl = np.linalg.norm(err[:, :2], axis=1) < 8
    assert np.std(err[inl, 0]) == pytest.approx(2.0, rel=0.08)
    assert np.std(err[inl, 2]) == pytest.approx(3.0, rel=0.1)
    assert (~inl).mean() == pytest.approx(0.05 * 0.8, abs=0.015)  # most outliers are far
    # camera forward is +x (east): yaw 0 with 2 deg noise
    assert np.degrees(np.std(tags.yaw)) == pytest.approx(2.0, rel=0.1)
    enu = geodetic_to_enu(tags.latlonalt[:, 0], tags.latlonalt[:, 1], tags.latlonalt[:, 2],
                          origin)
    np.testing.assert_allclose(enu, tags.xyz, atol=1e-4)

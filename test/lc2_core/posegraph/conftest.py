"""Shared pose-graph fixtures: a drifting square drive."""

from __future__ import annotations

import numpy as np
import pytest

from lc2_core.geometry import se3_inverse, yaw_matrix


def drive_square(side_m: float = 50.0, step_m: float = 1.0, drift_deg: float = 0.5
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth of a square drive (counter-clockwise) and odometry with a yaw drift of
    ``drift_deg`` per step."""
    poses = []
    yaw, p = 0.0, np.zeros(3)
    for _ in range(4):
        for _ in range(int(side_m / step_m)):
            poses.append(yaw_matrix(yaw, tuple(p)))
            p = p + step_m * np.array([np.cos(yaw), np.sin(yaw), 0.0])
        yaw += np.pi / 2
    poses.append(yaw_matrix(yaw, tuple(p)))
    gt = np.stack(poses)
    return gt, yaw_drifted(gt, drift_deg)


def yaw_drifted(gt: np.ndarray, drift_deg: float) -> np.ndarray:
    """Odometry of the (N, 4, 4) drive ``gt``: its steps, each turned ``drift_deg`` more."""
    rel = se3_inverse(gt[:-1]) @ gt[1:]
    odom = [gt[0]]
    for r in rel:
        odom.append(odom[-1] @ yaw_matrix(np.radians(drift_deg)) @ r)
    return np.stack(odom)


@pytest.fixture
def square() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(stamps, ground truth, odometry) of a 4 x 50 m square with 0.5 deg / m yaw drift."""
    gt, odom = drive_square()
    return np.arange(len(gt)) * 0.5, gt, odom


@pytest.fixture
def drive():
    """The square-drive generator itself (for other drift rates)."""
    return drive_square


@pytest.fixture(scope="session")
def yaw_drift():
    """The odometry generator of the square drive (:func:`yaw_drifted`), for other drives."""
    return yaw_drifted

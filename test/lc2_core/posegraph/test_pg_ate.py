"""ATE after SE(3) alignment."""

from __future__ import annotations

import numpy as np
import pytest

from lc2_core.errors import TrajectoryError
from lc2_core.evaluation.trajectory_metrics import align_se3, ate_rmse
from lc2_core.geometry import yaw_matrix


def test_rigid_copy_has_zero_ate_and_noise_is_measured():
    rng = np.random.default_rng(0)
    ref = rng.uniform(-50, 50, (200, 3))
    t = yaw_matrix(0.7, (10.0, -4.0, 2.0))
    est = ref @ t[:3, :3].T + t[:3, 3]
    np.testing.assert_allclose(align_se3(est, ref) @ t, np.eye(4), atol=1e-9)
    assert ate_rmse(est, ref) == pytest.approx(0.0, abs=1e-9)
    assert ate_rmse(est, ref, align=False) > 10.0
    noise = rng.normal(0, 0.5, ref.shape)
    assert ate_rmse(est + noise @ t[:3, :3].T, ref) == pytest.approx(0.5 * np.sqrt(3), rel=0.1)


def test_poses_and_errors():
    poses = np.stack([yaw_matrix(0.1 * i, (i, 0.0, 0.0)) for i in range(5)])
    assert ate_rmse(poses, poses) == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(TrajectoryError):
        ate_rmse(np.zeros((3, 3)), np.zeros((4, 3)))

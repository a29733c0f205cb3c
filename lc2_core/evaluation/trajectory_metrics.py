"""Trajectory accuracy: absolute trajectory error (ATE) after a rigid SE(3) alignment.

``ate_rmse`` aligns the estimated positions onto the ground truth with the Umeyama / Horn
closed form (rotation + translation, no scale: lc2's LiDAR odometry is metric) and returns
the RMSE of the remaining position errors - the number evo's ``evo_ape --align`` reports.
"""

from __future__ import annotations

import numpy as np

from lc2_core.errors import TrajectoryError

__all__ = ["align_se3", "ate_rmse", "position_errors"]


def align_se3(est: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """The rigid transform ``T`` (4 x 4) minimising ``sum ||T @ est_i - ref_i||^2``.

    Args:
        est, ref: (N, 3) corresponding positions, N >= 3 (fewer: translation only).

    Raises:
        TrajectoryError: shapes differ, are not (N, 3), N = 0, or values are not finite.
    """
    est = np.asarray(est, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    if est.shape != ref.shape or est.ndim != 2 or est.shape[1] != 3 or len(est) == 0:
        raise TrajectoryError(f"need two (N, 3) position arrays, got {est.shape} and "
                              f"{ref.shape}")
    if not (np.all(np.isfinite(est)) and np.all(np.isfinite(ref))):
        raise TrajectoryError("positions are not finite")
    mu_e, mu_r = est.mean(0), ref.mean(0)
    t = np.eye(4)
    if len(est) >= 3:
        cov = (ref - mu_r).T @ (est - mu_e) / len(est)
        u, _, vt = np.linalg.svd(cov)
        s = np.eye(3)
        if np.linalg.det(u) * np.linalg.det(vt) < 0:
            s[2, 2] = -1.0
        t[:3, :3] = u @ s @ vt
    t[:3, 3] = mu_r - t[:3, :3] @ mu_e
    return t


def position_errors(est: np.ndarray, ref: np.ndarray, align: bool = True) -> np.ndarray:
    """(N,) position errors of ``est`` against ``ref`` (after :func:`align_se3` if asked)."""
    est = np.asarray(est, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    if align:
        t = align_se3(est, ref)
        est = est @ t[:3, :3].T + t[:3, 3]
    elif est.shape != ref.shape:
        raise TrajectoryError(f"shapes differ: {est.shape} vs {ref.shape}")
    return np.linalg.norm(est - ref, axis=1)


def ate_rmse(est: np.ndarray, ref: np.ndarray, align: bool = True) -> float:
    """ATE RMSE (metres) of positions or poses (N, 3) / (N, 4, 4) against a reference."""
    est = np.asarray(est, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    if est.ndim == 3:
        est = est[:, :3, 3]
    if ref.ndim == 3:
        ref = ref[:, :3, 3]
    return float(np.sqrt(np.mean(position_errors(est, ref, align) ** 2)))

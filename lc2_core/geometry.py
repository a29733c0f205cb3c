"""Rigid-body helpers on 4 x 4 homogeneous matrices and (x, y, z, w) quaternions.

Quaternions follow ROS order ``(x, y, z, w)``; matrices are float64 ``T_parent_child``
(a point in the child frame maps to the parent frame by ``T @ p``).
"""

from __future__ import annotations

import numpy as np

from lc2_core.errors import TrajectoryError

__all__ = [
    "matrix_to_quaternion",
    "path_length",
    "pose_matrix",
    "quaternion_to_matrix",
    "se3_inverse",
    "yaw_matrix",
    "yaw_of",
]


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices from quaternions ``(..., 4)`` in ``(x, y, z, w)`` order.

    Raises:
        TrajectoryError: a zero or non-finite quaternion.
    """
    q = np.asarray(q, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(q)) or np.any(norm < 1e-12):
        raise TrajectoryError("quaternion is zero or not finite")
    x, y, z, w = np.moveaxis(q / norm, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def matrix_to_quaternion(r: np.ndarray) -> np.ndarray:
    """Quaternions ``(..., 4)`` ``(x, y, z, w)`` with ``w >= 0`` from rotation matrices."""
    r = np.asarray(r, dtype=np.float64)[..., :3, :3]
    m = r.reshape(-1, 3, 3)
    out = np.empty((m.shape[0], 4))
    for i, a in enumerate(m):
        tr = np.trace(a)
        if tr > 0:
            s = 2 * np.sqrt(tr + 1)
            q = [(a[2, 1] - a[1, 2]) / s, (a[0, 2] - a[2, 0]) / s, (a[1, 0] - a[0, 1]) / s, s / 4]
        elif a[0, 0] > a[1, 1] and a[0, 0] > a[2, 2]:
            s = 2 * np.sqrt(1 + a[0, 0] - a[1, 1] - a[2, 2])
            q = [s / 4, (a[0, 1] + a[1, 0]) / s, (a[0, 2] + a[2, 0]) / s, (a[2, 1] - a[1, 2]) / s]
        elif a[1, 1] > a[2, 2]:
            s = 2 * np.sqrt(1 + a[1, 1] - a[0, 0] - a[2, 2])
            q = [(a[0, 1] + a[1, 0]) / s, s / 4, (a[1, 2] + a[2, 1]) / s, (a[0, 2] - a[2, 0]) / s]
        else:
            s = 2 * np.sqrt(1 + a[2, 2] - a[0, 0] - a[1, 1])
            q = [(a[0, 2] + a[2, 0]) / s, (a[1, 2] + a[2, 1]) / s, s / 4, (a[1, 0] - a[0, 1]) / s]
        q = np.asarray(q) / np.linalg.norm(q)
        out[i] = -q if q[3] < 0 else q
    return out.reshape(*r.shape[:-2], 4)


def pose_matrix(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    """4 x 4 (or ... x 4 x 4) poses from translations ``(..., 3)`` and quaternions ``(..., 4)``."""
    t = np.asarray(t, dtype=np.float64)
    rot = quaternion_to_matrix(q)
    out = np.zeros((*rot.shape[:-2], 4, 4))
    out[..., :3, :3] = rot
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def se3_inverse(t: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4) without a general matrix inverse."""
    t = np.asarray(t, dtype=np.float64)
    out = np.zeros_like(t)
    rt = np.swapaxes(t[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, t[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def yaw_matrix(yaw: float, xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """4 x 4 pose rotated by ``yaw`` radians about z, at ``xyz``."""
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.eye(4)
    out[:2, :2] = [[c, -s], [s, c]]
    out[:3, 3] = xyz
    return out


def yaw_of(t: np.ndarray) -> np.ndarray:
    """Heading (rotation about z, radians) of poses (..., 4, 4)."""
    t = np.asarray(t)
    return np.arctan2(t[..., 1, 0], t[..., 0, 0])


def path_length(points: np.ndarray) -> np.ndarray:
    """(N,) distance travelled along ``points`` ((N, D), in order) up to each point."""
    pts = np.asarray(points, dtype=np.float64)
    steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])

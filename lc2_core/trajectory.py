"""Trajectory files: TUM (``t x y z qx qy qz qw``, what evo reads) and KITTI poses.

Written atomically (a temporary file renamed into place), so a crash never leaves a
truncated trajectory.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lc2_core.errors import TrajectoryError
from lc2_core.geometry import matrix_to_quaternion, pose_matrix
from lc2_core.io import atomic_write_text

__all__ = ["Trajectory", "read_kitti", "read_tum", "write_tum"]


@dataclass(frozen=True)
class Trajectory:
    """Timestamped poses.

    Attributes:
        stamps: (N,) float64 seconds, non-decreasing.
        poses: (N, 4, 4) float64 ``T_world_body``.
    """

    stamps: np.ndarray
    poses: np.ndarray

    def __post_init__(self) -> None:
        if self.poses.ndim != 3 or self.poses.shape[1:] != (4, 4):
            raise TrajectoryError(f"poses must be N x 4 x 4, got {self.poses.shape}")
        if self.stamps.shape != (self.poses.shape[0],):
            raise TrajectoryError(f"{self.stamps.shape[0]} stamps for {self.poses.shape[0]} poses")

    def __len__(self) -> int:
        return int(self.stamps.shape[0])

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) positions."""
        return self.poses[:, :3, 3]


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM trajectory (comments ``#`` and blank lines allowed).

    Raises:
        TrajectoryError: a line without 8 numbers, or non-finite values; the message gives
            the file and line.
    """
    path = Path(path)
    stamps, rows = [], []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise TrajectoryError(f"{path}:{lineno}: not a number in {line!r}") from None
        if len(vals) != 8 or not np.all(np.isfinite(vals)):
            raise TrajectoryError(f"{path}:{lineno}: expected 8 finite numbers "
                                  "(t x y z qx qy qz qw)")
        stamps.append(vals[0])
        rows.append(vals[1:])
    if not rows:
        return Trajectory(np.zeros(0), np.zeros((0, 4, 4)))
    arr = np.asarray(rows)
    return Trajectory(np.asarray(stamps), pose_matrix(arr[:, :3], arr[:, 3:]))


def write_tum(path: str | Path, traj: Trajectory) -> None:
    """Write a TUM trajectory atomically (9 significant decimals for stamps)."""
    q = matrix_to_quaternion(traj.poses) if len(traj) else np.zeros((0, 4))
    t = traj.positions
    lines = [f"{s:.9f} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {a[0]:.9f} {a[1]:.9f} {a[2]:.9f} {a[3]:.9f}"
             for s, p, a in zip(traj.stamps, t, q, strict=True)]
    atomic_write_text(path, "\n".join(["# t x y z qx qy qz qw", *lines]) + "\n")


def read_kitti(path: str | Path, stamps: np.ndarray | None = None,
               period_s: float = 0.1) -> Trajectory:
    """Read a KITTI pose file (12 numbers per line, a row-major 3 x 4 matrix).

    Args:
        stamps: per-pose times; defaults to ``i * period_s``.

    Raises:
        TrajectoryError: a line without 12 numbers.
    """
    path = Path(path)
    mats = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            vals = np.array([float(p) for p in line.split()])
        except ValueError:
            raise TrajectoryError(f"{path}:{lineno}: not a number") from None
        if vals.size != 12:
            raise TrajectoryError(f"{path}:{lineno}: expected 12 numbers, got {vals.size}")
        m = np.eye(4)
        m[:3, :4] = vals.reshape(3, 4)
        mats.append(m)
    poses = np.asarray(mats).reshape(-1, 4, 4)
    if stamps is None:
        stamps = np.arange(len(poses)) * period_s
    return Trajectory(np.asarray(stamps, dtype=np.float64), poses)

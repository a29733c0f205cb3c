"""Reading point clouds from files: KITTI ``.bin``, ``.npy`` and ``.npz`` archives.

Archives are read with ``allow_pickle=False``: nothing is ever unpickled from a user file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lc2_core.errors import ProjectionError

__all__ = ["load_points"]


def load_points(path: str | Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Load a scan: ``(xyz N x 3 float32, extras)``.

    Formats: ``.bin`` (KITTI, N x 4 float32: x, y, z, reflectance -> ``intensity``),
    ``.npy`` (N x 3 or N x 4 array), ``.npz`` (arrays ``xyz`` or ``points``, plus optional
    ``ring`` and ``intensity``).

    Raises:
        ProjectionError: unknown suffix or unusable content.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    extras: dict[str, np.ndarray] = {}
    if suffix == ".bin":
        raw = np.fromfile(path, dtype=np.float32)
        if raw.size % 4:
            raise ProjectionError(f"{path}: KITTI .bin size is not a multiple of 4 floats")
        pts = raw.reshape(-1, 4)
        extras["intensity"] = pts[:, 3].copy()
    elif suffix == ".npy":
        pts = np.load(path, allow_pickle=False)
    elif suffix == ".npz":
        with np.load(path, allow_pickle=False) as data:
            key = "xyz" if "xyz" in data.files else "points" if "points" in data.files else None
            if key is None:
                raise ProjectionError(f"{path}: no 'xyz' or 'points' array in {data.files}")
            pts = data[key]
            extras = {k: data[k] for k in ("ring", "intensity") if k in data.files}
    else:
        raise ProjectionError(f"{path}: unsupported point file {suffix!r} (.bin, .npy, .npz)")
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ProjectionError(f"{path}: expected N x 3+ points, got shape {pts.shape}")
    return np.ascontiguousarray(pts[:, :3], dtype=np.float32), extras

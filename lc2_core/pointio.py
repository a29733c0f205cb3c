"""Reading point clouds from files: KITTI ``.bin``, ``.npy`` and ``.npz`` archives.

Archives are read with ``allow_pickle=False``: nothing is ever unpickled from a user file.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from lc2_core.errors import ProjectionError

__all__ = ["load_points"]


def _load_numpy(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The points (and ``ring`` / ``intensity``) of a ``.npy`` / ``.npz`` scan, never
    unpickling; a file numpy cannot parse is a ProjectionError naming it."""
    try:
        if path.suffix.lower() == ".npy":
            return np.load(path, allow_pickle=False), {}
        with np.load(path, allow_pickle=False) as data:
            files = list(data.files)
            arrays = {k: data[k] for k in ("xyz", "points", "ring", "intensity") if k in files}
    except (ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise ProjectionError(f"{path}: not a readable {path.suffix} array file: {exc}") from None
    key = "xyz" if "xyz" in arrays else "points" if "points" in arrays else None
    if key is None:
        raise ProjectionError(f"{path}: no 'xyz' or 'points' array in {files}")
    return arrays[key], {k: arrays[k] for k in ("ring", "intensity") if k in arrays}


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
    elif suffix in (".npy", ".npz"):
        pts, extras = _load_numpy(path)
    else:
        raise ProjectionError(f"{path}: unsupported point file {suffix!r} (.bin, .npy, .npz)")
    if pts.ndim != 2 or pts.shape[1] < 3 or pts.dtype.kind not in "fiu":
        raise ProjectionError(f"{path}: expected an N x 3+ array of real numbers (a scan), "
                              f"got {pts.dtype} {pts.shape}")
    return np.ascontiguousarray(pts[:, :3], dtype=np.float32), extras

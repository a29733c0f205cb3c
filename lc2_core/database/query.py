"""Query descriptors from image files: camera disparity / depth / RGB through the disparity
encoder, or LiDAR range images (``.npy``) through the range encoder (the cross-modal query
lc2 makes online)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lc2_core.config import Config
from lc2_core.database.build import to_disparity
from lc2_core.database.depth_plugin import DepthPlugin
from lc2_core.database.errors import SourceError
from lc2_core.database.sources import IMAGE_SUFFIXES, Sample, read_image
from lc2_core.frame import camera_from_config
from lc2_core.sensors import lidar_from_config

__all__ = ["describe_files", "query_files"]


def query_files(paths: Sequence[str | Path]) -> list[Path]:
    """Expand files and folders (their images, sorted) into a list of image files.

    Raises:
        SourceError: a path that does not exist, or nothing to query.
    """
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out += sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
        elif p.is_file():
            out.append(p)
        else:
            raise SourceError(f"query image {p} does not exist")
    if not out:
        raise SourceError("no query images")
    return out


def describe_files(model: Any, files: Sequence[Path], cfg: Config, *, kind: str = "disparity",
                   plugin: DepthPlugin | None = None, yaw_deg: float = 0.0) -> np.ndarray:
    """Descriptors of query image files, batched.

    Args:
        model: an ``LC2Model``.
        files: image files (see :func:`lc2_core.database.sources.read_image`).
        cfg: configuration (database batch size; the camera and, for range images, the
            LiDAR: :mod:`lc2_core.frame`).
        kind: ``disparity``, ``depth``, ``rgb`` (needs ``plugin``) or ``range`` (a LiDAR
            range image in metres, rendered into the camera's view and encoded by the range
            encoder).
        plugin: depth model for RGB images.
        yaw_deg: range images: the camera's view turned by this (CCW, degrees).

    Returns:
        (len(files), D) float32 unit descriptors.
    """
    camera = camera_from_config(cfg.camera)
    lidar = lidar_from_config(cfg.sensor)
    if kind == "range":
        enc = model.range_encoder
        inputs = [model.prepare_range(read_image(f).astype(np.float32), lidar, camera,
                                      yaw_deg) for f in files]
    else:
        enc = model.disparity_encoder
        inputs = [model.prepare_disparity(to_disparity(Sample(read_image(f), np.zeros(8),
                                                              f.name), kind, cfg, plugin),
                                          camera, lidar)
                  for f in files]
    bs = cfg.database.batch_size
    return np.concatenate([np.asarray(enc.encode(np.stack(inputs[i:i + bs])), np.float32)
                           for i in range(0, len(inputs), bs)])

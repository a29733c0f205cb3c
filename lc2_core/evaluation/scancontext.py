"""Scan Context (Kim and Kim, IROS 2018) on range images: a learning-free LiDAR baseline.

Each range image is turned back into points (row -> beam elevation, column -> azimuth of
:mod:`lc2_core.projection`'s convention), binned on the ground plane into ``rings`` x
``sectors`` polar cells out to ``max_range_m``; a cell holds the highest point above the
ground (``z + sensor_height_m``, 0 = empty). Two descriptors are compared by the mean
cosine distance of their non-empty sector columns, minimised over all column shifts (any
heading). It only works LiDAR-to-LiDAR (3D-3D); it shows what the learned, cross-modal
encoder buys.
"""

from __future__ import annotations

import numpy as np
import torch

from lc2_core.model.errors import EvaluationError
from lc2_core.sensors import LidarModel

__all__ = ["scan_context", "scan_context_distances"]


def scan_context(range_image: np.ndarray, lidar: LidarModel, rings: int = 20,
                 sectors: int = 60, max_range_m: float = 80.0,
                 sensor_height_m: float = 2.0) -> np.ndarray:
    """The (rings, sectors) Scan Context of one (H, W) range image (metres, 0 = none).

    Raises:
        EvaluationError: the image's height does not match the sensor's beams.
    """
    rng = np.asarray(range_image, dtype=np.float32)
    if rng.ndim != 2 or rng.shape[0] != lidar.beams:
        raise EvaluationError(f"range image {rng.shape} does not fit the {lidar.beams}-beam "
                              f"sensor {lidar.name}")
    h, w = rng.shape
    elev = np.radians(lidar.elevations_deg.astype(np.float32))[:, None]
    az = np.pi * (1.0 - 2.0 * (np.arange(w, dtype=np.float32) + 0.5) / w)[None, :]
    valid = rng > 0
    ground = rng * np.cos(elev)
    z = rng * np.sin(elev) + np.float32(sensor_height_m)
    ring = np.floor(ground / max_range_m * rings).astype(np.int64)
    sector = np.floor((az % (2 * np.pi)) / (2 * np.pi) * sectors).astype(np.int64) % sectors
    sector = np.broadcast_to(sector, (h, w))
    keep = valid & (ring < rings) & (z > 0)
    out = np.zeros(rings * sectors, dtype=np.float32)
    np.maximum.at(out, ring[keep] * sectors + sector[keep], z[keep])
    return out.reshape(rings, sectors)


def scan_context_distances(query: np.ndarray, database: np.ndarray) -> np.ndarray:
    """(Q, N) Scan Context distances in [0, 1] (best over all sector shifts).

    Args:
        query: (Q, rings, sectors); database: (N, rings, sectors).
    """
    q = torch.as_tensor(np.asarray(query, dtype=np.float32)).transpose(1, 2)  # (Q, S, R)
    d = torch.as_tensor(np.asarray(database, dtype=np.float32)).transpose(1, 2)
    if q.shape[1:] != d.shape[1:]:
        raise EvaluationError(f"scan contexts {tuple(q.shape)} and {tuple(d.shape)} differ")
    qn = torch.nn.functional.normalize(q, dim=2)
    dn = torch.nn.functional.normalize(d, dim=2)
    qm = (q.abs().sum(2) > 0).float()  # (Q, S) non-empty columns
    dm = (d.abs().sum(2) > 0).float()
    best = torch.full((q.shape[0], d.shape[0]), 1.0)
    for shift in range(q.shape[1]):
        ds = torch.roll(dn, shift, dims=1)
        ms = torch.roll(dm, shift, dims=1)
        sim = qn.reshape(q.shape[0], -1) @ ds.reshape(d.shape[0], -1).T
        count = qm @ ms.T
        dist = torch.where(count > 0, 1.0 - sim / count.clamp(min=1.0), torch.ones_like(sim))
        best = torch.minimum(best, dist)
    return best.numpy().astype(np.float64)

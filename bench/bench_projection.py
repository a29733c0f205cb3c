"""Projection speed: a 131k-point scan (64 x 2048 worth of points) to an OS1-64 image."""

from __future__ import annotations

from typing import Any

import numpy as np

from bench.run import timeit
from lc2_core.projection import project
from lc2_core.sensors import preset

__all__ = ["run"]


def run() -> dict[str, Any]:
    """Median projection time of a 131072-point synthetic scan, with and without ring."""
    rng = np.random.default_rng(0)
    n = 131072
    az = rng.uniform(-np.pi, np.pi, n)
    el = np.radians(rng.uniform(-22.5, 22.5, n))
    r = rng.uniform(1, 80, n)
    pts = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az),
                    r * np.sin(el)], 1).astype(np.float32)
    ring = rng.integers(0, 64, n).astype(np.uint16)
    lidar = preset("os1-64")
    return {"points": n, "image": [lidar.beams, lidar.columns],
            "eq1": timeit(lambda: project(pts, lidar), repeat=30),
            "ring": timeit(lambda: project(pts, lidar, ring=ring), repeat=30)}

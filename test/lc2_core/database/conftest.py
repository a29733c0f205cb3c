"""Fixtures of the database tests: a seeded untrained encoder, distinct synthetic disparity
images and a tiny dataset folder written with the real dataset writer."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

ORIGIN = (36.37, 127.36, 60.0)


def _disparities(n: int, seed: int, h: int = 48, w: int = 64) -> np.ndarray:
    """Distinct smooth disparity images (a tilted ground plane, boxes, a band of sky)."""
    rng = np.random.default_rng(seed)
    yy = np.mgrid[0:h, 0:w][0].astype(np.float32)
    out = np.empty((n, h, w), np.float32)
    for i in range(n):
        d = 0.2 + 0.8 * yy / h + 0.1 * rng.random()
        for _ in range(4):
            y0, x0 = rng.integers(0, h - 10), rng.integers(0, w - 10)
            d[y0:y0 + rng.integers(5, 20), x0:x0 + rng.integers(5, 20)] = rng.uniform(0.5, 3)
        d[: rng.integers(2, 12)] = 0  # sky
        out[i] = d
    return out


def _dataset(path: Path, sessions: dict[str, int]) -> dict[str, np.ndarray]:
    """A dataset folder whose sessions hold only images (``n`` per session) on a line:
    image i of session k at x = 3 i + 100 k, y = 1, heading 0.1 i; returns the disparity
    images written (float32 before the float16 storage)."""
    from lc2_core.dataset import CameraModel, DatasetWriter, Geotags
    from lc2_core.depth import pinhole_intrinsics
    from lc2_core.geodesy import enu_to_geodetic
    from lc2_core.geometry import yaw_matrix
    from lc2_core.sensors import preset
    from lc2_core.trajectory import Trajectory

    lidar = preset("vlp-16")
    t = np.eye(4)
    t[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
    cam = CameraModel(64, 48, pinhole_intrinsics(64, 48, 90.0), t, 90.0)
    disp = {}
    with DatasetWriter(path, lidar=lidar, camera=cam, origin=ORIGIN, seed=0) as w:
        for k, (name, n) in enumerate(sessions.items()):
            stamps = np.arange(n) * 0.1 + 100.0
            gt = Trajectory(stamps, np.stack([yaw_matrix(0.1 * i, (3.0 * i + 100 * k, 1.0, 0.0))
                                              for i in range(n)]))
            rimg = np.full((n, lidar.beams, lidar.columns), 10, np.float16)
            idx = np.arange(n)
            xyz = gt.positions
            lla = enu_to_geodetic(xyz[:, 0], xyz[:, 1], xyz[:, 2], ORIGIN)
            disp[name] = _disparities(n, seed=10 + k)
            w.write_session(name, "day", range_images=rimg,
                            intensity=np.zeros(rimg.shape, np.uint8),
                            disparity=disp[name].astype(np.float16), depth_gt=None,
                            scan_stamps=stamps, gt=gt, odom=gt, image_stamps=stamps,
                            image_scan_index=idx, camera_gt=gt,
                            geotags=Geotags(stamps, lla, xyz, 0.1 * idx.astype(float)),
                            info={})
    return disp


@pytest.fixture(scope="session")
def model() -> Any:
    """The default (light) model, untrained and seeded, on the eager path (``auto`` times
    every inference path per input shape, seconds each: not what these tests measure)."""
    import dataclasses

    from lc2_core.config import Config
    from lc2_core.model import build_model

    return build_model(dataclasses.replace(Config().model, inference="eager"))


@pytest.fixture(scope="session")
def eager_config(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A config file selecting the eager inference path, for CLI runs."""
    path = tmp_path_factory.mktemp("cfg") / "eager.yaml"
    path.write_text("model:\n  inference: eager\n")
    return path


@pytest.fixture
def make_disparities() -> Callable[..., np.ndarray]:
    """``make_disparities(n, seed, h=48, w=64)`` -> (n, h, w) float32 images."""
    return _disparities


@pytest.fixture
def make_dataset() -> Callable[..., dict[str, np.ndarray]]:
    """``make_dataset(path, {"day2": n, ...})`` -> disparity images per session."""
    return _dataset

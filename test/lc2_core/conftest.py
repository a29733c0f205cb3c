"""A tiny analytic town (cylinders by a straight road) written as an lc2 dataset folder.

Independent of the simulator, so the training / evaluation tests exercise real dataset
files in a second: 16-beam LiDAR, 256 columns, 64 x 48 camera, three sessions.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lc2_core.dataset import CameraModel, DatasetWriter, Geotags
from lc2_core.sensors import LidarModel
from lc2_core.trajectory import Trajectory

R_LIDAR_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _cast(origin: np.ndarray, dirs: np.ndarray, cyl: np.ndarray, max_range: float) -> np.ndarray:
    """Range along unit rays (R, 3) from origin to cylinders (C, 4: x, y, r, h) or ground."""
    t = np.full(len(dirs), np.inf)
    down = dirs[:, 2] < -1e-6
    t[down] = -origin[2] / dirs[down, 2]
    dh = dirs[:, :2]
    a = (dh * dh).sum(1)[:, None]
    oc = origin[None, None, :2] - cyl[None, :, :2]  # (1, C, 2)
    b = 2 * (dh[:, None, :] * oc).sum(-1)
    c = (oc * oc).sum(-1) - cyl[None, :, 2] ** 2
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        th = (-b - np.sqrt(disc)) / (2 * a)
    z = origin[2] + th * dirs[:, 2:3]
    ok = (disc > 0) & (th > 0) & (z >= 0) & (z <= cyl[None, :, 3])
    t = np.minimum(t, np.where(ok, th, np.inf).min(1))
    return np.where(t <= max_range, t, 0.0)


def write_tiny_town(path: Path, n_places: int = 24, spacing: float = 4.0, seed: int = 0) -> Path:
    """Write the town; returns ``path``."""
    rng = np.random.default_rng(seed)
    length = n_places * spacing
    n_cyl = 40
    cyl = np.c_[rng.uniform(-10, length + 10, n_cyl),
                rng.choice([-1, 1], n_cyl) * rng.uniform(4, 14, n_cyl),
                rng.uniform(0.5, 3, n_cyl), rng.uniform(2, 9, n_cyl)]
    lidar = LidarModel.from_table("tiny16", np.linspace(15, -15, 16), 256, 50.0)
    w, h = 64, 48
    fx = w / 2 / np.tan(np.radians(45))
    k = np.array([[fx, 0, w / 2], [0, fx, h / 2], [0, 0, 1]])
    t_lc = np.eye(4)
    t_lc[:3, :3] = R_LIDAR_CAM
    camera = CameraModel(w, h, k, t_lc, 90.0)
    az = np.pi * (1 - (2 * np.arange(256) + 1) / 256)
    el = np.radians(lidar.elevations_deg)
    ldirs = np.stack([np.cos(el)[:, None] * np.cos(az)[None], np.cos(el)[:, None] * np.sin(az),
                      np.broadcast_to(np.sin(el)[:, None], (16, 256))], -1).reshape(-1, 3)
    uu, vv = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    pix = np.stack([(uu - w / 2) / fx, (vv - h / 2) / fx, np.ones_like(uu)], -1).reshape(-1, 3)
    cdirs = pix / np.linalg.norm(pix, axis=1, keepdims=True)
    with DatasetWriter(path, lidar=lidar, camera=camera, origin=(48.0, 11.0, 500.0),
                       source="tiny-town-test", seed=seed) as writer:
        for si, (name, cond, dy) in enumerate([("day1", "day", 0.0), ("day2", "day", 0.8),
                                               ("night", "night", -0.6)]):
            xs = np.arange(n_places) * spacing + si * 1.3
            poses = np.tile(np.eye(4), (n_places, 1, 1))
            poses[:, 0, 3], poses[:, 1, 3], poses[:, 2, 3] = xs, dy, 1.8
            ranges = np.zeros((n_places, 16, 256), np.float16)
            disp = np.zeros((n_places, h, w), np.float16)
            depth = np.zeros((n_places, h, w), np.float16)
            for i, pose in enumerate(poses):
                origin = pose[:3, 3]
                ranges[i] = _cast(origin, ldirs, cyl, 50.0).reshape(16, 256)
                t = _cast(origin, cdirs @ R_LIDAR_CAM.T, cyl, 50.0).reshape(h, w)
                z = t * cdirs[:, 2].reshape(h, w)
                depth[i] = z
                noise = 1 + (0.05 if cond == "night" else 0.02) * rng.standard_normal((h, w))
                disp[i] = np.where(z > 0, 3.7 / np.maximum(z, 1e-3) * noise, 0)
            stamps = np.arange(n_places, dtype=np.float64) + 100 * si
            traj = Trajectory(stamps, poses)
            cam = poses.copy()
            cam[:, :3, :3] = poses[:, :3, :3] @ R_LIDAR_CAM
            xyz = poses[:, :3, 3]
            tags = Geotags(stamps, np.c_[np.full(n_places, 48.0), np.full(n_places, 11.0),
                                         np.full(n_places, 500.0)], xyz, np.zeros(n_places))
            writer.write_session(
                name, cond, range_images=ranges, intensity=np.zeros(ranges.shape, np.uint8),
                disparity=disp, depth_gt=depth, scan_stamps=stamps, gt=traj, odom=traj,
                image_stamps=stamps, image_scan_index=np.arange(n_places), camera_gt=
                Trajectory(stamps, cam), geotags=tags)
    return path


@pytest.fixture(scope="session")
def tiny_town(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Path of the tiny town dataset (written once per test session)."""
    return write_tiny_town(tmp_path_factory.mktemp("town") / "tiny")

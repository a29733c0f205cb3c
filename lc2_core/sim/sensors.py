"""Simulated LiDAR scans and camera depth from the ray caster.

LiDAR: one ray per range-image pixel (the beam's elevation, the column's azimuth under the
projection convention), Gaussian range noise, random dropout, dropout at grazing incidence
and for weak returns (dark and far), no returns from the sky, an intensity from the
surface's reflectivity, incidence and range.

Camera: a level pinhole camera on the LiDAR (``camera`` config: size, FoV, yaw, optical
centre), rendered at ``sim.camera_scale`` of the configured size; each image column is a
vertical plane, so it is cast like a LiDAR column with a per-pixel slope. Output: z-depth
(0 = sky).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lc2_core.config import CameraConfig, SimConfig
from lc2_core.dataset import CameraModel, beam_directions
from lc2_core.errors import SimError
from lc2_core.frame import camera_from_config
from lc2_core.sensors import LidarModel
from lc2_core.sim.raycast import Prims, cast

__all__ = ["CameraRig", "camera_model", "camera_rig", "render_depth", "render_scan"]

_GROUND_REFL = np.float32(0.22)


def render_scan(prims: Prims, pose: np.ndarray, lidar: LidarModel, cfg: SimConfig,
                rng: np.random.Generator | None) -> tuple[np.ndarray, np.ndarray]:
    """One LiDAR scan at a level pose ``T_map_lidar``.

    Args:
        rng: noise and dropout source; None renders the noise-free scan.

    Returns:
        ``(range (H, W) float32 metres, 0 = no return; intensity (H, W) uint8)``.
    """
    az, el = beam_directions(lidar)
    yaw = float(np.arctan2(pose[1, 0], pose[0, 0]))
    slopes = np.tan(el).astype(np.float32)[:, None]
    res = cast(prims, pose[:2, 3], float(pose[2, 3]), az + yaw, slopes, lidar.max_range_m)
    rng_m = res.t * np.sqrt(np.float32(1.0) + slopes * slopes)
    valid = np.isfinite(rng_m) & (rng_m <= lidar.max_range_m) & (rng_m > 0.3)
    table = np.r_[prims.refl, _GROUND_REFL].astype(np.float32)  # last entry: the road
    refl = table[np.where(res.prim >= 0, res.prim, len(prims))]
    cosi = np.clip(res.cos_inc, 0.0, 1.0)
    r_safe = np.where(valid, rng_m, np.float32(1.0))
    if rng is not None:
        signal = refl * cosi * (np.float32(20.0) / np.maximum(r_safe, 1.0)) ** 2
        graze = np.clip(1.0 - cosi / max(cfg.lidar_grazing_cos, 1e-6), 0.0, 1.0)
        drop = (rng.random(valid.shape) < cfg.lidar_dropout) \
            | (rng.random(valid.shape) < graze) | (signal < cfg.lidar_min_signal)
        valid &= ~drop
        r_safe = r_safe + rng.normal(0.0, cfg.lidar_range_noise_m, valid.shape).astype(
            np.float32)
    inten = 255.0 * refl * (0.3 + 0.7 * cosi) * (25.0 / (25.0 + r_safe))
    out_r = np.where(valid, r_safe, np.float32(0.0)).astype(np.float32)
    out_i = np.where(valid, np.clip(inten, 1, 255), 0).astype(np.uint8)
    return out_r, out_i


@dataclass(frozen=True)
class CameraRig:
    """Precomputed pinhole rays of the rendered camera.

    Attributes:
        model: the camera as stored in ``dataset.json``.
        azimuth: (w,) azimuth of each column relative to the camera's forward direction.
        slopes: (h, w) rise per horizontal metre of each pixel ray.
        horiz: (w,) horizontal distance per unit z-depth of each column, ``sqrt(1 + x_n^2)``.
        yaw: camera yaw relative to the LiDAR x axis (radians).
        offset: (3,) optical centre in the LiDAR frame.
    """

    model: CameraModel
    azimuth: np.ndarray
    slopes: np.ndarray
    horiz: np.ndarray
    yaw: float
    offset: np.ndarray


def camera_model(cam: CameraConfig, scale: float) -> CameraModel:
    """The rendered camera: the configured one at ``scale`` (same FoV and extrinsic).

    Raises:
        SimError: a pitched or rolled camera (the renderer draws level cameras).
    """
    if cam.pitch_deg or cam.roll_deg:
        raise SimError("the simulator renders level cameras: camera.pitch_deg and "
                       "camera.roll_deg must be 0")
    return camera_from_config(cam, scale)


def camera_rig(model: CameraModel) -> CameraRig:
    """Per-pixel rays of a level camera model."""
    k = model.K
    xn = (np.arange(model.width) + 0.5 - k[0, 2]) / k[0, 0]
    yn = (np.arange(model.height) + 0.5 - k[1, 2]) / k[1, 1]
    horiz = np.sqrt(1.0 + xn * xn)
    slopes = (-yn[:, None] / horiz[None, :]).astype(np.float32)
    zf = model.T_lidar_camera[:3, 2]
    return CameraRig(model, -np.arctan(xn), slopes, horiz, float(np.arctan2(zf[1], zf[0])),
                     model.T_lidar_camera[:3, 3].copy())


def render_depth(prims: Prims, pose: np.ndarray, rig: CameraRig, max_depth: float
                 ) -> np.ndarray:
    """Ground-truth z-depth (h, w) float32 of the camera at LiDAR pose ``T_map_lidar``
    (0 = sky or beyond ``max_depth``)."""
    yaw = float(np.arctan2(pose[1, 0], pose[0, 0]))
    centre = pose[:3, :3] @ rig.offset + pose[:3, 3]
    res = cast(prims, centre[:2], float(centre[2]), rig.azimuth + yaw + rig.yaw, rig.slopes,
               max_depth * float(rig.horiz.max()))
    depth = res.t / rig.horiz[None, :].astype(np.float32)
    return np.where(np.isfinite(depth) & (depth <= max_depth), depth, 0.0).astype(np.float32)

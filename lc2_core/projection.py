"""LiDAR scans to range images (paper eq. 1) and camera-FoV crops of the panorama.

Pixel convention (the paper's eq. 1, with the 3-D range):

* column ``u = W/2 * (1 - atan2(y, x) / pi)``: the sensor's forward axis (+x) is the centre
  column ``W/2``; azimuth grows to the left (+y), so left of forward is left in the image;
  straight behind is column 0 (and W).
* row ``v = H * (F_up - asin(z / r)) / F`` with ``r = sqrt(x^2 + y^2 + z^2)``. The paper writes
  ``d = sqrt(x^2 + y^2)``, but ``z / d`` is not a sine (it leaves [-1, 1] for steep points):
  the elevation needs the 3-D range, so ``r`` is used both for the row and for the pixel value.
* Pixel value: the range ``r`` of the nearest return (z-buffer); 0 where there is none.

Real sensors have non-uniform beams: when the cloud has a ``ring`` field it gives the row;
without one, a non-uniform table assigns each point to its nearest beam.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lc2_core.errors import ProjectionError
from lc2_core.sensors import LidarModel

__all__ = [
    "RangeImage",
    "crop_columns",
    "crop_fov",
    "fov_crops",
    "pixel_coordinates",
    "project",
    "row_elevations",
    "unproject",
]

_PI = np.float32(np.pi)


@dataclass(frozen=True)
class RangeImage:
    """A projected scan.

    Attributes:
        range: (H, W) float32 range of the nearest return per pixel, metres; 0 = no return.
        index: (H, W) int64 index of the point that filled each pixel; -1 = none.
    """

    range: np.ndarray
    index: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        """(H, W) bool mask of filled pixels."""
        return self.index >= 0

    @property
    def fill_fraction(self) -> float:
        """Fraction of pixels holding a return."""
        return float(self.valid.mean())


def _as_xyz(points: np.ndarray) -> np.ndarray:
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ProjectionError(f"points must be an N x 3 (or N x 4+) array, got shape {pts.shape}")
    return np.ascontiguousarray(pts[:, :3], dtype=np.float32)


def pixel_coordinates(points: np.ndarray, lidar: LidarModel, height: int = 0, width: int = 0,
                      ring: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row, column and range of every point, before the z-buffer.

    Returns:
        ``(v, u, r)``: int32 rows (``-1`` where the point falls outside the vertical FoV or
        has no finite coordinates), int32 columns in ``[0, W)`` and float32 3-D ranges.
    """
    xyz = _as_xyz(points)
    h = height or lidar.beams
    w = width or lidar.columns
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    r = np.sqrt(x * x + y * y + z * z)
    finite = np.isfinite(r) & (r > 0)
    all_finite = bool(finite.all())
    if not all_finite:  # keep NaN / inf out of the trigonometry (and its warnings)
        x, y, z = (np.where(finite, c, np.float32(c0)) for c, c0 in ((x, 1), (y, 0), (z, 0)))
        r = np.where(finite, r, np.float32(1.0))
    # u = W/2 (1 - atan2(y, x) / pi) lies in [0, W]; truncation is floor for it
    u = (np.float32(w / 2) * (np.float32(1.0) - np.arctan2(y, x) * np.float32(1 / np.pi)))
    u = u.astype(np.int32)
    u[u >= w] = 0
    if ring is not None:
        ring = np.asarray(ring).astype(np.int32).ravel()
        if ring.shape[0] != xyz.shape[0]:
            raise ProjectionError(f"ring has {ring.shape[0]} entries for {xyz.shape[0]} points")
        v = ring * np.int32(h) // np.int32(lidar.beams)
        v[(ring < 0) | (ring >= lidar.beams)] = -1
    else:
        elev = np.arcsin(np.clip(z / r, np.float32(-1), np.float32(1)))
        if lidar.uniform or h != lidar.beams:
            up = np.float32(np.radians(lidar.fov_up_deg))
            scale = np.float32(h / np.radians(lidar.fov_up_deg - lidar.fov_down_deg))
            vf = (up - elev) * scale
            v = vf.astype(np.int32)
            v[(vf < 0) | (vf >= h)] = -1
        else:
            elev = np.degrees(elev)
            table = lidar.elevations_deg[::-1].astype(np.float32)  # ascending
            hi = np.clip(np.searchsorted(table, elev), 1, table.size - 1)
            nearer_lo = (elev - table[hi - 1]) < (table[hi] - elev)
            v = ((lidar.beams - 1) - np.where(nearer_lo, hi - 1, hi)).astype(np.int32)
            v[(elev > lidar.fov_up_deg) | (elev < lidar.fov_down_deg)] = -1
    if not all_finite:
        v[~finite] = -1
    return v, u, r


def project(points: np.ndarray, lidar: LidarModel, *, height: int = 0, width: int = 0,
            ring: np.ndarray | None = None, min_range: float = 0.0,
            max_range: float = 0.0) -> RangeImage:
    """Project a scan to an H x W range image, keeping the nearest return per pixel.

    Args:
        points: N x 3 (or N x 4+, extra columns ignored) coordinates in the sensor frame.
        lidar: the sensor (beam table, columns).
        height, width: image size; 0 = the sensor's beams and columns.
        ring: optional per-point beam index (0 = top beam), used for the row.
        min_range, max_range: returns outside are dropped; ``max_range`` 0 = no limit.

    Returns:
        The :class:`RangeImage` with per-pixel range and source-point index.

    Raises:
        ProjectionError: wrong point array shape or ring length.
    """
    h = height or lidar.beams
    w = width or lidar.columns
    v, u, r = pixel_coordinates(points, lidar, h, w, ring)
    keep = v >= 0
    if min_range > 0:
        keep &= r >= np.float32(min_range)
    if max_range > 0:
        keep &= r <= np.float32(max_range)
    pix = v * np.int32(w) + u
    if keep.all():  # the usual case: skip the gathers
        idx, rk = np.arange(pix.shape[0], dtype=np.int64), r
    else:
        idx = np.flatnonzero(keep)
        pix, rk = pix[idx], r[idx]
    # z-buffer in one pass: the bit pattern of a non-negative float32 orders like the float,
    # so (range bits << 32 | point index) is minimal for the nearest return of each pixel
    # and carries its index along.
    key = (rk.view(np.int32).astype(np.int64) << 32) | idx
    best = np.full(h * w, np.iinfo(np.int64).max, dtype=np.int64)
    np.minimum.at(best, pix, key)
    empty = best == np.iinfo(np.int64).max
    rng = (best >> 32).astype(np.int32).view(np.float32)
    rng[empty] = 0.0
    index = best & np.int64(0xFFFFFFFF)
    index[empty] = -1
    return RangeImage(rng.reshape(h, w), index.reshape(h, w))


def row_elevations(lidar: LidarModel, height: int = 0) -> np.ndarray:
    """(H,) elevation of each range-image row's centre, radians, top row first: the beam
    table when the image has one row per beam of a non-uniform sensor, else ``H`` uniform
    rows over the vertical FoV (the rows :func:`pixel_coordinates` assigns)."""
    h = height or lidar.beams
    if lidar.uniform or h != lidar.beams:
        span = np.radians(lidar.fov_up_deg - lidar.fov_down_deg)
        return np.radians(lidar.fov_up_deg) - (np.arange(h) + 0.5) * span / h
    return np.radians(np.asarray(lidar.elevations_deg, dtype=np.float64))


def unproject(range_image: np.ndarray, lidar: LidarModel) -> np.ndarray:
    """Points of a range image made by :func:`project` (without ``ring``), in the sensor
    frame: each return along its pixel's centre ray, so a point comes back within half a
    pixel's angle of where it was (its range exactly).

    Rows follow :func:`pixel_coordinates`: the beam table when the image has one row per
    beam of a non-uniform sensor, else uniform rows over the vertical FoV; columns are
    ``u = W/2 (1 - az / pi)`` at pixel centres.

    Args:
        range_image: (H, W) metres, 0 = no return.
        lidar: the sensor the image was projected with.

    Returns:
        (K, 3) float32 points, row-major pixel order.

    Raises:
        ProjectionError: not a 2-D image.
    """
    rng = np.asarray(range_image, dtype=np.float32)
    if rng.ndim != 2:
        raise ProjectionError(f"range image must be H x W, got shape {rng.shape}")
    h, w = rng.shape
    el = row_elevations(lidar, h)
    rows, cols = np.nonzero(np.isfinite(rng) & (rng > 0))
    az = np.pi * (1.0 - (2.0 * cols + 1.0) / w)
    e = el[rows]
    r = rng[rows, cols].astype(np.float64)
    return np.stack([r * np.cos(e) * np.cos(az), r * np.cos(e) * np.sin(az), r * np.sin(e)],
                    axis=1).astype(np.float32)


def crop_columns(width: int, hfov_deg: float, yaw_deg: float = 0.0) -> np.ndarray:
    """Panorama columns (wrapping) covering azimuths ``yaw +- hfov / 2``, left to right.

    ``yaw_deg`` is the camera's yaw relative to the LiDAR's x axis, counter-clockwise
    (REP-103), so a camera looking left (+90 deg) crops left of the centre column.

    Raises:
        ProjectionError: a FoV outside (0, 360] degrees.
    """
    if not 0 < hfov_deg <= 360:
        raise ProjectionError(f"hfov_deg must be in (0, 360], got {hfov_deg}")
    n = max(1, round(width * hfov_deg / 360.0))
    centre = width / 2 * (1 - np.radians(yaw_deg) / np.pi)
    start = int(np.floor(centre - n / 2 + 0.5))
    return (start + np.arange(n)) % width


def crop_fov(image: np.ndarray, hfov_deg: float, yaw_deg: float = 0.0) -> np.ndarray:
    """The part of a panorama (..., H, W) a camera with this FoV and yaw sees."""
    cols = crop_columns(image.shape[-1], hfov_deg, yaw_deg)
    return np.take(image, cols, axis=-1)


def fov_crops(image: np.ndarray, hfov_deg: float, count: int = 8) -> np.ndarray:
    """``count`` crops of the panorama at yaws ``0, 360/count, ...`` (the paper's eight).

    Returns:
        (count, ..., H, w) array; crops overlap when ``hfov_deg > 360 / count``.
    """
    if count < 1:
        raise ProjectionError(f"count must be >= 1, got {count}")
    return np.stack([crop_fov(image, hfov_deg, k * 360.0 / count) for k in range(count)])

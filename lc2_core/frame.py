"""The camera-defined input frame both encoders see, whatever the LiDAR.

The two modalities meet on one pinhole grid defined by the *camera*, not by the LiDAR's beam
table:

* horizontally the camera's own field of view (its intrinsics, at any image size);
* vertically a fixed elevation band of the model (``model.input_band_deg``, e.g. +-22.5 deg
  about the optical axis), so that an HDL-64E (+2 / -24.8 deg), a VLP-16 (+-15 deg) and an
  OS1-64 (+-22.5 deg) all fill the same rows where they see, and leave the rest invalid
  (0) instead of stretching their own FoV over the whole input.

The disparity side (:func:`disparity_input`) cuts the camera image to the band's rows (rows of
the band outside the image are invalid) and resizes it. The range side (:func:`range_inputs`)
renders the scan into that grid by inverse warping: each output pixel's ray, from the
camera's optical centre and rotation in the LiDAR frame (``T_lidar_camera``: mount height,
pitch, roll and yaw all come from the extrinsic), is looked up in the range image through the
LiDAR's own beam table, with interpolation between neighbouring beams only where they lie
on one surface. The lookup is repeated from the point it found, so the parallax between
LiDAR and camera is followed, not ignored. The pixel value is the pinhole z-depth, the
quantity whose inverse a camera's disparity is.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from lc2_core.config import CameraConfig, DepthConfig
from lc2_core.dataset import CameraModel
from lc2_core.depth import normalised_disparity, pinhole_intrinsics, resize_masked
from lc2_core.errors import ProjectionError
from lc2_core.projection import crop_fov, row_elevations
from lc2_core.sensors import LidarModel

__all__ = ["InputFrame", "camera_from_config", "camera_yaw_deg", "coverage", "disparity_input",
           "range_inputs", "view_rays"]

_SAME_SURFACE = 0.1  # neighbours within 10 % of each other's range are one surface
# Measured on the default town (20 images, correlation of range vs camera input where both
# are valid; docs/generalisation.md): 1 re-lookup 0.981, none 0.978, 2 no better; rendering
# at twice the size and averaging down 0.981 too, at 3.7x the time. Hence 1 and 1.
_PARALLAX_STEPS = 1  # re-lookups from the found point (LiDAR-camera offset)
_SUPERSAMPLE = 1  # render at this multiple of the input size, then area-average down


@dataclass(frozen=True)
class InputFrame:
    """The network-input grid.

    Attributes:
        height, width: input size, pixels.
        band_deg: (top, bottom) elevation of the grid's top and bottom edges at the image's
            centre column, degrees in the camera frame (top > bottom).
        kind: ``camera`` (this module's frame, model version 2) or ``lidar``: the paper's
            input of version-1 models, where a range crop is the panorama's columns in the
            camera's FoV with all the LiDAR's rows, and the camera image is cut to
            ``disparity_rows`` (the fractions of its rows that the training LiDAR saw).
        disparity_rows: ``lidar`` frames only: (top, bottom) fractions, 0 <= top < bottom <= 1.
    """

    height: int
    width: int
    band_deg: tuple[float, float] = (22.5, -22.5)
    kind: str = "camera"
    disparity_rows: tuple[float, float] = (0.0, 1.0)

    def __post_init__(self) -> None:
        top, bottom = self.band_deg
        if not (-90.0 < bottom < top < 90.0):
            raise ProjectionError(f"input band must satisfy -90 < bottom < top < 90 deg, got "
                                  f"{self.band_deg}")
        if self.kind not in ("camera", "lidar"):
            raise ProjectionError(f"input frame kind must be camera or lidar, got {self.kind!r}")
        if not 0.0 <= self.disparity_rows[0] < self.disparity_rows[1] <= 1.0:
            raise ProjectionError(f"disparity_rows must satisfy 0 <= top < bottom <= 1, got "
                                  f"{self.disparity_rows}")
        if self.height < 1 or self.width < 1:
            raise ProjectionError(f"input size must be positive, got {self.height} x "
                                  f"{self.width}")

    def band_rows(self, camera: CameraModel, image_height: int) -> tuple[float, float]:
        """(top, bottom) image rows of the band in an image ``image_height`` rows tall (the
        camera's intrinsics scaled to it); outside ``[0, image_height]`` where the band
        exceeds the camera's vertical FoV."""
        sy = image_height / camera.height
        fy, cy = camera.K[1, 1] * sy, camera.K[1, 2] * sy
        top, bottom = np.tan(np.radians(self.band_deg))
        return float(cy - fy * top), float(cy - fy * bottom)


def camera_yaw_deg(camera: CameraModel) -> float:
    """Yaw of the camera's viewing direction (optical z) in the LiDAR frame, degrees CCW."""
    fwd = np.asarray(camera.T_lidar_camera, dtype=np.float64)[:3, 2]
    return float(np.degrees(np.arctan2(fwd[1], fwd[0])))


def camera_from_config(cam: CameraConfig, scale: float = 1.0) -> CameraModel:
    """The configured camera (``camera.*``) as a :class:`~lc2_core.dataset.CameraModel`:
    square-pixel pinhole of ``width x height`` at ``scale``, optical frame (x right, y down,
    z forward) yawed, pitched (up positive) and rolled by the configured angles, centred at
    ``extrinsic_xyz_m`` in the LiDAR frame."""
    w = max(8, round(cam.width * scale))
    h = max(8, round(cam.height * scale))
    yaw, pitch, roll = np.radians([cam.yaw_deg, cam.pitch_deg, cam.roll_deg])
    # body axes of the camera (forward, left, up) in the LiDAR frame: yaw about z, then
    # pitch about the camera's left axis (nose up), then roll about its forward axis
    cz, sz, cp, sp, cr, sr = (np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch),
                              np.cos(roll), np.sin(roll))
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, -sp], [0, 1, 0], [sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    body = rz @ ry @ rx  # columns: forward, left, up
    t = np.eye(4)
    t[:3, 0] = -body[:, 1]  # optical x = right
    t[:3, 1] = -body[:, 2]  # optical y = down
    t[:3, 2] = body[:, 0]   # optical z = forward
    t[:3, 3] = cam.extrinsic_xyz_m
    return CameraModel(w, h, pinhole_intrinsics(w, h, cam.hfov_deg), t, float(cam.hfov_deg))


def coverage(lidar: LidarModel, camera: CameraModel, frame: InputFrame,
             yaw_deg: float = 0.0) -> np.ndarray:
    """(h, w) bool: the input pixels whose ray, from the camera, lies inside the LiDAR's
    vertical FoV -- what that LiDAR can show of the camera's view. A VLP-16 (+-15 deg)
    covers the middle rows of the +-22.5 deg band (more towards the image's sides, where a
    pinhole row spans lower elevations), an HDL-64E (+2 / -24.8 deg) the lower half."""
    unit, _ = _unit_rays(camera, frame, yaw_deg)
    el = np.arctan2(unit[:, 2], np.hypot(unit[:, 0], unit[:, 1]))
    inside = (el <= np.radians(lidar.fov_up_deg)) & (el >= np.radians(lidar.fov_down_deg))
    return inside.reshape(frame.height * _SUPERSAMPLE, frame.width * _SUPERSAMPLE)


def disparity_input(disparity: np.ndarray, camera: CameraModel, frame: InputFrame,
                    depth: DepthConfig | None = None, lidar: LidarModel | None = None
                    ) -> np.ndarray:
    """A camera's unscaled disparity (any resolution) to the network input.

    Cut the band's rows (zero-padded where the band leaves the image), resize averaging only
    valid pixels, keep what ``lidar`` covers (:func:`coverage`; all of it when ``None``),
    normalise by the median (scale-free, :func:`~lc2_core.depth.normalised_disparity`).
    Both branches then see the same pixels: a camera image shows the sky rows an HDL-64E
    never sees, and a descriptor of them could not meet the scan's. A ``lidar`` frame
    (version-1 models) keeps its ``disparity_rows`` instead.

    Raises:
        ProjectionError: not a 2-D image.
    """
    img = np.asarray(disparity, dtype=np.float32)
    if img.ndim != 2:
        raise ProjectionError(f"disparity must be an (H, W) image, got shape {img.shape}")
    img = np.where(np.isfinite(img) & (img > 0), img, np.float32(0))
    if frame.kind == "lidar":
        t = round(frame.disparity_rows[0] * img.shape[0])
        b = max(t + 1, round(frame.disparity_rows[1] * img.shape[0]))
        small = resize_masked(img[t:b], frame.height, frame.width)
        return normalised_disparity(small, depth, already_inverse=True)
    top, bottom = frame.band_rows(camera, img.shape[0])
    t, b = round(top), max(round(top) + 1, round(bottom))
    band = np.zeros((b - t, img.shape[1]), dtype=np.float32)
    lo, hi = max(t, 0), min(b, img.shape[0])
    if hi > lo:
        band[lo - t:hi - t] = img[lo:hi]
    small = resize_masked(band, frame.height, frame.width)
    if lidar is not None:
        small = np.where(coverage(lidar, camera, frame), small, np.float32(0))
    return normalised_disparity(small, depth, already_inverse=True)


def view_rays(camera: CameraModel, frame: InputFrame, yaw_deg: float = 0.0,
              supersample: int = 1) -> np.ndarray:
    """(h*s, w*s, 3) rays, in the LiDAR frame, through the input grid's pixel centres for
    the camera turned by ``yaw_deg`` (CCW, about its own vertical axis) -- the view a range
    crop at that yaw offset shows. Each ray has optical z 1 in the turned camera (a pinhole
    ray ``(x, y, 1)``), so its length is the range per metre of z-depth."""
    h, w = frame.height * supersample, frame.width * supersample
    k = camera.K
    x = ((np.arange(w) + 0.5) / w * camera.width - k[0, 2]) / k[0, 0]
    top, bottom = np.tan(np.radians(frame.band_deg))
    y = -(top - (np.arange(h) + 0.5) / h * (top - bottom))  # optical y points down
    psi = np.radians(yaw_deg)
    # turning left by psi about the optical -y axis
    rot = np.array([[np.cos(psi), 0.0, -np.sin(psi)], [0.0, 1.0, 0.0],
                    [np.sin(psi), 0.0, np.cos(psi)]])
    opt = np.stack(np.broadcast_arrays(x[None, :], y[:, None], np.ones((1, 1))), axis=-1)
    return (opt @ rot.T) @ np.asarray(camera.T_lidar_camera)[:3, :3].T


@lru_cache(maxsize=256)
def _cached_rays(k: bytes, t: bytes, width: int, frame: InputFrame, yaw_deg: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    cam = CameraModel(width, 0, np.frombuffer(k).reshape(3, 3),
                      np.frombuffer(t).reshape(4, 4), 0.0)
    rays = view_rays(cam, frame, yaw_deg, _SUPERSAMPLE).reshape(-1, 3)
    norm = np.linalg.norm(rays, axis=1)
    unit = (rays / norm[:, None]).astype(np.float32)
    unit.flags.writeable = False
    zscale = (1.0 / norm).astype(np.float32)
    zscale.flags.writeable = False
    return unit, zscale


def _unit_rays(camera: CameraModel, frame: InputFrame, yaw_deg: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) unit rays of :func:`view_rays` (supersampled) and (N,) the optical-z depth per
    metre along each, cached per camera, frame and yaw."""
    return _cached_rays(np.asarray(camera.K, np.float64).tobytes(),
                        np.asarray(camera.T_lidar_camera, np.float64).tobytes(),
                        int(camera.width), frame, round(float(yaw_deg), 6))


def _lookup(range_image: np.ndarray, row_el: np.ndarray, lidar_fov: tuple[float, float],
            dirs: np.ndarray) -> np.ndarray:
    """Range of the scan along LiDAR-frame directions ``dirs`` (N, 3), float32 (N,):
    bilinear between the 2 x 2 neighbouring pixels when their ranges agree (one surface),
    else the nearest valid one; 0 outside the LiDAR's vertical FoV ``lidar_fov`` (top,
    bottom, radians) or where less than half the bilinear footprint returned (a surface
    does not grow into the sky by a whole beam gap)."""
    h, w = range_image.shape
    flat = range_image.ravel()
    x, y, z = dirs[:, 0], dirs[:, 1], dirs[:, 2]
    el = np.arctan2(z, np.hypot(x, y))
    az = np.arctan2(y, x)
    inside = (el <= lidar_fov[0]) & (el >= lidar_fov[1])
    # fractional row (rows are ordered by descending elevation) and column (pixel centres,
    # u = W/2 (1 - az / pi))
    fr = np.interp(el, row_el[::-1], np.arange(h - 1, -1, -1, dtype=np.float64))
    fc = w / 2 * (1 - az / np.pi) - 0.5
    r0 = np.minimum(fr.astype(np.int64), h - 1)
    r1 = np.minimum(r0 + 1, h - 1)
    c0 = np.floor(fc).astype(np.int64)
    wr = (fr - r0).astype(np.float32)
    wc = (fc - c0).astype(np.float32)
    c0 %= w
    c1 = (c0 + 1) % w
    vals = (flat[r0 * w + c0], flat[r0 * w + c1], flat[r1 * w + c0], flat[r1 * w + c1])
    wts = ((1 - wr) * (1 - wc), (1 - wr) * wc, wr * (1 - wc), wr * wc)
    num = np.zeros(x.shape, np.float32)
    den = np.zeros(x.shape, np.float32)
    lo = np.full(x.shape, np.inf, np.float32)
    hi = np.zeros(x.shape, np.float32)
    best_w = np.full(x.shape, -1.0, np.float32)
    nearest = np.zeros(x.shape, np.float32)
    for v, wt in zip(vals, wts, strict=True):
        ok = v > 0
        wt = np.where(ok, wt, np.float32(0))
        num += wt * v
        den += wt
        lo = np.where(ok, np.minimum(lo, v), lo)
        hi = np.maximum(hi, v)
        better = wt > best_w
        nearest = np.where(better, v, nearest)
        best_w = np.where(better, wt, best_w)
    blend = num / np.maximum(den, np.float32(1e-12))
    out = np.where(hi <= lo * np.float32(1 + _SAME_SURFACE), blend, nearest)
    return np.where(inside & (den >= 0.5), out, np.float32(0))


def _lidar_frame_inputs(rng: np.ndarray, camera: CameraModel, frame: InputFrame,
                        yaws_deg: np.ndarray | list[float], depth: DepthConfig | None
                        ) -> np.ndarray:
    """Version-1 inputs: the panorama's columns in the camera's horizontal FoV at its yaw
    plus each offset, every row of the LiDAR, resized without blending holes."""
    yaw0 = camera_yaw_deg(camera)
    img = np.where(np.isfinite(rng), rng, np.float32(0))
    crops = [resize_masked(crop_fov(img, camera.hfov_deg, yaw0 + float(yaw)), frame.height,
                           frame.width) for yaw in np.asarray(yaws_deg, dtype=np.float64).ravel()]
    return normalised_disparity(np.stack(crops), depth)


def range_inputs(range_image: np.ndarray, lidar: LidarModel, camera: CameraModel,
                 frame: InputFrame, yaws_deg: np.ndarray | list[float],
                 depth: DepthConfig | None = None) -> np.ndarray:
    """Network inputs of one LiDAR range image for the camera turned by each of ``yaws_deg``.

    Args:
        range_image: (H, W) range in metres, 0 = no return, in the projection convention
            of :mod:`lc2_core.projection` for ``lidar`` (rows = its beams, or ``H`` uniform
            rows over its FoV); ranges beyond ``lidar.max_range_m`` count as no return.
        lidar: the sensor that made it.
        camera: the camera (intrinsics, ``T_lidar_camera``) whose view is rendered.
        frame: the input grid.
        yaws_deg: crop yaw offsets from the camera's heading, degrees CCW.
        depth: depth limits and clip of the normalised disparity domain.

    Returns:
        (C, h, w) float32 network inputs, 0 where the LiDAR does not see.

    Raises:
        ProjectionError: not a 2-D image.
    """
    rng = np.asarray(range_image, dtype=np.float32)
    if rng.ndim != 2:
        raise ProjectionError(f"range image must be H x W, got shape {rng.shape}")
    if frame.kind == "lidar":
        return _lidar_frame_inputs(rng, camera, frame, yaws_deg, depth)
    # returns beyond the sensor's range are not measurements (and keep 3e38 payloads out
    # of the arithmetic)
    rng = np.where(np.isfinite(rng) & (rng > 0) & (rng <= lidar.max_range_m), rng,
                   np.float32(0))
    row_el = row_elevations(lidar, rng.shape[0])
    fov = (np.radians(lidar.fov_up_deg), np.radians(lidar.fov_down_deg))
    centre = np.asarray(camera.T_lidar_camera, dtype=np.float32)[:3, 3]
    yaws = np.asarray(yaws_deg, dtype=np.float64).ravel()
    # every view's rays in one batch: the lookups cost per call, not per ray, at this size
    rays = [_unit_rays(camera, frame, float(yaw)) for yaw in yaws]
    unit = np.concatenate([r[0] for r in rays])
    zscale = np.concatenate([r[1] for r in rays])
    dist = _lookup(rng, row_el, fov, unit)  # first guess: the LiDAR sits at the centre
    for _ in range(_PARALLAX_STEPS):
        point = centre + dist[:, None] * unit
        # a ray with no return stays without: its "point" is the camera centre itself, whose
        # direction from the LiDAR (down, for a camera mounted below it) a wide-FoV LiDAR
        # sees, and the sky would take the ground's range
        seen = np.where(dist > 0, _lookup(rng, row_el, fov, point), np.float32(0))
        # the returned surface point, projected back onto the camera ray
        norm = np.maximum(np.linalg.norm(point, axis=1), np.float32(1e-6))
        hit = (seen / norm)[:, None] * point
        dist = np.maximum(((hit - centre) * unit).sum(axis=1), np.float32(0))
    h, w = frame.height * _SUPERSAMPLE, frame.width * _SUPERSAMPLE
    zdepth = (dist * zscale).reshape(yaws.size, h, w)
    out = [resize_masked(z, frame.height, frame.width) for z in zdepth]
    return normalised_disparity(np.stack(out), depth)

"""The shared 2.5-D domain: depth to normalised disparity, for both modalities.

Convention (one for range images and camera images alike):

1. depth -> inverse depth ``1 / d`` (near is large); pixels with no depth, or depth outside
   ``[min_depth, max_depth]``, are invalid and hold 0.
2. Divide by the median inverse depth of the valid pixels. A monocular estimate only knows
   depth up to an unknown scale, and this makes the image scale-free: multiplying all depths
   of an image by any constant leaves the result unchanged. A LiDAR range image gets the
   same treatment, so the two look alike.
3. Clip at ``clip`` (default 4, i.e. four times nearer than the median) and divide by it, so
   valid values lie in (0, 1] and invalid are exactly 0.

Camera depth is z-depth along the optical axis while LiDAR gives range along the ray;
:func:`zdepth_to_range` converts a pinhole z-depth map to ray range first, so the two agree
on the same surface.
"""

from __future__ import annotations

import cv2
import numpy as np

from lc2_core.config import DepthConfig
from lc2_core.errors import ProjectionError

__all__ = [
    "normalised_disparity",
    "pinhole_intrinsics",
    "resize_masked",
    "zdepth_to_range",
]


def normalised_disparity(depth: np.ndarray, cfg: DepthConfig | None = None,
                         *, already_inverse: bool = False) -> np.ndarray:
    """Depth (or unscaled disparity) image to the normalised disparity domain.

    Args:
        depth: (..., H, W) depth in any unit (0, NaN or inf = invalid). With
            ``already_inverse`` it is an (unscaled) disparity instead, e.g. a monocular
            network's output.
        cfg: depth limits and clip; defaults when ``None``. The limits only apply to metric
            depth, not to ``already_inverse`` input (its scale is unknown).

    Returns:
        float32 array of the same shape, in [0, 1], 0 = invalid. Each leading index (image)
        is normalised by its own median.
    """
    cfg = cfg or DepthConfig()
    d = np.asarray(depth, dtype=np.float32)
    if d.ndim < 2:
        raise ProjectionError(f"expected an image (..., H, W), got shape {d.shape}")
    with np.errstate(divide="ignore", invalid="ignore"):
        if already_inverse:
            inv = np.where(np.isfinite(d) & (d > 0), d, np.float32(0))
        else:
            ok = np.isfinite(d) & (d >= cfg.min_depth_m) & (d <= cfg.max_depth_m)
            inv = np.where(ok, np.float32(1.0) / np.where(ok, d, 1), np.float32(0))
    flat = inv.reshape(-1, *inv.shape[-2:])
    out = np.zeros_like(flat)
    clip = np.float32(cfg.clip)
    for i, img in enumerate(flat):
        valid = img > 0
        if not valid.any():
            continue
        med = np.median(img[valid])
        out[i] = np.where(valid, np.minimum(img / med, clip) / clip, np.float32(0))
    return out.reshape(inv.shape)


def pinhole_intrinsics(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """3 x 3 intrinsics of a square-pixel pinhole camera centred on the image."""
    fx = width / 2 / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[fx, 0, width / 2], [0, fx, height / 2], [0, 0, 1]], dtype=np.float64)


def zdepth_to_range(zdepth: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Pinhole z-depth (H, W) to range along each pixel's ray (same units; 0 stays 0)."""
    h, w = zdepth.shape[-2:]
    k = np.asarray(intrinsics, dtype=np.float64)
    uu = (np.arange(w) + 0.5 - k[0, 2]) / k[0, 0]
    vv = (np.arange(h) + 0.5 - k[1, 2]) / k[1, 1]
    scale = np.sqrt(1 + uu[None, :] ** 2 + vv[:, None] ** 2).astype(np.float32)
    return np.asarray(zdepth, dtype=np.float32) * scale


def resize_masked(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize an image where 0 means invalid, averaging only valid pixels.

    Plain interpolation would blend valid values with the zeros of missing returns and
    invent depth at every hole's edge; here each output pixel is the mean of the valid input
    pixels under it (area resampling), and 0 where there are none.
    """
    img = np.asarray(image, dtype=np.float32)
    if img.ndim != 2:
        raise ProjectionError(f"resize_masked expects a 2-D image, got shape {img.shape}")
    if img.shape == (height, width):
        return img.copy()
    mask = (img > 0).astype(np.float32)
    interp = cv2.INTER_AREA if (height <= img.shape[0] and width <= img.shape[1]) \
        else cv2.INTER_LINEAR
    num = cv2.resize(img * mask, (width, height), interpolation=interp)
    den = cv2.resize(mask, (width, height), interpolation=interp)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(den > 1e-3, num / np.maximum(den, 1e-6), 0.0)
    return out.astype(np.float32)

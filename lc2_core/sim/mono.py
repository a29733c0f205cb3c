"""A monocular-depth error model: ground-truth depth -> what a network would estimate.

The database stores disparity from a monocular network, not ground truth. This model turns
the ray-cast z-depth into such an estimate, in log-depth, with the failure modes such
networks show (Monodepth2 / ManyDepth on KITTI: AbsRel 0.115 / 0.098 after per-image median
scaling):

1. thin structures (poles, lamp arms, thin trunks) vanish into the background (a grey
   closing that removes anything narrower than ``thin_structure`` of the width);
2. depth edges move (a smooth random displacement field) and blur (Gaussian in log depth;
   sky blends towards the far limit);
3. depth is compressed (``depth^(1-g)``: far things look nearer) and warped by a smooth
   low-frequency field (a tilted ground, a bulging wall);
4. pixel noise, spatially correlated over a few pixels;
5. at night: more of all of the above, extra noise far away (unlit) and dark blobs where
   the network gives nothing (invalid);
6. an unknown global scale per image, ``exp(U(-r, r))``.

Disparity is ``1 / depth_estimate`` (arbitrary units); sky and dropouts are 0. Measured by
the tests: day AbsRel ~0.1 and delta < 1.25 ~0.9 after median scaling, night AbsRel >= 0.2.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from lc2_core.config import SimMonoConfig

__all__ = ["DepthMetrics", "depth_metrics", "monocular_disparity"]


def _smooth_field(rng: np.random.Generator, h: int, w: int, cells: tuple[int, int]
                  ) -> np.ndarray:
    """A smooth random field of unit-ish amplitude: a coarse grid, bicubic upsampled."""
    coarse = rng.standard_normal(cells).astype(np.float32)
    return cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)


def monocular_disparity(depth: np.ndarray, night: bool, cfg: SimMonoConfig,
                        rng: np.random.Generator, max_depth: float = 150.0
                        ) -> tuple[np.ndarray, float]:
    """The monocular estimate of one ground-truth z-depth image.

    Args:
        depth: (h, w) float z-depth, metres; 0 = sky.
        night: use the degraded night model.
        cfg: the model's parameters.
        rng: the image's random source.
        max_depth: depth the sky blends towards at its edges.

    Returns:
        ``(disparity (h, w) float32, 0 = invalid; scale)`` where ``scale`` is the unknown
        global factor applied to the estimated depth.
    """
    d = np.asarray(depth, dtype=np.float32)
    h, w = d.shape
    sky = ~(d > 0)
    far = np.float32(max_depth)
    filled = np.where(sky, far, d)
    # 1. thin structures vanish: a horizontal closing (dilate then erode) of depth
    k = round(cfg.thin_structure * w)
    if k >= 2:
        ker = np.ones((1, k + 1), np.uint8)
        filled = cv2.morphologyEx(filled, cv2.MORPH_CLOSE, ker)
    log_d = np.log(np.maximum(filled, np.float32(0.1)))
    # 2. displaced edges: a smooth displacement field, nearest-neighbour resampling
    amp = cfg.edge_shift * w * (2.0 if night else 1.0)
    if amp > 0:
        gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        fx = gx + amp * _smooth_field(rng, h, w, (4, 6))
        fy = gy + amp * _smooth_field(rng, h, w, (4, 6))
        log_d = cv2.remap(log_d, fx, fy, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
        sky = cv2.remap(sky.astype(np.uint8), fx, fy, cv2.INTER_NEAREST,
                        borderMode=cv2.BORDER_REPLICATE).astype(bool)
    # ... and blurred edges
    sigma = (cfg.night_blur if night else cfg.day_blur) * w
    if sigma > 0.3:
        log_d = cv2.GaussianBlur(log_d, (0, 0), sigma)
    # 3. compression and smooth low-frequency distortion
    gamma = rng.uniform(0.0, cfg.night_gamma if night else cfg.day_gamma)
    log_d = log_d * np.float32(1.0 - gamma)
    dist = cfg.night_distortion if night else cfg.day_distortion
    ramp = np.linspace(-1, 1, h, dtype=np.float32)[:, None] * np.float32(rng.normal(0, 0.5))
    log_d = log_d + np.float32(dist) * (_smooth_field(rng, h, w, (3, 4)) + ramp)
    # 4. pixel noise, correlated over ~2 px
    noise = cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), 1.0) * 2.0
    log_d = log_d + np.float32(cfg.night_noise if night else cfg.day_noise) * noise
    valid = ~sky
    if night:
        # 5. unlit distance is noisier; dark blobs give nothing
        depth_far = np.exp(log_d) / np.float32(50.0)
        extra = rng.standard_normal((h, w)).astype(np.float32)
        log_d = log_d + np.float32(cfg.night_far_noise) * np.minimum(depth_far, 2.0) * extra
        if cfg.night_dropout > 0:
            blob = _smooth_field(rng, h, w, (6, 8))
            thr = np.quantile(blob, 1.0 - cfg.night_dropout)
            valid &= blob < thr
    # 6. unknown global scale
    scale = float(np.exp(rng.uniform(-cfg.scale_log_range, cfg.scale_log_range)))
    log_d = log_d + np.float32(np.log(scale))
    disp = np.where(valid, np.exp(-log_d), np.float32(0.0)).astype(np.float32)
    return disp, scale


@dataclass(frozen=True)
class DepthMetrics:
    """Standard monocular-depth metrics after per-image median scaling (Eigen et al.)."""

    abs_rel: float
    sq_rel: float
    rmse: float
    delta1: float
    scale: float


def depth_metrics(disparity: np.ndarray, depth_gt: np.ndarray, min_depth: float = 0.5,
                  max_depth: float = 80.0) -> DepthMetrics:
    """Compare a disparity estimate with ground-truth depth on pixels valid in both and
    within ``[min_depth, max_depth]``, after median scaling; ``scale`` is the median ratio
    (gt / estimate) that scaling applied (1 = the estimate had the right scale).
    """
    gt = np.asarray(depth_gt, dtype=np.float64)
    disp = np.asarray(disparity, dtype=np.float64)
    ok = (gt >= min_depth) & (gt <= max_depth) & (disp > 0)
    if not ok.any():
        return DepthMetrics(float("nan"), float("nan"), float("nan"), float("nan"),
                            float("nan"))
    pred = 1.0 / disp[ok]
    g = gt[ok]
    ratio = float(np.median(g) / np.median(pred))
    pred = np.clip(pred * ratio, min_depth, max_depth)
    thresh = np.maximum(g / pred, pred / g)
    return DepthMetrics(float(np.mean(np.abs(g - pred) / g)), float(np.mean((g - pred) ** 2 / g)),
                        float(np.sqrt(np.mean((g - pred) ** 2))), float(np.mean(thresh < 1.25)),
                        ratio)

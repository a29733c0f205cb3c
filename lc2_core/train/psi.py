"""Degree of similarity psi between two sensor views, from ground-truth poses.

Each view's *interest area* is the circular sector a sensor covers on the ground plane: its
horizontal FoV around its heading, out to a maximum effective range (the paper's FoV and
maximum range; a 360 deg LiDAR panorama is a disc). ``psi`` is the intersection over union
of the two areas: 1 for co-located, co-oriented sensors with the same FoV and range, 0 for
disjoint views. Areas are integrated on a fixed, deterministic polar grid of sample points
(equal-area cells), from both sides, so ``psi(a, b) == psi(b, a)``.
"""

from __future__ import annotations

import numpy as np

from lc2_core.model.errors import TrainError

__all__ = ["psi_matrix", "sector_samples"]


def sector_samples(hfov_deg: float, range_m: float, radial: int = 12,
                   angular: int = 24) -> np.ndarray:
    """(radial * angular, 2) points at the centres of equal-area cells of a sector.

    The sector faces +x, spans ``hfov_deg`` and reaches ``range_m``.
    """
    if not 0 < hfov_deg <= 360 or range_m <= 0:
        raise TrainError(f"sector needs 0 < hfov <= 360 and range > 0, got {hfov_deg}, "
                         f"{range_m}")
    r = range_m * np.sqrt((np.arange(radial) + 0.5) / radial)
    half = np.radians(hfov_deg) / 2
    th = -half + (np.arange(angular) + 0.5) * (2 * half / angular)
    rr, tt = np.meshgrid(r, th, indexing="ij")
    return np.stack([rr * np.cos(tt), rr * np.sin(tt)], -1).reshape(-1, 2)


def _inside(points: np.ndarray, pos: np.ndarray, yaw: np.ndarray, hfov_deg: np.ndarray,
            range_m: float) -> np.ndarray:
    """points (A, B, S, 2) against sectors (pos (B, 2), yaw (B,), hfov (B,)) -> bool."""
    d = points - pos[None, :, None, :]
    dist2 = (d * d).sum(-1)
    ang = np.arctan2(d[..., 1], d[..., 0]) - yaw[None, :, None]
    ang = (ang + np.pi) % (2 * np.pi) - np.pi
    half = np.radians(hfov_deg)[None, :, None] / 2
    return (dist2 <= range_m * range_m) & ((np.abs(ang) <= half) | (half >= np.pi))


def _covered(pos_a: np.ndarray, yaw_a: np.ndarray, hfov_a: np.ndarray, pos_b: np.ndarray,
             yaw_b: np.ndarray, hfov_b: np.ndarray, range_m: float) -> np.ndarray:
    """Fraction of each sector a lying inside each sector b: (A, B)."""
    out = np.empty((pos_a.shape[0], pos_b.shape[0]))
    for fov in np.unique(hfov_a):
        rows = np.flatnonzero(hfov_a == fov)
        local = sector_samples(float(fov), range_m)  # (S, 2)
        c, s = np.cos(yaw_a[rows]), np.sin(yaw_a[rows])
        world = np.stack([local[None, :, 0] * c[:, None] - local[None, :, 1] * s[:, None],
                          local[None, :, 0] * s[:, None] + local[None, :, 1] * c[:, None]], -1)
        world = world + pos_a[rows, None, :]  # (A', S, 2)
        pts = np.broadcast_to(world[:, None], (rows.size, pos_b.shape[0], *world.shape[1:]))
        out[rows] = _inside(pts, pos_b, yaw_b, hfov_b, range_m).mean(-1)
    return out


def psi_matrix(pos_a: np.ndarray, yaw_a: np.ndarray, pos_b: np.ndarray, yaw_b: np.ndarray,
               hfov_a_deg: float | np.ndarray, hfov_b_deg: float | np.ndarray,
               range_m: float) -> np.ndarray:
    """psi (interest-area IoU) of every view in a against every view in b.

    Args:
        pos_a, pos_b: (A, 2+) / (B, 2+) sensor positions in the map (x, y used).
        yaw_a, yaw_b: (A,) / (B,) headings of the view centres, radians (map frame, CCW).
        hfov_a_deg, hfov_b_deg: horizontal FoVs, degrees (scalar or per view; 360 = disc).
        range_m: maximum effective range of the interest areas.

    Returns:
        (A, B) float64 in [0, 1].

    Raises:
        TrainError: inconsistent shapes or a bad FoV / range.
    """
    pa = np.asarray(pos_a, dtype=np.float64).reshape(len(yaw_a), -1)[:, :2]
    pb = np.asarray(pos_b, dtype=np.float64).reshape(len(yaw_b), -1)[:, :2]
    ya = np.asarray(yaw_a, dtype=np.float64).ravel()
    yb = np.asarray(yaw_b, dtype=np.float64).ravel()
    fa = np.broadcast_to(np.asarray(hfov_a_deg, dtype=np.float64), ya.shape).copy()
    fb = np.broadcast_to(np.asarray(hfov_b_deg, dtype=np.float64), yb.shape).copy()
    if range_m <= 0:
        raise TrainError(f"range_m must be > 0, got {range_m}")
    area_a = np.radians(fa) / 2 * range_m**2
    area_b = np.radians(fb) / 2 * range_m**2
    inter_ab = _covered(pa, ya, fa, pb, yb, fb, range_m) * area_a[:, None]
    inter_ba = _covered(pb, yb, fb, pa, ya, fa, range_m).T * area_b[None, :]
    inter = 0.5 * (inter_ab + inter_ba)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.clip(inter / union, 0.0, 1.0)

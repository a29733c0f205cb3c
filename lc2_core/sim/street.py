"""A straight street as a raw point cloud: box buildings on both sides, optional poles and
the ground, for feeding the nodes scans without the town and ray caster (node tests and the
node benchmark)."""

from __future__ import annotations

import numpy as np

__all__ = ["street_points"]


def street_points(length: float, seed: int = 0, poles: bool = False,
                  ground_points: int = 60000) -> np.ndarray:
    """(N, 3) float32 points of a road along +x from 0 to ``length`` (m).

    Buildings (2-7 x 2-6 m, 2-12 m tall) stand every 3-6 m, 7-14 m either side of the road
    axis, sampled on their four walls at ~40 points per m^2; with ``poles``, a 0.2 m pole
    of 6 m stands at every other step 5-7 m off the axis. The ground is ``ground_points``
    uniform points over the street's extent (z = 0).
    """
    rng = np.random.default_rng(seed)
    parts, s = [], 0.0
    while s < length:
        for side in (-1, 1):
            w, d, h = rng.uniform(2, 7), rng.uniform(2, 6), rng.uniform(2, 12)
            cx, cy = s + rng.uniform(-1, 1), side * rng.uniform(7, 14)
            n = int(40 * (w * h + d * h))
            u, v, f = rng.random(n), rng.random(n) * h, rng.integers(0, 4, n)
            x = np.where(f < 2, cx - w / 2 + u * w, np.where(f == 2, cx - w / 2, cx + w / 2))
            y = np.where(f < 2, np.where(f == 0, cy - d / 2, cy + d / 2), cy - d / 2 + u * d)
            parts.append(np.stack([x, y, v], 1))
        if poles and rng.random() < 0.5:
            px, py = s + rng.uniform(0, 3), rng.choice([-1, 1]) * rng.uniform(5, 7)
            a, z = rng.random(300) * 2 * np.pi, rng.random(300) * 6
            parts.append(np.stack([px + 0.2 * np.cos(a), py + 0.2 * np.sin(a), z], 1))
        s += rng.uniform(3, 6)
    ground = np.stack([rng.uniform(-10, length + 10, ground_points),
                       rng.uniform(-15, 15, ground_points), np.zeros(ground_points)], 1)
    return np.concatenate([*parts, ground]).astype(np.float32)

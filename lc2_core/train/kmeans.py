"""Seeded k-means on local features (the NetVLAD initialisation of phase 2)."""

from __future__ import annotations

import numpy as np
import torch

from lc2_core.model.errors import TrainError

__all__ = ["kmeans"]


def kmeans(x: np.ndarray, k: int, iters: int = 25, seed: int = 0) -> np.ndarray:
    """Lloyd's k-means with k-means++ seeding; empty clusters are re-seeded.

    Args:
        x: (n, d) float32 samples, n >= k.
        k: clusters.
        iters: Lloyd iterations.
        seed: seeds the k-means++ draws (same seed, same centroids).

    Returns:
        (k, d) float32 centroids.

    Raises:
        TrainError: fewer samples than clusters.
    """
    data = torch.as_tensor(np.asarray(x, dtype=np.float32))
    n = data.shape[0]
    if n < k:
        raise TrainError(f"k-means needs at least {k} samples, got {n}")
    rng = np.random.default_rng(seed)
    centres = [int(rng.integers(n))]
    d2 = ((data - data[centres[0]]) ** 2).sum(1)
    for _ in range(1, k):
        p = d2.numpy().astype(np.float64)
        total = p.sum()
        nxt = int(rng.choice(n, p=p / total)) if total > 0 else int(rng.integers(n))
        centres.append(nxt)
        d2 = torch.minimum(d2, ((data - data[nxt]) ** 2).sum(1))
    c = data[centres].clone()
    for _ in range(iters):
        dist = torch.cdist(data, c)
        lab = dist.argmin(1)
        counts = torch.bincount(lab, minlength=k)
        sums = torch.zeros_like(c).index_add_(0, lab, data)
        empty = counts == 0
        c = torch.where(empty[:, None], c, sums / counts.clamp(min=1)[:, None].float())
        if empty.any():
            far = dist.min(1).values.argsort(descending=True)[: int(empty.sum())]
            c[empty] = data[far]
    return c.numpy()

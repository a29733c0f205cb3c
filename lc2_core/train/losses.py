"""The two training losses (paper section III-C).

* Phase 1, contrastive with the degree of similarity ``psi`` (eq. 3 of the paper)::

      L = psi * d^2 + (1 - psi) * max(tau - d, 0)^2

  over every pair of a batch (same- and cross-modality), ``d`` the L2 distance of their
  descriptors; averaged over the pairs that are counted.
* Phase 2, the triplet margin loss ``max(d(q, p) - d(q, n) + m, 0)``, averaged over every
  (query, negative) of the batch (a panoramic query may bring a different crop per negative).
"""

from __future__ import annotations

import torch

__all__ = ["contrastive_loss", "pairwise_distance", "triplet_loss"]


def pairwise_distance(a: torch.Tensor, b: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """(N, D), (M, D) -> (N, M) L2 distances, differentiable at 0."""
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    return torch.sqrt(d2.clamp(min=0.0) + eps)


def contrastive_loss(desc: torch.Tensor, psi: torch.Tensor, tau: float,
                     mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean of ``psi d^2 + (1 - psi) max(tau - d, 0)^2`` over the pairs i < j of a batch.

    Args:
        desc: (B, D) descriptors.
        psi: (B, B) similarity in [0, 1] (symmetric).
        tau: margin.
        mask: optional (B, B) bool of the pairs to count (its upper triangle is used).
    """
    d = pairwise_distance(desc, desc)
    loss = psi * d * d + (1.0 - psi) * torch.clamp(tau - d, min=0.0) ** 2
    keep = torch.triu(torch.ones_like(psi, dtype=torch.bool), diagonal=1)
    if mask is not None:
        keep = keep & mask
    return loss[keep].mean()


def triplet_loss(query: torch.Tensor, positive: torch.Tensor, negatives: torch.Tensor,
                 margin: float, query_neg: torch.Tensor | None = None,
                 eps: float = 1e-12) -> torch.Tensor:
    """Mean of ``max(d(q, p) - d(q', n) + margin, 0)`` over queries and their negatives.

    Args:
        query: (B, D); positive: (B, D); negatives: (B, K, D).
        margin: the margin m.
        query_neg: optional (B, K, D) query descriptors to compare with each negative (a
            LiDAR query is a panorama: each negative meets the query crop that matches it
            best); default ``query`` for every negative.
    """
    qn = query[:, None] if query_neg is None else query_neg
    dp = torch.sqrt(((query - positive) ** 2).sum(-1) + eps)  # (B,)
    dn = torch.sqrt(((qn - negatives) ** 2).sum(-1) + eps)  # (B, K)
    return torch.clamp(dp[:, None] - dn + margin, min=0.0).mean()

"""psi from poses, and the two losses against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lc2_core.train.losses import contrastive_loss, triplet_loss
from lc2_core.train.psi import psi_matrix


def test_psi_one_for_co_located_co_oriented_zero_for_disjoint() -> None:
    pos = np.array([[0.0, 0.0], [0.0, 0.0], [200.0, 0.0], [0.0, 0.0]])
    yaw = np.array([0.3, 0.3, 0.3, 0.3 + np.pi])  # the last looks the other way
    psi = psi_matrix(pos, yaw, pos, yaw, 90.0, 90.0, 30.0)
    assert psi[0, 1] == pytest.approx(1.0)
    assert psi[0, 2] == 0.0  # far away
    assert psi[0, 3] == 0.0  # back to back: the sectors only touch at the apex
    np.testing.assert_allclose(psi, psi.T, atol=1e-12)
    np.testing.assert_allclose(np.diag(psi), 1.0)


def test_psi_partial_overlap_is_between_and_decreases_with_distance() -> None:
    a = psi_matrix([[0.0, 0.0]], [0.0], [[2.0, 0.0], [8.0, 0.0], [16.0, 0.0]], [0.0] * 3,
                   90.0, 90.0, 30.0)[0]
    assert 1.0 > a[0] > a[1] > a[2] > 0.0
    # a 90 deg sector inside a co-centred 360 deg disc of the same range: IoU = 1/4
    disc = psi_matrix([[0.0, 0.0]], [0.0], [[0.0, 0.0]], [1.0], 360.0, 90.0, 30.0)
    assert disc[0, 0] == pytest.approx(0.25, abs=0.02)
    # two 90 deg crops 45 deg apart: overlap 45/135 = 1/3
    half = psi_matrix([[0.0, 0.0]], [0.0], [[0.0, 0.0]], [np.pi / 4], 90.0, 90.0, 30.0)
    assert half[0, 0] == pytest.approx(1 / 3, abs=0.03)


def test_contrastive_loss_matches_hand_computation() -> None:
    desc = torch.tensor([[0.0, 0.0], [0.3, 0.4], [0.0, 1.0]])
    psi = torch.tensor([[1.0, 0.8, 0.0], [0.8, 1.0, 0.5], [0.0, 0.5, 1.0]])
    tau = 0.9
    d01, d02, d12 = 0.5, 1.0, np.hypot(0.3, 0.6)
    pairs = [0.8 * d01**2 + 0.2 * max(tau - d01, 0) ** 2,
             0.0 * d02**2 + 1.0 * max(tau - d02, 0) ** 2,
             0.5 * d12**2 + 0.5 * max(tau - d12, 0) ** 2]
    got = float(contrastive_loss(desc, psi, tau))
    assert got == pytest.approx(np.mean(pairs), rel=1e-5)


def test_triplet_loss_matches_hand_computation() -> None:
    q = torch.tensor([[0.0, 0.0], [1.0, 0.0]])
    p = torch.tensor([[0.0, 0.3], [1.0, 0.1]])
    n = torch.tensor([[[0.0, 0.35], [2.0, 0.0]], [[1.0, 0.05], [1.0, 0.15]]])
    m = 0.1
    expect = np.mean([max(0.3 - 0.35 + m, 0), max(0.3 - 2.0 + m, 0),
                      max(0.1 - 0.05 + m, 0), max(0.1 - 0.15 + m, 0)])
    assert float(triplet_loss(q, p, n, m)) == pytest.approx(expect, rel=1e-5)

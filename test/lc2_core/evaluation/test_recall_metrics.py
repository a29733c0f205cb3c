"""Recall metrics on a hand-made example, and the Scan Context baseline."""

from __future__ import annotations

import numpy as np
import pytest

from lc2_core.evaluation.recall import plot_curves, recall_from_distances, recall_metrics
from lc2_core.evaluation.scancontext import scan_context, scan_context_distances
from lc2_core.model import EvaluationError
from lc2_core.sensors import LidarModel

# database of 4 places on a line, 100 m apart; 5 queries
DB = np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0], [300.0, 0.0]])
Q = np.array([[1.0, 0.0], [102.0, 0.0], [199.0, 0.0], [305.0, 0.0], [1000.0, 0.0]])
# query-to-database descriptor distances, chosen by hand:
DIST = np.array([
    [0.1, 0.5, 0.6, 0.7],  # q0: right at rank 1
    [0.2, 0.9, 0.3, 0.4],  # q1: right (db1) only at rank 4
    [0.8, 0.7, 0.6, 0.5],  # q2: right (db2) at rank 2
    [0.4, 0.5, 0.6, 0.7],  # q3: right (db3) at rank 4
    [0.05, 0.5, 0.5, 0.5],  # q4: no database entry within any threshold
])


def test_recall_matches_hand_computation() -> None:
    res = recall_from_distances(DIST, DB, Q, threshold_m=10.0, max_n=4)
    assert (res.n_queries, res.n_with_gt, res.n_without_gt) == (5, 4, 1)
    np.testing.assert_allclose(res.recall_at_n, [1 / 4, 2 / 4, 2 / 4, 4 / 4])
    assert res.top1 == 0.25 and res.top5 == 1.0
    assert res.top1pct_n == 1 and res.top1pct == 0.25
    # PR: top-1 distances sorted: q4 0.05 (wrong), q0 0.1 (right), q1 0.2 (wrong),
    # q3 0.4 (wrong), q2 0.5 (wrong)
    np.testing.assert_allclose(res.precision, [0, 1 / 2, 1 / 3, 1 / 4, 1 / 5])
    np.testing.assert_allclose(res.recall, [0, 1 / 4, 1 / 4, 1 / 4, 1 / 4])
    assert res.average_precision == pytest.approx(0.25 * 0.5)


def test_threshold_changes_which_queries_count() -> None:
    res = recall_from_distances(DIST, DB, Q, threshold_m=3.0, max_n=4)
    # q3 (5 m away) loses its neighbour at 3 m
    assert (res.n_with_gt, res.n_without_gt) == (3, 2)
    np.testing.assert_allclose(res.recall_at_n, [1 / 3, 2 / 3, 2 / 3, 3 / 3])


def test_recall_from_descriptors_equals_distance_version() -> None:
    rng = np.random.default_rng(0)
    db = rng.standard_normal((4, 8)).astype(np.float32)
    q = db[[0, 1, 2, 3, 0]] + 0.01 * rng.standard_normal((5, 8)).astype(np.float32)
    res = recall_metrics(db, DB, q, Q, 10.0, max_n=4)
    assert res.top1 == 1.0 and res.n_without_gt == 1
    with pytest.raises(EvaluationError, match="do not match"):
        recall_metrics(db, DB, q[:, :4], Q, 10.0)


def test_plot_is_written(tmp_path) -> None:
    res = recall_from_distances(DIST, DB, Q, threshold_m=10.0, max_n=4)
    path = plot_curves({"3D-2D": res}, tmp_path / "p.png", "test")
    assert path.read_bytes()[:4] == b"\x89PNG"


def test_scan_context_is_rotation_invariant_and_tells_places_apart() -> None:
    lidar = LidarModel.from_table("t", np.linspace(10, -20, 16), 240, 80.0)
    rng = np.random.default_rng(1)
    a = rng.uniform(3, 60, (16, 240)).astype(np.float32)
    b = rng.uniform(3, 60, (16, 240)).astype(np.float32)
    rotated = np.roll(a, 40, axis=1)  # 60 deg of heading = 10 of 60 sectors
    sc = np.stack([scan_context(x, lidar) for x in (a, b, rotated)])
    assert sc.shape == (3, 20, 60) and sc.max() > 0
    d = scan_context_distances(sc, sc)
    assert d[0, 2] == pytest.approx(0.0, abs=1e-5)
    assert d[0, 1] > 0.05
    np.testing.assert_allclose(np.diag(d), 0.0, atol=1e-5)
    with pytest.raises(EvaluationError, match="does not fit"):
        scan_context(a[:8], lidar)

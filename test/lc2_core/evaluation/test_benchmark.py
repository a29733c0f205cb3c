"""Benchmark helpers: queries split by their direction against the database session."""

from __future__ import annotations

import numpy as np

from lc2_core.evaluation.benchmark import direction_masks
from lc2_core.train.data import Places


def _places(xy: list[tuple[float, float]], yaw_deg: list[float]) -> Places:
    n = len(xy)
    z = np.zeros(n)
    return Places(session=np.array(["s"] * n), image=np.arange(n), scan=np.arange(n),
                  cam_xy=np.asarray(xy, float), cam_yaw=z, lidar_xy=np.asarray(xy, float),
                  lidar_yaw=np.radians(yaw_deg), disparity_variants=np.zeros((n, 1, 2, 2)),
                  variants=np.zeros((n, 1, 1, 2, 2)), crop_yaw_deg=np.zeros(1),
                  camera_yaw_deg=0.0, hfov_deg=90.0)


def test_direction_masks_compare_with_the_nearest_database_place() -> None:
    # database: eastwards along y = 0, then northwards along x = 100
    db = _places([(0, 0), (50, 0), (100, 0), (100, 50)], [0, 0, 90, 90])
    q = _places([(48, 3), (52, -3), (101, 49), (99, 51), (2, 0)], [10, 175, 80, -100, -179])
    masks = direction_masks(q, db)
    np.testing.assert_array_equal(masks["same"], [True, False, True, False, False])
    np.testing.assert_array_equal(masks["opposite"], ~masks["same"])


def test_sequence_scenario_finds_the_places_that_one_view_confuses() -> None:
    """A street of 40 places 5 m apart, each night query at a place; every third query's own
    view looks more like another place of the street than like its own. Ranked with the
    queries behind it (odometry in another frame), every query whose place is among the
    10 candidates re-ranked finds it first."""
    from lc2_core.evaluation.benchmark import SequenceRanking, sequence_scenario
    from lc2_core.evaluation.recall import recall_from_distances
    from lc2_core.geometry import yaw_matrix
    from lc2_core.model.distances import crop_distances

    rng = np.random.default_rng(1)

    def unit(v: np.ndarray) -> np.ndarray:
        return (v / np.linalg.norm(v, axis=-1, keepdims=True)).astype(np.float32)

    n, d = 40, 16
    xy = np.stack([5.0 * np.arange(n), np.zeros(n)], 1)
    db = unit(rng.normal(size=(n, d)))
    ahead = db + 0.3 * rng.normal(size=(n, d)) / np.sqrt(d)
    confused = np.arange(n) % 3 == 2
    other = (np.arange(n) + 17) % n
    ahead[confused] = 0.45 * db[confused] + 0.55 * db[other[confused]]
    query = np.stack([unit(ahead), unit(rng.normal(size=(n, d)))], 1)  # (Q, 2 crops, D)
    shift = yaw_matrix(1.1, (40.0, -25.0, 0.0))
    odom = np.stack([shift @ yaw_matrix(0.0, (x, 0.0, 0.0)) for x in xy[:, 0]])
    single = recall_from_distances(crop_distances(query, db)[0], xy, xy, 2.0)
    seq = recall_from_distances(sequence_scenario(
        query, db, xy, np.zeros(n), odom, np.array([0.0, np.pi]),
        SequenceRanking(window_m=50.0, radius_m=3.0, candidates=10)), xy, xy, 2.0)
    assert single.top1 < 0.75 and seq.top1 == single.recall_at_n[9] > 0.95

"""Sequence re-ranking (lc2_core.database.sequence): a look-alike that wins a query's own
view loses to the right place once the queries behind it are scored too."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from lc2_core.config import Config
from lc2_core.database import DatabaseError, EncoderInfo, PartData, create_database
from lc2_core.database.search import SearchResult
from lc2_core.database.sequence import (
    Entries,
    PoseBuffer,
    SequenceHistory,
    rerank,
    sequence_distances,
    trail_points,
)
from lc2_core.frame import camera_from_config, camera_yaw_deg
from lc2_core.geometry import yaw_matrix
from lc2_core.pipeline import RetrievalStage

D = 16
S = 1_000_000_000


def _unit(v: np.ndarray) -> np.ndarray:
    return (v / np.linalg.norm(v, axis=-1, keepdims=True)).astype(np.float32)


def _near(entries: np.ndarray, points: np.ndarray, r: float, k: int = 4) -> np.ndarray:
    """(P, k) entries nearest each point within ``r``, by brute force (-1 padding)."""
    d = np.linalg.norm(points[:, None] - entries[None], axis=-1)
    order = np.argsort(d, 1, kind="stable")[:, :k]
    out = np.where(np.take_along_axis(d, order, 1) <= r, order, -1)
    return np.pad(out, ((0, 0), (0, k - out.shape[1])), constant_values=-1)


def test_trail_points_put_the_past_behind_the_candidate_along_its_heading() -> None:
    # a candidate at (10, 0) heading north: 5 m behind the robot is (10, -5)
    pts = trail_points(np.array([[10.0, 0.0]]), np.array([math.pi / 2]),
                       np.array([[-5.0, 0.0], [-5.0, 2.0]]))
    np.testing.assert_allclose(pts[0], [[10.0, -5.0], [8.0, -5.0]], atol=1e-12)


def test_sequence_distance_is_the_mean_over_the_trail_with_misses() -> None:
    entries = np.array([[0.0, 0.0], [5.0, 0.0], [0.5, 0.0]])
    dist = np.array([[0.2, 0.9, 0.35]])  # the past query's distances to the entries

    def near(points: np.ndarray, r: float) -> np.ndarray:
        return _near(entries, points, r)

    # two candidates heading east at x = 5 and x = 50; the past query lay 5 m behind: at
    # x = 0 for the first (entries 0 and 2 near, the nearer in descriptor wins), nowhere
    seq = sequence_distances(np.array([0.4, 0.3]), np.array([[5.0, 0.0], [50.0, 0.0]]),
                             np.zeros(2), np.array([[-5.0, 0.0]]),
                             lambda ids: dist[:, ids], near, radius_m=1.0, miss=1.0)
    np.testing.assert_allclose(seq, [(0.4 + 0.2) / 2, (0.3 + 1.0) / 2])


def _street(rng: np.random.Generator, n: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """A street along +x: n camera images 5 m apart looking east, one descriptor each."""
    xy = np.stack([np.arange(n) * 5.0, np.zeros(n)], 1)
    return xy, _unit(rng.normal(size=(n, D)))


def _query(desc: np.ndarray, rng: np.random.Generator, noise: float = 0.3) -> np.ndarray:
    """(2, D) crops: ahead sees ``desc`` (noisy), behind sees nothing of the database."""
    return _unit(np.stack([desc + noise * rng.normal(size=D) / math.sqrt(D),
                           rng.normal(size=D)]))


def _drive(db_desc: np.ndarray, rng: np.random.Generator, lookalike: int
           ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Queries at entries 20..30 (x 100..150); the last one's own view looks more like
    entry ``lookalike`` than like its own place."""
    out = [_query(db_desc[i], rng) for i in range(20, 31)]
    out[-1] = _unit(np.stack([0.55 * db_desc[lookalike] + 0.45 * db_desc[30],
                              rng.normal(size=D)]))
    return out


def _odom(x: float, shift: np.ndarray) -> np.ndarray:
    """The robot at map (x, 0) heading east, in an odometry frame turned and moved by
    ``shift`` (its odometry started elsewhere)."""
    return shift @ yaw_matrix(0.0, (x, 0.0, 0.0))


def test_rerank_puts_the_right_place_first_where_the_own_view_picks_a_lookalike() -> None:
    rng = np.random.default_rng(4)
    xy, desc = _street(rng)
    entries = Entries(desc, xy, np.zeros(len(xy)), lambda p, r: _near(xy, p, r))
    shift = yaw_matrix(math.radians(35.0), (-300.0, 40.0, 0.0))
    history = SequenceHistory(100.0)
    views = np.array([0.0, math.pi])  # crops ahead and behind, the camera looking ahead
    queries = _drive(desc, rng, lookalike=7)
    for k, q in enumerate(queries[:-1]):
        pose = _odom(100.0 + 5 * k, shift)
        history.add(pose[:2, 3], math.atan2(pose[1, 0], pose[0, 0]), q)
    q = queries[-1]
    d = np.sqrt(np.maximum(0.0, 2 - 2 * (q @ desc.T).max(0)))
    pool = np.argsort(d)[:10]
    assert pool[0] == 7 and 30 in pool  # the own view prefers the look-alike
    pose = _odom(150.0, shift)
    found, seq = rerank(entries, q, SearchResult(pool[None], d[pool][None].astype(np.float32)),
                        views, pose[:2, 3], math.atan2(pose[1, 0], pose[0, 0]), history, 8.0)
    assert found.indices[0, 0] == 30
    np.testing.assert_allclose(found.distances[0, 0], d[30], rtol=1e-5)  # its own distance
    assert np.all(np.diff(seq) >= 0) and set(found.indices[0]) == set(pool)
    # nothing behind it: the pool comes back as it was
    same, own = rerank(entries, q, SearchResult(pool[None], d[pool][None].astype(np.float32)),
                       views, pose[:2, 3], 0.0, SequenceHistory(100.0), 8.0)
    assert same.indices[0, 0] == 7 and own[0] == pytest.approx(d[7], rel=1e-5)


def _last_query_seq(entries: Entries, q: np.ndarray, heading_deg: float = 0.0,
                    entry: int = 30) -> float:
    """The sequence distance of ``entry`` for query ``q`` at x = 150 heading east, after
    the queries of :func:`_drive` at x = 100 .. 145 (each crop ahead seeing its place)."""
    rng = np.random.default_rng(5)
    history = SequenceHistory(100.0)
    for k in range(10):
        history.add(np.array([100.0 + 5 * k, 0.0]), 0.0, _query(entries.descriptors[20 + k],
                                                                 rng))
    pool = np.arange(len(entries.xy))
    d = np.sqrt(np.maximum(0.0, 2 - 2 * (q @ entries.descriptors.T).max(0)))
    found, seq = rerank(entries, q, SearchResult(pool[None], d[None].astype(np.float32)),
                        np.array([0.0, math.pi]), np.array([150.0, 0.0]), 0.0, history, 6.0,
                        heading_deg)
    return float(seq[list(found.indices[0]).index(entry)])


def test_a_query_seen_through_the_crop_behind_still_lays_its_trail_behind() -> None:
    """A weak view may match the right image best through the crop behind the robot (the
    street looks alike both ways): that heading lays the trail ahead, where the past
    queries never were; the crop ahead's heading lays it where they were, and counts."""
    rng = np.random.default_rng(6)
    xy, desc = _street(rng)
    entries = Entries(desc, xy, np.zeros(len(xy)), lambda p, r: _near(xy, p, r))
    ahead = _query(desc[30], rng)[0]
    reference = _last_query_seq(entries, _unit(np.stack([ahead, rng.normal(size=D)])))
    mirrored = _unit(np.stack([ahead, desc[30]]))  # behind matches exactly: heading west
    assert _last_query_seq(entries, mirrored) == pytest.approx(reference, rel=1e-5)
    assert reference < 0.5  # the past queries matched where they were (random: ~1.4)


def test_a_camera_a_few_degrees_off_the_street_is_met_by_the_heading_tolerance() -> None:
    """Database cameras looking 12 deg left of the street: the crop's heading lays the
    trail 12 deg off, 10 m beside the street 50 m back; 12 deg of tolerance lays it on
    the street, exactly as for cameras looking along it."""
    rng = np.random.default_rng(7)
    xy, desc = _street(rng)
    q = _query(desc[30], rng)
    near = lambda p, r: _near(xy, p, r)  # noqa: E731
    along = _last_query_seq(Entries(desc, xy, np.zeros(len(xy)), near), q)
    off = Entries(desc, xy, np.full(len(xy), math.radians(12.0)), near)
    assert _last_query_seq(off, q) > along + 0.1
    assert _last_query_seq(off, q, heading_deg=12.0) == pytest.approx(along, rel=1e-5)


def test_nearest_within_finds_the_nearest_entries_within_the_radius() -> None:
    from scipy.spatial import cKDTree

    from lc2_core.database.store import nearest_within

    tree = cKDTree(np.array([[0.0, 0.0], [3.0, 0.0], [10.0, 0.0], [0.0, 1.0]]))
    got = nearest_within(tree, np.array([[0.0, 0.0], [9.0, 0.0], [50.0, 0.0]]), 3.5, 3)
    np.testing.assert_array_equal(got, [[0, 3, 1], [2, -1, -1], [-1, -1, -1]])


def test_history_keeps_one_window_of_one_odometry() -> None:
    h = SequenceHistory(20.0)
    for x in range(0, 50, 5):
        h.add(np.array([float(x), 0.0]), 0.0, np.zeros((1, D), np.float32))
    assert [q.xy[0] for q in h.queries] == [25.0, 30.0, 35.0, 40.0, 45.0]
    offsets, past = h.behind(np.array([50.0, 0.0]), math.pi / 2)  # heading north
    assert len(past) == 4  # 30 .. 45: within 20 m of travel to 50
    np.testing.assert_allclose(offsets[0], [0.0, 20.0], atol=1e-9)  # 20 m behind: to its left
    h.add(np.array([500.0, 0.0]), 0.0, np.zeros((1, D), np.float32))  # a jump: starts again
    assert len(h.queries) == 1 and h.queries[0].travel_m == 0.0
    h.add(np.array([np.nan, 0.0]), 0.0, np.zeros((1, D), np.float32))
    assert h.queries == []
    with pytest.raises(DatabaseError, match="window"):
        SequenceHistory(0.0)


def test_pose_buffer_finds_a_stamp_within_tolerance() -> None:
    b = PoseBuffer(size=3)
    for i in range(5):
        b.add(i * S // 10, yaw_matrix(0.1 * i, (float(i), 0.0, 0.0)))
    xy, yaw = b.at(3 * S // 10 + 20_000_000, 50_000_000)
    assert xy[0] == 3.0 and yaw == pytest.approx(0.3)
    assert b.at(S // 10, 50_000_000) is None  # fell out of the buffer
    assert b.at(8 * S // 10, 50_000_000) is None  # no sample that near
    b.add(4 * S // 10, np.full((4, 4), np.nan))  # ignored
    b.add(0, np.eye(4))  # older than the last: a restart
    assert b.at(4 * S // 10, 50_000_000) is None and b.at(0, 1)[0][0] == 0.0


def _stage(tmp_path: Path, desc: np.ndarray, xy: np.ndarray, window_m: float
           ) -> RetrievalStage:
    cfg = Config()
    cam_yaw = math.radians(camera_yaw_deg(camera_from_config(cfg.camera)))
    geo = np.full((len(xy), 8), np.nan)
    geo[:, 0] = np.arange(len(xy))
    geo[:, 4:6], geo[:, 6], geo[:, 7] = xy, 0.0, cam_yaw
    name = f"db{window_m:g}"
    db = create_database(tmp_path / name, PartData("day", "test", desc, geo,
                                                   [f"day/{i}" for i in range(len(xy))]),
                         EncoderInfo("test", "0" * 64, D, "disparity"), None)
    return RetrievalStage(dataclasses.replace(cfg, retrieval=dataclasses.replace(
        cfg.retrieval, top_k=3, sequence_window_m=window_m)), db)


def test_retrieval_stage_ranks_lidar_queries_by_sequence(tmp_path: Path) -> None:
    """The stage finds each query's pose in its odometry by stamp; with the sequence off,
    or a query without odometry, the own view decides."""
    rng = np.random.default_rng(4)
    xy, desc = _street(rng)
    queries = _drive(desc, rng, lookalike=7)
    shift = yaw_matrix(math.radians(-60.0), (12.0, -7.0, 0.0))
    firsts = {}
    for window in (100.0, 0.0):
        stage = _stage(tmp_path, desc, xy, window)
        for k, q in enumerate(queries):
            stamp = (10 + k) * S
            stage.on_odom(stamp - 20_000_000, _odom(100.0 + 5 * k, shift))
            found = stage.query(q, stamp)
            assert len(found) == 3 and [c.rank for c in found] == [0, 1, 2]
        firsts[window] = found[0].db_index
        # the same last query with no odometry at its stamp: its own view
        assert stage.query(queries[-1], 99 * S)[0].db_index == 7
    assert firsts == {100.0: 30, 0.0: 7}

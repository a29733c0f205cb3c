"""Sequence re-ranking: a LiDAR query's candidates scored also by the queries behind it.

One 90-degree view of a sparse or low-looking LiDAR (a VLP-16, an HDL-64E that sees nothing
above +2 deg) tells few streets apart: the right database image is often among the first
dozens, rarely first. The robot's odometry says where its recent queries were relative to
this one. A candidate, with the heading that its matching crop implies, puts those queries
at known places in the map: if the database also matches them there, the candidate is
probably right; a look-alike elsewhere seldom has a look-alike trail behind it.

For a query with candidates ``m`` (geotag ``p_m``, camera heading ``psi_m``), seen through
the query crop at yaw ``c`` in the LiDAR frame, the robot's heading would be
``theta = psi_m - c``; a past query at ``o_j`` in this query's odometry frame would lie at
``p_m + R(theta) o_j``. Its distance there is the smallest distance between its crops and
the :data:`NEAREST` database entries nearest that point within ``radius_m`` (``miss`` where
there are none). The sequence distance of one heading is the mean of the candidate's own
distance through that crop and those of the past queries.

Every crop gives a heading, and each is also tried ``heading_deg`` either side: a weak view
often matches the image behind the robot through the crop ahead (a straight street looks
alike both ways), and a database camera looks a few degrees off the query's crop (lanes,
bends, the turn at a corner), which lays a 100 m trail 10-20 m beside the database. The
turned headings are tried for the :data:`REFINE` best candidates by their crops' headings
only (each heading costs a trail). A candidate's sequence distance is its best over its
headings; the candidates are re-ranked by it, best first.

The rank changes, the descriptor distance each candidate reports does not. The sequence
uses odometry over ``window_m`` only (a few per cent drift over 100 m moves the trail by a
few metres, within ``radius_m``), and a query without odometry is ranked by its own view.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from lc2_core.database.errors import DatabaseError
from lc2_core.database.search import SearchResult, similarity_to_distance
from lc2_core.database.store import Database

__all__ = ["NEAREST", "REFINE", "Entries", "PastQuery", "PoseBuffer", "SequenceHistory", "rerank",
           "sequence_distances", "trail_points"]

#: Database entries a trail point is matched against: the nearest within the radius (one
#: pass of a street at 5 m spacing has 3-4 within 8 m; a street driven both ways or a
#: corner more).
NEAREST = 16
#: Candidates, the best by their crops' headings, whose trails are also laid turned by
#: ``heading_deg`` (a turned trail costs as much as the candidate's first two).
REFINE = 10

#: Distances of every past query to some database entries: (n,) entries -> (J, n)
#: distances (each entry at its best over a past query's crops).
PastDistance = Callable[[np.ndarray], np.ndarray]
#: Database entries near points: (P, 2) map points, radius m -> (P, K) indices of the
#: entries nearest each within the radius, -1 where there are fewer
#: (:meth:`~lc2_core.database.store.Database.nearest_within`).
Near = Callable[[np.ndarray, float], np.ndarray]


def _rotation(theta: np.ndarray) -> np.ndarray:
    """(M, 2, 2) planar rotations."""
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def trail_points(cand_xy: np.ndarray, heading: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Where each candidate puts the past queries: (M, J, 2) map points.

    Args:
        cand_xy: (M, 2) candidate geotags, map frame.
        heading: (M,) the robot's map heading each candidate implies, rad.
        offsets: (J, 2) the past queries' positions in this query's odometry frame.
    """
    rot = _rotation(np.asarray(heading, dtype=np.float64))
    return np.asarray(cand_xy, dtype=np.float64)[:, None, :] + np.einsum(
        "mab,jb->mja", rot, np.asarray(offsets, dtype=np.float64))


def sequence_distances(first: np.ndarray, cand_xy: np.ndarray, heading: np.ndarray,
                       offsets: np.ndarray, past_distance: PastDistance, near: Near, *,
                       radius_m: float, miss: float) -> np.ndarray:
    """(M,) sequence distance of each candidate (see the module docstring).

    Args:
        first: (M,) the candidates' own descriptor distances to the query.
        cand_xy, heading, offsets: as :func:`trail_points`.
        past_distance: (J, n) distances of every past query to n database entries.
        near: database entries within a radius of map points.
        radius_m: how far from its predicted place a past query may match, metres.
        miss: the distance of a past query with no database entry there.
    """
    first = np.asarray(first, dtype=np.float64)
    m, j = first.shape[0], np.asarray(offsets).shape[0]
    if m == 0 or j == 0:
        return first.copy()
    idx = np.asarray(near(trail_points(cand_xy, heading, offsets).reshape(-1, 2), radius_m))
    found = idx >= 0  # (M * J, K): point (candidate i, past query k) at row i * j + k
    best = np.full(m * j, float(miss))
    if found.any():
        union, slot = np.unique(idx[found], return_inverse=True)
        d = np.asarray(past_distance(union), dtype=np.float64)  # (J, U)
        past = np.broadcast_to((np.arange(m * j) % j)[:, None], idx.shape)[found]
        at = np.full(idx.shape, np.inf)
        at[found] = d[past, slot]
        hit = found.any(1)
        best[hit] = at[hit].min(1)
    return (first + best.reshape(m, j).sum(1)) / (j + 1)


@dataclass(frozen=True)
class PastQuery:
    """One earlier LiDAR query: its odometry pose and its crops' descriptors.

    Attributes:
        xy: (2,) odometry position; yaw: odometry heading, rad.
        descriptors: (C, D) unit descriptors of its crops.
        travel_m: odometry distance travelled from the first query of the history.
    """

    xy: np.ndarray
    yaw: float
    descriptors: np.ndarray
    travel_m: float


class SequenceHistory:
    """The recent LiDAR queries of one drive, within ``window_m`` of odometry travel.

    A gap of more than ``window_m`` between two queries' poses (an odometry reset, a jump)
    or a pose that is not finite starts the history again: the trail behind a query must
    come from one continuous odometry.
    """

    def __init__(self, window_m: float, max_queries: int = 256) -> None:
        if not window_m > 0:
            raise DatabaseError(f"sequence window must be > 0 m, got {window_m}")
        self.window_m = float(window_m)
        self.max_queries = int(max_queries)
        self.queries: list[PastQuery] = []

    def clear(self) -> None:
        """Forget every past query."""
        self.queries = []

    def behind(self, xy: np.ndarray, yaw: float) -> tuple[np.ndarray, list[PastQuery]]:
        """The past queries within the window of a query at (``xy``, ``yaw``), and their
        (J, 2) positions in that query's odometry frame."""
        if not self.queries:
            return np.zeros((0, 2)), []
        last = self.queries[-1]
        travel = last.travel_m + float(np.linalg.norm(np.asarray(xy) - last.xy))
        past = [q for q in self.queries if travel - q.travel_m <= self.window_m]
        if not past:
            return np.zeros((0, 2)), []
        c, s = np.cos(yaw), np.sin(yaw)
        d = np.stack([q.xy for q in past]) - np.asarray(xy, dtype=np.float64)
        return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1), past

    def add(self, xy: np.ndarray, yaw: float, descriptors: np.ndarray) -> None:
        """Append a query (after it was ranked), dropping those out of the window."""
        xy = np.asarray(xy, dtype=np.float64)[:2]
        if not (np.all(np.isfinite(xy)) and np.isfinite(yaw)):
            self.clear()
            return
        travel = 0.0
        if self.queries:
            step = float(np.linalg.norm(xy - self.queries[-1].xy))
            if step > self.window_m:
                self.clear()
            else:
                travel = self.queries[-1].travel_m + step
        self.queries.append(PastQuery(xy, float(yaw), np.asarray(descriptors, np.float32),
                                      travel))
        self.queries = [q for q in self.queries
                        if travel - q.travel_m <= self.window_m][-self.max_queries:]


class PoseBuffer:
    """The last ``size`` odometry samples, to find a query's pose by its stamp."""

    def __init__(self, size: int = 1024) -> None:
        self.size = int(size)
        self._stamps: list[int] = []
        self._poses: list[tuple[float, float, float]] = []

    def add(self, stamp_ns: int, pose: np.ndarray) -> None:
        """Keep one odometry sample (a 4 x 4 ``T_odom_base``; one that is not finite is
        ignored); an older stamp than the last (a replay restarted, odometry reset) starts
        the buffer again."""
        p = np.asarray(pose, dtype=np.float64)
        if p.shape != (4, 4) or not np.all(np.isfinite(p)):
            return
        if self._stamps and stamp_ns < self._stamps[-1]:
            self.clear()
        self._stamps.append(int(stamp_ns))
        self._poses.append((float(p[0, 3]), float(p[1, 3]),
                            float(np.arctan2(p[1, 0], p[0, 0]))))
        if len(self._stamps) > self.size:
            del self._stamps[: -self.size], self._poses[: -self.size]

    def clear(self) -> None:
        """Forget every sample."""
        self._stamps, self._poses = [], []

    @property
    def latest_ns(self) -> int | None:
        """The newest sample's stamp; None when there is none."""
        return self._stamps[-1] if self._stamps else None

    def at(self, stamp_ns: int, tolerance_ns: int) -> tuple[np.ndarray, float] | None:
        """``(xy, yaw)`` of the sample nearest ``stamp_ns``, None when none lies within
        ``tolerance_ns``."""
        if not self._stamps:
            return None
        i = int(np.searchsorted(self._stamps, stamp_ns))
        best = min((k for k in (i - 1, i) if 0 <= k < len(self._stamps)),
                   key=lambda k: abs(self._stamps[k] - stamp_ns))
        if abs(self._stamps[best] - stamp_ns) > tolerance_ns:
            return None
        x, y, yaw = self._poses[best]
        return np.array([x, y]), yaw


@dataclass(frozen=True)
class Entries:
    """What the sequence needs of the database: descriptors, geotags and a radius lookup.

    Attributes:
        descriptors: (N, D) unit descriptors.
        xy: (N, 2) geotag positions, map frame; yaw: (N,) camera viewing headings, rad.
        near: the entries nearest map points within a radius
            (:meth:`Database.nearest_within` with :data:`NEAREST`).
    """

    descriptors: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    near: Near

    @staticmethod
    def of(db: Database) -> Entries:
        """A loaded database's entries (its geotag columns x, y and yaw)."""
        return Entries(db.descriptors, db.geotags[:, 4:6], db.geotags[:, 7],
                       lambda points, radius_m: db.nearest_within(points, radius_m, NEAREST))


def rerank(entries: Entries, query: np.ndarray, pool: SearchResult, view_yaws: np.ndarray,
           xy: np.ndarray, yaw: float, history: SequenceHistory, radius_m: float,
           heading_deg: float = 0.0) -> tuple[SearchResult, np.ndarray]:
    """One query's candidate pool re-ranked by sequence distance (module docstring).

    Args:
        entries: the database the pool came from.
        query: (C, D) the query's crop descriptors.
        pool: (1, K) its candidates by their own distance (padding -1 / inf allowed).
        view_yaws: (C,) each crop's viewing yaw in the LiDAR frame, rad.
        xy, yaw: the query's odometry pose.
        history: the queries behind it (not yet holding this one).
        radius_m: see :func:`sequence_distances`.
        heading_deg: each crop's heading is also tried this far either side (0 = not), for
            the :data:`REFINE` best candidates by their crops' headings.

    Returns:
        ``(result, sequence)``: the pool's entries by sequence distance (ties by their own
        distance) with their own descriptor distances, and (K,) their sequence distances
        (inf at padding). Unchanged, with the own distances as sequence distances, when
        there is nothing behind the query or an entry has no finite geotag heading.
    """
    keep = pool.indices[0] >= 0
    ids, own = pool.indices[0][keep], pool.distances[0][keep].astype(np.float64)
    offsets, past = history.behind(xy, yaw)
    if ids.size < 2 or not past or not np.all(np.isfinite(entries.yaw[ids])):
        return pool, pool.distances[0].astype(np.float64)
    q = np.asarray(query, dtype=np.float32).reshape(len(view_yaws), -1)
    through = similarity_to_distance(q @ entries.descriptors[ids].T).astype(np.float64)
    views = np.stack([p.descriptors for p in past])  # (J, C, D)

    def past_distance(near: np.ndarray) -> np.ndarray:
        return similarity_to_distance((views @ entries.descriptors[near].T).max(1))

    def best(sub: np.ndarray, turn: float) -> np.ndarray:
        """(len(sub),) the best sequence distance of candidates ``sub`` over every crop's
        heading turned by ``turn`` rad."""
        heading = entries.yaw[ids[sub]][None] - (np.asarray(view_yaws, np.float64) + turn)[:, None]
        return sequence_distances(
            through[:, sub].reshape(-1), np.tile(entries.xy[ids[sub]], (len(view_yaws), 1)),
            heading.reshape(-1), offsets, past_distance, entries.near, radius_m=radius_m,
            miss=float(own.max())).reshape(len(view_yaws), -1).min(0)

    seq = best(np.arange(ids.size), 0.0)
    if heading_deg > 0:  # the turned headings for the best few only: each costs a trail
        top = np.argsort(seq, kind="stable")[:REFINE]
        seq[top] = np.minimum(seq[top], np.minimum(best(top, np.radians(heading_deg)),
                                                   best(top, -np.radians(heading_deg))))
    order = np.lexsort((own, seq))
    out_i, out_d = pool.indices.copy(), pool.distances.copy()
    out_i[0, :ids.size], out_d[0, :ids.size] = ids[order], own[order]
    out_s = np.full(pool.indices.shape[1], np.inf)
    out_s[:ids.size] = seq[order]
    return SearchResult(out_i, out_d), out_s

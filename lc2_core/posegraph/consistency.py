"""Odometry consistency of a set of geotag loops: the gate that keeps lc2 no worse than odometry.

A loop says "keyframe i is at geotag g". A *set* of loops is believable only when the
odometry can carry the keyframes onto their geotags by one rigid motion (yaw and
translation), up to the odometry's drift, and when that motion is pinned down by the
geometry. :func:`odometry_consistency` tests each loop against the loops near it along the
odometry path:

1. its window: the loops whose keyframes lie within ``consistency_window_m`` of path length;
2. a robust rigid 2-D fit of those keyframes' odometry positions onto their geotags
   (RANSAC on pairs, then least squares on the inliers); a loop is an inlier when the
   fitted motion puts its keyframe within ``loop_inlier_radius_m`` plus
   ``consistency_drift`` times the path length from the window's centre of its geotag;
3. the fit counts only when it is *observable*: at least ``consistency_min_loops`` inliers
   whose keyframes spread at least ``consistency_min_extent_m`` across their main
   direction and whose odometry headings span ``consistency_min_turn_deg``. Loops along
   one straight street fit any shift along that street (the false loops of a retrieval
   that confuses a place with the one 80 m further on fit as well as the true ones), so
   they wait until the robot has turned. Both tests are needed: a U-turn on one street
   turns without spreading, and a drifting odometry bends a straight street by tens of
   metres over a window without turning;
4. fits are scored MSAC-style (each inlier counts ``1 - (residual / tolerance)^2``), so
   the tight fit of true loops beats a loose accidental agreement of as many false ones;
5. the fit must be the window's only explanation: the loops it leaves out may not hold a
   second tight fit (observable or not) that scores at least ``consistency_ambiguity``
   times the best and takes that fraction of the left-out loops. A retrieval that
   systematically confuses places (a whole stream shifted along a staircase of blocks)
   leaves structured left-overs that make a second plausible fit; true loops leave few
   left-overs, and random false loops leave many that agree on nothing;
6. the fit must be more than chance (an a-contrario test, as AC-RANSAC's): with ``m`` loops
   in the window any two make a fit, and a geotag unrelated to it lands within ``e`` of
   where the fit puts its keyframe with the chance ``q(e)`` of a point scattered at random
   over the window's geotags' area (their bounding box grown by the tolerance). With
   ``e_k`` its ``k``-th smallest residual, ``C(m, 2) C(m - 2, k - 2) q(e_k)^(k - 2)`` bounds
   the expected number of as close agreements of random geotags; its least value over ``k``
   (``consistency_min_loops`` up to the inliers) must be at most ``consistency_nfa``. Random
   false loops on a street grid agree more often than the uniform model says (a grid maps
   onto itself), so the bound is set low: in the default town four to six of forty random
   loops made fits of 0.04-0.15 false alarms, and an all-false stream was localized 270 m
   off for 95 keyframes before the test; true loops, even one in ten, score below 0.001;
7. the loop is *consistent* when it is an inlier of that fit, ``ambiguous`` when the
   window has no observable fit, two, or one that chance explains, ``inconsistent``
   otherwise;
8. with ``consistency_cross_track`` and a known map frame (the graph's estimate gives the
   heading of the odometry frame in the map at the loop), a window on one straight street
   that has no observable fit may still say where the robot is *across* the street: a
   tight fit of its loops (not observable), turning the odometry by that heading within
   :data:`FRAME_TOLERANCE_DEG`, whose keyframes lie on a line (spread less than
   ``consistency_min_extent_m`` across it) and whose geotags run at least that far along
   it, pins the street's heading and the offset across it, and leaves only the shift along
   it free. Every loop whose geotag lies within its tolerance of that line, across it, is
   ``cross_track``: true loops, and the false ones that confuse a place with another of the
   same street, which say the same across it. The line must beat chance across the street
   (the test of 6, with ``q(e)`` the chance that a geotag scattered over the window's
   spread across the street lands within ``e`` of the line), and the loops off it may hold
   no second such line of that heading (a parallel street the retrieval confuses). A line
   of another heading is no rival: the frame rules it out (in the town of seed 11, a street
   end driven west, matched to the far end of another street driven east, made one). The
   graph uses such a loop as a constraint across the street only
   (:func:`~lc2_core.posegraph.graph.cross_track_edge`).

Patterns that cannot all be right fail here whatever the graph's noise model says: many
queries far apart along the odometry matched to one database image (a hub), matches that
fold the trajectory, or a whole stream shifted along the route. The test uses only the
odometry and the geotags, so it runs before any solve (cheap, and not misled by a solution
that false loops have already bent) and again on the set a rejection method accepted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lc2_core.config import PoseGraphConfig

__all__ = ["CONSISTENT", "CROSS_TRACK", "FRAME_TOLERANCE_DEG", "ConsistencyVerdict",
           "odometry_consistency"]

CONSISTENT = "consistent"
#: The verdict of a loop that agrees with a straight street's loops across the street only.
CROSS_TRACK = "cross_track"
#: A street line's fit must turn the odometry by the map frame's heading within this (deg):
#: the odometry's heading drift over a window is a few degrees.
FRAME_TOLERANCE_DEG = 15.0
#: RANSAC hypotheses per window (pairs of loops): with 10 % of the window's loops true, 512
#: pairs hold a true pair with probability 0.994.
_HYPOTHESES = 512
#: Best-scoring hypotheses refined by least squares per window.
_REFINED = 16
#: A fit is *tight* when the mean of ``(residual / tolerance)^2`` over its inliers is at most
#: this. Agreements by chance spread evenly over the tolerance disc (mean 0.5); true loops
#: sit a few metres from their fit (0.05 - 0.2 on drifting odometry).
_TIGHT = 0.25
#: The same bound for a rival fit of the left-out loops (it only has to be plausible).
_RIVAL_TIGHT = 0.4


@dataclass(frozen=True)
class ConsistencyVerdict:
    """Per loop the outcome of :func:`odometry_consistency`.

    Attributes:
        ok: (L,) the loop is consistent (only loops that were tested can be).
        reason: per loop ``consistent``, ``inconsistent``, ``ambiguous``, ``cross_track``
            or ``untested`` (not judged).
        support: (L,) inliers of the fit the loop was judged by (0 when untested).
        street_yaw: (L,) for ``cross_track`` loops the heading (rad, in the geotags' frame)
            of the street line, NaN for the others.
    """

    ok: np.ndarray
    reason: list[str]
    support: np.ndarray
    street_yaw: np.ndarray


def _rigid_from_pairs(p: np.ndarray, g: np.ndarray, a: np.ndarray, b: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """(K, 2, 2) rotations and (K, 2) translations mapping ``p[a], p[b]`` onto ``g[a], g[b]``."""
    dp, dg = p[b] - p[a], g[b] - g[a]
    yaw = np.arctan2(dg[:, 1], dg[:, 0]) - np.arctan2(dp[:, 1], dp[:, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    mid_p, mid_g = 0.5 * (p[a] + p[b]), 0.5 * (g[a] + g[b])
    return rot, mid_g - np.einsum("kij,kj->ki", rot, mid_p)


def _heading_span(yaw: np.ndarray) -> float:
    """Smallest arc (rad) that holds every heading in ``yaw``."""
    if len(yaw) < 2:
        return 0.0
    a = np.sort(np.mod(yaw, 2 * math.pi))
    gaps = np.diff(np.concatenate([a, [a[0] + 2 * math.pi]]))
    return float(2 * math.pi - gaps.max())


def _cross_extent(p: np.ndarray) -> float:
    """Spread (m) of points across their main direction (0 for fewer than 3 points)."""
    if len(p) < 3:
        return 0.0
    q = p - p.mean(0)
    _, vecs = np.linalg.eigh(q.T @ q)
    minor = q @ vecs[:, 0]
    return float(minor.max() - minor.min())


def odometry_consistency(odom_poses: np.ndarray, path_m: np.ndarray, target_xy: np.ndarray,
                         tested: np.ndarray, cfg: PoseGraphConfig,
                         judge: np.ndarray | None = None,
                         seeds: np.ndarray | None = None,
                         frame_yaw: np.ndarray | None = None) -> ConsistencyVerdict:
    """Judge each tested loop against the tested loops near it (see the module).

    Args:
        odom_poses: (L, 4, 4) odometry pose of each loop's keyframe (its horizontal position
            and heading are used).
        path_m: (L,) odometry path length at each loop's keyframe.
        target_xy: (L, 2) each loop's geotag.
        tested: (L,) bool, the loops that take part (the others are ``untested``).
        cfg: the ``pose_graph`` section (``loop_inlier_radius_m`` and ``consistency_*``).
        judge: (L,) bool, the tested loops to give a verdict (default all tested; the
            online graph judges the loops that arrive against the accepted ones).
        seeds: (L,) the seed of each loop's RANSAC draws (default its index; the online
            graph passes only the loops near the judged one, with the seeds they have in
            the whole set).
        frame_yaw: (L,) the heading (rad) of the odometry frame in the map at each loop's
            keyframe, as the graph's estimate has it (NaN where unknown; default unknown):
            a judged loop without an observable fit is tested across a street only where
            it is known (see the module, 8).

    Returns:
        The per-loop verdict; deterministic for given inputs.
    """
    poses = np.asarray(odom_poses, dtype=np.float64).reshape(-1, 4, 4)
    p = poses[:, :2, 3]
    yaw = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
    g = np.asarray(target_xy, dtype=np.float64).reshape(-1, 2)
    s = np.asarray(path_m, dtype=np.float64).reshape(-1)
    tested = np.asarray(tested, dtype=bool).reshape(-1)
    seed_of = np.arange(len(p)) if seeds is None else np.asarray(seeds, dtype=np.int64)
    n = len(p)
    ok = np.zeros(n, dtype=bool)
    support = np.zeros(n, dtype=np.int64)
    idx_tested = np.flatnonzero(tested)
    judged = idx_tested if judge is None else np.flatnonzero(tested & np.asarray(judge, bool))
    reason = ["untested"] * n
    street = np.full(n, np.nan)
    radius, drift = cfg.loop_inlier_radius_m, cfg.consistency_drift
    for i in judged:
        win = idx_tested[np.abs(s[idx_tested] - s[i]) <= cfg.consistency_window_m]
        tol = radius + drift * np.abs(s[win] - s[i])
        fit = _best_fit(p[win], yaw[win], g[win], tol, cfg, seed=int(seed_of[i]))
        if fit is None:
            reason[i] = "ambiguous"
            frame = math.nan if frame_yaw is None else float(frame_yaw[i])
            line = None if math.isnan(frame) or not cfg.consistency_cross_track else \
                _street_line(p[win], yaw[win], g[win], tol, cfg, int(seed_of[i]), frame)
            if line is not None:
                across, street_yaw, count = line
                k = int(np.flatnonzero(win == i)[0])
                if across[k]:
                    reason[i], street[i], support[i] = CROSS_TRACK, street_yaw, count
            continue
        best, score, res_fit = fit
        if _false_alarms(res_fit, g[win], tol, cfg.consistency_min_loops, int(best.sum())
                         ) > cfg.consistency_nfa:
            reason[i] = "ambiguous"
            continue
        rest = ~best
        second = _best_fit(p[win][rest], yaw[win][rest], g[win][rest], tol[rest], cfg,
                           seed=int(seed_of[i]) + 1, observable=False,
                           tight=_RIVAL_TIGHT)
        if (second is not None and second[1] >= cfg.consistency_ambiguity * score
                and second[0].sum() >= cfg.consistency_ambiguity * rest.sum()):
            reason[i] = "ambiguous"
            continue
        support[i] = int(best.sum())
        ok[i] = bool(best[int(np.flatnonzero(win == i)[0])])
        reason[i] = CONSISTENT if ok[i] else "inconsistent"
    return ConsistencyVerdict(ok, reason, support, street)


def _false_alarms(res: np.ndarray, g: np.ndarray, tol: np.ndarray, k_min: int, k_max: int,
                  spread: float | None = None) -> float:
    """Number of false alarms of a rigid fit with residuals ``res`` over the window's ``m``
    loops (see the module): the fewest, over ``k`` from ``k_min`` to ``k_max``, of
    ``C(m, 2) C(m - 2, k - 2) q(e_k)^(k - 2)``, ``e_k`` the ``k``-th smallest residual and
    ``q(e)`` the chance that a geotag scattered at random over the window's area lands within
    ``e`` of where the fit puts its keyframe - or, given the window's ``spread`` (m) across
    a street line and residuals across it, within ``e`` of the line."""
    m = len(g)
    if k_max < max(k_min, 2):
        return math.inf
    area = float(np.prod(np.ptp(g, axis=0) + 2.0 * float(np.mean(tol))))
    e = np.maximum(np.sort(res), 0.5)
    best = math.inf
    for k in range(max(k_min, 2), k_max + 1):
        q = min(1.0, (2.0 * float(e[k - 1]) / spread) if spread is not None
                else math.pi * float(e[k - 1]) ** 2 / area)
        best = min(best, math.comb(m, 2) * math.comb(m - 2, k - 2) * q ** (k - 2))
    return best


def _observable(p: np.ndarray, yaw: np.ndarray, cfg: PoseGraphConfig) -> bool:
    """Loops whose keyframes pin a rigid fit: enough of them, spread and turning."""
    return (len(p) >= cfg.consistency_min_loops
            and _cross_extent(p) >= cfg.consistency_min_extent_m
            and _heading_span(yaw) >= math.radians(cfg.consistency_min_turn_deg))


def _msac(res: np.ndarray, tol: np.ndarray) -> np.ndarray:
    """MSAC score of each hypothesis row of residuals: sum over inliers of
    ``1 - (res / tol)^2``, so a tight fit outscores a loose one of as many inliers (true
    loops sit a few metres from their fit, accidental agreements anywhere within ``tol``)."""
    return np.clip(1.0 - (res / tol) ** 2, 0.0, None).sum(-1)


def _best_fit(p: np.ndarray, yaw: np.ndarray, g: np.ndarray, tol: np.ndarray,
              cfg: PoseGraphConfig, seed: int, observable: bool = True,
              tight: float = _TIGHT, frame: float = math.nan
              ) -> tuple[np.ndarray, float, np.ndarray] | None:
    """Inlier mask, MSAC score and residuals of the best-scoring tight rigid fit of at least
    ``consistency_min_loops`` inliers (observable ones only, unless ``observable`` is
    false; from hypotheses turning the odometry by ``frame`` within
    :data:`FRAME_TOLERANCE_DEG` only, when it is finite), or None."""
    m = len(p)
    if m < cfg.consistency_min_loops or (observable and not _observable(p, yaw, cfg)):
        return None
    rng = np.random.default_rng(seed)
    a = rng.integers(0, m, _HYPOTHESES)
    b = rng.integers(0, m, _HYPOTHESES)
    # a pair pins the yaw only when its keyframes are well apart and its two geotags agree
    # with the odometry on their distance
    d_p = np.linalg.norm(p[b] - p[a], axis=1)
    d_g = np.linalg.norm(g[b] - g[a], axis=1)
    usable = (d_p >= 2.0 * cfg.loop_inlier_radius_m) & (np.abs(d_p - d_g) <= tol[a] + tol[b])
    if not usable.any():
        return None
    rot, t = _rigid_from_pairs(p, g, a[usable], b[usable])
    if not math.isnan(frame):
        turn = np.arctan2(rot[:, 1, 0], rot[:, 0, 0]) - frame
        near = np.abs(np.arctan2(np.sin(turn), np.cos(turn))) <= math.radians(
            FRAME_TOLERANCE_DEG)
        if not near.any():
            return None
        rot, t = rot[near], t[near]
    # R p for every hypothesis and loop, written out (einsum "kij,mj->kmi" gives the same
    # bits 25x slower: it was half the online graph's time)
    rp = np.stack([rot[:, None, 0, 0] * p[None, :, 0] + rot[:, None, 0, 1] * p[None, :, 1],
                   rot[:, None, 1, 0] * p[None, :, 0] + rot[:, None, 1, 1] * p[None, :, 1]], -1)
    res = np.linalg.norm(rp + t[:, None, :] - g[None], axis=2)
    scores = _msac(res, tol[None])
    # refine the best hypotheses (least squares on their inliers), all at once: (R, m)
    top = np.argsort(-scores, kind="stable")[:_REFINED]
    masks = res[top] <= tol
    n = masks.sum(1)
    refit = _refits(p, g, masks)
    variants = []  # per hypothesis: the refit, or the hypothesis itself when that is not tight
    for res_v in (refit, res[top]):
        inl = res_v <= tol
        sq = np.where(inl, (res_v / tol) ** 2, 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            spread = sq.sum(1) / inl.sum(1)
        variants.append((res_v, inl, _msac(res_v, tol[None]), inl.sum(1), spread))
    best: tuple[np.ndarray, float, np.ndarray] | None = None
    for k in range(len(top)):  # in score order, the first observable one that beats the best
        if n[k] < 2:
            continue
        for res_v, inl, score_v, count, spread in variants:
            score = float(score_v[k])
            if ((best is None or score > best[1])
                    and count[k] >= cfg.consistency_min_loops and spread[k] <= tight
                    and (not observable or _observable(p[inl[k]], yaw[inl[k]], cfg))):
                best = (inl[k], score, res_v[k])
                break
    return best


def _kabsch(p: np.ndarray, g: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """(R, m, 2) ``R p + t`` of the least-squares 2-D rigid fit ``g ~ R p + t`` (Kabsch) on
    each row's masked points (rows of fewer than 2 give garbage: the callers skip them)."""
    w = masks.astype(np.float64)
    cnt = np.maximum(w.sum(1), 1.0)[:, None]
    cp, cg = (w @ p) / cnt, (w @ g) / cnt
    dp, dg = p[None] - cp[:, None], g[None] - cg[:, None]
    h = np.einsum("rm,rmi,rmj->rij", w, dp, dg)
    yaw = np.arctan2(h[:, 0, 1] - h[:, 1, 0], h[:, 0, 0] + h[:, 1, 1])
    c, s = np.cos(yaw), np.sin(yaw)
    t = cg - np.stack([c * cp[:, 0] - s * cp[:, 1], s * cp[:, 0] + c * cp[:, 1]], -1)
    fit = np.stack([c[:, None] * p[None, :, 0] - s[:, None] * p[None, :, 1],
                    s[:, None] * p[None, :, 0] + c[:, None] * p[None, :, 1]], -1)
    return fit + t[:, None]


def _refits(p: np.ndarray, g: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """(R, m) residuals of the least-squares 2-D rigid fit on each row's masked points."""
    return np.linalg.norm(_kabsch(p, g, masks) - g[None], axis=2)


def _street_line(p: np.ndarray, yaw: np.ndarray, g: np.ndarray, tol: np.ndarray,
                 cfg: PoseGraphConfig, seed: int, frame: float
                 ) -> tuple[np.ndarray, float, int] | None:
    """The straight street a window without an observable fit lies on (see the module, 8),
    its fits turning the odometry by ``frame`` (rad): the mask of the loops that agree with
    it across the street, its heading (rad) in the geotags' frame and how many agree; None
    when the window is no such street."""
    fit = _best_fit(p, yaw, g, tol, cfg, seed, observable=False, frame=frame)
    if fit is None:
        return None
    inl, score, _ = fit
    extent = cfg.consistency_min_extent_m
    if _cross_extent(p[inl]) >= extent:
        return None  # the keyframes bend (a drifting odometry): no line to hold them to
    q = g[inl] - g[inl].mean(0)
    _, vecs = np.linalg.eigh(q.T @ q)
    along = vecs[:, 1]
    if np.ptp(q @ along) < extent:
        return None  # the geotags do not run far enough along it to give its heading
    normal = np.array([-along[1], along[0]])
    across = np.abs((_kabsch(p, g, inl[None])[0] - g) @ normal)
    agree = across <= tol
    count = int(agree.sum())
    spread = float(np.ptp(g @ normal)) + 2.0 * float(np.mean(tol))
    if _false_alarms(across, g, tol, cfg.consistency_min_loops, count, spread) \
            > cfg.consistency_nfa:
        return None
    rest = ~agree
    second = _best_fit(p[rest], yaw[rest], g[rest], tol[rest], cfg, seed + 1,
                       observable=False, tight=_RIVAL_TIGHT, frame=frame)
    if (second is not None and second[1] >= cfg.consistency_ambiguity * score
            and second[0].sum() >= cfg.consistency_ambiguity * rest.sum()):
        return None  # a second line off this one: a parallel street the retrieval confuses
    return agree, float(np.arctan2(along[1], along[0])), count

"""Adversarial loop-candidate streams: what a failing retrieval feeds the pose graph.

A relocalizer must not make the trajectory worse than its odometry when retrieval goes
wrong. :func:`adversarial_candidates` builds the wrong streams met in practice, for
``lc2 eval loops --adversarial KIND`` and the tests:

* ``shift`` - every replaced query matches the database image ``shift_m`` further along the
  database route (perceptual aliasing along a street: the pairwise distances between the
  false loops are nearly those of the true ones, so pairwise tests cannot see it);
* ``random`` - a random database image at least ``min_false_m`` away;
* ``hub`` - one database image for every replaced query (a "hub" image that attracts many
  queries).

Each query whose ground-truth nearest database image lies within ``positive_radius_m``
starts from that true match; a fraction ``false_ratio`` of them (drawn at random; 1 = all)
is replaced by the adversary (the draw is
:func:`~lc2_core.posegraph.candidates.ground_truth_matches`, shared with
:func:`~lc2_core.posegraph.candidates.candidates_from_ground_truth`). Truth is judged
afterwards by ground truth, as for every candidate source
(:func:`~lc2_core.posegraph.evaluate.candidate_truth`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from lc2_core.geometry import path_length
from lc2_core.posegraph.candidates import LoopCandidate, ground_truth_matches
from lc2_core.posegraph.errors import PoseGraphError

__all__ = ["ADVERSARIAL_KINDS", "adversarial_candidates"]

ADVERSARIAL_KINDS = ("shift", "random", "hub")


def adversarial_candidates(
    kind: str,
    query_stamps: np.ndarray,
    query_gt_positions: np.ndarray,
    db_gt_positions: np.ndarray,
    db_geotags: np.ndarray,
    db_yaw: np.ndarray | None = None,
    *,
    false_ratio: float = 1.0,
    shift_m: float = 80.0,
    min_false_m: float = 50.0,
    positive_radius_m: float = 10.0,
    seed: int = 0,
    query_indices: Sequence[int] | None = None,
) -> list[LoopCandidate]:
    """One candidate per query with a true match, ``false_ratio`` of them made wrong by ``kind``.

    Args:
        kind: ``shift``, ``random`` or ``hub`` (see the module).
        query_stamps: (Q,) stamps of the query keyframes.
        query_gt_positions: (Q, 3) their ground-truth positions (map frame).
        db_gt_positions: (M, 3) ground-truth positions of the database images, in capture
            order (the route ``shift`` moves along).
        db_geotags: (M, 3) their geotags, the loop targets.
        db_yaw: (M,) geotag headings or None.
        false_ratio: fraction of the queries replaced, in [0, 1].
        shift_m: ``shift``: how far along the database route the false match lies (beyond
            the route's end it lies that far back instead).
        min_false_m: ``random``: least ground-truth distance of a random false match.
        positive_radius_m: a query takes part when its nearest image is this close.
        seed: seed of the draws.
        query_indices: keyframe indices of the queries (default 0..Q-1).

    Returns:
        Candidates with ``rank = 0`` and ``distance = NaN``, in query order.

    Raises:
        PoseGraphError: unknown kind, a ratio outside [0, 1] or inconsistent shapes.
    """
    if kind not in ADVERSARIAL_KINDS:
        raise PoseGraphError(f"unknown adversarial kind {kind!r} ({', '.join(ADVERSARIAL_KINDS)})")
    if not 0.0 <= false_ratio <= 1.0:
        raise PoseGraphError(f"false_ratio must be in [0, 1], got {false_ratio}")
    m = ground_truth_matches(query_stamps, query_gt_positions, db_gt_positions, db_geotags,
                             db_yaw, false_ratio=false_ratio,
                             positive_radius_m=positive_radius_m, seed=seed,
                             query_indices=query_indices, min_images=2)
    # along the database route (its images in capture order)
    s = path_length(np.asarray(db_gt_positions, dtype=np.float64)[:, :2])
    hub = int(m.rng.integers(len(s)))
    out = []
    for qi in m.queries:
        j = int(m.nearest[qi])
        if qi in m.replaced:
            if kind == "shift":
                target = s[j] + shift_m if s[j] + shift_m <= s[-1] else s[j] - shift_m
                j = int(np.argmin(np.abs(s - target)))
            elif kind == "random":
                far = np.flatnonzero(m.distance[qi] >= min_false_m)
                if far.size == 0:
                    continue
                j = int(m.rng.choice(far))
            else:
                j = hub
        out.append(m.candidate(qi, j))
    return out

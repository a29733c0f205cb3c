"""Online (iSAM2) graph: agreement with the batch solve, outputs, save / reload."""

from __future__ import annotations

import numpy as np
import pytest

from lc2_core.config import PoseGraphConfig
from lc2_core.geometry import se3_inverse
from lc2_core.posegraph import (
    GeotagLoop,
    GraphStateError,
    LoopCandidate,
    OnlinePoseGraph,
    PoseGraphError,
    UnknownKeyframeError,
    build_geotag_graph,
    solve,
)
from lc2_core.posegraph.online import LoopStatus

# The square's odometry drifts 0.5 deg per metre, far beyond the consistency gate's drift
# model (which holds every loop back here); the gate's online == batch agreement is tested
# in test_pg_consistency.
CFG = PoseGraphConfig(loop_sigma=2.0, loop_inlier_radius_m=6.0, consistency_gate=False)


def _candidates(stamps, gt, seed=1):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(3, len(gt), 5):
        p = gt[i, :3, 3] + rng.normal(0, 1.0, 3) * [1, 1, 0]
        if i % 35 == 8:  # six false loops, 36 m off
            p = p + np.array([30.0, -20.0, 0.0])
        out.append(LoopCandidate(stamps[i], i, i, *p))
    return out


def _run_online(stamps, odom, cands):
    og = OnlinePoseGraph(CFG)
    ci = 0
    for i in range(len(stamps)):
        og.add_keyframe(stamps[i], odom[i])
        while ci < len(cands) and cands[ci].query_index == i:
            og.add_loop(cands[ci])
            ci += 1
    og.run_check()
    return og


def test_online_agrees_with_batch(square):
    stamps, gt, odom = square
    cands = _candidates(stamps, gt)
    batch = solve(build_geotag_graph(odom, [GeotagLoop(c.query_index, c.db_index, c.xyz)
                                            for c in cands], CFG), CFG, "information")
    og = _run_online(stamps, odom, cands)
    online_acc = [r.status == LoopStatus.ACCEPTED for r in og.loops]
    assert online_acc == batch.accepted.tolist()
    assert sum(online_acc) == len(cands) - 6
    np.testing.assert_allclose(og.poses()[:, :3, 3], batch.poses[:, :3, 3], atol=0.25)
    err = np.linalg.norm(og.poses()[:, :3, 3] - gt[:, :3, 3], axis=1)
    assert np.sqrt(np.mean(err ** 2)) < 1.0 < np.sqrt(np.mean(np.sum(
        (odom[:, :3, 3] - gt[:, :3, 3]) ** 2, 1)))
    # Outputs: map -> odom maps the latest odometry pose onto the corrected one.
    np.testing.assert_allclose(og.map_to_odom() @ odom[-1], og.latest_pose(), atol=1e-9)
    cov = og.latest_covariance()
    assert cov.shape == (6, 6) and np.all(np.linalg.eigvalsh(cov) > 0)


def test_save_reload_round_trip(tmp_path, square):
    stamps, gt, odom = square
    cands = _candidates(stamps, gt)
    half = len(stamps) // 2
    og = _run_online(stamps[:half], odom[:half], [c for c in cands if c.query_index < half])
    path = tmp_path / "graph.npz"
    og.save(path)
    back = OnlinePoseGraph.load(path)
    assert [r.status for r in back.loops] == [r.status for r in og.loops]
    assert [r.decision.reason for r in back.loops] == [r.decision.reason for r in og.loops]
    # iSAM2 relinearises lazily (threshold 0.1): the rebuilt graph is a fresh linearisation
    np.testing.assert_allclose(back.poses(), og.poses(), atol=0.15)
    np.testing.assert_array_equal(back.stamps, og.stamps)
    # The resumed graph carries on with the rest of the drive like the original.
    for g in (og, back):
        ci = [c for c in cands if c.query_index >= half]
        for i in range(half, len(stamps)):
            g.add_keyframe(stamps[i], odom[i])
            while ci and ci[0].query_index == i:
                g.add_loop(ci.pop(0))
        g.run_check()
    np.testing.assert_allclose(back.poses()[:, :3, 3], og.poses()[:, :3, 3], atol=0.15)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(GraphStateError):
        OnlinePoseGraph.load(tmp_path / "junk.npz")


def test_online_refuses_bad_input(square):
    stamps, _, odom = square
    og = OnlinePoseGraph(CFG)
    with pytest.raises(UnknownKeyframeError):
        og.add_loop(LoopCandidate(stamps[0], -1, 0, 0, 0, 0))
    og.add_keyframe(stamps[0], odom[0])
    with pytest.raises(UnknownKeyframeError, match="no keyframe within"):
        og.add_loop(LoopCandidate(stamps[0] + 3.0, -1, 0, 0, 0, 0))
    assert og.loops == []
    with pytest.raises(PoseGraphError, match="not after"):
        og.add_keyframe(stamps[0], odom[1])
    np.testing.assert_allclose(og.map_to_odom(), np.eye(4), atol=1e-9)
    assert np.allclose(se3_inverse(og.latest_pose()) @ odom[0], np.eye(4))


def test_bootstrap_waits_for_loop_spread(square):
    stamps, gt, odom = square
    # the odometry-consistency gate would hold loops along one street back (tested apart)
    cfg = PoseGraphConfig(loop_sigma=2.0, loop_inlier_radius_m=6.0, online_min_loops=5,
                          online_min_span_m=30.0, consistency_gate=False)
    og = OnlinePoseGraph(cfg)
    for i in range(60):
        og.add_keyframe(stamps[i], odom[i])
    # five loops on keyframes 0..8 (8 m of path): enough loops, too little spread
    for i in range(0, 10, 2):
        og.add_loop(LoopCandidate(stamps[i], i, i, *gt[i, :3, 3]))
    assert not og.bootstrapped
    og.add_loop(LoopCandidate(stamps[45], 45, 45, *gt[45, :3, 3]))  # 45 m of path away
    assert og.bootstrapped and sum(r.status == LoopStatus.ACCEPTED for r in og.loops) == 6


def test_bootstrap_in_a_small_area_after_enough_loops(square):
    """Loops that never spread (a robot staying in a small area) still bootstrap once
    SPAN_WAIVER times online_min_loops are held."""
    from lc2_core.posegraph.online import SPAN_WAIVER

    stamps, gt, odom = square
    cfg = PoseGraphConfig(loop_sigma=2.0, loop_inlier_radius_m=6.0, online_min_loops=3,
                          online_min_span_m=1000.0, consistency_gate=False)
    og = OnlinePoseGraph(cfg)
    for i in range(40):
        og.add_keyframe(stamps[i], odom[i])
    for n, i in enumerate(range(0, 40, 3)[:SPAN_WAIVER * 3]):
        assert not og.bootstrapped, n
        og.add_loop(LoopCandidate(stamps[i], i, i, *gt[i, :3, 3]))
    assert og.bootstrapped
    assert sum(r.status == LoopStatus.ACCEPTED for r in og.loops) == SPAN_WAIVER * 3


def _run_deferred(stamps, odom, cands, idle: bool):
    """The online run with batch solves and re-checks deferred: resolved after each loop
    (``idle``, as the pose-graph worker does after each candidate table's reply, not after
    odometry) or only by the next keyframe."""
    og = OnlinePoseGraph(CFG)
    og.defer_solves = True
    solves, ci = 0, 0
    for i in range(len(stamps)):
        og.add_keyframe(stamps[i], odom[i])
        while ci < len(cands) and cands[ci].query_index == i:
            og.add_loop(cands[ci])
            solves += idle and og.resolve()
            ci += 1
    og.run_check()
    return og, solves


def test_deferred_batch_solves_leave_the_query_and_decide_the_same(square):
    stamps, gt, odom = square
    cands = _candidates(stamps, gt)
    og = OnlinePoseGraph(CFG)
    og.defer_solves = True
    for i in range(len(stamps)):
        og.add_keyframe(stamps[i], odom[i])
    held = 0
    while not og.resolve_due:
        rec = og.add_loop(cands[held])
        held += 1
    # the loop that called for the bootstrap came back at once, still held ...
    assert held >= CFG.online_min_loops and not og.bootstrapped
    assert rec.status == LoopStatus.PENDING and og.state == "localizing"
    assert og.resolve() and not og.resolve_due and not og.resolve()  # ... solved here
    assert og.bootstrapped and rec.status != LoopStatus.PENDING
    # resolved after each loop or only by the next keyframe: the same graph on this drive
    idle, solves = _run_deferred(stamps, odom, cands, idle=True)
    lazy, _ = _run_deferred(stamps, odom, cands, idle=False)
    assert solves >= 1
    assert [(r.status, r.decision.reason) for r in idle.loops] == \
        [(r.status, r.decision.reason) for r in lazy.loops]
    np.testing.assert_allclose(idle.poses(), lazy.poses(), atol=1e-9)
    # and the decisions of solving in the call that asks (the default)
    now = _run_online(stamps, odom, cands)
    assert [r.status for r in idle.loops] == [r.status for r in now.loops]
    assert sum(r.status == LoopStatus.ACCEPTED for r in idle.loops) == len(cands) - 6
    np.testing.assert_allclose(idle.poses()[:, :3, 3], now.poses()[:, :3, 3], atol=0.05)

"""Long drives: keyframes merged out of iSAM2 (``pose_graph.full_resolution_keyframes``).

A merged graph must decide the loops as the full graph does and keep its poses close to it,
round-trip through a saved file exactly, and a saved 100k-keyframe graph must load back as
it was saved (the file generated directly, nothing driven or rendered).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math

import numpy as np
import pytest

from lc2_core.config import PoseGraphConfig
from lc2_core.geometry import se3_inverse, yaw_matrix
from lc2_core.io import atomic_open
from lc2_core.posegraph import GraphStateError, LoopCandidate, OnlinePoseGraph
from lc2_core.posegraph.online import STATE_FORMAT, LoopStatus
from lc2_core.sim.route import block_laps

#: Drive of the merge tests: laps of a 60 x 40 m block, a loop every 5th keyframe.
CFG = PoseGraphConfig(online_min_span_m=30.0)


def _block_drive(n: int, seed: int = 0, false_every: int = 4
                 ) -> tuple[np.ndarray, np.ndarray, list[LoopCandidate]]:
    """Ground truth, drifting odometry (0.05 deg yaw per metre plus noise) and loop
    candidates (2 m noise; every ``false_every``-th one 40-80 m off) of an ``n``-keyframe
    drive at 1 m spacing around a 60 x 40 m block."""
    rng = np.random.default_rng(seed)
    gt = block_laps(n, 60.0, 40.0)
    rel = se3_inverse(gt[:-1]) @ gt[1:]
    odom = [gt[0]]
    for r in rel:
        odom.append(odom[-1] @ yaw_matrix(np.radians(0.05 + rng.normal(0, 0.05))) @ r)
    cands = []
    for j, i in enumerate(range(2, n, 5)):
        p = gt[i, :3, 3] + np.r_[rng.normal(0, 2.0, 2), 0.0]
        if j % false_every == 3:
            ang = rng.uniform(0, 2 * np.pi)
            p = p + rng.uniform(40, 80) * np.array([np.cos(ang), np.sin(ang), 0.0])
        cands.append(LoopCandidate(float(i), i, i, *p))
    return gt, np.stack(odom), cands


def _drive(og: OnlinePoseGraph, odom: np.ndarray, cands: list[LoopCandidate],
           start: int = 0, stop: int | None = None) -> OnlinePoseGraph:
    todo = [c for c in cands if start <= c.query_index < (stop or len(odom))]
    for i in range(start, stop or len(odom)):
        og.add_keyframe(float(i), odom[i])
        while todo and todo[0].query_index == i:
            og.add_loop(todo.pop(0))
    return og


def _verdicts(og: OnlinePoseGraph) -> list[tuple[LoopStatus, str]]:
    return [(r.status, r.decision.reason) for r in og.loops]


def test_merged_graph_decides_as_the_full_graph():
    """A 500-keyframe drive with 150 keyframes at full resolution (about 350 merged) gives
    the full graph's loop decisions. Its poses differ where keyframes were merged before
    the loops after them had settled the estimate (merged poses stay as they left iSAM2;
    measured: median 0.35 m, max 0.72 m, against the full graph's own error to the truth
    of 0.92 m RMS, 3.3 m max); the newest keyframe (what the node publishes) within 2 cm."""
    gt, odom, cands = _block_drive(500)
    full = _drive(OnlinePoseGraph(dataclasses.replace(CFG, full_resolution_keyframes=0)),
                  odom, cands)
    merged = _drive(OnlinePoseGraph(dataclasses.replace(CFG, full_resolution_keyframes=150)),
                    odom, cands)
    assert full.merged_keyframes == 0 and merged.merged_keyframes >= 300
    assert _verdicts(merged) == _verdicts(full)
    accepted = [s == LoopStatus.ACCEPTED for s, _ in _verdicts(full)]
    assert 0.6 * len(cands) < sum(accepted) < len(cands)  # the false ones are refused
    shift = np.linalg.norm(merged.poses()[:, :3, 3] - full.poses()[:, :3, 3], axis=1)
    err_full = np.linalg.norm(full.poses()[:, :3, 3] - gt[:, :3, 3], axis=1)
    err_merged = np.linalg.norm(merged.poses()[:, :3, 3] - gt[:, :3, 3], axis=1)
    rms_full = np.sqrt(np.mean(err_full ** 2))
    assert np.median(shift) < 0.5 * rms_full and shift.max() < 0.5 * err_full.max()
    assert np.sqrt(np.mean(err_merged ** 2)) < 1.1 * rms_full
    assert shift[-1] < 0.05
    np.testing.assert_allclose(merged.map_to_odom(), full.map_to_odom(), atol=0.05)
    cov = merged.latest_covariance()
    np.testing.assert_allclose(cov, full.latest_covariance(), rtol=0.1, atol=1e-6)
    # a loop on a merged keyframe is refused (counted), not tested
    rec = merged.add_loop(LoopCandidate(10.0, 10, 10, *gt[10, :3, 3]))
    assert rec.status == LoopStatus.REJECTED and rec.decision.reason == "merged"


def test_merged_graph_round_trips_and_resumes(tmp_path):
    _, odom, cands = _block_drive(350)
    cfg = dataclasses.replace(CFG, full_resolution_keyframes=80)
    og = _drive(OnlinePoseGraph(cfg), odom, cands, stop=250)
    assert og.merged_keyframes > 0
    og.save(tmp_path / "graph.npz")
    back = OnlinePoseGraph.load(tmp_path / "graph.npz")
    assert back.merged_keyframes == og.merged_keyframes
    np.testing.assert_allclose(back.poses(), og.poses(), atol=1e-9)
    np.testing.assert_allclose(back.map_to_odom(), og.map_to_odom(), atol=1e-9)
    assert _verdicts(back) == _verdicts(og)
    assert [r.decision.to_dict() for r in back.loops] == [r.decision.to_dict()
                                                         for r in og.loops]
    # saved again, the file holds the same arrays
    back.save(tmp_path / "again.npz")
    with np.load(tmp_path / "graph.npz") as a, np.load(tmp_path / "again.npz") as b:
        assert a.files == b.files
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    # both carry on with the rest of the drive alike (merging again on the way)
    for g in (og, back):
        _drive(g, odom, cands, start=250)
    assert back.merged_keyframes == og.merged_keyframes > 250
    assert _verdicts(back) == _verdicts(og)
    np.testing.assert_allclose(back.poses()[:, :3, 3], og.poses()[:, :3, 3], atol=0.05)


def _edited_state(tmp_path, entry: object, key: str = "merged"):
    arrays = _generated_state(300, 100)
    path = tmp_path / "graph.npz"
    meta = json.loads(bytes(arrays["meta"]).decode())
    meta[key] = entry(meta[key]) if callable(entry) else entry
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    with atomic_open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


@pytest.mark.parametrize(("merged", "match"), [
    (lambda m: m, None),  # the file as generated loads
    ("nope", "not a saved merge"),
    (lambda m: {**m, "keyframes": 10 ** 6}, "out of range"),
    (lambda m: {**m, "prior_cov": [0.0] * 36}, "not positive definite"),
    (lambda m: {**m, "prior_pose": [2.0] * 16}, "not a rigid"),
])
def test_a_corrupt_merge_entry_is_refused(tmp_path, merged, match):
    if match is None:
        assert OnlinePoseGraph.load(_edited_state(tmp_path, merged)).merged_keyframes == 200
        return
    with pytest.raises(GraphStateError, match=match):
        OnlinePoseGraph.load(_edited_state(tmp_path, merged))


@pytest.mark.parametrize(("schedule", "match"), [
    ([1, 2, 3, 4], "not a saved schedule"),
    (lambda s: {**s, "extra": 1}, "not a saved schedule"),
    (lambda s: {**s, "solved_with": -1}, "non-negative integer"),
    (lambda s: {**s, "recheck_cursor": 1.5}, "non-negative integer"),
])
def test_a_corrupt_schedule_entry_is_refused(tmp_path, schedule, match):
    with pytest.raises(GraphStateError, match=match):
        OnlinePoseGraph.load(_edited_state(tmp_path, schedule, key="schedule"))


def _generated_state(n: int, window: int, seed: int = 0) -> dict[str, np.ndarray]:
    """The arrays of a saved online graph of ``n`` keyframes (1 m steps with a little yaw
    noise) with all but the last ``window`` merged, a loop every 5th keyframe (one in five
    of them rejected), written as :meth:`OnlinePoseGraph.save` writes it."""
    rng = np.random.default_rng(seed)
    yaw = np.cumsum(rng.normal(0, 0.01, n))
    xy = np.cumsum(np.stack([np.cos(yaw), np.sin(yaw)], 1), 0)
    odom = np.zeros((n, 4, 4))
    odom[:, 0, 0] = odom[:, 1, 1] = np.cos(yaw)
    odom[:, 1, 0], odom[:, 0, 1] = np.sin(yaw), -np.sin(yaw)
    odom[:, 2, 2] = odom[:, 3, 3] = 1.0
    odom[:, :2, 3] = xy
    estimate = odom.copy()
    estimate[:, :2, 3] += 0.5  # the correction
    kf = np.arange(2, n, 5)
    status = np.where(np.arange(len(kf)) % 5 == 4, int(LoopStatus.REJECTED),
                      int(LoopStatus.ACCEPTED))
    xyz = np.c_[estimate[kf, :2, 3] + rng.normal(0, 1.0, (len(kf), 2)), np.zeros(len(kf))]
    decisions = [{"accepted": bool(s == LoopStatus.ACCEPTED),
                  "reason": "accepted" if s == LoopStatus.ACCEPTED else "low_information",
                  "residual": None, "chi2": None, "d2": float(d), "info_norm": 0.5,
                  "tau": 0.25, "weight": 1.0 / (1.0 + float(d))}
                 for s, d in zip(status, rng.uniform(0, 2, len(kf)), strict=True)]
    base = n - window
    cfg = dataclasses.replace(PoseGraphConfig(), full_resolution_keyframes=window)
    meta = {"format": STATE_FORMAT, "version": 1, "config": dataclasses.asdict(cfg),
            "stamp_tolerance_s": 0.05, "odom_rot_sigma": cfg.odom_sigma,
            "schedule": {"recheck_cursor": 7, "reject_streak": 1, "solved_with": 40,
                         "accepted_since": 3},
            "decisions": decisions,
            "merged": {"keyframes": base, "prior_pose": estimate[base].ravel().tolist(),
                       "prior_cov": np.diag([1e-4] * 3 + [0.01] * 3).ravel().tolist()}}
    return {"meta": np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
            "stamps": np.arange(n, dtype=np.float64), "odom": odom, "estimate": estimate,
            "anchor": odom[0], "loop_stamp": kf.astype(np.float64), "loop_keyframe": kf,
            "loop_db": kf, "loop_xyz": xyz, "loop_yaw": np.full(len(kf), np.nan),
            "loop_distance": np.full(len(kf), np.nan),
            "loop_rank": np.zeros(len(kf), dtype=np.int64), "loop_status": status}


def test_a_saved_100k_keyframe_graph_loads_back_identically(tmp_path):
    """100k keyframes, 20k loops, 2000 at full resolution (the default): the loaded graph
    reports the saved estimate, loops and decisions, and saves the same arrays again."""
    saved = _generated_state(100_000, 2000)
    path = tmp_path / "graph.npz"
    with atomic_open(path, "wb") as fh:
        np.savez(fh, **saved)
    back = OnlinePoseGraph.load(path)
    assert len(back) == 100_000 and back.merged_keyframes == 98_000
    np.testing.assert_allclose(back.poses(), saved["estimate"], atol=1e-9)
    np.testing.assert_array_equal([int(r.status) for r in back.loops], saved["loop_status"])
    meta = json.loads(bytes(saved["meta"]).decode())
    assert [json.loads(json.dumps(r.decision.to_dict())) for r in back.loops] \
        == meta["decisions"]
    back.save(tmp_path / "again.npz")
    with np.load(tmp_path / "again.npz") as again:
        assert sorted(again.files) == sorted(saved)
        for k in saved:
            if k != "meta":
                np.testing.assert_array_equal(again[k], saved[k], err_msg=k)
        assert json.loads(bytes(again["meta"]).decode()) == meta
    # the rebuilt window goes on: one more keyframe moves only the window
    back.add_keyframe(100_000.0, saved["odom"][-1] @ yaw_matrix(0.0, (1.0, 0.0, 0.0)))
    assert len(back.poses()) == 100_001
    np.testing.assert_array_equal(back.poses()[:98_000], saved["estimate"][:98_000])


def test_a_merged_graph_re_estimates_the_stiffness_as_rarely_as_the_full_one(caplog):
    """The batch solves that re-estimate the odometry stiffness wait for twice the accepted
    loops of the last one - every accepted loop, the merged keyframes' too - so a long
    drive runs a logarithmic number of them, merged or not (counting the window's loops
    alone re-solved a merged graph once per window: 19 solves of ~1 s in 20k keyframes)."""
    _, odom, cands = _block_drive(1200)
    counts = {}
    for window in (0, 150):
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="lc2_core.posegraph.online"):
            og = _drive(OnlinePoseGraph(dataclasses.replace(
                CFG, full_resolution_keyframes=window)), odom, cands)
        counts[window] = sum("estimate the odometry stiffness" in r.getMessage()
                             for r in caplog.records)
        accepted = sum(r.status == LoopStatus.ACCEPTED for r in og.loops)
    assert og.merged_keyframes >= 900
    assert counts[150] == counts[0] <= math.log2(accepted) + 1

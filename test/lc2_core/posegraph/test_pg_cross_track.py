"""[I] Loops on a long straight street: held across the street, not thrown away.

A drive east 150 m, north 100 m, then west 400 m down one straight street, with an odometry
whose heading drifts. Every 3 m a query is matched to the database (the truth every 5 m,
geotagged with 1 m of noise): on the street a quarter of the matches confuse the place with
one 60 m further along it. Where the gate's window holds only the street, no rigid fit is
observable: before cross-track loops those keyframes followed the odometry from the last
turn (as in the town of seed 11 with a VLP-16, where lc2 ended 0.6 m worse than its
odometry).
"""

from __future__ import annotations

import csv
import dataclasses
import math

import numpy as np
import pytest

from lc2_core.config import PoseGraphConfig
from lc2_core.evaluation.trajectory_metrics import ate_rmse
from lc2_core.geometry import yaw_matrix
from lc2_core.posegraph import GeotagLoop, LoopCandidate, OnlinePoseGraph, build_geotag_graph, solve
from lc2_core.posegraph.consistency import CROSS_TRACK, odometry_consistency
from lc2_core.posegraph.evaluate import evaluate_loops, write_report
from lc2_core.posegraph.graph import cross_track_edge, loop_factor
from lc2_core.posegraph.online import LoopStatus

CFG = PoseGraphConfig()
OFF = dataclasses.replace(CFG, consistency_cross_track=False)
STREET_START = 250  # keyframe where the west street begins


@pytest.fixture(scope="module")
def street(yaw_drift) -> dict:
    """The drive (1 m steps), its odometry drifting 0.012 deg of heading per metre, and its
    loops (``shifted``: the false ones)."""
    legs = [(0.0, 150), (math.pi / 2, 100), (math.pi, 400)]
    poses, p = [], np.zeros(3)
    for yaw, n in legs:
        for _ in range(n):
            poses.append(yaw_matrix(yaw, tuple(p)))
            p = p + np.array([math.cos(yaw), math.sin(yaw), 0.0])
    gt = np.stack(poses)
    odom = yaw_drift(gt, 0.012)
    rng = np.random.default_rng(4)
    db = np.arange(0, len(gt), 5)
    tags = gt[db, :3, 3] + rng.normal(0, 1.0, (len(db), 3)) * [1, 1, 0]
    loops, shifted = [], []
    for k in range(2, len(gt), 3):
        j = int(np.argmin(np.linalg.norm(tags[:, :2] - gt[k, :2, 3], axis=1)))
        false = k >= STREET_START and rng.random() < 0.25
        if false:  # the same street, 60 m on (12 images of 5 m), where there is one
            j = min(j + 12, len(db) - 1)
        loops.append(GeotagLoop(k, j, tags[j]))
        shifted.append(false)
    return {"gt": gt, "odom": odom, "loops": loops, "shifted": np.array(shifted)}


def _far(street: dict) -> np.ndarray:
    """The loops whose gate window (250 m of path) holds only the street."""
    return np.array([lp.keyframe >= STREET_START + 260 for lp in street["loops"]])


def _verdict(street: dict, loops: list[GeotagLoop], frame: float | None):
    lg = build_geotag_graph(street["odom"], loops, CFG)
    ia = np.array([lp.keyframe for lp in loops])
    return odometry_consistency(
        lg.odom_poses[ia], lg.path_length[ia], np.stack([lp.xyz[:2] for lp in loops]),
        np.ones(len(loops), dtype=bool), CFG,
        frame_yaw=None if frame is None else np.full(len(loops), frame))


def test_a_straight_street_is_held_across_only_with_a_known_frame(street) -> None:
    far = _far(street)
    without = _verdict(street, street["loops"], None)
    assert set(np.array(without.reason)[far]) == {"ambiguous"}
    assert np.isnan(without.street_yaw).all()
    v = _verdict(street, street["loops"], 0.0)  # odometry and map frames start together
    cross = np.array(v.reason) == CROSS_TRACK
    # the true loops and the ones 60 m along the street: both say where it is across
    assert cross[far].mean() > 0.9
    assert cross[far & street["shifted"]].mean() > 0.9
    heading = v.street_yaw[cross]
    assert np.all(np.abs(np.sin(heading)) < math.sin(math.radians(2.0)))  # the street runs west
    assert not v.ok[far].any()  # never whole
    # a frame turned past the tolerance (a street of another heading) holds nothing
    turned = _verdict(street, street["loops"], math.radians(40.0))
    assert CROSS_TRACK not in np.array(turned.reason)[far]


def test_a_parallel_street_as_likely_leaves_the_loops_ambiguous(street) -> None:
    """Every other query of the street matched to a street 60 m north (as many as the true
    ones): two lines of the same heading, the retrieval confusing streets; nothing far down
    the street is held."""
    far = _far(street)
    loops = [dataclasses.replace(lp, xyz=lp.xyz + np.array([0.0, 60.0, 0.0]))
             if lp.keyframe >= STREET_START and n % 2 else lp
             for n, lp in enumerate(street["loops"])]
    v = _verdict(street, loops, 0.0)
    assert CROSS_TRACK not in np.array(v.reason)[far]


def test_a_line_of_the_other_heading_is_no_rival(street) -> None:
    """The far end's queries matched to a street driven the other way (the seed 11 town:
    a street end matched to another street's far end): the known frame rules that line out
    and the true loops are still held across their street."""
    far = _far(street)
    end = np.flatnonzero(far)[-12:]
    loops = list(street["loops"])
    for n, i in enumerate(end):  # odometry running west, geotags running east 100 m south
        loops[i] = dataclasses.replace(loops[i], xyz=np.array([-150.0 + 3.0 * n, -20.0, 0.0]))
    v = _verdict(street, loops, 0.0)
    reason = np.array(v.reason)
    keep = far.copy()
    keep[end] = False
    assert (reason[keep] == CROSS_TRACK).mean() > 0.9
    assert CROSS_TRACK not in reason[end]


def test_a_cross_track_edge_is_free_along_its_street() -> None:
    lg = build_geotag_graph(np.eye(4)[None], [GeotagLoop(0, 0, np.zeros(3))], CFG)
    edge = cross_track_edge(lg.loops[0], math.radians(30.0))
    assert edge is not None
    factor = loop_factor(edge)
    values = lg.initial

    def whitened(offset: np.ndarray) -> float:
        v = type(values)(values)
        v.update(edge.key_a, type(values.atPose3(edge.key_a))(yaw_matrix(0.0, tuple(offset))))
        return float(np.linalg.norm(factor.whitenedError(v)))

    along = 10.0 * np.array([math.cos(math.radians(30.0)), math.sin(math.radians(30.0)), 0.0])
    across = 10.0 * np.array([-math.sin(math.radians(30.0)), math.cos(math.radians(30.0)), 0.0])
    assert whitened(across) == pytest.approx(10.0 / math.hypot(CFG.loop_sigma, CFG.geotag_sigma),
                                             rel=1e-3)
    assert whitened(along) < 0.11 * whitened(across)


def _street_error(poses: np.ndarray, gt: np.ndarray) -> float:
    """RMSE (m) over the far street's keyframes, in the map frame."""
    sel = slice(STREET_START + 260, None)
    return float(np.sqrt(np.mean(np.sum((poses[sel, :2, 3] - gt[sel, :2, 3]) ** 2, axis=1))))


def test_the_batch_solve_holds_the_street_and_beats_the_odometry(street) -> None:
    gt, odom = street["gt"], street["odom"]
    res = solve(build_geotag_graph(odom, street["loops"], CFG), CFG)
    off = solve(build_geotag_graph(odom, street["loops"], OFF), OFF)
    cross = np.array([d.accepted and d.cross_track for d in res.decisions])
    far = _far(street)
    assert cross[far].mean() > 0.8 and not any(d.cross_track for d in off.decisions)
    # the whole loops are the same ones either way
    whole = np.array([d.accepted and not d.cross_track for d in res.decisions])
    assert np.sum(whole != off.accepted) <= 2
    e_odom, e_on, e_off = (_street_error(p, gt) for p in (odom, res.poses, off.poses))
    assert e_on < 0.5 * e_off and e_on < 0.5 * e_odom
    assert ate_rmse(res.poses, gt) < ate_rmse(off.poses, gt) < ate_rmse(odom, gt)


def test_the_online_graph_holds_the_street_and_saves_it(street, tmp_path) -> None:
    gt, odom = street["gt"], street["odom"]
    runs = {}
    for name, cfg in (("on", CFG), ("off", OFF)):
        og = OnlinePoseGraph(cfg)
        by_kf = {lp.keyframe: lp for lp in street["loops"]}
        for i, pose in enumerate(odom):
            og.add_keyframe(0.1 * i, pose)
            if i in by_kf:
                og.add_loop(LoopCandidate(0.1 * i, i, by_kf[i].db_index, *by_kf[i].xyz))
        og.run_check()
        runs[name] = og
    on, off = runs["on"], runs["off"]
    held = [r for r in on.loops if r.status == LoopStatus.ACCEPTED and r.decision.cross_track]
    assert len(held) >= 0.6 * _far(street).sum()
    assert not any(r.decision.cross_track for r in off.loops)
    e_on, e_off, e_odom = (_street_error(p, gt) for p in (on.poses(), off.poses(), odom))
    assert e_on < 0.5 * e_off and e_on < 0.5 * e_odom
    on.save(tmp_path / "graph.npz")
    back = OnlinePoseGraph.load(tmp_path / "graph.npz")
    np.testing.assert_allclose(back.poses(), on.poses(), atol=1e-9)
    np.testing.assert_array_equal([r.decision.street_yaw for r in back.loops],
                                  [r.decision.street_yaw for r in on.loops])
    assert [r.status for r in back.loops] == [r.status for r in on.loops]


def test_eval_loops_counts_the_loops_held_across_the_street(street, tmp_path) -> None:
    """``lc2 eval loops``'s summary: the cross-track loops are counted, and the ones that
    confuse two places of the street count as false loops there."""
    gt, odom = street["gt"], street["odom"]
    stamps = 0.1 * np.arange(len(gt))
    cands = [LoopCandidate(stamps[lp.keyframe], lp.keyframe, lp.db_index, *lp.xyz)
             for lp in street["loops"]]
    db_xy = gt[np.arange(0, len(gt), 5), :2, 3]
    ev = evaluate_loops(stamps, odom, gt, cands, db_xy, CFG, methods=("information",))
    m = ev.summary()["methods"]["information"]
    dec = ev.decisions["information"]
    cross = np.array([d.accepted and d.cross_track for d in dec])
    assert m["n_cross_track"] == int(cross.sum()) >= 0.8 * _far(street).sum()
    # 60 m on is false (the last ones, clamped at the street's end, are nearer)
    assert ev.truth[cross & street["shifted"]].mean() < 0.1
    assert m["n_true_accepted"] < m["n_accepted"]
    # loops.csv: the street's heading for those, empty for the others
    write_report(ev, tmp_path / "report")
    with open(tmp_path / "report" / "loops.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    held = np.array([r["information_street_yaw"] != "" for r in rows])
    np.testing.assert_array_equal(held, cross)
    np.testing.assert_allclose([float(r["information_street_yaw"]) for r in rows
                                if r["information_street_yaw"]],
                               [d.street_yaw for d in dec if d.cross_track], atol=1e-6)

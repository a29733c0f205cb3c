"""[I] The odometry-consistency gate and the adversarial candidate streams.

A staircase drive through a grid (legs of 40-70 m, turning left and right) with a drifting
odometry; the "database" is the drive's own ground truth every 5 m, geotagged with GNSS-like
noise. Every adversary must be refused by the gate and by every method (at most 5 % of the
loops accepted, ATE within 1.05 x the odometry's); a true stream and a 90 % false mixture
must keep their true loops.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lc2_core.config import PoseGraphConfig
from lc2_core.evaluation.trajectory_metrics import ate_rmse
from lc2_core.geometry import yaw_matrix
from lc2_core.posegraph import GeotagLoop, build_geotag_graph, solve
from lc2_core.posegraph.adversarial import ADVERSARIAL_KINDS, adversarial_candidates
from lc2_core.posegraph.consistency import odometry_consistency
from lc2_core.posegraph.online import LoopStatus

CFG = PoseGraphConfig()


@pytest.fixture(scope="module")
def town(staircase) -> dict[str, np.ndarray]:
    gt, odom = staircase(900)
    rng = np.random.default_rng(1)
    db_idx = np.arange(0, len(gt), 5)
    db_gt = gt[db_idx, :3, 3] + rng.normal(0, 1.5, (len(db_idx), 3)) * [1, 1, 0]  # other lane
    tags = db_gt + rng.normal(0, 2.5, db_gt.shape)
    q = np.arange(3, len(gt), 5)
    return {"gt": gt, "odom": odom, "db_gt": db_gt, "tags": tags, "q": q}


def _stream(town: dict[str, np.ndarray], kind: str, ratio: float, seed: int = 0):
    q = town["q"]
    cands = adversarial_candidates(kind, q * 0.1, town["gt"][q, :3, 3], town["db_gt"],
                                   town["tags"], false_ratio=ratio, seed=seed,
                                   query_indices=q.tolist())
    loops = [GeotagLoop(c.query_index, c.db_index, c.xyz) for c in cands]
    truth = np.array([np.linalg.norm(town["gt"][c.query_index, :2, 3]
                                     - town["db_gt"][c.db_index, :2]) <= 15.0 for c in cands])
    return loops, truth


def test_adversarial_kinds_make_the_wrong_matches_they_name(town) -> None:
    q = town["q"]
    args = (q * 0.1, town["gt"][q, :3, 3], town["db_gt"], town["tags"])
    true = adversarial_candidates("shift", *args, false_ratio=0.0)
    assert len(true) == len(q)
    shifted = adversarial_candidates("shift", *args, shift_m=80.0)
    moved = [s.db_index - t.db_index for s, t in zip(shifted, true, strict=True)]
    # 80 m further along the database route (images 5 m apart plus lane noise: 13-17 images),
    # or back at the route's end
    assert all(13 <= abs(m) <= 17 for m in moved)
    assert sum(m > 0 for m in moved) > 0.8 * len(moved)
    hub = adversarial_candidates("hub", *args)
    assert len({c.db_index for c in hub}) == 1
    rand = adversarial_candidates("random", *args, false_ratio=0.5, seed=3)
    d = np.linalg.norm(town["gt"][q, :2, 3] - town["db_gt"][[c.db_index for c in rand], :2],
                       axis=1)
    assert np.sum(d >= 50.0) == round(0.5 * len(q)) and np.sum(d <= 10.0) == len(q) // 2
    with pytest.raises(Exception, match="unknown adversarial kind"):
        adversarial_candidates("nosuch", *args)
    assert set(ADVERSARIAL_KINDS) == {"shift", "random", "hub"}
    # the CLI keeps its own copy (importing the pose graph costs seconds at parser build)
    from lc2_core.cli.eval_loops import ADVERSARIAL_KINDS as CLI_KINDS

    assert CLI_KINDS == ADVERSARIAL_KINDS


def _gate(town, loops, cfg=CFG):
    lg = build_geotag_graph(town["odom"], loops, cfg)
    ia = np.array([lp.keyframe for lp in loops])
    return odometry_consistency(lg.odom_poses[ia], lg.path_length[ia],
                                np.stack([lp.xyz[:2] for lp in loops]),
                                np.ones(len(loops), dtype=bool), cfg)


def test_gate_keeps_a_true_stream_and_refuses_a_shifted_one(town) -> None:
    loops, truth = _stream(town, "shift", 0.0)
    v = _gate(town, loops)
    assert truth.mean() > 0.95 and v.ok[truth].mean() > 0.95
    loops, truth = _stream(town, "shift", 1.0)
    v = _gate(town, loops)
    assert v.ok[~truth].mean() <= 0.05
    assert {"ambiguous", "inconsistent"} >= set(np.array(v.reason)[~v.ok])


def test_loops_along_one_straight_street_wait_for_a_turn() -> None:
    """Loops along a straight 200 m street fit any shift along it: ambiguous, whatever
    their truth; the same loops around a corner are consistent."""
    odom = np.stack([yaw_matrix(0.0, (float(i), 0.0, 0.0)) for i in range(200)])
    loops = [GeotagLoop(i, i, np.array([i + 80.0, 0.0, 0.0])) for i in range(0, 200, 5)]
    lg = build_geotag_graph(odom, loops, CFG)
    ia = np.array([lp.keyframe for lp in loops])
    v = odometry_consistency(lg.odom_poses[ia], lg.path_length[ia],
                             np.stack([lp.xyz[:2] for lp in loops]), np.ones(len(ia), bool),
                             CFG)
    assert not v.ok.any() and set(v.reason) == {"ambiguous"}


@pytest.mark.parametrize("kind", ["shift", "random", "hub"])
@pytest.mark.parametrize("method", ["information", "gnc", "pcm"])
def test_every_method_refuses_an_all_false_stream(town, kind: str, method: str) -> None:
    loops, truth = _stream(town, kind, 1.0)
    res = solve(build_geotag_graph(town["odom"], loops, CFG), CFG, method)
    assert res.accepted[~truth].sum() <= 0.05 * (~truth).sum()
    assert ate_rmse(res.poses, town["gt"]) <= 1.05 * ate_rmse(town["odom"], town["gt"])
    # without the gate the same stream folds the trajectory (what the gate prevents)
    if kind == "shift" and method == "information":
        off = dataclasses.replace(CFG, consistency_gate=False)
        bad = solve(build_geotag_graph(town["odom"], loops, off), off, method)
        assert ate_rmse(bad.poses, town["gt"]) > 1.5 * ate_rmse(town["odom"], town["gt"])


def test_a_mixture_with_90_percent_false_keeps_precision_and_beats_the_odometry(town) -> None:
    loops, truth = _stream(town, "random", 0.9, seed=2)
    res = solve(build_geotag_graph(town["odom"], loops, CFG), CFG, "information")
    acc = res.accepted
    assert acc.sum() >= 0.5 * truth.sum() and (acc & truth).sum() >= 0.95 * acc.sum()
    assert ate_rmse(res.poses, town["gt"]) < ate_rmse(town["odom"], town["gt"])
    reasons = {d.reason for d in res.decisions}
    assert reasons & {"odometry_inconsistent", "odometry_ambiguous"}


@pytest.mark.parametrize(("kind", "ratio"), [("shift", 0.0), ("random", 0.9), ("shift", 1.0)])
def test_online_graph_decides_as_the_batch_solve(town, kind: str, ratio: float) -> None:
    """The online graph (gate on arrival, information test against the estimate, re-checks)
    never accepts more than 5 % of a false stream while it runs, keeps its precision on a
    mixture, and a final check ends with the batch decisions on the same candidates."""
    from lc2_core.posegraph import LoopCandidate, OnlinePoseGraph

    loops, truth = _stream(town, kind, ratio, seed=2)
    batch = solve(build_geotag_graph(town["odom"], loops, CFG), CFG, "information")
    og = OnlinePoseGraph(CFG)
    by_kf = {lp.keyframe: lp for lp in loops}
    for i, pose in enumerate(town["odom"]):
        og.add_keyframe(0.1 * i, pose)
        if i in by_kf:
            og.add_loop(LoopCandidate(0.1 * i, i, by_kf[i].db_index, *by_kf[i].xyz))
        live = np.array([r.status == LoopStatus.ACCEPTED for r in og.loops], dtype=bool)
        assert live[~truth[:len(live)]].sum() <= max(2, 0.05 * (~truth).sum())
    if truth.mean() > 0.5:
        assert live[truth].mean() > 0.9
    og.run_check()
    online = np.array([r.status == LoopStatus.ACCEPTED for r in og.loops])
    assert np.sum(online != batch.accepted) <= max(2, 0.03 * len(loops))
    assert online[~truth].sum() <= 0.05 * max(1, (~truth).sum())


@pytest.mark.parametrize("kind", ["random", "shift"])
def test_a_refused_bootstrap_leaves_the_odometry(town, kind: str) -> None:
    """An all-false stream: the bootstraps refuse every loop, and until a loop is accepted
    the online estimate is the odometry itself (before, the graph's anchor moved to the
    start of the solve, a fit of the loops just refused: 10 m off while localizing)."""
    from lc2_core.posegraph import LoopCandidate, OnlinePoseGraph

    loops, _ = _stream(town, kind, 1.0, seed=2)
    og = OnlinePoseGraph(CFG)
    by_kf = {lp.keyframe: lp for lp in loops}
    held, refused = 0, 0
    for i, pose in enumerate(town["odom"]):
        og.add_keyframe(0.1 * i, pose)
        if i in by_kf:
            og.add_loop(LoopCandidate(0.1 * i, i, by_kf[i].db_index, *by_kf[i].xyz))
        if not any(r.status == LoopStatus.ACCEPTED for r in og.loops):
            held += 1
            refused = max(refused, sum(r.status == LoopStatus.REJECTED for r in og.loops))
            np.testing.assert_allclose(og.latest_pose(), pose, atol=1e-4, err_msg=str(i))
    assert refused >= CFG.online_min_loops  # a bootstrap ran and refused its loops
    assert held > 0.9 * len(town["odom"])


def _scripted_stream(town, cfg: PoseGraphConfig, end: int, offset: np.ndarray | None = None
                     ) -> tuple[list, dict]:
    """none -> true loops -> wrong loops (keyframes 450-649: a random geotag 100-300 m away,
    or the true one moved by ``offset``) -> true loops, through an online graph; per
    keyframe the state and the corrected pose as the node publishes them with that
    keyframe's odometry (before its loop), and the demo report's
    :func:`~lc2_core.report.localization_summary` of them."""
    from lc2_core.geometry import path_length
    from lc2_core.posegraph import LoopCandidate, OnlinePoseGraph
    from lc2_core.report import localization_summary

    gt, odom = town["gt"][:end], town["odom"][:end]
    good, _ = _stream(town, "shift", 0.0)
    good_at = {lp.keyframe: lp for lp in good}
    rng = np.random.default_rng(5)
    og = OnlinePoseGraph(cfg)
    seen, published = [], []
    for i, pose in enumerate(odom):
        og.add_keyframe(0.1 * i, pose)
        seen.append((i, og.state))
        published.append(og.latest_pose()[:2, 3])
        if i in good_at and (i < 150 or 300 <= i < 450 or i >= 650):
            lp = good_at[i]
            og.add_loop(LoopCandidate(0.1 * i, i, lp.db_index, *lp.xyz))
        elif i in good_at and 450 <= i < 650:
            far = gt[i, :3, 3] + (np.r_[offset, 0.0] if offset is not None else np.r_[
                rng.uniform(100, 300) * np.array([np.cos(a := rng.uniform(0, 2 * np.pi)),
                                                  np.sin(a)]), 0.0])
            og.add_loop(LoopCandidate(0.1 * i, i, 9999, *far))
    summary = localization_summary([str(s) for _, s in seen], 0.1 * np.arange(end), 0.0,
                                   path_length(odom[:, :3, 3]), np.stack(published),
                                   odom[:, :2, 3], gt[:, :2, 3])
    return seen, summary


def test_localization_state_on_a_scripted_stream(town) -> None:
    """none -> true loops -> wrong loops -> true loops: not_localized, localizing (held),
    localized, lost after ``lost_after_loops`` disagreeing loops, localized again; the
    demo report's count of keyframes localized on a wrong solution is 0."""
    from lc2_core.posegraph import LocalizationState

    seen, summary = _scripted_stream(town, CFG, len(town["odom"]))
    states = [s for _, s in seen]
    assert states[0] == LocalizationState.NOT_LOCALIZED
    assert LocalizationState.LOCALIZING in states[:300]
    first = next(i for i, s in seen if s == LocalizationState.LOCALIZED)
    assert first < 450 and summary["first_localized"]["keyframe"] == first
    # the odometry steps are 1 m (with 0.3 deg yaw noise)
    assert summary["first_localized"]["distance_m"] == pytest.approx(first, abs=0.5)
    lost = [i for i, s in seen if s == LocalizationState.LOST]
    assert lost and 450 < lost[0] < 650
    assert seen[-1][1] == LocalizationState.LOCALIZED and min(lost) < 650 <= max(lost) + 200
    assert summary["wrong"]["keyframes"] == 0 and summary["wrong"]["judged"] > 300


def test_a_wrong_solution_is_counted_without_the_gate(town) -> None:
    """The same stream, its wrong loops all 150 m east of the truth, with every loop
    accepted (no gate, ``rejection: none``): they drag the solution away while the state
    says localized, and the report counts those keyframes (far more than the issue's 10)."""
    cfg = dataclasses.replace(CFG, consistency_gate=False, rejection="none")
    _, summary = _scripted_stream(town, cfg, 650, offset=np.array([150.0, 0.0]))
    wrong = summary["wrong"]
    assert summary["first_localized"]["keyframe"] < 450
    # measured: 196 keyframes, all in one run from keyframe 454 (errors 33 - 116 m against
    # an aligned odometry's 0.2 - 1.7 m); the gated run above: 0
    assert wrong["longest_run"] > 150 and wrong["keyframes"] == wrong["longest_run"]
    assert 450 <= wrong["first"] < 470


def _l_window(agree: int, noise_m: float, seed: int) -> tuple[np.ndarray, ...]:
    """40 loops along an L (two 100 m legs): ``agree`` of them (spread over both legs) put
    on their true place with ``noise_m`` of error, the rest on random points of a 300 m
    square."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 200.0, 40)
    xy = np.where(s[:, None] <= 100.0, np.c_[s, 0 * s], np.c_[100 + 0 * s, s - 100.0])
    poses = np.stack([yaw_matrix(0.0 if si <= 100 else np.pi / 2, (x, y, 0.0))
                      for si, (x, y) in zip(s, xy, strict=True)])
    targets = rng.uniform(-100.0, 200.0, (40, 2))
    true = np.linspace(0, 39, agree).round().astype(int)
    targets[true] = xy[true] + rng.normal(0, noise_m, (agree, 2))
    return poses, s, targets, true


@pytest.mark.parametrize("seed", range(3))
def test_an_agreement_that_chance_explains_is_refused(seed: int) -> None:
    """Four loose agreements among 40 loops are what random geotags make (refused as
    ambiguous by the chance test, consistency_nfa; at least three of them accepted without
    it); twelve tight ones are not chance."""
    loose = _l_window(4, 5.0, seed)
    tested = np.ones(40, dtype=bool)
    without = dataclasses.replace(CFG, consistency_nfa=1e12)
    v = odometry_consistency(*loose[:3], tested, without)
    assert v.ok[loose[3]].sum() >= 3
    v = odometry_consistency(*loose[:3], tested, CFG)
    assert not v.ok.any() and set(v.reason) == {"ambiguous"}
    tight = _l_window(12, 1.5, seed)
    v = odometry_consistency(*tight[:3], tested, CFG)
    assert v.ok[tight[3]].all() and v.ok.sum() <= 14  # (a random one may fall in)

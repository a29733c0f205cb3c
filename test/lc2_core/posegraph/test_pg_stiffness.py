"""[I] The odometry's rotation stiffness estimated from the loops (``adapt_odom_rot_sigma``).

A staircase drive through a grid (1 m keyframes, legs of 40-70 m turning left and right)
whose odometry has a yaw random walk of known rate; loops every 5 m whose targets carry
known noise. The estimator must recover the rate and the noise, fall back with too few
loops, and the solve with it on must not bend a good odometry (noisy targets, a stream of
false loops) beyond the odometry's own error.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from lc2_core.config import PoseGraphConfig
from lc2_core.evaluation.trajectory_metrics import ate_rmse
from lc2_core.posegraph import GeotagLoop, build_geotag_graph, solve
from lc2_core.posegraph.adversarial import adversarial_candidates
from lc2_core.posegraph.errors import PoseGraphError
from lc2_core.posegraph.stiffness import MAX_ROT_SIGMA, STIFF_FRACTION, estimate_odom_rot_sigma

CFG = PoseGraphConfig()
FIXED = dataclasses.replace(PoseGraphConfig(), adapt_odom_rot_sigma=False)
ADAPT = dataclasses.replace(FIXED, adapt_odom_rot_sigma=True)
MIN_ROT_SIGMA = STIFF_FRACTION * MAX_ROT_SIGMA  # the stiff end and the fallback: 0.01


def test_recovers_the_drift_rate_and_the_target_noise(staircase) -> None:
    """0.2 deg per sqrt(m) and 2 m target noise: over six drift realizations the median
    rate is within 2x of the truth (one realization of a random walk varies by ~3x either
    way) and the noise within 15 % every time; the sigma follows the rate."""
    q_true = math.radians(0.2) ** 2
    ratios = []
    for k in range(6):
        gt, odom = staircase(900, 0, 0.2, 0.0, drift_seed=100 + k)
        kf = np.arange(3, 900, 5)
        tgt = gt[kf, :2, 3] + np.random.default_rng(k).normal(0, 2.0, (len(kf), 2))
        est = estimate_odom_rot_sigma(odom, kf, tgt, CFG.loop_sigma)
        assert est.reason == "estimated" and not est.fallback and est.n_loops >= 170
        assert est.target_sigma_m == pytest.approx(2.0, rel=0.15)
        ratios.append(est.yaw_rate / q_true)
        expected = math.sqrt(est.yaw_rate) * CFG.loop_sigma / est.target_sigma_m
        assert est.raw_rot_sigma == pytest.approx(expected)
        assert est.rot_sigma == pytest.approx(min(max(expected, MIN_ROT_SIGMA), MAX_ROT_SIGMA))
    assert 0.5 <= float(np.median(ratios)) <= 2.0
    # the clamp follows the configured sigma (config/registered.yaml: 0.005 at loop_sigma 3)
    tight = estimate_odom_rot_sigma(odom, kf, tgt, 3.0, max_rot_sigma=0.005)
    assert tight.raw_rot_sigma == pytest.approx(est.raw_rot_sigma * 3.0 / CFG.loop_sigma)
    assert 0.0005 <= tight.rot_sigma <= 0.005


def test_no_drift_reads_as_none_and_too_few_loops_fall_back(staircase) -> None:
    gt, odom = staircase(900, 0, 0.0, 0.0, drift_seed=0)
    kf = np.arange(3, 900, 5)
    tgt = gt[kf, :2, 3] + np.random.default_rng(0).normal(0, 3.0, (len(kf), 2))
    est = estimate_odom_rot_sigma(odom, kf, tgt, CFG.loop_sigma)
    # a perfect odometry: the residuals have no structure along the path
    assert est.rot_sigma == MIN_ROT_SIGMA and est.yaw_rate == 0.0 and est.p_value > 0.05
    few = estimate_odom_rot_sigma(odom, kf[:9], tgt[:9], CFG.loop_sigma)
    assert few.fallback and few.reason == "too_few_loops" and few.rot_sigma == MIN_ROT_SIGMA
    near = estimate_odom_rot_sigma(odom, kf[:15], tgt[:15], CFG.loop_sigma)  # 70 m of path
    assert near.reason == "short_span" and near.rot_sigma == MIN_ROT_SIGMA
    assert estimate_odom_rot_sigma(odom, kf[:9], tgt[:9], 3.0, 0.005).rot_sigma == 0.0005
    assert math.isnan(few.to_dict()["yaw_rate"] or math.nan)
    with pytest.raises(PoseGraphError):
        estimate_odom_rot_sigma(odom, kf, tgt[:-1], CFG.loop_sigma)
    with pytest.raises(PoseGraphError):
        estimate_odom_rot_sigma(odom, np.array([len(odom)] * 10), tgt[:10], CFG.loop_sigma)


def test_noisy_targets_do_not_bend_a_good_odometry(staircase) -> None:
    """Targets with 4 m noise on an odometry good to 0.1 m: the paper's sigma lets them
    bend it (about 3x its error), the estimated one keeps it."""
    gt, odom = staircase(400, 2, 0.03, 0.002, drift_seed=2)
    kf = np.arange(3, 400, 8)
    tgt = gt[kf, :3, 3].copy()
    tgt[:, :2] += np.random.default_rng(2).normal(0, 4.0, (len(kf), 2))
    loops = [GeotagLoop(int(k), n, t) for n, (k, t) in enumerate(zip(kf, tgt, strict=True))]
    ate_odom = ate_rmse(odom, gt)
    fixed = solve(build_geotag_graph(odom, loops, FIXED), FIXED, "information")
    adapted = solve(build_geotag_graph(odom, loops, ADAPT), ADAPT, "information")
    assert fixed.odom_rot_sigma == FIXED.odom_sigma and fixed.stiffness is None
    assert ate_rmse(fixed.poses, gt) > 2.0 * ate_odom
    assert adapted.stiffness is not None and adapted.odom_rot_sigma == adapted.stiffness.rot_sigma
    assert adapted.odom_rot_sigma == MIN_ROT_SIGMA
    assert ate_rmse(adapted.poses, gt) <= 1.05 * ate_odom
    assert adapted.accepted.all()
    # a rotation sigma that is set is used as it is
    own = dataclasses.replace(ADAPT, odom_rot_sigma=0.05)
    kept = solve(build_geotag_graph(odom, loops, own), own, "information")
    assert kept.odom_rot_sigma == 0.05 and kept.stiffness is None


def test_an_all_false_stream_with_the_estimator_on_keeps_the_odometry(staircase) -> None:
    """Random wrong matches on a good odometry: with the consistency gate's chance test off
    (``consistency_nfa`` huge), 6 slip through the gate and the information test; with the
    paper's sigma they bend the drive (1.5x the odometry's error), with the estimate (too
    few loops: the fallback) it stays at the odometry's. The default gate refuses all."""
    gt, odom = staircase(400, 2, 0.03, 0.002, drift_seed=2)
    rng = np.random.default_rng(2)
    q = np.arange(3, 400, 8)
    db_gt = gt[::5, :3, 3]
    tags = db_gt + rng.normal(0, 2.5, db_gt.shape)
    cands = adversarial_candidates("random", q * 0.1, gt[q, :3, 3], db_gt, tags,
                                   false_ratio=1.0, seed=2, query_indices=q.tolist())
    loops = [GeotagLoop(c.query_index, c.db_index, c.xyz) for c in cands]
    ate_odom = ate_rmse(odom, gt)
    assert not solve(build_geotag_graph(odom, loops, FIXED), FIXED, "information").accepted.any()
    fixed_cfg, adapt_cfg = (dataclasses.replace(c, consistency_nfa=1e12) for c in (FIXED, ADAPT))
    fixed = solve(build_geotag_graph(odom, loops, fixed_cfg), fixed_cfg, "information")
    adapted = solve(build_geotag_graph(odom, loops, adapt_cfg), adapt_cfg, "information")
    assert 0 < fixed.accepted.sum() < 10
    assert ate_rmse(fixed.poses, gt) > 1.3 * ate_odom
    assert adapted.stiffness is not None and adapted.stiffness.reason == "too_few_loops"
    assert adapted.odom_rot_sigma == MIN_ROT_SIGMA
    assert ate_rmse(adapted.poses, gt) <= 1.05 * ate_odom


def test_the_online_graph_uses_the_sigma_its_bootstrap_chose(tmp_path: Path, staircase
                                                             ) -> None:
    """Online, the batch bootstrap chooses the sigma and iSAM2's odometry factors take it
    (the information test of every later loop uses that chain); it is saved with the graph
    and resumed; with the setting off the configured sigma stays."""
    from lc2_core.posegraph.candidates import LoopCandidate
    from lc2_core.posegraph.online import OnlinePoseGraph

    gt, odom = staircase(400, 2, 0.03, 0.002, drift_seed=2)
    kf = set(range(3, 400, 8))
    noise = np.random.default_rng(2).normal(0, 4.0, (400, 2))

    def drive(cfg: PoseGraphConfig) -> OnlinePoseGraph:
        g = OnlinePoseGraph(cfg)
        for k in range(400):
            g.add_keyframe(float(k), odom[k])
            if k in kf:
                xyz = gt[k, :3, 3].copy()
                xyz[:2] += noise[k]
                g.add_loop(LoopCandidate(float(k), k, k, float(xyz[0]), float(xyz[1]),
                                         float(xyz[2]), distance=0.1))
        return g

    adapted = drive(ADAPT)
    assert adapted.bootstrapped and adapted.odom_rot_sigma < ADAPT.odom_sigma
    fixed = drive(FIXED)
    assert fixed.odom_rot_sigma == FIXED.odom_sigma
    adapted.save(tmp_path / "g.npz")
    back = OnlinePoseGraph.load(tmp_path / "g.npz")
    assert back.odom_rot_sigma == adapted.odom_rot_sigma
    np.testing.assert_allclose(back.poses(), adapted.poses(), atol=1e-9)
    # the noisy targets bend the paper's chain more than the chosen one
    assert ate_rmse(adapted.poses(), gt) < ate_rmse(fixed.poses(), gt)
    # a saved sigma that is not a positive number is refused, naming it
    import json

    from lc2_core.posegraph.errors import GraphStateError

    with np.load(tmp_path / "g.npz") as f:
        arrays = {k: f[k] for k in f.files}
    meta = json.loads(bytes(arrays["meta"]).decode())
    arrays["meta"] = np.frombuffer(json.dumps({**meta, "odom_rot_sigma": -1.0}).encode(),
                                   dtype=np.uint8)
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(GraphStateError, match="odom_rot_sigma"):
        OnlinePoseGraph.load(tmp_path / "bad.npz")


def test_the_online_graph_re_estimates_as_its_loops_double(
        staircase, caplog: pytest.LogCaptureFixture) -> None:
    """A drifting odometry (0.3 deg per sqrt(m)) whose early bootstraps cannot yet tell
    its drift from the targets' noise (19 and 38 loops: the stiff end): re-solving each
    time the accepted loops double reaches the batch solve's sigma and trajectory (without
    it the online graph stayed stiff: 3.19 m against the batch's 0.50 m), in a logarithmic
    number of batch solves."""
    import logging

    from lc2_core.posegraph.candidates import LoopCandidate
    from lc2_core.posegraph.online import OnlinePoseGraph

    n = 1000
    gt, odom = staircase(n, 2, 0.3, 0.0, drift_seed=2)
    kf = list(range(3, n, 8))
    noise = np.random.default_rng(2).normal(0, 2.0, (n, 2))
    xyz = np.c_[gt[:, :2, 3] + noise, gt[:, 2, 3]]
    g = OnlinePoseGraph(ADAPT)
    with caplog.at_level(logging.INFO, logger="lc2_core.posegraph.online"):
        for k in range(n):
            g.add_keyframe(float(k), odom[k])
            if k in kf:
                g.add_loop(LoopCandidate(float(k), k, k, *map(float, xyz[k]), distance=0.1))
    batch = solve(build_geotag_graph(odom, [GeotagLoop(k, i, xyz[k]) for i, k in enumerate(kf)],
                                     ADAPT), ADAPT, "information")
    assert batch.odom_rot_sigma == ADAPT.odom_sigma  # 125 loops show the drift
    assert g.odom_rot_sigma == batch.odom_rot_sigma
    ate, ate_batch = ate_rmse(g.poses(), gt), ate_rmse(batch.poses, gt)
    assert ate <= 1.1 * ate_batch and ate < 0.2 * ate_rmse(odom, gt)
    resolves = sum("re-solving to estimate" in r.getMessage() for r in caplog.records)
    assert 1 <= resolves <= math.ceil(math.log2(len(kf)))

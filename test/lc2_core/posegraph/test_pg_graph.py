"""Batch graph: one true and one false loop on a drifting square, every method."""

from __future__ import annotations

import numpy as np
import pytest

from lc2_core.config import PoseGraphConfig
from lc2_core.evaluation.trajectory_metrics import ate_rmse
from lc2_core.posegraph import (
    GeotagLoop,
    LoopCandidate,
    PoseGraphError,
    UnknownKeyframeError,
    build_geotag_graph,
    candidates_to_loops,
    gate_candidates,
    solve,
)

# The paper's covariances (odometry 1e-2, loop 1e4), a stiffer odometry with tighter loops,
# and odometry stiffer in rotation than in translation; all with the start pose known
# (tight anchor).
CONFIGS = {
    "paper": PoseGraphConfig(anchor_sigma_m=0.01, anchor_rot_sigma=0.001),
    "tight": PoseGraphConfig(odom_sigma=0.01, loop_sigma=1.0, loop_inlier_radius_m=5.0,
                             anchor_sigma_m=0.01, anchor_rot_sigma=0.001),
    "stiff_rotation": PoseGraphConfig(odom_rot_sigma=0.01, loop_sigma=10.0,
                                      anchor_sigma_m=0.01, anchor_rot_sigma=0.001),
}


def test_odometry_noise_sigmas() -> None:
    from lc2_core.posegraph.graph import PLANAR_TILT_SIGMA, PLANAR_Z_SIGMA, odometry_noise

    three_d = PoseGraphConfig(mode="3d")
    np.testing.assert_allclose(odometry_noise(three_d).sigmas(), [0.1] * 6)
    np.testing.assert_allclose(odometry_noise(PoseGraphConfig(mode="3d", odom_rot_sigma=0.01)
                                              ).sigmas(), [0.01] * 3 + [0.1] * 3)
    # planar (default): roll, pitch and the vertical step are the odometry's, held tight
    np.testing.assert_allclose(odometry_noise(PoseGraphConfig(odom_rot_sigma=0.01)).sigmas(),
                               [PLANAR_TILT_SIGMA] * 2 + [0.01, 0.1, 0.1, PLANAR_Z_SIGMA])


def _loops(gt: np.ndarray) -> list[GeotagLoop]:
    n = len(gt)
    true = GeotagLoop(n - 1, 0, gt[0, :3, 3].copy())          # back at the start
    false = GeotagLoop(100, 1, gt[100, :3, 3] + [0.0, 40.0, 0.0])  # 40 m off
    return [true, false]


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_false_loop_rejected_with_reason_and_error_falls(drive, name):
    gt, odom = drive(drift_deg=0.1)
    cfg = CONFIGS[name]
    lg = build_geotag_graph(odom, _loops(gt), cfg, initial_map_odom=np.eye(4))
    res = solve(lg, cfg, "information")
    true, false = res.decisions
    assert true.accepted and true.reason == "accepted"
    assert not false.accepted and false.reason == "low_information"
    c2 = (cfg.loop_inlier_radius_m / cfg.loop_sigma) ** 2
    assert true.d2 <= c2 < false.d2
    assert false.info_norm < false.tau <= true.info_norm
    assert false.residual > 30.0  # the false loop keeps its 40 m offset
    assert ate_rmse(res.poses, gt, align=False) < 0.85 * ate_rmse(odom, gt, align=False)
    # Without rejection the false loop pulls the trajectory off.
    plain = solve(lg, cfg, "none")
    assert plain.accepted.all()
    assert np.abs(plain.poses[100, :3, 3] - res.poses[100, :3, 3]).max() > 0.2


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_gnc_and_pcm_agree(drive, name):
    gt, odom = drive(drift_deg=0.1)
    cfg = CONFIGS[name]
    lg = build_geotag_graph(odom, _loops(gt), cfg, initial_map_odom=np.eye(4))
    gnc, pcm = solve(lg, cfg, "gnc"), solve(lg, cfg, "pcm")
    assert gnc.accepted.tolist() == pcm.accepted.tolist() == [True, False]
    assert [d.reason for d in gnc.decisions] == ["accepted", "gnc_outlier"]
    assert [d.reason for d in pcm.decisions] == ["accepted", "pcm_inconsistent"]
    np.testing.assert_allclose(gnc.poses[:, :3, 3], pcm.poses[:, :3, 3], atol=0.05)


def test_unknown_keyframe_stamp_is_refused(square):
    stamps, gt, _ = square
    good = LoopCandidate(stamps[10], -1, 3, 1.0, 2.0, 0.0)
    bad = LoopCandidate(stamps[-1] + 7.0, -1, 4, 1.0, 2.0, 0.0)
    assert candidates_to_loops([good], stamps)[0].keyframe == 10
    with pytest.raises(UnknownKeyframeError, match="no keyframe within") as info:
        candidates_to_loops([good, bad], stamps)
    assert info.value.stamp == bad.query_stamp
    wrong_index = LoopCandidate(stamps[10], 11, 3, 1.0, 2.0, 0.0)
    with pytest.raises(UnknownKeyframeError):
        candidates_to_loops([wrong_index], stamps)
    with pytest.raises(UnknownKeyframeError):
        build_geotag_graph(gt, [GeotagLoop(len(gt), 0, np.zeros(3))], PoseGraphConfig())


def test_gates_and_bad_input():
    cfg = PoseGraphConfig(max_descriptor_distance=0.8, loop_top_k=1)
    cands = [LoopCandidate(1.0, -1, 0, 0, 0, 0, distance=0.5),
             LoopCandidate(1.0, -1, 1, 0, 0, 0, distance=0.5, rank=1),
             LoopCandidate(2.0, -1, 2, 0, 0, 0, distance=0.9),
             LoopCandidate(3.0, -1, 3, 0, 0, 0)]  # no distance: not gated
    assert gate_candidates(cands, cfg) == [None, "rank", "descriptor_gate", None]
    with pytest.raises(PoseGraphError):
        solve(build_geotag_graph(np.eye(4)[None], [], cfg), cfg, "magic")
    with pytest.raises(PoseGraphError):
        build_geotag_graph(np.full((3, 4, 4), np.nan), [], cfg)


def test_point_loop_factor_is_the_world_frame_offset_with_the_geotag_variance() -> None:
    """A position-only loop whitens ``t_i - g`` (world frame, rotation-free) by
    ``sqrt(loop_sigma^2 + geotag_sigma^2)`` horizontally and the free height sigma."""
    import gtsam

    from lc2_core.posegraph.graph import FREE_Z_SCALE, keyframe_key, loop_factor

    cfg = PoseGraphConfig(loop_sigma=3.0, geotag_sigma=4.0)
    lg = build_geotag_graph(np.eye(4)[None], [GeotagLoop(0, 7, np.array([10.0, 20.0, 1.0]))],
                            cfg, initial_map_odom=np.eye(4))
    factor = loop_factor(lg.loops[0])
    values = gtsam.Values()
    pose = gtsam.Pose3(gtsam.Rot3.Yaw(1.2), np.array([13.0, 16.0, 1.0]))  # 3 m east, 4 m south
    values.insert(keyframe_key(0), pose)
    sz = np.hypot(FREE_Z_SCALE * 3.0, 4.0)
    expected = np.array([3.0, -4.0, 0.0]) / np.array([5.0, 5.0, sz])  # hypot(3, 4) = 5
    np.testing.assert_allclose(factor.whitenedError(values), expected, atol=1e-9)
    assert list(factor.keys()) == [keyframe_key(0)]
    # the rotation does not change the residual
    values.update(keyframe_key(0), gtsam.Pose3(gtsam.Rot3.Yaw(-2.0), pose.translation()))
    np.testing.assert_allclose(factor.whitenedError(values), expected, atol=1e-9)


def test_loops_without_altitude_leave_the_height_to_the_odometry() -> None:
    """Geotag altitude is the noisiest coordinate (GNSS: 3 m): with tight horizontal loops
    (loop_sigma 3 m) the keyframes' heights must still follow the (flat) odometry."""
    from lc2_core.geometry import yaw_matrix

    rng = np.random.default_rng(0)
    odom = np.stack([yaw_matrix(0.0, (float(i), 0.0, 0.0)) for i in range(200)])
    loops = [GeotagLoop(i, i, np.array([i + rng.normal(0, 1), rng.normal(0, 1),
                                        rng.normal(0, 3)])) for i in range(0, 200, 5)]
    cfg = PoseGraphConfig(loop_sigma=3.0, odom_rot_sigma=0.005)
    res = solve(build_geotag_graph(odom, loops, cfg), cfg, "none")
    # without the anchor's tilt sigma the whole drive pitched: 2.2 m of height over 200 m;
    # now only the odometry's loose height (0.1 m per step) lets the loops bend it a little
    assert np.ptp(res.poses[:, 2, 3]) < 0.5


def test_drive_outside_the_database_coverage_solves_without_an_indeterminate_system() -> None:
    """[M] A 300 m straight drive whose loops all point to geotags of another area 2 km
    away: GTSAM's Cholesky called the system indeterminate (in the Bayes tree built to size
    the marginals), and both the batch solve and the online bootstrap raised. Now the
    marginals fall back to QR and both finish."""
    from lc2_core.geometry import yaw_matrix
    from lc2_core.posegraph import LoopCandidate, OnlinePoseGraph

    rng = np.random.default_rng(0)
    n = 300
    odom = np.stack([yaw_matrix(0.0, (float(i), 0.0, 0.0)) for i in range(n)])
    loops = [GeotagLoop(i, int(rng.integers(0, 400)), np.array([*rng.uniform(2000, 2500, 2),
                                                                  30.0]))
             for i in range(5, n, 5)]
    cfg = PoseGraphConfig()
    res = solve(build_geotag_graph(odom, loops, cfg), cfg, "information")
    assert np.all(np.isfinite(res.poses))
    og = OnlinePoseGraph(cfg)
    by_kf = {lp.keyframe: lp for lp in loops}
    for i in range(n):
        og.add_keyframe(0.1 * i, odom[i])
        if i in by_kf:
            og.add_loop(LoopCandidate(0.1 * i, i, by_kf[i].db_index, *by_kf[i].xyz))
    assert np.all(np.isfinite(og.poses()))


@pytest.mark.parametrize("method", ["information", "gnc", "pcm"])
def test_planar_mode_holds_the_odometry_height_under_altitude_noise(method: str) -> None:
    """[I] Geotags with 3 m altitude noise and a drifting odometry on a 2 % slope: with
    ``mode: planar`` (the default) the corrected height follows the odometry (whose height
    is right) within 0.5 m, for every method, with the paper's sigmas and with tight loops;
    ``mode: 3d`` with altitude loops moves it by metres (what planar prevents)."""
    from lc2_core.geometry import yaw_matrix

    rng = np.random.default_rng(3)
    gt, odom = [], []
    yaw_o = 0.0
    for i in range(400):
        yaw = 0.0 if i < 200 else np.pi / 2
        p = (float(min(i, 200)), float(max(0, i - 200)), 0.02 * i)
        gt.append(yaw_matrix(yaw, p))
    gt = np.stack(gt)
    rel = np.linalg.inv(gt[:-1]) @ gt[1:]
    odom = [gt[0]]
    for r in rel:
        yaw_o = np.radians(0.05)
        odom.append(odom[-1] @ yaw_matrix(yaw_o) @ r)
    odom = np.stack(odom)
    loops = [GeotagLoop(i, i, gt[i, :3, 3] + rng.normal(0, [1.0, 1.0, 3.0]))
             for i in range(0, 400, 5)]
    for cfg in (PoseGraphConfig(), PoseGraphConfig(loop_sigma=3.0, odom_rot_sigma=0.005)):
        res = solve(build_geotag_graph(odom, loops, cfg), cfg, method)
        assert res.accepted.mean() > 0.9
        dz = res.poses[:, 2, 3] - gt[:, 2, 3]
        assert np.sqrt(np.mean((dz - dz.mean()) ** 2)) < 0.5, method
    cfg3 = PoseGraphConfig(mode="3d", loop_use_altitude=True, loop_sigma=3.0)
    res = solve(build_geotag_graph(odom, loops, cfg3), cfg3, "none")
    dz = res.poses[:, 2, 3] - gt[:, 2, 3]
    assert np.sqrt(np.mean((dz - dz.mean()) ** 2)) > 0.5

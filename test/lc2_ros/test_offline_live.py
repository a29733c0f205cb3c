"""Offline == live: ``lc2 offline`` and ``lc2 launch`` + ``lc2 replay`` (outputs collected
by ``lc2 record`` and the pose graph the node saves at shutdown) on the same short
synthetic bag give the same keyframes, candidates and accepted loops, and trajectories
equal within a small tolerance.

The database holds the range descriptors of the replayed session's own scans at its image
instants, so retrieval finds revisited places whatever the shipped model's training and
the run has accepted loops to compare.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lc2_core.config import config_from_dict
from lc2_core.errors import Lc2Error

TINY = {
    "sensor": {"preset": "vlp-16", "columns": 512},
    "sim": {"blocks_x": 2, "blocks_y": 2, "route_length_m": 150.0, "sessions": ["night"],
            "odom_heading_error_deg": 4.0, "image_spacing_m": 2.0, "write_png": False},
    "model": {"inference": "eager", "threads": 1},
    # with the default 3, the bootstrap took a GNSS-outlier geotag near the start together
    # with two true loops, and every later true loop failed the test (ATE 58 m)
    # a 150 m route: bootstrap on loops 30 m apart (default 100 m, which under load put the
    # live bootstrap after the last odometry sample)
    "pose_graph": {"online_min_loops": 5, "online_min_span_m": 30.0},
    # loops registered to their images (the retrieval node also takes lc2/range_image)
    "registration": {"enabled": True},
}


@pytest.mark.timeout(240)
def test_offline_equals_live(self_database, own_ros_domain: int, tmp_path: Path) -> None:
    from lc2_core.demo import live_run_folder, run_live
    from lc2_core.offline import BagInput, run_offline
    from lc2_core.sim import simulate

    cfg = config_from_dict(TINY)
    simulate(cfg, tmp_path / "ds", progress=False)
    db = self_database(tmp_path / "ds", "night", cfg, tmp_path / "db")
    cfg = config_from_dict({**TINY, "database": {"path": str(db)}})
    bag = tmp_path / "ds" / "night" / "bag"

    off = run_offline(BagInput(bag), cfg, tmp_path / "offline", progress=False)
    try:
        live_out = run_live(cfg, bag, db, tmp_path / "live", rate=4.0, start_timeout_s=90.0,
                            drain_timeout_s=60.0, expect_all=True)
    except Lc2Error as exc:  # show what the processes said
        logs = sorted((tmp_path / "live").rglob("*.log"))
        pytest.fail(f"{exc}\n" + "\n".join(f"--- {p.name}\n{p.read_text()[-1500:]}"
                                           for p in logs))
    live = live_run_folder(cfg, bag, live_out, tmp_path / "live_run")

    # every message went through: all delivered, no drops in any node
    c = live.counts
    assert c["sent_odom"] == c["received_odom_range_image"] == c["received_odom_pose_graph"] \
        == off.counts["odom"] == len(off.odom)
    assert c["sent_points"] == c["received_points"] == off.counts["scans"]
    assert live.drops == {}
    # same keyframes (the pose graph's), same queries, same candidates
    assert len(off.keyframes) > 50
    np.testing.assert_array_equal(live.keyframes.stamps, off.keyframes.stamps)
    assert [q[1] for q in live.queries] == [q[1] for q in off.queries]
    assert [(round(c.query_stamp, 6), c.db_index, c.rank) for c in live.candidates] == \
        [(round(c.query_stamp, 6), c.db_index, c.rank) for c in off.candidates]
    np.testing.assert_allclose([c.distance for c in live.candidates],
                               [c.distance for c in off.candidates], atol=1e-4)
    # the same registered targets (with this 16-beam LiDAR 7 of the 26 best matches pass
    # the fit's checks: sparse scans score worse)
    assert off.counts["registration.ok"] >= 3
    np.testing.assert_allclose([c.xyz for c in live.candidates],
                               [c.xyz for c in off.candidates], atol=1e-6)
    # same accepted loops, same verdicts
    assert len(off.accepted) >= 5
    assert [(r.keyframe, r.candidate.db_index, r.status) for r in live.loops] == \
        [(r.keyframe, r.candidate.db_index, r.status) for r in off.loops]
    # final corrected keyframes within 5 cm (iSAM2's update order follows the live message
    # timing)
    err = np.linalg.norm(live.keyframes_corrected.positions - off.keyframes_corrected.positions,
                         axis=1)
    assert err.max() < 0.05
    np.testing.assert_array_equal(live.corrected.stamps, off.corrected.stamps)
    # the corrected odometry stream follows the live timing: the node applies each loop
    # update when retrieval delivers it, a few odometry samples later than the offline run,
    # and iSAM2's intermediate estimates depend on that order (seen: 1-37 cm apart at the
    # last sample while the final graphs agree within 5 cm). So the last live sample must
    # carry most of the offline correction, which here moves the pose by metres.
    last_l, last_o = live.corrected.poses[-1], off.corrected.poses[-1]
    moved = np.linalg.norm(last_o[:3, 3] - off.odom.poses[-1][:3, 3])
    assert moved > 1.0
    assert np.linalg.norm(last_l[:3, 3] - last_o[:3, 3]) < 0.25 * moved
    cos = (np.trace(last_l[:3, :3].T @ last_o[:3, :3]) - 1.0) / 2.0
    assert np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) < 2.0

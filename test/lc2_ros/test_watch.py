"""lc2_ros.watch: when the suite counts as drained."""

from __future__ import annotations

from lc2_ros.watch import NODE_NAMES, drained


def _latest() -> dict[str, dict[str, str]]:
    ri, enc, ret, pg = NODE_NAMES
    latest = {ri: {"out.lc2/range_image.total": "10", "in.odom.total": "50"},
              enc: {"in.lc2/range_image.total": "10", "out.lc2/descriptor.total": "4"},
              ret: {"in.lc2/descriptor.total": "4", "out.lc2/loop_candidates.total": "4"},
              pg: {"in.lc2/loop_candidates.total": "4", "in.odom.total": "49"}}
    return latest


def test_drained_follows_the_stage_chain() -> None:
    assert drained(_latest())
    lagging = _latest()
    lagging["lc2/retrieval_node"]["in.lc2/descriptor.total"] = "3"
    assert not drained(lagging)
    missing = _latest()
    del missing["lc2/encoder_node"]
    assert not drained(missing)


def test_drained_waits_for_expected_counters() -> None:
    latest = _latest()
    assert drained(latest, {"lc2/range_image_node:in.odom.total": 50})
    # the pose graph has 49 of the 50 replayed odometry messages: not drained yet
    assert not drained(latest, {"lc2/pose_graph_node:in.odom.total": 50})
    latest["lc2/pose_graph_node"]["in.odom.total"] = "50"
    assert drained(latest, {"lc2/pose_graph_node:in.odom.total": 50})

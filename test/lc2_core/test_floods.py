"""[M] Floods of loop candidates are bounded: a huge table is refused at once, and a keyframe
holds at most ``pose_graph.max_loops_per_keyframe`` loops, so neither blocks the pose graph
nor stays in its saved state."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lc2_core.config import Config
from lc2_core.geometry import yaw_matrix
from lc2_core.pipeline import PoseGraphStage
from lc2_core.posegraph.candidates import LoopCandidate
from lc2_core.posegraph.errors import LoopLimitError
from lc2_core.posegraph.online import OnlinePoseGraph

S = 1_000_000_000


def _stage() -> PoseGraphStage:
    stage = PoseGraphStage(Config())
    for i in range(30):
        stage.on_odom(i * S, yaw_matrix(0.0, (float(i), 0.0, 0.0)))
    return stage


def test_a_200k_row_table_is_refused_without_touching_the_graph() -> None:
    """One 200k-row table blocked the pose-graph node for 55 s and stayed in the graph (a
    42 MB saved state); now it is dropped whole, at once."""
    stage = _stage()
    flood = [LoopCandidate(10.0, -1, j, 1.0 * j, 0.0, 0.0, rank=j) for j in range(200_000)]
    with pytest.raises(LoopLimitError, match="200000 rows") as info:
        stage.on_candidates(10 * S, flood)
    assert info.value.reason == "too_many_candidates"
    assert stage.graph.loops == []  # refused before any row reached the graph
    # a normal result (retrieval.top_k rows) still goes through
    res = stage.on_candidates(10 * S, flood[:5])
    assert res is not None and len(res.records) == 5


def test_a_keyframe_holds_a_bounded_number_of_loops(tmp_path: Path) -> None:
    stage = _stage()
    limit = stage.graph.cfg.max_loops_per_keyframe
    dropped = 0
    for n in range(3 * limit):
        try:
            stage.on_candidates(12 * S, [LoopCandidate(12.0, -1, n, 12.0, 0.0, 0.0)])
        except LoopLimitError as exc:
            assert exc.reason == "loops_per_keyframe"
            dropped += 1
    assert dropped == 2 * limit and len(stage.graph.loops) == limit
    stage.graph.save(tmp_path / "g.npz")
    again = OnlinePoseGraph.load(tmp_path / "g.npz")
    with pytest.raises(LoopLimitError):  # the bound survives a restart
        again.add_loop(LoopCandidate(12.0, -1, 999, 12.0, 0.0, 0.0))
    assert np.isfinite(again.poses()).all()

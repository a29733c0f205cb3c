"""The loop-decision table: one row per record of an integrated query, in its layout."""

from __future__ import annotations

import math

import numpy as np

from lc2_core import decision_table
from lc2_core.pipeline import LoopResult
from lc2_core.posegraph.candidates import LoopCandidate
from lc2_core.posegraph.graph import LoopDecision
from lc2_core.posegraph.online import LoopRecord, LoopStatus


def test_rows_carry_each_candidate_and_its_status() -> None:
    recs = [LoopRecord(LoopCandidate(12.5, -1, 7, 1.0, -2.0, 0.5, yaw=0.25, distance=0.4,
                                     rank=0), 3, LoopStatus.ACCEPTED,
                       LoopDecision(True, "accepted")),
            LoopRecord(LoopCandidate(12.5, -1, 900, 40.0, 2.0, 0.0, rank=1), 3,
                       LoopStatus.REJECTED, LoopDecision(False, "descriptor_gate"))]
    table = decision_table.encode(LoopResult(12_500_000_000, 3, recs, np.eye(4)))
    assert table.dtype == decision_table.DTYPE and table.dtype.itemsize == 50
    assert table["db_index"].tolist() == [7, 900]
    assert table["rank"].tolist() == [0, 1]
    assert table["keyframe"].tolist() == [3, 3]
    assert table["status"].tolist() == [1, 2]
    assert table["version"].tolist() == [decision_table.VERSION] * 2
    np.testing.assert_allclose(table[["x", "y", "z"]].tolist(), [(1.0, -2.0, 0.5),
                                                                 (40.0, 2.0, 0.0)])
    assert table["yaw"][0] == 0.25 and math.isnan(table["yaw"][1])
    assert np.isclose(table["distance"][0], 0.4) and math.isnan(table["distance"][1])


def test_an_empty_query_is_an_empty_table() -> None:
    table = decision_table.encode(LoopResult(5, -1, [], np.eye(4)))
    assert table.shape == (0,) and table.dtype == decision_table.DTYPE

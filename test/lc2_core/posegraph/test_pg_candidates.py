"""Loop-candidate files and the ground-truth candidate generator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lc2_core.posegraph import (
    CandidateFileError,
    LoopCandidate,
    PoseGraphError,
    candidates_from_ground_truth,
    read_candidates,
    write_candidates,
)

CANDS = [
    LoopCandidate(1700000000.123456789, 4, 17, 10.5, -3.25, 1.0, yaw=0.5, distance=0.31,
                  rank=0),
    LoopCandidate(1700000001.5, -1, 2, 0.0, 0.0, 0.0),  # yaw and distance unknown (NaN)
]


@pytest.mark.parametrize("suffix", [".csv", ".json"])
def test_round_trip(tmp_path, suffix):
    path = tmp_path / f"c{suffix}"
    write_candidates(path, CANDS)
    back = read_candidates(path)
    assert len(back) == 2
    assert back[0] == CANDS[0]
    assert back[1].query_index == -1 and math.isnan(back[1].yaw)
    assert math.isnan(back[1].distance)
    assert not list(tmp_path.glob(".*tmp"))  # atomic: no temporary left behind


def test_bad_files(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("query_stamp,db_index,x,y,z\n1.0,3,abc,0,0\n")
    with pytest.raises(CandidateFileError, match=r"bad.csv:2: x='abc'"):
        read_candidates(p)
    p.write_text("a,b\n1,2\n")
    with pytest.raises(CandidateFileError, match="header"):
        read_candidates(p)
    j = tmp_path / "bad.json"
    j.write_text('{"format": "other"}')
    with pytest.raises(CandidateFileError, match="not an lc2-loop-candidates"):
        read_candidates(j)
    with pytest.raises(CandidateFileError, match="cannot read"):
        read_candidates(tmp_path / "missing.csv")
    with pytest.raises(PoseGraphError):
        LoopCandidate(float("nan"), 0, 0, 0, 0, 0)


def test_ground_truth_generator_ratio():
    q = np.c_[np.arange(100.0) * 5, np.zeros(100), np.zeros(100)]
    db = np.c_[np.arange(200.0) * 2.5 + 1.0, np.full(200, 2.0), np.zeros(200)]
    tags = db + np.array([0.5, 0.0, 0.0])
    cands = candidates_from_ground_truth(np.arange(100.0), q, db, tags, false_ratio=0.54,
                                         seed=3)
    assert len(cands) == 100
    d = np.array([np.linalg.norm(q[c.query_index, :2] - db[c.db_index, :2]) for c in cands])
    assert (d <= 10.0).sum() == 46 and (d[d > 10.0] > 25.0).all()
    assert all(c.x == tags[c.db_index, 0] and math.isnan(c.distance) for c in cands)
    again = candidates_from_ground_truth(np.arange(100.0), q, db, tags, false_ratio=0.54,
                                         seed=3)
    assert [c.db_index for c in again] == [c.db_index for c in cands]

"""The real parking-garage pose graph: it loads, optimises, and survives 30 % false loops.

The rejection test uses the first 300 vertices (103 real loops among them) to stay fast;
the full graph's numbers (PCM: 6593 loops, 1978 false) are in the README
(``bench/bench_posegraph.py``, ``garage``).
"""

from __future__ import annotations

import numpy as np
import pytest

from lc2_core.config import PoseGraphConfig
from lc2_core.posegraph import PoseGraphError, inject_false_loops, read_g2o, solve


@pytest.fixture(scope="module")
def garage(real_data):
    return real_data / "pose_graphs" / "parking-garage.g2o"


def test_garage_loads_and_optimises(garage):
    full = read_g2o(garage)
    assert len(full.keyframe_keys) == 1661 and len(full.loops) == 6275 - 1660
    sub = read_g2o(garage, max_vertices=300)
    res = solve(sub, PoseGraphConfig(), "none")
    chi2 = np.array([d.chi2 for d in res.decisions])
    assert np.median(chi2) < 0.01  # the real loops agree with the optimised graph
    start = sub.poses(sub.initial)
    assert np.abs(res.poses[0] - start[0]).max() < 1e-3  # gauge held


@pytest.mark.parametrize(("method", "reason"), [("information", "low_information"),
                                              ("pcm", "pcm_inconsistent")])
def test_garage_injected_false_loops_precision(garage, method, reason):
    cfg = PoseGraphConfig()
    sub = read_g2o(garage, cfg, max_vertices=300)
    noisy, truth = inject_false_loops(sub, 0.3, seed=0)
    assert len(noisy.loops) == 103 and truth.sum() == 72
    res = solve(noisy, cfg, method)
    acc = res.accepted
    assert (acc & truth).sum() / acc.sum() >= 0.9
    assert (acc & truth).sum() / truth.sum() >= 0.9
    # every rejection carries the method's reason (PCM keeps one false loop here)
    assert {d.reason for d in res.decisions if not d.accepted} == {reason}


def test_bad_g2o(tmp_path):
    p = tmp_path / "bad.g2o"
    p.write_text("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nEDGE_SE3:QUAT 0 5 0 0 0 0 0 0 1 " +
                 " ".join(["1"] * 21) + "\n")
    with pytest.raises(PoseGraphError, match="unknown vertex"):
        read_g2o(p)
    p.write_text("VERTEX_SE3:QUAT 0 0 0 x\n")
    with pytest.raises(PoseGraphError, match="bad VERTEX"):
        read_g2o(p)

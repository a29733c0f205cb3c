"""``lc2 eval g2o`` on the real garage graph's first 300 vertices with 30 % false loops."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lc2_core.cli.main import main
from lc2_core.config import PoseGraphConfig
from lc2_core.posegraph import read_g2o
from lc2_core.posegraph.g2o_eval import evaluate_g2o
from lc2_core.trajectory import read_tum


def test_eval_g2o_cli(real_data, tmp_path, capsys):
    g2o = real_data / "pose_graphs" / "parking-garage.g2o"
    out = tmp_path / "run"
    assert main(["eval", "g2o", str(g2o), "--max-vertices", "300", "--inject", "0.3",
                 "--methods", "pcm", "none", "--json", str(tmp_path / "g.json"),
                 "--out", str(out)]) == 0
    doc = json.loads((tmp_path / "g.json").read_text())
    assert (doc["vertices"], doc["loops"], doc["false_loops"]) == (300, 103, 31)
    pcm, none = doc["methods"]["pcm"], doc["methods"]["none"]
    assert pcm["precision"] >= 0.9 and pcm["recall"] >= 0.9
    assert none["n_accepted"] == 103 and none["precision"] == pytest.approx(72 / 103)
    # the corrected poses keep the file's vertex ids as stamps; PCM's keep the first pose
    traj = read_tum(out / "pcm.tum")
    assert len(traj) == 300 and traj.stamps[0] == 0.0 and traj.stamps[-1] == 299.0
    sub = read_g2o(g2o, max_vertices=300)
    start = sub.initial.atPose3(sub.keyframe_keys[0]).translation()
    assert np.abs(traj.positions[0] - start).max() < 1e-3
    rows = (out / "loops.csv").read_text().splitlines()
    assert rows[0] == "vertex_a,vertex_b,true,pcm,pcm_reason,none,none_reason"
    assert len(rows) == 104 and sum(r.split(",")[2] == "0" for r in rows[1:]) == 31
    assert (out / "loops.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "pcm" in capsys.readouterr().out


def test_eval_g2o_without_injection_and_bad_truth(real_data):
    g = read_g2o(real_data / "pose_graphs" / "parking-garage.g2o", max_vertices=300)
    ev = evaluate_g2o(g, PoseGraphConfig(), ("none",))
    s = ev.summary()
    assert s["false_loops"] is None and s["methods"]["none"]["precision"] is None
    assert s["methods"]["none"]["recall"] == 1.0
    with pytest.raises(ValueError, match="entries for 72 loops"):
        evaluate_g2o(g, PoseGraphConfig(), ("none",), np.ones(3, bool))

"""``lc2 eval loops`` end to end on a tiny simulated town, with scan-to-image registration."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from lc2_core.cli.main import main
from lc2_core.config import config_from_dict, unflatten
from lc2_core.dataset import open_dataset
from lc2_core.posegraph.candidates import read_candidates

TINY = {"sim.blocks_x": 2, "sim.blocks_y": 2, "sim.block_min_m": 40.0,
        "sim.block_max_m": 50.0, "sim.route_length_m": 200.0, "sim.scan_spacing_m": 1.0,
        "sim.image_spacing_m": 5.0, "sim.examples": 0, "sim.sessions": ["day2", "night"],
        "sim.write_bags": False, "sim.write_png": False}


@pytest.fixture(scope="module")
def town(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from lc2_core.sim import simulate

    out = tmp_path_factory.mktemp("evl") / "ds"
    simulate(config_from_dict(unflatten(TINY)), out, progress=False)
    return out


def _across_errors(ds_path: Path, cands_csv: Path) -> np.ndarray:
    """Per loop: how far the target's shift from the geotag, across the image's view, is
    from the query's true offset from the camera (the geotag's GNSS error is not what the
    registration measures, so it is left out)."""
    ds = open_dataset(ds_path)
    q = ds.session("night").gt.positions
    db = ds.session("day2")
    cam, tags = db.camera_gt.positions, db.geotags.xyz
    out = []
    for c in read_candidates(cands_csv):
        left = np.array([-math.sin(c.yaw), math.cos(c.yaw)])
        true = (q[c.query_index, :2] - cam[c.db_index, :2]) @ left
        moved = (c.xyz[:2] - tags[c.db_index, :2]) @ left
        out.append(abs(float(true - moved)))
    return np.array(out)


def test_eval_loops_with_registration(town: Path, tmp_path: Path,
                                      capsys: pytest.CaptureFixture) -> None:
    args = ["eval", "loops", "--data", str(town), "--gt-candidates", "0", "--methods",
            "information", "pcm"]
    assert main([*args, "--json", str(tmp_path / "plain.json"), "--out",
                 str(tmp_path / "plain")]) == 0
    assert main([*args, "--register", "--json", str(tmp_path / "reg.json"), "--out",
                 str(tmp_path / "reg")]) == 0
    printed = capsys.readouterr().out
    assert "registration:" in printed
    plain = json.loads((tmp_path / "plain.json").read_text())
    # the table prints the odometry rotation sigma each method's solve used, as the JSON
    for name, m in plain["methods"].items():
        row = next(ln for ln in printed.splitlines() if ln.startswith(name))
        assert f"{m['odom_rot_sigma']:.3f}" in row.split()[7]
        assert row.split()[7].endswith("*") == (m["stiffness"] is not None)
        # the map-frame error, printed beside the aligned ATE: never below it (the aligned
        # one is the least over rigid motions)
        assert row.split()[5] == f"{m['ate_map_rmse']:.2f}"
        assert m["ate_map_rmse"] >= m["ate_rmse"] - 1e-9
    reg = json.loads((tmp_path / "reg.json").read_text())
    assert "registration" not in plain
    r = reg["registration"]
    assert r["n"] == reg["raw"]["n"] > 10 and r["n_used"] >= 0.6 * r["n"]
    assert sum(r["reasons"].values()) == r["n"]
    rows = list(csv.DictReader((tmp_path / "reg" / "registration.csv").open()))
    assert len(rows) == r["n"] and sum(int(x["used"]) for x in rows) == r["n_used"]
    # the registered targets lie nearer the queries across the view than the geotags do
    before = _across_errors(town, tmp_path / "plain" / "candidates.csv")
    after = _across_errors(town, tmp_path / "reg" / "candidates.csv")
    assert np.median(after) < 0.6 * np.median(before)
    # registering a file of registered candidates gives the same targets (not moved twice)
    assert main([*args[:4], "--candidates", str(tmp_path / "reg" / "candidates.csv"),
                 "--register", "--json", str(tmp_path / "again.json"), "--out",
                 str(tmp_path / "again")]) == 0
    np.testing.assert_allclose(
        [c.xyz for c in read_candidates(tmp_path / "again" / "candidates.csv")],
        [c.xyz for c in read_candidates(tmp_path / "reg" / "candidates.csv")], atol=1e-3)
    # no false loops here: every method keeps them all either way
    for doc in (plain, reg):
        assert doc["methods"]["pcm"]["precision"] == 1.0

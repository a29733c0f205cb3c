"""The demo on a tiny town: sim (cached), live nodes + replay + record, report.

The demo runs with a test-sized config and a database of the query session's own range
descriptors (``run_demo(database=...)``, as ``--database`` does), so retrieval finds the
revisited places whatever the shipped model's training; the check is that the whole chain
(replayed bag -> live nodes -> recording -> report) corrects the drifting odometry and
reports numbers computed from its own files.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lc2_core.config import config_from_dict

TINY = {
    "sensor": {"preset": "vlp-16", "columns": 512},
    "sim": {"blocks_x": 2, "blocks_y": 2, "route_length_m": 150.0,
            "odom_heading_error_deg": 4.0, "image_spacing_m": 2.0, "write_png": False},
    "model": {"inference": "eager", "threads": 1},
    # with the default 3, the bootstrap took a GNSS-outlier geotag near the start together
    # with two true loops, and every later true loop failed the test (ATE 58 m)
    "pose_graph": {"online_min_loops": 5},
    "demo": {"replay_rate": 4.0, "recall": False, "route_length_m": 150.0},
}



@pytest.mark.timeout(300)
def test_demo_pipeline_on_a_tiny_town(self_database, own_ros_domain: int, tmp_path: Path,
                                      capsys: pytest.CaptureFixture) -> None:
    from lc2_core.demo import cached_dataset, demo_config
    from lc2_ros.demo import run_demo

    cfg = config_from_dict(TINY)
    cache, out = tmp_path / "cache", tmp_path / "out"
    dataset, reused = cached_dataset(demo_config(cfg), cache, progress=False)
    assert not reused
    db = self_database(dataset, "night", cfg, tmp_path / "db")

    rep = run_demo(cfg, out=out, cache=cache, progress=False, recall=False, database=db)
    text = capsys.readouterr().out
    assert f"reused {dataset}" in text  # the sim was cached
    assert rep["ground_truth"] and rep["accepted"] >= 5 and rep["precision"] >= 0.9
    assert rep["candidates"] == 5 * rep["queries"] > 50
    ate = rep["ate"]
    odom, corr = ate["odometry"]["map"]["rmse"], ate["keyframes_corrected"]["map"]["rmse"]
    assert odom > 2.0 and corr < 0.6 * odom
    # (the online lc2/odom_corrected stream is not compared: it carries the correction as
    # it stood when each sample arrived, and its transient errors around the bootstrap
    # depend on the live message timing - a README limit)
    assert ate["corrected"]["map"]["n"] > 100  # ... but it was recorded and scored
    # the state the node published (recorded): localized, never on a wrong solution. From
    # which keyframe depends on the load: a busy encoder delivers the bootstrap's loops
    # after the last odometry sample (seen: localized from keyframe 75 of 76)
    loc = rep["localization"]
    first = loc["first_localized"]
    assert loc["final_state"] == "localized" and loc["wrong"]["keyframes"] == 0
    assert sum(loc["states"].values()) == rep["keyframes"]
    if first is not None:
        assert first["time_s"] > 0 and 0 < first["distance_m"] <= 150.0
        assert f"localized from keyframe {first['keyframe']} " in text
    lat = rep["latency_ms"]
    for name in ("range_image_node", "encoder_node", "retrieval_node", "pose_graph_node",
                 "end_to_end.scan_to_candidates", "end_to_end.scan_to_integrated"):
        assert 0 < lat[name]["p50"] <= lat[name]["p95"] <= lat[name]["max"], name
    # what is printed is what the files hold
    saved = json.loads((out / "report.json").read_text())
    assert saved["accepted"] == rep["accepted"] and saved["localization"] == loc
    assert f"{corr:.2f}" in (out / "report.txt").read_text() and f"{corr:.2f}" in text
    assert (out / "run" / "trajectories.png").stat().st_size > 10_000
    assert (out / "live" / "recording" / "metadata.yaml").is_file()
    assert "demo: outputs" in text and str(out / "run") in text

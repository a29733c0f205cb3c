"""The demo's pipeline on a tiny town: sim (cached), live nodes + replay + record, report.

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


def test_cache_keys_follow_config_and_code() -> None:
    from lc2_core.demo import _sim_parts, cache_key, code_version, demo_config

    base = demo_config(config_from_dict(TINY))
    assert base.sim.sessions == ["day2", "night"]
    same = demo_config(config_from_dict(TINY))
    other = demo_config(config_from_dict({**TINY, "sim": {**TINY["sim"], "seed": 1}}))
    assert cache_key(_sim_parts(base)) == cache_key(_sim_parts(same))
    assert cache_key(_sim_parts(base)) != cache_key(_sim_parts(other))
    assert code_version(["sim"]) != code_version(["database"])
    assert len(code_version(["sim"])) == 64


@pytest.mark.timeout(300)
def test_demo_pipeline_on_a_tiny_town(self_database, own_ros_domain: int, tmp_path: Path,
                                      capsys: pytest.CaptureFixture) -> None:
    from lc2_core.demo import cached_dataset, demo_config, run_demo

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
    lat = rep["latency_ms"]
    for name in ("range_image_node", "encoder_node", "retrieval_node", "pose_graph_node",
                 "end_to_end.scan_to_candidates"):
        assert 0 < lat[name]["p50"] <= lat[name]["p95"] <= lat[name]["max"], name
    # what is printed is what the files hold
    saved = json.loads((out / "report.json").read_text())
    assert saved["accepted"] == rep["accepted"]
    assert f"{corr:.2f}" in (out / "report.txt").read_text() and f"{corr:.2f}" in text
    assert (out / "run" / "trajectories.png").stat().st_size > 10_000
    assert (out / "live" / "recording" / "metadata.yaml").is_file()
    assert "demo: outputs" in text and str(out / "run") in text

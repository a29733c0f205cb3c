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
                 "end_to_end.scan_to_candidates"):
        assert 0 < lat[name]["p50"] <= lat[name]["p95"] <= lat[name]["max"], name
    # what is printed is what the files hold
    saved = json.loads((out / "report.json").read_text())
    assert saved["accepted"] == rep["accepted"] and saved["localization"] == loc
    assert f"{corr:.2f}" in (out / "report.txt").read_text() and f"{corr:.2f}" in text
    assert (out / "run" / "trajectories.png").stat().st_size > 10_000
    assert (out / "live" / "recording" / "metadata.yaml").is_file()
    assert "demo: outputs" in text and str(out / "run") in text


def test_keyframe_states_follow_the_reception_order() -> None:
    """Each keyframe gets the last state received at or before its corrected pose; a
    keyframe before any state, or without a recorded corrected pose, is ``unknown``."""
    from lc2_core.demo import keyframe_states

    # corrected samples of keyframes 10, 20, 30, 40 ns received at 100, 200, 300, 400
    recv = {10: 100, 20: 200, 30: 300, 40: 400}
    states = [(250, "localizing"), (150, "not_localized"), (300, "localized")]
    assert keyframe_states([10, 20, 30, 40, 50], recv, states) == [
        "unknown", "not_localized", "localized", "localized", "unknown"]
    assert keyframe_states([10], recv, []) == ["unknown"]


def test_localization_summary_counts_wrong_localized_keyframes(tmp_path: Path) -> None:
    """Localized with an error above max(10 m, 2 x the aligned odometry's) counts as wrong;
    the first localized keyframe gives time and distance; the file round-trips."""
    import numpy as np

    from lc2_core.geometry import yaw_matrix
    from lc2_core.report import localization_summary, read_localization, write_localization

    states = ["not_localized", "localizing", "localized", "localized", "localized",
              "lost", "localized", "localized"] + ["localized"] * 32
    a = np.linspace(0, np.pi, 40)
    gt = 50.0 * np.stack([np.cos(a), np.sin(a)], 1)
    # the odometry in its own frame (rotated, shifted): aligned, its error is 0 ...
    t = yaw_matrix(0.7, (30.0, -20.0, 0.0))
    odom = gt @ t[:2, :2].T + t[:2, 3]
    odom[4] += [40.0, 0.0]  # ... except at keyframe 4 (aligned still > 30 m)
    # corrected errors: 9 (ok), 12 (wrong), 25 (ok: its odometry is worse), -, 10.5, 11
    err = np.zeros((40, 2))
    err[:8] = [[40, 0], [40, 0], [9, 0], [0, 12], [25, 0], [40, 0], [-10.5, 0], [0, 11]]
    stamps = 100.0 + np.arange(40)
    out = localization_summary(states, stamps, 99.5, 2.0 * np.arange(40), gt + err, odom, gt)
    assert out["first_localized"] == {"keyframe": 2, "time_s": 2.5, "distance_m": 4.0}
    assert out["wrong"]["keyframes"] == 3 and out["wrong"]["longest_run"] == 2
    assert out["wrong"]["first"] == 3 and out["wrong"]["judged"] == 37
    assert out["states"] == {"not_localized": 1, "localizing": 1, "localized": 37, "lost": 1}
    assert out["transitions"] == [[0, "not_localized"], [1, "localizing"], [2, "localized"],
                                  [5, "lost"], [6, "localized"]]
    # without ground truth only when it became localized
    assert "wrong" not in localization_summary(states, stamps, 99.5, np.zeros(40))
    write_localization(tmp_path / "loc.csv", stamps, states)
    back_stamps, back = read_localization(tmp_path / "loc.csv")
    assert back == states and np.allclose(back_stamps, stamps)

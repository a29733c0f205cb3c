"""``lc2 sim``: options become config overrides; a tiny run writes a dataset."""

from __future__ import annotations

from pathlib import Path

import pytest

from lc2_core.cli.main import build_parser, main
from lc2_core.cli.sim_cmd import overrides
from lc2_core.dataset import open_dataset


def test_options_to_overrides() -> None:
    args = build_parser().parse_args(["sim", "--out", "x", "--seed", "4", "--sessions",
                                      "day1, day2,night", "--lidar", "vlp-16", "--blocks",
                                      "6x4", "--rate", "10", "--no-bags",
                                      "--heading-error", "30"])
    ov = overrides(args)
    assert ov == {"sim.seed": 4, "sensor.preset": "vlp-16", "sim.scan_rate_hz": 10.0,
                  "sim.odom_heading_error_deg": 30.0, "sim.blocks_x": 6, "sim.blocks_y": 4,
                  "sim.sessions": ["day1", "day2", "night"], "sim.write_bags": False}


def test_tiny_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ds"
    cfg = tmp_path / "c.yaml"
    cfg.write_text("sim:\n  block_min_m: 40.0\n  block_max_m: 45.0\n")
    rc = main(["sim", "--config", str(cfg), "--out", str(out), "--seed", "2", "--sessions",
               "day2,night", "--lidar", "vlp-16", "--blocks", "1", "--length", "40",
               "--scan-spacing", "4", "--no-bags", "--no-png", "--quiet"])
    assert rc == 0
    assert "dataset written to" in capsys.readouterr().out
    ds = open_dataset(out)
    assert ds.sessions == ["day2", "night"] and ds.lidar.beams == 16 and ds.seed == 2
    assert 10 <= len(ds.session("day2")) <= 11 and 10 <= len(ds.session("night")) <= 13
    assert ds.session("night").bag_path is None
    assert main(["sim", "--out", str(out), "--quiet"]) == 2  # exists, no --overwrite

"""The matrix bench's towns: every preset, a custom table and a non-grid route, none of
them the training town, each simulated by the options it states."""

from __future__ import annotations

from pathlib import Path

import pytest

from bench.bench_matrix import CUSTOM32, TOWNS, _sim_config
from lc2_core.config import load_config
from lc2_core.sensors import lidar_from_config, load_presets


def test_the_towns_cover_the_field() -> None:
    assert {t.lidar for t in TOWNS} == set(load_presets()) - {"os1-128"} | {"custom32"}
    assert any(t.curvy for t in TOWNS) and len({t.seed for t in TOWNS}) >= 3
    assert 3 not in {t.seed for t in TOWNS}  # the shipped models' training town
    assert len({t.name for t in TOWNS}) == len(TOWNS)


def test_the_custom_and_curvy_towns_get_their_config(tmp_path: Path) -> None:
    custom = next(t for t in TOWNS if t.lidar == "custom32")
    cfg = load_config(_sim_config(custom, tmp_path))
    lidar = lidar_from_config(cfg.sensor)
    assert lidar.beams == 32 and lidar.elevations_deg[0] == CUSTOM32[0] == 10.0
    assert abs(lidar.elevations_deg[-1] + 20.0) < 1e-9
    curvy = next(t for t in TOWNS if t.curvy)
    assert load_config(_sim_config(curvy, tmp_path)).sim.route_shape == "curvy"
    plain = next(t for t in TOWNS if t.lidar == "os1-64" and not t.curvy)
    assert _sim_config(plain, tmp_path) is None


def test_a_town_without_every_session_is_simulated_again(tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """A town kept from an older matrix (one without a session this matrix needs) is not reused."""
    import bench.bench_matrix as bm
    from lc2_core.dataset import open_dataset
    from test.lc2_core.conftest import write_tiny_town

    town = write_tiny_town(tmp_path / "tiny")
    have = tuple(open_dataset(town).sessions)
    monkeypatch.setattr(bm, "SESSIONS", have)
    assert bm._has_sessions(town)
    monkeypatch.setattr(bm, "SESSIONS", (*have, "night2"))
    assert not bm._has_sessions(town)
    assert not bm._has_sessions(tmp_path / "absent")
    assert set(bm.QUERIES) == {"day1", "night"} and "day2" in bm.SESSIONS  # day and night

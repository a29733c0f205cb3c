"""``lc2 eval matrix`` on a tiny configuration: rows name their sensor and route."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from lc2_core.cli.main import main
from lc2_core.config import Config, ModelConfig, TrainConfig
from lc2_core.dataset import open_dataset
from lc2_core.evaluation.benchmark import SequenceRanking
from lc2_core.evaluation.matrix import matrix_markdown, run_matrix
from lc2_core.model.errors import EvaluationError
from lc2_core.train.trainer import train

TINY = Config(model=ModelConfig(input_height=16, input_width=32, pooling="gem", pca_dim=0),
              train=TrainConfig(phase1_epochs=1, phase1_places=6, steps_per_epoch=2,
                                fov_crops=2, threads=1, psi_range_m=20.0, positive_m=6.0))


@pytest.fixture(scope="module")
def town_and_model(tiny_town: Path, tmp_path_factory: pytest.TempPathFactory
                   ) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("matrix")
    train(tiny_town, TINY, root / "model", progress=False)
    return tiny_town, root / "model"


def test_matrix_rows_and_table(town_and_model: tuple[Path, Path]) -> None:
    from lc2_core.model import load_model

    town, model_dir = town_and_model
    model = load_model(model_dir)
    rows = run_matrix([open_dataset(town)], model, db_session="day2", progress=False)
    assert [r.query_session for r in rows] == ["day1", "night"]
    r = rows[0]
    assert (r.sensor, r.beams, r.route, r.seed) == ("tiny16", 16, "recorded", -1)
    assert r.n_queries == 24 and 0.0 <= r.top1 <= r.top1pct <= 1.0
    assert math.isnan(r.seq_top1)  # no sequence asked for
    table = matrix_markdown(rows, [model])
    assert "| tiny | tiny16 | 16 | +16.0 / -16.0 |" in table and " | - | - | 24 |" in table
    seq = run_matrix([open_dataset(town)], model, db_session="day2", query_sessions=["night"],
                     sequence=SequenceRanking(window_m=30.0), progress=False)[0]
    assert 0.0 <= seq.seq_top1 <= seq.seq_top1pct <= 1.0 and seq.top1 == rows[1].top1
    with pytest.raises(EvaluationError, match="no query session"):
        run_matrix([open_dataset(town)], model, db_session="day2",
                   query_sessions=["day2"], progress=False)


def test_matrix_cli_writes_json_markdown_and_png(town_and_model: tuple[Path, Path],
                                                 tmp_path: Path) -> None:
    town, model_dir = town_and_model
    out = tmp_path / "m.json"
    assert main(["eval", "matrix", "--data", str(town), "--db-session", "day2",
                 "--query-sessions", "night", "--model", str(model_dir), "--json", str(out),
                 "--quiet"]) == 0
    doc = json.loads(out.read_text())
    assert doc["model"] and [row["query_session"] for row in doc["rows"]] == ["night"]
    assert 0.0 <= doc["rows"][0]["seq_top1"] <= 1.0  # retrieval.sequence_window_m is on
    assert out.with_suffix(".md").read_text().startswith("3D-2D at 25 m")
    assert out.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(SystemExit) as exc:
        main(["eval", "matrix", "--data", str(town), "--json", str(out), "--threshold", "-1"])
    assert exc.value.code == 2


def test_provenance_of_a_simulated_curvy_town(town_and_model: tuple[Path, Path]) -> None:
    from lc2_core.evaluation.matrix import _provenance

    ds = open_dataset(town_and_model[0])
    ds.info = {"generator": {"sim": {"seed": 9, "route_shape": "curvy",
                                     "trajectory_file": ""}}}
    assert _provenance(ds) == (9, "curvy")
    ds.info = {"generator": {"sim": {"seed": 4, "trajectory_file": "/x/kitti00.txt"}}}
    assert _provenance(ds) == (4, "kitti00.txt")


def test_matrix_rows_name_their_model_when_each_dataset_has_its_own(
        town_and_model: tuple[Path, Path]) -> None:
    # model.weights auto gives each dataset the shipped model that fits its rig
    from lc2_core.evaluation.matrix import matrix_json
    from lc2_core.model import build_model, load_model

    town, model_dir = town_and_model
    trained = load_model(model_dir)
    other = build_model(TINY.model, name="untrained")
    ds = open_dataset(town)
    given = iter([trained, other])
    rows = run_matrix([ds, ds], lambda _ds: next(given), db_session="day2",
                      query_sessions=["night"], progress=False)
    assert [r.model for r in rows] == [trained.name, "untrained"]
    doc = matrix_json(rows, [trained, other])
    assert doc["model"] == f"{trained.name} + untrained"
    assert set(doc["model_sha256"]) == {f"{m} {e}" for m in (trained.name, "untrained")
                                        for e in ("range", "disparity")}
    table = matrix_markdown(rows, [trained, other])
    assert "| model | top-1 |" in table and "| untrained | " in table

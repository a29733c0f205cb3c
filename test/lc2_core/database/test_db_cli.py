"""``lc2 db`` end to end: build from a dataset session, info, verify (and its non-zero exit
on a tampered file), append, index, query one image and a folder."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lc2_core.cli.main import main


@pytest.fixture
def setup(tmp_path: Path, model, make_dataset, eager_config: Path
          ) -> tuple[Path, list[str], dict[str, np.ndarray]]:
    """Dataset, ``--model DIR --config eager.yaml`` arguments, the images written."""
    from lc2_core.model import save_model

    disp = make_dataset(tmp_path / "ds", {"day2": 10, "day3": 4})
    mdir = save_model(model, tmp_path / "model")
    return tmp_path / "ds", ["--model", str(mdir), "--config", str(eager_config)], disp


def test_db_cli_build_info_verify_append_query(tmp_path: Path, setup, capsys) -> None:
    ds, margs, disp = setup
    db = tmp_path / "db"
    assert main(["db", "build", "--data", str(ds), "--session", "day2", "--out", str(db),
                 *margs, "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "built 10 images of day2" in out and "img/s" in out and "part day2: 10" in out
    assert "with registration structure" in out and "up to 1500 points per image" in out
    assert main(["db", "build", "--data", str(ds), "--session", "day2", "--out", str(db),
                 *margs, "--no-progress"]) == 2  # exists, no --force
    assert "already exists" in capsys.readouterr().err
    assert main(["db", "append", str(db), "--data", str(ds), "--session", "day3",
                 *margs, "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["db", "info", str(db), "--json"]) == 0
    man = json.loads(capsys.readouterr().out)
    assert man["count"] == 14 and [p["name"] for p in man["parts"]] == ["day2", "day3"]
    assert main(["db", "verify", str(db)]) == 0
    assert "OK (14 entries" in capsys.readouterr().out
    assert main(["db", "index", str(db), "--kind", "hnsw"]) == 0
    assert "index hnsw" in capsys.readouterr().out

    qdir = tmp_path / "q"
    qdir.mkdir()
    np.save(qdir / "a.npy", disp["day2"][4].astype(np.float16).astype(np.float32))
    np.save(qdir / "b.npy", disp["day3"][1].astype(np.float16).astype(np.float32))
    assert main(["db", "query", str(db), str(qdir), *margs, "--top-k", "3",
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert [r["candidates"][0]["db_index"] for r in res] == [4, 11]
    assert res[0]["candidates"][0]["name"] == "day2/000004"
    assert res[0]["candidates"][0]["xyz"] == pytest.approx([12.0, 1.0, 0.0], abs=1e-3)
    assert main(["db", "query", str(db), str(qdir / "b.npy"), *margs,
                 "--prior", "0,1", "--radius", "10"]) == 0  # only day2's first entries
    lines = capsys.readouterr().out.splitlines()
    assert "day3" not in "".join(lines) and len(lines) == 1 + 4  # x = 0, 3, 6, 9

    man_files = json.loads((db / "manifest.json").read_text())["files"]
    victim = db / next(f for f in man_files if f.endswith("geotags.npy"))
    raw = bytearray(victim.read_bytes())
    raw[-1] ^= 0x40
    victim.write_bytes(bytes(raw))
    assert main(["db", "verify", str(db)]) == 1
    out = capsys.readouterr().out
    assert "PROBLEM" in out and "sha256" in out and "INVALID" in out
    assert main(["db", "query", str(db), str(qdir), *margs]) == 2
    assert "sha256" in capsys.readouterr().err


def test_db_cli_refuses_other_model_and_bad_source(tmp_path: Path, setup, capsys) -> None:
    from lc2_core.config import ModelConfig
    from lc2_core.model import build_model, save_model

    ds, margs, _ = setup
    db = tmp_path / "db"
    assert main(["db", "build", "--data", str(ds), "--session", "day3", "--out", str(db),
                 *margs, "--no-progress", "--index", "ivf"]) == 0
    other = save_model(build_model(ModelConfig(seed=99)), tmp_path / "other")
    capsys.readouterr()
    assert main(["db", "query", str(db), str(tmp_path), "--model", str(other)]) == 2
    assert "weights sha256" in capsys.readouterr().err
    assert main(["db", "build", "--out", str(tmp_path / "x"), *margs]) == 2
    assert "exactly one source" in capsys.readouterr().err
    assert main(["db", "verify", str(tmp_path / "nothing")]) == 1


def test_db_cli_append_name_and_mangled_manifest(tmp_path: Path, setup, capsys) -> None:
    """``db append --name`` names the part (it was ignored for a dataset session); ``db
    info`` / ``verify`` / ``query`` on a hand-edited manifest: a one-line error naming the
    file and key (they raised KeyError 'name' / 'sha256')."""
    ds, margs, disp = setup
    db = tmp_path / "db"
    assert main(["db", "build", "--data", str(ds), "--session", "day3", "--out", str(db),
                 *margs, "--no-progress", "--name", "first"]) == 0
    assert main(["db", "append", str(db), "--data", str(ds), "--session", "day3", *margs,
                 "--no-progress", "--name", "again"]) == 0
    man = json.loads((db / "manifest.json").read_text())
    assert [p["name"] for p in man["parts"]] == ["first", "again"]
    assert main(["db", "append", str(db), "--data", str(ds), "--session", "day3", *margs,
                 "--no-progress"]) == 0  # the session's own name is still free
    capsys.readouterr()
    assert main(["db", "append", str(db), "--data", str(ds), "--session", "day2", *margs,
                 "--no-progress", "--name", "first"]) == 2
    assert "already has a part named 'first'" in capsys.readouterr().err
    np.save(tmp_path / "q.npy", disp["day3"][0])
    mpath = db / "manifest.json"
    good = json.loads(mpath.read_text())
    no_name = json.loads(json.dumps(good))
    del no_name["encoder"]["name"]
    no_sha = json.loads(json.dumps(good))
    del no_sha["files"][next(iter(no_sha["files"]))]["sha256"]
    capsys.readouterr()
    for man, key in ((no_name, "'name'"), (no_sha, "'sha256'")):
        mpath.write_text(json.dumps(man))
        for argv, code in ((["db", "info", str(db)], 2), (["db", "verify", str(db)], 1),
                           (["db", "query", str(db), str(tmp_path / "q.npy"), *margs], 2)):
            assert main(argv) == code
            out = capsys.readouterr()
            text = (out.err if code == 2 else out.out).strip().splitlines()
            assert f"key {key} missing" in text[0] and str(mpath) in text[0]

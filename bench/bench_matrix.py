"""The generalisation matrix of the shipped models: ``make matrix``.

Simulates ten towns that no shipped model was trained on (seed 3 is the training town),
with every LiDAR preset that robots carry here, a custom 32-beam table and a non-grid
route, each with the sessions :data:`SESSIONS`, then runs ``lc2 eval matrix`` on them
with ``model.weights`` as configured (by default ``auto``: each dataset gets the shipped
model that fits its LiDAR and camera): database ``day2``, day and night queries
(:data:`QUERIES`). The towns are kept under ``OUT/towns`` and reused (a town that lacks a
session is simulated again); the rows go to ``OUT/matrix.{json,md,png}``.
The README's matrix table is ``OUT/matrix.md``. Inference is eager fp32: ``auto`` picks a
path by timing, and a bf16 path's descriptors (within ``model.tolerance``) can move a
borderline query, so a loaded machine would change the numbers.

    python -m bench.bench_matrix [--out out/matrix] [--model M]    # about 12 min on 2 vCPUs
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lc2_core.io import atomic_write_text

__all__ = ["QUERIES", "SESSIONS", "TOWNS", "Town", "main", "run"]

#: Sessions of every town: the database drive ``day2``, and a day and a night query drive.
SESSIONS = ("day1", "day2", "night")
#: The query sessions of the matrix (the database is ``day2``).
QUERIES = ("day1", "night")


@dataclass(frozen=True)
class Town:
    """One dataset of the matrix: ``lc2 sim`` with these options and :data:`SESSIONS`."""

    name: str
    seed: int
    lidar: str  # a preset, or "custom32" (:data:`CUSTOM32`)
    length_m: float
    curvy: bool = False


TOWNS: tuple[Town, ...] = (
    Town("s0_os1", 0, "os1-64", 1000.0),  # the default benchmark's town
    Town("s5_os1", 5, "os1-64", 800.0),
    Town("s5_vlp", 5, "vlp-16", 800.0),
    Town("s5_hdl", 5, "hdl-64e", 800.0),
    Town("s5_c32", 5, "custom32", 800.0),
    Town("c8_os1", 8, "os1-64", 800.0, curvy=True),
    Town("c8_hdl", 8, "hdl-64e", 800.0, curvy=True),
    Town("s13_vlp", 13, "vlp-16", 800.0),
    Town("s11_vlp", 11, "vlp-16", 800.0),
    Town("s7_os1", 7, "os1-64", 800.0),
)

#: 32 beams from +10 to -20 deg, packed towards the top (e = 10 - 30 u^1.3).
CUSTOM32 = [float(10.0 - 30.0 * u ** 1.3) for u in np.linspace(0.0, 1.0, 32)]


def _sim_config(town: Town, folder: Path) -> Path | None:
    """The YAML the town needs beyond the command line (custom table, curvy route)."""
    doc: dict[str, Any] = {}
    if town.lidar == "custom32":
        doc["sensor"] = {"preset": "custom", "beam_elevations_deg": CUSTOM32,
                         "columns": 1024, "max_range_m": 120.0}
    if town.curvy:
        doc["sim"] = {"route_shape": "curvy"}
    if not doc:
        return None
    path = folder / f"{town.name}.yaml"
    atomic_write_text(path, json.dumps(doc))  # JSON is YAML
    return path


def simulate_towns(folder: Path, towns: tuple[Town, ...] = TOWNS) -> list[Path]:
    """Every town's dataset folder under ``folder``, simulated where missing."""
    from lc2_core.cli.main import main as lc2

    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for town in towns:
        path = folder / town.name
        if not _has_sessions(path):
            argv = ["sim", "--out", str(path), "--seed", str(town.seed), "--sessions",
                    ",".join(SESSIONS), "--length", f"{town.length_m:g}", "--no-bags",
                    "--no-png", "--quiet", "--overwrite"]
            if town.lidar != "custom32":
                argv += ["--lidar", town.lidar]
            if town.curvy:
                argv += ["--blocks", "5"]
            config = _sim_config(town, folder)
            if config is not None:
                argv += ["--config", str(config)]
            if lc2(argv) != 0:
                raise RuntimeError(f"lc2 sim failed for {town.name}")
        out.append(path)
    return out


def _has_sessions(path: Path) -> bool:
    """Whether a simulated town is there with every one of :data:`SESSIONS`."""
    from lc2_core.dataset import open_dataset

    if not (path / "dataset.json").is_file():
        return False
    return set(SESSIONS) <= set(open_dataset(path).sessions)


def run(out: Path = Path("out/matrix"), model: str = "") -> dict[str, Any]:
    """Simulate the towns (reused when present), run the matrix, return its rows."""
    from lc2_core.cli.main import main as lc2

    datasets = simulate_towns(out / "towns")
    config = out / "eval.yaml"
    atomic_write_text(config, json.dumps({"model": {"inference": "eager"}}))
    argv = ["eval", "matrix", "--data", *map(str, datasets), "--query-sessions", ",".join(QUERIES),
            "--json", str(out / "matrix.json"), "--config", str(config), "--quiet"]
    if model:
        argv += ["--model", model]
    if lc2(argv) != 0:
        raise RuntimeError("lc2 eval matrix failed")
    doc = json.loads((out / "matrix.json").read_text())
    rows: dict[str, dict[str, Any]] = {}
    for r in doc["rows"]:
        rows.setdefault(r["dataset"], {})[r["query_session"]] = {
            "model": r["model"], "top1": round(r["top1"], 3), "top1pct": round(r["top1pct"], 3),
            "seq_top1": round(r["seq_top1"], 3), "seq_top1pct": round(r["seq_top1pct"], 3)}
    return {"model": doc["model"], "rows": rows}


def main(argv: list[str] | None = None) -> int:
    """``python -m bench.bench_matrix``."""
    p = argparse.ArgumentParser(prog="bench.bench_matrix", description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, default=Path("out/matrix"))
    p.add_argument("--model", default="", help="model directory or shipped name "
                   "(default: model.weights, auto)")
    args = p.parse_args(argv)
    print(json.dumps(run(args.out, args.model), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

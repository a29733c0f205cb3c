"""The generalisation matrix: one model, many towns, LiDARs and routes.

Each dataset folder (a town seed, a LiDAR, a route; e.g. ``lc2 sim`` outputs or imported
recordings) gives one row per query session: 3D-2D top-1 and top-1 % against the database
session (:func:`lc2_core.evaluation.benchmark.run_benchmark`, the relocalization setting),
by each query's own view and by sequence (the queries behind it, as the retrieval node ranks
with ``retrieval.sequence_window_m``),
with what the row ran on (sensor, beams, town seed, route) read from the dataset itself.
:func:`matrix_markdown` prints the table of docs/generalisation.md; :func:`plot_matrix` the PNG.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lc2_core.dataset import Dataset
from lc2_core.evaluation.benchmark import SEQUENCE, SequenceRanking, run_benchmark
from lc2_core.model.encoder import LC2Model
from lc2_core.model.errors import EvaluationError

__all__ = ["MatrixRow", "matrix_json", "matrix_markdown", "plot_matrix", "run_matrix"]


@dataclass(frozen=True)
class MatrixRow:
    """One dataset and query session.

    Attributes:
        dataset: folder name; sensor: LiDAR name; beams: its beam count; fov_deg: its
            (top, bottom) vertical FoV; seed: the simulator's town seed (-1 when unknown);
            route: ``grid`` (the simulator's street loop), ``curvy`` (its non-grid route,
            ``sim.route_shape``), the trajectory file's name, or ``recorded`` for data not
            from the simulator.
        db_session, query_session: the sessions.
        top1, top1pct: 3D-2D recall@1 and @1 % at ``threshold_m``; n_queries: queries.
        model: the name of the model that ran it.
        seq_top1, seq_top1pct: the same ranked by sequence (NaN when it did not run).
    """

    dataset: str
    sensor: str
    beams: int
    fov_deg: tuple[float, float]
    seed: int
    route: str
    db_session: str
    query_session: str
    threshold_m: float
    top1: float
    top1pct: float
    n_queries: int
    model: str
    seq_top1: float = float("nan")
    seq_top1pct: float = float("nan")


def _provenance(ds: Dataset) -> tuple[int, str]:
    """(town seed, route) from ``dataset.json``'s generator block."""
    gen = ds.info.get("generator") or {}
    sim = gen.get("sim") if isinstance(gen, dict) else None
    if not isinstance(sim, dict):
        return -1, "recorded"
    trajectory = str(sim.get("trajectory_file") or "")
    shape = "curvy" if sim.get("route_shape") == "curvy" else "grid"
    route = Path(trajectory).name if trajectory else shape
    return int(sim.get("seed", -1)), route


def run_matrix(datasets: list[Dataset], model: LC2Model | Callable[[Dataset], LC2Model], *,
               db_session: str = "",
               query_sessions: list[str] | None = None, threshold_m: float = 25.0,
               crops: int = 2, jitter_deg: float = 0.0, batch_size: int = 32,
               sequence: SequenceRanking | None = None,
               progress: bool = True) -> list[MatrixRow]:
    """3D-2D top-1 / top-1 % of ``model`` on every dataset and query session.

    Args:
        datasets: opened dataset folders.
        model: the encoders, or a function giving each dataset its own (``model.weights:
            auto`` picks per LiDAR and camera: :mod:`lc2_core.model.select`).
        db_session: database session; '' = each dataset's own ``database_session``.
        query_sessions: query sessions; None = every other session of each dataset.
        threshold_m: ground-truth radius.
        crops, jitter_deg, batch_size, sequence: as :func:`run_benchmark`.
        progress: progress bars.

    Raises:
        EvaluationError: no datasets, or a dataset without a query session.
    """
    if not datasets:
        raise EvaluationError("the matrix needs at least one dataset")
    rows = []
    for ds in datasets:
        db = db_session or str(ds.info.get("database_session") or ds.sessions[0])
        queries = [q for q in (query_sessions or ds.sessions) if q != db]
        if not queries:
            raise EvaluationError(f"{ds.path}: no query session besides the database {db!r}")
        seed, route = _provenance(ds)
        encoders = model if isinstance(model, LC2Model) else model(ds)
        for q in queries:
            bench = run_benchmark(ds, encoders, db, q, thresholds_m=[threshold_m],
                                  batch_size=batch_size, crops=crops, jitter_deg=jitter_deg,
                                  scancontext=False, sequence=sequence, progress=progress)
            found = bench.results[float(threshold_m)]
            res, seq = found["3D-2D"], found.get(SEQUENCE)
            rows.append(MatrixRow(Path(ds.path).name, ds.lidar.name, ds.lidar.beams,
                                  (round(ds.lidar.fov_up_deg, 2),
                                   round(ds.lidar.fov_down_deg, 2)),
                                  seed, route, db, q, float(threshold_m), res.top1,
                                  res.top1pct, res.n_queries, encoders.name,
                                  seq.top1 if seq else float("nan"),
                                  seq.top1pct if seq else float("nan")))
    return rows


def _label(models: Sequence[LC2Model]) -> str:
    return " + ".join(m.name for m in models)


def matrix_json(rows: list[MatrixRow], models: Sequence[LC2Model]) -> dict[str, Any]:
    """The JSON document: the models' names and encoder digests, then the rows (each names
    its model)."""
    prefix = len(models) > 1
    return {"model": _label(models),
            "model_sha256": {(f"{m.name} {e}" if prefix else e): m.encoder(e).weights_sha256[:16]
                             for m in models for e in ("range", "disparity")},
            "rows": [asdict(r) for r in rows]}


def matrix_markdown(rows: list[MatrixRow], models: Sequence[LC2Model]) -> str:
    """The matrix as a Markdown table, naming the models it ran (with a model column when
    there are several)."""
    shas = ", ".join(f"{m.name} {m.range_encoder.weights_sha256[:12]}..." for m in models)
    several = len(models) > 1
    lines = [f"3D-2D at {rows[0].threshold_m:g} m, model `{_label(models)}` (range encoder "
             f"{shas})", "",
             "| dataset | LiDAR | beams | vertical FoV | town seed | route | database -> "
             "queries |" + (" model |" if several else "") + " top-1 | top-1 % | sequence "
             "top-1 | sequence top-1 % | queries |",
             "|---|---|---|---|---|---|---|" + ("---|" if several else "")
             + "---|---|---|---|---|"]

    def num(v: float) -> str:
        return "-" if np.isnan(v) else f"{v:.3f}"

    for r in rows:
        lines.append(f"| {r.dataset} | {r.sensor} | {r.beams} | {r.fov_deg[0]:+.1f} / "
                     f"{r.fov_deg[1]:+.1f} | {r.seed if r.seed >= 0 else '-'} | {r.route} | "
                     f"{r.db_session} -> {r.query_session} | "
                     + (f"{r.model} | " if several else "")
                     + f"{r.top1:.3f} | {r.top1pct:.3f} | {num(r.seq_top1)} | "
                     f"{num(r.seq_top1pct)} | {r.n_queries} |")
    return "\n".join(lines) + "\n"


def plot_matrix(rows: list[MatrixRow], path: str | Path, title: str) -> Path:
    """Top-1 and top-1 % of every row as grouped bars, one PNG (written atomically)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lc2_core.io import atomic_save_png

    labels = [f"{r.dataset}\n{r.sensor} {r.query_session}" for r in rows]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(rows) + 2), 4.2))
    ax.bar(x - 0.27, [r.top1 for r in rows], 0.27, label="top-1")
    ax.bar(x, [r.top1pct for r in rows], 0.27, label="top-1 %")
    ax.bar(x + 0.27, [0.0 if np.isnan(r.seq_top1) else r.seq_top1 for r in rows], 0.27,
           label="sequence top-1")
    ax.axhline(0.8, color="grey", lw=0.8, ls="--")
    ax.set(ylim=(0, 1.02), ylabel="3D-2D recall", title=title)
    ax.set_xticks(x, labels, fontsize=7)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return atomic_save_png(path, fig)

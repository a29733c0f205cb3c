"""``lc2 eval matrix``: 3D-2D recall of one model over many towns, LiDARs and routes."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from lc2_core.cli.argtypes import positive_number
from lc2_core.cli.eval_cmd import add_table_arguments, table_path

if TYPE_CHECKING:
    from lc2_core.dataset import Dataset
    from lc2_core.model import LC2Model

__all__ = ["add_matrix_parser", "run_matrix_cmd"]


def add_matrix_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser], name: str) -> None:
    """Register ``lc2 eval matrix``."""
    p = sub.add_parser(name, help="generalisation matrix: 3D-2D top-1 / top-1 %% of one model "
                       "on several dataset folders (towns, LiDARs, routes), as JSON, "
                       "Markdown and a PNG")
    p.add_argument("--data", type=Path, nargs="+", required=True,
                   help="dataset folders, one row per query session each")
    p.add_argument("--db-session", default="",
                   help="database session (default: each dataset's database_session)")
    p.add_argument("--query-sessions", default="",
                   help="comma-separated query sessions (default: every other session)")
    p.add_argument("--model", type=Path, default=None,
                   help="model directory (default: model.weights, by default the shipped model "
                   "that fits each dataset's LiDAR and camera)")
    p.add_argument("--threshold", type=positive_number, default=25.0,
                   help="ground-truth radius, metres (default 25)")
    p.add_argument("--json", type=Path, required=True, help="write the rows here")
    p.add_argument("--markdown", type=Path, default=None,
                   help="also write the Markdown table here (default: next to --json)")
    p.add_argument("--config", help="YAML config (model run-time, retrieval crops, eval)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    add_table_arguments(p)
    p.set_defaults(func=run_matrix_cmd)


def run_matrix_cmd(args: argparse.Namespace) -> int:
    """Run every dataset, write JSON / Markdown / PNG, print the table."""
    from lc2_core.config import load_config
    from lc2_core.dataset import open_dataset
    from lc2_core.evaluation.benchmark import SequenceRanking
    from lc2_core.evaluation.matrix import matrix_json, matrix_markdown, plot_matrix, run_matrix
    from lc2_core.io import atomic_write_json, atomic_write_text
    from lc2_core.model import load_model, model_path

    cfg = load_config(args.config)
    datasets = [open_dataset(d) for d in args.data]
    loaded: dict[Path, LC2Model] = {}

    def model_for(ds: Dataset) -> LC2Model:
        path = model_path(args.model or cfg.model.weights, ds.lidar, ds.camera)
        if path not in loaded:
            loaded[path] = load_model(path, cfg.model)
        return loaded[path]

    queries = [q.strip() for q in args.query_sessions.split(",") if q.strip()] or None
    rows = run_matrix(datasets, model_for, db_session=args.db_session, query_sessions=queries,
                      threshold_m=args.threshold, crops=cfg.retrieval.query_crops,
                      jitter_deg=cfg.retrieval.query_jitter_deg,
                      batch_size=cfg.eval.batch_size, sequence=SequenceRanking.of(cfg.retrieval),
                      progress=not args.quiet)
    models = list(loaded.values())
    atomic_write_json(args.json, matrix_json(rows, models))
    table = matrix_markdown(rows, models)
    md = args.markdown or args.json.with_suffix(".md")
    atomic_write_text(md, table)
    png = plot_matrix(rows, args.json.with_suffix(".png"),
                      f"{' + '.join(m.name for m in models)}: 3D-2D recall at "
                      f"{args.threshold:g} m")
    print(table, end="")
    if args.table:
        from lc2_core.evaluation.table import matrix_table, write_table

        paths = write_table(matrix_table(matrix_json(rows, models), args.table,
                                         data=args.data), table_path(args))
        print(f"lc2 eval matrix: {args.table} table in {paths[0]} and {paths[1]}")
    print(f"lc2 eval matrix: rows in {args.json}, table in {md}, plot in {png}")
    return 0

"""``lc2 eval``: evaluation sub-commands (``recall``, ``loops``, ``g2o``, ``matrix``; see
EVAL_COMMANDS).

A sub-command is a ``"module:function"`` entry in :data:`EVAL_COMMANDS`; the function is
called as ``function(sub, name)`` with the ``lc2 eval`` subparsers and must add its parser
and ``set_defaults(func=...)``, exactly like a top-level command module's ``add_parser``.
"""

from __future__ import annotations

import argparse
import importlib
from pathlib import Path

__all__ = ["EVAL_COMMANDS", "TABLES", "add_parser", "add_recall_parser", "add_table_arguments",
           "run_recall", "table_path"]

#: sub-command name -> "module:function" registering its parser (``function(sub, name)``).
EVAL_COMMANDS: dict[str, str] = {
    "recall": "lc2_core.cli.eval_cmd:add_recall_parser",
    "loops": "lc2_core.cli.eval_loops:add_loops_parser",
    "g2o": "lc2_core.cli.eval_g2o:add_g2o_parser",
    "matrix": "lc2_core.cli.eval_matrix:add_matrix_parser",
}
#: ``--table`` names: the tables of ``lc2_core/evaluation/published.yaml`` (a test checks).
TABLES = ("paper", "rangebev")


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser], name: str) -> None:
    """Register ``lc2 eval`` and every sub-command of :data:`EVAL_COMMANDS`."""
    p = sub.add_parser(name, help="evaluate place recognition (recall) and more")
    inner = p.add_subparsers(dest="eval_command", required=True, metavar="WHAT")
    for what, target in EVAL_COMMANDS.items():
        module, func = target.split(":")
        getattr(importlib.import_module(module), func)(inner, what)


def add_recall_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser], name: str) -> None:
    """Register ``lc2 eval recall``."""
    p = sub.add_parser(name, help="recall@N / top-1 / top-1 %% / PR of the four scenarios "
                       "(2D-2D, 3D-3D, 2D-3D, 3D-2D) plus a Scan Context 3D-3D baseline")
    p.add_argument("--data", type=Path, required=True, help="dataset folder")
    p.add_argument("--db-session", required=True, help="database session (e.g. day2)")
    p.add_argument("--query-session", required=True, help="query session (e.g. night)")
    p.add_argument("--model", type=Path, default=None,
                   help="model directory (default: the shipped lc2-light)")
    p.add_argument("--threshold", type=float, default=25.0,
                   help="threshold (m) of the JSON's top-level scenarios (default 25); "
                   "eval.thresholds_m are computed too")
    p.add_argument("--json", type=Path, required=True, help="write the metrics here")
    p.add_argument("--plots", type=Path, default=None,
                   help="directory for PNG plots (default: next to --json)")
    p.add_argument("--config", help="YAML config (model run-time and eval sections)")
    p.add_argument("--no-scancontext", action="store_true", help="skip the baseline")
    add_table_arguments(p)
    p.set_defaults(func=run_recall)


def add_table_arguments(p: argparse.ArgumentParser) -> None:
    """``--table`` / ``--table-out`` of ``lc2 eval recall`` and ``lc2 eval matrix``."""
    p.add_argument("--table", choices=TABLES, default=None,
                   help="also write a paper-style table (Markdown + CSV): 'paper' = the "
                   "(LC)^2 ViViD++ layout, 'rangebev' = RangeBEV's KITTI-00 layout; the "
                   "peers' published numbers are printed apart, labelled as theirs")
    p.add_argument("--table-out", type=Path, default=None,
                   help="Markdown path of --table (CSV beside it; default: "
                   "<--json>_<table>.md)")


def table_path(args: argparse.Namespace) -> Path:
    """Where ``--table`` goes: ``--table-out`` or ``<--json stem>_<table>.md``."""
    return Path(args.table_out or args.json.with_name(f"{args.json.stem}_{args.table}.md"))


def run_recall(args: argparse.Namespace) -> int:
    """Run the benchmark, write the JSON and plots (and ``--table``), print a table."""
    from lc2_core.config import load_config
    from lc2_core.dataset import open_dataset
    from lc2_core.evaluation.benchmark import SequenceRanking, run_benchmark
    from lc2_core.io import atomic_write_json
    from lc2_core.model import load_model

    cfg = load_config(args.config)
    if cfg.model.threads:
        import torch

        torch.set_num_threads(cfg.model.threads)
    ds = open_dataset(args.data)
    model = load_model(args.model or cfg.model.weights, cfg.model, ds.lidar, ds.camera)
    thresholds = sorted({*cfg.eval.thresholds_m, args.threshold})
    plots = args.plots or args.json.parent
    bench = run_benchmark(ds, model, args.db_session, args.query_session,
                          thresholds_m=thresholds, max_n=cfg.eval.max_n,
                          batch_size=cfg.eval.batch_size,
                          crops=cfg.retrieval.query_crops,
                          jitter_deg=cfg.retrieval.query_jitter_deg,
                          scancontext=not args.no_scancontext,
                          sequence=SequenceRanking.of(cfg.retrieval), plot_dir=plots)
    doc = bench.to_json(float(args.threshold))
    atomic_write_json(args.json, doc)
    print(f"database {args.db_session} ({model.name}), queries {args.query_session}:")
    print(f"{'scenario':<22}{'thr':>5}{'top1':>7}{'top5':>7}{'top1%':>7}{'queries':>9}"
          f"{'no GT':>7}")
    for th in thresholds:
        for name, res in bench.results[th].items():
            print(f"{name:<22}{th:>5g}{res.top1:>7.3f}{res.top5:>7.3f}{res.top1pct:>7.3f}"
                  f"{res.n_queries:>9d}{res.n_without_gt:>7d}")
    for direction, res_by in bench.by_direction.get(float(args.threshold), {}).items():
        res = res_by["3D-2D"]
        print(f"3D-2D, {direction}-direction queries (heading against the nearest "
              f"database place's, {args.threshold:g} m): top1 {res.top1:.3f}, "
              f"top1% {res.top1pct:.3f}, {res.n_queries} queries")
    if args.table:
        from lc2_core.evaluation.table import paper_table, write_table

        md, csv_path = write_table(paper_table(doc, args.table, data=args.data),
                                   table_path(args))
        print(f"lc2 eval recall: {args.table} table in {md} and {csv_path}")
    print(f"lc2 eval recall: metrics in {args.json}, plots in {plots}")
    return 0

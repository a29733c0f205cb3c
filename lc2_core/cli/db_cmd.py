"""``lc2 db``: build, append, inspect, verify, index and query a geotagged database.

::

    lc2 db build  --out DB (--data DIR --session S | --images DIR --geotags CSV [--right DIR]
                  | --bag BAG --topic T (--fix-topic T | --pose-topic T)) [--model PATH]
                  [--depth-model FILE] [--index flat|ivf|hnsw] [--force]
    lc2 db append DB <source as for build> [--model PATH]
    lc2 db info   DB [--json]
    lc2 db verify DB           (exit 1 on any inconsistency)
    lc2 db index  DB --kind ivf|hnsw|flat
    lc2 db query  DB IMAGE|FOLDER... [--range] [--top-k N] [--prior X,Y --radius R]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from lc2_core.cli.argtypes import config_value

__all__ = ["add_parser", "run"]


def _triple(text: str) -> tuple[float, float, float]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON,ALT, got {text!r}") from None
    if len(vals) != 3:
        raise argparse.ArgumentTypeError(f"expected LAT,LON,ALT, got {text!r}")
    return vals


def _pair(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y, got {text!r}") from None
    return x, y


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="YAML config (database / model sections)")
    p.add_argument("--model", type=Path, help="model directory (default: model.weights, "
                   "else the shipped model)")


def _source_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("source (one of: dataset session, image folder, bag)")
    g.add_argument("--data", type=Path, help="lc2 dataset folder")
    g.add_argument("--session", help="dataset session (with --data)")
    g.add_argument("--images", type=Path, help="folder of images (.npy, 16-bit PNG, float "
                   "TIFF; RGB PNG/JPEG with --depth-model)")
    g.add_argument("--geotags", type=Path, help="geotag CSV for --images (lat,lon,alt,heading "
                   "or x,y,z,yaw; optional name column)")
    g.add_argument("--right", type=Path, help="right images of rectified stereo pairs "
                   "(same names as --images): disparity by SGBM")
    g.add_argument("--bag", type=Path, help="rosbag2 directory or .mcap/.db3 file")
    g.add_argument("--topic", help="image topic in --bag (Image / DisparityImage)")
    g.add_argument("--fix-topic", help="sensor_msgs/NavSatFix topic in --bag (e.g. gnss/fix)")
    g.add_argument("--pose-topic", help="pose topic in --bag (PoseStamped, "
                   "PoseWithCovarianceStamped, Odometry), map-frame ENU")
    g.add_argument("--input", default="auto", choices=("auto", "disparity", "depth", "rgb"),
                   help="what the images are (default: guessed)")
    g.add_argument("--depth-model", type=Path, help="ONNX / .pt2 / TorchScript depth model "
                   "for RGB images (see lc2_core.database.depth_plugin)")
    g.add_argument("--origin", type=_triple, help="geodetic origin LAT,LON,ALT of the local "
                   "frame (default: the data's, or the first geodetic geotag)")
    g.add_argument("--name", help="part (session) name stored in the database")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser], name: str) -> None:
    """Register ``lc2 db`` and its sub-commands."""
    p = sub.add_parser(name, help="geotagged disparity database: build, append, info, "
                       "verify, index, query")
    dsub = p.add_subparsers(dest="db_command", required=True, metavar="SUBCOMMAND")
    b = dsub.add_parser("build", help="build a new database from one source")
    b.add_argument("--out", type=Path, required=True, help="database directory to write")
    b.add_argument("--index", choices=("flat", "ivf", "hnsw"),
                   help="ANN index to store (default: database.index)")
    b.add_argument("--force", action="store_true", help="replace an existing database")
    _source_args(b)
    _common(b)
    a = dsub.add_parser("append", help="append an image session without rebuilding")
    a.add_argument("db", type=Path)
    _source_args(a)
    _common(a)
    i = dsub.add_parser("info", help="show a database's manifest summary")
    i.add_argument("db", type=Path)
    i.add_argument("--json", action="store_true", help="print the manifest as JSON")
    v = dsub.add_parser("verify", help="check every checksum and invariant (exit 1 if bad)")
    v.add_argument("db", type=Path)
    x = dsub.add_parser("index", help="build (or with --kind flat drop) the ANN index")
    x.add_argument("db", type=Path)
    x.add_argument("--kind", required=True, choices=("flat", "ivf", "hnsw"))
    x.add_argument("--config", help="YAML config (database section)")
    q = dsub.add_parser("query", help="retrieve the top-N entries for images")
    q.add_argument("db", type=Path)
    q.add_argument("images", nargs="+", type=Path, help="image files or folders")
    q.add_argument("--input", default="auto",
                   choices=("auto", "disparity", "depth", "rgb", "range"),
                   help="range = LiDAR range panoramas (.npy, metres) via the range encoder")
    q.add_argument("--depth-model", type=Path, help="depth model for RGB query images")
    q.add_argument("--top-k", type=config_value("retrieval.top_k"),
                   help="candidates (default retrieval.top_k)")
    q.add_argument("--prior", type=_pair, help="position guess X,Y in the map frame")
    q.add_argument("--radius", type=config_value("retrieval.radius_m"),
                   help="radius around --prior, metres "
                   "(default retrieval.radius_m)")
    q.add_argument("--exact", action="store_true", help="exact search even with an index")
    q.add_argument("--json", action="store_true", help="print JSON")
    _common(q)
    p.set_defaults(func=run)


def _model(args: argparse.Namespace, cfg: Any, camera: Any = None) -> Any:
    """``--model``, else ``model.weights`` for the configured LiDAR and ``camera`` (default
    ``camera.*``)."""
    from lc2_core.frame import camera_from_config
    from lc2_core.model import load_model
    from lc2_core.sensors import lidar_from_config

    return load_model(args.model or cfg.model.weights, cfg.model, lidar_from_config(cfg.sensor),
                      camera if camera is not None else camera_from_config(cfg.camera))


def _plugin(args: argparse.Namespace, cfg: Any) -> Any:
    if not getattr(args, "depth_model", None):
        return None
    from lc2_core.database.depth_plugin import DepthPlugin

    d = cfg.database
    return DepthPlugin(args.depth_model, width=d.depth_model_width,
                       height=d.depth_model_height, output=d.depth_model_output)


def _source(args: argparse.Namespace, cfg: Any) -> Any:
    from lc2_core.database.errors import SourceError
    from lc2_core.database.sources import BagSource, DatasetSource, FolderSource

    chosen = [k for k in ("data", "images", "bag") if getattr(args, k)]
    if len(chosen) != 1:
        raise SourceError("give exactly one source: --data DIR --session S, --images DIR "
                          "--geotags CSV, or --bag BAG --topic T")
    if args.data:
        if not args.session:
            raise SourceError("--data needs --session")
        return DatasetSource(args.data, args.session, name=args.name)
    if args.images:
        if not args.geotags:
            raise SourceError("--images needs --geotags CSV")
        return FolderSource(args.images, args.geotags, name=args.name, kind=args.input,
                            origin=args.origin, right_folder=args.right)
    if not args.topic:
        raise SourceError("--bag needs --topic")
    return BagSource(args.bag, args.topic, fix_topic=args.fix_topic, pose_topic=args.pose_topic,
                     name=args.name, kind=args.input, origin=args.origin,
                     max_gap_s=cfg.database.geotag_max_gap_s)


def _summary(db: Any) -> str:
    man = db.manifest
    lines = [f"{db.path}: {len(db)} entries, {db.dim}-D {db.modality} descriptors "
             f"({db.descriptors.nbytes / len(db):.0f} B/entry), index {db.index_kind}"
             + (f" (NOT USED, it does not match the descriptors: {db.index_problem}; "
                f"searching exactly)" if db.index_problem else ""),
             f"  encoder {db.encoder.name} weights sha256 {db.encoder.weights_sha256}",
             f"  origin {db.origin if db.origin else 'none (local coordinates)'}",
             f"  format {man['format']} v{man['version']}, created {man.get('created')}, "
             f"modified {man.get('modified')}"]
    for p in man["parts"]:
        lines.append(f"  part {p['name']}: {p['count']} entries from {p['source']}"
                     + (", with registration structure" if "structure" in p else ""))
    if db.structure is not None:
        lines.append(f"  registration structure: up to {db.structure.shape[1]} points per "
                     f"image ({db.structure[0].nbytes} B/entry)")
    else:
        lines.append("  registration structure: none (registration.enabled has no effect)")
    if len(db):
        lo, hi = db.xyz.min(axis=0), db.xyz.max(axis=0)
        lines.append(f"  extent x {lo[0]:.1f}..{hi[0]:.1f} m, y {lo[1]:.1f}..{hi[1]:.1f} m")
    return "\n".join(lines)


def _build(args: argparse.Namespace, cfg: Any, append: bool) -> int:
    from lc2_core.database.build import append_source, build_database, source_camera

    source = _source(args, cfg)
    model = _model(args, cfg, source_camera(source, cfg))
    if source.origin is None and args.origin is not None:
        source.origin = args.origin
    plugin = _plugin(args, cfg)
    if append:
        db, stats = append_source(args.db, source, model, cfg, plugin=plugin,
                                  progress=not args.no_progress)
    else:
        db, stats = build_database(args.out, source, model, cfg, plugin=plugin,
                                   overwrite=args.force, index=args.index,
                                   progress=not args.no_progress)
    print(f"{'appended' if append else 'built'} {stats.count} images of {source.name} in "
          f"{stats.seconds:.1f} s ({stats.images_per_s:.1f} img/s)"
          + (f", {stats.skipped} skipped without geotag" if stats.skipped else ""))
    print(_summary(db))
    return 0


def _query(args: argparse.Namespace, cfg: Any) -> int:
    import numpy as np

    from lc2_core.database import candidates, load_database, search
    from lc2_core.database.query import describe_files, query_files
    from lc2_core.database.sources import read_image

    model = _model(args, cfg)
    db = load_database(args.db, encoder=model)
    files = query_files(args.images)
    kind = args.input
    if kind == "auto":
        kind = "rgb" if read_image(files[0]).ndim == 3 else "disparity"
    desc = describe_files(model, files, cfg, kind=kind, plugin=_plugin(args, cfg))
    k = cfg.retrieval.top_k if args.top_k is None else args.top_k
    radius = cfg.retrieval.radius_m if args.radius is None else args.radius
    prior = None if args.prior is None else np.asarray(args.prior)
    res = search(db, desc, k, prior_xy=prior, radius_m=radius if prior is not None else 0.0,
                 exact=args.exact)
    out = []
    for row, f in enumerate(files):
        cands = candidates(db, res, row, cfg.retrieval)
        out.append({"query": str(f), "candidates": [c.__dict__ for c in cands]})
        if not args.json:
            print(f"{f}:")
            for c in cands:
                print(f"  {c.rank + 1:>3}  #{c.db_index:<7} d={c.distance:.4f}  "
                      f"x={c.xyz[0]:.2f} y={c.xyz[1]:.2f} yaw={c.yaw:.3f}  {c.name}")
    if args.json:
        print(json.dumps(out, indent=1, default=float))
    return 0


def run(args: argparse.Namespace) -> int:
    """Dispatch one ``lc2 db`` sub-command."""
    from lc2_core.config import load_config

    cmd = args.db_command
    if cmd == "verify":
        from lc2_core.database import verify_database

        report = verify_database(args.db)
        for w in report.warnings:
            print(f"warning: {w}")
        for p in report.problems:
            print(f"PROBLEM: {p}")
        print(f"{args.db}: {'OK' if report.ok else 'INVALID'} ({report.count} entries, "
              f"{len(report.problems)} problem(s), {len(report.warnings)} warning(s))")
        return 0 if report.ok else 1
    if cmd == "info":
        from lc2_core.database import load_database

        db = load_database(args.db, verify=False)
        print(json.dumps(db.manifest, indent=2) if args.json else _summary(db))
        return 0
    cfg = load_config(getattr(args, "config", None))
    if cmd == "index":
        from lc2_core.database import index_spec, write_index

        print(_summary(write_index(args.db, index_spec(cfg.database, args.kind))))
        return 0
    if cmd in ("build", "append"):
        return _build(args, cfg, cmd == "append")
    return _query(args, cfg)

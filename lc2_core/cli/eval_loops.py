"""``lc2 eval loops``: loop rejection and trajectory correction on a dataset session.

Registered in :data:`lc2_core.cli.eval_cmd.EVAL_COMMANDS`; a thin layer over
:func:`lc2_core.posegraph.evaluate.evaluate_loops`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_loops_parser", "run_loops"]

ADVERSARIAL_KINDS = ("shift", "random", "hub")


def _ratio(text: str) -> float:
    """argparse type: a fraction in [0, 1]."""
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text}")
    return value


def add_loops_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser], name: str) -> None:
    """Register ``lc2 eval loops``."""
    p = sub.add_parser(name, help="loop precision / recall and ATE of each rejection method "
                       "(information, GNC, PCM) on a query session")
    p.add_argument("--data", type=Path, required=True, help="dataset folder")
    p.add_argument("--session", default="night", help="query session (default night)")
    p.add_argument("--db-session", default="day2", help="database session (default day2)")
    p.add_argument("--model", type=Path, default=None,
                   help="model directory for encoder candidates (default: the shipped one)")
    p.add_argument("--candidates", type=Path, default=None,
                   help="loop-candidate file (CSV / JSON) instead of the encoder")
    p.add_argument("--gt-candidates", type=float, default=None, metavar="FALSE_RATIO",
                   help="instead of the encoder: ground-truth matches with this fraction of "
                   "random false ones (0.54 = the paper's 46 %% correct raw loops)")
    p.add_argument("--adversarial", choices=ADVERSARIAL_KINDS, default=None,
                   help="instead of the encoder: ground-truth matches of which --false-ratio "
                   "are made wrong: shift (the image --shift-m further along the database "
                   "route), random (a random image >= 50 m away), hub (one image for all)")
    p.add_argument("--false-ratio", type=_ratio, default=1.0,
                   help="--adversarial: fraction of the queries made wrong (default 1 = all)")
    p.add_argument("--shift-m", type=float, default=80.0,
                   help="--adversarial shift: metres along the database route (default 80)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of --gt-candidates / --adversarial / re-drift")
    p.add_argument("--methods", nargs="+", default=["information", "gnc", "pcm"],
                   choices=["information", "gnc", "pcm", "none"], help="methods to compare")
    p.add_argument("--true-radius", type=float, default=15.0,
                   help="a loop is true when its database image is this close (m, default 15)")
    p.add_argument("--odom-heading-error-deg", type=float, default=None,
                   help="re-drift the odometry with the simulator's model: initial heading "
                   "error (the paper: 30)")
    p.add_argument("--odom-yaw-drift-deg", type=float, default=None,
                   help="re-drift: yaw random walk, deg per sqrt(m)")
    p.add_argument("--odom-yaw-bias-deg-per-m", type=float, default=None,
                   help="re-drift: yaw-rate bias sigma, deg per m")
    p.add_argument("--register", action="store_true",
                   help="register each loop's scan to its database image and move the target "
                   "by the across-view offset (= registration.enabled: true)")
    p.add_argument("--json", type=Path, required=True, help="write the metrics here")
    p.add_argument("--out", type=Path, default=None,
                   help="directory for TUM files, loops.csv and loops.png (default: next to "
                   "--json, loops_<session>/)")
    p.add_argument("--config", help="YAML config (pose_graph section, model run-time)")
    p.set_defaults(func=run_loops)


def run_loops(args: argparse.Namespace) -> int:
    """Build the candidates, evaluate every method, write JSON / TUM / PNG, print a table."""
    import dataclasses

    import numpy as np

    from lc2_core.config import load_config
    from lc2_core.dataset import open_dataset
    from lc2_core.io import atomic_write_json
    from lc2_core.posegraph.candidates import read_candidates, write_candidates
    from lc2_core.posegraph.evaluate import (
        adversarial_session_candidates,
        evaluate_loops,
        gt_candidates,
        model_candidates,
        write_report,
    )

    cfg = load_config(args.config)
    ds = open_dataset(args.data)
    s, db = ds.session(args.session), ds.session(args.db_session)
    if args.candidates is not None:
        cands, source = read_candidates(args.candidates), f"file {args.candidates}"
    elif args.adversarial is not None:
        cands = adversarial_session_candidates(ds, args.session, args.db_session,
                                               args.adversarial, false_ratio=args.false_ratio,
                                               shift_m=args.shift_m, seed=args.seed)
        source = (f"adversarial {args.adversarial} ({args.false_ratio:.2f} false"
                  + (f", {args.shift_m:g} m" if args.adversarial == "shift" else "")
                  + f", seed {args.seed})")
    elif args.gt_candidates is not None:
        cands = gt_candidates(ds, args.session, args.db_session,
                              false_ratio=args.gt_candidates, seed=args.seed)
        source = f"ground truth with {args.gt_candidates:.2f} false (seed {args.seed})"
    else:
        from lc2_core.model import load_model

        model = load_model(args.model or cfg.model.weights, cfg.model, ds.lidar, ds.camera)
        cands = model_candidates(ds, model, args.session, args.db_session,
                                 top_k=cfg.pose_graph.loop_top_k, crops=cfg.retrieval.query_crops,
                                 jitter_deg=cfg.retrieval.query_jitter_deg)
        source = f"encoder {model.name}"
    regs = None
    if args.register or cfg.registration.enabled:
        import time

        from lc2_core.pipeline import registration_yaw_priors
        from lc2_core.posegraph.evaluate import register_candidates

        t0 = time.perf_counter()
        priors = registration_yaw_priors(cfg)
        cands, regs = register_candidates(ds, args.session, args.db_session, cands,
                                          cfg.registration, priors,
                                          stamp_tolerance_s=cfg.keyframe.stamp_tolerance_s)
        reg_seconds = time.perf_counter() - t0
        source += "; registered"
    odom = s.odom
    drift = {k: v for k, v in (("odom_heading_error_deg", args.odom_heading_error_deg),
                               ("odom_yaw_drift_deg", args.odom_yaw_drift_deg),
                               ("odom_yaw_bias_deg_per_m", args.odom_yaw_bias_deg_per_m))
             if v is not None}
    if drift:
        from lc2_core.sim.noise import drift_odometry

        odom = drift_odometry(s.gt, dataclasses.replace(cfg.sim, **drift),
                              np.random.default_rng(args.seed))
        source += f"; odometry re-drifted {drift}"
    ev = evaluate_loops(s.scan_stamps, odom.poses, s.gt.poses, cands,
                        db.camera_gt.positions[:, :2], cfg.pose_graph,
                        methods=tuple(args.methods), true_radius_m=args.true_radius,
                        stamp_tolerance_s=cfg.keyframe.stamp_tolerance_s, source=source)
    doc = ev.summary()
    out = args.out or args.json.parent / f"loops_{args.session}"
    write_report(ev, out, f"{args.session} vs {args.db_session}: {source}")
    write_candidates(out / "candidates.csv", cands)
    if regs is not None:
        from lc2_core.posegraph.evaluate import registration_summary, write_registrations

        doc["registration"] = registration_summary(regs, reg_seconds)
        write_registrations(out / "registration.csv", cands, regs)
    atomic_write_json(args.json, doc)
    raw = doc["raw"]
    print(f"{args.session} vs {args.db_session} ({source}): {raw['n']} loops, raw precision "
          f"{raw['precision'] if raw['precision'] is None else round(raw['precision'], 3)}, "
          f"odometry ATE {doc['ate_rmse_odom']:.2f} m (map frame {doc['ate_map_rmse_odom']:.2f}"
          f" m), height {doc['height_rmse_odom']:.2f} m")
    print(f"{'method':<14}{'accepted':>9}{'precision':>10}{'recall':>8}{'ATE m':>8}"
          f"{'map m':>8}{'height m':>9}{'rot sigma':>10}{'s':>7}")
    for name, m in doc["methods"].items():
        prec = "-" if m["precision"] is None else f"{m['precision']:.3f}"
        rec = "-" if m["recall"] is None else f"{m['recall']:.3f}"
        # the odometry rotation sigma the solve used (chosen from the loops when adapted)
        sigma = f"{m['odom_rot_sigma']:.3f}" + ("*" if m["stiffness"] else "")
        print(f"{name:<14}{m['n_accepted']:>9}{prec:>10}{rec:>8}{m['ate_rmse']:>8.2f}"
              f"{m['ate_map_rmse']:>8.2f}{m['height_rmse']:>9.2f}{sigma:>10}"
              f"{m['seconds']:>7.1f}")
    if any(m["stiffness"] for m in doc["methods"].values()):
        print("* chosen from the accepted loops (pose_graph.adapt_odom_rot_sigma)")
    if regs is not None:
        r = doc["registration"]
        print(f"registration: {r['n_used']} of {r['n']} loops moved across the view "
              f"(median {r['median_abs_across_m'] or 0:.2f} m), {r['reasons']}, "
              f"{1000 * (r['seconds_per_loop'] or 0):.0f} ms per loop")
    print(f"written: {args.json}, {out}/")
    return 0

"""Reports of a run folder (``lc2 offline`` or the demo's live run): loops, precision, ATE.

:func:`evaluate_run` reads the folder :func:`lc2_core.offline.write_run` wrote and scores it
against the ground truth (``gt.tum``) when there is one:

* loops: candidates, accepted and rejected (by reason); a loop is *true* when the ground
  truth of its keyframe lies within ``demo.loop_true_m`` of the matched geotag (a
  cross-track loop, which constrains the position across its street only: within that
  distance across the street); precision = true accepted / accepted, and the same for the
  best (rank-0) candidates before rejection.
* ATE (RMSE of position error) of the odometry, of the online correction (``corrected.tum``,
  what ``lc2/odom_corrected`` published) and of the final corrected keyframes, all in the
  ``map`` frame without any alignment (relocalisation is about the map frame), and after a
  best rigid alignment (the shape error alone).
* the localization state (``localization.csv``: the state the pose-graph node had published
  on ``lc2/localization_state`` when each keyframe's corrected pose came out, see
  :func:`lc2_core.demo.keyframe_states`): when the run first became ``localized``
  (keyframe, time since the first odometry sample, odometry distance driven), and the
  keyframes *localized on a wrong solution* (:func:`localization_summary`).

Nothing is made up: a number that cannot be computed (no ground truth, no loops) is
``None`` in the JSON and ``n/a`` in the text. :func:`plot_run` draws the trajectories with
accepted and rejected loops like Fig. 6 of the (LC)^2 paper.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lc2_core.config import Config
from lc2_core.errors import OfflineError
from lc2_core.evaluation.trajectory_metrics import position_errors
from lc2_core.geometry import path_length
from lc2_core.io import atomic_write_json, atomic_write_text
from lc2_core.trajectory import Trajectory, read_tum

__all__ = ["LOCALIZATION_FILE", "WRONG_MIN_M", "WRONG_ODOM_FACTOR", "associate", "ate",
           "evaluate_run", "format_report", "localization_summary", "plot_run",
           "read_localization", "read_loops", "write_localization"]

#: Per keyframe the localization state the node reported (``keyframe,stamp,state``).
LOCALIZATION_FILE = "localization.csv"
#: A keyframe is *localized on a wrong solution* when its state is ``localized`` and the
#: horizontal error of its corrected position (map frame, as published) exceeds
#: ``max(WRONG_MIN_M, WRONG_ODOM_FACTOR *`` the odometry's own horizontal error there``)``,
#: the odometry's error taken after its best rigid alignment to the ground truth over the
#: run (its odom frame is arbitrary; aligned is the best it could be in the map frame): a
#: claim of localization clearly worse than not correcting at all, and beyond what geotag
#: noise explains.
WRONG_MIN_M = 10.0
WRONG_ODOM_FACTOR = 2.0


def associate(est: Trajectory, ref: Trajectory, max_dt_s: float = 0.02
              ) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs ``(i_est, i_ref)`` of nearest stamps within ``max_dt_s``."""
    if not len(est) or not len(ref):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    order = np.argsort(ref.stamps, kind="stable")
    rs = ref.stamps[order]
    j = np.clip(np.searchsorted(rs, est.stamps), 1, len(rs) - 1) if len(rs) > 1 else \
        np.zeros(len(est), np.int64)
    if len(rs) > 1:
        left = np.abs(est.stamps - rs[j - 1]) <= np.abs(est.stamps - rs[j])
        j = np.where(left, j - 1, j)
    ok = np.abs(est.stamps - rs[j]) <= max_dt_s
    return np.nonzero(ok)[0], order[j[ok]]


def ate(est: Trajectory, ref: Trajectory, align: bool = False,
        max_dt_s: float = 0.02) -> dict[str, Any] | None:
    """Absolute trajectory error of ``est`` against ``ref`` on matched stamps.

    Returns:
        ``{"rmse", "mean", "median", "max", "n"}`` in metres, or ``None`` when fewer than
        three stamps match.
    """
    i, j = associate(est, ref, max_dt_s)
    if len(i) < 3:
        return None
    err = position_errors(est.positions[i], ref.positions[j], align)
    return {"rmse": float(np.sqrt(np.mean(err ** 2))), "mean": float(err.mean()),
            "median": float(np.median(err)), "max": float(err.max()), "n": len(err)}


def read_loops(path: str | Path) -> list[dict[str, Any]]:
    """Rows of a ``loops.csv`` (numbers as floats / ints, empty cells as NaN; files written
    before ``street_yaw`` read it as NaN)."""
    rows = []
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            rows.append({
                "query_stamp": float(r["query_stamp"]), "keyframe": int(r["keyframe"]),
                "db_index": int(r["db_index"]), "rank": int(r["rank"]),
                "x": float(r["x"]), "y": float(r["y"]), "z": float(r["z"]),
                "status": r["status"], "reason": r["reason"],
                "distance": float(r["distance"]) if r["distance"] else math.nan,
                "street_yaw": float(r["street_yaw"]) if r.get("street_yaw") else math.nan})
    return rows


def write_localization(path: str | Path, stamps: Sequence[float], states: Sequence[str]
                       ) -> None:
    """Write :data:`LOCALIZATION_FILE`: one row per keyframe (index, stamp, state)."""
    atomic_write_text(path, "keyframe,stamp,state\n" + "".join(
        f"{k},{t:.9f},{s}\n" for k, (t, s) in enumerate(zip(stamps, states, strict=True))))


def read_localization(path: str | Path) -> tuple[np.ndarray, list[str]]:
    """Keyframe stamps and states of a :data:`LOCALIZATION_FILE`.

    Raises:
        OfflineError: a row without a number stamp or a keyframe out of order.
    """
    stamps, states = [], []
    with open(path, newline="") as fh:
        for n, r in enumerate(csv.DictReader(fh)):
            try:
                if int(r["keyframe"]) != n:
                    raise ValueError(f"keyframe {r['keyframe']} where {n} was expected")
                stamps.append(float(r["stamp"]))
                states.append(r["state"])
            except (KeyError, TypeError, ValueError) as exc:
                raise OfflineError(f"{path}:{n + 2}: bad row: {exc}") from None
    return np.asarray(stamps, dtype=np.float64), states


def _runs(mask: np.ndarray) -> int:
    """Length of the longest run of consecutive true values."""
    best = cur = 0
    for v in mask:
        cur = cur + 1 if v else 0
        best = max(best, cur)
    return best


def localization_summary(states: Sequence[str], stamps: np.ndarray, start_stamp: float,
                         path_m: np.ndarray, corrected_xy: np.ndarray | None = None,
                         odom_xy: np.ndarray | None = None, gt_xy: np.ndarray | None = None
                         ) -> dict[str, Any]:
    """When a run became localized and how long it was localized on a wrong solution.

    Args:
        states: (K,) per keyframe the state reported with its corrected pose
            (``not_localized``, ``localizing``, ``localized``, ``lost``; ``unknown`` when
            none had been received yet).
        stamps: (K,) keyframe stamps, seconds.
        start_stamp: stamp of the run's first odometry sample.
        path_m: (K,) odometry distance driven at each keyframe.
        corrected_xy, odom_xy, gt_xy: (K, 2) corrected (as published then), odometry (any
            frame: it is aligned to the ground truth) and ground-truth positions of the
            keyframes; rows with NaN (no ground truth there) are not judged. Without them
            only the first part is computed.

    Returns:
        ``states`` (keyframes per state), ``transitions`` (``[keyframe, state]`` at each
        change), ``first_localized`` (``{"keyframe", "time_s", "distance_m"}`` or None) and,
        with ground truth, ``wrong`` (``keyframes`` localized on a wrong solution, their
        ``longest_run``, the ``first`` such keyframe or None, the rule's ``min_m`` and
        ``odom_factor``) - see :data:`WRONG_MIN_M`.
    """
    st = list(states)
    counts: dict[str, int] = {}
    transitions: list[list[Any]] = []
    for k, s in enumerate(st):
        counts[s] = counts.get(s, 0) + 1
        if not k or s != st[k - 1]:
            transitions.append([k, s])
    loc = np.array([s == "localized" for s in st], dtype=bool)
    first = int(np.argmax(loc)) if loc.any() else None
    out: dict[str, Any] = {"states": counts, "transitions": transitions,
                           "first_localized": None if first is None else {
                               "keyframe": first,
                               "time_s": float(stamps[first] - start_stamp),
                               "distance_m": float(path_m[first])}}
    if corrected_xy is None or odom_xy is None or gt_xy is None:
        return out
    gt = np.asarray(gt_xy, dtype=np.float64)
    err = np.linalg.norm(np.asarray(corrected_xy, dtype=np.float64) - gt, axis=1)
    odom = np.asarray(odom_xy, dtype=np.float64)
    have = np.isfinite(gt).all(1) & np.isfinite(odom).all(1)
    odom_err = np.full(len(gt), np.nan)
    if have.sum() >= 3:
        pad = np.zeros((int(have.sum()), 1))
        odom_err[have] = position_errors(np.hstack([odom[have], pad]),
                                         np.hstack([gt[have], pad]), align=True)
    with np.errstate(invalid="ignore"):
        wrong = loc & (err > np.maximum(WRONG_MIN_M, WRONG_ODOM_FACTOR * odom_err))
    out["wrong"] = {"keyframes": int(wrong.sum()), "longest_run": _runs(wrong),
                    "first": int(np.argmax(wrong)) if wrong.any() else None,
                    "judged": int(np.sum(loc & np.isfinite(err))),
                    "min_m": WRONG_MIN_M, "odom_factor": WRONG_ODOM_FACTOR}
    return out


def _localization(folder: Path, kf: Trajectory, odom: Trajectory, corrected: Trajectory,
                  gt: Trajectory | None) -> dict[str, Any] | None:
    """:func:`localization_summary` of a run folder's :data:`LOCALIZATION_FILE` (None when
    the run recorded no state)."""
    path = folder / LOCALIZATION_FILE
    if not path.is_file():
        return None
    stamps, states = read_localization(path)
    if len(stamps) != len(kf) or not np.allclose(stamps, kf.stamps, atol=1e-6):
        raise OfflineError(f"{path} does not match keyframes.tum ({len(stamps)} rows for "
                           f"{len(kf)} keyframes)")
    i, j = associate(kf, odom)
    # along the odometry samples; between keyframes when some have no odometry sample
    path_m = path_length(odom.positions)[j] if len(i) == len(kf) else path_length(kf.positions)
    start = float(odom.stamps[0]) if len(odom) else float(stamps[0]) if len(stamps) else 0.0
    if gt is None:
        return localization_summary(states, stamps, start, path_m)
    xy = {}
    for name, traj in (("corrected", corrected), ("gt", gt)):
        full = np.full((len(kf), 2), np.nan)
        i, j = associate(kf, traj)
        full[i] = traj.positions[j, :2]
        xy[name] = full
    return localization_summary(states, stamps, start, path_m, xy["corrected"],
                                kf.positions[:, :2], xy["gt"])


def _read(folder: Path, name: str) -> Trajectory | None:
    path = folder / name
    return read_tum(path) if path.is_file() else None


def _ratio(num: int, den: int) -> float | None:
    return num / den if den else None


def _loop_error(d: np.ndarray, street_yaw: float) -> float:
    """Horizontal distance (m) of a loop's geotag from the truth ``d`` (truth minus geotag):
    the whole of it, or for a cross-track loop the part across its street."""
    if math.isnan(street_yaw):
        return float(np.hypot(d[0], d[1]))
    return abs(float(-math.sin(street_yaw) * d[0] + math.cos(street_yaw) * d[1]))


def evaluate_run(folder: str | Path, cfg: Config, write: bool = True) -> dict[str, Any]:
    """Score a run folder (see the module); with ``write`` also as ``report.json`` there.

    Raises:
        OfflineError: the folder lacks ``summary.json`` / ``loops.csv`` / trajectories.
    """
    folder = Path(folder)
    try:
        summary = json.loads((folder / "summary.json").read_text())
        loops = read_loops(folder / "loops.csv")
        kf = read_tum(folder / "keyframes.tum")
        kf_corr = read_tum(folder / "keyframes_corrected.tum")
        odom = read_tum(folder / "odom.tum")
        corrected = read_tum(folder / "corrected.tum")
    except (OSError, ValueError, KeyError) as exc:
        raise OfflineError(f"{folder} is not a complete run folder: {exc}") from exc
    gt = _read(folder, "gt.tum")
    counts = summary.get("counts", {})
    rep: dict[str, Any] = {
        "folder": str(folder), "source": summary.get("source", {}),
        "keyframes": len(kf), "queries": counts.get("queries"),
        "candidates": counts.get("candidates"), "loops": len(loops),
        "accepted": sum(r["status"] == "accepted" for r in loops),
        "cross_track_accepted": sum(r["status"] == "accepted" and not math.isnan(
            r["street_yaw"]) for r in loops),
        "rejected": sum(r["status"] == "rejected" for r in loops),
        "pending": sum(r["status"] == "pending" for r in loops),
        "rejected_by_reason": {}, "latency_ms": summary.get("latency_ms", {}),
        "drops": summary.get("drops", {}),
        "inputs": {k: v for k, v in counts.items() if k.startswith(("sent_", "received_"))},
        "loop_true_m": cfg.demo.loop_true_m, "ground_truth": gt is not None,
    }
    for r in loops:
        if r["status"] == "rejected":
            rep["rejected_by_reason"][r["reason"]] = rep["rejected_by_reason"].get(
                r["reason"], 0) + 1
    rep.update({k: None for k in ("true_accepted", "false_accepted", "true_rejected",
                                  "precision", "candidate_precision", "ate")})
    if gt is not None:
        i, j = associate(kf, gt)
        gt_of_kf = dict(zip(i.tolist(), j.tolist(), strict=True))
        for r in loops:
            g = gt_of_kf.get(r["keyframe"])
            d = None if g is None else gt.positions[g, :2] - (r["x"], r["y"])
            r["true"] = None if d is None else bool(_loop_error(d, math.nan)
                                                    <= cfg.demo.loop_true_m)
            # what an accepted loop claims: a cross-track one, the position across its street
            r["true_claim"] = None if d is None else bool(
                _loop_error(d, r["street_yaw"]) <= cfg.demo.loop_true_m)
        acc = [r for r in loops if r["status"] == "accepted" and r["true"] is not None]
        best = [r for r in loops if r["rank"] == 0 and r["true"] is not None]
        rep["true_accepted"] = sum(r["true_claim"] for r in acc)
        rep["false_accepted"] = len(acc) - rep["true_accepted"]
        rep["true_rejected"] = sum(bool(r["true"]) for r in loops if r["status"] == "rejected"
                                   and r["reason"] != "rank" and r["true"] is not None)
        rep["precision"] = _ratio(rep["true_accepted"], len(acc))
        rep["candidate_precision"] = _ratio(sum(r["true"] for r in best), len(best))
        rep["ate"] = {name: {"map": ate(traj, gt), "aligned": ate(traj, gt, align=True)}
                      for name, traj in (("odometry", odom), ("corrected", corrected),
                                         ("keyframes_corrected", kf_corr))}
        rep["loop_truth"] = [r["true"] for r in loops]
    rep["localization"] = _localization(folder, kf, odom, corrected, gt)
    if rep["localization"] is not None:
        rep["localization"]["final_state"] = summary.get("localization_final")
    if write:
        atomic_write_json(folder / "report.json", rep)
    return rep


def _num(v: float | None, fmt: str = ".2f") -> str:
    return "n/a" if v is None else format(v, fmt)


def format_report(rep: dict[str, Any]) -> str:
    """The report as text: loops, precision, ATE and per-stage latency."""
    lines = [f"keyframes {rep['keyframes']}, queries {rep['queries']}, "
             f"candidates {rep['candidates']}",
             f"loops: {rep['accepted']} accepted"
             + (f" ({rep['cross_track_accepted']} across a street only)"
                if rep.get("cross_track_accepted") else "")
             + f", {rep['rejected']} rejected"
             + (f", {rep['pending']} pending" if rep["pending"] else "")
             + (" (rejected by reason: " + ", ".join(
                 f"{k} {v}" for k, v in sorted(rep["rejected_by_reason"].items())) + ")"
                if rep["rejected_by_reason"] else "")]
    inp = rep.get("inputs") or {}
    if inp:
        lines.append(f"inputs: /points {inp.get('sent_points')} replayed, "
                     f"{inp.get('received_points')} received by range_image_node; /odom "
                     f"{inp.get('sent_odom')} replayed, {inp.get('received_odom_range_image')}"
                     f" received by range_image_node, {inp.get('received_odom_pose_graph')} by "
                     "pose_graph_node")
    lines.append("dropped inputs: " + (", ".join(f"{k} {v}" for k, v in sorted(
        rep["drops"].items())) if rep.get("drops") else "none"))
    if rep["ground_truth"]:
        lines.append(f"precision of accepted loops (true = within {rep['loop_true_m']:g} m): "
                     f"{_num(rep['precision'], '.3f')} ({rep['true_accepted']} true, "
                     f"{rep['false_accepted']} false); rank-0 candidates before rejection: "
                     f"{_num(rep['candidate_precision'], '.3f')}; true loops rejected by the test: "
                     f"{rep['true_rejected']}")
        lines.append(f"{'ATE RMSE [m]':<32}{'map frame':>10}{'aligned':>10}")
        for name, v in rep["ate"].items():
            m, a = v["map"], v["aligned"]
            lines.append(f"  {name:<30}{_num(m and m['rmse']):>10}{_num(a and a['rmse']):>10}")
    else:
        lines.append("no ground truth in the input: no precision or ATE")
    lines += _format_localization(rep.get("localization"))
    lat = rep.get("latency_ms") or {}
    if lat:
        lines.append(f"{'latency [ms]':<32}{'p50':>8}{'p95':>10}{'max':>10}{'n':>8}")
        for name, v in lat.items():
            if v.get("n"):
                lines.append(f"  {name:<30}{_num(v.get('p50')):>8}{_num(v.get('p95')):>10}"
                             f"{_num(v.get('max')):>10}{v['n']:>8}")
    return "\n".join(lines)


def _format_localization(loc: dict[str, Any] | None) -> list[str]:
    """The report's localization-state lines."""
    if loc is None:
        return ["localization state: not recorded"]
    first = loc["first_localized"]
    lines = ["localization state: " + (
        "never localized" if first is None else
        f"localized from keyframe {first['keyframe']} ({first['time_s']:.1f} s, "
        f"{first['distance_m']:.0f} m driven)")
        + "; keyframes per state: " + ", ".join(f"{k} {v}" for k, v in loc["states"].items())
        + (f"; at the end {loc['final_state']}" if loc.get("final_state") else "")]
    wrong = loc.get("wrong")
    if wrong is not None:
        lines.append(
            f"localized on a wrong solution (error > max({wrong['min_m']:g} m, "
            f"{wrong['odom_factor']:g} x odometry's)): {wrong['keyframes']} of "
            f"{wrong['judged']} localized keyframes, longest run {wrong['longest_run']}"
            + ("" if wrong["first"] is None else f", first at keyframe {wrong['first']}"))
    return lines


def plot_run(folder: str | Path, rep: dict[str, Any], title: str = "") -> list[Path]:
    """``trajectories.png`` in ``folder``: ground truth, odometry, corrected keyframes and
    the loops (accepted green, rejected red, from the corrected keyframe to the geotag),
    like the paper's Fig. 6. Returns the PNGs written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    folder = Path(folder)
    loops = read_loops(folder / "loops.csv")
    kf_corr = read_tum(folder / "keyframes_corrected.tum")
    odom = read_tum(folder / "odom.tum")
    gt = _read(folder, "gt.tum")
    fig, ax = plt.subplots(figsize=(8, 8))
    if gt is not None:
        ax.plot(gt.positions[:, 0], gt.positions[:, 1], color="k", lw=1.2,
                label="ground truth")
    ax.plot(odom.positions[:, 0], odom.positions[:, 1], color="tab:orange", lw=1.0,
            label="odometry")
    ax.plot(kf_corr.positions[:, 0], kf_corr.positions[:, 1], color="tab:blue", lw=1.2,
            label="lc2 corrected")
    for status, color in (("rejected", "tab:red"), ("accepted", "tab:green")):
        segs = [(kf_corr.positions[r["keyframe"], :2], (r["x"], r["y"])) for r in loops
                if r["status"] == status and r["reason"] != "rank"
                and r["keyframe"] < len(kf_corr)]
        if segs:
            ax.add_collection(LineCollection(segs, colors=color, lw=0.8, alpha=0.8,
                                             label=f"{status} loops ({len(segs)})"))
            xy = np.array([s[1] for s in segs])
            ax.scatter(xy[:, 0], xy[:, 1], s=6, color=color)
    ate_txt = ""
    if rep.get("ate"):
        a = rep["ate"]
        def rmse(name: str) -> str:
            return _num(a[name]["map"] and a[name]["map"]["rmse"])

        ate_txt = (f"ATE odometry {rmse('odometry')} m, corrected keyframes "
                   f"{rmse('keyframes_corrected')} m (online {rmse('corrected')} m)")
    ax.set_title("\n".join(t for t in (title, f"{rep['accepted']} accepted, {rep['rejected']} "
                                       f"rejected loops; precision "
                                       f"{_num(rep.get('precision'), '.2f')}", ate_txt) if t))
    ax.set_xlabel("x [m] (map)")
    ax.set_ylabel("y [m] (map)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    out = folder / "trajectories.png"
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return [out]

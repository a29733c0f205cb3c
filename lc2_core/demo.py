"""The ROS-free half of ``make demo``: its caches, its configs and its report input.

The demo (the ROS nodes' package runs it: simulate, build the database, run the nodes live
on a replayed bag, report) needs these pieces, none of which touches ROS:

* the cached simulated town and database (:func:`cached_dataset`, :func:`cached_database`),
  keyed by their config sections and the code that makes them, so a second run reuses them;
* the demo's and the live nodes' configuration (:func:`demo_config`, :func:`live_params`);
* what a live run left behind (:class:`LiveResult`: the recording of :data:`LIVE_TOPICS`,
  the saved pose graph, the last diagnostics) turned into a run folder like
  ``lc2 offline``'s (:func:`live_run_folder`, with :func:`keyframe_states` for the
  localization state), so one report (:mod:`lc2_core.report`) serves both.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lc2_core.config import Config

__all__ = ["LIVE_TOPICS", "LiveResult", "cache_key", "cached_database", "cached_dataset",
           "code_version", "demo_config", "keyframe_states", "live_params", "live_run_folder"]

log = logging.getLogger(__name__)

PACKAGE = Path(__file__).resolve().parent

#: recorded during the live run (small messages only; the clouds are in the input bag).
LIVE_TOPICS = ("/lc2/odom_corrected", "/lc2/loop_candidates", "/lc2/descriptor",
               "/lc2/loop_decisions", "/lc2/global_pose", "/lc2/map_to_odom",
               "/lc2/localization_state", "/diagnostics", "/odom", "/tf")

_SIM_CODE = ("sim", "dataset.py", "sensors.py", "presets", "depth.py", "geometry.py",
             "trajectory.py", "geodesy.py", "msgs.py")
_DB_CODE = ("database", "model", "depth.py", "projection.py", "registration.py")


# ------------------------------------------------------------------------------ caching


def code_version(paths: Sequence[str]) -> str:
    """sha256 of the named files / folders of ``lc2_core`` (their ``.py`` and ``.yaml``)."""
    h = hashlib.sha256()
    for name in paths:
        p = PACKAGE / name
        files = sorted(p.rglob("*")) if p.is_dir() else [p]
        for f in files:
            if f.is_file() and f.suffix in (".py", ".yaml"):
                h.update(str(f.relative_to(PACKAGE)).encode())
                h.update(f.read_bytes())
    return h.hexdigest()


def cache_key(parts: dict[str, Any]) -> str:
    """A short stable key of JSON-able ``parts``."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _sim_parts(cfg: Config) -> dict[str, Any]:
    return {"sim": dataclasses.asdict(cfg.sim), "sim_mono": dataclasses.asdict(cfg.sim_mono),
            "sensor": dataclasses.asdict(cfg.sensor), "camera": dataclasses.asdict(cfg.camera),
            "code": code_version(_SIM_CODE)}


def cached_dataset(cfg: Config, cache_dir: str | Path, progress: bool = True
                   ) -> tuple[Path, bool]:
    """The simulated dataset of ``cfg`` under ``cache_dir`` (generated when missing; other
    ``sim-*`` entries there are then removed).

    Returns:
        ``(path, reused)``.
    """
    from lc2_core.sim import simulate

    path = Path(cache_dir) / f"sim-{cache_key(_sim_parts(cfg))}"
    if (path / "dataset.json").is_file():
        return path, True
    simulate(cfg, path, overwrite=path.exists(), progress=progress)
    _prune(path, "sim-")
    return path, False


def _prune(keep: Path, prefix: str) -> None:
    """Remove the other ``prefix*`` entries of the cache (stale configs or code), so the
    cache holds one dataset and one database per session, not every one ever made."""
    for old in keep.parent.glob(f"{prefix}*"):
        if old != keep and old.is_dir():
            log.info("removing stale cache entry %s", old)
            shutil.rmtree(old, ignore_errors=True)


def cached_database(cfg: Config, dataset: Path, session: str, cache_dir: str | Path,
                    progress: bool = True) -> tuple[Path, bool]:
    """The database of ``session`` built with the configured model, under ``cache_dir``
    (built when missing; other ``db-<session>-*`` entries there are then removed).

    Returns:
        ``(path, reused)``.
    """
    from lc2_core.database.build import build_database
    from lc2_core.database.sources import DatasetSource
    from lc2_core.model import load_model, read_model_config
    from lc2_core.pipeline import configured_model_path
    from lc2_core.registration import STRUCTURE_KEYS

    model_dir = configured_model_path(cfg)
    meta = read_model_config(model_dir)
    key = cache_key({"dataset": dataset.name, "session": session,
                     "weights": meta.get("weights_sha256"),
                     "database": dataclasses.asdict(cfg.database) | {"path": ""},
                     "structure": {k: getattr(cfg.registration, k) for k in STRUCTURE_KEYS},
                     "code": code_version(_DB_CODE)})
    path = Path(cache_dir) / f"db-{session}-{key}"
    if (path / "manifest.json").is_file():
        return path, True
    model = load_model(model_dir, cfg.model)
    build_database(path, DatasetSource(dataset, session), model, cfg, overwrite=path.exists(),
                   progress=progress)
    _prune(path, f"db-{session}-")
    return path, False


# ------------------------------------------------------------------------------ live run


@dataclass(frozen=True)
class LiveResult:
    """What a live run left behind.

    Attributes:
        recording: the ``lc2 record`` bag of :data:`LIVE_TOPICS`.
        graph: the pose graph the pose-graph node saved at shutdown.
        diagnostics: the last ``/diagnostics`` values per node (from the watcher).
        sent: messages replayed per topic (``/points``, ``/odom``).
        seconds: wall time of the replay (bag at ``rate``).
        logs: folder of the processes' logs.
    """

    recording: Path
    graph: Path
    diagnostics: dict[str, dict[str, str]]
    sent: dict[str, int]
    seconds: float
    logs: Path


def live_params(cfg: Config, database: Path, graph: Path) -> Config:
    """The nodes' configuration for a live run over a replayed bag: the database, the graph
    file (saved at shutdown), reliable clouds (a replay in another process loses best-effort
    clouds), deep queues (1000: a node busy for a second, e.g. the pose graph's bootstrap,
    must not lose odometry) and room for 200 scans waiting for their odometry (a busy
    range-image node ran cloud callbacks seconds ahead of the odometry ones; with 5, and
    even 50, query keyframes lost their scans). The replay gets the same file, with
    ``bags.ack_timeout_s`` >= 10 s: with 1 s, the last two odometry samples of a busy run
    were never delivered before the replay closed its publishers."""
    from lc2_core.config import config_from_dict, config_to_dict

    data = config_to_dict(cfg)
    data["database"]["path"] = str(database.resolve())
    data["nodes"].update(graph_path=str(graph.resolve()), points_sensor_qos=False,
                         qos_depth=max(cfg.nodes.qos_depth, 1000),
                         pending_scans=max(cfg.nodes.pending_scans, 200))
    data["bags"]["ack_timeout_s"] = max(cfg.bags.ack_timeout_s, 10.0)
    return config_from_dict(data)


# ------------------------------------------------------------------------------ live -> run


def _recorded_latency(recording: Path) -> dict[str, dict[str, float | int]]:
    """End-to-end latency from the recorder's reception times: an output stamped like an
    ``/odom`` sample (scan and odometry share their stamps) minus that sample's reception;
    ``scan_to_integrated``: a query's loop decisions (its candidates in the graph)."""
    from lc2_core.bagio import Bag
    from lc2_core.msgs import stamp_to_ns

    recv: dict[str, dict[int, int]] = {}
    with Bag(recording) as bag:
        wanted = [t for t in ("/odom", "/lc2/odom_corrected", "/lc2/descriptor",
                              "/lc2/loop_candidates", "/lc2/loop_decisions") if t in bag.topics]
        for topic, _type, t_ns, msg in bag.messages(wanted):
            recv.setdefault(topic, {}).setdefault(stamp_to_ns(msg.header.stamp), t_ns)
    odom = recv.get("/odom", {})
    out: dict[str, dict[str, float | int]] = {}
    for topic, label in (("/lc2/odom_corrected", "odom_to_corrected"),
                         ("/lc2/descriptor", "scan_to_descriptor"),
                         ("/lc2/loop_candidates", "scan_to_candidates"),
                         ("/lc2/loop_decisions", "scan_to_integrated")):
        lat = np.array([(t - odom[s]) * 1e-6 for s, t in recv.get(topic, {}).items()
                        if s in odom], dtype=np.float64)
        if lat.size:
            out[f"end_to_end.{label}"] = {"p50": float(np.percentile(lat, 50)),
                                          "p95": float(np.percentile(lat, 95)),
                                          "max": float(lat.max()), "n": int(lat.size)}
    return out


def _node_latency(diagnostics: dict[str, dict[str, str]]) -> dict[str, dict[str, float | int]]:
    out: dict[str, dict[str, float | int]] = {}
    for name, values in sorted(diagnostics.items()):
        if "latency_ms.p50" not in values:
            continue
        calls = sum(int(v) for k, v in values.items()
                    if k.startswith("in.") and k.endswith(".total"))
        out[name.removeprefix("lc2/")] = {
            "p50": float(values["latency_ms.p50"]), "p95": float(values["latency_ms.p95"]),
            "max": float(values["latency_ms.max"]), "n": min(200, calls)}
    return out


def keyframe_states(keyframe_ns: Sequence[int], corrected_recv_ns: dict[int, int],
                    states: Sequence[tuple[int, str]]) -> list[str]:
    """Per keyframe the localization state a subscriber held when the keyframe's corrected
    pose arrived: the last ``lc2/localization_state`` message the recorder received at or
    before it received the ``lc2/odom_corrected`` sample stamped like the keyframe.

    The state message has no stamp, so the two are matched by reception time in the one
    recording process; the node publishes a change right after the corrected pose that
    caused it, so a change shows from that keyframe or the next sample on.

    Args:
        keyframe_ns: keyframe stamps (ns).
        corrected_recv_ns: reception time (ns) of each recorded corrected sample, by stamp.
        states: ``(reception ns, state)`` of each recorded state message.

    Returns:
        One state per keyframe; ``unknown`` where no corrected sample was recorded at its
        stamp or no state had been received yet.
    """
    order = sorted(states)
    recv = np.array([t for t, _ in order], dtype=np.int64)
    out = []
    for stamp in keyframe_ns:
        t = corrected_recv_ns.get(int(stamp))
        n = 0 if t is None else int(np.searchsorted(recv, t, side="right"))
        out.append(order[n - 1][1] if n else "unknown")
    return out


def live_run_folder(cfg: Config, input_bag: Path, live: LiveResult, out: Path) -> Any:
    """Turn a live run (recording + saved graph) into a run folder like ``lc2 offline``'s
    (:func:`lc2_core.offline.write_run`), so one report serves both; with the recorded
    ``lc2/localization_state`` also ``localization.csv`` (:func:`keyframe_states`).

    Returns:
        The :class:`~lc2_core.offline.OfflineRun` written.
    """
    from collections import Counter

    from lc2_core import candidate_table
    from lc2_core.bagio import Bag
    from lc2_core.msgs import cloud_to_array, pose_to_matrix, stamp_to_ns
    from lc2_core.offline import OfflineRun, write_run
    from lc2_core.posegraph.candidates import LoopCandidate
    from lc2_core.posegraph.online import OnlinePoseGraph, count_loops
    from lc2_core.report import LOCALIZATION_FILE, write_localization
    from lc2_core.trajectory import Trajectory

    def traj(items: list[tuple[int, np.ndarray]]) -> Trajectory:
        if not items:
            return Trajectory(np.zeros(0), np.zeros((0, 4, 4)))
        return Trajectory(np.array([s for s, _ in items], dtype=np.int64) * 1e-9,
                          np.stack([p for _, p in items]))

    odom: list[tuple[int, np.ndarray]] = []
    truth: list[tuple[int, np.ndarray]] = []
    with Bag(input_bag) as bag:
        topics = [t for t in ("/odom", "/odom_gt") if t in bag.topics]
        for topic, _type, _t, msg in bag.messages(topics):
            item = (stamp_to_ns(msg.header.stamp), pose_to_matrix(msg.pose.pose))
            (odom if topic == "/odom" else truth).append(item)
    corrected: list[tuple[int, np.ndarray]] = []
    candidates: list[LoopCandidate] = []
    queries: list[tuple[int, int, float]] = []
    counts: Counter[str] = Counter()
    corrected_recv: dict[int, int] = {}
    states: list[tuple[int, str]] = []
    with Bag(live.recording) as rec:
        wanted = [t for t in ("/lc2/odom_corrected", "/lc2/loop_candidates", "/lc2/descriptor",
                              "/lc2/localization_state") if t in rec.topics]
        for topic, _type, t_ns, msg in rec.messages(wanted):
            if topic == "/lc2/localization_state":
                states.append((t_ns, str(msg.data)))
                continue
            stamp = stamp_to_ns(msg.header.stamp)
            if topic == "/lc2/odom_corrected":
                corrected.append((stamp, pose_to_matrix(msg.pose.pose)))
                corrected_recv.setdefault(stamp, t_ns)
            elif topic == "/lc2/descriptor":
                queries.append((stamp, stamp, float("nan")))
            else:
                counts["candidate_messages"] += 1
                candidates.extend(candidate_table.decode(cloud_to_array(msg), stamp))
    graph = OnlinePoseGraph.load(live.graph, cfg.pose_graph)
    ns = np.array([s for s, _ in odom], dtype=np.int64)
    idx = [int(np.argmin(np.abs(ns * 1e-9 - s))) for s in graph.stamps]
    kf_ns = [int(ns[i]) for i in idx]
    loops = graph.loops
    drops: Counter[str] = Counter()
    for values in live.diagnostics.values():
        for k, v in values.items():
            if k.startswith("drop."):
                drops[k.removeprefix("drop.")] += int(v)
    def received(node: str, key: str) -> int:
        return int(live.diagnostics.get(f"lc2/{node}", {}).get(key, 0))

    counts.update(sent_points=live.sent.get("/points", 0), sent_odom=live.sent.get("/odom", 0),
                  received_points=received("range_image_node", "in.points.total"),
                  received_odom_range_image=received("range_image_node", "in.odom.total"),
                  received_odom_pose_graph=received("pose_graph_node", "in.odom.total"))
    counts.update(odom=len(odom), keyframes=len(graph), queries=len(queries),
                  candidates=len(candidates), loops=len(loops),
                  **dataclasses.asdict(count_loops(loops)))
    run = OfflineRun(
        odom=traj(odom), corrected=traj(corrected),
        keyframes=traj([(kf_ns[k], odom[i][1]) for k, i in enumerate(idx)]),
        keyframes_corrected=traj(list(zip(kf_ns, graph.poses(), strict=True))),
        queries=queries, candidates=candidates, loops=loops,
        truth=traj(truth) if truth else None, counts=dict(counts), drops=dict(drops),
        latency_ms=_node_latency(live.diagnostics) | _recorded_latency(live.recording),
        seconds=live.seconds)
    # the state at the end (it may change after the last keyframe: loops still in flight)
    final = {"localization_final": max(states)[1]} if states else {}
    write_run(run, out, cfg, source={"kind": "live", "bag": str(input_bag),
                                     "recording": str(live.recording)}, graph=None,
              extra=final)
    if states:
        write_localization(out / LOCALIZATION_FILE, [s * 1e-9 for s in kf_ns],
                           keyframe_states(kf_ns, corrected_recv, states))
    shutil.copyfile(live.graph, out / "graph.npz")
    return run


# ------------------------------------------------------------------------------ the demo


def demo_config(cfg: Config) -> Config:
    """The demo's config: only the two sessions it needs are simulated, over
    ``demo.route_length_m``."""
    from lc2_core.config import config_from_dict, config_to_dict

    data = config_to_dict(cfg)
    data["sim"]["sessions"] = list(dict.fromkeys([cfg.sim.database_session,
                                                  cfg.demo.query_session]))
    if cfg.demo.route_length_m:
        data["sim"]["route_length_m"] = cfg.demo.route_length_m
    return config_from_dict(data)

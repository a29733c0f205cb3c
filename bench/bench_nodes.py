"""Node-suite speed: per-node latency at 10 Hz, end-to-end latency, highest sustained rate.

The four nodes run in one process, spun as the in-process launcher spins them (its default
``per_node`` set-up: a single-threaded executor per node, each in its own thread), with the
shipped light model (``model.inference`` auto: the fastest path within
tolerance) and a 1000-entry database built by it. A publisher replays a synthetic street
drive at ``speed`` (10 m/s): 64 x 1024 scans (the z-buffered returns of a street of random
buildings, ~45k points, 0.5 MB) plus odometry at the same stamps; keyframes every 1 m,
queries every 5 m (2 Hz at 10 m/s, whatever the scan rate). The database holds 200 places
of the same street (range descriptors of scans every 2 m, noisy geotags) among 800 random
distractors, so the pose graph sees mostly true loops.

Reported:

* ``latency_10hz``: per node, p50 / p95 of its callbacks' processing time (diagnostics'
  ``latency_ms``) at 10 Hz;
* ``e2e_10hz``: per query, from publishing its scan to its ``lc2/loop_candidates``
  received (``scan_to_candidates_ms``, the demo's scan -> candidates) and to its
  ``lc2/loop_decisions`` received, its loops decided and in the graph
  (``scan_to_integrated_ms``, the demo's scan -> integrated); the pose-graph node's own
  time from receiving a candidate table to its loops in the graph (``integrate_ms``, its
  diagnostics series: through the worker process); and per
  odometry message, from publishing it to its ``lc2/odom_corrected`` received
  (``odom_to_corrected_ms``, the demo's odom -> corrected). ``e2e_10hz_runs`` repeats the
  10 Hz drive ``repeats`` times with the default set-up (``e2e_10hz`` is the first). The
  loop markers (``lc2/loops``) are not timed: they follow on the path timer
  (``nodes.path_period_s``), as a display does not need them sooner;
* ``sustained``: for each tried scan rate, whether every scan was received and every query
  went through the whole pipeline (its loop decisions received); ``max_sustained_hz`` is
  the highest rate that did;
* ``executors``: ``latency_10hz`` and ``e2e_10hz`` of the other set-ups (``single``: one
  single-threaded executor; ``multi``: rclpy's multi-threaded executor; ``processes``:
  ``lc2 launch --processes``, per-node latency from ``/diagnostics``), same drive.

The drive is published from a process of its own (:func:`_publisher_main`), as a LiDAR
driver and odometry are: published from the nodes' process, the clouds built as rclpy
messages competed with the nodes for the GIL. The collector (a probe node) spins on an
executor of its own in the bench process. Times are ``time.monotonic`` (CLOCK_MONOTONIC,
one clock for both processes).
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from lc2_core.config import Config, render_yaml
from lc2_core.geometry import yaw_matrix
from lc2_core.projection import project
from lc2_core.sensors import preset
from lc2_core.sim.street import street_points

__all__ = ["run"]

S = 1_000_000_000


def _local(world: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """The world's points within 60 m of ``pose``, in its frame."""
    rel = world - pose[:3, 3].astype(np.float32)
    return rel[np.einsum("ij,ij->i", rel, rel) < 3600.0] @ pose[:3, :3].astype(np.float32)


def _scans(world: np.ndarray, poses: list[np.ndarray]) -> list[np.ndarray]:
    """Sensor-like scans: the nearest return per 64 x 1024 pixel within 60 m."""
    lidar = preset("os1-64")
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    out = []
    for pose in poses:
        local = _local(world, pose)
        img = project(local, lidar)
        pts = local[img.index[img.valid]]
        arr = np.zeros(len(pts), dtype)
        arr["x"], arr["y"], arr["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
        out.append(arr)
    return out


def _setup(root: Path, world: np.ndarray) -> Path:
    """Params file: shipped model, a 1000-entry database, queries every 5 m.

    The database is 200 places of the street (the range descriptor of a scan every 2 m
    along the drive's line, geotagged with 1 m noise) and 800 random distractors geotagged
    1 km away, so retrieval finds true loops among false ones, as on a real drive.
    """
    from lc2_core.database import EncoderInfo, PartData, create_database
    from lc2_core.model import load_model
    from lc2_core.pipeline import EncoderStage

    cfg = Config()
    cfg = dataclasses.replace(
        cfg, model=dataclasses.replace(cfg.model, threads=1),
        keyframe=dataclasses.replace(cfg.keyframe, distance_m=1.0, query_distance_m=5.0,
                                     max_gap_s=0.0),
        nodes=dataclasses.replace(cfg.nodes, points_sensor_qos=False, qos_depth=100))
    model = load_model(None, dataclasses.replace(cfg.model, inference="eager"))
    rng = np.random.default_rng(0)
    places = [yaw_matrix(0.0, (x, 1.0, 1.8)) for x in np.arange(0.0, 400.0, 2.0)]
    enc, lidar = EncoderStage(cfg, model), preset("os1-64")
    real = [enc.encode_range(project(_local(world, pose), lidar).range)[0] for pose in places]
    n_rand = 1000 - len(places)
    disp = rng.uniform(0.05, 1.0, (n_rand, *model.input_shape)).astype(np.float32)
    desc = np.concatenate([np.stack(real), model.disparity_encoder.encode(disp, batch_size=100)])
    geo = np.full((len(desc), 8), np.nan)
    geo[:len(places), 4:7] = [p[:3, 3] + rng.normal(0.0, 1.0, 3) * [1, 1, 0] for p in places]
    geo[len(places):, 4] = 1000.0 + np.arange(n_rand) * 0.4
    geo[len(places):, 5:7] = 0.0
    create_database(root / "db", PartData("bench", "street + distractors",
                                          desc.astype(np.float32), geo,
                                          [f"b{i}" for i in range(len(desc))]),
                    EncoderInfo.of(model, "disparity"), None)
    cfg = dataclasses.replace(cfg, database=dataclasses.replace(cfg.database,
                                                                path=str(root / "db")))
    params = root / "params.yaml"
    params.write_text(render_yaml(cfg))
    return params


def _publisher_main(conn: Any, world_path: str, ns: str) -> None:
    """The drive's publisher process: ``points`` and ``odom`` (in namespace ``ns``) on
    request over ``conn``.

    Requests: ``("ready", wait_s)`` answers True once the range-image node subscribes to
    both and the pose-graph node to ``odom``; ``("drive", poses, rate_hz, t0_ns)`` renders
    the scans first, then publishes them paced and answers ``(sent, odom_sent)``: stamp ->
    ``time.monotonic()`` of each publish; ``("stop",)`` ends it.
    """
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.context import Context
    from rclpy.node import Node
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import PointCloud2

    from lc2_ros.conversions import array_to_cloud, make_header, matrix_to_odometry
    from lc2_ros.middleware import use_shipped_profile

    use_shipped_profile()
    world = np.load(world_path)
    ctx = Context()
    rclpy.init(args=["bench_publisher", *(["--ros-args", "-r", f"__ns:={ns}"] if ns else [])],
               context=ctx)
    node = Node("bench_publisher", context=ctx)
    pub_pc = node.create_publisher(PointCloud2, "points", 200)
    pub_od = node.create_publisher(Odometry, "odom", 200)
    try:
        while True:
            req = conn.recv()
            if req[0] == "ready":
                end = time.monotonic() + req[1]
                while time.monotonic() < end and (pub_pc.get_subscription_count() < 1
                                                  or pub_od.get_subscription_count() < 2):
                    time.sleep(0.05)
                conn.send(pub_pc.get_subscription_count() >= 1
                          and pub_od.get_subscription_count() >= 2)
            elif req[0] == "drive":
                _, poses, rate_hz, t0_ns = req
                period = 1.0 / rate_hz
                stamps = [t0_ns + int(i * period * S) for i in range(len(poses))]
                # serialized before the clock starts: the drive's timing is the publishing's
                clouds = [serialize_message(array_to_cloud(scan, make_header(t, "os_lidar")))
                          for scan, t in zip(_scans(world, poses), stamps, strict=True)]
                odoms = [serialize_message(matrix_to_odometry(p, make_header(t, "odom"),
                                                              "base_link"))
                         for p, t in zip(poses, stamps, strict=True)]
                sent, odom_sent = {}, {}
                start = time.monotonic()
                for i, (stamp, cloud, odom) in enumerate(zip(stamps, clouds, odoms,
                                                             strict=True)):
                    delay = start + i * period - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    sent[stamp] = time.monotonic()
                    pub_pc.publish(cloud)
                    odom_sent[stamp] = time.monotonic()
                    pub_od.publish(odom)
                conn.send((sent, odom_sent))
            else:
                return
    finally:
        node.destroy_node()
        ctx.try_shutdown()


class _Rig:
    """The four nodes (in this process on ``executor``'s set-up, or ``processes``: launched
    by ``lc2 launch --processes``) plus a probe node that feeds and times them."""

    def __init__(self, params: Path, executor: str, world_path: Path) -> None:
        import rclpy
        from nav_msgs.msg import Odometry
        from rclpy.context import Context
        from rclpy.node import Node
        from sensor_msgs.msg import Image, PointCloud2

        from lc2_ros.common import settle_heap
        from lc2_ros.launcher import NodeSpinner, create_nodes, ros_arguments
        from lc2_ros.middleware import use_shipped_profile
        from lc2_ros.watch import DiagnosticsWatcher

        use_shipped_profile()  # as lc2's own processes do (before the first participant)
        self.ctx = Context()
        self.proc: subprocess.Popen[bytes] | None = None
        self.nodes: dict[str, Any] = {}
        ns = ""
        if executor == "processes":  # `lc2 launch --processes`: the nodes in four processes
            ns = f"/lc2bench_{os.getpid()}"
            rclpy.init(args=["bench", "--ros-args", "-r", f"__ns:={ns}"], context=self.ctx)
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "lc2_ros.cli", "launch", "--processes",
                 "--params-file", str(params), "--ros-arg=-r", f"--ros-arg=__ns:={ns}"],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        else:
            rclpy.init(args=["bench", *ros_arguments(params)], context=self.ctx)
            self.nodes = {n.get_name(): n for n in create_nodes(self.ctx)}
            settle_heap()  # as the launcher does once its nodes are built
        self.probe = Node("bench_probe", context=self.ctx)
        self.watcher = DiagnosticsWatcher(self.probe)
        # the probe (publisher and collector) always spins on its own executor, so the
        # nodes' set-up is the launcher's
        self.spinner = NodeSpinner(list(self.nodes.values()), self.ctx, executor) \
            if self.nodes else None
        self.probe_spinner = NodeSpinner([self.probe], self.ctx, "single")
        self.lock = threading.Lock()
        self.corrected: list[tuple[float, int]] = []
        self.odom_sent: dict[int, float] = {}
        ctx = multiprocessing.get_context("spawn")
        self.pipe, child = ctx.Pipe()
        self.publisher = ctx.Process(target=_publisher_main, args=(child, str(world_path), ns),
                                     daemon=True)
        self.publisher.start()
        self.candidates: dict[int, float] = {}  # stamp -> reception (time.monotonic)
        self.integrated: dict[int, float] = {}  # stamp -> lc2/loop_decisions reception
        qos = 200
        self.probe.create_subscription(Odometry, "lc2/odom_corrected", self._on_odom, qos)
        self.probe.create_subscription(PointCloud2, "lc2/loop_candidates",
                                       lambda m: self._on_table(self.candidates, m), qos)
        self.probe.create_subscription(PointCloud2, "lc2/loop_decisions",
                                       lambda m: self._on_table(self.integrated, m), qos)
        self.probe.create_subscription(Image, "lc2/range_image", lambda m: None, qos)
        if self.spinner is not None:
            self.spinner.start()
        self.probe_spinner.start()
        wait_s = 90 if self.proc else 20
        self.pipe.send(("ready", wait_s))  # the publisher's subscribers matched
        if not self.pipe.poll(wait_s + 30) or not self.pipe.recv():
            raise RuntimeError("the bench publisher found no nodes to publish to")
        end = time.monotonic() + wait_s
        while time.monotonic() < end and len(self.watcher.latest) < 4:
            time.sleep(0.05)

    def stats(self) -> dict[str, dict[str, Any]]:
        """Per node: points received and the callback latency (ms) - from the node objects
        in one process, from ``/diagnostics`` (last 200 calls) with processes."""
        if self.nodes:
            return {name: {"points": snap["inputs"].get("points", 0),
                           "latency_ms": snap["latency_ms"], "drops": dict(snap["drops"])}
                    for name, snap in ((n, node.diag.snapshot())
                                       for n, node in self.nodes.items())}
        time.sleep(1.5)  # one more diagnostics period
        out = {}
        for name, values in self.watcher.latest.items():
            lat = {k: float(values[f"latency_ms.{k}"]) for k in ("p50", "p95", "max")
                   if f"latency_ms.{k}" in values}
            out[name.removeprefix("lc2/")] = {
                "points": int(values.get("in.points.total", 0)), "latency_ms": lat,
                "drops": {k.removeprefix("drop."): int(v) for k, v in values.items()
                          if k.startswith("drop.") and v.isdigit()}}
        return out

    def _on_table(self, into: dict[int, float], msg: Any) -> None:
        """A candidate or decision table: its first reception, by the query's stamp."""
        from lc2_core.msgs import stamp_to_ns

        now = time.monotonic()
        with self.lock:
            into.setdefault(stamp_to_ns(msg.header.stamp), now)

    def integrate_ms(self) -> dict[str, Any]:
        """The pose-graph node's ``integrate`` series (since the last reset)."""
        if self.nodes:
            return dict(self.nodes["pose_graph_node"].diag.snapshot()["series"].get(
                "integrate", {"n": 0}))
        time.sleep(1.5)  # one more diagnostics period
        values = next((v for k, v in self.watcher.latest.items()
                       if k.endswith("pose_graph_node")), {})
        return {k: float(values[f"integrate_ms.{k}"]) for k in ("p50", "p95", "max")
                if f"integrate_ms.{k}" in values}

    def _on_odom(self, msg: Any) -> None:
        from lc2_core.msgs import stamp_to_ns

        with self.lock:
            self.corrected.append((time.monotonic(), stamp_to_ns(msg.header.stamp)))

    def drive(self, poses: list[np.ndarray], rate_hz: float, t0_ns: int) -> dict[int, float]:
        """Scans + odometry along ``poses`` at ``rate_hz``, from the publisher process;
        returns the publish time of each stamp's scan (its odometry's: ``odom_sent``)."""
        self.pipe.send(("drive", [np.asarray(p) for p in poses], rate_hz, t0_ns))
        sent, odom_sent = self.pipe.recv()
        self.odom_sent.update(odom_sent)
        return dict(sent)

    def close(self) -> None:
        if self.publisher.is_alive():
            self.pipe.send(("stop",))
            self.publisher.join(15)
        if self.spinner is not None:
            self.spinner.shutdown()
        self.probe_spinner.shutdown()
        for node in self.nodes.values():
            node.destroy_node()
        if self.proc is not None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.probe.destroy_node()
        self.ctx.try_shutdown()


def _reset_stats(rig: _Rig) -> None:
    for node in rig.nodes.values():
        node.diag.reset_latency()


def run(rates: tuple[float, ...] = (10.0, 20.0, 40.0, 80.0), seconds: float = 8.0,
        speed: float = 10.0, compare: tuple[str, ...] = ("single", "multi", "processes"),
        repeats: int = 5) -> dict[str, Any]:
    """Latency at 10 Hz and the highest sustained scan rate with the launcher's default
    executor set-up, plus the 10 Hz latencies of the ``compare`` set-ups (see the module
    docstring)."""
    from lc2_ros.launcher import EXECUTORS

    world = street_points(400.0, ground_points=150000)
    with tempfile.TemporaryDirectory() as tmp:
        params = _setup(Path(tmp), world)
        world_path = Path(tmp) / "world.npy"
        np.save(world_path, world)
        results = {"executor": EXECUTORS[0],
                   **_run_rig(params, world_path, EXECUTORS[0], rates, seconds, speed, repeats)}
        results["executors"] = {
            name: {k: v for k, v in _run_rig(params, world_path, name, (10.0,), seconds,
                                                speed, 1).items()
                   if k in ("latency_10hz", "e2e_10hz")}
            for name in compare}
    return results


def _run_rig(params: Path, world_path: Path, executor: str, rates: tuple[float, ...],
             seconds: float, speed: float, repeats: int) -> dict[str, Any]:
    """One rig (the four nodes on ``executor``) driven at each of ``rates``, 10 Hz
    ``repeats`` times."""
    results: dict[str, Any] = {}
    t_setup = time.perf_counter()
    rig = _Rig(params, executor, world_path)
    results["startup_s"] = round(time.perf_counter() - t_setup, 2)
    if rig.nodes:
        enc = rig.nodes["encoder_node"].stage.model.range_encoder
        # the path 'auto' picked at warm-up (the encoder keeps it per batch shape)
        results["inference_path"] = next(iter(enc._paths.values()), enc.inference)
    try:
        sustained = {}
        t0 = 10_000 * S
        runs = []
        for rate in [r for r in rates for _ in range(repeats if r == 10.0 else 1)]:
            n = int(rate * seconds)
            step = speed / rate  # the same speed at every rate: queries at speed / 5 m
            drive = [yaw_matrix(0.0, (5.0 + i * step, 1.0, 1.8)) for i in range(n)]
            _reset_stats(rig)
            before = rig.stats()
            cand_before, done_before = len(rig.candidates), len(rig.integrated)
            sent = rig.drive(drive, rate, t0)
            time.sleep(3.0)
            after = rig.stats()
            got = after["range_image_node"]["points"] - before["range_image_node"]["points"]
            queries = len({int(np.floor(i * step / 5.0 + 1e-9)) for i in range(n)})
            through = len(rig.candidates) - cand_before
            integrated = len(rig.integrated) - done_before
            drops = {k: {r: c - before[k]["drops"].get(r, 0) for r, c in v["drops"].items()
                         if c > before[k]["drops"].get(r, 0)}
                     for k, v in after.items()}
            sustained[str(rate)] = {"scans": n, "received": got, "queries": queries,
                                    "candidates": through, "integrated": integrated,
                                    "drops": {k: v for k, v in drops.items() if v},
                                    "ok": bool(got == n and through == integrated == queries)}
            if rate == 10.0:
                runs.append(_e2e(rig, sent))
                if len(runs) == 1:
                    results["latency_10hz"] = {k: v["latency_ms"] for k, v in after.items()}
                    results["e2e_10hz"] = runs[0]
            t0 += int((n + 100) * S)
        if len(runs) > 1:
            results["e2e_10hz_runs"] = runs
        results["sustained"] = sustained
        ok = [float(r) for r, v in sustained.items() if v["ok"]]
        results["max_sustained_hz"] = max(ok) if ok else 0.0
    finally:
        rig.close()
    return results


def _e2e(rig: _Rig, sent: dict[int, float]) -> dict[str, Any]:
    """Scan publish -> its candidates received, -> its loop decisions received; the node's
    candidates -> integrated; odometry publish -> its corrected odometry received."""
    from lc2_ros.diagnostics import duration_stats

    with rig.lock:
        candidates = dict(rig.candidates)
        integrated = dict(rig.integrated)
        corrected = list(rig.corrected)

    got: dict[int, float] = {}
    for t, stamp in corrected:
        got.setdefault(stamp, t)
    per_odom = [(got[s] - rig.odom_sent[s]) * 1e3 for s in sent if s in got and s in rig.odom_sent]
    to_candidates = [(candidates[s] - t) * 1e3 for s, t in sent.items() if s in candidates]
    to_integrated = [(integrated[s] - t) * 1e3 for s, t in sent.items() if s in integrated]
    return {"scan_to_candidates_ms": duration_stats(to_candidates),
            "scan_to_integrated_ms": duration_stats(to_integrated),
            "integrate_ms": rig.integrate_ms(),
            "odom_to_corrected_ms": duration_stats(per_odom)}

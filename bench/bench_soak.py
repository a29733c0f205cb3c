"""Burst soak: the live node chain at the nominal rate, bursts of several times that rate,
the nominal rate again after each; does latency come back once a burst is over?

The rig is :mod:`bench.bench_nodes`' (the four nodes in this process on the launcher's
default executor set-up, the shipped light model, the 1000-entry street database). The
probe drives the street, publishing a scan (64 x 1024, ~20k points) and an odometry message
at the same stamp ``rate`` times per second: ``nominal_hz`` (10 Hz, an OS1's rate) at
``speed`` (1.5 m/s) in ``before``, ``after_rate`` and ``after_replay``, ``burst_factor``
(5) times that rate in the two bursts:

* ``burst_rate``: the robot's speed unchanged (a sensor or driver that speeds up): the
  per-message work multiplies (every scan decoded and buffered by the range-image node,
  every odometry message answered by the pose-graph node), keyframes (every 1 m) and
  queries (every 5 m) do not;
* ``burst_replay``: the stamps and the drive run ``burst_factor`` times faster too (a bag
  replayed at ``-r 5``, a backlog released at once): keyframes, queries, model passes,
  searches and loops multiply as well.

The whole drive (375 m) stays within the database's 400 m of street.

Reported, per phase (messages by the phase they were *published* in):

* ``odom_to_corrected_ms``: p50 / p99 / max from publishing an odometry message to receiving
  the ``lc2/odom_corrected`` with its stamp; ``scan_to_range_image_ms`` the same for query
  scans -> ``lc2/range_image``; ``scan_to_loop_ms`` scan -> its loop in ``lc2/loops``;
* ``sent``, ``achieved_hz``, ``answered`` (corrected odometry received), ``unanswered``;
* ``drops`` per node, and the process's resident memory (``rss_mb``) at the phase's end.

``recovery`` (in each phase after a burst): its odometry latency cut into 1 s windows (by
publish time); ``recovered_after_s`` is the start of the first of 5 windows in a row whose
medians are within ``threshold_ms`` = max(2 x the baseline p50, the baseline p99, 5 ms)
(baseline: ``before`` after its first 10 s of start-up); ``recovered`` is whether that
happened within ``recover_within_s`` (10 s); ``later_windows_over`` counts the windows over
the threshold after that (load spikes of a shared machine, or a backlog that came back).
"""

from __future__ import annotations

import itertools
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bench.bench_nodes import S, _Rig, _scans, _setup
from lc2_core.geometry import yaw_matrix
from lc2_core.sim.street import street_points

__all__ = ["Phase", "recovery", "run"]


@dataclass(frozen=True)
class Phase:
    """One stretch of the soak: ``rate_hz`` messages per second for ``seconds``, the robot
    at ``speed_mps``."""

    name: str
    rate_hz: float
    seconds: float
    speed_mps: float


def _rss_mb() -> dict[str, float]:
    """Resident memory of this process now and at its peak (``VmRSS`` / ``VmHWM``), MB."""
    out = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out["rss_mb" if key == "VmRSS" else "peak_rss_mb"] = round(
                int(value.split()[0]) / 1024, 1)
    return out


def _stats(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64)
    if not a.size:
        return {"n": 0}
    return {"p50": round(float(np.percentile(a, 50)), 2),
            "p99": round(float(np.percentile(a, 99)), 2), "max": round(float(a.max()), 2),
            "n": int(a.size)}


def recovery(sent: list[tuple[float, int]], answered: dict[int, float], burst_end: float,
             threshold_ms: float, within_s: float, window_s: float = 1.0, settle: int = 5
             ) -> dict[str, Any]:
    """When the latency came back below ``threshold_ms`` after the burst.

    Args:
        sent: (publish time, stamp) of every odometry message after the burst.
        answered: stamp -> receipt time of its corrected odometry (an unanswered message
            counts as infinitely late).
        burst_end: publish time of the first message after the burst.
        settle: windows in a row within the threshold that make the recovery (one quiet
            window in a draining backlog is not one; a load spike a minute later is
            counted in ``later_windows_over`` instead).

    Returns:
        ``recovered_after_s`` (None when never), ``recovered`` (within ``within_s``),
        ``later_windows_over`` (windows over the threshold after the recovery), the
        threshold and the first 30 window medians (ms).
    """
    n_win = int(np.ceil((max(t for t, _ in sent) - burst_end + 1e-9) / window_s)) if sent else 0
    lat: list[list[float]] = [[] for _ in range(max(n_win, 1))]
    for t, stamp in sent:
        w = min(int((t - burst_end) / window_s), len(lat) - 1)
        lat[w].append((answered[stamp] - t) * 1e3 if stamp in answered else np.inf)
    medians = [float(np.median(v)) if v else np.nan for v in lat]
    ok = [not (m > threshold_ms) for m in medians]  # an empty window does not break it
    first = next((i for i in range(len(ok)) if all(ok[i:i + settle])), None)
    after = None if first is None else first * window_s
    return {"threshold_ms": round(threshold_ms, 2), "recovered_after_s": after,
            "recover_within_s": within_s,
            "recovered": bool(after is not None and after <= within_s),
            "later_windows_over": 0 if first is None else ok[first:].count(False),
            "windows": len(medians), "window_median_ms": [round(m, 1) for m in medians[:30]]}


def run(nominal_hz: float = 10.0, burst_factor: float = 5.0, speed: float = 1.5,
        seconds: tuple[float, float, float, float, float] = (30.0, 30.0, 40.0, 20.0, 50.0),
        recover_within_s: float = 10.0) -> dict[str, Any]:
    """The soak (see the module docstring): five phases on one rig, ``seconds`` long."""
    from lc2_ros.launcher import EXECUTORS

    fast = nominal_hz * burst_factor
    phases = [Phase("before", nominal_hz, seconds[0], speed),
              Phase("burst_rate", fast, seconds[1], speed),
              Phase("after_rate", nominal_hz, seconds[2], speed),
              Phase("burst_replay", fast, seconds[3], speed * burst_factor),
              Phase("after_replay", nominal_hz, seconds[4], speed)]
    length = sum(p.speed_mps * p.seconds for p in phases)
    world = street_points(400.0, ground_points=150000)
    grid = np.arange(5.0, 5.0 + length + 2.0, 1.0)  # one scan per metre, reused nearby
    scans = _scans(world, [yaw_matrix(0.0, (x, 1.0, 1.8)) for x in grid])
    with tempfile.TemporaryDirectory() as tmp:
        rig = _Rig(_setup(Path(tmp), world), EXECUTORS[0])
        try:
            return {"executor": EXECUTORS[0], "nominal_hz": nominal_hz, "burst_hz": fast,
                    "speed_mps": speed,
                    **_soak(rig, phases, scans, grid, recover_within_s)}
        finally:
            rig.close()


def _soak(rig: _Rig, phases: list[Phase], scans: list[np.ndarray], grid: np.ndarray,
          recover_within_s: float) -> dict[str, Any]:
    from sensor_msgs.msg import Image

    from lc2_core.msgs import stamp_to_ns
    from lc2_ros.conversions import array_to_cloud, make_header, matrix_to_odometry

    images: dict[int, float] = {}
    rig.probe.create_subscription(
        Image, "lc2/range_image",
        lambda m: images.setdefault(stamp_to_ns(m.header.stamp), time.perf_counter()), 200)
    clouds = [array_to_cloud(s, make_header(0, "os_lidar")) for s in scans]
    sent: list[tuple[str, float, int]] = []  # (phase, publish time, stamp)
    report: dict[str, Any] = {"phases": {}}
    drops_before = {k: dict(v["drops"]) for k, v in rig.stats().items()}
    stamp, x, t_next = 10_000 * S, 5.0, time.perf_counter() + 0.5
    for phase in phases:
        period = 1.0 / phase.rate_hz
        for _ in range(round(phase.rate_hz * phase.seconds)):
            while time.perf_counter() < t_next:
                time.sleep(0.0005)
            cloud = clouds[int(np.argmin(np.abs(grid - x)))]
            cloud.header = make_header(stamp, "os_lidar")
            now = time.perf_counter()
            rig.pub_pc.publish(cloud)
            rig.pub_od.publish(matrix_to_odometry(yaw_matrix(0.0, (x, 1.0, 1.8)),
                                                  make_header(stamp, "odom"), "base_link"))
            sent.append((phase.name, now, stamp))
            stamp += int(period * S)
            x += phase.speed_mps * period
            t_next += period
        stats = rig.stats()
        report["phases"][phase.name] = {
            "rate_hz": phase.rate_hz, "seconds": phase.seconds,
            "drops": {n: {r: c - drops_before[n].get(r, 0) for r, c in v["drops"].items()
                          if c > drops_before[n].get(r, 0)} for n, v in stats.items()},
            **_rss_mb()}
        drops_before = {k: dict(v["drops"]) for k, v in stats.items()}
    time.sleep(5.0)  # the tail drains
    with rig.lock:
        answered = {s: t for t, s in rig.corrected}
        loops = dict(rig.loops)
    for phase in phases:
        mine = [(t, s) for p, t, s in sent if p == phase.name]
        rep = report["phases"][phase.name]
        rep["sent"] = len(mine)
        rep["achieved_hz"] = round((len(mine) - 1) / (mine[-1][0] - mine[0][0]), 2)
        rep["answered"] = sum(s in answered for _, s in mine)
        rep["unanswered"] = rep["sent"] - rep["answered"]
        rep["odom_to_corrected_ms"] = _stats([(answered[s] - t) * 1e3 for t, s in mine
                                              if s in answered])
        rep["scan_to_range_image_ms"] = _stats([(images[s] - t) * 1e3 for t, s in mine
                                                if s in images])
        rep["scan_to_loop_ms"] = _stats([(loops[s] - t) * 1e3 for t, s in mine if s in loops])
    # the baseline leaves out the first 10 s (start-up: the first queries, the first solve)
    t_start = sent[0][1]
    pre = _stats([(answered[s] - t) * 1e3 for p, t, s in sent
                  if p == phases[0].name and t >= t_start + 10.0 and s in answered])
    report["baseline_odom_to_corrected_ms"] = pre
    threshold = max(2 * pre.get("p50", 0.0), pre.get("p99", 0.0), 5.0)
    for prev, phase in itertools.pairwise(phases):
        if prev.rate_hz > phase.rate_hz:  # the phase after a burst
            after = [(t, s) for p, t, s in sent if p == phase.name]
            report["phases"][phase.name]["recovery"] = recovery(
                after, answered, after[0][0], threshold, recover_within_s)
    report["graph_keyframes"] = len(rig.nodes["pose_graph_node"].stage.graph)
    report["memory"] = _rss_mb()
    return report

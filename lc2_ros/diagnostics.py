"""Per-node health on ``/diagnostics`` and rate-limited problem logging.

Every lc2 node owns one :class:`NodeDiagnostics`. The node calls :meth:`~NodeDiagnostics.
received` for each input message, :meth:`~NodeDiagnostics.published` for each output,
:meth:`~NodeDiagnostics.dropped` when it discards an input (with a short reason such as
``malformed_cloud``) and wraps its core call in :meth:`~NodeDiagnostics.timed`. A timer
publishes one ``diagnostic_msgs/DiagnosticStatus`` (name ``lc2/<node>``) per period, with:

* ``in.<topic>.hz`` / ``out.<topic>.hz``: message rates over the last period, and
  ``in.<topic>.total`` / ``out.<topic>.total``;
* ``drop.<reason>``: drops by reason since start;
* ``latency_ms.p50`` / ``latency_ms.p95`` / ``latency_ms.max``: processing time of the last
  200 core calls;
* ``<series>_ms.p50`` ... of a stage beyond one callback (:meth:`~NodeDiagnostics.record`;
  the pose-graph node's ``integrate_ms``: a candidate table received -> its loops decided
  and in the graph, through the worker process);
* ``last_error``: the text of the last problem.

The level is OK, or WARN when drops happened in the last period. (A node that cannot start
does not publish: it logs one fatal line and exits.)

Problems are logged through :class:`Throttle`: the first of each *kind* at once, then at
most once per ``nodes.log_throttle_s`` with the number suppressed meanwhile, so a stream of
bad clouds gives one line, not one per message. The kind is the drop reason
(``malformed_cloud``, ``stamp_backwards`` ...), never the problem text: clouds that differ
only in their field names, or any other text a sender controls, cannot open new kinds.
The throttle's table is bounded anyway (:data:`Throttle.MAX_KINDS`, least recently logged
kind evicted first), so its memory stays bounded whatever calls it.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, OrderedDict, deque
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy

__all__ = ["NodeDiagnostics", "Throttle", "duration_stats"]

class Throttle:
    """At most one log line per kind per period, over a bounded table of kinds.

    Args:
        period_s: minimum time between two lines of the same kind.
        clock: monotonic seconds (injectable for tests).
        max_kinds: most kinds remembered; a new kind beyond it evicts the least recently
            logged one (which then logs again at once when it recurs).
    """

    #: default bound of the kind table (lc2's nodes have a few dozen drop reasons).
    MAX_KINDS = 128

    def __init__(self, period_s: float, clock: Any = time.monotonic,
                 max_kinds: int = MAX_KINDS) -> None:
        self._period = float(period_s)
        self._clock = clock
        self._max = int(max_kinds)
        self._last: OrderedDict[str, float] = OrderedDict()
        self._suppressed: Counter[str] = Counter()

    def __len__(self) -> int:
        return len(self._last)

    def check(self, kind: str) -> int | None:
        """``None`` to stay quiet, else the number of lines suppressed since the last one."""
        now = self._clock()
        last = self._last.get(kind)
        if last is not None and now - last < self._period:
            self._suppressed[kind] += 1
            return None
        self._last[kind] = now
        self._last.move_to_end(kind)
        while len(self._last) > self._max:
            old, _ = self._last.popitem(last=False)
            self._suppressed.pop(old, None)
        return self._suppressed.pop(kind, 0)


def duration_stats(values: Iterable[float]) -> dict[str, float | int]:
    """p50 / p95 / max / n of durations in ms (``{"n": 0}`` when there are none)."""
    a = np.asarray(list(values), dtype=np.float64)
    if not a.size:
        return {"n": 0}
    return {"p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)),
            "max": float(a.max()), "n": int(a.size)}


class NodeDiagnostics:
    """Counters, latency and last error of one node, published on ``/diagnostics``.

    Args:
        node: the rclpy node (its logger, clock and timer are used).
        period_s: publishing period.
        throttle_s: log rate limit per problem kind.
    """

    def __init__(self, node: Node, period_s: float, throttle_s: float) -> None:
        self._node = node
        self._name = f"lc2/{node.get_name()}"
        self._lock = threading.Lock()
        self._inputs: Counter[str] = Counter()
        self._outputs: Counter[str] = Counter()
        self._prev_in: Counter[str] = Counter()
        self._prev_out: Counter[str] = Counter()
        self._drops: Counter[str] = Counter()
        self._events: Counter[str] = Counter()
        self._values: dict[str, str] = {}
        self._prev_drops = 0
        self._latency: deque[float] = deque(maxlen=200)
        self._series: dict[str, deque[float]] = {}
        self._last_error = ""
        self._last_t = time.monotonic()
        self._throttle = Throttle(throttle_s)
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._pub = node.create_publisher(DiagnosticArray, "/diagnostics", qos)
        self._timer = node.create_timer(period_s, self.publish)

    def received(self, topic: str) -> None:
        """Count one input message on ``topic``."""
        with self._lock:
            self._inputs[topic] += 1

    def published(self, topic: str, count: int = 1) -> None:
        """Count ``count`` output messages on ``topic``."""
        with self._lock:
            self._outputs[topic] += count

    def set_value(self, key: str, value: str) -> None:
        """A named value reported with every status (e.g. the localization state)."""
        with self._lock:
            self._values[key] = value

    def event(self, key: str) -> None:
        """Count an outcome that is not a drop (e.g. ``registration.ok``)."""
        with self._lock:
            self._events[key] += 1

    def dropped(self, reason: str, detail: str) -> None:
        """Count a dropped input and log it (rate-limited per kind).

        Args:
            reason: short snake_case reason, the diagnostics key (``drop.<reason>``).
            detail: human-readable explanation (e.g. the exception text).
        """
        with self._lock:
            self._drops[reason] += 1
            self._last_error = f"{reason}: {detail}"
        self.warn(reason, f"dropped ({reason}): {detail}")

    def warn(self, reason: str, text: str) -> None:
        """Log a warning, at most once per period for each ``reason`` (whatever ``text``)."""
        suppressed = self._throttle.check(reason)
        if suppressed is None:
            return
        more = f" ({suppressed} more like this since the last report)" if suppressed else ""
        self._node.get_logger().warning(text + more)

    @contextmanager
    def timed(self) -> Iterator[None]:
        """Measure the wall time of the enclosed core call as processing latency."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            with self._lock:
                self._latency.append((time.perf_counter() - t0) * 1e3)

    def record(self, series: str, ms: float) -> None:
        """One duration of a named stage beyond the callbacks (e.g. ``integrate``: a loop
        candidate table received -> its loops in the graph), reported as ``<series>_ms.p50``,
        ``.p95`` and ``.max`` over its last 200 values."""
        with self._lock:
            self._series.setdefault(series, deque(maxlen=200)).append(float(ms))

    def reset_latency(self) -> None:
        """Start a new latency window (benchmarks measure one phase at a time)."""
        with self._lock:
            self._latency.clear()
            for values in self._series.values():
                values.clear()

    def snapshot(self) -> dict[str, Any]:
        """Current counters: ``inputs``, ``outputs``, ``drops``, ``events`` (dicts), latency,
        the named series (:meth:`record`; ``series``: name -> the same statistics), last
        error."""
        with self._lock:
            return {
                "inputs": dict(self._inputs), "outputs": dict(self._outputs),
                "drops": dict(self._drops), "events": dict(self._events),
                "last_error": self._last_error,
                "latency_ms": duration_stats(self._latency),
                "series": {k: duration_stats(v) for k, v in sorted(self._series.items()) if v},
            }

    def status(self) -> DiagnosticStatus:
        """The status for the period since the previous call (advances the rate window)."""
        snap = self.snapshot()
        now = time.monotonic()
        with self._lock:
            dt = max(now - self._last_t, 1e-6)
            values: list[tuple[str, str]] = []
            for prefix, counts, prev in (("in", self._inputs, self._prev_in),
                                         ("out", self._outputs, self._prev_out)):
                for topic in sorted(counts):
                    rate = (counts[topic] - prev[topic]) / dt
                    values.append((f"{prefix}.{topic}.hz", f"{rate:.2f}"))
                    values.append((f"{prefix}.{topic}.total", str(counts[topic])))
            self._prev_in = Counter(self._inputs)
            self._prev_out = Counter(self._outputs)
            self._last_t = now
            total_drops = sum(self._drops.values())
            new_drops = total_drops - self._prev_drops
            self._prev_drops = total_drops
        values += [(f"drop.{reason}", str(n)) for reason, n in sorted(snap["drops"].items())]
        values += [(f"event.{key}", str(n)) for key, n in sorted(snap["events"].items())]
        with self._lock:
            values += sorted(self._values.items())
        for prefix, lat in (("latency_ms", snap["latency_ms"]),
                            *((f"{k}_ms", v) for k, v in snap["series"].items())):
            if lat["n"]:
                values += [(f"{prefix}.{k}", f"{lat[k]:.2f}") for k in ("p50", "p95", "max")]
        values.append(("last_error", snap["last_error"]))
        if new_drops:
            level, message = DiagnosticStatus.WARN, f"{new_drops} input(s) dropped"
        else:
            level, message = DiagnosticStatus.OK, "ok"
        return DiagnosticStatus(level=level, name=self._name, message=message,
                                hardware_id=self._node.get_fully_qualified_name(),
                                values=[KeyValue(key=k, value=v) for k, v in values])

    def publish(self) -> None:
        """Publish the status now (the timer calls this every period)."""
        msg = DiagnosticArray(status=[self.status()])
        msg.header.stamp = self._node.get_clock().now().to_msg()
        self._pub.publish(msg)

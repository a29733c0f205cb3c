"""Record ROS topics into a rosbag2 (mcap) with rclpy and ``rosbags`` (``lc2 record``).

Subscriptions are raw (``raw=True``): the CDR bytes go into the bag as they arrived, with
the recorder node's clock at reception as the log time (sim time under ``use_sim_time``).
Topic types come from the ROS graph (``get_topic_names_and_types``), polled until every
requested topic has appeared, so the recorder may start before the publishers. Each
subscription adapts to the publishers it finds, like ``ros2 bag record``: reliable unless a
publisher is best-effort, transient-local when every publisher is (so latched topics such
as ``/tf_static`` are caught), and the publishers' offered QoS is stored in the bag.

The open MCAP chunk is written and flushed (``fsync``) every ``flush_period_s``
(:func:`lc2_core.bagrepair.flush_chunk`), so a recorder killed outright (``kill -9``, power
loss) leaves a file whose messages up to about that long before the crash survive;
:class:`lc2_core.bagio.Bag` reads such a file and ``lc2 bag recover`` repairs it.

The writer is closed on every exit path: :func:`record` returns when ``should_stop`` says
so (the CLI sets it from SIGINT / SIGTERM), first draining messages already received, then
closing the bag so that its index and ``metadata.yaml`` are complete and nothing received
is lost.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

from lc2_core.bagio import normalize_topic
from lc2_core.bagrepair import flush_chunk
from lc2_core.config import BagsConfig
from lc2_core.errors import BagError
from lc2_ros.replay import message_class, qos_profile

__all__ = ["RecordOptions", "RecordResult", "Recorder", "record"]

log = logging.getLogger(__name__)

_INFINITE_NS = 2**31 * 1_000_000_000


@dataclass(frozen=True)
class RecordOptions:
    """What and how to record (defaults: the ``bags`` config section).

    Attributes:
        topics: topic names to record (relative names are made absolute).
        qos_depth: subscription history depth; 0 = keep all (a keep-last reader history
            overwrites a burst that arrives faster than it is written).
        reliable: subscribe reliably unless a publisher offers only best effort.
        discovery_period_s: how often the graph is polled for topics not yet subscribed.
        flush_period_s: how often the open chunk is written and flushed to disk.
    """

    topics: tuple[str, ...]
    qos_depth: int = 0
    reliable: bool = True
    discovery_period_s: float = 0.5
    flush_period_s: float = 1.0

    @classmethod
    def from_config(cls, bags: BagsConfig, topics: Iterable[str],
                    **overrides: Any) -> RecordOptions:
        """Options from the ``bags`` config section, with keyword overrides."""
        base = {"qos_depth": bags.record_qos_depth, "reliable": bags.reliable,
                "discovery_period_s": bags.discovery_period_s,
                "flush_period_s": bags.record_flush_s}
        return cls(topics=tuple(topics), **{**base, **overrides})


@dataclass
class RecordResult:
    """What a recording holds.

    Attributes:
        path: the bag directory.
        counts: topic -> messages written.
        types: topic -> message type, for the topics that were subscribed.
        missing: requested topics never seen on the graph.
        skipped: topic -> type that could not be recorded (not installed or no definition).
    """

    path: Path
    counts: dict[str, int] = field(default_factory=dict)
    types: dict[str, str] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)

    @property
    def total(self) -> int:
        """All messages written."""
        return sum(self.counts.values())


def _qos_time(ns: int) -> Any:
    """rclpy duration in ns -> rosbags QosTime (rosbag2's infinite sentinel when huge)."""
    from rosbags.interfaces import QosTime

    if ns >= _INFINITE_NS or ns < 0:
        return QosTime(sec=2147483647, nsec=4294967295)
    return QosTime(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _to_bag_qos(profile: Any) -> Any:
    """An rclpy QoSProfile -> a rosbags Qos record (same enum values as rmw)."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
    )

    return Qos(history=QosHistory(int(profile.history)), depth=int(profile.depth),
               reliability=QosReliability(int(profile.reliability)),
               durability=QosDurability(int(profile.durability)),
               deadline=_qos_time(profile.deadline.nanoseconds),
               lifespan=_qos_time(profile.lifespan.nanoseconds),
               liveliness=QosLiveliness(int(profile.liveliness)),
               liveliness_lease_duration=_qos_time(
                   profile.liveliness_lease_duration.nanoseconds),
               avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))


class Recorder:
    """Subscribes to topics on ``node`` and writes what arrives into a new mcap bag.

    Args:
        node: the node that owns the subscriptions and the discovery timer.
        out: bag directory to create; it must not exist.
        options: see :class:`RecordOptions`.

    Raises:
        BagError: ``out`` exists, or no topic was given.
    """

    def __init__(self, node: Node, out: str | Path, options: RecordOptions) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
        from rosbags.typesys import Stores, get_typestore

        if not options.topics:
            raise BagError("record needs at least one topic")
        self.node = node
        self.options = options
        self.result = RecordResult(path=Path(out))
        self._wanted = list(dict.fromkeys(normalize_topic(t) for t in options.topics))
        self._typestore = get_typestore(Stores.ROS2_JAZZY)
        self._subs: dict[str, Any] = {}
        try:
            self._writer = Writer(Path(out), version=9, storage_plugin=StoragePlugin.MCAP)
            self._writer.open()
        except (WriterError, OSError) as exc:
            raise BagError(f"cannot create bag {out}: {exc}") from exc
        self._closed = False
        self.discover()
        self._timer = node.create_timer(options.discovery_period_s, self.discover)
        self._flush_timer = node.create_timer(options.flush_period_s, self.flush)

    @property
    def pending(self) -> list[str]:
        """Requested topics not yet subscribed (not on the graph yet, or skipped)."""
        return [t for t in self._wanted if t not in self._subs and t not in self.result.skipped]

    def discover(self) -> None:
        """Subscribe to every requested topic that has appeared on the graph."""
        if self._closed or not (pending := self.pending):
            return
        graph = dict(self.node.get_topic_names_and_types())
        for topic in pending:
            if types := graph.get(topic):
                self._subscribe(topic, types[0])

    def flush(self) -> None:
        """Write what arrived since the last flush to the file and ``fsync`` it."""
        if not self._closed:
            flush_chunk(self._writer)

    def _subscribe(self, topic: str, msgtype: str) -> None:
        cls = message_class(msgtype)
        if cls is None or msgtype not in self._typestore.fielddefs:
            why = "not installed" if cls is None else "no definition in the typestore"
            log.warning("not recording %s: message type %s is %s", topic, msgtype, why)
            self.result.skipped[topic] = msgtype
            return
        infos = self.node.get_publishers_info_by_topic(topic)
        profiles = [i.qos_profile for i in infos]
        reliable = self.options.reliable and all(
            p.reliability != ReliabilityPolicy.BEST_EFFORT for p in profiles)
        latched = bool(profiles) and all(
            p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in profiles)
        conn = self._writer.add_connection(
            topic, msgtype, typestore=self._typestore,
            offered_qos_profiles=[_to_bag_qos(p) for p in profiles])
        counts = self.result.counts
        counts[topic] = 0
        clock = self.node.get_clock()

        def on_message(data: bytes) -> None:
            if self._closed:
                return
            self._writer.write(conn, clock.now().nanoseconds, data)
            counts[topic] += 1

        self._subs[topic] = self.node.create_subscription(
            cls, topic, on_message, qos_profile(self.options.qos_depth, reliable, latched),
            raw=True)
        self.result.types[topic] = msgtype
        log.info("recording %s (%s%s)", topic, msgtype, ", transient-local" if latched else "")

    def close(self) -> RecordResult:
        """Stop the subscriptions and close the bag (idempotent); returns the result."""
        if self._closed:
            return self.result
        self._closed = True
        self.node.destroy_timer(self._timer)
        self.node.destroy_timer(self._flush_timer)
        for sub in self._subs.values():
            self.node.destroy_subscription(sub)
        self._writer.close()
        self.result.missing = [t for t in self._wanted
                               if t not in self._subs and t not in self.result.skipped]
        return self.result


def record(node: Node, out: str | Path, options: RecordOptions,
           should_stop: Callable[[], bool], *, drain_s: float = 0.2,
           on_ready: Callable[[Recorder], None] | None = None) -> RecordResult:
    """Record until ``should_stop()`` is true, then drain and close the bag.

    Args:
        node: the recorder node (spun here on its own executor).
        out: bag directory to create.
        options: see :class:`RecordOptions`.
        should_stop: polled every 50 ms.
        drain_s: after the stop, keep taking already-received messages until none
            arrived for this long.
        on_ready: called with the :class:`Recorder` once the bag is open.

    Returns:
        A :class:`RecordResult`; the bag is closed and readable.

    Raises:
        BagError: ``out`` exists or cannot be created.
    """
    recorder = Recorder(node, out, options)
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    try:
        if on_ready is not None:
            on_ready(recorder)
        while not should_stop():
            executor.spin_once(timeout_sec=0.05)
        quiet_since = time.monotonic()
        seen = recorder.result.total
        while time.monotonic() - quiet_since < drain_s:
            executor.spin_once(timeout_sec=0.02)
            if recorder.result.total != seen:
                seen, quiet_since = recorder.result.total, time.monotonic()
    finally:
        result = recorder.close()
        executor.remove_node(node)
        executor.shutdown()
    if result.missing:
        log.warning("never saw topic(s) %s on the graph", ", ".join(result.missing))
    return result

"""Publish a rosbag2 onto ROS topics with rclpy (``lc2 replay``), without rosbag2 installed.

The bag is read by :mod:`lc2_core.bagio` (mcap or sqlite3, split files, bare ``.mcap``) and
every message goes out as the raw CDR bytes it was recorded with (``Publisher.publish``
accepts serialised bytes), so header stamps and every other field are exactly the
recording's and nothing is deserialised on the way. Messages leave in log-time order,
paced at ``rate`` times the recorded speed (``rate = 0``: as fast as the subscribers
acknowledge). ``/clock`` (rosgraph_msgs/Clock) can carry the bag time for nodes with
``use_sim_time``.

Publishers are reliable by default with a bounded history. As fast as possible
(``rate = 0``), the replay waits (up to ``ack_timeout_s``) for its subscribers to
acknowledge after every ``qos_depth`` messages on a topic, so it does not overrun the
history and lose messages. A paced replay does not wait: Fast DDS acknowledges on its
heartbeat (every 3 s by default), so each wait stalled a real-time replay by 0.8-2.6 s and
the nodes then received 10-25 messages at once (``make demo``, 2026-12-20), which is not how
a sensor publishes. The pacing itself bounds what is unacknowledged: a history of
``qos_depth`` messages holds 10 s of a 10 Hz topic. The last messages are always waited for
before the publishers close. Durability
follows the recording: topics recorded as transient-local (``/tf_static``) are replayed so.
Topics whose message type is not installed for rclpy are skipped with one warning.
"""

from __future__ import annotations

import importlib
import logging
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from lc2_core.bagio import Bag, normalize_topic
from lc2_core.config import BagsConfig
from lc2_core.errors import BagError

__all__ = [
    "ReplayOptions",
    "ReplayResult",
    "message_class",
    "parse_remaps",
    "qos_profile",
    "replay_bag",
]

log = logging.getLogger(__name__)

#: longest single sleep while pacing, so a stop request is seen within this time.
_MAX_SLEEP_S = 0.1


@dataclass(frozen=True)
class ReplayOptions:
    """How to replay a bag (defaults: the ``bags`` config section).

    Attributes:
        rate: speed factor; 0 publishes as fast as the subscribers keep up.
        topics: bag topics to replay; empty = all.
        remaps: bag topic -> published topic.
        start_offset_s: skip this much bag time after the first message.
        duration_s: replay this much bag time; None = to the end.
        clock: publish ``/clock`` with the bag time.
        clock_hz: rate of ``/clock`` in bag time.
        qos_depth: publisher history depth; 0 = keep all.
        reliable: reliable publishers (a best-effort subscriber still matches).
        ack_timeout_s: longest wait for acknowledgements after every ``qos_depth`` messages
            (``rate = 0`` only) and before the publishers close.
        wait_subscribers_s: before the first message, wait up to this long until every
            publisher has a subscriber (``min_subscribers[topic]`` of them where given:
            with several subscribers, the first match alone let the others miss the first
            messages).
        min_subscribers: output topic -> subscribers to wait for.
        progress: show a tqdm bar of bag time.
    """

    rate: float = 1.0
    topics: tuple[str, ...] = ()
    remaps: Mapping[str, str] = field(default_factory=dict)
    start_offset_s: float = 0.0
    duration_s: float | None = None
    clock: bool = False
    clock_hz: float = 100.0
    qos_depth: int = 100
    reliable: bool = True
    ack_timeout_s: float = 1.0
    wait_subscribers_s: float = 0.0
    min_subscribers: dict[str, int] = field(default_factory=dict)
    progress: bool = False

    @classmethod
    def from_config(cls, bags: BagsConfig, **overrides: Any) -> ReplayOptions:
        """Options from the ``bags`` config section, with keyword overrides."""
        base = {"rate": bags.replay_rate, "clock_hz": bags.clock_hz,
                "qos_depth": bags.qos_depth, "reliable": bags.reliable,
                "ack_timeout_s": bags.ack_timeout_s,
                "wait_subscribers_s": bags.wait_subscribers_s}
        return cls(**{**base, **overrides})


@dataclass
class ReplayResult:
    """What a replay published.

    Attributes:
        published: published topic -> messages sent.
        skipped: bag topic -> message type that is not installed (not replayed).
        first_ns: log time of the first replayed message (0 when none).
        last_ns: log time of the last replayed message (0 when none).
        wall_s: wall time from the first to the last message.
        ack_waits: waits for acknowledgements during the replay (``rate = 0`` only).
        behind_s: the furthest a paced replay fell behind the bag's timing, seconds (0
            for ``rate = 0``): a stall of the replay shows here, not as the nodes' latency.
    """

    published: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, str] = field(default_factory=dict)
    first_ns: int = 0
    last_ns: int = 0
    wall_s: float = 0.0
    ack_waits: int = 0
    behind_s: float = 0.0

    @property
    def total(self) -> int:
        """All messages published."""
        return sum(self.published.values())


def parse_remaps(items: Iterable[str]) -> dict[str, str]:
    """``["/a:=/b", "c:=/d"]`` -> ``{"/a": "/b", "/c": "/d"}`` (names made absolute).

    Raises:
        BagError: an item without ``:=`` or with an empty side.
    """
    remaps = {}
    for item in items:
        src, sep, dst = item.partition(":=")
        if not sep or not src.strip() or not dst.strip():
            raise BagError(f"remap {item!r} is not of the form /from:=/to")
        remaps[normalize_topic(src)] = normalize_topic(dst)
    return remaps


def message_class(msgtype: str) -> type | None:
    """The rclpy message class of ``pkg/msg/Type``, or None when it is not installed."""
    pkg, _, name = msgtype.rpartition("/")
    try:
        return getattr(importlib.import_module(pkg.replace("/", ".")), name)
    except (ImportError, AttributeError, ValueError):
        return None


def qos_profile(depth: int, reliable: bool, transient_local: bool = False) -> QoSProfile:
    """Reliable / best-effort profile with ``depth`` history (0 = keep all)."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_ALL if depth == 0 else HistoryPolicy.KEEP_LAST,
        depth=max(depth, 1),
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if transient_local
                    else DurabilityPolicy.VOLATILE))


def _wait_for_subscribers(publishers: Iterable[Any], timeout_s: float,
                          should_stop: Callable[[], bool] | None,
                          minimum: dict[str, int] | None = None) -> None:
    """Block until every publisher has its subscribers (``minimum[topic]``, default 1), or
    ``timeout_s`` passes (then warn)."""
    pubs = list(publishers)
    want = {p.topic_name: max(1, (minimum or {}).get(p.topic_name, 1)) for p in pubs}
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if all(p.get_subscription_count() >= want[p.topic_name] for p in pubs):
            return
        if should_stop is not None and should_stop():
            return
        time.sleep(0.01)
    lonely = [p.topic_name for p in pubs if p.get_subscription_count() < want[p.topic_name]]
    if lonely:
        log.warning("too few subscribers after %.1f s on %s; replaying anyway", timeout_s,
                    ", ".join(lonely))


def replay_bag(node: Node, path: str | Path, options: ReplayOptions | None = None,
               should_stop: Callable[[], bool] | None = None) -> ReplayResult:
    """Publish a bag's messages from ``node`` in log-time order.

    Args:
        node: the node that owns the publishers (they are destroyed at the end).
        path: bag directory or bare ``.mcap`` / ``.db3`` file.
        options: see :class:`ReplayOptions`.
        should_stop: polled between messages; True ends the replay early.

    Returns:
        A :class:`ReplayResult`.

    Raises:
        BagError: the bag cannot be read, a topic or remap is not in it, bad window.
    """
    from rosgraph_msgs.msg import Clock

    opts = options or ReplayOptions()
    if opts.rate < 0:
        raise BagError(f"rate must be >= 0, got {opts.rate}")
    result = ReplayResult()
    with Bag(path) as bag:
        selected = bag.select(opts.topics)
        bag.window(opts.start_offset_s, opts.duration_s)  # reject a bad window up front
        if unknown := sorted(set(opts.remaps) - set(bag.topics)):
            raise BagError(f"remapped topics not in the bag: {', '.join(unknown)}")
        publishers: dict[str, Any] = {}
        for topic in selected:
            info = bag.topics[topic]
            if info.count == 0:  # nothing to publish, and nobody to wait for
                continue
            cls = message_class(info.msgtype)
            if cls is None:
                result.skipped[topic] = info.msgtype
                continue
            publishers[topic] = node.create_publisher(
                cls, opts.remaps.get(topic, topic),
                qos_profile(opts.qos_depth, opts.reliable, info.transient_local))
        if result.skipped:
            log.warning("skipping %d topic(s) whose message types are not installed: %s",
                        len(result.skipped),
                        ", ".join(f"{t} ({m})" for t, m in result.skipped.items()))
        clock_pub = (node.create_publisher(Clock, "/clock", qos_profile(10, opts.reliable))
                     if opts.clock else None)
        try:
            if opts.wait_subscribers_s > 0 and publishers:
                _wait_for_subscribers(publishers.values(), opts.wait_subscribers_s,
                                      should_stop, opts.min_subscribers)
            _run(bag, publishers, clock_pub, opts, result, should_stop)
        finally:
            for pub in publishers.values():
                pub.wait_for_all_acked(Duration(seconds=opts.ack_timeout_s))
                node.destroy_publisher(pub)
            if clock_pub is not None:
                node.destroy_publisher(clock_pub)
    return result


def _run(bag: Bag, publishers: Mapping[str, Any], clock_pub: Any, opts: ReplayOptions,
         result: ReplayResult, should_stop: Callable[[], bool] | None) -> None:
    """The timed publishing loop of :func:`replay_bag`."""
    from builtin_interfaces.msg import Time
    from rosgraph_msgs.msg import Clock

    def publish_clock(ns: int) -> None:
        clock_pub.publish(Clock(clock=Time(sec=ns // 1_000_000_000,
                                           nanosec=ns % 1_000_000_000)))

    start, stop = bag.window(opts.start_offset_s, opts.duration_s)
    span_s = max(((stop if stop is not None else bag.end_ns + 1) - start) / 1e9, 0.0)
    period_ns = round(1e9 / opts.clock_hz)
    ack_timeout = Duration(seconds=opts.ack_timeout_s)
    since_ack = dict.fromkeys(publishers, 0)
    counts = dict.fromkeys(publishers, 0)
    bar = None
    if opts.progress:
        from tqdm import tqdm

        bar = tqdm(total=round(span_s, 3), unit="s", desc="replay", mininterval=0.5,
                   bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} bag s [{elapsed}<{remaining}]")
    wall0 = 0.0
    bag0 = -1
    next_tick = 0
    shown = 0.0

    def tick(now_bag: int) -> None:
        """Publish the latest /clock grid point <= now_bag that is not out yet."""
        nonlocal next_tick
        if now_bag >= next_tick:
            grid = bag0 + (now_bag - bag0) // period_ns * period_ns
            publish_clock(grid)
            next_tick = grid + period_ns

    if not publishers:
        return
    try:
        for topic, _msgtype, stamp, data in bag.messages(
                list(publishers), start_offset_s=opts.start_offset_s,
                duration_s=opts.duration_s, decode=False):
            if should_stop is not None and should_stop():
                break
            if bag0 < 0:
                bag0, wall0, next_tick = stamp, time.perf_counter(), stamp
                result.first_ns = stamp
            if opts.rate > 0:
                target = wall0 + (stamp - bag0) / 1e9 / opts.rate
                result.behind_s = max(result.behind_s, time.perf_counter() - target)
                while (now := time.perf_counter()) < target:
                    wake = target
                    if clock_pub is not None:
                        wake = min(wake, wall0 + (next_tick - bag0) / 1e9 / opts.rate)
                    time.sleep(min(max(wake - now, 0.0), _MAX_SLEEP_S))
                    if should_stop is not None and should_stop():
                        return
                    if clock_pub is not None:
                        tick(min(bag0 + round((time.perf_counter() - wall0) * opts.rate * 1e9),
                                 stamp))
            if clock_pub is not None:
                tick(stamp)
            pub = publishers[topic]
            pub.publish(bytes(data))
            counts[topic] += 1
            result.last_ns = stamp
            if opts.reliable and opts.qos_depth > 0 and opts.rate <= 0:
                since_ack[topic] += 1
                if since_ack[topic] >= opts.qos_depth:
                    pub.wait_for_all_acked(ack_timeout)
                    since_ack[topic] = 0
                    result.ack_waits += 1
            if bar is not None:
                done = (stamp - start) / 1e9
                bar.update(done - shown)
                shown = done
    finally:
        if bar is not None:
            bar.close()
        result.wall_s = time.perf_counter() - wall0 if bag0 >= 0 else 0.0
        result.published = {opts.remaps.get(t, t): n for t, n in counts.items()}

"""Watch a running lc2 suite on ``/diagnostics``: wait until it is up, or until it has
processed everything (used by the demo and the live tests, which drive ``lc2 launch``,
``lc2 replay`` and ``lc2 record`` as separate processes).

* :func:`wait_ready`: every node of the suite publishes diagnostics, and the given topics
  have at least one subscriber (e.g. ``lc2 record``'s, found on the graph).
* :func:`wait_drained` (after the input stopped): every stage received what the previous
  one published, and no counter moved while every node reported ``stable`` more times.

``python -m lc2_ros.watch ready|drained ...`` runs them as a command (exit 1 on timeout);
``drained --json F`` writes the last status values of every node.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from typing import Any

__all__ = ["NODE_NAMES", "DiagnosticsWatcher", "drained", "main", "wait_drained",
           "wait_ready"]

#: the suite's diagnostics status names.
NODE_NAMES = ("lc2/range_image_node", "lc2/encoder_node", "lc2/retrieval_node",
              "lc2/pose_graph_node")


class DiagnosticsWatcher:
    """The latest ``/diagnostics`` values per lc2 node, kept by a subscription of ``node``."""

    def __init__(self, node: Any) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        self.node = node
        self.latest: dict[str, dict[str, str]] = {}
        self.reports: dict[str, int] = dict.fromkeys(NODE_NAMES, 0)
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag,
                                 QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))

    def _on_diag(self, msg: Any) -> None:
        for status in msg.status:
            if status.name in NODE_NAMES:
                self.latest[status.name] = {kv.key: kv.value for kv in status.values}
                self.reports[status.name] += 1


def _total(values: dict[str, str], key: str) -> int:
    try:
        return int(values.get(key, "0"))
    except ValueError:
        return 0


def drained(latest: dict[str, dict[str, str]], expect: dict[str, int] | None = None) -> bool:
    """Whether every node reported and each stage received what the previous one published
    (range images -> encoder -> retrieval -> pose graph), and each ``"node:counter"`` of
    ``expect`` reached its value (e.g. ``lc2/pose_graph_node:in.odom.total``: what a replay
    sent)."""
    if any(n not in latest for n in NODE_NAMES):
        return False
    for key, want in (expect or {}).items():
        node, _, counter = key.rpartition(":")
        if _total(latest.get(node, {}), counter) < want:
            return False
    ri, enc, ret, pg = (latest[n] for n in NODE_NAMES)
    return (_total(enc, "in.lc2/range_image.total") >= _total(ri, "out.lc2/range_image.total")
            and _total(ret, "in.lc2/descriptor.total") >= _total(enc, "out.lc2/descriptor.total")
            and _total(pg, "in.lc2/loop_candidates.total")
            >= _total(ret, "out.lc2/loop_candidates.total"))


def _spin_until(node: Any, executor: Any, pred: Any, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        executor.spin_once(timeout_sec=0.05)
    return bool(pred())


def wait_ready(node: Any, executor: Any, watcher: DiagnosticsWatcher,
               subscribed: Sequence[str] = (), timeout_s: float = 60.0) -> bool:
    """Spin until every node reported and each topic of ``subscribed`` has a subscriber."""
    return _spin_until(node, executor, lambda: all(n in watcher.latest for n in NODE_NAMES)
                       and all(node.count_subscribers(t) > 0 for t in subscribed), timeout_s)


def wait_drained(node: Any, executor: Any, watcher: DiagnosticsWatcher,
                 timeout_s: float = 60.0, stable: int = 2,
                 expect: dict[str, int] | None = None) -> bool:
    """Spin until the suite is idle: :func:`drained` holds (with ``expect``) and no counter
    moved while every node reported ``stable`` more times (run it after the input
    stopped)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        counters = _counters(watcher.latest)
        target = {n: watcher.reports[n] + stable for n in NODE_NAMES}
        if not _spin_until(node, executor, lambda t=target: all(
                watcher.reports[n] >= t[n] for n in NODE_NAMES), end - time.monotonic()):
            return False
        if _counters(watcher.latest) == counters and drained(watcher.latest, expect):
            return True
    return False


def _counters(latest: dict[str, dict[str, str]]) -> dict[str, str]:
    return {f"{n}:{k}": v for n, vals in latest.items() for k, v in vals.items()
            if k.endswith(".total") or k.startswith("drop.")}


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m lc2_ros.watch ready|drained``; exit 0 when the condition held."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    p = argparse.ArgumentParser(prog="python -m lc2_ros.watch", description=__doc__)
    p.add_argument("what", choices=("ready", "drained"))
    p.add_argument("--subscribed", nargs="*", default=[], metavar="TOPIC",
                   help="ready: these topics must have a subscriber")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds (default 60)")
    p.add_argument("--json", default=None, help="write the last status values here")
    p.add_argument("--expect", nargs="*", default=[], metavar="NODE:COUNTER=N",
                   help="drained: also wait until these counters reach N (e.g. "
                        "lc2/pose_graph_node:in.odom.total=154)")
    args = p.parse_args(argv)
    expect = {}
    for item in args.expect:
        key, sep, value = item.rpartition("=")
        if not sep or ":" not in key or not value.isdigit():
            p.error(f"--expect {item!r} must look like NODE:COUNTER=N")
        expect[key] = int(value)
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node("lc2_watch", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        watcher = DiagnosticsWatcher(node)
        if args.what == "ready":
            ok = wait_ready(node, executor, watcher, args.subscribed, args.timeout)
        else:
            ok = wait_drained(node, executor, watcher, args.timeout, expect=expect)
        if args.json:
            from lc2_core.io import atomic_write_json

            atomic_write_json(args.json, watcher.latest)
    except KeyboardInterrupt:
        ok = False
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        context.try_shutdown()
    print(f"lc2 watch: {args.what} {'reached' if ok else 'NOT reached (timeout)'}", flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

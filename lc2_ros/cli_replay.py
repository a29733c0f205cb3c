"""``lc2 replay``: publish a rosbag2 onto ROS topics (see :mod:`lc2_ros.replay`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from lc2_core.cli.argtypes import config_value, non_negative_seconds, positive_seconds

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser], name: str) -> None:
    """Register ``lc2 replay``."""
    p = sub.add_parser(name, help="publish a rosbag2 (mcap / sqlite3 / bare .mcap) on ROS",
                       description="Publish a bag's messages in log-time order with their "
                                   "original bytes and header stamps.")
    p.add_argument("bag", type=Path, help="bag directory, or a bare .mcap / .db3 file")
    p.add_argument("--rate", type=config_value("bags.replay_rate"),
                   help="speed factor; 0 = as fast as possible "
                   "(default bags.replay_rate)")
    p.add_argument("--topics", nargs="+", default=[], metavar="TOPIC",
                   help="replay only these topics")
    p.add_argument("--remap", nargs="+", default=[], metavar="FROM:=TO",
                   help="publish bag topic FROM on TO")
    p.add_argument("--start-offset", type=non_negative_seconds, default=0.0, metavar="S",
                   help="skip the first S seconds of bag time")
    p.add_argument("--duration", type=positive_seconds, metavar="D",
                   help="replay D seconds of bag time")
    p.add_argument("--clock", nargs="?", type=float, const=0.0, metavar="HZ",
                   help="publish /clock from the bag time (at HZ, default bags.clock_hz)")
    p.add_argument("--qos-depth", type=config_value("bags.qos_depth"),
                   help="publisher history depth; 0 = keep all")
    p.add_argument("--best-effort", action="store_true", help="best-effort publishers")
    p.add_argument("--wait-subscribers", type=config_value("bags.wait_subscribers_s"), metavar="S",
                   help="wait up to S seconds for a subscriber on every topic")
    p.add_argument("--min-subscribers", nargs="*", default=[], metavar="TOPIC=N",
                   help="with --wait-subscribers: wait for N subscribers on TOPIC")
    p.add_argument("--info", action="store_true", help="print the bag's topics and exit")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--config", help="YAML config (bags section)")
    p.set_defaults(func=run)


def _print_info(path: Path) -> None:
    """Topics, types and counts of a bag, flagging what replay or decoding would skip."""
    from lc2_core.bagio import Bag
    from lc2_ros.replay import message_class

    with Bag(path) as bag:
        print(f"{bag.path}: {bag.storage}, {len(bag.files)} file(s), {bag.message_count} "
              f"messages, {bag.duration_ns / 1e9:.3f} s from {bag.start_ns} ns")
        for t in bag.topics.values():
            flags = "".join(flag for flag, on in (
                (" [transient-local]", t.transient_local),
                (" [no definition: not decodable]", not t.decodable),
                (" [type not installed: replay skips it]", message_class(t.msgtype) is None))
                if on)
            print(f"  {t.name}  {t.msgtype}  {t.count}{flags}")


def run(args: argparse.Namespace) -> int:
    """Replay the bag; Ctrl-C / SIGTERM stop it cleanly. Prints what was published."""
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    from lc2_core.config import load_config
    from lc2_core.errors import ConfigError
    from lc2_ros.middleware import use_shipped_profile
    from lc2_ros.replay import ReplayOptions, parse_remaps, replay_bag
    from lc2_ros.signals import stop_on_signals

    if args.info:
        _print_info(args.bag)
        return 0
    bags = load_config(args.config).bags
    overrides = {"topics": tuple(args.topics), "remaps": parse_remaps(args.remap),
                 "start_offset_s": args.start_offset, "duration_s": args.duration,
                 "clock": args.clock is not None, "progress": not args.no_progress}
    if args.clock:
        overrides["clock_hz"] = args.clock
    minimum = {}
    for item in args.min_subscribers:
        topic, sep, count = item.rpartition("=")
        if not sep or not topic or not count.isdigit():
            raise ConfigError(f"--min-subscribers {item!r} must look like TOPIC=N")
        minimum[topic] = int(count)
    overrides["min_subscribers"] = minimum
    for key, value in (("rate", args.rate), ("qos_depth", args.qos_depth),
                       ("wait_subscribers_s", args.wait_subscribers)):
        if value is not None:
            overrides[key] = value
    if args.best_effort:
        overrides["reliable"] = False
    options = ReplayOptions.from_config(bags, **overrides)

    with stop_on_signals() as stop:
        use_shipped_profile()
        context = Context()
        rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
        node = rclpy.create_node("lc2_replay", context=context)
        try:
            result = replay_bag(node, args.bag, options, should_stop=stop.is_set)
        finally:
            node.destroy_node()
            context.try_shutdown()
    print(f"lc2 replay: published {result.total} messages on {len(result.published)} "
          f"topic(s) in {result.wall_s:.2f} s" + (" (stopped early)" if stop.is_set() else "")
          + (f"; at most {result.behind_s * 1e3:.0f} ms behind the bag's timing"
             if options.rate > 0 else ""))
    for topic, count in result.published.items():
        print(f"  {topic}: {count}")
    for topic, msgtype in result.skipped.items():
        print(f"  {topic}: skipped ({msgtype} not installed)")
    return 0

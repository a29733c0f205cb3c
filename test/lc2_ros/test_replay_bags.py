"""lc2 replay: the real rosbag2 recordings go out on ROS and a real rclpy subscriber gets them."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import pytest

from lc2_core.bagio import Bag
from lc2_core.errors import BagError

ROOT = Path(__file__).resolve().parents[2]


class Collector:
    """Raw, reliable keep-all subscriptions spun in a background thread."""

    def __init__(self, context, topics: dict[str, str]) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        from lc2_ros.replay import message_class, qos_profile

        self.node = rclpy.create_node("lc2_test_collector", context=context)
        self.got: dict[str, list[bytes]] = defaultdict(list)
        self._lock = threading.Lock()
        for topic, msgtype in topics.items():
            self.node.create_subscription(message_class(msgtype), topic,
                                          lambda data, t=topic: self._add(t, data),
                                          qos_profile(0, True), raw=True)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def _add(self, topic: str, data: bytes) -> None:
        with self._lock:
            self.got[topic].append(data)

    def wait_for(self, counts: dict[str, int], timeout: float = 10.0) -> dict[str, list[bytes]]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if all(len(self.got[t]) >= n for t, n in counts.items()):
                    break
            time.sleep(0.02)
        time.sleep(0.1)  # anything extra would arrive now
        with self._lock:
            return {t: list(v) for t, v in self.got.items()}

    def close(self) -> None:
        self.executor.shutdown()
        self.thread.join(5)
        self.node.destroy_node()


def bag_payloads(path: Path, topics=None, **window) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = defaultdict(list)
    with Bag(path) as bag:
        for m in bag.messages(topics, decode=False, **window):
            out[m.topic].append(m.payload)
    return dict(out)


def _replay(context, path, **opts):
    import rclpy

    from lc2_ros.replay import ReplayOptions, replay_bag

    node = rclpy.create_node("lc2_test_replay", context=context)
    try:
        return replay_bag(node, path, ReplayOptions(**{"rate": 0.0, "wait_subscribers_s": 10.0,
                                                       **opts}))
    finally:
        node.destroy_node()


@pytest.mark.parametrize("rel", ["rosbag2/talker_sqlite3", "rosbag2/talker_mcap",
                                 "rosbag2/wbag_split_mcap",
                                 "nav2_odometry/nav2_turtlebot.mcap"])
def test_replay_real_bags_every_message_in_order(real_data, rclpy_context, rel):
    path = real_data / rel
    with Bag(path) as bag:
        topics = {t: i.msgtype for t, i in bag.topics.items() if i.count}
    from lc2_ros.replay import message_class

    installed = {t: m for t, m in topics.items() if message_class(m) is not None}
    assert installed == topics  # tf2_msgs included: `make` builds it
    # the test's own nodes also log on /rosout: the bag's /rosout goes elsewhere
    remaps = {"/rosout": "/lc2_test/rosout"} if "/rosout" in topics else {}
    expected = {remaps.get(t, t): v for t, v in bag_payloads(path, list(installed)).items()}
    sub = Collector(rclpy_context, {remaps.get(t, t): m for t, m in installed.items()})
    try:
        result = _replay(rclpy_context, path, remaps=remaps)
        got = sub.wait_for({t: len(v) for t, v in expected.items()})
    finally:
        sub.close()
    assert result.published == {t: len(v) for t, v in expected.items()}
    assert result.skipped == {t: m for t, m in topics.items() if t not in installed}
    assert got == expected  # every message, bytes equal, in the recorded order per topic


def test_replay_nav2_odometry_counts_and_stamps(real_data, rclpy_context):
    from nav_msgs.msg import Odometry
    from rclpy.serialization import deserialize_message

    path = real_data / "nav2_odometry" / "nav2_turtlebot.mcap"
    sub = Collector(rclpy_context, {"/odom": "nav_msgs/msg/Odometry"})
    try:
        result = _replay(rclpy_context, path, topics=("/odom",))
        got = sub.wait_for({"/odom": 2639})["/odom"]
    finally:
        sub.close()
    assert result.published == {"/odom": 2639} and len(got) == 2639
    odoms = [deserialize_message(b, Odometry) for b in got]
    stamps = [o.header.stamp.sec * 10**9 + o.header.stamp.nanosec for o in odoms]
    assert stamps[0] == 928_800_000_000 and stamps[-1] == 1_025_496_000_000  # sim time kept
    assert stamps == sorted(stamps)
    assert {(o.header.frame_id, o.child_frame_id) for o in odoms} == {("odom", "base_link")}


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_replay_skips_uninstalled_test_msgs_with_one_warning(real_data, rclpy_context, storage,
                                                             caplog):
    with caplog.at_level(logging.WARNING, logger="lc2_ros.replay"):
        result = _replay(rclpy_context, real_data / "rosbag2" / f"cdr_test_{storage}")
    assert result.total == 0
    assert result.skipped == {"/array_topic": "test_msgs/msg/Arrays",
                              "/test_topic": "test_msgs/msg/BasicTypes"}
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "test_msgs/msg/Arrays" in warnings[0]


def test_replay_rate_window_clock_and_remap(real_data, rclpy_context):
    from rclpy.serialization import deserialize_message
    from rosgraph_msgs.msg import Clock

    path = real_data / "nav2_odometry" / "nav2_turtlebot.mcap"
    window = {"start_offset_s": 20.0, "duration_s": 4.0}
    expected = bag_payloads(path, ["/odom"], **window)["/odom"]
    sub = Collector(rclpy_context, {"/robot/odom": "nav_msgs/msg/Odometry",
                                    "/clock": "rosgraph_msgs/msg/Clock"})
    try:
        result = _replay(rclpy_context, path, topics=("/odom",), rate=20.0, clock=True,
                         clock_hz=10.0, remaps={"/odom": "/robot/odom"}, **window)
        got = sub.wait_for({"/robot/odom": len(expected)})
    finally:
        sub.close()
    assert got["/robot/odom"] == expected
    assert result.published == {"/robot/odom": len(expected)}
    # 4 s of bag time at 20x takes ~0.2 s of wall time (never less)
    span_s = (result.last_ns - result.first_ns) / 1e9
    assert 3.9 < span_s <= 4.0
    assert span_s / 20.0 * 0.95 <= result.wall_s < span_s / 20.0 + 1.0
    # /clock ticks on a 10 Hz grid of bag time from the first message to the last; /odom
    # (27 Hz, gaps <= 45 ms) puts a message in every 100 ms cell, so no tick is missing.
    clocks = [deserialize_message(b, Clock).clock for b in got["/clock"]]
    ns = [c.sec * 10**9 + c.nanosec for c in clocks]
    period = 100_000_000
    assert ns == [result.first_ns + k * period
                  for k in range((result.last_ns - result.first_ns) // period + 1)]


def test_replay_rejects_bad_requests(real_data, rclpy_context):
    from lc2_ros.replay import parse_remaps

    path = real_data / "rosbag2" / "wbag_split_mcap"
    with pytest.raises(BagError, match="no topic /nope"):
        _replay(rclpy_context, path, topics=("/nope",), wait_subscribers_s=0.0)
    with pytest.raises(BagError, match="remapped topics not in the bag"):
        _replay(rclpy_context, path, remaps={"/nope": "/x"}, wait_subscribers_s=0.0)
    with pytest.raises(BagError, match="rate"):
        _replay(rclpy_context, path, rate=-1.0)
    assert parse_remaps(["AAA:=/a", "/b:=c"]) == {"/AAA": "/a", "/b": "/c"}
    with pytest.raises(BagError, match="form"):
        parse_remaps(["/a=/b"])


def test_replay_cli_subprocess(real_data, rclpy_context):
    path = real_data / "nav2_odometry" / "nav2_turtlebot.mcap"
    expected = bag_payloads(path, ["/amcl_pose"])
    sub = Collector(rclpy_context, {"/amcl_pose": "geometry_msgs/msg/PoseWithCovarianceStamped"})
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "lc2_ros.cli", "replay", str(path), "--rate", "0",
             "--topics", "/amcl_pose", "/tf_static", "--wait-subscribers", "10",
             "--no-progress"],
            cwd=ROOT, env=dict(os.environ), capture_output=True, text=True, timeout=60)
        got = sub.wait_for({"/amcl_pose": 135})
    finally:
        sub.close()
    assert proc.returncode == 0, proc.stderr
    assert got["/amcl_pose"] == expected["/amcl_pose"]
    assert "published 136 messages" in proc.stdout  # /tf_static's one too
    assert "not installed" not in proc.stdout + proc.stderr


def test_replay_cli_stops_cleanly_on_sigint(real_data, rclpy_context):
    import signal

    path = real_data / "nav2_odometry" / "nav2_turtlebot.mcap"  # 97 s of bag time
    sub = Collector(rclpy_context, {"/odom": "nav_msgs/msg/Odometry"})
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "lc2_ros.cli", "replay", str(path), "--topics", "/odom",
             "--wait-subscribers", "10", "--no-progress"], cwd=ROOT, env=dict(os.environ),
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        sub.wait_for({"/odom": 10}, timeout=30)  # real time: ~27 messages per second
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=20)
        stopped_in = time.monotonic() - t0
        got = sub.wait_for({}, timeout=0.5)["/odom"]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sub.close()
    assert proc.returncode == 0, stderr
    assert "(stopped early)" in stdout and stopped_in < 5.0
    sent = int(stdout.split("published ")[1].split()[0])
    assert 10 <= sent < 2639 and len(got) == sent
    assert got == bag_payloads(path, ["/odom"])["/odom"][:sent]


def test_replay_cli_info_lists_topics_and_what_is_skipped(real_data, capsys):
    from lc2_ros.cli import main

    assert main(["replay", str(real_data / "nav2_odometry" / "nav2_turtlebot.mcap"),
                 "--info"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "mcap, 1 file(s), 8197 messages, 97.355 s" in lines[0]
    assert "  /odom  nav_msgs/msg/Odometry  2639" in lines
    assert "  /tf_static  tf2_msgs/msg/TFMessage  1 [transient-local]" in lines
    assert main(["replay", str(real_data / "rosbag2" / "cdr_test_mcap"), "--info"]) == 0
    assert ("  /test_topic  test_msgs/msg/BasicTypes  3 [transient-local] "
            "[type not installed: replay skips it]") in capsys.readouterr().out.splitlines()
    assert main(["replay", str(real_data / "nope"), "--info"]) == 2
    assert "lc2 replay: error: bag" in capsys.readouterr().err


def test_replay_clock_drives_a_use_sim_time_node(real_data, rclpy_context):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    path = real_data / "nav2_odometry" / "nav2_turtlebot.mcap"
    node = rclpy.create_node("lc2_test_sim_time", context=rclpy_context,
                             parameter_overrides=[Parameter("use_sim_time", value=True)])
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    try:
        assert node.get_clock().now().nanoseconds == 0  # no /clock yet
        result = _replay(rclpy_context, path, topics=("/odom",), rate=10.0, clock=True,
                         clock_hz=20.0, start_offset_s=30.0, duration_s=2.0,
                         wait_subscribers_s=0.0)
        deadline = time.monotonic() + 5
        while node.get_clock().now().nanoseconds < result.last_ns - 50_000_000:
            assert time.monotonic() < deadline, node.get_clock().now()
            time.sleep(0.01)
        now = node.get_clock().now().nanoseconds
    finally:
        executor.shutdown()
        thread.join(5)
        node.destroy_node()
    with Bag(path) as bag:
        assert result.first_ns >= bag.start_ns + 30_000_000_000
    assert result.last_ns - 50_000_000 <= now <= result.last_ns  # the node runs on bag time


def _string_bag(out: Path, n: int, period_ns: int) -> list[bytes]:
    """An mcap bag of ``n`` std_msgs/String on /chatter, ``period_ns`` apart."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    string = ts.types["std_msgs/msg/String"]
    writer = Writer(out, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    conn = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=ts)
    sent = []
    for i in range(n):
        data = bytes(ts.serialize_cdr(string(data=f"m{i}"), "std_msgs/msg/String"))
        writer.write(conn, 1_000_000_000 + i * period_ns, data)
        sent.append(data)
    writer.close()
    return sent


def test_a_paced_replay_never_stops_for_acknowledgements(tmp_path, rclpy_context):
    """At rate 0 the replay waits for acknowledgements after every qos_depth messages; paced,
    it never does (each wait stalled a real-time replay by up to Fast DDS's 3 s heartbeat),
    and every message still arrives, in order."""
    sent = _string_bag(tmp_path / "bag", n=24, period_ns=20_000_000)
    for rate, waits in ((0.0, 24 // 4), (1.0, 0)):
        sub = Collector(rclpy_context, {"/chatter": "std_msgs/msg/String"})
        try:
            result = _replay(rclpy_context, tmp_path / "bag", rate=rate, qos_depth=4,
                             ack_timeout_s=5.0)
            got = sub.wait_for({"/chatter": len(sent)})["/chatter"]
        finally:
            sub.close()
        assert got == sent
        assert result.ack_waits == waits
        assert result.behind_s >= 0.0 and (rate > 0.0 or result.behind_s == 0.0)

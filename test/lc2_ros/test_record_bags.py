"""lc2 record: real rclpy recording into mcap; round trip with lc2 replay; clean SIGTERM."""

from __future__ import annotations

import os
import signal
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


def _payloads(path: Path, topics=None) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = defaultdict(list)
    with Bag(path) as bag:
        for m in bag.messages(topics, decode=False):
            out[m.topic].append(m.payload)
    return dict(out)


class BackgroundRecorder:
    """lc2_ros.record.record() on its own node in a thread, stopped by an event."""

    def __init__(self, context, out: Path, topics: list[str]) -> None:
        import rclpy

        from lc2_ros.record import RecordOptions, record

        self.node = rclpy.create_node("lc2_test_recorder", context=context)
        self.stop = threading.Event()
        self.ready = threading.Event()
        self.result = None
        self.error: BaseException | None = None
        options = RecordOptions(topics=tuple(topics), discovery_period_s=0.1)

        def target() -> None:
            try:
                self.result = record(self.node, out, options, self.stop.is_set,
                                     on_ready=lambda _: self.ready.set())
            except BaseException as exc:  # surfaced in finish()
                self.error = exc
                self.ready.set()

        self.thread = threading.Thread(target=target, daemon=True)
        self.thread.start()
        assert self.ready.wait(10)

    def finish(self):
        self.stop.set()
        self.thread.join(10)
        self.node.destroy_node()
        if self.error is not None:
            raise self.error
        return self.result


def _replay(context, path: Path, **opts):
    import rclpy

    from lc2_ros.replay import ReplayOptions, replay_bag

    node = rclpy.create_node("lc2_test_replay", context=context)
    try:
        return replay_bag(node, path, ReplayOptions(rate=0.0, wait_subscribers_s=10.0, **opts))
    finally:
        node.destroy_node()


@pytest.mark.parametrize(("rel", "topics"), [
    ("rosbag2/wbag_split_mcap", ["/AAA", "/BBB", "/CCC", "/DDD", "/EEE", "/FFF", "/GGG", "/HHH"]),
    ("nav2_odometry/nav2_turtlebot.mcap", ["/odom", "/amcl_pose"]),
])
def test_record_then_replay_round_trip(real_data, rclpy_context, tmp_path, rel, topics):
    source = real_data / rel
    original = _payloads(source, topics)
    rec = BackgroundRecorder(rclpy_context, tmp_path / "rec", topics)
    try:
        replayed = _replay(rclpy_context, source, topics=tuple(topics))
    finally:
        result = rec.finish()
    assert replayed.published == {t: len(v) for t, v in original.items()}
    assert result.counts == {t: len(v) for t, v in original.items()}
    assert result.missing == [] and result.skipped == {}
    recorded = _payloads(tmp_path / "rec")
    assert recorded == original  # same bytes, same order, every topic
    with Bag(source) as src:
        types = {t: i.msgtype for t, i in src.topics.items() if t in topics}
        orig_first = {t: next(src.messages([t])) for t in topics}
    with Bag(tmp_path / "rec") as bag:
        assert bag.storage == "mcap" and (tmp_path / "rec" / "metadata.yaml").exists()
        assert {t: i.msgtype for t, i in bag.topics.items()} == types
        stamps = [m.timestamp_ns for m in bag.messages(decode=False)]
        assert stamps == sorted(stamps)
        if "/amcl_pose" in topics:  # replayed transient-local, recorded as offered
            assert bag.topics["/amcl_pose"].transient_local
            assert not bag.topics["/odom"].transient_local
        # decoded, the recording gives back the original messages (header stamps untouched)
        for t in topics:
            assert repr(next(bag.messages([t])).payload) == repr(orig_first[t].payload)

    # ... and replaying the recording gives it back once more
    rec2 = BackgroundRecorder(rclpy_context, tmp_path / "rec2", topics)
    try:
        _replay(rclpy_context, tmp_path / "rec")
    finally:
        rec2.finish()
    assert _payloads(tmp_path / "rec2") == original


def test_record_refuses_existing_output(rclpy_context, tmp_path):
    import rclpy

    from lc2_ros.record import Recorder, RecordOptions

    node = rclpy.create_node("lc2_test_recorder", context=rclpy_context)
    try:
        with pytest.raises(BagError, match="exists"):
            Recorder(node, tmp_path, RecordOptions(topics=("/x",)))
        with pytest.raises(BagError, match="at least one topic"):
            Recorder(node, tmp_path / "new", RecordOptions(topics=()))
    finally:
        node.destroy_node()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_record_signal_leaves_a_complete_bag(rclpy_context, tmp_path, sig):
    import rclpy
    from rclpy.duration import Duration
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import String

    from lc2_ros.replay import qos_profile

    out = tmp_path / "sig"
    proc = subprocess.Popen(
        [sys.executable, "-m", "lc2_core.cli", "record", "--topics", "/lc2_test/chatter",
         "--out", str(out)], cwd=ROOT, env=dict(os.environ), stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True)
    node = rclpy.create_node("lc2_test_talker", context=rclpy_context)
    try:
        pub = node.create_publisher(String, "/lc2_test/chatter", qos_profile(10, True))
        deadline = time.monotonic() + 30
        while pub.get_subscription_count() == 0:
            assert time.monotonic() < deadline, "recorder never subscribed"
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.02)
        sent = [f"message {i}" for i in range(300)]
        for i, text in enumerate(sent):
            pub.publish(String(data=text))
            if i % 10 == 9:
                assert pub.wait_for_all_acked(Duration(seconds=5))
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        node.destroy_node()
    assert proc.returncode == 0, stderr
    assert "wrote 300 messages" in stdout
    with Bag(out) as bag:
        assert bag.topics["/lc2_test/chatter"].count == 300
        got = [m.payload for m in bag.messages(decode=False)]
    assert [deserialize_message(b, String).data for b in got] == sent

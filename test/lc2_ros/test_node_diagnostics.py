"""/diagnostics content and the per-kind log rate limit."""

from __future__ import annotations

from typing import Any

import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.parameter import Parameter
from sensor_msgs.msg import PointCloud2

from lc2_ros.conversions import make_header
from lc2_ros.diagnostics import Throttle
from lc2_ros.range_image_node import RangeImageNode


def test_throttle_once_per_kind_per_period() -> None:
    now = [0.0]
    th = Throttle(10.0, clock=lambda: now[0])
    assert th.check("a") == 0
    assert th.check("a") is None and th.check("a") is None
    assert th.check("b") == 0  # another kind is not held back
    now[0] = 10.5
    assert th.check("a") == 2  # the next line reports what was suppressed
    assert th.check("a") is None


def test_throttle_table_is_bounded() -> None:
    now = [0.0]
    th = Throttle(10.0, clock=lambda: now[0], max_kinds=16)
    for i in range(1000):
        assert th.check(f"kind{i}") == 0
    assert len(th) == 16
    assert th.check("kind999") is None  # the recent kinds are still held back
    assert th.check("kind0") == 0  # an evicted one logs again at once


def test_drops_of_one_reason_log_once_whatever_their_text(ros: Any, capfd: Any) -> None:
    """200 clouds without x/y/z whose field names all differ: one WARN line, not 200."""
    import itertools
    import string

    from sensor_msgs.msg import PointField

    node = ros.add(RangeImageNode(context=ros.context, namespace=ros.ns,
        parameter_overrides=[Parameter("nodes.points_sensor_qos", value=False),
                             Parameter("nodes.log_throttle_s", value=60.0)]))
    pc = ros.publisher(PointCloud2, "points")
    names = ["".join(t) for t in itertools.product(string.ascii_lowercase, repeat=2)][:200]
    for k, name in enumerate(names, 1):  # one at a time: the node's queue is short
        pc.publish(PointCloud2(header=make_header(0, "l"), height=1, width=1, point_step=4,
                               row_step=4, data=bytes(4), fields=[PointField(
                                   name=name, offset=0, datatype=PointField.FLOAT32,
                                   count=1)]))
        assert ros.spin_until(
            lambda k=k: node.diag.snapshot()["drops"].get("malformed_cloud") == k)
    lines = [ln for ln in capfd.readouterr().err.splitlines() if "malformed_cloud" in ln]
    assert len(lines) == 1 and "no x/y/z field(s)" in lines[0]


def test_status_carries_rates_drops_latency_and_level(ros: Any) -> None:
    node = ros.add(RangeImageNode(context=ros.context, namespace=ros.ns,
        parameter_overrides=[
        Parameter("nodes.points_sensor_qos", value=False),
        Parameter("nodes.diagnostics_period_s", value=0.2)]))
    got = ros.collect(DiagnosticArray, "/diagnostics")
    pc = ros.publisher(PointCloud2, "points")
    empty = PointCloud2(header=make_header(0, "l"), height=1, width=0, point_step=12)
    for _ in range(4):
        pc.publish(empty)
    assert ros.spin_until(lambda: node.diag.snapshot()["drops"].get("empty_cloud") == 4)

    def warn_status() -> dict[str, str] | None:
        for arr in got:
            for st in arr.status:
                if (st.hardware_id == node.get_fully_qualified_name()
                        and st.level == DiagnosticStatus.WARN):
                    return {kv.key: kv.value for kv in st.values}
        return None

    assert ros.spin_until(lambda: warn_status() is not None, timeout=5.0)
    values = warn_status()
    assert values["drop.empty_cloud"] == "4"
    assert values["in.points.total"] == "4"
    assert float(values["in.points.hz"]) > 0
    assert "latency_ms.p95" in values
    assert values["last_error"].startswith("empty_cloud")
    # a quiet period turns the status back to OK
    got.clear()
    assert ros.spin_until(lambda: any(st.level == DiagnosticStatus.OK for a in got
                                      for st in a.status
                                      if st.hardware_id == node.get_fully_qualified_name()),
                          timeout=5.0)


def test_a_recorded_series_reports_its_last_200_values(ros: Any) -> None:
    node = ros.add(RangeImageNode(context=ros.context, namespace=ros.ns))
    assert "integrate" not in node.diag.snapshot()["series"]
    for ms in range(1, 251):  # 1 .. 250 ms: the last 200 are 51 .. 250
        node.diag.record("integrate", float(ms))
    assert node.diag.snapshot()["series"]["integrate"] == pytest.approx(
        {"p50": 150.5, "p95": 240.05, "max": 250.0, "n": 200})
    values = {kv.key: kv.value for kv in node.diag.status().values}
    assert (values["integrate_ms.p50"], values["integrate_ms.max"]) == ("150.50", "250.00")
    node.diag.reset_latency()
    assert "integrate" not in node.diag.snapshot()["series"]


def test_use_sim_time_follows_a_replayed_clock(ros: Any) -> None:
    from builtin_interfaces.msg import Time
    from rosgraph_msgs.msg import Clock

    node = ros.add(RangeImageNode(context=ros.context, namespace=ros.ns,
        parameter_overrides=[
        Parameter("use_sim_time", value=True),
        Parameter("nodes.diagnostics_period_s", value=0.1)]))
    got = ros.collect(DiagnosticArray, "/diagnostics")
    clock = ros.publisher(Clock, "/clock")
    for k in range(1, 60):  # timers run on the replayed clock: advance it 0.05 s per step
        clock.publish(Clock(clock=Time(sec=500 + k // 20, nanosec=(k % 20) * 50_000_000)))
        if ros.spin_until(lambda: any(a.status[0].hardware_id == node.get_fully_qualified_name()
                                      for a in got), timeout=0.05):
            break
    mine = [a for a in got if a.status[0].hardware_id == node.get_fully_qualified_name()]
    assert mine, "no diagnostics on sim time"
    assert mine[0].header.stamp.sec >= 500

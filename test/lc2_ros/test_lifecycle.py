"""Managed (lifecycle) nodes driven through lifecycle_msgs services, as ``ros2 lifecycle``
and ``nav2_lifecycle_manager`` drive them."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import pytest
from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from nav_msgs.msg import Odometry
from rclpy.parameter import Parameter

from lc2_core.config import Config
from lc2_core.geometry import yaw_matrix
from lc2_ros.common import lifecycle_flags
from lc2_ros.conversions import make_header, matrix_to_odometry
from lc2_ros.encoder_node import EncoderNode
from lc2_ros.launcher import NODES, create_nodes
from lc2_ros.lifecycle import managed
from lc2_ros.pose_graph_node import PoseGraphNode

S = 1_000_000_000
_TARGET = {Transition.TRANSITION_CONFIGURE: "inactive",
           Transition.TRANSITION_ACTIVATE: "active",
           Transition.TRANSITION_DEACTIVATE: "inactive",
           Transition.TRANSITION_CLEANUP: "unconfigured",
           Transition.TRANSITION_ACTIVE_SHUTDOWN: "finalized",
           Transition.TRANSITION_INACTIVE_SHUTDOWN: "finalized",
           Transition.TRANSITION_UNCONFIGURED_SHUTDOWN: "finalized"}


class _Lifecycle:
    """ChangeState / GetState clients of one node, on the harness's tester node."""

    def __init__(self, ros: Any, node: str) -> None:
        self.ros = ros
        self.change = ros.tester.create_client(ChangeState, f"{ros.ns}/{node}/change_state")
        self.get = ros.tester.create_client(GetState, f"{ros.ns}/{node}/get_state")
        assert self.change.wait_for_service(timeout_sec=10.0)
        assert self.get.wait_for_service(timeout_sec=10.0)

    def _call(self, client: Any, request: Any, timeout_s: float) -> Any:
        """The response, or None when none came within ``timeout_s``."""
        future = client.call_async(request)
        if not self.ros.spin_until(future.done, timeout_s):
            client.remove_pending_request(future)
            return None
        return future.result()

    def set(self, transition: int) -> bool:
        """Whether the transition succeeded. A response DDS lost (a known race of a service
        just discovered, seen once on a loaded CI machine) is not re-sent, since the
        transition ran: the node's state then tells whether it reached the target."""
        response = self._call(self.change, ChangeState.Request(
            transition=Transition(id=transition)), 30.0)
        if response is not None:
            return bool(response.success)
        return self.state() == _TARGET[transition]

    def state(self) -> str:
        """The node's state label; GetState is idempotent, so a lost response is re-asked."""
        for _ in range(3):
            response = self._call(self.get, GetState.Request(), 10.0)
            if response is not None:
                return str(response.current_state.label)
        raise AssertionError("get_state: no response in 3 tries of 10 s")


def _odom(i: int) -> Odometry:
    return matrix_to_odometry(yaw_matrix(0.0, (0.5 * i, 0.0, 0.0)),
                              make_header(10 * S + i * S // 10, "odom"), "base_link")


@pytest.mark.parametrize("solver", ["inline", "process"])
def test_pose_graph_node_publishes_only_while_active(ros: Any, tmp_path: Path,
                                                     solver: str) -> None:
    """Configure loads the graph (in the node or its worker process), cleanup saves it and
    stops the worker, configure again resumes it."""
    graph = tmp_path / "graph.npz"
    node = ros.add(managed(PoseGraphNode)(
        context=ros.context, namespace=ros.ns, parameter_overrides=[
            Parameter("nodes.graph_path", value=str(graph)),
            Parameter("nodes.pose_graph_solver", value=solver),
            Parameter("nodes.log_throttle_s", value=60.0)]))
    lc = _Lifecycle(ros, "pose_graph_node")
    assert lc.state() == "unconfigured"
    assert not hasattr(node, "solver")  # nothing loaded before configure
    assert node.count_publishers(f"{ros.ns}/lc2/odom_corrected") == 0
    assert node.has_parameter("pose_graph.loop_top_k")  # parameters exist from the start

    out = ros.collect(Odometry, "lc2/odom_corrected")
    assert lc.set(Transition.TRANSITION_CONFIGURE) and lc.state() == "inactive"
    assert hasattr(node, "solver")
    worker = getattr(node.solver, "process", None)
    pub = ros.publisher(Odometry, "odom")

    def drops() -> int:
        return node.diag.snapshot()["drops"].get("inactive", 0)

    pub.publish(_odom(0))
    assert ros.spin_until(lambda: drops() == 1)
    assert out == [] and node.keyframes == 0  # not processed

    assert lc.set(Transition.TRANSITION_ACTIVATE) and lc.state() == "active"
    for i in range(1, 4):
        pub.publish(_odom(i))
    assert ros.spin_until(lambda: len(out) == 3)
    assert ros.spin_until(lambda: node.keyframes >= 1)

    assert lc.set(Transition.TRANSITION_DEACTIVATE) and lc.state() == "inactive"
    pub.publish(_odom(4))
    assert ros.spin_until(lambda: drops() == 2)
    assert len(out) == 3

    # cleanup saves the graph (nodes.graph_path) and releases it and the topics
    assert lc.set(Transition.TRANSITION_CLEANUP) and lc.state() == "unconfigured"
    assert graph.is_file()
    assert not hasattr(node, "solver")
    if worker is not None:  # the worker process is gone with the cleanup
        assert worker.exitcode is not None
    assert node.count_publishers(f"{ros.ns}/lc2/odom_corrected") == 0
    assert node.count_subscribers(f"{ros.ns}/odom") == 0

    # configure again: the graph resumes from the saved file
    assert lc.set(Transition.TRANSITION_CONFIGURE) and node.keyframes >= 1
    assert lc.set(Transition.TRANSITION_ACTIVATE)
    pub = ros.publisher(Odometry, "odom")
    pub.publish(_odom(5))
    assert ros.spin_until(lambda: len(out) == 4)
    assert lc.set(Transition.TRANSITION_ACTIVE_SHUTDOWN) and lc.state() == "finalized"
    assert not hasattr(node, "solver")
    assert node.diag.snapshot()["drops"].get("internal_error", 0) == 0


def test_configure_with_a_bad_model_fails_and_the_node_lives(ros: Any, tmp_path: Path,
                                                            tiny_model_dir: Path) -> None:
    node = ros.add(managed(EncoderNode)(
        context=ros.context, namespace=ros.ns, parameter_overrides=[
            Parameter("model.weights", value=str(tmp_path / "no-such-model")),
            Parameter("model.inference", value="eager")]))
    lc = _Lifecycle(ros, "encoder_node")
    assert not lc.set(Transition.TRANSITION_CONFIGURE)
    assert lc.state() == "unconfigured"  # FAILURE: back where it was
    assert "no-such-model" in node.transition_error
    assert not hasattr(node, "stage")
    assert node.count_publishers(f"{ros.ns}/lc2/descriptor") == 0
    # still alive: it answers and can try again (and fail again, cleanly)
    assert not lc.set(Transition.TRANSITION_CONFIGURE)
    assert lc.set(Transition.TRANSITION_UNCONFIGURED_SHUTDOWN) and lc.state() == "finalized"


def test_encoder_node_configures_and_activates(ros: Any, tiny_model_dir: Path) -> None:
    node = ros.add(managed(EncoderNode)(
        context=ros.context, namespace=ros.ns, parameter_overrides=[
            Parameter("model.weights", value=str(tiny_model_dir)),
            Parameter("model.inference", value="eager")]))
    lc = _Lifecycle(ros, "encoder_node")
    assert lc.set(Transition.TRANSITION_CONFIGURE)
    assert node.stage.model.range_encoder.dim == 64
    assert lc.set(Transition.TRANSITION_ACTIVATE) and node.active
    assert lc.set(Transition.TRANSITION_DEACTIVATE) and not node.active
    assert lc.set(Transition.TRANSITION_CLEANUP) and not hasattr(node, "stage")


def test_launcher_starts_managed_nodes_unconfigured(rclpy_context: Any) -> None:
    nodes = create_nodes(rclpy_context, managed=True)
    try:
        assert [n.get_name() for n in nodes] == list(NODES)
        for node in nodes:
            assert node._state_machine.current_state[0] == State.PRIMARY_STATE_UNCONFIGURED
            assert not hasattr(node, "stage")
    finally:
        for node in nodes:
            node.destroy_node()


def test_launcher_activate_brings_nodes_up(rclpy_context: Any, tiny_model_dir: Path,
                                           tiny_database: Path) -> None:
    import rclpy
    from rclpy.context import Context
    ctx = Context()
    rclpy.init(context=ctx, args=[
        "lc2", "--ros-args", "-p", f"model.weights:={tiny_model_dir}",
        "-p", "model.inference:=eager", "-p", f"database.path:={tiny_database}"])
    try:
        nodes = create_nodes(ctx, managed=True, activate=True)
        try:
            assert all(n.active for n in nodes)
        finally:
            for node in nodes:
                node.close()
                node.destroy_node()
    finally:
        ctx.try_shutdown()


def test_lifecycle_flags() -> None:
    assert lifecycle_flags(["n", "--managed", "--ros-args", "--managed"]) == (
        ["n", "--ros-args", "--managed"], {"--managed"})
    assert lifecycle_flags(["n", "--ros-args", "-p", "a:=1"]) == (
        ["n", "--ros-args", "-p", "a:=1"], set())
    from lc2_core.errors import ConfigError
    with pytest.raises(ConfigError):
        lifecycle_flags(["n", "--activate"])


def test_node_main_managed_activate_with_a_bad_model_exits_1(tmp_path: Path) -> None:
    """``--managed --activate`` (what ``lc2 launch --managed --activate --processes`` runs):
    a configure that fails stops the executable with one fatal line naming the model."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    proc = subprocess.run([sys.executable, "-m", "lc2_ros.encoder_node", "--managed",
                           "--activate", "--ros-args", "-p",
                           f"model.weights:={tmp_path / 'no-such-model'}"], cwd=root,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    fatal = [ln for ln in (proc.stdout + proc.stderr).splitlines() if "FATAL" in ln]
    assert len(fatal) == 1 and "encoder_node: configure failed" in fatal[0], fatal
    assert "no-such-model" in fatal[0]


def test_live_keys_set_while_unconfigured_are_used_at_configure(ros: Any, tiny_model_dir: Path,
                                                                tiny_database: Path) -> None:
    from lc2_ros.retrieval_node import RetrievalNode

    node = ros.add(managed(RetrievalNode)(
        context=ros.context, namespace=ros.ns, parameter_overrides=[
            Parameter("model.weights", value=str(tiny_model_dir)),
            Parameter("model.inference", value="eager")]))
    lc = _Lifecycle(ros, "retrieval_node")
    assert not lc.set(Transition.TRANSITION_CONFIGURE)  # database.path not set yet
    assert "database.path" in node.transition_error
    res = node.set_parameters([Parameter("database.path", value=str(tiny_database)),
                               Parameter("retrieval.top_k", value=3)])
    assert all(r.successful for r in res)
    assert lc.set(Transition.TRANSITION_CONFIGURE)
    assert len(node.stage.db) == 40
    found = node.stage.query(node.stage.db.descriptors[7:8])
    assert len(found) == 3 and found[0].db_index == 7  # the top_k set while unconfigured


@pytest.mark.parametrize("mode", ["processes", "per_node"])
def test_lc2_launch_managed(ros: Any, tmp_path: Path, tiny_model_dir: Path,
                            tiny_database: Path, mode: str) -> None:
    """``lc2 launch --managed``: unconfigured nodes a client then configures and activates
    (one process each); ``--managed --activate``: all four active at start (one process)."""
    import signal
    import subprocess
    import sys

    from lc2_core.config import render_yaml

    cfg = Config()
    cfg = dataclasses.replace(
        cfg, model=dataclasses.replace(cfg.model, weights=str(tiny_model_dir),
                                       inference="eager"),
        database=dataclasses.replace(cfg.database, path=str(tiny_database)))
    params = tmp_path / "params.yaml"
    params.write_text(render_yaml(cfg))
    extra = ["--processes"] if mode == "processes" else ["--activate"]
    proc = subprocess.Popen([sys.executable, "-m", "lc2_ros.cli", "launch", "--managed",
                             "--params-file", str(params), *extra,
                             "--ros-arg=-r", f"--ros-arg=__ns:={ros.ns}"],
                            cwd=Path(__file__).resolve().parents[2], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        clients = {}
        for name in NODES:
            service = f"{ros.ns}/{name}/get_state"
            ok = ros.spin_until(lambda s=service: proc.poll() is not None or any(
                found == s for found, _ in ros.tester.get_service_names_and_types()), 90.0)
            assert ok and proc.poll() is None, proc.communicate()[0][-3000:]
            clients[name] = _Lifecycle(ros, name)
        if mode == "processes":
            assert {lc.state() for lc in clients.values()} == {"unconfigured"}
            for lc in clients.values():
                assert lc.set(Transition.TRANSITION_CONFIGURE)
                assert lc.set(Transition.TRANSITION_ACTIVATE)
        assert ros.spin_until(lambda: {lc.state() for lc in clients.values()} == {"active"}, 60)
        assert ros.spin_until(lambda: ros.tester.count_publishers("lc2/odom_corrected") >= 1)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out[-3000:]

"""lc2 launch: both modes come up, stop cleanly on SIGINT / SIGTERM, leave no process."""

from __future__ import annotations

import ast
import dataclasses
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import pytest

from lc2_core.config import Config, render_yaml
from lc2_core.errors import ConfigError
from lc2_ros.launcher import NODES, ros_arguments

ROOT = Path(__file__).resolve().parents[2]


def _params_file(tmp_path: Path, model: Path, db: Path, **nodes: Any) -> Path:
    cfg = Config()
    cfg = dataclasses.replace(
        cfg, model=dataclasses.replace(cfg.model, weights=str(model), inference="eager"),
        database=dataclasses.replace(cfg.database, path=str(db)),
        nodes=dataclasses.replace(cfg.nodes, **nodes))
    path = tmp_path / "params.yaml"
    path.write_text(render_yaml(cfg))
    return path


def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(entry.name))
    return out


def _descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        kids = _children(todo.pop())
        out += kids
        todo += kids
    return out


def _helper(pid: int) -> bool:
    """A multiprocessing process (the pose-graph solver worker, its resource tracker), not
    a node process."""
    try:
        return b"multiprocessing" in (Path("/proc") / str(pid) / "cmdline").read_bytes()
    except OSError:
        return False


def _alive(pid: int) -> bool:
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _launch(params: Path, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "lc2_ros.cli", "launch",
                             "--params-file", str(params), *extra], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait_nodes(ros: Any, proc: subprocess.Popen[str], names: set[str], timeout: float) -> None:
    def up() -> bool:
        mine = {n for n, ns in ros.tester.get_node_names_and_namespaces() if ns == ros.ns}
        return names <= mine

    ok = ros.spin_until(lambda: up() or proc.poll() is not None, timeout)
    if not ok or proc.poll() is not None:
        proc.kill()
        pytest.fail(f"nodes did not come up: {proc.communicate()[0][-3000:]}")


@pytest.mark.parametrize(("mode", "sig"), [("processes", signal.SIGINT),
                                           ("per_node", signal.SIGTERM),
                                           ("per_node", signal.SIGINT),
                                           ("single", signal.SIGTERM),
                                           ("multi", signal.SIGINT)])
def test_launch_comes_up_and_stops_cleanly(ros: Any, tmp_path: Path, tiny_model_dir: Path,
                                           tiny_database: Path, mode: str, sig: int) -> None:
    params = _params_file(tmp_path, tiny_model_dir, tiny_database)
    extra = ["--processes"] if mode == "processes" else ["--executor", mode]
    proc = _launch(params, *extra, "--remap", "points:=lidar/points",
                   "--ros-arg=-r", f"--ros-arg=__ns:={ros.ns}")
    try:
        _wait_nodes(ros, proc, set(NODES), 60.0)
        nodes = [p for p in _children(proc.pid) if not _helper(p)]
        assert len(nodes) == (4 if mode == "processes" else 0)
        # the remap reached the nodes: the range-image node listens on lidar/points
        for topic in ("lc2/range_image", "lc2/descriptor", "lc2/loop_candidates",
                      "lc2/odom_corrected"):  # publishers exist once a node is fully up
            assert ros.spin_until(lambda t=topic: ros.tester.count_publishers(t) >= 1,
                                  60.0), topic  # a loaded CI machine: the graph's worker
        assert ros.spin_until(lambda: ros.tester.count_subscribers("lidar/points") >= 1)
        # every process the launch made: the node processes and the pose-graph worker
        children = _descendants(proc.pid)
        assert any(_helper(p) for p in children), "no pose-graph worker process"
        t0 = time.monotonic()
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=15)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out[-3000:]
    assert took < 8.0, f"stopping took {took:.1f} s"
    end = time.monotonic() + 3.0
    while time.monotonic() < end and any(_alive(p) for p in children):
        time.sleep(0.05)
    assert not [p for p in children if _alive(p)], "node or worker processes left behind"


def test_launch_stopped_while_starting_exits_cleanly(tmp_path: Path, tiny_model_dir: Path,
                                                     tiny_database: Path) -> None:
    """SIGTERM while the nodes are still being built: a clean exit 0, no traceback."""
    proc = _launch(_params_file(tmp_path, tiny_model_dir, tiny_database))
    try:
        seen = [proc.stdout.readline() for _ in range(1)]
        while "range_image_node" not in seen[-1] and seen[-1] and len(seen) < 20:
            seen.append(proc.stdout.readline())  # until the first node is up
        assert "range_image_node" in seen[-1], seen
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=90)  # the other nodes are built first, then stop
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out[-3000:]
    assert "Traceback" not in out


def test_launch_with_a_bad_parameter_fails_with_one_line(tmp_path: Path, tiny_model_dir: Path,
                                                         tiny_database: Path) -> None:
    params = _params_file(tmp_path, tiny_model_dir, tiny_database)
    params.write_text(params.read_text().replace("qos_depth: 10", "qos_depth: -3"))
    proc = _launch(params)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 2  # refused before any node starts, as lc2 config check does
    assert "nodes.qos_depth: -3 is out of range (must be >= 1)" in out
    assert "Traceback" not in out


@pytest.mark.parametrize(("text", "message"), [
    ("keyframe:\n  distanse_m: 2.0\n", "unknown key(s) keyframe.distanse_m"),
    ("/**:\n  ros__parameters:\n    keyframe:\n      distanse_m: 2.0\n",
     "unknown key(s) keyframe.distanse_m"),
    ("nodez:\n  map_frame: map\n", "unknown section(s) nodez"),
    ("keyframe: [distance_m: 2\n", "is not valid YAML: expected ',' or ']', but got "
                                    "'<stream end>' at line 2, column 1"),
    (b"\x89PNG\r\n\x1a\n\x00\xff\xfe", "is not a text (UTF-8) file"),
])
def test_launch_refuses_a_params_file_config_check_refuses(tmp_path: Path, text: str | bytes,
                                                           message: str, capsys) -> None:
    """ROS ignored misspelled keys (the nodes ran with defaults) and failed on bad YAML
    with an RCLError traceback; now both are one line, exit 2, before any node starts."""
    from lc2_ros.cli import main

    params = tmp_path / "params.yaml"
    if isinstance(text, bytes):
        params.write_bytes(text)
    else:
        params.write_text(text)
    assert main(["launch", "--params-file", str(params)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and str(params) in err[0]
    assert main(["config", "check", "--config", str(params)]) == 2
    assert message in capsys.readouterr().err


def test_a_plain_params_file_reaches_the_nodes(tmp_path: Path) -> None:
    """A plain section tree (what the CLI reads) is given to ROS in the /** form."""
    import rclpy
    from rclpy.context import Context

    from lc2_ros.launcher import ros_params_file
    from lc2_ros.params import declare_config

    plain = tmp_path / "plain.yaml"
    plain.write_text("keyframe:\n  distance_m: 2.5\nnodes:\n  qos_depth: 7\n")
    with ros_params_file(plain) as path:
        assert path != plain and "\n/**:\n  ros__parameters:\n" in path.read_text()
        context = Context()
        rclpy.init(args=ros_arguments(path), context=context)
        try:
            node = rclpy.create_node("plain_params_probe", context=context,
                                     automatically_declare_parameters_from_overrides=False)
            cfg = declare_config(node)
            node.destroy_node()
        finally:
            context.try_shutdown()
    assert not path.exists()  # the temporary file goes with the context
    assert (cfg.keyframe.distance_m, cfg.nodes.qos_depth) == (2.5, 7)
    ros_form = tmp_path / "ros.yaml"
    ros_form.write_text(render_yaml())
    with ros_params_file(ros_form) as path:
        assert path == ros_form  # a ROS-form file is used as it is


def test_launch_with_a_corrupt_graph_state_fails_with_one_line(
        tmp_path: Path, tiny_model_dir: Path, tiny_database: Path) -> None:
    """The pose-graph node cannot load nodes.graph_path: one fatal line naming the node
    and the error, exit 1 (a truncated file gave a 44-line BadZipFile traceback)."""
    graph = tmp_path / "graph.npz"
    graph.write_bytes(b"PK\x03\x04" + bytes(40))
    params = _params_file(tmp_path, tiny_model_dir, tiny_database, graph_path=str(graph))
    proc = _launch(params)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 1, out[-3000:]
    fatal = [ln for ln in out.splitlines() if "FATAL" in ln]
    assert len(fatal) == 1 and "cannot start" in fatal[0] and "graph" in fatal[0], out[-3000:]
    assert "Traceback" not in out


def test_node_spinner_refuses_an_unknown_executor(rclpy_context: Any) -> None:
    from lc2_ros.launcher import NodeSpinner

    with pytest.raises(ValueError, match="'threaded' is not one of per_node, single, multi"):
        NodeSpinner([], rclpy_context, "threaded")


def test_ros_arguments_validate() -> None:
    args = ros_arguments(None, ["points:=/os/points"], ["-p", "use_sim_time:=true"])
    assert args[:2] == ["--ros-args", "--params-file"]
    assert args[3:] == ["-r", "points:=/os/points", "-p", "use_sim_time:=true"]
    with pytest.raises(ConfigError, match="from:=to"):
        ros_arguments(None, ["points"])
    with pytest.raises(ConfigError, match="does not exist"):
        ros_arguments("/nonexistent.yaml")


def test_launch_file_starts_the_same_nodes() -> None:
    tree = ast.parse((ROOT / "launch" / "lc2.launch.py").read_text())
    nodes = next(n.value for n in tree.body if isinstance(n, ast.Assign)
                 and getattr(n.targets[0], "id", "") == "NODES")
    assert tuple(ast.literal_eval(nodes)) == tuple(NODES)
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    for name in NODES:  # `ros2 run lc2 <name>` on an ament install
        assert scripts[name] == f"lc2_ros.{name}:main"
    assert os.path.isfile(ROOT / "config" / "lc2.yaml")


def test_node_main_with_a_bad_parameter_exits_1_with_one_line() -> None:
    proc = subprocess.run([sys.executable, "-m", "lc2_ros.range_image_node", "--ros-args",
                           "-p", "keyframe.distance_m:=-1.0"], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 1
    lines = [ln for ln in (proc.stdout + proc.stderr).splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    assert "keyframe.distance_m: -1.0 is out of range (must be >= 0.0)" in lines[0]


@pytest.mark.parametrize("executor", ["per_node", "single", "multi"])
def test_node_spinner_waits_for_a_running_callback(rclpy_context: Any, executor: str) -> None:
    """shutdown() returns only after the callback in flight ends (also one running in a
    multi-threaded executor's pool); then nodes can go."""
    import threading

    from rclpy.node import Node

    from lc2_ros.launcher import NodeSpinner

    node = Node(f"slow_node_{executor}", context=rclpy_context)
    entered, finished = threading.Event(), threading.Event()

    def slow() -> None:
        entered.set()
        time.sleep(0.6)
        finished.set()

    node.create_timer(0.01, slow)
    spinner = NodeSpinner([node], rclpy_context, executor)
    spinner.start()
    assert entered.wait(5.0)
    assert not spinner.shutdown(timeout_sec=0.05)  # still inside slow(): not torn down
    assert spinner.shutdown(timeout_sec=5.0)
    assert finished.is_set()
    assert not any(t.is_alive() for t in spinner.threads)
    node.destroy_node()


def test_node_spinner_stops_and_restarts_many_times(rclpy_context: Any) -> None:
    """Repeated spin / stop / destroy cycles with busy timers neither hang nor crash."""
    from rclpy.node import Node

    from lc2_ros.launcher import NodeSpinner

    ticks = [0]

    def tick() -> None:
        ticks[0] += 1

    for cycle in range(20):
        ticks[0] = 0
        nodes = [Node(f"busy_{cycle}_{i}", context=rclpy_context) for i in range(3)]
        for node in nodes:
            node.create_timer(0.001, tick)
        spinner = NodeSpinner(nodes, rclpy_context, "per_node")
        spinner.start()
        end = time.monotonic() + 5.0
        while ticks[0] < 3 and time.monotonic() < end:  # stop while the timers are firing
            time.sleep(0.001)
        assert ticks[0] >= 3
        assert spinner.shutdown(timeout_sec=5.0)
        for node in nodes:
            node.destroy_node()

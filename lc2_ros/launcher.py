"""Bring-up of the four lc2 nodes without ros2 launch (which has no wheels here).

Two modes, the same nodes, parameters and remaps:

* in one process (default): every node in one rclpy context, spun by a
  :class:`NodeSpinner` (``--executor``: one single-threaded executor per node, each in its
  own thread, by default). Messages between the nodes still go through the middleware, but
  without crossing processes (cheapest latency).
* ``processes``: one Python process per node (``python -m lc2_ros.<node>``), for isolation.
  The children run in their own session and get SIGTERM when the launcher dies
  (``PR_SET_PDEATHSIG``), so none is left behind even if the launcher is killed.

Ctrl-C or SIGTERM stops everything: in one process the signal sets a flag and the stop runs
in order (spin loops end, nodes save and close, the context goes last); with processes the
launcher forwards SIGINT, waits ``grace_s`` and then terminates / kills what is left. A
node that cannot start (bad parameter, missing model or database) is a one-line fatal error
and stops the launch with status 1.

The parameters file defaults to the shipped ``config/lc2.yaml`` (``/**: ros__parameters``,
so it configures every node); remaps are ``from:=to`` pairs applied to all nodes.

``managed`` starts each node as a lifecycle node (:mod:`lc2_ros.lifecycle`), unconfigured,
for ``ros2 lifecycle set`` or ``nav2_lifecycle_manager`` to drive; with ``activate`` too,
the launcher drives each one, in data-flow order, through configure and activate itself (a
failed transition is a fatal line, as a node that cannot start).
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib
import logging
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import yaml

from lc2_core.config import default_config_path, is_ros_form, load_config, render_yaml
from lc2_core.errors import ConfigError, Lc2Error
from lc2_ros.middleware import use_shipped_profile
from lc2_ros.signals import stop_on_signals, stop_processes

__all__ = ["EXECUTORS", "NODES", "NodeSpinner", "NodeStartError", "create_nodes", "ros_arguments",
           "ros_params_file", "run_in_process", "run_processes"]

log = logging.getLogger(__name__)

#: node name -> "module:class", in data-flow order.
NODES: dict[str, str] = {
    "range_image_node": "lc2_ros.range_image_node:RangeImageNode",
    "encoder_node": "lc2_ros.encoder_node:EncoderNode",
    "retrieval_node": "lc2_ros.retrieval_node:RetrievalNode",
    "pose_graph_node": "lc2_ros.pose_graph_node:PoseGraphNode",
}

_PR_SET_PDEATHSIG = 1

#: in-process executor set-ups (:class:`NodeSpinner`), the measured fastest first.
EXECUTORS = ("per_node", "single", "multi")


@contextlib.contextmanager
def ros_params_file(params_file: str | Path | None = None) -> Iterator[Path]:
    """The parameters file to hand to ROS for ``params_file``, validated as ``lc2 config
    check`` validates it.

    A misspelled key (``keyframe.distanse_m``) or section (``nodez``), a YAML syntax error
    or a binary file is a :class:`ConfigError` here: ROS would ignore the first two (the
    nodes ran with defaults) and fail the others with an ``RCLError`` traceback. A file
    already in ROS form (``/**: ros__parameters:``, or per-node sections) is used as it is;
    a plain section tree, which the CLI reads, is given to ROS as the validated config
    rendered in the ``/**`` form, in a temporary file that lives as long as the context.

    Raises:
        ConfigError: the file does not exist or is not a valid lc2 config.
    """
    path = Path(params_file) if params_file else default_config_path()
    if not path.is_file():
        raise ConfigError(f"params file {path} does not exist")
    cfg = load_config(path)
    if is_ros_form(yaml.safe_load(path.read_text())):
        yield path
        return
    with tempfile.TemporaryDirectory(prefix="lc2-params-") as tmp:
        wrapped = Path(tmp) / path.name
        wrapped.write_text(render_yaml(cfg, ros=True))
        yield wrapped


def ros_arguments(params_file: str | Path | None = None, remaps: Sequence[str] = (),
                  extra: Sequence[str] = ()) -> list[str]:
    """``--ros-args --params-file F -r a:=b ...`` for the given file and remaps.

    Raises:
        ConfigError: a params file that does not exist, or a remap without ``:=``.
    """
    path = Path(params_file) if params_file else default_config_path()
    if not path.is_file():
        raise ConfigError(f"params file {path} does not exist")
    args = ["--ros-args", "--params-file", str(path)]
    for remap in remaps:
        src, sep, dst = remap.partition(":=")
        if not sep or not src or not dst:
            raise ConfigError(f"remap {remap!r} must look like from:=to")
        args += ["-r", remap]
    return args + list(extra)


class NodeStartError(Lc2Error):
    """A node's constructor failed with an error that is not lc2's own (e.g. a library
    error reading a file it was pointed at); the message names the node and the error."""


def create_nodes(context: Any, names: Sequence[str] | None = None, managed: bool = False,
                 activate: bool = False) -> list[Any]:
    """Construct the named nodes (default all four) in ``context``: plain nodes, or with
    ``managed`` lifecycle nodes (unconfigured, or brought to active with ``activate``).

    Parameters and remaps come from the context's global arguments. When one node fails,
    the ones already built are destroyed and the error is raised.

    Raises:
        Lc2Error: a node could not start (its message names the key or file); an error
            that is not an :class:`Lc2Error` comes as :class:`NodeStartError` (the launcher
            then prints one line, not a traceback: it is logged at debug level).
    """
    from lc2_ros.lifecycle import bring_up
    from lc2_ros.lifecycle import managed as managed_class

    nodes: list[Any] = []
    name = ""
    try:
        for name in names or NODES:
            module, cls = NODES[name].split(":")
            node_class = getattr(importlib.import_module(module), cls)
            nodes.append((managed_class(node_class) if managed else node_class)(
                context=context))
        for node in nodes if activate else ():
            name = node.get_name()
            bring_up(node)
    except BaseException as exc:
        for node in nodes:
            node.destroy_node()
        if isinstance(exc, Lc2Error) or not isinstance(exc, Exception):
            raise
        log.debug("%s failed to start", name, exc_info=True)
        raise NodeStartError(f"{name}: {type(exc).__name__}: {exc}") from exc
    return nodes


class NodeSpinner:
    """Spins nodes of one context in this process, the way ``executor`` says.

    * ``per_node``: one :class:`~rclpy.executors.SingleThreadedExecutor` per node, each in a
      thread of its own: a node's slow callback (a pose-graph re-solve) delays only that
      node, and each executor's wait set holds one node's entities;
    * ``single``: one single-threaded executor for all nodes (fully serial);
    * ``multi``: one :class:`~rclpy.executors.MultiThreadedExecutor` with ``threads``
      workers. On 2 cores its thread pool fought the callbacks for the GIL: scan -> loop
      p50 1.7-6 s at 10 Hz against 31 ms single-threaded (``make bench``, nodes), so it is
      kept only for comparison.

    Raises:
        ValueError: an unknown ``executor``.
    """

    def __init__(self, nodes: Sequence[Any], context: Any, executor: str = "per_node",
                 threads: int = 4) -> None:
        from rclpy.executors import Executor, MultiThreadedExecutor, SingleThreadedExecutor

        if executor not in EXECUTORS:
            raise ValueError(f"executor {executor!r} is not one of {', '.join(EXECUTORS)}")
        self.context = context
        if executor == "per_node":
            groups = [[node] for node in nodes]
            self.executors: list[Executor] = [SingleThreadedExecutor(context=context)
                                              for _ in groups]
        else:
            groups = [list(nodes)]
            self.executors = [MultiThreadedExecutor(num_threads=threads, context=context)
                              if executor == "multi" else
                              SingleThreadedExecutor(context=context)]
        for ex, group in zip(self.executors, groups, strict=True):
            for node in group:
                ex.add_node(node)
        self.threads: list[threading.Thread] = []
        self.error: BaseException | None = None
        self.poll_s = 0.25  # how often a spin loop looks at the stop flag when idle
        self._stop = threading.Event()

    def _spin(self, executor: Any) -> None:
        from rclpy.executors import ExternalShutdownException, ShutdownException

        try:
            # our own loop, not executor.spin(): shutdown() must see this loop end before
            # the executor's guard conditions and the nodes are destroyed under it
            while not self._stop.is_set() and self.context.ok():
                executor.spin_once(timeout_sec=self.poll_s)
        except (ExternalShutdownException, ShutdownException, KeyboardInterrupt):
            pass
        except BaseException as exc:  # re-raised by spin() in the caller's thread
            self.error = exc

    def start(self) -> None:
        """Spin every executor in a daemon thread of its own and return."""
        for ex in self.executors:
            thread = threading.Thread(target=self._spin, args=(ex,), daemon=True,
                                      name=f"lc2-spin-{len(self.threads)}")
            thread.start()
            self.threads.append(thread)

    def spin(self, stop: threading.Event | None = None) -> None:
        """Spin until ``stop`` is set, the context shuts down, or an executor fails.

        Raises:
            Exception: what an executor's callback raised out of ``spin``.
        """
        self.start()
        while (self.context.ok() and not (stop is not None and stop.is_set())
               and all(t.is_alive() for t in self.threads)):
            time.sleep(0.05)
        if self.error is not None:
            raise self.error

    def shutdown(self, timeout_sec: float = 10.0) -> bool:
        """Stop the spin loops, wait for their threads, then shut the executors down.

        The order matters: rclpy's ``Executor.shutdown`` destroys the executor's guard
        conditions without waiting for a spin in another thread, and destroying them (or
        the nodes) while that thread still waits on them can crash the process (a SIGSEGV at
        the stop of a live run was seen in CI).

        Returns:
            True when every spin thread and every callback in flight (also in a
            multi-threaded executor's pool) ended within ``timeout_sec``; False when a
            callback is still running (its executor and nodes must then be left alone).
        """
        self._stop.set()
        for ex in self.executors:
            with contextlib.suppress(Exception):  # its guard may be gone with the context
                ex.wake()
        end = time.monotonic() + timeout_sec
        for thread in self.threads:
            thread.join(max(0.0, end - time.monotonic()))
        if any(t.is_alive() for t in self.threads):
            return False
        for ex in self.executors:
            # a MultiThreadedExecutor's pool may still run callbacks after its spin loop
            # ended; rclpy's own shutdown would not wait for them (see above)
            tracker = getattr(ex, "_work_tracker", None)
            if tracker is not None and not tracker.wait(max(0.0, end - time.monotonic())):
                return False
        for ex in self.executors:
            ex.shutdown(timeout_sec=0)
        return True


def run_in_process(params_file: str | Path | None = None, remaps: Sequence[str] = (),
                   extra: Sequence[str] = (), executor: str = "per_node",
                   threads: int = 4, managed: bool = False, activate: bool = False) -> int:
    """All four nodes in this process (:class:`NodeSpinner`), until Ctrl-C / SIGTERM.

    Returns:
        0 after a clean stop, 1 when a node could not start.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.logging import get_logger
    from rclpy.signals import SignalHandlerOptions

    from lc2_ros.common import settle_heap

    if executor not in EXECUTORS:
        raise ConfigError(f"executor {executor!r} is not one of {', '.join(EXECUTORS)}")
    args = ros_arguments(params_file, remaps, extra)
    use_shipped_profile()
    context = Context()
    # Ctrl-C / SIGTERM only set a flag: the stop then runs in order in this thread (spin
    # loops end, nodes close and are destroyed, the context shuts down last) instead of
    # rclpy's handler shutting the context down under callbacks running in other threads.
    rclpy.init(args=["lc2-launch", *args], context=context,
               signal_handler_options=SignalHandlerOptions.NO)
    logger = get_logger("lc2.launch")
    nodes: list[Any] = []
    spinner: NodeSpinner | None = None
    with stop_on_signals() as stop:
        try:
            nodes = create_nodes(context, managed=managed, activate=activate)
            settle_heap()
            spinner = NodeSpinner(nodes, context, executor, threads)
            logger.info(f"running {', '.join(n.get_name() for n in nodes)} in one process "
                        f"(executor {executor})")
            spinner.spin(stop)
        except Lc2Error as exc:
            logger.fatal(f"cannot start: {exc}")
            return 1
        finally:
            if spinner is not None and not spinner.shutdown(timeout_sec=10.0):
                # a callback still runs: destroying its node under it would crash the process
                logger.error("a callback did not return within 10 s of the stop; exiting "
                             "without closing the nodes")
                nodes = []
            for node in nodes:
                node.close()
                node.destroy_node()
            context.try_shutdown()
    return 0


def _die_with_parent() -> None:  # runs in the child between fork and exec
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def run_processes(params_file: str | Path | None = None, remaps: Sequence[str] = (),
                  extra: Sequence[str] = (), grace_s: float = 5.0, managed: bool = False,
                  activate: bool = False) -> int:
    """Each node in its own process, until Ctrl-C / SIGTERM or a node exits.

    Returns:
        0 after a clean stop; the exit status of the first node that failed otherwise.
    """
    args = ros_arguments(params_file, remaps, extra)
    flags = ["--managed"] * managed + ["--activate"] * (managed and activate)
    args = flags + args
    use_shipped_profile()  # the children inherit it
    procs: dict[str, subprocess.Popen[bytes]] = {}
    status = 0
    with stop_on_signals() as stop:
        try:
            for name in NODES:
                module = NODES[name].split(":")[0]
                procs[name] = subprocess.Popen([sys.executable, "-m", module, *args],
                                               start_new_session=True,
                                               preexec_fn=_die_with_parent)
                log.info("started %s (pid %d)", name, procs[name].pid)
            while not stop.is_set():
                failed = [(n, p.returncode) for n, p in procs.items() if p.poll() is not None]
                if failed:
                    name, code = failed[0]
                    log.error("%s exited with status %s; stopping the others", name, code)
                    status = code or 1
                    break
                time.sleep(0.1)
        finally:
            stop_processes(procs, grace_s)
    return status

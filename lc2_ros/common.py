"""What every lc2 node shares: parameters, diagnostics, QoS profiles and the ``main()`` runner.

:class:`Lc2Node` declares the config sections its node uses (``SECTIONS``) as parameters
(:mod:`lc2_ros.params`), validates them once at start (a bad value is a
:class:`~lc2_core.errors.ConfigError` naming the key) and owns the node's
:class:`~lc2_ros.diagnostics.NodeDiagnostics`. A node lists in ``LIVE_KEYS`` the keys it can
apply while running; they are validated the same way on a change, every other key is
declared ``read_only`` (refused by ROS itself, counted as ``bad_parameter``). Every
publisher and subscription takes ``qos_overrides./<topic>.<publisher|subscription>.<policy>``
parameters (history, depth, reliability) over its default profile.

A node's resources and topics are made by :meth:`Lc2Node.configure`: at construction for a
plain node, at the ``configure`` transition for a managed one (:mod:`lc2_ros.lifecycle`).

:func:`run_node` is the Jazzy-style ``main()`` body: init, build, spin, and on Ctrl-C,
SIGTERM or an external shutdown destroy the node and shut down. A node that cannot start
(bad parameter, missing model or database) logs one fatal line and exits with status 1.
"""

from __future__ import annotations

import contextlib
import faulthandler
import gc
import io
import sys
import threading
import traceback
from collections.abc import Callable, Sequence
from typing import Any, ClassVar

import numpy as np
import rclpy
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)
from rclpy.qos_overriding_options import QoSOverridingOptions

from lc2_core.config import Config, NodesConfig, config_from_dict, flatten, unflatten
from lc2_core.errors import ConfigError, Lc2Error, MessageError
from lc2_ros.conversions import image_to_array
from lc2_ros.diagnostics import NodeDiagnostics
from lc2_ros.middleware import use_shipped_profile
from lc2_ros.params import config_keys, declare_config

__all__ = ["InputDropped", "Lc2Node", "float_image", "lifecycle_flags", "odom_qos", "points_qos",
           "reliable_qos", "run_node", "settle_heap", "stream_qos"]


def stream_qos(nodes: NodesConfig) -> QoSProfile:
    """Publishers and internal subscriptions: keep-last ``qos_depth``, ``nodes.reliable``."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=nodes.qos_depth,
                      reliability=(ReliabilityPolicy.RELIABLE if nodes.reliable
                                   else ReliabilityPolicy.BEST_EFFORT),
                      durability=DurabilityPolicy.VOLATILE)


def reliable_qos(nodes: NodesConfig) -> QoSProfile:
    """Reliable keep-last ``qos_depth`` (low-rate outputs that must not be lost)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=nodes.qos_depth,
                      reliability=ReliabilityPolicy.RELIABLE)


def points_qos(nodes: NodesConfig) -> QoSProfile:
    """The points subscription: sensor-data profile (best effort) unless turned off."""
    if not nodes.points_sensor_qos:
        return reliable_qos(nodes)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=nodes.qos_depth,
                      reliability=qos_profile_sensor_data.reliability,
                      durability=qos_profile_sensor_data.durability)


def odom_qos(nodes: NodesConfig) -> QoSProfile:
    """The odom subscription: keep-last ``odom_qos_depth``, best effort with
    ``odom_sensor_qos``, else the reliability of ``nodes.reliable``."""
    reliable = nodes.reliable and not nodes.odom_sensor_qos
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=nodes.odom_qos_depth,
                      reliability=(ReliabilityPolicy.RELIABLE if reliable
                                   else ReliabilityPolicy.BEST_EFFORT),
                      durability=DurabilityPolicy.VOLATILE)


class InputDropped(Lc2Error):
    """Raised by a node's message handler to drop the message for ``reason``."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


def odom_frames(msg: Any, nodes: NodesConfig) -> tuple[str, str]:
    """The ``(odom, base)`` frames that odometry ``msg`` is in, or its drop.

    lc2 publishes ``map -> nodes.odom_frame`` and expects odometry ``nodes.odom_frame ->
    nodes.base_frame`` (REP-105). Odometry in other frames (e.g. another odometry's own frame
    names) would leave ``map -> odom`` hanging off a frame that the robot's tf tree does not
    have, so it is dropped as ``odom_frame_mismatch``, unless ``nodes.adopt_odom_frames``: then
    its own frames are used. An empty frame id is taken as the configured one.

    Raises:
        InputDropped: ``odom_frame_mismatch``.
    """
    parent = msg.header.frame_id or nodes.odom_frame
    child = msg.child_frame_id or nodes.base_frame
    if (parent, child) != (nodes.odom_frame, nodes.base_frame) and not nodes.adopt_odom_frames:
        raise InputDropped("odom_frame_mismatch",
                           f"odometry {parent} -> {child} is not nodes.odom_frame -> "
                           f"nodes.base_frame ({nodes.odom_frame} -> {nodes.base_frame}): set "
                           "those parameters to the odometry's frames, or "
                           "nodes.adopt_odom_frames: true")
    return parent, child


def float_image(msg: Any, shape: tuple[int, int] | None = None, min_side: int = 0
                ) -> np.ndarray:
    """A ``32FC1`` sensor_msgs/Image as a float32 (H, W) array, or the drop of ``msg``.

    Args:
        msg: the image message.
        shape: the required (H, W), None for any.
        min_side: the smallest height and width accepted.

    Raises:
        InputDropped: ``wrong_encoding``, ``wrong_image_size`` or ``malformed_image``.
    """
    if msg.encoding != "32FC1":
        raise InputDropped("wrong_encoding", f"expected a 32FC1 image, got {msg.encoding!r}")
    if shape is not None and (msg.height, msg.width) != shape:
        raise InputDropped("wrong_image_size", f"range image is {msg.height} x {msg.width}, "
                           f"expected {shape[0]} x {shape[1]} (sensor / projection)")
    if msg.height < min_side or msg.width < min_side:
        raise InputDropped("wrong_image_size", f"image of {msg.height} x {msg.width} is "
                           "too small")
    try:
        return image_to_array(msg)
    except MessageError as exc:
        raise InputDropped("malformed_image", str(exc)) from None


class Lc2Node(Node):
    """Base of the lc2 nodes: validated config in ``self.cfg``, diagnostics in ``self.diag``.

    Args:
        name: default node name.
        **kwargs: passed to :class:`rclpy.node.Node` (``context``, ``parameter_overrides``,
            ``namespace``, ``cli_args`` ...).

    Raises:
        ConfigError: an invalid parameter (the node is destroyed before raising).
    """

    #: The default node name.
    NAME: ClassVar[str] = "lc2_node"
    #: Config sections this node (its stage and its own code) reads; only these are declared
    #: as parameters (the others keep their defaults in ``cfg``).
    SECTIONS: ClassVar[tuple[str, ...]] = ("nodes",)
    #: Keys this node applies at run time (see :meth:`apply_live`); the others are read-only.
    LIVE_KEYS: ClassVar[frozenset[str]] = frozenset()
    #: Whether new topics take QoS override parameters: not yet for rclpy's internal ones
    #: made while :class:`Node` initialises.
    _qos_overrides = False

    def __init__(self, name: str | None = None, **kwargs: Any) -> None:
        super().__init__(name or self.NAME, **kwargs)
        try:
            self.cfg: Config = declare_config(self, self.SECTIONS, self.LIVE_KEYS)
        except Lc2Error:
            self.destroy_node()
            raise
        self._keys = frozenset(config_keys(sections=self.SECTIONS))
        self._core_lock = threading.Lock()
        nodes = self.cfg.nodes
        self._qos_overrides = True  # from here on (/diagnostics too), topics take QoS overrides
        self.diag = NodeDiagnostics(self, nodes.diagnostics_period_s, nodes.log_throttle_s)
        self.add_pre_set_parameters_callback(self._count_read_only)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._start()

    def _start(self) -> None:
        """A plain node configures at once (a managed node waits for its transition)."""
        try:
            self.configure()
        except BaseException:
            self.destroy_node()
            raise

    @property
    def active(self) -> bool:
        """Whether inputs are processed (always for a plain node; managed: when active)."""
        return True

    @property
    def configured(self) -> bool:
        """Whether the node's resources exist (always for a plain node)."""
        return True

    def configure(self) -> None:
        """Load the node's resources (model, database, graph) and create its publishers,
        subscriptions, timers and services.

        Raises:
            Lc2Error: a resource cannot be loaded (the message names the file).
        """

    def activated(self) -> None:
        """Called when a managed node becomes active (e.g. to re-send a latched state)."""

    def create_publisher(self, *args: Any, **kwargs: Any) -> Any:
        """:meth:`rclpy.node.Node.create_publisher` with QoS override parameters (for the
        node's own topics: not rclpy's internal ones made while :class:`Node` initialises)."""
        if self._qos_overrides:
            kwargs.setdefault("qos_overriding_options",
                              QoSOverridingOptions.with_default_policies())
        return super().create_publisher(*args, **kwargs)

    def create_subscription(self, *args: Any, **kwargs: Any) -> Any:
        """:meth:`rclpy.node.Node.create_subscription` with QoS override parameters (for the
        node's own topics: not rclpy's internal ones made while :class:`Node` initialises)."""
        if self._qos_overrides:
            kwargs.setdefault("qos_overriding_options",
                              QoSOverridingOptions.with_default_policies())
        return super().create_subscription(*args, **kwargs)

    def subscribe(self, msg_type: Any, topic: str, handler: Callable[[Any], None],
                  qos: QoSProfile, reason: str, *, timed: bool = True) -> Any:
        """A subscription whose handler is counted, timed and guarded.

        ``timed=False`` is for control topics (state, events, poses that steer the node):
        their handlers are counted and guarded but stay out of the node's latency
        statistics, which describe its data path (a handler that returns at once on every
        keyframe would otherwise pull the median to zero).

        An :class:`~lc2_core.errors.Lc2Error` from ``handler`` drops the message with the
        error's own ``reason`` attribute when it has one, else with ``reason``; any other
        exception is a bug: it is counted as ``internal_error`` and logged with its
        traceback (rate-limited), and the node carries on.

        Each subscription has its own callback group, so a multi-threaded executor serves
        every topic fairly (one busy topic cannot starve another's queue); the handlers
        themselves run one at a time under the node's lock, since they share the core.
        """
        def callback(msg: Any) -> None:
            self.diag.received(topic)
            if not self.active:
                self.diag.dropped("inactive", f"{topic}: the node is not active")
                return
            try:
                with self._core_lock, self.diag.timed() if timed else contextlib.nullcontext():
                    handler(msg)
            except Lc2Error as exc:
                self.diag.dropped(getattr(exc, "reason", None) or reason, str(exc))
            except Exception as exc:
                self.diag.dropped("internal_error", f"{type(exc).__name__}: {exc}")
                self.diag.warn("internal_error_trace", traceback.format_exc())

        return self.create_subscription(msg_type, topic, callback, qos,
                                        callback_group=MutuallyExclusiveCallbackGroup())

    def _count_read_only(self, params: list[Parameter]) -> list[Parameter]:
        """Count a change of a read-only config key (ROS then refuses it) as ``bad_parameter``."""
        frozen = sorted(p.name for p in params if p.name in self._keys
                        and p.name not in self.LIVE_KEYS)
        if frozen:
            self.diag.dropped("bad_parameter", f"{', '.join(frozen)} cannot change while the "
                              "node runs (read-only); restart it with the new value")
        return params

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        changed = {p.name: p.value for p in params if p.name in self._keys}
        if not changed:
            return SetParametersResult(successful=True)
        flat = flatten(self.cfg)
        flat.update({k: list(v) if isinstance(v, tuple | list) else v
                     for k, v in changed.items()})
        try:
            new = config_from_dict(unflatten(flat))
            with self._core_lock:
                if self.configured:  # else configure will use the new config
                    self.apply_live(new, frozenset(changed))
        except Lc2Error as exc:
            return self._refuse(str(exc))
        self.cfg = new
        return SetParametersResult(successful=True)

    def _refuse(self, reason: str) -> SetParametersResult:
        self.diag.dropped("bad_parameter", reason)
        return SetParametersResult(successful=False, reason=reason)

    def apply_live(self, cfg: Config, keys: frozenset[str]) -> None:
        """Apply a validated runtime change of ``keys`` (all in ``LIVE_KEYS``).

        Raises:
            Lc2Error: the change cannot be applied (it is refused; the node keeps its state).
        """

    def close(self) -> None:
        """Release resources before the node is destroyed (override to save state)."""


def settle_heap() -> None:
    """Move every object alive after start-up (torch, GTSAM, the model, the database) out of
    the cyclic garbage collector's sight, once the nodes are built.

    Without it a full collection walks them all: one took 179 ms in the middle of the demo's
    replay, with every node of the process stopped. What is allocated later is collected
    as before.
    """
    gc.collect()
    gc.freeze()


def run_node(node_class: type[Lc2Node], args: Sequence[str] | None = None) -> int:
    """Jazzy-style main: init, build the node, spin until Ctrl-C / SIGTERM, clean up.

    ``--managed`` (before ``--ros-args``) runs the node as a lifecycle node
    (:mod:`lc2_ros.lifecycle`), which starts unconfigured; ``--activate`` with it drives it
    through configure and activate at once.

    Returns:
        0 after a normal shutdown, 1 when the node could not start.
    """
    with contextlib.suppress(AttributeError, ValueError, io.UnsupportedOperation):
        faulthandler.enable()  # a crash in native code prints every thread's stack
    use_shipped_profile()
    try:
        argv, flags = lifecycle_flags(list(args) if args is not None else sys.argv)
    except ConfigError as exc:
        rclpy.logging.get_logger("lc2").fatal(f"cannot start: {exc}")
        return 1
    rclpy.init(args=argv)
    node: Lc2Node | None = None
    try:
        if "--managed" in flags:
            from lc2_ros.lifecycle import bring_up, managed

            node = managed(node_class)()
            if "--activate" in flags:
                bring_up(node)
        else:
            node = node_class()
        settle_heap()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Lc2Error as exc:
        rclpy.logging.get_logger("lc2").fatal(f"cannot start: {exc}")
        return 1
    finally:
        if node is not None:
            node.close()
            node.destroy_node()
        rclpy.utilities.try_shutdown()
    return 0


def lifecycle_flags(argv: Sequence[str]) -> tuple[list[str], set[str]]:
    """``argv`` without the ``--managed`` / ``--activate`` flags before ``--ros-args``, and
    the flags found.

    Raises:
        ConfigError: ``--activate`` without ``--managed``.
    """
    end = argv.index("--ros-args") if "--ros-args" in argv else len(argv)
    flags = {a for a in argv[:end] if a in ("--managed", "--activate")}
    if "--activate" in flags and "--managed" not in flags:
        raise ConfigError("--activate needs --managed")
    rest = [a for i, a in enumerate(argv) if i >= end or a not in flags]
    return rest, flags

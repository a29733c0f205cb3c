"""Fixtures for the node tests: a real rclpy graph per test, a tiny real model and database."""

from __future__ import annotations

import itertools
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

_SEQ = itertools.count()


class RosHarness:
    """Nodes under test plus a tester node on one executor, in one rclpy context.

    Everything lives under a namespace of its own (``ns``; topics are relative), so traffic
    of any other ROS process on this host - even one in the same domain - cannot reach it.
    """

    def __init__(self, context: Any, threads: int = 0, namespace: str | None = None) -> None:
        from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor
        from rclpy.node import Node

        self.context = context
        self.executor = (MultiThreadedExecutor(num_threads=threads, context=context) if threads
                         else SingleThreadedExecutor(context=context))
        self.ns = namespace or f"/lc2test_{os.getpid()}_{next(_SEQ)}"
        self.tester = Node("lc2_tester", namespace=self.ns, context=context)
        self.executor.add_node(self.tester)
        self.nodes: list[Any] = []

    def add(self, node: Any) -> Any:
        """Spin ``node`` with the tester."""
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.01)

    def spin_until(self, pred: Callable[[], bool], timeout: float = 10.0) -> bool:
        """Spin until ``pred()`` holds; False on timeout."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred():
                return True
            self.executor.spin_once(timeout_sec=0.01)
        return pred()

    def collect(self, msg_type: Any, topic: str, qos: Any = 10) -> list[Any]:
        """Messages received on ``topic``, appended as they come."""
        box: list[Any] = []
        self.tester.create_subscription(msg_type, topic, box.append, qos)
        return box

    def publisher(self, msg_type: Any, topic: str, qos: Any = 10, subscribers: int = 1) -> Any:
        """A tester publisher, returned once ``subscribers`` subscriptions matched."""
        pub = self.tester.create_publisher(msg_type, topic, qos)
        assert self.spin_until(lambda: pub.get_subscription_count() >= subscribers, 10.0), \
            f"no subscriber matched {topic}"
        return pub

    def close(self) -> None:
        for node in self.nodes:
            self.executor.remove_node(node)
            node.close()
            node.destroy_node()
        self.tester.destroy_node()
        self.executor.shutdown(timeout_sec=1.0)


@pytest.fixture
def ros(rclpy_context: Any) -> Iterator[RosHarness]:
    """A :class:`RosHarness` on this test's context, closed afterwards."""
    harness = RosHarness(rclpy_context)
    try:
        yield harness
    finally:
        harness.close()


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real (untrained, seeded) light model saved with safetensors + config.json."""
    from lc2_core.config import ModelConfig
    from lc2_core.model import build_model, save_model

    model = build_model(ModelConfig(variant="light", pooling="netvlad", clusters=8, pca_dim=64,
                                    inference="eager", seed=3))
    return save_model(model, tmp_path_factory.mktemp("model") / "lc2-tiny")


def _tiny_database(model_dir: Path, path: Path, n: int, *, seed: int = 0,
                   spacing_m: float = 2.0, y_m: float = 1.0,
                   structure: np.ndarray | None = None) -> Path:
    """``n`` entries of random disparity through the tiny model's disparity encoder,
    geotags every ``spacing_m`` along x at y = ``y_m``, heading 0 (optionally with
    registration structure)."""
    from lc2_core.config import CameraConfig, ModelConfig
    from lc2_core.database import EncoderInfo, PartData, create_database
    from lc2_core.frame import camera_from_config
    from lc2_core.model import load_model

    model = load_model(model_dir, ModelConfig(inference="eager"))
    rng = np.random.default_rng(seed)
    disp = rng.uniform(0.05, 1.0, (n, 48, 64)).astype(np.float32)
    cam = camera_from_config(CameraConfig())
    desc = model.disparity_encoder.encode(np.stack([model.prepare_disparity(d, cam)
                                                    for d in disp]))
    geo = np.full((n, 8), np.nan)
    geo[:, 0] = np.arange(float(n))
    geo[:, 4] = np.arange(float(n)) * spacing_m
    geo[:, 5] = y_m
    geo[:, 6] = 0.0
    geo[:, 7] = 0.0
    part = PartData("day", "test", desc.astype(np.float32), geo, [f"img{i}" for i in range(n)],
                    structure, None if structure is None else {"camera_height_m": 1.7})
    create_database(path, part, EncoderInfo.of(model, "disparity"), None)
    return path


@pytest.fixture(scope="session")
def tiny_database(tiny_model_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 40-entry database from the tiny model's disparity encoder, geotags on a line."""
    return _tiny_database(tiny_model_dir, tmp_path_factory.mktemp("db") / "db", 40)


@pytest.fixture(scope="session")
def tiny_database_builder() -> Callable[..., Path]:
    """The :func:`_tiny_database` builder (test modules cannot import the conftest)."""
    return _tiny_database


@pytest.fixture
def ros_harness() -> type[RosHarness]:
    """The :class:`RosHarness` class, for tests that build their own context."""
    return RosHarness

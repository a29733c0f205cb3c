"""[M] Fuzzing the encoder and retrieval nodes' handlers, as test_fuzz_inputs does for the
range-image and pose-graph nodes: whatever Image arrives, a handler either answers it or
raises one of lc2's own errors (a counted drop), never anything else (``internal_error``).

Each test keeps one running node (a real tiny model / database) and feeds it
hypothesis-generated messages straight into the handler its subscription calls, so the
node's state carries over between examples. Two kinds of message are generated: Images of
any layout (encodings, sizes, steps, endianness and data lengths that disagree - nearly all
dropped before any work), and well-formed images of the expected size whose payload is
hostile (NaN, inf, negative, huge, denormal, all zero, mostly empty) - these reach the model
or the search, so they are fewer (each costs a forward pass or a query).
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image, PointCloud2

from lc2_core.errors import Lc2Error
from lc2_core.msgs import IMAGE_ENCODINGS, cloud_to_array
from lc2_ros.conversions import array_to_image, make_header
from lc2_ros.encoder_node import EncoderNode
from lc2_ros.retrieval_node import MAX_VIEWS, RetrievalNode

pytestmark = pytest.mark.ros

S_NS = 1_000_000_000
#: Range-image size of the fuzzed encoder node (small: the well-formed cases run the model).
RANGE_SHAPE = (16, 256)


def _settings(n: int) -> settings:
    return settings(max_examples=n, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow, HealthCheck.data_too_large])


#: Half the time the expected 32FC1 (so the layout checks behind the encoding's are reached).
ENCODINGS = st.one_of(st.just("32FC1"), st.one_of(
    st.sampled_from([*IMAGE_ENCODINGS, "32FC2", "8UC3", "", "32fc1"]), st.text(max_size=8)))
#: Hostile pixel values: every float32 (NaN, inf, denormals, the extremes) plus the usual
#: suspects drawn often.
PIXELS = st.one_of(st.floats(width=32, allow_nan=True, allow_infinity=True),
                   st.sampled_from([0.0, -1.0, 1e-45, 3.4e38, -3.4e38, float("nan"),
                                    float("inf"), 8.0]))


@st.composite
def any_images(draw: Any, sizes: st.SearchStrategy[int]) -> Image:
    """Any Image the message type admits: the fields and the data need not agree."""
    h, w = draw(sizes), draw(sizes)
    msg = Image(header=make_header(draw(st.integers(0, 2 ** 40)), "lidar"), height=h, width=w,
                encoding=draw(ENCODINGS), is_bigendian=draw(st.integers(0, 255)))
    msg.step = draw(st.sampled_from([4 * w, 4 * w + 4, 4 * w - 1, 8 * w, 0, w, 2 ** 32 - 1]))
    n = draw(st.sampled_from([h * msg.step, h * msg.step - 1, h * msg.step + 3, 0, 17]))
    msg.data = draw(st.binary(min_size=max(0, min(n, 4096)), max_size=max(0, min(n, 4096))))
    return msg


def _payload(draw: Any, shape: tuple[int, int], base: st.SearchStrategy[float]) -> np.ndarray:
    """A float32 array of ``shape``: a fill value, a few hostile pixels drawn over it, and
    sometimes a hostile fraction (NaN / zero / inf / negative) of the whole image."""
    img = np.full(shape, draw(base), np.float32)
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    if draw(st.booleans()):
        img = rng.uniform(0.5, 60.0, shape).astype(np.float32)
    for _ in range(draw(st.integers(0, 8)) if img.size else 0):
        img[rng.integers(shape[0]), rng.integers(shape[1])] = draw(PIXELS)
    frac = draw(st.sampled_from([0.0, 0.5, 0.95, 0.99, 1.0]))
    img[rng.random(shape) < frac] = draw(PIXELS)
    return img


@st.composite
def range_images(draw: Any) -> Image:
    """Well-formed 32FC1 range images of the node's size with hostile payloads, sometimes
    big-endian or with row padding, sometimes truncated."""
    img = _payload(draw, RANGE_SHAPE, PIXELS)
    big = draw(st.booleans())
    msg = array_to_image(img.astype(">f4") if big else img,
                         make_header(draw(st.integers(0, 2 ** 40)), "lidar"), "32FC1")
    msg.is_bigendian = int(big)
    if big:
        msg.data = img.astype(">f4").tobytes()
    cut = draw(st.sampled_from([0, 0, 0, 1, 4, len(msg.data)]))
    if cut:
        msg.data = bytes(msg.data)[:-cut]
    return msg


@st.composite
def disparities(draw: Any) -> Image:
    """Well-formed 32FC1 disparities of any small size (the camera path takes any size
    from 8 x 8), hostile payloads."""
    shape = (draw(st.integers(0, 40)), draw(st.integers(0, 40)))
    return array_to_image(_payload(draw, shape, PIXELS),
                          make_header(draw(st.integers(0, 2 ** 40)), "camera"), "32FC1")


@st.composite
def descriptors(draw: Any, dim: int) -> Image:
    """32FC1 descriptor messages: the right width or a wrong one, 0 to MAX_VIEWS + 1 rows,
    unit rows, scaled rows (x100, 3e38), NaN / inf / zero rows, truncated data."""
    rows = draw(st.one_of(st.integers(1, 6), st.sampled_from([0, MAX_VIEWS, MAX_VIEWS + 1])))
    width = draw(st.sampled_from([dim] * 6 + [dim - 1, dim + 1, 0, 1]))
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    desc = rng.normal(size=(rows, width)).astype(np.float32)
    norms = np.linalg.norm(desc, axis=1, keepdims=True)
    desc = np.divide(desc, norms, out=np.zeros_like(desc), where=norms > 0)
    kind = draw(st.sampled_from(["unit", "unit", "scaled", "pixels", "fill", "near_unit"]))
    if kind == "scaled":
        desc *= np.float32(draw(st.sampled_from([100.0, 3e38, -1.0, 0.0, 1e-20])))
    elif kind == "pixels" and desc.size:
        for _ in range(draw(st.integers(1, 4))):
            desc[rng.integers(rows), rng.integers(width)] = draw(PIXELS)
    elif kind == "fill":
        desc[:] = draw(PIXELS)
    elif kind == "near_unit":
        desc *= np.float32(1.0 + draw(st.floats(-1e-3, 1e-3)))
    msg = Image(header=make_header(draw(st.integers(0, 2 ** 40)), "lidar"), height=rows,
                width=width, encoding="32FC1", is_bigendian=0, step=4 * width)
    msg.data = desc.tobytes()
    cut = draw(st.sampled_from([0, 0, 0, 0, 1, 4]))
    if cut and len(msg.data) >= cut:
        msg.data = bytes(msg.data)[:-cut]
    return msg


def _feed(handler: Any, msg: Any, seen: Counter[str]) -> bool:
    """Hand ``msg`` to ``handler``; True when it was taken, False for a drop (an lc2 error,
    counted in ``seen`` by the reason the node's diagnostics would give it). Any other
    exception propagates: hypothesis reports it with the message that raised it."""
    try:
        handler(msg)
    except Lc2Error as exc:
        seen[getattr(exc, "reason", None) or type(exc).__name__] += 1
        return False
    seen["taken"] += 1
    return True


def _params(model: Path, **over: Any) -> list[Parameter]:
    vals = {"model.weights": str(model), "model.inference": "eager",
            "nodes.log_throttle_s": 60.0, **over}
    return [Parameter(k, value=v) for k, v in vals.items()]


def test_encoder_node_takes_any_image(ros: Any, tiny_model_dir: Path) -> None:
    node = ros.add(EncoderNode(context=ros.context, namespace=ros.ns, parameter_overrides=_params(
        tiny_model_dir, **{"nodes.camera_queries": True, "projection.height": RANGE_SHAPE[0],
                           "projection.width": RANGE_SHAPE[1]})))
    out = ros.collect(Image, "lc2/descriptor", qos=10000)
    seen = {"range": Counter[str](), "disparity": Counter[str]()}
    handlers = {"range": node._on_range, "disparity": node._on_disparity}

    @_settings(1000)
    @given(st.sampled_from(["range", "disparity"]), any_images(st.integers(0, 24)))
    def run_layouts(kind: str, msg: Image) -> None:
        _feed(handlers[kind], msg, seen[kind])

    @_settings(200)
    @given(st.one_of(range_images().map(lambda m: ("range", m)),
                     disparities().map(lambda m: ("disparity", m))))
    def run_payloads(item: tuple[str, Image]) -> None:
        _feed(handlers[item[0]], item[1], seen[item[0]])

    run_layouts()
    run_payloads()
    # the generators are not vacuous: the model was reached, and each drop reason occurred
    assert seen["range"]["taken"] > 20 and seen["disparity"]["taken"] > 20, seen
    assert {"wrong_encoding", "wrong_image_size", "malformed_image",
            "sparse_range_image"} <= set(seen["range"]), seen
    # every descriptor sent is finite unit rows of the model's width
    taken = seen["range"]["taken"] + seen["disparity"]["taken"]
    ros.spin_until(lambda: len(out) >= taken, 10.0)
    assert len(out) == taken
    dim = node.stage.dim
    for msg in out:
        rows = np.frombuffer(bytes(msg.data), np.float32).reshape(msg.height, msg.width)
        assert msg.width == dim and np.all(np.isfinite(rows))
        np.testing.assert_allclose(np.linalg.norm(rows, axis=1), 1.0, atol=1e-4)


def test_retrieval_node_takes_any_descriptor(ros: Any, tiny_model_dir: Path,
                                             tiny_database: Path) -> None:
    node = ros.add(RetrievalNode(context=ros.context, namespace=ros.ns, parameter_overrides=[
        *_params(tiny_model_dir), Parameter("database.path", value=str(tiny_database))]))
    out = ros.collect(PointCloud2, "lc2/loop_candidates", qos=10000)
    dim = node.stage.db.dim
    seen = Counter[str]()

    @_settings(1200)
    @given(st.one_of(descriptors(dim), any_images(st.sampled_from([0, 1, 2, dim, dim + 1]))))
    def run(msg: Image) -> None:
        _feed(node._on_descriptor, msg, seen)

    run()
    # the generators are not vacuous: the search was reached, and each drop reason occurred
    assert seen["taken"] > 100, seen
    assert {"wrong_encoding", "wrong_descriptor_dim", "bad_descriptor"} <= set(seen), seen
    assert len(seen) >= 5, seen
    ros.spin_until(lambda: len(out) >= seen["taken"], 10.0)
    assert len(out) == seen["taken"]
    for msg in out:  # every table answered holds real matches, no "perfect" garbage
        table = cloud_to_array(msg)
        assert np.all(np.isfinite(table["distance"])) and np.all(table["distance"] >= 0)
        assert np.all(table["db_index"] < len(node.stage.db.descriptors))


#: Range-image sizes sent to a registering retrieval node (it takes any size): the sensor's,
#: smaller ones, degenerate ones.
REG_SHAPES = [(64, 1024), (16, 256), (64, 1), (1, 1024), (1, 1), (0, 0), (3, 5)]


@st.composite
def scan_images(draw: Any) -> Image:
    """32FC1 range images of any of :data:`REG_SHAPES` with hostile payloads."""
    shape = draw(st.sampled_from(REG_SHAPES))
    return array_to_image(_payload(draw, shape, PIXELS), make_header(0, "lidar"), "32FC1")


@pytest.fixture(scope="module")
def structure_database(tiny_model_dir: Path, tiny_database_builder: Any,
                       tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 10-entry database whose images store structure points (two walls), so the
    retrieval node registers loops against the range images it gets."""
    st_pts = np.full((10, 1500, 2), np.nan, np.float16)
    xs = np.arange(0.0, 40.0, 0.1)
    walls = np.concatenate([np.c_[xs, np.full(len(xs), 7.0)], np.c_[xs, np.full(len(xs), -6.0)]])
    st_pts[:, :len(walls)] = walls
    return tiny_database_builder(tiny_model_dir, tmp_path_factory.mktemp("reg") / "db", 10,
                                 seed=1, spacing_m=5.0, y_m=0.0, structure=st_pts)


def test_registering_retrieval_node_takes_any_range_image(
        ros: Any, tiny_model_dir: Path, structure_database: Path) -> None:
    """Registration meets whatever range image arrives (any size, NaN / inf / negative /
    empty payloads): a registered table or a counted drop, never another exception."""
    node = ros.add(RetrievalNode(context=ros.context, namespace=ros.ns, parameter_overrides=[
        *_params(tiny_model_dir), Parameter("database.path", value=str(structure_database)),
        Parameter("registration.enabled", value=True),
        Parameter("retrieval.top_k", value=2)]))
    assert node.stage.registers
    out = ros.collect(PointCloud2, "lc2/loop_candidates", qos=10000)
    db = node.stage.db.descriptors
    seen = Counter[str]()
    stamp = [0]

    @_settings(150)
    @given(st.one_of(scan_images(), any_images(st.sampled_from([0, 1, 16, 64]))),
           st.integers(0, len(db) - 1))
    def run(scan: Image, entry: int) -> None:
        stamp[0] += S_NS
        scan.header = make_header(stamp[0], "lidar")
        desc = array_to_image(db[entry].reshape(1, -1).astype(np.float32),
                              make_header(stamp[0], "lidar"), "32FC1")
        _feed(node._on_range, scan, seen)
        _feed(node._on_descriptor, desc, seen)

    run()
    events = node.diag.snapshot()["events"]
    assert seen["taken"] > 150 and sum(v for k, v in events.items()
                                       if k.startswith("registration.")) > 50, (seen, events)
    ros.spin_until(lambda: len(out) >= seen["taken"] // 2, 10.0)
    for msg in out:
        table = cloud_to_array(msg)
        for name in ("x", "y", "z", "distance"):
            assert np.all(np.isfinite(table[name])), table

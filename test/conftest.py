"""Shared fixtures: real data paths and an isolated ROS 2 graph per test session."""

from __future__ import annotations

import itertools
import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
REAL = ROOT.parent / "shared" / "data" / "real"

# Keep ROS discovery on this host and give this test session its own domain, so parallel
# runs never hear each other. Set before rclpy is imported anywhere.
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")


@pytest.fixture(scope="session")
def real_data() -> Path:
    """``../shared/data/real``; tests that need it skip loudly when it is absent."""
    if not REAL.is_dir():
        pytest.skip(f"real recordings not found at {REAL}")
    return REAL


@pytest.fixture
def rclpy_context():
    """One rclpy context per test, always shut down."""
    import rclpy
    from rclpy.context import Context

    from lc2_ros.middleware import use_shipped_profile

    use_shipped_profile()  # as lc2's own processes: one profile on both ends
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        yield ctx
    finally:
        ctx.try_shutdown()


def _self_database(dataset: Path, session: str, cfg, out: Path) -> Path:
    """A database of ``session``'s own *range* descriptors at its image instants, geotagged
    with its (noisy) GNSS geotags and labelled as the model's disparity encoder; its images'
    registration structure is stored too (used when ``registration.enabled``).

    Retrieval then finds the revisited places whatever the shipped model's training, so
    pipeline tests exercise loops, rejection and correction for real, independently of the
    cross-modal model's quality.
    """
    import numpy as np

    from lc2_core.database import EncoderInfo, PartData, create_database
    from lc2_core.dataset import open_dataset
    from lc2_core.model import load_model
    from lc2_core.registration import stored_structure

    ds = open_dataset(dataset)
    s = ds.session(session)
    model = load_model(None, cfg.model)
    rot = ds.camera.T_lidar_camera[:3, :3]
    structure = np.stack([stored_structure(np.asarray(d, np.float32), ds.camera.K,
                                           cfg.registration, rot) for d in s.disparity])
    x = np.stack([model.prepare_range(np.asarray(s.range_images[i], np.float32),
                                      cfg.camera.hfov_deg, cfg.camera.yaw_deg)
                  for i in s.image_scan_index])
    g = s.geotags
    part = PartData(session, f"range descriptors of {session}",
                    model.range_encoder.encode(x).astype(np.float32),
                    np.column_stack([g.stamps, g.latlonalt, g.xyz, g.yaw]),
                    [f"{session}/{j:06d}" for j in range(len(s.image_scan_index))],
                    structure, {"camera_height_m": cfg.registration.camera_height_m})
    create_database(out, part, EncoderInfo.of(model, "disparity"), tuple(ds.origin))
    return out


@pytest.fixture(scope="session")
def self_database():
    """The :func:`_self_database` builder (a fixture: test modules cannot import siblings)."""
    return _self_database


_DOMAINS = itertools.count()


@pytest.fixture
def own_ros_domain(monkeypatch: pytest.MonkeyPatch) -> int:
    """A ROS domain of this test's own (101-200, apart from the session's 1-100), so the
    processes a live test starts cannot meet those of another test."""
    domain = 101 + (os.getpid() + next(_DOMAINS)) % 100
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    return domain


"""Exception hierarchy of lc2_core.

Every error lc2 raises on purpose derives from :class:`Lc2Error`, so callers (CLI, nodes)
can catch one type and report it cleanly; each module has its own subclass so tests and
users can tell a bad config from a bad point cloud.
"""

from __future__ import annotations

__all__ = [
    "BagError",
    "ConfigError",
    "DatasetError",
    "Lc2Error",
    "LoopLimitError",
    "MessageError",
    "OfflineError",
    "ProjectionError",
    "RegistrationError",
    "SimError",
    "SparseQueryError",
    "StampError",
    "TrajectoryError",
]


class Lc2Error(Exception):
    """Root of every error raised deliberately by lc2."""


class ConfigError(Lc2Error, ValueError):
    """A configuration value or file is invalid; the message names the key and the value."""


class MessageError(Lc2Error, ValueError):
    """A ROS message (PointCloud2, Image, ...) is malformed; the message says what is wrong.

    Nodes catch it, count the drop in diagnostics and carry on.
    """


class ProjectionError(Lc2Error, ValueError):
    """Input to a range-image projection or a crop is unusable (shape, FoV, sensor table)."""


class TrajectoryError(Lc2Error, ValueError):
    """A trajectory file or pose array is malformed."""


class StampError(Lc2Error, ValueError):
    """A timestamped input is out of order or implausible (odometry going backwards, jumping).

    Attributes:
        reason: short machine-readable kind (``stamp_backwards``, ``stamp_jump``,
            ``odom_jump``, ``no_keyframe``), used by the nodes to count drops by reason.
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class LoopLimitError(Lc2Error, ValueError):
    """More loop candidates than a bound allows (a flood); the excess is dropped.

    Attributes:
        reason: ``too_many_candidates`` (rows of one message) or ``loops_per_keyframe``.
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class SparseQueryError(Lc2Error, ValueError):
    """A query range image has too few valid pixels to describe a place, so it is not encoded
    (an all-zero or empty image would still give a unit descriptor, hence candidates).

    Attributes:
        reason: ``sparse_range_image`` (the nodes' and ``lc2 offline``'s drop reason).
        valid_fraction: the image's fraction of finite pixels with a positive range.
    """

    reason = "sparse_range_image"

    def __init__(self, message: str, valid_fraction: float) -> None:
        super().__init__(message)
        self.valid_fraction = valid_fraction


class BagError(Lc2Error, ValueError):
    """A rosbag2 cannot be read or written (missing files, bad metadata, unknown topic)."""


class DatasetError(Lc2Error, ValueError):
    """A dataset folder (``dataset.json`` and session arrays) is missing or inconsistent."""


class SimError(Lc2Error, ValueError):
    """The simulator cannot build the requested town, session or sensor output."""


class OfflineError(Lc2Error, ValueError):
    """The offline pipeline or the demo cannot run: unusable input, output folder, or a step
    that failed (the message names the file, topic or command)."""


class RegistrationError(Lc2Error, ValueError):
    """Scan-to-image registration got unusable input (array shapes, intrinsics)."""

"""Exception hierarchy of lc2_core.

Every error lc2 raises on purpose derives from :class:`Lc2Error`, so callers (CLI, nodes)
can catch one type and report it cleanly; each module has its own subclass so tests and
users can tell a bad config from a bad point cloud.
"""

from __future__ import annotations

__all__ = [
    "ConfigError",
    "Lc2Error",
    "MessageError",
    "ProjectionError",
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

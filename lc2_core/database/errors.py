"""Errors of the geotagged database: format, integrity, encoder identity, sources."""

from __future__ import annotations

from lc2_core.errors import Lc2Error

__all__ = [
    "CameraMismatchError",
    "DatabaseError",
    "DepthPluginError",
    "DescriptorError",
    "EncoderMismatchError",
    "IntegrityError",
    "SourceError",
]


class DatabaseError(Lc2Error, ValueError):
    """A database directory is missing, malformed or cannot be written."""


class IntegrityError(DatabaseError):
    """A database file does not match its manifest (checksum, size, shape, count)."""


class DescriptorError(DatabaseError):
    """A query descriptor cannot be scored: NaN / inf, or not a unit vector (scaled,
    overflowing, all zero), which would give meaningless distances (x100 gave 0.0 to any
    entry).

    Attributes:
        reason: ``bad_descriptor`` (not finite) or ``descriptor_not_unit``: the nodes'
            drop reasons.
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class EncoderMismatchError(DatabaseError):
    """The database was built by another encoder (weights hash, dimension or modality)."""


class CameraMismatchError(DatabaseError):
    """The database's images come from another camera geometry than the one the range
    queries are rendered for (``camera.*``): its descriptors would not meet theirs."""


class SourceError(DatabaseError):
    """An input to a database build (images, geotag CSV, bag, stereo pair) is unusable."""


class DepthPluginError(SourceError):
    """A user-supplied depth model cannot be loaded or gives unusable output."""

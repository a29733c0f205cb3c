"""Errors of the pose-graph back-end (all derive from :class:`~lc2_core.errors.Lc2Error`)."""

from __future__ import annotations

from lc2_core.errors import Lc2Error, LoopLimitError

__all__ = [
    "CandidateFileError",
    "GraphStateError",
    "LoopLimitError",
    "PoseGraphError",
    "UnknownKeyframeError",
]


class PoseGraphError(Lc2Error, ValueError):
    """Input to the pose graph is unusable (shapes, non-finite poses, bad method)."""


class UnknownKeyframeError(PoseGraphError, KeyError):
    """A loop candidate names a keyframe stamp or index the graph does not have.

    Attributes:
        stamp: the offending query stamp (seconds), or NaN when an index was given.
    """

    def __init__(self, message: str, stamp: float = float("nan")) -> None:
        super().__init__(message)
        self.stamp = stamp

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


class CandidateFileError(PoseGraphError):
    """A loop-candidate CSV / JSON file is malformed; the message names file and row."""


class GraphStateError(PoseGraphError):
    """A saved graph state is missing, corrupt or of another format version."""


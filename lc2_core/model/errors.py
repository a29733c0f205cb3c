"""Errors of the encoder, training and evaluation code."""

from __future__ import annotations

from lc2_core.errors import Lc2Error

__all__ = ["EvaluationError", "ModelError", "TrainError"]


class ModelError(Lc2Error, ValueError):
    """A model directory, weight file or encoder input is unusable (format, checksum, shape)."""


class TrainError(Lc2Error, ValueError):
    """Training cannot run on this data or configuration (too few places, no pairs, ...)."""


class EvaluationError(Lc2Error, ValueError):
    """An evaluation cannot run (missing session, no images, mismatched arrays)."""

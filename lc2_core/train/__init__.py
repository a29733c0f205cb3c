"""Two-phase training of the encoders: psi, losses, data, and the ``lc2 train`` driver."""

from __future__ import annotations

from lc2_core.train.losses import contrastive_loss, triplet_loss
from lc2_core.train.psi import psi_matrix
from lc2_core.train.trainer import TrainResult, train

__all__ = ["TrainResult", "contrastive_loss", "psi_matrix", "train", "triplet_loss"]

"""Place-recognition evaluation: recall metrics, the four scenarios, Scan Context baseline."""

from __future__ import annotations

from lc2_core.evaluation.recall import (
           RecallResult,
           plot_curves,
           recall_from_distances,
           recall_metrics,
)
from lc2_core.evaluation.scancontext import scan_context, scan_context_distances

__all__ = ["RecallResult", "plot_curves", "recall_from_distances", "recall_metrics",
           "scan_context", "scan_context_distances"]

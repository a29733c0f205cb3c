"""Loop rejection on a relative-pose (g2o) graph: each method's decisions, precision and
recall against injected false loops, corrected poses and a plot.

The library side of ``lc2 eval g2o``: the real ``parking-garage.g2o`` with 30 % random
false loops is this project's real-data check of the rejection methods.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lc2_core.config import PoseGraphConfig
from lc2_core.io import atomic_save_png, atomic_write_text
from lc2_core.posegraph.graph import LoopGraph, SolveResult, solve
from lc2_core.trajectory import Trajectory, write_tum

__all__ = ["G2oEvaluation", "evaluate_g2o", "plot_g2o", "write_g2o_report"]

#: At most this many loop lines per panel of :func:`plot_g2o` (a g2o graph has thousands).
MAX_PLOTTED_LOOPS = 3000


@dataclass
class G2oEvaluation:
    """Result of :func:`evaluate_g2o`.

    Attributes:
        graph: the evaluated graph (its loops in the decisions' order).
        truth: (L,) true-loop mask, or None when no loops were injected (then every loop
            of the file is taken as true: precision is not measured, recall is).
        results: method -> its solve.
    """

    graph: LoopGraph
    truth: np.ndarray | None
    results: dict[str, SolveResult]

    def summary(self) -> dict[str, Any]:
        """``{"vertices", "loops", "false_loops", "methods": {name: {...}}}`` (JSON-ready)."""
        truth = self.truth if self.truth is not None else np.ones(len(self.graph.loops), bool)
        methods: dict[str, Any] = {}
        for name, res in self.results.items():
            acc = res.accepted
            n_acc, tp = int(acc.sum()), int((acc & truth).sum())
            methods[name] = {
                "n_accepted": n_acc,
                "precision": tp / n_acc if self.truth is not None and n_acc else None,
                "recall": tp / int(truth.sum()) if truth.any() else None,
                "rounds": res.rounds, "seconds": res.seconds}
        return {"vertices": len(self.graph.keyframe_keys), "loops": len(self.graph.loops),
                "false_loops": None if self.truth is None else int((~self.truth).sum()),
                "methods": methods}


def evaluate_g2o(graph: LoopGraph, cfg: PoseGraphConfig, methods: tuple[str, ...],
                 truth: np.ndarray | None = None) -> G2oEvaluation:
    """Solve ``graph`` with each rejection method.

    Args:
        graph: from :func:`~lc2_core.posegraph.g2o.read_g2o` (and maybe
            :func:`~lc2_core.posegraph.g2o.inject_false_loops`).
        cfg: the pose-graph settings (kernel, chi-square gate, rounds, PCM drift).
        methods: names from :data:`~lc2_core.posegraph.graph.METHODS`.
        truth: (L,) true-loop mask of ``graph.loops`` (from ``inject_false_loops``).
    """
    if truth is not None and truth.shape != (len(graph.loops),):
        raise ValueError(f"truth has {truth.shape} entries for {len(graph.loops)} loops")
    return G2oEvaluation(graph, truth, {m: solve(graph, cfg, m) for m in methods})


def plot_g2o(ev: G2oEvaluation, path: str | Path, title: str = "") -> None:
    """PNG, one panel per method: the corrected poses (x-y), accepted loops green and
    rejected red (at most :data:`MAX_PLOTTED_LOOPS` of them, evenly sampled)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    names = list(ev.results)
    fig, axes = plt.subplots(1, len(names), figsize=(6 * len(names), 6), squeeze=False)
    summary = ev.summary()["methods"]
    loops = ev.graph.loops
    shown = np.unique(np.linspace(0, len(loops) - 1, min(len(loops), MAX_PLOTTED_LOOPS))
                      .astype(int)) if loops else np.zeros(0, int)
    for ax, name in zip(axes[0], names, strict=True):
        xy = ev.results[name].poses[:, :2, 3]
        acc = ev.results[name].accepted
        for keep, colour in ((False, "tab:red"), (True, "tab:green")):
            sel = [n for n in shown if acc[n] == keep]
            segs = [(xy[loops[n].index_a], xy[loops[n].index_b]) for n in sel]
            ax.add_collection(LineCollection(segs, colors=colour, lw=0.4, alpha=0.5,
                                             zorder=1))
        ax.plot(xy[:, 0], xy[:, 1], color="k", lw=0.8, zorder=2, label="corrected poses")
        m = summary[name]
        prec = "n/a" if m["precision"] is None else f"{m['precision']:.3f}"
        rec = "n/a" if m["recall"] is None else f"{m['recall']:.3f}"
        ax.set_title(f"{name}: {m['n_accepted']} accepted, precision {prec}, recall {rec}",
                     fontsize=10)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    if title:
        fig.suptitle(title)
    fig.tight_layout(rect=(0, 0, 1, 0.95) if title else None)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_save_png(path, fig)


def write_g2o_report(ev: G2oEvaluation, out_dir: str | Path, vertex_ids: np.ndarray,
                     title: str = "") -> list[Path]:
    """``<method>.tum`` (corrected poses, the g2o vertex id as the stamp), ``loops.csv``
    (each loop's vertices, truth and every method's decision) and ``loops.png``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, res in ev.results.items():
        path = out / f"{name}.tum"
        write_tum(path, Trajectory(np.asarray(vertex_ids, float), res.poses))
        written.append(path)
    names = list(ev.results)
    rows = ["vertex_a,vertex_b,true," + ",".join(f"{n},{n}_reason" for n in names)]
    for i, e in enumerate(ev.graph.loops):
        true = "" if ev.truth is None else str(int(ev.truth[i]))
        cells = [f"{int(ev.results[n].decisions[i].accepted)},{ev.results[n].decisions[i].reason}"
                 for n in names]
        rows.append(f"{int(vertex_ids[e.index_a])},{int(vertex_ids[e.index_b])},{true},"
                    + ",".join(cells))
    atomic_write_text(out / "loops.csv", "\n".join(rows) + "\n")
    plot_g2o(ev, out / "loops.png", title)
    return [*written, out / "loops.csv", out / "loops.png"]

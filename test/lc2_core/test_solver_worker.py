"""The pose-graph worker process: the same results as the stage in-process, errors that come
back as errors, and no worker outliving its parent."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from lc2_core.config import Config, config_from_dict
from lc2_core.errors import StampError
from lc2_core.geometry import se3_inverse, yaw_matrix
from lc2_core.pipeline import PoseGraphStage
from lc2_core.posegraph.candidates import LoopCandidate
from lc2_core.posegraph.errors import GraphStateError
from lc2_core.posegraph.online import LoopStatus, OnlinePoseGraph
from lc2_core.solver_worker import InlineSolver, Reply, Request, SolverProcess

ROOT = Path(__file__).resolve().parents[2]
S = 1_000_000_000
T0 = 100 * S


def _stream(laps: int = 2, side_m: float = 40.0, seed: int = 0, t0: int = T0
            ) -> list[Request]:
    """Odometry of ``laps`` of a square (1 m steps, 10 Hz, 0.3 deg / m yaw drift) and a
    geotag candidate (1 m noise, every 5th of them 40 m off) every 5 m."""
    rng = np.random.default_rng(seed)
    gt, yaw, p = [], 0.0, np.zeros(3)
    for _ in range(4 * laps):
        for _ in range(int(side_m)):
            gt.append(yaw_matrix(yaw, tuple(p)))
            p = p + np.array([np.cos(yaw), np.sin(yaw), 0.0])
        yaw += np.pi / 2
    odom = [gt[0]]
    for a, b in itertools.pairwise(gt):
        odom.append(odom[-1] @ yaw_matrix(np.radians(0.3)) @ se3_inverse(a) @ b)
    out: list[Request] = []
    for i, pose in enumerate(odom):
        stamp = t0 + i * S // 10
        out.append(Request("odom", stamp, pose))
        if i % 5 == 0 and i:
            tag = gt[i][:3, 3] + rng.normal(0, 1.0, 3) * [1, 1, 0]
            if i % 25 == 0:
                tag = tag + np.array([40.0, 0.0, 0.0])  # a false loop for the gates to refuse
            out.append(Request("candidates", stamp, candidates=[LoopCandidate(
                stamp * 1e-9, -1, i, float(tag[0]), float(tag[1]), 0.0, distance=0.3)]))
    return out


def _cfg() -> Config:
    # without the odometry-consistency gate (tested in test_pg_consistency; it would take
    # most of the time here) the information test refuses the false loops
    return config_from_dict({"pose_graph": {"online_min_span_m": 30.0,
                                            "consistency_gate": False}})


@pytest.fixture
def worker() -> Iterator[SolverProcess]:
    """A fresh worker process (its odometry clock is its own history)."""
    proc = SolverProcess(_cfg())
    try:
        yield proc
    finally:
        proc.close()
        assert proc.process.exitcode is not None  # it stopped


def _run(solver: SolverProcess | InlineSolver, reqs: list[Request],
         solves: list[Reply] | None = None) -> list[Reply]:
    """The replies to ``reqs``; the batch solves' own replies (seq 0) go to ``solves``."""
    seqs = [solver.submit(r) for r in reqs]
    solver.wait(seqs[-1], 60.0)
    out = solver.replies()
    if solves is not None:
        solves += [r for r in out if r.kind == "resolve"]
    out = [r for r in out if r.kind != "resolve"]
    assert [r.seq for r in out] == seqs  # one reply per request, in order
    return out


def test_worker_equals_the_stage_in_process(worker: SolverProcess, tmp_path: Path) -> None:
    """The same input stream through the worker and through a PoseGraphStage in this process:
    the same map -> odom after every odometry sample, the same keyframes, loop decisions,
    states and final poses (and a saved file that loads as the same graph)."""
    reqs = _stream()
    ref = PoseGraphStage(_cfg())
    want_m2o, want_kf = [], []
    solves = 0
    for r in reqs:  # each input answered, then the batch solve it called for (as the worker)
        if r.kind == "odom":
            res = ref.on_odom(r.stamp_ns, r.pose)
            want_m2o.append(ref.map_to_odom.copy())
            want_kf.append(res.keyframe)
        else:
            ref.on_candidates(r.stamp_ns, r.candidates)
        solves += ref.resolve(r.kind)
    ref.relocalize()
    path = tmp_path / "graph.npz"
    batch: list[Reply] = []
    replies = _run(worker, [*reqs, Request("relocalize"), Request("view"),
                            Request("save", path=str(path))], batch)
    # the bootstrap (and re-solves) came after the replies of the inputs that called for them
    assert len(batch) == solves > 0 and all(r.seq == 0 and r.error is None for r in batch)
    odom = [r for r in replies if r.kind == "odom"]
    assert all(r.error is None for r in replies)
    assert [r.keyframe for r in odom] == want_kf
    np.testing.assert_allclose(np.stack([r.map_to_odom for r in odom]), np.stack(want_m2o),
                               atol=1e-9)
    decisions = [(r.keyframe, r.candidate.db_index, r.status, r.decision.reason)
                 for r in ref.graph.loops]
    view = replies[-2].view
    assert view is not None
    # inputs' replies stay small: the whole path goes only to a view (the node's path timer)
    assert any(r.loops for r in odom) or any(r.loops for r in replies if r.kind == "candidates")
    assert all(r.view is None for r in replies if r.kind in ("odom", "candidates"))
    assert [(r.keyframe, r.candidate.db_index, r.status, r.decision.reason)
            for r in view.loops] == decisions
    # the drive really localized, accepted true loops and refused the false ones
    statuses = {r.candidate.db_index % 25 == 0: set() for r in ref.graph.loops}
    for r in ref.graph.loops:
        statuses[r.candidate.db_index % 25 == 0].add(r.status)
    assert replies[-4].state == "localized"  # the stream's end, before relocalize
    assert replies[-3].state == ref.graph.state  # relocalize bootstraps again in its request
    assert LoopStatus.ACCEPTED in statuses[False] and LoopStatus.ACCEPTED not in statuses[True]
    np.testing.assert_allclose(view.poses, ref.corrected_keyframes(), atol=1e-9)
    np.testing.assert_array_equal(view.stamps, ref.graph.stamps)
    np.testing.assert_allclose(replies[-3].map_to_odom, ref.map_to_odom, atol=1e-9)
    # the latest covariance is the graph's marginal, as the node publishes it
    _, pose, cov = ref.latest()
    last = next(r.latest for r in reversed(replies) if r.latest is not None)
    np.testing.assert_allclose(last[1], pose, atol=1e-9)
    np.testing.assert_allclose(last[2], cov, rtol=1e-6, atol=1e-12)
    assert replies[-1].message.startswith(f"saved {len(ref.graph)} keyframes")
    saved = OnlinePoseGraph.load(path)
    np.testing.assert_allclose(saved.poses(), ref.corrected_keyframes(), atol=1e-3)  # re-solved


def test_the_worker_runs_below_the_nodes_priority(worker: SolverProcess) -> None:
    """``nodes.solver_nice`` (10) above the parent's niceness, so a batch solve yields the
    CPU to the nodes' hot path."""
    import os

    own = os.getpriority(os.PRIO_PROCESS, 0)
    assert os.getpriority(os.PRIO_PROCESS, worker.process.pid) == min(own + 10, 19)
    assert _cfg().nodes.solver_nice == 10


def test_inline_solver_gives_the_same_replies(worker: SolverProcess) -> None:
    """``nodes.pose_graph_solver: inline`` serves the very same code in this process."""
    reqs = _stream(laps=1)[:200]
    a = _run(InlineSolver(_cfg()), [*reqs, Request("reset"), *reqs[100:], Request("view")])
    b = _run(worker, [*reqs, Request("reset"), *reqs[100:], Request("view")])
    assert [(r.kind, r.keyframe, r.state, r.keyframes) for r in a] == \
        [(r.kind, r.keyframe, r.state, r.keyframes) for r in b]
    np.testing.assert_allclose(np.stack([r.map_to_odom for r in a]),
                               np.stack([r.map_to_odom for r in b]), atol=1e-9)


def test_errors_come_back_as_errors(worker: SolverProcess, tmp_path: Path) -> None:
    """A refused input comes back with its class and reason (the node counts it as before);
    a request the core fails on is an internal error with its traceback, and the worker
    goes on serving."""
    pose = yaw_matrix(0.0, (0.0, 0.0, 0.0))
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a graph")
    replies = _run(worker, [Request("odom", 500 * S, pose), Request("odom", 400 * S, pose),
                            Request("odom", 600 * S), Request("load", path=str(bad)),
                            Request("frobnicate"), Request("odom", 501 * S, pose)])
    ok, back, broken, load, unknown, after = replies
    assert ok.error is None and after.error is None and after.keyframes == 1
    assert back.error is not None and back.error.reason == "stamp_backwards"
    exc = back.error.exception()
    assert isinstance(exc, StampError) and exc.reason == "stamp_backwards"
    assert str(exc) == back.error.message and "400.000000" in str(exc)
    assert broken.error is not None and broken.error.internal
    assert "without a pose" in broken.error.message and "Traceback" in broken.error.trace
    assert load.error is not None and not load.error.internal
    with pytest.raises(GraphStateError, match=str(bad)):
        raise load.error.exception()
    assert unknown.error is not None and "frobnicate" in unknown.error.message


def test_corrupt_graph_file_stops_the_start(tmp_path: Path) -> None:
    path = tmp_path / "graph.npz"
    path.write_bytes(b"not a graph")
    with pytest.raises(GraphStateError, match=str(path)):
        SolverProcess(_cfg(), str(path))


def _gone(pid: int, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        # a zombie (exited, not yet reaped by init) is gone as well
        stat = Path(f"/proc/{pid}/stat")
        if stat.exists() and stat.read_text().split(")")[-1].split()[0] == "Z":
            return True
        time.sleep(0.1)
    return False


def test_worker_does_not_outlive_its_parent() -> None:
    """A parent killed (SIGKILL: no clean-up runs, the worker is not closed): the worker
    notices (its pipe closed, a new parent) and exits."""
    script = textwrap.dedent("""
        import os, signal, sys
        from lc2_core.config import Config
        from lc2_core.solver_worker import SolverProcess

        if __name__ == "__main__":
            proc = SolverProcess(Config())
            print(proc.pid, flush=True)
            sys.stdin.readline()
            os.kill(os.getpid(), signal.SIGKILL)
    """)
    parent = subprocess.Popen([sys.executable, "-c", script], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True, cwd=ROOT,
                              env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        assert parent.stdout is not None and parent.stdin is not None
        pid = int(parent.stdout.readline())
        os.kill(pid, 0)  # the worker runs
        parent.stdin.write("\n")
        parent.stdin.flush()
        parent.wait(30)
        assert _gone(pid, 30.0), f"worker {pid} outlived its parent"
    finally:
        if parent.poll() is None:
            parent.kill()


def test_a_long_path_is_sent_evenly_thinned() -> None:
    """nodes.path_max_poses: a view of more keyframes holds that many, evenly spaced with the
    first and latest, and every loop keeps its own keyframe's corrected position."""
    cfg = config_from_dict({"pose_graph": {"online_min_span_m": 30.0, "consistency_gate": False},
                            "nodes": {"path_max_poses": 20}})
    solver = InlineSolver(cfg)
    replies = _run(solver, [*_stream(), Request("view")])
    view = replies[-1].view
    assert view is not None
    full = solver.stage.corrected_keyframes()
    assert len(full) > 100 and len(view.poses) == 20
    np.testing.assert_allclose(view.poses[[0, -1]], full[[0, -1]], atol=1e-12)
    gaps = np.diff([int(np.argmin(np.abs(solver.stage.graph.stamps - t))) for t in view.stamps])
    step = (len(full) - 1) / 19
    assert step - 1 <= gaps.min() and gaps.max() <= step + 1
    assert len(view.loops) == len(view.loop_xyz) > 20
    np.testing.assert_allclose(view.loop_xyz,
                               full[[r.keyframe for r in view.loops], :3, 3], atol=1e-12)

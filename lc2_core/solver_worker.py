"""The pose-graph node's core in a child process, so a long GTSAM solve cannot stall the nodes.

GTSAM holds the GIL for a whole solve (a 3.8 s Levenberg-Marquardt solve of 3000 poses let a
1 ms timer of the same process tick once), so a bootstrap, a batch re-solve or a
relocalization run by the pose-graph node stalls every node of its process and delays the
corrected odometry. :class:`SolverProcess` runs the node's :class:`~lc2_core.pipeline.
PoseGraphStage` in a child process started with the ``spawn`` method (a process running ROS
threads is never forked) and feeds it the node's inputs, strictly in arrival order, over a
:func:`multiprocessing.Pipe` (pickled messages on an internal channel between our own
processes; no file is unpickled). :class:`InlineSolver` runs the very same code in the
caller's process (``nodes.pose_graph_solver: inline``, and ``lc2 offline``'s way).

Both take :class:`Request` objects (odometry samples, candidate lists, initial poses, reset,
relocalize, load a graph file, save to a file, a view of the keyframes) and give one
:class:`Reply` per request, in order, with everything the node publishes: the new
``map -> odom``, keyframe index, loop results, initial-pose decision, localization state,
the latest keyframe's pose and covariance, failures (class, reason, message: the node counts
drops exactly as with the stage in-process), notices and, when asked or after loops or a
localization event, a :class:`GraphView` of the corrected keyframes and loops.

Work that a request called for and the graph deferred (a bootstrap, a re-solve, a
scheduled re-check: :meth:`~lc2_core.pipeline.PoseGraphStage.resolve`, which also says why
not after odometry) runs right after that request's reply has been sent, so the query is
answered without waiting for it; its result follows unasked, as a reply of kind
``resolve`` and seq 0. :class:`InlineSolver` does the same, so both make the same decisions
and answer the same, whatever the load.

Life of the child: it loads the graph (``nodes.graph_path``) and answers request 0 with its
state or the load error; it exits when it is told to stop, when the parent closes its end of
the pipe, or when the parent dies (it checks its parent every second), so no orphan stays.
An unexpected exception while serving a request is sent back as an ``internal`` error with
its traceback and the child carries on; a child that dies is reported by
:meth:`SolverProcess.replies` / :meth:`SolverProcess.wait` as a :class:`SolverError`.
"""

from __future__ import annotations

import contextlib
import importlib
import multiprocessing as mp
import os
import signal
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lc2_core.config import Config
from lc2_core.errors import Lc2Error
from lc2_core.pipeline import LoopResult, PoseGraphStage

if TYPE_CHECKING:
    from multiprocessing.connection import Connection

    from lc2_core.posegraph.candidates import LoopCandidate
    from lc2_core.posegraph.online import LoopRecord, PriorDecision

__all__ = ["KINDS", "ErrorInfo", "GraphView", "InlineSolver", "Reply", "Request", "SolverError",
           "SolverProcess", "handle", "start_stage"]

#: What a :class:`Request` can ask (``start`` is the child's own first reply; ``cancel``
#: withdraws the queued request numbered ``stamp_ns``, answered ``cancelled``).
KINDS = ("odom", "candidates", "initial_pose", "reset", "relocalize", "load", "save", "view",
         "stop", "cancel")

#: Requests whose reply always carries a :class:`GraphView` (the node republishes all).
_VIEW_KINDS = frozenset({"initial_pose", "reset", "relocalize", "load", "view", "start"})


class SolverError(Lc2Error):
    """The pose-graph worker cannot answer: it died, did not start, or did not reply within
    the bounded wait (the message says which and what the node should expect)."""


@dataclass(frozen=True)
class ErrorInfo:
    """An exception raised while serving a request, as data (exceptions do not all pickle).

    Attributes:
        module: its class's module (e.g. ``lc2_core.errors``).
        name: its class name (e.g. ``StampError``).
        reason: its ``reason`` attribute (the drop reason the nodes count), '' when none.
        message: ``str(exc)``.
        trace: the formatted traceback of an unexpected (non-lc2) exception, else ''.
    """

    module: str
    name: str
    reason: str
    message: str
    trace: str = ""

    @classmethod
    def of(cls, exc: BaseException) -> ErrorInfo:
        """Describe ``exc`` (with its traceback when it is not an lc2 error)."""
        internal = not isinstance(exc, Lc2Error)
        return cls(type(exc).__module__, type(exc).__name__, str(getattr(exc, "reason", "") or ""),
                   str(exc), traceback.format_exc() if internal else "")

    @property
    def internal(self) -> bool:
        """Whether it was a bug (not an :class:`~lc2_core.errors.Lc2Error`)."""
        return bool(self.trace) or not self.module.startswith("lc2_core")

    def exception(self) -> Exception:
        """The lc2 error again (same class, reason and message) where it can be rebuilt,
        else a :class:`SolverError` naming the original class."""
        exc_cls: Any = None
        if self.module.startswith("lc2_core"):
            with contextlib.suppress(ImportError, AttributeError):
                exc_cls = getattr(importlib.import_module(self.module), self.name)
        if isinstance(exc_cls, type) and issubclass(exc_cls, Lc2Error):
            for args in ([(self.reason, self.message)] if self.reason else []) + [(self.message,)]:
                try:
                    exc = exc_cls(*args)
                except TypeError:
                    continue
                if self.reason:
                    exc.reason = self.reason  # type: ignore[attr-defined]
                return exc
        return SolverError(f"pose-graph worker: {self.name}: {self.message}")


@dataclass(frozen=True)
class Request:
    """One input of the pose-graph core, in the order the node received it.

    Attributes:
        kind: one of :data:`KINDS`.
        stamp_ns: the stamp of an ``odom`` / ``candidates`` / ``initial_pose`` input.
        pose: (4, 4) ``T_odom_base`` (odom) or ``T_map_base`` (initial_pose).
        cov: (6, 6) ROS covariance of an initial pose.
        candidates: the loop candidates of one retrieval message.
        path: the graph file of ``load`` / ``save``.
    """

    kind: str
    stamp_ns: int = 0
    pose: np.ndarray | None = None
    cov: np.ndarray | None = None
    candidates: list[LoopCandidate] = field(default_factory=list)
    path: str = ""


@dataclass(frozen=True)
class GraphView:
    """The corrected keyframes and the loops, for ``lc2/path`` and ``lc2/loops``.

    Attributes:
        stamps: (N,) stamps of the keyframes in the view, seconds.
        poses: (N, 4, 4) their corrected poses ``T_map_base``: every keyframe, or at most
            ``nodes.path_max_poses`` of them evenly spaced (the first and latest always).
        loops: every loop record (copies in the parent, as the child sends them).
        loop_xyz: (L, 3) the corrected position of each loop's keyframe.
    """

    stamps: np.ndarray
    poses: np.ndarray
    loops: list[LoopRecord]
    loop_xyz: np.ndarray


@dataclass(frozen=True)
class Reply:
    """What one request did: everything the node publishes for it.

    Attributes:
        seq: the request's number (0: the child's start, or the deferred work it ran after
            a request's reply, kind ``resolve``).
        kind: the request's kind (``start`` for request 0).
        error: what the request raised (nothing changed), else None.
        stamp_ns: the odometry stamp (odom), else -1.
        keyframe: index of the keyframe the input made, or -1.
        loops: the loop results of the input (candidates; odom: held messages it released).
        failed: held inputs that failed while serving this one (counted drops).
        notice: a warning for the log (odometry re-anchored), else ''.
        prior: the decision on an initial pose (initial_pose, or odom that was its first
            keyframe), else None.
        map_to_odom: (4, 4) ``T_map_odom`` after the request.
        state: the localization state after it.
        keyframes: how many keyframes the graph holds.
        last_stamp_ns: the last keyframe's stamp (ns), -1 with none (the odometry gate of a
            loaded graph accepts only later odometry).
        latest: (stamp ns, pose, ROS 6 x 6 covariance) of the latest keyframe when the graph
            changed (a keyframe, loops, a localization request) and holds keyframes, else None.
        view: the keyframes and loops, when asked or after loops / localization requests.
        message: what ``save`` / ``reset`` / ``relocalize`` / ``load`` / ``start`` did.
    """

    seq: int
    kind: str
    error: ErrorInfo | None = None
    stamp_ns: int = -1
    keyframe: int = -1
    loops: list[LoopResult] = field(default_factory=list)
    failed: list[ErrorInfo] = field(default_factory=list)
    notice: str = ""
    prior: PriorDecision | None = None
    map_to_odom: np.ndarray = field(default_factory=lambda: np.eye(4))
    state: str = ""
    keyframes: int = 0
    last_stamp_ns: int = -1
    latest: tuple[int, np.ndarray, np.ndarray] | None = None
    view: GraphView | None = None
    message: str = ""


def start_stage(cfg: Config, path: str) -> tuple[PoseGraphStage, str]:
    """The stage of the node: the graph at ``path`` resumed when a file is there.

    Returns:
        The stage and a line for the log ('' when nothing was resumed).

    Raises:
        GraphStateError: a file that is not a usable graph (it names the problem).
    """
    from lc2_core.posegraph.online import OnlinePoseGraph, count_loops

    if not path or not Path(path).exists():
        return PoseGraphStage(cfg), ""
    graph = OnlinePoseGraph.load(path, cfg.pose_graph)
    return PoseGraphStage(cfg, graph), (f"resumed graph {path}: {len(graph)} keyframes, "
                                        f"{count_loops(graph.loops).accepted} accepted loops")


def _view(stage: PoseGraphStage, max_poses: int) -> GraphView:
    graph = stage.graph
    stamps, poses, loops = np.asarray(graph.stamps, dtype=np.float64), \
        stage.corrected_keyframes(), list(graph.loops)
    loop_xyz = poses[[r.keyframe for r in loops], :3, 3].reshape(-1, 3)
    if 0 < max_poses < len(poses):  # a long drive: a path cheap to send and to build
        keep = np.unique(np.linspace(0, len(poses) - 1, max_poses).round().astype(np.int64))
        stamps, poses = stamps[keep], poses[keep]
    return GraphView(stamps.copy(), poses, loops, loop_xyz)


def handle(stage: PoseGraphStage, seq: int, req: Request, max_poses: int = 0) -> Reply:
    """Serve one request on ``stage`` (the child's loop and :class:`InlineSolver` both call
    this: the same code on the same input order gives the same decisions). A view holds at
    most ``max_poses`` keyframes (0: all; see :class:`GraphView`).

    An :class:`~lc2_core.errors.Lc2Error` (and, for the caller to report, any other
    exception) raised by the stage is returned in :attr:`Reply.error`.
    """
    from lc2_core.posegraph.online import OnlinePoseGraph, count_loops

    out: dict[str, Any] = {}
    changed = req.kind in ("initial_pose", "reset", "relocalize", "load")
    try:
        if req.kind == "odom":
            if req.pose is None:
                raise ValueError("an odom request without a pose")
            res = stage.on_odom(req.stamp_ns, req.pose)
            out.update(stamp_ns=res.stamp_ns, keyframe=res.keyframe, loops=res.loops,
                       failed=[ErrorInfo.of(e) for e in res.failed], notice=res.notice,
                       prior=res.prior)
            changed = res.keyframe >= 0 or bool(res.loops) or res.prior is not None
            if res.prior is not None:
                out["view"] = True
        elif req.kind == "candidates":
            loop = stage.on_candidates(req.stamp_ns, req.candidates)
            if loop is not None:
                out["loops"] = [loop]
                changed = True
        elif req.kind == "initial_pose":
            if req.pose is None or req.cov is None:
                raise ValueError("an initial_pose request without a pose or covariance")
            out["prior"] = stage.on_initial_pose(req.stamp_ns, req.pose, req.cov)
        elif req.kind == "reset":
            n = len(stage.graph)
            stage.reset()
            out["message"] = f"reset: {n} keyframes dropped"
        elif req.kind == "relocalize":
            stage.relocalize()
            out["message"] = f"relocalize: state {stage.graph.state}"
        elif req.kind == "load":
            graph = OnlinePoseGraph.load(req.path, stage.graph.cfg)
            stage.replace_graph(graph)
            out["message"] = (f"loaded graph {req.path}: {len(graph)} keyframes, "
                              f"{count_loops(graph.loops).accepted} accepted loops")
        elif req.kind == "save":
            # due work first (the save would run it): the reply then carries its solution
            changed = stage.resolve("save")
            stage.graph.save(req.path)
            out["message"] = (f"saved {len(stage.graph)} keyframes and "
                              f"{len(stage.graph.loops)} loops to {req.path}")
        elif req.kind != "view":
            raise ValueError(f"unknown request kind {req.kind!r}")
    except Exception as exc:  # reported: the caller counts or raises it
        return _reply(stage, seq, req.kind, False, False, error=ErrorInfo.of(exc))
    view = bool(out.pop("view", False)) or req.kind in _VIEW_KINDS
    return _reply(stage, seq, req.kind, changed, view, max_poses, **out)


def _reply(stage: PoseGraphStage, seq: int, kind: str, changed: bool, view: bool,
           max_poses: int = 0, **fields: Any) -> Reply:
    graph = stage.graph
    n = len(graph)
    latest = stage.latest() if changed and n else None
    return Reply(seq, kind, map_to_odom=stage.map_to_odom.copy(), state=str(graph.state),
                 keyframes=n, last_stamp_ns=round(graph.stamps[-1] * 1e9) if n else -1,
                 latest=latest, view=_view(stage, max_poses) if view else None, **fields)


class InlineSolver:
    """The core in the caller's process: each request is served at once (``submit``)."""

    synchronous = True

    def __init__(self, cfg: Config, path: str = "") -> None:
        self.stage, self.message = start_stage(cfg, path)
        self._max_poses = cfg.nodes.path_max_poses
        self._seq = 0
        self._out: deque[Reply] = deque()
        #: the start reply (request 0), as :attr:`SolverProcess.first`
        self.first = _reply(self.stage, 0, "start", True, True, self._max_poses,
                            message=self.message)

    def submit(self, req: Request) -> int:
        """Serve ``req`` now; returns its number (its reply waits in :meth:`replies`)."""
        self._seq += 1
        self._out.append(handle(self.stage, self._seq, req, self._max_poses))
        settled = _settle(self.stage, req.kind, self._max_poses)  # as the child does
        if settled is not None:
            self._out.append(settled)
        return self._seq

    def replies(self) -> list[Reply]:
        """The replies not taken yet, in order."""
        out = list(self._out)
        self._out.clear()
        return out

    def wait(self, seq: int, timeout_s: float) -> None:
        """Nothing to wait for: every request is served in :meth:`submit`."""

    def cancel(self, seq: int) -> None:
        """Nothing to withdraw: every request is served in :meth:`submit`."""

    @property
    def alive(self) -> bool:
        """Always."""
        return True

    def close(self, timeout_s: float = 0.0) -> None:
        """Nothing to stop."""


def _serve(cfg: Config, path: str, requests: Connection, replies: Connection,
           parent: int) -> None:
    """The child's loop (module level, so ``spawn`` can import it). Ctrl-C and SIGTERM of
    the process group are the parent's to handle: the child stops when the parent closes it
    (after saving the graph through it) or dies."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    # below the nodes: a batch re-solve (GTSAM's threads on every core) must not take the
    # CPU the odometry answers and the retrieval chain need
    os.nice(cfg.nodes.solver_nice)
    try:
        stage, message = start_stage(cfg, path)
    except Exception as exc:
        replies.send(Reply(0, "start", error=ErrorInfo.of(exc)))
        return
    max_poses = cfg.nodes.path_max_poses
    replies.send(_reply(stage, 0, "start", True, True, max_poses, message=message))
    queue: deque[tuple[int, Request]] = deque()
    while True:
        try:
            if not queue and not requests.poll(1.0):
                if os.getppid() != parent:  # the parent died: we were re-parented
                    return
                continue
            while requests.poll(0):  # read ahead: a cancel withdraws a request not started
                seq, req = requests.recv()
                if req.kind != "cancel":
                    queue.append((seq, req))
                    continue
                for item in list(queue):
                    if item[0] == req.stamp_ns:
                        queue.remove(item)
                        replies.send(Reply(item[0], "cancelled"))
        except (EOFError, OSError):  # the parent closed its end or died
            return
        if not queue:
            continue
        seq, req = queue.popleft()
        if req.kind == "stop":
            replies.send(Reply(seq, "stop"))
            return
        try:
            reply = handle(stage, seq, req, max_poses)
        except Exception as exc:  # a bug while building the reply: report it, carry on
            reply = Reply(seq, req.kind, error=ErrorInfo.of(exc))
        try:
            replies.send(reply)
            settled = _settle(stage, req.kind, max_poses)  # after the reply: not in its way
            if settled is not None:
                replies.send(settled)
        except (BrokenPipeError, OSError):
            return


def _settle(stage: PoseGraphStage, kind: str, max_poses: int) -> Reply | None:
    """After the reply to a request of ``kind``: the graph's deferred work
    (:meth:`PoseGraphStage.resolve`); its reply (seq 0, kind ``resolve``) carries the new
    solution or what it raised, None when nothing ran."""
    try:
        if not stage.resolve(kind):
            return None
    except Exception as exc:
        return Reply(0, "resolve", error=ErrorInfo.of(exc))
    return _reply(stage, 0, "resolve", True, False, max_poses)


class SolverProcess:
    """The core in a child process (see the module): requests go in order, replies come back
    asynchronously.

    Args:
        cfg: the node's config (``keyframe``, ``pose_graph``, ``nodes`` ...).
        path: the graph file to resume ('' or a missing file: a new graph).
        on_reply: called (from a reader thread) after each reply arrives, e.g. to wake an
            executor; it must not block.
        start_timeout_s: how long :meth:`start` waits for the child's first reply.

    Raises:
        GraphStateError: the graph file is not usable (raised by :meth:`start`, as in-process).
        SolverError: the child did not start within ``start_timeout_s``.
    """

    synchronous = False

    def __init__(self, cfg: Config, path: str = "", on_reply: Callable[[], None] | None = None,
                 start_timeout_s: float = 60.0) -> None:
        ctx = mp.get_context("spawn")  # never fork: the parent may run ROS threads
        req_r, self._req = ctx.Pipe(duplex=False)
        self._rep, rep_w = ctx.Pipe(duplex=False)
        self.process = ctx.Process(target=_serve, args=(cfg, path, req_r, rep_w, os.getpid()),
                                   name="lc2-pose-graph-worker", daemon=True)
        self._on_reply = on_reply
        self._cond = threading.Condition()
        self._inbox: deque[Reply] = deque()
        self._got = -1  # the highest seq received
        self._seq = 0
        self._dead: str = ""
        self._outbox: deque[tuple[int, Request] | None] = deque()
        self._send_cond = threading.Condition()
        self.process.start()
        req_r.close()  # only the child holds these ends now: its exit gives us EOF
        rep_w.close()
        self._reader = threading.Thread(target=self._read, name="lc2-solver-reader",
                                        daemon=True)
        self._writer = threading.Thread(target=self._write, name="lc2-solver-writer",
                                        daemon=True)
        self._reader.start()
        self._writer.start()
        first = self._wait_first(start_timeout_s)
        if first.error is not None:
            self.close()
            raise first.error.exception()
        self.message = first.message
        self.first = first

    @property
    def pid(self) -> int | None:
        """The child's process id."""
        return self.process.pid

    @property
    def alive(self) -> bool:
        """Whether the child still serves requests."""
        return not self._dead

    @property
    def death(self) -> str:
        """Why the child is gone ('' while it lives)."""
        return self._dead

    def _wait_first(self, timeout_s: float) -> Reply:
        end = time.monotonic() + timeout_s
        with self._cond:
            while not self._inbox and not self._dead and time.monotonic() < end:
                self._cond.wait(min(0.1, max(0.0, end - time.monotonic())))
            first = self._inbox.popleft() if self._inbox else None
            why = self._dead or f"no answer within {timeout_s:g} s"
        if first is None:
            self.close()
            raise SolverError(f"the pose-graph worker did not start: {why}")
        return first

    def _read(self) -> None:
        while True:
            try:
                reply = self._rep.recv()
            except (EOFError, OSError):
                self.process.join(5.0)
                code = self.process.exitcode
                with self._cond:
                    if not self._dead:
                        self._dead = (f"the pose-graph worker (pid {self.process.pid}) exited "
                                      f"with code {code}" if code is not None else
                                      f"the pose-graph worker (pid {self.process.pid}) closed "
                                      "its pipe")
                    self._cond.notify_all()
                break
            with self._cond:
                self._inbox.append(reply)
                self._got = max(self._got, reply.seq)
                self._cond.notify_all()
            if self._on_reply is not None:
                self._on_reply()
        if self._on_reply is not None:
            self._on_reply()

    def _write(self) -> None:
        while True:
            with self._send_cond:
                while not self._outbox:
                    self._send_cond.wait()
                item = self._outbox.popleft()
            if item is None:
                return
            try:
                self._req.send(item)
            except (BrokenPipeError, OSError):
                return  # the reader reports the death

    def submit(self, req: Request) -> int:
        """Queue ``req`` (never blocks); returns its number.

        Raises:
            SolverError: the child is gone (:attr:`death` says why).
        """
        if self._dead:
            raise SolverError(self._dead)
        self._seq += 1
        with self._send_cond:
            self._outbox.append((self._seq, req))
            self._send_cond.notify()
        return self._seq

    def cancel(self, seq: int) -> None:
        """Withdraw request ``seq`` if the child has not started it (it replies
        ``cancelled``); one it started or served stays done."""
        if self._dead:
            return
        with self._send_cond:
            self._outbox.append((0, Request("cancel", stamp_ns=seq)))
            self._send_cond.notify()

    @property
    def pending(self) -> int:
        """Requests sent and not answered yet."""
        return self._seq - self._got if self._got >= 0 else self._seq

    def replies(self) -> list[Reply]:
        """The replies received and not taken yet, in order (never blocks)."""
        with self._cond:
            out = list(self._inbox)
            self._inbox.clear()
        return out

    def wait(self, seq: int, timeout_s: float) -> None:
        """Wait until the reply to request ``seq`` has arrived (take it with :meth:`replies`).

        Raises:
            SolverError: no reply within ``timeout_s`` (the request stays queued and is
                served later) or the child died.
        """
        end = time.monotonic() + timeout_s
        with self._cond:
            while self._got < seq:
                if self._dead:
                    raise SolverError(self._dead)
                left = end - time.monotonic()
                if left <= 0:
                    raise SolverError(f"the pose-graph worker did not answer within "
                                      f"{timeout_s:g} s ({self.pending} requests queued, e.g. "
                                      "a long solve); the request stays queued and is served "
                                      "in order")
                self._cond.wait(min(left, 0.5))

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the child (after the requests queued before) and wait up to ``timeout_s``;
        terminate it if it does not exit by then."""
        if self.process.pid is None:
            return
        with self._send_cond:
            self._outbox.append((self._seq + 1, Request("stop")))
            self._outbox.append(None)
            self._send_cond.notify()
        self.process.join(timeout_s)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(2.0)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(2.0)
        with self._cond:
            if not self._dead:
                self._dead = "the pose-graph worker was stopped"
            self._cond.notify_all()
        self._writer.join(1.0)
        self._reader.join(1.0)
        with contextlib.suppress(OSError):
            self._req.close()
        with contextlib.suppress(OSError):
            self._rep.close()

"""Reading and checking a saved online pose-graph state (``graph.npz``).

:meth:`lc2_core.posegraph.online.OnlinePoseGraph.load` resumes a graph from this file, and
the file may have been truncated by a full disk, bit-flipped on a flash card or edited by
hand. Everything in it is checked before any of it reaches GTSAM: the arrays' presence,
types, shapes and lengths, finite rigid poses, strictly increasing keyframe stamps, known
loop statuses, loop keyframes in range and at their own stamps, and the saved configuration
(the bounds a config file has). A problem is one :class:`GraphStateError` whose message
starts with the file and says what is wrong; nothing is unpickled.
"""

from __future__ import annotations

import json
import math
import zipfile
from collections.abc import Collection
from pathlib import Path
from typing import Any

import numpy as np

from lc2_core.config import PoseGraphConfig, config_from_dict
from lc2_core.errors import ConfigError
from lc2_core.posegraph.errors import GraphStateError

__all__ = ["KEYFRAME_ARRAYS", "LOOP_ARRAYS", "SCHEDULE_FIELDS", "check_state", "read_state",
           "saved_config", "saved_merge", "saved_schedule"]

#: The online schedule's counters, in the order :func:`saved_schedule` returns them.
SCHEDULE_FIELDS = ("recheck_cursor", "reject_streak", "solved_with", "accepted_since")

#: Per-keyframe arrays: name -> (dtype kinds accepted, shape of one entry).
KEYFRAME_ARRAYS: dict[str, tuple[str, tuple[int, ...]]] = {
    "stamps": ("fiu", ()), "odom": ("fiu", (4, 4)), "estimate": ("fiu", (4, 4)),
}
#: Per-loop arrays, as :data:`KEYFRAME_ARRAYS`.
LOOP_ARRAYS: dict[str, tuple[str, tuple[int, ...]]] = {
    "loop_stamp": ("fiu", ()), "loop_keyframe": ("iu", ()), "loop_db": ("iu", ()),
    "loop_xyz": ("fiu", (3,)), "loop_yaw": ("fiu", ()), "loop_distance": ("fiu", ()),
    "loop_rank": ("iu", ()), "loop_status": ("iu", ()),
}
#: Largest deviation of a saved rotation block from orthonormal (odometry is stored as
#: received, from unit quaternions; the estimate comes from GTSAM).
_RIGID_TOL = 1e-3
_KINDS = {"iu": "integers", "fiu": "numbers"}


def read_state(path: str | Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The JSON metadata and the arrays of a state file (``allow_pickle=False``).

    Raises:
        GraphStateError: the file cannot be read, is no ``.npz`` (truncated, bit-flipped,
            empty) or its metadata is not a JSON object.
    """
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(bytes(arrays.pop("meta")).decode())
    except KeyError:
        raise GraphStateError(f"{path}: not a graph state (no 'meta' array)") from None
    except OSError as exc:
        raise GraphStateError(f"{path}: cannot read graph state: "
                              f"{exc.strerror or exc}") from exc
    except (ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise GraphStateError(f"{path}: corrupt graph state ({type(exc).__name__}: "
                              f"{str(exc).splitlines()[0] if str(exc) else 'no detail'})"
                              ) from exc
    if not isinstance(meta, dict):
        raise GraphStateError(f"{path}: metadata is not a JSON object")
    return meta, arrays


def saved_config(path: str | Path, meta: dict[str, Any]) -> PoseGraphConfig:
    """The ``pose_graph`` section saved with the state, checked as a config file's is.

    Raises:
        GraphStateError: missing, an unknown key, a wrong type or an out-of-range value.
    """
    try:
        return config_from_dict({"pose_graph": meta["config"]}).pose_graph
    except KeyError:
        raise GraphStateError(f"{path}: metadata key 'config' missing") from None
    except ConfigError as exc:
        raise GraphStateError(f"{path}: saved config: {exc}") from exc


def _array(path: str | Path, arrays: dict[str, np.ndarray], name: str,
           spec: tuple[str, tuple[int, ...]]) -> np.ndarray:
    """One array, checked for presence, element type and entry shape."""
    kinds, entry = spec
    if name not in arrays:
        raise GraphStateError(f"{path}: array '{name}' missing")
    a = arrays[name]
    if a.dtype.kind not in kinds:
        raise GraphStateError(f"{path}: {name}: expected {_KINDS[kinds]}, got {a.dtype}")
    if a.ndim != 1 + len(entry) or a.shape[1:] != entry:
        want = ", ".join(["N", *map(str, entry)])
        raise GraphStateError(f"{path}: {name}: shape {a.shape}, expected ({want})")
    return a


def _same_length(path: str | Path, arrays: dict[str, np.ndarray], what: str, n: int) -> None:
    for name, a in arrays.items():
        if len(a) != n:
            raise GraphStateError(f"{path}: {name}: {len(a)} entries, {what} {n}")


def _finite(path: str | Path, name: str, a: np.ndarray) -> None:
    bad = ~np.isfinite(a.reshape(len(a), int(np.prod(a.shape[1:])))).all(axis=1)  # 0 rows ok
    if np.any(bad):
        raise GraphStateError(f"{path}: {name}: non-finite value (entry {int(np.argmax(bad))})")


def _check_decision(path: str | Path, i: int, d: dict[str, Any]) -> None:
    """Loop ``i``'s saved decision (``LoopDecision.to_dict``): ``accepted`` a bool,
    ``reason`` a string, the other values numbers or None (NaN), a street heading finite.
    Unknown keys are left to ``LoopDecision`` itself."""
    numbers = all(v is None or (isinstance(v, int | float) and not isinstance(v, bool))
                  for k, v in d.items() if k not in ("accepted", "reason"))
    street = d.get("street_yaw", 0.0)
    if not (type(d.get("accepted")) is bool and isinstance(d.get("reason"), str) and numbers
            and street is not None and math.isfinite(street)):
        raise GraphStateError(f"{path}: loop {i}: {d!r} is not a saved loop decision")


def _rigid(path: str | Path, name: str, poses: np.ndarray) -> None:
    """Finite 4 x 4 rigid transforms (orthonormal right-handed rotation, last row 0 0 0 1)."""
    _finite(path, name, poses)
    rot = poses[:, :3, :3]
    err = np.abs(np.swapaxes(rot, 1, 2) @ rot - np.eye(3)).max(axis=(1, 2))
    bottom = np.abs(poses[:, 3] - [0.0, 0.0, 0.0, 1.0]).max(axis=1)
    bad = (err > _RIGID_TOL) | (bottom > _RIGID_TOL) | (np.linalg.det(rot) <= 0)
    if np.any(bad):
        raise GraphStateError(f"{path}: {name}: pose {int(np.argmax(bad))} is not a rigid "
                              "transform")


def check_state(path: str | Path, meta: dict[str, Any], arrays: dict[str, np.ndarray],
                statuses: Collection[int]) -> dict[str, np.ndarray]:
    """Check a state's content; returns the arrays as float64 / int64.

    Args:
        statuses: the loop status values the graph knows.

    Raises:
        GraphStateError: the first problem found, naming the file, the array and the entry.
    """
    kf = {k: _array(path, arrays, k, s) for k, s in KEYFRAME_ARRAYS.items()}
    loops = {k: _array(path, arrays, k, s) for k, s in LOOP_ARRAYS.items()}
    n = len(kf["stamps"])
    _same_length(path, kf, "the keyframe stamps", n)
    m = len(loops["loop_stamp"])
    _same_length(path, loops, "the other loop arrays", m)
    out = {k: a.astype(np.float64) for k, a in kf.items()}
    out.update({k: a.astype(np.float64 if s[0] == "fiu" else np.int64)
                for (k, a), s in zip(loops.items(), LOOP_ARRAYS.values(), strict=True)})
    anchor = np.asarray(arrays.get("anchor", np.zeros(0)), dtype=np.float64)
    if anchor.shape != (4, 4):
        raise GraphStateError(f"{path}: anchor: shape {anchor.shape}, expected (4, 4)")
    _rigid(path, "anchor", anchor[None])
    out["anchor"] = anchor
    _finite(path, "stamps", out["stamps"])
    steps = np.diff(out["stamps"])
    if np.any(steps <= 0):
        raise GraphStateError(f"{path}: stamps: not increasing at keyframe "
                              f"{int(np.argmax(steps <= 0)) + 1}")
    _rigid(path, "odom", out["odom"])
    _rigid(path, "estimate", out["estimate"])
    _check_loops(path, meta, out, n, statuses)
    return out


def _check_loops(path: str | Path, meta: dict[str, Any], a: dict[str, np.ndarray], n: int,
                 statuses: Collection[int]) -> None:
    """The loop arrays (already of one length) against the keyframes and the metadata."""
    m = len(a["loop_stamp"])
    decisions = meta.get("decisions")
    if not isinstance(decisions, list) or not all(isinstance(d, dict) for d in decisions):
        raise GraphStateError(f"{path}: metadata 'decisions' missing or not a list of objects")
    if len(decisions) != m:
        raise GraphStateError(f"{path}: {len(decisions)} loop decisions for {m} loops")
    for i, d in enumerate(decisions):
        _check_decision(path, i, d)
    for name in ("loop_stamp", "loop_xyz"):
        _finite(path, name, a[name])
    for name in ("loop_yaw", "loop_distance"):  # NaN means unknown
        if np.any(np.isinf(a[name])):
            raise GraphStateError(f"{path}: {name}: infinite value")
    for name in ("loop_db", "loop_rank"):
        if np.any(a[name] < 0):
            raise GraphStateError(f"{path}: {name}: negative value")
    unknown = sorted(set(a["loop_status"].tolist()) - set(statuses))
    if unknown:
        raise GraphStateError(f"{path}: loop_status: unknown value {unknown[0]} (known: "
                              f"{', '.join(map(str, sorted(statuses)))})")
    kf = a["loop_keyframe"]
    outside = (kf < 0) | (kf >= n)
    if np.any(outside):
        raise GraphStateError(f"{path}: loop_keyframe: {int(kf[np.argmax(outside)])} is out "
                              f"of range (the graph has {n} keyframes)")
    tol = meta.get("stamp_tolerance_s")
    if isinstance(tol, bool) or not isinstance(tol, int | float) or not (
            math.isfinite(tol) and tol >= 0):
        raise GraphStateError(f"{path}: metadata 'stamp_tolerance_s' missing or not a "
                              "non-negative number")
    if m:
        off = np.abs(a["loop_stamp"] - a["stamps"][kf]) > tol + 1e-9
        if np.any(off):
            i = int(np.argmax(off))
            raise GraphStateError(f"{path}: loop {i}: stamp {a['loop_stamp'][i]:.6f} is not the "
                                  f"stamp of its keyframe {int(kf[i])} "
                                  f"({a['stamps'][kf[i]]:.6f})")


def saved_merge(path: str | Path, saved: object, keyframes: int
                ) -> tuple[int, np.ndarray, np.ndarray]:
    """The ``merged`` entry of a state file's metadata (a graph whose oldest keyframes left
    iSAM2): how many keyframes are merged, and the prior they left on the next one (pose and
    6 x 6 GTSAM tangent covariance), checked.

    Raises:
        GraphStateError: not an object of those fields, a count out of range (at least one
            keyframe stays), a pose that is not rigid or a covariance not positive definite.
    """
    bad = GraphStateError(f"{path}: merged: not a saved merge (keyframes, prior_pose, "
                          "prior_cov)")
    if not isinstance(saved, dict):
        raise bad
    try:
        k = saved["keyframes"]
        pose = np.array(saved["prior_pose"], dtype=np.float64).reshape(4, 4)
        cov = np.array(saved["prior_cov"], dtype=np.float64).reshape(6, 6)
    except (KeyError, TypeError, ValueError):
        raise bad from None
    if type(k) is not int or not 0 < k < keyframes:
        raise GraphStateError(f"{path}: merged: {k!r} merged keyframes out of range "
                              f"(1 .. {keyframes - 1} for {keyframes} keyframes)")
    _rigid(path, "merged prior_pose", pose[None])
    if not (np.all(np.isfinite(cov)) and np.allclose(cov, cov.T)
            and np.all(np.linalg.eigvalsh(cov) > 0)):
        raise GraphStateError(f"{path}: merged: prior_cov is not positive definite")
    return k, pose, cov


def saved_schedule(path: str | Path, saved: object) -> tuple[int, ...]:
    """The ``schedule`` entry of a state file's metadata: the online graph's counters
    (:data:`SCHEDULE_FIELDS`: the re-check cursor, the rejection streak, the accepted loops
    at the last batch solve and since), each a non-negative integer.

    Raises:
        GraphStateError: not an object of exactly those fields, or a value that is not a
            non-negative integer.
    """
    if not isinstance(saved, dict) or set(saved) != set(SCHEDULE_FIELDS):
        raise GraphStateError(f"{path}: schedule: not a saved schedule "
                              f"({', '.join(SCHEDULE_FIELDS)})")
    values = tuple(saved[f] for f in SCHEDULE_FIELDS)
    if not all(type(v) is int and v >= 0 for v in values):
        raise GraphStateError(f"{path}: schedule: {saved} holds a value that is not a "
                              "non-negative integer")
    return values

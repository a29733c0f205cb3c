"""A saved graph state (``graph.npz``) is checked on load: a file whose content is damaged
or hand-edited is refused with one :class:`GraphStateError` naming the file and the problem
(before, NaN poses, reversed stamps or a loop status of 7 loaded silently).

Every case writes a good graph with the real :meth:`OnlinePoseGraph.save`, tampers with one
array (or the JSON metadata), saves it again as an ``.npz`` and loads it.
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lc2_core.config import PoseGraphConfig
from lc2_core.geometry import se3_inverse, yaw_matrix
from lc2_core.posegraph import GraphStateError, LoopCandidate, OnlinePoseGraph
from lc2_core.posegraph.online import LoopStatus, count_loops

CFG = PoseGraphConfig(loop_sigma=2.0, loop_inlier_radius_m=6.0, consistency_gate=False,
                      online_min_loops=3, online_min_span_m=20.0)
N = 60  # keyframes of the saved graph


def _drive() -> tuple[np.ndarray, np.ndarray]:
    """Ground truth and odometry (0.5 deg of yaw drift per metre) of an L-shaped drive."""
    gt = np.stack([yaw_matrix(0.0, (float(i), 0.0, 0.0)) if i < 30 else
                   yaw_matrix(np.pi / 2, (30.0, float(i - 30), 0.0)) for i in range(N)])
    odom = [gt[0]]
    for a, b in itertools.pairwise(gt):
        odom.append(odom[-1] @ yaw_matrix(np.radians(0.5)) @ se3_inverse(a) @ b)
    return gt, np.stack(odom)


@pytest.fixture(scope="module")
def good_state(tmp_path_factory: pytest.TempPathFactory) -> dict[str, np.ndarray]:
    """The arrays of a real saved graph: 60 keyframes, 12 loops (bootstrapped, so accepted
    loops are among them)."""
    gt, odom = _drive()
    stamps = np.arange(N) * 0.5
    og = OnlinePoseGraph(CFG)
    for i in range(N):
        og.add_keyframe(stamps[i], odom[i])
        if i % 5 == 3:
            og.add_loop(LoopCandidate(stamps[i], i, i, *gt[i, :3, 3]))
    assert og.bootstrapped and sum(r.status == LoopStatus.ACCEPTED for r in og.loops) >= 3
    path = tmp_path_factory.mktemp("state") / "graph.npz"
    og.save(path)
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _meta(arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    return json.loads(bytes(arrays["meta"]).decode())


def _with_meta(arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)


def _write(tmp_path: Path, arrays: dict[str, np.ndarray]) -> Path:
    path = tmp_path / "graph.npz"
    with path.open("wb") as fh:
        np.savez(fh, **arrays)
    return path


def test_the_untampered_state_loads(tmp_path: Path, good_state: dict[str, np.ndarray]) -> None:
    """The check refuses nothing a real save writes (the tampering below is what fails)."""
    back = OnlinePoseGraph.load(_write(tmp_path, dict(good_state)))
    assert len(back) == N and sum(r.status == LoopStatus.ACCEPTED for r in back.loops) >= 3


def test_loop_status_is_the_saved_integer(tmp_path: Path,
                                          good_state: dict[str, np.ndarray]) -> None:
    """``loop_status`` holds the LoopStatus integers (files from before the enum load the
    same); a record with a status outside the enum is refused, and count_loops counts."""
    saved = good_state["loop_status"]
    back = OnlinePoseGraph.load(_write(tmp_path, dict(good_state)))
    assert all(type(r.status) is LoopStatus for r in back.loops)
    assert [int(r.status) for r in back.loops] == saved.tolist()
    assert (LoopStatus.PENDING, LoopStatus.ACCEPTED, LoopStatus.REJECTED) == (0, 1, 2)
    counts = count_loops(back.loops)
    assert (counts.accepted, counts.rejected, counts.pending) == tuple(
        int((saved == s).sum()) for s in (1, 2, 0))
    assert counts.accepted >= 3 and sum(vars(counts).values()) == len(back.loops)
    bad = dict(good_state, loop_status=np.where(saved == 1, 3, saved))
    with pytest.raises(GraphStateError, match="loop_status"):
        OnlinePoseGraph.load(_write(tmp_path, bad))


def _nan_estimate(a: dict[str, np.ndarray]) -> None:
    a["estimate"] = a["estimate"].copy()
    a["estimate"][17, 0, 3] = np.nan


def _inf_odometry(a: dict[str, np.ndarray]) -> None:
    a["odom"] = a["odom"].copy()
    a["odom"][3, 1, 3] = np.inf


def _sheared_odometry(a: dict[str, np.ndarray]) -> None:
    a["odom"] = a["odom"].copy()
    a["odom"][5, 0, 1] += 0.5  # finite, but no rotation


def _nan_anchor(a: dict[str, np.ndarray]) -> None:
    a["anchor"] = np.full((4, 4), np.nan)


def _reversed_stamps(a: dict[str, np.ndarray]) -> None:
    a["stamps"] = a["stamps"][::-1].copy()


def _repeated_stamp(a: dict[str, np.ndarray]) -> None:
    a["stamps"] = a["stamps"].copy()
    a["stamps"][9] = a["stamps"][8]


def _status_seven(a: dict[str, np.ndarray]) -> None:
    a["loop_status"] = a["loop_status"].copy()
    a["loop_status"][2] = 7


def _loop_keyframe_out_of_range(a: dict[str, np.ndarray]) -> None:
    a["loop_keyframe"] = a["loop_keyframe"].copy()
    a["loop_keyframe"][0] = N + 40


def _loop_keyframe_negative(a: dict[str, np.ndarray]) -> None:
    a["loop_keyframe"] = a["loop_keyframe"].copy()
    a["loop_keyframe"][1] = -1


def _loop_keyframe_elsewhere(a: dict[str, np.ndarray]) -> None:
    """In range, but not the keyframe its stamp names."""
    a["loop_keyframe"] = a["loop_keyframe"].copy()
    a["loop_keyframe"][1] += 2


def _loop_keyframe_float_nan(a: dict[str, np.ndarray]) -> None:
    a["loop_keyframe"] = np.full(len(a["loop_keyframe"]), np.nan)


def _short_status(a: dict[str, np.ndarray]) -> None:
    a["loop_status"] = a["loop_status"][:-1]


def _long_status(a: dict[str, np.ndarray]) -> None:
    a["loop_status"] = np.append(a["loop_status"], 1)


def _short_odometry(a: dict[str, np.ndarray]) -> None:
    a["odom"] = a["odom"][:-3]


def _long_stamps(a: dict[str, np.ndarray]) -> None:
    a["stamps"] = np.append(a["stamps"], a["stamps"][-1] + 1.0)


def _flat_xyz(a: dict[str, np.ndarray]) -> None:
    a["loop_xyz"] = a["loop_xyz"].reshape(-1)


def _missing_array(a: dict[str, np.ndarray]) -> None:
    del a["loop_rank"]


def _fewer_decisions(a: dict[str, np.ndarray]) -> None:
    meta = _meta(a)
    meta["decisions"] = meta["decisions"][:-2]
    _with_meta(a, meta)


def _sigma(value: float) -> Callable[[dict[str, np.ndarray]], None]:
    def tamper(a: dict[str, np.ndarray]) -> None:
        meta = _meta(a)
        meta["config"]["odom_sigma"] = value
        _with_meta(a, meta)
    tamper.__name__ = f"sigma_{value}"
    return tamper


def _no_tolerance(a: dict[str, np.ndarray]) -> None:
    meta = _meta(a)
    del meta["stamp_tolerance_s"]
    _with_meta(a, meta)


def _decision(**bad: object) -> Callable[[dict[str, np.ndarray]], None]:
    """Loop 1's saved decision with ``bad`` values (what ``LoopDecision.to_dict`` never
    writes: before, they loaded and failed later, when used)."""
    def tamper(a: dict[str, np.ndarray]) -> None:
        meta = _meta(a)
        meta["decisions"][1].update(bad)
        _with_meta(a, meta)
    tamper.__name__ = "decision_" + "_".join(bad)
    return tamper


def _meta_not_an_object(a: dict[str, np.ndarray]) -> None:
    a["meta"] = np.frombuffer(b"[1, 2]", dtype=np.uint8)


CASES = [
    (_nan_estimate, "estimate: non-finite"),
    (_inf_odometry, "odom: non-finite"),
    (_sheared_odometry, "odom: pose 5 is not a rigid transform"),
    (_nan_anchor, "anchor: non-finite"),
    (_reversed_stamps, "stamps: not increasing"),
    (_repeated_stamp, "stamps: not increasing at keyframe 9"),
    (_status_seven, "loop_status: unknown value 7"),
    (_loop_keyframe_out_of_range, "loop_keyframe: 100 is out of range"),
    (_loop_keyframe_negative, "loop_keyframe: -1 is out of range"),
    (_loop_keyframe_elsewhere, "loop 1: stamp .* is not the stamp of its keyframe"),
    (_loop_keyframe_float_nan, "loop_keyframe: expected integers"),
    (_short_status, "loop_status: 11 entries, the other loop arrays 12"),
    (_long_status, "loop_status: 13 entries, the other loop arrays 12"),
    (_short_odometry, "odom: 57 entries, the keyframe stamps 60"),
    (_long_stamps, "odom: 60 entries, the keyframe stamps 61"),
    (_flat_xyz, "loop_xyz: shape"),
    (_missing_array, "array 'loop_rank' missing"),
    (_fewer_decisions, "10 loop decisions for 12 loops"),
    (_sigma(-1.0), "pose_graph.odom_sigma: -1.0 is out of range"),
    (_sigma(0.0), "pose_graph.odom_sigma: 0.0 is out of range"),
    (_sigma(float("nan")), "pose_graph.odom_sigma: expected a finite number"),
    (_no_tolerance, "stamp_tolerance_s"),
    (_meta_not_an_object, "metadata is not a JSON object"),
    (_decision(street_yaw="west"), "loop 1: .* is not a saved loop decision"),
    (_decision(street_yaw=float("inf")), "loop 1: .* is not a saved loop decision"),
    (_decision(residual="x"), "loop 1: .* is not a saved loop decision"),
    (_decision(accepted=1), "loop 1: .* is not a saved loop decision"),
    (_decision(reason=None), "loop 1: .* is not a saved loop decision"),
    (_decision(d2=True), "loop 1: .* is not a saved loop decision"),
]


@pytest.mark.parametrize(("tamper", "why"), CASES, ids=[c[0].__name__.strip("_") for c in CASES])
def test_tampered_state_is_refused(tmp_path: Path, good_state: dict[str, np.ndarray],
                                   tamper: Callable[[dict[str, np.ndarray]], None],
                                   why: str) -> None:
    arrays = dict(good_state)
    tamper(arrays)
    path = _write(tmp_path, arrays)
    with pytest.raises(GraphStateError, match=why) as err:
        OnlinePoseGraph.load(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: ") and "\n" not in msg


def test_saved_config_is_checked_only_when_used(tmp_path: Path,
                                                good_state: dict[str, np.ndarray]) -> None:
    """A node resumes with its own ``pose_graph`` section: the saved one is not used then."""
    arrays = dict(good_state)
    _sigma(-1.0)(arrays)
    path = _write(tmp_path, arrays)
    assert len(OnlinePoseGraph.load(path, CFG)) == N


@pytest.mark.parametrize("damage", ["truncated", "bit_flip", "empty"])
def test_damaged_file_is_refused(tmp_path: Path, good_state: dict[str, np.ndarray],
                                 damage: str) -> None:
    """A truncated, bit-flipped or empty file (a BadZipFile / EOFError traceback before)."""
    path = _write(tmp_path, dict(good_state))
    raw = bytearray(path.read_bytes())
    if damage == "truncated":
        raw = raw[: len(raw) // 2]
    elif damage == "bit_flip":
        at = raw.find(b"stamps.npy") + 200  # inside the stamps array's data
        raw[at] ^= 0x40
    else:
        raw = bytearray()
    path.write_bytes(bytes(raw))
    with pytest.raises(GraphStateError, match=f"^{path}: ") as err:
        OnlinePoseGraph.load(path)
    assert "\n" not in str(err.value)

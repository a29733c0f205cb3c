"""Keyframe selection, odometry gating and the range-image stage, with known numbers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lc2_core.config import Config, KeyframeConfig
from lc2_core.errors import ProjectionError, StampError
from lc2_core.geometry import yaw_matrix
from lc2_core.keyframes import KeyframeSelector, OdometryGate, StampedPose
from lc2_core.pipeline import RangeImageStage

S = 1_000_000_000


def _pose(x: float, y: float = 0.0) -> np.ndarray:
    return yaw_matrix(0.0, (x, y, 0.0))


def _run(cfg: KeyframeConfig, xs: list[float], dt: float = 0.1) -> list[tuple[int, bool]]:
    sel = KeyframeSelector(cfg)
    out = []
    for i, x in enumerate(xs):
        kf = sel.update(StampedPose(int(i * dt * S), _pose(x)))
        if kf is not None:
            out.append((i, kf.is_query))
    return out


def test_distance_keyframes_and_queries() -> None:
    cfg = KeyframeConfig(distance_m=1.0, query_distance_m=2.0)
    xs = [0.3 * i for i in range(15)]  # 0.0 .. 4.2 m
    # keyframes at the first sample and every >= 1 m: x = 0, 1.2, 2.4, 3.6
    assert _run(cfg, xs) == [(0, True), (4, False), (8, True), (12, False)]


def test_path_length_not_displacement() -> None:
    # back and forth over 0.6 m: displacement stays small, the path grows 0.6 m per step
    xs = [0.0, 0.6, 0.0, 0.6, 0.0, 0.6]
    assert [i for i, _ in _run(KeyframeConfig(distance_m=1.0), xs)] == [0, 2, 4]


def test_time_keyframes_when_standing_still() -> None:
    cfg = KeyframeConfig(distance_m=0.0, time_s=0.25, query_distance_m=0.0)
    assert [i for i, _ in _run(cfg, [0.0] * 8)] == [0, 3, 6]
    both = KeyframeConfig(distance_m=1.0, time_s=0.35)
    assert [i for i, _ in _run(both, [0.0, 0.0, 1.1, 1.1, 1.1, 1.1, 1.1])] == [0, 2, 6]


def test_every_sample_when_spacing_is_zero() -> None:
    cfg = KeyframeConfig(distance_m=0.0, time_s=0.0, query_distance_m=0.0)
    assert _run(cfg, [0.0, 0.0, 0.0]) == [(0, True), (1, True), (2, True)]


def test_gate_rejects_backwards_and_keeps_state() -> None:
    gate = OdometryGate(KeyframeConfig(max_gap_s=0.0, max_speed_mps=0.0))
    gate.accept(StampedPose(2 * S, _pose(0)))
    for bad in (2 * S, S):
        with pytest.raises(StampError) as err:
            gate.accept(StampedPose(bad, _pose(0)))
        assert err.value.reason == "stamp_backwards"
    assert gate.last is not None and gate.last.stamp_ns == 2 * S
    gate.accept(StampedPose(3 * S, _pose(0)))


def _reasons(gate: OdometryGate, stamps: list[int], xs: list[float] | None = None
             ) -> list[str | None]:
    """Feed ``stamps`` (at ``xs``, default 1 m per sample); the drop reason of each, or None."""
    out: list[str | None] = []
    for i, stamp in enumerate(stamps):
        try:
            gate.accept(StampedPose(stamp, _pose(xs[i] if xs is not None else float(i))))
            out.append(None)
        except StampError as exc:
            out.append(exc.reason)
    return out


DAY = 86_400 * S


def test_gate_time_jump_single_outlier_and_confirmed_jump() -> None:
    gate = OdometryGate(KeyframeConfig(max_gap_s=1.0, max_speed_mps=0.0,
                                       jump_confirm_samples=3))
    gate.accept(StampedPose(0, _pose(0)))
    # a lone stamp far ahead is dropped, the stream continues from the last good sample
    with pytest.raises(StampError) as err:
        gate.accept(StampedPose(100 * S, _pose(0)))
    assert err.value.reason == "stamp_jump"
    gate.accept(StampedPose(S // 10, _pose(0)))
    assert gate.reanchored is None
    # a real jump: adopted by the third consistent sample of the new stream
    assert _reasons(gate, [50 * S, 50 * S + S // 10, 50 * S + 2 * S // 10],
                    [0.0, 0.0, 0.0]) == ["stamp_jump", "stamp_jump", None]
    assert gate.last is not None and gate.last.stamp_ns == 50 * S + 2 * S // 10
    assert gate.reanchored is not None and not gate.reanchored.backwards
    assert (gate.reanchored.from_ns, gate.reanchored.first_ns) == (S // 10, 50 * S)


def test_gate_two_samples_a_day_ahead_cost_two_samples() -> None:
    # the stream: 10 Hz, 1 m per sample; samples 40 and 41 carry a stamp a day ahead
    stamps = [i * S // 10 for i in range(120)]
    stamps[40] += DAY
    stamps[41] += DAY
    gate = OdometryGate(KeyframeConfig(max_gap_s=2.0, max_speed_mps=60.0))
    reasons = _reasons(gate, stamps)
    assert reasons[40:42] == ["stamp_jump", "stamp_jump"]
    assert sum(r is not None for r in reasons) == 2  # 118 of 120 accepted
    assert gate.last is not None and gate.last.stamp_ns == stamps[-1]
    # a burst one sample short of the confirmation count is still only a glitch
    n = KeyframeConfig().jump_confirm_samples
    stamps = [i * S // 10 + (DAY if 40 <= i < 40 + n - 1 else 0) for i in range(120)]
    reasons = _reasons(OdometryGate(KeyframeConfig(max_gap_s=2.0)), stamps)
    assert sum(r is not None for r in reasons) == n - 1


def test_gate_reanchors_on_a_persistent_clock_change_forward_and_back() -> None:
    cfg = KeyframeConfig(max_gap_s=2.0, max_speed_mps=60.0, jump_confirm_samples=4)
    # the clock steps a day ahead for good at sample 20: samples 20-22 dropped, 23 on accepted
    stamps = [i * S // 10 + (DAY if i >= 20 else 0) for i in range(60)]
    gate = OdometryGate(cfg)
    reasons = _reasons(gate, stamps)
    assert reasons[20:24] == ["stamp_jump"] * 3 + [None]
    assert sum(r is not None for r in reasons) == 3
    # ... and back again (a replay restarted): refused as backwards until confirmed
    gate = OdometryGate(cfg)
    stamps = [i * S // 10 for i in range(30)] + [i * S // 10 for i in range(40)]
    reasons = _reasons(gate, stamps)
    assert reasons[30:34] == ["stamp_backwards"] * 3 + [None]
    assert sum(r is not None for r in reasons) == 3
    assert gate.last is not None and gate.last.stamp_ns == stamps[-1]


def test_gate_backwards_glitch_and_inconsistent_jumps() -> None:
    gate = OdometryGate(KeyframeConfig(max_gap_s=2.0, max_speed_mps=60.0,
                                       jump_confirm_samples=3))
    # one sample an hour behind, then the stream goes on
    stamps = [i * S // 10 for i in range(20)]
    stamps[10] -= 3600 * S
    assert _reasons(gate, stamps) == [None] * 10 + ["stamp_backwards"] + [None] * 9
    # jumps that do not agree with each other (random stamps far off) are never adopted
    gate = OdometryGate(KeyframeConfig(max_gap_s=2.0, jump_confirm_samples=3))
    rng = np.random.default_rng(0)
    bad = [int(t) for t in rng.integers(10 * S, DAY, 50)]
    reasons = _reasons(gate, [0, *bad], [0.0] * 51)
    assert reasons[0] is None and all(r is not None for r in reasons[1:])
    assert gate.last is not None and gate.last.stamp_ns == 0
    # a repeated stamp is a duplicate, not the start of a new stream
    assert _reasons(gate, [0, 0, 0, S // 10], [0.0] * 4) == ["stamp_backwards"] * 3 + [None]


def test_gate_resumed_after_a_future_stamp_reanchors() -> None:
    # a saved graph whose last keyframe is a day ahead must not refuse all odometry
    cfg = KeyframeConfig(jump_confirm_samples=5)
    gate = OdometryGate(cfg, after_ns=DAY)
    reasons = _reasons(gate, [i * S // 10 for i in range(20)])
    assert reasons == ["stamp_backwards"] * 4 + [None] * 16
    assert gate.reanchored is None  # only set by the sample that re-anchored
    gate = OdometryGate(cfg, after_ns=DAY)
    _reasons(gate, [i * S // 10 for i in range(5)])
    assert gate.reanchored is not None and gate.reanchored.backwards
    assert (gate.reanchored.from_ns, gate.reanchored.to_ns) == (DAY, 4 * S // 10)
    # a resumed stream that continues after the graph's stamp is accepted at once
    assert _reasons(OdometryGate(cfg, after_ns=S), [2 * S, 2 * S + 1], [0.0, 0.0]) == [None,
                                                                            None]


def test_gate_position_jump() -> None:
    gate = OdometryGate(KeyframeConfig(max_gap_s=0.0, max_speed_mps=20.0))
    gate.accept(StampedPose(0, _pose(0)))
    gate.accept(StampedPose(S // 10, _pose(1.5)))  # 15 m/s
    with pytest.raises(StampError) as err:
        gate.accept(StampedPose(2 * S // 10, _pose(50.0)))  # 485 m/s
    assert err.value.reason == "odom_jump"
    gate.accept(StampedPose(3 * S // 10, _pose(3.0)))
    # a teleport is accepted once enough time has passed for it to be plausible
    with pytest.raises(StampError):
        gate.accept(StampedPose(4 * S // 10, _pose(40.0)))
    gate.accept(StampedPose(23 * S // 10, _pose(40.0)))  # 37 m in 2 s


def _scan(n: int = 2000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    az = rng.uniform(-np.pi, np.pi, n)
    el = np.radians(rng.uniform(-20, 20, n))
    r = rng.uniform(2, 40, n)
    return np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az),
                     r * np.sin(el)], 1).astype(np.float32)


def _stage(**kf: float) -> RangeImageStage:
    cfg = Config()
    cfg = dataclasses.replace(cfg, keyframe=dataclasses.replace(cfg.keyframe, **kf))
    return RangeImageStage(cfg)


@pytest.mark.parametrize("scan_first", [True, False])
def test_stage_pairs_scan_and_query_keyframe_in_either_order(scan_first: bool) -> None:
    stage = _stage(distance_m=1.0, query_distance_m=2.0)
    pts = _scan()
    out = []
    for i in range(9):
        stamp = i * S // 10
        if scan_first:
            out += stage.on_scan(stamp + 1000, pts, None, "lidar")
            out += stage.on_odom(stamp, _pose(0.6 * i))
        else:
            out += stage.on_odom(stamp, _pose(0.6 * i))
            out += stage.on_scan(stamp + 1000, pts, None, "lidar")
    # keyframes at x = 0, 1.2, 2.4, 3.6, 4.8 (samples 0, 2, 4, 6, 8); queries at 0, 2.4, 4.8
    assert [r.keyframe.index for r in out] == [0, 2, 4]
    assert [r.scan_stamp_ns for r in out] == [1000, 4 * S // 10 + 1000, 8 * S // 10 + 1000]
    ref = stage.project(pts)
    assert out[0].image.shape == (64, 1024) and out[0].image.dtype == np.float32
    np.testing.assert_array_equal(out[0].image, ref)
    assert out[0].fill_fraction == pytest.approx(np.count_nonzero(ref) / ref.size)
    assert out[0].frame_id == "lidar"


def test_stage_pairs_the_nearest_scan_not_a_neighbour() -> None:
    # 40 Hz scans, tolerance 50 ms: the neighbours 25 ms away are within it too
    stage = _stage(distance_m=0.0, query_distance_m=0.0)
    ms = 1_000_000
    assert stage.on_odom(100 * ms, _pose(0)) == []  # the query keyframe arrives first
    assert stage.on_scan(75 * ms, _scan(), None, "early") == []  # a closer one may come
    out = stage.on_scan(100 * ms, _scan(), None, "exact")
    assert [r.frame_id for r in out] == ["exact"]
    # without an exact scan, the nearest is taken once a later scan shows none is closer
    assert stage.on_odom(140 * ms, _pose(1)) == []
    assert stage.on_scan(125 * ms, _scan(), None, "a") == []
    out = stage.on_scan(150 * ms, _scan(), None, "b")
    assert [(r.frame_id, r.scan_stamp_ns) for r in out] == [("b", 150 * ms)]
    assert stage.missed_keyframes == 0


def test_stage_misses_keyframe_without_scan() -> None:
    stage = _stage(distance_m=0.0, query_distance_m=0.0, stamp_tolerance_s=0.01)
    assert stage.on_odom(0, _pose(0)) == []  # query keyframe 0 waits for its scan
    # the next scan is 0.1 s later: keyframe 0 cannot be matched any more
    assert stage.on_scan(S // 10, _scan(), None, "lidar") == []
    assert stage.missed_keyframes == 1
    out = stage.on_odom(S // 10, _pose(0.5))
    assert [r.keyframe.index for r in out] == [1]


def test_stage_rejects_bad_arrays_and_keeps_state() -> None:
    stage = _stage()
    with pytest.raises(ProjectionError):
        stage.on_scan(0, np.zeros((5, 2), np.float32))
    with pytest.raises(ProjectionError):
        stage.on_scan(0, _scan(10), np.zeros(3, np.uint16))
    stage.on_odom(S, _pose(0))
    with pytest.raises(StampError):
        stage.on_odom(S // 2, _pose(0))
    assert stage.selector.count == 1

"""Keyframe selection from odometry, ROS-free, so the nodes and the offline pipeline agree.

Two small stateful objects, both fed one odometry sample at a time in arrival order:

* :class:`OdometryGate` checks the stream itself. A sample whose stamp does not increase
  (``stamp_backwards``), that jumps forward by more than ``keyframe.max_gap_s`` while the next
  sample does not confirm the jump (``stamp_jump``), or that implies a speed above
  ``keyframe.max_speed_mps`` (``odom_jump``) raises :class:`~lc2_core.errors.StampError`
  with that reason; the gate's state is left as if the sample never came, so one bad sample
  costs one drop and later good samples go through.
* :class:`KeyframeSelector` turns the accepted samples into keyframes: the first sample,
  then every ``keyframe.distance_m`` of travelled path (summed sample to sample, so driving
  in a circle still makes keyframes) or every ``keyframe.time_s`` when that is set. A
  keyframe is also a retrieval *query* when ``keyframe.query_distance_m`` of path has been
  travelled since the previous query (the first keyframe is one).

Both the range-image node (which publishes a range image for query keyframes) and the
pose-graph node (which adds every keyframe to the graph) run the same selector on the same
odometry stream, so their keyframes have identical stamps without any extra topic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lc2_core.config import KeyframeConfig
from lc2_core.errors import StampError

__all__ = ["Keyframe", "KeyframeSelector", "OdometryGate", "StampedPose"]


@dataclass(frozen=True, eq=False)
class StampedPose:
    """One odometry sample.

    Attributes:
        stamp_ns: time of the sample, integer nanoseconds.
        pose: (4, 4) float64 ``T_odom_base``.
    """

    stamp_ns: int
    pose: np.ndarray


@dataclass(frozen=True, eq=False)
class Keyframe:
    """A selected keyframe.

    Attributes:
        index: 0-based keyframe number.
        stamp_ns: stamp of the odometry sample it was taken at.
        pose: (4, 4) ``T_odom_base`` at that stamp.
        travelled_m: path length from the first sample to this keyframe.
        is_query: this keyframe is also a retrieval query.
    """

    index: int
    stamp_ns: int
    pose: np.ndarray
    travelled_m: float
    is_query: bool


class OdometryGate:
    """Rejects odometry samples that go backwards in time, jump in time, or teleport.

    Args:
        cfg: ``max_gap_s`` (0 = no time-jump check) and ``max_speed_mps`` (0 = no
            position-jump check) of the keyframe section.
        after_ns: only samples after this stamp are accepted (a resumed pose graph's last
            keyframe); the first one is not checked for gaps or speed.
    """

    def __init__(self, cfg: KeyframeConfig, after_ns: int | None = None) -> None:
        self._max_gap_ns = int(cfg.max_gap_s * 1e9)
        self._max_speed = float(cfg.max_speed_mps)
        self._last: StampedPose | None = None
        self._jumped: StampedPose | None = None
        self._after_ns = after_ns

    @property
    def last(self) -> StampedPose | None:
        """The last accepted sample (``None`` before the first)."""
        return self._last

    def accept(self, sample: StampedPose) -> StampedPose:
        """Check one sample; return it when it is accepted.

        A forward time jump is confirmed (and the sample accepted) when the sample after a
        rejected jump continues from it: the clock or the data really moved on.

        Raises:
            StampError: with ``reason`` ``stamp_backwards``, ``stamp_jump`` or ``odom_jump``.
        """
        last = self._last
        if last is None:
            if self._after_ns is not None and sample.stamp_ns <= self._after_ns:
                raise StampError("stamp_backwards", f"odometry stamp {sample.stamp_ns * 1e-9:.6f}"
                                 f" s is not after the resumed graph's last keyframe "
                                 f"({self._after_ns * 1e-9:.6f} s)")
            self._last = sample
            return sample
        dt = sample.stamp_ns - last.stamp_ns
        if dt <= 0:
            raise StampError("stamp_backwards", f"odometry stamp {sample.stamp_ns * 1e-9:.6f} s "
                             f"is not after the last one ({last.stamp_ns * 1e-9:.6f} s)")
        if self._max_gap_ns and dt > self._max_gap_ns:
            jumped = self._jumped
            confirmed = (jumped is not None and 0 < sample.stamp_ns - jumped.stamp_ns
                         <= self._max_gap_ns)
            if not confirmed:
                self._jumped = sample
                raise StampError("stamp_jump", f"odometry stamp jumped {dt * 1e-9:.3f} s "
                                 f"forward (max_gap_s {self._max_gap_ns * 1e-9:g})")
        else:
            self._check_speed(last, sample, dt)
        self._jumped = None
        self._last = sample
        return sample

    def _check_speed(self, last: StampedPose, sample: StampedPose, dt_ns: int) -> None:
        if not self._max_speed:
            return
        step = float(np.linalg.norm(sample.pose[:3, 3] - last.pose[:3, 3]))
        speed = step / (dt_ns * 1e-9)
        if speed > self._max_speed:
            raise StampError("odom_jump", f"odometry moved {step:.2f} m in {dt_ns * 1e-9:.3f} s "
                             f"({speed:.1f} m/s > max_speed_mps {self._max_speed:g})")


class KeyframeSelector:
    """Keyframes by travelled distance (and optionally time) from accepted odometry.

    Args:
        cfg: ``distance_m``, ``time_s`` and ``query_distance_m`` of the keyframe section.
            ``distance_m`` 0 with ``time_s`` 0 makes every sample a keyframe.
    """

    def __init__(self, cfg: KeyframeConfig) -> None:
        self._cfg = cfg
        self._prev: StampedPose | None = None
        self._travelled = 0.0
        self._last_kf: Keyframe | None = None
        self._last_query_m = 0.0
        self._count = 0

    @property
    def count(self) -> int:
        """Keyframes selected so far."""
        return self._count

    @property
    def last(self) -> Keyframe | None:
        """The latest keyframe (``None`` before the first)."""
        return self._last_kf

    @property
    def travelled_m(self) -> float:
        """Path length up to the last sample given to :meth:`update`."""
        return self._travelled

    def force(self, sample: StampedPose, travelled_m: float) -> Keyframe:
        """Make an already seen ``sample`` (with the path length at it) a keyframe now.

        Used by the pose graph when a loop arrives for a stamp the selector skipped (another
        node saw a slightly different odometry stream); spacing continues from it.
        """
        kf = Keyframe(self._count, sample.stamp_ns, sample.pose, float(travelled_m), False)
        self._count += 1
        self._last_kf = kf
        return kf

    def update(self, sample: StampedPose) -> Keyframe | None:
        """Feed one accepted sample (stamps strictly increasing); the keyframe it makes, if any."""
        if self._prev is not None:
            self._travelled += float(np.linalg.norm(sample.pose[:3, 3] - self._prev.pose[:3, 3]))
        self._prev = sample
        last = self._last_kf
        if last is not None:
            moved = self._travelled - last.travelled_m
            elapsed = (sample.stamp_ns - last.stamp_ns) * 1e-9
            by_distance = moved >= self._cfg.distance_m
            by_time = self._cfg.time_s > 0 and elapsed >= self._cfg.time_s
            if self._cfg.time_s > 0 and self._cfg.distance_m == 0:
                by_distance = False
            if not (by_distance or by_time):
                return None
        is_query = last is None or (self._travelled - self._last_query_m
                                    >= self._cfg.query_distance_m)
        if is_query:
            self._last_query_m = self._travelled
        kf = Keyframe(self._count, sample.stamp_ns, sample.pose, self._travelled, is_query)
        self._count += 1
        self._last_kf = kf
        return kf

"""Keyframe selection from odometry, ROS-free, so the nodes and the offline pipeline agree.

Two small stateful objects, both fed one odometry sample at a time in arrival order:

* :class:`OdometryGate` checks the stream itself. A sample whose stamp does not increase
  (``stamp_backwards``), that jumps forward by more than ``keyframe.max_gap_s``
  (``stamp_jump``), or that implies a speed above ``keyframe.max_speed_mps`` (``odom_jump``)
  raises :class:`~lc2_core.errors.StampError` with that reason; the accepted stream is left
  as if the sample never came, so a bad sample costs one drop and later good samples go
  through. A time jump becomes the new clock (a :class:`Reanchor`) only when
  ``keyframe.jump_confirm_samples`` consecutive samples agree with it (a replay restarted,
  a clock re-synced); then the first of them are the only drops.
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

__all__ = ["Keyframe", "KeyframeSelector", "OdometryGate", "Reanchor", "StampedPose"]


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


@dataclass(frozen=True)
class Reanchor:
    """A clock jump the :class:`OdometryGate` adopted: the stream now follows a new clock.

    Attributes:
        from_ns: the stamp it jumped from (the last accepted sample, or the resumed graph's
            last keyframe).
        first_ns: the first sample of the new stream (dropped, like all before ``to_ns``).
        to_ns: the sample that completed the confirmation; it is accepted.
        samples: samples in the confirming run (``keyframe.jump_confirm_samples``).
    """

    from_ns: int
    first_ns: int
    to_ns: int
    samples: int

    @property
    def backwards(self) -> bool:
        """The new clock is behind the old one (a replay restarted, a clock set back)."""
        return self.to_ns <= self.from_ns

    def describe(self) -> str:
        """One line for a log."""
        way = "back" if self.backwards else "ahead"
        return (f"odometry clock re-anchored {abs(self.to_ns - self.from_ns) * 1e-9:.3f} s {way}"
                f" (from {self.from_ns * 1e-9:.6f} s to {self.to_ns * 1e-9:.6f} s) after "
                f"{self.samples} consistent samples; {self.samples - 1} dropped")


class OdometryGate:
    """Rejects odometry samples that go backwards in time, jump in time, or teleport.

    A sample *continues* a stream when its stamp is after the stream's last one by at most
    ``max_gap_s`` (any amount when 0) and the step implies at most ``max_speed_mps``. A
    sample that continues the accepted stream is accepted. One that does not (a stamp
    backwards or too far ahead) is dropped and starts - or continues - a *candidate* stream;
    the candidate is adopted as the new clock (a :class:`Reanchor`) at its
    ``jump_confirm_samples``-th consecutive sample, which is accepted. Any accepted sample of
    the old stream discards the candidate, so a glitch shorter than the confirmation costs
    exactly its own samples and is never accepted (never a keyframe, never saved).

    Args:
        cfg: ``max_gap_s`` (0 = no forward time-jump check), ``max_speed_mps`` (0 = no
            position-jump check) and ``jump_confirm_samples`` of the keyframe section.
        after_ns: only samples after this stamp are accepted at once (a resumed pose graph's
            last keyframe; the first one is not checked for gaps or speed); a stream behind
            it is adopted, as a backwards :class:`Reanchor`, after the confirmation, so a
            future stamp in a saved graph cannot refuse all odometry.
    """

    def __init__(self, cfg: KeyframeConfig, after_ns: int | None = None) -> None:
        self._max_gap_ns = int(cfg.max_gap_s * 1e9)
        self._max_speed = float(cfg.max_speed_mps)
        self._confirm = int(cfg.jump_confirm_samples)
        self._last: StampedPose | None = None
        self._candidate: list[StampedPose] = []
        self._after_ns = after_ns
        self.reanchored: Reanchor | None = None
        """The re-anchor made by the latest accepted sample, else ``None``."""

    @property
    def last(self) -> StampedPose | None:
        """The last accepted sample (``None`` before the first)."""
        return self._last

    def accept(self, sample: StampedPose) -> StampedPose:
        """Check one sample; return it when it is accepted.

        Raises:
            StampError: with ``reason`` ``stamp_backwards`` (a repeated stamp, or behind the
                stream), ``stamp_jump`` (too far ahead) or ``odom_jump`` (too fast); the
                gate's accepted stream is unchanged.
        """
        self.reanchored = None
        last = self._last
        if last is None:
            if self._after_ns is not None and sample.stamp_ns <= self._after_ns:
                return self._jump(sample, self._after_ns, "stamp_backwards", f"odometry stamp "
                                  f"{sample.stamp_ns * 1e-9:.6f} s is not after the resumed "
                                  f"graph's last keyframe ({self._after_ns * 1e-9:.6f} s)")
            return self._adopt(sample)
        dt = sample.stamp_ns - last.stamp_ns
        if dt == 0:
            raise StampError("stamp_backwards", f"odometry stamp {sample.stamp_ns * 1e-9:.6f} s "
                             "repeats the last one")
        if dt < 0:
            return self._jump(sample, last.stamp_ns, "stamp_backwards", f"odometry stamp "
                              f"{sample.stamp_ns * 1e-9:.6f} s is not after the last one "
                              f"({last.stamp_ns * 1e-9:.6f} s)")
        if self._max_gap_ns and dt > self._max_gap_ns:
            return self._jump(sample, last.stamp_ns, "stamp_jump", f"odometry stamp jumped "
                              f"{dt * 1e-9:.3f} s forward (max_gap_s "
                              f"{self._max_gap_ns * 1e-9:g})")
        self._check_speed(last, sample, dt)
        return self._adopt(sample)

    def _adopt(self, sample: StampedPose) -> StampedPose:
        self._candidate.clear()
        self._last = sample
        return sample

    def _jump(self, sample: StampedPose, from_ns: int, reason: str, message: str
              ) -> StampedPose:
        """A sample off the accepted stream (which ends at ``from_ns``): extend or restart the
        candidate stream, and adopt it once it is ``jump_confirm_samples`` long."""
        cand = self._candidate
        if not (cand and self._continues(cand[-1], sample)):
            cand.clear()
        cand.append(sample)
        if len(cand) < self._confirm:
            raise StampError(reason, f"{message}; adopted as a new clock after "
                             f"{self._confirm} consistent samples ({len(cand)} so far)")
        self.reanchored = Reanchor(from_ns, cand[0].stamp_ns, sample.stamp_ns, len(cand))
        return self._adopt(sample)

    def _continues(self, prev: StampedPose, sample: StampedPose) -> bool:
        dt = sample.stamp_ns - prev.stamp_ns
        if dt <= 0 or (self._max_gap_ns and dt > self._max_gap_ns):
            return False
        try:
            self._check_speed(prev, sample, dt)
        except StampError:
            return False
        return True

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

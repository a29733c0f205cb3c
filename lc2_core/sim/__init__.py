"""lc2's synthetic world: a procedural town, sessions driven through it, and the sensors.

* :mod:`~lc2_core.sim.town`: streets, blocks, buildings, walls, poles, trees, parked cars.
* :mod:`~lc2_core.sim.raycast`: 2.5-D ray casting over vertical prisms (fast per column).
* :mod:`~lc2_core.sim.route`: the reference loop, per-session paths, scan instants.
* :mod:`~lc2_core.sim.sensors`: LiDAR scans and camera depth.
* :mod:`~lc2_core.sim.mono`: the monocular-depth error model (disparity the database holds).
* :mod:`~lc2_core.sim.noise`: drifting odometry and GNSS geotags.
* :mod:`~lc2_core.sim.bag`: a session as a rosbag2 (mcap).
* :mod:`~lc2_core.sim.generate`: :func:`simulate`, the whole dataset folder.
"""

from __future__ import annotations

from lc2_core.sim.generate import SimResult, World, build_world, plan_sessions, simulate

__all__ = ["SimResult", "World", "build_world", "plan_sessions", "simulate"]

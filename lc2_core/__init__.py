"""lc2_core: the ROS-free library of lc2 (cross-modal LiDAR-to-camera relocalization).

Modules, one concept each: :mod:`~lc2_core.config` (typed config tree),
:mod:`~lc2_core.sensors` (LiDAR models), :mod:`~lc2_core.projection` (range images),
:mod:`~lc2_core.depth` (shared disparity domain), :mod:`~lc2_core.msgs` (ROS payloads <->
numpy), :mod:`~lc2_core.geometry`, :mod:`~lc2_core.trajectory`, :mod:`~lc2_core.io`.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]

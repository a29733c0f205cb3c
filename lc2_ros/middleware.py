"""Middleware set-up for lc2's own processes: the shipped Fast DDS profile.

Large messages (a 64 x 1024 scan is ~0.5-1 MB) do not fit Fast DDS's default 512 KiB
shared-memory segment and fall back to fragmented UDP between processes, which cost the
live demo ~600 ms per scan. :func:`use_shipped_profile` points Fast DDS at
``lc2_ros/fastdds_shm.xml`` (32 MiB segment) for the current process and its children,
unless the user chose a profile or another RMW, or /dev/shm is small (containers). It must
run before ``rclpy.init``: Fast DDS reads the profile when the first participant is
created.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["MIN_FREE_SHM", "PROFILE", "PROFILE_VARIABLES", "use_shipped_profile"]

#: The shipped participant profile.
PROFILE = Path(__file__).resolve().parent / "fastdds_shm.xml"

#: Environment variables Fast DDS reads a profile file from (2.x and 3.x names).
PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")

#: Free space /dev/shm must have for the profile (each participant maps a 32 MiB segment;
#: a container's default 64 MiB /dev/shm would overflow).
MIN_FREE_SHM = 1 << 30


def _free_shm(path: str = "/dev/shm") -> int:
    try:
        st = os.statvfs(path)
    except OSError:
        return 0
    return st.f_bavail * st.f_frsize


def use_shipped_profile(environ: dict[str, str] | None = None,
                        free_shm: int | None = None) -> Path | None:
    """Select the shipped profile in ``environ`` (default ``os.environ``) when the RMW is
    Fast DDS (unset or ``rmw_fastrtps*``), no profile file is set already and /dev/shm has
    :data:`MIN_FREE_SHM` free (``free_shm``: bytes free, default measured).

    Returns:
        The profile now in use, or None when the user's own or Fast DDS's default settings
        were kept.
    """
    env = os.environ if environ is None else environ
    rmw = env.get("RMW_IMPLEMENTATION", "")
    if (rmw and not rmw.startswith("rmw_fastrtps")) or any(env.get(v) for v in
                                                            PROFILE_VARIABLES):
        return None
    if (_free_shm() if free_shm is None else free_shm) < MIN_FREE_SHM:
        return None
    env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(PROFILE)
    return PROFILE

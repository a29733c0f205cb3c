"""The loop-decision table: what the pose graph did with one query's loop candidates.

The pose-graph node publishes it on ``lc2/loop_decisions`` once per candidate table it has
integrated (its loops gated, tested and in the graph, or held back), as a
sensor_msgs/PointCloud2 used as a typed table like ``lc2/loop_candidates``: header stamp =
the query's stamp, frame ``nodes.map_frame``, one row per candidate of that query, possibly
zero rows (an empty candidate table was integrated too). Its reception time is therefore
the end of the query's path through lc2 (scan -> loop integrated); its rows say which of
the query's matches the graph took at that moment. Later re-tests may change a loop's
status: ``lc2/loops`` (the markers) and a saved graph hold the current one, and
``loops.csv`` of ``lc2 offline`` / ``lc2 demo`` the reasons.

========== ======= =============================================================
field      type    meaning
========== ======= =============================================================
x, y, z    float64 geotag of the matched database image, map frame, metres
yaw        float64 its heading, radians CCW from east (NaN when unknown)
distance   float32 descriptor distance of the match
db_index   uint32  row of the image in the database
rank       uint32  0 = best match of this query
keyframe   int32   graph index of the query's keyframe
status     uint8   0 pending (held back), 1 accepted (in the graph), 2 rejected
version    uint8   layout version of the table, :data:`VERSION` in every row
========== ======= =============================================================
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from lc2_core.pipeline import LoopResult

__all__ = ["DTYPE", "VERSION", "encode"]

#: The layout version this module writes.
VERSION = 1

#: Row layout of the table (little-endian, packed; the field order is part of the contract).
DTYPE = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("yaw", "<f8"),
                  ("distance", "<f4"), ("db_index", "<u4"), ("rank", "<u4"),
                  ("keyframe", "<i4"), ("status", "u1"), ("version", "u1")])


def encode(result: LoopResult) -> np.ndarray:
    """One integrated query's loop records -> the (N,) table, in the order received."""
    table = np.zeros(len(result.records), dtype=DTYPE)
    for i, rec in enumerate(result.records):
        c = rec.candidate
        table[i] = (c.x, c.y, c.z, c.yaw, c.distance, c.db_index, c.rank, rec.keyframe,
                    int(rec.status), VERSION)
    return table

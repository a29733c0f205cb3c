"""retrieval_node: place descriptors -> top-N geotagged database matches.

Subscribes ``lc2/descriptor`` (Image ``32FC1``, C x D: one row per view of the query, e.g.
the FoV crops of a range image; every database entry meets the query through its nearest
row); publishes ``lc2/loop_candidates``,
a sensor_msgs/PointCloud2 used as a typed table (frame ``nodes.map_frame``, header stamp =
the query's stamp, one row per candidate, best first, possibly zero rows):

========== ======= =============================================================
field      type    meaning
========== ======= =============================================================
x, y, z    float64 geotag of the matched database image, map frame, metres
yaw        float64 its heading, radians CCW from east (NaN when unknown)
distance   float32 descriptor distance (0 = identical, 2 = opposite)
db_index   uint32  row of the image in the database
rank       uint32  0 = best match of this query
========== ======= =============================================================

The database (``database.path``) loads and is verified at start, against the configured
model's encoder; a failure is one fatal error naming the directory. ``database.path``,
``retrieval.top_k`` and ``retrieval.max_distance`` can change at run time (``ros2 param
set``): a new database is loaded first and swapped in only when it loads, so a path that
does not exist is refused (counted as ``bad_parameter``) and the node keeps serving.

Dropped inputs: ``wrong_encoding``, ``wrong_descriptor_dim``, ``bad_descriptor``.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np
from sensor_msgs.msg import Image, PointCloud2

from lc2_core.config import Config
from lc2_core.database import Candidate
from lc2_core.errors import MessageError
from lc2_core.pipeline import RetrievalStage
from lc2_ros.common import InputDropped, Lc2Node, run_node, stream_qos
from lc2_ros.conversions import array_to_cloud, image_to_array, make_header

__all__ = ["CANDIDATE_DTYPE", "RetrievalNode", "candidates_to_table", "main"]

OUT = "lc2/loop_candidates"

#: Most rows (views: FoV crops) of one descriptor message (``retrieval.query_crops`` <= 64).
MAX_VIEWS = 64

#: Row layout of the ``lc2/loop_candidates`` table.
CANDIDATE_DTYPE = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("yaw", "<f8"),
                            ("distance", "<f4"), ("db_index", "<u4"), ("rank", "<u4")])


def candidates_to_table(cands: list[Candidate]) -> np.ndarray:
    """Candidates -> structured (N,) array in :data:`CANDIDATE_DTYPE`."""
    table = np.zeros(len(cands), dtype=CANDIDATE_DTYPE)
    for i, c in enumerate(cands):
        table[i] = (c.xyz[0], c.xyz[1], c.xyz[2], c.yaw, c.distance, c.db_index, c.rank)
    return table


class RetrievalNode(Lc2Node):
    """Holds the database in memory; one search per descriptor."""

    LIVE_KEYS = frozenset({"database.path", "retrieval.top_k", "retrieval.max_distance"})

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("retrieval_node", **kwargs)
        try:
            self.stage = RetrievalStage(self.cfg)
        except BaseException:
            self.destroy_node()
            raise
        qos = stream_qos(self.cfg.nodes)
        self.pub = self.create_publisher(PointCloud2, OUT, qos)
        self.subscribe(Image, "lc2/descriptor", self._on_descriptor, qos, "bad_descriptor")
        self.get_logger().info(f"database {self.stage.describe()}")

    def apply_live(self, cfg: Config, keys: frozenset[str]) -> None:
        """Swap in a new database / retrieval settings (the database is loaded first)."""
        db = RetrievalStage.load(cfg) if "database.path" in keys else None
        self.stage.reconfigure(cfg, db)
        if db is not None:
            self.get_logger().info(f"database now {self.stage.describe()}")

    def _on_descriptor(self, msg: Image) -> None:
        if msg.encoding != "32FC1":
            raise InputDropped("wrong_encoding", f"descriptor must be 32FC1, got "
                               f"{msg.encoding!r}")
        dim = self.stage.db.dim
        if msg.width != dim or not 1 <= msg.height <= MAX_VIEWS:
            raise InputDropped("wrong_descriptor_dim", f"descriptor is {msg.height} x "
                               f"{msg.width}, the database holds {dim}-dimensional ones (1 to "
                               f"{MAX_VIEWS} rows of {dim})")
        try:
            desc = image_to_array(msg).reshape(msg.height, dim)
        except MessageError as exc:
            raise InputDropped("bad_descriptor", str(exc)) from None
        table = candidates_to_table(self.stage.query(desc))
        header = make_header(msg.header.stamp, self.cfg.nodes.map_frame)
        self.pub.publish(array_to_cloud(table, header))
        self.diag.published(OUT)


def main(args: list[str] | None = None) -> int:
    """Console entry point (``ros2 run lc2 retrieval_node`` / ``lc2-retrieval-node``)."""
    return run_node(RetrievalNode, args)


if __name__ == "__main__":
    sys.exit(main())

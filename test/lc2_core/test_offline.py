"""lc2 offline: the node stages over a tiny synthetic bag, its files, and the report maths.

The database of these tests holds the *range* descriptors of the query session's own scans
at its image instants (labelled as the shipped model's disparity encoder, which the
retrieval stage checks): retrieval then finds the right places whatever the model's
training, so the loops, the rejection and the correction are exercised for real.
"""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest

from lc2_core.config import config_from_dict
from lc2_core.errors import OfflineError
from lc2_core.geometry import yaw_matrix
from lc2_core.trajectory import Trajectory, read_tum

TINY = {
    "sensor": {"preset": "vlp-16", "columns": 512},
    "sim": {"blocks_x": 2, "blocks_y": 2, "route_length_m": 150.0, "sessions": ["night"],
            "odom_heading_error_deg": 4.0, "image_spacing_m": 2.0, "write_png": False},
    "model": {"inference": "eager", "threads": 1},
    # with the default 3, the bootstrap took a GNSS-outlier geotag near the start together
    # with two true loops, and every later true loop failed the test (ATE 58 m)
    "pose_graph": {"online_min_loops": 5},
}


@pytest.fixture(scope="module")
def town(self_database, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A tiny simulated town (one session with a bag) and its self database."""
    from lc2_core.sim import simulate

    tmp = tmp_path_factory.mktemp("offline")
    cfg = config_from_dict(TINY)
    simulate(cfg, tmp / "ds", progress=False)
    db = self_database(tmp / "ds", "night", cfg, tmp / "db")
    cfg = config_from_dict({**TINY, "database": {"path": str(db)}})
    config = tmp / "tiny.yaml"
    config.write_text(json.dumps(TINY))  # JSON is YAML
    return {"cfg": cfg, "dataset": tmp / "ds", "bag": tmp / "ds" / "night" / "bag", "db": db,
            "config": config, "tmp": tmp}


def test_cli_writes_the_stated_files(town: dict, capsys: pytest.CaptureFixture) -> None:
    from lc2_core.cli.main import main

    out = town["tmp"] / "cli"
    rc = main(["offline", str(town["bag"]), "--db", str(town["db"]), "--config",
               str(town["config"]), "--out", str(out), "--no-progress"])
    assert rc == 0
    for name in ("summary.json", "config.yaml", "odom.tum", "corrected.tum", "keyframes.tum",
                 "keyframes_corrected.tum", "queries.csv", "candidates.csv", "loops.csv",
                 "graph.npz", "gt.tum", "report.json", "trajectories.png"):
        assert (out / name).is_file(), name
    summary = json.loads((out / "summary.json").read_text())
    counts = summary["counts"]
    odom = read_tum(out / "odom.tum")
    assert counts["odom"] == counts["scans"] == len(odom) == len(read_tum(out / "gt.tum"))
    kf = read_tum(out / "keyframes.tum")
    assert counts["keyframes"] == len(kf) == len(read_tum(out / "keyframes_corrected.tum"))
    # keyframes every keyframe.distance_m (1 m) of travelled odometry path, queries every 5 m
    path = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(odom.positions, axis=0), axis=1))]
    at = np.searchsorted(odom.stamps, kf.stamps - 1e-6)
    np.testing.assert_allclose(odom.stamps[at], kf.stamps, atol=1e-6)
    step = np.diff(path).max()
    assert np.all(np.diff(path[at]) >= 1.0 - 1e-9) and np.all(np.diff(path[at]) < 1.0 + step)
    with open(out / "queries.csv") as fh:
        q = np.array([float(r["keyframe_stamp"]) for r in csv.DictReader(fh)])
    assert len(q) == counts["queries"] > 10
    qpath = path[np.searchsorted(odom.stamps, q - 1e-6)]
    assert np.all(np.diff(qpath) >= 5.0 - 1e-9) and np.all(np.diff(qpath) < 5.0 + step)
    with open(out / "candidates.csv") as fh:
        cands = list(csv.DictReader(fh))
    assert len(cands) == counts["candidates"] == 5 * counts["queries"]  # retrieval.top_k
    with open(out / "loops.csv") as fh:
        loops = list(csv.DictReader(fh))
    assert len(loops) == counts["loops"] == len(cands)
    accepted = [r for r in loops if r["status"] == "accepted"]
    assert len(accepted) == counts["accepted"] > 3
    assert {r["reason"] for r in loops if r["status"] == "rejected"} <= {
        "rank", "low_information", "odometry_inconsistent", "odometry_ambiguous"}
    assert all(int(r["rank"]) == 0 for r in accepted)  # pose_graph.loop_top_k = 1
    report = json.loads((out / "report.json").read_text())
    assert report["precision"] >= 0.9  # a GNSS outlier geotag may pass
    ate = report["ate"]
    assert ate["odometry"]["map"]["rmse"] > 2.0  # the 4 degree heading error
    assert ate["keyframes_corrected"]["map"]["rmse"] < 0.6 * ate["odometry"]["map"]["rmse"]
    text = capsys.readouterr().out
    assert "precision of accepted loops" in text and "ATE RMSE" in text


def test_session_and_bag_give_the_same_run(town: dict) -> None:
    from lc2_core.offline import BagInput, SessionInput, run_offline

    a = run_offline(BagInput(town["bag"]), town["cfg"], progress=False)
    b = run_offline(SessionInput(town["dataset"], "night"), town["cfg"], progress=False)
    np.testing.assert_array_equal(a.keyframes.stamps, b.keyframes.stamps)
    # the session's odom.tum has 6 decimals, the bag the full doubles
    np.testing.assert_allclose(a.odom.poses, b.odom.poses, atol=1e-5)
    assert [(c.query_stamp, c.db_index, c.rank) for c in a.candidates] == \
        [(c.query_stamp, c.db_index, c.rank) for c in b.candidates]
    assert [(r.keyframe, r.status) for r in a.loops] == [(r.keyframe, r.status) for r in b.loops]
    np.testing.assert_allclose(a.keyframes_corrected.poses, b.keyframes_corrected.poses,
                               atol=1e-4)
    np.testing.assert_allclose(a.corrected.poses, b.corrected.poses, atol=1e-4)
    assert a.truth is not None and b.truth is not None
    np.testing.assert_allclose(a.truth.poses, b.truth.poses, atol=1e-6)


def test_window_and_bad_inputs(town: dict) -> None:
    from lc2_core.offline import BagInput, open_input, run_offline

    short = run_offline(BagInput(town["bag"], duration_s=5.0), town["cfg"], progress=False)
    stamps = short.odom.stamps
    assert len(stamps) > 0 and stamps[-1] - stamps[0] < 5.0
    full = run_offline(BagInput(town["bag"]), town["cfg"], progress=False)
    assert len(full.odom) > len(short.odom)
    with pytest.raises(OfflineError, match="choose a session"):
        open_input(town["dataset"])
    with pytest.raises(OfflineError, match="does not exist"):
        open_input(town["tmp"] / "nope")
    with pytest.raises(OfflineError, match="dataset folders"):
        open_input(town["bag"], "night")
    other = config_from_dict({**TINY, "sensor": {"preset": "os1-64"},
                              "database": {"path": str(town["db"])}})
    with pytest.raises(OfflineError, match="recorded with vlp-16"):
        run_offline(open_input(town["dataset"], "night"), other, progress=False)


def test_ate_and_association_on_known_trajectories() -> None:
    from lc2_core.evaluation.trajectory_metrics import align_se3
    from lc2_core.report import associate, ate

    stamps = np.arange(20) * 0.5
    gt = Trajectory(stamps, np.stack([yaw_matrix(0.1 * i, (i, 0.5 * i * i, 0.0))
                                      for i in range(20)]))
    shifted = Trajectory(stamps + 0.001, gt.poses.copy())
    shifted.poses[:, :3, 3] += [3.0, 4.0, 0.0]
    res = ate(shifted, gt)
    assert res is not None and res["n"] == 20
    assert res["rmse"] == pytest.approx(5.0) and res["max"] == pytest.approx(5.0)
    aligned = ate(shifted, gt, align=True)
    assert aligned is not None and aligned["rmse"] < 1e-9
    rot = yaw_matrix(0.7, (1.0, -2.0, 0.5))
    moved = gt.positions @ rot[:3, :3].T + rot[:3, 3]
    np.testing.assert_allclose(align_se3(gt.positions, moved), rot, atol=1e-9)
    i, j = associate(Trajectory(np.array([0.26, 1.0, 7.01]), gt.poses[:3]), gt, max_dt_s=0.02)
    assert i.tolist() == [1, 2] and j.tolist() == [2, 14]
    assert ate(Trajectory(stamps[:2], gt.poses[:2]), gt) is None


def test_the_report_judges_a_cross_track_loop_across_its_street(tmp_path: Path) -> None:
    """Precision of accepted loops: a loop held across an east-west street only (street_yaw
    0) is true when its geotag lies within ``demo.loop_true_m`` across the street, however
    far along it; a whole loop by its whole distance."""
    from lc2_core.config import Config
    from lc2_core.offline import LOOP_FIELDS
    from lc2_core.report import evaluate_run, format_report
    from lc2_core.trajectory import write_tum

    stamps = np.arange(5, dtype=np.float64)
    traj = Trajectory(stamps, np.stack([yaw_matrix(0.0, (10.0 * i, 0.0, 0.0))
                                        for i in range(5)]))
    for name in ("keyframes", "keyframes_corrected", "odom", "corrected", "gt"):
        write_tum(tmp_path / f"{name}.tum", traj)
    (tmp_path / "summary.json").write_text("{}")
    # geotag offsets from the truth: whole 3 m off; across-only 30 m along, 2 m across;
    # across-only 12 m across (false); whole 30 m along (false)
    rows = [(1, 3.0, 0.0, ""), (2, 30.0, 2.0, "0.0"), (3, 0.0, 12.0, "0.0"), (4, 30.0, 0.0, "")]
    with open(tmp_path / "loops.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(LOOP_FIELDS)
        for kf, dx, dy, street in rows:
            w.writerow([float(kf), kf, kf, 0, "", 10.0 * kf + dx, dy, 0.0, "", "accepted",
                        "accepted", "", "", "", "", street])
    rep = evaluate_run(tmp_path, Config(), write=False)
    assert rep["accepted"] == 4 and rep["cross_track_accepted"] == 2
    assert rep["true_accepted"] == 2 and rep["precision"] == pytest.approx(0.5)
    assert "4 accepted (2 across a street only)" in format_report(rep)


def test_a_bag_without_the_input_topics_is_refused(town: dict, real_data: Path) -> None:
    from lc2_core.errors import BagError
    from lc2_core.offline import BagInput, run_offline

    nav2 = real_data / "nav2_odometry" / "nav2_turtlebot.mcap"
    with pytest.raises(BagError, match="has no topic /points"):
        run_offline(BagInput(nav2), town["cfg"], progress=False)


def _glitched_copy(src: Path, dst: Path, topic: str, indices: set[int], shift_ns: int) -> None:
    """Copy a bag, with the header stamps of the ``indices``-th messages on ``topic`` moved
    by ``shift_ns`` (a robot clock glitch; the recorder's log times stay)."""
    from rosbags.rosbag2 import Reader, StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    with Reader(src) as reader, Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        out = {c.id: w.add_connection(c.topic, c.msgtype, typestore=ts)
               for c in reader.connections}
        seen = 0
        for conn, t, raw in reader.messages():
            if conn.topic == topic:
                if seen in indices:
                    msg = ts.deserialize_cdr(raw, conn.msgtype)
                    ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec + shift_ns
                    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 1_000_000_000)
                    raw = ts.serialize_cdr(msg, conn.msgtype)
                seen += 1
            w.write(out[conn.id], t, raw)


def test_two_odometry_stamps_a_day_ahead_cost_two_samples(town: dict) -> None:
    from lc2_core.cli.main import main
    from lc2_core.offline import BagInput, run_offline
    from lc2_core.posegraph.online import OnlinePoseGraph

    day = 86_400 * 1_000_000_000
    bag = town["tmp"] / "glitch_bag"
    _glitched_copy(town["bag"], bag, "/odom", {40, 41}, day)
    clean = run_offline(BagInput(town["bag"]), town["cfg"], progress=False)
    out = town["tmp"] / "glitch"
    assert main(["offline", str(bag), "--db", str(town["db"]), "--config", str(town["config"]),
                 "--out", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    # before the fix: 1 stamp_jump and 112 stamp_backwards, the rest of the drive lost
    assert summary["drops"] == {"stamp_jump": 2}
    assert summary["counts"]["odom"] == clean.counts["odom"]
    assert abs(summary["counts"]["keyframes"] - clean.counts["keyframes"]) <= 1
    assert summary["counts"]["keyframes"] > 60
    graph = OnlinePoseGraph.load(out / "graph.npz")  # no future stamp saved to resume from
    assert graph.stamps.max() <= clean.odom.stamps[-1] + 1e-6


@pytest.mark.parametrize(("options", "message"), [
    ({"points_topic": "/camera/disparity"}, "points topic (--points-topic) /camera/disparity "
                                            "carries sensor_msgs/msg/Image, expected "
                                            "sensor_msgs/msg/PointCloud2"),
    ({"odom_topic": "/gnss/fix"}, "odometry topic (--odom-topic) /gnss/fix carries "
                                  "sensor_msgs/msg/NavSatFix, expected nav_msgs/msg/Odometry"),
    # read as odometry it gave no odometry at all: exit 0 with 0 keyframes
    ({"odom_topic": "/points"}, "odometry topic (--odom-topic) /points carries "
                                "sensor_msgs/msg/PointCloud2"),
    ({"truth_topic": "/points"}, "ground-truth topic (--gt-topic) /points carries"),
])
def test_a_topic_of_the_wrong_type_is_refused(typed_bag: Path, options: dict,
                                              message: str) -> None:
    from lc2_core.errors import BagError
    from lc2_core.offline import BagInput

    assert sum(1 for _ in BagInput(typed_bag).events()) == 10  # the right topics read
    with pytest.raises(BagError, match=re.escape(message)):
        next(iter(BagInput(typed_bag, **options).events()))
    with pytest.raises(BagError, match="disparity topic"):
        next(iter(BagInput(typed_bag, disparity_topic="/odom").events(camera_queries=True)))


def test_initial_pose_option(town: dict) -> None:
    """``--initial-pose``: the true start pose localizes the graph at the first keyframe (its
    corrected pose is the given one); a start pose 300 m off is outvoted: the loops (sigma
    3 m) disagree with it in a row, and the batch re-solve they trigger drops it."""
    from lc2_core.cli.main import main
    from lc2_core.geometry import yaw_of
    from lc2_core.offline import BagInput, run_offline

    tight = {**TINY, "pose_graph": {**TINY["pose_graph"], "loop_sigma": 3.0}}
    config = town["tmp"] / "tight.yaml"
    config.write_text(json.dumps(tight))
    cfg = config_from_dict({**tight, "database": {"path": str(town["db"])}})
    base = run_offline(BagInput(town["bag"]), cfg, progress=False)
    assert base.truth is not None
    start = base.truth.poses[0]

    def keyframe_error(kf: Trajectory) -> float:
        at = np.searchsorted(base.truth.stamps, kf.stamps - 1e-6)
        d = kf.poses[:, :2, 3] - base.truth.poses[at, :2, 3]
        return float(np.sqrt(np.mean(np.sum(d ** 2, axis=1))))

    runs = {}
    for name, offset in (("true", 0.0), ("off", 300.0)):
        out = town["tmp"] / f"initial_{name}"
        x, y = start[0, 3] + offset, start[1, 3]
        rc = main(["offline", str(town["bag"]), "--db", str(town["db"]), "--config",
                   str(config), "--out", str(out), "--no-progress", "--no-plots",
                   "--initial-pose", str(x), str(y), str(yaw_of(start))])
        assert rc == 0
        runs[name] = (json.loads((out / "summary.json").read_text())["counts"],
                      read_tum(out / "corrected.tum"), read_tum(out / "keyframes_corrected.tum"))
    base_error = keyframe_error(base.keyframes_corrected)
    counts, corrected, kf = runs["true"]
    assert counts["initial_pose.held"] == counts["initial_pose.localized"] == 1
    np.testing.assert_allclose(corrected.poses[0][:3, 3], start[:3, 3], atol=1e-3)
    assert keyframe_error(kf) < base_error + 0.5, (keyframe_error(kf), base_error)
    counts, corrected, kf = runs["off"]
    assert counts["initial_pose.localized"] == 1
    assert np.linalg.norm(corrected.poses[0][:2, 3] - start[:2, 3]) == pytest.approx(300.0,
                                                                                      abs=1e-3)
    assert counts["accepted"] > 3
    assert keyframe_error(kf) < base_error + 1.0, (keyframe_error(kf), base_error)

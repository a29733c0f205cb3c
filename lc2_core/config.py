"""Typed, validated configuration: one tree for the CLI and for the ROS parameters.

The tree is a :class:`Config` of sections (``sensor``, ``projection``, ...), each a frozen
dataclass whose fields carry their bounds in ``metadata``. :func:`load_config` reads
``config/lc2.yaml`` (or any YAML with a subset of the keys) over the defaults and rejects
unknown keys, wrong types and out-of-range values with a :class:`~lc2_core.errors.ConfigError`
that names the dotted key and the offending value.

The ROS nodes declare the flattened keys (:func:`flatten`: ``section.field``) of the
sections they use, so the same YAML, nested under ``<node>: ros__parameters:``, serves
``--ros-args --params-file``.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from lc2_core.errors import ConfigError

__all__ = [
    "MOVED_KEYS",
    "BagsConfig",
    "CameraConfig",
    "Config",
    "DatabaseConfig",
    "DemoConfig",
    "DepthConfig",
    "EvalConfig",
    "KeyframeConfig",
    "ModelConfig",
    "NodesConfig",
    "PoseGraphConfig",
    "ProjectionConfig",
    "RegistrationConfig",
    "RetrievalConfig",
    "SensorConfig",
    "SimConfig",
    "SimMonoConfig",
    "TrainConfig",
    "check_key",
    "config_from_dict",
    "config_to_dict",
    "default_config_path",
    "describe_field",
    "flatten",
    "flatten_mapping",
    "is_ros_form",
    "load_config",
    "render_yaml",
    "unflatten",
]


def _p(default: Any, doc: str, **bounds: Any) -> Any:
    """A dataclass field with a docstring and optional bounds (ge, gt, le, lt, choices)."""
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata={"doc": doc, **bounds})
    return field(default=default, metadata={"doc": doc, **bounds})


@dataclass(frozen=True)
class SensorConfig:
    """The LiDAR: a preset name, or a custom beam-elevation table."""

    preset: str = _p("os1-64", "Sensor preset (see lc2_core.sensors.PRESETS) or 'custom'.")
    beam_elevations_deg: list[float] = _p(
        [], "Custom beam elevations, top row first, degrees (only with preset 'custom')."
    )
    columns: int = _p(0, "Columns per revolution; 0 keeps the preset's.", ge=0, le=16384)
    max_range_m: float = _p(0.0, "Sensor maximum range, metres; 0 keeps the preset's.", ge=0.0)


@dataclass(frozen=True)
class ProjectionConfig:
    """Range-image projection (paper eq. 1)."""

    height: int = _p(0, "Rows of the range image; 0 = the sensor's beam count.", ge=0, le=4096)
    width: int = _p(0, "Columns of the range image; 0 = the sensor's columns.", ge=0, le=16384)
    min_range_m: float = _p(0.5, "Returns closer than this are dropped (ego vehicle), "
                            "metres.", ge=0.0)
    max_range_m: float = _p(0.0, "Returns beyond this are dropped, metres; 0 = no limit.", ge=0.0)
    use_ring: bool = _p(True, "Use the cloud's ring field for the row when it has one.")


@dataclass(frozen=True)
class CameraConfig:
    """The pinhole camera whose disparity images form the database."""

    width: int = _p(640, "Image width, pixels.", gt=0, le=8192)
    height: int = _p(512, "Image height, pixels.", gt=0, le=8192)
    hfov_deg: float = _p(90.0, "Horizontal field of view, degrees.", gt=0.0, lt=180.0)
    yaw_deg: float = _p(0.0, "Camera yaw relative to the LiDAR x axis (CCW), degrees.",
                        ge=-180.0, le=180.0)
    pitch_deg: float = _p(0.0, "Camera pitch relative to the LiDAR (nose up positive), "
                          "degrees.", ge=-45.0, le=45.0)
    roll_deg: float = _p(0.0, "Camera roll about its forward axis relative to the LiDAR, "
                         "degrees.", ge=-45.0, le=45.0)
    extrinsic_xyz_m: list[float] = _p(
        [0.1, 0.0, -0.1], "Camera optical centre in the LiDAR frame (x, y, z), metres."
    )


@dataclass(frozen=True)
class DepthConfig:
    """The shared depth domain: inverse depth, scale-normalised per image."""

    min_depth_m: float = _p(0.5, "Depths below this are invalid, metres.", gt=0.0)
    max_depth_m: float = _p(80.0, "Depths beyond this are invalid, metres.", gt=0.0)
    clip: float = _p(4.0, "Normalised disparity (disparity / median) is clipped here, then "
                     "divided by it, so images lie in [0, 1].", gt=0.0)


@dataclass(frozen=True)
class ModelConfig:
    """Encoders: backbone, pooling, projection and the inference path."""

    variant: str = _p("light", "Backbone: 'vgg16' (paper, to conv5_3) or 'light'.",
                      choices=("vgg16", "light"))
    pooling: str = _p("netvlad", "Pooling: 'gem' (phase 1) or 'netvlad' (phase 2).",
                      choices=("gem", "netvlad"))
    clusters: int = _p(64, "Number of NetVLAD clusters.", ge=1, le=1024)
    pca_dim: int = _p(256, "Output dimension of the PCA-whitening projection; 0 = none "
                      "(256 float32 = 1 KB per database entry).", ge=0, le=65536)
    input_height: int = _p(32, "Network input height, pixels: the rows spanning input_band_deg.",
                           ge=8, le=2048)
    input_width: int = _p(128, "Network input width, pixels: the columns spanning the camera's "
                          "horizontal FoV.",
                          ge=8, le=8192)
    input_band_deg: list[float] = _p(
        [22.5, -22.5], "Elevation band (top, bottom) of the network input in the camera frame, "
        "degrees; rows the LiDAR does not see are invalid. A trained model's own band replaces it.")
    weights: str = _p("", "Model directory (safetensors + JSON), a shipped model (lc2-light, "
                      "lc2-light-any), or '' / auto: the shipped one that fits sensor.* and "
                      "camera.*.")
    inference: str = _p("auto", "Inference path: auto, eager, bf16 or onnx.",
                        choices=("auto", "eager", "bf16", "onnx"))
    device: str = _p("auto", "auto (CUDA when present), cpu or cuda.",
                     choices=("auto", "cpu", "cuda"))
    threads: int = _p(0, "CPU threads for torch; 0 = torch's default.", ge=0, le=1024)
    tolerance: float = _p(0.02, "Largest L2 distance between a fast path's descriptor and the "
                          "eager fp32 one for 'auto' to accept that path (descriptors are unit "
                          "vectors).", gt=0.0, le=2.0)
    seed: int = _p(0, "Seed of the untrained weights (build_model).", ge=0)


@dataclass(frozen=True)
class DatabaseConfig:
    """The geotagged disparity database."""

    path: str = _p("", "Database directory.")
    index: str = _p("flat", "Search index: flat (exact), ivf or hnsw.",
                    choices=("flat", "ivf", "hnsw"))
    batch_size: int = _p(16, "Images encoded per batch when building.", ge=1, le=4096)
    ivf_nlist: int = _p(0, "IVF lists; 0 = 4 sqrt(N).", ge=0, le=1048576)
    ivf_nprobe: int = _p(32, "IVF lists visited per query.", ge=1, le=1048576)
    hnsw_m: int = _p(32, "HNSW neighbours per node.", ge=2, le=512)
    hnsw_ef_construction: int = _p(80, "HNSW build-time beam width.", ge=1, le=4096)
    hnsw_ef_search: int = _p(64, "HNSW query-time beam width.", ge=1, le=4096)
    geotag_max_gap_s: float = _p(0.5, "Bag builds: an image takes its geotag from fixes / poses "
                                 "at most this far apart in time, seconds.", gt=0.0)
    sgbm_num_disparities: int = _p(64, "Stereo SGBM disparity range, pixels (multiple of 16).",
                                   ge=16, le=1024)
    sgbm_block_size: int = _p(5, "Stereo SGBM block size, pixels (odd).", ge=1, le=31)
    depth_model_width: int = _p(0, "Depth plug-in input width; 0 = the image's.", ge=0,
                                le=8192)
    depth_model_height: int = _p(0, "Depth plug-in input height; 0 = the image's.", ge=0,
                                 le=8192)
    depth_model_output: str = _p("disparity", "What the depth plug-in outputs.",
                                 choices=("disparity", "depth"))


@dataclass(frozen=True)
class RetrievalConfig:
    """Top-N search over the database."""

    top_k: int = _p(5, "Candidates returned per query.", ge=1, le=1000)
    max_distance: float = _p(0.0, "Candidates with an L2 descriptor distance above this are "
                             "dropped; 0 = keep all.", ge=0.0)
    radius_m: float = _p(0.0, "Only geotags within this radius of a position prior, metres; 0 = "
                         "off.",
                         ge=0.0)
    query_crops: int = _p(2, "FoV crops per LiDAR query, yaws 360/n apart from the camera's; an "
                          "entry matches through its best crop. 1 = camera yaw only, 2 = ahead "
                          "and behind.",
                          ge=1, le=64)
    query_jitter_deg: float = _p(0.0, "Also encode each query crop at +- this yaw, degrees, for "
                                 "headings a few degrees off (3x the crops and encoder time); 0 = "
                                 "no extra crops.",
                                 ge=0.0, le=45.0)
    min_valid_fraction: float = _p(0.05, "LiDAR range images with a smaller fraction of valid "
                                   "pixels (finite, range > 0) send no query (dropped as "
                                   "sparse_range_image); 0 = no check.", ge=0.0, le=1.0)
    initial_pose_sigmas: float = _p(3.0, "After an initial pose, queries search only geotags "
                                    "within this many of its position sigmas (until the pose "
                                    "graph is localized).", gt=0.0)
    initial_pose_min_radius_m: float = _p(10.0, "Smallest radius of that search, metres (a tight "
                                          "initial pose must still reach the geotags around "
                                          "it).", ge=0.0)
    initial_pose_max_radius_m: float = _p(100.0, "Largest radius of that search, metres; a looser "
                                          "initial pose is searched this far.", gt=0.0)
    sequence_window_m: float = _p(100.0, "Rank a LiDAR query's candidates also by the queries "
                                  "behind it, over this much odometry, metres; 0 = by its own "
                                  "view only.", ge=0.0)
    sequence_candidates: int = _p(50, "Candidates of a query's own view that the sequence "
                                  "re-ranks; the top_k returned come from them.", ge=1, le=1000)
    sequence_radius_m: float = _p(8.0, "A past query matches the database within this of where "
                                  "a candidate puts it, metres (odometry drift, geotag noise, "
                                  "the database's spacing).", gt=0.0)
    sequence_heading_deg: float = _p(0.0, "Also lay the best candidates' trails this many "
                                     "degrees either side of their crops' headings (10 helps "
                                     "weak views, see docs); 0 = not.", ge=0.0, le=45.0)


@dataclass(frozen=True)
class KeyframeConfig:
    """Which scans become keyframes."""

    distance_m: float = _p(1.0, "Travelled distance between keyframes, metres.", ge=0.0)
    time_s: float = _p(0.0, "Also a keyframe after this much time, seconds; 0 = distance "
                       "only.", ge=0.0)
    query_distance_m: float = _p(5.0, "Travelled distance between retrieval queries, "
                                 "metres.", ge=0.0)
    max_gap_s: float = _p(2.0, "An odometry stamp this far after the last one, seconds, is a "
                          "jump, dropped until jump_confirm_samples confirm it; 0 = no check.",
                          ge=0.0)
    jump_confirm_samples: int = _p(5, "An odometry jump (beyond max_gap_s, or backwards) becomes "
                                   "the new clock at the Nth consistent sample in a row; the "
                                   "first N-1 are dropped.",
                                   ge=1, le=1000)
    max_speed_mps: float = _p(60.0, "Odometry implying a higher speed, m/s, is a position jump "
                              "and is dropped; 0 = no check.", ge=0.0)
    stamp_tolerance_s: float = _p(0.05, "A scan or loop candidate belongs to the keyframe within "
                                  "this time of its stamp, seconds.", gt=0.0)


@dataclass(frozen=True)
class PoseGraphConfig:
    """GTSAM pose graph and loop rejection (paper section III-D)."""

    mode: str = _p("planar", "planar: loops fix x, y and yaw, odometry carries height, roll and "
                   "pitch (ground robots); 3d: all six DoF are solved (loops fix height with "
                   "loop_use_altitude).", choices=("planar", "3d"))
    odom_sigma: float = _p(0.1, "Odometry between-factor sigma, metres (and rad unless "
                           "odom_rot_sigma is set); 0.1 = the paper's variance 1e-2.",
                           gt=0.0)
    odom_rot_sigma: float = _p(0.0, "Rotation sigma of the odometry factors, rad; 0 = odom_sigma "
                               "for both (the paper's isotropic 1e-2).", ge=0.0)
    adapt_odom_rot_sigma: bool = _p(True, "With odom_rot_sigma 0: re-solve with the rotation "
                                    "sigma the accepted loops support (rigid-fit residual "
                                    "variogram), 0.1-1 x odom_sigma.")
    loop_sigma: float = _p(100.0, "Loop-factor sigma, metres; 100 = the paper's variance "
                           "1e4.", gt=0.0)
    geotag_sigma: float = _p(0.1, "Prior sigma tying geotag variables to their geotags, metres.",
                             gt=0.0)
    loop_position_only: bool = _p(True, "Loops constrain position only (no geotag heading).")
    rejection: str = _p("information", "Loop rejection: information, gnc, pcm or none.",
                        choices=("information", "gnc", "pcm", "none"))
    information_threshold: float = _p(0.0, "Reject loops whose information-diagonal L2 norm "
                                      "is below this; 0 = automatic.", ge=0.0)
    max_iterations: int = _p(100, "Levenberg-Marquardt iterations per solve.", ge=1, le=100000)
    loop_inlier_radius_m: float = _p(15.0, "Consistency scale of a geotag loop, metres: a loop "
                                     "whose residual (normalised by its predicted uncertainty) is "
                                     "beyond this is an outlier.",
                                     gt=0.0)
    loop_use_altitude: bool = _p(False, "mode 3d: loops constrain height too; false: "
                                 "horizontal only (GNSS altitude is poor, odometry height "
                                 "is good).")
    loop_chi2_probability: float = _p(0.99, "Relative-pose loops (g2o graphs): chi-square "
                                      "probability of the inlier gate.", gt=0.0, lt=1.0)
    loop_kernel: str = _p("huber", "Robust kernel of loop factors while testing them.",
                          choices=("huber", "cauchy", "none"))
    loop_rot_sigma: float = _p(0.5, "Rotation sigma of full-pose loops, rad (geotag yaw known and "
                               "loop_position_only false).", gt=0.0)
    loop_top_k: int = _p(1, "Matches per query turned into loops (those ranked below this).",
                         ge=1, le=1000)
    max_descriptor_distance: float = _p(0.0, "Descriptor-distance gate before the graph: "
                                        "loops with a larger distance are rejected; 0 = off.",
                                        ge=0.0)
    rejection_rounds: int = _p(5, "Rounds of optimise / test / re-select loops.", ge=1, le=100)
    anchor_sigma_m: float = _p(1000.0, "Position sigma of the weak prior on the first keyframe, "
                               "metres (fixes the gauge before any loop).", gt=0.0)
    anchor_rot_sigma: float = _p(3.0, "Yaw sigma of that prior, rad.", gt=0.0)
    anchor_tilt_sigma: float = _p(0.01, "Roll / pitch sigma of that prior, rad: odom z is up "
                                  "(REP-105), so tilt is known; loose, a tight loop_sigma lets "
                                  "geotag altitude noise pitch the graph.", gt=0.0)
    pcm_drift: float = _p(0.05, "PCM: odometry drift allowed per metre travelled between two "
                          "loops' keyframes (fraction, 0.05 = 5 %).", ge=0.0)
    consistency_gate: bool = _p(True, "Refuse loops the odometry cannot carry onto their geotags "
                                "by one rigid motion, or whose fit is not pinned down (one "
                                "straight street); any rejection but none.")
    consistency_window_m: float = _p(250.0, "Consistency gate: a loop is judged with the loops "
                                     "within this odometry path length of it, metres.", gt=0.0)
    consistency_drift: float = _p(0.05, "Consistency gate: odometry drift allowed per metre of "
                                  "path from the window's centre (fraction), added to "
                                  "loop_inlier_radius_m.", ge=0.0)
    consistency_min_loops: int = _p(4, "Consistency gate: fewest agreeing loops that make a "
                                    "fit.", ge=2, le=10000)
    consistency_min_extent_m: float = _p(20.0, "Consistency gate: the agreeing loops' keyframes "
                                         "must spread this far across their main direction, "
                                         "metres.", ge=0.0)
    consistency_min_turn_deg: float = _p(30.0, "Consistency gate: the agreeing loops' keyframes' "
                                         "odometry headings must span this, degrees (the robot "
                                         "turned).", ge=0.0, le=180.0)
    consistency_ambiguity: float = _p(0.25, "Consistency gate: a window whose left-out loops make "
                                      "a second fit with this fraction of the best fit's loops is "
                                      "ambiguous (all refused).",
                                      gt=0.0, le=1.0)
    consistency_nfa: float = _p(0.01, "Consistency gate: a fit counts only when random "
                                "geotags would agree as closely less often than this (number "
                                "of false alarms).", gt=0.0)
    consistency_cross_track: bool = _p(True, "Consistency gate: on a straight street, loops "
                                       "that agree across it constrain the position across "
                                       "it only, once other loops fix the map frame.")
    lost_after_loops: int = _p(10, "Localization state: lost once this many judged loops in "
                               "a row (after the last accepted one) disagree with the "
                               "solution.", ge=1, le=100000)
    max_loops_per_keyframe: int = _p(20, "Loop candidates kept per keyframe; more are dropped "
                                     "(counted as loops_per_keyframe), so a flood cannot grow the "
                                     "graph without bound.", ge=1, le=100000)
    online_check_every: int = _p(10, "Online: rerun the rejection every this many keyframes "
                                 "(and whenever loops are pending).", ge=1)
    online_min_loops: int = _p(5, "Online: loops held before the first (bootstrap) solve; "
                               "twice this many rejected in a row trigger a batch re-solve.",
                               ge=1)
    online_min_span_m: float = _p(100.0, "Online: the bootstrap also waits until the held loops' "
                                  "keyframes span this odometry distance, metres (heading is "
                                  "unobservable from clustered loops); 0 = off.", ge=0.0)
    online_max_checks: int = _p(10, "Online: most loops re-tested per scheduled run (bounds "
                                "the cost per keyframe).", ge=0)
    full_resolution_keyframes: int = _p(1000, "Online: newest keyframes kept in iSAM2; older "
                                        "ones are merged into a prior (poses frozen), 0 = "
                                        "never (bounds cost on long drives), keyframes.",
                                        ge=0)
    isam_relinearize_skip: int = _p(10, "iSAM2 relinearisation interval, updates.", ge=1)
    isam_relinearize_threshold: float = _p(0.1, "iSAM2 relinearises a variable whose update "
                                           "exceeds this (tangent-space norm).", gt=0.0)
    initial_pose_max_sigma_m: float = _p(3.0, "An initial pose with a position sigma up to this, "
                                         "metres (and initial_pose_max_yaw_sigma), localizes the "
                                         "graph; a looser one only seeds it.", gt=0.0)
    initial_pose_max_yaw_sigma: float = _p(0.35, "Yaw sigma of an initial pose that localizes "
                                           "the graph by itself, rad.", gt=0.0)


@dataclass(frozen=True)
class NodesConfig:
    """ROS-only settings shared by the nodes: frames and QoS."""

    map_frame: str = _p("map", "Global frame (REP-105).")
    odom_frame: str = _p("odom", "Odometry frame (REP-105).")
    base_frame: str = _p("base_link", "Robot body frame (REP-105).")
    qos_depth: int = _p(10, "History depth of subscriptions and publishers.", ge=1, le=10000)
    reliable: bool = _p(True, "Publish reliably (a best-effort subscriber still matches).")
    publish_tf: bool = _p(True, "Also publish map -> odom on /tf (tf2_msgs/TFMessage) once "
                          "localized.")
    adopt_odom_frames: bool = _p(False, "Use the odometry's own frame ids instead of dropping "
                                 "odometry whose frames are not odom_frame -> base_frame.")
    transform_tolerance_s: float = _p(1.0, "map -> odom on /tf is stamped this many seconds "
                                      "after the odometry it answers, as AMCL's "
                                      "transform_tolerance.", ge=0.0, le=10.0)
    diagnostics_period_s: float = _p(1.0, "Period of /diagnostics status, seconds.", gt=0.0)
    points_sensor_qos: bool = _p(True, "Subscribe to points with the sensor-data profile (best "
                                 "effort, matches any publisher); false = reliable.")
    odom_sensor_qos: bool = _p(False, "Subscribe to odom best effort (for a best-effort "
                               "odometry publisher); false = reliability of nodes.reliable.")
    odom_qos_depth: int = _p(1000, "History depth of the odom subscriptions: odometry is frequent "
                             "(50-100 Hz) and every sample counts, so a solve that blocks the "
                             "node must not lose any.",
                             ge=1, le=100000)
    max_points: int = _p(2000000, "Clouds with more points are dropped before decoding.",
                         ge=1)
    pending_scans: int = _p(20, "Scans held while waiting for the odometry at their stamp.",
                            ge=1, le=1000)
    max_candidates_per_message: int = _p(100, "A loop-candidate message with more rows is "
                                         "dropped whole (too_many_candidates); retrieval "
                                         "sends retrieval.top_k rows per query.",
                                         ge=1, le=1000000)
    pending_candidates: int = _p(20, "Loop-candidate messages held while waiting for the "
                                 "odometry at their stamp.", ge=1, le=10000)
    graph_path: str = _p("", "Pose-graph file: reloaded at start when it exists, written by the "
                         "lc2/save_graph service and at shutdown; '' = no persistence.")
    path_period_s: float = _p(1.0, "lc2/path (all corrected keyframes) and lc2/loops are "
                              "published at this period while keyframes or loops are added, "
                              "seconds.",
                              gt=0.0)
    path_max_poses: int = _p(10000, "lc2/path holds at most this many keyframes, evenly "
                             "spaced (the first and latest always); 0 = all.",
                             ge=0, le=10000000)
    pose_graph_solver: str = _p("process", "Where the pose-graph node solves: 'process' (a child "
                                "process, so no solve stalls the nodes) or 'inline' (in its "
                                "callbacks).", choices=("process", "inline"))
    solver_nice: int = _p(10, "Niceness the pose-graph worker process adds to its own, so its "
                          "solves yield the CPU to the nodes' hot path; 0 = the same.",
                          ge=0, le=19)
    solver_timeout_s: float = _p(30.0, "Longest wait for the pose-graph worker (start, services, "
                                 "graph load / save); a late request is withdrawn, seconds.",
                                 gt=0.0, le=3600.0)
    correction_event_m: float = _p(0.2, "A solution that moves the corrected pose by more than "
                                   "this is announced ('correction' on lc2/localization_event), "
                                   "metres.", ge=0.0)
    correction_event_deg: float = _p(1.0, "A solution that turns the corrected pose by more than "
                                     "this is announced too, degrees.", ge=0.0, le=180.0)
    camera_queries: bool = _p(False, "The encoder node also encodes camera/disparity images "
                              "(camera queries).")
    log_throttle_s: float = _p(10.0, "Each kind of problem is logged at most once per this "
                               "period, seconds (with a count of the suppressed ones).", gt=0.0)


@dataclass(frozen=True)
class TrainConfig:
    """Two-phase encoder training (paper section III-C): GeM + contrastive, NetVLAD + triplet."""

    seed: int = _p(0, "Seed of weights, sampling and augmentation (reproducible runs).", ge=0)
    sessions: list[str] = _p([], "Sessions trained on; empty = every session of the dataset.")
    max_x_m: float = _p(0.0, "Only places with map x below this are trained on (a spatial "
                        "hold-out), metres; 0 = no limit.")
    psi_range_m: float = _p(30.0, "Maximum effective range of a sensor's interest area for psi, "
                            "metres.",
                            gt=0.0)
    tau: float = _p(0.5, "Contrastive-loss margin tau (the paper's 0.5).", gt=0.0)
    scale_aug: float = _p(0.2, "Disparity scale augmentation r: factor in [1-r, 1+r].",
                          ge=0.0, lt=1.0)
    fov_crops: int = _p(8, "FoV crops of the range panorama (the paper's eight).", ge=1, le=64)
    sensor_variants: int = _p(1, "Range inputs per place: the dataset's LiDAR plus n - 1 sensors "
                              "cut from its rows (presets, random beam tables); one is drawn per "
                              "place each epoch.", ge=1, le=16)
    phase1_epochs: int = _p(3, "Phase-1 (GeM, contrastive) epochs.", ge=0)
    phase1_places: int = _p(8, "Places per phase-1 batch (each with its neighbours).", ge=2)
    phase1_lr: float = _p(1e-3, "Phase-1 Adam learning rate.", gt=0.0)
    phase1_lr_final: float = _p(1.0, "Phase-1 learning rate at the last step as a fraction of "
                                "phase1_lr, reached by a per-step cosine decay; 1 = constant.",
                                gt=0.0, le=1.0)
    phase2_epochs: int = _p(3, "Phase-2 (NetVLAD, triplet) epochs.", ge=0)
    phase2_batch: int = _p(8, "Triplets per phase-2 batch.", ge=1)
    phase2_lr: float = _p(1e-4, "Phase-2 Adam learning rate.", gt=0.0)
    margin: float = _p(0.1, "Triplet margin m (the paper's 0.1).", gt=0.0)
    positive_m: float = _p(10.0, "Positives lie within this distance, metres.", gt=0.0)
    negative_m: float = _p(25.0, "Negatives lie beyond this distance, metres.", gt=0.0)
    negatives: int = _p(5, "Hard negatives per triplet (from cached descriptors).", ge=1)
    kmeans_samples: int = _p(20000, "Local features sampled for the NetVLAD k-means.", ge=16)
    vlad_alpha_scale: float = _p(0.1, "Scale of the NetVLAD soft-assignment sharpness at "
                                 "initialisation (1 = the NetVLAD paper's, nearly hard).", gt=0.0)
    steps_per_epoch: int = _p(0, "Batches per epoch; 0 = one pass over the places.", ge=0)
    max_places: int = _p(0, "Use at most this many places per session; 0 = all.", ge=0)
    weight_decay: float = _p(1e-4, "Adam weight decay.", ge=0.0)
    threads: int = _p(2, "CPU threads for training; 0 = torch's default.", ge=0, le=1024)


@dataclass(frozen=True)
class EvalConfig:
    """Place-recognition evaluation (lc2 eval recall)."""

    thresholds_m: list[float] = _p([10.0, 25.0], "Ground-truth distance thresholds, metres.")
    max_n: int = _p(25, "Longest recall@N curve.", ge=1, le=10000)
    batch_size: int = _p(32, "Images encoded per batch.", ge=1, le=4096)


@dataclass(frozen=True)
class BagsConfig:
    """Bag tools: lc2 replay and lc2 record."""

    replay_rate: float = _p(1.0, "Replay speed factor; 0 = as fast as possible.", ge=0.0)
    qos_depth: int = _p(100, "History depth of replay publishers; 0 = keep all.",
                        ge=0, le=1000000)
    reliable: bool = _p(True, "Replay publishers and record subscriptions are reliable.")
    clock_hz: float = _p(100.0, "Rate of /clock (bag time) while replaying with --clock.",
                         gt=0.0, le=10000.0)
    ack_timeout_s: float = _p(1.0, "Replay waits up to this long, seconds, for subscribers to "
                              "acknowledge after every qos_depth messages on a topic (at rate "
                              "0 only) and at the end.", ge=0.0)
    wait_subscribers_s: float = _p(0.0, "Before replaying, wait up to this long, seconds, for a "
                                   "subscriber on every topic; 0 = do not wait.", ge=0.0)
    discovery_period_s: float = _p(0.5, "Record: how often the graph is polled for the requested "
                                   "topics, seconds.", gt=0.0)
    record_qos_depth: int = _p(0, "History depth of record subscriptions; 0 = keep all, so a "
                               "burst is never overwritten before it is written.",
                               ge=0, le=1000000)
    record_flush_s: float = _p(1.0, "Record: the open MCAP chunk is flushed to disk at least this "
                               "often, seconds, so a crashed recorder loses at most about this "
                               "much.", gt=0.0, le=60.0)


@dataclass(frozen=True)
class SimConfig:
    """Synthetic town and sessions (lc2 sim): world, trajectories, LiDAR, odometry, GNSS."""

    seed: int = _p(0, "Seed of the town and every session (same seed -> identical data).",
                   ge=0)
    sessions: list[str] = _p(["day1", "day2", "night"],
                             "Sessions to drive; a name containing 'night' is a night session.")
    database_session: str = _p("day2", "The database session (drives the reference route).")
    blocks_x: int = _p(5, "Town size: blocks east-west.", ge=1, le=64)
    blocks_y: int = _p(5, "Town size: blocks north-south.", ge=1, le=64)
    block_min_m: float = _p(45.0, "Smallest block side, metres.", gt=10.0)
    block_max_m: float = _p(80.0, "Largest block side, metres.", gt=10.0)
    street_width_m: float = _p(12.0, "Street width between blocks (curb to curb), metres.",
                               ge=6.0)
    open_block_fraction: float = _p(0.15, "Fraction of blocks that are parks / open lots.",
                                    ge=0.0, le=1.0)
    route_length_m: float = _p(1000.0, "Length driven by each session, metres.", gt=0.0)
    route_shape: str = _p("loop", "Reference route: 'loop' (street centre lines around blocks) or "
                          "'curvy' (a smooth random closed curve, the town carved around it: "
                          "streets at angles).",
                          choices=("loop", "curvy"))
    trajectory_file: str = _p("", "Drive this TUM / KITTI trajectory's shape instead of a "
                              "street loop (the town is carved around it); '' = street loop.")
    trajectory_format: str = _p("auto", "Format of trajectory_file (auto: .tum/.txt with 8 "
                                "columns = TUM, 12 = KITTI).", choices=("auto", "tum", "kitti"))
    scan_spacing_m: float = _p(1.0, "Travelled distance between LiDAR scans, metres (used when "
                               "scan_rate_hz is 0).", gt=0.0)
    scan_rate_hz: float = _p(0.0, "Fixed scan rate (real sensors: 10); 0 = one scan per "
                             "scan_spacing_m.", ge=0.0, le=100.0)
    image_spacing_m: float = _p(5.0, "Travelled distance between camera images, metres.", gt=0.0)
    speed_mps: float = _p(6.0, "Mean driving speed, m/s.", gt=0.0, le=40.0)
    lane_offset_m: float = _p(1.5, "Largest lateral offset of a session from the street centre "
                              "line, metres.", ge=0.0, le=3.0)
    reverse_fraction: float = _p(0.3, "Query sessions drive this fraction of their length "
                                 "back the other way after a U-turn.", ge=0.0, le=0.9)
    car_presence: float = _p(0.75, "Probability a parking slot holds a car in a session.",
                             ge=0.0, le=1.0)
    car_shift_m: float = _p(1.0, "Parked cars move by up to this between sessions, metres.", ge=0.0)
    sensor_height_m: float = _p(1.8, "LiDAR height above the road, metres.", gt=0.0)
    camera_scale: float = _p(0.5, "Rendered images are camera.width/height x this (0.5: "
                             "320 x 256; the encoder sees 64 x 256).", gt=0.0, le=1.0)
    camera_max_depth_m: float = _p(150.0, "Beyond this the camera sees sky (depth 0), "
                                   "metres.", gt=0.0)
    lidar_range_noise_m: float = _p(0.02, "LiDAR range noise sigma, metres.", ge=0.0)
    lidar_dropout: float = _p(0.01, "LiDAR random dropout probability per return.",
                              ge=0.0, le=1.0)
    lidar_grazing_cos: float = _p(0.12, "Returns at incidence cosines below this drop out "
                                  "increasingly (grazing angles).", ge=0.0, lt=1.0)
    lidar_min_signal: float = _p(0.004, "Returns weaker than this (reflectivity x cos / "
                                 "(range / max_range)^2 scale) are lost: far, dark surfaces.",
                                 ge=0.0)
    odom_yaw_drift_deg: float = _p(0.05, "Odometry yaw random walk, degrees per sqrt(metre).",
                                   ge=0.0)
    odom_yaw_bias_deg_per_m: float = _p(0.005, "Odometry yaw-rate bias sigma, degrees per "
                                        "metre.", ge=0.0)
    odom_scale_bias: float = _p(0.01, "Odometry translation-scale bias sigma (1 = 100 %).",
                                ge=0.0, lt=0.5)
    odom_scale_drift: float = _p(0.001, "Odometry scale random walk per sqrt(metre).",
                                 ge=0.0)
    odom_heading_error_deg: float = _p(0.0, "Initial heading error of the odometry frame "
                                       "(the paper's setting: 30).", ge=-180.0, le=180.0)
    gnss_sigma_m: float = _p(2.0, "GNSS geotag horizontal noise sigma, metres (vertical x 1.5).",
                             ge=0.0)
    gnss_outlier_fraction: float = _p(0.03, "Fraction of geotags that are outliers.",
                                      ge=0.0, le=1.0)
    gnss_outlier_sigma_m: float = _p(20.0, "Horizontal sigma of outlier geotags, metres.", ge=0.0)
    gnss_yaw_sigma_deg: float = _p(2.0, "Noise sigma of the geotag heading, degrees.", ge=0.0)
    origin_lat: float = _p(36.3725, "Geodetic origin of the map frame: latitude, degrees (KAIST).",
                           ge=-90.0, le=90.0)
    origin_lon: float = _p(127.3622, "Geodetic origin: longitude, degrees.", ge=-180.0, le=180.0)
    origin_alt: float = _p(60.0, "Geodetic origin: ellipsoidal height, metres.")
    start_stamp: float = _p(1700000000.0, "Time of the first scan of the first session, Unix "
                            "seconds; later sessions start an hour apart.", ge=0.0)
    write_bags: bool = _p(True, "Write a rosbag2 (mcap) per session.")
    write_png: bool = _p(True, "Write the overview PNG and example pairs.")
    examples: int = _p(4, "Example pairs (range image beside disparity) in the PNG.", ge=0,
                       le=32)
    workers: int = _p(0, "Processes rendering sessions in parallel; 0 = one per CPU (at most "
                      "one per session). The data do not depend on it.", ge=0, le=256)


@dataclass(frozen=True)
class SimMonoConfig:
    """Monocular-depth error model of the simulated camera (disparity = a network's guess)."""

    scale_log_range: float = _p(0.3, "Per-image unknown scale: exp(U(-r, r)) (0.3: x0.74..1.35).",
                                ge=0.0, le=3.0)
    day_noise: float = _p(0.06, "Day: per-pixel log-depth noise sigma.", ge=0.0)
    night_noise: float = _p(0.15, "Night: per-pixel log-depth noise sigma.", ge=0.0)
    day_distortion: float = _p(0.1, "Day: amplitude of the smooth low-frequency log-depth "
                               "distortion.", ge=0.0)
    night_distortion: float = _p(0.25, "Night: smooth distortion amplitude.", ge=0.0)
    day_gamma: float = _p(0.1, "Day: depth-compression exponent spread (depth^(1-g), g in "
                          "[0, this]): far things look nearer.", ge=0.0, lt=1.0)
    night_gamma: float = _p(0.15, "Night: depth-compression exponent spread.", ge=0.0, lt=1.0)
    day_blur: float = _p(0.006, "Day: edge blur sigma as a fraction of the image width.",
                         ge=0.0)
    night_blur: float = _p(0.015, "Night: edge blur sigma (fraction of width).", ge=0.0)
    edge_shift: float = _p(0.006, "Displacement of depth edges (fraction of width; x2 at "
                           "night).", ge=0.0)
    thin_structure: float = _p(0.012, "Structures thinner than this fraction of the width "
                               "vanish into the background.", ge=0.0)
    night_dropout: float = _p(0.08, "Night: fraction of the image lost in dark blobs "
                              "(invalid).", ge=0.0, le=1.0)
    night_far_noise: float = _p(0.25, "Night: extra log-depth noise far away (scaled by "
                                "depth / 50 m): unlit distance.", ge=0.0)


@dataclass(frozen=True)
class DemoConfig:
    """``make demo`` (the live demo of the ROS nodes) and the run reports (lc2 offline)."""

    cache_dir: str = _p("cache", "Generated town and database are cached here (relative to the "
                        "working directory), keyed by their config and code version.")
    out_dir: str = _p("out/demo", "Where the demo writes its report, plots and recordings.")
    query_session: str = _p("night", "Session replayed through the live nodes.")
    route_length_m: float = _p(600.0, "Length of the demo's drives through the town, metres "
                               "(replaces sim.route_length_m for the demo; 0 keeps it).",
                               ge=0.0)
    replay_rate: float = _p(1.0, "Replay speed of the query session (x recorded speed; 1 = real "
                            "time, so the latencies are a robot's).",
                            gt=0.0, le=100.0)
    drain_timeout_s: float = _p(120.0, "After the replay, wait up to this long, seconds, for the "
                                "nodes to finish the queued messages.", gt=0.0)
    start_timeout_s: float = _p(120.0, "Wait up to this long for the nodes to come up, seconds.",
                                gt=0.0)
    launch: str = _p("per_node", "How lc2 launch runs the nodes: an in-process executor "
                     "(per_node, single, multi: lc2 launch --executor) or processes (lc2 "
                     "launch --processes).", choices=("per_node", "single", "multi",
                                                      "processes"))
    loop_true_m: float = _p(10.0, "Reports: a loop is true when the keyframe's ground-truth "
                            "position lies within this distance of the matched geotag, "
                            "metres.", gt=0.0)
    recall: bool = _p(True, "Also run lc2 eval recall (database vs query session) for the "
                      "recall@N plot.")


@dataclass(frozen=True)
class RegistrationConfig:
    """Scan-to-image registration of loops (the query's offset across the image's view).

    ``lc2_core.registration``: from the query scan and the database image's monocular depth.
    """

    enabled: bool = _p(False, "Register each loop's scan to its database image and move the loop "
                       "target by the across-view offset (needs the images' disparity; lc2 eval "
                       "loops --register).")
    camera_height_m: float = _p(1.7, "Height of the database camera above the road, metres "
                                "(scales its monocular depth from the road's known depth).", gt=0.0)
    min_height_m: float = _p(0.6, "Structure points: lowest height above the road, metres.", ge=0.0)
    max_height_m: float = _p(4.0, "Structure points: highest height above the road, "
                             "metres.", gt=0.0)
    max_depth_m: float = _p(40.0, "Image points farther than this are not used, metres (monocular "
                            "depth error grows with depth).", gt=0.0)
    max_scan_range_m: float = _p(50.0, "Scan points farther than this are not used, "
                                 "metres.", gt=0.0)
    resolution_m: float = _p(0.25, "Cell size of the bird's-eye search grid, metres.", gt=0.0)
    along_search_m: float = _p(8.0, "Search +- this far along the image's view, metres.", ge=0.0)
    across_search_m: float = _p(4.0, "Search +- this far across the image's view (lanes), metres.",
                                ge=0.0)
    yaw_search_deg: float = _p(10.0, "Search +- this yaw around each prior, "
                               "degrees.", ge=0.0, le=90.0)
    yaw_step_deg: float = _p(1.0, "Yaw step of the search, degrees.", gt=0.0)
    truncation_m: float = _p(1.0, "A point's cost is its distance to the nearest scan structure, "
                             "truncated here, metres.", gt=0.0)
    max_points: int = _p(1500, "Image structure points used (a seeded subsample).", ge=10)
    min_image_points: int = _p(200, "Fewer image structure points: not registered.", ge=1)
    min_scan_points: int = _p(300, "Fewer scan structure points: not registered.", ge=1)
    max_calibration_residual: float = _p(0.2, "Road fit of the monocular depth: largest "
                                         "median absolute log-depth residual.", gt=0.0)
    max_score_m: float = _p(0.55, "Largest mean truncated distance of an accepted fit, metres.",
                            gt=0.0)
    wait_s: float = _p(0.5, "retrieval_node: a descriptor whose range image has not arrived waits "
                       "this long for it, seconds, then is answered unregistered.", ge=0.0)


@dataclass(frozen=True)
class Config:
    """The whole configuration tree."""

    sensor: SensorConfig = field(default_factory=SensorConfig)
    projection: ProjectionConfig = field(default_factory=ProjectionConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    database: DatabaseConfig = field(default_factory=DatabaseConfig)
    retrieval: RetrievalConfig = field(default_factory=RetrievalConfig)
    keyframe: KeyframeConfig = field(default_factory=KeyframeConfig)
    pose_graph: PoseGraphConfig = field(default_factory=PoseGraphConfig)
    nodes: NodesConfig = field(default_factory=NodesConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    bags: BagsConfig = field(default_factory=BagsConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    sim_mono: SimMonoConfig = field(default_factory=SimMonoConfig)
    demo: DemoConfig = field(default_factory=DemoConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)


def default_config_path() -> Path:
    """The shipped ``config/lc2.yaml`` (source tree or ``share/lc2`` of an install)."""
    here = Path(__file__).resolve().parent
    for candidate in (here.parent / "config" / "lc2.yaml",
                      here.parent.parent.parent.parent / "share" / "lc2" / "config" / "lc2.yaml"):
        if candidate.is_file():
            return candidate
    raise ConfigError(f"shipped config/lc2.yaml not found next to {here}")


def _check_value(key: str, value: Any, hint: Any, meta: Mapping[str, Any]) -> Any:
    """Coerce and validate one value against its annotation and bounds."""
    origin = typing.get_origin(hint)
    if origin is list:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        (item_hint,) = typing.get_args(hint)
        return [_check_value(f"{key}[{i}]", v, item_hint, {}) for i, v in enumerate(value)]
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
    elif hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
    elif hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{key}: expected a finite number, got {value!r}")
    elif hint is str and not isinstance(value, str):
        raise ConfigError(f"{key}: expected a string, got {value!r}")
    checks: tuple[tuple[str, Callable[[Any, Any], bool], str], ...] = (
        ("ge", lambda v, b: v >= b, ">="), ("gt", lambda v, b: v > b, ">"),
        ("le", lambda v, b: v <= b, "<="), ("lt", lambda v, b: v < b, "<"))
    for name, ok, sym in checks:
        if name in meta and not ok(value, meta[name]):
            raise ConfigError(f"{key}: {value!r} is out of range (must be {sym} {meta[name]})")
    if "choices" in meta and value not in meta["choices"]:
        raise ConfigError(f"{key}: {value!r} is not one of {', '.join(meta['choices'])}")
    return value


#: Keys that moved to another section: old dotted name -> new one (named in the error).
MOVED_KEYS = {"eval.query_crops": "retrieval.query_crops"}


def _build_section(name: str, cls: type, values: Mapping[str, Any]) -> Any:
    if not isinstance(values, Mapping):
        raise ConfigError(f"{name}: expected a mapping of keys, got {values!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(fields))
    moved = [f"{name}.{k} is now {MOVED_KEYS[f'{name}.{k}']}" for k in unknown
             if f"{name}.{k}" in MOVED_KEYS]
    if moved:
        raise ConfigError(f"{name}: {'; '.join(moved)} (the nodes, lc2 offline and lc2 eval "
                          "share it)")
    if unknown:
        raise ConfigError(f"{name}: unknown key(s) {', '.join(f'{name}.{k}' for k in unknown)}; "
                          f"known: {', '.join(fields)}")
    kwargs = {k: _check_value(f"{name}.{k}", v, hints[k], fields[k].metadata)
              for k, v in values.items()}
    return cls(**kwargs)


def check_key(key: str, value: Any) -> Any:
    """Validate one value for the dotted ``key`` (``section.field``) as a config file's would
    be: its type, bounds and choices; returns it coerced (an int for a float key -> float).

    Raises:
        ConfigError: an unknown key, or a value the key does not accept (names the key).
    """
    section, _, name = key.partition(".")
    sections = {f.name: f for f in dataclasses.fields(Config)}
    if section not in sections:
        raise ConfigError(f"{key}: unknown section {section!r}")
    cls = typing.get_type_hints(Config)[section]
    fields = {f.name: f for f in dataclasses.fields(cls)}
    if name not in fields:
        raise ConfigError(f"{key}: unknown key")
    return _check_value(key, value, typing.get_type_hints(cls)[name], fields[name].metadata)


def config_from_dict(data: Mapping[str, Any] | None) -> Config:
    """Build a validated :class:`Config` from a nested mapping (missing keys keep defaults).

    Raises:
        ConfigError: unknown section or key, wrong type, or out-of-range value.
    """
    data = {} if data is None else data
    if not isinstance(data, Mapping):
        raise ConfigError(f"config: expected a mapping of sections, got {type(data).__name__}")
    sections = {f.name: f for f in dataclasses.fields(Config)}
    hints = typing.get_type_hints(Config)
    unknown = sorted(set(data) - set(sections))
    if unknown:
        raise ConfigError(f"config: unknown section(s) {', '.join(unknown)}; "
                          f"known: {', '.join(sections)}")
    return Config(**{k: _build_section(k, hints[k], v or {}) for k, v in data.items()})


def _yaml_problem(exc: yaml.YAMLError) -> str:
    """One line for a YAML error: what and where (PyYAML's own text spans several)."""
    mark = getattr(exc, "problem_mark", None)
    problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
    return problem + (f" at line {mark.line + 1}, column {mark.column + 1}" if mark else "")


def is_ros_form(raw: Any) -> bool:
    """Whether parsed YAML is a ROS parameters file (``<node>: {ros__parameters: ...}`` at
    the top, e.g. the shipped ``/**:`` form) rather than the plain section tree."""
    return isinstance(raw, Mapping) and bool(raw) and all(
        isinstance(v, Mapping) and "ros__parameters" in v for v in raw.values())


def load_config(path: str | Path | None = None,
                overrides: Mapping[str, Any] | None = None) -> Config:
    """Load a YAML config over the defaults, then apply dotted ``overrides``.

    Args:
        path: YAML file; ``None`` loads the shipped ``config/lc2.yaml``. A file written for
            ROS (``<node>: {ros__parameters: {...}}``) is accepted too: its
            ``ros__parameters`` mappings are merged.
        overrides: flat ``{"section.field": value}`` applied last (e.g. from the CLI).

    Raises:
        ConfigError: unreadable YAML or any invalid key or value.
    """
    path = default_config_path() if path is None else Path(path)
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except OSError as exc:
        raise ConfigError(f"cannot read config {path}: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config {path} is not a text (UTF-8) file: {exc.reason} at byte "
                          f"{exc.start}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"config {path} is not valid YAML: {_yaml_problem(exc)}") from exc
    if is_ros_form(raw):
        merged: dict[str, Any] = {}
        for node in raw.values():
            merged.update(flatten_mapping(node["ros__parameters"]))
        raw = unflatten(merged)
    if overrides:
        base = flatten_mapping(raw) if isinstance(raw, Mapping) else {}
        base.update(overrides)
        raw = unflatten(base)
    try:
        return config_from_dict(raw)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def config_to_dict(cfg: Config) -> dict[str, dict[str, Any]]:
    """The nested plain-data form of a config (YAML / JSON serialisable)."""
    return dataclasses.asdict(cfg)


def flatten_mapping(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Flatten nested mappings to dotted keys (``{"a": {"b": 1}} -> {"a.b": 1}``)."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten_mapping(value, f"{dotted}."))
        else:
            out[dotted] = value
    return out


def flatten(cfg: Config) -> dict[str, Any]:
    """``section.field -> value`` for every key: the ROS parameter names."""
    return flatten_mapping(config_to_dict(cfg))


def unflatten(flat: Mapping[str, Any]) -> dict[str, Any]:
    """Inverse of :func:`flatten` for ``section.field`` keys."""
    out: dict[str, Any] = {}
    for key, value in flat.items():
        section, sep, name = key.partition(".")
        if not sep or not name:
            raise ConfigError(f"{key}: expected a 'section.field' key")
        out.setdefault(section, {})[name] = value
    return out


def describe_field(meta: Mapping[str, Any]) -> str:
    """A field's doc plus its bounds and choices (its ``metadata``; e.g. ``doc [>= 1, < 9]``):
    the comment of :func:`render_yaml` and the ROS parameter description, one wording."""
    bounds = [f"{sym} {meta[k]}" for k, sym in (("ge", ">="), ("gt", ">"), ("le", "<="),
                                                 ("lt", "<")) if k in meta]
    if "choices" in meta:
        bounds.append("one of " + "|".join(meta["choices"]))
    return meta.get("doc", "") + (f" [{', '.join(bounds)}]" if bounds else "")


def _yaml_scalar(value: Any) -> str:
    text = yaml.safe_dump(value, default_flow_style=True, width=1000).strip()
    return text.removesuffix("...").strip()


def render_yaml(cfg: Config | None = None, *, ros: bool = True) -> str:
    """The config as commented YAML: every key with its doc and bounds.

    With ``ros`` (the shipped form) the tree sits under ``/**: ros__parameters:`` so the one
    file is both the CLI config and a ROS 2 ``--params-file`` for every lc2 node. Empty lists
    are written as comments: ROS parameter files cannot type an empty sequence.
    """
    cfg = cfg or Config()
    pad = "    " if ros else ""
    lines = ["# lc2 configuration: one tree for the `lc2` CLI and the ROS 2 nodes.",
             "# Generated by `lc2 config show`; every key is optional (defaults apply).", ""]
    if ros:
        lines += ["/**:", "  ros__parameters:"]
    for sec in dataclasses.fields(Config):
        section = getattr(cfg, sec.name)
        doc = (type(section).__doc__ or "").strip().splitlines()[0]
        lines.append(f"{pad}{sec.name}:  # {doc}")
        for f in dataclasses.fields(section):
            value = getattr(section, f.name)
            comment = describe_field(f.metadata)
            entry = f"{f.name}: {_yaml_scalar(value)}"
            if isinstance(value, list) and not value:
                entry = "# " + entry
            lines.append(f"{pad}  {entry}  # {comment}")
    return "\n".join(lines) + "\n"

"""Places of a dataset as training / evaluation views, and their network inputs.

A *place* is one camera image of a session together with the LiDAR scan taken at the same
instant (``image_scan_index``). It offers two views: the camera's disparity image and the
scan rendered into the camera's view (:mod:`lc2_core.frame`) at the camera's heading (the
simultaneous pair) or turned by any of the paper's eight crop yaws -- for the dataset's own
LiDAR and for sensors cut from it (:mod:`lc2_core.train.augment`), the camera view cut to
what that sensor covers. Each view has a ground-truth position and heading in the map, which
:func:`lc2_core.train.psi.psi_matrix` turns into the degree of similarity.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from lc2_core.dataset import Dataset
from lc2_core.frame import camera_yaw_deg
from lc2_core.geometry import yaw_of
from lc2_core.model.encoder import LC2Model, crop_offsets_deg
from lc2_core.model.errors import TrainError
from lc2_core.train.augment import random_table, subsample

__all__ = ["Places", "load_places"]


@dataclass
class Places:
    """Places of one or more sessions.

    Attributes:
        session: (P,) session name of each place.
        image: (P,) image index in its session; scan: (P,) scan index.
        cam_xy, cam_yaw: camera ground-truth position (P, 2) and viewing heading (P,), rad.
        lidar_xy, lidar_yaw: LiDAR ground-truth position (P, 2) and heading (P,), rad.
        disparity_variants: (P, V, h, w) float16 network inputs of the camera views, cut to
            what each of the V sensors covers (:func:`lc2_core.frame.coverage`).
        variants: (P, V, C, h, w) float16 network inputs of the range crops at
            ``crop_yaw_deg`` (relative to the camera yaw; crop 0 is the simultaneous one),
            for V sensors (variant 0 = the dataset's own LiDAR, the others drawn by
            :func:`lc2_core.train.augment.random_table`).
        ranges: (P, C, h, w) and disparity: (P, h, w): the variant in use per place
            (:meth:`draw_sensors`; the dataset's own LiDAR until then).
        crop_yaw_deg: (C,) crop yaw offsets.
        camera_yaw_deg: the camera's yaw in the LiDAR frame; hfov_deg: its FoV.
    """

    session: np.ndarray
    image: np.ndarray
    scan: np.ndarray
    cam_xy: np.ndarray
    cam_yaw: np.ndarray
    lidar_xy: np.ndarray
    lidar_yaw: np.ndarray
    disparity_variants: np.ndarray
    variants: np.ndarray
    crop_yaw_deg: np.ndarray
    camera_yaw_deg: float
    hfov_deg: float
    ranges: np.ndarray = field(init=False)
    disparity: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.own_sensor()

    def __len__(self) -> int:
        return int(self.image.shape[0])

    def draw_sensors(self, rng: np.random.Generator) -> None:
        """Use one sensor variant per place, drawn at random (one epoch's range inputs)."""
        v = self.variants.shape[1]
        if v > 1:
            pick = rng.integers(v, size=len(self))
            self.ranges = self.variants[np.arange(len(self)), pick]
            self.disparity = self.disparity_variants[np.arange(len(self)), pick]

    def own_sensor(self) -> None:
        """Use the dataset's own LiDAR for every place (evaluation)."""
        self.ranges = self.variants[:, 0]
        self.disparity = self.disparity_variants[:, 0]

    def range_view_yaw(self, place: np.ndarray, crop: np.ndarray) -> np.ndarray:
        """Map heading (rad) of range crop ``crop`` of each ``place``."""
        return self.lidar_yaw[place] + np.radians(self.camera_yaw_deg
                                                  + self.crop_yaw_deg[crop])


def load_places(ds: Dataset, sessions: list[str], model: LC2Model, *, crops: int = 1,
                jitter_deg: float = 0.0, max_x_m: float = 0.0, min_x_m: float | None = None,
                max_places: int = 0, sensor_variants: int = 1, seed: int = 0,
                progress: bool = True) -> Places:
    """Read every place of ``sessions`` and prepare its network inputs.

    Args:
        ds: the dataset.
        sessions: session names.
        model: gives the preprocessing (input size, depth domain, disparity rows).
        crops: range crops per place: yaws ``0, 360/crops, ...`` from the camera's yaw,
            each also at +- ``jitter_deg`` when that is not 0 (:func:`crop_offsets_deg`).
        max_x_m: keep places whose camera x is below this (0 = all); ``min_x_m`` keeps
            those at or above it (the complementary hold-out).
        max_places: at most this many places per session, evenly spaced (0 = all).
        sensor_variants: range inputs per place (see :class:`Places`); the drawn sensors
            are seeded by ``seed``.
        progress: show a progress bar.

    Raises:
        TrainError: no places left.
    """
    cam_yaw0 = camera_yaw_deg(ds.camera)
    hfov = ds.camera.hfov_deg
    offsets = crop_offsets_deg(crops, jitter_deg)
    cols: dict[str, list[np.ndarray]] = {k: [] for k in (
        "session", "image", "scan", "cam_xy", "cam_yaw", "lidar_xy", "lidar_yaw",
        "disparity_variants", "variants")}
    rng = np.random.default_rng(seed)
    for name in sessions:
        s = ds.session(name)
        cam = s.camera_gt.poses
        lid = s.gt.poses[s.image_scan_index]
        keep = np.ones(len(cam), dtype=bool)
        if max_x_m:
            keep &= cam[:, 0, 3] < max_x_m
        if min_x_m is not None:
            keep &= cam[:, 0, 3] >= min_x_m
        idx = np.flatnonzero(keep)
        if max_places and idx.size > max_places:
            idx = idx[np.linspace(0, idx.size - 1, max_places).round().astype(int)]
        disp, ranges = [], []
        for i in tqdm(idx, desc=f"prepare {name}", disable=not progress, leave=False):
            image = np.asarray(s.disparity[i])
            pano = np.asarray(s.range_images[s.image_scan_index[i]], dtype=np.float32)
            views = [model.prepare_range_crops(pano, ds.lidar, ds.camera, crops, jitter_deg)]
            cams = [model.prepare_disparity(image, ds.camera, ds.lidar)]
            for _ in range(sensor_variants - 1):
                sub, lidar = subsample(pano, ds.lidar, random_table(rng))
                views.append(model.prepare_range_crops(sub, lidar, ds.camera, crops,
                                                       jitter_deg))
                cams.append(model.prepare_disparity(image, ds.camera, lidar))
            ranges.append(views)
            disp.append(cams)
        h, w = model.input_shape
        cols["session"].append(np.full(idx.size, name, dtype=object).astype(str))
        cols["image"].append(idx)
        cols["scan"].append(s.image_scan_index[idx])
        # camera heading: the optical z axis in the map
        fwd = cam[idx, :3, 2]
        cols["cam_xy"].append(cam[idx, :2, 3])
        cols["cam_yaw"].append(np.arctan2(fwd[:, 1], fwd[:, 0]))
        cols["lidar_xy"].append(lid[idx, :2, 3])
        cols["lidar_yaw"].append(yaw_of(lid[idx]))
        cols["disparity_variants"].append(np.asarray(disp, dtype=np.float16).reshape(
            -1, sensor_variants, h, w))
        cols["variants"].append(np.asarray(ranges, dtype=np.float16).reshape(
            -1, sensor_variants, offsets.size, h, w))
    out = {k: np.concatenate(v) for k, v in cols.items()}
    if out["image"].size == 0:
        raise TrainError(f"no places in sessions {sessions} (max_x_m={max_x_m})")
    return Places(crop_yaw_deg=offsets, camera_yaw_deg=cam_yaw0, hfov_deg=hfov, **out)

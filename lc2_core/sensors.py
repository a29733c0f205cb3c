"""LiDAR sensor models: presets loaded from data, or any beam-elevation table.

A :class:`LidarModel` is what the projection needs: the beam elevations (top row first),
the columns per revolution and the maximum range. Presets live in
``lc2_core/presets/sensors.yaml``; a custom sensor is just its table.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from lc2_core.config import SensorConfig
from lc2_core.errors import ConfigError

__all__ = ["PRESETS_FILE", "LidarModel", "lidar_from_config", "load_presets", "preset"]

PRESETS_FILE = Path(__file__).with_name("presets") / "sensors.yaml"


@dataclass(frozen=True)
class LidarModel:
    """A spinning LiDAR.

    Attributes:
        name: preset or custom name.
        elevations_deg: beam elevations, degrees, top beam (largest) first, shape (beams,).
        columns: azimuth samples per revolution (range-image width).
        max_range_m: maximum range, metres.
        uniform: beams equally spaced between ``fov_up_deg`` and ``fov_down_deg``.
    """

    name: str
    elevations_deg: np.ndarray
    columns: int
    max_range_m: float
    uniform: bool

    @property
    def beams(self) -> int:
        """Number of beams (range-image height)."""
        return int(self.elevations_deg.shape[0])

    @property
    def fov_up_deg(self) -> float:
        """Elevation of the top edge of the top row: half a beam spacing above the top beam."""
        return float(self.elevations_deg[0] + self._half_step())

    @property
    def fov_down_deg(self) -> float:
        """Elevation of the bottom edge of the bottom row."""
        return float(self.elevations_deg[-1] - self._half_step())

    def _half_step(self) -> float:
        if self.beams < 2:
            return 0.5
        return float(self.elevations_deg[0] - self.elevations_deg[-1]) / (self.beams - 1) / 2

    @staticmethod
    def from_table(name: str, elevations_deg: Any, columns: int, max_range_m: float) -> LidarModel:
        """Build a model from a beam-elevation table (any order; stored top first).

        Raises:
            ConfigError: empty table, elevations outside (-90, 90), or bad columns / range.
        """
        table = np.sort(np.asarray(elevations_deg, dtype=np.float64).ravel())[::-1].copy()
        if table.size == 0:
            raise ConfigError(f"sensor {name}: beam-elevation table is empty")
        if not np.all(np.isfinite(table)) or np.any(np.abs(table) >= 90.0):
            raise ConfigError(f"sensor {name}: beam elevations must be finite and in (-90, 90)")
        if columns <= 0:
            raise ConfigError(f"sensor {name}: columns must be > 0, got {columns}")
        if max_range_m <= 0:
            raise ConfigError(f"sensor {name}: max_range_m must be > 0, got {max_range_m}")
        steps = np.diff(table)
        uniform = bool(table.size < 3 or np.allclose(steps, steps.mean(), atol=1e-3))
        return LidarModel(name, table, int(columns), float(max_range_m), uniform)

    @staticmethod
    def from_ouster_json(path: str | Path) -> LidarModel:
        """Read an Ouster sensor-info JSON (``beam_altitude_angles_deg``, ``columns``)."""
        info = json.loads(Path(path).read_text())
        try:
            table = info["beam_altitude_angles_deg"]
            columns = int(info.get("columns", 1024))
        except (KeyError, TypeError) as exc:
            raise ConfigError(f"{path}: not an Ouster sensor-info file ({exc})") from exc
        return LidarModel.from_table(str(info.get("prod_line", "ouster")), table, columns, 120.0)


@cache
def load_presets() -> dict[str, dict[str, Any]]:
    """The preset table from ``presets/sensors.yaml``."""
    return yaml.safe_load(PRESETS_FILE.read_text())


def preset(name: str) -> LidarModel:
    """A preset sensor by name (``os1-64``, ``os1-128``, ``hdl-64e``, ``vlp-16``).

    Raises:
        ConfigError: unknown preset name.
    """
    table = load_presets()
    if name not in table:
        raise ConfigError(f"sensor.preset: unknown preset {name!r}; known: {', '.join(table)}")
    p = table[name]
    if "elevations_deg" in p:
        elev = p["elevations_deg"]
    else:
        half = (p["fov_up_deg"] - p["fov_down_deg"]) / p["beams"] / 2
        # beams sit at row centres so that the fov edges are the rows' outer edges
        elev = np.linspace(p["fov_up_deg"] - half, p["fov_down_deg"] + half, p["beams"])
    return LidarModel.from_table(name, elev, p["columns"], p["max_range_m"])


def lidar_from_config(cfg: SensorConfig) -> LidarModel:
    """The sensor of a config section: its preset (or custom table) with overrides applied."""
    if cfg.preset == "custom":
        if not cfg.beam_elevations_deg:
            raise ConfigError("sensor.beam_elevations_deg: required when sensor.preset is custom")
        return LidarModel.from_table("custom", cfg.beam_elevations_deg,
                                     cfg.columns or 1024, cfg.max_range_m or 120.0)
    if cfg.beam_elevations_deg:
        raise ConfigError("sensor.beam_elevations_deg: only allowed with sensor.preset custom")
    base = preset(cfg.preset)
    return LidarModel.from_table(base.name, base.elevations_deg, cfg.columns or base.columns,
                                 cfg.max_range_m or base.max_range_m)

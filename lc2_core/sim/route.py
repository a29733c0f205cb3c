"""Where the sessions drive: a street loop (or a given trajectory's shape) and per-session
paths with lane offsets, speeds, U-turns, and sampling into scan / image instants.

The reference route is the boundary of a random simply connected set of blocks: a closed
loop along street centre lines whose length is about ``route_length_m``. The database
session drives it once; a query session starts elsewhere on it, may drive it the other
way, and after ``1 - reverse_fraction`` of its length makes a U-turn and drives back, so
its scans revisit the database places in both directions. Lateral offsets (lanes) and a
slow wobble make every session's positions differ.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lc2_core.errors import SimError, TrajectoryError
from lc2_core.geometry import yaw_matrix
from lc2_core.sim.town import Town
from lc2_core.trajectory import Trajectory, read_kitti, read_tum

__all__ = [
    "BasePath",
    "Samples",
    "SessionPath",
    "base_path_from_trajectory",
    "block_laps",
    "curvy_route",
    "loop_route",
    "sample_session",
    "session_path",
]

_STEP = 0.1  # fine path resolution, metres


@dataclass(frozen=True)
class BasePath:
    """A reference path sampled every ~0.1 m.

    Attributes:
        xy: (N, 2) points; closed loops repeat no point (the last connects to the first).
        closed: whether it is a loop.
    """

    xy: np.ndarray
    closed: bool

    @property
    def length(self) -> float:
        """Arc length (including the closing segment of a loop)."""
        seg = np.linalg.norm(np.diff(self.xy, axis=0), axis=1).sum()
        if self.closed:
            seg += np.linalg.norm(self.xy[0] - self.xy[-1])
        return float(seg)

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points and unit tangents at arc lengths ``s`` (wrapped on loops, clipped else)."""
        pts = np.vstack([self.xy, self.xy[:1]]) if self.closed else self.xy
        cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
        s = np.asarray(s, dtype=np.float64)
        s = np.mod(s, cum[-1]) if self.closed else np.clip(s, 0, cum[-1])
        x = np.interp(s, cum, pts[:, 0])
        y = np.interp(s, cum, pts[:, 1])
        eps = 0.5
        s2a, s2b = s - eps, s + eps
        if self.closed:
            s2a, s2b = np.mod(s2a, cum[-1]), np.mod(s2b, cum[-1])
        else:
            s2a, s2b = np.clip(s2a, 0, cum[-1]), np.clip(s2b, 0, cum[-1])
        tx = np.interp(s2b, cum, pts[:, 0]) - np.interp(s2a, cum, pts[:, 0])
        ty = np.interp(s2b, cum, pts[:, 1]) - np.interp(s2a, cum, pts[:, 1])
        n = np.maximum(np.hypot(tx, ty), 1e-9)
        return np.stack([x, y], -1), np.stack([tx / n, ty / n], -1)


def _round_corners(poly: np.ndarray, radius: float, closed: bool) -> np.ndarray:
    """Resample a polyline every ~0.1 m with circular arcs of ``radius`` at its corners."""
    pts = poly
    n = len(pts)
    out: list[np.ndarray] = []
    idx = range(n) if closed else range(1, n - 1)
    if not closed:
        out.append(pts[:1])
    for i in idx:
        a, b, c = pts[i - 1], pts[i], pts[(i + 1) % n]
        u1 = (b - a) / np.linalg.norm(b - a)
        u2 = (c - b) / np.linalg.norm(c - b)
        cross = u1[0] * u2[1] - u1[1] * u2[0]
        r = min(radius, np.linalg.norm(b - a) / 2.2, np.linalg.norm(c - b) / 2.2)
        if abs(cross) < 1e-6:
            out.append(b[None])
            continue
        turn = np.arccos(np.clip(u1 @ u2, -1, 1))
        cut = r * np.tan(turn / 2)
        start = b - u1 * cut
        left = np.array([-u1[1], u1[0]]) * np.sign(cross)
        centre = start + left * r
        a0 = np.arctan2(*(start - centre)[::-1])
        k = max(2, int(np.ceil(r * turn / _STEP)))
        ang = a0 + np.sign(cross) * np.linspace(0, turn, k)
        out.append(centre + r * np.stack([np.cos(ang), np.sin(ang)], -1))
    if not closed:
        out.append(pts[-1:])
    corners = np.vstack(out)
    ring = np.vstack([corners, corners[:1]]) if closed else corners
    seg = np.linalg.norm(np.diff(ring, axis=0), axis=1)
    cum = np.r_[0.0, np.cumsum(seg)]
    s = np.arange(0.0, cum[-1], _STEP)
    return np.stack([np.interp(s, cum, ring[:, 0]), np.interp(s, cum, ring[:, 1])], -1)


def _boundary(cells: set[tuple[int, int]]) -> list[tuple[int, int]] | None:
    """Ordered CCW boundary vertices (grid indices) of a cell set, or None when it is not a
    single simple loop (holes or corner-only contacts)."""
    nxt: dict[tuple[int, int], tuple[int, int]] = {}
    for i, j in cells:
        sides = [((i, j), (i + 1, j), (i, j - 1)), ((i + 1, j), (i + 1, j + 1), (i + 1, j)),
                 ((i + 1, j + 1), (i, j + 1), (i, j + 1)), ((i, j + 1), (i, j), (i - 1, j))]
        for a, b, nb in sides:
            if nb not in cells:
                if a in nxt:
                    return None
                nxt[a] = b
    start = next(iter(nxt))
    loop, v = [start], nxt[start]
    while v != start:
        loop.append(v)
        after = nxt.get(v)
        if after is None or len(loop) > len(nxt):
            return None
        v = after
    return loop if len(loop) == len(nxt) else None


def block_laps(n: int, width_m: float, height_m: float) -> np.ndarray:
    """(n, 4, 4) poses 1 m apart driving laps counter-clockwise around a ``width_m`` x
    ``height_m`` block from its corner (0, 0), each heading along its side: the plain drive
    of the pose-graph tests and benches (no town, no rendering)."""
    corners = np.array([[0, 0], [width_m, 0], [width_m, height_m], [0, height_m]],
                       dtype=float)
    perim = np.r_[0, np.cumsum(np.linalg.norm(np.roll(corners, -1, 0) - corners, axis=1))]
    s = np.arange(n, dtype=float) % perim[-1]
    seg = np.searchsorted(perim, s, side="right") - 1
    a, b = corners[seg], np.roll(corners, -1, 0)[seg]
    xy = a + (b - a) * ((s - perim[seg]) / (perim[seg + 1] - perim[seg]))[:, None]
    yaw = np.arctan2(*(b - a).T[::-1])
    return np.stack([yaw_matrix(y, (p[0], p[1], 0.0)) for y, p in zip(yaw, xy, strict=True)])


def loop_route(town: Town, length_m: float, rng: np.random.Generator) -> BasePath:
    """A closed street loop of about ``length_m`` (the boundary of a random set of blocks),
    with rounded corners.

    Raises:
        SimError: a town too small for any loop.
    """
    nx, ny = len(town.xs) - 1, len(town.ys) - 1
    if nx < 1 or ny < 1:
        raise SimError("the town has no blocks")

    def perimeter(loop: list[tuple[int, int]]) -> float:
        p = np.array([[town.xs[i], town.ys[j]] for i, j in loop])
        return float(np.linalg.norm(np.diff(np.vstack([p, p[:1]]), axis=0), axis=1).sum())

    cells = {(int(rng.integers(nx)), int(rng.integers(ny)))}
    loop = _boundary(cells)
    assert loop is not None
    tries = 0
    while perimeter(loop) < length_m and tries < 400:
        tries += 1
        frontier = sorted({(i + di, j + dj) for i, j in cells
                           for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1))
                           if 0 <= i + di < nx and 0 <= j + dj < ny} - cells)
        if not frontier:
            break
        cand = frontier[int(rng.integers(len(frontier)))]
        trial = _boundary(cells | {cand})
        if trial is not None and perimeter(trial) > perimeter(loop) - 1e-6:
            cells.add(cand)
            loop = trial
    corners = np.array([[town.xs[i], town.ys[j]] for i, j in loop], dtype=np.float64)
    a = corners - np.roll(corners, 1, axis=0)
    b = np.roll(corners, -1, axis=0) - corners
    keep = np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]) > 1e-6  # drop collinear vertices
    return BasePath(_round_corners(corners[keep], 9.0, closed=True), closed=True)


def curvy_route(length_m: float, rng: np.random.Generator) -> BasePath:
    """A random smooth closed route of about ``length_m``: a radius that varies with a few
    low harmonics of the angle (curves of every radius, no grid), which the town is then
    carved around (:func:`lc2_core.sim.town.carve`)."""
    theta = np.linspace(0.0, 2 * np.pi, 4096, endpoint=False)
    radius = np.ones_like(theta)
    for k in range(2, 6):
        radius += rng.uniform(0.0, 0.3 / k) * np.cos(k * theta + rng.uniform(0, 2 * np.pi))
    xy = np.stack([radius * np.cos(theta), radius * np.sin(theta)], -1)
    # stretch one axis so the loop is not round, then scale to the length
    xy[:, 0] *= rng.uniform(1.0, 1.8)
    perimeter = np.linalg.norm(np.diff(np.vstack([xy, xy[:1]]), axis=0), axis=1).sum()
    xy *= length_m / perimeter
    cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(np.vstack([xy, xy[:1]]), axis=0),
                                              axis=1))]
    s = np.arange(0.0, cum[-1], _STEP)
    closed = np.vstack([xy, xy[:1]])
    fine = np.stack([np.interp(s, cum, closed[:, 0]), np.interp(s, cum, closed[:, 1])], -1)
    return BasePath(fine, closed=True)


def base_path_from_trajectory(path: str | Path, fmt: str = "auto") -> BasePath:
    """The x-y shape of a TUM or KITTI trajectory file as an open path (re-centred).

    KITTI poses are camera poses (x right, z forward): their x-z plane is the ground.

    Raises:
        SimError: an unreadable file, or a path shorter than 20 m.
    """
    path = Path(path)
    if fmt == "auto":
        first = next((ln for ln in path.read_text().splitlines()
                      if ln.strip() and not ln.startswith("#")), "")
        fmt = "kitti" if len(first.split()) == 12 else "tum"
    try:
        traj = read_kitti(path) if fmt == "kitti" else read_tum(path)
    except (TrajectoryError, OSError) as exc:
        raise SimError(f"cannot read trajectory {path}: {exc}") from exc
    p = traj.positions
    xy = np.stack([p[:, 2], -p[:, 0]], -1) if fmt == "kitti" else p[:, :2]
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    xy = xy[np.r_[True, step > 0.05]]
    if len(xy) < 2:
        raise SimError(f"trajectory {path} has fewer than two distinct positions")
    cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))]
    if cum[-1] < 20:
        raise SimError(f"trajectory {path} is only {cum[-1]:.1f} m long (need >= 20 m)")
    s = np.arange(0.0, cum[-1], _STEP)
    fine = np.stack([np.interp(s, cum, xy[:, 0]), np.interp(s, cum, xy[:, 1])], -1)
    # smooth (GNSS-like jitter in real trajectories would give jumpy headings)
    k = 15
    ker = np.ones(k) / k
    sm = np.stack([np.convolve(np.pad(fine[:, d], k, mode="edge"), ker, "same")[k:-k]
                   for d in range(2)], -1)
    sm -= (sm.min(0) + sm.max(0)) / 2
    return BasePath(sm, closed=False)


@dataclass(frozen=True)
class SessionPath:
    """A session's driven path, sampled every ~0.1 m: points and headings."""

    xy: np.ndarray
    yaw: np.ndarray

    @property
    def cum(self) -> np.ndarray:
        """Arc length at each point."""
        return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(self.xy, axis=0), axis=1))]


def session_path(base: BasePath, length_m: float, *, start: float, direction: int,
                 offset: float, reverse_fraction: float, rng: np.random.Generator
                 ) -> SessionPath:
    """Drive along ``base``: from arc length ``start`` in ``direction`` (+1 / -1) with a
    lateral ``offset`` (left of the direction of travel, metres) and a slow wobble; after
    ``1 - reverse_fraction`` of ``length_m`` a U-turn (half circle towards the centre line)
    and back.
    """
    total = base.length
    if not base.closed:
        length_m = min(length_m, total if reverse_fraction == 0 else 2 * total)
    fwd = length_m * (1 - reverse_fraction)
    back = length_m - fwd
    if not base.closed:  # an open path: start where the forward leg fits
        fwd = min(fwd, total)
        start = 0.0 if direction > 0 else total
        back = min(back, fwd)

    def wobble(n: int) -> np.ndarray:
        k = np.arange(n) * _STEP
        ph = rng.uniform(0, 2 * np.pi, 2)
        return 0.25 * np.sin(2 * np.pi * k / 90 + ph[0]) + 0.1 * np.sin(2 * np.pi * k / 23
                                                                        + ph[1])

    u1 = np.arange(0.0, fwd, _STEP)
    p1, t1 = base.at(start + direction * u1)
    t1 = t1 * direction
    left1 = np.stack([-t1[:, 1], t1[:, 0]], -1)
    xy = [p1 + left1 * (offset + wobble(len(u1)))[:, None]]
    if back > 1.0:
        end = xy[0][-1]
        lft = left1[-1]
        sigma = 1.0 if offset < 0 else -1.0  # turn towards the centre line
        r = max(abs(offset), 1.0)
        centre = end + sigma * r * lft
        a0 = np.arctan2(*(end - centre)[::-1])
        ang = a0 + sigma * np.linspace(0, np.pi, max(3, int(np.pi * r / _STEP)))
        xy.append(centre + r * np.stack([np.cos(ang), np.sin(ang)], -1))
        u2 = np.arange(0.0, back, _STEP)
        turn_s = start + direction * (u1[-1] if u1.size else 0.0)
        p2, t2 = base.at(turn_s - direction * u2)
        t2 = -t2 * direction
        left2 = np.stack([-t2[:, 1], t2[:, 0]], -1)
        end_off = -(offset + 2 * sigma * r)
        relax = np.clip(u2 / 15.0, 0, 1)
        off2 = end_off * (1 - relax) + offset * relax + wobble(len(u2))
        xy.append(p2 + left2 * off2[:, None])
    pts = np.vstack(xy)
    d = np.diff(pts, axis=0)
    keep = np.r_[True, np.hypot(d[:, 0], d[:, 1]) > 1e-4]
    pts = pts[keep]
    # headings from a central difference over +-0.5 m
    n = len(pts)
    k = 5
    a = pts[np.clip(np.arange(n) - k, 0, n - 1)]
    b = pts[np.clip(np.arange(n) + k, 0, n - 1)]
    yaw = np.unwrap(np.arctan2(b[:, 1] - a[:, 1], b[:, 0] - a[:, 0]))
    return SessionPath(pts, yaw)


@dataclass(frozen=True)
class Samples:
    """Scan instants of a session: stamps, ground-truth poses, which scans get an image."""

    stamps: np.ndarray
    gt: Trajectory
    image_index: np.ndarray
    distance: np.ndarray


def sample_session(path: SessionPath, *, spacing_m: float, rate_hz: float, image_spacing_m: float,
                   speed_mps: float, height: float, t0: float, rng: np.random.Generator
                   ) -> Samples:
    """Scan instants every ``spacing_m`` (or at ``rate_hz`` when > 0) with a smoothly
    varying speed; an image at the first scan past every ``image_spacing_m``.

    Raises:
        SimError: a path too short for two scans.
    """
    cum = path.cum
    if cum[-1] < 2 * spacing_m:
        raise SimError(f"session path of {cum[-1]:.1f} m is too short")
    # speed profile: mean speed_mps, +-25 % slow variation, slower in turns
    ph = rng.uniform(0, 2 * np.pi, 2)
    curv = np.abs(np.gradient(path.yaw, cum, edge_order=1))
    v = speed_mps * (1 + 0.18 * np.sin(2 * np.pi * cum / 240 + ph[0])
                     + 0.07 * np.sin(2 * np.pi * cum / 57 + ph[1]))
    v = np.minimum(v, np.sqrt(2.5 / np.maximum(curv, 1e-3)))  # lateral accel <= 2.5 m/s^2
    v = np.maximum(v, 1.0)
    dt = np.diff(cum) / (0.5 * (v[1:] + v[:-1]))
    time = np.r_[0.0, np.cumsum(dt)]
    if rate_hz > 0:
        ts = np.arange(0.0, time[-1], 1.0 / rate_hz)
        dist = np.interp(ts, time, cum)
    else:
        dist = np.arange(0.0, cum[-1], spacing_m)
        ts = np.interp(dist, cum, time)
    x = np.interp(dist, cum, path.xy[:, 0])
    y = np.interp(dist, cum, path.xy[:, 1])
    yaw = np.interp(dist, cum, path.yaw)
    poses = np.stack([yaw_matrix(float(a), (float(px), float(py), height))
                      for a, px, py in zip(yaw, x, y, strict=True)])
    bucket = np.floor(dist / image_spacing_m + 1e-9).astype(np.int64)
    image_index = np.flatnonzero(np.r_[True, bucket[1:] != bucket[:-1]])
    stamps = np.round(t0 + ts, 6)
    return Samples(stamps, Trajectory(stamps, poses), image_index, dist)

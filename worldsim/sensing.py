"""A 360-degree range-limited lidar with occlusion, on the grid, vectorised over robots.

A ray leaves the centre of the robot's cell at angle ``2 pi k / n_rays``. Its cells, in order,
are (``SensorConfig.rays``) the cells its samples land in, one every :data:`RAY_STEP` cells up to
the sensor range ('sampled', the default: a ray that crosses a wall cell's corner for less than
a step misses that cell and sees past it), or every cell whose inside it crosses within the
range ('exact'; where it passes exactly through a corner, both cells beside the corner come
before the diagonal one, so it stops where a robot could not step either). A ray stops at the
first occupied cell (which is seen) or at the map's edge.
The robot's own cell is always seen. :func:`scan_into` walks all rays of the given robots in compiled code and writes
the beliefs in place.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from worldsim import kernels
from worldsim.config import SensorConfig

RAY_STEP = 0.25
"""Sampling step along a ray, in cells."""


@dataclass(frozen=True)
class RayTable:
    offsets: np.ndarray  # (n_rays, n_steps, 2) int32 cell offsets from the robot's cell
    valid: np.ndarray  # (n_rays, n_steps) bool, False where a shorter ray is padded
    lengths: np.ndarray  # (n_rays,) int64 number of cells of each ray
    disk: np.ndarray  # (m, 2) int32 offsets of every cell any ray can reach (range disk)


def ray_cells(angle: float, max_range: float, exact: bool = False) -> list[tuple[int, int]]:
    """The distinct cells (row, col offsets) a ray at ``angle`` passes, in order, origin excluded."""
    if exact:
        return _exact_ray_cells(angle, max_range)
    dr, dc = np.sin(angle), np.cos(angle)
    cells: list[tuple[int, int]] = []
    n = int(np.floor(max_range / RAY_STEP + 1e-9))
    for s in range(1, n + 1):
        t = s * RAY_STEP
        cell = (int(np.floor(0.5 + t * dr)), int(np.floor(0.5 + t * dc)))
        if cell != (0, 0) and (not cells or cells[-1] != cell):
            cells.append(cell)
    return cells


def _exact_ray_cells(angle: float, max_range: float, eps: float = 1e-9) -> list[tuple[int, int]]:
    """The ray walks the grid lines it crosses (cell edges lie at offsets +-0.5): ``t_row`` and
    ``t_col`` are the distances along it to the next row and column edge."""
    dr, dc = float(np.sin(angle)), float(np.cos(angle))
    step_r, step_c = (1 if dr > 0 else -1), (1 if dc > 0 else -1)
    t_row = 0.5 / abs(dr) if abs(dr) > 1e-12 else float("inf")
    t_col = 0.5 / abs(dc) if abs(dc) > 1e-12 else float("inf")
    d_row = 1.0 / abs(dr) if abs(dr) > 1e-12 else float("inf")
    d_col = 1.0 / abs(dc) if abs(dc) > 1e-12 else float("inf")
    r = c = 0
    cells: list[tuple[int, int]] = []
    while min(t_row, t_col) <= max_range + eps:
        if abs(t_row - t_col) <= eps:  # through a corner: the cells beside it, then beyond it
            cells += [(r + step_r, c), (r, c + step_c), (r + step_r, c + step_c)]
            r, c, t_row, t_col = r + step_r, c + step_c, t_row + d_row, t_col + d_col
        elif t_row < t_col:
            r, t_row = r + step_r, t_row + d_row
            cells.append((r, c))
        else:
            c, t_col = c + step_c, t_col + d_col
            cells.append((r, c))
    return cells


@lru_cache(maxsize=32)
def ray_table(sensor: SensorConfig) -> RayTable:
    exact = sensor.rays == "exact"
    rays = [ray_cells(2.0 * np.pi * k / sensor.n_rays, sensor.range, exact) for k in range(sensor.n_rays)]
    n_steps = max(1, max(len(r) for r in rays))
    offsets = np.zeros((sensor.n_rays, n_steps, 2), dtype=np.int32)
    valid = np.zeros((sensor.n_rays, n_steps), dtype=bool)
    for k, r in enumerate(rays):
        if r:
            offsets[k, : len(r)] = r
            offsets[k, len(r) :] = r[-1]
            valid[k, : len(r)] = True
    disk = np.unique(np.concatenate([offsets[valid], np.zeros((1, 2), np.int32)]), axis=0)
    lengths = valid.sum(axis=1).astype(np.int64)
    for a in (offsets, valid, disk, lengths):
        a.flags.writeable = False
    return RayTable(offsets, valid, lengths, disk)


def scan_into(
    occupied: np.ndarray,
    beliefs: np.ndarray,
    team: np.ndarray,
    pos: np.ndarray,
    table: RayTable,
    who: np.ndarray | None = None,
) -> np.ndarray:
    """Scan from the robots ``who`` (default: all) and write what they see, in place.

    ``occupied`` (H, W) bool is the true map, ``beliefs`` (n, H, W) uint8 the robots' beliefs,
    ``team`` (H, W) uint8 the team map, ``pos`` (n, 2) int cells. Returns the cells that were
    new to each robot's belief as (m, 4) int32 rows ``(robot, row, col, code)``, in scan order.
    """
    who_arr = np.arange(len(pos), dtype=np.int64) if who is None else np.asarray(who, np.int64)
    out = np.empty((max(1, len(who_arr)) * (len(table.disk) + 1), 4), dtype=np.int32)
    m = kernels.scan_into(
        np.ascontiguousarray(occupied, dtype=np.bool_),
        beliefs,
        team,
        np.ascontiguousarray(pos, dtype=np.int64),
        table.offsets,
        table.lengths,
        who_arr,
        out,
    )
    return out[:m]

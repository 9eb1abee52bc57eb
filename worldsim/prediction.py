"""Forward prediction (the paper's Fig. 3) from one robot's view of the team.

For a candidate goal of the deciding robot reached after ``T`` ticks, every other robot is
placed where it will be after ``T`` ticks: along its remaining path, or, if that path ends
sooner, at its end pushed on away from the team centroid by the remaining ticks (one cell
per tick), clipped to the map. The deciding robot sits on the candidate.

It also predicts the newly explored area each robot would add at its predicted cell: the
number of cells unknown to the decider within sensor range (a disk, occlusion ignored).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class TeamView:
    """What one robot knows of the team, brought to the current tick.

    ``pos[j]`` is robot j's (estimated) cell now, ``paths[j]`` its remaining path starting at
    ``pos[j]`` (length >= 1), ``age[j]`` ticks since j was last heard (0 for itself and for
    robots in its component), ``alive[j]`` whether j is believed alive, ``heard[j]`` the cell
    j was on when last heard (``pos`` where not given).
    """

    pos: np.ndarray  # (n, 2) int32
    paths: tuple[np.ndarray, ...]  # n arrays (L_j, 2) int32, paths[j][0] == pos[j]
    age: np.ndarray  # (n,) int32
    alive: np.ndarray  # (n,) bool
    heard: np.ndarray | None = None  # (n, 2) int32

    @property
    def n(self) -> int:
        return len(self.pos)


def _disk_kernel(radius: float) -> np.ndarray:
    r = int(np.floor(radius))
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    return ((yy * yy + xx * xx) <= radius * radius).astype(np.float32)


def gain_map(belief: np.ndarray, sensor_range: float) -> np.ndarray:
    """(H, W) float32: unknown cells of ``belief`` within ``sensor_range`` of each cell, as
    whole numbers. For a kernel of 11 x 11 or more OpenCV filters through a DFT, whose sums
    are off by up to 1e-13 and by a different amount in each OpenCV release (4.12 and 4.13
    differ): candidates of equal gain were ordered by that noise, and the same seed gave
    another episode where another OpenCV was installed. Rounded, the counts are exact; a count
    of -1e-13 rounds to -0.0, which is made +0.0, so the policy's features are the same bits with
    every OpenCV too (4.12 and 5.1 put their -0.0 on other cells)."""
    unknown = (belief == 0).astype(np.float32)
    out = cv2.filter2D(unknown, -1, _disk_kernel(sensor_range), borderType=cv2.BORDER_CONSTANT)
    np.rint(out, out=out)
    out += 0.0  # -0.0 + 0.0 is +0.0
    return out


def predict_positions(
    view: TeamView,
    robot: int,
    goals: np.ndarray,
    ticks: np.ndarray,
    shape: tuple[int, int],
    extrapolate: bool = True,
) -> np.ndarray:
    """(K, n, 2) float64 predicted formations, one per candidate (``goals`` (K, 2), ``ticks`` (K,)).

    With ``extrapolate=False`` a robot whose path ends sooner waits at its end instead.
    """
    goals = np.asarray(goals, np.float64).reshape(-1, 2)
    ticks = np.broadcast_to(np.asarray(ticks, np.int64).reshape(-1), (len(goals),))  # one row per goal
    live = view.alive
    centroid = view.pos[live].mean(axis=0) if live.any() else view.pos.mean(axis=0)
    hi = np.array([shape[0] - 1, shape[1] - 1], np.float64)
    # every robot at once: its cell after each tick count, from all the paths laid end to end
    lens = np.array([len(p) for p in view.paths], np.int64)
    last = lens - 1
    flat = np.concatenate(view.paths).astype(np.float64)
    first = np.concatenate([[0], np.cumsum(lens)[:-1]])
    out = flat[first[None, :] + np.minimum(ticks[:, None], last[None, :])]  # (K, n, 2)
    extra = ticks[:, None] - last[None, :]  # (K, n)
    if extrapolate and (extra > 0).any():
        end = flat[first + last]  # (n, 2)
        away = end - centroid
        norm = np.hypot(away[:, 0], away[:, 1])
        far = norm > 1e-9
        u = np.divide(away, norm[:, None], out=np.zeros_like(away), where=far[:, None])
        more = np.maximum(extra, 0)[:, :, None] * u[None]
        pushed = np.clip(end[None] + more, 0, hi)
        out = np.where(((extra > 0) & far[None])[:, :, None], pushed, out)
    out[:, robot] = goals
    return out


def predict_along(
    view: TeamView,
    robot: int,
    self_paths: list[np.ndarray],
    horizon: int,
    shape: tuple[int, int],
    extrapolate: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """The team at every tick offset 0..horizon, in two parts: ``others (horizon + 1, n, 2)``,
    the same for every candidate (the deciding robot's column unused), and ``mover (K,
    horizon + 1, 2)``, the deciding robot on each of ``self_paths`` (held at its end).
    float64. The others move as in :func:`predict_positions` (by default waiting at their
    paths' ends: the others also keep the graph when they next decide). Used to check
    connectivity on the way, not only on arrival; :func:`trajectories` puts the two together.
    """
    ticks = np.arange(horizon + 1)
    # others do not depend on the candidate: predict once for every tick offset
    others = predict_positions(view, robot, np.zeros((horizon + 1, 2)), ticks, shape, extrapolate)
    mover = np.empty((len(self_paths), horizon + 1, 2), np.float64)
    for c, path in enumerate(self_paths):
        mover[c] = path[np.minimum(ticks, len(path) - 1)]
    return others, mover


def trajectories(others: np.ndarray, mover: np.ndarray, robot: int) -> np.ndarray:
    """(K, T, n, 2): the formations of :func:`predict_along`'s two parts, ``robot`` on ``mover``."""
    out = np.repeat(np.asarray(others, np.float64)[None], len(mover), axis=0)
    out[:, :, robot] = mover
    return out


def predicted_gains(gains: np.ndarray, formations: np.ndarray) -> np.ndarray:
    """(K, n) float32 newly explored cells at each predicted cell (a :func:`gain_map` lookup)."""
    h, w = gains.shape
    cell = np.rint(formations).astype(np.int64)
    r = np.clip(cell[..., 0], 0, h - 1)
    c = np.clip(cell[..., 1], 0, w - 1)
    return gains[r, c]

"""Candidate goals: frontier goals plus regular goals, at most ``k_max`` per decision.

* A **frontier cell** is an unknown cell with a known-free 4-neighbour. Frontier cells are
  clustered 8-connected and clusters smaller than ``min_frontier_size`` are dropped. A
  cluster's goal is the reachable known-free cell nearest its centroid (Euclidean), among
  clusters that touch at least one reachable known-free cell; with ``frontier_goal =
  "in_view"``, a goal farther than ``view`` from every cell of its cluster is moved to the
  reachable cell touching the cluster nearest the centroid (see :class:`GoalConfig`).
* **Regular goals** are reachable known-free cells sampled uniformly, keeping a minimum
  spacing between them (the paper's "regular goals" that let a follower hold formation).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from worldsim import kernels
from worldsim.config import GoalConfig
from worldsim.grid import FREE, UNKNOWN

_CROSS = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], dtype=np.uint8)


@dataclass(frozen=True)
class Frontiers:
    goals: np.ndarray  # (C, 2) int32 goal cell per kept cluster
    sizes: np.ndarray  # (C,) int32 cluster size in cells
    centroids: np.ndarray  # (C, 2) float64 (row, col)
    cells: np.ndarray  # (H, W) bool frontier cells of kept clusters


@dataclass(frozen=True)
class Candidates:
    cells: np.ndarray  # (K, 2) int32 goal cells
    dist: np.ndarray  # (K,) int32 ticks from the deciding robot
    is_frontier: np.ndarray  # (K,) bool
    size: np.ndarray  # (K,) int32 frontier cluster size (0 for regular goals)

    def __len__(self) -> int:
        return len(self.cells)


def frontier_mask(belief: np.ndarray) -> np.ndarray:
    """(H, W) bool: unknown cells with a known-free 4-neighbour."""
    free = (belief == FREE).astype(np.uint8)
    near_free = cv2.dilate(free, _CROSS, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return (belief == UNKNOWN) & (near_free > 0)


def frontiers(belief: np.ndarray, dist: np.ndarray, cfg: GoalConfig, view: float = np.inf) -> Frontiers:
    """Frontier clusters of ``belief`` and their goals, reachable in the distance field ``dist``.
    ``view``: the lidar's range, for ``cfg.frontier_goal == "in_view"``."""
    fmask = frontier_mask(belief)
    empty = Frontiers(
        np.zeros((0, 2), np.int32), np.zeros(0, np.int32), np.zeros((0, 2)), fmask & False
    )
    if not fmask.any():
        return empty
    n_lab, labels, stats, cents = cv2.connectedComponentsWithStats(
        fmask.astype(np.uint8), connectivity=8
    )
    sizes = stats[:, cv2.CC_STAT_AREA]
    reach = dist >= 0
    # a cluster is usable if a reachable free cell touches one of its cells (4-neighbour)
    touch = (
        cv2.dilate(reach.astype(np.uint8), _CROSS, borderType=cv2.BORDER_CONSTANT, borderValue=0)
        > 0
    )
    touched = np.zeros(n_lab, bool)
    touched[np.unique(labels[fmask & touch])] = True
    touched[0] = False  # label 0 is the background
    keep = np.nonzero((sizes >= cfg.min_frontier_size) & touched)[0]
    if len(keep) == 0:
        # only small clusters are left (a narrow doorway): keep them rather than stall
        keep = np.nonzero(touched)[0]
    if len(keep) == 0:
        return empty
    centroids = cents[keep][:, ::-1].astype(np.float64)  # cv2 gives (x, y)
    rc = np.argwhere(reach).astype(np.float64)
    idx = kernels.nearest_cells(rc, centroids)
    goals = rc[idx].astype(np.int32)
    if cfg.frontier_goal == "in_view" and np.isfinite(view):
        goals = _goals_in_view(goals, centroids, labels, keep, reach, view)
    cells = np.isin(labels, keep) & fmask
    return Frontiers(goals, sizes[keep].astype(np.int32), centroids, cells)


def _goals_in_view(goals: np.ndarray, centroids: np.ndarray, labels: np.ndarray, keep: np.ndarray,
                   reach: np.ndarray, view: float) -> np.ndarray:
    """Each goal farther than ``view`` from every cell of its cluster (label ``keep[k]``)
    moved to the reachable cell 4-touching that cluster nearest its centroid (the first in
    row-major order on a tie). Every kept cluster touches a reachable cell."""
    out = goals.copy()
    for k, lab in enumerate(keep):
        mine = labels == lab
        cc = np.argwhere(mine)
        if ((cc - goals[k]) ** 2).sum(axis=1).min() <= view * view:
            continue
        near = cv2.dilate(mine.astype(np.uint8), _CROSS, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
        cand = np.argwhere(near & reach & ~mine)
        out[k] = cand[np.argmin(((cand - centroids[k]) ** 2).sum(axis=1))]
    return out


def regular_goals(
    dist: np.ndarray,
    cfg: GoalConfig,
    rng: np.random.Generator,
    n: int | None = None,
    avoid: np.ndarray | None = None,
) -> np.ndarray:
    """Up to ``n`` (default ``cfg.n_regular``) reachable cells (distance > 0), sampled uniformly,
    each at least ``cfg.regular_spacing`` from the others. (k, 2) int32, in sampling order.
    ``avoid`` cells ((m, 2)) are treated as already taken for the spacing rule."""
    n = cfg.n_regular if n is None else n
    if n <= 0:
        return np.zeros((0, 2), np.int32)
    pool = np.argwhere(dist > 0)
    if len(pool) == 0:
        return np.zeros((0, 2), np.int32)
    take = min(len(pool), 4 * n)
    order = rng.choice(len(pool), size=take, replace=False)
    # on Python numbers rather than a numpy expression per pair: the same sums, a little faster
    chosen: list[list[int]] = []
    taken = [] if avoid is None else np.asarray(avoid).reshape(-1, 2).tolist()
    s2 = cfg.regular_spacing**2
    for r, c in pool[order].tolist():
        if all((r - tr) * (r - tr) + (c - tc) * (c - tc) >= s2 for tr, tc in taken):
            chosen.append([r, c])
            taken.append([r, c])
            if len(chosen) == n:
                break
    return np.array(chosen, dtype=np.int32).reshape(-1, 2)


def candidates(
    belief: np.ndarray,
    dist: np.ndarray,
    cfg: GoalConfig,
    rng: np.random.Generator,
    with_regular: bool = True,
    view: float = np.inf,
) -> tuple[Candidates, Frontiers]:
    """The candidate set of one decision: frontier goals nearest first, then regular goals.

    Frontier goals at the robot's own cell are left out (choosing them moves nothing).
    At most ``cfg.k_max`` candidates; frontiers take ``k_max - n_regular`` slots at most.
    """
    fr = frontiers(belief, dist, cfg, view)
    fd = dist[fr.goals[:, 0], fr.goals[:, 1]] if len(fr.goals) else np.zeros(0, np.int32)
    order = np.lexsort((np.arange(len(fd)), fd))
    order = order[fd[order] > 0]
    # one goal cell per candidate: clusters can share a goal cell
    _, first = np.unique(fr.goals[order, 0] * dist.shape[1] + fr.goals[order, 1], return_index=True)
    order = order[np.sort(first)]
    n_reg = cfg.n_regular if with_regular else 0
    order = order[: max(0, cfg.k_max - n_reg)]
    fcells = fr.goals[order]
    reg = (
        regular_goals(dist, cfg, rng, n=min(n_reg, cfg.k_max - len(order)), avoid=fcells)
        if n_reg
        else np.zeros((0, 2), np.int32)
    )
    cells = np.concatenate([fcells, reg]).astype(np.int32).reshape(-1, 2)
    d = dist[cells[:, 0], cells[:, 1]].astype(np.int32) if len(cells) else np.zeros(0, np.int32)
    is_f = np.concatenate([np.ones(len(fcells), bool), np.zeros(len(reg), bool)])
    size = np.concatenate([fr.sizes[order], np.zeros(len(reg), np.int32)]).astype(np.int32)
    return Candidates(cells, d, is_f, size), fr

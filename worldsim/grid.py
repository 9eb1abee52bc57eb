"""Cell codes and the compiled grid kernels (breadth-first distance fields).

Belief maps are ``uint8`` arrays of :data:`UNKNOWN`, :data:`FREE` and :data:`OCCUPIED`.
Because the codes grow with knowledge and the world is static, the union of two beliefs
is their element-wise maximum.

Motion is 8-connected without corner cutting: a diagonal step needs both orthogonal
neighbours passable. Every step, straight or diagonal, takes one tick, so a distance
field counts ticks.
"""

from __future__ import annotations

import numpy as np
from numba import njit

UNKNOWN = np.uint8(0)
FREE = np.uint8(1)
OCCUPIED = np.uint8(2)

# The 8 moves, orthogonal first: the order fixes tie-breaks in path extraction.
MOVES = np.array(
    [(-1, 0), (0, 1), (1, 0), (0, -1), (-1, 1), (1, 1), (1, -1), (-1, -1)], dtype=np.int32
)


@njit(cache=True, nogil=True)
def _bfs(
    passable: np.ndarray, sources: np.ndarray, max_dist: int
) -> np.ndarray:  # pragma: no cover - compiled
    h, w = passable.shape
    dist = np.full((h, w), -1, dtype=np.int32)
    queue = np.empty(h * w, dtype=np.int32)
    head = 0
    tail = 0
    for k in range(sources.shape[0]):
        r, c = sources[k, 0], sources[k, 1]
        if 0 <= r < h and 0 <= c < w and passable[r, c] and dist[r, c] < 0:
            dist[r, c] = 0
            queue[tail] = r * w + c
            tail += 1
    while head < tail:
        cell = queue[head]
        head += 1
        r = cell // w
        c = cell - r * w
        d = dist[r, c] + 1
        if max_dist >= 0 and d > max_dist:
            continue
        for m in range(8):
            dr = MOVES[m, 0]
            dc = MOVES[m, 1]
            nr = r + dr
            nc = c + dc
            if nr < 0 or nr >= h or nc < 0 or nc >= w:
                continue
            if dist[nr, nc] >= 0 or not passable[nr, nc]:
                continue
            if m >= 4 and not (passable[r + dr, c] and passable[r, c + dc]):
                continue
            dist[nr, nc] = d
            queue[tail] = nr * w + nc
            tail += 1
    return dist


def distance_field(passable: np.ndarray, sources: np.ndarray, max_dist: int = -1) -> np.ndarray:
    """Ticks from the nearest source to every cell through ``passable`` cells; -1 = unreachable.

    ``passable``: (H, W) bool. ``sources``: (k, 2) int cells (row, col); impassable or
    out-of-map sources are ignored. ``max_dist`` >= 0 stops the search at that distance.
    """
    src = np.ascontiguousarray(np.asarray(sources, dtype=np.int32).reshape(-1, 2))
    return _bfs(np.ascontiguousarray(passable, dtype=np.bool_), src, int(max_dist))


@njit(cache=True, nogil=True)
def _extract(
    dist: np.ndarray, passable: np.ndarray, goal_r: int, goal_c: int
) -> np.ndarray:  # pragma: no cover
    h, w = dist.shape
    n = dist[goal_r, goal_c]
    path = np.empty((n + 1, 2), dtype=np.int32)
    r, c = goal_r, goal_c
    path[n, 0] = r
    path[n, 1] = c
    for k in range(n - 1, -1, -1):
        for m in range(8):
            dr = MOVES[m, 0]
            dc = MOVES[m, 1]
            pr = r - dr
            pc = c - dc
            if pr < 0 or pr >= h or pc < 0 or pc >= w or dist[pr, pc] != k:
                continue
            # the forward step (pr,pc) -> (r,c) must be legal
            if m >= 4 and not (passable[pr + dr, pc] and passable[pr, pc + dc]):
                continue
            r, c = pr, pc
            break
        path[k, 0] = r
        path[k, 1] = c
    return path


def extract_path(
    dist: np.ndarray, passable: np.ndarray, goal: tuple[int, int] | np.ndarray
) -> np.ndarray:
    """Shortest path from the field's source to ``goal``: (L+1, 2) int32, source first.

    Raises ValueError if ``goal`` is unreachable in ``dist``.
    """
    gr, gc = int(goal[0]), int(goal[1])
    if dist[gr, gc] < 0:
        raise ValueError(f"goal {(gr, gc)} is unreachable")
    return _extract(dist, np.ascontiguousarray(passable, dtype=np.bool_), gr, gc)


def step_lengths(path: np.ndarray) -> float:
    """Euclidean length of a cell path (1 per straight step, sqrt 2 per diagonal)."""
    if len(path) < 2:
        return 0.0
    d = np.abs(np.diff(path.astype(np.int64), axis=0)).sum(axis=1)
    return float(np.count_nonzero(d == 1) + np.sqrt(2.0) * np.count_nonzero(d == 2))


def warm_up() -> None:
    """Load every compiled kernel once (from numba's cache), so a robot's first decision
    does not pay for it. Takes ~0.3 s in a fresh process."""
    from worldsim.comm import line_of_sight
    from worldsim.config import SensorConfig
    from worldsim.goals import _nearest_cells
    from worldsim.sensing import ray_table, scan_into

    p = np.ones((6, 6), bool)
    d = distance_field(p, np.array([[1, 1]]))
    extract_path(d, p, (4, 4))
    scan_into(np.zeros((6, 6), bool), np.zeros((1, 6, 6), np.uint8), np.zeros((6, 6), np.uint8),
              np.array([[2, 2]]), ray_table(SensorConfig(range=2.0, n_rays=8)))
    _nearest_cells(np.zeros((2, 2)), np.zeros((1, 2)))
    line_of_sight(np.zeros((6, 6), bool), np.array([[1, 1], [4, 4]]))

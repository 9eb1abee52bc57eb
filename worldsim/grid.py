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

from worldsim import kernels

UNKNOWN = np.uint8(0)
FREE = np.uint8(1)
OCCUPIED = np.uint8(2)

# The 8 moves, orthogonal first: the order fixes tie-breaks in path extraction.
MOVES = np.array(
    [(-1, 0), (0, 1), (1, 0), (0, -1), (-1, 1), (1, 1), (1, -1), (-1, -1)], dtype=np.int32
)


def unique_cells(cells: np.ndarray, width: int) -> np.ndarray:
    """The distinct ``(row, col)`` rows of ``cells`` (columns in ``[0, width)``), in row-major
    order and ``cells``' dtype: ``np.unique(cells, axis=0)`` (its twin in the tests), on one
    int64 key per cell. ``axis=0`` compares rows as structured arrays, and a Ctrl-C that came
    inside became numpy's TypeError (a traceback, not "interrupted")."""
    cells = np.asarray(cells)
    key = np.unique(cells[:, 0].astype(np.int64) * width + cells[:, 1])
    return np.stack(np.divmod(key, width), axis=1).astype(cells.dtype, copy=False)


def distance_field(passable: np.ndarray, sources: np.ndarray, max_dist: int = -1) -> np.ndarray:
    """Ticks from the nearest source to every cell through ``passable`` cells; -1 = unreachable.

    ``passable``: (H, W) bool. ``sources``: (k, 2) int cells (row, col); impassable or
    out-of-map sources are ignored. ``max_dist`` >= 0 stops the search at that distance.
    """
    src = np.ascontiguousarray(np.asarray(sources, dtype=np.int32).reshape(-1, 2))
    return kernels.bfs(np.ascontiguousarray(passable, dtype=np.bool_), src, int(max_dist))


def extract_path(
    dist: np.ndarray, passable: np.ndarray, goal: tuple[int, int] | np.ndarray
) -> np.ndarray:
    """Shortest path from the field's source to ``goal``: (L+1, 2) int32, source first.

    Raises ValueError if ``goal`` is off the map or unreachable in ``dist``.
    """
    gr, gc = int(goal[0]), int(goal[1])
    h, w = dist.shape
    if not (0 <= gr < h and 0 <= gc < w):  # -1 would read the far edge's distance
        raise ValueError(f"goal {(gr, gc)} is outside the {h}x{w} map")
    if dist[gr, gc] < 0:
        raise ValueError(f"goal {(gr, gc)} is unreachable")
    return kernels.extract(dist, np.ascontiguousarray(passable, dtype=np.bool_), gr, gc)


def step_lengths(path: np.ndarray) -> float:
    """Euclidean length of a cell path (1 per straight step, sqrt 2 per diagonal)."""
    if len(path) < 2:
        return 0.0
    d = np.abs(np.diff(path.astype(np.int64), axis=0)).sum(axis=1)
    return float(np.count_nonzero(d == 1) + np.sqrt(2.0) * np.count_nonzero(d == 2))


def warm_up() -> None:
    """Load every compiled kernel once, so a robot's first decision does not pay for it
    (numba's backend loads from its cache, ~0.3 s in a fresh process; C's costs nothing)."""
    kernels.warm_up()

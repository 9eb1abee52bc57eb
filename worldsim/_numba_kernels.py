"""The grid kernels compiled with numba: the fallback where the C extension
(:mod:`worldsim._ckernels`) was not built, and its twin in the tests.

The same algorithms as ``worldsim/_ckernels.c``, line for line; use them through
:mod:`worldsim.kernels`, which picks the backend. Importing this module imports numba
(about 90 MB and 0.2 s), so nothing imports it unless that backend is chosen.
"""

from __future__ import annotations

import os

import numpy as np
from numba import config, njit

from worldsim.grid import MOVES


def user_cache_dir() -> str | None:
    """Where the compiled kernels are cached: ``NUMBA_CACHE_DIR`` if set, else numba's own
    user-wide cache (``$XDG_CACHE_HOME/numba``, by default ``~/.cache/numba``); None where no
    home folder is known. Not numba's default, a ``__pycache__`` beside this file: in an
    installed package that is the install folder, where ``pip uninstall`` would leave it
    behind as an importable, empty ``worldsim``."""
    if config.CACHE_DIR:
        return config.CACHE_DIR
    root = os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache")
    return os.path.join(root, "numba") if os.path.isabs(root) else None


def _cached(func):
    """``njit(cache=True, nogil=True)``, caching in :func:`user_cache_dir` (numba picks a
    function's cache folder when it is compiled with ``cache=True``, from ``config.CACHE_DIR``;
    it is set for these kernels only and put back)."""
    saved = config.CACHE_DIR
    config.CACHE_DIR = user_cache_dir() or saved
    try:
        return njit(cache=True, nogil=True)(func)
    finally:
        config.CACHE_DIR = saved


@_cached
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


@_cached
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


@_cached
def _wall(occupied: np.ndarray, r: int, c: int) -> bool:  # pragma: no cover
    return 0 <= r < occupied.shape[0] and 0 <= c < occupied.shape[1] and occupied[r, c]


@_cached
def _los_exact_pair(occupied: np.ndarray, r0: int, c0: int, r1: int, c1: int) -> bool:  # pragma: no cover
    ar, ac = abs(r1 - r0), abs(c1 - c0)
    sr = 1 if r1 > r0 else -1
    sc = 1 if c1 > c0 else -1
    r, c, kr, kc = r0, c0, 1, 1
    big = np.iinfo(np.int64).max
    while kr <= ar or kc <= ac:
        row_t = (2 * kr - 1) * ac if kr <= ar else big
        col_t = (2 * kc - 1) * ar if kc <= ac else big
        if row_t == col_t:
            if _wall(occupied, r + sr, c) or _wall(occupied, r, c + sc):
                return False
            r, c, kr, kc = r + sr, c + sc, kr + 1, kc + 1
        elif row_t < col_t:
            r, kr = r + sr, kr + 1
        else:
            c, kc = c + sc, kc + 1
        if _wall(occupied, r, c) and not (r == r1 and c == c1):
            return False
    return True


@_cached
def _los_pairs_exact(occupied: np.ndarray, pos: np.ndarray) -> np.ndarray:  # pragma: no cover
    n = pos.shape[0]
    out = np.ones((n, n), dtype=np.bool_)
    for i in range(n):
        for j in range(i + 1, n):
            ok = _los_exact_pair(occupied, pos[i, 0], pos[i, 1], pos[j, 0], pos[j, 1])
            out[i, j] = ok
            out[j, i] = ok
    return out


@_cached
def _los_pairs(occupied: np.ndarray, pos: np.ndarray) -> np.ndarray:  # pragma: no cover
    n = pos.shape[0]
    h, w = occupied.shape
    out = np.ones((n, n), dtype=np.bool_)
    for i in range(n):
        for j in range(i + 1, n):
            r0 = pos[i, 0] + 0.5
            c0 = pos[i, 1] + 0.5
            dr = pos[j, 0] - pos[i, 0]
            dc = pos[j, 1] - pos[i, 1]
            length = np.sqrt(dr * dr + dc * dc)
            steps = int(np.ceil(length / 0.25))
            ok = True
            for s in range(1, steps):
                t = s / steps
                r = int(np.floor(r0 + t * dr))
                c = int(np.floor(c0 + t * dc))
                if 0 <= r < h and 0 <= c < w and occupied[r, c]:
                    ok = False
                    break
            out[i, j] = ok
            out[j, i] = ok
    return out


@_cached
def _nearest_cells(cells: np.ndarray, points: np.ndarray) -> np.ndarray:  # pragma: no cover
    out = np.empty(points.shape[0], dtype=np.int64)
    for k in range(points.shape[0]):
        best = -1
        best_d = np.inf
        for m in range(cells.shape[0]):
            dr = cells[m, 0] - points[k, 0]
            dc = cells[m, 1] - points[k, 1]
            d = dr * dr + dc * dc
            if d < best_d:
                best_d = d
                best = m
        out[k] = best
    return out


@_cached
def _scan_into(occupied, beliefs, team, pos, offsets, lengths, who, out):  # pragma: no cover
    h, w = occupied.shape
    m = 0
    for k in range(who.shape[0]):
        i = who[k]
        r0 = pos[i, 0]
        c0 = pos[i, 1]
        for j in range(-1, offsets.shape[0]):
            n_steps = 1 if j < 0 else lengths[j]
            for s in range(n_steps):
                if j < 0:
                    r, c = r0, c0
                else:
                    r = r0 + offsets[j, s, 0]
                    c = c0 + offsets[j, s, 1]
                if r < 0 or r >= h or c < 0 or c >= w:
                    break
                code = 2 if occupied[r, c] else 1
                if beliefs[i, r, c] == 0:
                    if m >= out.shape[0]:
                        return -1  # the wrapper raises, as the C kernel does
                    beliefs[i, r, c] = code
                    out[m, 0] = i
                    out[m, 1] = r
                    out[m, 2] = c
                    out[m, 3] = code
                    m += 1
                    if team[r, c] == 0:
                        team[r, c] = code
                if code == 2:
                    break
    return m


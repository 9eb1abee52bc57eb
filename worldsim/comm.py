"""The communication graph: disk model with range rho, optional line of sight.

Works on one formation ``(n, 2)`` or a batch ``(..., n, 2)``. Dead robots are left out by
masking their rows and columns (an ``alive`` mask): connectivity is judged among the living.
"""

from __future__ import annotations

import numpy as np

from worldsim import kernels
from worldsim.config import CommConfig


def disk_adjacency(pos: np.ndarray, rho: float) -> np.ndarray:
    """(…, n, n) bool: True where two robots are within ``rho`` (diagonal False)."""
    p = np.asarray(pos, dtype=np.float64)
    x, y = p[..., 0], p[..., 1]
    dx = x[..., :, None] - x[..., None, :]
    dy = y[..., :, None] - y[..., None, :]
    adj = dx * dx + dy * dy <= rho * rho  # the same sum as .sum(-1) over (dx, dy), without a reduce per pair
    n = p.shape[-2]
    adj[..., np.arange(n), np.arange(n)] = False
    return adj


def line_of_sight(occupied: np.ndarray, pos: np.ndarray, exact: bool = False) -> np.ndarray:
    """(n, n) bool: True where the straight segment between two robots' cell centres crosses
    no occupied cell: sampled every 1/4 cell of its length, so that it may slip past a wall
    cell's corner, or (``exact``, ``CommConfig.los``) every cell whose inside it crosses, and
    both cells beside a corner it passes exactly through."""
    p = np.ascontiguousarray(np.rint(np.asarray(pos, np.float64)).astype(np.int64).reshape(-1, 2))
    return kernels.los_pairs(np.ascontiguousarray(occupied, dtype=np.bool_), p, exact=exact)


def adjacency(
    pos: np.ndarray,
    cfg: CommConfig,
    occupied: np.ndarray | None = None,
    alive: np.ndarray | None = None,
) -> np.ndarray:
    """Comm-graph adjacency for a formation (n, 2) or a batch (…, n, 2).

    ``occupied`` is needed for the 'los' model (the true map in the engine, a belief's known
    obstacles in a prediction). ``alive`` (n,) bool removes dead robots' edges.
    """
    adj = disk_adjacency(pos, cfg.rho)
    if cfg.model == "los":
        if occupied is None:
            raise ValueError("the 'los' comm model needs an obstacle map")
        p = np.asarray(pos)
        if p.ndim == 2:
            adj &= line_of_sight(occupied, p, cfg.los == "exact")
        else:
            flat = p.reshape(-1, *p.shape[-2:])
            los = np.stack([line_of_sight(occupied, f, cfg.los == "exact") for f in flat]).reshape(adj.shape)
            adj &= los
    if alive is not None:
        dead = ~np.asarray(alive, dtype=bool)
        adj[..., dead, :] = False
        adj[..., :, dead] = False
    return adj


HOPS_LISTS_MAX = 12
"""Up to this many robots :func:`hops` searches Python lists, above it numpy matrices."""


def hops(adj: np.ndarray) -> np.ndarray:
    """(n, n) int32 hop counts by BFS on one adjacency; -1 where unreachable, 0 on the diagonal.

    For a team of up to HOPS_LISTS_MAX robots a BFS from each over Python lists (the world
    node runs this every tick, and for 5 robots it takes a quarter of numpy's time, which is
    per-call overhead); for more, a frontier matrix product per hop."""
    a = np.asarray(adj, dtype=bool)
    n = a.shape[0]
    if n > HOPS_LISTS_MAX:
        return _hops_matrix(a)
    nbrs = [[j for j, edge in enumerate(row) if edge] for row in a.tolist()]
    out = []
    for s in range(n):
        d = [-1] * n
        d[s] = 0
        queue = [s]
        for u in queue:  # the queue grows as it is read: breadth first
            du = d[u] + 1
            for v in nbrs[u]:
                if d[v] < 0:
                    d[v] = du
                    queue.append(v)
        out.append(d)
    return np.array(out, dtype=np.int32).reshape(n, n)


def _hops_matrix(a: np.ndarray) -> np.ndarray:
    n = a.shape[0]
    out = np.full((n, n), -1, dtype=np.int32)
    np.fill_diagonal(out, 0)
    frontier = np.eye(n, dtype=bool)
    seen = frontier.copy()
    d = 0
    dt = _matmul_dtype(n)
    af = a.astype(dt)
    while frontier.any():
        d += 1
        nxt = (frontier.astype(dt) @ af) > 0
        nxt &= ~seen
        out[nxt] = d
        seen |= nxt
        frontier = nxt
    return out


def reachability(adj: np.ndarray) -> np.ndarray:
    """(…, n, n) bool transitive closure (i reaches j, multi-hop), diagonal True."""
    a = np.asarray(adj, dtype=bool)
    n = a.shape[-1]
    r = a | np.eye(n, dtype=bool)
    steps = max(1, int(np.ceil(np.log2(max(n, 2)))))
    ri = r.astype(_matmul_dtype(n))
    for _ in range(steps):
        ri = (np.matmul(ri, ri) > 0).astype(ri.dtype)
    return ri > 0


def reaches_all(others: np.ndarray, mover: np.ndarray, robot: int, rho: float, alive: np.ndarray) -> np.ndarray:
    """(K, T) bool, disk model: whether ``robot`` reaches every living robot (multi-hop) with
    the team at ``others[t]`` (T, n, 2) and itself at ``mover[k, t]`` (K, T, 2) instead of
    its column there. The same as ``reachability(adjacency(traj))[:, :, robot][:, :,
    alive].all(-1)`` on the formations ``traj[k, t]`` (tests/test_comm.py holds the two to
    each other), in K*T*n work rather than K*T*n^3: the other living robots' components are
    found once per t, and the robot reaches everyone exactly when it is in range of some
    member of each. ``alive[robot]`` must be True."""
    others = np.asarray(others, np.float64)
    mover = np.asarray(mover, np.float64)
    k, t = mover.shape[:2]
    live = np.asarray(alive, bool).copy()
    if not live[robot]:
        raise ValueError("reaches_all: the moving robot must be alive")
    live[robot] = False
    idx = np.flatnonzero(live)
    if idx.size == 0:
        return np.ones((k, t), bool)
    o = others[:, idx]  # (T, m, 2): the living others only
    # i and j in one component, (T, m, m): once per run of ticks on which nobody else moves
    # (the others wait at the ends of their plans, so the later ticks are mostly one run)
    new = np.ones(t, bool)
    new[1:] = (o[1:] != o[:-1]).any(axis=(1, 2))
    comp = reachability(disk_adjacency(o[new], rho))[np.cumsum(new) - 1]
    dx = mover[:, :, None, 0] - o[None, :, :, 0]
    dy = mover[:, :, None, 1] - o[None, :, :, 1]
    near = dx * dx + dy * dy <= rho * rho  # (K, T, m), the sum disk_adjacency makes
    dt = np.float32  # counts of at most m: exact
    covered = np.matmul(near.transpose(1, 0, 2).astype(dt), comp.astype(dt)) > 0  # (T, K, m)
    return covered.all(axis=-1).T


def _matmul_dtype(n: int) -> type:
    """The dtype in which to multiply 0/1 matrices of side ``n``: float32 from 8 robots on,
    which numpy hands to BLAS (13-17x faster than int32 for 32 robots, where the team's
    connectivity checks took minutes an episode), int32 below, where the per-call overhead
    wins (10 % faster for 5). Exact either way: the sums are counts of at most n."""
    return np.float32 if n >= 8 else np.int32


def _mask_dead(adj: np.ndarray, alive: np.ndarray | None) -> np.ndarray:
    if alive is None:
        return adj
    dead = ~np.asarray(alive, bool)
    if not dead.any():
        return adj
    a = np.array(adj, dtype=bool)
    a[..., dead, :] = False
    a[..., :, dead] = False
    return a


def components(adj: np.ndarray, alive: np.ndarray | None = None) -> np.ndarray:
    """(n,) int32 component label per robot (the smallest member id); -1 for dead robots."""
    adj = _mask_dead(adj, alive)
    reach = reachability(adj)
    n = reach.shape[0]
    labels = np.argmax(reach, axis=1).astype(np.int32)
    if alive is not None:
        labels = np.where(np.asarray(alive, bool), labels, -1).astype(np.int32)
    return labels[:n]


def is_connected(adj: np.ndarray, alive: np.ndarray | None = None) -> np.ndarray | bool:
    """Whether the living robots form one component. Batched over leading axes."""
    adj = _mask_dead(adj, alive)
    reach = reachability(adj)
    n = reach.shape[-1]
    live = np.ones(n, bool) if alive is None else np.asarray(alive, bool)
    if live.sum() <= 1:
        out = np.ones(reach.shape[:-2], dtype=bool)
        return bool(out) if out.ndim == 0 else out
    first = int(np.argmax(live))
    out = reach[..., first, :][..., live].all(axis=-1)
    return bool(out) if np.ndim(out) == 0 else out

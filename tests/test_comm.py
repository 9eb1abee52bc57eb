"""worldsim.comm: the comm graph against pure-Python BFS twins, hand-drawn formations
(a chain, a wall blocking line of sight) and properties of the disk graph."""

from __future__ import annotations

import itertools
import math
from collections import deque

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from worldsim.comm import (
    adjacency,
    components,
    disk_adjacency,
    hops,
    is_connected,
    line_of_sight,
    reachability,
    reaches_all,
)
from worldsim.config import CommConfig
from worldsim.prediction import trajectories

pytestmark = [pytest.mark.timeout(60), pytest.mark.usefixtures("each_backend")]

PROPS = settings(max_examples=60, deadline=None, database=None)


# --- slow twins -----------------------------------------------------------------------


def adj_ref(pos, rho: float) -> list[list[bool]]:
    n = len(pos)
    return [
        [i != j and math.dist(pos[i], pos[j]) <= rho + 1e-12 for j in range(n)] for i in range(n)
    ]


def bfs_hops_ref(adj) -> list[list[int]]:
    n = len(adj)
    out = []
    for s in range(n):
        d = [-1] * n
        d[s] = 0
        q = deque([s])
        while q:
            u = q.popleft()
            for v in range(n):
                if adj[u][v] and d[v] < 0:
                    d[v] = d[u] + 1
                    q.append(v)
        out.append(d)
    return out


def components_ref(adj, alive=None) -> list[int]:
    n = len(adj)
    alive = [True] * n if alive is None else list(alive)
    h = bfs_hops_ref(adj)
    return [min(j for j in range(n) if h[i][j] >= 0) if alive[i] else -1 for i in range(n)]


def connected_ref(adj, alive=None) -> bool:
    n = len(adj)
    live = [i for i in range(n) if alive is None or alive[i]]
    if len(live) <= 1:
        return True
    h = bfs_hops_ref(adj)
    return all(h[live[0]][j] >= 0 for j in live)


def los_ref(occupied, pos) -> list[list[bool]]:
    """The documented rule, pair by pair: the segment between the cell centres, sampled at
    every quarter cell of its length (ends excluded), meets no occupied cell on the map."""
    h, w = len(occupied), len(occupied[0])
    n = len(pos)
    out = [[True] * n for _ in range(n)]
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            (r0, c0), (r1, c1) = (pos[i][0] + 0.5, pos[i][1] + 0.5), (pos[j][0] + 0.5, pos[j][1] + 0.5)
            steps = math.ceil(math.dist((r0, c0), (r1, c1)) / 0.25)
            for s in range(1, steps):
                t = s / steps
                r, c = math.floor(r0 + t * (r1 - r0)), math.floor(c0 + t * (c1 - c0))
                if 0 <= r < h and 0 <= c < w and occupied[r][c]:
                    out[i][j] = False
                    break
    return out


def los_exact_ref(occupied, pos) -> list[list[bool]]:
    """The exact rule, cell by cell in exact fractions: the closed segment between the two cell
    centres touches no occupied cell but the two robots' own (touching a cell's corner counts,
    as a diagonal step needs both cells beside it free); cells off the map block nothing."""
    from fractions import Fraction

    h, w = len(occupied), len(occupied[0])
    n = len(pos)
    out = [[True] * n for _ in range(n)]
    for i, j in itertools.permutations(range(n), 2):
        (r0, c0), (r1, c1) = pos[i], pos[j]
        for r in range(max(0, min(r0, r1)), min(h, max(r0, r1) + 1)):
            for c in range(max(0, min(c0, c1)), min(w, max(c0, c1) + 1)):
                if not occupied[r][c] or (r, c) in ((r0, c0), (r1, c1)):
                    continue
                lo, hi = Fraction(0), Fraction(1)  # t along the segment, clipped to the cell's closed square
                for a0, a1, cell in ((r0, r1, r), (c0, c1, c)):
                    if a0 == a1:
                        continue  # the segment runs along this axis's centre line: inside the band
                    ta, tb = sorted((Fraction(2 * (cell - a0) - 1, 2 * (a1 - a0)), Fraction(2 * (cell - a0) + 1, 2 * (a1 - a0))))
                    lo, hi = max(lo, ta), min(hi, tb)
                if lo <= hi:
                    out[i][j] = False
                    break
            if not out[i][j]:
                break
    return out


def random_formation(rng: np.random.Generator, n: int) -> np.ndarray:
    """Robots clumped in a few groups so that both connected and split graphs occur."""
    centres = rng.uniform(0, 60, size=(int(rng.integers(1, 4)), 2))
    pick = rng.integers(0, len(centres), size=n)
    return np.rint(centres[pick] + rng.normal(0, 6, size=(n, 2))).astype(np.int32)


@pytest.mark.parametrize("seed", range(30))
def test_both_hop_searches_match_the_bfs_twin(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """hops() searches lists up to HOPS_LISTS_MAX robots and matrices above: each, at any
    team size, gives the twin's hop counts."""
    from worldsim import comm

    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 31))
    a = rng.random((n, n)) < rng.uniform(0.05, 0.4)
    a = a | a.T
    np.fill_diagonal(a, False)
    ref = np.array(bfs_hops_ref(a.tolist()), np.int32).reshape(n, n)
    np.testing.assert_array_equal(hops(a), ref)
    np.testing.assert_array_equal(comm._hops_matrix(a), ref)
    monkeypatch.setattr(comm, "HOPS_LISTS_MAX", 10_000)
    np.testing.assert_array_equal(hops(a), ref)


@pytest.mark.parametrize("seed", range(40))
def test_graph_functions_match_bfs_twin(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 13))
    pos = random_formation(rng, n)
    rho = float(rng.uniform(3, 25))
    adj = adjacency(pos, CommConfig(rho=rho))
    ref = adj_ref(pos.tolist(), rho)
    np.testing.assert_array_equal(adj, np.array(ref, bool).reshape(n, n))
    h = bfs_hops_ref(ref)
    np.testing.assert_array_equal(hops(adj), np.array(h, np.int32).reshape(n, n))
    np.testing.assert_array_equal(reachability(adj), np.array(h).reshape(n, n) >= 0)
    np.testing.assert_array_equal(components(adj), components_ref(ref))
    assert is_connected(adj) is connected_ref(ref)
    alive = rng.random(n) < 0.7
    masked = adjacency(pos, CommConfig(rho=rho), alive=alive)
    ref_masked = [[ref[i][j] and alive[i] and alive[j] for j in range(n)] for i in range(n)]
    np.testing.assert_array_equal(masked, np.array(ref_masked, bool).reshape(n, n))
    np.testing.assert_array_equal(components(masked, alive), components_ref(ref_masked, alive))
    assert is_connected(masked, alive) is connected_ref(ref_masked, alive)


def test_random_formations_cover_both_outcomes() -> None:
    # the twin test above is only worth something if it sees split and whole teams
    outcomes = set()
    for seed in range(40):
        rng = np.random.default_rng(seed)
        n = int(rng.integers(1, 13))
        pos = random_formation(rng, n)
        rho = float(rng.uniform(3, 25))
        outcomes.add(bool(is_connected(adjacency(pos, CommConfig(rho=rho)))))
    assert outcomes == {True, False}


@pytest.mark.parametrize("seed", range(8))
def test_batched_is_connected_and_reachability(seed: int) -> None:
    rng = np.random.default_rng(500 + seed)
    k, n = int(rng.integers(1, 30)), int(rng.integers(2, 10))
    forms = np.stack([random_formation(rng, n) for _ in range(k)])
    rho = float(rng.uniform(5, 20))
    adj = adjacency(forms, CommConfig(rho=rho))
    assert adj.shape == (k, n, n)
    alive = rng.random(n) < 0.8
    got = is_connected(adj)
    got_alive = is_connected(adjacency(forms, CommConfig(rho=rho), alive=alive), alive)
    reach = reachability(adj)
    assert np.shape(got) == (k,) and reach.shape == (k, n, n)
    for b in range(k):
        ref = adj_ref(forms[b].tolist(), rho)
        np.testing.assert_array_equal(adj[b], np.array(ref, bool))
        assert bool(got[b]) is connected_ref(ref)
        ref_alive = [[ref[i][j] and alive[i] and alive[j] for j in range(n)] for i in range(n)]
        assert bool(got_alive[b]) is connected_ref(ref_alive, alive)
        np.testing.assert_array_equal(reach[b], np.array(bfs_hops_ref(ref)) >= 0)


@pytest.mark.parametrize("seed", range(6))
def test_reachability_of_large_teams_in_either_dtype_matches_the_bfs_twin(seed: int, monkeypatch) -> None:
    """From 8 robots the matrix products run in float32 (BLAS); both dtypes, batched, give
    the twin's closure."""
    from worldsim import comm

    rng = np.random.default_rng(900 + seed)
    n, k = int(rng.integers(2, 65)), int(rng.integers(1, 6))
    a = rng.random((k, n, n)) < rng.uniform(0.01, 0.2)
    a = a | np.swapaxes(a, -1, -2)
    ref = np.stack([np.array(bfs_hops_ref(a[b].tolist())).reshape(n, n) >= 0 for b in range(k)])
    np.testing.assert_array_equal(reachability(a), ref)
    np.testing.assert_array_equal(comm._hops_matrix(a[0]) >= 0, ref[0])
    other = np.int32 if comm._matmul_dtype(n) is np.float32 else np.float32
    monkeypatch.setattr(comm, "_matmul_dtype", lambda _n: other)
    np.testing.assert_array_equal(reachability(a), ref)
    np.testing.assert_array_equal(comm._hops_matrix(a[0]), np.array(bfs_hops_ref(a[0].tolist()), np.int32).reshape(n, n))


def reaches_all_ref(others: np.ndarray, mover: np.ndarray, robot: int, rho: float, alive: np.ndarray) -> np.ndarray:
    """The robot reaches every living robot, formation by formation, by BFS on the pairwise graph."""
    k, t = mover.shape[:2]
    out = np.zeros((k, t), bool)
    for a in range(k):
        for b in range(t):
            pos = others[b].copy()
            pos[robot] = mover[a, b]
            ref = adj_ref(pos.tolist(), rho)
            ref = [[ref[i][j] and alive[i] and alive[j] for j in range(len(pos))] for i in range(len(pos))]
            h = bfs_hops_ref(ref)
            out[a, b] = all(h[robot][j] >= 0 for j in range(len(pos)) if alive[j])
    return out


@pytest.mark.parametrize("seed", range(10))
def test_reaches_all_matches_the_whole_graph_and_the_bfs_twin(seed: int) -> None:
    """The on-the-way check's short cut (the others' components once per tick, then the
    mover's links to them) gives what the whole graph of every formation gives."""
    rng = np.random.default_rng(1300 + seed)
    n = int(rng.choice([2, 3, 5, 8, 13, 32, 64]))
    k, t = int(rng.integers(1, 7)), int(rng.integers(1, 9))
    others = np.stack([random_formation(rng, n) for _ in range(t)]).astype(np.float64)
    if seed % 2:  # runs of ticks on which the others stand still, as at the ends of their plans
        others = others[np.sort(rng.integers(0, t, t))]
    mover = np.stack([random_formation(rng, t) for _ in range(k)]).astype(np.float64)  # (K, T, 2)
    robot = int(rng.integers(0, n))
    alive = rng.random(n) < 0.8
    alive[robot] = True
    rho = float(rng.choice([5.0, 10.0, rng.uniform(3, 25)]))  # integer cells: ties at exactly rho occur
    got = reaches_all(others, mover, robot, rho, alive)
    whole = reachability(adjacency(trajectories(others, mover, robot), CommConfig(rho=rho), alive=alive))[:, :, robot][:, :, alive].all(axis=-1)
    np.testing.assert_array_equal(got, whole)
    if n <= 13:
        np.testing.assert_array_equal(got, reaches_all_ref(others, mover, robot, rho, alive))


def test_reaches_all_cases_cover_both_outcomes_and_edges() -> None:
    seen = set()
    for seed in range(10):
        rng = np.random.default_rng(1300 + seed)
        n = int(rng.choice([2, 3, 5, 8, 13, 32, 64]))
        k, t = int(rng.integers(1, 7)), int(rng.integers(1, 6))
        others = np.stack([random_formation(rng, n) for _ in range(t)]).astype(np.float64)
        mover = np.stack([random_formation(rng, t) for _ in range(k)]).astype(np.float64)
        robot = int(rng.integers(0, n))
        alive = rng.random(n) < 0.8
        alive[robot] = True
        rho = float(rng.choice([5.0, 10.0, rng.uniform(3, 25)]))
        seen |= set(reaches_all(others, mover, robot, rho, alive).ravel().tolist())
    assert seen == {True, False}
    # alone, or every other robot dead: it reaches everyone; a dead mover is refused
    alive = np.array([True, False, False])
    team, mover = np.zeros((3, 3, 2)), np.zeros((2, 3, 2))  # T = 3 ticks, K = 2 candidates
    assert reaches_all(team, mover, 0, 4.0, alive).shape == (2, 3)
    assert reaches_all(team, mover, 0, 4.0, alive).all()
    with pytest.raises(ValueError, match="alive"):
        reaches_all(team, mover, 1, 4.0, alive)
    # in range of one member of each component joins them: 0 - [1] - 2 with 1 moving
    others = np.array([[[0.0, 0.0], [50.0, 50.0], [0.0, 8.0]]])
    assert reaches_all(others, np.array([[[0.0, 4.0]]]), 1, 4.0, np.ones(3, bool))[0, 0]
    assert not reaches_all(others, np.array([[[0.0, 3.0]]]), 1, 4.0, np.ones(3, bool))[0, 0]


def test_reaches_all_sees_a_move_of_any_other_robot_not_only_the_first() -> None:
    """The others' components are found once per run of ticks on which nobody else moves:
    a move of robot 2 alone (robot 1, the first other, stands still) starts a new run. The
    chain mover - 1 - 2 - 3 holds at t0; at t1 robot 2 steps out and 3 is cut off."""
    t0 = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 4.0], [0.0, 8.0]])
    t1 = t0.copy()
    t1[2] = [50.0, 50.0]
    others = np.stack([t0, t1])  # (T=2, n=4, 2); robot 0 is the mover
    mover = np.array([[[0.0, -3.0], [0.0, -3.0]]])  # (K=1, T=2, 2): in range of robot 1 only
    alive = np.ones(4, bool)
    got = reaches_all(others, mover, 0, 4.0, alive)
    whole = reachability(adjacency(trajectories(others, mover, 0), CommConfig(rho=4.0), alive=alive))[:, :, 0].all(axis=-1)
    np.testing.assert_array_equal(whole, [[True, False]])
    np.testing.assert_array_equal(got, whole)


# --- hand-drawn formations ------------------------------------------------------------

CHAIN = np.array([[5, 2], [5, 6], [5, 10]])  # A - B - C, 4 cells apart


@pytest.mark.parametrize(
    ("rho", "edges", "hop_ac", "connected"),
    [
        pytest.param(3.9, set(), -1, False, id="rho-below-spacing-no-edge"),
        pytest.param(4.0, {(0, 1), (1, 2)}, 2, True, id="rho-equal-spacing-chain"),
        pytest.param(7.9, {(0, 1), (1, 2)}, 2, True, id="chain-two-hops"),
        pytest.param(8.0, {(0, 1), (1, 2), (0, 2)}, 1, True, id="triangle"),
    ],
)
def test_chain_a_b_c(rho: float, edges: set, hop_ac: int, connected: bool) -> None:
    adj = adjacency(CHAIN, CommConfig(rho=rho))
    assert {(i, j) for i, j in np.argwhere(adj) if i < j} == edges
    h = hops(adj)
    assert h[0, 2] == h[2, 0] == hop_ac
    assert (np.diag(h) == 0).all()
    assert is_connected(adj) is connected


def test_chain_losing_the_middle_robot_splits_it() -> None:
    cfg = CommConfig(rho=5.0)
    alive = np.array([True, False, True])
    adj = adjacency(CHAIN, cfg, alive=alive)
    assert not adj.any()
    np.testing.assert_array_equal(components(adj, alive), [0, -1, 2])
    assert is_connected(adj, alive) is False
    # losing an end robot keeps the rest connected
    alive_end = np.array([True, True, False])
    adj_end = adjacency(CHAIN, cfg, alive=alive_end)
    np.testing.assert_array_equal(components(adj_end, alive_end), [0, 0, -1])
    assert is_connected(adj_end, alive_end) is True
    assert is_connected(adj_end[:1, :1]) is True  # a lone robot is connected


def test_dead_relay_does_not_connect_the_living() -> None:
    adj = adjacency(CHAIN, CommConfig(rho=5.0))  # unmasked chain 0-1-2
    alive = np.array([True, False, True])
    assert is_connected(adj, alive) is False
    np.testing.assert_array_equal(components(adj, alive), [0, -1, 2])


def _cells(*cells: tuple[int, int]) -> np.ndarray:
    occ = np.zeros((5, 5), bool)
    for cell in cells:
        occ[cell] = True
    return occ


WALL = np.zeros((5, 9), bool)
WALL[:, 4] = True  # a wall column between the two robots


@pytest.mark.parametrize(
    ("occupied", "pos", "los"),
    [
        pytest.param(WALL, [[2, 1], [2, 7]], False, id="wall-between"),
        pytest.param(np.zeros((5, 9), bool), [[2, 1], [2, 7]], True, id="open-room"),
        pytest.param(WALL, [[0, 1], [4, 3]], True, id="same-side-of-wall"),
        pytest.param(_cells((2, 2)), [[2, 1], [2, 3]], False, id="single-wall-cell-on-segment"),
        pytest.param(_cells((1, 2)), [[2, 1], [2, 3]], True, id="wall-cell-next-to-segment"),
        pytest.param(_cells((1, 1)), [[0, 0], [2, 2]], False, id="diagonal-through-wall-cell"),
    ],
)
def test_line_of_sight_model(occupied: np.ndarray, pos, los: bool) -> None:
    pos = np.array(pos)
    disk = adjacency(pos, CommConfig(rho=10.0, model="disk"))
    assert disk[0, 1], "the robots are in range"
    adj = adjacency(pos, CommConfig(rho=10.0, model="los"), occupied)
    assert bool(adj[0, 1]) is los and bool(adj[1, 0]) is los
    np.testing.assert_array_equal(line_of_sight(occupied, pos)[0, 1], los)


def test_line_of_sight_matches_twin() -> None:
    """Random clutter from sparse to dense, robots anywhere (on walls and off the map's
    edge included): the kernel equals the pair-by-pair rule, and both answers occur."""
    rng = np.random.default_rng(8)
    answers = set()
    for _ in range(12):
        occ = rng.random((int(rng.integers(8, 50)), int(rng.integers(8, 50)))) < rng.uniform(0.02, 0.3)
        pos = np.stack([rng.integers(-2, occ.shape[0] + 2, 9), rng.integers(-2, occ.shape[1] + 2, 9)], axis=1)
        ref = los_ref(occ.tolist(), pos.tolist())
        assert line_of_sight(occ, pos).tolist() == ref
        answers |= {v for i, row in enumerate(ref) for j, v in enumerate(row) if i != j}
    assert answers == {True, False}


def test_line_of_sight_edge_cases_match_the_twin() -> None:
    """No robot, one robot, robots on one cell (a segment of length 0: no sample), robots
    next to each other and on the map's corners, a one-cell map and a long diagonal through
    a maze: the kernel's answer is the pair-by-pair rule's."""
    rng = np.random.default_rng(21)
    assert line_of_sight(np.zeros((4, 4), bool), np.zeros((0, 2))).shape == (0, 0)
    assert line_of_sight(np.ones((4, 4), bool), np.array([[1, 1]])).tolist() == [[True]]
    for occ in (np.ones((1, 1), bool), np.ones((3, 3), bool), rng.random((40, 40)) < 0.4, rng.random((7, 60)) < 0.1):
        h, w = occ.shape
        corners = [[0, 0], [0, w - 1], [h - 1, 0], [h - 1, w - 1]]
        pos = np.array(corners + corners[:2] + [[h // 2, w // 2], [h // 2, min(w - 1, w // 2 + 1)]])
        assert line_of_sight(occ, pos).tolist() == los_ref(occ.tolist(), pos.tolist()), occ.shape


def test_exact_line_of_sight_matches_its_twin() -> None:
    """Random clutter, robots anywhere (on walls and off the map's edge included), and robots
    on a lattice of diagonal walls, where segments pass exactly through corners: the exact
    kernel equals the cell-by-cell rule, and both answers occur."""
    rng = np.random.default_rng(81)
    answers = set()
    for k in range(14):
        occ = rng.random((int(rng.integers(6, 40)), int(rng.integers(6, 40)))) < rng.uniform(0.02, 0.3)
        if k % 3 == 0:  # diagonal walls: corner crossings everywhere
            rows, cols = np.indices(occ.shape)
            occ = (rows + cols) % 7 == 0
        pos = np.stack([rng.integers(-2, occ.shape[0] + 2, 9), rng.integers(-2, occ.shape[1] + 2, 9)], axis=1)
        ref = los_exact_ref(occ.tolist(), pos.tolist())
        assert line_of_sight(occ, pos, exact=True).tolist() == ref
        answers |= {v for i, row in enumerate(ref) for j, v in enumerate(row) if i != j}
    assert answers == {True, False}


def test_no_exact_line_of_sight_crosses_a_diagonal_wall_where_the_sampled_one_slips_through() -> None:
    """A one-cell diagonal wall (r = c) splits a 20x20 map in two halves no robot can cross:
    the exact model links no pair across it; the sampled one (the default) links some, which is
    why 'exact' exists (CommConfig.los)."""
    occ = np.eye(20, dtype=bool)
    cells = [(r, c) for r in range(20) for c in range(20) if r != c]
    pos = np.array(cells)
    across = (pos[:, None, 0] > pos[:, None, 1]) != (pos[None, :, 0] > pos[None, :, 1])
    assert not line_of_sight(occ, pos, exact=True)[across].any()
    assert line_of_sight(occ, pos)[across].any()
    # a segment through a corner with one wall beside it: blocked exactly, as a diagonal step would be
    pair = np.array([[0, 0], [2, 2]])
    for wall, sight in (((1, 0), False), ((0, 1), False), ((1, 1), False), ((0, 2), True), ((2, 0), True)):
        one = np.zeros((3, 3), bool)
        one[wall] = True
        assert bool(line_of_sight(one, pair, exact=True)[0, 1]) is sight, wall


@pytest.mark.parametrize("seed", range(4))
def test_batched_los_adjacency_is_each_formations_own(seed: int) -> None:
    """The 'los' model on a batch (one kernel call per formation, stacked back) gives each
    formation what it gets alone, dead robots masked, fractional cells rounded alike."""
    rng = np.random.default_rng(700 + seed)
    occ = rng.random((30, 30)) < 0.2
    n, k = int(rng.integers(1, 8)), int(rng.integers(1, 6))
    forms = rng.uniform(-1, 31, size=(2, k, n, 2))
    alive = rng.random(n) < 0.8
    cfg = CommConfig(rho=float(rng.uniform(4, 20)), model="los")
    got = adjacency(forms, cfg, occ, alive)
    assert got.shape == (2, k, n, n)
    for a, b in itertools.product(range(2), range(k)):
        ref = np.array(adj_ref(forms[a, b].tolist(), cfg.rho), bool).reshape(n, n)
        ref &= np.array(los_ref(occ.tolist(), np.rint(forms[a, b]).astype(int).tolist()), bool).reshape(n, n)
        ref &= alive[:, None] & alive[None, :]
        np.testing.assert_array_equal(got[a, b], ref)
        np.testing.assert_array_equal(got[a, b], adjacency(forms[a, b], cfg, occ, alive))


def test_los_model_needs_a_map_and_works_batched() -> None:
    with pytest.raises(ValueError, match="obstacle map"):
        adjacency(CHAIN, CommConfig(model="los"))
    forms = np.array([[[2, 1], [2, 7]], [[0, 1], [4, 3]], [[2, 1], [2, 3]]])
    adj = adjacency(forms, CommConfig(rho=5.0, model="los"), WALL)
    # wall-between but too far anyway / same side in range / same side in range
    np.testing.assert_array_equal(adj[:, 0, 1], [False, True, True])


# --- properties -----------------------------------------------------------------------

formations = st.integers(1, 10).flatmap(
    lambda n: st.lists(st.tuples(st.integers(0, 40), st.integers(0, 40)), min_size=n, max_size=n)
)


@PROPS
@given(pos=formations, rho=st.floats(0.5, 40.0), extra=st.floats(0.0, 20.0))
def test_disk_graph_symmetric_zero_diagonal_monotone(pos, rho: float, extra: float) -> None:
    p = np.array(pos)
    a = disk_adjacency(p, rho)
    b = disk_adjacency(p, rho + extra)
    assert a.dtype == bool
    np.testing.assert_array_equal(a, a.T)
    assert not np.diag(a).any()
    assert not (a & ~b).any(), "a larger rho never removes an edge"
    if is_connected(a):
        assert is_connected(b)
    h = hops(a)
    np.testing.assert_array_equal(h, h.T)
    hb = hops(b)
    assert ((hb <= h) | (h < 0)).all(), "more edges never lengthen a route"


@PROPS
@given(pos=formations, rho=st.floats(0.5, 40.0), perm_seed=st.integers(0, 10_000))
def test_connectivity_invariant_under_permutation(pos, rho: float, perm_seed: int) -> None:
    p = np.array(pos)
    perm = np.random.default_rng(perm_seed).permutation(len(p))
    a = adjacency(p, CommConfig(rho=rho))
    b = adjacency(p[perm], CommConfig(rho=rho))
    np.testing.assert_array_equal(b, a[np.ix_(perm, perm)])
    assert is_connected(a) is is_connected(b)
    np.testing.assert_array_equal(hops(b), hops(a)[np.ix_(perm, perm)])
    # same partition into components, whatever the labels
    la, lb = components(a), components(b)
    same_a = la[:, None] == la[None, :]
    same_b = lb[:, None] == lb[None, :]
    np.testing.assert_array_equal(same_b, same_a[np.ix_(perm, perm)])


def test_hops_on_a_wide_graph() -> None:
    n = 258
    adj = np.zeros((n, n), bool)
    adj[0, 1:257] = True
    adj[1:257, 257] = True
    adj |= adj.T
    assert hops(adj)[0, 257] == 2


def test_line_of_sight_takes_a_fractional_position_at_its_nearest_cell() -> None:
    """A prediction puts robots between cells (pushed along a unit vector): line of sight
    is judged from the nearest cell, as predicted_gains takes it. At row 0.6 both robots are
    on row 1, whose (1, 2) is a wall; at row 0.4 they are on row 0, which is clear."""
    occ = _cells((1, 2))
    assert not line_of_sight(occ, np.array([[0.6, 0.0], [0.6, 4.0]]))[0, 1]
    assert line_of_sight(occ, np.array([[0.4, 0.0], [0.4, 4.0]]))[0, 1]
    adj = adjacency(np.array([[[0.6, 0.0], [0.6, 4.0]], [[0.4, 0.0], [0.4, 4.4]]]), CommConfig(rho=5.0, model="los"), occ)
    np.testing.assert_array_equal(adj[:, 0, 1], [False, True])

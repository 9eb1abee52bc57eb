"""worldsim.goals: frontier rule, clustering and goals against a pure-Python twin, hand-drawn
beliefs with their expected frontiers, and properties of regular goals and candidates."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from worldsim.config import GoalConfig
from worldsim.goals import candidates, frontier_mask, frontiers, regular_goals
from worldsim.grid import FREE, OCCUPIED, UNKNOWN, distance_field

pytestmark = [pytest.mark.timeout(60), pytest.mark.usefixtures("each_backend")]

PROPS = settings(max_examples=40, deadline=None, database=None)
_N4 = [(-1, 0), (1, 0), (0, -1), (0, 1)]
_N8 = [(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if (dr, dc) != (0, 0)]


def codes(text: str) -> np.ndarray:
    """'?' unknown, '.' free, '#' occupied."""
    table = {"?": UNKNOWN, ".": FREE, "#": OCCUPIED}
    rows = [line.strip() for line in text.strip().splitlines()]
    return np.array([[table[ch] for ch in row] for row in rows], dtype=np.uint8)


def cells_of(mask: np.ndarray) -> set[tuple[int, int]]:
    return {(int(r), int(c)) for r, c in np.argwhere(mask)}


# --- the slow twin --------------------------------------------------------------------


def frontier_ref(belief: np.ndarray) -> set[tuple[int, int]]:
    h, w = belief.shape
    out = set()
    for r in range(h):
        for c in range(w):
            if belief[r, c] != UNKNOWN:
                continue
            if any(
                0 <= r + dr < h and 0 <= c + dc < w and belief[r + dr, c + dc] == FREE
                for dr, dc in _N4
            ):
                out.add((r, c))
    return out


def clusters_ref(cells: set[tuple[int, int]]) -> list[list[tuple[int, int]]]:
    """8-connected flood fill."""
    left = set(cells)
    out = []
    while left:
        seed = min(left)
        left.discard(seed)
        stack, comp = [seed], [seed]
        while stack:
            r, c = stack.pop()
            for dr, dc in _N8:
                nb = (r + dr, c + dc)
                if nb in left:
                    left.discard(nb)
                    stack.append(nb)
                    comp.append(nb)
        out.append(sorted(comp))
    return out


def frontiers_ref(belief: np.ndarray, dist: np.ndarray, min_size: int):
    """Kept clusters: big enough and touching (4-neighbour) a reachable cell; when none is
    big enough, every touching cluster."""
    h, w = belief.shape
    touching = []
    for comp in clusters_ref(frontier_ref(belief)):
        touches = any(
            0 <= r + dr < h and 0 <= c + dc < w and dist[r + dr, c + dc] >= 0
            for r, c in comp
            for dr, dc in _N4
        )
        if touches:
            touching.append(comp)
    return [comp for comp in touching if len(comp) >= min_size] or touching


def random_belief(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """A belief with blobs of unknown over a random true map, the robot on a free cell."""
    h, w = (int(v) for v in rng.integers(15, 41, size=2))
    truth = np.where(rng.random((h, w)) < rng.uniform(0.05, 0.3), OCCUPIED, FREE)
    coarse = rng.random((h // 3 + 1, w // 3 + 1)) < rng.uniform(0.2, 0.6)
    unknown = np.kron(coarse, np.ones((3, 3), bool))[:h, :w] | (rng.random((h, w)) < 0.05)
    belief = np.where(unknown, UNKNOWN, truth).astype(np.uint8)
    free = np.argwhere(belief == FREE)
    start = tuple(int(v) for v in free[rng.integers(len(free))])
    dist = distance_field(belief == FREE, np.array([start]))
    return belief, dist, start


@pytest.mark.parametrize("seed", range(30))
def test_frontiers_match_slow_twin(seed: int) -> None:
    rng = np.random.default_rng(seed)
    belief, dist, _ = random_belief(rng)
    min_size = [1, 2, 3, 5, 8][seed % 5]
    cfg = GoalConfig(min_frontier_size=min_size)

    assert cells_of(frontier_mask(belief)) == frontier_ref(belief)

    fr = frontiers(belief, dist, cfg)
    kept = frontiers_ref(belief, dist, min_size)
    assert sorted(fr.sizes.tolist()) == sorted(len(k) for k in kept)
    assert cells_of(fr.cells) == {cell for k in kept for cell in k}
    ref_centroids = sorted(tuple(np.mean(k, axis=0)) for k in kept)
    got_centroids = sorted(map(tuple, fr.centroids.tolist()))
    np.testing.assert_allclose(
        np.array(got_centroids).reshape(-1, 2), np.array(ref_centroids).reshape(-1, 2), atol=1e-9
    )
    # each goal: a reachable cell, the Euclidean-nearest such cell to its cluster's centroid
    reach = np.argwhere(dist >= 0).astype(np.float64)
    assert fr.goals.dtype == np.int32
    for goal, centroid in zip(fr.goals, fr.centroids, strict=True):
        assert dist[goal[0], goal[1]] >= 0
        assert belief[goal[0], goal[1]] == FREE
        best = ((reach - centroid) ** 2).sum(axis=1).min()
        assert ((goal - centroid) ** 2).sum() == pytest.approx(best, abs=1e-9)


# --- hand-drawn beliefs ---------------------------------------------------------------

THREE_GAPS = """
####???##
?.......?
?.......?
#...#...#
#########
"""

UNREACHABLE_POCKET = """
#######
#..#.?#
#..#..#
#######
"""

DIAGONAL_ONLY = """
?#...
#....
.....
"""

DIAGONAL_TOUCH = """
.#?.
..#.
####
"""


@pytest.mark.parametrize(
    ("drawing", "start", "min_size", "mask", "sizes", "goals"),
    [
        pytest.param(
            THREE_GAPS,
            (1, 4),
            2,
            {(0, 4), (0, 5), (0, 6), (1, 0), (2, 0), (1, 8), (2, 8)},
            [2, 2, 3],
            {(1, 1), (1, 5), (1, 7)},
            id="three-gaps",
        ),
        pytest.param(
            THREE_GAPS,
            (1, 4),
            3,
            {(0, 4), (0, 5), (0, 6), (1, 0), (2, 0), (1, 8), (2, 8)},
            [3],
            {(1, 5)},
            id="three-gaps-small-dropped",
        ),
        pytest.param(
            UNREACHABLE_POCKET,
            (1, 1),
            1,
            {(1, 5)},
            [],
            set(),
            id="frontier-behind-wall-unreachable",
        ),
        pytest.param(
            UNREACHABLE_POCKET,
            (2, 4),
            1,
            {(1, 5)},
            [1],
            {(1, 4)},
            id="frontier-in-pocket-reachable",
        ),
        pytest.param(
            UNREACHABLE_POCKET,
            (2, 4),
            2,
            {(1, 5)},
            [1],
            {(1, 4)},
            id="only-small-clusters-kept-rather-than-none",
        ),
        pytest.param(
            DIAGONAL_ONLY,
            (2, 2),
            1,
            set(),
            [],
            set(),
            id="diagonal-free-neighbour-is-no-frontier",
        ),
        pytest.param(
            # (0, 2)'s free 4-neighbour is an unreachable pocket; the reachable (1, 1) only
            # touches it diagonally, which does not make it usable
            DIAGONAL_TOUCH,
            (1, 0),
            1,
            {(0, 2)},
            [],
            set(),
            id="frontier-touching-the-reachable-area-only-diagonally-is-dropped",
        ),
    ],
)
def test_hand_drawn_frontiers(drawing, start, min_size, mask, sizes, goals) -> None:
    belief = codes(drawing)
    dist = distance_field(belief == FREE, np.array([start]))
    assert cells_of(frontier_mask(belief)) == mask
    fr = frontiers(belief, dist, GoalConfig(min_frontier_size=min_size))
    assert sorted(fr.sizes.tolist()) == sizes
    assert {tuple(map(int, g)) for g in fr.goals} == goals
    assert len(fr.goals) == len(fr.centroids) == len(fr.sizes)
    kept = {cell for k in frontiers_ref(belief, dist, min_size) for cell in k}
    assert cells_of(fr.cells) == kept


def test_three_gaps_centroids_and_tie_break() -> None:
    belief = codes(THREE_GAPS)
    dist = distance_field(belief == FREE, np.array([(1, 4)]))
    fr = frontiers(belief, dist, GoalConfig(min_frontier_size=1))
    by_centroid = {
        tuple(c): tuple(map(int, g)) for c, g in zip(fr.centroids.tolist(), fr.goals, strict=True)
    }
    # (1.5, 0) is as near (1, 1) as (2, 1): the first cell in row-major order wins
    assert by_centroid == {(1.5, 0.0): (1, 1), (0.0, 5.0): (1, 5), (1.5, 8.0): (1, 7)}


def test_candidates_nearest_first_without_regular() -> None:
    belief = codes(THREE_GAPS)
    dist = distance_field(belief == FREE, np.array([(1, 4)]))
    cfg = GoalConfig(min_frontier_size=2, n_regular=0)
    cands, fr = candidates(belief, dist, cfg, np.random.default_rng(0))
    assert len(cands) == 3 and len(fr.goals) == 3
    assert tuple(cands.cells[0]) == (1, 5)
    assert {tuple(map(int, c)) for c in cands.cells[1:]} == {(1, 1), (1, 7)}
    np.testing.assert_array_equal(cands.dist, [1, 3, 3])
    assert cands.is_frontier.all()
    np.testing.assert_array_equal(cands.size, [3, 2, 2])


def test_candidate_at_own_cell_is_left_out() -> None:
    belief = codes(THREE_GAPS)
    dist = distance_field(belief == FREE, np.array([(1, 5)]))  # on the top gap's goal
    cands, fr = candidates(
        belief, dist, GoalConfig(min_frontier_size=2, n_regular=0), np.random.default_rng(0)
    )
    assert (1, 5) in {tuple(map(int, g)) for g in fr.goals}
    assert (1, 5) not in {tuple(map(int, c)) for c in cands.cells}
    assert len(cands) == 2 and (cands.dist > 0).all()


def test_candidates_respect_k_max_and_frontier_share() -> None:
    belief = codes(THREE_GAPS)
    dist = distance_field(belief == FREE, np.array([(1, 4)]))
    cfg = GoalConfig(k_max=3, n_regular=2, regular_spacing=0.0, min_frontier_size=1)
    cands, _ = candidates(belief, dist, cfg, np.random.default_rng(0))
    assert len(cands) == 3
    np.testing.assert_array_equal(cands.is_frontier, [True, False, False])
    assert tuple(cands.cells[0]) == (1, 5)
    np.testing.assert_array_equal(cands.size[1:], [0, 0])
    # the leader's call: frontier goals only, all three fit
    lead, _ = candidates(belief, dist, cfg, np.random.default_rng(0), with_regular=False)
    assert len(lead) == 3 and lead.is_frontier.all()


def test_no_frontier_gives_empty_results() -> None:
    belief = codes(
        """
        #####
        #...#
        #####
        """
    )
    dist = distance_field(belief == FREE, np.array([(1, 1)]))
    fr = frontiers(belief, dist, GoalConfig())
    assert fr.goals.shape == (0, 2) and fr.sizes.shape == (0,) and not fr.cells.any()
    cands, _ = candidates(belief, dist, GoalConfig(n_regular=0), np.random.default_rng(0))
    assert len(cands) == 0 and cands.cells.shape == (0, 2)


def test_regular_goals_on_open_room() -> None:
    belief = np.full((12, 12), FREE, np.uint8)
    dist = distance_field(belief == FREE, np.array([(0, 0)]))
    cfg = GoalConfig(n_regular=6, regular_spacing=4.0)
    a = regular_goals(dist, cfg, np.random.default_rng(5))
    b = regular_goals(dist, cfg, np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)
    assert a.shape == (6, 2) and a.dtype == np.int32
    assert not (a == [0, 0]).all(axis=1).any(), "the robot's own cell (distance 0) is no goal"
    d = np.linalg.norm(a[:, None].astype(float) - a[None].astype(float), axis=-1)
    assert (d[~np.eye(6, dtype=bool)] >= 4.0).all()
    assert regular_goals(dist, cfg, np.random.default_rng(5), n=0).shape == (0, 2)
    # nothing reachable beyond the source -> nothing to sample
    lone = distance_field(np.eye(1, dtype=bool), np.array([(0, 0)]))
    assert regular_goals(lone, cfg, np.random.default_rng(0)).shape == (0, 2)


# --- properties -----------------------------------------------------------------------


@PROPS
@given(seed=st.integers(0, 2**32 - 1))
def test_frontier_cells_are_unknown_next_to_free(seed: int) -> None:
    belief, dist, _ = random_belief(np.random.default_rng(seed))
    mask = frontier_mask(belief)
    assert (belief[mask] == UNKNOWN).all()
    padded = np.pad(belief, 1, constant_values=OCCUPIED)
    near_free = np.zeros(belief.shape, bool)
    for dr, dc in _N4:
        near_free |= (
            padded[1 + dr : 1 + dr + belief.shape[0], 1 + dc : 1 + dc + belief.shape[1]] == FREE
        )
    np.testing.assert_array_equal(mask, (belief == UNKNOWN) & near_free)
    fr = frontiers(belief, dist, GoalConfig(min_frontier_size=1))
    assert not (fr.cells & ~mask).any()


@PROPS
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(0, 20),
    spacing=st.floats(0.0, 8.0),
    n_avoid=st.integers(0, 4),
)
def test_regular_goals_spaced_reachable_known_free(seed, n, spacing, n_avoid) -> None:
    rng = np.random.default_rng(seed)
    belief, dist, _ = random_belief(rng)
    cfg = GoalConfig(k_max=32, n_regular=n, regular_spacing=spacing)
    free = np.argwhere(belief == FREE)
    avoid = free[rng.choice(len(free), size=min(n_avoid, len(free)), replace=False)]
    goals = regular_goals(dist, cfg, rng, avoid=avoid)
    assert goals.shape[1] == 2 and len(goals) <= n
    assert len({tuple(g) for g in goals.tolist()}) == len(goals)
    for g in goals:
        assert belief[g[0], g[1]] == FREE
        assert dist[g[0], g[1]] > 0
    pts = np.concatenate([goals, avoid]).astype(float)
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    k = len(goals)
    off = ~np.eye(len(pts), dtype=bool)
    off[k:, k:] = False  # avoid cells among themselves are not constrained
    assert (d[off] >= spacing - 1e-9).all()


def regular_goals_ref(dist, cfg, rng, n=None, avoid=None) -> np.ndarray:
    """The sampling rule written out on numpy rows, pair by pair."""
    n = cfg.n_regular if n is None else n
    pool = np.argwhere(dist > 0)
    if n <= 0 or len(pool) == 0:
        return np.zeros((0, 2), np.int32)
    order = rng.choice(len(pool), size=min(len(pool), 4 * n), replace=False)
    chosen, taken = [], [] if avoid is None else list(np.asarray(avoid).reshape(-1, 2))
    for k in order:
        if all(((pool[k] - t) ** 2).sum() >= cfg.regular_spacing**2 for t in taken):
            chosen.append(pool[k])
            taken.append(pool[k])
            if len(chosen) == n:
                break
    return np.array(chosen, dtype=np.int32).reshape(-1, 2)


@PROPS
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 40), spacing=st.sampled_from([0.0, 1.0, 2.5, 3.0, 5.0, 7.9]),
       n_avoid=st.integers(0, 6))
def test_regular_goals_match_the_twin(seed, n, spacing, n_avoid) -> None:
    rng = np.random.default_rng(seed)
    belief, dist, _ = random_belief(rng)
    cfg = GoalConfig(k_max=64, n_regular=n, regular_spacing=spacing)
    free = np.argwhere(belief == FREE).astype(np.int32)  # as the frontier goals come: int32
    avoid = free[rng.choice(len(free), size=min(n_avoid, len(free)), replace=False)] if n_avoid else None
    got = regular_goals(dist, cfg, np.random.default_rng(seed + 1), avoid=avoid)
    np.testing.assert_array_equal(got, regular_goals_ref(dist, cfg, np.random.default_rng(seed + 1), avoid=avoid))
    assert got.dtype == np.int32


@PROPS
@given(seed=st.integers(0, 2**32 - 1), k_max=st.integers(1, 12), n_reg=st.integers(0, 6))
def test_candidates_properties(seed: int, k_max: int, n_reg: int) -> None:
    rng = np.random.default_rng(seed)
    belief, dist, _ = random_belief(rng)
    cfg = GoalConfig(
        k_max=k_max, n_regular=min(n_reg, k_max), regular_spacing=2.0, min_frontier_size=2
    )
    cands, fr = candidates(belief, dist, cfg, rng)
    k = len(cands)
    assert k <= k_max
    assert cands.cells.shape == (k, 2) and cands.dist.shape == cands.size.shape == (k,)
    nf = int(cands.is_frontier.sum())
    assert cands.is_frontier[:nf].all() and not cands.is_frontier[nf:].any(), "frontiers first"
    assert nf <= k_max - cfg.n_regular, "frontiers leave n_regular slots"
    assert (np.diff(cands.dist[:nf]) >= 0).all(), "frontier goals nearest first"
    assert (cands.dist > 0).all(), "no candidate at the robot's own cell"
    np.testing.assert_array_equal(cands.dist, dist[cands.cells[:, 0], cands.cells[:, 1]])
    assert len({tuple(c) for c in cands.cells[:nf]}) == nf, "one frontier candidate per cell"
    # clusters under min_frontier_size are kept only when no cluster reaches it (a doorway)
    assert (cands.size[:nf] >= 2).all() or (fr.sizes < 2).all()
    assert (cands.size[:nf] >= 1).all() and (cands.size[nf:] == 0).all()
    fgoals = {tuple(g) for g in fr.goals.tolist()}
    assert {tuple(c) for c in cands.cells[:nf].tolist()} <= fgoals
    assert (belief[cands.cells[:, 0], cands.cells[:, 1]] == FREE).all()


def _disk_seen_from(center: tuple[int, int], radius: int, size: int = 41) -> np.ndarray:
    """A belief where one lidar scan from ``center`` saw free space within ``radius``: a ring
    of frontier around a disk, whose centroid is the centre, out of reach of every frontier
    cell for a lidar of that range."""
    rr, cc = np.mgrid[:size, :size]
    belief = np.full((size, size), UNKNOWN, np.uint8)
    belief[(rr - center[0]) ** 2 + (cc - center[1]) ** 2 <= radius * radius] = FREE
    return belief


def _in_view_twin(belief: np.ndarray, dist: np.ndarray, goal, centroid, cluster: set, view: float):
    """The obvious rule: keep the goal if some cell of its cluster lies within ``view``;
    else the reachable cell 4-touching the cluster nearest the centroid, first in row-major
    order on a tie."""
    if min((r - goal[0]) ** 2 + (c - goal[1]) ** 2 for r, c in cluster) <= view * view:
        return tuple(int(v) for v in goal)
    best, best_d = None, None
    h, w = belief.shape
    for r in range(h):
        for c in range(w):
            if dist[r, c] < 0 or (r, c) in cluster:
                continue
            if not any((r + dr, c + dc) in cluster for dr, dc in _N4):
                continue
            d = (r - centroid[0]) ** 2 + (c - centroid[1]) ** 2
            if best_d is None or d < best_d:
                best, best_d = (r, c), d
    return best


def test_a_ring_of_frontier_around_a_seen_disk_gets_a_goal_in_view_of_it() -> None:
    """The centroid rule sends a robot to the centre of the disk it has seen, farther than
    its lidar reaches from every frontier cell; ``in_view`` sends it to the ring."""
    view = 10.0
    belief = _disk_seen_from((20, 20), 11)
    dist = distance_field(belief == FREE, np.array([(20, 20)]))
    ring = cells_of(frontier_mask(belief))
    centroid_rule = frontiers(belief, dist, GoalConfig(frontier_goal="centroid"), view)
    assert [tuple(g) for g in centroid_rule.goals.tolist()] == [(20, 20)]
    assert min((r - 20) ** 2 + (c - 20) ** 2 for r, c in ring) > view * view  # nothing to see from there
    fr = frontiers(belief, dist, GoalConfig(), view)  # the default rule
    assert GoalConfig().frontier_goal == "in_view"
    (goal,) = [tuple(g) for g in fr.goals.tolist()]
    assert goal == _in_view_twin(belief, dist, centroid_rule.goals[0], fr.centroids[0], ring, view)
    assert any((goal[0] + dr, goal[1] + dc) in ring for dr, dc in _N4) and dist[goal] >= 0
    # the rest is as before; without a view the rule has nothing to go by
    assert (fr.sizes == centroid_rule.sizes).all() and (fr.cells == centroid_rule.cells).all()
    assert (frontiers(belief, dist, GoalConfig(frontier_goal="in_view")).goals == centroid_rule.goals).all()


@PROPS
@given(st.integers(0, 2**31 - 1))
def test_in_view_goals_match_the_twin_on_random_beliefs(seed: int) -> None:
    """On random beliefs (scattered scans), every in_view goal is the twin's, and a goal the
    rule leaves alone is the centroid rule's."""
    rng = np.random.default_rng(seed)
    size = 36
    belief = np.full((size, size), UNKNOWN, np.uint8)
    rr, cc = np.mgrid[:size, :size]
    start = (size // 2, size // 2)
    for _ in range(int(rng.integers(1, 4))):
        r0, c0, rad = int(rng.integers(8, size - 8)), int(rng.integers(8, size - 8)), int(rng.integers(3, 8))
        belief[(rr - r0) ** 2 + (cc - c0) ** 2 <= rad * rad] = FREE
    belief[start[0], :] = FREE  # a corridor through the start joins some of them
    belief[rng.random((size, size)) < 0.03] = OCCUPIED
    belief[start] = FREE
    view = float(rng.integers(2, 7))
    dist = distance_field(belief == FREE, np.array([start]))
    base = frontiers(belief, dist, GoalConfig(min_frontier_size=1, frontier_goal="centroid"), view)
    fr = frontiers(belief, dist, GoalConfig(min_frontier_size=1, frontier_goal="in_view"), view)
    assert (fr.centroids == base.centroids).all()
    # the clusters by a plain flood fill (8-connected), each known by its centroid
    todo, clusters = cells_of(frontier_mask(belief)), []
    while todo:
        stack, cluster = [todo.pop()], set()
        while stack:
            r, c = stack.pop()
            cluster.add((r, c))
            for dr, dc in _N8:
                if (r + dr, c + dc) in todo:
                    todo.discard((r + dr, c + dc))
                    stack.append((r + dr, c + dc))
        clusters.append(cluster)
    for k in range(len(fr.goals)):
        mine = [cl for cl in clusters if np.allclose(np.mean(sorted(cl), axis=0), fr.centroids[k])]
        assert mine, fr.centroids[k]
        # two clusters with the same centroid (rare): the goal is the twin's for one of them
        assert tuple(fr.goals[k]) in {_in_view_twin(belief, dist, base.goals[k], fr.centroids[k], cl, view)
                                      for cl in mine}


def test_frontier_goal_must_be_a_known_rule() -> None:
    from worldsim.errors import InputError

    with pytest.raises(InputError, match="frontier_goal must be 'centroid' or 'in_view'"):
        GoalConfig(frontier_goal="middle").validate()


def test_two_clusters_sharing_a_goal_cell_give_one_candidate() -> None:
    """Two frontier clusters (one cell each, above and below the corridor's end, not
    8-connected) both have (1, 3) as the reachable cell nearest their centroid: the
    candidates hold that cell once, not twice (a duplicate would take a k_max slot)."""
    belief = codes(
        """
        ###?#
        #...#
        ###?#
        """
    )
    dist = distance_field(belief == FREE, np.array([(1, 1)]))
    cands, fr = candidates(belief, dist, GoalConfig(n_regular=0), np.random.default_rng(0))
    assert sorted(map(tuple, fr.goals.tolist())) == [(1, 3), (1, 3)]
    assert cands.cells.tolist() == [[1, 3]]
    np.testing.assert_array_equal(cands.dist, [2])
    np.testing.assert_array_equal(cands.size, [1])

"""worldsim.grid: the compiled BFS distance field and path extraction against a slow twin,
plus tiny hand-drawn maps with hand-computed distances.

Move rule: 8 moves, one tick each; a diagonal step needs both orthogonal neighbours passable.
"""

from __future__ import annotations

import itertools
import math
from collections import deque

import numpy as np
import pytest

from worldsim.grid import (
    FREE,
    OCCUPIED,
    UNKNOWN,
    distance_field,
    extract_path,
    step_lengths,
    unique_cells,
)

pytestmark = [pytest.mark.timeout(60), pytest.mark.usefixtures("each_backend")]

_STEPS8 = [(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if (dr, dc) != (0, 0)]


def art(text: str) -> tuple[np.ndarray, dict[str, list[tuple[int, int]]]]:
    """'#' wall, anything else passable; letters are named cells (row, col)."""
    rows = [line.strip() for line in text.strip().splitlines()]
    passable = np.array([[ch != "#" for ch in row] for row in rows], dtype=bool)
    marks: dict[str, list[tuple[int, int]]] = {}
    for r, row in enumerate(rows):
        for c, ch in enumerate(row):
            if ch.isalpha():
                marks.setdefault(ch, []).append((r, c))
    return passable, marks


def bfs_ref(passable: np.ndarray, sources, max_dist: int = -1) -> np.ndarray:
    """The obvious deque BFS with the same move rule (the slow twin of distance_field)."""
    h, w = passable.shape
    ok = passable.tolist()
    dist = [[-1] * w for _ in range(h)]
    q: deque[tuple[int, int]] = deque()
    for r, c in sources:
        r, c = int(r), int(c)
        if 0 <= r < h and 0 <= c < w and ok[r][c] and dist[r][c] < 0:
            dist[r][c] = 0
            q.append((r, c))
    while q:
        r, c = q.popleft()
        if 0 <= max_dist <= dist[r][c]:
            continue
        for dr, dc in _STEPS8:
            nr, nc = r + dr, c + dc
            if not (0 <= nr < h and 0 <= nc < w) or not ok[nr][nc] or dist[nr][nc] >= 0:
                continue
            if dr and dc and not (ok[r + dr][c] and ok[r][c + dc]):
                continue
            dist[nr][nc] = dist[r][c] + 1
            q.append((nr, nc))
    return np.array(dist, dtype=np.int32)


def assert_valid_path(path: np.ndarray, dist: np.ndarray, passable: np.ndarray, goal) -> None:
    goal = (int(goal[0]), int(goal[1]))
    assert path.dtype == np.int32 and path.ndim == 2 and path.shape[1] == 2
    assert len(path) == dist[goal] + 1
    assert tuple(path[-1]) == goal
    assert dist[tuple(path[0])] == 0, "a path starts at a source"
    for k, (r, c) in enumerate(path):
        assert passable[r, c]
        assert dist[r, c] == k, "each step gets one tick further from the source"
    for (r0, c0), (r1, c1) in itertools.pairwise(path):
        dr, dc = int(r1 - r0), int(c1 - c0)
        assert max(abs(dr), abs(dc)) == 1, f"illegal jump {(r0, c0)}->{(r1, c1)}"
        if dr and dc:
            assert passable[r0 + dr, c0] and passable[r0, c0 + dc], "corner cut"


def random_grid(rng: np.random.Generator) -> np.ndarray:
    h, w = rng.integers(20, 41, size=2)
    density = rng.uniform(0.05, 0.45)
    return rng.random((h, w)) >= density


# --- slow twin on random maps ---------------------------------------------------------


@pytest.mark.parametrize("seed", range(40))
def test_distance_field_matches_slow_bfs(seed: int) -> None:
    rng = np.random.default_rng(seed)
    passable = random_grid(rng)
    h, w = passable.shape
    k = int(rng.integers(1, 5))
    sources = np.stack([rng.integers(0, h, k), rng.integers(0, w, k)], axis=1)
    if seed % 4 == 0:  # out-of-map sources are ignored
        sources = np.concatenate([sources, [[-1, 3], [h, 0], [2, w]]])
    if seed % 5 == 0:  # make sure at least one source is passable
        passable[tuple(sources[0])] = True
    max_dist = [-1, -1, 0, 3, 10][seed % 5]
    fast = distance_field(passable, sources, max_dist)
    slow = bfs_ref(passable, sources, max_dist)
    assert fast.dtype == np.int32 and fast.shape == passable.shape
    np.testing.assert_array_equal(fast, slow)
    if max_dist >= 0:
        assert fast.max() <= max_dist
    if seed % 5 == 0:
        assert (fast >= 0).any()


@pytest.mark.parametrize("seed", range(20))
def test_extract_path_is_a_legal_shortest_path(seed: int) -> None:
    rng = np.random.default_rng(1000 + seed)
    passable = random_grid(rng)
    free = np.argwhere(passable)
    srcs = free[rng.choice(len(free), size=1 + seed % 3, replace=False)]
    dist = distance_field(passable, srcs)
    reach = np.argwhere(dist >= 0)
    checked = 0
    for goal in reach[rng.choice(len(reach), size=min(15, len(reach)), replace=False)]:
        path = extract_path(dist, passable, goal)
        assert_valid_path(path, dist, passable, goal)
        checked += 1
    assert checked >= 1
    blocked = np.argwhere(dist < 0)
    if len(blocked):
        with pytest.raises(ValueError, match="unreachable"):
            extract_path(dist, passable, blocked[0])


# the documented tie-break: walking back from the goal, the first of the 8 moves (in
# worldsim.grid.MOVES' order, orthogonal first) whose cell is one tick nearer and whose
# forward step is legal
_MOVES_IN_ORDER = [(-1, 0), (0, 1), (1, 0), (0, -1), (-1, 1), (1, 1), (1, -1), (-1, -1)]


def extract_ref(dist: np.ndarray, passable: np.ndarray, goal) -> list[tuple[int, int]]:
    """The slow twin of extract_path: the exact path, tie-breaks included."""
    h, w = dist.shape
    r, c = int(goal[0]), int(goal[1])
    out = [(r, c)]
    for k in range(int(dist[r, c]) - 1, -1, -1):
        for dr, dc in _MOVES_IN_ORDER:
            pr, pc = r - dr, c - dc
            if not (0 <= pr < h and 0 <= pc < w) or dist[pr, pc] != k:
                continue
            if dr and dc and not (passable[pr + dr, pc] and passable[pr, pc + dc]):
                continue
            r, c = pr, pc
            break
        else:
            raise AssertionError(f"no cell {k} ticks out next to {(r, c)}")
        out.append((r, c))
    return out[::-1]


@pytest.mark.parametrize("seed", range(12))
def test_extract_path_is_the_twins_path_tie_breaks_and_all(seed: int) -> None:
    """Not only a legal shortest path (above): the one the move order picks, on open maps
    (many equal ways) and cluttered ones, from one source or several."""
    rng = np.random.default_rng(2000 + seed)
    h, w = (int(v) for v in rng.integers(8, 31, size=2))
    passable = rng.random((h, w)) >= [0.0, 0.1, 0.3][seed % 3]
    free = np.argwhere(passable)
    srcs = free[rng.choice(len(free), size=1 + seed % 3, replace=False)]
    dist = distance_field(passable, srcs)
    reach = np.argwhere(dist >= 0)
    for goal in reach[rng.choice(len(reach), size=min(25, len(reach)), replace=False)]:
        got = [tuple(map(int, p)) for p in extract_path(dist, passable, goal)]
        assert got == extract_ref(dist, passable, goal), f"goal {tuple(goal)}"


@pytest.mark.parametrize(
    "shape", [(1, 1), (1, 9), (9, 1), (2, 2), (3, 40), (40, 3)], ids=lambda s: f"{s[0]}x{s[1]}"
)
def test_distance_field_and_paths_on_maps_of_one_row_one_column_or_one_cell(shape) -> None:
    """The kernels' cell arithmetic (r * w + c, cell // w) on the thinnest maps: the twin's
    field for every source cell and max_dist, open and cluttered, and the twin's paths."""
    rng = np.random.default_rng(shape[0] * 100 + shape[1])
    h, w = shape
    for density in (0.0, 0.3, 1.0):  # open, cluttered, all walls
        passable = rng.random((h, w)) >= density
        for r, c in itertools.product(range(h), range(w)):
            for max_dist in (-1, 0, 2):
                fast = distance_field(passable, np.array([[r, c]]), max_dist)
                np.testing.assert_array_equal(fast, bfs_ref(passable, [(r, c)], max_dist))
            dist = distance_field(passable, np.array([[r, c]]))
            for goal in np.argwhere(dist >= 0):
                assert [tuple(map(int, p)) for p in extract_path(dist, passable, goal)] == extract_ref(dist, passable, goal)
    # every cell a source (repeats too): every passable cell is 0
    passable = rng.random((h, w)) >= 0.3
    every = np.argwhere(np.ones((h, w), bool))
    np.testing.assert_array_equal(distance_field(passable, np.concatenate([every, every])),
                                  np.where(passable, 0, -1).astype(np.int32))


@pytest.mark.parametrize("goal", [(-1, 2), (2, -1), (-1, -1), (5, 2), (2, 6), (5, 6)])
def test_a_goal_off_the_map_is_refused_on_either_backend(goal) -> None:
    """The C kernel refused a goal off the map; numba's checks no index, and on it a row of
    -1 (numpy reads the far edge's distance) gave a made-up path of off-map cells, and a row
    past the end read beyond the field. extract_path refuses it before either runs."""
    passable = np.ones((5, 6), bool)
    dist = distance_field(passable, np.array([[2, 2]]))
    with pytest.raises(ValueError, match=r"outside the 5x6 map"):
        extract_path(dist, passable, goal)


def test_both_extract_kernels_refuse_a_goal_off_the_map_or_unreachable(each_backend: str) -> None:
    """The kernels' own wrapper (worldsim.kernels.extract) holds numba's twin to what C
    refuses: an unreachable goal made numba write its path's cell at index -1 of an empty
    array, before the array."""
    from worldsim import kernels

    which = each_backend
    passable = np.ones((5, 6), bool)
    passable[:, 3] = False
    dist = kernels.bfs(passable, np.array([[2, 1]], np.int32), -1, which=which)
    for goal in ((-1, 1), (2, -1), (5, 1), (2, 6)):
        with pytest.raises(ValueError, match="goal outside the map"):
            kernels.extract(dist, passable, *goal, which=which)
    with pytest.raises(ValueError, match="goal is unreachable"):
        kernels.extract(dist, passable, 2, 5, which=which)
    np.testing.assert_array_equal(kernels.extract(dist, passable, 0, 0, which=which), [[2, 1], [1, 0], [0, 0]])


# --- hand-drawn maps ------------------------------------------------------------------

WALL_GAP = """
S....
.....
##.##
.....
....G
"""
WALL_GAP_DIST = [
    [0, 1, 2, 3, 4],
    [1, 1, 2, 3, 4],
    [-1, -1, 3, -1, -1],
    [6, 5, 4, 5, 6],
    [6, 5, 5, 5, 6],
]

# an anti-diagonal wall: crossing it needs a corner cut, which is not allowed
DIAGONAL_GAP = """
S...#
...#.
..#..
.#...
#...G
"""
DIAGONAL_GAP_DIST = [
    [0, 1, 2, 3, -1],
    [1, 1, 2, -1, -1],
    [2, 2, -1, -1, -1],
    [3, -1, -1, -1, -1],
    [-1, -1, -1, -1, -1],
]

OPEN_TWO_SOURCES = """
S....
.....
.....
.....
....S
"""
OPEN_TWO_SOURCES_DIST = [
    [0, 1, 2, 3, 4],
    [1, 1, 2, 3, 3],
    [2, 2, 2, 2, 2],
    [3, 3, 2, 1, 1],
    [4, 3, 2, 1, 0],
]


@pytest.mark.parametrize(
    ("drawing", "expected"),
    [
        pytest.param(WALL_GAP, WALL_GAP_DIST, id="wall-with-gap"),
        pytest.param(DIAGONAL_GAP, DIAGONAL_GAP_DIST, id="diagonal-gap-not-passable"),
        pytest.param(OPEN_TWO_SOURCES, OPEN_TWO_SOURCES_DIST, id="two-sources-min"),
    ],
)
def test_hand_drawn_distances(drawing: str, expected: list[list[int]]) -> None:
    passable, marks = art(drawing)
    dist = distance_field(passable, np.array(marks["S"]))
    np.testing.assert_array_equal(dist, np.array(expected, np.int32))


def test_wall_gap_path_goes_through_the_gap_straight() -> None:
    passable, marks = art(WALL_GAP)
    dist = distance_field(passable, np.array(marks["S"]))
    path = extract_path(dist, passable, marks["G"][0])
    assert_valid_path(path, dist, passable, marks["G"][0])
    assert len(path) == 7
    cells = [tuple(map(int, p)) for p in path]
    # the gap can only be entered from straight above and left straight below
    i = cells.index((2, 2))
    assert cells[i - 1] == (1, 2) and cells[i + 1] == (3, 2)


def test_corridor_path_is_unique_and_exact() -> None:
    # every bend of this corridor tempts a corner cut; the only legal route walks round it
    passable, marks = art(
        """
        S.#...
        #.#.#.
        #...#G
        """
    )
    dist = distance_field(passable, np.array(marks["S"]))
    assert dist[2, 5] == 11
    path = extract_path(dist, passable, marks["G"][0])
    assert_valid_path(path, dist, passable, marks["G"][0])
    assert [tuple(map(int, p)) for p in path] == [
        (0, 0),
        (0, 1),
        (1, 1),
        (2, 1),
        (2, 2),
        (2, 3),
        (1, 3),
        (0, 3),
        (0, 4),
        (0, 5),
        (1, 5),
        (2, 5),
    ]


def test_of_two_shortest_ways_round_a_pillar_the_path_ends_on_the_first_move_in_order() -> None:
    # both ways round are 4 ticks; walking back from G the first move of MOVES that fits
    # (north before east) picks the way: the path enters G from below, along the right side
    passable, marks = art(
        """
        ..G
        .#.
        S..
        .##
        """
    )
    dist = distance_field(passable, np.array(marks["S"]))
    path = extract_path(dist, passable, marks["G"][0])
    assert_valid_path(path, dist, passable, marks["G"][0])
    assert [tuple(map(int, p)) for p in path] == [(2, 0), (2, 1), (2, 2), (1, 2), (0, 2)]


def test_max_dist_stops_the_search() -> None:
    passable = np.ones((5, 5), bool)
    dist = distance_field(passable, np.array([[2, 2]]), max_dist=1)
    expected = -np.ones((5, 5), np.int32)
    expected[1:4, 1:4] = 1
    expected[2, 2] = 0
    np.testing.assert_array_equal(dist, expected)
    np.testing.assert_array_equal(
        distance_field(passable, [[2, 2]], max_dist=0) >= 0, expected == 0
    )


@pytest.mark.parametrize(
    "sources",
    [
        pytest.param(np.array([[1, 1]]), id="source-on-wall"),
        pytest.param(np.array([[-1, 0], [0, 5], [9, 9]]), id="sources-off-map"),
        pytest.param(np.zeros((0, 2), np.int64), id="no-source"),
    ],
)
def test_ignored_sources_reach_nothing(sources: np.ndarray) -> None:
    passable = np.ones((3, 3), bool)
    passable[1, 1] = False
    dist = distance_field(passable, sources)
    assert (dist == -1).all()


def test_unreachable_goal_raises() -> None:
    passable, marks = art(DIAGONAL_GAP)
    dist = distance_field(passable, np.array(marks["S"]))
    with pytest.raises(ValueError, match="unreachable"):
        extract_path(dist, passable, marks["G"][0])


def test_path_to_the_source_is_one_cell() -> None:
    passable = np.ones((3, 3), bool)
    dist = distance_field(passable, [[1, 1]])
    np.testing.assert_array_equal(extract_path(dist, passable, (1, 1)), [[1, 1]])


@pytest.mark.parametrize(
    ("path", "length"),
    [
        pytest.param([[0, 0]], 0.0, id="one-cell"),
        pytest.param([[0, 0], [0, 1], [0, 2]], 2.0, id="straight"),
        pytest.param([[0, 0], [1, 1]], math.sqrt(2), id="diagonal"),
        pytest.param([[0, 0], [0, 1], [1, 2], [2, 2], [1, 1]], 2 + 2 * math.sqrt(2), id="mixed"),
        pytest.param(np.zeros((0, 2)), 0.0, id="empty"),
    ],
)
def test_step_lengths(path, length: float) -> None:
    assert step_lengths(np.asarray(path)) == pytest.approx(length)


def test_cell_codes_grow_with_knowledge() -> None:
    # the union of two beliefs is their element-wise maximum: the codes must be ordered
    assert (int(UNKNOWN), int(FREE), int(OCCUPIED)) == (0, 1, 2)


@pytest.mark.parametrize("seed", range(20))
def test_unique_cells_is_numpys_unique_of_rows(seed: int) -> None:
    """``unique_cells`` (one int64 key per cell) against its slow twin ``np.unique(axis=0)``:
    the same rows, in the same order and dtype, repeats, one cell and none included."""
    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(1, 40)), int(rng.integers(1, 40))
    n = int(rng.integers(0, 60)) if seed else 0
    cells = np.stack([rng.integers(0, h, n), rng.integers(0, w, n)], 1).astype(np.int32 if seed % 2 else np.int64)
    got, want = unique_cells(cells, w), np.unique(cells.reshape(-1, 2), axis=0)
    assert got.dtype == cells.dtype and got.shape == want.shape and np.array_equal(got, want)
    assert got.tobytes() == want.astype(cells.dtype).tobytes()  # the decision code keys a cache on these bytes

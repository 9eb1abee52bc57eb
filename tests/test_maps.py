"""Tests for worldsim.maps: GridMap, generators, loaders, previews and ``swarm maps``."""

from __future__ import annotations

import io
import os
import pickle
import subprocess
import sys
from collections import deque
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy import ndimage

from worldsim import maps
from worldsim.errors import InputError
from worldsim.maps import GridMap

REPO = Path(__file__).resolve().parents[1]


def grid(rows: list[str]) -> np.ndarray:
    """'#' = wall, anything else free."""
    return np.array([[ch == "#" for ch in row] for row in rows], dtype=bool)



def label_reference(free: np.ndarray) -> np.ndarray:
    """Plain flood fill: 4-connected components numbered in raster order of their first cell."""
    h, w = free.shape
    labels = np.zeros((h, w), np.int64)
    count = 0
    for r in range(h):
        for c in range(w):
            if free[r, c] and not labels[r, c]:
                count += 1
                labels[r, c] = count
                todo = [(r, c)]
                while todo:
                    y, x = todo.pop()
                    for yy, xx in ((y - 1, x), (y + 1, x), (y, x - 1), (y, x + 1)):
                        if 0 <= yy < h and 0 <= xx < w and free[yy, xx] and not labels[yy, xx]:
                            labels[yy, xx] = count
                            todo.append((yy, xx))
    return labels


@pytest.mark.parametrize("seed", range(6))
def test_free_components_match_a_flood_fill_and_scipy(seed):
    rng = np.random.default_rng(seed)
    for _ in range(40):
        h, w = (int(v) for v in rng.integers(1, 40, 2))
        free = rng.random((h, w)) < rng.uniform(0.2, 0.9)
        labels, count = maps.free_components(free)
        ref = label_reference(free)
        assert count == ref.max()
        np.testing.assert_array_equal(labels, ref)
        sp, sp_count = ndimage.label(free, structure=ndimage.generate_binary_structure(2, 1))
        assert sp_count == count
        np.testing.assert_array_equal(labels, sp)


def test_free_components_of_a_map_with_no_free_cell():
    labels, count = maps.free_components(np.zeros((5, 7), bool))
    assert count == 0 and not labels.any()


# ---------------------------------------------------------------- slow twins (reference BFS)


def bfs_reference(occ: np.ndarray, start: tuple[int, int]) -> np.ndarray:
    """Plain BFS distances (-1 = unreachable), 8 moves, a diagonal needs both orthogonals free."""
    h, w = occ.shape
    dist = np.full((h, w), -1, dtype=np.int64)
    dist[start] = 0
    queue = deque([start])
    while queue:
        r, c = queue.popleft()
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                rr, cc = r + dr, c + dc
                if (dr, dc) == (0, 0) or not (0 <= rr < h and 0 <= cc < w):
                    continue
                if occ[rr, cc] or dist[rr, cc] >= 0:
                    continue
                if dr and dc and (occ[r + dr, c] or occ[r, c + dc]):
                    continue
                dist[rr, cc] = dist[r, c] + 1
                queue.append((rr, cc))
    return dist


def order_reference(occ: np.ndarray, start: tuple[int, int]) -> list[tuple[int, int]]:
    dist = bfs_reference(occ, start)
    cells = [(int(dist[r, c]), r, c) for r, c in zip(*np.nonzero(dist >= 0), strict=True)]
    return [(r, c) for _, r, c in sorted(cells)]


def noise_map(seed: int, h: int = 24, w: int = 31, p: float = 0.38) -> GridMap:
    rng = np.random.default_rng(seed)
    occ = rng.random((h, w)) < p
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    return GridMap(occ, maps.default_start(occ), name=f"noise-{seed}")


# ---------------------------------------------------------------- GridMap on hand-drawn maps

DIAGONAL_GAP = [
    "#####",
    "#.###",
    "##.##",
    "###.#",
    "#####",
]

TWO_ROOMS = [
    "#########",
    "#...#...#",
    "#...#...#",
    "#.......#",  # one-cell door at (3, 4)
    "#...#...#",
    "#####.###",
    "####.####",  # (6, 4) touches (5, 5) only diagonally: sealed
    "#########",
    "#########",
]
TWO_ROOMS_REACH = [
    "#########",
    "#RRR#RRR#",
    "#RRR#RRR#",
    "#RRRRRRR#",
    "#RRR#RRR#",
    "#####R###",
    "#########",
    "#########",
    "#########",
]


@pytest.mark.parametrize(
    ("rows", "start", "expected"),
    [
        pytest.param(DIAGONAL_GAP, (1, 1), {(1, 1)}, id="diagonal-gap-blocked"),
        pytest.param(DIAGONAL_GAP, (2, 2), {(2, 2)}, id="diagonal-gap-middle"),
        pytest.param(
            ["#####", "#..##", "##.##", "#####", "#####"],
            (1, 1),
            {(1, 1), (1, 2), (2, 2)},
            id="orthogonal-detour",
        ),
    ],
)
def test_reachable_tiny(rows: list[str], start: tuple[int, int], expected: set) -> None:
    g = GridMap(grid(rows), start, name="tiny")
    got = {(int(r), int(c)) for r, c in zip(*np.nonzero(g.reachable()), strict=True)}
    assert got == expected


def test_reachable_two_rooms_with_sealed_diagonal_pocket() -> None:
    g = GridMap(grid(TWO_ROOMS), (1, 1), name="rooms")
    expected = np.array([[ch == "R" for ch in row] for row in TWO_ROOMS_REACH])
    np.testing.assert_array_equal(g.reachable(), expected)
    assert not g.reachable()[6, 4]


def test_reachable_is_cached_and_read_only() -> None:
    g = GridMap(grid(TWO_ROOMS), (1, 1))
    assert g.reachable() is g.reachable()
    with pytest.raises(ValueError):
        g.reachable()[1, 1] = False
    with pytest.raises(ValueError):
        g.occupied[1, 1] = True
    with pytest.raises(AttributeError):
        g.start = (1, 2)  # type: ignore[misc]


def test_gridmap_copies_its_input() -> None:
    occ = grid(TWO_ROOMS)
    g = GridMap(occ, (1, 1))
    occ[1, 1] = True
    assert not g.occupied[1, 1]
    assert g.shape == (9, 9) and g.height == 9 and g.width == 9


def test_gridmap_pickles() -> None:
    g = GridMap(grid(TWO_ROOMS), (1, 2), name="rooms", resolution=0.05, origin=(1.0, 2.0, 0.5))
    h = pickle.loads(pickle.dumps(g))
    np.testing.assert_array_equal(h.occupied, g.occupied)
    assert (h.start, h.name, h.resolution, h.origin) == ((1, 2), "rooms", 0.05, (1.0, 2.0, 0.5))
    assert not h.occupied.flags.writeable


@pytest.mark.parametrize("seed", range(12))
def test_reachable_matches_reference_bfs(seed: int) -> None:
    g = noise_map(seed)
    np.testing.assert_array_equal(g.reachable(), bfs_reference(g.occupied, g.start) >= 0)


@pytest.mark.parametrize("seed", range(6))
def test_start_cells_match_reference_order(seed: int) -> None:
    g = noise_map(seed, p=0.3)
    ref = order_reference(g.occupied, g.start)
    n = min(40, len(ref))
    assert [tuple(x) for x in g.start_cells(n).tolist()] == ref[:n]


def test_start_cells_open_room() -> None:
    g = GridMap(grid(["#####", "#...#", "#...#", "#...#", "#####"]), (2, 2))
    cells = g.start_cells(9)
    assert cells.dtype == np.int32 and cells.shape == (9, 2)
    assert cells.tolist() == [
        [2, 2],
        [1, 1],
        [1, 2],
        [1, 3],
        [2, 1],
        [2, 3],
        [3, 1],
        [3, 2],
        [3, 3],
    ]


def test_start_cells_respect_corner_cutting() -> None:
    g = GridMap(grid(["#####", "#.#.#", "#...#", "#...#", "#####"]), (1, 1))
    # (2, 2) is not a first step: the diagonal (1,1)->(2,2) would cut the corner at (1, 2)
    assert g.start_cells(8).tolist() == [
        [1, 1], [2, 1], [2, 2], [3, 1], [3, 2], [2, 3], [3, 3], [1, 3],
    ]  # fmt: skip


def test_start_cells_too_many_robots() -> None:
    g = GridMap(grid(DIAGONAL_GAP), (1, 1), name="gap")
    assert g.start_cells(1).tolist() == [[1, 1]]
    with pytest.raises(
        InputError, match="only 1 reachable free cells near the start; use fewer robots"
    ):
        g.start_cells(2)
    with pytest.raises(InputError, match="positive integer"):
        g.start_cells(0)


@pytest.mark.parametrize(
    ("occ", "start", "match"),
    [
        pytest.param(grid(DIAGONAL_GAP), (0, 0), "not a free cell", id="start-on-wall"),
        pytest.param(grid(DIAGONAL_GAP), (9, 1), "outside map", id="start-outside"),
        pytest.param(grid(DIAGONAL_GAP), (5, 1), "outside map", id="start-one-past-the-last-row"),
        pytest.param(grid(DIAGONAL_GAP), (1.5, 1), "pair of integers", id="start-float"),
        pytest.param(grid(DIAGONAL_GAP), "ab", "pair of integers", id="start-string"),
        pytest.param(np.zeros((3, 3, 3), bool), (1, 1), "2-D", id="3d-grid"),
    ],
)
def test_gridmap_rejects_bad_input(occ: np.ndarray, start: object, match: str) -> None:
    with pytest.raises(InputError, match=match) as info:
        GridMap(occ, start)  # type: ignore[arg-type]
    assert "\n" not in str(info.value)


def test_default_start_picks_largest_component_near_centroid() -> None:
    occ = grid(
        [
            "##########",
            "#..#.....#",
            "#..#.....#",
            "####.....#",
            "##########",
        ]
    )
    # largest component: rows 1..3, cols 4..8 minus nothing -> centroid (2, 6)
    assert maps.default_start(occ) == (2, 6)
    with pytest.raises(InputError, match="no free cell"):
        maps.default_start(np.ones((9, 9), bool))


# ---------------------------------------------------------------- generators

GEN_NAMES = ["random", "maze", "office"]


@pytest.mark.parametrize("name", GEN_NAMES)
def test_generators_are_deterministic_and_seed_dependent(name: str) -> None:
    a = maps.GENERATORS[name](size=100, seed=5)
    b = maps.GENERATORS[name](size=100, seed=5)
    c = maps.GENERATORS[name](size=100, seed=6)
    np.testing.assert_array_equal(a.occupied, b.occupied)
    assert a.start == b.start and a.name == b.name
    assert not np.array_equal(a.occupied, c.occupied)


# an 8x8 maze has no room for 6-cell corridors: that case is the InputError test's, not this one
_SIZES = [100, (60, 90), 8, 200]
_GEN_CASES = [(n, z) for n in GEN_NAMES for z in _SIZES if not (n == "maze" and z == 8)]


@pytest.mark.parametrize(("name", "size"), _GEN_CASES, ids=[f"{n}-{z}" for n, z in _GEN_CASES])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_generated_maps_are_closed_with_a_large_reachable_region(
    name: str, size, seed: int
) -> None:
    g = maps.GENERATORS[name](size=size, seed=seed)
    h, w = (size, size) if isinstance(size, int) else size
    assert g.shape == (h, w) and g.occupied.dtype == np.bool_
    ring = np.concatenate([g.occupied[0], g.occupied[-1], g.occupied[:, 0], g.occupied[:, -1]])
    assert ring.all()
    assert not g.occupied[g.start] and g.reachable()[g.start]
    free = int((~g.occupied).sum())
    reach = int(g.reachable().sum())
    assert reach >= 0.5 * free
    if min(h, w) >= 60:
        assert reach >= 0.9 * free
        assert reach >= 0.4 * h * w
    assert g.resolution == 1.0


@pytest.mark.parametrize("seed", range(10))
def test_random_obstacle_density(seed: int) -> None:
    g = maps.random_obstacles(100, seed)
    share = g.occupied[1:-1, 1:-1].mean()
    assert 0.14 <= share <= 0.30
    dense = maps.random_obstacles(100, seed, density=0.3)
    assert 0.29 <= dense.occupied[1:-1, 1:-1].mean() <= 0.36
    empty = maps.random_obstacles(50, seed, density=0.0)
    assert not empty.occupied[1:-1, 1:-1].any()


def _opening_keeps_free(g: GridMap, k: int) -> bool:
    free = ~g.occupied
    opened = ndimage.binary_opening(free, structure=np.ones((k, k), bool))
    return bool(np.array_equal(opened, free))


@pytest.mark.parametrize("seed", range(4))
def test_maze_is_perfect_with_wide_corridors(seed: int) -> None:
    g = maps.maze(100, seed)
    assert _opening_keeps_free(g, 6)  # every free cell lies in a free 6x6 square
    assert g.reachable().sum() == (~g.occupied).sum()
    # a perfect maze on the lattice is a tree: passages = maze cells - 1
    pitch, wall = 8, 2
    nr = nc = (100 - wall) // pitch
    r0 = (100 - (wall + nr * pitch)) // 2 + wall
    cells = [(r0 + i * pitch, r0 + j * pitch) for i in range(nr) for j in range(nc)]
    right = sum(not g.occupied[r, c + 6] for r, c in cells)
    down = sum(not g.occupied[r + 6, c] for r, c in cells)
    assert right + down == nr * nc - 1
    assert _opening_keeps_free(maps.maze(120, seed, corridor=8), 8)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("size", [100, (150, 220)], ids=str)
def test_office_doors_are_wide_and_all_connected(seed: int, size) -> None:
    g = maps.office(size, seed)
    assert _opening_keeps_free(g, 3)  # doors and corridors are at least 3 cells wide
    assert g.reachable().sum() == (~g.occupied).sum()
    assert 0.08 <= g.occupied.mean() <= 0.3
    # rooms exist: the free space splits into many rooms once the 3-cell doors are removed
    _, rooms = ndimage.label(ndimage.binary_opening(~g.occupied, np.ones((4, 4), bool)))
    assert rooms >= 10
    assert _opening_keeps_free(maps.office(100, seed, door=4, corridor=6), 4)


def test_map_sets_are_disjoint_and_complete() -> None:
    train = maps.map_set("train")
    test = maps.map_set("test")
    val = maps.map_set("val")
    assert len(train) == 50 and len(test) == 50 and len(val) == 50
    assert train[7].name == "train-007" and test[0].name == "test-000" and val[3].name == "val-003"
    train_keys = {g.occupied.tobytes() for g in train}
    test_keys = {g.occupied.tobytes() for g in test}
    val_keys = {g.occupied.tobytes() for g in val}
    assert len(train_keys) == 50 and len(test_keys) == 50 and len(val_keys) == 50
    assert not train_keys & test_keys and not val_keys & test_keys and not val_keys & train_keys
    assert all(g.shape == (100, 100) for g in train + test + val)
    np.testing.assert_array_equal(maps.make_map("val:3").occupied, val[3].occupied)
    np.testing.assert_array_equal(maps.make_map("train:7").occupied, train[7].occupied)
    np.testing.assert_array_equal(maps.make_map("test:49").occupied, test[49].occupied)
    assert len(maps.map_set("test", n=3, size=60)) == 3


def test_make_map_specs() -> None:
    for name in GEN_NAMES:
        g = maps.make_map(name, seed=3, size=80)
        np.testing.assert_array_equal(g.occupied, maps.GENERATORS[name](size=80, seed=3).occupied)
    std = maps.make_map("std", seed=4)
    assert std.shape == (100, 100) and std.name == "std-s4"
    np.testing.assert_array_equal(std.occupied, maps.random_obstacles(100, 4).occupied)
    assert maps.make_map(" maze ").shape == (100, 100)
    assert maps.make_map("office", size=(40, 70)).shape == (40, 70)
    assert maps.make_map("floorplan").shape == (200, 300)
    assert [n for n, _ in maps.describe_generators()] == GEN_NAMES


@pytest.mark.parametrize(
    ("call", "match"),
    [
        pytest.param(
            lambda: maps.make_map("rand"),
            "unknown map 'rand'; use one of random, maze",
            id="unknown",
        ),
        pytest.param(lambda: maps.make_map("train:x"), "needs an index", id="train-no-index"),
        pytest.param(lambda: maps.make_map("test:10000"), r"\[0, 9999\]", id="test-index-range"),
        pytest.param(lambda: maps.make_map("std", size=50), "standard 100x100", id="std-size"),
        pytest.param(lambda: maps.make_map("floorplan", size=50), "drop the size", id="file-size"),
        pytest.param(  # 'floorplan' is a name the user gave, not a file: it was called "map file 'floorplan'"
            lambda: maps.make_map("floorplan", size=50),
            "^a size applies to generated maps, not to the shipped floor plan 'floorplan'; drop the size$",
            id="floorplan-size",
        ),
        pytest.param(lambda: maps.make_map(3), "must be a string", id="spec-int"),  # type: ignore[arg-type]
        pytest.param(lambda: maps.random_obstacles(4), "8..4096", id="too-small"),
        pytest.param(lambda: maps.maze(5000), "8..4096", id="too-large"),
        pytest.param(lambda: maps.office((50,)), "pair of ints", id="bad-size"),
        pytest.param(lambda: maps.random_obstacles(50, -1), "non-negative", id="neg-seed"),
        pytest.param(
            lambda: maps.random_obstacles(50, 0, density=0.9), r"\[0, 0.5\]", id="density"
        ),
        pytest.param(lambda: maps.maze(16), "fewer than 2x2", id="maze-too-small"),
        pytest.param(lambda: maps.office(100, door=2), "door width", id="door-narrow"),
        pytest.param(lambda: maps.map_set("dev"), "'train', 'val' or 'test'", id="bad-split"),  # type: ignore[arg-type]
        pytest.param(lambda: maps.map_set("train", n=0), "map set size", id="empty-set"),
    ],
)
def test_generator_and_spec_errors(call, match: str) -> None:
    with pytest.raises(InputError, match=match) as info:
        call()
    assert "\n" not in str(info.value)


# ---------------------------------------------------------------- loaders

KNOWN = grid(
    [
        "############",
        "#....#.....#",
        "#....#.....#",
        "#..........#",
        "#....#..##.#",
        "######..##.#",
        "#......#...#",
        "#..##......#",
        "#..##..#...#",
        "############",
    ]
)


def ros_image(occ: np.ndarray, negate: bool = False) -> np.ndarray:
    img = np.where(occ, 0, 254).astype(np.uint8)
    return 255 - img if negate else img


def write_yaml(path: Path, image: str, **over: object) -> Path:
    doc = {
        "image": image,
        "resolution": 0.05,
        "origin": [-1.5, 2.0, 0.0],
        "negate": 0,
        "occupied_thresh": 0.65,
        "free_thresh": 0.196,
    }
    doc.update(over)
    lines = [f"{k}: {v}" for k, v in doc.items() if v is not None]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


@pytest.mark.parametrize("suffix", [".png", ".pgm"])
def test_image_round_trip(tmp_path: Path, suffix: str) -> None:
    img = ros_image(KNOWN)
    img[6, 1] = 205  # ROS unknown grey: not free
    path = tmp_path / f"known{suffix}"
    assert cv2.imwrite(str(path), img)
    g = maps.load_map(path)
    expected = KNOWN.copy()
    expected[6, 1] = True
    np.testing.assert_array_equal(g.occupied, expected)
    assert g.name == "known" and g.start == maps.default_start(expected)
    assert maps.load_map(path, start=(1, 1)).start == (1, 1)


@pytest.mark.parametrize("negate", [0, 1])
def test_ros_yaml_round_trip(tmp_path: Path, negate: int) -> None:
    cv2.imwrite(str(tmp_path / "m.pgm"), ros_image(KNOWN, bool(negate)))
    g = maps.load_map(write_yaml(tmp_path / "m.yaml", "m.pgm", negate=negate))
    np.testing.assert_array_equal(g.occupied, KNOWN)
    assert g.resolution == 0.05 and g.origin == (-1.5, 2.0, 0.0)
    # save_ros_map writes what load_map reads
    out = maps.save_ros_map(g, tmp_path / "sub.yaml", negate=bool(negate))
    back = maps.load_map(out)
    np.testing.assert_array_equal(back.occupied, KNOWN)
    assert (back.resolution, back.origin, back.start) == (g.resolution, g.origin, g.start)


def test_ros_yaml_numbers_with_an_exponent_are_numbers(tmp_path: Path) -> None:
    """``resolution: 5e-2`` is a number to ROS map_server (yaml-cpp) and YAML 1.2; PyYAML's YAML
    1.1 read it as the string '5e-2' and refused the map, and save_ros_map wrote such values
    (Python's repr of 1e-05) that load_map then refused."""
    cv2.imwrite(str(tmp_path / "m.pgm"), ros_image(KNOWN))
    (tmp_path / "m.yaml").write_text("image: m.pgm\nresolution: 5e-2\norigin: [-1e1, 2.5E+1, 1e-05]\n"
                                     "occupied_thresh: 6.5e-1\nfree_thresh: .196\n")
    g = maps.load_map(tmp_path / "m.yaml")
    assert (g.resolution, g.origin) == (0.05, (-10.0, 25.0, 1e-05))
    np.testing.assert_array_equal(g.occupied, KNOWN)
    odd = maps.GridMap(g.occupied, g.start, name="odd", resolution=5e-05, origin=(1e16, -2e-07, 1e-05))
    back = maps.load_map(maps.save_ros_map(odd, tmp_path / "odd.yaml"))
    assert (back.resolution, back.origin) == (odd.resolution, odd.origin)
    (tmp_path / "s.yaml").write_text("image: m.pgm\nresolution: '5e-2'\noccupied_thresh: 0.65\nfree_thresh: 0.196\n")
    with pytest.raises(InputError, match="resolution must be a number, got '5e-2'"):  # quoted: a string still
        maps.load_map(tmp_path / "s.yaml")


LEVELS = np.array([0, 1, 50, 100, 150, 178, 179, 200, 205, 206, 230, 254, 255], dtype=np.uint8)


@pytest.mark.parametrize(
    ("negate", "free_thresh", "occupied_thresh", "mode", "free_levels"),
    [
        pytest.param(0, 0.196, 0.65, "trinary", {206, 230, 254, 255}, id="ros-defaults"),
        pytest.param(0, 0.3, 0.65, "trinary", {179, 200, 205, 206, 230, 254, 255}, id="free-0.3"),
        # 205 is exactly at free_thresh (p = 50/255): not below it, so not free
        pytest.param(0, 50 / 255, 0.65, "trinary", {206, 230, 254, 255}, id="free-thresh-exact"),
        pytest.param(1, 0.3, 0.65, "trinary", {0, 1, 50}, id="negate-free-0.3"),
        pytest.param(1, 0.196, 0.65, "scale", {0, 1}, id="negate-scale"),
        pytest.param(0, 0.196, 0.65, "raw", {0}, id="raw"),
    ],
)
def test_ros_yaml_thresholds(
    tmp_path: Path, negate, free_thresh, occupied_thresh, mode, free_levels
) -> None:
    background = 100 if mode == "raw" else (0 if negate == 0 else 255)  # a wall in each mode
    img = np.full((10, 16), background, np.uint8)
    img[4, 2 : 2 + len(LEVELS)] = LEVELS
    img[5, 2 : 2 + len(LEVELS)] = LEVELS
    cv2.imwrite(str(tmp_path / "levels.png"), img)
    g = maps.load_map(
        write_yaml(
            tmp_path / "levels.yaml",
            "levels.png",
            negate=negate,
            free_thresh=free_thresh,
            occupied_thresh=occupied_thresh,
            mode=mode,
        )
    )
    free_cols = {int(LEVELS[c - 2]) for c in np.nonzero(~g.occupied[4])[0]}
    assert free_cols == free_levels
    np.testing.assert_array_equal(g.occupied[4], g.occupied[5])


@pytest.mark.parametrize(
    "array",
    [
        pytest.param(KNOWN, id="bool"),
        pytest.param(KNOWN.astype(np.int64), id="int01"),
        pytest.param(np.where(KNOWN, 100, 0).astype(np.int8), id="ros-int8"),
        pytest.param(np.where(KNOWN, 100, 0).astype(np.uint8), id="ros-uint8"),
        pytest.param(np.where(KNOWN, 1.0, 0.0), id="float"),
    ],
)
def test_npy_round_trip(tmp_path: Path, array: np.ndarray) -> None:
    np.save(tmp_path / "m.npy", array)
    np.testing.assert_array_equal(maps.load_map(tmp_path / "m.npy").occupied, KNOWN)


def test_npy_ros_unknown_is_not_free(tmp_path: Path) -> None:
    arr = np.where(KNOWN, 100, 0).astype(np.int8)
    arr[1, 1:5] = -1
    np.save(tmp_path / "u.npy", arr)
    g = maps.load_map(tmp_path / "u.npy")
    assert g.occupied[1, 1:5].all()
    np.save(tmp_path / "u8.npy", arr.view(np.uint8))  # -1 stored as 255
    np.testing.assert_array_equal(maps.load_map(tmp_path / "u8.npy").occupied, g.occupied)


def test_loaders_close_the_border(tmp_path: Path) -> None:
    np.save(tmp_path / "open.npy", np.zeros((10, 12), bool))
    g = maps.load_map(tmp_path / "open.npy")
    assert g.occupied[0].all() and g.occupied[:, -1].all() and not g.occupied[1:-1, 1:-1].any()


def test_make_map_dispatches_file_paths(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "k.png"), ros_image(KNOWN))
    np.testing.assert_array_equal(maps.make_map(str(tmp_path / "k.png")).occupied, KNOWN)
    np.testing.assert_array_equal(maps.make_map(tmp_path / "k.png").occupied, KNOWN)  # type: ignore[arg-type]


def _floorplan_image(h: int, w: int, seed: int) -> np.ndarray:
    """A building-like plan: an office inside a rim of unknown grey, a few furniture blobs."""
    img = np.full((h, w), maps.ROS_UNKNOWN, np.uint8)
    inner = maps.office((h - 20, w - 20), seed, block=48)
    img[10:-10, 10:-10] = np.where(inner.occupied, 0, 254)
    rng = np.random.default_rng(seed)
    for _ in range(20):
        r, c = int(rng.integers(20, h - 20)), int(rng.integers(20, w - 20))
        if (img[r - 1 : r + 2, c - 1 : c + 2] == 254).all():
            img[r - 1 : r + 2, c - 1 : c + 2] = 40
    return img


def test_large_floorplan_loads_and_runs(tmp_path: Path) -> None:
    img = _floorplan_image(300, 400, seed=11)
    cv2.imwrite(str(tmp_path / "building.png"), img)
    write_yaml(tmp_path / "building.yaml", "building.png", resolution=0.1)
    g = maps.load_map(tmp_path / "building.yaml")
    cells = g.start_cells(16)
    reach = g.reachable()
    assert g.shape == (300, 400) and g.resolution == 0.1 and g.name == "building"
    assert g.occupied[:10].all() and g.occupied[:, -10:].all()  # unknown rim is not free
    assert reach.sum() > 0.5 * (~g.occupied).sum() > 0.3 * 280 * 380
    assert len({tuple(c) for c in cells.tolist()}) == 16 and reach[cells[:, 0], cells[:, 1]].all()


def test_shipped_floorplan() -> None:
    path = maps.EXAMPLE_FLOORPLAN
    assert path.is_file() and path.with_suffix(".pgm").stat().st_size < 100_000
    g = maps.load_map(path)
    assert g.shape == (200, 300) and g.resolution == 0.05 and g.name == "floorplan"
    assert g.reachable().sum() > 30_000
    # the shipped files are reproducible from the generator
    # (regenerate with: python -c "from pathlib import Path; from worldsim import maps;
    #  maps._write_example_floorplan(Path('worldsim/data'))")
    np.testing.assert_array_equal(g.occupied, maps._example_floorplan().occupied)


def _npy_header(shape: tuple[int, int]) -> bytes:
    """The .npy header of a bool array of ``shape``, with no data after it."""
    from numpy.lib import format as npformat

    buf = io.BytesIO()
    npformat.write_array_header_1_0(buf, {"descr": "|b1", "fortran_order": False, "shape": shape})
    return buf.getvalue()


@pytest.mark.parametrize("shape", [(8, 8), (8, 4096), (4096, 8)])
def test_maps_with_sides_at_the_limits_load(tmp_path: Path, shape: tuple[int, int]) -> None:
    np.save(tmp_path / "edge.npy", np.zeros(shape, bool))
    assert maps.load_map(tmp_path / "edge.npy").shape == shape


def _bad_inputs(tmp: Path) -> list[tuple[str, Path, str]]:
    """(id, path, expected message part) for every bad-file case."""
    cases: list[tuple[str, Path, str]] = []

    def add(case: str, name: str, content: bytes | str | None, match: str) -> None:
        p = tmp / name
        if isinstance(content, str):
            p.write_text(content, encoding="utf-8")
        elif content is not None:
            p.write_bytes(content)
        cases.append((case, p, match))

    cv2.imwrite(str(tmp / "ok.pgm"), ros_image(KNOWN))
    base = "image: ok.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\n"
    th = "occupied_thresh: 0.65\nfree_thresh: 0.196\n"
    add("missing", "nope.png", None, "not found; pass an existing PNG/PGM/YAML/NPY path")
    add("corrupt-png", "bad.png", b"\x89PNG\r\n\x1a\n" + b"x" * 64, "not a readable image")
    add("empty-pgm", "empty.pgm", b"", "not a readable image")
    add("bad-suffix", "map.txt", "hello", "unsupported type '.txt'")
    add("yaml-syntax", "s.yaml", "image: [ok.pgm\nresolution: 0.05\n", "not valid YAML")
    add("yaml-list", "l.yaml", "- 1\n- 2\n", "must be a mapping")
    add("yaml-no-image", "n.yaml", "resolution: 0.05\n" + th, "lacks key(s) image")
    add("yaml-no-thresh", "t.yaml", base, "lacks key(s) occupied_thresh, free_thresh")
    add(
        "yaml-thresh-order",
        "o.yaml",
        base + "occupied_thresh: 0.2\nfree_thresh: 0.5\n",
        "free_thresh < occupied_thresh",
    )
    add(
        "yaml-thresh-range",
        "r.yaml",
        base + "occupied_thresh: 1.5\nfree_thresh: 0.2\n",
        "free_thresh < occupied_thresh",
    )
    add(
        "yaml-thresh-type",
        "y.yaml",
        base + "occupied_thresh: high\nfree_thresh: 0.2\n",
        "occupied_thresh must be a number",
    )
    add("yaml-resolution", "res.yaml", base.replace("0.05", "-1") + th, "resolution must be > 0")
    add("yaml-resolution-zero", "res0.yaml", base.replace("0.05", "0") + th, "resolution must be > 0")
    add(
        "yaml-thresh-equal",
        "eq.yaml",
        base + "occupied_thresh: 0.5\nfree_thresh: 0.5\n",
        "free_thresh < occupied_thresh",
    )
    add("yaml-negate-float", "negf.yaml", base.replace("negate: 0", "negate: 1.0") + th, "negate must be 0 or 1")
    add(
        "yaml-negate",
        "neg.yaml",
        base.replace("negate: 0", "negate: 2") + th,
        "negate must be 0 or 1",
    )
    add("yaml-mode", "mode.yaml", base + th + "mode: fancy\n", "mode must be trinary")
    cv2.imwrite(str(tmp / "lit.pgm"), np.full((20, 20), 255, np.uint8))  # all light: no 0 pixel, no free cell in raw
    add("yaml-raw-no-free", "raw.yaml", base.replace("ok.pgm", "lit.pgm") + th + "mode: raw\n",
        "has no free cell; its image is free where light, or where 0 in mode raw")
    add("yaml-origin", "org.yaml", base.replace("[0, 0, 0]", "nowhere") + th, "origin must be")
    add(
        "yaml-image-missing",
        "im.yaml",
        base.replace("ok.pgm", "gone.pgm") + th,
        "image 'gone.pgm' not found",
    )
    add(
        "yaml-image-corrupt",
        "ic.yaml",
        base.replace("ok.pgm", "bad.png") + th,
        "'bad.png' is not a readable image",
    )
    add("yaml-binary", "bin.yaml", b"\xff\xfe\x00garbage", "cannot read map yaml")
    add("npy-corrupt", "c.npy", b"not an npy file", "not a readable .npy")
    np.save(tmp / "d3.npy", np.zeros((9, 9, 2), bool))
    cases.append(("npy-3d", tmp / "d3.npy", "must be 2-D"))
    np.save(tmp / "str.npy", np.full((9, 9), "a"))
    cases.append(("npy-str", tmp / "str.npy", "dtype <U1"))
    np.save(tmp / "small.npy", np.zeros((5, 5), bool))
    cases.append(("too-small", tmp / "small.npy", "5x5 cells; each side must be 8..4096"))
    np.save(tmp / "wide.npy", np.zeros((8, 4097), bool))
    cases.append(("too-large", tmp / "wide.npy", "8x4097 cells"))
    # a header that declares more than the file holds: refused for its size, before reading
    (tmp / "huge.npy").write_bytes(_npy_header((5000, 9)))
    cases.append(("npy-declares-huge", tmp / "huge.npy", "'huge.npy' is 5000x9 cells"))
    np.save(tmp / "walls.npy", np.ones((9, 9), bool))
    cases.append(("no-free-cell", tmp / "walls.npy", "has no free cell; a .npy map is free where it is 0"))
    cv2.imwrite(str(tmp / "dark.png"), np.full((20, 20), 205, np.uint8))
    cases.append(("all-unknown", tmp / "dark.png", "has no free cell; light pixels are free (check the image)"))
    np.save(tmp / "obj.npy", np.array([[None, 1], [2, 3]], dtype=object), allow_pickle=True)
    cases.append(("npy-objects", tmp / "obj.npy", "holds Python objects, not numbers"))
    if hasattr(os, "mkfifo"):
        os.mkfifo(tmp / "fifo.png")  # there, but no file to read (it was "not found")
        cases.append(("fifo", tmp / "fifo.png", "is not a regular file"))
    cases.append(("folder", tmp, "is a folder, not a map file"))
    cases.append(("missing", tmp / "nope.png", "not found"))
    # a small file that declares a huge image: refused from its header (decoding it took 16 GB)
    cv2.imwrite(str(tmp / "bomb.png"), np.full((9, 9), 255, np.uint8))
    png = bytearray((tmp / "bomb.png").read_bytes())
    png[16:24] = (30000).to_bytes(4, "big") + (20000).to_bytes(4, "big")
    (tmp / "bomb.png").write_bytes(bytes(png))
    cases.append(("png-declares-huge", tmp / "bomb.png", "'bomb.png' is 20000x30000 cells; each side must be 8..4096"))
    (tmp / "bomb.pgm").write_bytes(b"P5\n# made by hand\n30000 9\n255\n" + bytes(90))
    cases.append(("pgm-declares-huge", tmp / "bomb.pgm", "'bomb.pgm' is 9x30000 cells"))
    # a JPEG's frame header too (a 335-byte file declaring 30000x30000 took 1.8 GB and was called damaged)
    _ok, jpg = cv2.imencode(".jpg", np.full((16, 16), 255, np.uint8))
    jpg = bytearray(jpg.tobytes())
    sof = jpg.index(b"\xff\xc0")
    jpg[sof + 5 : sof + 9] = (9).to_bytes(2, "big") + (20000).to_bytes(2, "big")
    (tmp / "bomb.jpg").write_bytes(bytes(jpg))
    cases.append(("jpeg-declares-huge", tmp / "bomb.jpg", "'bomb.jpg' is 9x20000 cells"))
    add("yaml-origin-nan", "orgnan.yaml", base.replace("[0, 0, 0]", "[.nan, 0, 0]") + th, "origin must be")
    (tmp / "cut.png").write_bytes(png[:22])
    cases.append(("png-cut-in-its-header", tmp / "cut.png", "'cut.png' is not a readable image"))
    return cases


def test_the_declared_image_size_is_the_decoded_one(tmp_path: Path) -> None:
    """maps._declared_size reads the header only; cv2 decodes the whole file. They agree."""
    rng = np.random.default_rng(0)
    for k, (h, w) in enumerate([(8, 8), (9, 31), (300, 17), (64, 1000)]):
        img = rng.integers(0, 256, (h, w), dtype=np.uint8)
        for suffix in (".png", ".pgm"):
            path = tmp_path / f"i{k}{suffix}"
            cv2.imwrite(str(path), img)
            data = path.read_bytes()
            decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
            assert maps._declared_size(data) == decoded.shape == (h, w), (suffix, h, w)
        for params in ([], [cv2.IMWRITE_JPEG_PROGRESSIVE, 1]):  # a JPEG's SOF2 as its SOF0
            for im in (img, np.dstack([img] * 3)):
                _ok, buf = cv2.imencode(".jpg", im, params)
                decoded = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
                assert maps._declared_size(buf.tobytes()) == decoded.shape == (h, w), (params, h, w)
    (tmp_path / "c.pgm").write_bytes(b"P2\n# a comment\n# another 1 2\n12 10\n255\n" + b"0 " * 120)
    assert maps._declared_size((tmp_path / "c.pgm").read_bytes()) == (10, 12)
    assert maps._declared_size(b"GIF89a....") is None and maps._declared_size(b"") is None
    # a long comment (a first cut read 1024 bytes and took 640 480 for 640 4), CR line ends
    for head in (b"P5\n#" + b"x" * 1014 + b"\n640 480\n255\n", b"P5\r# a comment\r640 480\r255\r",
                 b"P5 640\t#c\n480 255 "):
        data = head + bytes(640 * 480)
        decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
        assert maps._declared_size(data) == decoded.shape == (480, 640), head[:20]
    # a header the file cuts short declares nothing (the decoder then calls it unreadable)
    png = (tmp_path / "i0.png").read_bytes()
    for cut in (b"P5\n640", b"P5 640 4", png[:16], png[:22]):
        assert maps._declared_size(cut) is None, cut


@pytest.mark.parametrize("kind", [".webp", ".hdr", ".pam", ".ras", ".avif"])
def test_image_data_of_another_type_is_refused_before_it_is_decoded(tmp_path: Path, monkeypatch, kind: str) -> None:
    """OpenCV decodes by content, not by the file's suffix: a WebP (HDR, PAM, ...) named .png
    got past the declared-size check (PNG, PGM, JPEG headers only) and was decoded, so a
    38-byte WebP declaring 16384x16384 took 4.7 GB before its size was refused."""
    ok, buf = cv2.imencode(kind, np.full((16, 16), 255, np.uint8))
    if not ok:
        pytest.skip(f"this OpenCV writes no {kind}")
    (tmp_path / "m.png").write_bytes(buf.tobytes())

    def no_decoding(*_a, **_k):
        raise AssertionError("decoded")

    monkeypatch.setattr(maps.cv2, "imdecode", no_decoding)
    with pytest.raises(InputError, match=r"'m.png' is not a readable image \(not PNG, PGM/PPM/PBM, BMP, JPEG or TIFF"):
        maps.load_map(tmp_path / "m.png")


def test_bad_files_raise_one_line_input_errors(tmp_path: Path) -> None:
    cases = _bad_inputs(tmp_path)
    assert len(cases) >= 25
    for case, path, match in cases:
        with pytest.raises(InputError) as info:
            maps.load_map(path)
        msg = str(info.value)
        assert match in msg, f"{case}: {msg}"
        assert "\n" not in msg and len(msg) < 300, case


@pytest.mark.parametrize(
    ("start", "match"),
    [((0, 0), "not a free cell"), ((1, 5), "not a free cell"), ((40, 1), "outside map")],
)
def test_load_with_bad_start(tmp_path: Path, start: tuple[int, int], match: str) -> None:
    np.save(tmp_path / "k.npy", KNOWN)
    with pytest.raises(InputError, match=match):
        maps.load_map(tmp_path / "k.npy", start=start)


def test_corrupt_image_logs_nothing(tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"x" * 64)
    with pytest.raises(InputError):
        maps.load_map(tmp_path / "bad.png")
    assert capfd.readouterr().err == ""


# ---------------------------------------------------------------- previews


def test_save_preview_png(tmp_path: Path) -> None:
    g = GridMap(KNOWN, (3, 3), name="known")
    out = maps.save_preview_png(g, tmp_path / "k.png", scale=10)
    img = cv2.imread(str(out), cv2.IMREAD_COLOR)
    assert img.shape == (100, 120, 3)
    assert (img[5, 5] == 0).all()  # wall cell (0, 0)
    assert (img[15, 15] == 255).all()  # free cell (1, 1)
    assert tuple(img[35, 35]) == (0, 0, 255)  # the start, red (BGR)
    belief = np.zeros(KNOWN.shape, np.uint8)
    belief[1:4, 1:4] = 1
    maps.save_preview_png(g, tmp_path / "b.png", belief=belief, scale=10)
    b = cv2.imread(str(tmp_path / "b.png"), cv2.IMREAD_COLOR)
    assert (b[15, 15] == 255).all() and 100 < b[15, 75, 0] < 255  # unknown free is dimmed
    small = cv2.imread(str(maps.save_preview_png(g, tmp_path / "auto.png")), cv2.IMREAD_GRAYSCALE)
    assert small.shape[1] >= 500
    with pytest.raises(InputError, match="must match"):
        maps.save_preview_png(g, tmp_path / "x.png", belief=np.zeros((3, 3), np.uint8))
    with pytest.raises(InputError, match=r"must end in \.png"):
        maps.save_preview_png(g, tmp_path / "x.jpg")
    with pytest.raises(InputError, match="check the folder exists"):
        maps.save_preview_png(g, tmp_path / "no" / "such" / "x.png")


# ---------------------------------------------------------------- CLI


def swarm(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "swarm", "maps", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_cli_lists_generators() -> None:
    res = swarm()
    assert res.returncode == 0, res.stderr
    for name in [*GEN_NAMES, "std", "train:K", "val:K", "test:K", "floorplan"]:
        assert name in res.stdout
    from worldsim.maps import SET_SIZE_MAX

    assert f"K = 0..{SET_SIZE_MAX - 1}" in res.stdout  # what make_map takes, as its errors say
    assert res.stderr == ""


def test_cli_writes_previews(tmp_path: Path) -> None:
    res = swarm("--preview", str(tmp_path / "out"), "--size", "60", "--seed", "2")
    assert res.returncode == 0, res.stderr
    files = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert files == ["maze-60x60-s2.png", "office-60x60-s2.png", "random-60x60-s2.png"]
    np.save(tmp_path / "k.npy", KNOWN)
    res = swarm("--map", str(tmp_path / "k.npy"), "--preview", str(tmp_path / "one"))
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "one" / "k.png").is_file()


def test_cli_bad_map_is_one_line_exit_2(tmp_path: Path) -> None:
    res = swarm("--map", "/nonexistent.png", "--preview", str(tmp_path / "p"))
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "not found" in lines[0]
    assert not (tmp_path / "p").exists()
    res = swarm("--map", "nosuchgen")
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1


def test_a_maze_too_small_for_its_corridors_is_refused_in_one_line() -> None:
    with pytest.raises(InputError) as e:
        maps.maze(size=8, seed=0)
    msg = str(e.value)
    assert "\n" not in msg and "8x8 maze" in msg and "larger size or a narrower corridor" in msg
    maps.maze(size=8, seed=0, corridor=2, wall=1)  # the fix it names works


def test_a_npy_declaring_a_huge_array_is_refused_from_its_header(tmp_path: Path) -> None:
    """A sparse file whose header declares 60000x60000 cells: refused before numpy reads
    3.6 GB (it read the whole array first, then refused its size)."""
    from numpy.lib import format as npformat

    p = tmp_path / "big.npy"
    with open(p, "wb") as f:
        npformat.write_array_header_1_0(f, {"descr": "|b1", "fortran_order": False, "shape": (60000, 60000)})
        f.truncate(60000 * 60000 + 128)
    real_load = np.load
    np.load = lambda *a, **k: pytest.fail("the array was read")  # the header alone must refuse it
    try:
        with pytest.raises(InputError, match="60000x60000 cells"):
            maps.make_map(str(p))
    finally:
        np.load = real_load


def test_a_yaml_image_that_is_no_regular_file_says_so(tmp_path: Path) -> None:
    y = tmp_path / "z.yaml"
    y.write_text("image: /dev/zero\nresolution: 0.05\noccupied_thresh: 0.65\nfree_thresh: 0.2\nnegate: 0\n"
                 "origin: [0, 0, 0]\n")
    with pytest.raises(InputError, match="is not a regular file"):
        maps.make_map(str(y))


def test_a_damaged_image_is_refused_in_one_line_with_the_decoders_own_words(tmp_path: Path, capfd) -> None:
    """libpng and libjpeg print their complaints to stderr themselves: that was a second
    line, and a JPEG with bytes zeroed decoded all the same and was taken as the map."""
    rng = np.random.default_rng(0)
    img = (rng.random((64, 64)) < 0.3).astype(np.uint8) * 255
    cv2.imwrite(str(tmp_path / "n.jpg"), img)
    jpg = bytearray((tmp_path / "n.jpg").read_bytes())
    jpg[200:250] = b"\0" * 50  # still decodes, with a warning
    (tmp_path / "hole.jpg").write_bytes(bytes(jpg))
    cv2.imwrite(str(tmp_path / "ok.png"), img)
    png = bytearray((tmp_path / "ok.png").read_bytes())
    at = png.find(b"IDAT") + 8
    png[at : at + 12] = b"\x13" * 12  # the compressed data broken
    (tmp_path / "idat.png").write_bytes(bytes(png))
    capfd.readouterr()
    with pytest.raises(InputError, match=r"'hole.jpg' is damaged \(Corrupt JPEG data"):
        maps.make_map(str(tmp_path / "hole.jpg"))
    with pytest.raises(InputError, match=r"'idat.png' is not a readable image \(libpng error"):
        maps.make_map(str(tmp_path / "idat.png"))
    assert capfd.readouterr().err == ""  # nothing of theirs on the terminal
    assert maps.make_map(str(tmp_path / "ok.png")).shape == (64, 64)


def test_a_decoder_warning_is_passed_on_and_the_map_loads(tmp_path: Path, capfd) -> None:
    """libpng warns (a tEXt chunk's CRC, an sRGB profile it dislikes) on images that decode
    whole: those load, and the warning reaches stderr as it would have."""
    import struct

    img = np.full((64, 64), 255, np.uint8)
    img[10:20, 10:50] = 0
    png = bytes(cv2.imencode(".png", img)[1])
    end = 8 + 8 + 13 + 4  # after the signature and IHDR
    text = b"Comment\x00hello"
    chunk = struct.pack(">I", len(text)) + b"tEXt" + text + struct.pack(">I", 12345)  # a wrong CRC
    (tmp_path / "warn.png").write_bytes(png[:end] + chunk + png[end:])
    capfd.readouterr()
    assert maps.make_map(str(tmp_path / "warn.png")).shape == (64, 64)
    assert "tEXt: CRC error" in capfd.readouterr().err

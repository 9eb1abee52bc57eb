"""worldsim.sensing: the compiled lidar scan against a per-ray pure-Python walk, and tiny
hand-drawn scenes with the expected hits and shadows."""

from __future__ import annotations

import math

import numpy as np
import pytest

from worldsim.config import SensorConfig
from worldsim.grid import FREE, OCCUPIED, UNKNOWN
from worldsim.sensing import RAY_STEP, ray_cells, ray_table, scan_into

pytestmark = [pytest.mark.timeout(60), pytest.mark.usefixtures("each_backend")]


def crossed_ref(angle: float, max_range: float) -> list[tuple[int, int]]:
    """The slow twin of an exact ray: every cell near the origin, tested on its own. The ray
    t -> t (sin a, cos a), 0 <= t <= max_range, is clipped to the cell's open square, one axis
    at a time; a cell whose inside it crosses over some length is the ray's, in the order it
    enters them. (A ray through a corner point touches the two cells beside it in a point
    only: the angles used here pass through none, 45 degrees apart from the hand-checked case.)"""
    d = (math.sin(angle), math.cos(angle))
    reach = math.ceil(max_range) + 1
    cells = []
    for dr in range(-reach, reach + 1):
        for dc in range(-reach, reach + 1):
            if (dr, dc) == (0, 0):
                continue
            lo, hi = 0.0, max_range
            for centre, v in ((dr, d[0]), (dc, d[1])):
                if abs(v) < 1e-12:
                    if abs(centre) >= 0.5:
                        lo, hi = 1.0, 0.0  # parallel to this axis and outside the square's band
                    continue
                a, b = sorted(((centre - 0.5) / v, (centre + 0.5) / v))
                lo, hi = max(lo, a), min(hi, b)
            if hi - lo > 1e-9:
                cells.append((lo, (dr, dc)))
    return [cell for _, cell in sorted(cells)]


def walk_ref(occupied: np.ndarray, r0: int, c0: int, sensor: SensorConfig) -> dict:
    """The slow twin: {cell: code} a robot at (r0, c0) sees. Each ray steps t = 0.25, 0.5, ...
    up to the range ('exact': it goes through :func:`crossed_ref`'s cells); it stops at the map
    edge or after its first occupied cell."""
    h, w = occupied.shape
    seen = {(r0, c0): int(FREE)}
    for k in range(sensor.n_rays):
        a = 2.0 * math.pi * k / sensor.n_rays
        if sensor.rays == "exact":
            steps = [(r0 + dr, c0 + dc) for dr, dc in crossed_ref(a, sensor.range)]
        else:
            steps = [(r0 + math.floor(0.5 + s * 0.25 * math.sin(a)), c0 + math.floor(0.5 + s * 0.25 * math.cos(a)))
                     for s in range(1, int(sensor.range / 0.25 + 1e-9) + 1)]
        for r, c in steps:
            if not (0 <= r < h and 0 <= c < w):
                break
            if occupied[r, c]:
                seen[(r, c)] = int(OCCUPIED)
                break
            seen[(r, c)] = int(FREE)
    return seen


def scan(occupied: np.ndarray, pos, sensor: SensorConfig, beliefs=None, who=None):
    pos = np.asarray(pos, np.int32).reshape(-1, 2)
    h, w = occupied.shape
    if beliefs is None:
        beliefs = np.zeros((len(pos), h, w), np.uint8)
    team = np.maximum.reduce(beliefs, axis=0) if len(beliefs) else np.zeros((h, w), np.uint8)
    new = scan_into(occupied, beliefs, team, pos, ray_table(sensor), who)
    return beliefs, team, new


def art(text: str) -> tuple[np.ndarray, dict[str, tuple[int, int]]]:
    rows = [line.strip() for line in text.strip().splitlines()]
    occ = np.array([[ch == "#" for ch in row] for row in rows], dtype=bool)
    marks = {ch: (r, c) for r, row in enumerate(rows) for c, ch in enumerate(row) if ch.isalpha()}
    return occ, marks


def codes(text: str) -> np.ndarray:
    """Expected belief: '?' unknown, '.' free, '#' occupied."""
    table = {"?": UNKNOWN, ".": FREE, "#": OCCUPIED}
    rows = [line.strip() for line in text.strip().splitlines()]
    return np.array([[table[ch] for ch in row] for row in rows], dtype=np.uint8)


# --- slow twin on random maps ---------------------------------------------------------


@pytest.mark.parametrize(
    ("seed", "sensor"),
    [
        pytest.param(s, cfg, id=f"seed{s}-r{cfg.range}-n{cfg.n_rays}")
        for s, cfg in enumerate(
            [
                SensorConfig(10.0, 360),
                SensorConfig(10.0, 360),
                SensorConfig(6.5, 90),
                SensorConfig(4.0, 8),
                SensorConfig(7.3, 100),
                SensorConfig(12.0, 720),
                SensorConfig(3.0, 33),
                SensorConfig(15.0, 500),
                SensorConfig(10.0, 359, rays="exact"),
                SensorConfig(4.5, 97, rays="exact"),
            ]
        )
    ],
)
def test_scan_into_matches_per_ray_walk(seed: int, sensor: SensorConfig) -> None:
    rng = np.random.default_rng(seed)
    h, w = rng.integers(20, 41, size=2)
    occ = rng.random((h, w)) < rng.uniform(0.05, 0.35)
    n = int(rng.integers(1, 6))
    free = np.argwhere(~occ)
    pos = free[rng.choice(len(free), size=n, replace=False)]
    pos[0] = [0, int(rng.integers(0, w))]  # one robot on the map's edge
    occ[tuple(pos[0])] = False
    truth = np.where(occ, OCCUPIED, FREE).astype(np.uint8)
    # prior beliefs: each robot already knows a random, true part of the map
    prior = np.where(rng.random((n, h, w)) < 0.3, truth[None], UNKNOWN).astype(np.uint8)
    team_prior = np.maximum.reduce(prior, axis=0)

    beliefs, team, new = scan(occ, pos, sensor, prior.copy())

    expect = prior.copy()
    for i in range(n):
        for (r, c), code in walk_ref(occ, int(pos[i, 0]), int(pos[i, 1]), sensor).items():
            if expect[i, r, c] == UNKNOWN:
                expect[i, r, c] = code
    np.testing.assert_array_equal(beliefs, expect)
    np.testing.assert_array_equal(team, np.maximum(team_prior, np.maximum.reduce(expect, axis=0)))
    # the returned rows are exactly the cells unknown to that robot before the scan
    assert new.dtype == np.int32 and new.shape[1] == 4
    got = sorted(map(tuple, new.tolist()))
    assert len(got) == len(set(got)), "a cell is reported new to a robot only once"
    want = sorted(
        (i, int(r), int(c), int(expect[i, r, c]))
        for i in range(n)
        for r, c in np.argwhere((prior[i] == UNKNOWN) & (expect[i] != UNKNOWN))
    )
    assert got == want
    assert len(want) > 0


@pytest.mark.parametrize("seed", range(6))
def test_scan_only_the_robots_named_in_who(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    occ = rng.random((30, 30)) < 0.2
    free = np.argwhere(~occ)
    pos = free[rng.choice(len(free), size=4, replace=False)]
    sensor = SensorConfig(8.0, 180)
    who = np.array([1, 3])
    beliefs, team, new = scan(occ, pos, sensor, who=who)
    assert set(new[:, 0].tolist()) == {1, 3}
    assert (beliefs[[0, 2]] == UNKNOWN).all()
    for i in (1, 3):
        seen = walk_ref(occ, int(pos[i, 0]), int(pos[i, 1]), sensor)
        known = {tuple(map(int, rc)) for rc in np.argwhere(beliefs[i] != UNKNOWN)}
        assert known == set(seen)
    np.testing.assert_array_equal(team, np.maximum(beliefs[1], beliefs[3]))


@pytest.mark.parametrize("shape", [(1, 1), (1, 12), (12, 1), (3, 3), (25, 9)], ids=lambda s: f"{s[0]}x{s[1]}")
def test_scans_from_every_corner_of_small_maps_match_the_per_ray_walk(shape) -> None:
    """Robots on the four corners of maps of one cell, one row, one column and a few more
    (rays leave the map at once), with a range below one cell (no ray has a cell), a short
    one and one past the map: what each sees, and the team map, are the walk's."""
    rng = np.random.default_rng(shape[0] * 31 + shape[1])
    h, w = shape
    for sensor in (SensorConfig(0.5, 8), SensorConfig(1.5, 16), SensorConfig(3.0, 45), SensorConfig(30.0, 360)):
        occ = rng.random((h, w)) < 0.25
        pos = np.array([[0, 0], [0, w - 1], [h - 1, 0], [h - 1, w - 1]])
        occ[pos[:, 0], pos[:, 1]] = False
        beliefs, team, new = scan(occ, pos, sensor)
        for i, (r, c) in enumerate(pos.tolist()):
            seen = walk_ref(occ, r, c, sensor)
            expect = np.zeros((h, w), np.uint8)
            for (y, x), code in seen.items():
                expect[y, x] = code
            np.testing.assert_array_equal(beliefs[i], expect, err_msg=f"{sensor} robot at {(r, c)}")
            assert sorted((int(y), int(x)) for y, x in new[new[:, 0] == i, 1:3].tolist()) == sorted(seen)
        np.testing.assert_array_equal(team, np.maximum.reduce(beliefs, axis=0))


def test_rescan_reports_nothing_new() -> None:
    occ = np.zeros((15, 15), bool)
    occ[7, 3:12] = True
    pos = np.array([[3, 7], [11, 7]])
    beliefs, team, first = scan(occ, pos, SensorConfig(6.0, 360))
    assert len(first) > 0
    before = beliefs.copy(), team.copy()
    again = scan_into(occ, beliefs, team, pos, ray_table(SensorConfig(6.0, 360)))
    assert again.shape == (0, 4)
    np.testing.assert_array_equal(beliefs, before[0])
    np.testing.assert_array_equal(team, before[1])


def test_ray_cells_are_distinct_consecutive_and_within_range() -> None:
    for k in range(64):
        a = 2 * math.pi * k / 64
        cells = ray_cells(a, 7.0)
        assert (0, 0) not in cells
        assert len(cells) == len(set(cells))
        prev = (0, 0)
        for cell in cells:
            assert max(abs(cell[0] - prev[0]), abs(cell[1] - prev[1])) == 1, "rays leave no hole"
            assert math.hypot(*cell) <= 7.0 + 0.5 * math.sqrt(2)
            prev = cell
    assert ray_cells(0.0, 3.0) == [(0, 1), (0, 2), (0, 3)]
    assert ray_cells(math.pi / 2, 2.0) == [(1, 0), (2, 0)]
    assert RAY_STEP == 0.25


@pytest.mark.parametrize("seed", range(4))
def test_an_exact_ray_is_every_cell_it_crosses_in_order(seed: int) -> None:
    rng = np.random.default_rng(seed)
    for a in rng.uniform(0, 2 * math.pi, 50):
        r = float(rng.uniform(0.3, 14.0))
        assert ray_cells(a, r, exact=True) == crossed_ref(a, r), (a, r)


def test_an_exact_ray_through_corners_takes_both_cells_beside_each_before_it_goes_on() -> None:
    assert ray_cells(math.pi / 4, 1.5, exact=True) == [(1, 0), (0, 1), (1, 1)]  # the next corner is at 2.12
    assert ray_cells(math.pi / 4, 2.2, exact=True) == [(1, 0), (0, 1), (1, 1), (2, 1), (1, 2), (2, 2)]
    assert ray_cells(math.pi, 2.0, exact=True) == [(0, -1), (0, -2)]
    assert ray_cells(0.0, 0.4, exact=True) == []


DIAMOND = """
.............
......#......
.....#.#.....
....#...#....
...#.....#...
..#.......#..
.#....R....#.
..#.......#..
...#.....#...
....#...#....
.....#.#.....
......#......
.............
"""


@pytest.mark.parametrize("rays", ["sampled", "exact"])
def test_a_ring_of_diagonal_walls_hides_what_is_outside_it_from_the_exact_lidar_only(rays: str) -> None:
    """No robot can step out of the ring (a diagonal step needs both cells beside it free). The
    exact lidar sees nothing outside it either; the sampled one (the default) sees through its
    corners, which is why 'exact' exists (SensorConfig.rays)."""
    occ, marks = art(DIAMOND)
    beliefs, _, _ = scan(occ, [marks["R"]], SensorConfig(8.0, 360, rays=rays))
    rows, cols = np.indices(occ.shape)
    outside = np.abs(rows - 6) + np.abs(cols - 6) > 5
    seen_outside = int((beliefs[0][outside] != UNKNOWN).sum())
    if rays == "exact":
        assert seen_outside == 0
        assert (beliefs[0][~outside] != UNKNOWN).all(), "the whole ring and what it holds"
    else:
        assert seen_outside > 0


def test_a_sensor_rays_model_that_is_neither_is_refused() -> None:
    from worldsim.errors import InputError

    with pytest.raises(InputError, match="use 'sampled' or 'exact'"):
        SensorConfig(rays="perfect").validate()


def test_ray_table_is_read_only_and_cached() -> None:
    t = ray_table(SensorConfig(5.0, 64))
    assert t is ray_table(SensorConfig(5.0, 64))
    assert t.offsets.shape[0] == 64 and t.lengths.shape == (64,)
    with pytest.raises(ValueError):
        t.offsets[0, 0, 0] = 99
    assert [0, 0] in t.disk.tolist()


# --- hand-drawn scenes ----------------------------------------------------------------

OCCLUSION = """
.........
.........
R...#....
.........
.........
"""
OCCLUSION_SEEN = """
.........
.........
....#????
.........
.........
"""

PILLAR_IN_ROOM = """
#######
#.....#
#..#..#
#..R..#
#.....#
#######
"""
# the pillar right above the robot is hit; it shadows the three cells behind it (a ray only
# leaves the robot's column through a diagonal, which then never bends back) and the wall
PILLAR_SEEN = """
##???##
#.???.#
#..#..#
#.....#
#.....#
#######
"""

RANGE_TWO_OPEN = """
.......
.......
.......
...R...
.......
.......
.......
"""
RANGE_TWO_SEEN = """
???????
??...??
?.....?
?.....?
?.....?
??...??
???????
"""
EIGHT_RAYS_SEEN = """
???.???
?.?.?.?
??...??
.......
??...??
?.?.?.?
???.???
"""

EDGE_ROBOT = """
R..
...
"""
EDGE_ROBOT_SEEN = """
...
...
"""


@pytest.mark.parametrize(
    ("drawing", "sensor", "expected"),
    [
        pytest.param(OCCLUSION, SensorConfig(10.0, 360), OCCLUSION_SEEN, id="shadow-behind-wall"),
        pytest.param(
            RANGE_TWO_OPEN, SensorConfig(2.0, 360), RANGE_TWO_SEEN, id="range-2-disk-no-corners"
        ),
        pytest.param(RANGE_TWO_OPEN, SensorConfig(3.0, 8), EIGHT_RAYS_SEEN, id="eight-rays-star"),
        pytest.param(PILLAR_IN_ROOM, SensorConfig(10.0, 360), PILLAR_SEEN, id="pillar-shadow"),
        pytest.param(EDGE_ROBOT, SensorConfig(5.0, 360), EDGE_ROBOT_SEEN, id="robot-in-corner"),
    ],
)
def test_hand_drawn_scans(drawing: str, sensor: SensorConfig, expected: str) -> None:
    occ, marks = art(drawing)
    beliefs, team, new = scan(occ, [marks["R"]], sensor)
    np.testing.assert_array_equal(beliefs[0], codes(expected))
    np.testing.assert_array_equal(team, codes(expected))
    assert len(new) == np.count_nonzero(codes(expected))


def test_two_robots_see_round_the_wall_together() -> None:
    occ, _ = art(OCCLUSION)
    beliefs, team, new = scan(occ, [(2, 0), (2, 8)], SensorConfig(10.0, 360))
    assert beliefs[0][2, 5] == UNKNOWN and beliefs[1][2, 5] == FREE
    assert beliefs[1][2, 3] == UNKNOWN and beliefs[0][2, 3] == FREE
    assert (team == np.where(occ, OCCUPIED, FREE)).all()
    # robot 1 reports (2, 5) as new; the team map got it from robot 1 even though robot 0
    # scanned first and could not see it
    assert [1, 2, 5, int(FREE)] in new.tolist()
    assert [0, 2, 5, int(FREE)] not in new.tolist()

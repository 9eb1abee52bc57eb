"""worldsim.prediction: forward prediction on hand-made team views (exact coordinates) and
the gain map against a brute-force disk count."""

from __future__ import annotations

import math

import numpy as np
import pytest

from worldsim.grid import FREE, OCCUPIED, UNKNOWN
from worldsim.prediction import (
    TeamView,
    gain_map,
    predict_along,
    predict_positions,
    predicted_gains,
    trajectories,
)

pytestmark = pytest.mark.timeout(60)

SHAPE = (20, 14)
S = 1 / math.sqrt(2)


def view(pos, paths=None, alive=None) -> TeamView:
    pos = np.asarray(pos, np.int32)
    if paths is None:
        paths = [p[None] for p in pos]
    paths = tuple(np.asarray(p, np.int32).reshape(-1, 2) for p in paths)
    n = len(pos)
    alive = np.ones(n, bool) if alive is None else np.asarray(alive, bool)
    return TeamView(pos, paths, np.zeros(n, np.int32), alive)


def line_view() -> TeamView:
    """Robot 0 (deciding) at (5, 0); robot 1 walks (5, 2) -> (5, 8); robot 2 rests at (5, 4).
    The team centroid is (5, 2)."""
    return view(
        [[5, 0], [5, 2], [5, 4]],
        [[[5, 0]], [[5, c] for c in range(2, 9)], [[5, 4]]],
    )


@pytest.mark.parametrize(
    ("ticks", "robot1", "robot2"),
    [
        pytest.param(0, (5, 2), (5, 4), id="T0-now"),
        pytest.param(3, (5, 5), (5, 7), id="T3-on-path"),
        pytest.param(6, (5, 8), (5, 10), id="T6-path-end"),
        pytest.param(8, (5, 10), (5, 12), id="T8-extrapolated"),
        pytest.param(10, (5, 12), (5, 13), id="T10-clipped-to-map"),
    ],
)
def test_straight_path_and_extrapolation(ticks: int, robot1, robot2) -> None:
    goal = np.array([[9, 1]])
    out = predict_positions(line_view(), 0, goal, np.array([ticks]), SHAPE)
    assert out.shape == (1, 3, 2) and out.dtype == np.float64
    np.testing.assert_array_equal(out[0, 0], [9, 1])  # the decider sits on its candidate
    np.testing.assert_allclose(out[0, 1], robot1, atol=1e-12)
    np.testing.assert_allclose(out[0, 2], robot2, atol=1e-12)


def test_extrapolation_is_away_from_the_centroid_diagonally() -> None:
    # centroid of (4,4), (8,8), (0,0) is (4,4): robot 1 drifts along +(1,1)/sqrt2, robot 2
    # along -(1,1)/sqrt2 and is clipped at the map's corner
    v = view([[4, 4], [8, 8], [0, 0]])
    out = predict_positions(v, 0, np.array([[4, 5]]), np.array([3]), SHAPE)
    np.testing.assert_allclose(out[0, 1], [8 + 3 * S, 8 + 3 * S], atol=1e-12)
    np.testing.assert_allclose(out[0, 2], [0, 0], atol=1e-12)


def test_robot_at_the_centroid_stays_put() -> None:
    v = view([[2, 2], [4, 4], [6, 6]])
    out = predict_positions(v, 2, np.array([[6, 7]]), np.array([2]), SHAPE)
    np.testing.assert_allclose(out[0, 1], [4, 4])
    np.testing.assert_allclose(out[0, 0], [2 - 2 * S, 2 - 2 * S], atol=1e-12)
    np.testing.assert_array_equal(out[0, 2], [6, 7])


def test_dead_robots_do_not_pull_the_centroid() -> None:
    # living: (5,0) and (5,4) -> centroid (5,2); the dead robot 2 at (19,13) is left out
    v = view([[5, 0], [5, 4], [19, 13]], alive=[True, True, False])
    out = predict_positions(v, 0, np.array([[5, 1]]), np.array([2]), SHAPE)
    np.testing.assert_allclose(out[0, 1], [5, 6], atol=1e-12)


def test_each_candidate_is_its_own_formation() -> None:
    v = view([[5, 0], [5, 2], [5, 4]], [[[5, 0]], [[5, c] for c in range(2, 9)], [[5, 4]]])
    goals = np.array([[1, 1], [2, 2], [3, 3]])
    out = predict_positions(v, 0, goals, np.array([7, 8, 10]), SHAPE)  # all past the end
    assert out.shape == (3, 3, 2)
    np.testing.assert_array_equal(out[:, 0], goals)
    np.testing.assert_allclose(out[:, 1], [[5, 9], [5, 10], [5, 12]], atol=1e-12)
    np.testing.assert_allclose(out[:, 2], [[5, 11], [5, 12], [5, 13]], atol=1e-12)


def test_mixed_ticks_keep_on_path_positions() -> None:
    out = predict_positions(line_view(), 0, np.array([[9, 1], [9, 2]]), np.array([3, 10]), SHAPE)
    np.testing.assert_allclose(out[0, 1], [5, 5])  # T=3 is still on robot 1's path
    np.testing.assert_allclose(out[1, 1], [5, 12])


# --- gains ----------------------------------------------------------------------------


def test_along_the_way_the_mover_walks_its_path_and_the_others_wait_at_their_ends() -> None:
    # robot 0 decides: candidate paths of 1 and 3 cells; robot 1 walks (5,2)->(5,8), robot 2 rests
    paths = [np.array([[5, 0]], np.int32), np.array([[5, 0], [6, 0], [7, 0]], np.int32)]
    others, mover = predict_along(line_view(), 0, paths, 7, SHAPE)
    assert others.shape == (8, 3, 2) and mover.shape == (2, 8, 2)
    np.testing.assert_array_equal(mover[0], [[5, 0]] * 8)
    np.testing.assert_array_equal(mover[1], [[5, 0], [6, 0]] + [[7, 0]] * 6)
    np.testing.assert_array_equal(others[:, 1], [[5, c] for c in range(2, 9)] + [[5, 8]])  # waits, no push
    np.testing.assert_array_equal(others[:, 2], [[5, 4]] * 8)
    traj = trajectories(others, mover, 0)
    assert traj.shape == (2, 8, 3, 2)
    np.testing.assert_array_equal(traj[:, :, 0], mover)
    np.testing.assert_array_equal(traj[1, :, 1:], others[:, 1:])


def predict_positions_ref(view: TeamView, robot: int, goals, ticks, shape: tuple[int, int], extrapolate=True) -> np.ndarray:
    """predict_positions written robot by robot, as it first was."""
    goals = np.asarray(goals, np.float64).reshape(-1, 2)
    ticks = np.asarray(ticks, np.int64).reshape(-1)
    k, n = len(goals), view.n
    out = np.empty((k, n, 2), np.float64)
    live = view.alive
    centroid = view.pos[live].mean(axis=0) if live.any() else view.pos.mean(axis=0)
    hi = np.array([shape[0] - 1, shape[1] - 1], np.float64)
    for j in range(n):
        if j == robot:
            out[:, j] = goals
            continue
        path = view.paths[j]
        last = len(path) - 1
        idx = np.minimum(ticks, last)
        out[:, j] = path[idx]
        extra = ticks - last
        if extrapolate and (extra > 0).any():
            end = path[last].astype(np.float64)
            away = end - centroid
            norm = np.hypot(*away)
            if norm > 1e-9:
                u = away / norm
                more = np.maximum(extra, 0)[:, None] * u[None]
                pushed = np.clip(end[None] + more, 0, hi)
                out[:, j] = np.where((extra > 0)[:, None], pushed, out[:, j])
    return out



@pytest.mark.parametrize("seed", range(6))
def test_predict_positions_matches_the_robot_by_robot_twin(seed: int) -> None:
    rng = np.random.default_rng(4000 + seed)
    for _ in range(150):
        n, h, w = int(rng.integers(1, 40)), int(rng.integers(5, 80)), int(rng.integers(5, 80))
        pos = np.stack([rng.integers(0, h, n), rng.integers(0, w, n)], 1).astype(np.int32)
        if rng.random() < 0.2:  # the whole team on one cell: nobody is pushed anywhere
            pos[:] = pos[0]
        paths = [np.concatenate([pos[j : j + 1], np.stack([rng.integers(0, h, m), rng.integers(0, w, m)], 1)])
                 .astype(np.int32) for j, m in enumerate(rng.integers(0, 12, n))]
        v = TeamView(pos, tuple(paths), np.zeros(n, np.int32), rng.random(n) < 0.8)
        k = int(rng.integers(0, 20))
        goals, ticks = rng.integers(0, h, (k, 2)), rng.integers(0, 30, k)
        robot, ex = int(rng.integers(0, n)), bool(rng.random() < 0.7)
        got = predict_positions(v, robot, goals, ticks, (h, w), ex)
        np.testing.assert_array_equal(got, predict_positions_ref(v, robot, goals, ticks, (h, w), ex))
        assert got.dtype == np.float64 and got.shape == (k, n, 2)


def gains_ref(belief: np.ndarray, radius: float) -> np.ndarray:
    h, w = belief.shape
    unknown = np.argwhere(belief == UNKNOWN)
    out = np.zeros((h, w))
    for r in range(h):
        for c in range(w):
            d2 = ((unknown - [r, c]) ** 2).sum(axis=1)
            out[r, c] = np.count_nonzero(d2 <= radius * radius)
    return out


def test_gain_map_hand_drawn() -> None:
    belief = np.full((7, 7), FREE, np.uint8)
    belief[0:3, 0:3] = UNKNOWN  # a 3x3 unknown block in the corner
    belief[6, 6] = OCCUPIED
    g1 = gain_map(belief, 1.0)  # a plus-shaped disk of 5 cells
    assert g1[1, 1] == pytest.approx(5)
    assert g1[0, 0] == pytest.approx(3)
    assert g1[3, 1] == pytest.approx(1)
    assert g1[3, 3] == pytest.approx(0)
    assert g1[6, 6] == pytest.approx(0), "occupied cells are not unknown"
    g15 = gain_map(belief, 1.5)  # the full 3x3 square
    assert g15[1, 1] == pytest.approx(9)
    assert g15[3, 3] == pytest.approx(1)
    assert g15[3, 2] == pytest.approx(2)
    assert gain_map(np.full((7, 7), FREE, np.uint8), 3.0).max() == pytest.approx(0)


@pytest.mark.parametrize(("seed", "radius", "shape", "known"), [
    (0, 2.0, (25, 30), None), (1, 3.5, (25, 30), None), (2, 10.0, (25, 30), None), (3, 6.0, (25, 30), None),
    # the lidar's range on a map of the paper's size, an explored block in the unknown: OpenCV
    # filters through a DFT there, and its sums came off whole numbers by up to 1.5e-13, by a
    # different amount in each OpenCV release (random beliefs come out exact)
    (4, 10.0, (100, 100), (20, 60, 10, 70)), (5, 10.0, (100, 100), (0, 50, 0, 100)), (6, 15.0, (60, 80), (5, 40, 30, 75))])
def test_gain_map_matches_disk_count_exactly(seed: int, radius: float, shape, known) -> None:
    rng = np.random.default_rng(seed)
    belief = rng.integers(0, 3, size=shape).astype(np.uint8)
    if known is not None:
        r0, r1, c0, c1 = known
        belief[:] = UNKNOWN
        belief[r0:r1, c0:c1] = rng.choice([FREE, OCCUPIED], (r1 - r0, c1 - c0), p=[0.8, 0.2])
    g = gain_map(belief, radius)
    assert g.shape == belief.shape and g.dtype == np.float32
    np.testing.assert_array_equal(g, gains_ref(belief, radius))
    # equal is not enough: a sum of -1e-13 rounded to -0.0, on other cells in each OpenCV
    # release, and the policy's gain feature was -0.0 on one host and 0.0 on another
    assert not np.signbit(g).any(), f"{np.count_nonzero(np.signbit(g))} gains are -0.0"


def test_predicted_gains_rounds_and_clips() -> None:
    gains = np.arange(20, dtype=np.float32).reshape(4, 5)
    forms = np.array([[[0.0, 0.0], [2.4, 3.6], [-3.0, 9.0], [3.0, 4.0], [7.0, -2.0]]])
    out = predicted_gains(gains, forms)
    assert out.shape == (1, 5)
    np.testing.assert_array_equal(out[0], [0, gains[2, 4], gains[0, 4], gains[3, 4], gains[3, 0]])

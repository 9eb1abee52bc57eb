"""worldsim.engine and worldsim.runner: determinism that proves it ran, purity of step and
copy, commit/kill/external goals, blocked-path replanning, episode endings and metrics."""

from __future__ import annotations

import copy
import math
from dataclasses import fields, replace

import numpy as np
import pytest

from worldsim import engine
from worldsim.baselines import make_decider
from worldsim.config import CommConfig, EpisodeConfig, GoalConfig, SensorConfig
from worldsim.decision import Decision, decide
from worldsim.goals import Candidates
from worldsim.grid import FREE, OCCUPIED, UNKNOWN, step_lengths
from worldsim.maps import GridMap, make_map
from worldsim.metrics import reach_bound, sweep_bound
from worldsim.runner import decide_due, robot_rngs, run_episode

pytestmark = pytest.mark.timeout(60)


def grid_map(text: str) -> tuple[GridMap, dict[str, tuple[int, int]]]:
    """'#' wall, anything else free; 'S' is the start, other letters are named cells."""
    rows = [line.strip() for line in text.strip().splitlines()]
    occ = np.array([[ch == "#" for ch in row] for row in rows], dtype=bool)
    marks = {ch: (r, c) for r, row in enumerate(rows) for c, ch in enumerate(row) if ch.isalpha()}
    return GridMap(occ, marks.get("S", (1, 1)), name="drawn"), marks


def open_room(h: int = 15, w: int = 15) -> GridMap:
    occ = np.ones((h, w), bool)
    occ[1:-1, 1:-1] = False
    return GridMap(occ, (h // 2, w // 2), name="room")


def assert_state_equal(a: engine.WorldState, b: engine.WorldState) -> None:
    for f in fields(engine.WorldState):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(va, np.ndarray):
            np.testing.assert_array_equal(va, vb, err_msg=f.name)
            assert va.dtype == vb.dtype, f.name
        elif f.name == "paths":
            assert len(va) == len(vb), f.name
            for x, y in zip(va, vb, strict=True):
                np.testing.assert_array_equal(x, y, err_msg=f.name)
        elif f.name == "heard_path":
            assert len(va) == len(vb), f.name
            for ra, rb in zip(va, vb, strict=True):
                assert len(ra) == len(rb), f.name
                for x, y in zip(ra, rb, strict=True):
                    np.testing.assert_array_equal(x, y, err_msg=f.name)
        else:
            assert va == vb, f.name


def started(cfg: EpisodeConfig, grid: GridMap, starts=None, ticks: int = 3):
    """A world and a state a few ticks into an episode (everyone has a path)."""
    world = engine.make_world(grid, cfg)
    st = engine.reset(world, grid.start_cells(cfg.n_robots) if starts is None else starts)
    deciders = {i: make_decider("greedy-conn") for i in range(1, cfg.n_robots)}
    rngs = robot_rngs(0, cfg.n_robots)
    for _ in range(ticks):
        st = decide_due(st, world, deciders, rngs)
        st = engine.step(st, world)
    return world, st, deciders, rngs


SMALL = EpisodeConfig(
    n_robots=3, max_ticks=200, sensor=SensorConfig(range=4.0, n_rays=180), comm=CommConfig(rho=8.0)
)


# --- determinism ----------------------------------------------------------------------


def _run(seed: int, decisions: list | None = None):
    cfg = EpisodeConfig()
    hook = None if decisions is None else (lambda s, d: decisions.append(d))
    return run_episode(
        make_map("std", seed=3),
        cfg,
        make_decider("greedy-conn"),
        seed=seed,
        record=True,
        on_decision=hook,
    )


@pytest.fixture(scope="module")
def std_run():
    """One recorded greedy-conn episode on std seed 3 (run seed 0), with its commits."""
    commits: list[Decision] = []
    return _run(0, commits), commits


def test_run_episode_is_deterministic_tick_by_tick(std_run) -> None:
    a, b = std_run[0], _run(0)  # two independent runs, one with a decision hook
    ta, tb = a.trajectory, b.trajectory
    assert ta is not None and tb is not None
    assert len(ta.pos) == len(tb.pos)
    compared = 0
    for k, (pa, pb) in enumerate(zip(ta.pos, tb.pos, strict=True)):
        np.testing.assert_array_equal(pa, pb, err_msg=f"tick {k}")
        compared += 1
    assert compared > 50, "the episode must actually run"
    assert compared == a.metrics.ticks + 1
    assert ta.decisions == tb.decisions and len(ta.decisions) > 10
    assert ta.connected == tb.connected
    ma, mb = a.metrics.to_dict(), b.metrics.to_dict()
    ma.pop("wall_s")
    mb.pop("wall_s")
    assert ma == mb
    assert_state_equal(a.state, b.state)


def test_a_different_seed_changes_the_episode(std_run) -> None:
    a, b = std_run[0], _run(1)
    da = a.trajectory.as_arrays()
    db = b.trajectory.as_arrays()
    same_pos = da["pos"].shape == db["pos"].shape and (da["pos"] == db["pos"]).all()
    same_dec = (
        da["decisions"].shape == db["decisions"].shape
        and (da["decisions"] == db["decisions"]).all()
    )
    assert not (same_pos and same_dec)
    # the first robots' streams differ, and each robot's stream is its own
    r0, r1 = robot_rngs(0, 3), robot_rngs(1, 3)
    assert r0[1].integers(1 << 30) != r1[1].integers(1 << 30)
    again = robot_rngs(0, 3)
    assert again[0].integers(1 << 30) != again[1].integers(1 << 30)


# --- metrics --------------------------------------------------------------------------


def _assert_metrics_match(res, commits: list, cfg: EpisodeConfig) -> None:
    """The metrics of a recorded episode against its trajectory and its commits."""
    m, traj = res.metrics, res.trajectory.as_arrays()
    assert m.done_reason == "explored"
    assert 0.0 <= m.comm_ratio <= 1.0
    assert m.comm_ratio == pytest.approx(traj["connected"][1:].mean())
    flips = np.count_nonzero(traj["connected"][:-1] & ~traj["connected"][1:])
    assert m.disconnections == flips
    assert m.decisions == len(commits) == len(traj["decisions"])
    pos = traj["pos"]
    assert len(pos) == m.ticks + 1
    moved = [sum(step_lengths(pos[t : t + 2, i]) for t in range(m.ticks)) for i in range(cfg.n_robots)]
    assert m.max_distance == pytest.approx(max(moved))
    assert m.total_distance == pytest.approx(sum(moved))
    assert m.max_distance <= m.ticks * math.sqrt(2) + 1e-9
    assert (np.abs(np.diff(pos, axis=0)) <= 1).all(), "one king step per tick at most"
    curve = np.array(m.coverage_curve)
    assert len(curve) == m.ticks + 1
    assert (np.diff(curve) >= 0).all(), "coverage never drops"
    assert m.coverage == pytest.approx(curve[-1], abs=1e-5)
    assert m.coverage >= cfg.coverage_done
    assert m.ticks < cfg.max_ticks
    assert 0.0 < m.sweep_bound <= m.ticks and 0.0 <= m.reach_bound <= m.ticks, "lower bounds of the makespan"


def test_metrics_are_consistent_with_the_trajectory(std_run) -> None:
    res, commits = std_run
    _assert_metrics_match(res, commits, EpisodeConfig())


def test_metrics_are_consistent_with_the_trajectory_of_a_team_that_splits() -> None:
    """The std episode never splits (its comm_ratio and disconnections checks hold of any
    count): an unshielded nearest-frontier team without pacing on a short radio splits and
    meets again, and the same checks must hold there."""
    cfg = EpisodeConfig(
        n_robots=3, max_ticks=300, pacing="off", comm=CommConfig(rho=8.0), sensor=SensorConfig(range=4.0, n_rays=90)
    )
    commits: list[Decision] = []
    res = run_episode(make_map("random", size=30, seed=0), cfg, make_decider("nearest"), seed=0, record=True,
                      on_decision=lambda s, d: commits.append(d))
    conn = res.trajectory.as_arrays()["connected"]
    assert res.metrics.disconnections >= 2 and 0.0 < res.metrics.comm_ratio < 1.0, "the team must split"
    assert (conn[:-1] & ~conn[1:]).any() and (~conn[:-1] & conn[1:]).any(), "split and met again"
    _assert_metrics_match(res, commits, cfg)


def test_lower_bounds_by_hand() -> None:
    # 900 unseen cells, 3 robots each sweeping a 2 * 10 wide strip per tick
    assert sweep_bound(1000, 100, 3, 10.0) == pytest.approx(15.0)
    assert sweep_bound(100, 120, 3, 10.0) == 0.0
    # a corridor of 30 cells: the far end is 29 steps off, seen from ceil(2.5) = 3 steps away
    corridor = np.ones((1, 30), bool)
    assert reach_bound(corridor, np.array([[0, 0]]), 2.5) == pytest.approx(26.0)
    # from both ends the middle is 14 steps from the nearer robot
    assert reach_bound(corridor, np.array([[0, 0], [0, 29]]), 2.5) == pytest.approx(11.0)
    assert reach_bound(corridor, np.array([[0, 0]]), 40.0) == 0.0


THREE_ROOMS = """
#####################
#S.....#......#.....#
#......#......#.....#
#.............#.....#
#.............#.....#
#.............#.....#
#......#............#
#......#............#
#......#............#
#####################
"""

# the second room is behind a one-cell doorway
TWO_ROOMS = """
###########
#S...#....#
#....#....#
#.........#
###########
"""


def _tiny_cfg(n: int) -> EpisodeConfig:
    return EpisodeConfig(
        n_robots=n,
        max_ticks=300,
        sensor=SensorConfig(range=3.0, n_rays=120),
        comm=CommConfig(rho=6.0),
    )


@pytest.mark.parametrize("n", [1, 2, 3])
@pytest.mark.parametrize("decider", ["greedy-conn", "nearest", "expert", "hungarian"])
def test_tiny_closed_map_ends_explored(decider: str, n: int) -> None:
    grid, _ = grid_map(THREE_ROOMS)
    cfg = _tiny_cfg(n)
    res = run_episode(grid, cfg, make_decider(decider), seed=0, record=True)
    m = res.metrics
    assert m.done_reason == "explored"
    assert 10 < m.ticks < cfg.max_ticks, "the first scan cannot see round the walls"
    curve = np.array(m.coverage_curve)
    assert (np.diff(curve) >= 0).all()
    assert curve[-1] >= cfg.coverage_done
    assert res.state.done
    assert m.decider == ("none" if n == 1 else make_decider(decider).name)
    if n == 1:
        assert m.comm_ratio == 1.0
    # a finished state does not move on
    assert engine.step(res.state, engine.make_world(grid, cfg)) is res.state


def test_full_coverage_asked_for_ends_explored_when_reached() -> None:
    """coverage_done = 1.0 is a coverage the episode can reach (every reachable cell known):
    reaching it is 'explored', not left to the no-frontier rule or the tick cap."""
    grid, _ = grid_map(THREE_ROOMS)
    cfg = replace(_tiny_cfg(2), coverage_done=1.0)
    res = run_episode(grid, cfg, make_decider("nearest"), seed=0, record=True)
    assert res.metrics.coverage_curve[-1] == 1.0
    assert res.metrics.done_reason == "explored" and res.metrics.ticks < cfg.max_ticks


def test_one_cell_doorway_does_not_stall_the_episode() -> None:
    grid, _ = grid_map(TWO_ROOMS)
    res = run_episode(grid, _tiny_cfg(1), {}, seed=0)
    assert res.metrics.done_reason in ("explored", "no reachable frontier")


def test_team_view_takes_news_from_a_later_tick_as_now() -> None:
    """A realtime robot may decide on a request older than what it heard: robot 0 heard at
    tick 7, seen from tick 5, is where it was heard (age 0), not dead-reckoned backwards
    (a negative age would index its path from the end)."""
    path = np.array([[1, 1], [1, 2], [1, 3]], np.int32)
    view = engine.team_view(5, np.array([7], np.int32), [path], np.ones(1, bool))
    np.testing.assert_array_equal(view.pos, [[1, 1]])
    np.testing.assert_array_equal(view.age, [0])
    np.testing.assert_array_equal(view.paths[0], path)
    later = engine.team_view(8, np.array([7], np.int32), [path], np.ones(1, bool))  # one tick on: one cell on
    np.testing.assert_array_equal(later.pos, [[1, 2]])
    np.testing.assert_array_equal(later.age, [1])


@pytest.mark.parametrize(("dr", "dc"), [(0, -1), (0, 1), (-1, 0), (1, 0)], ids=["west", "east", "north", "south"])
def test_a_frontier_on_any_side_of_the_reachable_space_is_reachable(dr: int, dc: int) -> None:
    """A known free corridor walled in but for one unknown cell on one side of it: that
    frontier is next to space the robot reaches, whichever side it is on; walled in whole,
    nothing is left to reach."""
    grid = open_room()
    world = engine.make_world(grid, replace(SMALL, n_robots=1))
    st = engine.reset(world, np.array([[7, 7]]))
    st.team[:] = OCCUPIED
    st.team[7, 5:10] = FREE  # the corridor, the robot in the middle of it
    st.team[7 + dr, (5 if dc < 0 else 9 if dc > 0 else 7) + dc] = UNKNOWN
    assert not engine.no_reachable_frontier(st, world)
    st.team[st.team == UNKNOWN] = OCCUPIED
    assert engine.no_reachable_frontier(st, world)


# --- purity of state handling ---------------------------------------------------------


def test_copy_is_independent() -> None:
    _, st, _, _ = started(SMALL, open_room())
    snap = copy.deepcopy(st)
    c = st.copy()
    for f in fields(engine.WorldState):
        v = getattr(c, f.name)
        if isinstance(v, np.ndarray):
            v[...] = ~v if v.dtype == bool else v + 1
    c.paths[0] = np.zeros((1, 2), np.int32)
    c.paths.append(np.zeros((1, 2), np.int32))
    c.heard_path[0][1] = np.zeros((1, 2), np.int32)
    c.heard_path[1].append(np.zeros((1, 2), np.int32))
    c.heard_path.append([])
    c.tick += 5
    c.external_goal = (1, 1)
    assert_state_equal(st, snap)


def test_copy_does_not_share_path_arrays() -> None:
    """Each path array of a copy is read-only (writing to it raises) or its own: writing to
    it leaves the original as it was. Every array is tried, not only the first."""
    _, st, _, _ = started(SMALL, open_room())
    snap = copy.deepcopy(st)
    c = st.copy()
    arrays = list(c.paths) + [p for row in c.heard_path for p in row if isinstance(p, np.ndarray)]
    assert len(arrays) > len(c.paths)  # the heard paths are tried too
    for a in arrays:
        if a.flags.writeable:
            a[...] = 0
        else:
            with pytest.raises(ValueError):
                a[-1] = (0, 0)
    assert_state_equal(st, snap)


def test_step_commit_kill_and_goal_do_not_mutate_their_input() -> None:
    world, st, deciders, rngs = started(SMALL, open_room())
    snap = copy.deepcopy(st)
    nxt = engine.step(st, world)
    assert_state_equal(st, snap)
    assert nxt.tick == st.tick + 1 and nxt is not st
    kn = engine.knowledge(st, world, 1)
    d = decide(kn, world.cfg, deciders[1], rngs[1])
    committed = engine.commit(st, d)
    assert_state_equal(st, snap)
    assert committed.n_decisions == st.n_decisions + 1
    np.testing.assert_array_equal(committed.paths[1], d.path)
    engine.kill(st, world, 2)
    engine.set_external_goal(st, world, (2, 2))
    assert_state_equal(st, snap)


def test_commit_rejects_a_path_not_starting_at_the_robot() -> None:
    _, st, _, _ = started(SMALL, open_room(), ticks=0)
    empty = Candidates(
        np.zeros((0, 2), np.int32), np.zeros(0, np.int32), np.zeros(0, bool), np.zeros(0, np.int32)
    )
    here = st.pos[1]
    right = np.array([0, 1], np.int32)
    bad = np.array([here + right, here + 2 * right], np.int32)
    d = Decision(1, bad[-1], bad, empty, np.zeros(0), -1)
    with pytest.raises(ValueError, match="starts at"):
        engine.commit(st, d)
    good = np.array([here, here + right], np.int32)
    s = engine.commit(st, Decision(1, good[-1], good, empty, np.zeros(0), -1))
    assert not s.due[1] and s.goals[1].tolist() == good[-1].tolist()
    # the robot's component hears the new path at once
    for j in np.nonzero(s.comp == s.comp[1])[0]:
        np.testing.assert_array_equal(s.heard_path[j][1], good)
        assert s.heard_tick[j, 1] == s.tick


def test_knowledge_of_a_connected_team_is_exact() -> None:
    world, st, _, _ = started(SMALL, open_room())
    assert st.connected
    kn = engine.knowledge(st, world, 2)
    assert kn.robot == 2 and kn.leader == 0 and kn.tick == st.tick
    np.testing.assert_array_equal(kn.view.pos, st.pos)
    np.testing.assert_array_equal(kn.view.age, 0)
    for j in range(3):
        np.testing.assert_array_equal(kn.view.paths[j], st.paths[j][st.path_idx[j] :])
    np.testing.assert_array_equal(kn.belief, st.beliefs[2])
    # connected robots share one belief
    assert (st.beliefs == st.beliefs[0]).all()


def test_kill_removes_a_robot_from_the_graph() -> None:
    cfg = EpisodeConfig(
        n_robots=3,
        max_ticks=50,
        comm=CommConfig(rho=5.0),
        sensor=SensorConfig(range=3.0, n_rays=90),
    )
    world = engine.make_world(open_room(15, 15), cfg)
    st = engine.reset(world, np.array([[7, 2], [7, 6], [7, 10]]))  # chain A - B - C
    assert st.connected and st.comp.tolist() == [0, 0, 0]
    mid = engine.kill(st, world, 1)
    assert not mid.alive[1] and not mid.due[1]
    assert mid.comp.tolist() == [0, -1, 2]
    assert mid.connected is False
    assert (st.n_disconnections, mid.n_disconnections) == (0, 1)  # the loss split the team
    end = engine.kill(st, world, 2)
    assert end.comp.tolist() == [0, 0, -1] and end.connected is True and end.n_disconnections == 0
    # back where its body stood, out of everyone's range: the rejoin splits the team
    away = engine.kill(st, world, 2)
    away.pos[2] = (12, 13)
    starts = np.array([[7, 2], [7, 6], [7, 10]])
    back = engine.revive(away, world, 2, starts)
    assert back.alive[2] and not back.connected and back.n_disconnections == 1
    near = engine.revive(engine.kill(st, world, 2), world, 2, starts)
    assert near.connected and near.n_disconnections == 0
    # a dead robot no longer moves, decides or is heard
    s = mid
    rngs = robot_rngs(0, 3)
    deciders = {i: make_decider("greedy-conn") for i in (1, 2)}
    seen: list[int] = []
    for _ in range(5):
        s = decide_due(s, world, deciders, rngs, lambda _s, d: seen.append(d.robot))
        s = engine.step(s, world)
    assert seen and set(seen) <= {0, 2}, "the living robots decided, the dead one never did"
    assert s.pos[1].tolist() == [7, 6]
    assert s.heard_tick[0, 1] == st.tick < s.tick
    assert not engine.knowledge(s, world, 0).view.alive[1]


def test_a_revived_robot_knows_of_the_robots_out_of_its_reach_what_a_new_process_does() -> None:
    """revive kept the old process's view of the robots it cannot reach (where it had last
    heard them, and as if it had just heard them), which a new process never had: the
    engine's model of its knowledge, and so the digest check, differed from the process's."""
    from worldsim.memory import RobotMemory

    cfg = EpisodeConfig(n_robots=3, max_ticks=80, comm=CommConfig(rho=5.0), sensor=SensorConfig(range=3.0, n_rays=90))
    world = engine.make_world(open_room(15, 15), cfg)
    starts = np.array([[7, 2], [7, 6], [7, 10]])
    st = engine.reset(world, starts)
    rngs = robot_rngs(0, 3)
    deciders = {i: make_decider("greedy-conn") for i in (1, 2)}
    for _ in range(12):  # the team moves on, robot 2 hearing the others all along
        st = engine.step(decide_due(st, world, deciders, rngs), world)
    st = engine.kill(st, world, 2)
    st.pos[2] = (13, 13)  # back far from everyone
    back = engine.revive(st, world, 2, starts)
    assert back.comp[2] not in (back.comp[0], back.comp[1])
    fresh = RobotMemory(2, 3, 0, world.occupied.shape, starts)
    fresh.hear(2, back.tick, back.paths[2][back.path_idx[2]:])  # its own pose, from its first observation
    mine, its = engine.knowledge(back, world, 2).view, fresh.knowledge(back.tick).view
    np.testing.assert_array_equal(mine.pos, its.pos)
    np.testing.assert_array_equal(mine.age, its.age)
    assert all((a == b).all() for a, b in zip(mine.paths, its.paths, strict=True))


# --- external goals and blocked paths -------------------------------------------------

HIDDEN_WALL = """
############
#....#.....#
#....#.....#
#....#.....#
#.S..#....G#
#....#.....#
#....#.....#
#....#.....#
#....#.....#
#..........#
############
"""


def test_blocked_leader_replans_round_an_unseen_wall() -> None:
    grid, marks = grid_map(HIDDEN_WALL)
    goal = marks["G"]
    cfg = EpisodeConfig(
        n_robots=1, max_ticks=200, coverage_done=1.0, sensor=SensorConfig(range=2.0, n_rays=180)
    )
    world = engine.make_world(grid, cfg)
    st = engine.reset(world, np.array([marks["S"]]))
    assert (st.beliefs[0][1:9, 5] == UNKNOWN).all(), "the wall starts unseen"
    st = engine.set_external_goal(st, world, goal)
    assert st.due[0] and st.external_goal == goal
    rngs = robot_rngs(0, 1)
    plans: list[Decision] = []
    blocked_at: list[int] = []
    while not st.done and tuple(st.pos[0]) != goal:
        st = decide_due(st, world, {}, rngs, lambda _s, d: plans.append(d))
        st = engine.step(st, world)
        assert not grid.occupied[tuple(st.pos[0])]
        if st.blocked[0]:
            blocked_at.append(st.tick)
            assert st.due[0], "a blocked robot must decide again"
    assert tuple(st.pos[0]) == goal, f"the leader never arrived ({st.done_reason})"
    assert st.external_goal is None, "arriving clears the human's goal"
    assert blocked_at, "the optimistic plan ran into the wall"
    first = plans[0]
    assert first.reason == "external" and tuple(first.goal) == goal
    assert grid.occupied[first.path[:, 0], first.path[:, 1]].any(), "planned through the wall"
    assert len(first.path) - 1 == 8  # straight through unknown space
    replans = [d for d in plans if d.reason == "external"]
    assert len(replans) >= 2
    last = replans[-1]
    assert not grid.occupied[last.path[:, 0], last.path[:, 1]].any()
    assert st.beliefs[0][last.path[:, 0], last.path[:, 1]].max() < OCCUPIED
    assert [9, 5] in last.path.tolist(), "the replanned route goes through the gap"
    assert st.travelled[0] > 8, "the detour is longer than the straight plan"


# a diagonal wall, 8-connected: no robot gets through it (a diagonal step needs both of its
# orthogonal neighbours free), and the far side is another room
DIAGONAL_WALL = """
##############
#S........#..#
#........#...#
#.......#....#
#......#.....#
#.....#......#
#....#.......#
#...#........#
#..#.........#
#.#......G...#
##...........#
##############
"""


def test_no_step_cuts_the_corner_of_a_wall_it_planned_through_unseen() -> None:
    """The leader's way to a human's goal goes through unknown cells, and ran diagonally
    between the two wall cells of an unseen diagonal wall: the engine checked only the cell
    stepped on, so the leader walked into a room it cannot reach. A diagonal step with a
    wall beside it is blocked, as a step onto a wall is, and the leader replans."""
    grid, marks = grid_map(DIAGONAL_WALL)
    goal = marks["G"]
    assert not grid.reachable()[goal], "the goal is beyond the wall"
    cfg = EpisodeConfig(n_robots=1, max_ticks=100, coverage_done=1.0, sensor=SensorConfig(range=2.0, n_rays=180))
    world = engine.make_world(grid, cfg)
    st = engine.reset(world, np.array([marks["S"]]))
    st = engine.set_external_goal(st, world, goal)
    rngs = robot_rngs(0, 1)
    plans: list[Decision] = []
    blocked = 0
    while not st.done and st.external_goal is not None:
        before = st.pos[0].copy()
        st = decide_due(st, world, {}, rngs, lambda _s, d: plans.append(d))
        st = engine.step(st, world)
        r, c = st.pos[0]
        assert not grid.occupied[before[0], c] and not grid.occupied[r, before[1]], (
            f"tick {st.tick}: the step {tuple(before)} -> {(int(r), int(c))} cut a wall's corner")
        assert grid.reachable()[r, c]
        blocked += int(st.blocked[0])
    first = plans[0].path
    assert len(first) == 9 and not grid.occupied[first[:, 0], first[:, 1]].any(), "straight down the diagonal"
    assert blocked >= 1, "blocked at the wall"
    assert st.done_reason == "explored", st.done_reason


@pytest.mark.parametrize("wall", [(2, 3), (3, 2), None])
def test_a_diagonal_step_with_one_wall_cell_beside_it_is_blocked_and_a_free_one_is_not(wall) -> None:
    """The motion rule needs BOTH cells beside a diagonal step free: one wall cell beside it
    blocks it as two do (the diagonal wall above has two, so checking that both were walls,
    not either, let every test pass)."""
    occ = np.ones((6, 6), bool)
    occ[1:-1, 1:-1] = False
    if wall is not None:
        occ[wall] = True
    grid = GridMap(occ, (2, 2), name="room")
    world = engine.make_world(grid, EpisodeConfig(n_robots=1, coverage_done=1.0, sensor=SensorConfig(range=1.0, n_rays=8)))
    st = engine.reset(world, np.array([[2, 2]]))
    empty = Candidates(np.zeros((0, 2), np.int32), np.zeros(0, np.int32), np.zeros(0, bool), np.zeros(0, np.int32))
    path = np.array([[2, 2], [3, 3]], np.int32)  # as a plan through unknown cells may run
    st = engine.step(engine.commit(st, Decision(0, path[-1], path, empty, np.zeros(0), -1)), world)
    assert st.pos[0].tolist() == ([2, 2] if wall is not None else [3, 3])
    assert bool(st.blocked[0]) is (wall is not None)


def test_unreachable_external_goal_idles_the_leader() -> None:
    grid, _ = grid_map(THREE_ROOMS)
    cfg = EpisodeConfig(n_robots=1, sensor=SensorConfig(range=3.0, n_rays=120))
    world = engine.make_world(grid, cfg)
    st = engine.reset(world, grid.start_cells(1))
    st = engine.set_external_goal(st, world, (0, 0))  # a wall cell the leader has seen
    assert st.beliefs[0][0, 0] == OCCUPIED
    got: list[Decision] = []
    st = decide_due(st, world, {}, robot_rngs(0, 1), lambda _s, d: got.append(d))
    assert len(got) == 1 and got[0].idle and got[0].reason == "external goal unreachable"
    assert (got[0].path == st.pos[0]).all() and len(got[0].path) == cfg.idle_wait + 1


def test_an_external_goal_on_the_leaders_own_cell_is_reached() -> None:
    """A human's goal on the cell the leader stands on is reached (an idle decision that
    says so), not unreachable: the leader's own cell is on its distance field (0)."""
    from worldsim.decision import Knowledge
    from worldsim.prediction import TeamView

    belief = np.full((5, 5), FREE, np.uint8)
    pos = np.array([[2, 2]], np.int32)
    view = TeamView(pos, (pos.copy(),), np.zeros(1, np.int32), np.ones(1, bool))
    d = decide(Knowledge(0, 0, 0, belief, view, external_goal=(2, 2)), EpisodeConfig(n_robots=1), None,
               np.random.default_rng(0))
    assert d.idle and d.reason == "external goal reached", d.reason


def _goto(st, world, goal, rngs, got):
    """Give the leader ``goal`` and run until the goal ends (reached, or as near as it can)."""
    st = engine.set_external_goal(st, world, goal)
    while st.external_goal is not None:
        assert not st.done, f"the episode ended first ({st.done_reason})"
        st = decide_due(st, world, {}, rngs, lambda _s, d: got.append(d))
        st = engine.step(st, world)
    return st


def test_a_wall_goal_unseen_at_first_takes_the_leader_up_to_the_wall() -> None:
    grid, _ = grid_map(THREE_ROOMS)
    cfg = EpisodeConfig(n_robots=1, max_ticks=200, coverage_done=1.0, sensor=SensorConfig(range=3.0, n_rays=120))
    world = engine.make_world(grid, cfg)
    got: list[Decision] = []
    st = _goto(engine.reset(world, grid.start_cells(1)), world, (0, 10), robot_rngs(0, 1), got)
    assert tuple(int(v) for v in st.pos[0]) == (1, 10)  # the free cell next to it
    assert got[-1].idle and got[-1].reason == "external goal unreachable"


def test_a_goal_given_while_the_leaders_answer_is_late_waits_for_its_plan() -> None:
    """Realtime: a leader whose answer is late stands still, due, with its last plan's path and
    idle flag. A goto that came as the idle wait of an unreachable goal ended was dropped at the
    next tick, as if the leader had tried it and got no nearer (the world said so), before the
    leader had planned for it at all; it now stays until the leader has, and is reached."""
    grid, _ = grid_map(THREE_ROOMS)
    cfg = EpisodeConfig(n_robots=1, max_ticks=300, coverage_done=1.0, sensor=SensorConfig(range=3.0, n_rays=120))
    world = engine.make_world(grid, cfg)
    rngs = robot_rngs(0, 1)
    st = engine.set_external_goal(engine.reset(world, grid.start_cells(1)), world, (0, 0))  # a wall it has seen
    st = decide_due(st, world, {}, rngs)
    assert st.idle[0]
    while st.external_goal is not None:  # no answer comes during the idle wait
        st = engine.step(st, world)
    assert st.due[0] and st.idle[0]
    goal = (7, 18)  # in the far room, free and reachable
    st = engine.set_external_goal(st, world, goal)
    st = engine.step(st, world)  # a tick before the leader's answer
    assert st.external_goal == goal
    got: list[Decision] = []
    st = _goto(st, world, goal, rngs, got)
    assert tuple(int(v) for v in st.pos[0]) == goal and not got[0].idle


@pytest.mark.parametrize("seed", range(3))
def test_a_goal_it_cannot_reach_takes_the_leader_as_near_to_it_as_it_can(seed: int) -> None:
    """`swarm leader goto` on a wall says the leader stops as near to it as it can: it used to
    idle where it stood once its map showed the goal out of reach, then explore away from it.
    A wall it has seen, far from it: it ends on the cell of its map nearest to the goal."""
    from worldsim.decision import nearest_reachable
    from worldsim.grid import distance_field

    grid = make_map("office", size=60, seed=seed)
    cfg = EpisodeConfig(n_robots=1, max_ticks=2000, coverage_done=1.0, sensor=SensorConfig(range=5.0, n_rays=180))
    world = engine.make_world(grid, cfg)
    st = engine.reset(world, grid.start_cells(1))
    rngs = robot_rngs(seed, 1)
    for _ in range(25):  # explore a little first
        st = engine.step(decide_due(st, world, {}, rngs), world)
    seen = np.argwhere(st.beliefs[0] == OCCUPIED)
    inner = seen[(seen > 0).all(axis=1) & (seen < 59).all(axis=1)]  # not the map's border
    far = inner[np.argmax(np.abs(inner - st.pos[0]).sum(axis=1))]
    goal = (int(far[0]), int(far[1]))
    got: list[Decision] = []
    st = _goto(st, world, goal, rngs, got)
    assert got[0].reason == "external: as near as it can", got[0].reason
    assert got[-1].idle and got[-1].reason == "external goal unreachable"
    pos = tuple(int(v) for v in st.pos[0])
    passable = st.beliefs[0] != OCCUPIED
    passable[pos] = True
    assert pos == nearest_reachable(distance_field(passable, np.array([pos], np.int32), -1), goal)
    assert (pos[0] - goal[0]) ** 2 + (pos[1] - goal[1]) ** 2 <= 2, (pos, goal)  # next to the wall cell


@pytest.mark.parametrize("seed", range(6))
def test_nearest_reachable_is_the_plain_search(seed: int) -> None:
    from worldsim.decision import nearest_reachable

    rng = np.random.default_rng(seed)
    dist = np.where(rng.random((9, 11)) < 0.5, rng.integers(0, 30, (9, 11)), -1)
    dist[rng.integers(9), rng.integers(11)] = 0
    goal = (int(rng.integers(-2, 11)), int(rng.integers(-2, 13)))  # off the map too
    best = None
    for r in range(9):
        for c in range(11):
            if dist[r, c] >= 0:
                key = ((r - goal[0]) ** 2 + (c - goal[1]) ** 2, dist[r, c], r, c)
                best = key if best is None or key < best else best
    assert nearest_reachable(dist, goal) == best[2:]


class _Never:
    """A decider that admits no candidate, so the follower idles."""

    name = "never"

    def scores(self, ctx) -> np.ndarray:
        return np.full(len(ctx.cands), -np.inf)


def test_idle_robot_decides_again_after_idle_wait() -> None:
    cfg = EpisodeConfig(
        n_robots=2,
        max_ticks=20,
        sensor=SensorConfig(range=4.0, n_rays=120),
        comm=CommConfig(rho=50.0),
        idle_wait=3,
    )
    got: list[tuple[int, bool]] = []
    run_episode(
        open_room(30, 30),
        cfg,
        {1: _Never()},
        seed=0,
        on_decision=lambda s, d: got.append((s.tick, d.robot, d.idle)) if d.robot else None,
    )
    assert got[0] == (0, 1, True)
    assert [t for t, _, _ in got][:3] == [0, 3, 6]


def test_idle_decision_is_recorded() -> None:
    # the part of the idle contract that holds today: the decision itself
    cfg = EpisodeConfig(
        n_robots=2,
        max_ticks=5,
        sensor=SensorConfig(range=4.0, n_rays=120),
        comm=CommConfig(rho=50.0),
        goals=GoalConfig(n_regular=4),
    )
    world = engine.make_world(open_room(30, 30), cfg)
    st = engine.reset(world, open_room(30, 30).start_cells(2))
    st = decide_due(st, world, {1: _Never()}, robot_rngs(0, 2))
    assert st.idle.tolist() == [False, True] and not st.due.any()
    assert (st.paths[1] == st.pos[1]).all() and len(st.paths[1]) == cfg.idle_wait + 1


def test_start_cells_off_the_map_on_a_wall_or_miscounted_are_one_line_errors() -> None:
    """engine.reset took (99, 99) on a 15x15 map, (-1, -1) (numpy's far corner, a wall) and a
    wall cell without a word, and a wrong count as numpy's 'cannot reshape'."""
    from worldsim.errors import InputError

    world = engine.make_world(open_room(), EpisodeConfig(n_robots=2))
    for starts, says in (
        ([(7, 7), (99, 99)], r"robot 1's start cell \(99, 99\) is off the 15x15 map"),
        ([(-1, -1), (7, 7)], r"robot 0's start cell \(-1, -1\) is off the 15x15 map"),
        ([(7, 7), (0, 3)], r"robot 1's start cell \(0, 3\) is a wall"),
        ([(7, 7)], r"start_cells must be 2 integer \(row, col\) cells, shape \(2, 2\)"),
        ([(7.0, 7.0), (7.0, 8.0)], r"start_cells must be 2 integer"),
    ):
        with pytest.raises(InputError, match=says):
            engine.reset(world, np.array(starts))
    assert engine.reset(world, np.array([(7, 7), (7, 8)])).pos.tolist() == [[7, 7], [7, 8]]


def test_what_is_no_decider_is_named_before_the_episode_runs() -> None:
    """A decider with no name ran its whole episode, then failed on the name; a spec string
    failed at the first decision with "'str' object has no attribute 'scores'"; a follower left
    out of the mapping was "a follower needs a Decider", naming none."""
    grid, cfg = open_room(), EpisodeConfig(n_robots=3, max_ticks=50)
    calls = []

    class Nameless:
        def scores(self, ctx):
            calls.append(ctx.robot)
            return np.zeros(len(ctx.cands))

    with pytest.raises(TypeError, match=r"robot 1's decider .* is not a Decider"):
        run_episode(grid, cfg, Nameless(), seed=0)
    assert calls == []  # refused before any decision
    with pytest.raises(TypeError, match="resolve_decider"):
        run_episode(grid, cfg, "greedy-conn", seed=0)
    with pytest.raises(ValueError, match="robot 2 is a follower and needs a Decider"):
        run_episode(grid, cfg, {1: make_decider("nearest")}, seed=0)


@pytest.mark.parametrize("seed", range(12))
def test_team_gain_against_a_cell_by_cell_count(seed: int) -> None:
    """``team_gain`` (unique int64 keys, ``np.add.at``) against the obvious loop: each cell
    unknown before and known after goes to the robots that saw it, 1/m each for m of them;
    a robot that saw a cell twice counts once, and cells not fresh give nothing."""
    from worldsim.metrics import team_gain

    rng = np.random.default_rng(seed)
    n, h, w = int(rng.integers(1, 6)), int(rng.integers(2, 12)), int(rng.integers(2, 12))
    prev = rng.integers(0, 3, (h, w)).astype(np.uint8)
    team = np.where(rng.random((h, w)) < 0.7, np.maximum(prev, 1), prev).astype(np.uint8)
    m = int(rng.integers(0, 40))
    new_cells = np.stack([rng.integers(0, n, m), rng.integers(0, h, m), rng.integers(0, w, m),
                          rng.integers(1, 3, m)], 1).astype(np.int32).reshape(-1, 4)
    seen: dict[tuple[int, int], set[int]] = {}
    for r, y, x, _ in new_cells.tolist():
        if prev[y, x] == 0 and team[y, x] != 0:
            seen.setdefault((y, x), set()).add(r)
    want = np.zeros(n)
    for robots in seen.values():
        for r in robots:
            want[r] += 1.0 / len(robots)
    got = team_gain(prev, team, new_cells, n)
    assert got.shape == (n,) and np.allclose(got, want, rtol=0, atol=1e-12), (got, want)


# --- incremental state against a from-scratch computation -----------------------------


@pytest.mark.parametrize("seed", range(3))
def test_the_team_map_and_shared_beliefs_kept_tick_by_tick_are_the_from_scratch_ones(seed: int) -> None:
    """The team map is written cell by cell by the scan kernel as robots see new cells, the
    beliefs merged in the share phase, and coverage counted from the team map: on every tick
    of an episode (a robot killed on the way and revived with an empty memory), the team map
    is the union of everything every belief has held so far, every known cell is the truth,
    robots of one component hold one belief, and the coverage curve is the plain count."""
    grid = make_map("random", size=30, seed=seed)
    cfg = replace(SMALL, n_robots=4, max_ticks=90)
    world = engine.make_world(grid, cfg)
    st = engine.reset(world, grid.start_cells(cfg.n_robots))
    deciders = {i: make_decider("greedy-conn") for i in range(1, cfg.n_robots)}
    rngs = robot_rngs(seed, cfg.n_robots)
    truth = np.where(world.occupied, OCCUPIED, FREE).astype(np.uint8)
    ever = np.zeros_like(st.team)
    grew = 0
    for t in range(cfg.max_ticks):
        if t == 20:
            st = engine.kill(st, world, 2)
        if t == 50:
            st = engine.revive(st, world, 2, grid.start_cells(cfg.n_robots))
            assert st.beliefs[2].any() or not st.connected  # refilled by the share, unless it is cut off
        before = st.team.copy()
        np.maximum(ever, np.maximum.reduce(st.beliefs, axis=0), out=ever)
        np.testing.assert_array_equal(st.team, ever, err_msg=f"tick {st.tick}")
        known = st.beliefs != UNKNOWN
        assert (st.beliefs[known] == np.broadcast_to(truth, st.beliefs.shape)[known]).all()
        for label in set(st.comp.tolist()) - {-1}:
            members = np.flatnonzero(st.comp == label)
            assert (st.beliefs[members] == st.beliefs[members[0]]).all(), f"tick {st.tick}: component {members}"
        want = np.count_nonzero((st.team == FREE) & world.reachable) / world.n_reachable
        assert st.coverage[st.tick] == np.float32(want)
        if st.done:
            break
        st = engine.step(decide_due(st, world, deciders, rngs), world)
        grew += int((st.team != before).any())
    assert grew > 5 and st.tick > 50, "the episode explored: the checks saw the team map grow"
    np.maximum(ever, np.maximum.reduce(st.beliefs, axis=0), out=ever)
    np.testing.assert_array_equal(st.team, ever)


def _no_reachable_frontier_ref(team: np.ndarray, pos: np.ndarray) -> bool:
    """The obvious cell-by-cell test: no frontier cell has a 4-neighbour that one of the
    robots at ``pos`` reaches through known-free cells (king moves, no corner cutting)."""
    from collections import deque

    from worldsim.goals import frontier_mask

    h, w = team.shape
    seen = [[False] * w for _ in range(h)]
    queue = deque()
    for r, c in pos.tolist():
        if team[r, c] == FREE and not seen[r][c]:
            seen[r][c] = True
            queue.append((r, c))
    while queue:
        r, c = queue.popleft()
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                y, x = r + dr, c + dc
                if not (0 <= y < h and 0 <= x < w) or seen[y][x] or team[y, x] != FREE:
                    continue
                if dr and dc and not (team[r + dr, c] == FREE and team[r, c + dc] == FREE):
                    continue
                seen[y][x] = True
                queue.append((y, x))
    fm = frontier_mask(team)
    return not any(fm[r, c] and any(0 <= r + dr < h and 0 <= c + dc < w and seen[r + dr][c + dc]
                                    for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)))
                   for r in range(h) for c in range(w))


def test_no_reachable_frontier_is_the_plain_search() -> None:
    """``no_reachable_frontier`` (the frontier next to the reachable space by four shifted
    ORs) against the plain search, on random team maps from 3 x 3 cells (frontiers on the
    map's edges), with blobs of unknown or a few unknown cells (a frontier reached from one
    side only: dropping any one of the four shifts fails here), a dead robot or none; both
    answers occur."""
    answers = []
    for seed in range(200):
        rng = np.random.default_rng(seed)
        h, w = (int(v) for v in rng.integers(3, 16, size=2))
        world = engine.make_world(GridMap(np.zeros((h, w), bool), (0, 0), name="blank"), replace(SMALL, n_robots=2))
        st = engine.reset(world, np.array([[0, 0], [h - 1, w - 1]]))
        st.team[:] = rng.choice([FREE, OCCUPIED], size=(h, w), p=[0.6, 0.4])
        if seed % 2:  # unknown blobs
            st.team[rng.random((h, w)) < 0.15] = UNKNOWN
        else:  # a few unknown cells: a frontier reached from one side only, often
            st.team[rng.integers(0, h, 3), rng.integers(0, w, 3)] = UNKNOWN
        st.pos[:] = np.stack([rng.integers(0, h, 2), rng.integers(0, w, 2)], axis=1)
        st.alive[:] = [True, bool(seed % 3)]
        got = engine.no_reachable_frontier(st, world)
        assert got is _no_reachable_frontier_ref(st.team, st.pos[st.alive]), f"seed {seed}"
        answers.append(got)
    assert set(answers) == {True, False}

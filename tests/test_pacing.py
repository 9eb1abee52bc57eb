"""The motion guard (``pacing``) and the shield together keep a connected team connected:
the paced leader waits rather than split the team and re-decides when the team cannot
follow; ``all`` lets moves through in passes; ``leader`` looks ahead along the followers'
plans, and the shield plans against a parked leader or stays."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from worldsim import engine
from worldsim.baselines import make_decider
from worldsim.comm import adjacency, is_connected
from worldsim.config import CommConfig, EpisodeConfig, SensorConfig
from worldsim.decision import ALONG_HORIZON, LEADER_REPLAN, DecisionContext, decide
from worldsim.engine import PACING_MAX_WAIT
from worldsim.maps import GridMap, make_map
from worldsim.runner import run_episode

pytestmark = pytest.mark.timeout(120)


class _Never:
    """A follower that admits no candidate: it stays where it is (idle decisions)."""

    name = "never"

    def scores(self, ctx) -> np.ndarray:
        return np.full(len(ctx.cands), -np.inf)


def corridor(length: int = 60) -> GridMap:
    occ = np.ones((3, length), bool)
    occ[1, 1:-1] = False
    return GridMap(occ, (1, 2), name="corridor")


@pytest.mark.parametrize("pacing", ["leader", "all"])
def test_leader_waits_for_a_follower_that_stays_and_replans(pacing: str) -> None:
    # the only frontier is down the corridor, beyond rho of a follower that never moves: the
    # leader goes as far as the link allows and waits there; every LEADER_REPLAN ticks it
    # re-decides and finds no goal the team can follow (with the stall rule off: with it on,
    # the next test)
    cfg = EpisodeConfig(
        n_robots=2, max_ticks=3 * LEADER_REPLAN + 20, pacing=pacing,
        sensor=SensorConfig(range=3.0, n_rays=120), comm=CommConfig(rho=6.0), stall_wait=0,
    )
    seen: list[tuple[int, str, int]] = []
    res = run_episode(
        corridor(), cfg, {1: _Never()}, seed=0, record=True,
        on_decision=lambda s, d: seen.append((s.tick, d.reason, int(s.held[0]))) if d.robot == 0 else None,
    )
    assert res.metrics.comm_ratio == 1.0
    gaps = [float(np.linalg.norm(p[0] - p[1])) for p in res.trajectory.pos]
    assert max(gaps) <= 6.0
    assert max(gaps) >= 5.0, "the leader went as far as the link allows"
    # it waits LEADER_REPLAN ticks, finds nothing the team can follow and stays put (idle),
    # then takes its nearest frontier again: two rounds of that fit in the episode
    replans = [(r, h) for _, r, h in seen if h >= LEADER_REPLAN]
    assert len(replans) >= 2
    assert all(r == "team cannot follow" and h == LEADER_REPLAN for r, h in replans)
    assert res.metrics.done_reason == "tick cap"


@pytest.mark.parametrize("pacing", ["leader", "all"])
def test_the_stall_rule_lets_a_leader_go_that_its_team_never_follows(pacing: str) -> None:
    """The corridor above with the stall rule on: the follower never comes along (under
    'leader' nothing holds it; under 'all' it stays, as a shielded follower with no candidate
    does, so the guard never holds it either); once the team map has stood still stall_wait
    ticks and the leader as long, the leader goes on at the end of a round held, rather than
    re-decide, stay and be held again until the tick cap (a maze's team of the default policy
    did that for 1000 ticks at 71 % coverage under 'leader'; under 'all' the leader's held
    count, which that stay ends, never reached stall_wait: `swarm sim --robots 3 --map std
    --seed 93 --decider shield:nearest --comm-model los` stood at 28 % from tick 800 to the cap)."""
    cfg = EpisodeConfig(
        n_robots=2, max_ticks=3 * LEADER_REPLAN + 20, pacing=pacing,
        sensor=SensorConfig(range=3.0, n_rays=120), comm=CommConfig(rho=6.0),
    )
    forced: list[tuple[int, int, int, bool]] = []
    real = engine._guard

    def spy(st, world, nxt):
        held_before, still = int(st.held[0]), st.leader_still
        got = real(st, world, nxt)
        if st.forced:
            t = min(st.tick, len(st.coverage) - 1)
            flat = bool(st.coverage[t] == st.coverage[t - cfg.stall_wait])
            forced.append((held_before, still, st.tick, flat))
            # the leader stood (its held count ends each time it re-decides), under either pacing
            assert st.forced == (world.leader,) and (st.forced_stood or pacing == "leader")
            assert engine.forced_why(st, world) == engine.stall_rule(cfg.stall_wait, pacing, "leader")
            assert "stood 60 ticks" in engine.forced_why(st, world)
        return got

    import unittest.mock

    with unittest.mock.patch.object(engine, "_guard", spy):
        res = run_episode(corridor(), cfg, {1: _Never()}, seed=0, record=True)
    assert res.state.n_stall_forced == res.state.n_forced == len(forced) >= 1
    held_before, still, tick, flat = forced[0]
    assert held_before == LEADER_REPLAN - 1 and still >= cfg.stall_wait and flat
    assert res.metrics.disconnections >= 1 and res.metrics.comm_ratio < 1.0
    gaps = [float(np.linalg.norm(p[0] - p[1])) for p in res.trajectory.pos]
    assert max(gaps[: tick]) <= 6.0 < max(gaps[tick:]), "the leader went on past the link"


def _state(cfg: EpisodeConfig, cells: list[tuple[int, int]], plans: list[list[tuple[int, int]]]):
    occ = np.ones((30, 30), bool)
    occ[1:-1, 1:-1] = False
    world = engine.make_world(GridMap(occ, cells[0], name="room"), cfg)
    st = engine.reset(world, np.array(cells, np.int32))
    st.paths = [np.array(p, np.int32) for p in plans]
    st.path_idx = np.zeros(len(cells), np.int32)
    st.heard_path = [[st.paths[j] for j in range(len(cells))] for _ in cells]
    st.due[:] = False
    assert st.connected
    return world, st


def test_all_guard_lets_a_move_through_once_another_makes_room() -> None:
    # rho 5, robots 0 (10,10), 1 (10,15), 2 (14,12), 3 (5,10). Robot 1's step to (10,16)
    # splits it off until robot 2 steps to (14,13); robot 3's step to (4,10) splits it off
    cfg = EpisodeConfig(n_robots=4, pacing="all", comm=CommConfig(rho=5.0))
    cells = [(10, 10), (10, 15), (14, 12), (5, 10)]
    plans = [[(10, 10)], [(10, 15), (10, 16)], [(14, 12), (14, 13)], [(5, 10), (4, 10)]]
    world, st = _state(cfg, cells, plans)
    nxt = engine._next_cells(st)
    held = engine._guard(st, world, nxt)
    assert held.tolist() == [False, False, False, True]
    moved = nxt.copy()
    moved[held] = st.pos[held]
    assert is_connected(adjacency(moved, cfg.comm), np.ones(4, bool))


def test_all_guard_breaks_a_deadlock_after_pacing_max_wait_ticks() -> None:
    # rho 5: the leader walks west, the follower east; either step splits the pair, so both
    # wait; once neither has moved for PACING_MAX_WAIT ticks, the leader (first in line) goes
    cfg = EpisodeConfig(n_robots=2, pacing="all", comm=CommConfig(rho=5.0))
    world, st = _state(cfg, [(10, 10), (10, 15)], [[(10, 10), (10, 9)], [(10, 15), (10, 16)]])
    nxt = engine._next_cells(st)
    w = PACING_MAX_WAIT
    for waited, want in (([0, 0], [True, True]), ([w - 1, w], [True, True]), ([w, w], [False, True])):
        st.held = np.array(waited, np.int32)
        st.forced = ()
        assert engine._guard(st, world, nxt).tolist() == want, waited
        assert st.forced == ((0,) if waited == [w, w] else ()), waited  # the rule names whom it lets go


W = PACING_MAX_WAIT


@pytest.mark.parametrize(("stall_wait", "held", "grown", "forced"), [
    (W, [W, W], False, (0,)),  # the first in line
    (W, [W - 1, W], False, (1,)),  # the first in line of those held stall_wait ticks
    (W, [W, W - 1], False, (0,)),
    (W, [W - 1, W - 1], False, ()),  # none held long enough
    (W, [W, W], True, ()),  # the team map grew
    (0, [500, 500], False, ()),  # the rule is off
])
def test_all_guard_breaks_a_stall_the_deadlock_rule_does_not_see(stall_wait, held, grown, forced) -> None:
    # rho 5: the leader (10,10) walks west, follower 1 (10,15) east, and either step splits
    # the pair, so both wait; follower 2 (6,10) steps to (6,9), linked to the leader only,
    # so someone moves every tick and the deadlock rule never fires. Once the team map has not
    # grown in stall_wait ticks, the first of the two held as long goes (a follower that
    # keeps being held a few ticks, moving a step and held again must not keep the rule off:
    # on maze 1 that stalled the default policy's team 1500 ticks)
    cfg = EpisodeConfig(n_robots=3, pacing="all", comm=CommConfig(rho=5.0), stall_wait=stall_wait)
    plans = [[(10, 10), (10, 9)], [(10, 15), (10, 16)], [(6, 10), (6, 9)]]
    world, st = _state(cfg, [(10, 10), (10, 15), (6, 10)], plans)
    nxt = engine._next_cells(st)
    st.tick = 2 * PACING_MAX_WAIT
    st.coverage[: st.tick + 1] = 0.25
    if grown:
        st.coverage[st.tick] = 0.26
    st.held = np.array([*held, 0], np.int32)
    got = engine._guard(st, world, nxt)
    assert st.forced == forced
    assert got.tolist() == [0 not in forced, 1 not in forced, False]
    assert st.forced_rule == ("stall" if forced else "")
    assert engine.forced_why(st, world) == (engine.stall_rule(stall_wait) if forced else "")


@pytest.mark.timeout(300)
def test_the_stall_rule_ends_a_livelock_in_a_maze() -> None:
    """Maze 1 of the paper's set (greedy-conn, seed 1000): from about tick 580 the map stops
    growing for good, the team whole and no move forced: followers are held, re-decide, and
    are held again, so the deadlock rule never fires. The stall rule lets one of them go, and
    the team explores on. (Found under the paper's reconnect rule. Maze 6, seed 6000 was the
    scene until the gains were made exact: its livelock came from OpenCV's rounding noise.)"""
    grid = make_map("maze", seed=1, size=100)
    ticks = 1300

    def run(stall_wait: int):
        cfg = EpisodeConfig(n_robots=5, max_ticks=ticks, stall_wait=stall_wait, reconnect="straight")
        return run_episode(grid, cfg, make_decider("greedy-conn"), seed=1000)

    stuck, freed = run(0), run(PACING_MAX_WAIT)
    assert stuck.state.n_forced == 0 and stuck.metrics.comm_ratio == 1.0
    assert stuck.state.held.max() > 0, stuck.state.held  # followers held at the end
    assert stuck.state.coverage[ticks] == stuck.state.coverage[ticks - 600] < 0.6
    assert freed.state.n_stall_forced >= 1
    assert freed.metrics.coverage > stuck.state.coverage[ticks] + 0.2  # (it ends explored, before the cap)


def test_leader_guard_looks_ahead_along_the_followers_plans() -> None:
    # rho 5: the follower walks away, (10,13) (10,14) (10,15). The leader's step to (10,9)
    # keeps the next tick connected (4 cells) but not the one after it (6): held. Its step to
    # (10,11) keeps the whole plan in range: let go.
    cfg = EpisodeConfig(n_robots=2, pacing="leader", comm=CommConfig(rho=5.0))
    away = [(10, 12), (10, 13), (10, 14), (10, 15)]
    for step, want_held in (((10, 9), True), ((10, 11), False)):
        world, st = _state(cfg, [(10, 10), (10, 12)], [[(10, 10), step], away])
        nxt = engine._next_cells(st)
        assert is_connected(adjacency(nxt, cfg.comm), np.ones(2, bool))  # the next tick is fine
        assert engine._guard(st, world, nxt).tolist() == [want_held, False]


def _follower_context(pacing: str) -> DecisionContext:
    cfg = EpisodeConfig(n_robots=2, pacing=pacing, sensor=SensorConfig(range=4.0, n_rays=120),
                        comm=CommConfig(rho=6.0))
    world, st = _state(cfg, [(10, 10), (10, 14)], [[(10, 10), (10, 9), (10, 8), (10, 7)], [(10, 14)]])
    st.due[1] = True
    return _context_of(engine.knowledge(st, world, 1), cfg)


def _context_of(kn, cfg: EpisodeConfig) -> DecisionContext:
    """The context greedy-conn scores when it decides on ``kn``."""
    box: list[DecisionContext] = []

    class Spy:
        name = "spy"

        def scores(self, ctx):
            box.append(ctx)
            return make_decider("greedy-conn").scores(ctx)

    decide(kn, cfg, Spy(), np.random.default_rng(0))
    return box[0]


def test_shield_plans_against_a_parked_leader_under_leader_pacing() -> None:
    lead = _follower_context("leader")
    free = _follower_context("all")
    assert len(lead.guarded_view.paths[0]) == 1 and (lead.guarded_view.paths[0][0] == (10, 10)).all()
    assert len(free.guarded_view.paths[0]) == 4
    # the leader's walk west makes the far-east candidates unsafe in the prediction of 'all'
    # but not with the leader parked; staying is safe with the leader parked
    assert lead.hold_connected_along
    assert lead.team_connected_along.sum() >= free.team_connected_along.sum()
    assert not free.hold_connected_along


def _held_context(held: int, held_parked: int) -> DecisionContext:
    """Follower 1 between the leader (walking west) and follower 2 (walking east), held
    ``held`` ticks by the guard when it decides."""
    cfg = EpisodeConfig(n_robots=3, pacing="all", sensor=SensorConfig(range=4.0, n_rays=120),
                        comm=CommConfig(rho=6.0), held_parked=held_parked)
    world, st = _state(cfg, [(10, 10), (10, 13), (10, 16)],
                       [[(10, 10), (10, 9), (10, 8)], [(10, 13)], [(10, 16), (10, 17), (10, 18), (10, 19)]])
    st.due[1] = True
    st.held[1] = held
    return _context_of(engine.knowledge(st, world, 1), cfg)


@pytest.mark.parametrize(("held", "held_parked", "parked"), [(5, 6, False), (6, 6, True), (40, 6, True), (40, 0, False)])
def test_a_follower_held_long_plans_against_every_other_robot_parked(held: int, held_parked: int, parked: bool) -> None:
    ctx = _held_context(held, held_parked)
    assert ctx.parked == parked
    view = ctx._view(parked=ctx.parked)
    assert [len(p) for p in view.paths] == ([1, 1, 1] if parked else [3, 1, 4])
    assert [len(p) for p in ctx.guarded_view.paths] == [3, 1, 4]  # the plans, for the fallback
    if parked:  # each where it stands
        assert [tuple(p[0]) for p in view.paths] == [(10, 10), (10, 13), (10, 16)]
        assert (ctx.team_connected_along == ctx.parked_along).all()
        # the on-the-way check runs on that view: trusting the plans, the leader and robot 2
        # walk apart and every candidate that takes robot 1 from between them splits the
        # team; with both parked, the candidates near it keep it
        free = _held_context(held, 0)
        assert free.team_connected_along.sum() == 0 < ctx.team_connected_along.sum()


def test_planning_against_parked_robots_ends_a_deadlock_that_split_the_team() -> None:
    """Test map 12 with greedy-conn: the team stretched into a chain, each link's plan moving
    away from the next, all held until the deadlock rule let robot 1 go and split the team.
    Held followers that plan against the others parked find moves the guard lets through."""
    from swarm.commands.eval import _episodes

    grid = list(_episodes("test", 13, 100))[12][0]
    cfg = EpisodeConfig(n_robots=5, reconnect="straight")  # (the scene was found under the paper's rule)
    trusting = run_episode(grid, replace(cfg, held_parked=0), make_decider("greedy-conn"), seed=12000)
    assert trusting.state.n_forced == 1 and trusting.metrics.disconnections == 1
    assert trusting.metrics.comm_ratio < 1
    parked = run_episode(grid, cfg, make_decider("greedy-conn"), seed=12000)
    assert parked.state.n_forced == 0 and parked.metrics.comm_ratio == 1.0
    assert parked.metrics.done_reason == "explored"


def test_a_held_follower_with_no_parked_move_keeps_its_plan_rather_than_stall() -> None:
    """Test map 4, 3 robots: no candidate keeps the team with the others parked. Had the
    held followers stayed put (idle), their held counts would reset, the deadlock rule would
    never fire, and the team would go round that loop until the tick cap (52.9 % explored,
    as the first version of held_parked did); they check the others' plans instead, as with 0."""
    from swarm.commands.eval import _episodes

    grid = list(_episodes("test", 5, 100))[4][0]
    res = run_episode(grid, EpisodeConfig(n_robots=3), make_decider("greedy-conn"), seed=4001)
    assert res.metrics.done_reason == "explored", (res.metrics.ticks, res.metrics.coverage)


@pytest.mark.parametrize("pacing", ["leader", "all"])
@pytest.mark.parametrize("spec", ["greedy-conn", "shield:nearest"])
def test_shielded_team_stays_connected_on_generated_maps(pacing: str, spec: str) -> None:
    # under 'leader' this holds by construction; under 'all' only a deadlock would split the
    # team, and none happens on these maps
    from swarm.commands.eval import _episodes

    cfg = EpisodeConfig(n_robots=5, pacing=pacing, max_ticks=1500)
    for k, (grid, _) in enumerate(_episodes("test", 3, 100)):
        res = run_episode(grid, cfg, make_decider(spec), seed=k * 1000)
        assert res.metrics.comm_ratio == 1.0, (k, res.metrics.comm_ratio)
        assert res.state.n_forced == 0, k
        assert res.metrics.done_reason == "explored", (k, res.metrics.done_reason)


@pytest.mark.parametrize(("spec", "seed"), [("nearest", 0), ("hungarian", 1), ("nearest", 4)])
def test_under_all_pacing_only_the_deadlock_rule_splits_a_team(spec: str, seed: int) -> None:
    """Unshielded deciders lock themselves now and then; each split of these episodes is a
    move the deadlock rule let through, none comes any other way."""
    res = run_episode(make_map("std", seed=seed), EpisodeConfig(n_robots=5, pacing="all"), make_decider(spec), seed=seed)
    assert res.state.n_forced >= 1
    assert res.metrics.disconnections == res.state.n_forced


def test_a_robot_process_decides_on_the_held_count_the_world_sends() -> None:
    # the held count travels in DecideReq: a robot's Knowledge carries it, its digest covers
    # it, and the leader's decision depends on it
    from swarm.messages import decode, encode
    from swarm.protocol import DecideReq
    from worldsim.engine import knowledge_digest
    from worldsim.memory import RobotMemory

    req = decode(encode(DecideReq(tick=5, robot=0, seq=1, rx_seq=0, goal_row=-1, goal_col=-1, held=LEADER_REPLAN)))
    assert req.held == LEADER_REPLAN
    cfg = EpisodeConfig(n_robots=2, pacing="all", sensor=SensorConfig(range=3.0, n_rays=120), comm=CommConfig(rho=6.0))
    grid = corridor()
    world = engine.make_world(grid, cfg)
    st = engine.reset(world, np.array([(1, 8), (1, 3)], np.int32))  # the follower 5 cells behind
    mem = RobotMemory(0, 2, 0, st.beliefs[0].shape, st.pos)
    mem.belief[:] = st.beliefs[0]
    mem.tick = 0
    fresh, paced = mem.knowledge(0), mem.knowledge(0, None, req.held)
    assert paced.held == LEADER_REPLAN and fresh.held == 0
    assert knowledge_digest(fresh) != knowledge_digest(paced)
    rng = np.random.default_rng(0)
    assert decide(fresh, cfg, None, rng).reason == "arrived"  # the nearest frontier, ahead
    assert decide(paced, cfg, None, rng).reason == "team cannot follow"


def test_a_late_answer_keeps_the_held_count_so_a_realtime_deadlock_still_breaks() -> None:
    """Realtime: a robot held held_replan ticks re-decides, and stands (due) until its late
    answer comes. Both robots here keep re-deciding the goal the guard holds them from. The
    count of ticks held must survive those waits, or it never reaches PACING_MAX_WAIT and
    the deadlock rule never lets anyone go: the team would wait for ever."""
    occ = np.ones((5, 80), bool)
    occ[1:4, 1:79] = False
    cfg = EpisodeConfig(n_robots=2, pacing="all", comm=CommConfig(rho=5.0), sensor=SensorConfig(range=2.0, n_rays=60),
                        max_ticks=10_000)
    cells = [(2, 38), (2, 43)]
    world = engine.make_world(GridMap(occ, cells[0], name="hall"), cfg)
    st = engine.reset(world, np.array(cells, np.int32))
    start = st.pos.copy()
    late = [0, 0]
    for _ in range(PACING_MAX_WAIT + 4 * cfg.held_replan):
        for i, step in ((0, -1), (1, 1)):  # the leader heads west, the follower east
            if st.due[i]:
                late[i] += 1
                if late[i] > 1:  # answered a tick late: the same way again
                    r, c = (int(v) for v in st.pos[i])
                    st.paths[i] = np.array([(r, c + k * step) for k in range(4)], np.int32)
                    st.path_idx[i] = 0
                    st.due[i] = False
                    late[i] = 0
        st = engine.step(st, world)
        assert not st.done
        if (st.pos != start).any():
            break
    assert (st.pos != start).any(), "the deadlock never broke"
    assert st.tick >= PACING_MAX_WAIT  # either first step splits the pair: only the rule lets one go
    assert not st.connected and st.forced == (0,) and st.n_forced == 1  # the leader, first in line
    assert engine.step(st, world).forced == ()  # it names the last tick's only


@pytest.mark.parametrize(("every", "first_dues"), [(1, [6, 7, 8, 9, 10]), (3, [6, 9, 12, 15, 18]),
                                                   (10, [6, 16, 26, 36, 46])])
def test_a_held_follower_decides_again_every_held_replan_every_ticks(every: int, first_dues: list[int]) -> None:
    """Two robots in a hall head apart and the guard holds both; each answers at once with
    the same way again. The follower is due at held_replan ticks held, then every
    ``held_replan_every`` ticks, and the deadlock rule still lets one go at PACING_MAX_WAIT."""
    occ = np.ones((5, 80), bool)
    occ[1:4, 1:79] = False
    cfg = EpisodeConfig(n_robots=2, pacing="all", comm=CommConfig(rho=5.0), sensor=SensorConfig(range=2.0, n_rays=60),
                        held_replan_every=every, stall_wait=0)
    cells = [(2, 38), (2, 43)]
    world = engine.make_world(GridMap(occ, cells[0], name="hall"), cfg)
    st = engine.reset(world, np.array(cells, np.int32))
    dues: list[int] = []
    for _ in range(PACING_MAX_WAIT + 5):
        for i, step in ((0, -1), (1, 1)):  # the leader heads west, the follower east
            if st.due[i]:
                if i == 1:
                    dues.append(int(st.held[1]))
                r, c = (int(v) for v in st.pos[i])
                st.paths[i] = np.array([(r, c + k * step) for k in range(4)], np.int32)
                st.path_idx[i] = 0
                st.due[i] = False
        st = engine.step(st, world)
        if st.n_forced:
            break
    assert dues[0] == 0 and dues[1:6] == first_dues  # (0: its first decision, at the start)
    assert st.n_forced == 1 and st.tick >= PACING_MAX_WAIT


@pytest.mark.parametrize("wait", ["held", "split"])
def test_the_leader_of_a_split_team_waits_by_its_held_count_or_by_the_split(wait: str) -> None:
    # rho 5 and the pair 15 cells apart: split from the start; the leader wants to step west
    cfg = EpisodeConfig(n_robots=2, pacing="leader", comm=CommConfig(rho=5.0), leader_split_wait=wait)
    occ = np.ones((30, 30), bool)
    occ[1:-1, 1:-1] = False
    world = engine.make_world(GridMap(occ, (10, 10), name="room"), cfg)
    st = engine.reset(world, np.array([(10, 10), (10, 25)], np.int32))
    assert not st.connected
    st.paths = [np.array([(10, 10), (10, 9)], np.int32), np.array([(10, 25)], np.int32)]
    st.path_idx = np.zeros(2, np.int32)
    nxt = engine._next_cells(st)
    for held, split, want_held in ((0, 0, True), (W - 1, W - 1, True), (W, 0, wait == "split"),
                                   (0, W, wait == "held"), (W, W, False)):
        st.held = np.array([held, 0], np.int32)
        st.split_ticks = split
        assert bool(engine._guard(st, world, nxt)[0]) == want_held, (held, split)


@pytest.mark.parametrize("wait", ["held", "split"])
def test_a_split_teams_leader_goes_on_after_the_wait_only_when_the_split_counts(wait: str) -> None:
    """With the team split, a leader held LEADER_REPLAN ticks re-decides, finds no goal the team
    can follow and stands idle, which ends its run of held ticks: by its held count it waits
    for good; by the split's length it goes on once the split is PACING_MAX_WAIT ticks old."""
    cfg = EpisodeConfig(n_robots=2, max_ticks=4 * LEADER_REPLAN, pacing="leader", leader_split_wait=wait,
                        sensor=SensorConfig(range=3.0, n_rays=120), comm=CommConfig(rho=5.0))
    occ = np.ones((30, 30), bool)
    occ[1:-1, 1:-1] = False
    world = engine.make_world(GridMap(occ, (10, 10), name="room"), cfg)
    st = engine.reset(world, np.array([(10, 10), (10, 25)], np.int32))  # 15 cells apart: split
    rngs = [np.random.default_rng(k) for k in range(2)]
    start, reasons, first_move = st.pos[0].copy(), [], None
    from worldsim.runner import decide_due

    while not st.done:
        st = decide_due(st, world, {1: _Never()}, rngs,
                        lambda s, d: reasons.append(d.reason) if d.robot == 0 else None)
        st = engine.step(st, world)
        if first_move is None and (st.pos[0] != start).any():
            first_move = st.tick
    assert "team cannot follow" in reasons  # the replan that stands it idle
    if wait == "held":
        assert first_move is None and st.travelled[0] == 0
        assert st.split_ticks == st.tick and st.done_reason == "tick cap"  # the follower never moves
    else:
        # it waited out the split's first PACING_MAX_WAIT ticks, then explored on (and here
        # came back within reach of the follower that never moves)
        assert first_move is not None and first_move > PACING_MAX_WAIT
        assert st.travelled[0] > 10


def _connected_ref(cells, rho: float) -> bool:
    """Slow twin: breadth-first search over pairs within rho (disk model)."""
    seen, queue = {0}, [0]
    for u in queue:
        for v in range(len(cells)):
            if v not in seen and math.dist(cells[u], cells[v]) <= rho:
                seen.add(v)
                queue.append(v)
    return len(seen) == len(cells)


def _guard_ref(pos, nxt, paths, idx, rho: float, pacing: str) -> list[bool]:
    """Slow twin of the guard on a connected team, no robot held before (so neither the
    deadlock nor the stall rule fires), as the README says it: under 'all' a move is let
    through if the team stays connected with it, leader first, then by id, in passes until none
    more can go; under 'leader' only the leader waits, unless the team stays connected at every
    tick with it parked on its next cell and the followers walking their plans (at most
    ALONG_HORIZON ticks ahead, waiting at their ends)."""
    n = len(pos)
    moving = [i for i in range(n) if nxt[i] != pos[i]]
    if pacing == "leader":
        if 0 not in moving:
            return [False] * n
        rest = max([len(paths[i]) - 1 - idx[i] for i in range(1, n)] + [0])
        for t in range(min(rest, ALONG_HORIZON) + 1):
            cells = [nxt[0]]
            for i in range(1, n):
                step = 1 if nxt[i] != pos[i] else 0
                cells.append(paths[i][min(idx[i] + step + t, len(paths[i]) - 1)] if t else nxt[i])
            if not _connected_ref(cells, rho):
                return [True] + [False] * (n - 1)
        return [False] * n
    cur, waiting = list(pos), moving
    while True:
        left = []
        for i in waiting:
            trial = [*cur[:i], nxt[i], *cur[i + 1:]]
            if _connected_ref(trial, rho):
                cur = trial
            else:
                left.append(i)
        if len(left) == len(waiting):
            break
        waiting = left
    return [i in waiting for i in range(n)]


@pytest.mark.parametrize("pacing", ["all", "leader"])
def test_the_guard_matches_its_slow_twin_on_random_teams(pacing: str) -> None:
    """engine._guard (numpy closures, batched look-ahead) against the rule read slowly."""
    rng = np.random.default_rng(7)
    outcomes: set[bool] = set()
    done = 0
    while done < 150:
        n = int(rng.integers(2, 7))
        rho = float(rng.uniform(4.0, 9.0))
        cfg = EpisodeConfig(n_robots=n, pacing=pacing, comm=CommConfig(rho=rho))
        cells = [tuple(int(v) for v in rng.integers(1, 29, 2)) for _ in range(n)]
        if len(set(cells)) < n or not _connected_ref(cells, rho):
            continue
        plans = []
        for c in cells:
            plan = [c]
            for _ in range(int(rng.integers(0, 12))):
                r, col = plan[-1]
                plan.append((int(np.clip(r + rng.integers(-1, 2), 1, 28)), int(np.clip(col + rng.integers(-1, 2), 1, 28))))
            plans.append(plan)
        world, st = _state(cfg, cells, plans)
        nxt = engine._next_cells(st)
        got = engine._guard(st, world, nxt).tolist()
        want = _guard_ref(cells, [tuple(int(v) for v in c) for c in nxt], plans, [0] * n, rho, pacing)
        assert got == want, (cells, plans, rho)
        assert st.forced == ()
        outcomes.add(any(want))
        done += 1
    assert outcomes == {False, True}  # teams with a robot held and with none

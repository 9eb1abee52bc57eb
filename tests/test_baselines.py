"""worldsim.baselines through worldsim.decision.decide: a hand-made room where the nearest
frontier splits the team, random scenes checking the shield and the expert against the
forward prediction, and make_decider's names."""

from __future__ import annotations

import numpy as np
import pytest
from decision_helpers import under_rule

from worldsim.baselines import (
    DECIDERS,
    REGULAR_PENALTY,
    HungarianFrontier,
    NearestFrontier,
    Shield,
    expert_logits,
    make_decider,
)
from worldsim.config import CommConfig, EpisodeConfig, GoalConfig, SensorConfig
from worldsim.decision import Decider, DecisionContext, Knowledge, choose, decide
from worldsim.errors import InputError
from worldsim.grid import FREE, OCCUPIED, UNKNOWN
from worldsim.prediction import TeamView

pytestmark = pytest.mark.timeout(60)


class Spy:
    """Wraps a decider and keeps the context and scores of its last call."""

    def __init__(self, inner: Decider) -> None:
        self.inner = inner
        self.name = inner.name
        self.ctx: DecisionContext | None = None
        self.scores_seen: np.ndarray | None = None

    def scores(self, ctx: DecisionContext) -> np.ndarray:
        self.ctx = ctx
        self.scores_seen = np.asarray(self.inner.scores(ctx), np.float64)
        return self.scores_seen


def room_belief() -> np.ndarray:
    """A 21x41 known room with walls around and three 3-cell unknown gaps: left (rows 9-11
    of col 0), right (rows 9-11 of col 40) and top (cols 19-21 of row 0)."""
    b = np.full((21, 41), FREE, np.uint8)
    b[0, :] = b[-1, :] = b[:, 0] = b[:, -1] = OCCUPIED
    b[9:12, 0] = b[9:12, 40] = b[0, 19:22] = UNKNOWN
    return b


def room_knowledge(rho: float) -> tuple[Knowledge, EpisodeConfig]:
    """Leader 0 waits at (10, 20), robot 2 waits at (10, 16), robot 1 decides at (10, 30).
    Its frontier goals, nearest first: right (10, 39) in 9 ticks, top (1, 20) in 10 ticks,
    left (10, 1) in 29 ticks."""
    pos = np.array([[10, 20], [10, 30], [10, 16]], np.int32)
    wait = lambda p: np.repeat(p[None], 40, axis=0)  # noqa: E731
    view = TeamView(
        pos, (wait(pos[0]), pos[1:2].copy(), wait(pos[2])), np.zeros(3, np.int32), np.ones(3, bool)
    )
    cfg = EpisodeConfig(
        n_robots=3,
        sensor=SensorConfig(range=4.0, n_rays=90),
        comm=CommConfig(rho=rho),
        goals=GoalConfig(n_regular=0),
    )
    return Knowledge(1, 0, 0, room_belief(), view), cfg


RIGHT, TOP, LEFT = (10, 39), (1, 20), (10, 1)


def test_room_candidates_and_prediction() -> None:
    kn, cfg = room_knowledge(10.0)
    spy = Spy(make_decider("nearest"))
    d = decide(kn, cfg, spy, np.random.default_rng(0))
    ctx = spy.ctx
    assert [tuple(map(int, c)) for c in ctx.cands.cells] == [RIGHT, TOP, LEFT]
    np.testing.assert_array_equal(ctx.cands.dist, [9, 10, 29])
    np.testing.assert_array_equal(ctx.formations[:, 0], [[10, 20]] * 3)
    np.testing.assert_array_equal(ctx.formations[:, 2], [[10, 16]] * 3)
    np.testing.assert_array_equal(ctx.team_connected, [False, True, False])
    np.testing.assert_array_equal(ctx.team_connected_along, [False, True, False])
    np.testing.assert_array_equal(ctx.leader_connected, [False, True, False])
    np.testing.assert_allclose(ctx.reconnect_distance, [9.0, 0.0, 5.0])
    # the expert (reconnect = "walk"): the ticks to the candidate (9, 10, 29) plus the walk on
    # from there to the nearest of the leader's component, less rho (right: 19 to the leader;
    # left: 15 to robot 2); the paper's straight rule counts only the straight gap
    np.testing.assert_allclose(expert_logits(ctx), [-(9 + 19 - 10.0), 0.0, -(29 + 15 - 10.0)])
    np.testing.assert_allclose(expert_logits(under_rule(ctx, "straight")), [-9.0, 0.0, -5.0])
    # the uncoordinated baseline walks off to the nearest frontier
    assert d.index == 0 and tuple(d.goal) == RIGHT
    assert tuple(d.path[0]) == (10, 30) and tuple(d.path[-1]) == RIGHT and len(d.path) == 10


@pytest.mark.parametrize(
    ("rho", "spec", "goal"),
    [
        pytest.param(10.0, "nearest", RIGHT, id="nearest-splits"),
        pytest.param(10.0, "greedy", RIGHT, id="greedy-splits"),
        pytest.param(10.0, "hungarian", RIGHT, id="hungarian-splits"),
        pytest.param(10.0, "shield:nearest", TOP, id="shielded-nearest-stays"),
        pytest.param(10.0, "shield:hungarian", TOP, id="shielded-hungarian-stays"),
        pytest.param(10.0, "greedy-conn", TOP, id="greedy-conn-stays"),
        pytest.param(10.0, "expert", TOP, id="expert-stays"),
        # rho 5: nothing keeps robot 1 connected; least reconnection is the top gap, in a
        # straight line (right 19-5=14, top 9-5=4, left 15-5=10) and walking there first
        # (9+14, 10+4, 29+10)
        pytest.param(5.0, "shield:nearest", TOP, id="shield-falls-back-to-expert"),
        pytest.param(5.0, "greedy-conn", TOP, id="greedy-conn-falls-back"),
        pytest.param(5.0, "expert", TOP, id="expert-least-reconnect"),
        pytest.param(5.0, "nearest", RIGHT, id="nearest-ignores-radio"),
    ],
)
def test_room_choice(rho: float, spec: str, goal: tuple[int, int]) -> None:
    kn, cfg = room_knowledge(rho)
    spy = Spy(make_decider(spec))
    d = decide(kn, cfg, spy, np.random.default_rng(0))
    assert tuple(map(int, d.goal)) == goal
    assert not d.idle and d.reason == "arrived"
    assert np.isfinite(d.scores[d.index])
    if rho == 5.0:
        assert not spy.ctx.team_connected.any() and not spy.ctx.team_connected_along.any()
        np.testing.assert_allclose(expert_logits(spy.ctx), [-23.0, -14.0, -39.0])
        np.testing.assert_allclose(expert_logits(under_rule(spy.ctx, "straight")), [-14.0, -4.0, -10.0])



def test_shield_masks_only_splitting_candidates() -> None:
    kn, cfg = room_knowledge(10.0)
    spy = Spy(make_decider("shield:nearest"))
    decide(kn, cfg, spy, np.random.default_rng(0))
    s = spy.scores_seen
    assert s[0] == -np.inf and s[2] == -np.inf
    assert s[1] == -10.0  # the inner score (minus the distance) passes through unchanged


def test_regular_penalty_keeps_frontiers_first() -> None:
    kn, cfg = room_knowledge(10.0)
    cfg = EpisodeConfig(
        n_robots=3,
        sensor=cfg.sensor,
        comm=cfg.comm,
        goals=GoalConfig(n_regular=8, regular_spacing=2.0),
    )
    spy = Spy(NearestFrontier())
    d = decide(kn, cfg, spy, np.random.default_rng(3))
    c = spy.ctx.cands
    assert (~c.is_frontier).sum() > 0 and c.dist[~c.is_frontier].min() < 9
    assert c.is_frontier[d.index] and tuple(d.goal) == RIGHT
    assert (spy.scores_seen[~c.is_frontier] < -REGULAR_PENALTY + 1).all()


# --- random scenes --------------------------------------------------------------------


def random_knowledge(seed: int, reconnect: str = "walk") -> tuple[Knowledge, EpisodeConfig]:
    rng = np.random.default_rng(seed)
    h, w = 32, 32
    truth = np.where(rng.random((h, w)) < 0.12, OCCUPIED, FREE).astype(np.uint8)
    n = int(rng.integers(2, 6))
    centre = rng.integers(10, 22, size=2)
    yy, xx = np.mgrid[:h, :w]
    known = (yy - centre[0]) ** 2 + (xx - centre[1]) ** 2 <= rng.uniform(6, 12) ** 2
    belief = np.where(known, truth, UNKNOWN).astype(np.uint8)
    free = np.argwhere(belief == FREE)
    near = free[np.abs(free - centre).max(axis=1) <= 5]
    pos = near[rng.choice(len(near), size=n, replace=False)].astype(np.int32)
    paths = tuple(
        np.repeat(p[None], int(rng.integers(1, 15)), axis=0).astype(np.int32) for p in pos
    )
    alive = np.ones(n, bool)
    if n > 2 and rng.random() < 0.3:
        alive[-1] = False
    view = TeamView(pos, paths, np.zeros(n, np.int32), alive)
    cfg = EpisodeConfig(
        n_robots=n,
        reconnect=reconnect,
        sensor=SensorConfig(range=float(rng.uniform(3, 8)), n_rays=90),
        comm=CommConfig(rho=float(rng.uniform(4, 12)), model=["disk", "los"][seed % 2]),
        goals=GoalConfig(
            n_regular=int(rng.integers(0, 8)), regular_spacing=2.0, min_frontier_size=2
        ),
    )
    return Knowledge(1, 0, 0, belief, view), cfg


SHIELDED = ["shield:nearest", "shield:hungarian", "shield:greedy", "greedy-conn"]


@pytest.mark.parametrize("reconnect", ["walk", "straight"])
@pytest.mark.parametrize("seed", range(30))
def test_shield_and_expert_on_random_scenes(seed: int, reconnect: str) -> None:
    kn, cfg = random_knowledge(seed, reconnect)
    for spec in [*SHIELDED, "expert"]:
        spy = Spy(make_decider(spec))
        d = decide(kn, cfg, spy, np.random.default_rng(seed))
        if spy.ctx is None:  # no candidate at all
            assert d.idle and d.reason == "no candidate"
            continue
        ctx = spy.ctx
        logits = expert_logits(ctx)
        if spec != "expert" and not ctx.team_connected_along.any() and ctx.hold_connected_along:
            # nothing keeps the team but staying does: the shield stays (an idle decision)
            assert d.idle and d.reason == "no admissible candidate"
            assert (d.path == kn.pos).all()
            assert np.isneginf(spy.scores_seen).all()
            continue
        assert not d.idle
        if spec == "expert":
            # the candidates that cost nothing: connected to the leader on the paper's
            # prediction (straight), or on the rendezvous (walk)
            met = ctx.leader_connected if reconnect == "straight" else ctx.rendezvous[1][:, ctx.robot, ctx.leader]
            assert (logits <= 0).all()
            assert (logits[met] == 0).all()
            if cfg.comm.model == "disk" or reconnect == "walk":  # (los, straight: test_los_straight_reconnect_of_a_blocked_candidate)
                np.testing.assert_array_equal(logits == 0, met)
                if met.any():
                    assert met[d.index]
            assert d.index == int(np.argmax(logits)), "least reconnection, first on ties"
        else:
            ok = ctx.team_connected_along  # the shield's test: connected on the way and there
            if ok.any():
                assert ok[d.index], f"{spec} split the team"
                assert np.isneginf(spy.scores_seen[~ok]).all()
            else:
                assert d.index == int(np.argmax(logits)), spec
                np.testing.assert_array_equal(spy.scores_seen, logits)
        assert tuple(d.path[0]) == tuple(kn.pos) and tuple(d.path[-1]) == tuple(d.goal)
        assert len(d.path) - 1 == ctx.cands.dist[d.index]


def test_random_scenes_exercise_both_shield_branches() -> None:
    branches = set()
    for seed in range(30):
        kn, cfg = random_knowledge(seed)
        spy = Spy(make_decider("greedy-conn"))
        decide(kn, cfg, spy, np.random.default_rng(seed))
        if spy.ctx is not None:
            ok = spy.ctx.team_connected_along
            hold = spy.ctx.hold_connected_along
            branches.add("kept" if ok.any() else ("hold" if hold else "fallback"))
            if ok.any() and not ok.all():
                branches.add("masked")
    assert branches == {"kept", "hold", "fallback", "masked"}


def test_connected_along_includes_the_start_and_the_arrival() -> None:
    # rho 10: robot 1 starts exactly at range; the right gap walks it out of range, the left
    # one walks it past the team and out of range at the end (only the arrival splits)
    kn, cfg = room_knowledge(10.0)
    spy = Spy(make_decider("nearest"))
    decide(kn, cfg, spy, np.random.default_rng(0))
    np.testing.assert_array_equal(spy.ctx.team_connected_along, [False, True, False])
    kn9, cfg9 = room_knowledge(9.9)  # out of range already now: nothing is connected
    spy9 = Spy(make_decider("nearest"))
    decide(kn9, cfg9, spy9, np.random.default_rng(0))
    assert not spy9.ctx.team_connected_along.any()


def test_shield_respects_the_arrival_prediction() -> None:
    picked_split, exercised = [], 0
    for seed in range(30):
        kn, cfg = random_knowledge(seed)
        spy = Spy(make_decider("shield:nearest"))
        d = decide(kn, cfg, spy, np.random.default_rng(seed))
        ctx = spy.ctx
        if ctx is None:
            continue
        both = ctx.team_connected & ctx.team_connected_along
        if both.any() and not ctx.team_connected.all():
            exercised += 1  # a scene where the shield has a choice to get wrong
        if both.any() and not ctx.team_connected[d.index]:
            picked_split.append(seed)
    assert picked_split == []
    assert exercised >= 3, f"only {exercised} of 30 scenes gave the shield a choice: the test checks nothing"


def los_knowledge() -> tuple[Knowledge, EpisodeConfig]:
    """The room with a fourth gap at the bottom (cols 19-21 of row 20) and two wall cells
    (5, 20), (6, 20) between the leader at (10, 20) and the top gap's goal (1, 20). Robot 1
    decides at (9, 24): top goal in 8 ticks, 9 cells from the leader but out of its sight;
    bottom goal (19, 20) in 10 ticks, 9 cells from the leader in plain sight."""
    b = room_belief()
    b[20, 19:22] = UNKNOWN
    b[5:7, 20] = OCCUPIED
    pos = np.array([[10, 20], [9, 24]], np.int32)
    view = TeamView(
        pos,
        (np.repeat(pos[:1], 40, axis=0), pos[1:2].copy()),
        np.zeros(2, np.int32),
        np.ones(2, bool),
    )
    cfg = EpisodeConfig(
        n_robots=2,
        sensor=SensorConfig(range=4.0, n_rays=90),
        comm=CommConfig(rho=10.0, model="los"),
        goals=GoalConfig(n_regular=0),
    )
    return Knowledge(1, 0, 0, b, view), cfg


def test_los_scene_prediction() -> None:
    kn, cfg = los_knowledge()
    spy = Spy(make_decider("shield:nearest"))
    d = decide(kn, cfg, spy, np.random.default_rng(0))
    ctx = spy.ctx
    assert [tuple(map(int, c)) for c in ctx.cands.cells[:2]] == [TOP, (19, 20)]
    np.testing.assert_array_equal(ctx.cands.dist[:2], [8, 10])
    np.testing.assert_array_equal(ctx.leader_connected[:2], [False, True])
    np.testing.assert_array_equal(ctx.team_connected_along[:2], [False, True])
    assert tuple(d.goal) == (19, 20), "the shield drops the goal out of the leader's sight"


def test_expert_los_blocked_candidate() -> None:
    kn, cfg = los_knowledge()
    spy = Spy(make_decider("expert"))
    d = decide(kn, cfg, spy, np.random.default_rng(0))
    assert expert_logits(spy.ctx)[0] < 0, "the top goal is not connected"
    assert tuple(d.goal) == (19, 20)


def test_los_straight_reconnect_of_a_blocked_candidate() -> None:
    """'los', reconnect = "straight": the top goal is 9 cells from the leader, within rho 10,
    but behind the wall: at least one more cell of movement reconnects it, so its distance
    is 1 (not 0, which would make it free to the expert); the bottom goal, in sight, is 0."""
    kn, cfg = los_knowledge()
    cfg = EpisodeConfig(n_robots=2, sensor=cfg.sensor, comm=cfg.comm, goals=cfg.goals, reconnect="straight")
    spy = Spy(make_decider("expert"))
    d = decide(kn, cfg, spy, np.random.default_rng(0))
    ctx = spy.ctx
    np.testing.assert_array_equal(ctx.leader_connected[:2], [False, True])
    assert ctx.reconnect_distance[0] == 1.0 and ctx.reconnect_distance[1] == 0.0
    np.testing.assert_array_equal(expert_logits(ctx)[:2], [-1.0, 0.0])
    assert tuple(d.goal) == (19, 20)


def test_greedy_utility_is_the_gain_per_tick_there_and_one() -> None:
    """The greedy baseline's score: the predicted new cells at the goal over the ticks to
    get there plus one."""
    kn, cfg = room_knowledge(10.0)
    spy = Spy(make_decider("greedy"))
    decide(kn, cfg, spy, np.random.default_rng(0))
    ctx = spy.ctx
    gain = ctx.gains[:, ctx.robot].astype(np.float64)
    assert (gain > 0).all()
    np.testing.assert_array_equal(spy.scores_seen, gain / np.array([10.0, 11.0, 30.0]))  # dist 9, 10, 29


def test_choose_first_best_nan_and_none() -> None:
    assert choose(np.array([1.0, 3.0, 3.0, -np.inf])) == 1
    assert choose(np.array([np.nan, -1.0, np.nan])) == 1
    assert choose(np.array([-np.inf, np.nan])) == -1
    assert choose(np.array([np.inf, 5.0])) == 0


# --- make_decider ---------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(DECIDERS))
def test_every_named_decider_is_a_decider(name: str) -> None:
    d = make_decider(name)
    assert isinstance(d, Decider) and d.name == name


def test_shield_spec_wraps_the_inner_decider() -> None:
    d = make_decider("shield:nearest")
    assert isinstance(d, Shield) and isinstance(d.inner, NearestFrontier)
    assert d.name == "shield:nearest"
    assert make_decider("shield:hungarian").inner.__class__ is HungarianFrontier


def test_a_shield_spec_may_have_spaces_after_the_colon() -> None:
    assert make_decider("shield: nearest").name == "shield:nearest"


@pytest.mark.parametrize("spec", ["shield:", "shield: ", "shield:shield:", "shield: shield: "])
def test_a_shield_around_nothing_is_refused(spec: str) -> None:
    """It was named a folder ('' is a folder; pass the .pt or .onnx policy file in it)."""
    from swarm.deciders import decider_label, resolve_decider

    for parse in (make_decider, resolve_decider, decider_label):
        with pytest.raises(InputError, match=r"names nothing after 'shield:'; e.g. shield:greedy-conn"):
            parse(spec)


@pytest.mark.parametrize("spec", ["shield:shield:nearest", "shield:shield:shield:greedy", "shield:shield:p.onnx",
                                  "shield: shield:nearest"])
def test_a_doubled_shield_is_refused(spec: str) -> None:
    """A shield around a shield changes nothing; the spec is refused with the one it meant."""
    from swarm.deciders import decider_label, resolve_decider

    for parse in (make_decider, resolve_decider, decider_label):
        with pytest.raises(InputError, match=r"says 'shield:' twice; once is enough: shield:"):
            parse(spec)


@pytest.mark.parametrize("spec", ["bogus", "shield:bogus", "", "Nearest"])
def test_unknown_decider_is_an_input_error(spec: str) -> None:
    with pytest.raises(InputError, match="unknown decider"):
        make_decider(spec)


def test_follower_without_decider_is_refused() -> None:
    kn, cfg = room_knowledge(10.0)
    with pytest.raises(ValueError, match="needs a Decider"):
        decide(kn, cfg, None, np.random.default_rng(0))


def test_wrong_number_of_scores_is_refused() -> None:
    class Short:
        name = "short"

        def scores(self, ctx):
            return np.zeros(len(ctx.cands) - 1)

    kn, cfg = room_knowledge(10.0)
    with pytest.raises(ValueError, match="scores for 3 candidates"):
        decide(kn, cfg, Short(), np.random.default_rng(0))


def walled_knowledge(reconnect: str) -> tuple[Knowledge, EpisodeConfig]:
    """A 21x41 room split by a wall down col 20 with an opening at rows 18-19. Leader 0 at
    (3, 10) and robot 2 at (3, 14) wait left of it; robot 1 decides at (3, 30), out of range
    (rho 8). Its frontier goals: (1, 23), in a gap of the top wall just across the wall from
    the team (1.2 cells too far in a straight line, 34 steps' walk round by the opening), and
    (19, 23), in a gap of the bottom wall (10.4 cells in a straight line, 19 steps' walk).
    Robot 1 reaches them in 7 and 16 ticks."""
    b = np.full((21, 41), FREE, np.uint8)
    b[0, :] = b[-1, :] = b[:, 0] = b[:, -1] = OCCUPIED
    b[1:18, 20] = OCCUPIED
    b[0, 22:25] = b[20, 22:25] = UNKNOWN
    pos = np.array([[3, 10], [3, 30], [3, 14]], np.int32)
    wait = lambda p: np.repeat(p[None], 40, axis=0)  # noqa: E731
    view = TeamView(pos, (wait(pos[0]), pos[1:2].copy(), wait(pos[2])), np.zeros(3, np.int32), np.ones(3, bool))
    cfg = EpisodeConfig(n_robots=3, sensor=SensorConfig(range=4.0, n_rays=90), comm=CommConfig(rho=8.0),
                        goals=GoalConfig(n_regular=0), reconnect=reconnect)
    return Knowledge(1, 0, 0, b, view), cfg


@pytest.mark.parametrize(("reconnect", "goal"), [("straight", (1, 23)), ("walk", (19, 23))])
def test_a_wall_between_fools_the_straight_reconnect_gap_not_the_walk(reconnect: str, goal) -> None:
    kn, cfg = walled_knowledge(reconnect)
    for spec in ("greedy-conn", "expert", "shield:nearest"):
        spy = Spy(make_decider(spec))
        d = decide(kn, cfg, spy, np.random.default_rng(0))
        ctx = spy.ctx
        assert [tuple(map(int, c)) for c in ctx.cands.cells] == [(1, 23), (19, 23)]
        assert not ctx.leader_connected.any() and not ctx.hold_connected_along
        np.testing.assert_allclose(ctx.reconnect_distance, [np.hypot(2, 9) - 8, np.hypot(16, 9) - 8])
        # from robot 2's cell: 34 and 19 steps (a diagonal step is one tick), less rho
        np.testing.assert_allclose(ctx.reconnect_walk, [26.0, 11.0])
        # walking, the way to each goal counts too: 7 + 26 and 16 + 11 ticks
        np.testing.assert_allclose(expert_logits(ctx), [-33.0, -27.0] if reconnect == "walk"
                                   else -ctx.reconnect_distance)
        assert tuple(map(int, d.goal)) == goal, spec


def test_the_reconnect_walk_matches_an_obvious_bfs_on_random_scenes() -> None:
    """The slow twin: for each candidate the leader is not predicted to reach, the least over
    the robots of the leader's predicted component of (a deque BFS's steps from that robot's
    predicted cell to the candidate, on the belief's non-obstacle cells) less rho, and at
    least 1 in the 'los' model. The formations and the component are the twin's own: every
    teammate stands still at its cell (its plan is that cell repeated), robot 1 on the
    candidate, and the component is a BFS over pairs within rho (and in sight, 'los')."""
    from test_comm import adj_ref, bfs_hops_ref, los_ref
    from test_grid import bfs_ref

    walks = unreachable = 0
    for seed in range(40):
        rng = np.random.default_rng(seed)
        h, w = 24, 30
        b = np.where(rng.random((h, w)) < 0.25, OCCUPIED, np.where(rng.random((h, w)) < 0.3, UNKNOWN, FREE))
        b = b.astype(np.uint8)
        free = np.argwhere(b == FREE)
        pos = free[rng.choice(len(free), 4, replace=False)].astype(np.int32)
        paths = tuple(np.repeat(p[None], int(rng.integers(1, 30)), axis=0) for p in pos)
        view = TeamView(pos, paths, np.zeros(4, np.int32), np.ones(4, bool), pos.copy())
        rho = float(rng.uniform(3, 9))
        los = seed % 2 == 1
        cfg = EpisodeConfig(n_robots=4, comm=CommConfig(rho=rho, model="los" if los else "disk"),
                            goals=GoalConfig(n_regular=6), reconnect="walk")
        spy = Spy(make_decider("expert"))
        decide(Knowledge(1, 0, 0, b, view), cfg, spy, np.random.default_rng(seed))
        ctx = spy.ctx
        if ctx is None:
            continue
        f = np.repeat(pos[None].astype(np.float64), len(ctx.cands), axis=0)
        f[:, 1] = ctx.cands.cells
        reach = np.zeros((len(ctx.cands), 4, 4), bool)
        for k in range(len(ctx.cands)):
            adj = adj_ref(f[k].tolist(), rho)
            if los:
                sight = los_ref((b == OCCUPIED).tolist(), f[k].astype(int).tolist())
                adj = [[adj[i][j] and sight[i][j] for j in range(4)] for i in range(4)]
            reach[k] = np.asarray(bfs_hops_ref(adj)) >= 0
        np.testing.assert_array_equal(ctx.rendezvous[1], reach, err_msg=f"seed {seed}")
        want = np.zeros(len(ctx.cands))
        for k, cell in enumerate(ctx.cands.cells):
            if reach[k, 1, 0]:
                continue
            best = np.inf
            for j in range(4):
                if j == 1 or not reach[k, 0, j]:
                    continue
                src = (min(max(round(f[k, j, 0]), 0), h - 1), min(max(round(f[k, j, 1]), 0), w - 1))
                passable = b != OCCUPIED
                passable[src] = True
                steps = bfs_ref(passable, [src])[cell[0], cell[1]]
                if steps >= 0:
                    walks += 1
                    best = min(best, max(steps - rho, 0.0))
                else:
                    unreachable += 1
                    best = min(best, max(np.linalg.norm(f[k, j] - f[k, 1]) - rho, 0.0) + h * w)
            want[k] = max(best, 1.0) if los else best  # 'los': no robot of the component in sight
        np.testing.assert_allclose(ctx.reconnect_walk, want, err_msg=f"seed {seed}")
        cost = np.where(reach[:, 1, 0], 0.0, ctx.cands.dist + want)
        np.testing.assert_allclose(-expert_logits(ctx), cost, err_msg=f"seed {seed}")
    assert walks > 50 and unreachable > 0


def test_the_config_refuses_an_unknown_reconnect_rule() -> None:
    with pytest.raises(InputError, match="reconnect must be 'straight' or 'walk'"):
        EpisodeConfig(reconnect="geodesic").validate()  # type: ignore[arg-type]


def test_the_rendezvous_waits_the_team_at_plan_ends_and_an_unheard_leader_where_it_was_heard() -> None:
    """Twin of DecisionContext.rendezvous: robot j is at the candidate (the robot itself),
    at the cell it was last heard on (a leader not heard this tick), or along its plan,
    waiting at the end; a follower not heard this tick takes no part in the meeting."""
    from worldsim.comm import adjacency, reachability

    rng = np.random.default_rng(3)
    b = np.full((30, 30), FREE, np.uint8)
    b[0, :] = b[-1, :] = b[:, 0] = b[:, -1] = OCCUPIED
    b[1:4, 1:29] = UNKNOWN
    seen = 0
    for age in (0, 40):
        pos = np.array([[20, 5], [15, 15], [25, 25], [10, 20]], np.int32)
        heard = pos.copy()
        heard[0] = (27, 2)  # where the leader was last heard: its plan since took it to (20, 5)
        paths = [np.array([[20, c] for c in range(5, 12)], np.int32), pos[1:2].copy(),
                 np.array([[25, 25], [24, 24], [23, 23]], np.int32), pos[3:4].copy()]
        ages = np.array([age, 0, 0, 7], np.int32)  # robot 3 not heard this tick: not part of the meeting
        view = TeamView(pos, tuple(paths), ages, np.ones(4, bool), heard)
        cfg = EpisodeConfig(n_robots=4, comm=CommConfig(rho=6.0), goals=GoalConfig(n_regular=8), reconnect="walk")
        spy = Spy(make_decider("expert"))
        decide(Knowledge(1, 0, 0, b, view), cfg, spy, rng)
        ctx = spy.ctx
        f, reach = ctx.rendezvous
        for k, (cell, dist) in enumerate(zip(ctx.cands.cells, ctx.cands.dist, strict=True)):
            for j in range(4):
                want = (cell if j == 1 else heard[0] if j == 0 and age else paths[j][min(int(dist), len(paths[j]) - 1)])
                np.testing.assert_array_equal(f[k, j], want, err_msg=f"age {age}, candidate {k}, robot {j}")
        present = np.array([True, True, True, False])
        np.testing.assert_array_equal(reach, reachability(adjacency(f, cfg.comm, b == OCCUPIED, present)))
        assert not reach[:, 0, 3].any()
        met = reach[:, 1, 0]
        np.testing.assert_allclose(-expert_logits(ctx), np.where(met, 0.0, ctx.cands.dist + ctx.reconnect_walk))
        seen += int((ctx.cands.dist > 7).sum())  # past the end of the leader's plan
    assert seen > 0


@pytest.mark.parametrize(("n", "seed", "pacing"), [(5, 0, "all"), (12, 3, "leader"), (24, 1, "all")])
def test_the_on_the_way_check_short_cut_gives_the_whole_graph_episodes(n: int, seed: int, pacing: str,
                                                                     monkeypatch) -> None:
    """team_connected_along and hold_connected_along in the disk model take
    :func:`worldsim.comm.reaches_all`; with every formation's whole graph instead (what they
    did before), the same episodes, tick by tick and decision by decision."""
    from worldsim import decision
    from worldsim.comm import adjacency, reachability
    from worldsim.maps import make_map
    from worldsim.prediction import trajectories
    from worldsim.runner import run_episode

    def whole_graph(others, mover, robot, rho, alive):
        reach = reachability(adjacency(trajectories(others, mover, robot), CommConfig(rho=rho), alive=alive))
        return reach[:, :, robot][:, :, alive].all(axis=-1)

    cfg = EpisodeConfig(n_robots=n, max_ticks=90, pacing=pacing)
    grid = make_map("random", seed=seed, size=60)
    calls = []
    counted = decision.reaches_all

    def spy(*a):
        calls.append(1)
        return counted(*a)

    monkeypatch.setattr(decision, "reaches_all", spy)
    fast = run_episode(grid, cfg, make_decider("greedy-conn"), seed=seed, record=True)
    monkeypatch.setattr(decision, "reaches_all", whole_graph)
    slow = run_episode(grid, cfg, make_decider("greedy-conn"), seed=seed, record=True)
    assert calls, "the short cut was not taken"
    assert fast.trajectory.decisions == slow.trajectory.decisions and fast.trajectory.decisions
    np.testing.assert_array_equal(np.stack(fast.trajectory.pos), np.stack(slow.trajectory.pos))


def test_the_rendezvous_meets_a_leader_unheard_for_one_tick_where_it_was_heard() -> None:
    """A leader not heard this tick (age 1 is enough) takes part in the rendezvous at the
    cell it was last heard on, not along the plan it was heard with: the candidates within
    rho of that cell meet it (cost 0), the others do not."""
    b = np.full((30, 30), FREE, np.uint8)
    b[0, :] = b[-1, :] = b[:, 0] = b[:, -1] = OCCUPIED
    b[1:4, 1:29] = UNKNOWN
    pos = np.array([[25, 3], [15, 15]], np.int32)
    heard = np.array([[15, 17], [15, 15]], np.int32)  # the leader's estimate has walked on since
    paths = (np.array([[25, c] for c in range(3, 12)], np.int32), pos[1:2].copy())
    view = TeamView(pos, paths, np.array([1, 0], np.int32), np.ones(2, bool), heard)
    rho = 8.0
    cfg = EpisodeConfig(n_robots=2, comm=CommConfig(rho=rho), goals=GoalConfig(n_regular=12), reconnect="walk")
    spy = Spy(make_decider("expert"))
    decide(Knowledge(1, 0, 0, b, view), cfg, spy, np.random.default_rng(3))
    ctx = spy.ctx
    f, reach = ctx.rendezvous
    np.testing.assert_array_equal(f[:, 0], np.repeat(heard[:1], len(ctx.cands), axis=0))
    np.testing.assert_array_equal(f[:, 1], ctx.cands.cells)
    met = np.linalg.norm(ctx.cands.cells - heard[0], axis=1) <= rho
    assert met.any() and not met.all(), "the scene must hold both outcomes"
    np.testing.assert_array_equal(reach[:, 1, 0], met)
    assert (expert_logits(ctx)[met] == 0).all() and (expert_logits(ctx)[~met] < 0).all()


def test_a_held_leader_replans_to_the_nearest_goal_the_team_can_follow() -> None:
    """Held LEADER_REPLAN ticks, the leader re-decides: of the goals the team can follow
    (with rho = 100 all of them), the nearest, not any other."""
    from worldsim.decision import LEADER_REPLAN

    kn, cfg = room_knowledge(100.0)
    lead = Knowledge(0, 0, 0, kn.belief, kn.view, held=LEADER_REPLAN)
    d = decide(lead, cfg, None, np.random.default_rng(0))
    assert d.reason == "replan: team cannot follow"
    assert len(d.cands) == 3 and d.index == 0 and tuple(d.goal) == TOP


@pytest.mark.parametrize("decider", [NearestFrontier(), HungarianFrontier()], ids=["nearest", "hungarian"])
def test_frontier_only_deciders_rank_every_frontier_above_every_regular_goal(decider: Decider) -> None:
    """REGULAR_PENALTY's promise, on every candidate and not only the chosen one: the left
    gap, 29 ticks away, still outranks a regular goal a few ticks away."""
    kn, cfg = room_knowledge(10.0)
    cfg = EpisodeConfig(n_robots=3, sensor=cfg.sensor, comm=cfg.comm, goals=GoalConfig(n_regular=8, regular_spacing=2.0))
    spy = Spy(decider)
    decide(kn, cfg, spy, np.random.default_rng(3))
    c, s = spy.ctx.cands, spy.scores_seen
    assert c.is_frontier.sum() == 3 and (~c.is_frontier).sum() > 0
    assert c.dist[c.is_frontier].max() == 29 and c.dist[~c.is_frontier].min() < 9
    assert s[c.is_frontier].min() > s[~c.is_frontier].max()


def test_hungarian_assigns_the_living_followers_from_the_ends_of_their_plans() -> None:
    """Robot 1 decides at (10, 30): right 9 ticks, top 10, left 29. Follower 2 stands at
    (10, 16) but its plan ends at (10, 37), 2 cells from the right gap; robot 3, dead, lies
    at (2, 20) beside the top gap. By hand, over followers 1 and 2 only: 1-top + 2-right
    costs 10 + 2 = 12, 1-right + 2-top 9 + 19.2, so robot 1 takes the top gap. (From 2's
    current cell robot 1 would take the right gap; with the dead robot assigned, the left.)"""
    kn, cfg = room_knowledge(10.0)
    pos = np.array([[10, 20], [10, 30], [10, 16], [2, 20]], np.int32)
    paths = (kn.view.paths[0], pos[1:2].copy(), np.array([[10, c] for c in range(16, 38)], np.int32), pos[3:4].copy())
    view = TeamView(pos, paths, np.zeros(4, np.int32), np.array([True, True, True, False]))
    cfg = EpisodeConfig(n_robots=4, sensor=cfg.sensor, comm=cfg.comm, goals=GoalConfig(n_regular=0))
    d = decide(Knowledge(1, 0, 0, kn.belief, view), cfg, HungarianFrontier(), np.random.default_rng(0))
    np.testing.assert_array_equal(d.cands.dist, [9, 10, 29])
    assert tuple(d.goal) == TOP


def test_hungarian_costs_the_deciding_robot_by_its_walk_not_the_straight_line() -> None:
    """The deciding robot's own cost row is its geodesic distance to each frontier goal
    (``cands.dist``, the ticks of its planned walk), the others' the straight line from their
    plans' ends. A serpentine wall (col 35 open only at row 19, col 37 open only at row 1) puts
    the right gap 9 cells from robot 1 at (10, 30) in a straight line but 40 ticks away on foot;
    robot 2 stands on the top goal (1, 20). By hand over followers 1 and 2: 1-left + 2-top
    costs 29 + 0 = 29, 1-top + 2-left 10 + 21.02, 1-top + 2-right 10 + 21.02, 1-right + 2-top
    40 + 0, so robot 1 takes the left gap (neither its nearest goal, the top, nor the right
    gap that a straight-line own row, 9 + 0, would hand it). The cost matrix is checked as
    linear_sum_assignment receives it; regular goals among the candidates make an own row
    over every candidate, not the frontier goals only, a different shape."""
    import scipy.optimize

    kn, cfg = room_knowledge(10.0)
    belief = room_belief()
    belief[1:19, 35] = OCCUPIED
    belief[2:20, 37] = OCCUPIED
    pos = np.array([[10, 20], [10, 30], [1, 20]], np.int32)
    view = TeamView(pos, (kn.view.paths[0], pos[1:2].copy(), pos[2:3].copy()), np.zeros(3, np.int32), np.ones(3, bool))
    cfg = EpisodeConfig(n_robots=3, sensor=cfg.sensor, comm=cfg.comm, goals=GoalConfig(n_regular=4, regular_spacing=2.0))
    solve, costs = scipy.optimize.linear_sum_assignment, []

    def spy(cost):
        costs.append(np.array(cost, copy=True))
        return solve(cost)

    scipy.optimize.linear_sum_assignment = spy
    try:
        d = decide(Knowledge(1, 0, 0, belief, view), cfg, HungarianFrontier(), np.random.default_rng(0))
    finally:
        scipy.optimize.linear_sum_assignment = solve
    fr = d.cands.is_frontier
    assert [tuple(map(int, c)) for c in d.cands.cells[fr]] == [TOP, LEFT, RIGHT] and (~fr).sum() > 0
    assert len(costs) == 1
    np.testing.assert_array_equal(costs[0][0], [10.0, 29.0, 40.0])  # robot 1's row: its walks
    np.testing.assert_allclose(costs[0][1], [0.0, np.hypot(9, 19), np.hypot(9, 19)])  # robot 2's: straight lines
    assert tuple(map(int, d.goal)) == LEFT and d.path is not None and len(d.path) == 30

"""MCTS (policy.mcts): a hand-made corridor where the best first action is known, backups
and PUCT by hand, the search leaves the simulator untouched, determinism, pool workers give
the same results as one process, a short training run, and the ``swarm train mcts`` CLI."""

from __future__ import annotations

import copy
import csv
import math
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from policy.checkpoint import load_checkpoint, save_checkpoint
from policy.features import feature_spec
from policy.mcts import (
    LOG_COLUMNS,
    LOG_FLOOR,
    MCTSConfig,
    MinMax,
    Node,
    Runner,
    backup,
    discounted_returns,
    episode_jobs,
    make_policy,
    mcts_targets,
    puct_select,
    search,
    search_episode,
    train_mcts,
)
from policy.network import FollowerNet, NetConfig
from swarm.cli import main as cli_main
from worldsim import engine
from worldsim.config import CommConfig, EpisodeConfig, SensorConfig
from worldsim.decision import DecisionContext, decide, prepare
from worldsim.goals import Candidates
from worldsim.maps import GridMap, set_map
from worldsim.runner import robot_rngs, run_episode

pytestmark = pytest.mark.timeout(60)


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


class Uniform:
    """A flat prior; its greedy rollouts take the first candidate (the nearest frontier)."""

    name = "uniform"

    def scores(self, ctx: DecisionContext) -> np.ndarray:
        return np.zeros(len(ctx.cands))


def _net(hidden: int = 16, seed: int = 0) -> FollowerNet:
    torch.manual_seed(seed)
    return FollowerNet(NetConfig(hidden=hidden)).eval()


# --- the corridor: one candidate keeps the link and explores -----------------------------

# 13 x 46: a corridor (rows 4-10, cols 11-44), the leader walled into a pocket above it
# (rows 1-2, cols 19-23). rho = 9: the follower at (7, c) hears the leader at (1, 21) iff
# |c - 21| <= 6. The team has seen cols 11-31 of the corridor.
CANDIDATES = np.array([[7, 20], [7, 27], [7, 12]], np.int32)
"""0: one step left, nothing new; 1: six right, still linked, new corridor in view;
2: nine left, out of the leader's range (disconnects), nothing new."""


def corridor():
    occ = np.ones((13, 46), bool)
    occ[4:11, 11:45] = False
    occ[1:3, 19:24] = False
    grid = GridMap(occ, (7, 21), name="corridor")
    cfg = EpisodeConfig(
        n_robots=2,
        max_ticks=200,
        pacing="off",  # no motion guard: a bad goal really splits the team
        comm=CommConfig(rho=9.0),
        sensor=SensorConfig(range=10.0, n_rays=180),
    )
    world = engine.make_world(grid, cfg)
    st = engine.reset(world, np.array([[1, 21], [7, 21]]))
    rngs = robot_rngs(0, 2)
    lead = decide(engine.knowledge(st, world, 0), cfg, None, rngs[0])
    assert lead.idle  # the leader has nowhere to go: it stays in its pocket
    st = engine.commit(st, lead)
    ctx = prepare(engine.knowledge(st, world, 1), cfg, rngs[1])
    d = ctx.dist[CANDIDATES[:, 0], CANDIDATES[:, 1]].astype(np.int32)
    cands = Candidates(CANDIDATES, d, np.array([False, True, False]), np.zeros(3, np.int32))
    return st, world, rngs, replace(ctx, cands=cands)


@pytest.mark.parametrize(
    ("depth", "rollout", "iters", "visits"),
    [(1, 14, 10, [3, 6, 1]), (2, 10, 20, [7, 12, 1]), (1, 20, 10, [4, 5, 1]), (2, 20, 20, [8, 10, 2])],
    ids=["depth1", "depth2", "depth1-long-rollout", "depth2-long-rollout"],
)
def test_search_prefers_the_linked_exploring_goal(depth, rollout, iters, visits) -> None:
    """Every simulation spans ``rollout`` ticks from the root. The greedy rollouts after
    candidates 0 and 1 both walk right out of the leader's range, at ticks 9 and 7: the
    horizons here see both splits (at 8 ticks only candidate 1's is seen, and candidate 0
    is rightly the better of the two over those 8 ticks). The long rollouts failed while
    rollouts ran ``rollout`` ticks after the node: candidate 2's child, whose first decision
    comes at tick 9, was simulated for 29 ticks against 26 and 21, and its split's -0.5 was
    paid back by the extra ticks of exploring (Q -0.12 at depth 1; at depth 2 the search
    chose candidate 0)."""
    st, world, rngs, ctx = corridor()
    cfg = MCTSConfig(expand_max_depth=depth, rollout_limit=rollout, mcts_iteration_num=iters)
    res = search(st, world, rngs, ctx, Uniform(), cfg)
    # a regression snapshot (this search's visit counts, as recorded with this seed); the
    # properties below are what the search must do whatever the counts
    assert res.visits.tolist() == visits
    assert res.best == 1 and int(np.argmax(res.visits)) == 1
    assert res.q[1] > res.q[0] > res.q[2]
    assert res.q[2] < -0.5  # the split costs -0.5 on top of the action's -0.1
    assert res.target.argmax() == 1 and math.isclose(res.target.sum(), 1.0)
    assert res.robots == {1} and len(res.tree) >= 1 + (depth > 1)
    if depth == 1:  # deterministic leaves: each child simulated once, then cached
        assert res.simulations == 3
        assert res.q[1] > 0  # the new corridor pays for the action


class Favours:
    """A prior that favours one candidate (its rollouts take that one)."""

    name = "favours"

    def __init__(self, k: int) -> None:
        self.k = k

    def scores(self, ctx: DecisionContext) -> np.ndarray:
        s = np.zeros(len(ctx.cands))
        s[self.k] = 2.0
        return s


def test_search_breaks_a_tie_in_q_by_visits(monkeypatch) -> None:
    """Every return the same (rollouts stubbed to a zero reward): the children's Q tie
    exactly, and the best is the most visited one (the prior's favourite, candidate 1), not
    the first or the least visited."""
    import policy.mcts as mcts

    monkeypatch.setattr(mcts, "_rollout", lambda node, world, policy, cfg: np.zeros(1))
    st, world, rngs, ctx = corridor()
    res = search(st, world, rngs, ctx, Favours(1), MCTSConfig(expand_max_depth=1, rollout_limit=2, mcts_iteration_num=12))
    assert (res.visits > 0).all() and res.visits[1] > max(res.visits[0], res.visits[2])
    np.testing.assert_array_equal(res.q, [0.0, 0.0, 0.0])
    assert res.best == 1


@pytest.mark.parametrize(
    ("where", "depth", "rollout", "iters"),
    [("corridor", 1, 8, 10), ("corridor", 2, 10, 20), ("random map, 4 robots", 2, 12, 12)],
    ids=["corridor-depth1", "corridor-depth2", "random-depth2"],
)
def test_every_simulation_of_a_search_ends_at_one_horizon_whatever_tick_its_nodes_were_reached(
    monkeypatch, where, depth, rollout, iters
) -> None:
    """The returns averaged and compared at a node must span the same ticks. Rollouts ran
    ``rollout_limit`` ticks after the node they started from, and a tree edge took as many
    ticks as the next decision was away, so a child whose next decision came later was
    simulated for longer: on this corridor the root's three children spanned 9, 13 and 8
    ticks at depth 1 (the linked goal's child had 4 more ticks to explore in), and the
    simulations 11 to 23 ticks at depth 2. Now every simulation ends ``rollout_limit`` ticks
    after the root (these episodes do not end sooner)."""
    from policy.imitation import RewardTracker

    ends: list[int] = []
    scored = RewardTracker.rewards

    def rewards(self, rc=None):
        ends.append(len(self.arrays()[0]) - 1)  # the last tick this trajectory saw
        return scored(self) if rc is None else scored(self, rc)

    monkeypatch.setattr(RewardTracker, "rewards", rewards)
    if where == "corridor":
        st, world, rngs, ctx = corridor()
        policy = Uniform()
    else:
        st, world, rngs, ctx, policy = _first_decisions()
    cfg = MCTSConfig(expand_max_depth=depth, rollout_limit=rollout, mcts_iteration_num=iters)
    res = search(st, world, rngs, ctx, policy, cfg)
    assert res.simulations == len(ends) >= 3 and (res.visits > 0).sum() >= 2
    assert set(ends) == {st.tick + rollout}


# --- backup, PUCT and targets by hand ------------------------------------------------------


def test_discounted_returns_by_hand() -> None:
    g = discounted_returns(np.array([1.0, -0.5, 2.0]), 0.9)
    np.testing.assert_allclose(g, [1.0 + 0.9 * (-0.5) + 0.81 * 2.0, -0.5 + 0.9 * 2.0, 2.0])
    assert discounted_returns(np.zeros(0), 0.9).shape == (0,)


def test_backup_on_a_hand_built_tree() -> None:
    # root (robot 1, first follower decision) -> action 2 -> node of robot 3 whose decision is
    # the trajectory's third follower decision (robot 2 had nothing to choose in between)
    root = Node((), 0, 1, 0, prior=np.array([0.2, 0.3, 0.5]))
    child = Node(((1, 2),), 1, 3, 2, prior=np.array([0.5, 0.5]))
    root.children[2] = child
    r = np.array([0.4, -0.1, -0.6, 0.3])
    gamma = 0.8
    mm = MinMax()
    got = backup([(root, 2), (child, 0)], r, gamma, mm)
    g_root = 0.4 - 0.8 * 0.1 - 0.64 * 0.6 + 0.512 * 0.3
    g_child = -0.6 + 0.8 * 0.3
    np.testing.assert_allclose(got, [g_root, g_child])
    # a second simulation through the same root action, a different one below
    r2 = np.array([0.4, -0.1, 0.5])
    backup([(root, 2), (child, 1)], r2, gamma, mm)
    g2_root, g2_child = 0.4 - 0.08 + 0.64 * 0.5, 0.5
    assert root.visits.tolist() == [0, 0, 2] and child.visits.tolist() == [1, 1]
    np.testing.assert_allclose(root.q[2], (g_root + g2_root) / 2)
    np.testing.assert_allclose(child.q, [g_child, g2_child])
    assert np.isnan(root.q[:2]).all()
    assert math.isclose(root.value, (g_root + g2_root) / 2)
    seen = [g_root, g_child, g2_root, g2_child]
    np.testing.assert_allclose([mm.lo, mm.hi], [min(seen), max(seen)])


def test_puct_by_hand() -> None:
    node = Node((), 0, 1, 0, prior=np.array([0.6, 0.3, 0.1, 0.0]))
    mm = MinMax()
    assert puct_select(node, 1.25, mm) == 0  # nothing visited: the highest prior
    node.visits[:] = [3, 1, 0, 0]
    node.value_sum[:] = [0.3, 0.5, 0.0, 0.0]  # Q = 0.1, 0.5; node value 0.2
    mm.update(0.0)
    mm.update(1.0)
    # scores: 0.1 + 1.25*0.6*2/4 = 0.475; 0.5 + 1.25*0.3*2/2 = 0.875; 0.2 + 1.25*0.1*2 = 0.45
    assert puct_select(node, 1.25, mm) == 1
    assert puct_select(node, 0.0, mm) == 1  # greedy on Q
    node.prior[:] = [0.1, 0.1, 0.8, 0.0]  # now the unvisited one: 0.2 + 1.25*0.8*2 = 2.2
    assert puct_select(node, 1.25, mm) == 2  # a zero prior (index 3) is never taken


def test_targets_by_hand() -> None:
    prior = np.array([0.5, 0.25, 0.25])
    visits = np.array([3, 1, 0])
    q = np.array([0.2, 0.6, np.nan])
    np.testing.assert_allclose(mcts_targets(prior, visits, q, "visits", 0.2), [0.75, 0.25, 0.0])
    e = np.exp(np.array([0.2, 0.6]) / 0.2)
    np.testing.assert_allclose(
        mcts_targets(prior, visits, q, "q_visited", 0.2), [*(e / e.sum()), 0.0]
    )
    v = (3 * 0.2 + 0.6) / 4  # the unvisited child takes the root's value
    w = prior * np.exp(np.array([0.2, 0.6, v]) / 0.2)
    np.testing.assert_allclose(mcts_targets(prior, visits, q, "prior_q", 0.2), w / w.sum())


def test_a_temperature_whose_q_over_it_overflows_is_refused_and_the_floor_targets_the_best_child(
        tmp_path: Path, capsys) -> None:
    """At --temperature 1e-308 Q / T overflowed to +inf, which the targets' softmax took for
    'not finite', so the whole target went to the worst child; such a temperature is refused."""
    from policy.mcts import TEMPERATURE_MIN

    init = _init_ckpt(tmp_path / "init.pt")
    argv = ["train", "mcts", "--init", str(init), "--iterations", "0", "--eval-episodes", "0",
            "--temperature", "1e-308", "--out", str(tmp_path / "o")]
    assert cli_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err == "swarm train mcts: error: mcts config temperature (--temperature) must be finite and >= 1e-06, got 1e-308", err
    assert not (tmp_path / "o").exists()
    prior, visits, q = np.array([0.5, 0.5]), np.array([3, 2]), np.array([2.0, 1.0])
    for kind in ("prior_q", "q_visited"):  # at the floor the better child takes all the mass
        np.testing.assert_array_equal(mcts_targets(prior, visits, q, kind, TEMPERATURE_MIN), [1.0, 0.0])


# --- the search touches nothing; the asynchronous team -------------------------------------


def _snapshot(st: engine.WorldState) -> dict:
    out = {}
    for f in fields(st):
        v = getattr(st, f.name)
        if f.name == "paths":
            out[f.name] = [p.copy() for p in v]
        elif f.name == "heard_path":
            out[f.name] = [[p.copy() for p in row] for row in v]
        else:
            out[f.name] = copy.deepcopy(v)
    return out


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    if isinstance(a, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def _first_decisions(n_robots: int = 4, size: int = 30, until: int = 12):
    """A random-map episode with a small net policy, stopped at a follower's decision."""
    grid = set_map("train", 3, size)
    cfg = EpisodeConfig(n_robots=n_robots, max_ticks=200)
    world = engine.make_world(grid, cfg)
    st = engine.reset(world, grid.start_cells(n_robots))
    rngs = robot_rngs(5, n_robots)
    policy = make_policy(_net(), feature_spec(True))
    while True:
        for i in np.nonzero(st.due & st.alive)[0]:
            i = int(i)
            kn = engine.knowledge(st, world, i)
            if i != 0 and st.tick >= until:
                saved = copy.deepcopy(rngs[i])
                ctx = prepare(kn, cfg, rngs[i])
                if isinstance(ctx, DecisionContext) and len(ctx.cands) >= 2:
                    return st, world, rngs, ctx, policy
                rngs[i] = saved
            st = engine.commit(st, decide(kn, cfg, policy if i else None, rngs[i]))
        st = engine.step(st, world)


def test_search_leaves_state_and_streams_untouched_and_spans_followers() -> None:
    st, world, rngs, ctx, policy = _first_decisions()
    before = _snapshot(st)
    streams = [copy.deepcopy(r.bit_generator.state) for r in rngs]
    cfg = MCTSConfig(expand_max_depth=2, rollout_limit=12, mcts_iteration_num=12)
    res = search(st, world, rngs, ctx, policy, cfg)
    after = _snapshot(st)
    for name, v in before.items():
        assert _same(v, after[name]), name
    assert [r.bit_generator.state for r in rngs] == streams
    assert res.visits.sum() == 12
    # the tree: keyed by (robot, candidate) paths; the next decision can be another follower's
    assert len(res.robots) >= 2 and 0 not in res.robots
    for key, (_robot, visits, _) in res.tree.items():
        assert all(r != 0 for r, _ in key) and visits.sum() <= 12
        if key:
            assert key[0][0] == ctx.robot
    again = search(st, world, rngs, ctx, policy, cfg)
    assert again.visits.tolist() == res.visits.tolist()
    np.testing.assert_array_equal(again.target, res.target)


def test_following_decider_takes_the_search_choice_at_every_decision() -> None:
    """The teacher mode (``follow``): each decision with a choice is searched, the episode
    takes the search's best candidate, and no samples are kept."""
    from policy.mcts import SearchingDecider
    from worldsim.decision import choose

    st, world, rngs, ctx, policy = _first_decisions()
    cfg = MCTSConfig(expand_max_depth=2, rollout_limit=12, mcts_iteration_num=12, searches_per_episode=1)
    teacher = SearchingDecider(policy, world, rngs, cfg, follow=True)
    teacher.state = st
    plain = np.asarray(policy.scores(ctx), np.float64)
    for _ in range(2):  # past searches_per_episode: following searches every time
        got = teacher.scores(ctx)
        res = teacher.results[-1]
        assert choose(got) == res.best
        finite = np.isfinite(plain)
        assert np.array_equal(np.isfinite(got), finite)  # admissibility unchanged
        others = finite.copy()
        others[res.best] = False
        np.testing.assert_array_equal(got[others], plain[others])
    assert len(teacher.results) == 2 and teacher.samples == []


def test_episode_following_the_search_is_deterministic() -> None:
    cfg = _job_cfg()
    job = episode_jobs(cfg, 1, _net(), feature_spec(True))[0]
    a = search_episode(job, follow_search=True, keep_results=True)
    b = search_episode(job, follow_search=True, keep_results=True)
    assert a.searches > cfg.searches_per_episode  # not capped like the training searches
    assert a.samples == [] and (a.ticks, a.ret) == (b.ticks, b.ret)
    assert [r.best for r in a.results] == [r.best for r in b.results]


def _job_cfg(**kw) -> MCTSConfig:
    base = {
        "init": "unused.pt",
        "n_robots": (3, 4),
        "map_size": 24,
        "episodes": 2,
        "max_ticks": 60,
        "searches_per_episode": 2,
        "search_every": 3,
        "mcts_iteration_num": 6,
        "expand_max_depth": 2,
        "rollout_limit": 10,
    }
    return MCTSConfig(**{**base, **kw})


def test_episode_with_searches_is_the_policy_episode_and_deterministic() -> None:
    cfg = _job_cfg()
    net = _net()
    job = episode_jobs(cfg, 1, net, feature_spec(True))[1]
    a = search_episode(job, keep_results=True)
    b = search_episode(job, keep_results=True)
    assert a.searches == 2 and len(a.samples) == 2  # proves the searches ran
    for ra, rb in zip(a.results, b.results, strict=True):
        assert ra.visits.tolist() == rb.visits.tolist()
        np.testing.assert_array_equal(ra.target, rb.target)
    for sa, sb in zip(a.samples, b.samples, strict=True):
        np.testing.assert_array_equal(sa.target, sb.target)
        np.testing.assert_array_equal(sa.x, sb.x)
    # the samples are labelled with the searches' targets, which the searches moved off the prior
    for smp, r in zip(a.samples, a.results, strict=True):
        np.testing.assert_allclose(smp.target, np.maximum(np.log(r.target), LOG_FLOOR), rtol=1e-6)
    assert any(np.abs(r.target - r.prior).max() > 1e-3 for r in a.results)
    # searching changes nothing in the episode: the same as run_episode with the policy
    from policy.imitation import RewardTracker

    tr = RewardTracker(job.ep.n_robots, job.ep.sensor.area)
    plain = run_episode(
        set_map("train", job.map_index, job.map_size),
        job.ep,
        make_policy(net, job.spec),
        seed=job.seed,
        on_tick=tr.on_tick,
        on_decision=tr.on_decision,
    )
    assert (a.ticks, a.ret) == (plain.metrics.ticks, tr.episode_return())
    assert a.ticks > 0


def test_pool_workers_give_the_same_outcomes() -> None:
    cfg = _job_cfg(searches_per_episode=1)
    jobs = episode_jobs(cfg, 1, _net(), feature_spec(True))
    with Runner(1) as one:
        local = list(one.imap(search_episode, jobs))
    with Runner(2, "spawn") as two:
        pooled = list(two.imap(search_episode, jobs))
    for x, y in zip(local, pooled, strict=True):
        assert (x.episode, x.ticks, x.ret, x.searches) == (y.episode, y.ticks, y.ret, y.searches)
        for sx, sy in zip(x.samples, y.samples, strict=True):
            np.testing.assert_array_equal(sx.target, sy.target)
    assert sum(x.searches for x in local) == 2


# --- training ----------------------------------------------------------------------------


def _init_ckpt(path: Path) -> Path:
    net = _net(hidden=16, seed=1)
    return save_checkpoint(path, net, net.cfg, feature_spec(True), {"trainer": "test", "round": 0})


def _train_cfg(tmp: Path, init: Path, **kw) -> MCTSConfig:
    return _job_cfg(
        init=str(init),
        out=str(tmp),
        iterations=1,
        epochs=2,
        batch_size=4,
        eval_episodes=1,
        eval_robots=3,
        eval_max_ticks=40,
        workers=1,
        progress=False,
        searches_per_episode=3,
        search_every=1,
        **kw,
    )


def test_training_smoke_changes_weights_and_keeps_loss_finite(tmp_path: Path) -> None:
    init = _init_ckpt(tmp_path / "init.pt")
    cfg = _train_cfg(tmp_path / "run", init)
    res = train_mcts(cfg)
    assert [h["iteration"] for h in res.history] == [0, 1]
    row = res.history[1]
    assert row["new_samples"] == row["searches"] == 6
    assert math.isfinite(row["loss"]) and math.isfinite(row["loss_before"])
    assert math.isfinite(row["eval_return"]) and math.isfinite(res.history[0]["eval_return"])
    net0, *_ = load_checkpoint(init)
    net1, _, _, meta = load_checkpoint(res.checkpoint)
    moved = sum(
        float((a - b).abs().sum())
        for a, b in zip(net0.state_dict().values(), net1.state_dict().values(), strict=True)
    )
    assert moved > 0
    assert meta["trainer"] == "mcts" and meta["iteration"] == 1
    assert meta["mcts_config"]["mcts_iteration_num"] == 6 and meta["init_checkpoint"][
        "path"
    ] == str(init)
    assert len(meta["init_checkpoint"]["sha256"]) == 64
    with (tmp_path / "run" / "train_log.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == LOG_COLUMNS and [r["iteration"] for r in rows] == ["0", "1"]
    # resume: a second iteration continues from the saved one and matches a straight run
    train_mcts(replace(cfg, iterations=2, resume=True))
    straight = train_mcts(replace(cfg, iterations=2, out=str(tmp_path / "straight")))
    with (tmp_path / "run" / "train_log.csv").open() as fh:
        resumed = list(csv.DictReader(fh))
    with (tmp_path / "straight" / "train_log.csv").open() as fh:
        direct = list(csv.DictReader(fh))
    keep = ("iteration", "n_samples", "loss", "eval_return", "loss_before")
    assert [[r[k] for k in keep] for r in resumed] == [[r[k] for k in keep] for r in direct]
    assert len(straight.history) == 3
    # resuming a finished run trains nothing, and says so
    said: list[str] = []
    again = train_mcts(replace(cfg, iterations=1, resume=True), log=said.append)
    assert len(again.history) == 3 and said[-1] == (
        f"nothing to train: '{tmp_path / 'run'}' holds iterations 0..2 and --iterations 1 asks for no more; "
        "raise --iterations to go on")
    # the --init file moved away: a resume goes on from policy.pt, keeping the recorded init;
    # another file in its place is refused
    sha = meta["init_checkpoint"]["sha256"]
    Path(init).rename(tmp_path / "moved.pt")
    said.clear()
    third = train_mcts(replace(cfg, iterations=3, resume=True), log=said.append)
    assert len(third.history) == 4 and any("is not there any more; resuming from" in m for m in said), said
    assert load_checkpoint(third.checkpoint)[3]["init_checkpoint"]["sha256"] == sha
    other = _net(hidden=16, seed=2)
    save_checkpoint(Path(init), other, other.cfg, feature_spec(True), {"trainer": "test", "round": 0})
    from worldsim.errors import InputError

    with pytest.raises(InputError, match="is not the file this run started from"):
        train_mcts(replace(cfg, iterations=4, resume=True))


def test_cli_mcts_help_and_bad_input(tmp_path: Path, capsys) -> None:
    with pytest.raises(SystemExit) as e:
        cli_main(["train", "mcts", "--help"])
    assert e.value.code == 0
    assert "--iters-per-search" in capsys.readouterr().out
    init = _init_ckpt(tmp_path / "init.pt")
    bad = [
        ["--init", str(tmp_path / "missing.pt")],
        ["--init", str(init), "--depth", "0"],
        ["--init", str(init), "--workers", "0"],
        ["--init", str(init), "--robots", "1,3"],
        ["--init", str(init), "--rollout", "-3"],
        # no upper bound: --iters-per-search 10**20 searched until it was killed
        ["--init", str(init), "--iters-per-search", "100000000000000000000"],
        ["--init", str(init), "--rollout", "1000001"],
        ["--init", str(init), "--depth", "1001"],
    ]
    for args in bad:
        assert cli_main(["train", "mcts", *args, "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and "error" in err, err
        assert args[-2] in err or args[-2] == "--init", err  # the flag at fault is named
    assert not (tmp_path / "o").exists()
    with pytest.raises(SystemExit) as e:  # argparse: a malformed list
        cli_main(["train", "mcts", "--init", str(init), "--robots", "a,b"])
    assert e.value.code == 2
    assert capsys.readouterr().err.strip().count("\n") == 0
    ok = [
        "train",
        "mcts",
        "--init",
        str(init),
        "--out",
        str(tmp_path / "run"),
        "--iterations",
        "0",
        "--size",
        "24",
        "--eval-episodes",
        "1",
        "--eval-robots",
        "3",
        "--workers",
        "1",
    ]
    assert cli_main(ok) == 0
    assert (tmp_path / "run" / "state.json").is_file()
    assert cli_main(ok) == 2  # the folder holds a run: --resume or another --out
    assert "--resume" in capsys.readouterr().err


@pytest.mark.timeout(180)
@pytest.mark.parametrize(("how", "settle_s"), [("SIGTERM", 2.0), ("SIGTERM to the group", 2.0), ("SIGTERM to the group", 0.5), ("Ctrl-C", 2.0), ("Ctrl-C", 0.0)])
def test_a_stopped_training_run_ends_its_pool_in_one_line(tmp_path: Path, how: str, settle_s: float) -> None:
    """`swarm train mcts` on a pool: SIGTERM or Ctrl-C (which reaches the workers too, also
    while they still import) ends the pool, no worker prints a traceback, exit 130, and no
    worker is left."""
    from runtime_helpers import stop_a_pool_command

    init = _init_ckpt(tmp_path / "init.pt")
    text = stop_a_pool_command(["train", "mcts", "--init", str(init), "--workers", "2", "--iterations", "50",
                                "--episodes", "8", "--size", "40", "--out", str(tmp_path / "o")], tmp_path, how,
                               settle_s=settle_s)
    assert text.rstrip().endswith("swarm train mcts: interrupted"), text[-500:]


def test_an_iteration_without_samples_says_not_trained(tmp_path: Path) -> None:
    """One search, one sample, too few to train on: the iteration line says so rather than
    'loss nan (before nan)'."""
    said: list[str] = []
    cfg = replace(_train_cfg(tmp_path / "run", _init_ckpt(tmp_path / "init.pt")), episodes=1,
                  searches_per_episode=1)
    res = train_mcts(cfg, log=said.append)
    assert res.history[1]["new_samples"] == 1 and res.history[1]["loss"] is None  # NaN, as the JSON state holds it
    line = [s for s in said if s.startswith("iteration 1: 1 new samples")]
    assert len(line) == 1 and "1 new samples" in line[0] and ", not trained, eval return" in line[0]
    assert "nan" not in line[0].split("eval return")[0]


def test_a_full_disk_after_the_checkpoint_was_written_keeps_the_run_resumable(tmp_path: Path, monkeypatch) -> None:
    """The disk filling after policy.pt was replaced but before state.json: --resume refused
    the run ('checkpoint ... is from iteration 1, the state says 0; start a new run')."""
    import errno

    import policy.mcts as mcts

    cfg = replace(_train_cfg(tmp_path / "run", _init_ckpt(tmp_path / "init.pt")), iterations=0)
    train_mcts(cfg)
    before = {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir()}

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(mcts, "_write_log", full)
    with pytest.raises(OSError):
        train_mcts(replace(cfg, iterations=1, resume=True))
    assert {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir()} == before  # no staged file left
    monkeypatch.undo()
    res = train_mcts(replace(cfg, iterations=1, resume=True))
    assert [h["iteration"] for h in res.history] == [0, 1]

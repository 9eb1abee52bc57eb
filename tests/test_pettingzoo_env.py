"""The PettingZoo adapter passes PettingZoo's own API test and plays a real episode."""

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from worldsim.config import CommConfig, EpisodeConfig, GoalConfig
from worldsim.maps import make_map
from worldsim.pettingzoo_env import ExplorationParallelEnv


def _env(n=3, max_ticks=400, **kw):
    grid = make_map("random", seed=1, size=40)
    cfg = EpisodeConfig(n_robots=n, max_ticks=max_ticks, goals=GoalConfig(k_max=16, n_regular=6))
    return ExplorationParallelEnv(grid, cfg, seed=0, **kw)


def test_parallel_api_test_passes():
    parallel_api_test(_env(), num_cycles=200)


def test_episode_runs_to_the_end_with_masked_actions():
    env = _env(n=4, max_ticks=600)
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(0)
    steps, due_seen, total = 0, 0, 0.0
    while env.agents:
        acts = {}
        for a in env.agents:
            m = obs[a]["action_mask"]
            due_seen += int(obs[a]["due"][0])
            acts[a] = int(rng.choice(np.nonzero(m)[0])) if m.any() else 0
            if obs[a]["due"][0]:
                assert m.any(), "a due agent must have at least one legal action"
        obs, rew, term, trunc, _ = env.step(acts)
        total += sum(rew.values())
        steps += 1
        assert steps < 2000
    assert steps > 5 and due_seen >= steps
    assert env.world_state.done
    assert all(term.values()) or all(trunc.values()), "the last step ends every agent"
    assert np.isfinite(total)


def test_same_seed_same_rollout():
    def roll():
        env = _env()
        obs, _ = env.reset(seed=5)
        out = []
        while env.agents:
            acts = {a: int(np.argmax(obs[a]["action_mask"])) for a in env.agents}
            obs, rew, *_ = env.step(acts)
            out.append((env.world_state.tick, tuple(sorted(rew.items()))))
        return out

    a, b = roll(), roll()
    assert len(a) > 5
    assert a == b


def test_the_seed_varies_the_robots_random_streams():
    """reset(seed=s) reseeds the regular goals sampled among the candidates (README): another
    seed shows other candidates on the same map, and a seed given to reset counts as one given
    to the constructor."""

    def observed(env, seed=None, steps=6):
        obs, _ = env.reset(seed=seed)
        seen = []
        for _ in range(steps):
            if not env.agents:
                break
            seen.append(tuple(np.asarray(obs[a]["candidates"]).tobytes() for a in sorted(obs)))
            obs, *_ = env.step({a: int(np.argmax(obs[a]["action_mask"])) for a in env.agents})
        return seen

    base = observed(_env(), seed=0)
    assert len(base) == 6 and observed(_env(), seed=0) == base
    assert all(observed(_env(), seed=s) != base for s in (1, 2, 3))
    made = ExplorationParallelEnv(make_map("random", seed=1, size=40), _env().cfg, seed=2)
    assert observed(made) == observed(_env(), seed=2)


def test_state_is_the_team_map_and_render_mode_is_set():
    env = _env()
    env.reset(seed=1)
    st = env.state()
    assert env.render_mode is None
    assert st.shape == env.state_space.shape and env.state_space.contains(st)
    assert (st == env.world_state.team).all() and st is not env.world_state.team
    assert (st > 0).any()  # the first scan


def test_invalid_actions_raise_when_asked_and_unknown_agents_always():
    import pytest

    env = _env(invalid_action="raise")
    obs, _ = env.reset(seed=2)
    due = [a for a in env.agents if obs[a]["due"][0]]
    assert due
    masked = [int(k) for k in np.nonzero(obs[due[0]]["action_mask"] == 0)[0]]
    assert masked, "the test needs a masked action"
    with pytest.raises(ValueError, match="is not one of its"):
        env.step({due[0]: masked[0]})
    with pytest.raises(ValueError, match="is not one of its"):
        env.step({})  # a due agent without an action
    with pytest.raises(ValueError, match="not agents of this env"):
        _env().step({"robot_7": 0})
    with pytest.raises(ValueError, match="invalid_action"):
        _env(invalid_action="ignore")


def test_an_action_that_is_no_integer_is_a_type_error_not_some_candidate():
    import pytest

    for how in ("first", "raise"):
        env = _env(invalid_action=how)
        obs, _ = env.reset(seed=2)
        due = next(a for a in env.agents if obs[a]["due"][0])
        others = {a: 0 for a in env.agents if obs[a]["due"][0] and a != due}  # good ones beside the bad
        start = (env.world_state.tick, env.world_state.n_decisions)
        for bad in (1.5, True, "x", [0], np.array([0, 1]), np.array(1.0), np.bool_(True)):
            with pytest.raises(TypeError, match="must be an integer candidate index"):
                env.step({**others, due: bad})
        assert (env.world_state.tick, env.world_state.n_decisions) == start  # a refused step changed nothing
        import torch

        for kind in (np.int64(0), np.array(0), np.array([0]), torch.tensor(0)):  # integers, as a policy gives them
            before = env.world_state.n_decisions
            obs, *_ = env.step({a: kind for a in env.agents if obs[a]["due"][0]})
            assert env.world_state.n_decisions > before  # taken
    with pytest.raises(RuntimeError, match="before reset"):
        _env().step({})


def test_rewards_are_the_papers_as_swarm_eval_sums_them(monkeypatch):
    """Each agent's rewards over an episode sum to its decisions' rewards as
    policy.imitation.decision_rewards (swarm eval's return) gives them, from the same episode's
    ticks: the area the robot itself added to the team map, and -0.5 for a segment that split a
    connected team. The env used to credit every agent with the whole team map's growth (the
    leader's and the other followers' scans, walls too) and to charge the split the candidate's
    forward prediction foresaw: about 5x the return, and the same for every agent."""
    import types

    import worldsim.pettingzoo_env as pz
    from policy.imitation import RewardTracker
    from worldsim import engine

    def episode(how, mp, max_ticks, pacing):
        cfg = EpisodeConfig(n_robots=4, max_ticks=max_ticks, goals=GoalConfig(k_max=16, n_regular=6),
                            pacing=pacing, comm=CommConfig(rho=10.0))
        tracker = RewardTracker(4, cfg.sensor.area)

        def commit(st, d):
            st = engine.commit(st, d)
            tracker.on_decision(st, d)
            return st

        def step(st, world):
            st = engine.step(st, world)
            tracker.on_tick(st)
            return st

        spy = types.SimpleNamespace(**{**vars(engine), "commit": commit, "step": step})
        monkeypatch.setattr(pz, "engine", spy)
        env = ExplorationParallelEnv(make_map(mp, seed=2, size=40), cfg, seed=0)
        obs, _ = env.reset(seed=1)
        rng = np.random.default_rng(0)
        got = dict.fromkeys(env.possible_agents, 0.0)
        while env.agents:
            acts = {a: how(o, rng) for a, o in obs.items() if o["due"][0]}
            obs, rew, *_ = env.step(acts)
            assert all(type(v) is float for v in rew.values())
            for a, v in rew.items():
                got[a] += v
        monkeypatch.undo()
        want = dict.fromkeys(env.possible_agents, 0.0)
        rows = [i for _, i in tracker.decisions if i != 0]
        for i, r in zip(rows, tracker.rewards(), strict=True):
            want[f"robot_{i}"] += r
        return got, want, env.world_state

    first = lambda o, rng: 0  # noqa: E731
    pick = lambda o, rng: int(rng.choice(np.nonzero(o["action_mask"])[0]))  # noqa: E731
    splits = 0
    for how, mp, max_ticks, pacing in ((first, "random", 400, "all"), (pick, "maze", 400, "off"),
                                       (pick, "office", 60, "all")):
        got, want, st = episode(how, mp, max_ticks, pacing)
        assert got == pytest.approx(want, abs=1e-9), (mp, got, want)
        assert len(set(np.round(list(got.values()), 6))) > 1  # each agent its own share
        splits += st.n_disconnections
    assert splits > 0, "the test needs an episode whose team splits"
    assert st.done_reason == "tick cap"


def test_a_bad_seed_is_one_line_error_and_state_before_reset_says_reset():
    """A negative, fractional, text or bool seed is refused by name, at the constructor or at
    reset (numpy's 'expected non-negative integer' came from deep in SeedSequence at the first
    reset; True ran as seed 1); state() before reset() says so, as step() does."""
    from worldsim.errors import InputError
    from worldsim.runner import run_episode

    for bad in (-1, 1.5, 2.0, "0", True):
        with pytest.raises(InputError, match="seed must be a non-negative integer"):
            _env().reset(seed=bad)
        with pytest.raises(InputError, match="seed must be a non-negative integer"):
            ExplorationParallelEnv(make_map("random", seed=1, size=40), _env().cfg, seed=bad)
    with pytest.raises(InputError, match="seed must be a non-negative integer"):
        run_episode(make_map("random", seed=1, size=30), EpisodeConfig(n_robots=3), None, seed=-1)
    a, b = _env().reset(seed=np.int64(3))[0], _env().reset(seed=3)[0]  # a numpy integer is a seed
    assert all(np.array_equal(a[k]["candidates"], b[k]["candidates"]) for k in a)
    with pytest.raises(RuntimeError, match="before reset"):
        _env().state()


def test_agents_that_choose_as_a_decider_play_that_deciders_episode():
    """Followers due on one tick choose one after the other, each seeing the earlier choices,
    as in run_episode (and the world node): the env, played by the expert's choices, is the
    expert's episode. Prepared all at once, the later robot planned without the earlier
    robot's new path: on this map the expert's team took 80 ticks in the env, 64 in swarm sim."""
    from worldsim.baselines import make_decider
    from worldsim.decision import choose
    from worldsim.runner import run_episode

    for spec, mp in (("expert", "random"), ("greedy-conn", "maze")):
        grid, cfg = make_map(mp, seed=1, size=40), EpisodeConfig(n_robots=4, max_ticks=600)
        decider = make_decider(spec)
        want = run_episode(grid, cfg, decider, seed=0).state
        env = ExplorationParallelEnv(grid, cfg, seed=0, invalid_action="raise")
        obs, _ = env.reset()
        while env.agents:
            due = [a for a, o in obs.items() if o["due"][0]]
            assert len(due) == 1
            ctx = env._ctx[int(due[0].split("_")[1])]
            obs, *_ = env.step({due[0]: choose(np.asarray(decider.scores(ctx), np.float64))})
        got = env.world_state
        assert (got.tick, got.n_decisions, got.done_reason) == (want.tick, want.n_decisions, want.done_reason), spec
        assert np.array_equal(got.pos, want.pos) and np.array_equal(got.team, want.team)
        np.testing.assert_array_equal(got.travelled, want.travelled)


def test_reset_without_a_seed_replays_the_last_seed_given():
    """As the module says: the env's map and starts are fixed, and reset() replays the last
    seed (a new episode needs reset(seed=...))."""

    def play(env, **reset_kw) -> list:
        obs, _ = env.reset(**reset_kw)
        rng, seen = np.random.default_rng(0), []
        while env.agents:
            acts = {a: int(rng.choice(np.nonzero(o["action_mask"])[0])) if o["action_mask"].any() else 0
                    for a, o in obs.items()}
            obs, *_ = env.step(acts)
            seen.append(env.world_state.pos.tolist())
        return seen

    env = _env(n=3, max_ticks=150)
    first = play(env, seed=3)
    assert play(env) == first and play(env) == first
    assert play(_env(n=3, max_ticks=150), seed=3) == first  # a fresh env given that seed: the same episode

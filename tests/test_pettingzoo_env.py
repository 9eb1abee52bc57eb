"""The PettingZoo adapter passes PettingZoo's own API test and plays a real episode."""

import numpy as np
from pettingzoo.test import parallel_api_test

from worldsim.config import EpisodeConfig, GoalConfig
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
        before = env.world_state.tick
        import torch

        kinds = [np.int64(0), np.array(0), np.array([0]), torch.tensor(0)]  # integers, as a policy gives them
        env.step({a: kinds[k % len(kinds)] for k, a in enumerate(a for a in env.agents if obs[a]["due"][0])})
        assert env.world_state.tick > before
    with pytest.raises(RuntimeError, match="before reset"):
        _env().step({})

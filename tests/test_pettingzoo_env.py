"""The PettingZoo adapter passes PettingZoo's own API test and plays a real episode."""

import numpy as np
from pettingzoo.test import parallel_api_test

from worldsim.config import EpisodeConfig, GoalConfig
from worldsim.maps import make_map
from worldsim.pettingzoo_env import ExplorationParallelEnv


def _env(n=3, max_ticks=400):
    grid = make_map("random", seed=1, size=40)
    cfg = EpisodeConfig(n_robots=n, max_ticks=max_ticks, goals=GoalConfig(k_max=16, n_regular=6))
    return ExplorationParallelEnv(grid, cfg, seed=0)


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
    assert env.state.done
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
            out.append((env.state.tick, tuple(sorted(rew.items()))))
        return out

    a, b = roll(), roll()
    assert len(a) > 5
    assert a == b

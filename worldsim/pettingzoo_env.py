"""A PettingZoo ``ParallelEnv`` over the engine, for RL users.

Agents are the followers ``robot_1 … robot_{n-1}``; the leader explores greedily inside
the env. Decisions are asynchronous: at each ``step`` only the followers flagged ``due`` in
their observation choose (their action is a candidate index, masked by ``action_mask``);
the other agents' actions are ignored. The env then runs ticks until a follower is due
again or the episode ends. Followers due on one tick choose one per step, in id order, each
seeing the earlier ones' choices, as :func:`worldsim.runner.run_episode`'s robots do: an
agent that takes the candidate a decider scores best plays that decider's episode.

Observation per agent (``Dict``):
  * ``candidates`` (K_max, 8) float32 per candidate: goal row/H, goal col/W, ticks to it /
    (H+W), is frontier, predicted new cells at the goal / sensor area, predicted graph
    connected on the way, connected to the leader on arrival, reconnect distance / rho.
  * ``action_mask`` (K_max,) int8, ``due`` (1,) int8.
An action outside a due agent's mask (or none given) takes its first candidate, as
PettingZoo's API test, which samples the whole action space, needs; ``invalid_action="raise"``
makes it a ``ValueError`` instead, to catch an agent that ignores the mask. An action for
an agent that is not one of ``possible_agents`` is always a ``ValueError``.
``state()`` is the team's map (``state_space``: (H, W) uint8, 0 unknown, 1 free, 2 wall);
the engine's whole state is ``world_state``.
Episodes: the env holds one map and its start cells, so the robots' random streams are all an
episode's seed changes. ``reset(seed=s)`` plays seed ``s`` (the episode ``run_episode`` plays
for that seed), and ``reset()`` without one replays the last seed given (the constructor's
``seed`` at first) rather than drawing a new one: pass a seed, or make an env per map, for
other episodes.
Reward per decision: the paper's (:func:`policy.imitation.decision_rewards`, what ``swarm
eval`` sums as the return). A follower's decision at tick ``t`` owns the ticks up to its next
decision (or the end): -0.1 (credited with the action), then, at its next decision or the
end, + the area the robot itself newly added to the team map in those ticks / (0.5 * sensor
area) (a cell several robots saw first on one tick is split between them), -0.5 if the comm
graph was connected at ``t`` and split at some tick of them. A decision the env takes for a
follower with nothing to choose (no candidate: it idles) is one too, credited to that agent.
So an agent's rewards over an episode sum to its decisions' rewards in ``swarm eval``'s sense.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from worldsim import engine
from worldsim.config import EpisodeConfig
from worldsim.decision import Decision, DecisionContext, decide, finish, prepare
from worldsim.metrics import team_gain
from worldsim.runner import check_seed, robot_rngs

N_FEATURES = 8


class ExplorationParallelEnv(ParallelEnv):
    metadata: ClassVar[dict] = {"name": "swarm_exploration_v0", "render_modes": []}

    def __init__(self, grid, cfg: EpisodeConfig | None = None, seed: int = 0, invalid_action: str = "first"):
        if invalid_action not in ("first", "raise"):
            raise ValueError(f"invalid_action must be 'first' or 'raise', got {invalid_action!r}")
        self.invalid_action = invalid_action
        self.render_mode = None
        self.grid = grid
        self.cfg = cfg or EpisodeConfig()
        self.cfg.validate()
        self.world = engine.make_world(grid, self.cfg)
        n = self.cfg.n_robots
        self.possible_agents = [f"robot_{i}" for i in range(1, n)]
        self.agents: list[str] = []
        self._seed = check_seed(seed)
        self._k = self.cfg.goals.k_max
        self._obs_spaces: dict[str, spaces.Space] = {}
        self._act_spaces: dict[str, spaces.Space] = {}

    def observation_space(self, agent: str) -> spaces.Space:
        """The same space object on every call (PettingZoo requires it)."""
        if agent not in self._obs_spaces:
            self._obs_spaces[agent] = spaces.Dict(
                {
                    "candidates": spaces.Box(-np.inf, np.inf, (self._k, N_FEATURES), np.float32),
                    "action_mask": spaces.Box(0, 1, (self._k,), np.int8),
                    "due": spaces.Box(0, 1, (1,), np.int8),
                }
            )
        return self._obs_spaces[agent]

    @property
    def state_space(self) -> spaces.Space:
        return spaces.Box(0, 2, self.world.occupied.shape, np.uint8)

    def state(self) -> np.ndarray:
        """The global state: a copy of the team's map (what the robots know together)."""
        if not hasattr(self, "world_state"):
            raise RuntimeError("state() before reset(): call env.reset(seed=...) first")
        return self.world_state.team.copy()

    def action_space(self, agent: str) -> spaces.Space:
        if agent not in self._act_spaces:
            self._act_spaces[agent] = spaces.Discrete(self._k)
        return self._act_spaces[agent]

    # --- episode ---------------------------------------------------------------------

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._seed = check_seed(seed)
        self.agents = list(self.possible_agents)
        self._rngs = robot_rngs(self._seed, self.cfg.n_robots)
        self.world_state = engine.reset(self.world, self.grid.start_cells(self.cfg.n_robots))
        self._ctx: dict[int, DecisionContext] = {}
        self._owed: dict[int, float] = {}  # reward earned by each follower since the last step
        self._segment: dict[int, list] = {}  # follower -> [new area, connected at its decision, split since]
        self._advance()
        return self._observations(), {a: {} for a in self.agents}

    def step(self, actions: dict):
        if unknown := sorted(set(actions) - set(self.possible_agents)):
            raise ValueError(f"actions for {unknown}, which are not agents of this env: {self.possible_agents}")
        if not hasattr(self, "_ctx"):
            raise RuntimeError("step() before reset(): call env.reset(seed=...) first")
        chosen = {}  # every action checked before any is applied: a refused step changes nothing
        for i, ctx in self._ctx.items():
            a = f"robot_{i}"
            act = actions.get(a)
            k = _candidate_index(a, act)
            if not 0 <= k < len(ctx.cands):
                if self.invalid_action == "raise":
                    raise ValueError(f"{a} is due and its action {act!r} is not one of its {len(ctx.cands)} "
                                     "unmasked candidates (see its action_mask)")
                k = 0  # a masked action falls back to the first candidate
            chosen[i] = k
        for i, ctx in list(self._ctx.items()):
            self._decided(i)
            self.world_state = engine.commit(self.world_state, finish(ctx, chosen[i]))
        self._ctx = {}
        self._advance()
        done = self.world_state.done
        trunc = done and self.world_state.done_reason == "tick cap"
        if done:
            for i in list(self._segment):
                self._close(i)
        rewards = {a: self._owed.pop(int(a.split("_")[1]), 0.0) for a in self.agents}
        terms = {a: done and not trunc for a in self.agents}
        truncs = {a: trunc for a in self.agents}
        obs = self._observations()
        infos = {a: {"tick": self.world_state.tick} for a in self.agents}
        if done:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    # --- internals -------------------------------------------------------------------

    def _decided(self, i: int) -> None:
        """Follower ``i`` decides now: its previous decision's segment ends, a new one begins."""
        self._close(i)
        self._owed[i] = self._owed.get(i, 0.0) - 0.1
        self._segment[i] = [0.0, bool(self.world_state.connected), False]

    def _close(self, i: int) -> None:
        if i not in self._segment:
            return
        area, connected, split = self._segment.pop(i)
        reward = area / (0.5 * self.cfg.sensor.area) - (0.5 if connected and split else 0.0)
        self._owed[i] = self._owed.get(i, 0.0) + float(reward)

    def _ticked(self, before: engine.WorldState, st: engine.WorldState) -> None:
        gain = team_gain(before.team, st.team, st.new_cells, self.cfg.n_robots)
        for i, seg in self._segment.items():
            seg[0] += gain[i]
            seg[2] = seg[2] or not st.connected

    def _advance(self) -> None:
        """Run the leader and ticks until a follower is due (with candidates) or done: the
        first due in id order; a later one due on the same tick is prepared once it has chosen."""
        st, world = self.world_state, self.world
        while not st.done:
            for i in np.nonzero(st.due & st.alive)[0]:
                i = int(i)
                if i in self._ctx:
                    continue
                kn = engine.knowledge(st, world, i)
                if i == world.leader:
                    st = engine.commit(st, decide(kn, self.cfg, None, self._rngs[i]))
                    continue
                ctx = prepare(kn, self.cfg, self._rngs[i])
                if isinstance(ctx, Decision):  # nothing to choose: a decision all the same
                    self.world_state = st
                    self._decided(i)
                    st = engine.commit(st, ctx)
                else:  # the others due decide after it, seeing its choice (run_episode's order)
                    self._ctx[i] = ctx
                    break
            if self._ctx:
                break
            before, st = st, engine.step(st, world)
            self._ticked(before, st)
        self.world_state = st

    def _observations(self) -> dict:
        h, w = self.world.occupied.shape
        obs = {}
        for a in self.agents:
            i = int(a.split("_")[1])
            feats = np.zeros((self._k, N_FEATURES), np.float32)
            mask = np.zeros(self._k, np.int8)
            ctx = self._ctx.get(i)
            if ctx is not None:
                c = ctx.cands
                k = len(c)
                feats[:k, 0] = c.cells[:, 0] / h
                feats[:k, 1] = c.cells[:, 1] / w
                feats[:k, 2] = c.dist / (h + w)
                feats[:k, 3] = c.is_frontier
                feats[:k, 4] = ctx.gains[:, i] / self.cfg.sensor.area
                feats[:k, 5] = ctx.team_connected_along
                feats[:k, 6] = ctx.leader_connected
                feats[:k, 7] = np.minimum(ctx.reconnect_distance, 10 * self.cfg.comm.rho) / self.cfg.comm.rho
                mask[:k] = 1
            obs[a] = {"candidates": feats, "action_mask": mask, "due": np.array([ctx is not None], np.int8)}
        return obs


def _candidate_index(agent: str, act) -> int:
    """An action as a candidate index: an integer (Python, numpy or torch, or an array or
    tensor holding one integer); None = no action (-1). Anything else (1.5, True, "x", two
    numbers) is a TypeError: no rounding or truncating into some candidate."""
    import operator

    if act is None:
        return -1
    bad = TypeError(f"{agent}'s action must be an integer candidate index (see its action_mask), "
                    f"got {act!r} ({type(act).__name__})")
    if getattr(act, "ndim", 0):  # an array or a tensor: one number in it
        size = act.numel() if hasattr(act, "numel") else getattr(act, "size", 0)
        if size != 1:
            raise bad
        act = act.reshape(())
    if isinstance(act, bool | np.bool_) or "bool" in str(getattr(act, "dtype", "")):
        raise bad
    try:
        return operator.index(act)
    except TypeError:
        raise bad from None

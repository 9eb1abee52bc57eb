"""The in-process episode runner (training, benchmarks, ``swarm sim``).

It drives :mod:`worldsim.engine` exactly as the distributed world node does: between ticks,
the due robots decide in id order, each with its own random stream.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from worldsim import engine
from worldsim.config import EpisodeConfig
from worldsim.decision import Decider, Decision, decide
from worldsim.errors import InputError
from worldsim.metrics import EpisodeMetrics, reach_bound, sweep_bound


def check_seed(seed: int) -> int:
    """``seed`` as an int; a one-line InputError unless it is a non-negative integer (numpy's
    own error for -1 or 1.5 came from deep inside SeedSequence, and True passed as 1)."""
    if isinstance(seed, bool | np.bool_) or not isinstance(seed, int | np.integer) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r} ({type(seed).__name__})")
    return int(seed)


def robot_rngs(seed: int, n: int) -> list[np.random.Generator]:
    """One independent stream per robot, the same in-process and in robot processes."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence(check_seed(seed)).spawn(n)]


@dataclass
class Trajectory:
    pos: list[np.ndarray] = field(default_factory=list)  # per tick (n, 2)
    decisions: list[tuple[int, int, int, int, int]] = field(default_factory=list)
    """(tick, robot, goal row, goal col, candidate index)."""
    connected: list[bool] = field(default_factory=list)

    def as_arrays(self) -> dict[str, np.ndarray]:
        return {
            "pos": np.stack(self.pos),
            "decisions": np.array(self.decisions, np.int64).reshape(-1, 5),
            "connected": np.array(self.connected, bool),
        }


@dataclass
class EpisodeResult:
    metrics: EpisodeMetrics
    state: engine.WorldState
    trajectory: Trajectory | None


DecisionHook = Callable[[engine.WorldState, Decision], None]


def decide_due(
    st: engine.WorldState,
    world: engine.World,
    deciders: Mapping[int, Decider | None],
    rngs: list[np.random.Generator],
    on_decision: DecisionHook | None = None,
) -> engine.WorldState:
    """Every due robot decides, in id order, each seeing the previous robots' choices."""
    for i in np.nonzero(st.due & st.alive)[0]:
        kn = engine.knowledge(st, world, int(i))
        d = decide(kn, world.cfg, deciders.get(int(i)), rngs[int(i)])
        st = engine.commit(st, d)
        if on_decision is not None:
            on_decision(st, d)
    return st


def run_episode(
    grid,
    cfg: EpisodeConfig,
    decider: Decider | Mapping[int, Decider],
    seed: int = 0,
    record: bool = False,
    on_tick: Callable[[engine.WorldState], None] | None = None,
    on_decision: DecisionHook | None = None,
    map_name: str | None = None,
) -> EpisodeResult:
    """Run one episode on ``grid`` (a GridMap) and return its metrics (and trajectory)."""
    t0 = time.perf_counter()
    world = engine.make_world(grid, cfg)
    starts = grid.start_cells(cfg.n_robots)
    st = engine.reset(world, starts)
    deciders = dict(decider) if isinstance(decider, Mapping) else {i: decider for i in range(1, cfg.n_robots)}
    for i, d in deciders.items():  # checked now: a nameless one failed when the episode had run
        if d is not None and not (callable(getattr(d, "scores", None)) and isinstance(getattr(d, "name", None), str)):
            raise TypeError(f"robot {i}'s decider {d!r} is not a Decider (a str name and scores(ctx)); for a spec "
                            "such as 'greedy-conn' pass swarm.deciders.resolve_decider(spec)")
    rngs = robot_rngs(seed, cfg.n_robots)
    traj = Trajectory() if record else None
    seen0 = int(np.count_nonzero((st.team == 1) & world.reachable))

    def log_decision(s: engine.WorldState, d: Decision) -> None:
        if traj is not None:
            traj.decisions.append((s.tick, d.robot, int(d.goal[0]), int(d.goal[1]), d.index))
        if on_decision is not None:
            on_decision(s, d)

    if traj is not None:
        traj.pos.append(st.pos.copy())
        traj.connected.append(st.connected)
    while not st.done:
        st = decide_due(st, world, deciders, rngs, log_decision)
        st = engine.step(st, world)
        if traj is not None:
            traj.pos.append(st.pos.copy())
            traj.connected.append(st.connected)
        if on_tick is not None:
            on_tick(st)
    name = map_name or getattr(grid, "name", "map")
    dname = _decider_name(deciders)
    m = episode_metrics(st, world, starts, seen0, name, seed, dname)
    m.wall_s = time.perf_counter() - t0
    return EpisodeResult(m, st, traj)


def _decider_name(deciders: Mapping[int, Decider | None]) -> str:
    names = sorted({d.name for d in deciders.values() if d is not None})
    return "+".join(names) if names else "none"


def episode_metrics(
    st: engine.WorldState, world: engine.World, starts: np.ndarray, seen0: int, name: str, seed: int, decider: str
) -> EpisodeMetrics:
    cfg = world.cfg
    t = st.tick
    return EpisodeMetrics(
        map=name,
        seed=seed,
        n_robots=cfg.n_robots,
        decider=decider,
        ticks=t,
        done_reason=st.done_reason,
        comm_ratio=st.connected_ticks / max(1, t),
        coverage=float(st.coverage[min(t, len(st.coverage) - 1)]),
        max_distance=float(st.travelled.max()),
        total_distance=float(st.travelled.sum()),
        decisions=st.n_decisions,
        disconnections=st.n_disconnections,
        sweep_bound=sweep_bound(world.n_reachable, seen0, cfg.n_robots, cfg.sensor.range),
        reach_bound=reach_bound(world.reachable, starts, cfg.sensor.range),
        coverage_curve=[round(float(c), 5) for c in st.coverage[: t + 1]],
    )

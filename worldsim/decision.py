"""The decision code every robot runs, in-process and in a robot process alike.

A robot decides only when it arrives (or is blocked, or is idle). :func:`decide` takes what
that robot knows (:class:`Knowledge`), plans on its own belief and returns a
:class:`Decision` (goal, path, candidates, scores). The leader goes to its nearest frontier
goal (or to a human's goal); a follower asks its :class:`Decider` to score the candidates.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Protocol, runtime_checkable

import numpy as np

from worldsim.comm import adjacency, reachability, reaches_all
from worldsim.config import EpisodeConfig
from worldsim.goals import Candidates, Frontiers, candidates
from worldsim.grid import FREE, OCCUPIED, distance_field, extract_path, unique_cells
from worldsim.prediction import (
    TeamView,
    gain_map,
    predict_along,
    predict_positions,
    predicted_gains,
    trajectories,
)

ALONG_HORIZON = 128
"""Connectivity on the way is checked for at most this many ticks ahead."""

LEADER_REPLAN = 60
"""A leader the motion guard has held this many ticks in a row (and every as many ticks
after) re-decides, taking the nearest frontier goal the team can follow."""


@dataclass(frozen=True)
class Knowledge:
    """Everything one robot knows when it decides."""

    robot: int
    leader: int
    tick: int
    belief: np.ndarray  # (H, W) uint8, the robot's own belief
    view: TeamView  # the team as this robot knows it now
    external_goal: tuple[int, int] | None = None  # a human's goal (leader only)
    held: int = 0  # ticks in a row the motion guard has held the robot (pacing)

    @property
    def pos(self) -> np.ndarray:
        return self.view.pos[self.robot]


@dataclass
class DecisionContext:
    """A follower's decision: its knowledge, distance field and candidates, with the forward
    prediction computed lazily (and once) for deciders that need it."""

    knowledge: Knowledge
    cfg: EpisodeConfig
    dist: np.ndarray  # (H, W) int32 ticks from the robot, -1 unreachable
    cands: Candidates
    frontiers: Frontiers
    rng: np.random.Generator

    @property
    def robot(self) -> int:
        return self.knowledge.robot

    @property
    def leader(self) -> int:
        return self.knowledge.leader

    @cached_property
    def formations(self) -> np.ndarray:
        """(K, n, 2) float64 predicted team cells when the robot reaches each candidate."""
        kn = self.knowledge
        return predict_positions(kn.view, kn.robot, self.cands.cells, self.cands.dist, kn.belief.shape)

    @cached_property
    def gain_map(self) -> np.ndarray:
        return gain_map(self.knowledge.belief, self.cfg.sensor.range)

    @cached_property
    def gains(self) -> np.ndarray:
        """(K, n) float32 newly explored cells each robot would add at its predicted cell."""
        return predicted_gains(self.gain_map, self.formations)

    @cached_property
    def pred_adj(self) -> np.ndarray:
        """(K, n, n) bool predicted comm graphs (known obstacles block in the 'los' model)."""
        occ = self.knowledge.belief == OCCUPIED
        return adjacency(self.formations, self.cfg.comm, occ, self.knowledge.view.alive)

    @cached_property
    def pred_reach(self) -> np.ndarray:
        return reachability(self.pred_adj)

    @cached_property
    def team_connected(self) -> np.ndarray:
        """(K,) bool: the predicted graph keeps every living robot in one component."""
        alive = self.knowledge.view.alive
        return self.pred_reach[:, self.robot, :][:, alive].all(axis=1)

    @cached_property
    def self_paths(self) -> list[np.ndarray]:
        """The robot's shortest path to each candidate (on its belief)."""
        passable = self.knowledge.belief == FREE
        pos = self.knowledge.pos
        passable[pos[0], pos[1]] = True
        return [extract_path(self.dist, passable, c) for c in self.cands.cells]

    @cached_property
    def guarded_view(self) -> TeamView:
        """The team view the on-the-way check uses. Under ``pacing = "leader"`` the leader
        moves only where the team stays connected with it parked there (the motion guard's
        look-ahead), so a follower plans against the leader parked at its cell: a plan that
        keeps the team connected so stays safe however far the leader is let go."""
        return self._view(parked=False)

    @cached_property
    def parked(self) -> bool:
        """Whether this follower has been held ``held_parked`` ticks or more: its on-the-way
        check then prefers candidates that keep the team with every other robot parked (see
        :class:`~worldsim.config.EpisodeConfig`)."""
        return self.robot != self.leader and 0 < self.cfg.held_parked <= self.knowledge.held

    def _view(self, parked: bool) -> TeamView:
        view = self.knowledge.view
        lead = self.leader
        if self.robot == lead or not (parked or self.cfg.pacing == "leader"):
            return view
        paths = list(view.paths)
        for j in range(view.n) if parked else (lead,):
            if j != self.robot:
                paths[j] = view.pos[j : j + 1]
        return TeamView(view.pos, tuple(paths), view.age, view.alive, view.heard)

    def _along(self, self_paths: list[np.ndarray], arrive: np.ndarray, view: TeamView | None = None) -> np.ndarray:
        """(K,) bool: with the robot on each of ``self_paths`` (arriving after ``arrive``
        ticks), the predicted graph stays connected at every tick until the robot and every
        other robot have reached the ends of their plans (up to ALONG_HORIZON ticks ahead)."""
        kn = self.knowledge
        view = self.guarded_view if view is None else view
        alive = view.alive
        others = [len(p) - 1 for j, p in enumerate(view.paths) if alive[j] and j != self.robot]
        rest = max(others, default=0)
        window = np.minimum(np.maximum(arrive, rest), ALONG_HORIZON)
        horizon = int(window.max())
        others, mover = predict_along(view, self.robot, self_paths, horizon, kn.belief.shape)
        if self.cfg.comm.model == "disk" and alive[self.robot]:
            ok_t = reaches_all(others, mover, self.robot, self.cfg.comm.rho, alive)  # (K, T+1)
        else:
            traj = trajectories(others, mover, self.robot)
            occ = kn.belief == OCCUPIED
            adj = adjacency(traj, self.cfg.comm, occ if self.cfg.comm.model == "los" else None, alive)
            reach = reachability(adj)  # (K, T+1, n, n)
            ok_t = reach[:, :, self.robot, :][:, :, alive].all(axis=-1)  # (K, T+1)
        valid = np.arange(horizon + 1)[None, :] <= window[:, None]
        return (ok_t | ~valid).all(axis=1)

    @cached_property
    def parked_along(self) -> np.ndarray:
        """(K,) bool: the on-the-way check with every other robot parked where it is."""
        if len(self.cands) == 0:
            return np.zeros(0, bool)
        return self._along(self.self_paths, self.cands.dist.astype(np.int64), self._view(parked=True))

    @cached_property
    def team_connected_along(self) -> np.ndarray:
        """(K,) bool: the predicted graph stays connected at every tick on the way to each
        candidate and until the others' plans end (see :meth:`_along`). For a follower held
        ``held_parked`` ticks: the candidates that keep it with the others parked, if any
        does (the guard lets such a move through), else the check on their plans as before
        (staying put there would reset its held count, and a team that keeps doing so never
        reaches the deadlock rule: it stalls)."""
        if len(self.cands) == 0:
            return np.zeros(0, bool)
        if self.parked and self.parked_along.any():
            return self.parked_along
        return self._along(self.self_paths, self.cands.dist.astype(np.int64))

    @cached_property
    def hold_connected_along(self) -> bool:
        """Whether staying where the robot is keeps the predicted graph connected until the
        others' plans end: the shield's safe move when no candidate keeps it."""
        here = self.knowledge.pos.astype(np.int32)[None]
        return bool(self._along([here], np.zeros(1, np.int64))[0])

    @cached_property
    def leader_connected(self) -> np.ndarray:
        """(K,) bool: the deciding robot stays connected (multi-hop) to the leader."""
        return self.pred_reach[:, self.robot, self.leader]

    @cached_property
    def reconnect_distance(self) -> np.ndarray:
        """(K,) float64 least movement (cells) that would reconnect the robot with the
        leader's predicted component: 0 where it is connected."""
        f = self.formations
        me = f[:, self.robot]
        in_leader = self.pred_reach[:, self.leader, :].copy()
        in_leader[:, self.robot] = False
        d = np.maximum(np.linalg.norm(f - me[:, None, :], axis=-1) - self.cfg.comm.rho, 0.0)
        if self.cfg.comm.model == "los":
            # within range but behind a wall: at least one more cell of movement is needed
            blocked = ~self.pred_adj[:, self.robot, :]
            d = np.where(blocked, np.maximum(d, 1.0), d)
        d = np.where(in_leader, d, np.inf)
        out = d.min(axis=1)
        return np.where(self.leader_connected, 0.0, out)

    @cached_property
    def rendezvous(self) -> tuple[np.ndarray, np.ndarray]:
        """``(formations (K, n, 2), reach (K, n, n))``: where the team is when the robot
        reaches each candidate, as ``reconnect = "walk"`` takes it. The others wait at the
        ends of their plans (the paper's prediction extrapolates them on, away from the
        team's centroid, through walls), and a leader this robot has not heard this tick
        waits where it was last heard: a split team's leader is held (pacing), so the plan
        it was last heard with is not walked. Only the leader and the robots heard this tick
        take part: the others' old plans would make chains to the leader that are not there
        (on maze 5 a follower beside the leader left for a goal 272 ticks away that such a
        chain 'connected')."""
        kn = self.knowledge
        view, lead = kn.view, self.leader
        if view.age[lead] > 0 and view.heard is not None:
            cell = view.heard[lead].astype(np.int32)
            pos = view.pos.copy()
            pos[lead] = cell
            paths = list(view.paths)
            paths[lead] = cell[None]
            view = TeamView(pos, tuple(paths), view.age, view.alive, view.heard)
        f = predict_positions(view, kn.robot, self.cands.cells, self.cands.dist, kn.belief.shape, extrapolate=False)
        present = view.alive & (view.age == 0)
        present[lead] = view.alive[lead]
        adj = adjacency(f, self.cfg.comm, kn.belief == OCCUPIED, present)
        return f, reachability(adj)

    @cached_property
    def reconnect_walk(self) -> np.ndarray:
        """(K,) float64: the reconnect gap measured along a walk, on the :attr:`rendezvous`
        formations: for each candidate not connected to the leader there, the fewest steps
        from it, through cells of the robot's belief that are not known obstacles, to a
        robot of the leader's component, less ``rho`` (at least 1 in the 'los' model: no
        robot of that component is in sight). A candidate with no such walk counts its
        straight-line gap plus the map's area, so any walk ranks first. 0 where connected."""
        out = np.zeros(len(self.cands))
        f, reach = self.rendezvous
        rows = np.nonzero(~reach[:, self.robot, self.leader])[0]
        if len(rows) == 0:
            return out
        in_leader = reach[:, self.leader, :].copy()
        in_leader[:, self.robot] = False
        passable = self.knowledge.belief != OCCUPIED
        h, w = passable.shape
        cells = np.clip(np.rint(f), 0, [h - 1, w - 1]).astype(np.int32)  # (K, n, 2)
        rho = self.cfg.comm.rho
        straight = np.maximum(np.linalg.norm(f - f[:, self.robot][:, None, :], axis=-1) - rho, 0.0)
        fields: dict[bytes, np.ndarray] = {}  # one walk field per set of robot cells
        for k in rows:
            src = unique_cells(cells[k, in_leader[k]], w)
            key = src.tobytes()
            if key not in fields:
                free = passable.copy()
                free[src[:, 0], src[:, 1]] = True
                fields[key] = distance_field(free, src)
            steps = int(fields[key][self.cands.cells[k, 0], self.cands.cells[k, 1]])
            gap = max(steps - rho, 0.0) if steps >= 0 else float(straight[k, in_leader[k]].min()) + h * w
            out[k] = max(gap, 1.0) if self.cfg.comm.model == "los" else gap
        return out

    @property
    def reconnect_cost(self) -> np.ndarray:
        """(K,) float64: the expert's reconnect movement, as ``cfg.reconnect`` measures it:
        ``"straight"``, :attr:`reconnect_distance`; ``"walk"``, 0 where the :attr:`rendezvous`
        connects the robot to the leader, else the ticks to the candidate plus
        :attr:`reconnect_walk` from there."""
        if self.cfg.reconnect != "walk":
            return self.reconnect_distance
        met = self.rendezvous[1][:, self.robot, self.leader]
        return np.where(met, 0.0, self.cands.dist + self.reconnect_walk)


@runtime_checkable
class Decider(Protocol):
    """Scores a follower's candidates; the highest score is chosen (first on ties)."""

    name: str

    def scores(self, ctx: DecisionContext) -> np.ndarray:
        """(K,) float64 scores, higher is better; -inf means never."""
        ...


@dataclass(frozen=True)
class Decision:
    robot: int
    goal: np.ndarray  # (2,) int32
    path: np.ndarray  # (L, 2) int32, path[0] = the robot's cell
    cands: Candidates
    scores: np.ndarray  # (K,) float64 (empty for the leader or when idle)
    index: int  # chosen candidate, -1 when idle or following an external goal
    idle: bool = False
    reason: str = "arrived"
    extras: dict = field(default_factory=dict)


def _idle(kn: Knowledge, cfg: EpisodeConfig, cands: Candidates, reason: str) -> Decision:
    pos = kn.pos.astype(np.int32)
    path = np.repeat(pos[None], cfg.idle_wait + 1, axis=0)
    return Decision(kn.robot, pos, path, cands, np.zeros(0), -1, idle=True, reason=reason)


def nearest_reachable(dist: np.ndarray, goal: tuple[int, int]) -> tuple[int, int]:
    """The cell with a distance (``dist >= 0``) nearest to ``goal`` in a straight line; of
    those, the nearest by the path, then the first in row-major order."""
    cells = np.argwhere(dist >= 0)
    d2 = (cells[:, 0] - goal[0]) ** 2 + (cells[:, 1] - goal[1]) ** 2
    best = np.lexsort((dist[cells[:, 0], cells[:, 1]], d2))[0]  # d2 first, then the path; argwhere is row-major
    return int(cells[best, 0]), int(cells[best, 1])


def _external(kn: Knowledge, cfg: EpisodeConfig) -> Decision:
    """The leader's way to the human's goal, through unknown cells too (optimistic). A goal it
    cannot reach on its belief (a wall it has seen, a room closed off, a cell off the map) is
    taken to the reachable cell nearest to it, so the leader stops as near to it as it can; as
    near as it can already, it idles, which ends the goal."""
    g = (int(kn.external_goal[0]), int(kn.external_goal[1]))
    empty = Candidates(np.zeros((0, 2), np.int32), np.zeros(0, np.int32), np.zeros(0, bool), np.zeros(0, np.int32))
    pos = kn.pos.astype(np.int32)
    passable = kn.belief != OCCUPIED
    passable[pos[0], pos[1]] = True
    dist = distance_field(passable, pos[None], -1)
    h, w = kn.belief.shape
    there = 0 <= g[0] < h and 0 <= g[1] < w and dist[g[0], g[1]] >= 0
    target = g if there else nearest_reachable(dist, g)
    if target != (int(pos[0]), int(pos[1])):
        path = extract_path(dist, passable, np.array(target, np.int32))
        return Decision(kn.robot, np.array(target, np.int32), path, empty, np.zeros(0), -1,
                        reason="external" if there else "external: as near as it can")
    return _idle(kn, cfg, empty, "external goal reached" if there else "external goal unreachable")


def prepare(kn: Knowledge, cfg: EpisodeConfig, rng: np.random.Generator) -> DecisionContext | Decision:
    """The first half of a decision: the distance field and candidates. Returns a finished
    :class:`Decision` when there is nothing to choose (an external goal, no candidate)."""
    if kn.robot == kn.leader and kn.external_goal is not None:
        return _external(kn, cfg)
    pos = kn.pos.astype(np.int32)
    passable = kn.belief == FREE
    passable[pos[0], pos[1]] = True
    dist = distance_field(passable, pos[None])
    cands, fr = candidates(kn.belief, dist, cfg.goals, rng, with_regular=kn.robot != kn.leader, view=cfg.sensor.range)
    if len(cands) == 0:
        return _idle(kn, cfg, cands, "no candidate")
    return DecisionContext(kn, cfg, dist, cands, fr, rng)


def finish(ctx: DecisionContext, index: int, scores: np.ndarray | None = None) -> Decision:
    """The second half: the path to candidate ``index``."""
    kn = ctx.knowledge
    passable = kn.belief == FREE
    passable[kn.pos[0], kn.pos[1]] = True
    goal = ctx.cands.cells[index]
    path = extract_path(ctx.dist, passable, goal)
    sc = np.zeros(0) if scores is None else scores
    return Decision(kn.robot, goal.copy(), path, ctx.cands, sc, int(index))


def choose(scores: np.ndarray) -> int:
    """The first best score (NaN counts as -inf); -1 if none is finite."""
    s = np.where(np.isnan(scores), -np.inf, scores)
    if not np.isfinite(s).any():
        return -1
    return int(np.argmax(s))


def decide(kn: Knowledge, cfg: EpisodeConfig, decider: Decider | None, rng: np.random.Generator) -> Decision:
    """One robot's decision: candidates on its belief, a choice, and the path to it.

    The leader takes its nearest frontier goal (candidates are sorted nearest first); a
    follower takes its Decider's best-scored candidate."""
    ctx = prepare(kn, cfg, rng)
    if isinstance(ctx, Decision):
        return ctx
    if kn.robot == kn.leader:
        if kn.held >= LEADER_REPLAN:
            # the team cannot follow the leader's goal: the nearest goal it can follow, or wait
            ok = np.nonzero(ctx.team_connected_along)[0]
            if len(ok) == 0:
                return _idle(kn, cfg, ctx.cands, "team cannot follow")
            return replace(finish(ctx, int(ok[0])), reason="replan: team cannot follow")
        return finish(ctx, 0)
    if decider is None:
        raise ValueError(f"robot {kn.robot} is a follower and needs a Decider; none was given for it")
    scores = np.asarray(decider.scores(ctx), dtype=np.float64).reshape(-1)
    if scores.shape != (len(ctx.cands),):
        raise ValueError(f"decider {decider.name!r} returned {scores.shape} scores for {len(ctx.cands)} candidates")
    index = choose(scores)
    if index < 0:
        return _idle(kn, cfg, ctx.cands, "no admissible candidate")
    return finish(ctx, index, scores)

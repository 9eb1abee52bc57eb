"""Non-learned follower Deciders, the connectivity shield, and the expert.

Every Decider returns one score per candidate (higher is better, -inf never); the decision
code takes the first best. Candidates come frontier goals first, nearest first.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from worldsim.decision import Decider, DecisionContext
from worldsim.errors import InputError

REGULAR_PENALTY = 1e6
"""Pushes regular goals below every frontier goal for frontier-only deciders."""


def expert_logits(ctx: DecisionContext) -> np.ndarray:
    """The paper's expert: 0 where the predicted graph keeps the robot connected to the leader,
    else minus the least movement (cells) that would reconnect it, both as ``reconnect`` of the
    episode config takes them: ``"straight"`` is the paper's rule (the forward prediction's
    graph, a straight-line gap); ``"walk"`` (the default) takes the graph of the
    :attr:`~worldsim.decision.DecisionContext.rendezvous` (others waiting at their plans' ends),
    so its 0-set differs from the paper's too, and the gap is the ticks there plus a walk."""
    return -ctx.reconnect_cost


def _nearest_frontier(ctx: DecisionContext) -> np.ndarray:
    c = ctx.cands
    return -c.dist.astype(np.float64) - np.where(c.is_frontier, 0.0, REGULAR_PENALTY)


def _greedy_utility(ctx: DecisionContext) -> np.ndarray:
    """Information gain per tick: predicted new cells at the goal / (ticks to get there + 1)."""
    gain = ctx.gains[:, ctx.robot].astype(np.float64)
    return gain / (ctx.cands.dist.astype(np.float64) + 1.0)


@dataclass
class NearestFrontier:
    """Uncoordinated nearest frontier: ignores the radio and the team."""

    name: str = "nearest"

    def scores(self, ctx: DecisionContext) -> np.ndarray:
        return _nearest_frontier(ctx)


@dataclass
class HungarianFrontier:
    """Greedy/Hungarian assignment of frontier goals to followers.

    The deciding robot solves the assignment of living followers (itself with its geodesic
    distances, the others with straight-line distances from their known cells) to frontier
    goals by :func:`scipy.optimize.linear_sum_assignment`, and takes its own row's goal.
    """

    name: str = "hungarian"

    def scores(self, ctx: DecisionContext) -> np.ndarray:
        c = ctx.cands
        s = _nearest_frontier(ctx)
        fr = np.nonzero(c.is_frontier)[0]
        if len(fr) == 0:
            return s
        view = ctx.knowledge.view
        followers = [j for j in range(view.n) if view.alive[j] and j != ctx.leader]
        rows = []
        for j in followers:
            if j == ctx.robot:
                rows.append(c.dist[fr].astype(np.float64))
            else:
                rows.append(np.linalg.norm(c.cells[fr] - view.paths[j][-1], axis=1))
        cost = np.stack(rows)
        from scipy.optimize import linear_sum_assignment  # lazy: a slow import few deciders need

        r, col = linear_sum_assignment(cost)
        mine = followers.index(ctx.robot)
        hit = np.nonzero(r == mine)[0]
        if len(hit):
            s = s.copy()
            s[fr[col[hit[0]]]] += 2 * REGULAR_PENALTY
        return s


@dataclass
class Expert:
    """The expert as a Decider: connected to the leader first, then least reconnection;
    ties go to the earliest candidate (the nearest frontier)."""

    name: str = "expert"

    def scores(self, ctx: DecisionContext) -> np.ndarray:
        return expert_logits(ctx)


@dataclass
class Shield:
    """Connectivity shield around any Decider.

    Candidates whose forward prediction splits the team are dropped: on arrival (the
    paper's prediction, others extrapolated away from the centroid) and on the way (every
    tick until the robot and every other robot have reached the ends of their plans, others
    waiting there; against a parked leader under leader pacing). If no candidate passes
    both, those that pass the on-the-way check are kept; if none does, the robot stays where
    it is when that keeps the team (an idle decision); only a robot that cannot keep it even
    so gets the expert rule: the candidate needing the least movement to reconnect."""

    inner: Decider
    name: str = ""

    def __post_init__(self) -> None:
        if not self.name:
            self.name = f"shield:{self.inner.name}"

    def scores(self, ctx: DecisionContext) -> np.ndarray:
        ok = ctx.team_connected_along & ctx.team_connected
        if not ok.any():
            ok = ctx.team_connected_along
        if ok.any():
            inner = np.asarray(self.inner.scores(ctx), np.float64)
            return np.where(ok, inner, -np.inf)
        if ctx.hold_connected_along:
            return np.full(len(ctx.cands), -np.inf)  # no candidate: stay (an idle decision)
        return expert_logits(ctx)


@dataclass
class ConnectivityGreedy:
    """Connectivity-filtered greedy: the best information gain per tick among candidates that
    keep the team connected, else the expert's fallback (shield around the greedy utility)."""

    name: str = "greedy-conn"

    def __post_init__(self) -> None:
        self._shield = Shield(_Utility(), name=self.name)

    def scores(self, ctx: DecisionContext) -> np.ndarray:
        return self._shield.scores(ctx)


@dataclass
class _Utility:
    name: str = "greedy"

    def scores(self, ctx: DecisionContext) -> np.ndarray:
        return _greedy_utility(ctx)


DECIDERS: dict[str, Callable[[], Decider]] = {
    "nearest": NearestFrontier,
    "hungarian": HungarianFrontier,
    "greedy": _Utility,
    "greedy-conn": ConnectivityGreedy,
    "expert": Expert,
}

BEST_BASELINE = "greedy-conn"
POLICY_SUFFIXES = (".pt", ".pth", ".onnx")
"""What names a learned policy file in a decider spec (case does not matter)."""


def split_spec(spec: str) -> tuple[bool, str]:
    """A decider spec ``[shield:]<baseline name or policy file>`` as (shielded, the rest);
    InputError for ``shield:`` twice (a shield around a shield changes nothing)."""
    if not spec.startswith("shield:"):
        return False, spec
    rest = spec[len("shield:") :].strip()
    inner = rest.removeprefix("shield:").strip()
    if not inner:
        raise InputError(f"decider {spec!r} names nothing after 'shield:'; e.g. shield:greedy-conn or shield:policy.onnx")
    if rest.startswith("shield:"):
        raise InputError(f"decider {spec!r} says 'shield:' twice; once is enough: shield:{inner}")
    return True, rest


def is_policy_path(name: str) -> bool:
    """Whether a spec (without ``shield:``) names a policy file, by its suffix."""
    return Path(name).suffix.lower() in POLICY_SUFFIXES


def make_decider(spec: str) -> Decider:
    """A baseline by name; ``shield:<name>`` wraps it in the connectivity shield."""
    shielded, name = split_spec(spec)
    if shielded:
        return Shield(make_decider(name))
    if spec not in DECIDERS:
        names = ", ".join([*DECIDERS, "shield:<name>"])
        raise InputError(f"unknown decider {spec!r}; choose one of: {names}, or a policy file (.pt/.onnx)")
    return DECIDERS[spec]()

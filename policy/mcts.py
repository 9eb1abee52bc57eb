"""MCTS-improved follower policy (the paper's Algorithm 1), AlphaZero style.

**One search** (:func:`search`) at a follower decision. The root is the engine state right
before the deciding follower commits (the :class:`WorldState` of the episode, which the search
never touches) with the candidates of its :class:`DecisionContext`; the root's children are
those K candidates. One search repeats ``mcts_iteration_num`` simulations:

1. **Selection** (PUCT, as AlphaZero/MuZero). At a tree node with visit counts ``N(a)``,
   mean returns ``Q(a)`` and prior ``P(a)`` (the policy's softmax over the node's
   candidates), take ``argmax_a Qn(a) + c_puct * P(a) * sqrt(max(1, sum N)) / (1 + N(a))``
   (first index on ties). ``Qn`` is ``Q`` min-max normalised over every return backed up in
   this tree so far (MuZero), so ``c_puct`` does not depend on the reward scale; an unvisited
   action takes its node's mean value (first-play urgency = parent value; 0 before any).
2. **Expansion.** A node is a *decision point*: an engine state where a follower must choose
   among at least two candidates. Taking action ``a`` commits ``finish(ctx, a)`` and runs the
   engine on until the next decision point: due robots decide in id order as in
   :func:`worldsim.runner.decide_due` — the leader greedily with
   :func:`worldsim.decision.decide`, followers with nothing to choose (idle, one candidate) with
   ``decide`` and the policy — and ticks advance with :func:`worldsim.engine.step`. The next
   decision point may belong to ANOTHER follower (the asynchronous team): it becomes the child
   node, and that follower chooses in the tree with the same shared policy as prior. Nodes are
   keyed by their ``(deciding robot, candidate index)`` path from the root. The tree grows to
   ``expand_max_depth`` decisions: nodes at depth ``< expand_max_depth`` select by PUCT (the
   root is depth 0), deeper ones are leaves. An edge that finds no decision point before the
   search's horizon (``rollout_limit`` ticks after the ROOT), or ends the episode, leads to a
   terminal leaf.
3. **Rollout** from a new node (or a leaf): every follower decides with the current policy
   (greedy, :func:`worldsim.decision.decide`, exactly the deployed decision code), the leader
   greedily, up to the horizon, ``rollout_limit`` TICKS after the root (or until the episode
   ends). Every simulation of a search ends at that one tick, so the returns compared and
   averaged at a node all span the same ticks. (Counted from the node instead, a child whose
   next decision came later was simulated for longer: on the corridor of ``tests/test_mcts.py``
   with ``rollout_limit`` 8 the three root children spanned 9, 13 and 8 ticks, and at depth 2
   with 10 the simulations 11 to 23; on training searches, 30 to 57 ticks.)
4. **Backup.** The simulation's trajectory from the root is recorded with
   :class:`policy.imitation.RewardTracker` and scored with the paper's reward
   (:func:`policy.imitation.decision_rewards`, the one definition: ``-0.1`` per follower
   action, ``+ new area / (0.5 * sensor area)``, ``-0.5`` if its segment disconnects the
   graph; ``reward.split_penalty = "latest"``, ``--split-penalty latest``, charges a split
   once, to the last decision before it, rather than to every segment that spans it). A follower decision's segment lasts until that robot's next decision or the end of
   the simulation (truncated there). The follower decisions of the trajectory, in decision
   order ``r_0 (the root's), r_1, ...``, give every tree node ``v`` on the path the
   discounted return ``G_v = sum_{j >= i_v} gamma^(j - i_v) r_j`` (``i_v`` = the index of
   ``v``'s own decision; the discount is per follower decision of the team, not per tick),
   and ``N(a) += 1``, ``W(a) += G_v``, ``Q = W / N`` on the edge taken at ``v``.

States are never edited in place: :func:`worldsim.engine.step` and ``commit`` return new
states, each node keeps its own state and its own copies (``copy.deepcopy``) of every
robot's ``np.random.Generator`` and of the reward tracker, so a node re-visited later
continues exactly where it was made. Everything is deterministic given the episode's seed (the
rollouts are greedy), so a leaf's simulation is run once and its rewards are cached.

**Targets** (:func:`mcts_targets`, ``target``):

* ``"prior_q"`` (default): ``p*(a) ∝ P(a) * exp(Qc(a) / temperature)`` with ``Qc`` the
  completed Q: visited children's ``Q``, unvisited ones the root's mean value. It is the
  KL-regularised improvement of the prior (the maximiser of ``E_p[Qc] - T * KL(p || P)``, as in
  MPO / Gumbel MuZero's completed Q): with few simulations most children go unvisited, and
  unvisited is not the same as bad, so they keep their prior share instead of being pushed to
  zero (``"q_visited"``) or kept at zero visits (``"visits"``).
* ``"q_visited"``: ``softmax(Q / temperature)`` over visited children, 0 for unvisited.
* ``"visits"``: ``N(a) / sum N`` (AlphaZero).

The temperature is in reward units (a disconnection costs 0.5).

**Training** (:func:`train_mcts`). Iteration 0 evaluates the initial (imitation/DAgger)
checkpoint. Each iteration ``i >= 1`` runs ``episodes`` training episodes with the current
policy (greedy, unshielded: the episode follows the policy, as in DAgger, so its states are
the policy's own); at every ``search_every``-th follower decision with a choice (at most
``searches_per_episode`` per episode) a search labels the state with its target. The network
is trained on the samples of the last ``replay`` iterations with
:func:`policy.imitation.fit` (the listwise KL of :func:`policy.imitation.imitation_loss`,
temperature 1 on the stored ``log p*`` targets, i.e. cross-entropy to ``p*``), then evaluated
on VALIDATION (val) maps, never the test maps (:func:`policy.imitation.evaluate_decider`). Episodes (one job each) and
evaluation episodes run on a ``multiprocessing`` pool of ``workers`` processes (spawn
context, one torch thread each); every job is seeded from ``(seed, iteration, episode)``, so
the result does not depend on the number of workers.

``train_log.csv`` has one row per iteration: ``iteration``, ``n_samples`` (training samples
in the replay window), ``loss`` (mean KL of the last epoch), ``eval_return``,
``eval_comm_ratio``, ``eval_makespan`` (means over the val-map episodes; the paper's Fig. 6
plots the return per iteration), ``wall_s``; then ``new_samples``, ``searches``,
``search_s`` (mean seconds per search), ``loss_before`` (KL of the policy to this iteration's
targets before training), ``agreement_before`` (policy argmax = target argmax, same
states), ``changed`` (share of searches whose best-Q child is not the policy's argmax),
``multi_robot`` (share of searches whose tree holds decisions of 2+ followers) and
``rollout_return`` (mean return of the training episodes). The out dir holds ``policy.pt``,
``best.pt``, ``dataset.npz``, ``train_log.csv`` and ``state.json`` (written last, the commit
point); ``--resume`` continues after the last completed iteration and reproduces an
uninterrupted run.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import platform
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from policy.decider import NetBackend, PolicyDecider
from policy.features import build_features
from policy.imitation import (
    COUNT_MAX,
    ROUNDS_MAX,
    SET_MAPS,
    TICKS_MAX,
    RewardConfig,
    RewardTracker,
    Sample,
    _plain,
    _progress,
    _write_json,
    check_counts,
    check_maps_and_eval_team,
    check_out,
    evaluate_decider,
    evaluate_samples,
    fit,
    flagged,
    load_dataset,
    save_dataset,
    staged,
)
from policy.imitation import _write_log as _write_imitation_log
from worldsim import engine
from worldsim.config import EpisodeConfig
from worldsim.decision import Decider, Decision, DecisionContext, choose, decide, finish, prepare
from worldsim.errors import InputError
from worldsim.pools import end_pool, interrupts_held, restore_sigterm, sigterm_as_ctrl_c, spawn_pool
from worldsim.runner import decide_due, robot_rngs

if TYPE_CHECKING:
    from policy.network import FollowerNet

TargetKind = Literal["prior_q", "q_visited", "visits"]
LOG_FLOOR = -30.0
"""Stored targets are ``max(log p*, LOG_FLOOR)``: ``e^-30`` is zero for the loss."""

# --------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------


DEPTH_MAX = 1000
"""The deepest search tree (``expand_max_depth``, decisions): each level is a decision of
every due robot, so far past what a search's iterations could fill."""

TEMPERATURE_MIN = 1e-6
"""The smallest target temperature: ``Q / temperature`` must stay finite. At 1e-308 it overflowed
to +inf, which the targets' softmax counts as not finite, so the target went wholly to the WORST
child; at 1e-6 a Q gap of 1e-4 already gives the better child all but e^-100 of the mass."""

MCTS_FLAGS = {"expand_max_depth": "--depth", "rollout_limit": "--rollout", "mcts_iteration_num": "--iters-per-search",
              "c_puct": "--c-puct", "gamma": "--gamma", "temperature": "--temperature", "target": "--target",
              "seed": "--seed", "init": "--init", "n_robots": "--robots", "map_size": "--size",
              "iterations": "--iterations", "episodes": "--episodes", "max_ticks": "--max-ticks",
              "searches_per_episode": "--searches", "search_every": "--search-every", "epochs": "--epochs",
              "lr": "--lr", "eval_robots": "--eval-robots", "eval_episodes": "--eval-episodes", "workers": "--workers",
              "reward": "--split-penalty"}
"""The `swarm train mcts` flag of each MCTSConfig field that has one (for messages)."""


@dataclass(frozen=True)
class MCTSConfig:
    """An MCTS training run; the search fields alone configure :func:`search`."""

    # --- one search
    expand_max_depth: int = 2
    """Tree depth in decisions: nodes at depth < this choose by PUCT (the root is depth 0)."""
    rollout_limit: int = 30
    """The search's horizon in ticks after its root: tree edges and policy rollouts end there,
    so every simulation of one search spans the same ticks."""
    mcts_iteration_num: int = 30
    """Simulations per search."""
    c_puct: float = 1.25
    """PUCT exploration constant (on min-max normalised Q, MuZero's c1)."""
    gamma: float = 0.95
    """Discount per follower decision of the team in the backed-up return."""
    temperature: float = 0.2
    """Target temperature in reward units (see :func:`mcts_targets`)."""
    target: TargetKind = "prior_q"
    """Supervised target: 'prior_q' (prior * exp(completed Q / T)), 'q_visited' or 'visits'."""
    reward: RewardConfig = field(default_factory=RewardConfig)
    """The paper's reward terms (policy.imitation)."""
    # --- episodes
    seed: int = 0
    """Seeds maps order, robots' streams, shuffling."""
    init: str = ""
    """The initial checkpoint (from `swarm train imitate`)."""
    n_robots: tuple[int, ...] = (3, 4, 5, 6, 8)
    """Team sizes of the training episodes, cycled over episodes."""
    maps: str = "train"
    """Map split of the training episodes ('train'; the evaluation that picks the best
    iteration always uses 'val', never the benchmarks' 'test')."""
    n_maps: int = 50
    """Maps in the training split (map K has seed K)."""
    map_size: int = 100
    """Side in cells of the training and evaluation maps."""
    iterations: int = 5
    """MCTS iterations after iteration 0 (the initial policy's evaluation)."""
    episodes: int = 8
    """Training episodes per iteration (one pool job each)."""
    max_ticks: int = 300
    """Tick cap of training episodes."""
    searches_per_episode: int = 12
    """At most this many searches per training episode."""
    search_every: int = 2
    """Search every n-th follower decision that has a choice (1 = every one)."""
    # --- training
    epochs: int = 4
    batch_size: int = 32
    lr: float = 3e-4
    """Adam learning rate (fine-tuning: below imitation's 1e-3)."""
    weight_decay: float = 0.0
    replay: int = 3
    """Train on the samples of the last ``replay`` iterations."""
    # --- evaluation
    eval_robots: int = 5
    eval_episodes: int = 5
    """Evaluation episodes per iteration, on VALIDATION (val) maps 0..eval_episodes-1, never the test maps."""
    eval_max_ticks: int = 1500
    # --- running
    workers: int = 2
    """Processes for episodes and evaluation (1 = in this process)."""
    start_method: Literal["spawn", "fork", "forkserver"] = "spawn"
    """multiprocessing start method of the pool (spawn: safe with torch)."""
    out: str = "runs/mcts"
    resume: bool = False
    progress: bool = True
    """Show a rich progress bar (only when stderr is a terminal)."""
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)
    """Everything else about the episodes; n_robots and max_ticks are set per episode."""

    def validate_search(self) -> None:
        # bounded as the other counts are: --iters-per-search 10**20 searched until it was killed
        check_counts(self, "mcts config", MCTS_FLAGS, (
            ("expand_max_depth", 1, DEPTH_MAX), ("rollout_limit", 1, TICKS_MAX), ("mcts_iteration_num", 1, COUNT_MAX)))
        inf = float("inf")
        for name, ok, need in (("c_puct", 0 <= self.c_puct < inf, "finite and >= 0"),
                               ("gamma", 0 <= self.gamma <= 1, "in [0, 1]"),
                               ("temperature", TEMPERATURE_MIN <= self.temperature < inf,
                                f"finite and >= {TEMPERATURE_MIN:g}")):
            if not ok:
                raise InputError(f"mcts config {flagged(name, MCTS_FLAGS)} must be {need}, got {getattr(self, name)}")
        if self.target not in ("prior_q", "q_visited", "visits"):
            raise InputError(
                f"mcts target must be 'prior_q', 'q_visited' or 'visits', got {self.target!r}"
            )

    def validate(self) -> None:
        self.validate_search()
        if not self.n_robots or any(not 2 <= n <= 64 for n in self.n_robots):
            raise InputError(
                f"training robot counts must be in [2, 64], got {list(self.n_robots)}; pass e.g. --robots 3,4,5"
            )
        if self.maps != "train":
            raise InputError(f"training maps must be the 'train' split, got {self.maps!r}")
        check_counts(self, "mcts config", MCTS_FLAGS, (
            ("n_maps", 1, SET_MAPS),
            ("map_size", 16, None),  # its upper bound: check_maps_and_eval_team
            ("iterations", 0, ROUNDS_MAX),
            ("episodes", 1, COUNT_MAX),
            ("max_ticks", 1, None),  # the episode config's
            ("searches_per_episode", 1, COUNT_MAX),
            ("search_every", 1, TICKS_MAX),
            ("epochs", 1, ROUNDS_MAX),
            ("batch_size", 2, COUNT_MAX),
            ("replay", 1, 10 * COUNT_MAX),
            ("eval_robots", 2, None),
            ("eval_episodes", 0, SET_MAPS),
            ("eval_max_ticks", 1, TICKS_MAX),
            ("workers", 1, None),  # below
            ("seed", 0, None),
        ))
        if not 0 < self.lr <= 10 or not 0 <= self.weight_decay < float("inf"):
            raise InputError(f"mcts config needs lr (--lr) in (0, 10] and a finite weight_decay >= 0, got "
                             f"{self.lr}, {self.weight_decay}")
        if self.workers > 64:
            raise InputError(f"mcts config workers (--workers) must be in [1, 64], got {self.workers}")
        if self.start_method not in ("spawn", "fork", "forkserver"):
            raise InputError(
                f"start method must be spawn, fork or forkserver, got {self.start_method!r}"
            )
        if not self.init:
            raise InputError(
                "mcts training needs an initial checkpoint; pass --init CKPT (from `swarm train imitate`)"
            )
        check_maps_and_eval_team(self)
        replace(self.episode, n_robots=max(self.n_robots), max_ticks=self.max_ticks).validate()

    def as_dict(self) -> dict[str, Any]:
        """JSON-plain dict (tuples as lists)."""
        return json.loads(json.dumps(asdict(self)))


RESUME_FREE = ("iterations", "resume", "progress", "out", "workers", "start_method")
"""MCTSConfig fields a resumed run may change (none of them changes the results)."""

# --------------------------------------------------------------------------------------
# The tree
# --------------------------------------------------------------------------------------


@dataclass(eq=False)
class Node:
    """A decision point of the search tree (or a terminal leaf, ``robot == -1``).

    ``state``, ``rngs`` and ``tracker`` are this node's own copies: the engine state right
    before ``robot`` commits, every robot's generator (``rngs[robot]`` already used by
    ``prepare`` for ``ctx``) and the reward record of the trajectory from the root."""

    key: tuple[tuple[int, int], ...]
    """(deciding robot, candidate index) of every decision from the root to this node."""
    depth: int
    robot: int
    fidx: int
    """Index of this node's decision among the trajectory's follower decisions (root: 0)."""
    prior: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (K,) float64
    scores: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (K,) policy logits
    state: engine.WorldState | None = None
    rngs: list[np.random.Generator] | None = None
    ctx: DecisionContext | None = None
    tracker: RewardTracker | None = None
    ticks: int = 0
    """Ticks from the root to this node."""
    children: dict[int, Node] = field(default_factory=dict)
    visits: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (K,)
    value_sum: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (K,)
    cached: np.ndarray | None = None
    """A leaf's trajectory rewards (deterministic, so simulated once)."""

    def __post_init__(self) -> None:
        k = len(self.prior)
        if len(self.visits) != k:
            self.visits = np.zeros(k, np.int64)
        if len(self.value_sum) != k:
            self.value_sum = np.zeros(k)

    @property
    def terminal(self) -> bool:
        return self.robot < 0

    @property
    def q(self) -> np.ndarray:
        """(K,) mean backed-up return per action, NaN where unvisited."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.visits > 0, self.value_sum / np.maximum(self.visits, 1), np.nan)

    @property
    def value(self) -> float:
        """Visit-weighted mean return of the node (0 before any visit)."""
        n = int(self.visits.sum())
        return float(self.value_sum.sum() / n) if n else 0.0


class MinMax:
    """Bounds of the returns backed up so far (MuZero's Q normalisation)."""

    def __init__(self) -> None:
        self.lo, self.hi = math.inf, -math.inf

    def update(self, v: float) -> None:
        self.lo, self.hi = min(self.lo, v), max(self.hi, v)

    def norm(self, q: np.ndarray) -> np.ndarray:
        if not self.hi > self.lo:
            return np.zeros_like(q)
        return (q - self.lo) / (self.hi - self.lo)


def puct_select(node: Node, c_puct: float, mm: MinMax) -> int:
    """The PUCT action at ``node`` (module doc); candidates with zero prior are never taken."""
    n = node.visits
    q = np.where(n > 0, node.q, node.value)
    u = c_puct * node.prior * math.sqrt(max(1, int(n.sum()))) / (1.0 + n)
    score = np.where(node.prior > 0, mm.norm(q) + u, -np.inf)
    return int(np.argmax(score))


def discounted_returns(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """(D,) ``G_j = r_j + gamma * G_{j+1}`` (``G_D = 0``)."""
    r = np.asarray(rewards, np.float64)
    out = np.zeros(len(r))
    g = 0.0
    for j in range(len(r) - 1, -1, -1):
        g = r[j] + gamma * g
        out[j] = g
    return out


def backup(
    path: Sequence[tuple[Node, int]], rewards: np.ndarray, gamma: float, mm: MinMax | None = None
) -> list[float]:
    """Add one simulation's return to every edge ``(node, action)`` of ``path``: node ``v``
    gets ``G_v = sum_{j >= v.fidx} gamma^(j - v.fidx) r_j``. Returns the ``G_v`` in order."""
    g = discounted_returns(rewards, gamma)
    out = []
    for node, a in path:
        v = float(g[node.fidx]) if node.fidx < len(g) else 0.0
        node.visits[a] += 1
        node.value_sum[a] += v
        if mm is not None:
            mm.update(v)
        out.append(v)
    return out


# --------------------------------------------------------------------------------------
# Simulation
# --------------------------------------------------------------------------------------


def _n_follower(tr: RewardTracker) -> int:
    return sum(1 for _, i in tr.decisions if i != tr.leader)


def _softmax(scores: np.ndarray) -> np.ndarray:
    s = np.asarray(scores, np.float64)
    ok = np.isfinite(s)
    z = np.where(ok, s - s[ok].max(), -np.inf)
    e = np.exp(z)
    return e / e.sum()


def _advance(
    st: engine.WorldState,
    world: engine.World,
    rngs: list[np.random.Generator],
    tr: RewardTracker,
    policy: Decider,
    limit: int,
    stop: bool,
) -> tuple[engine.WorldState, int, tuple[int, DecisionContext, np.ndarray] | None]:
    """Run the episode on from ``st`` (between ticks, some robots possibly still due) for at
    most ``limit`` ticks. With ``stop``, return at the first follower decision with >= 2
    admissible candidates: ``(state, ticks, (robot, ctx, scores))``; else ``(.., None)``."""
    cfg = world.cfg
    ticks = 0
    while True:
        if st.done:
            return st, ticks, None
        for j in np.nonzero(st.due & st.alive)[0]:
            j = int(j)
            kn = engine.knowledge(st, world, j)
            if j == world.leader:
                d = decide(kn, cfg, None, rngs[j])
            elif stop:
                before = copy.deepcopy(rngs[j])
                ctx = prepare(kn, cfg, rngs[j])
                if isinstance(ctx, DecisionContext):
                    scores = np.asarray(policy.scores(ctx), np.float64).reshape(-1)
                    if np.isfinite(scores).sum() >= 2:
                        return st, ticks, (j, ctx, scores)
                rngs[j] = before  # nothing to choose: the plain decision code, same stream
                d = decide(kn, cfg, policy, rngs[j])
            else:
                d = decide(kn, cfg, policy, rngs[j])
            st = engine.commit(st, d)
            tr.on_decision(st, d)
        if ticks >= limit:
            return st, ticks, None
        st = engine.step(st, world)
        tr.on_tick(st)
        ticks += 1


@dataclass
class SearchResult:
    """What one search found at the root."""

    robot: int
    tick: int
    prior: np.ndarray  # (K,) float64 policy softmax
    visits: np.ndarray  # (K,) int64
    q: np.ndarray  # (K,) float64 mean return, NaN unvisited
    value: float  # root's visit-weighted mean return
    target: np.ndarray  # (K,) float64 supervised target distribution
    best: int  # best visited child by Q (ties: more visits, then first)
    policy_best: int  # the policy's argmax
    tree: dict[tuple[tuple[int, int], ...], tuple[int, np.ndarray, np.ndarray]]
    """key -> (deciding robot, visits, Q) of every decision node (terminal leaves left out)."""
    simulations: int  # simulated (not cached) trajectories
    seconds: float

    @property
    def robots(self) -> set[int]:
        """The followers that decide somewhere in the tree."""
        return {r for r, _, _ in self.tree.values()}


def mcts_targets(
    prior: np.ndarray, visits: np.ndarray, q: np.ndarray, kind: TargetKind, temperature: float
) -> np.ndarray:
    """(K,) target distribution from the root's statistics (module doc)."""
    prior = np.asarray(prior, np.float64)
    n = np.asarray(visits, np.float64)
    if kind == "visits":
        return n / n.sum()
    seen = n > 0
    if kind == "q_visited":
        z = np.where(seen, np.nan_to_num(q) / temperature, -np.inf)
        return _softmax(z)
    v = float((np.nan_to_num(q) * n).sum() / n.sum())
    qc = np.where(seen, np.nan_to_num(q), v)
    z = np.where(prior > 0, np.log(np.maximum(prior, 1e-300)) + qc / temperature, -np.inf)
    return _softmax(z)


def _node(parent: Node | None, a: int, st, rngs, tr, ticks, point) -> Node:
    key = () if parent is None else (*parent.key, (parent.robot, a))
    depth = 0 if parent is None else parent.depth + 1
    if point is None:
        return Node(key, depth, -1, _n_follower(tr), state=st, tracker=tr, ticks=ticks)
    robot, ctx, scores = point
    return Node(
        key,
        depth,
        robot,
        _n_follower(tr),
        prior=_softmax(scores),
        scores=scores,
        state=st,
        rngs=rngs,
        ctx=ctx,
        tracker=tr,
        ticks=ticks,
    )


def _expand(parent: Node, a: int, world: engine.World, policy: Decider, cfg: MCTSConfig) -> Node:
    """The child of ``parent`` through action ``a``: commit, run on to the next decision point."""
    tr = copy.deepcopy(parent.tracker)
    rngs = copy.deepcopy(parent.rngs)
    d = finish(parent.ctx, a, parent.scores)
    st = engine.commit(parent.state, d)
    tr.on_decision(st, d)
    st, ticks, point = _advance(st, world, rngs, tr, policy, cfg.rollout_limit - parent.ticks, stop=True)
    return _node(parent, a, st, rngs, tr, parent.ticks + ticks, point)


def _rollout(node: Node, world: engine.World, policy: Decider, cfg: MCTSConfig) -> np.ndarray:
    """Rewards of the follower decisions from the root through ``node`` and a policy rollout
    from it to the search's horizon, ``rollout_limit`` ticks after the root."""
    tr = copy.deepcopy(node.tracker)
    if not node.terminal:
        rngs = copy.deepcopy(node.rngs)
        d = finish(node.ctx, choose(node.scores), node.scores)
        st = engine.commit(node.state, d)
        tr.on_decision(st, d)
        _advance(st, world, rngs, tr, policy, cfg.rollout_limit - node.ticks, stop=False)
    return tr.rewards(cfg.reward)


def search(
    state: engine.WorldState,
    world: engine.World,
    rngs: Sequence[np.random.Generator],
    ctx: DecisionContext,
    policy: Decider,
    cfg: MCTSConfig = MCTSConfig(),
    scores: np.ndarray | None = None,
) -> SearchResult:
    """MCTS at follower ``ctx.robot``'s decision (module doc). ``state`` is the engine state
    right before it commits, ``rngs`` every robot's generator as they are now (the decider's
    already used for ``ctx``); neither is changed. ``policy`` is the shared follower policy
    (prior and rollouts); ``scores`` its logits for ``ctx`` if already computed."""
    cfg.validate_search()
    t0 = time.perf_counter()
    if scores is None:
        scores = np.asarray(policy.scores(ctx), np.float64).reshape(-1)
    scores = np.asarray(scores, np.float64).reshape(-1)
    if len(scores) != len(ctx.cands) or np.isfinite(scores).sum() < 2:
        raise ValueError("search needs a decision with at least two admissible candidates")
    tr = RewardTracker(len(state.pos), world.cfg.sensor.area, world.leader)
    root = _node(None, -1, state, copy.deepcopy(list(rngs)), tr, 0, (ctx.robot, ctx, scores))
    mm = MinMax()
    simulations = 0
    for _ in range(cfg.mcts_iteration_num):
        node, path = root, []
        while True:
            a = puct_select(node, cfg.c_puct, mm)
            path.append((node, a))
            child = node.children.get(a)
            fresh = child is None
            if fresh:
                child = _expand(node, a, world, policy, cfg)
                node.children[a] = child
            if fresh or child.terminal or child.depth >= cfg.expand_max_depth:
                break
            node = child
        leaf = child.terminal or child.depth >= cfg.expand_max_depth
        if leaf and child.cached is not None:
            rewards = child.cached
        else:
            rewards = _rollout(child, world, policy, cfg)
            simulations += 1
            if leaf:
                child.cached = rewards
        backup(path, rewards, cfg.gamma, mm)
    q = root.q
    visited = np.nonzero(root.visits > 0)[0]
    order = sorted(visited, key=lambda k: (-q[k], -root.visits[k], k))
    tree: dict[tuple[tuple[int, int], ...], tuple[int, np.ndarray, np.ndarray]] = {}
    stack = [root]
    while stack:
        nd = stack.pop()
        if not nd.terminal:
            tree[nd.key] = (nd.robot, nd.visits.copy(), nd.q)
            stack.extend(nd.children.values())
    return SearchResult(
        robot=ctx.robot,
        tick=state.tick,
        prior=root.prior.copy(),
        visits=root.visits.copy(),
        q=q,
        value=root.value,
        target=mcts_targets(root.prior, root.visits, q, cfg.target, cfg.temperature),
        best=int(order[0]),
        policy_best=choose(scores),
        tree=tree,
        simulations=simulations,
        seconds=time.perf_counter() - t0,
    )


# --------------------------------------------------------------------------------------
# The policy inside searches and episodes
# --------------------------------------------------------------------------------------


class _EvalBackend(NetBackend):
    """NetBackend over a net that stays in eval mode (no train/eval toggling per call)."""

    def logits(self, x, adj, node_mask, cand_mask) -> np.ndarray:  # type: ignore[override]
        from policy.inference import check_inputs

        arrs = check_inputs(x, adj, node_mask, cand_mask, self.in_dim)
        with self._torch.inference_mode():
            return self.net(*(self._torch.from_numpy(a) for a in arrs)).numpy()


def make_policy(net: FollowerNet, spec: dict[str, Any], name: str = "mcts") -> PolicyDecider:
    """The shared follower policy (greedy, unshielded) over an eval-mode copy of ``net``."""
    frozen = copy.deepcopy(net).eval()
    return PolicyDecider(_EvalBackend(frozen, spec, path=name))


def make_sample(ctx: DecisionContext, target: np.ndarray, future_poses: bool = True) -> Sample:
    """A training sample: the decision's features and ``log p*`` (floored at LOG_FLOOR)."""
    f = build_features(ctx, future_poses)
    logp = np.maximum(np.log(np.maximum(np.asarray(target, np.float64), 1e-300)), LOG_FLOOR)
    return Sample(
        x=f["x"],
        adj=f["adj"].astype(np.uint8),
        alive=f["node_mask"][0].astype(np.uint8),
        target=logp.astype(np.float32),
    )


class SearchingDecider:
    """The episode's follower Decider: returns the policy's scores (the episode follows the
    policy) and, at chosen decisions, runs :func:`search` on the current engine state and
    keeps a sample. ``state`` must be kept current (see :func:`search_episode`).

    With ``follow``, it is the search itself that decides: it searches at every decision
    with two or more admissible candidates and the episode takes the search's best action
    (the teacher whose values MCTS training distils), keeping no samples."""

    def __init__(self, policy: PolicyDecider, world: engine.World, rngs, cfg: MCTSConfig, follow: bool = False) -> None:
        self.policy, self.world, self.rngs, self.cfg = policy, world, rngs, cfg
        self.follow = follow
        self.name = policy.name
        self.state: engine.WorldState | None = None
        self.eligible = 0
        self.results: list[SearchResult] = []
        self.samples: list[Sample] = []

    def scores(self, ctx: DecisionContext) -> np.ndarray:
        s = np.asarray(self.policy.scores(ctx), np.float64)
        if not (len(s) >= 2 and np.isfinite(s).sum() >= 2):
            return s  # nothing to choose: no search
        if self.follow:
            res = search(self.state, self.world, self.rngs, ctx, self.policy, self.cfg, s)
            self.results.append(res)
            s = s.copy()
            s[res.best] = np.max(s[np.isfinite(s)]) + 1.0  # the search's choice wins choose()
            return s
        e = self.eligible
        self.eligible += 1
        if e % self.cfg.search_every == 0 and len(self.results) < self.cfg.searches_per_episode:
            res = search(self.state, self.world, self.rngs, ctx, self.policy, self.cfg, s)
            self.results.append(res)
            self.samples.append(make_sample(ctx, res.target, self.policy.future_poses))
        return s


# --------------------------------------------------------------------------------------
# Jobs (run in pool workers or in this process)
# --------------------------------------------------------------------------------------


@dataclass
class EpisodeJob:
    """One training episode with searches: everything a worker needs, picklable."""

    episode: int
    iteration: int
    map_split: str
    map_index: int
    map_size: int
    ep: EpisodeConfig
    seed: int
    cfg: MCTSConfig
    net_config: dict[str, Any]
    state_dict: dict[str, np.ndarray]
    spec: dict[str, Any]


@dataclass
class EpisodeOutcome:
    episode: int
    samples: list[Sample]
    ret: float
    comm_ratio: float
    ticks: int
    searches: int
    search_s: float
    changed: int
    multi_robot: int
    simulations: int
    results: list[SearchResult] = field(default_factory=list)


def _net_from(net_config: dict[str, Any], state: dict[str, np.ndarray]) -> FollowerNet:
    import torch

    from policy.network import FollowerNet, NetConfig

    net = FollowerNet(NetConfig(**net_config))
    net.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in state.items()})
    return net.eval()


def _state_arrays(net: FollowerNet) -> dict[str, np.ndarray]:
    return {k: v.detach().cpu().numpy().copy() for k, v in net.state_dict().items()}


def search_episode(job: EpisodeJob, keep_results: bool = False, follow_search: bool = False) -> EpisodeOutcome:
    """Run one training episode with the job's policy, searching at chosen decisions; the
    trajectory is the one :func:`worldsim.runner.run_episode` gives with the policy.
    ``follow_search``: the search decides instead, at every follower decision with a choice
    (:class:`SearchingDecider`'s ``follow``), and no samples are kept."""
    from worldsim.maps import set_map

    net = _net_from(job.net_config, job.state_dict)
    policy = PolicyDecider(_EvalBackend(net, job.spec, path=f"iter{job.iteration}"))
    grid = set_map(job.map_split, job.map_index, job.map_size)  # type: ignore[arg-type]
    world = engine.make_world(grid, job.ep)
    st = engine.reset(world, grid.start_cells(job.ep.n_robots))
    rngs = robot_rngs(job.seed, job.ep.n_robots)
    searcher = SearchingDecider(policy, world, rngs, job.cfg, follow=follow_search)
    tracker = RewardTracker(job.ep.n_robots, job.ep.sensor.area, world.leader)
    deciders = {i: searcher for i in range(1, job.ep.n_robots)}

    def on_decision(s: engine.WorldState, d: Decision) -> None:
        searcher.state = s
        tracker.on_decision(s, d)

    while not st.done:
        searcher.state = st
        st = decide_due(st, world, deciders, rngs, on_decision)
        st = engine.step(st, world)
        tracker.on_tick(st)
    res = searcher.results
    for smp in searcher.samples:
        smp.episode, smp.round = job.episode, job.iteration
    return EpisodeOutcome(
        episode=job.episode,
        samples=searcher.samples,
        ret=tracker.episode_return(job.cfg.reward),
        comm_ratio=st.connected_ticks / max(1, st.tick),
        ticks=st.tick,
        searches=len(res),
        search_s=float(sum(r.seconds for r in res)),
        changed=sum(1 for r in res if r.best != r.policy_best),
        multi_robot=sum(1 for r in res if len(r.robots) > 1),
        simulations=sum(r.simulations for r in res),
        results=res if keep_results else [],
    )


@dataclass
class EvalJob:
    map_index: int
    map_size: int
    ep: EpisodeConfig
    seed: int
    net_config: dict[str, Any]
    state_dict: dict[str, np.ndarray]
    spec: dict[str, Any]


def eval_episode(job: EvalJob) -> dict[str, Any]:
    """One validation-map episode of the greedy policy: return, comm ratio, makespan."""
    from worldsim.maps import set_map

    net = _net_from(job.net_config, job.state_dict)
    pol = PolicyDecider(_EvalBackend(net, job.spec, path="eval"))
    return evaluate_decider(pol, [set_map("val", job.map_index, job.map_size)], job.ep, [job.seed])


def _worker_init() -> None:
    """A pool worker runs one torch thread (it ignores Ctrl-C: see :func:`spawn_pool`)."""
    import torch

    torch.set_num_threads(1)




class Runner:
    """Runs jobs on a pool of ``workers`` processes, or in this process when ``workers == 1``
    (results in job order either way). Use as a context manager: the pool is closed on exit
    (terminated on an exception). Workers run one torch thread each. With the default spawn
    start method the program's main module must be import-safe (``if __name__ ==
    "__main__":``), as the ``swarm`` command and pytest are."""

    def __init__(self, workers: int, start_method: str = "spawn") -> None:
        self.workers = int(workers)
        self.start_method = start_method
        self.pool = None
        self._sigterm: Any = None

    def __enter__(self) -> Runner:
        if self.workers > 1:
            self.pool = spawn_pool(self.workers, _worker_init, self.start_method)
            self._sigterm = sigterm_as_ctrl_c()
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            if self.pool is not None:
                end_pool(self.pool, stopped=exc[0] is not None)  # may raise the stop it held
        finally:
            self.pool = None
            restore_sigterm(self._sigterm)
            self._sigterm = None

    def imap(self, fn: Callable[[Any], Any], jobs: Sequence[Any]) -> Iterator[Any]:
        if self.pool is None:
            return map(fn, jobs)
        return self.pool.imap(fn, jobs)


# --------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------

LOG_COLUMNS = (
    "iteration",
    "n_samples",
    "loss",
    "eval_return",
    "eval_comm_ratio",
    "eval_makespan",
    "wall_s",
    "new_samples",
    "searches",
    "search_s",
    "loss_before",
    "agreement_before",
    "changed",
    "multi_robot",
    "rollout_return",
)


@dataclass
class MCTSResult:
    out: Path
    checkpoint: Path
    iterations: int
    """Iterations completed after iteration 0."""
    history: list[dict[str, Any]]


def _rng(seed: int, it: int, what: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(it), int(what), 77]))


def _torch_seed(seed: int, it: int) -> int:
    return int(np.random.SeedSequence([int(seed), int(it), 78]).generate_state(1)[0])


def episode_jobs(
    cfg: MCTSConfig, it: int, net: FollowerNet, spec: dict[str, Any]
) -> list[EpisodeJob]:
    """Iteration ``it``'s training episodes (global episode id = (it - 1) * episodes + e)."""
    from dataclasses import asdict as _asdict

    state = _state_arrays(net)
    jobs = []
    for e in range(cfg.episodes):
        g = (it - 1) * cfg.episodes + e
        n = int(cfg.n_robots[g % len(cfg.n_robots)])
        ep = replace(cfg.episode, n_robots=n, max_ticks=cfg.max_ticks)
        seed = int(np.random.SeedSequence([cfg.seed, it, e, 79]).generate_state(1)[0])
        jobs.append(
            EpisodeJob(
                g,
                it,
                cfg.maps,
                g % cfg.n_maps,
                cfg.map_size,
                ep,
                seed,
                cfg,
                _asdict(net.cfg),
                state,
                dict(spec),
            )
        )
    return jobs


def eval_jobs(cfg: MCTSConfig, net: FollowerNet, spec: dict[str, Any]) -> list[EvalJob]:
    from dataclasses import asdict as _asdict

    state = _state_arrays(net)
    ep = replace(cfg.episode, n_robots=cfg.eval_robots, max_ticks=cfg.eval_max_ticks)
    return [
        EvalJob(
            k,
            cfg.map_size,
            ep,
            cfg.seed * 1_000_003 + 500_000 + k,
            _asdict(net.cfg),
            state,
            dict(spec),
        )
        for k in range(cfg.eval_episodes)
    ]


def _evaluate(
    runner: Runner, cfg: MCTSConfig, net: FollowerNet, spec: dict[str, Any]
) -> dict[str, float]:
    if not cfg.eval_episodes:
        nan = float("nan")
        return {"return": nan, "comm_ratio": nan, "makespan": nan}
    got = list(runner.imap(eval_episode, eval_jobs(cfg, net, spec)))
    return {k: float(np.mean([g[k] for g in got])) for k in ("return", "comm_ratio", "makespan")}


def _write_log(path: Path, history: list[dict[str, Any]]) -> None:
    _write_imitation_log(path, history, LOG_COLUMNS)


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _meta(
    cfg: MCTSConfig, it: int, init: dict[str, Any], history: list[dict[str, Any]]
) -> dict[str, Any]:
    import torch

    return {
        "trainer": "mcts",
        "mcts_config": cfg.as_dict(),
        "init_checkpoint": init,
        "seed": cfg.seed,
        "iteration": it,
        "history": _plain(history),
        "python": platform.python_version(),
        "torch": str(torch.__version__),
        "numpy": np.__version__,
        "platform": platform.platform(),
    }


def _load_state(out: Path, cfg: MCTSConfig) -> dict[str, Any] | None:
    from policy.imitation import read_training_state

    return read_training_state(out, cfg.as_dict(), "iteration", RESUME_FREE, MCTS_FLAGS)


def train_mcts(cfg: MCTSConfig, log: Callable[[str], None] | None = None) -> MCTSResult:
    """MCTS policy improvement from ``cfg.init`` (module doc); returns where the results are."""
    import torch

    from policy.checkpoint import load_checkpoint, save_checkpoint

    cfg.validate()
    say = log or (lambda _msg: None)
    out = Path(cfg.out)
    check_out(out, cfg.resume)
    state = _load_state(out, cfg) if cfg.resume else None
    if cfg.resume and state is None:
        say(f"--resume: '{out}' holds no training run yet, so a new one starts there")
    init_path = Path(cfg.init)
    if state is not None and not init_path.exists() and (out / "policy.pt").is_file():
        # a resume goes on from policy.pt: the file it started from may have moved meanwhile
        net, net_cfg, spec, resumed = load_checkpoint(out / "policy.pt")
        init = dict(resumed.get("init_checkpoint") or {"path": str(init_path)})
        say(f"--init '{init_path}' is not there any more; resuming from '{out / 'policy.pt'}' (the run started "
            f"from it, sha256 {str(init.get('sha256', '?'))[:12]})")
    else:
        net, net_cfg, spec, init_meta = load_checkpoint(init_path)
        PolicyDecider(NetBackend(net, spec, path=str(init_path)))  # feature spec check: one line
        init = {
            "path": str(init_path),
            "sha256": _file_digest(init_path),
            "trainer": init_meta.get("trainer"),
            "round": init_meta.get("round"),
        }
        if state is not None and (out / "policy.pt").is_file():
            was = (load_checkpoint(out / "policy.pt")[3].get("init_checkpoint") or {}).get("sha256")
            if was and was != init["sha256"]:
                raise InputError(f"--init '{init_path}' is not the file this run started from (its sha256 was "
                                 f"{was[:12]}, now {init['sha256'][:12]}): give that file, or start a new run")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(
            f"cannot create output folder '{out}' ({exc.strerror or exc}); pass a writable --out"
        ) from None
    ckpt_path, best_path = out / "policy.pt", out / "best.pt"
    data_path, log_path, state_path = out / "dataset.npz", out / "train_log.csv", out / "state.json"
    if state is not None:
        start = int(state["iteration"]) + 1
        history = list(state["history"])
        net, _, _, meta = load_checkpoint(ckpt_path)
        if int(meta.get("iteration", -1)) != start - 1:
            raise InputError(
                f"checkpoint '{ckpt_path}' is from iteration {meta.get('iteration')}, the state says {start - 1}; start a new run"
            )
        dataset = (
            [s for s in load_dataset(data_path) if s.round < start] if data_path.is_file() else []
        )
        b = state.get("best_return")
        best = -math.inf if b is None else float(b)
        say(f"resuming '{out}' after iteration {start - 1} ({len(dataset)} samples)")
        if start > cfg.iterations:
            say(f"nothing to train: '{out}' holds iterations 0..{start - 1} and --iterations {cfg.iterations} "
                "asks for no more; raise --iterations to go on")
    else:
        start, history, dataset, best = 0, [], [], -math.inf

    def commit(it: int, row: dict[str, Any], said: str) -> None:
        """The iteration's files, then ``said`` (so a Ctrl-C held meanwhile ends the run after
        the line that names the iteration it kept)."""
        nonlocal best
        with interrupts_held():  # the iteration's files go together: a Ctrl-C waits for the last
            history.append(_plain(row))
            with staged() as stage:  # a full disk: none of them, so --resume finds the last iteration
                if dataset:
                    save_dataset(stage(data_path), dataset)
                meta = _meta(cfg, it, init, history)
                save_checkpoint(stage(ckpt_path), net, net_cfg, spec, meta)
                ret = row["eval_return"]
                if ret is not None and math.isfinite(ret) and ret > best:
                    best = float(ret)
                    save_checkpoint(stage(best_path), net, net_cfg, spec, meta)
                _write_log(stage(log_path), history)
                _write_json(
                    stage(state_path),
                    {"config": cfg.as_dict(), "iteration": it, "history": history, "best_return": best},
                )
            say(said)

    with Runner(cfg.workers, cfg.start_method) as runner, _progress(cfg.progress) as progress:
        if start == 0:
            t0 = time.perf_counter()
            ev = _evaluate(runner, cfg, net, spec)
            commit(
                0,
                {
                    "iteration": 0,
                    "n_samples": 0,
                    "loss": float("nan"),
                    "eval_return": ev["return"],
                    "eval_comm_ratio": ev["comm_ratio"],
                    "eval_makespan": ev["makespan"],
                    "wall_s": time.perf_counter() - t0,
                },
                f"iteration 0 (initial policy): eval return {ev['return']:.3f}, comm ratio "
                f"{ev['comm_ratio']:.3f}, makespan {ev['makespan']:.1f}",
            )
            start = 1
        for it in range(start, cfg.iterations + 1):
            t0 = time.perf_counter()
            jobs = episode_jobs(cfg, it, net, spec)
            task = progress.add_task(f"iteration {it}: episodes with search", total=len(jobs))
            outs: list[EpisodeOutcome] = []
            for o in runner.imap(search_episode, jobs):
                outs.append(o)
                progress.advance(task)
            new = [s for o in outs for s in o.samples]
            for s in new:
                s.round = it
            before = evaluate_samples(net, new, temperature=1.0) if new else None
            dataset.extend(new)
            dataset[:] = [s for s in dataset if s.round > it - cfg.replay]
            losses = [float("nan")]
            if len(dataset) >= 2:
                task = progress.add_task(f"iteration {it}: training", total=cfg.epochs)
                torch.manual_seed(_torch_seed(cfg.seed, it))
                losses = fit(
                    net,
                    dataset,
                    epochs=cfg.epochs,
                    batch_size=cfg.batch_size,
                    lr=cfg.lr,
                    rng=_rng(cfg.seed, it, 2),
                    temperature=1.0,
                    weight_decay=cfg.weight_decay,
                    on_epoch=lambda _e, _l, t=task: progress.advance(t),
                )
            else:
                say(
                    f"iteration {it}: fewer than 2 samples, no training (raise --episodes or max ticks)"
                )
            ev = _evaluate(runner, cfg, net, spec)
            n_search = sum(o.searches for o in outs)
            row = {
                "iteration": it,
                "n_samples": len(dataset),
                "loss": losses[-1],
                "eval_return": ev["return"],
                "eval_comm_ratio": ev["comm_ratio"],
                "eval_makespan": ev["makespan"],
                "wall_s": time.perf_counter() - t0,
                "new_samples": len(new),
                "searches": n_search,
                "search_s": sum(o.search_s for o in outs) / max(1, n_search),
                "loss_before": before["loss"] if before else float("nan"),
                "agreement_before": before["agreement"] if before else float("nan"),
                "changed": sum(o.changed for o in outs) / max(1, n_search),
                "multi_robot": sum(o.multi_robot for o in outs) / max(1, n_search),
                "rollout_return": float(np.mean([o.ret for o in outs])),
                "losses": losses,
            }
            trained = ("not trained" if len(dataset) < 2 else f"loss {losses[-1]:.4f}"
                       + (f" (before {row['loss_before']:.4f})" if before else ""))
            commit(it, row,
                   f"iteration {it}: {len(new)} new samples ({n_search} searches, "
                   f"{row['search_s']:.2f} s each), {trained}, "
                   f"eval return {ev['return']:.3f}, comm ratio {ev['comm_ratio']:.3f}, makespan {ev['makespan']:.1f}")
    if not best_path.is_file() and ckpt_path.is_file():
        best_path.write_bytes(ckpt_path.read_bytes())
    done = int(history[-1]["iteration"]) if history else 0
    return MCTSResult(out, ckpt_path, done, history)

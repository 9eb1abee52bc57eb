"""Imitation learning of the follower policy: expert labels, DAgger, the paper's reward.

**Expert labels.** For a follower's :class:`DecisionContext` the target is
:func:`worldsim.baselines.expert_logits`: 0 for candidates whose forward-predicted graph keeps
the robot connected (multi-hop) to the leader, else minus the least movement (cells) that
would reconnect it. Decisions with a single candidate carry no choice and are not stored.

**Loss.** Cross-entropy between the expert's soft choice ``softmax(expert / T)`` and the
policy's ``softmax(logits)`` over the real candidates, reported minus the target's entropy
(i.e. the KL divergence: same gradient, 0 = perfect imitation), with temperature ``T`` in cells
(default 1): every candidate the expert finds connected gets equal target mass, one that
needs one more cell of movement gets ``e^-1`` times as much. This is a listwise loss that
keeps the expert's ties (the expert's argmax is a set, often every connected candidate).
**Top-1 agreement**: the policy's argmax is one of the expert's argmax-set candidates;
**chance** is the mean over states of ``|argmax set| / K`` (a uniform random pick's rate).

**DAgger** (:func:`train_imitation`). Round 0 rolls out the expert and labels every follower
decision (behaviour cloning). Round ``r >= 1`` rolls out the current policy (with probability
``beta ** r`` per decision the expert instead; ``beta = 0`` = pure policy), labels the visited
states with the expert, aggregates them into the dataset and retrains (warm start). After
each round the policy's episode return is measured on VALIDATION (``val``) maps, never the test maps; training stops when it
changes by at most ``tolerance * max(1, |previous|)`` or after ``dagger_rounds`` rounds.
Every ``val_every``-th training episode (default: every 5th; of each team size where the two counts
share a factor, :func:`held_out`) is held out: its states are never trained on and
give the agreement column of ``train_log.csv``. A run begun before that rule (its ``state.json``
names no ``held_out_rule``) keeps the one it began with when resumed, and says so.

**Reward** (the paper's, per follower decision; :func:`decision_rewards`). A follower's
decision at tick ``t`` owns the ticks ``(t, t']`` up to its own next decision (or the end).
Its reward is ``-0.1`` (per action) ``+ new / (0.5 * sensor.area)`` ``- 0.5`` if the comm
graph was connected at ``t`` and disconnected at some tick of its segment. ``new`` is the
area the robot newly added to the TEAM map during its segment: each cell that becomes known
to the team map at a tick is credited to the robots whose own scans saw it first that tick,
split equally between them. :func:`episode_return` is the sum over follower decisions.
:class:`RewardTracker` gathers what it needs through ``run_episode``'s hooks; MCTS reuses
the same definition.

``train_log.csv`` has one row per round: ``round``, ``n_samples`` (states in the aggregated
dataset, held-out ones included), ``loss`` (mean training KL of the last epoch),
``agreement`` (top-1 agreement on the held-out states after training; on the training states
when none are held out), ``eval_return`` / ``eval_comm_ratio`` / ``eval_makespan`` (means over
the validation-map episodes), ``wall_s``; then ``chance`` (of the agreement's states), ``val_loss``,
``loss_init`` (round 0: the untrained net's loss) and ``beta``.

Runs are seeded (numpy per round from ``SeedSequence([seed, round])``, torch likewise) and
resumable: after each round the out dir holds ``policy.pt`` (latest), ``best.pt`` (best eval
return), ``dataset.npz``, ``train_log.csv`` and ``state.json`` (written last: the commit
point). A resumed run continues from the last completed round and reproduces an
uninterrupted run.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import platform
import shlex
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from policy.decider import NetBackend, PolicyDecider
from policy.features import build_features, feature_spec
from worldsim.baselines import Expert, expert_logits
from worldsim.config import EPISODE_ADDED, MAX_TICKS, EpisodeConfig
from worldsim.decision import Decider, Decision, DecisionContext
from worldsim.engine import WorldState
from worldsim.errors import InputError, replace_atomically
from worldsim.maps import SET_SIZE_MAX
from worldsim.metrics import team_gain
from worldsim.pools import interrupts_held
from worldsim.runner import run_episode

if TYPE_CHECKING:  # torch is imported where it is used: rewards and rollouts need none
    import torch

    from policy.network import FollowerNet, NetConfig

# --------------------------------------------------------------------------------------
# Reward (the paper's) and episode return
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RewardConfig:
    """The paper's reward terms (see the module doc)."""

    disconnect: float = -0.5
    """Added when the action's segment disconnects a connected comm graph."""
    action: float = -0.1
    """Added for every follower decision."""
    area_scale: float = 0.5
    """New area is divided by ``area_scale * sensor.area``."""
    split_penalty: str = "each"
    """Which follower decisions pay ``disconnect`` for a split. ``"each"``: every one made while
    the graph was connected whose segment holds a tick where it was not (so one split costs
    ``disconnect`` once per follower whose segment spans it: about -1.4 in a searched return
    with 3 followers, -3.0 with 7). ``"latest"``: each split (a tick at which the connected graph
    came apart) is charged once, to the follower decision made last before it whose segment holds
    it, the action that split the team, as the paper's "-0.5 if the action disconnects the
    graph" reads for one action."""


def decision_rewards(
    decisions: Sequence[tuple[int, int]],
    connected: np.ndarray,
    new_area: np.ndarray,
    sensor_area: float,
    leader: int = 0,
    rc: RewardConfig = RewardConfig(),
) -> np.ndarray:
    """(D,) float64 reward of each follower decision (module doc).

    ``decisions`` are ``(tick, robot)`` in decision order (leader decisions are skipped),
    ``connected`` (T+1,) bool the comm graph's connectivity after each tick 0..T,
    ``new_area`` (T+1, n) float the team-map area each robot newly explored at each tick.
    """
    conn = np.asarray(connected, bool)
    new = np.asarray(new_area, np.float64)
    t_end = len(conn) - 1
    rows = [(int(t), int(i)) for t, i in decisions if int(i) != leader]
    by_robot: dict[int, list[int]] = {}
    for t, i in rows:
        by_robot.setdefault(i, []).append(t)
    nxt: dict[tuple[int, int], int] = {}
    for i, ticks in by_robot.items():
        for a, b in zip(ticks, [*ticks[1:], t_end], strict=True):
            nxt[(a, i)] = b  # the segment (a, b]: up to the robot's next decision
    if rc.split_penalty not in SPLIT_PENALTIES:
        raise InputError(f"reward split_penalty {rc.split_penalty!r}: give one of {', '.join(SPLIT_PENALTIES)}")
    out = np.empty(len(rows))
    scale = rc.area_scale * sensor_area
    each = rc.split_penalty == "each"
    for d, (t, i) in enumerate(rows):
        t2 = nxt[(t, i)]
        seg = slice(t + 1, t2 + 1)
        r = rc.action + float(new[seg, i].sum()) / scale
        if each and t <= t_end and conn[t] and not conn[seg].all():
            r += rc.disconnect
        out[d] = r
    if not each:  # "latest": each split once, to the last decision before it whose segment holds it
        for s in np.nonzero(conn[:-1] & ~conn[1:])[0] + 1:
            holding = [d for d, (t, i) in enumerate(rows) if t < s <= nxt[(t, i)]]
            if holding:  # the latest tick; of one tick, the last to decide
                out[max(holding, key=lambda d: (rows[d][0], d))] += rc.disconnect
    return out


SPLIT_PENALTIES = ("each", "latest")
"""The values of :attr:`RewardConfig.split_penalty`."""


def episode_return(rewards: np.ndarray) -> float:
    """The episode return: the undiscounted sum of the follower decisions' rewards."""
    return float(np.sum(rewards))


class RewardTracker:
    """Collects what :func:`decision_rewards` needs through ``run_episode``'s hooks.

    Pass ``on_tick=tracker.on_tick, on_decision=tracker.on_decision``; afterwards
    :meth:`rewards` gives the follower decisions' rewards, :meth:`episode_return` their sum.
    """

    def __init__(self, n_robots: int, sensor_area: float, leader: int = 0) -> None:
        self.n = n_robots
        self.sensor_area = sensor_area
        self.leader = leader
        self.decisions: list[tuple[int, int]] = []
        self._conn: dict[int, bool] = {}
        self._new: dict[int, np.ndarray] = {}
        self._team: np.ndarray | None = None

    def on_decision(self, st: WorldState, d: Decision) -> None:
        if self._team is None:
            self._team = st.team.copy()
        self._conn.setdefault(st.tick, bool(st.connected))
        self.decisions.append((st.tick, d.robot))

    def on_tick(self, st: WorldState) -> None:
        self._conn[st.tick] = bool(st.connected)
        prev = self._team if self._team is not None else np.zeros_like(st.team)
        self._new[st.tick] = team_gain(prev, st.team, st.new_cells, self.n)
        self._team = st.team.copy()

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """``connected`` (T+1,) and ``new_area`` (T+1, n) as :func:`decision_rewards` wants."""
        t = max([*self._conn, *self._new, 0])
        conn = np.ones(t + 1, bool)
        last = True
        for k in range(t + 1):
            last = self._conn.get(k, last)
            conn[k] = last
        new = np.zeros((t + 1, self.n))
        for k, g in self._new.items():
            new[k] = g
        return conn, new

    def rewards(self, rc: RewardConfig = RewardConfig()) -> np.ndarray:
        conn, new = self.arrays()
        return decision_rewards(self.decisions, conn, new, self.sensor_area, self.leader, rc)

    def episode_return(self, rc: RewardConfig = RewardConfig()) -> float:
        return episode_return(self.rewards(rc))


# --------------------------------------------------------------------------------------
# Samples, loss, agreement
# --------------------------------------------------------------------------------------


@dataclass
class Sample:
    """One labelled follower decision."""

    x: np.ndarray  # (K, N, 5) float32
    adj: np.ndarray  # (K, N, N) uint8 0/1
    alive: np.ndarray  # (N,) uint8: the node mask of every candidate graph
    target: np.ndarray  # (K,) float32 expert logits (0 connected, -cells to reconnect)
    episode: int = 0  # global episode id
    round: int = 0  # DAgger round that collected it
    held_out: bool = False  # validation state, never trained on

    @property
    def k(self) -> int:
        return len(self.target)

    def features(self) -> dict[str, np.ndarray]:
        k, n = self.x.shape[:2]
        return {
            "x": self.x,
            "adj": self.adj.astype(np.float32),
            "node_mask": np.broadcast_to(self.alive.astype(np.float32), (k, n)).copy(),
            "cand_mask": np.ones(k, np.float32),
            "target": self.target.astype(np.float32),
        }


def make_sample(ctx: DecisionContext, future_poses: bool = True) -> Sample | None:
    """Features and expert target of one decision; None when it carries no choice (K < 2)
    or the expert gives no finite logit."""
    if len(ctx.cands) < 2:
        return None
    target = np.asarray(expert_logits(ctx), np.float64)
    if not np.isfinite(target).all():
        return None
    f = build_features(ctx, future_poses)
    return Sample(
        x=f["x"],
        adj=f["adj"].astype(np.uint8),
        alive=f["node_mask"][0].astype(np.uint8),
        target=target.astype(np.float32),
    )


def soft_targets(target: torch.Tensor, cand_mask: torch.Tensor, temperature: float) -> torch.Tensor:
    """(B, K) ``softmax(target / T)`` over real candidates, 0 on padding."""
    import torch

    z = torch.where(cand_mask > 0.5, target / temperature, torch.full_like(target, -math.inf))
    return torch.softmax(z, dim=-1)


def imitation_loss(
    logits: torch.Tensor, target: torch.Tensor, cand_mask: torch.Tensor, temperature: float = 1.0
) -> torch.Tensor:
    """Mean over the batch of ``CE(p*, softmax(logits)) - H(p*)`` with
    ``p* = softmax(target / T)``: the KL divergence from the expert's soft choice, which has
    the cross-entropy's gradient and is 0 for a perfect imitation (module doc)."""
    import torch

    p = soft_targets(target, cand_mask, temperature)
    real = cand_mask > 0.5
    masked = torch.where(real, logits, torch.full_like(logits, -1e9))
    logp = torch.where(real, torch.log_softmax(masked, dim=-1), torch.zeros_like(logits))
    logq = torch.where(p > 0, torch.log(p.clamp_min(1e-30)), torch.zeros_like(p))
    return (p * (logq - logp)).sum(-1).mean()


def argmax_set(target: np.ndarray, mask: np.ndarray | None = None, tol: float = 1e-6) -> np.ndarray:
    """(…, K) bool: the candidates whose expert logit is within ``tol`` of the best real one."""
    t = np.asarray(target, np.float64)
    m = np.ones_like(t, bool) if mask is None else np.asarray(mask) > 0.5
    t = np.where(m, t, -np.inf)
    return (t >= t.max(axis=-1, keepdims=True) - tol) & m


def agreement(
    logits: np.ndarray, target: np.ndarray, mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per state: (policy argmax is in the expert's argmax set, chance = |set| / K)."""
    m = np.asarray(mask) > 0.5
    pick = np.argmax(np.where(m, logits, -np.inf), axis=-1)
    best = argmax_set(target, m)
    hit = np.take_along_axis(best, pick[..., None], axis=-1)[..., 0]
    chance = best.sum(-1) / np.maximum(m.sum(-1), 1)
    return hit, chance


def _batches(
    samples: Sequence[Sample], order: np.ndarray, batch_size: int
) -> Iterator[dict[str, torch.Tensor]]:
    import torch

    from policy.features import collate

    for s in range(0, len(order), batch_size):
        b = collate([samples[i].features() for i in order[s : s + batch_size]])
        yield {k: torch.from_numpy(v) for k, v in b.items()}


def evaluate_samples(
    net: FollowerNet, samples: Sequence[Sample], temperature: float = 1.0, batch_size: int = 64
) -> dict[str, float]:
    """Loss, top-1 agreement and chance of ``net`` (eval mode) over ``samples``.

    ``informative_*`` restrict to states where the expert's argmax set is not every
    candidate (the states where a choice matters)."""
    import torch

    if not samples:
        nan = float("nan")
        return {
            "n": 0,
            "loss": nan,
            "agreement": nan,
            "chance": nan,
            "informative_n": 0,
            "informative_agreement": nan,
            "informative_chance": nan,
        }
    was = net.training
    net.eval()
    losses, hits, chances = [], [], []
    with torch.inference_mode():
        for b in _batches(samples, np.arange(len(samples)), batch_size):
            logits = net(b["x"], b["adj"], b["node_mask"], b["cand_mask"])
            loss = imitation_loss(logits, b["target"], b["cand_mask"], temperature)
            losses.append(float(loss) * len(logits))
            h, c = agreement(logits.numpy(), b["target"].numpy(), b["cand_mask"].numpy())
            hits.append(h)
            chances.append(c)
    net.train(was)
    hit = np.concatenate(hits)
    ch = np.concatenate(chances)
    info = ch < 1.0 - 1e-9
    return {
        "n": len(samples),
        "loss": float(np.sum(losses) / len(samples)),
        "agreement": float(hit.mean()),
        "chance": float(ch.mean()),
        "informative_n": int(info.sum()),
        "informative_agreement": float(hit[info].mean()) if info.any() else float("nan"),
        "informative_chance": float(ch[info].mean()) if info.any() else float("nan"),
    }


def fit(
    net: FollowerNet,
    samples: Sequence[Sample],
    *,
    epochs: int,
    batch_size: int,
    lr: float,
    rng: np.random.Generator,
    temperature: float = 1.0,
    weight_decay: float = 0.0,
    on_epoch: Callable[[int, float], None] | None = None,
) -> list[float]:
    """Train ``net`` in place for ``epochs`` over ``samples`` (fresh Adam); mean loss per epoch,
    NaN for an epoch that trained on nothing (one state alone is left out, below): 0 there read
    as a perfect imitation of states the net never saw."""
    import torch

    opt = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=weight_decay)
    net.train()
    out = []
    for ep in range(epochs):
        order = rng.permutation(len(samples))
        if len(order) % batch_size == 1:
            order = order[:-1]  # a batch of one state has degenerate BatchNorm statistics
        total, count = 0.0, 0
        for b in _batches(samples, order, batch_size):
            logits = net(b["x"], b["adj"], b["node_mask"], b["cand_mask"])
            loss = imitation_loss(logits, b["target"], b["cand_mask"], temperature)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            opt.step()
            total += float(loss.detach()) * len(logits)
            count += len(logits)
        out.append(total / count if count else float("nan"))
        if on_epoch is not None:
            on_epoch(ep, out[-1])
    net.eval()
    return out


# --------------------------------------------------------------------------------------
# Rollouts
# --------------------------------------------------------------------------------------


class Recorder:
    """A Decider wrapper that stores every follower decision's features and expert target
    (when ``label``), then delegates to ``inner``. Recording draws no random numbers and
    changes nothing in the rollout."""

    def __init__(self, inner: Decider, future_poses: bool = True, label: bool = True) -> None:
        self.inner = inner
        self.name = inner.name
        self.future_poses = future_poses
        self.label = label
        self.samples: list[Sample] = []
        self.contexts = 0

    def scores(self, ctx: DecisionContext) -> np.ndarray:
        self.contexts += 1
        if self.label:
            s = make_sample(ctx, self.future_poses)
            if s is not None:
                self.samples.append(s)
        return self.inner.scores(ctx)


class Mixture:
    """DAgger's mixed policy: per decision the expert with probability ``beta``, else
    ``policy``; draws from its own ``rng`` (never the robot's)."""

    def __init__(
        self, policy: Decider, expert: Decider, beta: float, rng: np.random.Generator
    ) -> None:
        self.policy, self.expert, self.beta, self.rng = policy, expert, float(beta), rng
        self.name = policy.name if beta <= 0 else f"mix({beta:.2f}):{policy.name}"

    def scores(self, ctx: DecisionContext) -> np.ndarray:
        if self.beta > 0 and self.rng.random() < self.beta:
            return self.expert.scores(ctx)
        return self.policy.scores(ctx)


@dataclass
class Collected:
    samples: list[Sample] = field(default_factory=list)
    metrics: list[Any] = field(default_factory=list)  # EpisodeMetrics per episode
    returns: list[float] = field(default_factory=list)


def collect(
    maps: Sequence[Any],
    cfg: EpisodeConfig | Sequence[EpisodeConfig],
    decider: Decider,
    seeds: Sequence[int],
    label_with_expert: bool = True,
    *,
    future_poses: bool = True,
    max_samples_per_episode: int | None = None,
    episode_ids: Sequence[int] | None = None,
    rng: np.random.Generator | None = None,
    on_episode: Callable[[int], None] | None = None,
) -> Collected:
    """Roll out ``decider`` on ``maps[i]`` with ``cfg[i]`` (one config or one per episode:
    team sizes may differ) and ``seeds[i]``; record every follower decision's features and
    expert target. Also returns each episode's metrics and return.

    ``max_samples_per_episode`` keeps a uniform random subset (drawn from ``rng``) of an
    episode's states, so that long episodes with many re-decisions do not dominate.
    """
    cfgs = [cfg] * len(maps) if isinstance(cfg, EpisodeConfig) else list(cfg)
    if not (len(maps) == len(cfgs) == len(seeds)):
        raise ValueError(
            f"collect needs as many maps ({len(maps)}), configs ({len(cfgs)}) and seeds ({len(seeds)})"
        )
    ids = list(range(len(maps))) if episode_ids is None else list(episode_ids)
    rng = rng if rng is not None else np.random.default_rng(0)
    out = Collected()
    for e, (grid, c, seed) in enumerate(zip(maps, cfgs, seeds, strict=True)):
        rec = Recorder(decider, future_poses, label=label_with_expert)
        tracker = RewardTracker(c.n_robots, c.sensor.area)
        res = run_episode(
            grid, c, rec, seed=int(seed), on_tick=tracker.on_tick, on_decision=tracker.on_decision
        )
        samples = rec.samples
        if max_samples_per_episode is not None and len(samples) > max_samples_per_episode:
            keep = np.sort(rng.choice(len(samples), max_samples_per_episode, replace=False))
            samples = [samples[i] for i in keep]
        for s in samples:
            s.episode = int(ids[e])
        out.samples.extend(samples)
        out.metrics.append(res.metrics)
        out.returns.append(tracker.episode_return())
        if on_episode is not None:
            on_episode(e)
    return out


# --------------------------------------------------------------------------------------
# Dataset files
# --------------------------------------------------------------------------------------


def save_dataset(path: str | os.PathLike[str], samples: Sequence[Sample]) -> Path:
    """Write samples to one ``.npz`` (ragged arrays concatenated, with K and N per sample)."""
    path = Path(path)
    ks = np.array([s.x.shape[0] for s in samples], np.int64)
    ns = np.array([s.x.shape[1] for s in samples], np.int64)

    def cat(arrs: list[np.ndarray], dtype: type) -> np.ndarray:
        return np.concatenate([a.reshape(-1) for a in arrs]) if arrs else np.zeros(0, dtype)

    payload = {
        "format": np.array("swarm-imitation-dataset/1"),
        "k": ks,
        "n": ns,
        "x": cat([s.x for s in samples], np.float32).astype(np.float32),
        "adj": cat([s.adj for s in samples], np.uint8).astype(np.uint8),
        "alive": cat([s.alive for s in samples], np.uint8).astype(np.uint8),
        "target": cat([s.target for s in samples], np.float32).astype(np.float32),
        "episode": np.array([s.episode for s in samples], np.int64),
        "round": np.array([s.round for s in samples], np.int64),
        "held_out": np.array([s.held_out for s in samples], bool),
    }
    tmp = path.with_name(path.name + ".tmp.npz")
    try:
        np.savez(tmp, **payload)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def load_dataset(path: str | os.PathLike[str]) -> list[Sample]:
    """Read a dataset written by :func:`save_dataset`; one-line InputError if unreadable."""
    import zipfile
    import zlib

    try:
        # the file opened here: np.load leaves it open when it is no zip (a cut one: BadZipFile)
        with open(path, "rb") as f, np.load(f, allow_pickle=False) as z:
            if str(z["format"]) != "swarm-imitation-dataset/1":
                raise KeyError("format")
            d = {k: z[k] for k in z.files}
    except (OSError, KeyError, ValueError, TypeError, EOFError, zipfile.BadZipFile, zlib.error) as exc:  # TypeError: an .npy
        raise InputError(
            f"dataset '{path}' is not readable ({type(exc).__name__}); start a new run"
        ) from None
    try:
        return _samples_of(d)
    except (KeyError, ValueError, TypeError, IndexError) as exc:  # the right tag, a damaged body
        raise InputError(
            f"dataset '{path}' is damaged ({type(exc).__name__}: {str(exc)[:80]}); start a new run"
        ) from None


def _samples_of(d: dict[str, np.ndarray]) -> list[Sample]:
    out = []
    ox = oa = oal = ot = 0
    for i, (k, n) in enumerate(zip(d["k"], d["n"], strict=True)):
        k, n = int(k), int(n)
        if k < 0 or n < 0:
            raise ValueError(f"sample {i} has {k} candidates and {n} robots")
        x = d["x"][ox : ox + k * n * 5].reshape(k, n, 5)
        adj = d["adj"][oa : oa + k * n * n].reshape(k, n, n)
        alive = d["alive"][oal : oal + n]
        target = d["target"][ot : ot + k]
        if len(alive) != n or len(target) != k:
            raise ValueError(f"sample {i} is cut short")
        ox, oa, oal, ot = ox + k * n * 5, oa + k * n * n, oal + n, ot + k
        out.append(
            Sample(
                x,
                adj,
                alive,
                target,
                int(d["episode"][i]),
                int(d["round"][i]),
                bool(d["held_out"][i]),
            )
        )
    return out


# --------------------------------------------------------------------------------------
# DAgger training
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrainConfig:
    """Imitation + DAgger training run (see the module doc)."""

    seed: int = 0
    """Seeds maps order, robots' streams, network init, shuffling."""
    n_robots: tuple[int, ...] = (3, 4, 5, 6, 8)
    """Team sizes of the training episodes, cycled over episodes."""
    maps: str = "train"
    """Map split of the training episodes ('train'; the evaluation that picks the best round
    always uses 'val', never the benchmarks' 'test')."""
    n_maps: int = 50
    """Maps in the training split (map K has seed K)."""
    map_size: int = 100
    """Side in cells of the training and evaluation maps."""
    episodes: int = 20
    """Training episodes per round."""
    dagger_rounds: int = 5
    """DAgger rounds after round 0 (behaviour cloning): at most 1 + dagger_rounds rounds."""
    epochs: int = 10
    """Epochs over the aggregated dataset per round."""
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 0.0
    hidden: int = 64
    """GIN hidden size (3 * hidden must be divisible by 4, the attention heads)."""
    use_transformer: bool = True
    """False = the paper's "no transformer" ablation."""
    future_poses: bool = True
    """False = the paper's "no future poses" ablation (goal formations)."""
    temperature: float = 1.0
    """Softmax temperature of the expert's logits, in cells."""
    beta: float = 0.0
    """DAgger mixing: round r >= 1 uses the expert per decision with probability beta**r."""
    max_ticks: int = 400
    """Tick cap of training episodes (keeps rounds fast)."""
    max_samples_per_episode: int = 200
    """States kept per training episode (uniform subset)."""
    val_every: int = 5
    """Every val_every-th training episode is held out for the agreement metric (0 = none)."""
    eval_robots: int = 5
    """Team size of the evaluation episodes."""
    eval_episodes: int = 5
    """Evaluation episodes per round, on VALIDATION (val) maps 0..eval_episodes-1, never the test maps."""
    eval_max_ticks: int = 1500
    """Tick cap of evaluation episodes."""
    tolerance: float = 0.02
    """Stop when the eval return changes by at most tolerance * max(1, |previous|)."""
    out: str = "runs/imitate"
    """Output folder (checkpoints, dataset, log, state)."""
    resume: bool = False
    """Continue the run saved in ``out`` from its last completed round."""
    progress: bool = True
    """Show a rich progress bar (only when stderr is a terminal)."""
    threads: int = 1
    """Torch threads of the training process. The network is small, so more rarely help, and
    on a busy host they spin: ``swarm train imitate --quick`` took 19.9 s with 1 and 20.3 s
    (33 s of CPU) with 2 on this idle 2-core host, and a QA run beside other work 4 min with
    torch's choice (2) against 21 s with 1. The same seed gives the same run only at the same
    count (sums in another order), so a resume keeps it."""
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)
    """Everything else about the episodes (sensor, comm, goals, pacing); n_robots and
    max_ticks are set per episode from the fields above."""

    def validate(self) -> None:
        import os

        most = max(1, os.cpu_count() or 1) * 4  # more than that only slows it (and far more crashed OpenCV)
        if not 1 <= int(self.threads) <= most:
            raise InputError(f"train config threads (--threads) must be in [1, {most}] (4 per CPU of this host), "
                             f"got {self.threads}")
        if not self.n_robots or any(not 2 <= n <= 64 for n in self.n_robots):
            raise InputError(
                f"training robot counts must be in [2, 64], got {list(self.n_robots)}; pass e.g. --robots 3,4,5"
            )
        if self.maps != "train":
            raise InputError(f"training maps must be the 'train' split, got {self.maps!r}")
        check_counts(self, "train config", IMITATE_FLAGS, (
            ("n_maps", 1, SET_MAPS),
            ("map_size", 16, None),  # its upper bound: check_maps_and_eval_team
            ("episodes", 1, COUNT_MAX),
            ("dagger_rounds", 0, ROUNDS_MAX),
            ("epochs", 1, ROUNDS_MAX),
            ("batch_size", 2, COUNT_MAX),
            ("hidden", 1, None),  # NetConfig's
            ("max_ticks", 1, None),  # the episode config's
            ("max_samples_per_episode", 1, COUNT_MAX),
            ("val_every", 0, COUNT_MAX),
            ("eval_robots", 2, None),
            ("eval_episodes", 0, SET_MAPS),
            ("eval_max_ticks", 1, TICKS_MAX),
        ))
        import math

        for name, value, ok, need in (
            ("lr (--lr)", self.lr, 0 < self.lr <= 10, "in (0, 10]"),
            ("temperature", self.temperature, 0 < self.temperature < math.inf, "finite and > 0"),
            ("tolerance (--tolerance)", self.tolerance, 0 <= self.tolerance < math.inf, "finite and >= 0"),
            ("weight_decay", self.weight_decay, 0 <= self.weight_decay < math.inf, "finite and >= 0"),
        ):
            if not ok:
                raise InputError(f"train config {name} must be {need}, got {value}")
        if not 0 <= self.beta <= 1:
            raise InputError(f"train config beta (--beta) must be in [0, 1], got {self.beta}")
        net = self.net_config()
        if net.use_transformer and net.embed_dim % net.heads:  # heads is no flag: say what --hidden needs
            step = net.heads // math.gcd(net.heads, net.gin_layers)
            raise InputError(f"train config hidden (--hidden) must be a multiple of {step} with the Transformer "
                             f"({net.heads} heads over {net.gin_layers} x hidden entries), got {self.hidden}; "
                             f"pass e.g. --hidden {max(step, self.hidden // step * step)}, or --no-transformer")
        net.validate()
        check_maps_and_eval_team(self)
        replace(self.episode, n_robots=max(self.n_robots), max_ticks=self.max_ticks).validate()

    def net_config(self) -> NetConfig:
        from policy.network import NetConfig

        return NetConfig(hidden=self.hidden, use_transformer=self.use_transformer)

    def as_dict(self) -> dict[str, Any]:
        """JSON-plain dict (tuples as lists)."""
        return json.loads(json.dumps(asdict(self)))


RESUME_FREE = ("dagger_rounds", "resume", "progress", "out")
"""TrainConfig fields a resumed run may change."""
LOG_COLUMNS = (
    "round",
    "n_samples",
    "loss",
    "agreement",
    "eval_return",
    "eval_comm_ratio",
    "eval_makespan",
    "wall_s",
    "chance",
    "val_loss",
    "loss_init",
    "beta",
)


@dataclass
class TrainResult:
    out: Path
    checkpoint: Path
    rounds: int
    """Rounds completed (round 0 included)."""
    converged: bool
    history: list[dict[str, Any]]


def _round_rng(seed: int, r: int, what: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(r), int(what)]))


def _torch_seed(seed: int, r: int, what: int = 7) -> int:
    return int(np.random.SeedSequence([int(seed), int(r), what]).generate_state(1)[0])


def _train_episodes(cfg: TrainConfig, r: int, rule: str = "per-size") -> list[tuple[int, Any, EpisodeConfig, int, bool]]:
    """(episode id, map, config, seed, held_out) of round r's training episodes; ``rule`` is
    :func:`held_out`'s (the one the run began with: ``HELD_OUT_RULES``)."""
    from worldsim.maps import set_map

    out = []
    for e in range(cfg.episodes):
        g = r * cfg.episodes + e
        grid = set_map("train", g % cfg.n_maps, cfg.map_size)
        n = cfg.n_robots[g % len(cfg.n_robots)]
        ep = replace(cfg.episode, n_robots=int(n), max_ticks=cfg.max_ticks)
        out.append((g, grid, ep, cfg.seed * 1_000_003 + g, held_out(g, len(cfg.n_robots), cfg.val_every, rule)))
    return out


HELD_OUT_RULES = ("per-size", "every-nth")
""":func:`held_out`'s rules: today's, and the one of runs begun before it (their ``state.json``
names none), which a resumed run keeps, so that it goes on as it began."""


def held_out(g: int, n_sizes: int, val_every: int, rule: str = "per-size") -> bool:
    """Whether training episode ``g`` (of team size ``n_robots[g % n_sizes]``) is held out:
    every ``val_every``-th episode, where that spreads over every team size (the two counts
    coprime); else every ``val_every``-th episode of each size. With 5 sizes and every 5th
    episode held out, every team of 8 of ``--robots 3,4,5,6,8`` was held out, so imitation
    never trained on one: that is rule ``"every-nth"``, which runs begun before this one kept."""
    if val_every <= 0:
        return False
    if rule == "every-nth" or math.gcd(val_every, n_sizes) == 1:
        return g % val_every == val_every - 1
    q, s = divmod(g, n_sizes)  # the q-th episode of size s
    return (q + s) % val_every == val_every - 1


def evaluate_decider(
    decider: Decider, maps: Sequence[Any], cfg: EpisodeConfig, seeds: Sequence[int]
) -> dict[str, Any]:
    """Mean return, comm ratio and makespan of ``decider`` over episodes (and each one)."""
    rets, comm, ticks, per = [], [], [], []
    for grid, seed in zip(maps, seeds, strict=True):
        tr = RewardTracker(cfg.n_robots, cfg.sensor.area)
        res = run_episode(
            grid, cfg, decider, seed=int(seed), on_tick=tr.on_tick, on_decision=tr.on_decision
        )
        m = res.metrics
        rets.append(tr.episode_return())
        comm.append(m.comm_ratio)
        ticks.append(m.ticks)
        per.append({**m.summary(), "return": rets[-1]})

    def mean(v: list[float]) -> float:
        return float(np.mean(v)) if v else float("nan")

    return {
        "return": mean(rets),
        "comm_ratio": mean(comm),
        "makespan": mean(ticks),
        "episodes": per,
    }


def _eval_set(cfg: TrainConfig) -> tuple[list[Any], EpisodeConfig, list[int]]:
    from worldsim.maps import set_map

    maps = [set_map("val", k, cfg.map_size) for k in range(cfg.eval_episodes)]
    ep = replace(cfg.episode, n_robots=cfg.eval_robots, max_ticks=cfg.eval_max_ticks)
    seeds = [cfg.seed * 1_000_003 + 500_000 + k for k in range(cfg.eval_episodes)]
    return maps, ep, seeds


def _meta(
    cfg: TrainConfig, r: int, n_samples: int, history: list[dict[str, Any]]
) -> dict[str, Any]:
    import torch

    return {
        "trainer": "imitation+dagger",
        "config": cfg.as_dict(),
        "seed": cfg.seed,
        "round": r,
        "rounds_done": r + 1,
        "n_samples": n_samples,
        "history": _plain(history),
        "python": platform.python_version(),
        "torch": str(torch.__version__),
        "numpy": np.__version__,
        "platform": platform.platform(),
    }


def _plain(value: Any) -> Any:
    """Non-finite floats -> None (checkpoint meta and JSON must be finite)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


@contextmanager
def staged() -> Iterator[Callable[[Path], Path]]:
    """Files a round writes together: ``stage(path)`` is where to write ``path``'s new
    content, and at the end of the block each replaces its path, in the order staged (the
    last, ``state.json``, is the commit point). When one fails to be written (a full disk),
    none replaces its path: a round that wrote policy.pt and then stopped short of state.json
    left a run that ``--resume`` refused ("checkpoint is from round 1, the state says 0")."""
    pending: list[tuple[Path, Path]] = []

    def stage(path: Path) -> Path:
        nxt = path.with_name(path.name + ".next")
        pending.append((nxt, path))
        return nxt

    try:
        yield stage
        for nxt, path in pending:
            os.replace(nxt, path)
    finally:
        for nxt, _ in pending:
            nxt.unlink(missing_ok=True)


def _ordinal(k: int) -> str:
    """``1st``, ``2nd``, ``3rd``, ``4th``, ..., ``11th``, ``12th``, ``13th``, ``21st``."""
    suffix = "th" if 10 <= k % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(k % 10, "th")
    return f"{k}{suffix}"


def _write_json(path: Path, payload: Any) -> None:
    text = json.dumps(_plain(payload), indent=2) + "\n"
    replace_atomically(path, lambda f: f.write(text.encode()))  # a full disk leaves no temporary file


def _write_log(path: Path, history: list[dict[str, Any]], columns: Sequence[str] = LOG_COLUMNS) -> None:
    """The per-round (or per-iteration) CSV log, one ``columns`` row per entry of ``history``."""
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore")
    w.writeheader()
    for row in history:
        w.writerow({k: ("" if row.get(k) is None else _fmt(row.get(k))) for k in columns})
    replace_atomically(path, lambda f: f.write(buf.getvalue().encode()))


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.6g}"
    return v


def _progress(enabled: bool):
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(stderr=True, emoji=False, markup=False)
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        disable=not (enabled and sys.stderr.isatty()),
        transient=False,
    )


COUNT_MAX = 100_000
"""The most episodes per round, samples per episode, batch size (and the like) a training run
takes: a list of that many is made at once, and a larger count is a typo, not a plan."""
ROUNDS_MAX = 10_000
"""The most rounds, iterations or epochs."""
TICKS_MAX = MAX_TICKS
"""The most ticks of an episode (EpisodeConfig's max_ticks)."""
SET_MAPS = SET_SIZE_MAX
"""Maps in a map set: no more can be drawn from one."""


def check_counts(cfg: Any, what: str, flags: dict[str, str], bounds: Sequence[tuple[str, int, int | None]]) -> None:
    """Each ``(name, lo, hi)`` of ``bounds``: ``cfg.name`` in [lo, hi] (hi None: no bound here),
    else one InputError that names the setting and its flag."""
    for name, lo, hi in bounds:
        v = int(getattr(cfg, name))
        if v < lo or (hi is not None and v > hi):
            need = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
            raise InputError(f"{what} {flagged(name, flags)} must be {need}, got {getattr(cfg, name)}")


def check_maps_and_eval_team(cfg: Any) -> None:
    """The upper bounds of a training run's ``map_size`` and ``eval_robots`` (shared with
    MCTS), checked with the config, before anything is written to ``--out``."""
    if not 16 <= int(cfg.map_size) <= 4096:
        raise InputError(f"train config map_size (--size) must be in [16, 4096], got {cfg.map_size}; pass e.g. --size 100")
    if not 2 <= int(cfg.eval_robots) <= 64:
        raise InputError(f"train config eval_robots (--eval-robots) must be in [2, 64], got {cfg.eval_robots}; "
                         "pass e.g. --eval-robots 5")


PATH_SETTINGS = ("init",)
"""Settings that name a file: a resume compares the files they name, not their spelling."""


RECORDED_SINCE = {"threads": "torch's choice"}
"""Settings that runs began to record later, and what a run that does not record one had:
a resume compares them only where the run recorded them."""


NESTED_SINCE = {"reward": {"split_penalty": "each"}, "episode": EPISODE_ADDED}
"""Fields of a table setting that runs began to record later, and what a run that does not
record one had (a resume fills them in before it compares), at any depth: the lidar and the
line of sight had one way each before ``--lidar`` and ``--los`` (e1ce683, ca19623), so a run
begun before them, which recorded neither, resumed nowhere."""


def _filled(saved: dict, since: dict) -> dict:
    out = dict(saved)
    for k, v in since.items():
        if isinstance(v, dict):
            if isinstance(out.get(k), dict):
                out[k] = _filled(out[k], v)
        else:
            out.setdefault(k, v)
    return out


def _same_setting(key: str, saved: Any, now: Any) -> bool:
    if key in NESTED_SINCE and isinstance(saved, dict):
        saved = _filled(saved, NESTED_SINCE[key])
    if key in PATH_SETTINGS and isinstance(saved, str) and isinstance(now, str) and saved and now:
        return Path(saved).absolute().resolve() == Path(now).absolute().resolve()  # a relative one: from here
    return saved == now


def read_training_state(out: Path, now: dict[str, Any], counter: str, resume_free,
                        flags: dict[str, str] | None = None) -> dict[str, Any] | None:
    """The ``state.json`` of a run in ``out`` (None if there is none), checked against the
    settings ``now`` (keys in ``resume_free`` may change on resume); shared with MCTS."""
    state_path = out / "state.json"
    if not state_path.is_file():
        return None
    try:
        state = json.loads(state_path.read_text())
        ok = (
            type(state) is dict
            and type(state.get("config")) is dict
            and type(state.get(counter)) is int
            and type(state.get("history")) is list
            and all(type(row) is dict for row in state["history"])
            and type(state.get("best_return", None)) in (type(None), int, float)
            and type(state.get("converged", False)) is bool
        )
    except (OSError, ValueError):
        ok, state = False, None
    if not ok and (cmd := _other_trainer(state, counter)):
        raise InputError(f"'{out}' holds a `{cmd}` run; resume it with `{cmd} --out {shlex.quote(str(out))} --resume`, or pass another --out")
    if not ok:
        raise InputError(
            f"training state '{state_path}' is unreadable or damaged; start a new run in another --out"
        )
    saved = state["config"]
    diff = sorted(k for k in now if k not in resume_free and not (k in RECORDED_SINCE and k not in saved)
                  and not _same_setting(k, saved.get(k), now[k]))
    if diff:
        named = [flagged(k, flags or {}) + _had(k, saved.get(k)) for k in diff]
        raise InputError(
            f"cannot resume '{out}': the run was started with other settings "
            f"({', '.join(named)}); "
            "pass the same options as the first run, or another --out"
        )
    return state


def _had(name: str, saved: Any) -> str:
    """``: it had 2`` for a setting the resume refuses: with ``--quick`` or a default behind it, the
    value to pass again is not on the first run's command line. A table (the reward's) is left
    out: the flag named is the one of its entries that differs."""
    if name in PATH_SETTINGS or (type(saved) in (int, float, str, bool)):
        return f": it had {saved!r}"
    if type(saved) is list and all(type(v) in (int, float, str) for v in saved):
        return f": it had {','.join(map(str, saved))}"  # as --robots 3,4 takes it
    return ""


RUN_FILES = ("policy.pt", "best.pt", "dataset.npz", "train_log.csv")
"""What a training run writes in its --out besides ``state.json`` (both trainers)."""


IMITATE_FLAGS = {"map_size": "--size", "episodes": "--episodes", "dagger_rounds": "--rounds", "epochs": "--epochs",
                 "batch_size": "--batch-size", "hidden": "--hidden", "max_ticks": "--max-ticks",
                 "eval_robots": "--eval-robots", "eval_episodes": "--eval-episodes", "beta": "--beta", "lr": "--lr",
                 "tolerance": "--tolerance", "seed": "--seed", "n_robots": "--robots", "threads": "--threads",
                 "use_transformer": "--no-transformer", "future_poses": "--no-future-poses"}
"""The `swarm train imitate` flag of each TrainConfig field that has one (for messages)."""


def flagged(name: str, flags: dict[str, str]) -> str:
    """``name (--flag)`` when the field has a flag, else ``name``."""
    return f"{name} ({flags[name]})" if name in flags else name


def check_out(out: Path, resume: bool) -> None:
    """Refuse an ``--out`` whose files a run would overwrite: a run there (unless resumed),
    or files of those names that no run there wrote (a copy kept by hand, say)."""
    if out.exists() and not out.is_dir():
        raise InputError(f"--out '{out}' is a file, not a folder; pass a folder for the run")
    if (out / "state.json").is_file():
        if not resume:
            raise InputError(f"'{out}' already holds a training run; pass --resume to continue it or another --out")
        return
    found = [n for n in RUN_FILES if (out / n).exists()]
    if found:
        raise InputError(f"'{out}' holds {', '.join(found)} but no training run (no state.json), and a run there "
                         "would overwrite them; pass an empty or new --out")


def _other_trainer(state: Any, counter: str) -> str:
    """The command of the trainer that wrote ``state`` when it is not the one counting
    ``counter`` ("round": imitation, "iteration": MCTS); '' if neither."""
    if type(state) is not dict or type(state.get("config")) is not dict:
        return ""
    other = {"round": "iteration", "iteration": "round"}[counter]
    if type(state.get(other)) is int and type(state.get(counter)) is not int:
        return "swarm train mcts" if other == "iteration" else "swarm train imitate"
    return ""


def _load_state(out: Path, cfg: TrainConfig) -> dict[str, Any] | None:
    return read_training_state(out, cfg.as_dict(), "round", RESUME_FREE, IMITATE_FLAGS)


def train_imitation(cfg: TrainConfig, log: Callable[[str], None] | None = None) -> TrainResult:
    """Behaviour cloning then DAgger rounds (module doc), on ``cfg.threads`` torch threads (the
    process's count is restored after); returns where the results are."""
    import torch

    cfg.validate()
    before = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    try:
        return _train_imitation(cfg, log)
    finally:
        torch.set_num_threads(before)


def _train_imitation(cfg: TrainConfig, log: Callable[[str], None] | None) -> TrainResult:
    import torch

    from policy.checkpoint import load_checkpoint, save_checkpoint
    from policy.network import FollowerNet

    say = log or (lambda _msg: None)
    out = Path(cfg.out)
    spec = feature_spec(cfg.future_poses)
    net_cfg = cfg.net_config()
    check_out(out, cfg.resume)
    state = _load_state(out, cfg) if cfg.resume else None
    if cfg.resume and state is None:
        say(f"--resume: '{out}' holds no training run yet, so a new one starts there")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(
            f"cannot create output folder '{out}' ({exc.strerror or exc}); pass a writable --out"
        ) from None
    ckpt_path, best_path = out / "policy.pt", out / "best.pt"
    data_path, log_path, state_path = out / "dataset.npz", out / "train_log.csv", out / "state.json"

    if state is not None:
        start = int(state["round"]) + 1
        history = list(state["history"])
        converged = bool(state.get("converged", False))
        net, _, _, meta = load_checkpoint(ckpt_path)
        if int(meta.get("round", -1)) != start - 1:
            raise InputError(
                f"checkpoint '{ckpt_path}' is from round {meta.get('round')}, the state says {start - 1}; start a new run"
            )
        dataset = [s for s in load_dataset(data_path) if s.round < start]
        rule = state.get("held_out_rule", "every-nth")
        if rule not in HELD_OUT_RULES:
            raise InputError(f"training state '{state_path}' names an unknown held_out_rule {rule!r}; "
                             "start a new run in another --out")
        if rule != "per-size" and math.gcd(cfg.val_every, len(cfg.n_robots)) != 1:
            held = sorted({cfg.n_robots[g % len(cfg.n_robots)] for g in range(len(cfg.n_robots) * cfg.val_every)
                           if held_out(g, len(cfg.n_robots), cfg.val_every, rule)})
            say(f"--resume: '{out}' was begun before each team size was held out in turn: it goes on holding out "
                f"every {_ordinal(cfg.val_every)} episode, which is every team of {', '.join(map(str, held))}, as it began "
                "(a new run holds out each size in turn)")
        b = state.get("best_return")
        best = -math.inf if b is None else float(b)
        say(f"resuming '{out}' after round {start - 1} ({len(dataset)} states)")
    else:
        torch.manual_seed(_torch_seed(cfg.seed, 0, what=8))
        net = FollowerNet(net_cfg)
        start, history, converged, dataset, best = 0, [], False, [], -math.inf
        rule = HELD_OUT_RULES[0]
    eval_maps, eval_cfg, eval_seeds = _eval_set(cfg)
    last_round = cfg.dagger_rounds
    expert = Expert()
    if state is not None and (converged or start > last_round):
        say(f"nothing to train: '{out}' converged at round {start - 1}" if converged else
            f"nothing to train: '{out}' holds rounds 0..{start - 1} and --rounds {last_round} asks for no more; "
            "raise --rounds to go on")

    with _progress(cfg.progress) as progress:
        for r in range(start, last_round + 1):
            if converged:
                break
            t0 = time.perf_counter()
            rng = _round_rng(cfg.seed, r, 0)
            beta = 1.0 if r == 0 else cfg.beta**r
            if r == 0:
                roller: Decider = expert
            else:
                pol = PolicyDecider(NetBackend(net, spec, path=f"round{r - 1}"))
                roller = Mixture(pol, expert, beta, _round_rng(cfg.seed, r, 1)) if beta > 0 else pol
            eps = _train_episodes(cfg, r, rule)
            task = progress.add_task(f"round {r}: rollouts", total=len(eps))
            got = collect(
                [e[1] for e in eps],
                [e[2] for e in eps],
                roller,
                [e[3] for e in eps],
                future_poses=cfg.future_poses,
                max_samples_per_episode=cfg.max_samples_per_episode,
                episode_ids=[e[0] for e in eps],
                rng=rng,
                on_episode=lambda _e, t=task: progress.advance(t),
            )
            held = {e[0] for e in eps if e[4]}
            for s in got.samples:
                s.round, s.held_out = r, s.episode in held
            dataset.extend(got.samples)
            train = [s for s in dataset if not s.held_out]
            val = [s for s in dataset if s.held_out]
            if len(train) < 2:  # fit leaves a lone state out: nothing would be trained
                raise InputError(
                    f"round {r} collected {'no training states' if not train else 'only 1 training state'} "
                    "(episodes too short?); raise --episodes or max ticks"
                )
            init = evaluate_samples(net, train, cfg.temperature) if r == 0 else None
            task = progress.add_task(f"round {r}: training", total=cfg.epochs)
            torch.manual_seed(_torch_seed(cfg.seed, r))
            losses = fit(
                net,
                train,
                epochs=cfg.epochs,
                batch_size=cfg.batch_size,
                lr=cfg.lr,
                rng=_round_rng(cfg.seed, r, 2),
                temperature=cfg.temperature,
                weight_decay=cfg.weight_decay,
                on_epoch=lambda _e, _l, t=task: progress.advance(t),
            )
            score = evaluate_samples(net, val if val else train, cfg.temperature)
            task = progress.add_task(f"round {r}: evaluation", total=1)
            ev = (
                evaluate_decider(
                    PolicyDecider(NetBackend(net, spec, path=f"round{r}")),
                    eval_maps,
                    eval_cfg,
                    eval_seeds,
                )
                if cfg.eval_episodes
                else {"return": float("nan"), "comm_ratio": float("nan"), "makespan": float("nan")}
            )
            progress.advance(task)
            row = {
                "round": r,
                "n_samples": len(dataset),
                "loss": losses[-1],
                "agreement": score["agreement"],
                "eval_return": ev["return"],
                "eval_comm_ratio": ev["comm_ratio"],
                "eval_makespan": ev["makespan"],
                "wall_s": time.perf_counter() - t0,
                "chance": score["chance"],
                "val_loss": score["loss"] if val else float("nan"),
                "loss_init": init["loss"] if init else float("nan"),
                "beta": beta,
                "losses": losses,
                "informative_agreement": score["informative_agreement"],
                "informative_chance": score["informative_chance"],
                "n_val": len(val),
                "rollout_return": float(np.mean(got.returns)),
            }
            history.append(_plain(row))
            if len(history) >= 2:
                prev, now = history[-2]["eval_return"], history[-1]["eval_return"]
                if prev is not None and now is not None:
                    converged = abs(now - prev) <= cfg.tolerance * max(1.0, abs(prev))
            with interrupts_held():  # the round's files go together: a Ctrl-C waits for the last
                with staged() as stage:  # a full disk: none of them, so --resume finds the last round
                    save_dataset(stage(data_path), dataset)
                    meta = _meta(cfg, r, len(dataset), history)
                    save_checkpoint(stage(ckpt_path), net, net_cfg, spec, meta)
                    if ev["return"] is not None and math.isfinite(ev["return"]) and ev["return"] > best:
                        best = float(ev["return"])
                        save_checkpoint(stage(best_path), net, net_cfg, spec, meta)
                    _write_log(stage(log_path), history)
                    _write_json(
                        stage(state_path),
                        {
                            "config": cfg.as_dict(),
                            "round": r,
                            "history": history,
                            "converged": converged,
                            "best_return": best,
                            "held_out_rule": rule,
                        },
                    )
                say(  # inside the hold: a Ctrl-C held meanwhile ends the run after this line
                    f"round {r}: {len(dataset)} states, loss {losses[-1]:.4f}, agreement "
                    f"{score['agreement']:.3f} (chance {score['chance']:.3f}), eval return "
                    f"{ev['return']:.3f}, comm ratio {ev['comm_ratio']:.3f}, makespan {ev['makespan']:.1f}"
                    + (" — converged" if converged else "")
                )
    rounds = int(history[-1]["round"]) + 1 if history else 0
    if not best_path.is_file() and ckpt_path.is_file():
        best_path.write_bytes(ckpt_path.read_bytes())
    return TrainResult(out, ckpt_path, rounds, converged, history)

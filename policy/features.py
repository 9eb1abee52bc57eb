"""Policy features: one graph per candidate goal, built from a :class:`DecisionContext`.

For a follower's decision with K candidates and a team of N robots (ids 0..N-1, in id order)
:func:`build_features` returns numpy arrays::

    x          (K, N, 5) float32  [r/r_max, (theta - theta_min)/(2 pi), E, is_self, is_leader]
    adj        (K, N, N) float32  predicted comm graph, 0/1, symmetric, zero diagonal
    node_mask  (K, N)    float32  1 = living robot, 0 = dead (its row of x and adj is zero)
    cand_mask  (K,)      float32  all 1 (padding happens in :func:`collate`)

The formation of candidate k is where the team will be when the deciding robot reaches it:

* ``future_poses=True`` (the paper's method): the forward prediction
  :attr:`DecisionContext.formations` (others along their remaining paths, extrapolated away
  from the team centroid once a path ends), with ``adj = ctx.pred_adj``.
* ``future_poses=False`` (the paper's "no future poses" ablation): every other robot at its
  last known GOAL (the end of its remaining path in ``ctx.knowledge.view.paths``), the
  deciding robot on candidate k; ``adj`` is the comm graph of that goal formation
  (:func:`worldsim.comm.adjacency`, the decider's known obstacles for the 'los' model).

Vertex features, in LEADER-centred polar coordinates of that formation:

* ``r / r_max`` with ``r`` the Euclidean distance (cells) to the leader's cell and
  ``r_max = rho * (N - 1)``: the farthest a connected chain of the whole team can reach from
  the leader (``N`` = team size including dead robots, so the normaliser is fixed for an
  episode; ``rho`` = ``cfg.comm.rho``; ``r_max = rho`` when N = 1). Values above 1 are
  possible (a robot predicted out of any chain's reach) and are not clipped.
* ``(theta - theta_min) / (2 pi)`` in ``[0, 1)``: ``theta = atan2(-d_row, d_col)`` wrapped to
  ``[0, 2 pi)`` (counter-clockwise from the +col axis as the map is drawn, row 0 on top),
  ``theta_min`` the smallest such angle among the living non-leader robots that are not on
  the leader's cell, in that formation; ``theta - theta_min`` is wrapped to ``[0, 2 pi)``.
  The angles are measured from the robot of least angle, so a rotation about the leader
  leaves them unchanged as long as that robot stays the one of least angle; a rotation that
  carries another robot across the +col axis (theta = 0) makes that one the reference, and
  the angles change (not invariant to every rotation: ``tests/test_features.py`` has one).
  The leader itself, and any robot on the leader's cell (r = 0, angle undefined), get 0.
* ``E = gains / sensor.area``: cells unknown to the deciding robot within sensor range of the
  robot's cell in that formation (:attr:`DecisionContext.gains` for future poses, the same
  :func:`worldsim.prediction.predicted_gains` lookup at the goal formation otherwise),
  divided by the sensor's coverage area ``pi * range**2``.
* ``is_self`` (the deciding robot) and ``is_leader``, 0/1.

The paper's vertices carry the first three, the angle in radians; the two flags and the scaling
by 1/(2 pi) are this project's (README, "Deciders and policies", says what each does).

:data:`FEATURE_SPEC` (and :func:`feature_spec` for the ablation) is stored in every
checkpoint and checked against the policy on load (:func:`check_spec`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from worldsim.comm import adjacency
from worldsim.decision import DecisionContext
from worldsim.errors import InputError
from worldsim.grid import OCCUPIED
from worldsim.prediction import predicted_gains

FEATURE_NAMES = ("r_over_rmax", "theta_minus_theta_min", "new_area", "is_self", "is_leader")
"""Node feature names, the last axis of ``x``: the same tuple as ``policy.network``'s (kept
here too so that building features never imports torch; a test checks they agree)."""
FEATURE_VERSION = 1
"""Bumped whenever a feature's definition changes; checkpoints record it."""
R_MAX_RULE = "rho*(n_robots-1)"
"""The r normaliser (see the module doc), recorded in the feature spec."""
THETA_RULE = "atan2(-drow,dcol) wrapped, minus min over living non-leader robots, /2pi"
TWO_PI = 2.0 * math.pi
R_EPS = 1e-9
"""A robot closer than this to the leader's cell counts as on it (no angle)."""


def feature_spec(future_poses: bool = True) -> dict[str, Any]:
    """The spec of the features :func:`build_features` makes (stored in checkpoints)."""
    return {
        "version": FEATURE_VERSION,
        "features": list(FEATURE_NAMES),
        "future_poses": bool(future_poses),
        "r_max": R_MAX_RULE,
        "theta": THETA_RULE,
        "area": "sensor.area = pi*range^2",
    }


FEATURE_SPEC: dict[str, Any] = feature_spec(True)
"""The default (future poses) feature spec."""


def check_spec(policy: Any, future_poses: bool | None = None) -> bool:
    """One-line InputError unless ``policy`` (a PolicyBackend) was trained on this build's
    features; returns the ``future_poses`` flag the policy wants.

    Specs written before the ``r_max``/``theta`` keys existed (``default_feature_spec()``)
    are accepted: those keys are only compared when the policy's spec has them.
    """
    from policy.inference import check_compatible

    spec = dict(getattr(policy, "feature_spec", {}) or {})
    fp = bool(spec.get("future_poses", True)) if future_poses is None else bool(future_poses)
    want = feature_spec(fp)
    check_compatible(policy, want)
    for key in ("r_max", "theta"):
        if key in spec and spec[key] != want[key]:
            raise InputError(
                f"policy '{getattr(policy, 'path', '?')}' was trained with {key} = {spec[key]!r}, "
                f"this build uses {want[key]!r}; use a matching policy or retrain"
            )
    return fp


def r_max(ctx: DecisionContext) -> float:
    """The r normaliser ``rho * (N - 1)`` (``rho`` for a one-robot team)."""
    n = ctx.knowledge.view.n
    return float(ctx.cfg.comm.rho) * max(1, n - 1)


def goal_formations(ctx: DecisionContext) -> np.ndarray:
    """(K, N, 2) float64: every robot at its last known goal, the decider on each candidate."""
    view = ctx.knowledge.view
    k = len(ctx.cands)
    ends = np.stack([np.asarray(p[-1], np.float64) for p in view.paths])  # (N, 2)
    out = np.broadcast_to(ends, (k, view.n, 2)).copy()
    out[:, ctx.robot] = ctx.cands.cells
    return out


def _atan2(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``np.arctan2(y, x)`` by the C library's ``atan2`` (``math.atan2``), element by element.
    numpy 2.x computes a float64 arctan2 with SIMD code of its own (SVML) where the CPU has
    AVX-512 (numpy's X86_V4) and by the C library elsewhere, and the two differ by an ulp here
    and there: on an AVX-512 host 15 of 26240 formations with two robots on one ray from the
    leader gave them angles 4e-16 apart (libm: none), so a decision's features differed with the
    CPU (and with NPY_DISABLE_CPU_FEATURES). 20 us for 24 candidates x 5 robots."""
    y, x = np.broadcast_arrays(np.asarray(y, np.float64), np.asarray(x, np.float64))
    out = np.fromiter(map(math.atan2, y.ravel().tolist(), x.ravel().tolist()), np.float64, count=y.size)
    return out.reshape(y.shape)


def polar(formations: np.ndarray, leader: int, alive: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Leader-centred ``r`` (K, N) and ``(theta - theta_min) / 2pi`` (K, N) (module doc)."""
    rel = formations - formations[:, leader : leader + 1]
    r = np.hypot(rel[..., 0], rel[..., 1])
    theta = np.mod(_atan2(-rel[..., 0], rel[..., 1]), TWO_PI)
    n = formations.shape[1]
    has_angle = (r > R_EPS) & alive[None, :] & (np.arange(n) != leader)[None, :]
    tmin = np.where(has_angle, theta, np.inf).min(axis=1, keepdims=True)
    tmin = np.where(np.isfinite(tmin), tmin, 0.0)
    rel_t = np.mod(theta - tmin, TWO_PI)
    rel_t = np.where(rel_t >= TWO_PI, 0.0, rel_t)  # float wrap of -0.0 / tiny negatives
    return r, np.where(has_angle, rel_t / TWO_PI, 0.0)


def build_features(ctx: DecisionContext, future_poses: bool = True) -> dict[str, np.ndarray]:
    """Node features, adjacency and masks for every candidate of ``ctx`` (module doc)."""
    kn = ctx.knowledge
    view = kn.view
    n, k = view.n, len(ctx.cands)
    alive = np.asarray(view.alive, bool)
    if future_poses:
        form = ctx.formations
        adj = ctx.pred_adj
        gains = ctx.gains
    else:
        form = goal_formations(ctx)
        occ = kn.belief == OCCUPIED
        adj = adjacency(form, ctx.cfg.comm, occ, alive)
        gains = predicted_gains(ctx.gain_map, form)
    x = np.zeros((k, n, len(FEATURE_NAMES)), np.float32)
    if k:
        r, t = polar(form, ctx.leader, alive)
        x[..., 0] = r / r_max(ctx)
        x[..., 1] = t
        x[..., 2] = np.asarray(gains, np.float64) / ctx.cfg.sensor.area
        x[:, ctx.robot, 3] = 1.0
        x[:, ctx.leader, 4] = 1.0
    node_mask = np.broadcast_to(alive.astype(np.float32), (k, n)).copy()
    x *= node_mask[..., None]
    a = np.asarray(adj, bool).reshape(k, n, n).astype(np.float32)
    a *= node_mask[:, :, None] * node_mask[:, None, :]
    return {"x": x, "adj": a, "node_mask": node_mask, "cand_mask": np.ones(k, np.float32)}


def collate(
    items: Sequence[dict[str, np.ndarray]], pad_k: int | None = None, pad_n: int | None = None
) -> dict[str, np.ndarray]:
    """Stack feature dicts of different K and N into one zero-padded batch (B, Kmax, Nmax).

    ``pad_k`` / ``pad_n`` force a larger padded size (they must not be smaller than the
    largest item). Any other key whose first axis is K (e.g. an expert target ``(K,)``) is
    padded with 0 along K too.
    """
    if not items:
        raise ValueError("collate needs at least one feature dict")
    ks = [len(it["cand_mask"]) for it in items]
    ns = [it["x"].shape[1] for it in items]
    kmax, nmax = max(ks), max(ns)
    if pad_k is not None:
        if pad_k < kmax:
            raise ValueError(f"pad_k={pad_k} is smaller than the largest K={kmax}")
        kmax = pad_k
    if pad_n is not None:
        if pad_n < nmax:
            raise ValueError(f"pad_n={pad_n} is smaller than the largest N={nmax}")
        nmax = pad_n
    b = len(items)
    f = items[0]["x"].shape[-1]
    out = {
        "x": np.zeros((b, kmax, nmax, f), np.float32),
        "adj": np.zeros((b, kmax, nmax, nmax), np.float32),
        "node_mask": np.zeros((b, kmax, nmax), np.float32),
        "cand_mask": np.zeros((b, kmax), np.float32),
    }
    extra = [key for key in items[0] if key not in out]
    for key in extra:
        v = np.asarray(items[0][key])
        out[key] = np.zeros((b, kmax, *v.shape[1:]), v.dtype)
    for i, it in enumerate(items):
        k, n = ks[i], ns[i]
        out["x"][i, :k, :n] = it["x"]
        out["adj"][i, :k, :n, :n] = it["adj"]
        out["node_mask"][i, :k, :n] = it["node_mask"]
        out["cand_mask"][i, :k] = it["cand_mask"]
        for key in extra:
            out[key][i, :k] = it[key]
    return out

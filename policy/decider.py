"""The learned follower policy as a :class:`worldsim.decision.Decider`.

:class:`PolicyDecider` builds the features of a decision (:mod:`policy.features`), runs the
policy (torch checkpoint or ONNX, :func:`policy.inference.load_policy`) and returns its
logits as the candidates' scores; optionally the connectivity :class:`Shield` drops
candidates whose forward prediction splits the team. :func:`swarm.deciders.resolve_decider`
turns any decider spec (a baseline name or a policy file) into a decider.
"""

from __future__ import annotations

import os
import weakref
from pathlib import Path
from typing import Any, Literal

import numpy as np

from policy.features import build_features, check_spec, feature_spec
from policy.inference import PolicyBackend, load_policy, probabilities
from worldsim.baselines import POLICY_SUFFIXES, Shield
from worldsim.decision import DecisionContext
from worldsim.errors import InputError


class NetBackend:
    """A :class:`PolicyBackend` over an in-memory :class:`policy.network.FollowerNet`
    (used by training to roll out the current policy without writing a file)."""

    kind: Literal["torch", "onnx"] = "torch"

    def __init__(self, net: Any, spec: dict[str, Any], path: str = "<in-memory>") -> None:
        import torch

        self._torch = torch
        self.net = net
        self.feature_spec = dict(spec)
        self.path = path
        self.in_dim = int(net.cfg.in_dim)

    def logits(
        self, x: np.ndarray, adj: np.ndarray, node_mask: np.ndarray, cand_mask: np.ndarray
    ) -> np.ndarray:
        from policy.inference import check_inputs

        arrs = check_inputs(x, adj, node_mask, cand_mask, self.in_dim)
        torch = self._torch
        was_training = self.net.training
        self.net.eval()
        try:
            with torch.inference_mode():
                out = self.net(*(torch.from_numpy(a) for a in arrs))
        finally:
            self.net.train(was_training)
        return out.numpy()


class _Raw:
    """The unshielded policy scores (the Shield's inner Decider). It holds its owner weakly:
    a cycle (owner -> shield -> this -> owner) kept every policy a robot swapped away from,
    with its inference session, until the cyclic garbage collector came by (a robot grew by
    about 6 MB per `swarm policy set`)."""

    def __init__(self, owner: PolicyDecider) -> None:
        self.owner = weakref.proxy(owner)
        self.name = owner.name

    def scores(self, ctx: DecisionContext) -> np.ndarray:
        return self.owner.raw_scores(ctx)


class PolicyDecider:
    """Scores candidates with a learned policy (see the module doc).

    After every call, :attr:`last_logits` and :attr:`last_probs` hold the policy's (K,)
    logits and softmax probabilities (before the shield), for visualisation; they are empty
    when the shield fell back to the expert rule without running the policy.
    """

    def __init__(
        self, policy: str | os.PathLike[str] | PolicyBackend, shield: bool = False, threads: int = 1
    ) -> None:
        if isinstance(policy, str | os.PathLike):
            path = Path(policy)
            if path.suffix.lower() not in POLICY_SUFFIXES:
                raise InputError(
                    f"policy '{policy}' has {f'suffix {path.suffix!r}' if path.suffix else 'no suffix'}; "
                    "name it .onnx, .pt or .pth"
                )
            backend: PolicyBackend = load_policy(path, threads=threads)
            stem = path.stem
        else:
            backend = policy
            stem = Path(str(getattr(policy, "path", "policy"))).stem or "policy"
        self.backend = backend
        self.future_poses = check_spec(backend)
        self.feature_spec = feature_spec(self.future_poses)
        self.shielded = bool(shield)
        self.name = f"policy:{stem}" + (":shield" if shield else "")
        self._shield = Shield(_Raw(self), name=self.name) if shield else None
        self.last_logits: np.ndarray = np.zeros(0, np.float32)
        self.last_probs: np.ndarray = np.zeros(0, np.float32)

    def raw_scores(self, ctx: DecisionContext) -> np.ndarray:
        """(K,) float64 policy logits for ``ctx``'s candidates (no shield)."""
        feats = build_features(ctx, self.future_poses)
        k = len(feats["cand_mask"])
        if k == 0:
            self.last_logits = np.zeros(0, np.float32)
            self.last_probs = np.zeros(0, np.float32)
            return np.zeros(0)
        logits = self.backend.logits(*(feats[key][None] for key in _KEYS))[0]
        self.last_logits = np.asarray(logits, np.float32)
        self.last_probs = probabilities(self.last_logits)
        return self.last_logits.astype(np.float64)

    @property
    def kind(self) -> str:
        """The backend, "torch" or "onnx" (shown in a robot's status)."""
        return str(self.backend.kind)

    def scores(self, ctx: DecisionContext) -> np.ndarray:
        # empty unless the policy runs for this decision (the shield's fallback skips it)
        self.last_logits = np.zeros(0, np.float32)
        self.last_probs = np.zeros(0, np.float32)
        if self._shield is not None:
            return self._shield.scores(ctx)
        return self.raw_scores(ctx)


_KEYS = ("x", "adj", "node_mask", "cand_mask")

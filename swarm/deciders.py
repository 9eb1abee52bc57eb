"""Resolve a decider spec: a baseline name (``greedy-conn``, ``shield:nearest``…) or a policy
file (``.pt`` / ``.onnx``, optionally ``shield:`` in front). Policy loading is lazy, so
baselines never import torch or onnxruntime."""

from __future__ import annotations

from worldsim.baselines import BEST_BASELINE, make_decider
from worldsim.decision import Decider
from worldsim.errors import InputError

POLICY_SUFFIXES = (".pt", ".pth", ".onnx")


def default_decider_spec() -> str:
    """The shipped default policy behind the connectivity shield if there is one
    (``policy/checkpoints/default.onnx``: imitation, DAgger, then MCTS), else the best
    baseline."""
    from pathlib import Path

    here = Path(__file__).resolve().parent.parent / "policy" / "checkpoints"
    onnx = here / "default.onnx"
    return f"shield:{onnx}" if onnx.is_file() else BEST_BASELINE


def resolve_decider(spec: str) -> Decider:
    spec = spec or default_decider_spec()
    bare = spec[len("shield:") :] if spec.startswith("shield:") else spec
    if bare.endswith(POLICY_SUFFIXES):
        try:
            from policy.decider import PolicyDecider
        except ImportError as exc:  # pragma: no cover - depends on the install
            raise InputError(f"cannot load policy {bare!r}: {exc}; install the project with its extras") from None
        return PolicyDecider(bare, shield=spec.startswith("shield:"))
    if "/" in bare or "." in bare:
        raise InputError(f"decider {spec!r} is neither a baseline name nor a .pt/.onnx policy file")
    return make_decider(spec)

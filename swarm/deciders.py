"""Resolve a decider spec: a baseline name (``greedy-conn``, ``shield:nearest``…), a policy
file (``.pt`` / ``.pth`` / ``.onnx``, optionally ``shield:`` in front), or ``default`` (the
shipped policy, wherever the command runs: :func:`expand_spec`). This is the one place
that turns a spec into a decider; policy loading is lazy, so baselines never import torch,
onnxruntime or the policy package."""

from __future__ import annotations

from pathlib import Path

from worldsim.baselines import (
    BEST_BASELINE,
    POLICY_SUFFIXES,
    is_policy_path,
    make_decider,
    split_spec,
)
from worldsim.decision import Decider
from worldsim.errors import InputError, name_refused

__all__ = ["DEFAULT_NAME", "POLICY_SUFFIXES", "decider_label", "default_decider_spec", "expand_spec", "is_policy_path",
           "resolve_decider", "split_spec"]

DEFAULT_NAME = "default"
"""The spec that names :func:`default_decider_spec` (``shield:default`` too: it is shielded)."""


def default_decider_spec() -> str:
    """The shipped default policy behind the connectivity shield if there is one
    (``policy/checkpoints/default.onnx``: imitation, DAgger, then MCTS), else the best
    baseline."""
    here = Path(__file__).resolve().parent.parent / "policy" / "checkpoints"
    onnx = here / "default.onnx"
    return f"shield:{onnx}" if onnx.is_file() else BEST_BASELINE


def expand_spec(spec: str) -> str:
    """``spec`` stripped, with ``default`` (or ``shield:default``; or nothing) spelt out as
    :func:`default_decider_spec`: the shipped policy's absolute path, so it names the same file
    from any folder. Every other spec comes back as it is."""
    spec = spec.strip()
    if spec in ("", DEFAULT_NAME):
        return default_decider_spec()
    if spec == f"shield:{DEFAULT_NAME}":  # the shipped policy is shielded; the fallback baseline is not
        default = default_decider_spec()
        return default if default.startswith("shield:") else f"shield:{default}"
    return spec


def resolve_decider(spec: str, threads: int = 1) -> Decider:
    """The decider ``spec`` names (empty or ``default``: :func:`default_decider_spec`);
    ``threads`` is a policy's inference threads. Bad names and paths give a one-line InputError."""
    if not isinstance(spec, str):
        raise InputError(f"decider spec must be a str, got {type(spec).__name__}")
    try:
        return _resolve(spec, threads)
    except OSError as exc:  # a name the file system refuses (too long): a live robot's swap answers it too
        why = name_refused(exc)
        if why is None:
            raise
        raise InputError(why) from None


def _resolve(spec: str, threads: int) -> Decider:
    spec = expand_spec(spec)
    shield, bare = split_spec(spec)
    if is_policy_path(bare):
        try:
            from policy.decider import PolicyDecider
        except ImportError as exc:  # pragma: no cover - depends on the install
            raise InputError(f"cannot load policy {bare!r}: {exc}; install the project with its extras") from None
        return PolicyDecider(bare, shield=shield, threads=threads)
    if Path(bare).is_dir() and _path_like(bare):  # runs/il/, il/: a training run's folder
        raise _a_folder(bare)
    if "/" in bare or "\\" in bare or Path(bare).suffix:
        raise InputError(f"decider {spec!r} is neither a baseline name nor a .pt/.pth/.onnx policy file")
    return _baseline(spec, bare)


def _path_like(bare: str) -> bool:
    """Whether ``bare`` is written as a path (``runs/il``, ``il/``), not a bare name that a
    folder here may happen to share with a baseline."""
    return "/" in bare or "\\" in bare


def _a_folder(bare: str) -> InputError:
    """The error for a folder given as a policy, naming a policy file that is in it (a
    training run's best.pt first), else how to make one."""
    folder = Path(bare)
    try:
        inside = sorted(p.name for p in folder.iterdir() if p.suffix.lower() in POLICY_SUFFIXES and p.is_file())
    except OSError:  # a folder it may not list
        inside = []
    pick = "best.pt" if "best.pt" in inside else (inside[0] if inside else None)
    if pick is None:
        return InputError(f"'{bare}' is a folder with no .pt or .onnx policy file in it; pass a policy file "
                          "(train one with `swarm train imitate`)")
    return InputError(f"'{bare}' is a folder; pass the .pt or .onnx policy file in it, e.g. {folder / pick}")


def _baseline(spec: str, bare: str) -> Decider:
    """A baseline by name; a bare name that is no baseline but a folder here (``il``) is
    named as a folder."""
    try:
        return make_decider(spec)
    except InputError as exc:
        if Path(bare).is_dir():
            raise _a_folder(bare) from None
        if str(exc).startswith("unknown decider"):  # the name make_decider does not know of
            raise InputError(str(exc).replace(", shield:<name>", f", {DEFAULT_NAME} (the shipped policy), shield:<name>",
                                              1)) from None
        raise


def decider_label(spec: str) -> str:
    """The ``name`` the decider ``spec`` resolves to, without loading a policy file: what a
    world node, which never loads its robots' policies, puts in the metrics (the tests hold it
    to :func:`resolve_decider`'s ``name``)."""
    spec = expand_spec(spec)
    shield, bare = split_spec(spec)
    if is_policy_path(bare):
        return f"policy:{Path(bare).stem}" + (":shield" if shield else "")
    if Path(bare).is_dir() and _path_like(bare):
        raise _a_folder(bare)
    return _baseline(spec, bare).name

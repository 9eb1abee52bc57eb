"""Torch checkpoints of the follower policy: tensors and plain Python types only.

A checkpoint is one ``torch.save``'d dict::

    {"format": "swarm-policy", "format_version": 1,
     "net_config": asdict(NetConfig), "state_dict": {name: Tensor},
     "feature_spec": {"version": 1, "features": [...], "future_poses": True, ...},
     "meta": {...training info...},
     "digest": sha256 hex of the above (tensor bytes + JSON), to catch silent corruption}

It loads with ``torch.load(weights_only=True)``, so opening one never runs pickled code.
Every failure to load is one line of :class:`worldsim.errors.InputError`.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import pickle
import warnings
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

import torch

from policy.network import FEATURE_NAMES, FollowerNet, NetConfig
from worldsim.errors import InputError, check_readable

FORMAT = "swarm-policy"
"""Value of the ``format`` key: tells a swarm checkpoint from any other torch file."""
FORMAT_VERSION = 1
"""Checkpoint layout version this build writes and reads."""
REQUIRED_KEYS = (
    "format",
    "format_version",
    "net_config",
    "state_dict",
    "feature_spec",
    "meta",
    "digest",
)


def default_feature_spec() -> dict[str, Any]:
    """The feature spec of the current feature builder contract (see policy.network)."""
    return {"version": 1, "features": list(FEATURE_NAMES), "future_poses": True}


def _digest(payload: dict[str, Any]) -> str:
    """sha256 over every tensor's name, dtype, shape and bytes plus the JSON parts.

    torch's zip reader does not verify CRCs, so a flipped byte in a weight would otherwise
    load silently.
    """
    h = hashlib.sha256()
    for key in ("format", "format_version", "net_config", "feature_spec", "meta"):
        h.update(json.dumps(payload[key], sort_keys=True).encode())
    for name in sorted(payload["state_dict"]):
        t = payload["state_dict"][name].detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def _check_plain(value: Any, where: str) -> None:
    """Raise InputError unless ``value`` is built of JSON-like Python types only."""
    if value is None or isinstance(value, bool | int | str):
        return
    if isinstance(value, float):
        if not math.isfinite(value):
            raise InputError(f"{where} holds a non-finite float {value}; store a finite number")
        return
    if isinstance(value, list | tuple):
        for i, v in enumerate(value):
            _check_plain(v, f"{where}[{i}]")
        return
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, str):
                raise InputError(f"{where} has a non-string key {k!r}; use string keys")
            _check_plain(v, f"{where}[{k!r}]")
        return
    raise InputError(
        f"{where} holds a {type(value).__name__}; store only str/int/float/bool/None/list/dict"
    )


def save_checkpoint(
    path: str | os.PathLike[str],
    net: FollowerNet,
    net_cfg: NetConfig,
    feature_spec: dict[str, Any],
    meta: dict[str, Any],
) -> Path:
    """Write ``net`` with its config, feature spec and meta to ``path``; returns the path.

    ``feature_spec`` and ``meta`` must be JSON-like (they are also embedded in ONNX files).
    The file is written to a temporary name and renamed, so a crash never leaves half a file.
    """
    path = Path(path)
    _check_plain(feature_spec, "feature_spec")
    _check_plain(meta, "meta")
    if not isinstance(feature_spec, dict) or not isinstance(meta, dict):
        raise InputError("feature_spec and meta must be dicts; pass {} when there is nothing")
    _check_state_dict(str(path), net.state_dict(), net_cfg)
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "net_config": asdict(net_cfg),
        "state_dict": {k: v.detach().cpu().clone() for k, v in net.state_dict().items()},
        "feature_spec": dict(feature_spec),
        "meta": dict(meta),
    }
    payload["digest"] = _digest(payload)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _check_state_dict(name: str, state: dict[str, Any], cfg: NetConfig) -> None:
    """One-line InputError unless ``state`` has exactly the tensors ``FollowerNet(cfg)`` has."""
    with torch.device("meta"):
        expected = {k: tuple(v.shape) for k, v in FollowerNet(cfg).state_dict().items()}
    got = {}
    for k, v in state.items():
        if not isinstance(v, torch.Tensor):
            raise InputError(
                f"checkpoint '{name}' does not match its network config: {k} is not a tensor"
            )
        got[k] = tuple(v.shape)
    problems = []
    missing = [k for k in expected if k not in got]
    extra = [k for k in got if k not in expected]
    if missing:
        problems.append(f"missing {len(missing)} tensors (e.g. {', '.join(missing[:3])})")
    if extra:
        problems.append(f"{len(extra)} unexpected tensors (e.g. {', '.join(extra[:3])})")
    bad = [k for k in expected if k in got and got[k] != expected[k]]
    if bad:
        shown = ", ".join(f"{k} {list(got[k])} != {list(expected[k])}" for k in bad[:3])
        problems.append(f"{len(bad)} shape mismatches ({shown})")
    if problems:
        raise InputError(
            f"checkpoint '{name}' does not match its network config: {'; '.join(problems)}; "
            "re-export it from the training run that made it"
        )


def _parse_config(name: str, raw: Any) -> NetConfig:
    if not isinstance(raw, dict):
        raise InputError(
            f"checkpoint '{name}' has no valid net_config (got {type(raw).__name__}); retrain it"
        )
    known = {f.name for f in fields(NetConfig)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise InputError(
            f"checkpoint '{name}' does not match its network config: unknown config fields "
            f"{unknown}; it was written by a newer swarm, upgrade to load it"
        )
    try:
        cfg = NetConfig(**raw)
        cfg.validate()
    except InputError as exc:
        raise InputError(f"checkpoint '{name}' does not match its network config: {exc}") from None
    return cfg


def load_checkpoint(
    path: str | os.PathLike[str],
) -> tuple[FollowerNet, NetConfig, dict[str, Any], dict[str, Any]]:
    """Load a checkpoint: ``(net in eval mode on CPU, net_cfg, feature_spec, meta)``."""
    name = str(path)
    p = Path(path)
    if p.is_dir():
        raise InputError(f"checkpoint '{name}' is a folder; pass the .pt file in it")
    if not p.is_file():
        from policy.inference import shipped_hint

        hint = shipped_hint(path)
        raise InputError(f"checkpoint '{name}' not found"
                         f"{hint if hint != '; check the path' else hint + ' (train one with `swarm train`)'}")
    if p.suffix.lower() == ".onnx":
        raise InputError(f"checkpoint '{name}' is an ONNX export, which holds no trainable weights; "
                         "pass the .pt checkpoint it was exported from")
    check_readable(p, "checkpoint")
    with open(p, "rb") as f:
        head = f.read(4)
    # torch saves a zip archive (or, before 1.6, a pickle stream); anything else is not one,
    # and the weights-only unpickler's own complaint about it would suggest re-saving
    if not (head.startswith(b"PK\x03\x04") or head.startswith(b"\x80")):
        from policy.inference import sealed_digest

        if head and sealed_digest(p.read_bytes()) is not None:  # the checksum `swarm export` seals its files with
            raise InputError(f"checkpoint '{name}' is an ONNX export (`swarm export` wrote it) under a torch name; "
                             "name it .onnx to run it, or pass the .pt checkpoint it was exported from")
        raise InputError(
            f"checkpoint '{name}' is not a torch file (it is {'empty' if not head else 'neither a zip nor a pickle'}); "
            "pass a .pt checkpoint from `swarm train`"
        )
    try:
        with warnings.catch_warnings():  # torch's note on a foreign pickle protocol: the error below says it
            warnings.filterwarnings("ignore", message=r".*pickle protocol.*", category=UserWarning)
            payload = torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if "weights only" in str(exc).lower() or "weights_only" in str(exc):
            raise InputError(
                f"checkpoint '{name}' holds Python objects other than tensors and plain types "
                "(or is corrupt); re-save it with policy.checkpoint.save_checkpoint"
            ) from None
        raise InputError(
            f"checkpoint '{name}' is truncated or not a torch file; re-export or retrain it"
        ) from None
    except Exception:  # the unpickler fails on arbitrary bytes with arbitrary errors
        raise InputError(
            f"checkpoint '{name}' is truncated or not a torch file; re-export or retrain it"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise InputError(
            f"checkpoint '{name}' is a torch file but not a swarm policy checkpoint; "
            "save it with policy.checkpoint.save_checkpoint"
        )
    missing = [k for k in REQUIRED_KEYS if k not in payload]
    if missing:
        raise InputError(
            f"checkpoint '{name}' lacks keys {missing}; re-save it with save_checkpoint"
        )
    version = payload["format_version"]
    if version != FORMAT_VERSION:
        raise InputError(
            f"checkpoint '{name}' has format version {version!r}, this swarm reads "
            f"{FORMAT_VERSION}; convert it or use the matching swarm version"
        )
    for key in ("feature_spec", "meta"):
        if not isinstance(payload[key], dict):
            raise InputError(f"checkpoint '{name}' has a {key} that is not a dict; re-save it")
    cfg = _parse_config(name, payload["net_config"])
    state = payload["state_dict"]
    if not isinstance(state, dict):
        raise InputError(f"checkpoint '{name}' has no valid state_dict; re-export or retrain it")
    _check_state_dict(name, state, cfg)
    # a NaN or inf weight loads and runs, but every score comes out NaN: each follower idles
    nonfinite = [k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if nonfinite:
        raise InputError(
            f"checkpoint '{name}' has NaN or infinite weights ({len(nonfinite)} tensors, e.g. {nonfinite[0]}); "
            "its training diverged: retrain it (a lower --lr) or take an earlier checkpoint"
        )
    if payload["digest"] != _digest(payload):
        raise InputError(
            f"checkpoint '{name}' is corrupt (its content does not match its checksum); "
            "re-export or retrain it"
        )
    net = FollowerNet(cfg)
    net.load_state_dict(state, strict=True)
    net.eval()
    return net, cfg, dict(payload["feature_spec"]), dict(payload["meta"])

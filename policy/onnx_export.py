"""Export a follower-policy checkpoint to ONNX, and measure torch/onnxruntime parity.

The ONNX graph has inputs ``x, adj, node_mask, cand_mask`` and output ``logits`` with
dynamic batch, candidate and robot axes (see :mod:`policy.network` for shapes). The net
config, feature spec and checkpoint meta ride along as ``metadata_props`` (JSON strings
under :data:`META_NET_CONFIG`, :data:`META_FEATURE_SPEC`, :data:`META_META`), so a runtime
without torch can check it is fed the features the net was trained on.

Uses the classic TorchScript exporter (``dynamo=False``): the dynamo exporter needs
onnxscript, which this project does not depend on.
"""

from __future__ import annotations

import io
import json
import os
import warnings
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from policy.checkpoint import load_checkpoint
from policy.inference import (
    INPUT_NAMES,
    META_FORMAT,
    META_SHA256,
    ONNX_FORMAT,
    OUTPUT_NAME,
    digest_holds,
    random_batch,
)
from policy.network import FollowerNet
from worldsim.errors import InputError

META_NET_CONFIG = "swarm.net_config"
META_FEATURE_SPEC = "swarm.feature_spec"
META_META = "swarm.meta"

_DYNAMIC_AXES = {
    "x": {0: "batch", 1: "candidates", 2: "robots"},
    "adj": {0: "batch", 1: "candidates", 2: "robots", 3: "robots"},
    "node_mask": {0: "batch", 1: "candidates", 2: "robots"},
    "cand_mask": {0: "batch", 1: "candidates"},
    "logits": {0: "batch", 1: "candidates"},
}


def export_net(
    net: FollowerNet,
    out_path: str | os.PathLike[str],
    *,
    feature_spec: dict[str, Any],
    meta: dict[str, Any] | None = None,
    opset: int = 17,
) -> Path:
    """Export an in-memory ``net`` (put in eval mode) to ``out_path``; returns the path."""
    import onnx

    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    net.eval()
    # A dummy batch with padding on every axis, so no masked branch is traced away.
    dummy = random_batch(np.random.default_rng(0), batch=2, candidates=3, robots=4, min_team=3, in_dim=net.cfg.in_dim)
    dummy["cand_mask"][1, -1] = 0.0
    args = tuple(torch.from_numpy(dummy[k]) for k in INPUT_NAMES)
    buf = io.BytesIO()
    with warnings.catch_warnings():
        # The TorchScript exporter announces its own deprecation; nothing to act on here.
        warnings.filterwarnings("ignore", message=r".*legacy TorchScript-based ONNX export.*")
        warnings.filterwarnings("ignore", message=r".*feature will be removed.*")
        torch.onnx.export(
            net,
            args,
            buf,
            dynamo=False,
            input_names=list(INPUT_NAMES),
            output_names=[OUTPUT_NAME],
            dynamic_axes=_DYNAMIC_AXES,
            opset_version=opset,
            do_constant_folding=True,
        )
    model = onnx.load_from_string(buf.getvalue())
    props = {
        META_FORMAT: ONNX_FORMAT,
        META_NET_CONFIG: json.dumps(asdict(net.cfg), sort_keys=True),
        META_FEATURE_SPEC: json.dumps(feature_spec, sort_keys=True),
        META_META: json.dumps(meta or {}, sort_keys=True),
    }
    for key, value in props.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    model.producer_name = "swarm"
    onnx.checker.check_model(model)
    tmp = out.with_name(out.name + ".tmp")
    try:
        tmp.write_bytes(sealed_bytes(model))
        os.replace(tmp, out)  # never leave half a file under the final name
    finally:
        tmp.unlink(missing_ok=True)
    return out


def sealed_bytes(model: Any) -> bytes:
    """``model`` (an ``onnx.ModelProto``, changed in place) serialised with its checksum as
    the last metadata entry: the SHA-256 of its bytes without that entry (an earlier one is
    replaced). Loading checks it (:class:`policy.inference.OnnxPolicy`), as a checkpoint's
    digest is checked: a damaged file is refused rather than run as another policy."""
    import hashlib

    keep = [(p.key, p.value) for p in model.metadata_props if p.key != META_SHA256]
    del model.metadata_props[:]
    for key, value in keep:
        model.metadata_props.add(key=key, value=value)
    plain = model.SerializeToString()
    digest = hashlib.sha256(plain).hexdigest()
    model.metadata_props.add(key=META_SHA256, value=digest)
    out = model.SerializeToString()
    if not digest_holds(out, digest):  # the entry must go in as one piece, after the rest
        raise RuntimeError("the ONNX checksum entry was not serialised as expected; this onnx version writes "
                           "metadata_props elsewhere")
    return out


def export_onnx(
    ckpt_path: str | os.PathLike[str], out_path: str | os.PathLike[str], opset: int = 17
) -> Path:
    """Load a checkpoint, export it to ONNX at ``out_path``, check the model; returns the path."""
    if not 13 <= opset <= 20:
        raise InputError(f"ONNX opset must be in [13, 20], got {opset}; pass e.g. --opset 17")
    net, _cfg, feature_spec, meta = load_checkpoint(ckpt_path)
    return export_net(net, out_path, feature_spec=feature_spec, meta=meta, opset=opset)


def parity(
    torch_path: str | os.PathLike[str],
    onnx_path: str | os.PathLike[str],
    *,
    shapes: tuple[tuple[int, int, int], ...] = ((1, 16, 5), (4, 7, 8), (2, 40, 3)),
    seed: int = 0,
) -> float:
    """Max |logit difference| between the torch and ONNX policies over random batches.

    ``shapes`` are (batch, candidates, robots); only real candidates are compared.
    """
    from policy.inference import load_policy

    ref = load_policy(torch_path)
    onx = load_policy(onnx_path)
    rng = np.random.default_rng(seed)
    worst = 0.0
    for b, k, n in shapes:
        batch = random_batch(rng, batch=b, candidates=k, robots=n, in_dim=ref.in_dim)
        real = batch["cand_mask"] > 0.5
        a = ref.logits(**batch)[real]
        o = onx.logits(**batch)[real]
        if a.size:
            d = float(np.max(np.abs(a - o)))
            if not np.isfinite(d):  # max() would drop a NaN, and the parity check would pass
                return float("inf")
            worst = max(worst, d)
    return worst

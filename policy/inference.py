"""One inference interface for torch checkpoints and ONNX policies.

``load_policy(path)`` picks the backend from the file suffix: ``.onnx`` runs on
onnxruntime (CPU, one intra-op thread by default — robots share two cores) and never imports
torch, so a deployed robot needs no torch; ``.pt`` / ``.pth`` load a torch checkpoint.

Both take numpy arrays and return numpy logits (B, K); shapes are documented in
:mod:`policy.network` (and repeated in :data:`INPUT_NAMES`' order below).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np

from worldsim.errors import InputError, check_readable

INPUT_NAMES = ("x", "adj", "node_mask", "cand_mask")
"""Input names, in call order; ranks 4, 4, 3, 2."""
INPUT_RANKS = {"x": 4, "adj": 4, "node_mask": 3, "cand_mask": 2}
OUTPUT_NAME = "logits"
META_FORMAT = "swarm.format"
"""The ONNX metadata key that names the export's format, :data:`ONNX_FORMAT`."""
ONNX_FORMAT = "swarm-policy-onnx/1"
META_SHA256 = "swarm.sha256"
"""The ONNX metadata key of the export's checksum: the SHA-256 of the model's bytes without
that entry, which goes in as the last metadata entry (:func:`digest_entry`), so a reader
finds it in the file's bytes and checks the rest without an ONNX library."""


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        out.append((n & 0x7F) | (0x80 if n > 0x7F else 0))
        n >>= 7
        if not n:
            return bytes(out)


def digest_entry(digest: str) -> bytes:
    """The checksum's metadata entry as protobuf writes it: ModelProto field 14
    (``metadata_props``), a StringStringEntryProto of key :data:`META_SHA256`."""
    key, value = META_SHA256.encode(), digest.encode()
    body = b"\x0a" + _varint(len(key)) + key + b"\x12" + _varint(len(value)) + value
    return b"\x72" + _varint(len(body)) + body


def sealed_digest(data: bytes) -> str | None:
    """The checksum an export's bytes carry (the 64 hex digits of its :func:`digest_entry`),
    found in the bytes themselves before anything parses them; None when there is none."""
    prefix = digest_entry("0" * 64)[:-64]
    i = data.rfind(prefix)
    if i < 0:
        return None
    digest = data[i + len(prefix):i + len(prefix) + 64].decode("ascii", "replace")
    return digest if len(digest) == 64 else None


def digest_holds(data: bytes, digest: str) -> bool:
    """Whether ``data`` (an export's bytes) holds the entry of ``digest`` and the rest hashes to it."""
    import hashlib

    entry = digest_entry(digest)
    i = data.rfind(entry)
    return i >= 0 and hashlib.sha256(data[:i] + data[i + len(entry):]).hexdigest() == digest
MASKED_LOGIT = -1e9
"""Logit of padded candidates (same value as policy.network.MASKED_LOGIT)."""
TORCH_SUFFIXES = (".pt", ".pth")
ONNX_SUFFIXES = (".onnx",)


class PolicyBackend(Protocol):
    """A loaded follower policy. ``logits`` takes and returns numpy arrays."""

    path: str
    kind: Literal["torch", "onnx"]
    feature_spec: dict[str, Any]
    in_dim: int

    def logits(
        self, x: np.ndarray, adj: np.ndarray, node_mask: np.ndarray, cand_mask: np.ndarray
    ) -> np.ndarray:
        """x (B,K,N,F), adj (B,K,N,N), node_mask (B,K,N), cand_mask (B,K) -> (B,K) float32."""
        ...


def probabilities(logits: np.ndarray) -> np.ndarray:
    """Softmax over candidates (last axis), in float64 then cast to float32; padded -> 0."""
    z = np.asarray(logits, dtype=np.float64)
    if z.shape[-1:] == (0,):  # no candidate: nothing to share out
        return z.astype(np.float32)
    z = z - z.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return (e / e.sum(axis=-1, keepdims=True)).astype(np.float32)


def check_inputs(
    x: np.ndarray, adj: np.ndarray, node_mask: np.ndarray, cand_mask: np.ndarray, in_dim: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cast to contiguous float32 and check shapes agree; one-line InputError if not."""
    arrs = [np.ascontiguousarray(a, dtype=np.float32) for a in (x, adj, node_mask, cand_mask)]
    x, adj, node_mask, cand_mask = arrs
    for name, a in zip(INPUT_NAMES, arrs, strict=True):
        if a.ndim != INPUT_RANKS[name]:
            raise InputError(
                f"policy input {name} has rank {a.ndim} (shape {a.shape}), expected "
                f"{INPUT_RANKS[name]}; see policy.network for the shapes"
            )
    b, k, n, f = x.shape
    want = {"adj": (b, k, n, n), "node_mask": (b, k, n), "cand_mask": (b, k)}
    for name, a in zip(INPUT_NAMES[1:], arrs[1:], strict=True):
        if a.shape != want[name]:
            raise InputError(
                f"policy input {name} has shape {a.shape}, expected {want[name]} to match "
                f"x {x.shape}; build all four from one decision"
            )
    if f != in_dim:
        raise InputError(
            f"policy input x has {f} features per node, the policy expects {in_dim}; "
            "rebuild the features with the policy's feature_spec"
        )
    return x, adj, node_mask, cand_mask


def check_compatible(policy: PolicyBackend, feature_spec: dict[str, Any]) -> None:
    """One-line InputError unless ``policy`` was trained on ``feature_spec``'s features."""
    have = {k: policy.feature_spec.get(k) for k in ("version", "features", "future_poses")}
    want = {k: feature_spec.get(k) for k in ("version", "features", "future_poses")}
    if have != want:
        diff = [k for k in have if have[k] != want[k]]
        raise InputError(
            f"policy '{policy.path}' was trained on features {have} but this build makes "
            f"{want} (differs in {diff}); use a matching policy or retrain"
        )


class OnnxPolicy:
    """onnxruntime backend; no torch needed."""

    kind: Literal["torch", "onnx"] = "onnx"

    OPTIMIZATION = ("basic", "all")
    """onnxruntime's graph optimisation levels this backend takes. ``basic`` is the default: on
    this network ``all`` takes 14-26 % longer at B = 1 and K = 16-64 candidates (its fusions and
    layouts cost more than they save on such small matrices) and builds the session slower; the
    logits differ by a few 1e-6 (``python bench/bench_policy_latency.py``)."""

    def __init__(self, path: str | os.PathLike[str], *, threads: int = 1, optimization: str = "basic") -> None:
        import onnxruntime as ort

        if optimization not in self.OPTIMIZATION:
            raise ValueError(f"optimization must be one of {self.OPTIMIZATION}, got {optimization!r}")
        self.path = str(path)
        check_readable(path, "policy")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = (ort.GraphOptimizationLevel.ORT_ENABLE_BASIC if optimization == "basic"
                                         else ort.GraphOptimizationLevel.ORT_ENABLE_ALL)
        opts.log_severity_level = 3
        try:
            data = Path(self.path).read_bytes()  # the bytes checked are the bytes loaded
        except OSError as exc:
            raise InputError(f"ONNX policy '{self.path}' cannot be read ({exc.strerror or type(exc).__name__}); "
                             "check its permissions, or pass another file") from None
        sealed = sealed_digest(data)  # checked first: damage anywhere else is said as damage
        if sealed is not None and not digest_holds(data, sealed):
            raise InputError(f"ONNX policy '{self.path}' is corrupt (its content does not match its checksum); "
                             "re-export it with `swarm export`")
        try:
            self.session = ort.InferenceSession(data, sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own Fail/InvalidProtobuf types
            if data.startswith(b"PK\x03\x04"):  # torch's zip: a checkpoint saved or copied under an ONNX name
                raise InputError(f"ONNX policy '{self.path}' is a zip archive, as a torch checkpoint is, not an ONNX "
                                 "export; name it .pt to run it as it is, or export it from its .pt with "
                                 "`swarm export`") from None
            first = (
                str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
            )
            raise InputError(
                f"ONNX policy '{self.path}' is not a loadable ONNX model ({first}); "
                "re-export it with `swarm export`"
            ) from None
        self._check_signature()
        meta = self.session.get_modelmeta().custom_metadata_map
        fmt = meta.get(META_FORMAT)
        if fmt != ONNX_FORMAT:
            raise InputError(
                f"ONNX policy '{self.path}' is "
                + (f"in format {fmt[:80]!r}, this swarm reads {ONNX_FORMAT!r}" if fmt is not None
                   else f"not a swarm export (no '{META_FORMAT}' metadata)")
                + "; export it with this swarm's `swarm export`"
            )
        if sealed is None or meta.get(META_SHA256) != sealed:
            raise InputError(f"ONNX policy '{self.path}' carries no checksum ('{META_SHA256}' metadata: an export "
                             "older than this swarm's, or a damaged one); re-export it with `swarm export`")
        self.feature_spec: dict[str, Any] = self._json_meta(meta, "swarm.feature_spec")
        self.net_config: dict[str, Any] = self._json_meta(meta, "swarm.net_config")
        self.meta: dict[str, Any] = self._json_meta(meta, "swarm.meta", required=False)
        in_dim = self.net_config.get("in_dim", 5)
        if not isinstance(in_dim, int) or isinstance(in_dim, bool) or not 1 <= in_dim <= 256:
            raise InputError(
                f"ONNX policy '{self.path}' has net config in_dim {in_dim!r}, not an integer in [1, 256]; "
                "re-export it with `swarm export`"
            )
        self.in_dim = in_dim

    def _check_signature(self) -> None:
        inputs = self.session.get_inputs()
        got = [(i.name, len(i.shape)) for i in inputs]
        want = [(n, INPUT_RANKS[n]) for n in INPUT_NAMES]
        outputs = [(o.name, len(o.shape)) for o in self.session.get_outputs()]
        if got != want:
            shown = ", ".join(f"{n} (rank {r})" for n, r in got)
            raise InputError(
                f"ONNX policy '{self.path}' has inputs [{shown}]; expected x, adj, node_mask, "
                "cand_mask — export it with `swarm export`"
            )
        if outputs[:1] != [(OUTPUT_NAME, 2)]:
            shown = ", ".join(f"{n} (rank {r})" for n, r in outputs)
            raise InputError(
                f"ONNX policy '{self.path}' has outputs [{shown}]; expected logits (rank 2) — "
                "export it with `swarm export`"
            )

    def _json_meta(self, meta: dict[str, str], key: str, required: bool = True) -> dict[str, Any]:
        if key not in meta:
            if not required:
                return {}
            raise InputError(
                f"ONNX policy '{self.path}' carries no '{key}' metadata; "
                "export it with `swarm export`"
            )
        try:
            value = json.loads(meta[key])
        except json.JSONDecodeError:
            value = None
        if not isinstance(value, dict):
            raise InputError(
                f"ONNX policy '{self.path}' has unreadable '{key}' metadata; "
                "re-export it with `swarm export`"
            )
        return value

    def logits(
        self, x: np.ndarray, adj: np.ndarray, node_mask: np.ndarray, cand_mask: np.ndarray
    ) -> np.ndarray:
        arrs = check_inputs(x, adj, node_mask, cand_mask, self.in_dim)
        if 0 in arrs[3].shape:  # no decision or no candidate: onnxruntime fails on it, torch does not
            return np.zeros(arrs[3].shape, np.float32)
        feeds = dict(zip(INPUT_NAMES, arrs, strict=True))
        return self.session.run([OUTPUT_NAME], feeds)[0]


class TorchPolicy:
    """torch backend over a :mod:`policy.checkpoint` file (imports torch)."""

    kind: Literal["torch", "onnx"] = "torch"

    def __init__(self, path: str | os.PathLike[str]) -> None:
        try:
            import torch
        except ImportError:
            raise InputError(
                f"policy '{path}' is a torch checkpoint but torch is not installed; "
                "export it with `swarm export` on a host with torch and load the .onnx here, or pip install torch==2.13.0"
            ) from None
        from policy.checkpoint import load_checkpoint

        self._torch = torch
        self.path = str(path)
        self.net, self.net_cfg, self.feature_spec, self.meta = load_checkpoint(path)
        self.in_dim = self.net_cfg.in_dim

    def logits(
        self, x: np.ndarray, adj: np.ndarray, node_mask: np.ndarray, cand_mask: np.ndarray
    ) -> np.ndarray:
        arrs = check_inputs(x, adj, node_mask, cand_mask, self.in_dim)
        torch = self._torch
        with torch.inference_mode():
            out = self.net(*(torch.from_numpy(a) for a in arrs))
        return out.numpy()


SHIPPED_DIR = Path(__file__).resolve().parent / "checkpoints"
"""The shipped checkpoints (``policy/checkpoints/`` of the checkout or the install)."""


def shipped_hint(path: str | os.PathLike[str]) -> str:
    """For a policy or checkpoint file that is not there: when ``path`` names a shipped one
    (``policy/checkpoints/default.onnx`` given from another folder than the checkout's root, or
    ``default.onnx`` alone), the rest of the error, which says so and names that file from
    anywhere (it begins with '; '); else '; check the path'."""
    p = Path(os.fspath(path))
    shipped = SHIPPED_DIR / p.name
    if not p.parts or not (len(p.parts) == 1 or p.parts[-2] == "checkpoints") or not shipped.is_file():
        return "; check the path"
    alias = " (or `default`, the shipped policy behind the shield)" if p.name == "default.onnx" else ""
    here = "" if p.is_absolute() else "a path is read from the folder you run in, and "
    return f"; {here}the shipped one is {shipped}{alias}"


def load_policy(path: str | os.PathLike[str], *, threads: int = 1) -> PolicyBackend:
    """Load a policy file; the suffix picks the backend (``.onnx`` or ``.pt``/``.pth``).

    ``threads`` is onnxruntime's intra-op thread count; the torch backend leaves torch's
    global thread setting alone (call ``torch.set_num_threads`` in the entry point).
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in ONNX_SUFFIXES + TORCH_SUFFIXES:
        raise InputError(
            f"policy '{path}' has {f'suffix {p.suffix!r}' if suffix else 'no suffix'}; name it .onnx, .pt or .pth"
        )
    if p.is_dir():
        raise InputError(f"policy '{path}' is a folder; pass the .onnx or .pt file in it")
    if not p.is_file():
        raise InputError(f"policy '{path}' not found{shipped_hint(path)}")
    backend: PolicyBackend = OnnxPolicy(p, threads=threads) if suffix in ONNX_SUFFIXES else TorchPolicy(p)
    probe(backend)
    return backend


def probe(backend: PolicyBackend) -> None:
    """Refuse a policy that loads but cannot decide: run it once on a small random batch
    (2 decisions of 3 candidates, teams of up to 4) and check it gives one finite logit per
    real candidate. A wrong output shape used to fail at the first decision (a robot died
    there), NaN weights to make every follower idle in silence."""
    rng = np.random.default_rng(0)
    batch = random_batch(rng, batch=2, candidates=3, robots=4, in_dim=backend.in_dim)
    fix = ("re-export it with `swarm export`" if backend.kind == "onnx"
           else "retrain it, or re-save it with policy.checkpoint.save_checkpoint")
    try:
        out = np.asarray(backend.logits(**batch))
    except InputError:
        raise
    except Exception as exc:  # onnxruntime's and torch's own errors: the model does not run
        first = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
        raise InputError(f"policy '{backend.path}' does not run on a well-formed input ({first}); {fix}") from None
    if out.shape != (2, 3):
        raise InputError(f"policy '{backend.path}' answers 2 decisions of 3 candidates with logits of shape "
                         f"{list(out.shape)}, not [2, 3]; {fix}")
    real = batch["cand_mask"] > 0.5
    if not np.isfinite(out[real]).all():
        raise InputError(f"policy '{backend.path}' gives NaN or infinite logits (its weights are NaN or inf?); "
                         "retrain it or take an earlier checkpoint")


def random_batch(
    rng: np.random.Generator,
    *,
    batch: int,
    candidates: int,
    robots: int,
    in_dim: int = 5,
    min_team: int = 3,
) -> dict[str, np.ndarray]:
    """A random, well-formed input batch (for parity checks, tests and benchmarks).

    Each (batch row, candidate) graph has a team of ``min_team..robots`` real robots padded
    to ``robots``; each batch row has 1..``candidates`` real candidates. Node features follow
    the contract (polar features in range, one-hot is_self / is_leader), adjacency is a
    random symmetric 0/1 graph with zero diagonal.
    """
    b, k, n = batch, candidates, robots
    lo = min(min_team, n)
    team = rng.integers(lo, n + 1, size=(b, 1, 1))  # one team size per decision
    node_mask = (np.arange(n)[None, None, :] < team).astype(np.float32)
    node_mask = np.broadcast_to(node_mask, (b, k, n)).copy()
    n_cand = rng.integers(1, k + 1, size=(b, 1))
    cand_mask = (np.arange(k)[None, :] < n_cand).astype(np.float32)
    x = np.zeros((b, k, n, in_dim), dtype=np.float32)
    c = min(3, in_dim)
    # r / r_max, the angle in turns and the new area, each in [0, 1) as policy.features makes them
    # (the angle was drawn in radians, [0, 2 pi): parity checked partly off the trained range)
    x[..., :c] = rng.random((b, k, n, c), dtype=np.float32)
    if in_dim >= 5 and n >= 2:
        selfs = rng.integers(1, np.maximum(team[..., 0], 2), size=(b, 1))  # the deciding follower
        x[np.arange(b)[:, None], :, selfs, 3] = 1.0
        x[:, :, 0, 4] = 1.0  # the leader
    x *= node_mask[..., None]
    upper = np.triu(rng.random((b, k, n, n)) < 0.5, 1)
    adj = (upper | np.swapaxes(upper, -1, -2)).astype(np.float32)
    adj *= node_mask[..., :, None] * node_mask[..., None, :]
    return {"x": x, "adj": adj, "node_mask": node_mask, "cand_mask": cand_mask}

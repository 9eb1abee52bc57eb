"""The follower policy network: GIN x3 per candidate graph, a Transformer over candidates.

Plain torch, no graph library, every op exportable to ONNX with dynamic batch (B),
candidate (K) and robot (N) axes.

Inputs (the feature builder's contract)::

    x          (B, K, N, F) float32  node features, F = 5:
                                      [r/r_max, (theta - theta_min)/(2 pi), E, is_self, is_leader]
    adj        (B, K, N, N) float32  symmetric 0/1 comm-graph adjacency, zero diagonal
    node_mask  (B, K, N)    float32  1 = real robot, 0 = padding (teams of 3-8 share a batch)
    cand_mask  (B, K)       float32  1 = real candidate goal, 0 = padding

Output: ``logits`` (B, K) float32, padded candidates at :data:`MASKED_LOGIT`.

Padding never changes real outputs: padded nodes are zeroed after every layer, the
BatchNorm statistics are taken over real nodes only, padded candidates are masked out of
attention keys. The net is invariant to the vertex order of each graph (sum aggregation,
sum pooling) and equivariant to candidate order (attention without positional encoding).

Where it differs from the paper's network (README, "Deciders and policies"): five vertex features,
not three (``is_self`` and ``is_leader`` mark the deciding robot and the leader, which sum pooling
cannot tell apart otherwise; policy/features.py scales the angle by 1/(2 pi)); a ReLU between the
head's two Linear layers (two linear layers with nothing between them are one linear map); and a
Transformer of a fixed shape, :class:`NetConfig`'s defaults: ``tf_layers`` = 2 post-norm layers,
``heads`` = 4, feed-forward width 2 x ``embed_dim``, dropout 0 (training sets only ``hidden`` and
``use_transformer``).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, fields

import torch
from torch import Tensor, nn

MASKED_LOGIT = -1e9
"""Logit given to padded candidates: large and negative, not -inf, so softmax stays finite."""

FEATURE_NAMES = ("r_over_rmax", "theta_minus_theta_min", "new_area", "is_self", "is_leader")
"""Node feature names, in the order of the last axis of ``x``."""

_NEG = -1e9  # additive attention bias for padded keys; exp() of it underflows to exactly 0


@dataclass(frozen=True)
class NetConfig:
    """Shape of :class:`FollowerNet`. Stored in checkpoints and ONNX metadata."""

    in_dim: int = 5
    """Node feature size F (see :data:`FEATURE_NAMES`)."""
    hidden: int = 64
    """GIN hidden size h; a candidate embedding has ``gin_layers * h`` entries."""
    gin_layers: int = 3
    """Number of GINConv layers; each one's sum-pooled output is concatenated."""
    heads: int = 4
    """Attention heads of the candidate Transformer; must divide ``gin_layers * hidden``."""
    tf_layers: int = 2
    """Transformer encoder layers over the candidate set."""
    use_transformer: bool = True
    """False = the paper's "no transformer" ablation (candidates scored independently)."""
    dropout: float = 0.0
    """Dropout in the Transformer (attention weights, residual branches) and the head."""

    @property
    def embed_dim(self) -> int:
        """Candidate embedding size (``gin_layers * hidden``), the Transformer's d_model."""
        return self.gin_layers * self.hidden

    def validate(self) -> None:
        """Raise :class:`worldsim.errors.InputError` on an impossible configuration."""
        from worldsim.errors import InputError

        for f in fields(self):  # a checkpoint's JSON-like config may hold any type
            v = getattr(self, f.name)
            want = {"int": (int,), "bool": (bool,), "float": (int, float)}[str(f.type)]
            if not isinstance(v, want) or (isinstance(v, bool) and f.type != "bool"):
                raise InputError(f"net config {f.name} must be {'a' if f.type != 'int' else 'an'} {f.type}, got {v!r}")
        # the upper bounds keep a bad checkpoint or flag from asking for terabytes
        for name, hi in (("in_dim", 256), ("hidden", 1024), ("gin_layers", 16), ("heads", 64)):
            if not 1 <= int(getattr(self, name)) <= hi:
                raise InputError(f"net config {name} must be in [1, {hi}], got {getattr(self, name)}")
        if not 0 <= self.tf_layers <= 16:
            raise InputError(f"net config tf_layers must be in [0, 16], got {self.tf_layers}")
        if self.embed_dim > 4096:
            raise InputError(f"net config gin_layers*hidden = {self.embed_dim} is more than 4096; use a smaller hidden")
        if self.use_transformer and self.embed_dim % self.heads:
            raise InputError(
                f"net config heads={self.heads} must divide gin_layers*hidden={self.embed_dim}; "
                "pick heads from its divisors"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise InputError(f"net config dropout must be in [0, 1), got {self.dropout}")


class MaskedBatchNorm(nn.Module):
    """BatchNorm1d over the feature axis whose batch statistics use real nodes only.

    Training: mean / biased variance over entries with ``mask == 1`` normalise the batch,
    and the running stats get the unbiased variance (as :class:`torch.nn.BatchNorm1d`).
    Eval: the running stats. Masked entries of the output are zero.
    """

    def __init__(self, dim: int, eps: float = 1e-5, momentum: float = 0.1) -> None:
        super().__init__()
        self.eps = eps
        self.momentum = momentum
        self.weight = nn.Parameter(torch.ones(dim))
        self.bias = nn.Parameter(torch.zeros(dim))
        self.register_buffer("running_mean", torch.zeros(dim))
        self.register_buffer("running_var", torch.ones(dim))
        self.register_buffer("num_batches_tracked", torch.tensor(0, dtype=torch.long))

    def forward(self, h: Tensor, mask: Tensor) -> Tensor:
        """``h`` (..., D), ``mask`` (...) with 0/1 entries; returns (..., D)."""
        m = mask.unsqueeze(-1)
        if self.training:
            d = h.shape[-1]
            hf = h.reshape(-1, d)
            mf = m.reshape(-1, 1)
            count = mf.sum()
            mean = (hf * mf).sum(0) / count.clamp(min=1.0)
            var = (((hf - mean) ** 2) * mf).sum(0) / count.clamp(min=1.0)
            with torch.no_grad():
                unbiased = var * count / (count - 1.0).clamp(min=1.0)
                self.running_mean.lerp_(mean.detach(), self.momentum)
                self.running_var.lerp_(unbiased.detach(), self.momentum)
                self.num_batches_tracked += 1
        else:
            mean, var = self.running_mean, self.running_var
        out = (h - mean) * torch.rsqrt(var + self.eps) * self.weight + self.bias
        return out * m


class GINConv(nn.Module):
    """h' = MLP((1 + eps) * h + sum_{j in N(i)} h_j), MLP = (Linear, BN, ReLU) x 2."""

    def __init__(self, in_dim: int, hidden: int) -> None:
        super().__init__()
        self.eps = nn.Parameter(torch.zeros(()))
        self.lin1 = nn.Linear(in_dim, hidden)
        self.bn1 = MaskedBatchNorm(hidden)
        self.lin2 = nn.Linear(hidden, hidden)
        self.bn2 = MaskedBatchNorm(hidden)

    def forward(self, h: Tensor, adj: Tensor, mask: Tensor) -> Tensor:
        """``h`` (B,K,N,D), ``adj`` (B,K,N,N), ``mask`` (B,K,N) -> (B,K,N,hidden)."""
        z = (1.0 + self.eps) * h + torch.matmul(adj, h)
        z = torch.relu(self.bn1(self.lin1(z), mask))
        z = torch.relu(self.bn2(self.lin2(z), mask))
        return z * mask.unsqueeze(-1)


class CandidateEncoderLayer(nn.Module):
    """Post-norm Transformer encoder layer in explicit ops (same maths as
    ``nn.TransformerEncoderLayer(batch_first=True, norm_first=False, activation="relu")``).

    Written out because torch's fused fast path and nested tensors behave differently with
    key padding masks and complicate ONNX export; here masked keys get an additive -1e9, so a
    padded candidate never influences a real one and nothing becomes NaN.
    """

    def __init__(self, d_model: int, heads: int, dim_ff: int, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.head_dim = d_model // heads
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.out = nn.Linear(d_model, d_model)
        self.ff1 = nn.Linear(d_model, dim_ff)
        self.ff2 = nn.Linear(dim_ff, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.drop_attn = nn.Dropout(dropout)
        self.drop1 = nn.Dropout(dropout)
        self.drop2 = nn.Dropout(dropout)
        self.drop_ff = nn.Dropout(dropout)

    def forward(self, z: Tensor, key_bias: Tensor) -> Tensor:
        """``z`` (B,K,d), ``key_bias`` (B,1,1,K) additive (0 real, -1e9 padded) -> (B,K,d)."""
        b, k, d = z.shape
        qkv = self.qkv(z).reshape(b, k, 3, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, kk, v = qkv[0], qkv[1], qkv[2]  # each (B, H, K, hd)
        scores = torch.matmul(q, kk.transpose(-1, -2)) * (1.0 / math.sqrt(self.head_dim))
        attn = self.drop_attn(torch.softmax(scores + key_bias, dim=-1))
        ctx = torch.matmul(attn, v).transpose(1, 2).reshape(b, k, d)
        z = self.norm1(z + self.drop1(self.out(ctx)))
        ff = self.ff2(self.drop_ff(torch.relu(self.ff1(z))))
        return self.norm2(z + self.drop2(ff))


class FollowerNet(nn.Module):
    """Scores K candidate goals from their predicted-formation graphs; see the module doc."""

    def __init__(self, cfg: NetConfig) -> None:
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        dims = [cfg.in_dim] + [cfg.hidden] * cfg.gin_layers
        self.gin = nn.ModuleList(GINConv(a, b) for a, b in itertools.pairwise(dims))
        d = cfg.embed_dim
        n_tf = cfg.tf_layers if cfg.use_transformer else 0
        self.encoder = nn.ModuleList(
            CandidateEncoderLayer(d, cfg.heads, 2 * d, cfg.dropout) for _ in range(n_tf)
        )
        self.head = nn.Sequential(
            nn.Linear(d, d), nn.ReLU(), nn.Dropout(cfg.dropout), nn.Linear(d, 1)
        )

    def embed(self, x: Tensor, adj: Tensor, node_mask: Tensor, cand_mask: Tensor) -> Tensor:
        """Per-candidate graph embeddings (B, K, gin_layers*hidden), before the Transformer."""
        mask = node_mask * cand_mask.unsqueeze(-1)  # padded candidates have no real nodes
        adj = adj * mask.unsqueeze(-1) * mask.unsqueeze(-2)
        h = x * mask.unsqueeze(-1)
        pooled = []
        for layer in self.gin:
            h = layer(h, adj, mask)
            pooled.append(h.sum(dim=2))  # padded nodes are already zero
        return torch.cat(pooled, dim=-1)

    def forward(self, x: Tensor, adj: Tensor, node_mask: Tensor, cand_mask: Tensor) -> Tensor:
        """Shapes in the module doc; returns logits (B, K), padded at :data:`MASKED_LOGIT`."""
        z = self.embed(x, adj, node_mask, cand_mask)
        if len(self.encoder):
            key_bias = ((1.0 - cand_mask) * _NEG).unsqueeze(1).unsqueeze(1)  # (B,1,1,K)
            for layer in self.encoder:
                z = layer(z, key_bias)
        logits = self.head(z).squeeze(-1)
        return torch.where(cand_mask > 0.5, logits, torch.full_like(logits, MASKED_LOGIT))


def probabilities(logits: Tensor) -> Tensor:
    """Softmax over candidates (last axis); padded candidates get probability 0."""
    return torch.softmax(logits, dim=-1)

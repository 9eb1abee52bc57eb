"""FollowerNet: shapes, graph/candidate symmetries, padding, ablation switch, trainability."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policy.inference import random_batch
from policy.network import MASKED_LOGIT, FollowerNet, NetConfig, probabilities

pytestmark = pytest.mark.timeout(120)  # CI machines have 2 shared cores


def _batch(seed: int, b: int, k: int, n: int, *, full: bool = False) -> dict[str, torch.Tensor]:
    """A random batch as tensors; ``full`` makes every node and candidate real."""
    arrs = random_batch(np.random.default_rng(seed), batch=b, candidates=k, robots=n)
    if full:
        arrs["node_mask"][:] = 1.0
        arrs["cand_mask"][:] = 1.0
        fresh = random_batch(
            np.random.default_rng(seed + 1), batch=b, candidates=k, robots=n, min_team=n
        )
        arrs["x"], arrs["adj"] = fresh["x"], fresh["adj"]
    return {key: torch.from_numpy(v) for key, v in arrs.items()}


def _trained_net(cfg: NetConfig | None = None, seed: int = 0) -> FollowerNet:
    """A net whose BatchNorm running stats are not the identity (a few train-mode passes)."""
    torch.manual_seed(seed)
    net = FollowerNet(cfg or NetConfig())
    net.train()
    with torch.no_grad():
        for i in range(5):
            net(**_batch(100 + i, 8, 6, 8))
    return net.eval()


@pytest.mark.parametrize("n", [3, 5, 8])
@pytest.mark.parametrize("k", [1, 16, 40])
def test_output_shape_and_masking(n: int, k: int) -> None:
    torch.manual_seed(0)
    net = FollowerNet(NetConfig()).eval()
    batch = _batch(n * 100 + k, 3, k, n)
    with torch.no_grad():
        logits = net(**batch)
    assert logits.shape == (3, k)
    assert logits.dtype == torch.float32
    real = batch["cand_mask"] > 0.5
    assert torch.all(logits[~real] == MASKED_LOGIT)
    assert torch.isfinite(logits).all()
    p = probabilities(logits)
    assert torch.allclose(p.sum(-1), torch.ones(3))
    assert torch.all(p[~real] == 0.0)


def test_vertex_permutation_invariance() -> None:
    net = _trained_net()
    b, k, n = 2, 7, 6
    batch = _batch(1, b, k, n, full=True)
    g = torch.Generator().manual_seed(3)
    # an independent vertex permutation for every (batch row, candidate) graph
    perm = torch.stack([torch.randperm(n, generator=g) for _ in range(b * k)]).reshape(b, k, n)
    x = torch.gather(batch["x"], 2, perm[..., None].expand(-1, -1, -1, batch["x"].shape[-1]))
    adj = torch.gather(batch["adj"], 2, perm[..., None].expand(-1, -1, -1, n))
    adj = torch.gather(adj, 3, perm[..., None, :].expand(-1, -1, n, -1))
    assert not torch.equal(x, batch["x"])
    with torch.no_grad():
        ref = net(**batch)
        out = net(x, adj, batch["node_mask"], batch["cand_mask"])
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("use_transformer", [True, False])
def test_candidate_permutation_equivariance(use_transformer: bool) -> None:
    net = _trained_net(NetConfig(use_transformer=use_transformer))
    batch = _batch(2, 3, 9, 5, full=True)
    perm = torch.randperm(9, generator=torch.Generator().manual_seed(4))
    permuted = {key: v[:, perm] for key, v in batch.items()}
    with torch.no_grad():
        ref = net(**batch)
        out = net(**permuted)
    torch.testing.assert_close(out, ref[:, perm], atol=1e-5, rtol=1e-5)


def test_transformer_mixes_candidates() -> None:
    """With the Transformer a candidate's logit depends on the others; without, it does not."""
    batch = _batch(5, 1, 6, 5, full=True)
    changed = {key: v.clone() for key, v in batch.items()}
    changed["x"][0, 3] = torch.rand(5, 5, generator=torch.Generator().manual_seed(0))
    for use_tf, should_change in ((True, True), (False, False)):
        net = _trained_net(NetConfig(use_transformer=use_tf))
        with torch.no_grad():
            a, b = net(**batch)[0, :3], net(**changed)[0, :3]
        assert (not torch.allclose(a, b, atol=1e-6)) == should_change


def test_padding_invariance() -> None:
    """Extra padded robots and candidates (with garbage in them) leave real logits unchanged."""
    net = _trained_net()
    b, k, n = 3, 5, 4
    batch = _batch(6, b, k, n)
    kp, np_ = k + 4, n + 3
    g = torch.Generator().manual_seed(7)
    x = torch.rand(b, kp, np_, 5, generator=g)  # garbage everywhere ...
    x[:, :k, :n] = batch["x"]  # ... except the real part
    adj = (torch.rand(b, kp, np_, np_, generator=g) < 0.5).float()
    adj = torch.triu(adj, 1) + torch.triu(adj, 1).transpose(-1, -2)
    adj[:, :k, :n, :n] = batch["adj"]
    node_mask = torch.zeros(b, kp, np_)
    node_mask[:, :k, :n] = batch["node_mask"]
    node_mask[:, k:, :] = 1.0  # padded candidates may even claim real nodes
    cand_mask = torch.zeros(b, kp)
    cand_mask[:, :k] = batch["cand_mask"]
    with torch.no_grad():
        ref = net(**batch)
        out = net(x, adj, node_mask, cand_mask)
    real = batch["cand_mask"] > 0.5
    torch.testing.assert_close(out[:, :k][real], ref[real], atol=1e-5, rtol=1e-5)
    assert torch.all(out[:, k:] == MASKED_LOGIT)


def test_padding_invariance_of_batchnorm_statistics_in_training() -> None:
    """Masked BatchNorm: padded nodes do not move the batch statistics or running stats."""
    torch.manual_seed(0)
    net_a = FollowerNet(NetConfig()).train()
    net_b = FollowerNet(NetConfig()).train()
    net_b.load_state_dict(net_a.state_dict())
    batch = _batch(8, 2, 4, 5)
    padded = {key: v.clone() for key, v in batch.items()}
    padded["x"] = torch.nn.functional.pad(batch["x"], (0, 0, 0, 3), value=0.7)
    adj = torch.nn.functional.pad(batch["adj"], (0, 3, 0, 3), value=1.0)
    padded["adj"] = adj * (1 - torch.eye(8))
    padded["node_mask"] = torch.nn.functional.pad(batch["node_mask"], (0, 3))
    out_a, out_b = net_a(**batch), net_b(**padded)
    real = batch["cand_mask"] > 0.5
    torch.testing.assert_close(out_b[real], out_a[real], atol=1e-5, rtol=1e-5)
    bn_a, bn_b = net_a.gin[0].bn1, net_b.gin[0].bn1
    torch.testing.assert_close(bn_b.running_mean, bn_a.running_mean)
    torch.testing.assert_close(bn_b.running_var, bn_a.running_var)


def test_no_transformer_switch() -> None:
    with_tf = FollowerNet(NetConfig(use_transformer=True))
    without = FollowerNet(NetConfig(use_transformer=False))
    assert len(with_tf.encoder) == 2
    assert len(without.encoder) == 0
    n_with = sum(p.numel() for p in with_tf.parameters())
    n_without = sum(p.numel() for p in without.parameters())
    assert n_without < n_with
    assert not any("encoder" in name for name, _ in without.named_parameters())
    with torch.no_grad():
        out = without.eval()(**_batch(9, 2, 16, 8))
    assert out.shape == (2, 16)


def test_bad_config_is_one_line_input_error() -> None:
    from worldsim.errors import InputError

    with pytest.raises(InputError) as err:
        FollowerNet(NetConfig(hidden=10, heads=4))  # 3*10 = 30 is not divisible by 4
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    ("over", "field"),
    [
        pytest.param({"in_dim": 0}, "in_dim", id="in_dim-0"),
        pytest.param({"in_dim": 257}, "in_dim", id="in_dim-257"),
        pytest.param({"hidden": 0}, "hidden", id="hidden-0"),
        pytest.param({"hidden": 1025, "gin_layers": 1, "heads": 1}, "hidden", id="hidden-1025"),
        pytest.param({"gin_layers": 0}, "gin_layers", id="gin_layers-0"),
        pytest.param({"gin_layers": 17, "hidden": 8}, "gin_layers", id="gin_layers-17"),
        pytest.param({"heads": 0}, "heads", id="heads-0"),  # not a ZeroDivisionError
        pytest.param({"heads": 65, "hidden": 65, "gin_layers": 1}, "heads", id="heads-65"),
        pytest.param({"tf_layers": -1}, "tf_layers", id="tf_layers-negative"),
        pytest.param({"tf_layers": 17}, "tf_layers", id="tf_layers-17"),
        pytest.param({"dropout": 1.0}, "dropout", id="dropout-1"),
        pytest.param({"dropout": -0.1}, "dropout", id="dropout-negative"),
        pytest.param({"hidden": True}, "hidden", id="bool-for-int"),
    ],
)
def test_each_bound_of_the_config_is_one_line_input_error(over: dict, field: str) -> None:
    from worldsim.errors import InputError

    with pytest.raises(InputError, match=f"net config {field} must be") as err:
        NetConfig(**over).validate()
    assert "\n" not in str(err.value)


def test_configs_at_the_bounds_are_valid() -> None:
    NetConfig(in_dim=1, hidden=1, gin_layers=1, heads=1, tf_layers=0).validate()
    NetConfig(in_dim=256, hidden=1024, gin_layers=1, heads=64, tf_layers=16, dropout=0.99).validate()
    NetConfig(hidden=4, gin_layers=16, heads=1).validate()


@pytest.mark.parametrize("use_transformer", [True, False])
def test_overfits_random_targets(use_transformer: bool) -> None:
    """The net can fit random per-candidate targets on a fixed small batch (~100 Adam steps)."""
    torch.manual_seed(0)
    net = FollowerNet(NetConfig(use_transformer=use_transformer)).train()
    batch = _batch(10, 8, 12, 6)
    real = batch["cand_mask"] > 0.5
    # expert-like targets: 0 if connected, else minus a reconnection distance
    target = -torch.rand(8, 12, generator=torch.Generator().manual_seed(1)) * 3.0
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(120):
        loss = torch.mean((net(**batch)[real] - target[real]) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    first = losses[0]
    net.eval()
    with torch.no_grad():
        final_eval = torch.mean((net(**batch)[real] - target[real]) ** 2).item()
    assert losses[-1] < 0.05 * first, (first, losses[-1])
    assert final_eval < 0.2 * first, (first, final_eval)


@pytest.mark.parametrize("heads", [1, 2, 4])
def test_the_candidate_encoder_layer_is_torchs_post_norm_encoder_layer(heads: int) -> None:
    """``CandidateEncoderLayer`` writes out ``nn.TransformerEncoderLayer`` (post-norm, relu,
    batch first) by hand: with the same weights, the two agree on every real candidate, and a
    padded candidate changes nothing of a real one."""
    from policy.network import _NEG, CandidateEncoderLayer

    torch.manual_seed(heads)
    d, k, b = 24, 7, 3
    ours = CandidateEncoderLayer(d, heads, 2 * d, dropout=0.1).eval()
    ref = torch.nn.TransformerEncoderLayer(d, heads, 2 * d, dropout=0.1, activation="relu", batch_first=True,
                                           norm_first=False).eval()
    with torch.no_grad():
        ref.self_attn.in_proj_weight.copy_(ours.qkv.weight)
        ref.self_attn.in_proj_bias.copy_(ours.qkv.bias)
        ref.self_attn.out_proj.weight.copy_(ours.out.weight)
        ref.self_attn.out_proj.bias.copy_(ours.out.bias)
        for a, o in ((ref.linear1, ours.ff1), (ref.linear2, ours.ff2), (ref.norm1, ours.norm1), (ref.norm2, ours.norm2)):
            a.weight.copy_(o.weight)
            a.bias.copy_(o.bias)
        for layer in (ours.norm1, ours.norm2):  # LayerNorm's affine parameters away from 1 and 0
            layer.weight.uniform_(0.5, 1.5)
            layer.bias.uniform_(-0.5, 0.5)
        ref.norm1.load_state_dict(ours.norm1.state_dict())
        ref.norm2.load_state_dict(ours.norm2.state_dict())
    z = torch.randn(b, k, d)
    cand = torch.ones(b, k)
    cand[1, 5:] = 0  # padded candidates
    cand[2, 1:] = 0
    key_bias = ((1.0 - cand) * _NEG).unsqueeze(1).unsqueeze(1)
    with torch.no_grad():
        got = ours(z, key_bias)
        want = ref(z, src_key_padding_mask=cand == 0)
        real = cand.bool()
        torch.testing.assert_close(got[real], want[real], rtol=1e-5, atol=1e-5)
        noisy = z.clone()
        noisy[~real] = 1e3 * torch.randn(int((~real).sum()), d)  # what padding holds does not matter
        torch.testing.assert_close(ours(noisy, key_bias)[real], got[real], rtol=1e-5, atol=1e-5)


def test_masked_batchnorm_on_real_nodes_only_is_torchs_batchnorm() -> None:
    """With every entry real, MaskedBatchNorm is ``nn.BatchNorm1d``: the same normalised
    batch in training, the same running mean and (unbiased) running variance after it, and
    the same output in eval."""
    from policy.network import MaskedBatchNorm

    torch.manual_seed(0)
    h = torch.randn(2, 3, 5, 6) * 2.0 + 1.0
    ours, ref = MaskedBatchNorm(6).train(), torch.nn.BatchNorm1d(6).train()
    for _ in range(3):
        torch.testing.assert_close(ours(h, torch.ones(2, 3, 5)), ref(h.reshape(-1, 6)).reshape(h.shape))
    torch.testing.assert_close(ours.running_mean, ref.running_mean)
    torch.testing.assert_close(ours.running_var, ref.running_var)
    ours.eval(), ref.eval()
    torch.testing.assert_close(ours(h, torch.ones(2, 3, 5)), ref(h.reshape(-1, 6)).reshape(h.shape))
    one = torch.zeros(2, 3, 5)
    one[0, 0, 0] = 1.0  # a batch of one real node: zero variance, and still no NaN
    assert torch.isfinite(ours.train()(h, one)).all()


def test_gin_layer_is_its_formula() -> None:
    """GINConv: MLP((1 + eps) * h_i + sum of h_j over the neighbours j of i), in eval mode."""
    from policy.network import GINConv

    torch.manual_seed(0)
    layer = GINConv(5, 8).eval()
    with torch.no_grad():
        layer.eps.fill_(0.3)
        for bn in (layer.bn1, layer.bn2):
            bn.running_mean.uniform_(-0.5, 0.5)
            bn.running_var.uniform_(0.5, 2.0)
    h = torch.randn(1, 1, 4, 5)
    adj = torch.tensor([[0, 1, 1, 0], [1, 0, 0, 0], [1, 0, 0, 1], [0, 0, 1, 0]], dtype=torch.float32)[None, None]
    mask = torch.ones(1, 1, 4)

    def bn(m, z):
        return (z - m.running_mean) / torch.sqrt(m.running_var + m.eps) * m.weight + m.bias

    want = []
    for i in range(4):
        z = 1.3 * h[0, 0, i] + sum(h[0, 0, j] for j in range(4) if adj[0, 0, i, j])
        z = torch.relu(bn(layer.bn1, layer.lin1(z)))
        want.append(torch.relu(bn(layer.bn2, layer.lin2(z))))
    with torch.no_grad():
        torch.testing.assert_close(layer(h, adj, mask)[0, 0], torch.stack(want).detach())


def test_random_batches_draw_the_polar_features_in_their_range() -> None:
    """The parity checks' inputs are what policy.features makes: r / r_max, the angle in turns
    and the new area in [0, 1) (the angle was drawn in radians), the one-hots 0 or 1."""
    arrs = random_batch(np.random.default_rng(3), batch=64, candidates=8, robots=6)
    x = arrs["x"][arrs["node_mask"] > 0]
    assert (x[:, :3] >= 0).all() and (x[:, :3] < 1).all()
    assert x[:, 1].max() > 0.9, "the whole range is drawn"
    assert set(np.unique(x[:, 3:]).tolist()) <= {0.0, 1.0}

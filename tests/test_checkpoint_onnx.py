"""Checkpoints, ONNX export, the torch/ONNX inference interface and `swarm export`."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper

from policy.checkpoint import default_feature_spec, load_checkpoint, save_checkpoint
from policy.inference import OnnxPolicy, load_policy, probabilities, random_batch
from policy.network import FollowerNet, NetConfig
from policy.onnx_export import META_FEATURE_SPEC, META_NET_CONFIG, export_onnx, parity
from worldsim.errors import InputError

pytestmark = pytest.mark.timeout(60)
REPO = Path(__file__).resolve().parents[1]


def _net(cfg: NetConfig, seed: int = 0) -> FollowerNet:
    """A net with non-trivial BatchNorm running stats."""
    torch.manual_seed(seed)
    net = FollowerNet(cfg).train()
    rng = np.random.default_rng(seed)
    with torch.no_grad():
        for _ in range(3):
            b = random_batch(rng, batch=4, candidates=8, robots=8)
            net(*(torch.from_numpy(b[k]) for k in ("x", "adj", "node_mask", "cand_mask")))
    return net.eval()


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("ckpt") / "policy.pt"
    save_checkpoint(
        path, _net(NetConfig()), NetConfig(), default_feature_spec(), {"epochs": 3, "note": "t"}
    )
    return path


@pytest.fixture(scope="module")
def onnx_path(ckpt: Path) -> Path:
    return export_onnx(ckpt, ckpt.with_suffix(".onnx"))


def _one_line_error(func: Callable[..., object], *args: object) -> str:
    with pytest.raises(InputError) as err:
        func(*args)
    msg = str(err.value)
    assert msg and "\n" not in msg, msg
    return msg


# ---------------------------------------------------------------- checkpoints


def test_checkpoint_round_trip(ckpt: Path) -> None:
    net, cfg, spec, meta = load_checkpoint(ckpt)
    assert cfg == NetConfig()
    assert spec == default_feature_spec()
    assert meta == {"epochs": 3, "note": "t"}
    assert not net.training
    ref = _net(NetConfig())
    batch = random_batch(np.random.default_rng(1), batch=3, candidates=10, robots=6)
    args = [torch.from_numpy(batch[k]) for k in ("x", "adj", "node_mask", "cand_mask")]
    with torch.no_grad():
        assert torch.equal(net(*args), ref(*args))


def test_checkpoint_round_trip_no_transformer(tmp_path: Path) -> None:
    cfg = NetConfig(use_transformer=False, hidden=16, heads=2)
    save_checkpoint(tmp_path / "a.pt", _net(cfg), cfg, default_feature_spec(), {})
    net, cfg2, _, _ = load_checkpoint(tmp_path / "a.pt")
    assert cfg2 == cfg and len(net.encoder) == 0


def test_truncated_checkpoint(ckpt: Path, tmp_path: Path) -> None:
    data = ckpt.read_bytes()
    for cut in (len(data) // 2, 100):
        bad = tmp_path / f"cut{cut}.pt"
        bad.write_bytes(data[:cut])
        msg = _one_line_error(load_checkpoint, bad)
        assert "is truncated or not a torch file; re-export or retrain it" in msg
        assert str(bad) in msg


def test_garbage_and_missing_checkpoint(tmp_path: Path) -> None:
    bad = tmp_path / "garbage.pt"
    bad.write_bytes(b"this is not a checkpoint at all\x00\x01\x02" * 10)
    assert "is not a torch file (it is neither a zip nor a pickle)" in _one_line_error(load_checkpoint, bad)
    noise = tmp_path / "noise.pt"  # random bytes: never "re-save it" (the weights-only unpickler's complaint)
    noise.write_bytes(bytes([0x4B]) + np.random.default_rng(0).integers(0, 256, 4000, dtype=np.uint8).tobytes())
    msg = _one_line_error(load_checkpoint, noise)
    assert "is not a torch file" in msg and "re-save" not in msg
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    assert "is not a torch file (it is empty)" in _one_line_error(load_checkpoint, empty)
    assert "not found" in _one_line_error(load_checkpoint, tmp_path / "nope.pt")


def test_mismatched_config(ckpt: Path, tmp_path: Path) -> None:
    payload = torch.load(ckpt, weights_only=True)
    payload["net_config"]["hidden"] = 32
    bad = tmp_path / "mismatch.pt"
    torch.save(payload, bad)
    msg = _one_line_error(load_checkpoint, bad)
    assert f"checkpoint '{bad}' does not match its network config:" in msg
    assert "shape" in msg
    payload = torch.load(ckpt, weights_only=True)
    del payload["state_dict"]["head.3.bias"]
    payload["state_dict"]["head.9.weight"] = torch.zeros(1)
    torch.save(payload, bad)
    msg = _one_line_error(load_checkpoint, bad)
    assert "missing 1 tensors (e.g. head.3.bias); 1 unexpected tensors (e.g. head.9.weight)" in msg, msg
    payload = torch.load(ckpt, weights_only=True)
    payload["net_config"]["experts"] = 4  # a field of a newer swarm: no TypeError from NetConfig(**raw)
    torch.save(payload, bad)
    assert "unknown config fields ['experts']" in _one_line_error(load_checkpoint, bad)


def test_a_checkpoint_with_parts_of_the_wrong_type_is_refused(ckpt: Path, tmp_path: Path) -> None:
    """Each with a digest that matches, as a tool writing checkpoints its own way would leave it."""
    from policy.checkpoint import _digest

    for key, value, match in (("feature_spec", [["version", 1]], "has a feature_spec that is not a dict"),
                              ("meta", "epochs=3", "has a meta that is not a dict"),
                              ("state_dict", [], "has no valid state_dict")):
        payload = torch.load(ckpt, weights_only=True)
        payload[key] = value
        if key != "state_dict":
            payload["digest"] = _digest(payload)
        torch.save(payload, tmp_path / f"{key}.pt")
        assert match in _one_line_error(load_checkpoint, tmp_path / f"{key}.pt")


def test_wrong_format_and_keys(ckpt: Path, tmp_path: Path) -> None:
    payload = torch.load(ckpt, weights_only=True)
    newer = dict(payload, format_version=99)
    torch.save(newer, tmp_path / "v99.pt")
    assert "format version 99" in _one_line_error(load_checkpoint, tmp_path / "v99.pt")
    lacking = {k: v for k, v in payload.items() if k != "meta"}
    torch.save(lacking, tmp_path / "lack.pt")
    assert "lacks keys ['meta']" in _one_line_error(load_checkpoint, tmp_path / "lack.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    assert "not a swarm policy" in _one_line_error(load_checkpoint, tmp_path / "other.pt")
    torch.save(torch.nn.Linear(2, 2), tmp_path / "module.pt")  # a pickled module, not tensors
    assert "Python objects" in _one_line_error(load_checkpoint, tmp_path / "module.pt")


def test_silently_changed_weights_are_caught(ckpt: Path, tmp_path: Path) -> None:
    """torch's zip reader skips CRCs; the checkpoint's own digest catches a changed weight."""
    payload = torch.load(ckpt, weights_only=True)
    payload["state_dict"]["head.3.bias"] += 1e-3
    torch.save(payload, tmp_path / "flipped.pt")
    assert "is corrupt" in _one_line_error(load_checkpoint, tmp_path / "flipped.pt")
    payload = torch.load(ckpt, weights_only=True)
    payload["meta"]["epochs"] = 4
    torch.save(payload, tmp_path / "meta.pt")
    assert "is corrupt" in _one_line_error(load_checkpoint, tmp_path / "meta.pt")


def test_save_rejects_non_plain_meta(tmp_path: Path) -> None:
    msg = _one_line_error(
        save_checkpoint,
        tmp_path / "x.pt",
        _net(NetConfig()),
        NetConfig(),
        default_feature_spec(),
        {"path": Path("/tmp")},
    )
    assert "meta" in msg
    assert not (tmp_path / "x.pt").exists()
    for spec, meta, match in ((default_feature_spec(), {"loss": float("nan")}, "meta['loss'] holds a non-finite"),
                              (default_feature_spec(), {1: "a"}, "meta has a non-string key 1"),
                              ({"version": float("inf")}, {}, "feature_spec['version'] holds a non-finite"),
                              (list(default_feature_spec()), {}, "feature_spec and meta must be dicts")):
        msg = _one_line_error(save_checkpoint, tmp_path / "x.pt", _net(NetConfig()), NetConfig(), spec, meta)
        assert match in msg, msg
        assert not (tmp_path / "x.pt").exists()


def test_a_failed_save_leaves_the_old_checkpoint_and_no_temporary_file(ckpt: Path, tmp_path: Path,
                                                                        monkeypatch) -> None:
    path = tmp_path / "p.pt"
    path.write_bytes(ckpt.read_bytes())

    def full_disk(obj, f) -> None:
        Path(f).write_bytes(b"PK\x03\x04 half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", full_disk)
    with pytest.raises(OSError):
        save_checkpoint(path, _net(NetConfig()), NetConfig(), default_feature_spec(), {})
    assert path.read_bytes() == ckpt.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.pt"]


# ---------------------------------------------------------------- ONNX


def test_onnx_export_checker_and_metadata(onnx_path: Path) -> None:
    model = onnx.load(str(onnx_path))
    onnx.checker.check_model(model)
    assert [i.name for i in model.graph.input] == ["x", "adj", "node_mask", "cand_mask"]
    assert [o.name for o in model.graph.output] == ["logits"]
    dims = [d.dim_param for d in model.graph.input[1].type.tensor_type.shape.dim]
    assert dims == ["batch", "candidates", "robots", "robots"]
    props = {p.key: p.value for p in model.metadata_props}
    assert json.loads(props[META_FEATURE_SPEC]) == default_feature_spec()
    assert json.loads(props[META_NET_CONFIG])["hidden"] == 64


@pytest.mark.parametrize(
    ("b", "k", "n"), [(1, 1, 3), (1, 16, 5), (2, 40, 8), (5, 7, 4), (3, 64, 8), (1, 3, 12)]
)
def test_onnx_matches_torch(ckpt: Path, onnx_path: Path, b: int, k: int, n: int) -> None:
    torch_policy, onnx_policy = load_policy(ckpt), load_policy(onnx_path)
    assert (torch_policy.kind, onnx_policy.kind) == ("torch", "onnx")
    assert onnx_policy.feature_spec == torch_policy.feature_spec == default_feature_spec()
    batch = random_batch(
        np.random.default_rng(b * 1000 + k * 10 + n), batch=b, candidates=k, robots=n
    )
    a, o = torch_policy.logits(**batch), onnx_policy.logits(**batch)
    assert o.shape == a.shape == (b, k) and o.dtype == np.float32
    np.testing.assert_allclose(o, a, atol=1e-5, rtol=0)
    np.testing.assert_allclose(probabilities(o), probabilities(a), atol=1e-5)
    assert np.all(o[batch["cand_mask"] == 0] == np.float32(-1e9))


def test_the_onnx_session_runs_at_the_basic_optimisation_level_and_both_levels_match_torch(ckpt: Path,
                                                                                           onnx_path: Path) -> None:
    """The runtime's sessions run onnxruntime's ``basic`` graph optimisations (faster on this
    network than ``all``: bench/bench_policy_latency.py); ``all`` stays selectable, and each
    level's logits are torch's within the parity tolerance."""
    import onnxruntime as ort

    basic, every = load_policy(onnx_path), OnnxPolicy(onnx_path, optimization="all")
    levels = [p.session.get_session_options().graph_optimization_level for p in (basic, every)]
    assert levels == [ort.GraphOptimizationLevel.ORT_ENABLE_BASIC, ort.GraphOptimizationLevel.ORT_ENABLE_ALL]
    batch = random_batch(np.random.default_rng(7), batch=2, candidates=40, robots=8)
    want = load_policy(ckpt).logits(**batch)
    for p in (basic, every):
        np.testing.assert_allclose(p.logits(**batch), want, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="optimization must be one of"):
        OnnxPolicy(onnx_path, optimization="extended")

@pytest.mark.parametrize(("b", "k"), [(0, 3), (2, 0), (0, 0)])
def test_an_empty_batch_gives_empty_logits_in_both_backends(ckpt: Path, onnx_path: Path, b: int, k: int) -> None:
    """No decision, or decisions without candidates: (B, K) logits of zero size from torch and
    ONNX alike (onnxruntime failed in its Reshape node, and logged in red on stderr)."""
    n = 4
    batch = {"x": np.zeros((b, k, n, 5), np.float32), "adj": np.zeros((b, k, n, n), np.float32),
             "node_mask": np.zeros((b, k, n), np.float32), "cand_mask": np.zeros((b, k), np.float32)}
    for policy in (load_policy(ckpt), load_policy(onnx_path)):
        out = policy.logits(**batch)
        assert out.shape == (b, k) and out.dtype == np.float32, policy.kind
        assert probabilities(out).shape == (b, k)


def test_parity_helper_and_no_transformer_export(tmp_path: Path) -> None:
    cfg = NetConfig(use_transformer=False)
    save_checkpoint(tmp_path / "nt.pt", _net(cfg), cfg, default_feature_spec(), {})
    export_onnx(tmp_path / "nt.pt", tmp_path / "nt.onnx")
    assert parity(tmp_path / "nt.pt", tmp_path / "nt.onnx") < 1e-5


def _wrong_inputs_model(path: Path) -> Path:
    a = helper.make_tensor_value_info("features", TensorProto.FLOAT, ["b", "k", "n", 5])
    m = helper.make_tensor_value_info("adj", TensorProto.FLOAT, ["b", "k", "n"])
    y = helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["b", "k", "n", 5])
    graph = helper.make_graph(
        [helper.make_node("Identity", ["features"], ["logits"])], "g", [a, m], [y]
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def test_onnx_wrong_inputs(tmp_path: Path) -> None:
    path = _wrong_inputs_model(tmp_path / "wrong.onnx")
    msg = _one_line_error(load_policy, path)
    assert msg == (
        f"ONNX policy '{path}' has inputs [features (rank 4), adj (rank 3)]; expected x, adj, "
        "node_mask, cand_mask — export it with `swarm export`"
    )


def test_onnx_corrupt_and_unknown_files(onnx_path: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x08\x07garbage" * 50)
    assert "is not a loadable ONNX model" in _one_line_error(load_policy, bad)
    cut = tmp_path / "cut.onnx"
    cut.write_bytes(onnx_path.read_bytes()[:5000])
    assert "is not a loadable ONNX model" in _one_line_error(load_policy, cut)
    assert "has suffix '.tflite'; name it .onnx, .pt or .pth" in _one_line_error(load_policy, tmp_path / "p.tflite")
    assert "has no suffix; name it .onnx, .pt or .pth" in _one_line_error(load_policy, tmp_path / "policy")
    assert "not found" in _one_line_error(load_policy, tmp_path / "missing.onnx")


def test_a_policy_under_the_other_kinds_name_is_said_as_such(ckpt: Path, onnx_path: Path, tmp_path: Path) -> None:
    """A .pt copied as x.onnx was "not a loadable ONNX model (INVALID_PROTOBUF ...); re-export it",
    an export copied as y.pt "neither a zip nor a pickle": both name the file's kind and the fix."""
    as_onnx, as_pt = tmp_path / "x.onnx", tmp_path / "y.pt"
    as_onnx.write_bytes(ckpt.read_bytes())
    as_pt.write_bytes(onnx_path.read_bytes())
    assert "is a zip archive, as a torch checkpoint is, not an ONNX export; name it .pt" in _one_line_error(
        load_policy, as_onnx)
    for load in (load_policy, load_checkpoint):  # running it, and training or exporting from it
        assert "is an ONNX export (`swarm export` wrote it) under a torch name; name it .onnx" in _one_line_error(
            load, as_pt)


def test_policy_input_shape_errors(onnx_path: Path) -> None:
    policy = load_policy(onnx_path)
    batch = random_batch(np.random.default_rng(0), batch=1, candidates=4, robots=5)
    bad = dict(batch, adj=batch["adj"][..., :4])
    assert "policy input adj has shape" in _one_line_error(lambda: policy.logits(**bad))
    bad = dict(batch, x=batch["x"][..., :4])
    assert "4 features per node" in _one_line_error(lambda: policy.logits(**bad))


def test_onnx_runs_without_torch(onnx_path: Path) -> None:
    code = textwrap.dedent(
        f"""
        import sys
        sys.modules["torch"] = None  # any `import torch` now raises ImportError
        import numpy as np
        from policy.inference import load_policy, random_batch
        p = load_policy({str(onnx_path)!r})
        b = random_batch(np.random.default_rng(0), batch=2, candidates=9, robots=6)
        out = p.logits(**b)
        assert out.shape == (2, 9), out.shape
        assert p.kind == "onnx" and p.feature_spec["version"] == 1
        assert sys.modules["torch"] is None
        print("ok", float(out[b["cand_mask"] > 0].max()))
        """
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("ok ")


# ---------------------------------------------------------------- CLI


def _swarm(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "swarm", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=90,
    )


@pytest.mark.timeout(120)
def test_cli_export(ckpt: Path, tmp_path: Path) -> None:
    out = tmp_path / "cli.onnx"
    proc = _swarm("export", str(ckpt), "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    assert out.is_file()
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("parity:"))
    assert float(line.rsplit("=", 1)[1]) < 1e-5
    assert load_policy(out).logits(
        **random_batch(np.random.default_rng(0), batch=1, candidates=5, robots=4)
    ).shape == (1, 5)


@pytest.mark.timeout(120)
def test_cli_export_missing_file(tmp_path: Path) -> None:
    proc = _swarm("export", str(tmp_path / "missing.pt"), "-o", str(tmp_path / "m.onnx"))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "not found" in lines[0], proc.stderr
    assert not (tmp_path / "m.onnx").exists()


@pytest.mark.timeout(120)
@pytest.mark.parametrize(("command", "missing"), [("export", "torch"), ("export", "onnx"),
                                                  ("train imitate", "torch"), ("train mcts", "torch")])
def test_cli_export_and_train_without_the_train_extra(ckpt: Path, tmp_path: Path, command: str,
                                                      missing: str) -> None:
    """A deployment install (no torch), or torch alone (onnx writes the model): one line naming
    the missing module and an install that works outside a checkout too, exit 2, nothing written."""
    out = tmp_path / "m.onnx"
    argv = {"export": ["export", str(ckpt), "-o", str(out)],
            "train imitate": ["train", "imitate", "--out", str(out)],
            "train mcts": ["train", "mcts", "--init", str(ckpt), "--out", str(out)]}[command]
    code = (f"import sys; sys.modules[{missing!r}] = None; from swarm.cli import main; "
            f"sys.exit(main({argv!r}))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                          timeout=90)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and f"swarm {command.split()[0]} needs {missing};" in lines[0], proc.stderr
    assert "pip install torch==2.13.0 'onnx>=1.15'" in lines[0]
    assert not out.exists() and not list(tmp_path.glob(".*onnx"))


def test_check_compatible(onnx_path: Path) -> None:
    from policy.inference import check_compatible

    policy = load_policy(onnx_path)
    check_compatible(policy, default_feature_spec())
    other = dict(default_feature_spec(), future_poses=False)
    msg = _one_line_error(check_compatible, policy, other)
    assert "future_poses" in msg


# ---------------------------------------------------------------- policies that load but cannot decide


def _nan_net() -> FollowerNet:
    net = _net(NetConfig())
    with torch.no_grad():
        net.head[-1].bias.fill_(float("nan"))
    return net


def _retyped(model: onnx.ModelProto, path: Path, **meta: str | None) -> Path:
    """``model`` saved to ``path`` with metadata entries replaced (None: removed), sealed with
    its new checksum (as `swarm export` writes it), so that what is tested is the entry."""
    from policy.onnx_export import sealed_bytes

    props = {p.key: p.value for p in model.metadata_props} | meta
    del model.metadata_props[:]
    for k, v in props.items():
        if v is not None:
            model.metadata_props.add(key=k, value=v)
    path.write_bytes(sealed_bytes(model))
    return path


def test_a_damaged_onnx_policy_is_refused_by_its_checksum(onnx_path: Path, tmp_path: Path) -> None:
    """400 bytes flipped in the middle of an export: it loaded and ran as another policy (854
    ticks against 573 on test:0); a checkpoint's digest caught the same damage."""
    from policy.inference import META_SHA256

    data = bytearray(onnx_path.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 400] = bytes(b ^ 0x5A for b in data[mid:mid + 400])
    (tmp_path / "flip.onnx").write_bytes(bytes(data))
    msg = _one_line_error(load_policy, tmp_path / "flip.onnx")
    assert "is corrupt (its content does not match its checksum)" in msg, msg  # checked before it is parsed
    for what in (b"swarm-policy-onnx/1", b"cand_mask"):  # damage that the later checks would misname
        bad = bytearray(onnx_path.read_bytes())
        at = bytes(bad).find(what) + len(what) - 1
        bad[at] ^= 0x01
        (tmp_path / "bad.onnx").write_bytes(bytes(bad))
        assert "is corrupt" in _one_line_error(load_policy, tmp_path / "bad.onnx"), what
    one = bytearray(onnx_path.read_bytes())  # one weight's byte: still a valid model, another policy
    model = onnx.load(str(onnx_path))
    big = max(model.graph.initializer, key=lambda t: len(t.raw_data))
    at = bytes(one).find(big.raw_data) + len(big.raw_data) // 2
    one[at] ^= 0x01
    (tmp_path / "one.onnx").write_bytes(bytes(one))
    assert "is corrupt" in _one_line_error(load_policy, tmp_path / "one.onnx")
    # an export without the checksum (an older swarm's) is refused with what to do
    plain = _retyped(onnx.load(str(onnx_path)), tmp_path / "plain.onnx")
    model = onnx.load(str(plain))
    del model.metadata_props[len(model.metadata_props) - 1]  # the checksum goes in last
    assert all(p.key != META_SHA256 for p in model.metadata_props)
    onnx.save(model, str(tmp_path / "old.onnx"))
    assert "carries no checksum" in _one_line_error(load_policy, tmp_path / "old.onnx")
    load_policy(onnx_path)  # the intact one loads


def test_nan_weights_are_refused_when_the_policy_loads(tmp_path: Path) -> None:
    """They loaded and ran, every score NaN, so every follower idled and the run said nothing;
    `swarm export` even reported a parity difference of 0 (max() dropped the NaN)."""
    from policy.onnx_export import export_net

    save_checkpoint(tmp_path / "nan.pt", _nan_net(), NetConfig(), default_feature_spec(), {})
    assert "NaN or infinite weights" in _one_line_error(load_checkpoint, tmp_path / "nan.pt")
    assert "NaN or infinite weights" in _one_line_error(load_policy, tmp_path / "nan.pt")
    export_net(_nan_net(), tmp_path / "nan.onnx", feature_spec=default_feature_spec())
    assert "gives NaN or infinite logits" in _one_line_error(load_policy, tmp_path / "nan.onnx")


def test_parity_is_infinite_where_either_side_gives_nan(ckpt: Path, onnx_path: Path, monkeypatch) -> None:
    import policy.inference as inference

    monkeypatch.setattr(inference, "probe", lambda backend: None)  # past the load-time check
    real = inference.OnnxPolicy.logits
    monkeypatch.setattr(inference.OnnxPolicy, "logits", lambda self, *a, **k: real(self, *a, **k) * np.nan)
    assert parity(ckpt, onnx_path) == float("inf")


def test_an_onnx_policy_with_the_wrong_output_shape_is_refused_when_it_loads(onnx_path: Path, tmp_path: Path) -> None:
    """Right inputs, a rank-2 ``logits`` of shape [B, 1]: it loaded, and the robot died at its
    first decision ("returned (1,) scores for 13 candidates")."""
    good = onnx.load(str(onnx_path))
    ins = [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["b", "k", "n", 5]),
           helper.make_tensor_value_info("adj", TensorProto.FLOAT, ["b", "k", "n", "n"]),
           helper.make_tensor_value_info("node_mask", TensorProto.FLOAT, ["b", "k", "n"]),
           helper.make_tensor_value_info("cand_mask", TensorProto.FLOAT, ["b", "k"])]
    out = helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["b", 1])
    graph = helper.make_graph([helper.make_node("ReduceMax", ["cand_mask"], ["logits"], axes=[1], keepdims=1)],
                              "g", ins, [out])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    path = _retyped(model, tmp_path / "badout.onnx", **{p.key: p.value for p in good.metadata_props})
    msg = _one_line_error(load_policy, path)
    assert msg == (f"policy '{path}' answers 2 decisions of 3 candidates with logits of shape [2, 1], not [2, 3]; "
                   "re-export it with `swarm export`")


def test_an_onnx_policy_of_another_format_or_config_type_is_refused(onnx_path: Path, tmp_path: Path) -> None:
    from policy.inference import META_FORMAT

    good = onnx.load(str(onnx_path))
    p = _retyped(good, tmp_path / "v9.onnx", **{META_FORMAT: "swarm-policy-onnx/9"})
    assert "is in format 'swarm-policy-onnx/9', this swarm reads 'swarm-policy-onnx/1'" in _one_line_error(load_policy, p)
    p = _retyped(onnx.load(str(onnx_path)), tmp_path / "none.onnx", **{META_FORMAT: None})
    assert "is not a swarm export (no 'swarm.format' metadata)" in _one_line_error(load_policy, p)
    p = _retyped(onnx.load(str(onnx_path)), tmp_path / "cfg.onnx", **{META_NET_CONFIG: json.dumps({"in_dim": "x"})})
    assert "has net config in_dim 'x', not an integer in [1, 256]" in _one_line_error(load_policy, p)


def test_a_checkpoint_whose_net_config_has_the_wrong_types_is_refused(ckpt: Path, tmp_path: Path) -> None:
    for key, value in (("hidden", "big"), ("use_transformer", 1), ("dropout", "none"), ("heads", 4.0)):
        payload = torch.load(ckpt, weights_only=True)
        payload["net_config"][key] = value
        torch.save(payload, tmp_path / f"{key}.pt")
        msg = _one_line_error(load_checkpoint, tmp_path / f"{key}.pt")
        assert f"does not match its network config: net config {key} must be" in msg, msg


@pytest.mark.skipif(not Path("/proc/self/mem").exists(), reason="needs Linux's /proc")
def test_a_policy_file_whose_read_fails_says_so(tmp_path: Path) -> None:
    """A file that opens but whose read fails (EIO) gave an OSError traceback for a .pt and
    "Protobuf parsing failed" for an .onnx."""
    for name in ("p.pt", "p.onnx"):
        (tmp_path / name).symlink_to("/proc/self/mem")
        assert "cannot be read" in _one_line_error(load_policy, tmp_path / name)


def test_the_probe_advises_by_the_kind_of_file() -> None:
    """`swarm export` mends an ONNX file, not a torch checkpoint."""
    from policy.inference import probe

    class Wrong:
        path, in_dim, feature_spec = "p.x", 5, {}

        def __init__(self, kind: str) -> None:
            self.kind = kind

        def logits(self, x, adj, node_mask, cand_mask):
            return np.zeros((2, 1), np.float32)

    assert _one_line_error(probe, Wrong("onnx")).endswith("re-export it with `swarm export`")
    assert _one_line_error(probe, Wrong("torch")).endswith("retrain it, or re-save it with policy.checkpoint.save_checkpoint")


def test_a_net_of_another_input_width_exports_with_parity(tmp_path: Path) -> None:
    """The export's dummy batch and the parity check had 5 node features whatever the net's."""
    cfg = NetConfig(in_dim=7)
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "w7.pt", FollowerNet(cfg).eval(), cfg, default_feature_spec(), {})
    export_onnx(tmp_path / "w7.pt", tmp_path / "w7.onnx")
    assert parity(tmp_path / "w7.pt", tmp_path / "w7.onnx") < 1e-5
    assert load_policy(tmp_path / "w7.onnx").in_dim == 7


@pytest.mark.parametrize("name", ["default", "imitation", "no_transformer", "no_future_poses"])
def test_each_shipped_onnx_policy_is_the_export_of_the_checkpoint_beside_it(name: str) -> None:
    """The robots run the shipped .onnx files; the benchmarks' and the checkpoint README's
    figures come from the runs that wrote the .pt files: each pair must be one policy."""
    pt, onx = (REPO / "policy" / "checkpoints" / f"{name}{s}" for s in (".pt", ".onnx"))
    a, b = load_policy(pt), load_policy(onx)
    assert a.feature_spec == b.feature_spec and a.meta == b.meta  # type: ignore[attr-defined]
    assert parity(pt, onx) < 1e-4

"""PolicyDecider (torch and ONNX, shield, probabilities, feature-spec checks) and
swarm.deciders.resolve_decider."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from policy.checkpoint import default_feature_spec, save_checkpoint
from policy.decider import PolicyDecider
from policy.features import FEATURE_SPEC, build_features, feature_spec
from policy.network import FollowerNet, NetConfig
from policy.onnx_export import export_onnx
from swarm.deciders import decider_label, default_decider_spec, resolve_decider
from worldsim.baselines import Expert, Shield
from worldsim.config import CommConfig, EpisodeConfig, SensorConfig
from worldsim.decision import DecisionContext, Knowledge
from worldsim.errors import InputError
from worldsim.goals import Candidates, Frontiers
from worldsim.grid import FREE, UNKNOWN, distance_field
from worldsim.prediction import TeamView

pytestmark = pytest.mark.timeout(60)
CFG = NetConfig(hidden=16)


def _ctx(far: bool = False) -> DecisionContext:
    """Leader (10,10), robot 1 deciding from (12,12), robot 2 at (5,15); rho 12.
    Candidate 1 (10,30) splits the team, candidates 0 and 2 keep it connected.
    ``far``: robot 2 sits at (18,38), out of everyone's reach, so every candidate splits."""
    belief = np.full((20, 40), FREE, np.uint8)
    belief[:3] = UNKNOWN

    def stay(c: tuple[int, int]) -> np.ndarray:
        return np.repeat(np.array([c], np.int32), 40, axis=0)

    paths = (stay((10, 10)), np.array([(12, 12)], np.int32), stay((18, 38) if far else (5, 15)))
    pos = np.array([p[0] for p in paths], np.int32)
    kn = Knowledge(1, 0, 0, belief, TeamView(pos, paths, np.zeros(3, np.int32), np.ones(3, bool)))
    cfg = EpisodeConfig(n_robots=3, sensor=SensorConfig(range=3.0), comm=CommConfig(rho=12.0))
    dist = distance_field(belief == FREE, pos[1][None])
    cells = np.array([(4, 10), (10, 30), (16, 4)], np.int32)
    cands = Candidates(cells, dist[cells[:, 0], cells[:, 1]].astype(np.int32),
                       np.array([True, False, False]), np.array([5, 0, 0], np.int32))
    fr = Frontiers(np.zeros((0, 2), np.int32), np.zeros(0, np.int32), np.zeros((0, 2)),
                   np.zeros(belief.shape, bool))
    return DecisionContext(kn, cfg, dist, cands, fr, np.random.default_rng(0))


def _save(path: Path, spec: dict, seed: int = 0) -> Path:
    torch.manual_seed(seed)
    return save_checkpoint(path, FollowerNet(CFG).eval(), CFG, spec, {"test": True})


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("pol")
    pt = _save(d / "tiny.pt", FEATURE_SPEC)
    return {"pt": pt, "onnx": export_onnx(pt, d / "tiny.onnx"), "dir": d}


def test_scores_are_policy_logits_and_probs(files: dict[str, Path]) -> None:
    ctx = _ctx()
    dec = PolicyDecider(files["pt"])
    assert dec.name == "policy:tiny" and dec.future_poses is True
    s = dec.scores(ctx)
    f = build_features(ctx)
    torch.manual_seed(0)  # the network _save wrote, built again: not read back from the file
    net = FollowerNet(CFG).eval()
    with torch.no_grad():
        want = net(*(torch.from_numpy(f[k][None]) for k in ("x", "adj", "node_mask", "cand_mask")))[0].numpy()
    np.testing.assert_allclose(s, want, rtol=1e-5, atol=1e-6)
    assert s.dtype == np.float64 and s.shape == (3,)
    assert dec.last_probs.shape == (3,) and math.isclose(float(dec.last_probs.sum()), 1.0, rel_tol=1e-5)
    assert np.argmax(dec.last_probs) == np.argmax(s)


def test_torch_and_onnx_agree_on_a_real_decision(files: dict[str, Path]) -> None:
    ctx = _ctx()
    a = PolicyDecider(files["pt"]).scores(ctx)
    b = PolicyDecider(files["onnx"]).scores(ctx)
    np.testing.assert_allclose(a, b, atol=1e-4)


def test_shield_drops_splitting_candidates(files: dict[str, Path]) -> None:
    dec = PolicyDecider(files["onnx"], shield=True)
    assert dec.name == "policy:tiny:shield"
    s = dec.scores(_ctx())
    assert np.isfinite(s[[0, 2]]).all() and s[1] == -np.inf
    assert dec.last_probs.shape == (3,)  # the raw policy's probabilities, for display
    assert dec.kind == "onnx" and PolicyDecider(files["pt"]).kind == "torch"
    # when no candidate keeps the team, the shield falls back to the expert rule without
    # running the policy: no stale probabilities from the previous decision
    lonely = _ctx(far=True)
    s2 = dec.scores(lonely)
    assert dec.last_probs.size == 0 and np.isfinite(s2).all()


def test_feature_spec_mismatch_is_one_line(files: dict[str, Path]) -> None:
    d = files["dir"]
    bad = _save(d / "v99.pt", {**FEATURE_SPEC, "version": 99})
    with pytest.raises(InputError) as err:
        PolicyDecider(bad)
    assert "\n" not in str(err.value) and "features" in str(err.value)
    bad_r = _save(d / "rmax.pt", {**FEATURE_SPEC, "r_max": "rho*n"})
    with pytest.raises(InputError, match="r_max"):
        PolicyDecider(bad_r)
    # specs written before r_max existed still load; the ablation flag is honoured
    assert PolicyDecider(_save(d / "old.pt", default_feature_spec())).future_poses is True
    abl = PolicyDecider(_save(d / "abl.pt", feature_spec(False)))
    assert abl.future_poses is False and abl.scores(_ctx()).shape == (3,)


def test_resolve_decider(files: dict[str, Path]) -> None:
    assert isinstance(resolve_decider("expert"), Expert)
    sh = resolve_decider("shield:nearest")
    assert isinstance(sh, Shield) and sh.name == "shield:nearest"
    p = resolve_decider(str(files["pt"]))
    assert isinstance(p, PolicyDecider) and not p.shielded
    q = resolve_decider(f"shield:{files['onnx']}")
    assert isinstance(q, PolicyDecider) and q.shielded and q.backend.kind == "onnx"
    upper = files["dir"] / "UPPER.ONNX"
    upper.write_bytes(files["onnx"].read_bytes())
    assert resolve_decider(str(upper)).backend.kind == "onnx"  # the suffix's case does not matter
    default = resolve_decider("")  # the shipped default (or the best baseline without one)
    assert default.name == resolve_decider(default_decider_spec()).name
    for named in ("default", " default ", "shield:default"):  # by its name: the same, from any folder
        assert resolve_decider(named).name == default.name, named
    for bad in ("missing.pt", "MISSING.PT", "shield:missing.onnx", "nosuch", "dir/thing", "weights.bin", None):
        with pytest.raises(InputError) as err:
            resolve_decider(bad)
        assert str(err.value) and "\n" not in str(err.value), bad


def test_decider_label_is_the_resolved_deciders_name(files: dict[str, Path]) -> None:
    specs = ["", "  ", "greedy-conn", "nearest", "shield:nearest", "hungarian", "expert", "greedy",
             str(files["pt"]), f"shield:{files['pt']}", str(files["onnx"]), f"shield:{files['onnx']}",
             default_decider_spec(), "default", "shield:default"]
    for spec in specs:
        assert decider_label(spec) == resolve_decider(spec).name, spec
    with pytest.raises(InputError):
        decider_label("nosuch")


def test_default_is_the_shipped_policy_by_name_from_any_folder(tmp_path, monkeypatch) -> None:
    """``default`` spells out as the shipped policy's absolute path (so a robot or an eval
    run in another folder loads the same file); a near miss is refused with ``default`` among
    the names it lists."""
    from swarm.deciders import expand_spec

    monkeypatch.chdir(tmp_path)
    spec = expand_spec("default")
    assert spec == default_decider_spec() == expand_spec("shield:default") == expand_spec("")
    _, bare = spec.split(":", 1) if spec.startswith("shield:") else ("", spec)
    assert Path(bare).is_absolute() or "/" not in bare
    assert expand_spec(" greedy ") == "greedy" and expand_spec("shield:nearest") == "shield:nearest"
    import swarm.deciders as deciders

    monkeypatch.setattr(deciders, "default_decider_spec", lambda: "greedy-conn")  # a checkout without default.onnx
    assert expand_spec("shield:default") == "shield:greedy-conn" and expand_spec("default") == "greedy-conn"
    monkeypatch.undo()
    for near_miss in ("defaults", "shield:Default"):
        with pytest.raises(InputError, match="default \\(the shipped policy\\)"):
            resolve_decider(near_miss)


def test_policy_decider_runs_an_episode(files: dict[str, Path]) -> None:
    from worldsim.maps import make_map
    from worldsim.runner import run_episode

    cfg = EpisodeConfig(n_robots=3, max_ticks=60)
    res = run_episode(make_map("random", size=30, seed=2), cfg, PolicyDecider(files["onnx"], shield=True), seed=0)
    assert res.metrics.decisions > 3 and res.metrics.decider == "policy:tiny:shield"


@pytest.mark.parametrize("kind", ["onnx", "pt"])
def test_a_dropped_shielded_policy_is_freed_at_once(files: dict[str, Path], kind: str) -> None:
    """A shielded policy is freed as soon as the last reference to it goes, with its
    inference session: its shield's inner decider held it in a cycle, so every policy a
    robot swapped away from lived on until the cyclic collector ran (6 MB a `swarm policy
    set` of the shipped ONNX policy, 64 MB after ten)."""
    import gc
    import weakref

    dec = PolicyDecider(files[kind], shield=True)
    assert np.isfinite(dec.scores(_ctx())).any()  # the shield runs the policy through its inner decider
    gone = weakref.ref(dec)
    gc.disable()
    try:
        del dec
        assert gone() is None
    finally:
        gc.enable()

"""Policy features on a hand-computed decision, the no-future-poses ablation, dead robots,
collation, the expert's labels, and a slow loop-based twin on real decisions."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from decision_helpers import under_rule

from policy.features import (
    FEATURE_NAMES,
    FEATURE_SPEC,
    build_features,
    collate,
    feature_spec,
    goal_formations,
    polar,
)
from worldsim.baselines import expert_logits
from worldsim.config import CommConfig, EpisodeConfig, SensorConfig
from worldsim.decision import DecisionContext, Knowledge
from worldsim.goals import Candidates, Frontiers
from worldsim.grid import FREE, UNKNOWN, distance_field
from worldsim.prediction import TeamView

pytestmark = pytest.mark.timeout(60)

LEADER, ME, OTHER = (10, 10), (12, 12), (5, 15)
CANDS = [(4, 10), (10, 30), (16, 4)]
RHO, SENSOR = 12.0, 3.0
R_MAX = RHO * 2  # rho * (n - 1), n = 3


def _stay(cell: tuple[int, int], n: int = 40) -> np.ndarray:
    """A path that stays on ``cell`` for n ticks (no extrapolation within n ticks)."""
    return np.repeat(np.array([cell], np.int32), n, axis=0)


def hand_ctx(
    other_path: np.ndarray | None = None, alive: tuple[bool, ...] = (True, True, True)
) -> DecisionContext:
    """Robot 1 decides; the leader 0 sits at (10, 10), robot 2 at (5, 15) (or follows
    ``other_path``). The belief is free except rows 0-2 (unknown); rho 12, sensor range 3."""
    belief = np.full((20, 40), FREE, np.uint8)
    belief[:3] = UNKNOWN
    paths = (_stay(LEADER), np.array([ME], np.int32), _stay(OTHER) if other_path is None else other_path)
    pos = np.array([p[0] for p in paths], np.int32)
    view = TeamView(pos, paths, np.zeros(3, np.int32), np.array(alive, bool))
    kn = Knowledge(robot=1, leader=0, tick=0, belief=belief, view=view)
    cfg = EpisodeConfig(n_robots=3, sensor=SensorConfig(range=SENSOR), comm=CommConfig(rho=RHO))
    passable = belief == FREE
    dist = distance_field(passable, pos[1][None])
    cells = np.array(CANDS, np.int32)
    cands = Candidates(cells, dist[cells[:, 0], cells[:, 1]].astype(np.int32),
                       np.array([True, False, False]), np.array([5, 0, 0], np.int32))
    fr = Frontiers(np.zeros((0, 2), np.int32), np.zeros(0, np.int32), np.zeros((0, 2)),
                   np.zeros(belief.shape, bool))
    return DecisionContext(kn, cfg, dist, cands, fr, np.random.default_rng(0))


AREA = math.pi * SENSOR**2


def test_hand_computed_features() -> None:
    f = build_features(hand_ctx())
    x, adj = f["x"], f["adj"]
    assert x.shape == (3, 3, 5) and adj.shape == (3, 3, 3)
    assert {k: v.dtype for k, v in f.items()} == dict.fromkeys(f, np.float32)
    # r / r_max: leader 0; candidate k's own robot; the other at (5, 15), sqrt(50) away
    np.testing.assert_allclose(x[:, 0, 0], 0.0)
    np.testing.assert_allclose(x[:, 1, 0], np.array([6.0, 20.0, math.sqrt(72)]) / R_MAX, rtol=1e-6)
    np.testing.assert_allclose(x[:, 2, 0], math.sqrt(50) / R_MAX, rtol=1e-6)
    # angles (ccw from +col, row 0 on top): other at pi/4; me at pi/2, 0, 5pi/4
    # theta_min = pi/4, 0, pi/4  ->  (theta - theta_min) / 2pi
    np.testing.assert_allclose(x[:, 1, 1], [1 / 8, 0.0, 1 / 2], atol=1e-6)
    np.testing.assert_allclose(x[:, 2, 1], [0.0, 1 / 8, 0.0], atol=1e-6)
    np.testing.assert_allclose(x[:, 0, 1], 0.0)
    # E: unknown cells within 3 of (4, 10) = 1 (row 1) + 5 (row 2); of (5, 15) = 1 (row 2)
    np.testing.assert_allclose(x[:, 1, 2], np.array([6.0, 0.0, 0.0]) / AREA, rtol=1e-6)
    np.testing.assert_allclose(x[:, 2, 2], 1.0 / AREA, rtol=1e-6)
    np.testing.assert_allclose(x[:, 0, 2], 0.0)
    # flags
    np.testing.assert_array_equal(x[:, :, 3], [[0, 1, 0]] * 3)
    np.testing.assert_array_equal(x[:, :, 4], [[1, 0, 0]] * 3)
    # comm graphs (rho 12): all within range; me 20 from the leader and 15.8 from the other;
    # me 8.5 from the leader and 15.6 from the other
    full = [[0, 1, 1], [1, 0, 1], [1, 1, 0]]
    np.testing.assert_array_equal(adj[0], full)
    np.testing.assert_array_equal(adj[1], [[0, 0, 1], [0, 0, 0], [1, 0, 0]])
    np.testing.assert_array_equal(adj[2], [[0, 1, 1], [1, 0, 0], [1, 0, 0]])
    np.testing.assert_array_equal(f["node_mask"], np.ones((3, 3)))
    np.testing.assert_array_equal(f["cand_mask"], np.ones(3))


def test_expert_labels_on_hand_formations() -> None:
    ctx = hand_ctx()
    # reconnect = "walk" (the default): connected -> 0; candidate 1, (10, 30), is 18 steps
    # from the robot (8-connected, unit steps) and 15 steps from robot 2 at (5, 15), the
    # nearest member of the leader's component: 18 + (15 - 12)
    assert ctx.cfg.reconnect == "walk"
    np.testing.assert_allclose(expert_logits(ctx), [0.0, -(18 + 15 - RHO), 0.0], rtol=1e-12)
    # the paper's straight rule: candidate 1 needs to come within rho of robot 2 in a
    # straight line, sqrt(250) - 12 cells, whatever the way there
    np.testing.assert_allclose(expert_logits(under_rule(ctx, "straight")), [0.0, -(math.sqrt(250) - RHO), 0.0], rtol=1e-12)
    # robot 2 far in the corner (18, 38): on candidate 1 robot 1 reaches robot 2 (11.3 away)
    # but robot 2 is not in the leader's component, so only the leader (20 away, in a
    # straight line and walking) counts
    ctx2 = hand_ctx(other_path=_stay((18, 38)))
    assert ctx2.pred_adj[1, 1, 2] and not ctx2.pred_reach[1, 0, 1]
    np.testing.assert_allclose(expert_logits(ctx2), [0.0, -(18 + 20.0 - RHO), 0.0], rtol=1e-12)
    np.testing.assert_allclose(expert_logits(under_rule(ctx2, "straight")), [0.0, -(20.0 - RHO), 0.0], rtol=1e-12)



def _rotated(form: np.ndarray, angle: float) -> np.ndarray:
    """``form`` (K, N, 2) (row, col) turned by ``angle`` counter-clockwise (as the map is
    drawn, row 0 on top) about robot 0's cell."""
    rel = form - form[:, :1]
    x, y = rel[..., 1], -rel[..., 0]
    c, s = math.cos(angle), math.sin(angle)
    return np.stack([-(s * x + c * y), c * x - s * y], axis=-1) + form[:, :1]


def test_angles_are_invariant_only_to_rotations_that_keep_the_reference_robot() -> None:
    """(theta - theta_min) is measured from the robot of least angle: turning the formation
    about the leader keeps the features while that robot stays the one of least angle, and
    changes them once the turn carries another robot across theta = 0 (the module doc says
    so; it once claimed invariance to every rotation)."""
    alive = np.ones(3, bool)
    # the leader at (20, 20); robot 1 at angle 0.1, robot 2 at angle 3.0, both 10 cells away
    form = np.array([[[20.0, 20.0],
                      [20 - 10 * math.sin(0.1), 20 + 10 * math.cos(0.1)],
                      [20 - 10 * math.sin(3.0), 20 + 10 * math.cos(3.0)]]])
    r0, t0 = polar(form, 0, alive)
    np.testing.assert_allclose(t0[0] * 2 * math.pi, [0.0, 0.0, 2.9], atol=1e-9)
    for angle in (0.5, 2.0, 3.15):  # robot 2 stays below 2 pi: robot 1 stays the reference
        r, t = polar(_rotated(form, angle), 0, alive)
        np.testing.assert_allclose(r, r0, atol=1e-9)
        np.testing.assert_allclose(t, t0, atol=1e-9)
    r, t = polar(_rotated(form, 3.3), 0, alive)  # robot 2 crosses theta = 0 and becomes it
    np.testing.assert_allclose(r, r0, atol=1e-9)
    np.testing.assert_allclose(t[0] * 2 * math.pi, [0.0, 2 * math.pi - 2.9, 0.0], atol=1e-9)


def test_robots_on_one_ray_from_the_leader_get_the_same_angle_bit_for_bit_on_any_cpu() -> None:
    """Two robots on one ray from the leader (cells (dy, dx) and k (dy, dx) from it) have
    one angle: both relative angles are exactly 0. numpy's arctan2 on an AVX-512 CPU (its own
    SIMD code) gave 15 of these 26240 formations angles an ulp apart, so the angle feature
    was 0 on one host and 7e-17 on another for the same decision (one of the 2070 policy calls
    of 20 test-map episodes changed under NPY_DISABLE_CPU_FEATURES=X86_V4); the C library's
    atan2 gives none.
    (A host without AVX-512 passes this with either.)"""
    v = np.array([(dy, dx) for dy in range(-40, 41) for dx in range(-40, 41) if (dy, dx) != (0, 0)], np.float64)
    lead = np.full((len(v), 1, 2), 100.0)
    checked = 0
    for k in (2, 3, 4, 5):
        form = np.concatenate([lead, lead + v[:, None], lead + k * v[:, None]], axis=1)
        r, t = polar(form, 0, np.ones(3, bool))
        assert (r[:, 2] > r[:, 1]).all()
        apart = np.nonzero((t[:, 1:] != 0).any(axis=1))[0]
        assert len(apart) == 0, f"k={k}: {len(apart)} collinear formations got two angles, e.g. {v[apart[:3]].tolist()}"
        checked += len(form)
    assert checked == 4 * 6560


def test_no_future_poses_uses_goals() -> None:
    # robot 2 walks right from (5, 15) to its goal (5, 25) in 10 ticks
    walk = np.array([(5, 15 + t) for t in range(11)], np.int32)
    ctx = hand_ctx(other_path=walk)
    fut = build_features(ctx, future_poses=True)
    abl = build_features(ctx, future_poses=False)
    goals = goal_formations(ctx)
    np.testing.assert_array_equal(goals[:, 2], [[5, 25]] * 3)
    np.testing.assert_array_equal(goals[:, 1], CANDS)
    np.testing.assert_array_equal(goals[:, 0], [LEADER] * 3)
    # at its goal robot 2 is sqrt(5^2 + 15^2) from the leader, angle atan2(5, 15)
    np.testing.assert_allclose(abl["x"][:, 2, 0], math.sqrt(250) / R_MAX, rtol=1e-6)
    # forward prediction puts it elsewhere (along the walk) for the nearer candidates
    assert not np.allclose(fut["x"][:, 2, 0], abl["x"][:, 2, 0])
    # E at the goal: row 2 only, 1 cell
    np.testing.assert_allclose(abl["x"][:, 2, 2], 1.0 / AREA, rtol=1e-6)
    # adjacency recomputed on the goal formation (rho 12):
    # (4,10): leader 6 yes, other 15.03 no; other-leader 15.8 no
    np.testing.assert_array_equal(abl["adj"][0], [[0, 1, 0], [1, 0, 0], [0, 0, 0]])
    # (10,30): other sqrt(50) yes, leader 20 no
    np.testing.assert_array_equal(abl["adj"][1], [[0, 0, 0], [0, 0, 1], [0, 1, 0]])
    # (16,4): leader 8.5 yes
    np.testing.assert_array_equal(abl["adj"][2], [[0, 1, 0], [1, 0, 0], [0, 0, 0]])
    # candidate 2 (me at 5pi/4): theta_min = atan2(5, 15) from robot 2
    t2 = math.atan2(5, 15)
    np.testing.assert_allclose(abl["x"][2, 1, 1], (5 * math.pi / 4 - t2) / (2 * math.pi), rtol=1e-6)
    assert feature_spec(False)["future_poses"] is False and FEATURE_SPEC["future_poses"] is True


def test_dead_robot_is_masked() -> None:
    f = build_features(hand_ctx(alive=(True, True, False)))
    np.testing.assert_array_equal(f["node_mask"], [[1, 1, 0]] * 3)
    np.testing.assert_array_equal(f["x"][:, 2], 0.0)
    np.testing.assert_array_equal(f["adj"][:, 2, :], 0.0)
    np.testing.assert_array_equal(f["adj"][:, :, 2], 0.0)
    # theta_min now comes from robot 1 alone: its own angle feature is 0
    np.testing.assert_allclose(f["x"][:, 1, 1], 0.0)
    np.testing.assert_array_equal(f["adj"][0], [[0, 1, 0], [1, 0, 0], [0, 0, 0]])


def test_collate_pads() -> None:
    a = build_features(hand_ctx())
    b = {k: v[:2] for k, v in a.items()}  # K = 2
    b = {"x": np.pad(b["x"], ((0, 0), (0, 2), (0, 0))), "adj": np.pad(b["adj"], ((0, 0), (0, 2), (0, 2))),
         "node_mask": np.pad(b["node_mask"], ((0, 0), (0, 2))), "cand_mask": b["cand_mask"]}  # N = 5
    b["target"] = np.array([1.0, 2.0], np.float32)
    a["target"] = np.array([3.0, 4.0, 5.0], np.float32)
    out = collate([a, b])
    assert out["x"].shape == (2, 3, 5, 5) and out["adj"].shape == (2, 3, 5, 5)
    np.testing.assert_array_equal(out["cand_mask"], [[1, 1, 1], [1, 1, 0]])
    np.testing.assert_array_equal(out["node_mask"][0, :, 3:], 0.0)
    np.testing.assert_array_equal(out["x"][0, :, :3], a["x"])
    np.testing.assert_array_equal(out["target"], [[3, 4, 5], [1, 2, 0]])
    big = collate([a], pad_k=8, pad_n=6)
    assert big["x"].shape == (1, 8, 6, 5) and big["cand_mask"].sum() == 3
    with pytest.raises(ValueError, match="pad_k"):
        collate([a], pad_k=2)


def _reference(ctx: DecisionContext, future: bool) -> np.ndarray:
    """The features with plain loops (the slow twin of build_features)."""
    view = ctx.knowledge.view
    n, k = view.n, len(ctx.cands)
    rho = ctx.cfg.comm.rho
    rmax = rho * max(1, n - 1)
    out = np.zeros((k, n, 5))
    for c in range(k):
        if future:
            cells = [tuple(ctx.formations[c, j]) for j in range(n)]
        else:
            cells = [tuple(map(float, view.paths[j][-1])) for j in range(n)]
            cells[ctx.robot] = tuple(map(float, ctx.cands.cells[c]))
        lr, lc = cells[ctx.leader]
        angles = {}
        for j in range(n):
            dr, dc = cells[j][0] - lr, cells[j][1] - lc
            if j != ctx.leader and view.alive[j] and math.hypot(dr, dc) > 1e-9:
                angles[j] = math.atan2(-dr, dc) % (2 * math.pi)
        tmin = min(angles.values()) if angles else 0.0
        for j in range(n):
            if not view.alive[j]:
                continue
            dr, dc = cells[j][0] - lr, cells[j][1] - lc
            out[c, j, 0] = math.hypot(dr, dc) / rmax
            out[c, j, 1] = ((angles[j] - tmin) % (2 * math.pi)) / (2 * math.pi) if j in angles else 0.0
            r0, c0 = round(cells[j][0]), round(cells[j][1])
            h, w = ctx.knowledge.belief.shape
            r0, c0 = min(max(r0, 0), h - 1), min(max(c0, 0), w - 1)
            rs = int(ctx.cfg.sensor.range)
            gain = 0
            for yy in range(r0 - rs, r0 + rs + 1):
                for xx in range(c0 - rs, c0 + rs + 1):
                    inside = 0 <= yy < h and 0 <= xx < w
                    near = (yy - r0) ** 2 + (xx - c0) ** 2 <= ctx.cfg.sensor.range**2
                    if inside and near and ctx.knowledge.belief[yy, xx] == UNKNOWN:
                        gain += 1
            out[c, j, 2] = gain / ctx.cfg.sensor.area
            out[c, j, 3] = float(j == ctx.robot)
            out[c, j, 4] = float(j == ctx.leader)
    return out


def _reference_adj(ctx: DecisionContext, future: bool) -> np.ndarray:
    """The comm graph of every candidate's formation with plain loops (disk model): an edge
    between two living robots within rho (the twin of ``adj``, which is ``pred_adj``)."""
    view = ctx.knowledge.view
    n, k = view.n, len(ctx.cands)
    out = np.zeros((k, n, n), np.float32)
    for c in range(k):
        if future:
            cells = [tuple(map(float, ctx.formations[c, j])) for j in range(n)]
        else:
            cells = [tuple(map(float, view.paths[j][-1])) for j in range(n)]
            cells[ctx.robot] = tuple(map(float, ctx.cands.cells[c]))
        for i in range(n):
            for j in range(n):
                near = math.hypot(cells[i][0] - cells[j][0], cells[i][1] - cells[j][1]) <= ctx.cfg.comm.rho
                out[c, i, j] = float(i != j and view.alive[i] and view.alive[j] and near)
    return out


def _with_a_dead_robot(ctx: DecisionContext) -> DecisionContext | None:
    """The same decision with one teammate (neither the decider nor the leader) believed dead."""
    kn = ctx.knowledge
    others = [j for j in range(kn.view.n) if j not in (kn.robot, kn.leader)]
    if not others:
        return None
    alive = kn.view.alive.copy()
    alive[others[-1]] = False
    kn = dataclasses.replace(kn, view=dataclasses.replace(kn.view, alive=alive))
    return DecisionContext(kn, ctx.cfg, ctx.dist, ctx.cands, ctx.frontiers, ctx.rng)


def test_features_match_loop_reference_on_real_decisions() -> None:
    """Decisions of teams of 3, 4 and 6 at several ticks, each also with a teammate dead."""
    from worldsim.baselines import Expert
    from worldsim.maps import make_map
    from worldsim.runner import run_episode

    checked = {"alive": 0, "dead": 0}
    for n, seed in ((3, 1), (4, 2), (6, 3)):
        grabbed: list[DecisionContext] = []

        class Grab:
            name = "grab"

            def scores(self, ctx: DecisionContext, grabbed=grabbed) -> np.ndarray:
                if ctx.knowledge.tick > 0 and len(ctx.cands) > 1 and len(grabbed) < 4 and ctx.rng.random() < 0.5:
                    grabbed.append(ctx)
                return Expert().scores(ctx)

        cfg = EpisodeConfig(n_robots=n, max_ticks=150, sensor=SensorConfig(range=6.0))
        run_episode(make_map("random", size=40, seed=seed), cfg, Grab(), seed=seed)
        assert len(grabbed) == 4, n
        assert len({c.knowledge.tick for c in grabbed}) > 1  # not all at one tick
        for ctx in grabbed:
            for which, c in (("alive", ctx), ("dead", _with_a_dead_robot(ctx))):
                if c is None:
                    continue
                for future in (True, False):
                    got = build_features(c, future_poses=future)
                    np.testing.assert_allclose(got["x"], _reference(c, future), atol=1e-5)
                    np.testing.assert_array_equal(got["adj"], _reference_adj(c, future))
                checked[which] += 1
                if which == "dead":  # the dead teammate changes the features (its row at least)
                    assert not np.allclose(build_features(c)["x"], build_features(ctx)["x"])
                assert build_features(c)["x"].shape[-1] == len(FEATURE_NAMES)
    assert checked == {"alive": 12, "dead": 12}


def test_feature_names_match_the_network_and_no_torch_import() -> None:
    import subprocess
    import sys

    from policy import network

    assert FEATURE_NAMES == network.FEATURE_NAMES
    assert FEATURE_SPEC["features"] == list(network.FEATURE_NAMES)
    # a robot running an ONNX policy builds features and decides without torch
    code = "import sys, policy.decider, policy.features, policy.imitation; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "False", out

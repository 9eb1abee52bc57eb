"""Multi-process runtime tests: a world node and robot processes over Zenoh on loopback.

Every process is started by the test and ended by PID (see runtime_helpers.Procs)."""

from __future__ import annotations

import dataclasses
import re
import time

import numpy as np
import pytest
from runtime_helpers import Procs, endpoint, read_json

from worldsim.baselines import make_decider
from worldsim.config import EpisodeConfig
from worldsim.maps import make_map
from worldsim.runner import run_episode

pytestmark = [pytest.mark.slow, pytest.mark.timeout(120)]

SMALL = ["--map", "random", "--size", "40", "--seed", "2", "--robots", "3", "--max-ticks", "400", "--decider", "greedy-conn"]


def _team(procs: Procs, run: str, ep: str, n: int, world_args: list[str], robot_args: dict[int, list[str]] | None = None):
    procs.start("world", "world", *world_args, "--run", run, "--listen", ep, "--ready-timeout", "60")
    for i in range(n):
        procs.start(f"robot{i}", "robot", "--id", str(i), "--run", run, "--connect", ep, *(robot_args or {}).get(i, []))


# the second case: a short comm range where the paced leader is held LEADER_REPLAN ticks
# and re-decides (the held count travels in DecideReq)
PACED = ["--map", "random", "--size", "40", "--seed", "5", "--robots", "3", "--max-ticks", "400", "--rho", "8",
         "--sensor-range", "4", "--pacing", "all", "--reconnect", "straight", "--decider", "greedy-conn"]


# the third: reconnect = "walk" on a small maze where the team splits, so followers decide on
# a rendezvous with a leader they have not heard (TeamView.heard travels as their memory)
WALK = ["--map", "maze", "--size", "40", "--seed", "4", "--robots", "3", "--max-ticks", "400", "--rho", "8",
        "--pacing", "all", "--reconnect", "walk", "--decider", "greedy-conn"]


class _CountUnheardRendezvous:
    """greedy-conn, counting the decisions that walked back to a leader not heard that tick."""

    name = "greedy-conn"

    def __init__(self) -> None:
        self.inner, self.count = make_decider("greedy-conn"), 0

    def scores(self, ctx):
        s = self.inner.scores(ctx)
        self.count += int(ctx.knowledge.view.age[ctx.leader] > 0 and "reconnect_walk" in ctx.__dict__)
        return s


@pytest.mark.parametrize(
    ("args", "seed", "extra"),
    [
        pytest.param(SMALL, 2, {}, id="small"),
        pytest.param(PACED, 5, {"rho": 8.0, "sensor": 4.0, "reconnect": "straight"}, id="leader-replans"),
        pytest.param(WALK, 4, {"rho": 8.0, "map": "maze", "reconnect": "walk"}, id="walk-rendezvous"),
    ],
)
def test_lockstep_run_matches_in_process_tick_by_tick(tmp_path, args, seed, extra):
    from worldsim.config import CommConfig, SensorConfig

    out, traj = tmp_path / "m.json", tmp_path / "t.npz"
    with Procs(tmp_path) as procs:
        _team(procs, "lock1", endpoint(), 3, [*args, "--json", str(out), "--trajectory", str(traj)])
        assert procs.wait("world", 90) == 0, procs.log("world")
        for i in range(3):
            assert procs.wait(f"robot{i}", 10) == 0, procs.log(f"robot{i}")
    dist = read_json(out)
    assert 0 < dist["episode_loop_cpu_s"] <= dist["episode_cpu_s"]
    got = np.load(traj)
    grid = make_map(extra.get("map", "random"), seed=seed, size=40)
    cfg = EpisodeConfig(n_robots=3, max_ticks=400)
    if extra:
        cfg = EpisodeConfig(n_robots=3, max_ticks=400, pacing="all", comm=CommConfig(rho=extra["rho"]),
                            sensor=SensorConfig(range=extra.get("sensor", 10.0)),
                            reconnect=extra["reconnect"])
    replans: list[str] = []
    decider = _CountUnheardRendezvous()
    ref = run_episode(grid, cfg, decider, seed=seed, record=True,
                      on_decision=lambda s, d: replans.append(d.reason) if d.robot == 0 and s.held[0] > 0 else None)
    if "sensor" in extra:
        assert "team cannot follow" in replans, "the case must make the paced leader re-decide"
    if extra.get("reconnect") == "walk":
        assert decider.count > 0 and ref.metrics.comm_ratio < 1, "the case must walk back to an unheard leader"
    want = ref.trajectory.as_arrays()
    ticks = len(want["pos"])
    assert ticks > 30, "the episode must be long enough to compare"
    assert got["pos"].shape == want["pos"].shape
    for t in range(ticks):  # tick by tick, so a failure names the first differing tick
        assert (got["pos"][t] == want["pos"][t]).all(), f"positions differ at tick {t}"
    assert (got["decisions"] == want["decisions"]).all()
    assert (got["connected"] == want["connected"]).all()
    m, r = dist["metrics"], ref.metrics
    for key in ("ticks", "decisions", "comm_ratio", "coverage", "max_distance", "disconnections", "done_reason"):
        assert m[key] == getattr(r, key), key
    assert dist["counters"]["digest_mismatch"] == 0
    assert dist["counters"]["dropped_malformed"] == 0
    assert dist["config"]["runtime"]["mode"] == "lockstep" and dist["config"]["runtime"]["loss"] == 0.0
    assert dist["config"]["deciders"] == {"1": "greedy-conn", "2": "greedy-conn"}  # every follower's
    # the settings a rerun needs, as swarm sim's JSON holds them
    assert (dist["config"]["map"], dist["config"]["size"], dist["config"]["seed"]) == (extra.get("map", "random"), 40,
                                                                                       seed)
    assert dist["config"]["episode"] == dataclasses.asdict(cfg)
    # robots leaving after the end are not losses
    assert dist["lost"] == [] and dist["lost_wall"] == []
    assert "liveliness token is gone" not in procs.log("world")
    # the episode's time (teardown excluded) and what of it the world spent waiting on the team
    waited = dist["waited_s"]
    assert set(waited) == {"states", "decisions"}
    assert waited["decisions"] > 0 and waited["states"] >= 0
    assert waited["states"] + waited["decisions"] < m["wall_s"]


def test_a_lossy_lockstep_run_is_the_same_every_time(tmp_path):
    """README: a lockstep run with a lossy, delayed and capped radio is deterministic for its
    seed (the medium draws its losses from it): two runs give the same trajectory, metrics
    and medium counts, and the radio did lose, cap and delay."""
    radio = ["--loss", "0.3", "--latency-ticks", "2", "--bitrate", "400"]
    runs = []
    for k in range(2):
        out, traj = tmp_path / f"m{k}.json", tmp_path / f"t{k}.npz"
        with Procs(tmp_path) as procs:
            _team(procs, f"lossy{k}", endpoint(), 3, [*SMALL, "--size", "30", *radio, "--json", str(out),
                                                      "--trajectory", str(traj)])
            assert procs.wait("world", 90) == 0, procs.log("world")
            for i in range(3):
                assert procs.wait(f"robot{i}", 10) == 0, procs.log(f"robot{i}")
        d = read_json(out)
        d["metrics"].pop("wall_s")
        runs.append((d["metrics"], d["medium"], d["deadlock_moves"], d["counters"]["digest_mismatch"],
                     {k: v.tolist() for k, v in np.load(traj).items()}))
    assert runs[0] == runs[1]
    medium = runs[0][1]
    assert medium["dropped_loss"] > 0 and medium["dropped_bitrate"] > 0 and medium["in_flight"] > 0, medium


# --- the radio medium enforces the comm graph ----------------------------------------------

FAKE = str(__import__("pathlib").Path(__file__).with_name("fake_robot.py"))


def _open_map(tmp_path, wall: tuple[slice, slice] | None = None):
    g = np.zeros((30, 70), bool)
    g[0, :] = g[-1, :] = g[:, 0] = g[:, -1] = True
    if wall is not None:
        g[wall] = True
    p = tmp_path / "open.npy"
    np.save(p, g)
    return p


def _scripted_run(tmp_path, scripts: dict[int, list], ticks: int, rho: float = 10.0,
                  wall: tuple[slice, slice] | None = None, world_args: tuple[str, ...] = ()):
    import json
    import subprocess
    import sys

    from worldsim.comm import adjacency, hops
    from worldsim.config import CommConfig

    mp = _open_map(tmp_path, wall)
    ep = endpoint()
    traj = tmp_path / "t.npz"
    n = len(scripts)
    with Procs(tmp_path) as procs:
        procs.start("world", "world", "--map", str(mp), "--robots", str(n), "--rho", str(rho), "--pacing", "off",
                    "--max-ticks", str(ticks), "--run", "medium", "--listen", ep, "--trajectory", str(traj),
                    *world_args)
        fakes = []
        for i, script in scripts.items():
            fakes.append(subprocess.Popen([sys.executable, FAKE, "--id", str(i), "--run", "medium", "--connect", ep,
                                           "--script", json.dumps(script), "--out", str(tmp_path / f"rx{i}.jsonl")],
                                          stdin=subprocess.DEVNULL, start_new_session=True))
        try:
            assert procs.wait("world", 90) == 0, procs.log("world")
            for f in fakes:
                assert f.wait(timeout=15) == 0
        finally:
            for f in fakes:
                if f.poll() is None:
                    f.kill()
                    f.wait(timeout=5)
    pos = np.load(traj)["pos"]
    heard = {i: [json.loads(x) for x in (tmp_path / f"rx{i}.jsonl").read_text().splitlines()] for i in scripts}
    comm = CommConfig(rho=rho, model="los" if "los" in world_args else "disk")
    occupied = np.load(_open_map(tmp_path, wall))
    expect = [hops(adjacency(p, comm, occupied)) for p in pos]
    return pos, heard, expect


def _check_medium(pos, heard, expect, latency_ticks: int = 0):
    """Every state datagram sent at tick t reached exactly the robots in the sender's
    component at t, with the graph distance as hop count (multi-hop counts), routed
    ``latency_ticks`` per hop later."""
    n = len(heard)
    # the last ticks are left out: a scripted robot may exit on "done" before it logs them
    for t in range(len(pos) - 3 - (n - 1) * latency_ticks):  # n - 1: the most hops a copy can take
        for j in range(n):
            got = {(d["src"], d["hops"]) for d in heard[j] if d["kind"] == "state" and d["sent"] == t}
            want = {(i, int(expect[t][i, j])) for i in range(n) if i != j and expect[t][i, j] > 0}
            assert got == want, f"tick {t}: robot {j} heard {sorted(got)}, its component is {sorted(want)}"
    late = [d for h in heard.values() for d in h if d["kind"] == "state" and d["tick"] != d["sent"] + latency_ticks * d["hops"]]
    assert not late, f"not routed {latency_ticks} ticks per hop after it was sent: {late[:3]}"


def test_chain_a_hears_c_through_b_and_not_once_b_leaves(tmp_path):
    # A stays; B sits 8 cells east of A; C 16 cells east (in range of B only); then B leaves.
    scripts = {0: [[14, 34, 300]], 1: [[14, 42, 40], [2, 42, 300]], 2: [[14, 50, 300]]}
    pos, heard, expect = _scripted_run(tmp_path, scripts, ticks=90)
    _check_medium(pos, heard, expect)
    a_from_c = [d for d in heard[0] if d["src"] == 2 and d["kind"] == "state"]
    two_hop = [d["sent"] for d in a_from_c if d["hops"] == 2]
    assert len(two_hop) >= 10, "A must hear C through B (2 hops) while the chain stands"
    last = max(d["sent"] for d in a_from_c)
    b_gone = next(t for t in range(len(pos)) if t > 20 and expect[t][0, 1] < 0)
    assert last < b_gone <= len(pos) - 10, "A stops hearing C once B has moved away"


def test_a_wall_cuts_the_line_of_sight_and_a_robot_above_it_relays(tmp_path):
    """Line of sight with a 2-tick-per-hop radio: robots 0 and 1 stand within range on either
    side of a wall, robot 2 above it sees both, so 0 hears 1 through 2 (2 hops, 4 ticks later).
    Robots 1 and 2 decide every 5 ticks once there (a scripted robot's last plan), so what the
    medium routed to robot 0 rides on its observation batches of those ticks."""
    scripts = {0: [[14, 34, 300]], 1: [[2, 36, 0], [2, 48, 0], [14, 50, 0]], 2: [[2, 36, 0], [2, 42, 0]]}
    pos, heard, expect = _scripted_run(tmp_path, scripts, ticks=120, rho=20.0, wall=(slice(5, 28), slice(41, 44)),
                                       world_args=("--comm-model", "los", "--latency-ticks", "2"))
    _check_medium(pos, heard, expect, latency_ticks=2)
    assert np.abs(pos[-1][0] - pos[-1][1]).max() < 20, "0 and 1 end within range of each other"
    assert expect[-1][0, 1] == 2, "the wall cuts 0 from 1: they hear each other through 2"
    assert len([d for d in heard[0] if d["src"] == 1 and d["hops"] == 2]) >= 10


def test_out_of_range_probe_hears_nothing_then_hears_within_one_tick(tmp_path):
    # robots 0 and 1 stay; the probe (2) walks far east, waits, then walks back
    scripts = {0: [[14, 34, 300]], 1: [[14, 34, 300]], 2: [[14, 66, 25], [14, 36, 300]]}
    pos, heard, expect = _scripted_run(tmp_path, scripts, ticks=110)
    _check_medium(pos, heard, expect)
    out = [t for t in range(len(pos)) if expect[t][2, 0] < 0]
    assert len(out) >= 20, "the probe must spend a while out of range"
    back = next(t for t in range(out[-1], len(pos)) if expect[t][2, 0] > 0)
    from_team = [d for d in heard[2] if d["src"] in (0, 1) and d["kind"] == "state"]
    assert not [d for d in from_team if out[0] <= d["sent"] <= out[-1]], "nothing heard while out of range"
    assert any(d["sent"] == back and d["tick"] == back for d in from_team), "heard on the first tick in range"


# --- liveliness and multi-host -------------------------------------------------------------


def test_a_whole_belief_holds_what_the_robot_heard_in_the_ticks_before_it(tmp_path, capsys):
    """Line of sight, no pacing: the team splits and joins often. Robot 2 heard robot 0 at one
    tick and came into robot 1's reach two ticks later; in process robot 1 then knows robot
    0's cells, and in lockstep robot 2's whole belief went out before robot 0's datagram had
    reached it (both within one batch of observations): 254 ticks and 115 decisions in
    process, 226 and 78 distributed, and the engine's digest differed. Now the robot hears
    what the batch carries before its observations, which keeps this case right, and waits
    for what was routed to it before a whole belief goes out (swarm.protocol, step 2), which
    this case does not need: tests/test_runtime_timing.py has one that does."""
    from swarm.cli import main as cli_main

    args = ["--map", "office", "--size", "40", "--robots", "5", "--seed", "5", "--rho", "11", "--sensor-range", "8",
            "--max-ticks", "500", "--decider", "greedy-conn", "--pacing", "off", "--comm-model", "los"]
    ref, out = tmp_path / "sim.json", tmp_path / "m.json"
    assert cli_main(["sim", *args, "--json", str(ref)]) == 0
    capsys.readouterr()
    with Procs(tmp_path) as procs:
        _team(procs, "joins", endpoint(), 5, [*args, "--json", str(out)])
        assert procs.wait("world", 120) == 0, procs.log("world")
        for i in range(5):
            assert procs.wait(f"robot{i}", 10) == 0, procs.log(f"robot{i}")
    want, got = read_json(ref)["metrics"], read_json(out)
    assert want["comm_ratio"] < 1 and want["disconnections"] > 3, "the case must split and join the team"
    for key in ("ticks", "decisions", "comm_ratio", "coverage", "disconnections", "done_reason"):
        assert got["metrics"][key] == want[key], key
    assert got["counters"]["digest_mismatch"] == 0


def test_killed_follower_is_noticed_by_liveliness_and_the_episode_completes(tmp_path):
    """The world notices by the robot's liveliness token, not by its reply timeout (30 s),
    and goes on without it. How soon (the target is 2 s) is bench/bench_liveliness.py's."""
    import json
    import time

    out = tmp_path / "m.json"
    ep = endpoint()
    with Procs(tmp_path) as procs:
        _team(procs, "live1", ep, 4, ["--map", "std", "--seed", "1", "--robots", "4", "--decider", "greedy-conn",
                                        "--json", str(out), "--log-level", "INFO"],
              {i: ["--log-level", "INFO"] for i in range(3)})
        # wait until the episode runs (robot 3 has logged some ticks via the world's metrics)
        procs.wait_for_log("world", "the episode starts", 30)
        time.sleep(0.5)
        t_kill = time.time()
        procs.kill("robot3")
        assert procs.wait("world", 90) == 0, procs.log("world")
        for i in range(3):  # the peers heard it from the world, in their next observation
            assert re.search(rf"robot {i}: robot 3 lost at tick \d+ ", procs.log(f"robot{i}")), procs.log(f"robot{i}")
        for i in range(3):  # what the runtime bench reads: the CPU of the process and of its loop's thread
            assert procs.wait(f"robot{i}", 10) == 0, procs.log(f"robot{i}")
            m = re.search(r"([0-9.]+) s CPU from ready to the end \(([0-9.]+) s in its event loop's thread\)",
                          procs.log(f"robot{i}"))
            assert m and 0 < float(m.group(2)) <= float(m.group(1)), procs.log(f"robot{i}")
    d = json.loads(out.read_text())
    assert [x["robot"] for x in d["lost"]] == [3]
    lost_line = next(x for x in d["events"] if x["text"] == "robot 3 lost")
    assert lost_line["tick"] > 0
    noticed = d["lost_wall"][0] - t_kill
    print(f"robot 3 SIGKILLed: the world noticed after {noticed:.3f} s")
    assert 0 <= noticed < 10.0, f"noticed after {noticed:.2f} s"
    assert d["metrics"]["done_reason"] in ("explored", "no reachable frontier")
    assert d["metrics"]["coverage"] >= 0.9


def test_multi_host_layout_through_a_separate_router(tmp_path):
    out = tmp_path / "m.json"
    ep = endpoint()
    with Procs(tmp_path) as procs:
        procs.start("router", "router", "--listen", ep)
        procs.start("world", "world", *SMALL, "--run", "mh1", "--connect", ep, "--json", str(out),
                    "--ready-timeout", "60")
        deadline = time.monotonic() + 60
        while "joined the router" not in procs.log("world") and time.monotonic() < deadline:
            time.sleep(0.05)
        # a second world node for the run is refused: it would take the robots over (and the first
        # would lose them all)
        procs.start("world2", "world", *SMALL, "--run", "mh1", "--connect", ep, "--ready-timeout", "60")
        assert procs.wait("world2", 30) == 2
        assert procs.log("world2").strip().splitlines() == [
            f"swarm world: error: a world node of run 'mh1' is already running at {ep} (its liveliness token "
            "swarm/mh1/world/alive is alive); stop it first, or start this one with another --run"]
        for i in range(3):
            procs.start(f"robot{i}", "robot", "--id", str(i), "--run", "mh1", "--connect", ep)
        assert procs.wait("world", 90) == 0, procs.log("world")
        for i in range(3):
            assert procs.wait(f"robot{i}", 10) == 0, procs.log(f"robot{i}")
        assert f"swarm world: run mh1, 3 robots, lockstep: joined the router at {ep}; waiting" in procs.log("world")
    d = read_json(out)
    grid = make_map("random", seed=2, size=40)
    ref = run_episode(grid, EpisodeConfig(n_robots=3, max_ticks=400), make_decider("greedy-conn"), seed=2)
    assert d["metrics"]["ticks"] == ref.metrics.ticks
    assert d["metrics"]["decisions"] == ref.metrics.decisions


@pytest.mark.timeout(120)
def test_a_second_process_for_a_live_robot_is_refused_and_the_run_is_unchanged(tmp_path):
    import time

    out = tmp_path / "m.json"
    ep = endpoint()
    with Procs(tmp_path) as procs:
        procs.start("world", "world", *SMALL, "--run", "twin1", "--listen", ep, "--json", str(out),
                    "--ready-timeout", "60", "--log-level", "INFO")
        for i in (0, 1):  # robot 2 comes later: the world waits for it, the run is not started yet
            procs.start(f"robot{i}", "robot", "--id", str(i), "--run", "twin1", "--connect", ep, "--log-level", "INFO")
        deadline = time.monotonic() + 60
        while "ready at" not in procs.log("robot1") and time.monotonic() < deadline:
            time.sleep(0.05)
        assert "ready at" in procs.log("robot1"), procs.log("robot1")
        procs.start("twin", "robot", "--id", "1", "--run", "twin1", "--connect", ep, "--policy", "nearest")
        assert procs.wait("twin", 30) == 2
        err = procs.log("twin").strip().splitlines()
        assert err == ["swarm robot: error: robot 1 is already running in run 'twin1' (its liveliness token "
                       "swarm/twin1/robot/1/alive is alive); stop that process first, or start another --id"], err
        procs.start("robot2", "robot", "--id", "2", "--run", "twin1", "--connect", ep)
        assert procs.wait("world", 90) == 0, procs.log("world")
    d = read_json(out)
    grid = make_map("random", seed=2, size=40)
    ref = run_episode(grid, EpisodeConfig(n_robots=3, max_ticks=400), make_decider("greedy-conn"), seed=2)
    assert (d["metrics"]["ticks"], d["metrics"]["decisions"]) == (ref.metrics.ticks, ref.metrics.decisions)
    assert d["counters"]["digest_mismatch"] == 0


# --- per-robot policies, status, live swap -------------------------------------------------


def _tiny_policies(tmp_path):
    import torch

    from policy.checkpoint import save_checkpoint
    from policy.features import feature_spec
    from policy.network import FollowerNet, NetConfig
    from policy.onnx_export import export_onnx

    torch.manual_seed(0)
    cfg = NetConfig(hidden=16, heads=2, tf_layers=1)
    pt = tmp_path / "a.pt"
    save_checkpoint(pt, FollowerNet(cfg).eval(), cfg, feature_spec(True), {"note": "random init, for tests"})
    torch.manual_seed(1)
    pt2 = tmp_path / "b.pt"
    save_checkpoint(pt2, FollowerNet(cfg).eval(), cfg, feature_spec(True), {"note": "random init, for tests"})
    onnx = tmp_path / "b.onnx"
    export_onnx(pt2, onnx)
    return pt, onnx


def _swarm(capsys, *argv: str) -> tuple[int, str, str]:
    """A ``swarm`` client command run in this process: a process per command took seconds of
    start-up on a loaded host, and the realtime episode (at its rate, whatever the host's
    speed) ran on to its end meanwhile."""
    from swarm import cli

    capsys.readouterr()
    rc = cli.main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def _status(capsys, run, ep):
    import json

    rc, out, err = _swarm(capsys, "status", "--run", run, "--connect", ep, "--json", "--timeout", "3")
    assert rc == 0, err
    return {s["robot"]: s for s in json.loads(out)["robots"]}


@pytest.mark.timeout(180)
def test_two_robots_with_different_checkpoints_status_and_live_swap(tmp_path, capsys):
    import time

    pt, onnx = _tiny_policies(tmp_path)
    ep = endpoint()
    run = "pol1"
    out = tmp_path / "m.json"
    with Procs(tmp_path) as procs:
        # 20 Hz and no tick cap to speak of: the std map takes 3 robots about 560 ticks (28 s),
        # longer than the commands below on a loaded host; the test interrupts the world itself
        procs.start("world", "world", "--map", "std", "--seed", "0", "--robots", "3", "--mode", "realtime", "--rate", "20",
                    "--max-ticks", "4000", "--run", run, "--listen", ep, "--json", str(out), "--ready-timeout", "60")
        procs.start("robot0", "robot", "--id", "0", "--run", run, "--connect", ep)
        procs.start("robot1", "robot", "--id", "1", "--run", run, "--connect", ep, "--policy", str(pt))
        procs.start("robot2", "robot", "--id", "2", "--run", run, "--connect", ep, "--policy", str(onnx))
        deadline = time.monotonic() + 60
        st = {}
        while time.monotonic() < deadline:
            try:
                st = _status(capsys, run, ep)
            except AssertionError:
                st = {}
            if len(st) == 3 and min(s["tick"] for s in st.values()) >= 5:
                break
            time.sleep(0.5)
        assert sorted(st) == [0, 1, 2], st
        assert st[1]["policy_kind"] == "torch" and st[1]["policy_path"] == str(pt)
        assert st[2]["policy_kind"] == "onnx" and st[2]["policy_path"] == str(onnx)
        assert st[0]["policy_kind"] == "leader" and st[0]["policy_path"] == ""  # the leader runs no policy
        assert st[1]["counters"]["decisions"] >= 1 and st[2]["counters"]["decisions"] >= 1
        # where each robot is (a free cell of the map) and where the deciders go
        occupied = make_map("std", seed=0).occupied
        for s in st.values():
            assert s["pose"] is not None and not occupied[tuple(s["pose"])] and s["path_left"] >= 0, s
        assert st[1]["goal"] is not None and st[2]["goal"] is not None
        # swap robot 1 to the ONNX file without restarting it
        rc, said, err = _swarm(capsys, "policy", "set", "--robot", "1", str(onnx), "--run", run, "--connect", ep)
        assert rc == 0, said + err
        pid_before = procs.procs["robot1"].pid
        before = st[1]["counters"]["decisions"]
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            st = _status(capsys, run, ep)
            if st[1]["policy_kind"] == "onnx" and st[1]["counters"]["decisions"] > before:
                break
            time.sleep(0.5)
        assert st[1]["policy_kind"] == "onnx" and st[1]["policy_path"].endswith("b.onnx")
        assert st[1]["counters"]["decisions"] > before, "the swapped robot keeps deciding"
        assert procs.procs["robot1"].pid == pid_before and procs.procs["robot1"].poll() is None
        procs.kill("world", 2)  # SIGINT: partial metrics are written
        assert procs.wait("world", 20) == 130
        log = procs.log("world")
        assert f"swarm world: run {run}, 3 robots, realtime: listening on {ep}; waiting for the robots" in log, log
        assert "swarm world: interrupted" in log and "Traceback" not in log, log
    d = read_json(out)
    assert d["partial"] is True and d["metrics"]["ticks"] > 0
    # the world's config names no policy: the metrics name what the robots decided with
    assert d["metrics"]["decider"] == "policy:a+policy:b"


@pytest.mark.timeout(120)
def test_a_goto_that_replaces_another_says_so_and_the_world_says_when_the_leader_is_done(tmp_path, capsys):
    """An operator who sends a second goto before the leader got to the first is told that the
    first is dropped (it was answered "taken" as the first one was, and the leader never went
    there), and the world says when the leader is done with a goal: there, or as near to it as
    it can get (only the leader's next goal in `swarm status` told, at a DEBUG event's level)."""
    ep, run = endpoint(), "goto-done"
    grid = np.zeros((30, 50), np.uint8)
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = 1
    grid[4:12, 34:46] = 1
    grid[5:11, 35:45] = 0  # a closed room: rows 5-10, columns 35-44, no way in
    np.save(tmp_path / "room.npy", grid)
    reach = make_map(str(tmp_path / "room.npy")).reachable()
    assert not reach[7, 40] and reach[25, 3] and reach[12, 40]
    # a short lidar: the map is not explored before the leader has been to both goals
    (tmp_path / "short_lidar.toml").write_text("[episode.sensor]\nrange = 3.0\n")
    with Procs(tmp_path) as procs:
        procs.start("world", "world", "--config", str(tmp_path / "short_lidar.toml"), "--map", str(tmp_path / "room.npy"),
                    "--robots", "2", "--pacing", "off", "--mode", "realtime", "--rate", "10", "--max-ticks", "3000",
                    "--decider", "greedy-conn", "--run", run, "--listen", ep, "--log-level", "INFO")
        for i in range(2):
            procs.start(f"robot{i}", "robot", "--id", str(i), "--run", run, "--connect", ep)
        procs.wait_for_log("world", "the episode starts", 60)

        def goto(x: int, y: int) -> str:
            rc, said, err = _swarm(capsys, "leader", "goto", str(x), str(y), "--run", run, "--connect", ep)
            assert rc == 0, said + err
            return said

        said = goto(40, 7)  # inside the closed room
        assert "no free path leads there" in said and "replaces" not in said, said
        said = goto(3, 25)  # at once: the leader is 19 moves (about 2 s) from the room's side at best
        assert "it replaces the goto x=40 y=7, which the leader had not reached" in said, said
        procs.wait_for_log("world", "leader reached goto x=3 y=25 at tick", 60)
        said = goto(40, 7)
        assert "replaces" not in said, said  # the last one was reached: nothing is dropped
        # the room's walls keep it outside: on a free cell by them (row 3, above, is the nearest)
        procs.wait_for_log("world", "as near to goto x=40 y=7 as it can get at tick", 60)
        line = next(ln for ln in procs.log("world").splitlines() if "as near to goto x=40 y=7" in ln)
        stop = re.search(r"leader stopped at x=(\d+) y=(\d+),", line)
        assert stop is not None, line
        x, y = int(stop[1]), int(stop[2])
        assert reach[y, x] and max(abs(y - 7), abs(x - 40)) <= 6, line


def test_leader_goto_steers_the_leader(tmp_path, capsys):
    import time

    ep, run = endpoint(), "goto1"
    out, traj = tmp_path / "m.json", tmp_path / "t.npz"
    # a short lidar: the team takes about 460 ticks (23 s) to explore the map, not 175, so the
    # episode cannot end before the leader has been to both goals on a loaded host
    (tmp_path / "short_lidar.toml").write_text("[episode.sensor]\nrange = 5.0\n")
    with Procs(tmp_path) as procs:
        procs.start("world", "world", "--config", str(tmp_path / "short_lidar.toml"),
                    "--map", "random", "--size", "60", "--seed", "4", "--robots", "2",
                    "--mode", "realtime", "--rate", "20", "--max-ticks", "2000", "--decider", "greedy-conn",
                    "--run", run, "--listen", ep, "--json", str(out), "--trajectory", str(traj), "--log-level", "INFO")
        for i in range(2):
            procs.start(f"robot{i}", "robot", "--id", str(i), "--run", run, "--connect", ep)
        from worldsim.grid import distance_field

        procs.wait_for_log("world", "the episode starts", 60)
        grid = make_map("random", seed=4, size=60)
        reach = grid.reachable()

        def farthest_from(cell) -> tuple[int, int]:
            dist = distance_field(reach, np.array([cell]))
            return tuple(int(v) for v in np.unravel_index(np.argmax(dist), dist.shape))

        wall_y, wall_x = (int(v) for v in np.argwhere(grid.occupied)[0])

        def goto(x: int, y: int) -> str:
            # `swarm leader goto` in this process: a process per command took 3 s on a loaded
            # host (60 ticks at 20 Hz), time enough for the leader to walk to the goal on its
            # own before the goto was taken, and its polls below never saw it take the goal
            rc, said, err = _swarm(capsys, "leader", "goto", str(x), str(y), "--run", run, "--connect", ep)
            assert rc == 0, said + err
            return said

        from swarm.commands.status import client_session, fetch_statuses

        def leader(session) -> tuple[tuple[int, int], tuple[int, int]] | None:
            """The leader's cell and its last decision's goal, from its own status."""
            statuses, _, _ = fetch_statuses(session, run, 1.0)
            st = next((s for s in statuses if s.robot == 0), None)
            return ((st.row, st.col), (st.goal_row, st.goal_col)) if st is not None and st.tick >= 0 else None

        # two goals, A then B, each the cell farthest by path from where the leader is when it
        # is given: the trip takes seconds, however far the leader has explored on its own
        # (the goto is taken a tick or a few after the poll: no process is started for it), so
        # the status polls below see it take the goal, and each goal is far off when given
        # (checked below)
        goals = []
        with client_session(ep) as session:
            for _ in range(2):
                deadline, seen = time.monotonic() + 10, None
                while seen is None and time.monotonic() < deadline:
                    seen = leader(session)
                assert seen is not None, "the leader's status did not answer"
                gy, gx = farthest_from(seen[0])
                assert max(abs(gy - seen[0][0]), abs(gx - seen[0][1])) > 20, (seen, (gy, gx))
                goals.append((gy, gx))
                said = goto(gx, gy)
                assert said.startswith(f"leader of run {run}: goto x={gx} y={gy} taken at tick"), said
                assert "obstacle" not in said and "no free path" not in said
                # the leader's own status says where it heads: wait until it has taken the
                # goal, then until it is done with it and explores on (or is seen there; it
                # may pass the goal between two polls). The world's trajectory, checked
                # below, says whether it got there
                deadline, seen, taken = time.monotonic() + 45, None, False
                while time.monotonic() < deadline:
                    seen = leader(session)
                    if seen is not None:
                        (row, col), goal = seen
                        if max(abs(row - gy), abs(col - gx)) <= 1 or (taken and goal != (gy, gx)):
                            break
                        taken = taken or goal == (gy, gx)
                    time.sleep(0.2)
                else:
                    raise AssertionError(f"the leader was not done with goal {(gy, gx)} in 45 s: {seen}, taken {taken}")
        # and the operator is told when the leader cannot get there. Last: the leader heads for
        # the wall cell's corner ((0, 0) here), and a goal given after it was where the leader
        # went anyway (goal A (1, 1), 4 cells off when a loaded host's goto was taken)
        said = goto(wall_x, wall_y)
        assert f"goto x={wall_x} y={wall_y} taken at tick" in said and "it is an obstacle cell" in said, said
        procs.kill("world", 2)
        assert procs.wait("world", 20) in (0, 130)  # done by itself, or interrupted
    d = read_json(out)
    warned = [e for e in d["events"] if e["level"] == "WARN" and e["text"].startswith(f"leader goto x={wall_x} y={wall_y}")]
    assert len(warned) == 1
    pos = np.load(traj)["pos"][:, 0]  # the leader's cells over time
    given = []
    for gy, gx in goals:
        ev = [e for e in d["events"] if e["text"] == f"leader goto x={gx} y={gy} applied"]
        assert ev, (gy, gx)
        given.append(ev[0]["tick"])
    for k, ((gy, gx), t0) in enumerate(zip(goals, given, strict=True)):
        t1 = given[k + 1] if k + 1 < len(given) else len(pos)
        gap = np.abs(pos[t0:t1] - [gy, gx]).max(axis=1)
        print(f"leader goto {'AB'[k]}: {gap[0]} cells off when given at tick {t0}, closest {gap.min()}")
        assert gap.min() <= 1, f"the leader never reached goal {'AB'[k]} (closest {gap.min()} cells)"
        assert gap[0] > 5, f"goal {'AB'[k]} is far off when given"

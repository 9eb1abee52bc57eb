"""Faults with real processes: the world node dies; a robot is slow to decide; a killed robot
restarts, rejoins and gets the map back."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from runtime_helpers import Procs, children_of, end_by_pid, endpoint, owned, read_json, running

from deploy.runs import read_latest

pytestmark = [pytest.mark.slow, pytest.mark.timeout(120)]


def _team_started(procs: Procs, run: str, ep: str, *world_args: str) -> None:
    """A realtime world (``world_args`` on top: map, rate...) with greedy-conn followers and its
    3 robots; returns once the episode runs."""
    procs.start("world", "world", *world_args, "--robots", "3", "--mode", "realtime", "--decider", "greedy-conn",
                "--run", run, "--listen", ep, "--log-level", "INFO")
    for i in range(3):
        procs.start(f"robot{i}", "robot", "--id", str(i), "--run", run, "--connect", ep)
    procs.wait_for_log("world", "the episode starts", 60)


def test_robots_hold_and_exit_when_the_world_node_dies(tmp_path):
    ep, run = endpoint(), "wkill"
    with Procs(tmp_path) as procs:
        _team_started(procs, run, ep, "--map", "std", "--rate", "20")
        time.sleep(1.0)
        t0 = time.monotonic()
        procs.kill("world", signal.SIGKILL)
        codes = [procs.wait(f"robot{i}", 15) for i in range(3)]
        took = time.monotonic() - t0
        assert codes == [3, 3, 3], [procs.log(f"robot{i}") for i in range(3)]
        # the world's link closes at once (SIGKILL), at worst its lease (1 s) + 2 s; the bound is
        # looser, for a loaded host: it is about leaving at all, not about speed
        assert took <= 6.0, f"robots took {took:.2f} s to leave"
        for i in range(3):
            log = procs.log(f"robot{i}")
            assert "the world node is gone" in log and "holding position and exiting" in log
            assert "Traceback" not in log


@pytest.mark.parametrize("stop_s", [2.5, 1.0])
def test_a_robot_stopped_past_its_lease_says_it_was_away_not_that_the_world_is_gone(tmp_path, stop_s):
    """SIGSTOP a robot for longer than its link's lease, then SIGCONT: the router has dropped
    it and it leaves (exit 3) at once, saying that it stood still, while the world goes on.
    A stop of one lease (1 s) ends the link too, since the last keep-alive went up to a quarter
    lease before it: the robot said the router had gone (3 of 3 runs before the fix)."""
    ep, run = endpoint(), "away"
    with Procs(tmp_path) as procs:
        _team_started(procs, run, ep, "--map", "random", "--size", "40", "--rate", "20")
        procs.kill("robot2", signal.SIGSTOP)
        time.sleep(stop_s)  # the lease is 1 s
        procs.kill("robot2", signal.SIGCONT)
        assert procs.wait("robot2", 15) == 3, procs.log("robot2")
        log = procs.log("robot2")
        assert "robot 2: this process stood still for" in log and "the router dropped it" in log, log
        assert "the world node is gone" not in log
        assert procs.procs["world"].poll() is None or procs.wait("world", 1) == 0  # the world was alive all along
        # it left at once on waking: it did not take part again (rejoined, then lost again)
        assert "robot 2 rejoined" not in procs.log("world"), procs.log("world")


def test_a_slow_robot_does_not_stall_the_others_in_realtime(tmp_path):
    """Robot 2 takes 1.5 s per decision (injected); the world keeps ticking at its rate,
    robot 1 keeps deciding, and robot 2 stands still while it thinks."""
    ep, run = endpoint(), "slow1"
    out, traj = tmp_path / "m.json", tmp_path / "t.npz"
    with Procs(tmp_path) as procs:
        procs.start("world", "world", "--map", "std", "--robots", "3", "--mode", "realtime", "--rate", "20",
                    "--max-ticks", "120", "--decider", "greedy-conn", "--run", run, "--listen", ep,
                    "--json", str(out), "--trajectory", str(traj))
        procs.start("robot0", "robot", "--id", "0", "--run", run, "--connect", ep)
        procs.start("robot1", "robot", "--id", "1", "--run", run, "--connect", ep)
        procs.start("robot2", "robot", "--id", "2", "--run", run, "--connect", ep,
                    env={"SWARM_INJECT_DECISION_DELAY": "1.5"})
        assert procs.wait("world", 60) == 0, procs.log("world")
    d = read_json(out)
    assert d["metrics"]["ticks"] == 120
    # the episode's own wall time (the processes' start-up is not in it)
    took = d["metrics"]["wall_s"]
    assert took < 120 / 20 + 4, f"the world stalled: {took:.1f} s for 120 ticks at 20 Hz"
    import numpy as np

    dec = np.load(traj)["decisions"]
    fast = int((dec[:, 1] == 1).sum())
    slow = int((dec[:, 1] == 2).sum())
    assert fast >= 3 * max(1, slow), (fast, slow)
    assert slow >= 1


def _status_json(run, ep) -> dict:
    r = subprocess.run([sys.executable, "-m", "swarm", "status", "--run", run, "--connect", ep, "--json",
                        "--timeout", "2"], capture_output=True, text=True, timeout=30)
    return json.loads(r.stdout) if r.returncode == 0 else {"error": r.stderr}


def _status(run, ep):
    return {s["robot"]: s for s in _status_json(run, ep).get("robots", [])}


def test_killed_robot_restarts_rejoins_and_gets_the_map_back(tmp_path):
    ep, run = endpoint(), "rejoin1"
    out = tmp_path / "m.json"
    with Procs(tmp_path) as procs:
        # a radio range larger than the map: the restarted robot is in reach of its peers
        # wherever the team has gone, so the test is about the exchange, not the geometry. The
        # std map at 4 Hz: about 280 ticks (70 s) to explore, so the episode outlasts the test's
        # commands on a loaded host (a 40x40 map was done in 20-35 s)
        _team_started(procs, run, ep, "--map", "std", "--seed", "1", "--rho", "150", "--rate", "4",
                      "--max-ticks", "2000", "--json", str(out))
        time.sleep(2.0)  # the team explores a while
        procs.kill("robot2", signal.SIGKILL)
        procs.procs["robot2"].wait(timeout=5)
        deadline = time.monotonic() + 10
        snap = _status_json(run, ep)  # the dead robot is listed, as one that does not answer
        while snap.get("missing") != [2] and time.monotonic() < deadline:
            time.sleep(0.2)
            snap = _status_json(run, ep)
        assert snap.get("team") == 3 and snap["missing"] == [2] and [r["robot"] for r in snap["robots"]] == [0, 1], snap
        r = subprocess.run([sys.executable, "-m", "swarm", "policy", "set", "--robot", "2", "nearest", "--run", run,
                            "--connect", ep], capture_output=True, text=True, timeout=30)
        # told at once that nothing serves it, not after the 10 s timeout (that message says "within")
        assert r.returncode == 1 and "robot 2 of run rejoin1 is not running" in r.stderr, r.stderr
        assert "within" not in r.stderr, r.stderr
        procs.start("robot2b", "robot", "--id", "2", "--run", run, "--connect", ep)
        got, st = False, {}
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            st = _status(run, ep)
            if 1 in st and 2 in st and st[2]["tick"] > 0:
                k1, k2 = st[1]["counters"]["known_cells"], st[2]["counters"]["known_cells"]
                if k2 >= 0.9 * k1 > 0 and st[2]["counters"].get("decisions", 0) >= 1:
                    got = True  # the map is back and it decides again
                    break
            time.sleep(0.5)
        assert got, f"the restarted robot did not get the map back and decide again: {st}"
        os.kill(procs.procs["world"].pid, signal.SIGINT)
        assert procs.wait("world", 20) in (0, 130)
    d = read_json(out)
    texts = [e["text"] for e in d["events"]]
    assert "robot 2 lost" in texts and "robot 2 rejoined" in texts


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["sigint", "sigterm"])
def test_a_robot_still_looking_for_its_router_stops_at_once_on_a_signal(tmp_path, sig):
    """A robot's session waits for its router up to the join timeout (30 s); a signal in the
    meantime ends it at once, with 128 + the signal. (A world given --connect fails at once instead.)"""
    ep = endpoint()  # nothing listens there
    with Procs(tmp_path) as procs:
        procs.start("robot", "robot", "--id", "1", "--run", "nowhere", "--connect", ep, "--log-level", "DEBUG")
        deadline = time.monotonic() + 30
        while "opening a zenoh client session" not in procs.log("robot") and time.monotonic() < deadline:
            time.sleep(0.05)
        assert "opening a zenoh client session" in procs.log("robot"), procs.log("robot")
        note = (f"robot 1: no router at {ep} has taken this robot's session yet (none listens there, or it refuses "
                "this login); waiting up to 30 s (--join-timeout)")
        while note not in procs.log("robot") and time.monotonic() < deadline:  # said after 2 s
            time.sleep(0.05)
        assert note in procs.log("robot"), procs.log("robot")
        t0 = time.monotonic()
        procs.kill("robot", sig)
        assert procs.wait("robot", 10) == 128 + sig, procs.log("robot")  # 130 after SIGINT, 143 after SIGTERM
        assert time.monotonic() - t0 < 3.0
        assert "Traceback" not in procs.log("robot")



@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
@pytest.mark.parametrize("forked", [True, False], ids=["robots-forked", "robots-as-commands"])
def test_no_node_outlives_a_launcher_killed_with_sigkill(tmp_path, forked):
    env = {k: v for k, v in os.environ.items() if k != "SWARM_NO_ZYGOTE"}
    if not forked:
        env["SWARM_NO_ZYGOTE"] = "1"
    launcher = subprocess.Popen(
        [sys.executable, "-m", "swarm", "launch", "--robots", "2", "--map", "random", "--size", "40", "--mode",
         "realtime", "--rate", "5", "--max-ticks", "4000", "--no-record", "--no-progress", "--out", str(tmp_path / "runs")],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL, start_new_session=True, env=env)
    kids: list[int] = []
    try:
        deadline = time.monotonic() + 60
        names = ("world", "robot-0", "robot-1")
        while len(kids) < 3 and time.monotonic() < deadline:  # every node, as the launcher reports them
            latest = read_latest(tmp_path / "runs")
            kids = [latest.pids[k] for k in names if k in latest.pids] if latest is not None else []
            time.sleep(0.1)
        assert len(kids) == 3, kids
        # its own children, robots forked from the zygote too (adopted), and no other is left
        assert sorted(children_of(launcher.pid)) == sorted(kids)
        time.sleep(3.0)  # the run under way (5 ticks a second: it lasts far longer than this test)
        assert all(running(k) for k in kids)
        # a forked robot bears its name (deploy.zygote); one started as a command, the interpreter's
        comms = [Path(f"/proc/{k}/comm").read_text().strip() for k in kids[1:]]
        if forked:
            assert comms == ["swarm-robot-0", "swarm-robot-1"], comms
        else:
            assert not any(c.startswith("swarm-") for c in comms), comms
        launcher.kill()  # SIGKILL: it cannot end its children itself
        launcher.wait(timeout=10)
        deadline = time.monotonic() + 10
        while any(running(k) for k in kids) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(running(k) for k in kids), [k for k in kids if running(k)]
        world_log = next((tmp_path / "runs").glob("*/world.log")).read_text()
        assert "Traceback" not in world_log
    finally:
        # and whatever else it started that latest.json does not name yet (the zygote, a node
        # it had not reported when an assert failed)
        extra = children_of(launcher.pid) if launcher.poll() is None else []
        end_by_pid(launcher, [*kids, *extra])


def test_a_world_behind_its_clock_still_commits_plans_and_says_it_is_behind(tmp_path):
    """--rate far above what the host runs: ticks come as fast as the world can, and the
    robots' plans still land (the world's loop never gave its message pumps a turn once it
    fell behind: 3000 ticks, 0 decisions), and the world says it is behind its clock."""
    ep, run = endpoint(), "behind"
    out = tmp_path / "m.json"
    with Procs(tmp_path) as procs:
        _team_started(procs, run, ep, "--map", "std", "--rate", "100000", "--max-ticks", "1500", "--json", str(out))
        assert procs.wait("world", 90) == 0, procs.log("world")
        for i in range(3):
            procs.wait(f"robot{i}", 15)
        m = read_json(out)
        assert m["metrics"]["decisions"] >= 10, m["metrics"]
        assert "behind its clock" in procs.log("world")


def _separate_router_team(procs: Procs, run: str, ep: str) -> None:
    """Multi-host on loopback: ``swarm router`` at ``ep``, a realtime world and 2 robots joined to
    it; returns once the episode runs."""
    procs.start("router", "router", "--listen", ep)
    procs.start("world", "world", "--map", "std", "--robots", "2", "--mode", "realtime", "--rate", "20",
                "--decider", "greedy-conn", "--run", run, "--connect", ep, "--log-level", "INFO")
    procs.wait_for_log("world", "joined the router", 60)
    for i in range(2):
        procs.start(f"robot{i}", "robot", "--id", str(i), "--run", run, "--connect", ep)
    procs.wait_for_log("world", "the episode starts", 60)


def test_robots_that_lose_a_separate_router_say_it_may_be_the_router(tmp_path):
    """Multi-host: the router goes (the world lives on): the robots leave (exit 3) and say
    that no router answers either, not only that the world is gone."""
    ep, run = endpoint(), "rlost"
    with Procs(tmp_path) as procs:
        _separate_router_team(procs, run, ep)
        procs.kill("router", signal.SIGKILL)
        for i in range(2):
            assert procs.wait(f"robot{i}", 20) == 3, procs.log(f"robot{i}")
            log = procs.log(f"robot{i}")
            assert f"no router answers at {ep} now" in log and "Traceback" not in log, log
        # and the world, which runs on with every robot lost, says why, and when the router is back
        procs.wait_for_log("world", f"the link to the router at {ep} closed", 10)
        assert "is back after" not in procs.log("world")
        procs.start("router2", "router", "--listen", ep)
        procs.wait_for_log("world", f"the link to the router at {ep} is back after", 30)
        assert "robots started again join" in procs.log("world")


def test_robots_leave_within_seconds_when_a_separate_router_hangs(tmp_path):
    """Multi-host: the router hangs (SIGSTOP: no reset, as a host that froze or a cable cut off
    without one). The robots' link to it expires after its lease (2 s) and they leave (exit 3),
    saying that no router answers, within seconds. They said so only 12 s after the router hung:
    zenoh's session close waited for the reconnection's pending handshake (its 10 s open
    timeout), and the robot's line came after the close."""
    ep, run = endpoint(), "rhung"
    with Procs(tmp_path) as procs:
        _separate_router_team(procs, run, ep)
        t0 = time.monotonic()
        procs.kill("router", signal.SIGSTOP)
        try:
            codes = [procs.wait(f"robot{i}", 30) for i in range(2)]
            took = time.monotonic() - t0
        finally:
            procs.kill("router", signal.SIGCONT)
        assert codes == [3, 3], [procs.log(f"robot{i}") for i in range(2)]
        for i in range(2):
            log = procs.log(f"robot{i}")
            assert f"no router answers at {ep} now" in log and "Traceback" not in log, log
        # the router's lease (2 s) + the robot's 0.5 s for the clock's word + at most 2 s to close;
        # 12 s before. The bound is looser, for a loaded host
        assert took <= 7.0, f"robots took {took:.1f} s to leave a hung router"


def test_a_world_stopped_past_its_lease_on_a_separate_router_says_it_stood_still_not_that_the_router_stopped(tmp_path):
    """Multi-host: the world SIGSTOPped past its lease (1 s), then woken. The router, which never
    stopped, had dropped it, and the world said "the link to the router ... closed (it stopped, or
    the network to it went)": it blamed the router for its own stand-still."""
    ep, run = endpoint(), "wstill"
    with Procs(tmp_path) as procs:
        _separate_router_team(procs, run, ep)
        procs.kill("world", signal.SIGSTOP)
        try:
            time.sleep(2.5)
        finally:
            procs.kill("world", signal.SIGCONT)
        procs.wait_for_log("world", f"the link to the router at {ep} closed", 15)
        log = procs.log("world")
        assert "this process stood still for" in log and "so the router dropped it" in log, log
        assert "(it stopped, or the network to it went)" not in log and "Traceback" not in log, log
        assert procs.procs["router"].poll() is None  # the router was alive all along


def _lockstep_world(procs: Procs, tmp_path: Path, run: str, *world_args: str, preexec=None) -> int:
    """A lockstep world (``world_args`` on top) and its 2 robots on a small map; the world's exit code."""
    ep = endpoint()
    log = open(tmp_path / "world.log", "w")  # noqa: SIM115 - closed below
    world = subprocess.Popen([sys.executable, "-m", "swarm", "world", "--map", "std", "--robots", "2", "--decider",
                              "greedy-conn", "--max-ticks", "300", "--run", run, "--listen", ep, *world_args],
                             stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
                             preexec_fn=preexec)
    try:
        for i in range(2):
            procs.start(f"robot{i}", "robot", "--id", str(i), "--run", run, "--connect", ep)
        return world.wait(timeout=60)
    finally:
        if world.poll() is None:
            world.kill()
            world.wait(timeout=10)
        log.close()


def test_a_world_whose_json_cannot_be_written_still_shows_its_metrics_and_writes_its_trajectory(tmp_path):
    """A full disk at the end (``/dev/full``): the run's metrics were lost, the table not shown
    and the --trajectory not written, for the JSON that failed."""
    traj = tmp_path / "t.npz"
    with Procs(tmp_path) as procs:
        code = _lockstep_world(procs, tmp_path, "jfull", "--json", "/dev/full", "--trajectory", str(traj))
    log = (tmp_path / "world.log").read_text()
    assert code == 2 and "cannot write --json '/dev/full': no space left" in log and "Traceback" not in log, log
    assert "done_reason" in log and "coverage" in log, log  # the metrics table
    assert traj.is_file()


def test_a_recording_that_fails_midway_is_said_once_and_loses_no_metrics(tmp_path):
    """The world's tape meets a file size limit (as a full disk) mid-run: every tick logged
    a traceback, and the error at its close ended the world before it wrote --json."""
    import resource

    def limit():  # Python ignores SIGXFSZ: a write past the limit fails (EFBIG)
        resource.setrlimit(resource.RLIMIT_FSIZE, (32 << 10, 32 << 10))

    out, tape = tmp_path / "m.json", tmp_path / "w.tape"
    with Procs(tmp_path) as procs:
        code = _lockstep_world(procs, tmp_path, "tfull", "--tape", str(tape), "--json", str(out), preexec=limit)
    log = (tmp_path / "world.log").read_text()
    assert code == 2 and f"cannot write --tape '{tape}'" in log, log
    assert "Traceback" not in log and log.count("recording: the") == 1, log
    assert read_json(out)["metrics"]["ticks"] > 0


def test_a_robot_of_a_run_no_world_answers_says_so_after_a_while_and_names_the_runs_that_do(tmp_path):
    """``swarm robot --run typo`` printed nothing for its whole --join-timeout (30 s), then
    "start `swarm world` or check --run/--connect". It now says once, after 5 s, that it is
    still waiting, and both lines name the runs whose world nodes do answer on its router."""
    ep = endpoint()
    with Procs(tmp_path) as procs:
        procs.start("world", "world", "--map", "random", "--size", "30", "--robots", "2", "--run", "real",
                    "--listen", ep, "--ready-timeout", "60")
        procs.start("typo", "robot", "--id", "1", "--run", "typo", "--connect", ep, "--join-timeout", "6.5")
        assert procs.wait("typo", 40) == 2, procs.log("typo")
        lines = procs.log("typo").strip().splitlines()
    assert len(lines) == 2, lines
    assert "robot 1: no world node has answered on run 'typo' for 5 s; still waiting (up to 6.5 s" in lines[0], lines
    assert lines[0].endswith("this router has world nodes of run 'real': check --run"), lines
    assert lines[1] == ("swarm robot: error: no world node answered on run 'typo' within 6 s; this router has world "
                        "nodes of run 'real': check --run"), lines


@pytest.mark.parametrize("rejoin", [False, True])
def test_a_realtime_world_whose_every_robot_is_lost_fails_after_lost_timeout_unless_one_rejoins(tmp_path, rejoin):
    """A realtime world whose every robot was killed ran on empty to its tick cap (3000 ticks,
    5 min at 10 Hz) and exited 0, "tick cap", as if the team had explored to the end. With
    --lost-timeout it fails once none has rejoined for that long (exit 1, partial metrics);
    a robot that rejoins in time keeps the run going."""
    ep, run = endpoint(), "alllost"
    out = tmp_path / "m.json"
    with Procs(tmp_path) as procs:
        # std at 10 Hz: about 470 ticks (47 s) to explore, far longer than the test
        _team_started(procs, run, ep, "--map", "std", "--rate", "10", "--lost-timeout", "3", "--json", str(out))
        for i in range(3):
            procs.kill(f"robot{i}", signal.SIGKILL)
        procs.wait_for_log("world", "every robot is lost at tick", 30)
        t0 = time.monotonic()
        if rejoin:
            procs.start("robot0b", "robot", "--id", "0", "--run", run, "--connect", ep)
            procs.wait_for_log("world", "robot 0 rejoined", 30)
            time.sleep(4.0)  # past the 3 s: the run goes on with its leader back
            assert procs.procs["world"].poll() is None, procs.log("world")[-2000:]
            procs.kill("world", signal.SIGINT)
            assert procs.wait("world", 30) == 130, procs.log("world")[-2000:]
        else:
            assert procs.wait("world", 30) == 1, procs.log("world")[-2000:]
            took = time.monotonic() - t0
            assert took < 15, took  # the 3 s, not the tick cap
            assert ("swarm world: failed: every robot is lost (none rejoined within 3 s, --lost-timeout)"
                    in procs.log("world")), procs.log("world")[-2000:]
    d = read_json(out)
    assert d["partial"] is True and d["metrics"]["ticks"] < 3000, d
    assert d["metrics"]["done_reason"] == ("interrupted" if rejoin else "failed"), d["metrics"]


def _launched_episode_started(runs: Path, run: str):
    """The launched run's record (its processes' pids) once its world says the episode starts."""
    deadline = time.monotonic() + 60
    latest = None
    while time.monotonic() < deadline:
        latest = read_latest(runs)
        world_log = runs / run / "world.log"
        if latest is not None and world_log.exists() and "the episode starts" in world_log.read_text():
            break
        time.sleep(0.2)
    assert latest is not None and {"world", "robot-0", "robot-1"} <= set(latest.pids), latest
    return latest


def test_a_launched_run_goes_on_while_a_robot_restarted_by_hand_is_in_it(tmp_path):
    """A robot that died can be started again into a launched run (README). Once the last of
    the launcher's own robot processes had died, the launcher stopped the world 3 s later
    ("every robot process has exited, so nothing is left to explore") with the robot started
    by hand alive in the run; the world's live metrics, which count it, now keep the run
    going (also with --no-progress), and it stops once that robot is gone too."""
    runs, run = tmp_path / "runs", "byhand"
    err = tmp_path / "launch.err"
    with open(err, "w") as err_f, Procs(tmp_path) as procs:
        launcher = subprocess.Popen(
            [sys.executable, "-m", "swarm", "launch", "--robots", "2", "--map", "std", "--mode", "realtime", "--rate",
             "5", "--decider", "greedy-conn", "--run", run, "--no-record", "--no-auth", "--no-progress",
             "--log-level", "INFO", "--out", str(runs)],
            stdout=subprocess.DEVNULL, stderr=err_f, stdin=subprocess.DEVNULL, start_new_session=True)
        with owned(launcher):
            latest = _launched_episode_started(runs, run)
            os.kill(latest.pids["robot-1"], signal.SIGKILL)
            procs.start("robot1", "robot", "--id", "1", "--run", run, "--connect", latest.connect)
            deadline = time.monotonic() + 30
            while "robot 1 rejoined" not in (runs / run / "world.log").read_text() and time.monotonic() < deadline:
                time.sleep(0.2)
            assert "robot 1 rejoined" in (runs / run / "world.log").read_text(), err.read_text()
            os.kill(latest.pids["robot-0"], signal.SIGKILL)  # the last of the launcher's own robots
            # the launcher looks 3 s after it, and stopped the world then: well past that, it runs on
            deadline = time.monotonic() + 10
            while "alive (started by hand)" not in err.read_text() and time.monotonic() < deadline:
                time.sleep(0.2)
            time.sleep(2.0)
            notes = err.read_text()
            assert launcher.poll() is None and running(latest.pids["world"]), notes
            assert "nothing is left to explore" not in notes and "counts 1 robot alive" in notes, notes
            procs.kill("robot1", signal.SIGKILL)  # now no robot is left: the launcher stops the world
            assert launcher.wait(timeout=40) == 1, err.read_text()
            notes = err.read_text()
            assert "every robot process has exited, so nothing is left to explore" in notes, notes
            assert "Traceback" not in notes


def test_a_world_whose_router_restarts_before_its_robots_join_says_it_still_waits_for_them(tmp_path):
    """A lockstep world waiting for its team on a separate router that restarts: it said "the
    robots lose this world and leave; this lockstep run ends with them (start it again ...)",
    and then it did not end: the robots started once the router was back ran the episode to
    its end. It now says that it waits for them, and does."""
    ep, run = endpoint(), "rwait"
    out = tmp_path / "m.json"
    with Procs(tmp_path) as procs:
        procs.start("router", "router", "--listen", ep)
        procs.start("world", "world", "--map", "random", "--size", "24", "--robots", "2", "--decider", "greedy-conn",
                    "--run", run, "--connect", ep, "--ready-timeout", "60", "--json", str(out), "--log-level", "INFO")
        procs.wait_for_log("world", "joined the router", 60)
        procs.kill("router", signal.SIGKILL)
        procs.wait("router", 10)
        procs.wait_for_log("world", f"the link to the router at {ep} closed", 20)
        log = procs.log("world")
        assert "before the episode started" in log and "the world waits for its robots" in log, log
        assert "this lockstep run ends with them" not in log and "lose this world and leave; it goes on" not in log, log
        procs.start("router2", "router", "--listen", ep)
        procs.wait_for_log("world", f"the link to the router at {ep} is back after", 30)  # it said nothing more
        assert "robots started again join" in procs.log("world")
        for i in range(2):
            procs.start(f"robot{i}", "robot", "--id", str(i), "--run", run, "--connect", ep)
        assert procs.wait("world", 90) == 0, procs.log("world")
        assert [procs.wait(f"robot{i}", 20) for i in range(2)] == [0, 0]
    assert read_json(out)["metrics"]["done_reason"] in ("explored", "no reachable frontier")


def test_a_slow_realtime_run_whose_every_robot_died_is_not_said_to_have_one_started_by_hand(tmp_path):
    """The launcher asks the world's metrics how many robots are alive 3 s after the last of its
    own died; the world counts a loss at its next tick, and at --rate 0.1 (10 s a tick) it had
    not ticked since: its robots, dead, were "2 robots alive (started by hand): the run goes on".
    It now asks two ticks on, and stops the world with no word of robots started by hand."""
    runs, run = tmp_path / "runs", "slowrate"
    err = tmp_path / "launch.err"
    with open(err, "w") as err_f:
        launcher = subprocess.Popen(
            [sys.executable, "-m", "swarm", "launch", "--robots", "2", "--map", "random", "--size", "24", "--mode",
             "realtime", "--rate", "0.1", "--decider", "greedy-conn", "--run", run, "--no-record", "--no-auth",
             "--no-progress", "--log-level", "INFO", "--out", str(runs)],
            stdout=subprocess.DEVNULL, stderr=err_f, stdin=subprocess.DEVNULL, start_new_session=True)
        with owned(launcher):
            latest = _launched_episode_started(runs, run)
            for name in ("robot-0", "robot-1"):  # within the first 10 s tick: the world counts both alive
                os.kill(latest.pids[name], signal.SIGKILL)
            assert launcher.wait(timeout=60) == 1, err.read_text()
            notes = err.read_text()
            assert "every robot process has exited, so nothing is left to explore" in notes, notes
            assert "started by hand" not in notes and "Traceback" not in notes, notes

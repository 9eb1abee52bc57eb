"""The launcher with fake child processes (no world or robot node needed).

Fakes: a "world" that listens on the port it is given (or dies at once, or never listens)
and writes a metrics JSON when it ends; "robots" that connect to that port first (so they
prove the world was listening before they started) and then exit 0 when the world goes
away, exit 1 at once, or hang ignoring SIGINT and SIGTERM. Every test checks that no child
is left, and every process a test starts itself is ended by its PID.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from runtime_helpers import children_of, end_by_pid

from deploy import runs, zygote
from deploy.launcher import (
    Launcher,
    LaunchError,
    LaunchPlan,
    robot_cmd_default,
    robot_policy_specs,
    validate_policy_specs,
    world_cmd_default,
)
from deploy.runs import (
    LatestRun,
    NoLiveRun,
    RunDir,
    new_run_id,
    read_latest,
    resolve_target,
    write_json_atomic,
    write_latest,
)
from swarm.keys import validate_run
from worldsim.errors import InputError

pytestmark = pytest.mark.timeout(60)

REPO = Path(__file__).resolve().parents[1]

FAKE_WORLD = r'''
import json, math, signal, socket, sys, time
port, out, how = int(sys.argv[1]), sys.argv[2], sys.argv[3]
expect = int(sys.argv[4]) if len(sys.argv) > 4 else 0  # robots that will connect
print("fake world starting", flush=True)
if how == "die":
    print("boom: the map file is broken", flush=True)
    sys.exit(2)
if how == "mute":
    time.sleep(60)
    sys.exit(0)
stop = []
signal.signal(signal.SIGINT, lambda *a: stop.append(1))
srv = socket.socket()
srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
srv.bind(("127.0.0.1", port))
srv.listen(64)
srv.settimeout(0.05)
conns, robots = [], 0
# "run:X": X seconds once the robots that connect have (a fixed time from the start would
# race a slow robot start on a loaded host); 30 s at most for them. A robot says "r" on
# connecting: the launcher's probe of the port connects too, and hangs up at once.
give_up = time.monotonic() + 30
end = None if how.startswith(("run:", "fail:", "fail-late:")) else math.inf
while not stop and (end is None or time.monotonic() < end):
    if end is None and (robots >= expect or time.monotonic() > give_up):
        end = time.monotonic() + float(how.split(":")[1])
    try:
        c = srv.accept()[0]
    except socket.timeout:
        continue
    c.settimeout(2.0)
    try:
        robots += c.recv(1) == b"r"
    except OSError:
        pass
    conns.append(c)
if how.startswith("fail-late:"):  # as `swarm world` fails: its router closes, then the process takes a while to end
    for c in [srv, *conns]:
        c.close()
    time.sleep(1.5)
with open(out, "w") as f:
    json.dump({"config": {}, "metrics": {"ticks": 3, "coverage": 0.5, "partial": bool(stop)}}, f)
print("fake world done", flush=True)
if how.startswith(("fail:", "fail-late:")) and not stop:  # as `swarm world` fails: its reason, then its metrics card
    print("swarm world: failed: robots 5-9 (5 of 10) did not come up within 1 s", flush=True)
    print("+--------+", flush=True)
    sys.exit(1)
sys.exit(130 if stop else 0)
'''

FAKE_ROBOT = r'''
import signal, socket, sys, time
port, how = int(sys.argv[1]), sys.argv[2]
if how == "hang":
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
else:
    signal.signal(signal.SIGINT, lambda *a: sys.exit(130))
try:
    s = socket.create_connection(("127.0.0.1", port), timeout=2)
except OSError as exc:
    print(f"robot: world not listening: {exc}", flush=True)
    sys.exit(4)
s.sendall(b"r")
print("robot connected", flush=True)
if how == "fail":
    print("robot: policy exploded", flush=True)
    sys.exit(1)
if how == "brief":  # hang up at once (a raw TCP link would stall a Zenoh router's close)
    s.close()
    time.sleep(0.5)
    sys.exit(0)
if how in ("hang", "linger"):  # linger: outlives its world, but ends on SIGTERM
    while True:
        time.sleep(1)
s.settimeout(None)
while s.recv(1):
    pass
if how == "lost":  # as a robot node whose world went without a word: it waits 0.5 s for one, then exits 3
    time.sleep(0.5)
    sys.exit(3)
sys.exit(0)
'''


@pytest.fixture
def fakes(tmp_path: Path) -> tuple[Path, Path]:
    world, robot = tmp_path / "fake_world.py", tmp_path / "fake_robot.py"
    world.write_text(FAKE_WORLD)
    robot.write_text(FAKE_ROBOT)
    return world, robot


def make_cmds(fakes: tuple[Path, Path], world_how: str, robot_how: dict[int, str] | None = None,
              connects: int | None = None):
    """The fake world's and robot's commands; the world's ``run:X`` timer starts once
    ``connects`` robots (default: every robot of the plan) have connected."""
    world, robot = fakes
    robot_how = robot_how or {}

    def world_cmd(plan: LaunchPlan, port: int, json_path: Path) -> list[str]:
        n = plan.n_robots if connects is None else connects
        return [sys.executable, str(world), str(port), str(json_path), world_how, str(n)]

    def robot_cmd(plan: LaunchPlan, rid: int, connect: str) -> list[str]:
        return [sys.executable, str(robot), connect.rsplit(":", 1)[1], robot_how.get(rid, "ok")]

    return world_cmd, robot_cmd


def assert_gone(pid: int) -> None:
    """``pid`` is neither running nor a zombie child of ours."""
    try:
        os.waitpid(pid, os.WNOHANG)
        raise AssertionError(f"pid {pid} was not reaped")
    except ChildProcessError:
        pass
    deadline = time.monotonic() + 2.0  # a child reparented to init needs a moment to be reaped
    while True:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        if time.monotonic() > deadline:
            raise AssertionError(f"pid {pid} is still alive")
        time.sleep(0.02)


def launch(tmp_path: Path, fakes, world_how: str, robot_how=None, n: int = 3, **kw):
    world_cmd, robot_cmd = make_cmds(fakes, world_how, robot_how)
    plan = LaunchPlan(run=kw.pop("run", "t1"), n_robots=n, ready_timeout_s=kw.pop("ready_timeout_s", 10.0))
    launcher = Launcher(plan, root=tmp_path / "runs", world_cmd=world_cmd, robot_cmd=robot_cmd,
                        handle_signals=False, **kw)
    return launcher


# ---------------------------------------------------------------------------------------
# supervision
# ---------------------------------------------------------------------------------------


def test_all_exit_zero_gives_zero_and_leaves_no_child(tmp_path: Path, fakes) -> None:
    launcher = launch(tmp_path, fakes, "run:0.8")
    with launcher:
        launcher.start()
        latest = read_latest(tmp_path / "runs")
        assert latest is not None and latest.run == "t1" and latest.connect == launcher.connect
        assert set(latest.pids) == {"launcher", "world", "robot-0", "robot-1", "robot-2"}
        result = launcher.supervise()
    assert result.exit_code == 0, result
    assert result.codes == {"world": 0, "robot-0": 0, "robot-1": 0, "robot-2": 0}
    assert not result.notes
    for c in launcher.children:
        assert_gone(c.pid)
    # every robot connected, so the world listened before any robot started
    for name in ("robot-0", "robot-1", "robot-2"):
        assert "robot connected" in (tmp_path / "runs" / "t1" / f"{name}.log").read_text()
    assert json.loads(result.metrics_json.read_text())["metrics"]["partial"] is False
    ended = read_latest(tmp_path / "runs")
    assert ended is not None and ended.ended is not None and ended.exit_code == 0 and not ended.live
    run_json = json.loads((tmp_path / "runs" / "t1" / "run.json").read_text())
    assert run_json["processes"]["robot-2"]["exit"] == 0
    assert run_json["recording"] is None and run_json["saved"] is False


ZYGOTE_OK = zygote.available()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="robots are forked on Linux only")
def test_robots_can_be_forked_on_linux() -> None:
    """The zygote's tests skip where it is unavailable; on Linux that would be a broken build
    (or a kernel without PR_SET_CHILD_SUBREAPER), which must fail here rather than pass as skips."""
    assert ZYGOTE_OK, "deploy.zygote.available() is False on Linux: swarm launch would start robots as commands"


def _bad_swarm_robot(fakes, fake_for: set[int] = frozenset()):
    """Robots that run ``python -m swarm robot --id -1`` (a real robot command, refused at once
    with exit 2), except those in ``fake_for``, which run the fake robot."""
    _, fake_robot_cmd = make_cmds(fakes, "run:0.8")

    def robot_cmd(plan: LaunchPlan, rid: int, connect: str) -> list[str]:
        if rid in fake_for:
            return fake_robot_cmd(plan, rid, connect)
        return [sys.executable, "-m", "swarm", "robot", "--id", "-1"]

    return robot_cmd


def _run_with(tmp_path: Path, fakes, robot_cmd, connects: int, env=None) -> tuple[dict[str, str], object]:
    """``connects``: the fake robots that connect to the world; 0: none does, and this test
    says "r" itself once the launcher has started every robot. The world's 0.8 s then count
    from there: counted from its start, they had run out on a loaded host while the launcher
    was still starting the robots (its zygote's imports, then the commands), and it started
    no more of them into a world that had ended ("robots 1-2 not started")."""
    import socket

    world_cmd, _ = make_cmds(fakes, "run:0.8", connects=max(connects, 1))
    plan = LaunchPlan(run="z1", n_robots=3, ready_timeout_s=10.0)
    launcher = Launcher(plan, root=tmp_path / "runs", world_cmd=world_cmd, robot_cmd=robot_cmd, env=env,
                        handle_signals=False)
    with launcher, contextlib.ExitStack() as stack:
        launcher.start()
        kinds = {c.name: type(c.proc).__name__ for c in launcher.robots}
        if connects == 0:
            started = stack.enter_context(socket.create_connection((plan.host, launcher.port), timeout=5))
            started.sendall(b"r")
        result = launcher.supervise()
    for c in launcher.children:
        assert_gone(c.pid)
    return kinds, result


@pytest.mark.skipif(not ZYGOTE_OK, reason="forking robots needs Linux's PR_SET_CHILD_SUBREAPER")
def test_swarm_robots_are_forked_from_the_zygote_and_other_commands_are_not(tmp_path: Path, fakes) -> None:
    kinds, result = _run_with(tmp_path, fakes, _bad_swarm_robot(fakes, {2}), connects=1)
    assert kinds == {"robot-0": "ForkedProcess", "robot-1": "ForkedProcess", "robot-2": "Popen"}
    assert result.codes == {"world": 0, "robot-0": 2, "robot-1": 2, "robot-2": 0}
    log0 = (tmp_path / "runs" / "z1" / "robot-0.log").read_text()
    assert log0.strip() == "swarm robot: error: --id must be a robot id in [0, 65535], got -1"  # its own log, as a command's


@pytest.mark.skipif(not ZYGOTE_OK, reason="forking robots needs Linux's PR_SET_CHILD_SUBREAPER")
@pytest.mark.parametrize("how", ["turned off", "zygote fails to start", "a fork fails"])
def test_robots_start_as_commands_when_the_zygote_is_off_or_fails(tmp_path: Path, fakes, monkeypatch, how) -> None:
    import deploy.launcher as launcher_mod

    env = None
    if how == "turned off":
        env = {**os.environ, "SWARM_NO_ZYGOTE": "1"}
    elif how == "zygote fails to start":
        def broken(*a, **k):
            raise zygote.ZygoteError("no zygote today")
        monkeypatch.setattr(launcher_mod, "Zygote", broken)
    else:
        def fail(self, *a, **k):
            raise zygote.ZygoteError("fork refused")
        monkeypatch.setattr(launcher_mod.Zygote, "spawn", fail)
    kinds, result = _run_with(tmp_path, fakes, _bad_swarm_robot(fakes), connects=0, env=env)
    assert set(kinds.values()) == {"Popen"}
    assert result.codes == {"world": 0, "robot-0": 2, "robot-1": 2, "robot-2": 2}
    assert (tmp_path / "runs" / "z1" / "robot-1.log").read_text().strip() == "swarm robot: error: --id must be a robot id in [0, 65535], got -1"


def test_failed_robot_lets_the_run_go_on_but_fails_the_launch(tmp_path: Path, fakes) -> None:
    notes: list[str] = []
    launcher = launch(tmp_path, fakes, "run:1.0", {1: "fail"}, on_note=notes.append)
    with launcher:
        launcher.start()
        result = launcher.supervise()
    assert result.exit_code == 1
    assert result.codes["robot-1"] == 1
    assert result.codes["world"] == 0 and result.codes["robot-0"] == 0 and result.codes["robot-2"] == 0
    assert any("robot-1 exited with code 1" in n and "goes on" in n for n in notes), notes
    assert result.notes == notes
    for c in launcher.children:
        assert_gone(c.pid)


def test_a_world_left_with_no_robot_process_is_stopped(tmp_path: Path, fakes) -> None:
    """Every robot process failed: the world would wait for rejoins for the rest of its tick
    budget; the launcher, which starts none again, stops it after ``robots_gone_s``."""
    notes: list[str] = []
    launcher = launch(tmp_path, fakes, "run:60", {0: "fail", 1: "fail", 2: "fail"}, robots_gone_s=0.5,
                      on_note=notes.append)
    t0 = time.monotonic()
    with launcher:
        launcher.start()
        result = launcher.supervise()
    assert time.monotonic() - t0 < 20.0
    assert result.exit_code == 1 and result.codes["world"] == 130  # the fake world's answer to SIGINT
    assert any("every robot process has exited" in n for n in notes), notes
    for c in launcher.children:
        assert_gone(c.pid)


@pytest.mark.parametrize("alive", [None, 0, 1])
def test_a_world_with_a_robot_started_by_hand_is_not_stopped_when_the_launchers_own_are_gone(tmp_path: Path, fakes,
                                                                                            alive) -> None:
    """Every robot process of the launcher's failed, but the world's live metrics count a
    robot alive (one started again by hand, as the README says a dead one can be): the world
    runs on (the fake one to its end, 0). Counting none, or saying nothing lately (None), it
    is stopped as before."""
    notes: list[str] = []
    launcher = launch(tmp_path, fakes, "run:3", {0: "fail", 1: "fail", 2: "fail"}, robots_gone_s=0.3,
                      on_note=notes.append)
    with launcher:
        launcher.start()
        result = launcher.supervise(robots_alive=lambda: alive)
    if alive:
        assert result.codes["world"] == 0 and not any("nothing is left" in n for n in notes), notes
        assert sum("counts 1 robot alive (started by hand): the run goes on" in n for n in notes) == 1, notes
    else:
        assert result.codes["world"] == 130 and any("every robot process has exited" in n for n in notes), notes
    for c in launcher.children:
        assert_gone(c.pid)


@pytest.mark.parametrize(("reason", "says"), [("explored", "episode metrics"), ("interrupted", "partial metrics (stopped)"),
                                             ("failed", "partial metrics (failed)")])
def test_the_summary_of_a_run_the_world_wrote_partial_metrics_for_says_so(tmp_path: Path, capsys, reason, says) -> None:
    """Every robot process killed: in realtime the launcher stops the world, whose metrics say
    "partial" and done_reason "interrupted"; the card above them said "episode metrics". In
    lockstep the world fails at once ("every robot is lost", done_reason "failed"): the card
    says so, not "stopped"."""
    from rich.console import Console

    from deploy.launcher import LaunchResult
    from swarm.commands.launch import _print_summary

    partial = reason != "explored"
    metrics = tmp_path / "metrics.json"
    metrics.write_text(json.dumps({"metrics": {"ticks": 130, "done_reason": reason}, "partial": partial}))
    world = {"explored": 0, "interrupted": 130, "failed": 1}[reason]
    result = LaunchResult(run="r", run_dir=tmp_path, connect="tcp/127.0.0.1:1", exit_code=1, interrupted=False,
                          codes={"world": world, "robot-0": -9}, notes=[], metrics_json=metrics, logs={})
    _print_summary(result, Console(width=100))
    out = capsys.readouterr().out
    titles = {"episode metrics", "partial metrics (stopped)", "partial metrics (failed)"}
    assert [t for t in titles if t in out] == [says], out



@pytest.mark.parametrize(("partial", "says"), [(True, "partial metrics (interrupted)"),
                                               (False, "episode metrics (whole; stopped after its end)")])
def test_a_run_interrupted_after_its_episode_ended_says_its_metrics_are_whole(tmp_path: Path, capsys, partial,
                                                                              says) -> None:
    """A Ctrl-C that lands after the world wrote a whole episode's metrics: the card said
    "partial metrics (interrupted)" above complete metrics."""
    from rich.console import Console

    from deploy.launcher import LaunchResult
    from swarm.commands.launch import _print_summary

    metrics = tmp_path / "metrics.json"
    metrics.write_text(json.dumps({"metrics": {"ticks": 130, "done_reason": "explored"}, "partial": partial}))
    result = LaunchResult(run="r", run_dir=tmp_path, connect="tcp/127.0.0.1:1", exit_code=130, interrupted=True,
                          codes={"world": 0, "robot-0": 130}, notes=[], metrics_json=metrics, logs={})
    _print_summary(result, Console(width=120))
    out = " ".join(capsys.readouterr().out.split())  # the card wraps its title
    assert says in out and ("partial" in out) == partial, out


def test_robots_that_saw_the_run_end_leave_the_world_to_finish(tmp_path: Path, fakes) -> None:
    launcher = launch(tmp_path, fakes, "run:2.0", {0: "brief", 1: "brief", 2: "brief"}, robots_gone_s=0.2)
    with launcher:
        launcher.start()
        result = launcher.supervise()
    assert result.codes["world"] == 0 and not any("every robot" in n for n in result.notes), result.notes


def test_robot_that_outlives_the_world_gets_sigterm_then_sigkill(tmp_path: Path, fakes) -> None:
    launcher = launch(tmp_path, fakes, "run:0.5", {2: "hang"}, robot_grace_s=0.5, term_s=0.5)
    t0 = time.monotonic()
    with launcher:
        launcher.start()
        result = launcher.supervise()
    assert time.monotonic() - t0 < 5.0
    assert result.exit_code == 1
    assert result.codes["robot-2"] == -signal.SIGKILL
    assert any("SIGTERM" in n for n in result.notes) and any("SIGKILL" in n for n in result.notes)
    for c in launcher.children:
        assert_gone(c.pid)


def test_a_robot_that_outlives_the_world_and_ends_on_sigterm_is_not_killed(tmp_path: Path, fakes) -> None:
    """The test above's robot ignores SIGTERM, so it is killed whether SIGTERM was sent or
    not; this one ends on it, and must be given it before SIGKILL."""
    launcher = launch(tmp_path, fakes, "run:0.5", {2: "linger"}, robot_grace_s=0.5, term_s=10.0)
    with launcher:
        launcher.start()
        result = launcher.supervise()
    assert result.codes["robot-2"] == -signal.SIGTERM, result.notes
    assert any("SIGTERM" in n for n in result.notes) and not any("SIGKILL" in n for n in result.notes), result.notes
    for c in launcher.children:
        assert_gone(c.pid)


@pytest.mark.timeout(30)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_stopped_child_is_continued_so_that_it_acts_on_the_signal(tmp_path: Path, sig) -> None:
    """A robot paused with SIGSTOP when the run ended was "ignored SIGTERM: SIGKILL": a stopped
    process acts on no signal but SIGKILL and SIGCONT, so it never had the chance to end."""
    from deploy.launcher import Child

    # as a robot node: it handles both (a signal left at its default would kill it stopped or not)
    script = ("import signal, sys, time\n"
              "for s in (signal.SIGINT, signal.SIGTERM):\n"
              "    signal.signal(s, lambda n, f: sys.exit(128 + n))\n"
              "print('ready', flush=True)\n"
              "time.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE)
    try:
        child = Child(name="robot-0", role="robot", robot=0, argv=[], log_path=tmp_path / "r.log", proc=proc)
        assert proc.stdout is not None and proc.stdout.readline() == b"ready\n"
        os.kill(proc.pid, signal.SIGSTOP)
        child.send(sig)
        assert proc.wait(timeout=10) == 128 + sig and child.signalled == sig.name
    finally:
        end_by_pid(proc, [])
        proc.stdout.close()


def test_a_failed_world_is_said_with_its_reason_before_its_robots_in_one_line_per_way_they_ended(
        tmp_path: Path, fakes) -> None:
    """The world failed after it listened (a robot that did not come up in time): the note said
    only "the world node exited with code 1" (its reason was in its log alone), after one line
    per robot that then left ("robot-K exited with code 3 after the world ended"): with a team
    of 64 the cause was a line among 65."""
    notes: list[str] = []
    how = {0: "lost", 1: "lost", 2: "lost", 4: "lost", 3: "hang"}
    launcher = launch(tmp_path, fakes, "fail:0.3", how, n=5, robot_grace_s=1.5, term_s=0.5, on_note=notes.append)
    with launcher:
        launcher.start()
        result = launcher.supervise()
    assert result.exit_code == 1 and result.codes["world"] == 1
    assert notes[0] == ("the world node exited with code 1: robots 5-9 (5 of 10) did not come up within 1 s "
                        f"(log: {tmp_path / 'runs' / 't1' / 'world.log'})"), notes
    run_dir = tmp_path / "runs" / "t1"
    assert notes[1] == f"robots 0-2, 4 exited with code 3 after the world ended (logs: {run_dir / 'robot-K.log'})", notes
    assert notes[2] == "robot-3 still running 1.5 s after the world exited: SIGTERM", notes
    assert len(notes) == 5 and "robot-3 ignored SIGTERM: SIGKILL" in notes, notes
    for c in launcher.children:
        assert_gone(c.pid)


class _SlowStarts(Launcher):
    """As a big team on a slow host: the world gives up on its robots (its ready timeout)
    while this launcher is still starting them. Here the wait after robot 0 is made sure of."""

    def _spawn(self, child, extra_env=None):
        out = super()._spawn(child, extra_env)
        if child.name == "robot-0":
            assert self.world is not None
            deadline = time.monotonic() + 20.0
            while self.world.poll() is None and time.monotonic() < deadline:
                time.sleep(0.02)
        return out


def test_robots_are_not_started_into_a_world_that_has_already_failed(tmp_path: Path, fakes) -> None:
    """A world that gave up while the launcher was still starting the team (its ready timeout
    ran out first: `swarm launch --robots 16 --ready-timeout 0.001` on a 2-core host) still had
    the rest of the team started into it: each waited for a router that was gone, and all 16
    were SIGTERMed 5 s later ("robots 0-15 still running 5 s after the world exited: SIGTERM",
    exits "robots 0-15=143"), where 2 or 3 had been started when it gave up."""
    # the world's 1 s runs from robot 0's connecting, so robot 0 is started on a loaded host too
    world_cmd, robot_cmd = make_cmds(fakes, "fail:1", {0: "lost"}, connects=1)
    notes: list[str] = []
    plan = LaunchPlan(run="t1", n_robots=4, ready_timeout_s=10.0)
    launcher = _SlowStarts(plan, root=tmp_path / "runs", world_cmd=world_cmd, robot_cmd=robot_cmd,
                           handle_signals=False, robot_grace_s=5.0, term_s=0.5, on_note=notes.append)
    with launcher:
        launcher.start()
        result = launcher.supervise()
    assert [r.name for r in launcher.robots] == ["robot-0"], notes
    assert result.exit_code == 1 and result.codes["world"] == 1, result
    assert notes[0].startswith("the world node exited with code 1: robots 5-9 (5 of 10) did not come up"), notes
    assert notes[1] == "robots 1-3 not started: the world had exited first", notes
    assert not any("SIGTERM" in n for n in notes), notes
    for c in launcher.children:
        assert_gone(c.pid)


def test_robots_that_lose_a_world_still_ending_are_said_after_its_reason(tmp_path: Path, fakes) -> None:
    """A world that gives up (its ready timeout ran out) closes its router before its process
    ends; the robots that had joined lose it and exit 3 meanwhile, and each was noted first, as
    "robot-0 exited with code 3; the run goes on without it" (seen with 3 of 16 robots in a real
    `swarm launch --robots 16 --ready-timeout 1`), above the line that said why and what to do."""
    notes: list[str] = []
    launcher = launch(tmp_path, fakes, "fail-late:0.3", {0: "lost", 1: "lost"}, n=2, on_note=notes.append)
    with launcher:
        launcher.start()
        result = launcher.supervise()
    assert result.exit_code == 1 and result.codes == {"world": 1, "robot-0": 3, "robot-1": 3}, result
    assert notes[0].startswith("the world node exited with code 1: robots 5-9 (5 of 10) did not come up"), notes
    run_dir = tmp_path / "runs" / "t1"
    assert notes[1:] == [f"robots 0-1 exited with code 3 after the world ended (logs: {run_dir / 'robot-K.log'})"], notes
    for c in launcher.children:
        assert_gone(c.pid)


def test_a_worlds_failure_is_the_line_it_said_it_with_and_robot_ids_read_as_runs(tmp_path: Path) -> None:
    from deploy.launcher import world_failure
    from swarm.keys import id_ranges

    log = tmp_path / "world.log"
    log.write_text("swarm world: run r, 64 robots, lockstep: listening on tcp/127.0.0.1:1; waiting for the robots\n"
                   "2026-12-25 04:41:18,853 swarm.world_node WARNING robot 3 lost at tick 7\n"
                   "swarm world: failed: no answer from the team for 30 s while waiting for robot 3's decision\n"
                   + "| metric | value |\n" * 40)
    assert world_failure(log) == "no answer from the team for 30 s while waiting for robot 3's decision"
    log.write_text("swarm world: run r, 64 robots, lockstep: listening on tcp/127.0.0.1:1; waiting for the robots\n"
                   "Traceback (most recent call last):\n")
    assert world_failure(log) is None and world_failure(tmp_path / "none.log") is None
    assert id_ranges([63, 0, 1, 2, 5, 7, 8, 62]) == "0-2, 5, 7-8, 62-63" and id_ranges([4]) == "4"


def test_world_that_dies_at_start_is_one_clear_line(tmp_path: Path, fakes) -> None:
    launcher = launch(tmp_path, fakes, "die")
    with launcher, pytest.raises(LaunchError) as err:
        launcher.start()
    msg = str(err.value)
    assert "\n" not in msg
    assert "the world node exited with code 2 before listening" in msg
    assert "boom: the map file is broken" in msg  # the last lines of its log
    assert str(tmp_path / "runs" / "t1" / "world.log") in msg
    assert launcher.robots == []  # no robot was started
    assert_gone(launcher.world.pid)


def test_world_that_never_listens_times_out_and_is_ended(tmp_path: Path, fakes) -> None:
    launcher = launch(tmp_path, fakes, "mute", ready_timeout_s=1.0, term_s=0.5)
    with launcher, pytest.raises(LaunchError, match=r"did not listen .* within 1 s"):
        launcher.start()
    assert launcher.robots == []
    assert_gone(launcher.world.pid)


DRIVER = r'''
import sys
sys.path.insert(0, sys.argv[1])
from pathlib import Path
from deploy.launcher import Launcher, LaunchPlan
root, world, robot = Path(sys.argv[2]), sys.argv[3], sys.argv[4]
how = {2: "hang"}  # robot 2 ignores SIGINT and SIGTERM

def world_cmd(plan, port, json_path):
    return [sys.executable, world, str(port), str(json_path), "forever"]

def robot_cmd(plan, rid, connect):
    return [sys.executable, robot, connect.rsplit(":", 1)[1], how.get(rid, "ok")]

plan = LaunchPlan(run="sig", n_robots=3, ready_timeout_s=10.0)
with Launcher(plan, root=root, world_cmd=world_cmd, robot_cmd=robot_cmd) as launcher:
    launcher.start()
    result = launcher.supervise()
print("launcher exit", result.exit_code, flush=True)
sys.exit(result.exit_code)
'''


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_to_the_launcher_ends_every_child(tmp_path: Path, fakes, sig: signal.Signals) -> None:
    root = tmp_path / "runs"
    driver = tmp_path / "driver.py"
    driver.write_text(DRIVER)
    proc = subprocess.Popen(
        [sys.executable, str(driver), str(REPO), str(root), *map(str, fakes)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    pids: dict[str, int] = {}
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            latest = read_latest(root)
            if latest is not None and "robot-2" in latest.pids:
                pids = latest.pids
                break
            assert proc.poll() is None, proc.communicate()[0]
            time.sleep(0.05)
        assert {"launcher", "world", "robot-0", "robot-1", "robot-2"} <= set(pids)
        assert pids["launcher"] == proc.pid
        # every robot has set its signal handlers once it says it is connected
        logs = [root / "sig" / f"robot-{i}.log" for i in range(3)]
        while time.monotonic() < deadline and not all(
                p.is_file() and "robot connected" in p.read_text() for p in logs):
            time.sleep(0.05)
        assert all("robot connected" in p.read_text() for p in logs)
        t0 = time.monotonic()
        os.kill(proc.pid, sig)
        out, _ = proc.communicate(timeout=15)
        elapsed = time.monotonic() - t0
    finally:
        # the fakes are not swarm nodes: nothing ends them when the driver dies (robot 2
        # ignores SIGINT and SIGTERM, the world runs until it gets SIGINT). A failure before
        # robot 2 was listed left pids empty, and the world and robots 0-1 ran on: take the
        # driver's children and what it recorded too
        latest = read_latest(root)
        recorded = [] if latest is None else [pid for name, pid in latest.pids.items() if name != "launcher"]
        children = children_of(proc.pid) if proc.poll() is None else []
        end_by_pid(proc, {*children, *recorded, *(pid for name, pid in pids.items() if name != "launcher")})
    assert proc.returncode == 130, out
    # the cooperative children end at once, the one ignoring SIGINT is SIGKILLed after 5 s
    assert 5.0 <= elapsed < 5.0 + 4.0, elapsed
    for name, pid in pids.items():
        if name != "launcher":
            assert_gone(pid)
    # the world got SIGINT and wrote its partial metrics
    metrics = json.loads((root / "sig" / "metrics.json").read_text())["metrics"]
    assert metrics["partial"] is True
    run_json = json.loads((root / "sig" / "run.json").read_text())
    procs = run_json["processes"]
    assert procs["world"]["exit"] == 130 and procs["robot-0"]["exit"] == 130
    assert procs["robot-2"]["exit"] == -signal.SIGKILL and procs["robot-2"]["killed_by"] == "SIGKILL"
    assert procs["world"]["killed_by"] is None and procs["world"]["signalled"] == "SIGINT"
    latest = read_latest(root)
    assert latest is not None and latest.exit_code == 130 and not latest.live


# ---------------------------------------------------------------------------------------
# bad input: exit 2, no process started
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--robots", "0"], "robot count must be in [1, 64], got 0"),
        (["--robots", "3", "--policy", "2=missing.onnx"], "missing.onnx"),
        (["--robots", "3", "--policy", "7=a.onnx"], "robot 7"),
        (["--robots", "3", "--decider", "bogus"], "bogus"),
        (["--config", "nope.toml"], "nope.toml"),
        (["--map", "no_such_map.png"], "no_such_map.png"),
        (["--robots", "2", "--rate", "5"], "--rate"),
        (["--robots", "2", "--run", "bad/run"], "bad run id"),
        (["--robots", "3", "--policy", "0=nearest"], "robot 0 is the leader"),
        (["--start-timeout", "inf"], "--start-timeout: must be a number of seconds in (0, 3600]"),
        (["--start-timeout", "nan"], "--start-timeout: must be a number of seconds in (0, 3600]"),
    ],
    ids=["zero-robots", "missing-policy", "robot-out-of-range", "bad-decider", "missing-config",
         "missing-map", "rate-in-lockstep", "bad-run-id", "policy-for-the-leader", "start-timeout-inf",
         "start-timeout-nan"],
)
def test_bad_input_exits_2_before_any_process(tmp_path: Path, monkeypatch, capsys, argv, needle) -> None:
    from swarm import cli

    def no_popen(*a, **k):
        raise AssertionError("a process was started")

    monkeypatch.setattr(subprocess, "Popen", no_popen)
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "runs"
    try:
        rc = cli.main(["launch", *argv, "--out", str(out), "--no-progress"])
    except SystemExit as exc:  # argparse refuses a flag's value itself
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2, err
    assert needle in err
    assert len(err.strip().splitlines()) == 1, err
    assert not out.exists()  # no run folder, no latest.json


def test_bad_config_exits_2(tmp_path: Path, monkeypatch, capsys) -> None:
    from swarm import cli

    monkeypatch.setattr(subprocess, "Popen", lambda *a, **k: pytest.fail("a process was started"))
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[episode]\nn_robots = 'five'\n")
    rc = cli.main(["launch", "--config", str(cfg), "--out", str(tmp_path / "runs")])
    assert rc == 2
    assert "n_robots" in capsys.readouterr().err


@pytest.mark.skipif(not Path("/proc/self/mem").exists(), reason="needs Linux's /proc")
def test_a_config_that_cannot_be_read_is_one_line_error(tmp_path: Path) -> None:
    from deploy.config import load_toml

    with pytest.raises(InputError, match=r"cannot be read .*; check its permissions"):
        load_toml("/proc/self/mem")  # a file whose read fails (EIO): as an unreadable one would
    latin = tmp_path / "latin.toml"
    latin.write_bytes("name = 'caf\xe9'\n".encode("latin-1"))
    with pytest.raises(InputError, match="save it as UTF-8 text"):
        load_toml(latin)


def test_existing_run_folder_is_refused(tmp_path: Path, monkeypatch, capsys) -> None:
    from swarm import cli

    monkeypatch.setattr(subprocess, "Popen", lambda *a, **k: pytest.fail("a process was started"))
    (tmp_path / "runs" / "demo").mkdir(parents=True)
    (tmp_path / "runs" / "demo" / "world.log").write_text("old\n")
    rc = cli.main(["launch", "--robots", "2", "--run", "demo", "--out", str(tmp_path / "runs")])
    assert rc == 2
    assert "already exists" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------
# the launch command end to end with a fake Zenoh world (publishes Metrics)
# ---------------------------------------------------------------------------------------

FAKE_ZENOH_WORLD = r'''
import json, sys, time
from swarm.keys import Keys
from swarm.messages import Metrics, encode
from swarm.transport import Router
port, out, run = sys.argv[1], sys.argv[2], sys.argv[3]
with Router([f"tcp/127.0.0.1:{port}"]) as r:
    for tick in range(40):
        extra = {"peers_mean": 1.5, "decisions": float(tick), "alive": 2.0}
        r.session.put(Keys(run).metrics, encode(Metrics(tick, tick / 40, True, 1, extra)))
        time.sleep(0.05)
with open(out, "w") as f:
    json.dump({"config": {"map": "std"}, "metrics": {"ticks": 30, "comm_ratio": 1.0,
               "coverage": 0.725, "coverage_curve": [0.1, 0.2]}}, f)
'''


def test_launch_command_with_fake_nodes(tmp_path: Path, fakes, monkeypatch, capsys) -> None:
    import deploy.launcher as launcher_mod
    from swarm import cli

    zworld = tmp_path / "fake_zenoh_world.py"
    zworld.write_text(FAKE_ZENOH_WORLD)
    seen: dict[str, list[str]] = {}

    def world_cmd(plan: LaunchPlan, port: int, json_path: Path) -> list[str]:
        seen["world"] = world_cmd_default(plan, port, json_path)
        return [sys.executable, str(zworld), str(port), str(json_path), plan.run]

    def robot_cmd(plan: LaunchPlan, rid: int, connect: str) -> list[str]:
        seen[f"robot-{rid}"] = robot_cmd_default(plan, rid, connect)
        return [sys.executable, str(fakes[1]), connect.rsplit(":", 1)[1], "brief"]

    monkeypatch.setattr(launcher_mod, "world_cmd_default", world_cmd)
    monkeypatch.setattr(launcher_mod, "robot_cmd_default", robot_cmd)
    rc = cli.main(["launch", "--robots", "2", "--run", "cli1", "--seed", "3", "--rho", "20",
                   "--out", str(tmp_path / "runs"), "--no-record"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "tick " in out and "connected yes" in out and "alive 2/2" in out  # progress lines
    assert "comm_ratio" in out and "coverage_curve" not in out  # the metrics card
    assert str(tmp_path / "runs" / "cli1" / "metrics.json") in out
    w = seen["world"]
    assert w[1:4] == ["-m", "swarm", "world"]
    assert "--run=cli1" in w and w[w.index("--seed") + 1] == "3"
    assert w[w.index("--rho") + 1] == "20.0" and w[w.index("--mode") + 1] == "lockstep"
    r1 = seen["robot-1"]
    assert r1[3:-1] == ["robot", "--id", "1", "--connect", w[w.index("--listen") + 1], "--run=cli1"]
    assert r1[-1].startswith("--policy=")
    assert not any(a.startswith("--policy") for a in seen["robot-0"])  # the leader has no follower policy


def test_a_recording_that_cannot_be_saved_fails_the_launch_and_keeps_the_parts(tmp_path: Path, fakes, monkeypatch,
                                                                              capsys) -> None:
    """The run went well but its recording could not be merged (a full disk): exit 1, one
    line that says where the parts are and how to merge them (it was exit 0)."""
    import deploy.launcher as launcher_mod
    import deploy.recording as recording
    from swarm import cli

    zworld = tmp_path / "fake_zenoh_world.py"
    zworld.write_text(FAKE_ZENOH_WORLD)
    monkeypatch.setattr(launcher_mod, "world_cmd_default",
                        lambda plan, port, json_path: [sys.executable, str(zworld), str(port), str(json_path), plan.run])
    monkeypatch.setattr(launcher_mod, "robot_cmd_default",
                        lambda plan, rid, connect: [sys.executable, str(fakes[1]), connect.rsplit(":", 1)[1], "brief"])

    def full_disk(parts_dir, out, warn=None, **kw):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(recording, "merge_parts", full_disk)
    real_supervise = launcher_mod.Launcher.supervise

    def supervise(self, **kw):  # the fake nodes record nothing: a part as a real world's tape
        parts = Path(self.plan.parts_dir)
        parts.mkdir(parents=True, exist_ok=True)
        (parts / "world.tape").write_bytes(b"tape")
        return real_supervise(self, **kw)

    monkeypatch.setattr(launcher_mod.Launcher, "supervise", supervise)
    old = tmp_path / "old.rrd"
    old.write_bytes(b"RRF2 another run's recording")
    rc = cli.main(["launch", "--robots", "2", "--run", "rec1", "--out", str(tmp_path / "runs"), "--save", str(old)])
    err = capsys.readouterr().err
    assert rc == 1, err
    assert f"--save {old} exists; this run's recording will replace it" in err  # said before the run
    assert old.read_bytes() == b"RRF2 another run's recording"  # and not lost to a merge that failed
    said = [line for line in err.splitlines() if "recording not saved" in line]
    assert len(said) == 1 and "No space left on device" in said[0], err
    assert f"swarm view {tmp_path / 'runs' / 'rec1'}" in said[0]
    run_json = json.loads((tmp_path / "runs" / "rec1" / "run.json").read_text())
    assert run_json["exit_code"] == 1 and run_json["merged"] is False  # so `swarm view` merges the parts, not old.rrd


# ---------------------------------------------------------------------------------------
# plans, per-robot policies, run folders, latest.json
# ---------------------------------------------------------------------------------------


def test_per_robot_policies_from_config_and_flags(tmp_path: Path) -> None:
    import argparse

    from swarm.runargs import add_run_arguments, run_config_from_args

    cfg_file = tmp_path / "run.toml"
    cfg_file.write_text('decider = "nearest"\n[episode]\nn_robots = 4\n[robots.2]\npolicy = "a.onnx"\n')
    p = argparse.ArgumentParser()
    add_run_arguments(p, with_policy_overrides=True)
    args = p.parse_args(["--config", str(cfg_file), "--policy", "3=b.pt"])
    specs = robot_policy_specs(run_config_from_args(args))
    assert specs == {1: "nearest", 2: "a.onnx", 3: "b.pt"}
    plan = LaunchPlan(run="p", n_robots=4, robot_policies=specs)
    assert robot_cmd_default(plan, 2, "tcp/127.0.0.1:1")[-1] == "--policy=a.onnx"
    assert not any(a.startswith("--policy") for a in robot_cmd_default(plan, 0, "tcp/127.0.0.1:1"))
    with pytest.raises(InputError, match=r"a\.onnx"):
        validate_policy_specs(specs)
    validate_policy_specs({1: "nearest", 2: "shield:greedy-conn"})


def test_a_robot_given_two_policies_is_refused(tmp_path: Path) -> None:
    """Neither the flags nor the config may name a robot twice: which one would run is a
    guess (it was the last, silently)."""
    import argparse

    from swarm.runargs import add_run_arguments, run_config_from_args

    p = argparse.ArgumentParser()
    add_run_arguments(p, with_policy_overrides=True)
    for flags, needle in ((["--policy", "1=nearest", "--policy", "1=greedy-conn"], "given twice for robot 1"),
                          (["--policy", "a.onnx", "--policy", "b.onnx"], "given twice for every follower")):
        with pytest.raises(InputError, match=needle):
            run_config_from_args(p.parse_args(flags))
    # every follower, then one of them: not a duplicate
    args = p.parse_args(["--robots", "3", "--policy", "nearest", "--policy", "2=greedy-conn"])
    assert robot_policy_specs(run_config_from_args(args)) == {1: "nearest", 2: "greedy-conn"}
    cfg_file = tmp_path / "dup.toml"
    cfg_file.write_text('[episode]\nn_robots = 3\n[robots.1]\npolicy = "nearest"\n[robots.01]\npolicy = "greedy-conn"\n')
    with pytest.raises(InputError, match=r"\[robots.1\] and \[robots.01\] both name robot 1"):
        run_config_from_args(p.parse_args(["--config", str(cfg_file)]))


def test_a_policy_override_must_name_a_follower_of_the_team() -> None:
    """Robot ids run 0..n-1: an override for robot n names no robot (it would never run)."""
    from deploy.config import RunConfig, check_robot_ids
    from worldsim.config import EpisodeConfig

    def cfg(rid: int) -> RunConfig:
        return RunConfig(episode=EpisodeConfig(n_robots=3), robot_policies={rid: "nearest"})

    check_robot_ids(cfg(2))
    for rid in (3, 4):
        with pytest.raises(InputError, match=rf"override for robot {rid}, but the team has robots 0\.\.2"):
            check_robot_ids(cfg(rid))
    with pytest.raises(InputError, match="robot 0 is the leader"):
        check_robot_ids(cfg(0))


def test_seed_arguments_reach_max_seed_less_what_the_command_adds() -> None:
    from deploy.config import MAX_SEED, check_seed_arg

    check_seed_arg(0)
    check_seed_arg(MAX_SEED)  # the top itself fits an int64 field
    check_seed_arg(MAX_SEED - 5, last=5)  # eval's episode 5 runs MAX_SEED
    with pytest.raises(InputError, match=rf"--seed must be in 0\.\.{MAX_SEED - 5} \(its episodes run seeds up to --seed \+ 5\)"):
        check_seed_arg(MAX_SEED - 4, last=5)
    for bad in (-1, MAX_SEED + 1):
        with pytest.raises(InputError, match=rf"--seed must be in 0\.\.{MAX_SEED}, got {bad}"):
            check_seed_arg(bad)


def test_plan_rejects_bad_values() -> None:
    with pytest.raises(InputError):
        LaunchPlan(run="x", n_robots=0)
    with pytest.raises(InputError):
        LaunchPlan(run="x/y", n_robots=2)
    with pytest.raises(InputError):
        LaunchPlan(run="x", n_robots=2, mode="fast")  # type: ignore[arg-type]
    with pytest.raises(InputError):
        LaunchPlan(run="x", n_robots=2, robot_policies={2: "a.onnx"})
    plan = LaunchPlan(run="x", n_robots=2, mode="realtime", rate=5)
    argv = world_cmd_default(plan, 7447, Path("m.json"))
    assert argv[argv.index("--listen") + 1] == "tcp/127.0.0.1:7447"
    assert argv[argv.index("--rate") + 1] == "5"


def test_run_ids_and_atomic_json(tmp_path: Path) -> None:
    import datetime as dt

    rid = new_run_id(dt.datetime(2024, 5, 6, 7, 8, 9), "ab12")
    assert rid == "20240506-070809-ab12"
    fresh = new_run_id()
    assert validate_run(fresh) == fresh and len(fresh) == len(rid)
    p = write_json_atomic(tmp_path / "a" / "x.json", {"k": [1, 2]})
    assert json.loads(p.read_text()) == {"k": [1, 2]}
    assert [f.name for f in p.parent.iterdir()] == ["x.json"]  # no temporary file left
    assert p.stat().st_mode & 0o777 == 0o600  # the run's files: its owner's only
    rd = RunDir(tmp_path / "runs", rid)
    rd.create()
    (rd.path / "world.log").write_text("x")
    with pytest.raises(InputError, match="already exists"):
        rd.create()


def test_a_run_id_not_in_the_runs_folder_names_the_latest_runs_there(tmp_path: Path) -> None:
    """`--run` with a mistyped id lists the runs of the folder: the latest first, and says how
    many there are. It listed the last five ids in name order as if they were all, so with run
    ids of one's own the run just launched could be missing from it."""
    root = tmp_path / "runs"
    names = ["zulu", "yankee", "xray", "whisky", "victor", "uniform", "alpha"]  # in launch order
    for k, name in enumerate(names):
        write_json_atomic(root / name / "run.json", {"run": name, "ended": "2026-12-24T06:00:00", "exit_code": 0})
        os.utime(root / name / "run.json", (1_800_000_000 + k, 1_800_000_000 + k))
    (root / "notes").mkdir()  # a folder with no run record is no run
    with pytest.raises(InputError) as exc:
        resolve_target("alpah", None, root)
    assert "(runs there: alpha, uniform, victor, whisky, xray; the latest 5 of 7)" in str(exc.value), exc.value
    for name in names[1:6]:
        (root / name / "run.json").unlink()
    with pytest.raises(InputError, match=r"\(runs there: alpha, zulu\): check --run"):
        resolve_target("alpah", None, root)


def test_resolve_target_from_latest(tmp_path: Path) -> None:
    root = tmp_path / "runs"
    with pytest.raises(InputError, match="does not exist: nothing was launched there"):
        resolve_target(None, None, root)  # a --runs-dir that is no folder is the user's to fix
    (tmp_path / "afile").write_text("x")
    with pytest.raises(InputError, match="is a file"):
        resolve_target(None, None, tmp_path / "afile")
    root.mkdir()
    with pytest.raises(NoLiveRun, match="no live run found"):
        resolve_target(None, None, root)
    # flags alone need no latest.json
    assert resolve_target("r1", "tcp/127.0.0.1:9", root) == ("r1", "tcp/127.0.0.1:9")
    write_latest(root, LatestRun("r2", "tcp/127.0.0.1:8", runs.now_iso(), {"launcher": os.getpid()}))
    assert resolve_target(None, None, root) == ("r2", "tcp/127.0.0.1:8")
    assert resolve_target(None, "tcp/127.0.0.1:5", root) == ("r2", "tcp/127.0.0.1:5")
    # --run alone: a run this root never had is the user's to fix; one that ended, or is not the
    # live one, is said as such
    with pytest.raises(InputError, match=r"^no run 'other' in .*runs \(the live run is r2\): check --run, or pass "
                                         "--connect"):
        resolve_target("other", None, root)
    write_json_atomic(root / "other" / "run.json", {"run": "other", "ended": None})
    with pytest.raises(NoLiveRun, match="not the live run"):
        resolve_target("other", None, root)
    write_json_atomic(root / "old" / "run.json", {"run": "old", "ended": "2026-12-24T06:00:00", "exit_code": 0})
    with pytest.raises(NoLiveRun, match=r"run 'old' has ended \(2026-12-24T06:00:00, exit code 0\): nothing to ask "
                                        r"\(it kept no recording\)$"):  # --no-record: no `swarm view` to point at
        resolve_target("old", None, root)
    (root / "old" / "old.rrd").write_bytes(b"rrd")
    with pytest.raises(NoLiveRun, match=r"nothing to ask; `swarm view .*old` opens its recording$"):
        resolve_target("old", None, root)
    # a launcher pid that is no pid (a hand-edited or damaged record): not live, no crash
    for bad in (99999999999999999999, -5, 0, "12", True):
        write_json_atomic(root / runs.LATEST, {"run": "r9", "connect": "tcp/127.0.0.1:8", "pids": {"launcher": bad}})
        with pytest.raises(NoLiveRun):
            resolve_target(None, None, root)
    # a launcher that is gone: stale
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait(timeout=10)
    write_latest(root, LatestRun("r3", "tcp/127.0.0.1:8", runs.now_iso(), {"launcher": dead.pid}))
    with pytest.raises(NoLiveRun):
        resolve_target(None, None, root)
    # marked ended
    write_latest(root, LatestRun("r4", "tcp/127.0.0.1:8", runs.now_iso(), {"launcher": os.getpid()}))
    runs.mark_latest_ended(root, "r4", 0)
    with pytest.raises(NoLiveRun):
        resolve_target(None, None, root)
    with pytest.raises(InputError):
        resolve_target("bad/run", "tcp/127.0.0.1:8", root)
    with pytest.raises(InputError):
        resolve_target("r", "nonsense", root)


def _launch_args(argv: list[str]):
    import argparse

    from swarm.commands import launch

    p = argparse.ArgumentParser()
    launch.add_arguments(p)
    return p.parse_args(argv)


def test_the_config_runtime_table_sets_mode_rate_and_radio_and_flags_override_it(tmp_path: Path) -> None:
    from swarm.commands.launch import build_plan

    cfg_file = tmp_path / "rt.toml"
    cfg_file.write_text('[runtime]\nmode = "realtime"\nrate = 20\nloss = 0.25\nlatency_ticks = 2\n')
    cfg, plan = build_plan(_launch_args(["--config", str(cfg_file), "--robots", "2", "--out", str(tmp_path / "r"), "--no-record"]))
    assert (plan.mode, plan.rate) == ("realtime", 20.0)
    assert (cfg.runtime.loss, cfg.runtime.latency_ticks, cfg.runtime.bitrate) == (0.25, 2, 0)
    world = world_cmd_default(plan, 1, Path("m.json"))
    assert world[world.index("--mode") + 1] == "realtime" and world[world.index("--rate") + 1] == "20"
    assert f"--config={cfg_file}" in world  # the world reads the radio from it
    cfg, plan = build_plan(_launch_args(["--config", str(cfg_file), "--robots", "2", "--mode", "lockstep", "--loss", "0.5",
                                         "--out", str(tmp_path / "r"), "--no-record"]))
    assert (plan.mode, plan.rate, cfg.runtime.loss) == ("lockstep", None, 0.5)
    assert plan.world_args[plan.world_args.index("--loss") + 1] == "0.5"


@pytest.mark.parametrize(
    ("table", "needle"),
    [('mode = "fast"', "runtime.mode"), ("rate = 0", "runtime.rate must be a finite number > 0"), ("loss = 1.0", "runtime.loss"),
     ("latency_ticks = -1", "runtime.latency_ticks"), ('rate = "x"', "runtime.rate must be float"),
     ("foo = 1", "unknown key 'foo' in config 'c.toml'.runtime"),
     ("ready_timeout = 1e9", "runtime.ready_timeout must be a number of seconds in (0, 3600], got 1000000000.0"),
     ("rate = 1e-300", "runtime.rate must be in [0.000277778, 1e+06] ticks per second"),
     ("rate = 2e6", "runtime.rate must be in [0.000277778, 1e+06] ticks per second"),
     ("lost_timeout = -1", "runtime.lost_timeout must be a number of seconds in [0, 3600] (0: wait to the tick cap), "
                           "got -1"),
     ("lost_timeout = nan", "runtime.lost_timeout must be a number of seconds in [0, 3600]")],
    ids=["mode", "rate", "loss", "latency", "type", "unknown", "ready-timeout", "rate-tiny", "rate-huge", "lost-negative",
         "lost-nan"],
)
def test_a_bad_runtime_table_is_one_line_naming_the_key(tmp_path: Path, monkeypatch, table: str, needle: str) -> None:
    from deploy.config import load_toml, run_config_from_dict

    monkeypatch.chdir(tmp_path)
    Path("c.toml").write_text(f"[runtime]\n{table}\n")
    with pytest.raises(InputError, match=re.escape(needle)):
        run_config_from_dict(load_toml("c.toml"), "config 'c.toml'")


@pytest.mark.parametrize(
    ("text", "needle"),
    [('map = ""', "config 'c.toml'.map must be a non-empty string"),
     ("seed = -1", "config 'c.toml'.seed must be an integer in 0.."),
     ('mapp = "std"', "unknown key 'mapp' in config 'c.toml'"),
     ('[robots.2]\npolicy = "nearest"\nweight = 2', "config 'c.toml'.robots.2 takes only 'policy"),
     ('[robots.2]\npolcy = "a.onnx"', "robots.2 takes only 'policy = \"file.onnx\"': unknown key 'polcy'"),
     ('[robots.2]\npolicy = 3', "config 'c.toml'.robots.2.policy must be a string")],
    ids=["empty-map", "negative-seed", "unknown-key", "robot-table-key", "robot-table-typo", "robot-policy-type"],
)
def test_a_bad_config_value_is_one_line_naming_the_key(tmp_path: Path, monkeypatch, text: str, needle: str) -> None:
    from deploy.config import load_toml, run_config_from_dict

    monkeypatch.chdir(tmp_path)
    Path("c.toml").write_text(text + "\n")
    with pytest.raises(InputError, match=re.escape(needle)) as exc:
        run_config_from_dict(load_toml("c.toml"), "config 'c.toml'")
    assert "\n" not in str(exc.value)


def test_a_policy_flag_without_a_file_is_refused() -> None:
    """``--policy 2=`` named no policy: robot 2 ran the default (as an empty [robots.2] policy did)."""
    from deploy.config import parse_policy_overrides

    for item in ("=a.onnx", "x=a.onnx"):
        with pytest.raises(InputError, match=re.escape(f"--policy {item!r}: ") + ".*give K=PATH with K a follower's id"):
            parse_policy_overrides([item])
    assert parse_policy_overrides(["2=a.onnx", "b.onnx"]) == {2: "a.onnx", -1: "b.onnx"}
    # a blank file, bare or for one robot, ran the default policy in sim and launch alike
    for item in ("", " ", "2=", "2= "):
        with pytest.raises(InputError, match=re.escape(f"--policy {item!r} names no policy")):
            parse_policy_overrides([item])


def test_a_policy_flag_whose_robot_id_is_no_id_names_the_form_unless_it_is_a_file(tmp_path, monkeypatch) -> None:
    """``--policy my=p.onnx`` said "use ROBOT=FILE"; it names the form, the team's follower ids
    and that robot 0 leads. A bare policy file whose path holds '=' (``runs/lr=1e-3/best.onnx``,
    as sweeps name folders) was refused the same way: an existing file is taken as a bare PATH
    for every follower. ``./3=a.onnx`` names a file called ``3=a.onnx``."""
    from deploy.config import parse_policy_overrides

    monkeypatch.chdir(tmp_path)
    for item, before in (("my=p.onnx", "'my' before '=' is no robot id"), ("=x", "nothing before '='"),
                         ("1_0=p.onnx", "'1_0' before '=' is no robot id"), ("-1=p.onnx", "'-1' before")):
        with pytest.raises(InputError) as exc:
            parse_policy_overrides([item], n_robots=5)
        assert str(exc.value).startswith(f"--policy {item!r}: {before}")
        assert ("give K=PATH with K a follower's id, 1..4 (robot 0 is the leader), e.g. --policy 2=a.onnx, or a bare "
                f"PATH for every follower (no file {item!r} exists)") in str(exc.value)
    with pytest.raises(InputError, match=re.escape("--policy '3=' names no policy for robot 3; give K=PATH with K a "
                                                   "follower's id, 1..4 (robot 0 is the leader), e.g. --policy 3=a.onnx")):
        parse_policy_overrides(["3="], n_robots=5)
    (tmp_path / "lr=1e-3").mkdir()
    (tmp_path / "lr=1e-3" / "best.onnx").write_bytes(b"x")
    (tmp_path / "3=a.onnx").write_bytes(b"x")
    assert parse_policy_overrides(["lr=1e-3/best.onnx"]) == {-1: "lr=1e-3/best.onnx"}
    assert parse_policy_overrides(["shield:lr=1e-3/best.onnx"]) == {-1: "shield:lr=1e-3/best.onnx"}
    assert parse_policy_overrides(["./3=a.onnx", "3=a.onnx"]) == {-1: "./3=a.onnx", 3: "a.onnx"}


@pytest.mark.parametrize(("table", "says"), [
    ('[episode]\npacing = "x"', "config 'c.toml'.episode: pacing must be 'off', 'leader' or 'all', got 'x'"),
    ("[episode.sensor]\nrange = -1", "config 'c.toml'.episode: sensor range must be in (0, 500.0] cells, got -1.0"),
    ("[episode.comm]\nrho = 0", "config 'c.toml'.episode: comm range rho must be finite and > 0, got 0.0"),
], ids=["pacing", "sensor", "rho"])
def test_a_bad_episode_value_in_a_config_names_the_file_not_a_flag(tmp_path: Path, monkeypatch, table, says) -> None:
    from deploy.config import load_toml, run_config_from_dict

    monkeypatch.chdir(tmp_path)
    Path("c.toml").write_text(table + "\n")
    with pytest.raises(InputError) as exc:
        run_config_from_dict(load_toml("c.toml"), "config 'c.toml'")
    assert str(exc.value) == says


def test_a_bad_runtime_flag_names_the_flag(tmp_path: Path) -> None:
    from swarm.commands.launch import build_plan

    # a wait past the cap of --start-timeout and --join-timeout: 1e300 waited for the robots for good
    for bad, says in (("1e300", "got 1e+300"), ("3601", "got 3601.0"), ("nan", "finite number > 0, got nan"),
                      ("inf", "finite number > 0, got inf"), ("-1", "finite number > 0, got -1.0")):
        with pytest.raises(InputError, match=rf"^--ready-timeout must be a .*{re.escape(says)}$"):
            build_plan(_launch_args(["--robots", "2", "--ready-timeout", bad, "--out", str(tmp_path / "r")]))
    cfg, _ = build_plan(_launch_args(["--robots", "2", "--ready-timeout", "3600", "--out", str(tmp_path / "r"),
                                      "--no-record"]))
    assert cfg.runtime.ready_timeout == 3600.0
    with pytest.raises(InputError, match=r"^--lost-timeout must be a number of seconds in \[0, 3600\] .*got -2.0$"):
        build_plan(_launch_args(["--robots", "2", "--lost-timeout", "-2", "--out", str(tmp_path / "r")]))
    cfg, plan = build_plan(_launch_args(["--robots", "2", "--mode", "realtime", "--lost-timeout", "0",
                                         "--out", str(tmp_path / "r"), "--no-record"]))
    assert cfg.runtime.lost_timeout == 0.0  # 0: the world waits to its tick cap
    assert float(plan.world_args[plan.world_args.index("--lost-timeout") + 1]) == 0.0  # and the world is told

    with pytest.raises(InputError, match=r"^--latency-ms must be a finite number >= 0"):
        build_plan(_launch_args(["--robots", "2", "--latency-ms", "-1", "--out", str(tmp_path / "r")]))
    # a bad value is named as such in lockstep too (not taken for a delay that lockstep refuses)
    for bad in ("inf", "nan"):
        with pytest.raises(InputError, match=rf"^--latency-ms must be a finite number >= 0, got {bad}"):
            build_plan(_launch_args(["--robots", "2", "--latency-ms", bad, "--out", str(tmp_path / "r")]))
    # a per-hop delay past the tick cap: the run went on and no robot heard another (accepted, said nothing)
    for argv, says in ((["--latency-ticks", "2000000000"], r"--latency-ticks 2000000000 .* cap \(3000\)"),
                       (["--latency-ticks", "300", "--max-ticks", "300"], r"--latency-ticks 300 .* cap \(300\)")):
        with pytest.raises(InputError, match=rf"^{says}: no datagram would ever arrive"):
            build_plan(_launch_args(["--robots", "2", *argv, "--out", str(tmp_path / "r")]))
    cfg, _ = build_plan(_launch_args(["--robots", "2", "--latency-ticks", "299", "--max-ticks", "300",
                                      "--out", str(tmp_path / "r"), "--no-record"]))
    assert cfg.runtime.latency_ticks == 299
    # the same on the clock: a 2 s realtime episode with 100 s per hop ran to its end with
    # 0 delivered and every copy in flight, and said nothing
    realtime = ["--robots", "2", "--mode", "realtime", "--rate", "50", "--max-ticks", "100"]
    for ms in ("100000", "2000"):
        with pytest.raises(InputError, match=rf"^--latency-ms {ms} is not below the episode's length \(100 ticks at 50 "
                                             r"ticks/s = 2 s\): no datagram would ever arrive"):
            build_plan(_launch_args([*realtime, "--latency-ms", ms, "--out", str(tmp_path / "r")]))
    cfg, _ = build_plan(_launch_args([*realtime, "--latency-ms", "1999", "--out", str(tmp_path / "r"), "--no-record"]))
    assert cfg.runtime.latency_ms == 1999


def test_the_world_is_told_the_per_robot_policy_flags(tmp_path: Path) -> None:
    """The world records who runs what (its metrics' deciders): it must see the overrides."""
    from swarm.commands.launch import build_plan

    _, plan = build_plan(_launch_args(["--robots", "3", "--decider", "greedy-conn", "--policy", "2=nearest",
                                         "--out", str(tmp_path / "r"), "--no-record"]))
    wa = list(plan.world_args)
    assert "--policy=2=nearest" in wa
    import argparse

    from swarm.commands import world

    p = argparse.ArgumentParser()
    world.add_arguments(p)
    from swarm.runargs import run_config_from_args

    wcfg = run_config_from_args(p.parse_args(wa))
    assert {i: wcfg.decider_for(i) for i in (1, 2)} == {1: "greedy-conn", 2: "nearest"}


def test_the_readme_config_example_is_a_valid_config() -> None:
    import tomllib

    from deploy.config import run_config_from_dict

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    block = readme.split("```toml\n", 1)[1].split("```", 1)[0]
    cfg = run_config_from_dict(tomllib.loads(block), "README.md")
    assert cfg.robot_policies == {2: "policy/checkpoints/default.onnx"}
    assert (cfg.runtime.mode, cfg.runtime.rate, cfg.runtime.loss) == ("realtime", 20.0, 0.05)


def test_lockstep_refuses_a_wall_clock_latency_and_seeds_fit_the_messages(tmp_path: Path, monkeypatch) -> None:
    from deploy.config import MAX_SEED, load_toml, run_config_from_dict
    from swarm.commands.launch import build_plan

    with pytest.raises(InputError, match=r"latency_ms \(--latency-ms\) is a wall-clock delay"):
        build_plan(_launch_args(["--robots", "2", "--latency-ms", "30", "--out", str(tmp_path / "r")]))
    monkeypatch.chdir(tmp_path)
    Path("c.toml").write_text("[runtime]\nlatency_ms = 30.0\n")
    with pytest.raises(InputError, match="wall-clock"):
        build_plan(_launch_args(["--config", "c.toml", "--robots", "2", "--out", str(tmp_path / "r")]))
    cfg, plan = build_plan(_launch_args(["--config", "c.toml", "--robots", "2", "--mode", "realtime",
                                         "--out", str(tmp_path / "r"), "--no-record"]))
    assert cfg.runtime.latency_ms == 30.0 and plan.mode == "realtime"
    # a rate is a realtime setting: in lockstep it would be ignored, from a flag or from the config
    with pytest.raises(InputError, match=r"^--rate is for realtime mode only"):
        build_plan(_launch_args(["--robots", "2", "--rate", "5", "--out", str(tmp_path / "r")]))
    Path("r.toml").write_text("[runtime]\nrate = 20\n")
    with pytest.raises(InputError, match=r"^rate = 20 in the config's \[runtime\] is for realtime mode only"):
        build_plan(_launch_args(["--config", "r.toml", "--robots", "2", "--out", str(tmp_path / "r")]))
    cfg, plan = build_plan(_launch_args(["--config", "r.toml", "--robots", "2", "--mode", "realtime",
                                         "--out", str(tmp_path / "r"), "--no-record"]))
    assert (cfg.runtime.rate, plan.mode, plan.rate) == (20.0, "realtime", 20.0)
    Path("r10.toml").write_text("[runtime]\nrate = 10\n")  # the default's value, written: was taken silently
    with pytest.raises(InputError, match=r"^rate = 10 in the config's \[runtime\] is for realtime mode only"):
        build_plan(_launch_args(["--config", "r10.toml", "--robots", "2", "--out", str(tmp_path / "r")]))
    Path("m.toml").write_text('[runtime]\nmode = "lockstep"\nloss = 0.1\n')  # no rate: lockstep as it says
    assert build_plan(_launch_args(["--config", "m.toml", "--robots", "2", "--out", str(tmp_path / "r"),
                                    "--no-record"]))[1].mode == "lockstep"
    with pytest.raises(InputError, match=f"--seed must be in 0..{MAX_SEED}"):
        build_plan(_launch_args(["--robots", "2", "--seed", str(MAX_SEED + 1), "--out", str(tmp_path / "r")]))
    Path("s.toml").write_text(f"seed = {MAX_SEED + 1}\n")
    with pytest.raises(InputError, match="seed must be an integer in"):
        run_config_from_dict(load_toml("s.toml"))


def test_a_config_files_relative_policy_and_map_paths_are_found_next_to_it(tmp_path: Path, monkeypatch) -> None:
    import numpy as np

    from deploy.config import load_toml, run_config_from_dict

    cfg_dir = tmp_path / "exp"
    cfg_dir.mkdir()
    (cfg_dir / "a.onnx").write_bytes(b"x")
    free = np.zeros((20, 20), bool)
    np.save(cfg_dir / "room.npy", free)
    (cfg_dir / "run.toml").write_text('map = "room.npy"\ndecider = "shield:a.onnx"\n[robots.2]\npolicy = "a.onnx"\n'
                                      '[robots.3]\npolicy = "elsewhere.onnx"\n[episode]\nn_robots = 4\n')
    monkeypatch.chdir(tmp_path)  # not the config's folder
    cfg = run_config_from_dict(load_toml(cfg_dir / "run.toml"), base=cfg_dir)
    assert cfg.map == str(cfg_dir / "room.npy")
    assert cfg.decider == f"shield:{cfg_dir / 'a.onnx'}"
    assert cfg.robot_policies == {2: str(cfg_dir / "a.onnx"), 3: "elsewhere.onnx"}  # not next to it: as written
    plain = run_config_from_dict({"map": "std", "decider": "greedy-conn"}, base=cfg_dir)
    assert (plain.map, plain.decider) == ("std", "greedy-conn")
    (cfg_dir / "greedy-conn").write_text("x")  # a file of a decider's name: the name is still the decider
    (cfg_dir / "std").write_text("x")
    plain = run_config_from_dict({"map": "std", "decider": "greedy-conn"}, base=cfg_dir)
    assert (plain.map, plain.decider) == ("std", "greedy-conn")
    # ~ is the home folder (no shell reads a config): "~/m.npy" said "not found"
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    home = run_config_from_dict({"map": "~/m.npy", "decider": "shield:~/p.onnx", "robots": {"2": {"policy": "~/q.pt"}},
                                 "episode": {"n_robots": 3}}, base=cfg_dir)
    assert (home.map, home.decider) == (str(tmp_path / "home" / "m.npy"), f"shield:{tmp_path / 'home' / 'p.onnx'}")
    assert home.robot_policies == {2: str(tmp_path / "home" / "q.pt")}


@pytest.mark.parametrize(("code", "text"), [(0, "exited with code 0"), (1, "exited with code 1"),
                                            (130, "exited with code 130 (stopped by SIGINT)"),
                                            (143, "exited with code 143 (stopped by SIGTERM)"),
                                            (-9, "killed by SIGKILL"), (None, "running")])
def test_a_childs_end_is_told_in_words(code, text, tmp_path: Path) -> None:
    from deploy.launcher import Child

    c = Child("robot-3", "robot", 3, ["x"], tmp_path / "robot-3.log", returncode=code)
    assert c.describe_exit() == text


def test_launch_hands_the_world_every_run_setting_it_was_given() -> None:
    """Each run flag of ``swarm launch`` reaches ``swarm world`` (``--reconnect`` once did not:
    a launched run silently used the straight rule), so the world builds the run config the
    launcher validated."""
    import argparse

    from swarm.commands import launch, world
    from swarm.runargs import add_run_arguments, run_config_from_args, runtime_from_args

    given = {"--robots": "4", "--map": "maze", "--size": "40", "--seed": "3", "--decider": "nearest",
             "--rho": "9.5", "--comm-model": "los", "--los": "exact", "--sensor-range": "7", "--lidar": "exact",
             "--pacing": "leader", "--reconnect": "walk", "--max-ticks": "500", "--ready-timeout": "30", "--loss": "0.1",
             "--latency-ticks": "2", "--bitrate": "4000"}
    probe = argparse.ArgumentParser()
    add_run_arguments(probe)
    run_flags = {a.option_strings[0] for a in probe._actions if a.option_strings and a.dest not in ("help", "config")}
    assert run_flags <= set(given), f"give this test the new run flags too: {sorted(run_flags - set(given))}"
    lp = argparse.ArgumentParser()
    launch.add_arguments(lp)
    a = lp.parse_args([x for kv in given.items() for x in kv])
    cfg = runtime_from_args(a, run_config_from_args(a))
    wp = argparse.ArgumentParser()
    world.add_arguments(wp)
    w = wp.parse_args([*launch.world_args(a, cfg), "--run", "r"])
    got = runtime_from_args(w, run_config_from_args(w))
    assert got.episode == cfg.episode and got.episode.reconnect == "walk" and got.episode.sensor.rays == "exact"
    assert got.episode.comm.los == "exact"
    assert (got.map, got.seed, got.decider) == (cfg.map, cfg.seed, cfg.decider)
    assert (got.runtime.loss, got.runtime.latency_ticks, got.runtime.bitrate, got.runtime.ready_timeout) == \
        (cfg.runtime.loss, cfg.runtime.latency_ticks, cfg.runtime.bitrate, cfg.runtime.ready_timeout)
    # a bare --policy (every follower) and a robot's: the world gets the team's as --decider, once
    given.pop("--decider")
    a = lp.parse_args([x for kv in given.items() for x in kv] + ["--policy", "greedy", "--policy", "2=nearest"])
    cfg = runtime_from_args(a, run_config_from_args(a))
    w = wp.parse_args([*launch.world_args(a, cfg), "--run", "r"])
    got = runtime_from_args(w, run_config_from_args(w))  # it was refused: --decider and a bare --policy
    assert (got.decider, got.robot_policies) == (cfg.decider, cfg.robot_policies) == ("greedy", {2: "nearest"})


def test_the_world_gets_a_map_that_starts_with_a_dash_and_a_bare_policy_over_the_configs_tables(tmp_path) -> None:
    """``launch --map=-x.npy``: the world was given ``--map -x.npy`` and took the file for a
    flag (exit 2 before listening, a half-made run folder). A bare ``--policy`` is every
    follower's: the config's [robots.N] tables too, in sim, launch and the world alike."""
    import argparse

    from swarm.commands import launch, world
    from swarm.runargs import run_config_from_args, runtime_from_args

    conf = tmp_path / "p.toml"
    conf.write_text('decider = "greedy-conn"\n[episode]\nn_robots = 4\n[robots.2]\npolicy = "nearest"\n')
    lp, wp = argparse.ArgumentParser(), argparse.ArgumentParser()
    launch.add_arguments(lp)
    world.add_arguments(wp)
    a = lp.parse_args(["--map=-x.npy", "--config", str(conf), "--policy", "hungarian", "--policy", "3=greedy"])
    cfg = runtime_from_args(a, run_config_from_args(a))
    assert {i: cfg.decider_for(i) for i in (1, 2, 3)} == {1: "hungarian", 2: "hungarian", 3: "greedy"}
    w = wp.parse_args([*launch.world_args(a, cfg), "--run", "r"])
    got = run_config_from_args(w)
    assert got.map == "-x.npy" and {i: got.decider_for(i) for i in (1, 2, 3)} == {i: cfg.decider_for(i) for i in (1, 2, 3)}
    a = lp.parse_args(["--config", str(conf)])  # no bare --policy: the table stands
    assert run_config_from_args(a).decider_for(2) == "nearest"


def test_the_nodes_get_a_run_id_and_paths_that_start_with_a_dash() -> None:
    """``launch --run=-x`` and ``launch --out=-runs``: the world was given ``--run -x`` and
    ``--json -runs/...`` and took them for flags (exit 2 before listening, a half-made run
    folder); a robot's policy file ``-a.onnx`` likewise. Every value goes as FLAG=VALUE."""
    import argparse

    from swarm.commands import robot, world

    plan = LaunchPlan(run="-x", n_robots=2, robot_policies={1: "-a.onnx"}, parts_dir="-runs/-x/parts",
                      secrets_dir="-runs/-x/secrets")
    wp, rp = argparse.ArgumentParser(), argparse.ArgumentParser()
    world.add_arguments(wp)
    robot.add_arguments(rp)
    w = wp.parse_args(world_cmd_default(plan, 7447, Path("-runs/-x/metrics.json"))[4:])
    assert (w.run, w.json, w.tape) == ("-x", "-runs/-x/metrics.json", "-runs/-x/parts/world.tape")
    assert (w.auth_dictionary, w.acl) == ("-runs/-x/secrets/router.dict", "-runs/-x/secrets/acl.json")
    r = rp.parse_args(robot_cmd_default(plan, 1, "tcp/127.0.0.1:7447")[4:])
    assert (r.id, r.run, r.policy, r.tape) == (1, "-x", "-a.onnx", "-runs/-x/parts/robot-1.tape")
    live = LaunchPlan(run="-x", n_robots=1, parts_dir="-p", rerun_url="rerun+http://127.0.0.1:9876/proxy")
    assert rp.parse_args(robot_cmd_default(live, 0, "tcp/127.0.0.1:7447")[4:]).save == "-p/robot-0.rrd"


@pytest.mark.parametrize(("text", "path", "says"), [
    ('[robots.2]\npolicy = ""\n', None, "robots.2.policy is empty"),  # sim ran the default, launch greedy-conn
    ('decider = ""\n', None, "decider is empty"),  # sim ran the default unasked
    ('decider = " "\n', None, "decider is empty"),  # and launch's world refused the --decider it was given
    (None, "", "--config '' is an empty path"),  # ran the defaults
    (None, "/dev/null", "is not a regular file"),  # said "not found"
])
def test_an_empty_policy_table_and_a_config_that_is_no_file_are_refused(tmp_path, text, path, says) -> None:
    from swarm.runargs import run_config_from_args
    from worldsim.errors import InputError

    if text is not None:
        path = str(tmp_path / "c.toml")
        Path(path).write_text(text)
    with pytest.raises(InputError, match=re.escape(says)):
        run_config_from_args(_launch_args(["--config", path]))


def test_the_exits_line_shows_a_signal_as_a_shell_does() -> None:
    from swarm.commands.launch import _exit_text

    assert [_exit_text(c) for c in (0, 1, 130, -9, -15)] == ["0", "1", "130", "137 (SIGKILL)", "143 (SIGTERM)"]


@pytest.mark.parametrize(("flags", "needle"), [
    (["--viewer", "--serve-web"], "--viewer opens the native Rerun viewer and --serve-web serves the web one"),
    (["--serve-web", "--rerun-url", "rerun+http://127.0.0.1:9876/proxy"], "--rerun-url streams to a viewer"),
    (["--viewer", "--rerun-url", "rerun+http://127.0.0.1:9876/proxy"], "and --viewer starts one"),
])
def test_two_viewer_flags_that_ask_for_different_viewers_are_refused(tmp_path: Path, flags, needle) -> None:
    """--viewer --serve-web served the web viewer and said so; --serve-web --rerun-url dropped the url."""
    from swarm.commands.launch import build_plan
    from worldsim.errors import InputError

    with pytest.raises(InputError, match="give one") as got:
        build_plan(_launch_args(["--robots", "2", "--out", str(tmp_path / "r"), *flags]))
    assert needle in str(got.value)
    assert not (tmp_path / "r").exists()


def test_the_exits_line_groups_robots_that_ended_alike() -> None:
    """A failed run of 64 robots listed all 65 processes' exits on one line."""
    from swarm.commands.launch import exits_text

    big = {"world": 1, **{f"robot-{i}": 3 if i < 30 else 0 for i in range(64)}}
    assert exits_text(big) == "world=1; robots 0-29=3; robots 30-63=0"
    assert exits_text({"world": 0, "robot-0": 0, "robot-1": -9, "robot-2": 0}) == \
        "world=0; robots 0, 2=0; robot-1=137 (SIGKILL)"

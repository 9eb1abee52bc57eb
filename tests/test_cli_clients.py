"""``swarm status``, ``swarm policy set`` and ``swarm leader goto`` against an in-process
fake run: a Zenoh router (the "world", with a subscriber on ``world/control``) and one client
session serving every fake robot's ``status`` and ``policy`` queryables from a thread.

Loopback only, scouting off, a free port per test; every session is closed.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from deploy.runs import LatestRun, now_iso, write_latest
from swarm import cli
from swarm.keys import Keys
from swarm.messages import (
    Ack,
    LeaderGoto,
    MessageError,
    Metrics,
    PolicySwap,
    RobotStatus,
    decode,
    encode,
)
from swarm.transport import Router, client_config, loopback_endpoint

pytestmark = pytest.mark.timeout(60)

RUN = "fake-run"


class FakeRun:
    """A router + robots answering queryables; records policy swaps and control puts."""

    def __init__(self, robots: tuple[int, ...] = (2, 0, 1), world: bool = True) -> None:
        self.endpoint = loopback_endpoint()
        self.keys = Keys(RUN)
        self.router = Router([self.endpoint]).open()
        self.session = zenoh.open(client_config([self.endpoint]))
        self.swaps: list[tuple[int, str]] = []
        self.controls: list[bytes] = []
        self.malformed: set[int] = set()
        self.stuck: set[int] = set()  # robots whose queries are never taken (a hung robot)
        self.info_override = None  # a WorldInfo to answer world/info with instead
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._queryables: list[tuple[str, int, zenoh.Queryable]] = []
        for rid in robots:
            for kind in ("status", "policy"):
                key = self.keys.robot_key(kind, rid)
                self._queryables.append((kind, rid, self.session.declare_queryable(
                    key, zenoh.handlers.FifoChannel(16))))
        # the world side: a subscriber whose callback only copies the bytes, and world/info
        # (a 3-robot team on a 40 x 30 map: 40 columns, 30 rows)
        self._sub = (self.router.session.declare_subscriber(self.keys.control, self._on_control)
                     if world else None)
        self._control_q = (self.router.session.declare_queryable(self.keys.control, self._on_control_query)
                           if world else None)
        self._info = (self.router.session.declare_queryable(f"{self.keys.prefix}/world/info", self._on_info)
                      if world else None)
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()
        self._wait_declared(set(robots), world)

    def _wait_declared(self, robots: set[int], world: bool) -> None:
        """Until another client of the router gets an answer from every queryable: their
        declarations have reached it (the subscriber and the world's queryables are the
        router's own, so they are there at once)."""
        from swarm.transport import query

        probe = zenoh.open(client_config([self.endpoint]))
        try:
            deadline = time.monotonic() + 20
            while True:
                answered = {kind: {int(r.key.split("/")[-2]) for r in query(probe, self.keys.robot_wildcard(kind),
                                                                             b"?" if kind == "policy" else None,
                                                                             timeout_s=1.0) if not r.error}
                            for kind in ("status", "policy")}
                info = not world or any(not r.error for r in query(probe, f"{self.keys.prefix}/world/info",
                                                                   timeout_s=1.0))
                if answered["status"] == answered["policy"] == robots and info:
                    return
                assert time.monotonic() < deadline, f"the fake run's queryables did not all answer: {answered}"
                time.sleep(0.01)
        finally:
            probe.close()

    def _on_info(self, query: zenoh.Query) -> None:
        import numpy as np

        from swarm.protocol import WorldInfo

        info = WorldInfo(run=RUN, mode="lockstep", episode=json.dumps({"n_robots": 3}), seed=0, height=30, width=40,
                         starts=np.zeros((3, 2), np.int32), deciders="{}")
        query.reply(f"{self.keys.prefix}/world/info", encode(self.info_override or info))  # its own key, as the world

    def _on_control(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.controls.append(sample.payload.to_bytes())

    def _on_control_query(self, query: zenoh.Query) -> None:
        """As the world node answers a goto: taken, or refused for the wall cell (7, 5)."""
        payload = query.payload.to_bytes() if query.payload is not None else b""
        with self._lock:
            self.controls.append(payload)
        g = decode(payload, LeaderGoto)
        ok = (g.x, g.y) != (7, 5)
        query.reply(query.key_expr, encode(Ack(ok=ok, detail=f"goto x={g.x} y={g.y} taken at tick 3" if ok
                                               else "cell x=7 y=5 is outside the map")))

    def _serve(self) -> None:
        while not self._stop.is_set():
            idle = True
            for kind, rid, q in self._queryables:
                if rid in self.stuck:
                    continue
                query = q.try_recv()
                if query is None:
                    continue
                idle = False
                key = self.keys.robot_key(kind, rid)
                with query:
                    if kind == "status":
                        if rid in self.malformed:
                            query.reply(key, b"\x92\x01")
                            continue
                        goal = {} if rid == 1 else {"goal_row": 20 + rid, "goal_col": 30 + rid}  # 1 has not decided
                        st = RobotStatus(robot=rid, policy_kind="onnx", policy_path=f"/p/r{rid}.onnx",
                                         tick=10 + rid, peers=((rid + 1, 1),),
                                         counters={"received": 5 * rid, "sent": rid, "dropped_malformed": 0,
                                                   "decisions": 7}, row=3 + rid, col=4, path_left=2 * rid, **goal)
                        query.reply(key, encode(st))
                    else:
                        try:
                            swap = decode(query.payload.to_bytes(), PolicySwap)
                        except (MessageError, AttributeError):
                            query.reply(key, encode(Ack(ok=False, detail="bad request")))
                            continue
                        with self._lock:
                            self.swaps.append((rid, swap.path))
                        ok = not swap.path.endswith("refuse.onnx")
                        detail = f"loaded {swap.path}" if ok else f"cannot load {swap.path}: not a policy"
                        query.reply(key, encode(Ack(ok=ok, detail=detail)))
            if idle:
                time.sleep(0.002)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        for _, _, q in self._queryables:
            q.undeclare()
        if self._info is not None:
            self._info.undeclare()
            self._control_q.undeclare()
        self.session.close()
        self.router.close()


@pytest.fixture
def fake() -> Iterator[FakeRun]:
    f = FakeRun()
    try:
        yield f
    finally:
        f.close()


def target(f: FakeRun) -> list[str]:
    return ["--run", RUN, "--connect", f.endpoint]


def main(capsys, *argv: str) -> tuple[int, str, str]:
    rc = cli.main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


# ---------------------------------------------------------------------------------------
# swarm status
# ---------------------------------------------------------------------------------------


def test_status_json_lists_every_robot_sorted(fake: FakeRun, capsys) -> None:
    rc, out, err = main(capsys, "status", *target(fake), "--json")
    assert rc == 0, err
    data = json.loads(out)
    assert data["run"] == RUN and data["connect"] == fake.endpoint
    assert [r["robot"] for r in data["robots"]] == [0, 1, 2]
    r2 = data["robots"][2]
    assert r2 == {"robot": 2, "policy_kind": "onnx", "policy_path": "/p/r2.onnx", "tick": 12,
                  "pose": [5, 4], "goal": [22, 32], "path_left": 4,
                  "peers": [[3, 1]], "counters": {"received": 10, "sent": 2, "dropped_malformed": 0,
                                                   "decisions": 7}}
    assert data["robots"][1]["goal"] is None and data["robots"][1]["pose"] == [4, 4]


def test_status_table(fake: FakeRun, capsys, monkeypatch) -> None:
    monkeypatch.setenv("COLUMNS", "200")
    rc, out, err = main(capsys, "status", *target(fake))
    assert rc == 0, err
    assert f"run {RUN}: 3 robot(s)" in out
    rows = [ln for ln in out.splitlines() if "/p/r" in ln]
    assert [int(ln.split("│")[1]) for ln in rows] == [0, 1, 2]
    cells = [c.strip() for c in rows[1].split("│")[1:-1]]
    assert cells == ["1", "onnx /p/r1.onnx", "11", "4,4", "-", "2", "2", "5", "1", "0", "decisions=7"]
    assert [c.strip() for c in rows[2].split("│")[1:-1]][3:6] == ["5,4", "22,32", "4"]


def test_status_finds_the_live_run_in_latest_json(fake: FakeRun, capsys, tmp_path: Path) -> None:
    root = tmp_path / "runs"
    write_latest(root, LatestRun(RUN, fake.endpoint, now_iso(), {"launcher": os.getpid()}))
    rc, out, err = main(capsys, "status", "--runs-dir", str(root), "--json")
    assert rc == 0, err
    assert len(json.loads(out)["robots"]) == 3


def test_status_reports_a_malformed_reply_and_shows_the_rest(fake: FakeRun, capsys) -> None:
    fake.malformed.add(1)
    rc, out, err = main(capsys, "status", *target(fake), "--json")
    assert rc == 0
    data = json.loads(out)
    assert [r["robot"] for r in data["robots"]] == [0, 2]
    assert data["bad_reply"] == [1] and data["missing"] == []  # it answered: not "no answer"
    assert "malformed reply" in err and "robot/1/status" in err


def test_status_without_a_live_run(capsys, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("SWARM_RUNS_DIR", raising=False)
    rc, _, err = main(capsys, "status")
    assert rc == 1  # no ./runs here (a new terminal in another folder): it says where it looked
    assert err.strip() == (f"swarm status: error: no live run found: there is no {tmp_path / 'runs' / 'latest.json'}; "
                           "start one with `swarm launch`, or run this from the folder it was started in "
                           "(or pass --runs-dir), or pass --connect/--run")
    # a latest.json whose launcher is gone is stale
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait(timeout=10)
    write_latest(tmp_path / "runs", LatestRun("old", "tcp/127.0.0.1:9", now_iso(), {"launcher": dead.pid}))
    rc, _, err = main(capsys, "status")
    assert rc == 1 and "no live run found" in err
    # nothing listening at the endpoint
    ep = loopback_endpoint()
    rc, _, err = main(capsys, "status", "--run", RUN, "--connect", ep)
    assert rc == 1 and len(err.strip().splitlines()) == 1
    assert f"no run answers at {ep}: no zenoh router there (nothing listens, or what does is not one), or its router " \
           "wants a login: pass --credentials" in err


def test_the_client_commands_give_up_on_a_listener_that_is_not_a_router_within_their_timeout(capsys) -> None:
    """A port where something else listens (it accepts and never answers zenoh's handshake):
    zenoh alone would wait 10 s for the handshake whatever --timeout says."""
    import socket
    import time

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        for argv in (["status"], ["leader", "goto", "1", "1"], ["policy", "set", "--robot", "1", "nearest"]):
            t0 = time.monotonic()
            rc, _, err = main(capsys, *argv, "--run", RUN, "--connect", ep, "--timeout", "1")
            waited = time.monotonic() - t0
            assert rc == 1 and f"no run answers at {ep}: no zenoh router there" in err, (argv, err)
            assert waited < 6, (argv, waited)  # 1 s handshake (+ start-up), not zenoh's 10 s


def test_status_lists_the_robots_that_do_not_answer(capsys, monkeypatch) -> None:
    f = FakeRun(robots=(0, 2))  # robot 1 of the 3 died
    try:
        rc, out, err = main(capsys, "status", *target(f), "--json")
        assert rc == 0, err
        data = json.loads(out)
        assert data["team"] == 3 and data["missing"] == [1]
        assert [r["robot"] for r in data["robots"]] == [0, 2]
        monkeypatch.delenv("COLUMNS", raising=False)  # piped, as here: one line per row, not wrapped at 80
        rc, out, err = main(capsys, "status", *target(f))
        assert rc == 0, err
    finally:
        f.close()
    assert f"run {RUN}: 2 of 3 robot(s) answered" in out
    row = next(ln for ln in out.splitlines() if "no answer" in ln)
    assert [c.strip() for c in row.split("│")[1:3]] == ["1", "no answer (dead, hung, or not joined yet)"]
    ids = [c.split("│")[1].strip() for c in out.splitlines() if c.startswith("│")]
    assert ids == ["0", "1", "2"], out  # in id order, the one that did not answer among them


def test_status_lists_a_hung_robot_as_not_answering(fake: FakeRun, capsys) -> None:
    fake.stuck.add(2)
    rc, out, err = main(capsys, "status", *target(fake), "--json", "--timeout", "0.5")
    assert rc == 0 and err == ""  # zenoh's timeout reply is not a "bad reply"
    assert json.loads(out)["missing"] == [2]


def test_status_without_the_world_node_says_what_it_cannot_list(capsys) -> None:
    f = FakeRun(robots=(0, 2), world=False)
    try:
        rc, out, err = main(capsys, "status", *target(f), "--json", "--timeout", "0.5")
    finally:
        f.close()
    assert rc == 0
    data = json.loads(out)
    assert data["team"] is None and data["missing"] == [] and len(data["robots"]) == 2
    assert "the world node of run fake-run did not answer" in err


def test_status_with_no_robot_answering(capsys) -> None:
    """No robot and no world: nothing answers (1). A world that answers with no robot yet (a
    run starting up, or one whose robots are all gone): every robot is a "no answer" row (0)."""
    f = FakeRun(robots=(), world=False)
    try:
        rc, _, err = main(capsys, "status", *target(f), "--timeout", "0.5")
    finally:
        f.close()
    assert rc == 1 and "no robot of run fake-run answered" in err
    f = FakeRun(robots=())
    try:
        rc, out, err = main(capsys, "status", *target(f), "--timeout", "0.5")
        rc_json, out_json, _ = main(capsys, "status", *target(f), "--timeout", "0.5", "--json")
    finally:
        f.close()
    assert rc == 0 and err == "", err
    assert "0 of 3 robot(s) answered" in out and out.count("no answer (dead, hung, or not joined yet)") == 3, out
    assert rc_json == 0 and json.loads(out_json)["missing"] == [0, 1, 2] and json.loads(out_json)["robots"] == []


@pytest.mark.parametrize(
    "argv",
    [["--run", "bad/run", "--connect", "tcp/127.0.0.1:1"],
     ["--run", "r", "--connect", "nonsense"],
     ["--run", "r", "--connect", "tcp/127.0.0.1:1", "--timeout", "0"]],
    ids=["bad-run", "bad-endpoint", "bad-timeout"],
)
def test_status_bad_input_exits_2(capsys, argv: list[str]) -> None:
    rc, _, err = main(capsys, "status", *argv)
    assert rc == 2 and len(err.strip().splitlines()) == 1


# ---------------------------------------------------------------------------------------
# swarm policy set
# ---------------------------------------------------------------------------------------


POLICY = Path(__file__).resolve().parents[1] / "policy" / "checkpoints" / "default.onnx"


def test_policy_set_sends_the_absolute_path_and_prints_the_ack(fake: FakeRun, capsys, tmp_path: Path,
                                                               monkeypatch) -> None:
    (tmp_path / "new.onnx").write_bytes(POLICY.read_bytes())
    monkeypatch.chdir(tmp_path)
    rc, out, err = main(capsys, "policy", "set", "--robot", "1", "new.onnx", *target(fake))
    assert rc == 0, err
    expected = str((tmp_path / "new.onnx").resolve())
    assert fake.swaps == [(1, expected)]
    assert out.strip() == f"loaded {expected}"
    assert err.strip() == (f"swarm policy set: note: robot 1 now runs {expected} without the connectivity shield; "
                           f"give shield:{expected} to keep it")
    rc, out, err = main(capsys, "policy", "set", "--robot", "1", "shield:new.onnx", *target(fake))
    assert rc == 0 and err == "" and fake.swaps[-1] == (1, f"shield:{expected}")


def test_policy_set_refused_exits_1(fake: FakeRun, capsys, tmp_path: Path) -> None:
    """A policy that loads here but that the robot refuses (say its host lacks the file)."""
    refused = tmp_path / "refuse.onnx"
    refused.write_bytes(POLICY.read_bytes())
    rc, _, err = main(capsys, "policy", "set", "--robot", "2", str(refused), *target(fake))
    assert rc == 1
    assert "robot 2 refused: cannot load" in err


def test_a_world_info_that_cannot_be_used_is_refused_by_the_clients_and_a_joining_robot(fake: FakeRun, capsys) -> None:
    """A world/info reply that decodes but does not parse (its episode not JSON): policy set
    died with a JSONDecodeError, a robot joining on it too. Now one line each: the client's
    exit 1, the robot's 2 after its join timeout, both naming the problem."""
    import numpy as np

    from swarm.protocol import WorldInfo

    fake.info_override = WorldInfo(run=RUN, mode="lockstep", episode="{not json", seed=0, height=30, width=40,
                                   starts=np.zeros((3, 2), np.int32), deciders="{}")
    rc, _, err = main(capsys, "policy", "set", "--robot", "1", "greedy", *target(fake))
    assert rc == 1 and fake.swaps == [], err
    assert len(err.strip().splitlines()) == 1 and "unusable info (its episode or deciders do not parse" in err, err
    r = subprocess.run([sys.executable, "-m", "swarm", "robot", "--id", "1", *target(fake), "--join-timeout", "3"],
                       capture_output=True, text=True, timeout=40)
    assert r.returncode == 2, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("swarm robot: error: run 'fake-run''s world info was unusable for 3 s (its episode"), last
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize("argv", [["status"], ["leader", "goto", "3", "3"], ["policy", "set", "--robot", "1", "greedy"]])
def test_a_client_of_a_run_nothing_answers_names_the_runs_that_do(fake: FakeRun, capsys, argv) -> None:
    """A mistyped --run said only that nothing of it answered: the error names the runs whose
    world nodes answer on that router (and a run that does answer is not named as another)."""
    rc, _, err = main(capsys, *argv, "--run", "typo", "--connect", fake.endpoint, "--timeout", "1")
    assert rc == 1, err
    assert len(err.strip().splitlines()) == 1 and "of run typo answered" in err, err
    assert err.rstrip().endswith("; this router has world nodes of run 'fake-run': check --run"), err


def test_status_of_a_run_nothing_answers_asks_the_router_for_other_runs_once(fake: FakeRun, capsys,
                                                                              monkeypatch) -> None:
    """`swarm status --run typo` asked the router for every run's world info twice (the team
    size's failed world_info threw its answer away, up to 1 s more on a router where another
    run's world is slow to answer), and a status whose world had gone asked once for nothing."""
    import swarm.transport

    real, asked = swarm.transport.world_runs, []

    def world_runs(*a, **k):
        asked.append(1)
        return real(*a, **k)

    monkeypatch.setattr(swarm.transport, "world_runs", world_runs)
    rc, _, err = main(capsys, "status", "--run", "typo", "--connect", fake.endpoint, "--timeout", "1")
    assert rc == 1 and err.rstrip().endswith("of run 'fake-run': check --run"), err
    assert len(asked) == 1, asked


def test_other_runs_hint() -> None:
    from swarm.keys import other_runs_hint

    assert other_runs_hint("a", []) == other_runs_hint("a", ["a"]) == ""
    assert other_runs_hint("a", ["b", "a"]) == "; this router has world nodes of run 'b': check --run"
    assert other_runs_hint("a", [f"r{k}" for k in range(10)] + ["a"]).endswith("of runs 'r0', 'r1', 'r2', 'r3', 'r4', 'r5', 'r6', 'r7' ...: check --run")


def test_policy_set_baseline_name(fake: FakeRun, capsys) -> None:
    rc, _, err = main(capsys, "policy", "set", "--robot", "1", "shield:nearest", *target(fake))
    assert rc == 0, err
    assert fake.swaps == [(1, "shield:nearest")]


def test_policy_set_default_sends_the_name(fake: FakeRun, capsys) -> None:
    """``default`` goes as the name, for the robot to load its own host's shipped policy; no
    note about the shield (the default has it)."""
    rc, _, err = main(capsys, "policy", "set", "--robot", "1", "default", *target(fake))
    assert rc == 0 and err == "", err
    assert fake.swaps == [(1, "default")]


def test_policy_set_bad_input_exits_2_and_sends_nothing(fake: FakeRun, capsys, tmp_path: Path) -> None:
    (tmp_path / "garbage.onnx").write_bytes(b"not a model")
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint")
    for path in (str(tmp_path / "missing.onnx"), "bogus-baseline", str(tmp_path), str(tmp_path / "garbage.onnx"),
                 str(tmp_path / "garbage.pt")):
        rc, _, err = main(capsys, "policy", "set", "--robot", "1", path, *target(fake))
        assert rc == 2, (path, err)
        assert len(err.strip().splitlines()) == 1
    (tmp_path / "weights.txt").write_text("x")
    rc, _, err = main(capsys, "policy", "set", "--robot", "1", str(tmp_path / "weights.txt"), *target(fake))
    assert rc == 2 and ".onnx, .pt or .pth" in err
    rc, _, err = main(capsys, "policy", "set", "--robot", "1", "/dev/null", *target(fake))
    assert rc == 2 and "is not a regular file" in err  # it is there: not "not found"
    rc, _, err = main(capsys, "policy", "set", "--robot", "-1", "nearest", *target(fake))
    assert rc == 2
    t0 = time.monotonic()
    rc, _, err = main(capsys, "policy", "set", "--robot", "9", "nearest", *target(fake))
    assert rc == 2 and "robot 9 is not in run fake-run's team (robots 0..2)" in err
    assert time.monotonic() - t0 < 5  # told by world/info, not by a robot that never answers
    rc, _, err = main(capsys, "policy", "set", "--robot", "0", "nearest", *target(fake))
    assert rc == 2 and "robot 0 is the leader" in err
    time.sleep(0.2)
    assert fake.swaps == []


def test_policy_set_to_a_robot_that_is_not_running_exits_1_at_once(capsys) -> None:
    f = FakeRun(robots=(0, 1))  # robot 2 of the 3 is not up
    try:
        rc, _, err = main(capsys, "policy", "set", "--robot", "2", "nearest", *target(f))
    finally:
        f.close()
    assert rc == 1
    # not the 10 s timeout (whose message says "within"): no robot serves the key, so the query ends at once
    assert "robot 2 of run fake-run is not running (nothing serves" in err and "within" not in err


def test_policy_set_to_a_robot_that_hangs_waits_out_the_timeout(fake: FakeRun, capsys) -> None:
    fake.stuck.add(2)
    rc, _, err = main(capsys, "policy", "set", "--robot", "2", "nearest", *target(fake), "--timeout", "1")
    assert rc == 1
    assert "robot 2 of run fake-run did not answer on" in err and "within 1 s (is it stuck?" in err


# ---------------------------------------------------------------------------------------
# swarm leader goto
# ---------------------------------------------------------------------------------------


def test_leader_goto_asks_world_control_and_prints_the_answer(fake: FakeRun, capsys) -> None:
    rc, out, err = main(capsys, "leader", "goto", "12", "25", *target(fake))
    assert rc == 0, err
    assert len(fake.controls) == 1
    assert decode(fake.controls[0], LeaderGoto) == LeaderGoto(x=12, y=25)
    assert out.strip() == "leader of run fake-run: goto x=12 y=25 taken at tick 3"


def test_leader_goto_the_world_refuses_exits_1_with_its_reason(fake: FakeRun, capsys) -> None:
    rc, out, err = main(capsys, "leader", "goto", "7", "5", *target(fake))
    assert rc == 1 and not out
    assert err.strip() == "swarm leader goto: the world refused the goto: cell x=7 y=5 is outside the map"


@pytest.mark.parametrize("xy", [("-1", "3"), ("3", "-4"), ("a", "3"), ("1.5", "2"), ("3", str(2**31))],
                         ids=["neg-x", "neg-y", "not-int", "float", "too-big"])
def test_leader_goto_bad_coordinates_exit_2(fake: FakeRun, capsys, xy: tuple[str, str]) -> None:
    rc, _, err = main(capsys, "leader", "goto", *xy, *target(fake))
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    time.sleep(0.1)
    assert fake.controls == []


def test_leader_goto_without_a_world_exits_1(capsys) -> None:
    f = FakeRun(robots=(), world=False)
    try:
        rc, _, err = main(capsys, "leader", "goto", "1", "2", *target(f), "--timeout", "0.5")
    finally:
        f.close()
    assert rc == 1 and "no world node of run fake-run answered" in err


def test_leader_goto_outside_the_map_exits_2_and_sends_nothing(fake: FakeRun, capsys) -> None:
    for xy in (("40", "3"), ("3", "30"), ("1000", "1000")):
        rc, _, err = main(capsys, "leader", "goto", *xy, *target(fake))
        assert rc == 2 and len(err.strip().splitlines()) == 1, err
        assert "outside run fake-run's map of 40 columns x 30 rows" in err
    rc, _, err = main(capsys, "leader", "goto", "39", "29", *target(fake))
    assert rc == 0, err
    assert [decode(c, LeaderGoto) for c in fake.controls] == [LeaderGoto(x=39, y=29)]


# ---------------------------------------------------------------------------------------
# the launch command's live progress (Zenoh subscriber, no callback)
# ---------------------------------------------------------------------------------------


def test_progress_reads_metrics(capsys) -> None:
    from swarm.commands.launch import Progress

    endpoint = loopback_endpoint()
    with Router([endpoint]) as router:
        progress = Progress(endpoint, RUN, 5, tty=False)
        try:
            assert progress.line().startswith("waiting for the first tick")
            progress.update()  # nothing yet: one "waiting" line
            extra = {"peers_mean": 2.25, "decisions": 4.0, "alive": 4.0}
            payload = encode(Metrics(17, 0.421, False, 2, extra))
            deadline, next_put = time.monotonic() + 3, 0.0
            while progress.last is None and time.monotonic() < deadline:
                if time.monotonic() >= next_put:  # again until heard: a put before the
                    router.session.put(Keys(RUN).metrics, payload)  # subscriber is known is lost
                    next_put = time.monotonic() + 0.1
                progress.update()
                time.sleep(0.01)
            assert progress.last is not None
            t_seen = time.monotonic()
            while time.monotonic() - t_seen < 1.2:  # non-TTY: at most one line a second
                progress.update()
                time.sleep(0.01)
        finally:
            progress.close()
    line = progress.line()
    assert line == "tick 17 | coverage  42.1% | connected no  | components 2 | peers 2.2 | alive 4/5"
    out = capsys.readouterr().out.splitlines()
    assert out == ["waiting for the first tick (0 s)", line]  # plain lines, no \r
    # no robot alive: no graph, so neither connected nor split (the engine calls it connected)
    progress.last = Metrics(250, 0.53, True, 0, {"peers_mean": 0.0, "alive": 0.0})
    assert progress.line() == "tick 250 | coverage  53.0% | connected -   | components 0 | peers 0.0 | alive 0/5"
    # an imperfect radio's counters, as the world publishes them (none with the ideal radio)
    progress.last = Metrics(9, 0.1, True, 1, {"peers_mean": 1.0, "alive": 2.0, "radio_delivered": 40.0,
                                             "radio_lost": 7.0, "radio_over_cap": 2.0})
    assert progress.line().endswith("| alive 2/5 | radio 40 delivered, 7 lost, 2 over cap")


@pytest.mark.parametrize(("argv", "env", "says"), [
    (["router", "--listen", "tcp/127.0.0.1:9", "--listen", "tcp/127.0.0.1:9"], {},
     "--listen tcp/127.0.0.1:9 is given twice"),  # it said "address already in use"
    (["world", "--robots", "2", "--run", "r", "--listen", "tcp/127.0.0.1:9", "--listen", "tcp/127.0.0.1:9"], {},
     "--listen tcp/127.0.0.1:9 is given twice"),
    (["router", "--listen", "tcp/127.0.0.1:9", "--lease-ms", "0"], {}, "--lease-ms 0: use 100 or more"),
    # port 0: the router said "listening on tcp/127.0.0.1:0" and listened on a port it never named
    (["router", "--listen", "tcp/127.0.0.1:0"], {},
     "--listen tcp/127.0.0.1:0: port 0 would listen on a port the system picks and no robot is told; give the "
     "port, e.g. tcp/127.0.0.1:7447"),
    (["world", "--robots", "2", "--run", "r", "--listen", "tcp/0.0.0.0:00"], {}, "--listen tcp/0.0.0.0:00: port 0"),
    (["world", "--robots", "2", "--run", "r", "--connect", "tcp/127.0.0.1:0"], {},
     "--connect tcp/127.0.0.1:0: port 0 names no port anything listens on"),
    (["router", "--connect", "tcp/127.0.0.1:0"], {}, "--connect tcp/127.0.0.1:0: port 0 names no port"),
    (["robot", "--id", "1", "--run", "r", "--connect", "tls/host-a:0"], {}, "--connect tls/host-a:0: port 0"),
    (["router", "--listen", "tcp/127.0.0.1:0?iface=lo"], {}, "give the port, e.g. tcp/127.0.0.1:7447?iface=lo"),
    (["robot", "--id", "1", "--run", "r", "--connect", "tcp/127.0.0.1:9"], {"SWARM_CREDENTIALS": "nothere.json"},
     "$SWARM_CREDENTIALS: credentials file nothere.json not found"),
])
def test_a_node_names_the_flag_or_variable_at_fault(argv, env, says, capsys, monkeypatch) -> None:
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    code, _, err = main(capsys, *argv)
    assert code == 2 and says in err and len(err.strip().splitlines()) == 1, err


def test_port_0_is_read_as_the_endpoint_parser_reads_it() -> None:
    """A ':0' in a locator's metadata is no port 0 (the first check's pattern took it for one)."""
    from swarm.commands.router import check_endpoint_flags
    from worldsim.errors import InputError

    for ok in ("tcp/127.0.0.1:7447#a=b:0", "tcp/127.0.0.1:7447?x=1:0", "tcp/[::]:7447", "tcp/127.0.0.1:10",
               "tcp/127.0.0.1:7000", "unixsock-stream/tmp/x:0"):
        check_endpoint_flags([ok], "--listen")
    for bad in ("tcp/[::1]:0", "udp/127.0.0.1:000", "tls/host-a:0#x=1"):
        with pytest.raises(InputError, match="port 0"):
            check_endpoint_flags([bad], "--connect")


def test_a_router_says_when_its_connect_is_out_of_reach_reached_and_lost(capsys) -> None:
    """Zenoh retries a router's --connect without a word: a mesh that never formed (nothing
    there, or a router with logins) looked like one that had."""
    from types import SimpleNamespace

    from swarm.commands.router import MESH_QUIET_S, _say_mesh

    peers: list[str] = []
    router = SimpleNamespace(session=SimpleNamespace(info=SimpleNamespace(routers_zid=lambda: list(peers))))
    ep = ["tcp/10.0.0.5:7447"]
    assert _say_mesh(router, ep, None, MESH_QUIET_S / 2) is None and capsys.readouterr().err == ""  # not yet
    assert _say_mesh(router, ep, None, MESH_QUIET_S + 1) is False
    assert "no router answers at tcp/10.0.0.5:7447 (--connect); still trying" in capsys.readouterr().err
    assert _say_mesh(router, ep, False, MESH_QUIET_S + 2) is False and capsys.readouterr().err == ""  # said once
    peers.append("zid")
    assert _say_mesh(router, ep, False, 9.0) is True
    assert capsys.readouterr().err == "swarm router: meshed with the router at tcp/10.0.0.5:7447\n"
    assert _say_mesh(router, ep, True, 9.0) is True and capsys.readouterr().err == ""
    peers.clear()
    assert _say_mesh(router, ep, True, 9.0) is False and "no router answers" in capsys.readouterr().err  # lost


@pytest.mark.timeout(90)
def test_two_router_processes_say_when_their_mesh_is_out_of_reach_formed_and_lost(tmp_path) -> None:
    """The same, end to end: `swarm router --connect` to a router that starts later, then
    goes (each ended by PID; the log is stdout and stderr together)."""
    import signal

    from runtime_helpers import Procs

    a, b = loopback_endpoint(), loopback_endpoint()
    with Procs(tmp_path) as procs:
        procs.start("a", "router", "--listen", a, "--connect", b)
        procs.wait_for_log("a", "no router answers at " + b, 30)
        procs.start("b", "router", "--listen", b)
        procs.wait_for_log("a", "meshed with the router at " + b, 30)
        procs.kill("b", signal.SIGKILL)
        procs.wait_for_log("a", "meshed with the router at " + b + "\nswarm router: no router answers", 30)

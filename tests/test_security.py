"""Per-run credentials and ACL (deploy.security): no robot can bypass the radio medium.

A router with the generated dictionary + ACL (in-process ``swarm.transport.Router``, whose
own session plays the world node) and real Zenoh client sessions logged in as robots and
the operator; then real processes: ``swarm launch`` with auth on, and ``swarm router`` +
``swarm world --connect --credentials`` + robots. Loopback only, scouting off, free ports;
processes are ended by PID.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh
from runtime_helpers import Procs, endpoint

from deploy.runs import LatestRun, now_iso, write_latest
from deploy.security import (
    ALL_MESSAGES,
    OPERATOR_USER,
    WORLD_USER,
    acl_rules,
    check_robot_login,
    load_acl,
    load_credentials,
    make_credentials,
    robot_user,
)
from swarm import cli
from swarm.keys import Keys
from swarm.messages import Ack, LeaderGoto, Metrics, RobotStatus, decode, encode
from swarm.transport import Router, client_config, loopback_endpoint, router_config
from worldsim.errors import InputError

pytestmark = pytest.mark.timeout(120)

RUN = "sec-run"
K = Keys(RUN)
QUIET_S = 0.5  # how long a "nothing arrives" check listens after the positive control


class Collector:
    """A thread-safe list of (key, payload) filled by Zenoh callbacks (bytes copied only)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.items: list[tuple[str, bytes]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def seen(self) -> set[str]:
        with self._lock:
            return {k for k, _ in self.items}

    def payloads(self, key: str) -> list[bytes]:
        with self._lock:
            return [p for k, p in self.items if k == key]


def wait_for(pred: Callable[[], bool], timeout_s: float = 5.0, put: Callable[[], None] | None = None) -> bool:
    """Poll ``pred``; with ``put``, call it again every 0.1 s meanwhile: a put made before a
    new subscriber's interest has reached the router is lost, however long one sleeps first."""
    deadline, next_put = time.monotonic() + timeout_s, 0.0
    while not pred():
        now = time.monotonic()
        if now > deadline:
            return False
        if put is not None and now >= next_put:
            put()
            next_put = now + 0.1
        time.sleep(0.01)
    return True


class Secured:
    """A router with a run's generated dictionary and ACL; sessions opened by login."""

    def __init__(self, tmp: Path, n: int = 3, acl: dict | None = None) -> None:
        self.creds = make_credentials(tmp / "runs" / RUN, n)
        self.endpoint = loopback_endpoint()
        self.router = Router([self.endpoint], dictionary_file=self.creds.dictionary,
                             access_control=acl if acl is not None else load_acl(self.creds.acl)).open()
        self.world = self.router.session  # the world node's own session (it runs the router)
        self.sessions: list[zenoh.Session] = []

    def login(self, user: str, password: str | None = None) -> zenoh.Session:
        u, pw = load_credentials(self.creds.file(user))
        s = zenoh.open(client_config([self.endpoint], user=u, password=password or pw))
        self.sessions.append(s)
        return s

    def close(self) -> None:
        for s in self.sessions:
            with contextlib.suppress(zenoh.ZError):
                s.close()
        self.router.close()


@pytest.fixture
def sec(tmp_path: Path) -> Iterator[Secured]:
    s = Secured(tmp_path)
    try:
        yield s
    finally:
        s.close()


# ---------------------------------------------------------------------------------------
# files
# ---------------------------------------------------------------------------------------


def test_credential_files_are_private_and_complete(tmp_path: Path) -> None:
    run_dir = tmp_path / RUN
    creds = make_credentials(run_dir, 3)
    assert creds.run == RUN and creds.folder == run_dir / "secrets"
    assert stat.S_IMODE(creds.folder.stat().st_mode) == 0o700
    names = [WORLD_USER, "robot-0", "robot-1", "robot-2", OPERATOR_USER]
    files = [creds.dictionary, creds.acl, *(creds.file(u) for u in names)]
    assert sorted(p.name for p in creds.folder.iterdir()) == sorted(p.name for p in files)
    for p in files:
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p
    lines = creds.dictionary.read_text().splitlines()
    assert [ln.split(":", 1)[0] for ln in lines] == names
    passwords = [ln.split(":", 1)[1] for ln in lines]
    assert len(set(passwords)) == len(names) and all(len(p) >= 32 for p in passwords)
    for u, pw in zip(names, passwords, strict=True):
        assert load_credentials(creds.file(u)) == (u, pw)
        assert json.loads(creds.file(u).read_text()) == {"user": u, "password": pw}
        assert pw not in repr(creds), u
    assert load_acl(creds.acl) == acl_rules(RUN, 3)
    with pytest.raises(InputError, match="already exists"):
        make_credentials(run_dir, 3)  # never overwritten


def test_a_refused_secrets_folder_is_left_as_it_was(tmp_path: Path, capsys) -> None:
    """A file already there (a robot's credentials, a TLS file) was found only after the
    dictionary and the other logins were written: the next try refused those as well."""
    from deploy import security

    folder = tmp_path / "s"
    folder.mkdir()
    (folder / "robot-1.json").write_text("kept")
    with pytest.raises(InputError, match=r"robot-1\.json already exists"):
        make_credentials(tmp_path, 2, run="r", folder=folder)
    assert sorted(q.name for q in folder.iterdir()) == ["robot-1.json"]
    (folder / "robot-1.json").unlink()
    (folder / "tls").mkdir()
    (folder / "tls" / "ca.pem").write_text("kept")
    assert security.main(["--run", "r", "--robots", "2", "--out", str(folder), "--tls", "127.0.0.1"]) == 2
    assert "tls/ca.pem already exists" in capsys.readouterr().err
    assert sorted(q.name for q in folder.iterdir()) == ["tls"]  # no login written
    (tmp_path / "keep.json").write_text("{}")
    assert security.main(["--run", "r", "--robots", "2", "--out", str(tmp_path / "keep.json")]) == 2
    assert "keep.json is a file, not a folder" in capsys.readouterr().err
    assert (tmp_path / "keep.json").read_text() == "{}"


def test_no_output_replaces_a_secret_or_a_policy_file(tmp_path: Path, capsys, monkeypatch) -> None:
    """``swarm world --json s/router.dict`` replaced the router's dictionary with the metrics
    (and a world's login file, a policy file the same way); a robot's --tape the same."""
    creds = make_credentials(tmp_path, 2, run="r", folder=tmp_path / "s")
    pol = tmp_path / "p.onnx"
    pol.write_bytes(b"a policy")
    before = {f: f.read_bytes() for f in [creds.dictionary, creds.acl, creds.file(WORLD_USER), pol]}
    # were a refusal missed, the world would give up at once, on a port of its own
    world = ["world", "--robots", "2", "--run", "r", "--decider", "greedy-conn", "--ready-timeout", "1"]
    here = ["--listen", loopback_endpoint()]
    cases = [
        ([*world, *here, "--auth-dictionary", str(creds.dictionary), "--acl", str(creds.acl), "--json",
          str(creds.dictionary)], "is also --auth-dictionary"),
        ([*world, *here, "--auth-dictionary", str(creds.dictionary), "--acl", str(creds.acl), "--json", str(creds.acl)],
         "is also --acl"),
        ([*world, "--connect", loopback_endpoint(), "--credentials", str(creds.file(WORLD_USER)), "--json",
          str(creds.file(WORLD_USER))], "is also --credentials"),
        ([*world, *here, "--policy", f"1={pol}", "--json", str(pol)], "is also the policy of robot 1"),
        (["robot", "--id", "1", "--run", "r", "--connect", loopback_endpoint(), "--credentials",
          str(creds.file("robot-1")), "--tape", str(creds.file("robot-1"))], "is also --credentials"),
        (["robot", "--id", "1", "--run", "r", "--connect", loopback_endpoint(), "--policy", str(pol), "--tape", str(pol)],
         "is also --policy"),
    ]
    for argv, says in cases:
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert says in err and len(err.strip().splitlines()) == 1, (argv, err)
    monkeypatch.setenv("SWARM_CREDENTIALS", str(creds.file("robot-1")))
    assert cli.main(["robot", "--id", "1", "--run", "r", "--connect", loopback_endpoint(), "--tape",
                     str(creds.file("robot-1"))]) == 2
    assert "is also $SWARM_CREDENTIALS" in capsys.readouterr().err
    assert {f: f.read_bytes() for f in before} == before


def test_another_runs_acl_or_a_smaller_teams_logins_are_refused(tmp_path: Path, capsys) -> None:
    """The router took them and refused the run's sessions: the robots said no world answered,
    the world that the robots did not come. Now the world says which file does not fit."""
    creds = make_credentials(tmp_path, 3, run="f1", folder=tmp_path / "s")
    base = ["world", "--decider", "greedy-conn", "--ready-timeout", "1", "--listen", loopback_endpoint(),
            "--auth-dictionary", str(creds.dictionary), "--acl", str(creds.acl)]
    for argv, says in (([*base, "--run", "field9", "--robots", "3"], "is for run 'f1', not --run 'field9'"),
                       ([*base, "--run", "f1", "--robots", "4"], "has no rules for robot-3"),
                       ([*base[:-2], "--run", "f1", "--robots", "4"], "has no login robot-3")):
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert says in err and len(err.strip().splitlines()) == 1, err
    hand = tmp_path / "hand.json"  # an ACL written by hand, with no run of ours in it: taken as it is
    hand.write_text(json.dumps({"enabled": True, "default_permission": "allow", "rules": [], "subjects": [],
                                "policies": []}))
    from deploy.security import check_fits_run

    check_fits_run("field9", 4, load_acl(hand), str(hand))
    check_fits_run("f1", 2, load_acl(creds.acl), str(creds.acl), str(creds.dictionary))  # fewer robots: fine
    assert cli.main(["router", "--listen", loopback_endpoint(), "--acl", str(creds.acl)]) == 2
    assert "--acl names its subjects by usernames, and there is no --auth-dictionary" in capsys.readouterr().err
    # hand-written ACLs a router takes as they are: wildcard runs, subjects by certificate or
    # interface (no logins needed), and malformed ones left to zenoh's own one-line refusal
    from deploy.security import acl_needs_logins

    wild = {"enabled": True, "default_permission": "deny", "subjects": [{"id": "u", "usernames": ["robot-0"]}],
            "rules": [{"id": "r", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
                       "key_exprs": ["swarm/*/**"]}], "policies": []}
    check_fits_run("field9", 1, wild, "wild.json")
    check_fits_run("field9", 1, {**wild, "rules": [{**wild["rules"][0], "key_exprs": ["swarm/field$*/**"]}]})
    by_cert = {"enabled": True, "default_permission": "deny", "rules": [], "policies": [],
               "subjects": [{"id": "c", "cert_common_names": ["robot-1"]}]}
    assert acl_needs_logins(wild) and not acl_needs_logins(by_cert) and not acl_needs_logins({"rules": None})
    assert not acl_needs_logins({**wild, "default_permission": "allow"}) and not acl_needs_logins({**wild, "enabled": False})
    from deploy.security import check_acl_usable

    check_acl_usable(by_cert, None, "ca.pem")  # mutual TLS shows the names
    with pytest.raises(InputError, match="certificate common names, which only mutual TLS shows"):
        check_acl_usable(by_cert, None, None)
    for keys in (["swarm/f1/**", "**/state"], ["*/field9/**"], ["sw*/field9/**"]):  # may match field9's keys
        check_fits_run("field9", 1, {**wild, "rules": [{**wild["rules"][0], "key_exprs": keys}]})
    for broken in ({"rules": None, "subjects": None}, {"rules": [{"key_exprs": "swarm/f1/**"}], "subjects": [None]}):
        check_fits_run("f1", 3, broken, "broken.json")  # no TypeError: zenoh says what is wrong
    null = tmp_path / "null.json"
    null.write_text(json.dumps({"enabled": True, "default_permission": "deny", "rules": None, "subjects": [],
                                "policies": []}))
    assert cli.main([*base[:-2], "--acl", str(null), "--run", "f1", "--robots", "3"]) == 2
    err = capsys.readouterr().err
    assert "All ACL rules/subjects/policies config lists must be provided" in err and len(err.strip().splitlines()) == 1, err


def test_acl_is_valid_zenoh_config_with_default_deny() -> None:
    acl = acl_rules(RUN, 4)
    router_config([loopback_endpoint()], access_control=acl)  # zenoh validates it
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert {s["id"] for s in acl["subjects"]} == {WORLD_USER, OPERATOR_USER, *(robot_user(k) for k in range(4))}
    rules = {r["id"]: r for r in acl["rules"]}
    for pol in acl["policies"]:
        for rid in pol["rules"]:
            assert rid in rules
        if pol["id"].startswith("robot-"):
            k = pol["id"].split("-")[1]
            for rid in pol["rules"]:
                for key in rules[rid]["key_exprs"]:
                    # a robot's rules name only its own keys, the world's, or a wildcard
                    # the world or the operator declares (egress only)
                    parts = key.split("/")
                    assert parts[:2] == ["swarm", RUN]
                    if parts[2] in ("body", "radio", "robot") and parts[3] != k:
                        assert parts[3] == "*" and rules[rid]["flows"] == ["egress"], (rid, key)
    assert rules["world-all"]["messages"] == list(ALL_MESSAGES)
    with pytest.raises(InputError):
        acl_rules("bad/run", 2)


def test_the_world_and_the_operator_are_allowed_keys_of_their_run_only() -> None:
    """The check above looks at the robots' rules: the world's all-rights rule could cover
    every run on the router, and the operator's rules any key of the run (its robots'
    radio and bodies among them), and nothing the sessions below do would tell."""
    acl = acl_rules(RUN, 2)
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["world-all"]["key_exprs"] == [f"swarm/{RUN}/**"]
    (operator,) = [p for p in acl["policies"] if p["id"] == OPERATOR_USER]
    keys = {k for rid in operator["rules"] for k in rules[rid]["key_exprs"]}
    assert keys == {f"swarm/{RUN}/{leaf}" for leaf in ("robot/*/status", "robot/*/policy", "world/info",
                                                       "world/control", "world/metrics")}


def test_robot_login_must_match_its_id() -> None:
    check_robot_login("robot-2", 2)
    for user in ("robot-1", WORLD_USER, OPERATOR_USER):
        with pytest.raises(InputError, match="not robot 2's"):
            check_robot_login(user, 2)


# ---------------------------------------------------------------------------------------
# authentication
# ---------------------------------------------------------------------------------------


def test_anonymous_and_wrong_password_are_refused(sec: Secured) -> None:
    with pytest.raises(zenoh.ZError):
        zenoh.open(client_config([sec.endpoint]))  # anonymous
    with pytest.raises(zenoh.ZError):
        sec.login("robot-1", password="not-the-password")
    _, pw2 = load_credentials(sec.creds.file("robot-2"))
    with pytest.raises(zenoh.ZError):
        zenoh.open(client_config([sec.endpoint], user="robot-1", password=pw2))  # another's password
    sec.login("robot-1")  # the right one opens


# ---------------------------------------------------------------------------------------
# the radio medium cannot be bypassed
# ---------------------------------------------------------------------------------------


def test_robot_cannot_publish_as_another_robot(sec: Secured) -> None:
    # the world node's subscribers (router session) and a client with world privileges
    at_world = Collector()
    subs = [sec.world.declare_subscriber(K.robot_wildcard("tx"), at_world),
            sec.world.declare_subscriber(K.robot_wildcard("cmd"), at_world)]
    world_client = sec.login(WORLD_USER)
    at_world_client = Collector()
    subs.append(world_client.declare_subscriber(K.everything, at_world_client))
    r1 = sec.login("robot-1")
    time.sleep(0.2)
    pubs = {key: r1.declare_publisher(key) for key in (K.tx(1), K.tx(2), K.cmd(2), K.cmd(1))}
    assert wait_for(lambda: pubs[K.tx(1)].matching_status.matching)  # it sees the world's subscriber
    time.sleep(0.2)  # and the denied ones have had as long to (wrongly) match
    for key in (K.tx(2), K.cmd(2)):
        pubs[key].put(b"spoofed")
        r1.put(key, b"spoofed-put")
    for key in (K.robot_wildcard("tx"), f"{K.prefix}/**"):
        with contextlib.suppress(zenoh.ZError):
            r1.put(key, b"spoofed-wildcard")
    r1.put(f"{K.prefix}/world/control", encode(LeaderGoto(x=1, y=1)))  # not a robot's right
    pubs[K.tx(1)].put(b"own-tx")
    pubs[K.cmd(1)].put(b"own-cmd")
    assert wait_for(lambda: {K.tx(1), K.cmd(1)} <= at_world.seen())
    assert wait_for(lambda: {K.tx(1), K.cmd(1)} <= at_world_client.seen())
    time.sleep(QUIET_S)
    for got in (at_world, at_world_client):
        assert got.seen() == {K.tx(1), K.cmd(1)}, got.items
        assert not any(p.startswith(b"spoofed") for _, p in got.items)
    for s in subs:
        s.undeclare()


def test_robot_cannot_hear_another_robots_radio(sec: Secured) -> None:
    r1, r2 = sec.login("robot-1"), sec.login("robot-2")
    snoop_rx, snoop_all, own1, own2 = Collector(), Collector(), Collector(), Collector()
    subs = [
        r1.declare_subscriber(K.rx(2), snoop_rx),
        r1.declare_subscriber(K.everything, snoop_all),
        r1.declare_subscriber(K.robot_wildcard("rx"), snoop_all),
        r1.declare_subscriber(K.obs(2), snoop_all),
        r1.declare_subscriber(K.tx(2), snoop_all),  # another robot's raw transmissions
        r1.declare_subscriber(K.rx(1), own1),
        r2.declare_subscriber(K.rx(2), own2),
    ]

    def send() -> None:  # again until both robots hear their own: a put made too early is lost
        for key in (K.rx(2), K.obs(2), K.metrics):
            sec.world.put(key, b"for-robot-2")
        r2.put(K.tx(2), b"robot-2-tx")
        sec.world.put(K.rx(1), b"for-robot-1")

    assert wait_for(lambda: bool(own1.payloads(K.rx(1))) and bool(own2.payloads(K.rx(2))), put=send)
    send()  # once more, with every subscriber's interest in place
    time.sleep(QUIET_S)
    assert set(own1.payloads(K.rx(1))) == {b"for-robot-1"} and set(own2.payloads(K.rx(2))) == {b"for-robot-2"}
    assert snoop_rx.items == []
    # a session hands what reaches it (its own rx) to every local subscriber that matches,
    # ** too; but nothing addressed to robot 2, nor robot 2's transmissions, reaches it
    assert snoop_all.seen() <= {K.rx(1)}, snoop_all.items
    assert not any(b"robot-2" in p for _, p in snoop_all.items)
    for s in subs:
        s.undeclare()


def test_robot_cannot_impersonate_queryables_or_tokens_or_ask_others(sec: Secured) -> None:
    r1 = sec.login("robot-1")
    alive = Collector()
    live_sub = sec.world.liveliness().declare_subscriber(K.robot_wildcard("alive"), alive, history=True)
    qs = [r1.declare_queryable(key, lambda q, key=key: q.reply(key, b"from-robot-1"))
          for key in (K.status(1), K.status(2), K.policy(2))]
    tokens = [r1.liveliness().declare_token(K.alive(1)), r1.liveliness().declare_token(K.alive(2))]
    r2 = sec.login("robot-2")
    q2 = r2.declare_queryable(K.status(2), lambda q: q.reply(K.status(2), b"from-robot-2"))
    want = [(K.status(1), b"from-robot-1"), (K.status(2), b"from-robot-2")]
    replies: list = []

    def answered() -> bool:  # once both queryables' declarations have reached the router
        replies[:] = sorted((str(r.ok.key_expr), r.ok.payload.to_bytes()) for r in
                            sec.world.get(K.robot_wildcard("status"), timeout=1.0) if r.ok is not None)
        return replies == want

    assert wait_for(answered), replies
    assert [r for r in sec.world.get(K.policy(2), timeout=0.5) if r.ok is not None] == []
    assert wait_for(lambda: K.alive(1) in alive.seen())
    # robot 1 cannot read another robot's status (only the world and the operator may); its
    # own session still answers it from its own (local) queryables
    answers = [r.ok.payload.to_bytes() for r in r1.get(K.robot_wildcard("status"), timeout=0.5)
               if r.ok is not None]
    assert b"from-robot-2" not in answers and set(answers) <= {b"from-robot-1"}
    time.sleep(0.2)
    assert alive.seen() == {K.alive(1)}
    for t in tokens:
        t.undeclare()
    for q in [*qs, q2]:
        q.undeclare()
    live_sub.undeclare()


def test_a_robot_sees_its_own_token_held_by_a_twin_and_no_other(sec: Secured) -> None:
    """What ``swarm robot`` asks before it declares its token (a twin process is refused)."""
    from swarm.transport import alive_tokens

    first, second = sec.login("robot-1"), sec.login("robot-1")
    assert alive_tokens(second, K.alive(1), timeout_s=0.5) == []
    tokens = [first.liveliness().declare_token(K.alive(1)), sec.login("robot-2").liveliness().declare_token(K.alive(2))]
    time.sleep(0.3)
    assert alive_tokens(second, K.alive(1), timeout_s=0.5) == [K.alive(1)]
    assert alive_tokens(second, K.alive(2), timeout_s=0.5) == []  # another robot's token: not its business
    for t in tokens:
        t.undeclare()


def test_a_robot_login_that_hears_no_other_run_does_not_say_the_router_has_none(sec: Secured) -> None:
    """A robot no world answers names the runs whose world nodes answer on its router, by a
    query across runs; the run's ACL refuses that query without a word, so hearing nothing
    there said "no world node answers on this router yet" while this run's world answered."""
    import asyncio

    from swarm.robot_node import RobotNode, RobotOptions
    from swarm.transport import world_runs

    info_q = sec.world.declare_queryable(K.info, lambda q: q.reply(K.info, b"info"))
    other_q = sec.world.declare_queryable("swarm/other/world/info", lambda q: q.reply("swarm/other/world/info", b"x"))
    user, password = load_credentials(sec.creds.file("robot-1"))
    r1 = sec.login("robot-1")
    time.sleep(0.3)
    assert [r.ok is not None for r in r1.get(K.info, timeout=1.0)] == [True]
    assert world_runs(sec.world) == sorted(["other", RUN]) and world_runs(r1) == []  # refused
    node = RobotNode(RobotOptions(robot=1, run=RUN, connect=(sec.endpoint,), user=user, password=password))
    said = asyncio.run(node._other_runs(r1))
    assert "no world node answers on this router" not in said and "ACL" in said and "check --run" in said, said
    other_q.undeclare()
    info_q.undeclare()


def test_robot_can_do_its_part_of_the_protocol(sec: Secured) -> None:
    """The ACL lets a robot's own traffic through (each message its flow, see the module
    docstring of deploy.security); the full protocol runs in the launch test below."""
    world_alive = sec.world.liveliness().declare_token(f"{K.prefix}/world/alive")
    info_q = sec.world.declare_queryable(K.info, lambda q: q.reply(K.info, b"info"))
    r1 = sec.login("robot-1")
    got, live = Collector(), Collector()
    subs = [r1.declare_subscriber(key, got) for key in (K.obs(1), K.rx(1), K.clock)]
    live_sub = r1.liveliness().declare_subscriber(f"{K.prefix}/world/alive", live, history=True)
    time.sleep(0.3)
    replies = [r.ok.payload.to_bytes() for r in r1.get(K.info, timeout=1.0) if r.ok is not None]
    assert replies == [b"info"]
    def put() -> None:
        for key in (K.obs(1), K.rx(1), K.clock):
            sec.world.put(key, b"x")

    assert wait_for(lambda: got.seen() == {K.obs(1), K.rx(1), K.clock}, put=put)
    assert wait_for(lambda: live.seen() == {f"{K.prefix}/world/alive"})
    for s in subs:
        s.undeclare()
    live_sub.undeclare()
    info_q.undeclare()
    world_alive.undeclare()


def test_operator_rights(sec: Secured) -> None:
    op = sec.login(OPERATOR_USER)
    r1 = sec.login("robot-1")
    q = r1.declare_queryable(K.status(1), lambda q: q.reply(K.status(1), b"st1"))
    control, metrics, robot_side = Collector(), Collector(), Collector()
    subs = [sec.world.declare_subscriber(K.control, control), op.declare_subscriber(K.metrics, metrics),
            sec.world.declare_subscriber(K.robot_wildcard("tx"), robot_side),
            op.declare_subscriber(K.rx(1), robot_side)]

    def status() -> list[bytes]:
        return [r.ok.payload.to_bytes() for r in op.get(K.robot_wildcard("status"), timeout=1.0) if r.ok is not None]

    assert wait_for(lambda: status() == [b"st1"])  # asked again until the queryable's interest is in place
    pub = op.declare_publisher(K.control)
    assert wait_for(lambda: pub.matching_status.matching, 2.0)  # a script may still put a goto

    def send() -> None:  # again until both arrive: a put made too early is lost
        pub.put(b"goto")
        sec.world.put(K.metrics, b"m")
        op.put(K.tx(1), b"operator-tx")  # the operator is no robot
        sec.world.put(K.rx(1), b"rx")  # and does not hear the radio

    assert wait_for(lambda: bool(control.payloads(K.control)) and bool(metrics.payloads(K.metrics)), put=send)
    send()
    time.sleep(QUIET_S)
    assert set(control.payloads(K.control)) == {b"goto"} and set(metrics.payloads(K.metrics)) == {b"m"}
    assert robot_side.items == []
    for s in subs:
        s.undeclare()
    q.undeclare()


def test_router_session_is_not_subject_to_the_acl(tmp_path: Path) -> None:
    """Measured: the ACL filters the router's transport faces only. With no policy for the
    world at all, the router's own session (the world node) still hears and reaches robots."""
    acl = acl_rules(RUN, 3)
    acl["policies"] = [p for p in acl["policies"] if p["id"] != WORLD_USER]
    sec = Secured(tmp_path, acl=acl)
    try:
        at_world, at_robot = Collector(), Collector()
        ws = sec.world.declare_subscriber(K.robot_wildcard("tx"), at_world)
        r1 = sec.login("robot-1")
        rs = r1.declare_subscriber(K.rx(1), at_robot)

        def send() -> None:  # again until both arrive: a put made too early is lost
            r1.put(K.tx(1), b"up")
            sec.world.put(K.rx(1), b"down")

        assert wait_for(lambda: bool(at_world.payloads(K.tx(1))) and bool(at_robot.payloads(K.rx(1))), put=send)
        assert set(at_world.payloads(K.tx(1))) == {b"up"} and set(at_robot.payloads(K.rx(1))) == {b"down"}
        ws.undeclare()
        rs.undeclare()
    finally:
        sec.close()


# ---------------------------------------------------------------------------------------
# client commands log in as the operator
# ---------------------------------------------------------------------------------------


def test_client_commands_use_operator_credentials(sec: Secured, tmp_path: Path, capsys) -> None:
    r1 = sec.login("robot-1")
    st = encode(RobotStatus(robot=1, policy_kind="baseline", policy_path="nearest", tick=3, peers=(),
                            counters={"received": 1}))
    q = r1.declare_queryable(K.status(1), lambda q: q.reply(K.status(1), st))
    time.sleep(0.3)
    root = tmp_path / "runs"
    base = ["status", "--run", RUN, "--connect", sec.endpoint, "--json", "--runs-dir", str(tmp_path / "none")]
    # anonymous: refused by the router
    assert cli.main(base) == 1
    assert "credentials" in capsys.readouterr().err
    # explicit --credentials
    assert cli.main([*base, "--credentials", str(sec.creds.operator)]) == 0
    assert [r["robot"] for r in json.loads(capsys.readouterr().out)["robots"]] == [1]
    # a robot's credentials do not give the operator's rights; it may read the world's info,
    # and is still told so (its robots are not "no answer" rows, as if they were dead)
    import numpy as np

    from swarm.protocol import WorldInfo

    info = encode(WorldInfo(run=RUN, mode="lockstep", episode=json.dumps({"n_robots": 3}), seed=0, height=10,
                            width=10, starts=np.zeros((3, 2), np.int32), deciders="{}"))
    w = sec.login("world").declare_queryable(f"{K.prefix}/world/info", lambda q: q.reply(f"{K.prefix}/world/info", info))
    time.sleep(0.3)
    assert cli.main([*base, "--credentials", str(sec.creds.robot(1)), "--timeout", "0.5"]) == 1
    assert "logged in as 'robot-1', who may not ask the robots: give the operator's credentials" in capsys.readouterr().err
    # the world's login may ask everything (world-all): no such hint when it hears nothing
    base_none = ["status", "--run", "not-live", "--connect", sec.endpoint, "--runs-dir", str(tmp_path / "none")]
    assert cli.main([*base_none, "--credentials", str(sec.creds.file(WORLD_USER)), "--timeout", "0.5"]) == 1
    err = capsys.readouterr().err
    assert "no robot of run not-live answered" in err and "logged in as" not in err, err
    # so are policy set and leader goto (robot 1 serves its status only, as if it were alive: the
    # answer must not say it is not running, nor that the world is gone)
    target = ["--run", RUN, "--connect", sec.endpoint, "--runs-dir", str(tmp_path / "none"),
              "--credentials", str(sec.creds.robot(1)), "--timeout", "0.5"]
    for argv, who in ((["policy", "set", "--robot", "1", "nearest"], "swap policies"),
                      (["leader", "goto", "1", "1"], "command the leader")):
        assert cli.main([*argv, *target]) == 1
        err = capsys.readouterr().err
        assert f"logged in as 'robot-1', who may not {who}: give the operator's credentials" in err, err
        assert "is not running" not in err
    w.undeclare()
    # the run folder's operator.json, found through latest.json
    write_latest(root, LatestRun(RUN, sec.endpoint, now_iso(), {"launcher": os.getpid()}))
    assert cli.main(["status", "--runs-dir", str(root), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["run"] == RUN
    # leader goto asks the world for the map's size, then asks world/control, which answers
    import numpy as np

    from swarm.protocol import WorldInfo

    info = encode(WorldInfo(run=RUN, mode="lockstep", episode=json.dumps({"n_robots": 3}), seed=0, height=10,
                            width=10, starts=np.zeros((3, 2), np.int32), deciders="{}"))
    info_q = sec.world.declare_queryable(f"{K.prefix}/world/info", lambda q: q.reply(q.key_expr, info))
    asked: list[bytes] = []

    def answer(query) -> None:
        asked.append(query.payload.to_bytes())
        query.reply(query.key_expr, encode(Ack(ok=True, detail="goto x=4 y=5 taken at tick 0")))

    control_q = sec.world.declare_queryable(K.control, answer)
    time.sleep(0.2)
    capsys.readouterr()
    assert cli.main(["leader", "goto", "4", "5", "--runs-dir", str(root)]) == 0
    assert "goto x=4 y=5 taken at tick 0" in capsys.readouterr().out
    assert [decode(a, LeaderGoto) for a in asked] == [LeaderGoto(x=4, y=5)]
    control_q.undeclare()
    info_q.undeclare()
    q.undeclare()


def test_progress_logs_in_as_operator(sec: Secured) -> None:
    from swarm.commands.launch import Progress

    progress = Progress(sec.endpoint, RUN, 3, tty=False, login=load_credentials(sec.creds.operator))
    try:
        payload = encode(Metrics(5, 0.5, True, 1, {"alive": 3.0}))
        assert wait_for(lambda: (progress.update(), progress.last is not None)[1],
                        put=lambda: sec.world.put(K.metrics, payload))
        assert progress.last.tick == 5
    finally:
        progress.close()


# ---------------------------------------------------------------------------------------
# real processes
# ---------------------------------------------------------------------------------------


def test_launch_plan_auth_flag(tmp_path: Path) -> None:
    from swarm.commands import launch

    p = argparse.ArgumentParser()
    launch.add_arguments(p)
    common = ["--robots", "2", "--out", str(tmp_path / "runs"), "--no-record"]
    _, plan = launch.build_plan(p.parse_args([*common, "--run", "a"]))
    assert plan.secrets_dir == str(tmp_path / "runs" / "a" / "secrets")
    _, plan = launch.build_plan(p.parse_args([*common, "--run", "b", "--no-auth"]))
    assert plan.secrets_dir is None


def test_launch_with_auth_completes(tmp_path: Path) -> None:
    """The ACL lets the real protocol through: a full lockstep episode, 3 robot processes."""
    out = tmp_path / "runs"
    cmd = [sys.executable, "-m", "swarm", "launch", "--robots", "3", "--map", "random", "--size", "40",
           "--max-ticks", "300", "--decider", "greedy-conn", "--no-progress", "--no-record",
           "--out", str(out), "--run", "auth1"]
    from runtime_helpers import owned

    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            start_new_session=True)
    with owned(proc):  # the launcher and, if it is still running, its children: by PID
        text, _ = proc.communicate(timeout=100)
    assert proc.returncode == 0, text.decode()[-3000:]
    run_dir = out / "auth1"
    secrets = run_dir / "secrets"
    assert stat.S_IMODE(secrets.stat().st_mode) == 0o700
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in secrets.iterdir())
    run = json.loads((run_dir / "run.json").read_text())
    argv = run["processes"]["world"]["argv"]
    assert f"--auth-dictionary={secrets / 'router.dict'}" in argv
    assert f"--acl={secrets / 'acl.json'}" in argv
    assert all(v["exit"] == 0 for v in run["processes"].values())
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["partial"] is False and m["metrics"]["done_reason"] == "explored"
    assert m["counters"]["dropped_unexpected"] == 0 and m["counters"]["digest_mismatch"] == 0
    for k in range(3):  # no robot was refused anything it needed
        assert "refused" not in (run_dir / f"robot-{k}.log").read_text()


def test_world_joins_an_external_router_with_credentials(tmp_path: Path) -> None:
    """``swarm router --auth-dictionary --acl``, the world as a client (``--credentials``),
    two robots with their own credentials; a robot with another's credentials is refused."""
    creds = make_credentials(tmp_path / "ext1", 2)
    ep = endpoint()
    run_args = ["--run", "ext1", "--robots", "2", "--map", "random", "--size", "40", "--max-ticks", "300",
                "--decider", "greedy-conn"]
    with Procs(tmp_path) as procs:
        procs.start("router", "router", "--listen", ep, "--auth-dictionary", str(creds.dictionary),
                    "--acl", str(creds.acl))
        assert wait_for(lambda: "listening on" in procs.log("router"), 30)
        procs.start("world", "world", *run_args, "--connect", ep, "--credentials", str(creds.world),
                    "--json", str(tmp_path / "m.json"), "--ready-timeout", "60")
        wrong = procs.start("wrong", "robot", "--id", "1", "--run", "ext1", "--connect", ep,
                            "--credentials", str(creds.robot(0)))
        assert wrong.wait(timeout=30) == 2
        assert "not robot 1's" in procs.log("wrong")
        for k in range(2):
            procs.start(f"robot-{k}", "robot", "--id", str(k), "--run", "ext1", "--connect", ep,
                        env={"SWARM_CREDENTIALS": str(creds.robot(k))})
        assert procs.wait("world", 90) == 0, procs.log("world")[-2000:]
        for k in range(2):
            assert procs.wait(f"robot-{k}", 15) == 0, procs.log(f"robot-{k}")[-2000:]
    m = json.loads((tmp_path / "m.json").read_text())
    assert m["partial"] is False and m["metrics"]["done_reason"] == "explored"

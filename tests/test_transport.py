"""Zenoh transport on loopback: configs, router, async bridge, liveliness, queryables, CLI.

Every test picks its own free port, keeps scouting off and closes every session; every
subprocess is ended by its PID.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from swarm import messages as m
from swarm.keys import Keys
from swarm.transport import (
    AsyncQueryable,
    FairSampleQueue,
    PendingQuery,
    RawSample,
    Router,
    SampleQueue,
    client_config,
    declare_publisher,
    declare_token,
    free_port,
    insert_access_control,
    is_matching,
    loopback_endpoint,
    open_session,
    open_session_async,
    peer_config,
    query,
    router_config,
    subscribe,
    subscribe_liveliness,
    validate_endpoint,
    wait_matching,
)
from worldsim.errors import InputError

REPO = Path(__file__).resolve().parents[1]
KEYS = Keys("t")


def _json(cfg: zenoh.Config, key: str) -> object:
    return json.loads(cfg.get_json(key))


@pytest.fixture
def router() -> Iterator[Router]:
    with Router([loopback_endpoint()]) as r:
        yield r


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH")) if p)
    return env


@contextlib.contextmanager
def _process(args: list[str]) -> Iterator[subprocess.Popen[str]]:
    proc = subprocess.Popen(
        args, cwd=REPO, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        yield proc
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=10)


# ---------------------------------------------------------------------------------------
# Configs (no network)
# ---------------------------------------------------------------------------------------


def test_free_port_is_bindable() -> None:
    port = free_port()
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))


def test_router_config() -> None:
    cfg = router_config(["tcp/127.0.0.1:7000"])
    assert _json(cfg, "mode") == "router"
    assert _json(cfg, "scouting/multicast/enabled") is False
    assert _json(cfg, "scouting/gossip/enabled") is True
    assert _json(cfg, "scouting/delay") == 0
    assert _json(cfg, "transport/link/tx/lease") == 2000
    assert _json(cfg, "listen/endpoints") == ["tcp/127.0.0.1:7000"]


def test_client_and_peer_configs() -> None:
    cfg = client_config(["tcp/127.0.0.1:7000"], lease_ms=500, user="r1", password="pw")
    assert _json(cfg, "mode") == "client"
    assert _json(cfg, "scouting/multicast/enabled") is False
    assert _json(cfg, "transport/link/tx/lease") == 500
    assert _json(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7000"]
    assert _json(cfg, "transport/auth/usrpwd/user") == "r1"
    peer = peer_config(connect=["tcp/127.0.0.1:7000"])
    assert _json(peer, "mode") == "peer"
    assert _json(peer, "listen/endpoints") == ["tcp/127.0.0.1:0"]  # not tcp/[::]:0
    assert _json(peer, "scouting/gossip/enabled") is True


@pytest.mark.parametrize(
    "call",
    [
        lambda: client_config(["tcp/127.0.0.1"]),
        lambda: client_config(["udp/127.0.0.1:99999"]),
        lambda: client_config("tcp/127.0.0.1:7000"),  # type: ignore[arg-type]
        lambda: client_config([]),
        lambda: client_config(["tcp/127.0.0.1:7000"], user="u"),
        lambda: client_config(["tcp/127.0.0.1:7000"], lease_ms=0),
        lambda: client_config(["tcp/127.0.0.1:7000"], lease_ms=99),
        lambda: router_config([]),
        lambda: router_config(["tcp/127.0.0.1:7000"], dictionary_file="/nonexistent/dict"),
        lambda: router_config(["tcp/127.0.0.1:7000"], access_control={"enabled": True, "x": 1}),
        lambda: insert_access_control(zenoh.Config(), [1, 2]),  # type: ignore[arg-type]
    ],
)
def test_bad_config_input(call: object) -> None:
    with pytest.raises(InputError):
        call()  # type: ignore[operator]


def test_a_wrongly_typed_access_control_says_what_is_wrong_in_one_line() -> None:
    with pytest.raises(InputError) as exc:
        router_config(["tcp/127.0.0.1:7000"], access_control={"enabled": True, "rules": 5})
    text = str(exc.value)
    assert "bad access_control (invalid type: integer `5`, expected a sequence); fix the ACL file" in text
    assert "\n" not in text and "Json5Err" not in text


def test_a_listen_address_not_of_this_host_names_the_fix() -> None:
    with pytest.raises(InputError, match=r"listen on an address of this host \(tcp/0\.0\.0\.0:PORT"):
        Router(["tcp/192.0.2.1:47111"]).open()  # TEST-NET-1: never an address of this host


def test_a_host_that_does_not_resolve_names_the_fix(monkeypatch) -> None:
    """What zenoh says for an endpoint host no resolver knows (``tcp/256.0.0.1:7000``), faked
    here: a real lookup would ask the network's DNS."""
    import zenoh

    def unresolved(cfg):
        raise zenoh.ZError("failed to lookup address information: Name or service not known")

    monkeypatch.setattr(zenoh, "open", unresolved)
    with pytest.raises(InputError, match=r"is not a name this host can resolve, nor an IP address; fix the endpoint's host"):
        Router(["tcp/256.0.0.1:7000"]).open()


def test_access_control_is_inserted(tmp_path: Path) -> None:
    acl = {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {
                "id": "tx0",
                "messages": ["put"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": [KEYS.tx(0)],
            }
        ],
        "subjects": [{"id": "r0", "usernames": ["r0"]}],
        "policies": [{"rules": ["tx0"], "subjects": ["r0"]}],
    }
    dictionary = tmp_path / "users.txt"
    dictionary.write_text("r0:pw0\n")
    cfg = router_config(["tcp/127.0.0.1:7000"], access_control=acl, dictionary_file=dictionary)
    assert _json(cfg, "access_control/enabled") is True
    assert _json(cfg, "access_control/default_permission") == "deny"
    assert _json(cfg, "transport/auth/usrpwd/dictionary_file") == str(dictionary)


def test_validate_endpoint() -> None:
    for ok in ("tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/localhost:1", "udp/0.0.0.0:9", "tcp/127.0.0.1:65535"):
        assert validate_endpoint(ok) == ok
    for bad in ("127.0.0.1:7447", "tcp/", "tcp/x:", "http/x:1", "", "tcp/127.0.0.1:65536"):
        with pytest.raises(InputError, match="bad endpoint"):
            validate_endpoint(bad)


# ---------------------------------------------------------------------------------------
# SampleQueue (no network)
# ---------------------------------------------------------------------------------------


def test_fifo_drop_oldest_and_newest() -> None:
    async def main() -> None:
        old = SampleQueue(3, overflow="drop_oldest")
        new = SampleQueue(3, overflow="drop_newest")
        for i in range(5):
            old.put_threadsafe(i)
            new.put_threadsafe(i)
        assert old.drain() == [2, 3, 4]
        assert new.drain() == [0, 1, 2]
        assert (
            old.counters
            == new.counters
            == {
                "received": 5,
                "dropped_overflow": 2,
                "dropped_oversize": 0,
            }
        )
        latest = SampleQueue(100, policy="latest")
        for i in range(5):
            latest.put_threadsafe(i)
        assert latest.maxsize == 1 and latest.get_nowait() == 4 and latest.get_nowait() is None

    asyncio.run(main())


def test_a_fair_queue_drops_a_flooders_items_not_another_keys_and_takes_the_keys_in_turn() -> None:
    """One robot that published as fast as it could pushed the team's samples out of the
    world's shared FIFO (drop-oldest: 1.5 million of them in 15 s, bench/bench_flood.py), and
    a lockstep run then waited for a state that was gone. One FIFO per key: the flooder's key
    loses its own oldest, the others lose nothing and wait behind one item per key at most."""
    def flood(q) -> list:
        q.put_threadsafe(RawSample("r/1", b"a1"))
        for k in range(10_000):
            q.put_threadsafe(RawSample("r/2", b"f%d" % k))
        q.put_threadsafe(RawSample("r/1", b"a2"))
        return [(x.key, x.payload) for x in q.drain()]

    async def main() -> None:
        shared = flood(SampleQueue(64))
        assert ("r/1", b"a1") not in shared  # the shared FIFO, as before: the flood pushed it out
        fair_q = FairSampleQueue(64, key_maxsize=16)
        fair = flood(fair_q)
        assert fair[:3] == [("r/1", b"a1"), ("r/2", b"f9984"), ("r/1", b"a2")]  # in turn, then the rest
        assert fair[3:] == [("r/2", b"f%d" % k) for k in range(9985, 10_000)]  # its newest 16 in all, in order
        assert fair_q.counters["dropped_overflow"] == 10_000 - 16 and fair_q.qsize() == 0

        # bytes: a key holds key_max_bytes at most (an item bigger than that is dropped), the
        # queue max_bytes; past the whole bound the key with the most bytes loses its oldest
        q = FairSampleQueue(100, key_maxsize=100, key_max_bytes=1000, max_bytes=1500)
        q.put_threadsafe(RawSample("big", b"x" * 1001))
        for _ in range(30):
            q.put_threadsafe(RawSample("a", b"x" * 100))
        assert q.qsize() == 10 and q._bytes == 1000
        for _ in range(5):
            q.put_threadsafe(RawSample("b", b"y" * 100))
        assert q._bytes == 1500 and q._key_bytes == {"a": 1000, "b": 500}
        q.put_threadsafe(RawSample("b", b"y" * 100))  # over the whole bound: "a" (the longest) makes room
        assert q._key_bytes == {"a": 900, "b": 600} and q.counters["dropped_overflow"] == 1 + 20 + 1
        got = [q.get_nowait().key for _ in range(4)]
        assert got == ["a", "b", "a", "b"] and q.qsize() == 9 + 6 - 4

        # every key that names no robot may share one FIFO (the world maps them to -1)
        q = FairSampleQueue(8, key_maxsize=2, bucket=lambda key: key if key in ("r/0", "r/1") else -1)
        for key in ("r/x", "r/7", "r/0", "r/9", "r/1"):
            q.put_threadsafe(RawSample(key, b""))
        assert [x.key for x in q.drain()] == ["r/7", "r/0", "r/1", "r/9"]  # r/x pushed out by r/9: one FIFO

    asyncio.run(main())


def test_a_fair_queue_drops_an_item_bigger_than_a_keys_byte_budget_even_into_an_empty_key() -> None:
    """An item over key_max_bytes went into its key's FIFO when that FIFO was empty (the key
    then held more than its budget), and one that came after others pushed them all out under
    drop_oldest had the check after them been missing; the test above saw it dropped only
    because the whole queue's max_bytes pushed it out later."""
    async def main() -> None:
        for overflow in ("drop_oldest", "drop_newest"):
            q = FairSampleQueue(100, key_max_bytes=1000, overflow=overflow)
            q.put_threadsafe(RawSample("a", b"x" * 1001))
            assert q.qsize() == 0 and q.counters["dropped_overflow"] == 1, overflow
            q.put_threadsafe(RawSample("a", b"y" * 600))
            q.put_threadsafe(RawSample("a", b"z" * 1001))
            assert [x.payload[:1] for x in q.drain()] == [b"y"] and q.counters["dropped_overflow"] == 2, overflow

    asyncio.run(main())


def test_a_fair_queue_get_takes_the_keys_in_turn_and_a_cancelled_get_loses_nothing() -> None:
    async def main() -> None:
        q = FairSampleQueue(100)
        for k in range(3):
            q.put_threadsafe(RawSample("a", b"%d" % k))
        q.put_threadsafe(RawSample("b", b"0"))
        assert [(x.key, x.payload) for x in [await q.get(), await q.get()]] == [("a", b"0"), ("b", b"0")]
        task = asyncio.create_task(q.get())
        await asyncio.sleep(0)  # it took "a" 1 and yields (a backlog): cancelled there, "a" 1 goes back first
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        assert [(x.key, x.payload) for x in q.drain()] == [("a", b"1"), ("a", b"2")]

    asyncio.run(main())


def test_a_consumer_with_a_backlog_lets_the_loops_other_tasks_run() -> None:
    """get() with items behind the one it returns gives the loop a turn: a consumer whose
    queue never empties (a robot behind the clock) no longer starves the loop's other tasks."""
    async def main() -> list[str]:
        q = SampleQueue(100)
        for i in range(5):
            q.put_threadsafe(i)
        seen: list[str] = []

        async def consumer() -> None:
            for _ in range(5):
                seen.append(f"item {await q.get()}")

        async def other() -> None:
            for _ in range(3):
                seen.append("other")
                await asyncio.sleep(0)

        await asyncio.gather(consumer(), other())
        return seen

    seen = asyncio.run(main())
    assert [x for x in seen if x.startswith("item")] == [f"item {i}" for i in range(5)]  # in order, none lost
    assert seen.index("other", 1) < seen.index("item 4")  # the other task ran between items


def test_queue_stays_bounded_while_the_loop_is_blocked() -> None:
    async def main() -> None:
        q = SampleQueue(16)

        def produce() -> None:
            for i in range(10_000):
                q.put_threadsafe(i)

        t = threading.Thread(target=produce)
        t.start()
        t.join()  # blocks the loop on purpose: nothing is consumed meanwhile
        assert q.qsize() == 16
        assert q.counters["dropped_overflow"] == 10_000 - 16
        assert [await q.get() for _ in range(16)] == list(range(10_000 - 16, 10_000))

        # a consumer waiting on an empty queue is woken by another thread's put
        waiter = asyncio.create_task(q.get())
        await asyncio.sleep(0.01)
        threading.Thread(target=q.put_threadsafe, args=("late",)).start()
        assert await asyncio.wait_for(waiter, 2.0) == "late"

    asyncio.run(main())


def test_bad_queue_settings() -> None:
    async def main() -> None:
        for kwargs in ({"maxsize": 0}, {"policy": "lifo"}, {"overflow": "block"}):
            with pytest.raises(InputError):
                SampleQueue(**kwargs)  # type: ignore[arg-type]

    asyncio.run(main())


# ---------------------------------------------------------------------------------------
# In-process router + client sessions
# ---------------------------------------------------------------------------------------


def test_two_clients_exchange_through_the_async_bridge(router: Router) -> None:
    ep = router.listen[0]
    dg = m.Datagram(src=0, dst=1, seq=5, tick=2, kind="state", body=b"hello")

    async def main() -> None:
        with (
            open_session(client_config([ep])) as a,
            open_session(client_config([ep])) as b,
            subscribe(b, KEYS.robot_wildcard("tx")) as sub,
        ):
            pub = declare_publisher(a, KEYS.tx(0))  # congestion control BLOCK
            assert await wait_matching(pub, 5.0)
            pub.put(m.encode(dg))
            pub.put(b"not msgpack")
            first = await asyncio.wait_for(sub.get(), 5.0)
            assert first.key == KEYS.tx(0) and first.kind == "put"
            assert KEYS.parse(first.key) == ("tx", 0)
            assert m.decode(first.payload, m.Datagram) == dg
            counters = m.Counters()
            second = await asyncio.wait_for(sub.get(), 5.0)
            assert m.try_decode(second.payload, m.Datagram, counters, key=second.key) is None
            assert counters["dropped_malformed"] == 1
            pub.undeclare()

    asyncio.run(asyncio.wait_for(main(), 20))


def test_wait_matching_really_waits(router: Router) -> None:
    # zenoh 1.10.2: Publisher.matching_status is an (always truthy) MatchingStatus object
    async def main() -> None:
        with open_session(client_config([router.listen[0]])) as a:
            pub = declare_publisher(a, KEYS.rx(9))
            assert not is_matching(pub)
            assert not await wait_matching(pub, 0.2)
            with subscribe(router.session, KEYS.rx(9)):
                assert await wait_matching(pub, 5.0)
            pub.undeclare()

    asyncio.run(asyncio.wait_for(main(), 20))


def test_latest_policy_over_zenoh(router: Router) -> None:
    ep = router.listen[0]

    async def main() -> None:
        with (
            open_session(client_config([ep])) as a,
            open_session(client_config([ep])) as b,
            subscribe(b, KEYS.clock, policy="latest") as sub,
        ):
            pub = a.declare_publisher(KEYS.clock)
            assert await wait_matching(pub, 5.0)
            for t in range(50):
                pub.put(m.encode(m.Clock(tick=t, phase="move", done=False)))
            for _ in range(500):  # up to 5 s for all 50 to arrive
                if sub.counters["received"] >= 50:
                    break
                await asyncio.sleep(0.01)
            got = sub.drain()
            assert len(got) == 1 and m.decode(got[0].payload, m.Clock).tick == 49
            pub.undeclare()

    asyncio.run(asyncio.wait_for(main(), 20))


def test_oversize_payload_dropped_in_callback(router: Router) -> None:
    async def main() -> None:
        with open_session(client_config([router.listen[0]])) as a:
            sub = subscribe(router.session, KEYS.rx(1))
            sub._max_payload = 10  # tighten the limit for the test
            pub = a.declare_publisher(KEYS.rx(1))
            assert await wait_matching(pub, 5.0)
            pub.put(b"x" * 11)
            pub.put(b"y" * 10)  # exactly the limit: kept
            assert (await asyncio.wait_for(sub.get(), 5.0)).payload == b"y" * 10
            assert sub.counters["dropped_oversize"] == 1
            sub.close()
            sub.close()  # idempotent
            pub.undeclare()

    asyncio.run(asyncio.wait_for(main(), 20))


def test_status_queryables_reply_on_concrete_keys(router: Router) -> None:
    ep = router.listen[0]

    def status(robot: int) -> bytes:
        msg = m.RobotStatus(
            robot=robot, policy_kind="greedy", policy_path="", tick=3, peers=(), counters={}
        )
        return m.encode(msg)

    def swap(q: PendingQuery) -> bytes:
        path = m.decode(q.payload, m.PolicySwap).path
        raise FileNotFoundError(f"no policy at {path}")

    async def main() -> None:
        with (
            open_session(client_config([ep])) as r0,
            open_session(client_config([ep])) as r1,
            open_session(client_config([ep])) as cli,
            AsyncQueryable(r0, KEYS.status(0)) as q0,
            AsyncQueryable(r1, KEYS.status(1)) as q1,
            AsyncQueryable(r1, KEYS.policy(1)) as p1,
        ):
            tasks = [
                asyncio.create_task(q0.serve(lambda q: status(0))),
                asyncio.create_task(q1.serve(lambda q: status(1))),
                asyncio.create_task(p1.serve(swap)),
            ]
            try:
                for _ in range(50):  # until both queryables have reached the router
                    replies = await asyncio.to_thread(query, cli, KEYS.robot_wildcard("status"))
                    if len(replies) == 2:
                        break
                    await asyncio.sleep(0.1)
                assert sorted(r.key for r in replies) == [KEYS.status(0), KEYS.status(1)]
                robots = sorted(m.decode(r.payload, m.RobotStatus).robot for r in replies)
                assert robots == [0, 1]
                err = await asyncio.to_thread(
                    query, cli, KEYS.policy(1), m.encode(m.PolicySwap(path="/x.onnx"))
                )
                assert len(err) == 1 and err[0].error
                assert b"no policy at /x.onnx" in err[0].payload
            finally:
                for t in tasks:
                    t.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)

    asyncio.run(asyncio.wait_for(main(), 20))


def test_liveliness_history_put_then_delete(router: Router) -> None:
    async def main() -> None:
        with open_session(client_config([router.listen[0]])) as robot:
            token = declare_token(robot, KEYS.alive(3))
            await asyncio.sleep(0.2)  # declared before anyone watches
            with subscribe_liveliness(router.session, KEYS.robot_wildcard("alive")) as sub:
                first = await asyncio.wait_for(sub.get(), 5.0)
                assert (first.key, first.kind) == (KEYS.alive(3), "put")
                token.undeclare()
                gone = await asyncio.wait_for(sub.get(), 5.0)
                assert (gone.key, gone.kind) == (KEYS.alive(3), "delete")

    asyncio.run(asyncio.wait_for(main(), 20))


def test_keys_must_be_concrete(router: Router) -> None:
    async def main() -> None:
        with pytest.raises(InputError, match="concrete"):
            AsyncQueryable(router.session, KEYS.robot_wildcard("status"))
        with pytest.raises(InputError, match="concrete"):
            declare_token(router.session, "swarm/t/robot/*/alive")
        with pytest.raises(InputError, match="concrete"):
            declare_publisher(router.session, KEYS.everything)
        with pytest.raises(InputError, match="congestion"):
            declare_publisher(router.session, KEYS.clock, congestion="wait")  # type: ignore[arg-type]

    asyncio.run(main())


def test_client_without_router_and_port_in_use() -> None:
    with (
        pytest.raises(InputError, match="nothing listens there"),
        open_session(client_config([loopback_endpoint()])),
    ):
        pass
    ep = loopback_endpoint()
    with Router([ep]), pytest.raises(InputError, match="address already in use"):
        Router([ep]).open()


def test_client_waits_for_a_late_router() -> None:
    ep = loopback_endpoint()
    holder: list[Router] = []
    starter = threading.Timer(0.5, lambda: holder.append(Router([ep]).open()))
    starter.start()
    try:
        t0 = time.monotonic()
        with open_session(client_config([ep], connect_timeout_ms=10_000)) as s:
            assert s.info.routers_zid()
        assert time.monotonic() - t0 < 5.0
    finally:
        starter.join()
        for r in holder:
            r.close()


def test_usrpwd_auth(tmp_path: Path) -> None:
    dictionary = tmp_path / "users.txt"
    dictionary.write_text("r0:pw0\n")
    ep = loopback_endpoint()
    with Router([ep], dictionary_file=dictionary):
        with open_session(client_config([ep], user="r0", password="pw0")) as s:
            assert s.info.routers_zid()
        with (
            pytest.raises(InputError),
            open_session(client_config([ep], user="r0", password="wrong")),
        ):
            pass


# ---------------------------------------------------------------------------------------
# Processes
# ---------------------------------------------------------------------------------------

CHILD = """
import sys, time, zenoh
from swarm.transport import client_config, declare_token
session = zenoh.open(client_config([sys.argv[1]]))
token = declare_token(session, sys.argv[2])
print("ready", flush=True)
time.sleep(60)
"""


@pytest.mark.timeout(30)
def test_liveliness_delete_when_a_client_is_sigkilled(router: Router) -> None:
    key = KEYS.alive(7)

    async def main(proc: subprocess.Popen[str]) -> None:
        with subscribe_liveliness(router.session, KEYS.robot_wildcard("alive")) as sub:
            put = await asyncio.wait_for(sub.get(), 15.0)
            assert (put.key, put.kind) == (key, "put")
            os.kill(proc.pid, signal.SIGKILL)
            # how soon: bench/bench_liveliness.py (the target is 2 s); here only that it is seen
            gone = await asyncio.wait_for(sub.get(), 10.0)
            assert (gone.key, gone.kind) == (key, "delete")

    with _process([sys.executable, "-c", CHILD, router.listen[0], key]) as proc:
        asyncio.run(main(proc))
        proc.wait(timeout=5)
        assert proc.returncode == -signal.SIGKILL


def _wait_connect(ep: str, proc: subprocess.Popen[str], timeout_s: float) -> zenoh.Session:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return zenoh.open(client_config([ep]))
        except zenoh.ZError:
            if time.monotonic() > deadline or proc.poll() is not None:
                raise
            time.sleep(0.1)


@pytest.mark.timeout(30)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["TERM", "INT"])
def test_swarm_router_cli_runs_until_signalled(sig: signal.Signals) -> None:
    ep = loopback_endpoint()
    with _process([sys.executable, "-m", "swarm", "router", "--listen", ep]) as proc:
        session = _wait_connect(ep, proc, 15.0)
        try:
            assert session.info.routers_zid()  # connected to the CLI's router
        finally:
            session.close()
        os.kill(proc.pid, sig)
        out, err = proc.communicate(timeout=10)
        # SIGTERM (a service manager's stop) is a clean end; Ctrl-C is 130, as for every command
        want = (0, "swarm router: stopped") if sig == signal.SIGTERM else (130, "swarm router: interrupted")
        assert (proc.returncode, err.strip().splitlines()[-1]) == want, err
        assert f"listening on {ep}" in out


@pytest.mark.timeout(30)
def test_swarm_router_cli_port_in_use() -> None:
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        with _process(
            [sys.executable, "-m", "swarm", "router", "--listen", f"tcp/127.0.0.1:{port}"]
        ) as proc:
            _out, err = proc.communicate(timeout=20)
    assert proc.returncode == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("swarm router: error: ") and "address already in use" in lines[0]


@pytest.mark.timeout(60)
def test_a_router_that_refuses_the_login_is_told_from_one_that_is_not_there(tmp_path) -> None:
    """A login the router does not take (credentials for a router without auth, none or a wrong
    password for one with auth) read like a missing router after the connect timeout. Now a
    port that takes TCP but took no session is said to refuse this login (which one, and the
    fix), and one where nothing listens is said to have nothing there."""
    dictionary = tmp_path / "d.txt"
    dictionary.write_text("robot-1:right\n")
    ep, plain = loopback_endpoint(), loopback_endpoint()

    async def opening(cfg) -> None:
        async with open_session_async(cfg):
            pass

    with Router([ep], dictionary_file=dictionary), Router([plain]):
        asyncio.run(opening(client_config([ep], user="robot-1", password="right")))
        for cfg, says in ((client_config([ep], user="robot-1", password="wrong", connect_timeout_ms=3000),
                           "it most likely refuses this login 'robot-1': check its password"),
                          (client_config([ep], connect_timeout_ms=3000), "refuses an anonymous session: it wants a login"),
                          (client_config([plain], user="robot-1", password="right", connect_timeout_ms=3000),
                           "or drop the credentials if that router runs without --auth-dictionary")):
            with pytest.raises(InputError, match=re.escape(says)):
                asyncio.run(opening(cfg))
    with pytest.raises(InputError, match="nothing listens there"):
        asyncio.run(opening(client_config([loopback_endpoint()], connect_timeout_ms=1000)))


def test_a_queue_with_a_byte_budget_drops_what_does_not_fit() -> None:
    """A flood of 1 MB samples into the world's 65536-sample tx queue took it to 2.5 GB: the
    queue holds at most max_bytes of payload (oldest dropped first, or the new one)."""
    import asyncio

    from swarm.transport import RawSample, SampleQueue

    async def main() -> None:
        q = SampleQueue(100, max_bytes=3000)
        for k in range(10):
            q.put_threadsafe(RawSample("k", bytes([k]) * 1000))
        assert q.qsize() == 3 and q.counters["dropped_overflow"] == 7
        assert [s.payload[0] for s in q.drain()] == [7, 8, 9]  # the newest kept
        q.put_threadsafe(RawSample("k", b"x" * 5000))  # bigger than the whole budget: dropped
        assert q.qsize() == 0 and q.counters["dropped_overflow"] == 8
        newest = SampleQueue(100, max_bytes=3000, overflow="drop_newest")
        for k in range(5):
            newest.put_threadsafe(RawSample("k", bytes([k]) * 1000))
        assert [(await newest.get()).payload[0] for _ in range(3)] == [0, 1, 2]
        for k in range(3):  # room again once read
            newest.put_threadsafe(RawSample("k", bytes([k]) * 1000))
        assert newest.qsize() == 3 and newest.counters["dropped_overflow"] == 2
        # what get_nowait() and drain() take out frees its bytes too
        q = SampleQueue(100, max_bytes=3000)
        for k in range(3):
            q.put_threadsafe(RawSample("k", bytes([k]) * 1000))
        assert q.get_nowait().payload[0] == 0
        q.put_threadsafe(RawSample("k", bytes([3]) * 1000))
        assert q.qsize() == 3 and q.counters["dropped_overflow"] == 0
        assert len(q.drain()) == 3
        for k in range(3):
            q.put_threadsafe(RawSample("k", bytes([k]) * 1000))
        assert q.qsize() == 3 and q.counters["dropped_overflow"] == 0

    asyncio.run(main())


def test_a_get_cancelled_while_it_yields_to_the_loop_loses_no_item() -> None:
    async def main() -> None:
        q = SampleQueue(10)
        for i in range(3):
            q.put_threadsafe(i)
        task = asyncio.create_task(q.get())
        await asyncio.sleep(0)  # it takes item 0 and, with more behind it, gives the loop a turn
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert q.drain() == [0, 1, 2]

    asyncio.run(main())


def test_each_subscriptions_callbacks_run_on_a_thread_of_their_own(router: Router) -> None:
    """What the runtime may not assume: zenoh-python runs a subscriber's callback on a Python
    thread of that subscriber's own (``Callback(indirect=True)``, its default), so two
    subscriptions of one session fill their queues from two threads, and a sample published
    after another on a different key may be queued first (on a loaded host a quarter of the
    pairs, rx then clock, came clock first). A robot told "done" by the clock thus waits for
    the world's last radio batch (RobotNode._hear_the_end), and hears a peer's word in the
    order of its ticks, not of its arrival (RobotNode._heard)."""
    ep = router.listen[0]
    threads: dict[str, set[int]] = {"rx": set(), "clock": set()}

    async def main() -> None:
        with (
            open_session(client_config([ep])) as world,
            open_session(client_config([ep])) as robot,
        ):
            subs = {name: subscribe(robot, key) for name, key in (("rx", KEYS.rx(1)), ("clock", KEYS.clock))}
            for name, sub in subs.items():
                put = sub.queue.put_threadsafe
                sub.queue.put_threadsafe = lambda item, name=name, put=put: (
                    threads[name].add(threading.get_ident()), put(item))[1]
            pubs = {name: declare_publisher(world, key) for name, key in (("rx", KEYS.rx(1)), ("clock", KEYS.clock))}
            for pub in pubs.values():
                assert await wait_matching(pub, 5.0)
            for _ in range(3):
                pubs["rx"].put(b"r")
                pubs["clock"].put(b"c")
            for sub in subs.values():
                for _ in range(3):
                    await asyncio.wait_for(sub.get(), 5.0)
            for pub in pubs.values():
                pub.undeclare()
            for sub in subs.values():
                sub.close()

    asyncio.run(asyncio.wait_for(main(), 20))
    assert len(threads["rx"]) == 1 and len(threads["clock"]) == 1
    assert threads["rx"] != threads["clock"] and threading.get_ident() not in threads["rx"] | threads["clock"]

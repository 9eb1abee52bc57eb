"""The world node's radio bookkeeping without processes: what arrives on a robot's ``tx``
key is checked against the key it came on, routed datagrams are held in lockstep and handed
over on time, and a decision request carries what its robot has not had yet."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from deploy.config import RunConfig
from swarm import world_node as wn
from swarm.messages import Datagram, RxBatch, decode, encode
from swarm.protocol import RX_FLUSH_TICKS, TxBatch
from swarm.transport import RawSample
from worldsim import engine
from worldsim.config import EpisodeConfig
from worldsim.maps import make_map

pytestmark = pytest.mark.timeout(60)


class _Pub:
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.sent.append(payload)


def _node(n: int = 3, sent: int = 0) -> wn.WorldNode:
    """A world node at tick 0 whose observations of ticks 0 .. ``sent`` - 1 went out (as the
    lockstep loop notes them: robots' states of those ticks are taken, of no other)."""
    node = wn.WorldNode(RunConfig(episode=EpisodeConfig(n_robots=n)), make_map("std", seed=0), wn.WorldOptions(run="u"))
    node.pubs = {"obs": [_Pub() for _ in range(n)], "rx": [_Pub() for _ in range(n)]}
    node.st = engine.reset(node.world, node.starts)
    node._unrouted = [(t, list(range(n))) for t in range(sent)]
    return node


def _dgram(src: int, tick: int, seq: int = 1) -> Datagram:
    return Datagram(src=src, dst=-1, seq=seq, tick=tick, kind="state", body=b"s")


def _sample(node: wn.WorldNode, robot: int, payload: bytes) -> RawSample:
    return RawSample(node.keys.tx(robot), payload)


def test_a_robots_want_is_answered_once_its_tick_is_routed_and_a_strangers_is_not_kept() -> None:
    """swarm.protocol step 2: a robot that must send its whole belief at tick t asks for what
    was routed to it through t - 1 (TxBatch.want_through) and is answered, once that tick is
    routed, with everything the medium holds for it and ``through``; a want on a key of no
    robot of the team was kept and crashed the loop once its tick was routed (KeyError)."""
    from swarm.messages import RxBatch

    node = _node()
    node.live = {0, 1, 2}
    node._unrouted = [(t, [0, 1, 2]) for t in range(3)]
    node.hops_at = {t: np.array([[0, 1, 1], [1, 0, 1], [1, 1, 0]]) for t in range(3)}  # one component
    node._on_tx(_sample(node, 7, encode(TxBatch(robot=7, datagrams=(), want_through=0))))
    assert node.rx_wanted == {}
    node._on_tx(_sample(node, 1, encode(TxBatch(robot=1, datagrams=(_dgram(1, 0), _dgram(1, 1, 2)), want_through=1))))
    assert node.rx_wanted == {1: {1}} and not node.pubs["rx"][1].sent  # tick 1 not routed: robots 0 and 2 owe it
    for r in (0, 2):
        node._on_tx(_sample(node, r, encode(TxBatch(robot=r, datagrams=(_dgram(r, 0), _dgram(r, 1, 2))))))
    assert node._route_arrived() is True  # tick 2 is still owed
    assert node.routed_through == 1 and node.rx_wanted == {}
    (got,) = [decode(p, RxBatch) for p in node.pubs["rx"][1].sent]
    assert got.through == 1 and sorted((d.src, d.tick) for d in got.datagrams) == [(0, 0), (0, 1), (2, 0), (2, 1)]
    assert node.pending[1] == [] and int(node.rx_seq[1]) == 1  # counted: a DecideReq's rx_seq includes it
    node._on_tx(_sample(node, 2, encode(TxBatch(robot=2, datagrams=(), want_through=0))))  # routed already
    assert decode(node.pubs["rx"][2].sent[-1], RxBatch).through == 1 and node.rx_wanted == {}


def test_a_tx_batch_is_taken_per_datagram_and_only_from_its_own_key() -> None:
    node = _node(sent=3)
    node._on_tx(_sample(node, 1, encode(TxBatch(robot=1, datagrams=(_dgram(1, 0), _dgram(1, 1, 2))))))
    assert set(node.inbox.states) == {(0, 1), (1, 1)}
    # a batch that names another robot than its key, and a datagram from someone else inside one
    node._on_tx(_sample(node, 2, encode(TxBatch(robot=1, datagrams=(_dgram(1, 2),)))))
    node._on_tx(_sample(node, 2, encode(TxBatch(robot=2, datagrams=(_dgram(2, 2), _dgram(0, 2))))))
    assert set(node.inbox.states) == {(0, 1), (1, 1), (2, 2)}
    assert node.counters["dropped_unexpected"] == 2


def test_lockstep_holds_routed_datagrams_until_they_are_rx_flush_ticks_old() -> None:
    node = _node()
    node._send_tick()  # tick 0: the comm graph of the start, everyone in range
    node._route([_dgram(1, 0)], 0)
    assert node.pending[0] and node.pending[2] and not node.pending[1]
    assert all(not p.sent for p in node.pubs["rx"])
    node._flush_pending(RX_FLUSH_TICKS - 1)
    assert all(not p.sent for p in node.pubs["rx"])
    node._flush_pending(RX_FLUSH_TICKS)
    for j in (0, 2):
        (payload,) = node.pubs["rx"][j].sent
        batch = decode(payload, RxBatch)
        assert [(d.src, d.hops, d.rx_tick) for d in batch.datagrams] == [(1, 1, 0)]
    assert not node.pubs["rx"][1].sent
    assert list(node.rx_seq) == [1, 0, 1]
    assert not any(node.pending.values())


def test_the_end_of_an_episode_hands_everything_over_to_every_robot_alive_through_its_last_tick() -> None:
    """Robot 3, the sender, has nothing pending and is sent an empty batch all the same: a robot told "done"
    by the clock waits for the batch ``through`` the last tick (the clock's word may reach it
    first, on another subscription's thread), and a robot lost is sent none."""
    node = _node(4)
    node._send_tick()
    node._route([_dgram(3, 0)], 0)
    node.st = engine.kill(node.st, node.world, 1)
    node._flush_pending(0, every=True)
    assert [len(p.sent) for p in node.pubs["rx"]] == [1, 0, 1, 1]
    got = [decode(node.pubs["rx"][j].sent[0], RxBatch) for j in (0, 2, 3)]
    assert [(len(b.datagrams), b.through) for b in got] == [(1, 0), (1, 0), (0, 0)]
    assert node._handed_over_the_end and not any(node.pending.values())


def test_realtime_delivers_at_once_and_only_what_carries_data() -> None:
    node = _node()
    node.opts = wn.WorldOptions(run="u", mode="realtime")
    node._send_tick()
    node._route([_dgram(0, 0)], 0)
    assert [len(p.sent) for p in node.pubs["rx"]] == [0, 1, 1]
    assert not any(node.pending.values())
    node._route([], 0)
    assert [len(p.sent) for p in node.pubs["rx"]] == [0, 1, 1]


def test_lockstep_holds_observations_until_a_flush_tick_and_sends_them_as_one_batch() -> None:
    """Nothing waits for the robots between decision ticks, so their observations go out
    together with the next flush tick's, oldest first, and the flush flag tells the robot
    to send its held radio states."""
    from swarm.protocol import ObsBatch

    node = _node()
    node._send_tick(flush=False)
    assert all(not p.sent for p in node.pubs["obs"])
    node.st = engine.step(node.st, node.world)
    node._send_tick(flush=True)
    for i, p in enumerate(node.pubs["obs"]):
        (payload,) = p.sent
        batch = decode(payload, ObsBatch)
        assert batch.robot == i
        assert [(o.tick, o.robot, o.flush) for o in batch.obs] == [(0, i, False), (1, i, True)]
    assert np.all(node.hops_at[0] >= 0)


def test_lockstep_sends_a_batch_once_it_holds_tx_batch_max_observations() -> None:
    from swarm.protocol import TX_BATCH_MAX, ObsBatch, TickObs

    node = _node()
    for _ in range(TX_BATCH_MAX):
        node._send_tick(flush=False)
        node.st = engine.step(node.st, node.world)
    (payload,) = node.pubs["obs"][0].sent
    assert [o.tick for o in decode(payload, ObsBatch).obs] == list(range(TX_BATCH_MAX))
    node._send_tick(flush=True)  # a lone observation goes as it is
    assert decode(node.pubs["obs"][0].sent[-1], TickObs).tick == TX_BATCH_MAX


def test_realtime_sends_every_observation_at_once() -> None:
    from swarm.protocol import TickObs

    node = _node()
    node.opts = wn.WorldOptions(run="u", mode="realtime")
    node._send_tick(flush=True)
    node._send_tick(flush=True)
    assert [[decode(b, TickObs).tick for b in p.sent] for p in node.pubs["obs"]] == [[0, 0]] * 3


def test_a_robot_is_told_what_its_lidar_sees_even_if_the_engine_thinks_it_heard_it() -> None:
    """A peer that dies before its last radio state goes out leaves cells the engine shared
    and the robots never got. The engine's model of robot 0's belief then knows them; robot 0
    itself must still be told what its own lidar sees, or it plans through walls it cannot
    know about and is blocked again and again."""
    from swarm.protocol import TickObs
    from worldsim.grid import FREE, OCCUPIED

    node = _node()
    node.st.beliefs[0] = np.where(node.world.occupied, OCCUPIED, FREE)  # "heard" everything
    node._send_tick()  # a flush tick: sent at once
    obs = decode(node.pubs["obs"][0].sent[-1], TickObs)
    assert len(obs.cells) > 0
    seen = {tuple(c) for c in obs.cells.tolist()}
    assert tuple(int(v) for v in node.st.pos[0]) in seen
    codes = np.frombuffer(obs.codes, np.uint8)
    truth = np.where(node.world.occupied[obs.cells[:, 0], obs.cells[:, 1]], OCCUPIED, FREE)
    np.testing.assert_array_equal(codes, truth)
    # what it was told is not told again
    node._send_tick()
    assert len(decode(node.pubs["obs"][0].sent[-1], TickObs).cells) == 0


def _token(node: wn.WorldNode, robot: int, kind: str) -> RawSample:
    return RawSample(node.keys.alive(robot), b"", kind)


def test_liveliness_reports_lost_rejoined_and_replaced_processes() -> None:
    """The realtime loop forgets its pending request to a robot whose process changed; a
    restarted process that never got that request would otherwise never be asked again."""
    node = _node()
    for i in range(3):
        node._on_alive(_token(node, i, "put"))
    assert node._apply_liveliness() == set()  # the team coming up is no change
    node._on_alive(_token(node, 2, "delete"))
    assert node._apply_liveliness() == {2} and not node.st.alive[2]
    node._on_alive(_token(node, 2, "put"))
    assert node._apply_liveliness() == {2} and node.st.alive[2]
    assert node._apply_liveliness() == set()
    # gone and back between two ticks: still a new process (lost, then rejoined on the next tick)
    node._on_alive(_token(node, 1, "delete"))
    node._on_alive(_token(node, 1, "put"))
    assert node._apply_liveliness() == {1} and not node.st.alive[1]
    assert node._apply_liveliness() == set() and node.st.alive[1]
    texts = [e["text"] for e in node.events]
    assert texts.count("robot 1 lost") == 1 and texts.count("robot 1 rejoined") == 1
    assert texts.count("robot 2 lost") == 1 and texts.count("robot 2 rejoined") == 1


def _cmd(node: wn.WorldNode, robot: int, payload: bytes) -> RawSample:
    return RawSample(node.keys.cmd(robot), payload)


def test_a_plan_brings_its_radio_datagram_and_only_its_own() -> None:
    from swarm.protocol import Plan

    node = _node()
    path = node.st.pos[1:2].copy()

    def plan(seq: int, radio_src: int) -> bytes:
        d = Datagram(src=radio_src, dst=-1, seq=seq, tick=0, kind="plan", body=b"p")
        return encode(Plan(tick=0, robot=1, seq=seq, path=path, goal=(1, 1), index=0, idle=False, digest="", radio=(d,)))

    node.decide_seq[1] = 1  # asked
    node._on_cmd(_cmd(node, 1, plan(1, 1)))
    assert (1, 1) in node.inbox.plans and (0, 1) in node.inbox.radio_plans
    node.inbox.radio_plans.clear()
    node.decide_seq[1] = 2
    node._on_cmd(_cmd(node, 1, plan(2, 2)))  # a radio datagram in robot 2's name
    assert (1, 2) in node.inbox.plans and not node.inbox.radio_plans
    assert node.counters["dropped_unexpected"] == 1


def test_a_plan_in_another_robots_name_is_dropped() -> None:
    """A plan naming robot 2 that came on robot 1's cmd key is not taken (it would commit
    robot 2's move on robot 1's word), even with robot 2 asked for that very request."""
    from swarm.protocol import Plan

    node = _node()
    node.decide_seq[1] = node.decide_seq[2] = 1
    path = node.st.pos[2:3].copy()
    d = Datagram(src=1, dst=-1, seq=1, tick=0, kind="plan", body=b"p")
    node._on_cmd(_cmd(node, 1, encode(Plan(tick=0, robot=2, seq=1, path=path, goal=tuple(path[0]), index=0,
                                           idle=True, digest="", radio=(d,)))))
    assert node.inbox.plans == {} and not node.inbox.radio_plans
    assert node.counters["dropped_unexpected"] == 1


def test_lockstep_takes_a_plan_datagram_only_of_the_tick_being_decided() -> None:
    """A plan datagram of an earlier tick than the one being decided is dropped as one of a
    tick to come is: kept, it would be routed as the robot's at the wrong tick."""
    node = _node()
    node.st.tick = 3

    def tx(tick: int) -> None:
        d = Datagram(src=1, dst=-1, seq=tick, tick=tick, kind="plan", body=b"p")
        node._on_tx(_sample(node, 1, encode(TxBatch(robot=1, datagrams=(d,)))))

    tx(2)
    tx(4)
    assert not node.inbox.radio_plans and node.counters["dropped_unexpected"] == 2
    tx(3)
    assert set(node.inbox.radio_plans) == {(3, 1)}


def test_held_observations_die_with_their_robot_and_are_not_given_to_its_successor() -> None:
    node = _node()
    for i in range(3):
        node._on_alive(_token(node, i, "put"))
    node._apply_liveliness()
    node._send_tick(flush=False)
    assert all(len(h) == 1 for h in node.held_obs.values())
    node._on_alive(_token(node, 2, "delete"))
    node._apply_liveliness()
    assert node.held_obs[2] == [] and len(node.held_obs[0]) == 1
    node._send_tick(flush=False)  # robot 2 is dead: nothing is held for it
    assert node.held_obs[2] == []
    node._on_alive(_token(node, 2, "put"))
    node._apply_liveliness()
    node._send_tick(flush=True)
    (payload,) = node.pubs["obs"][2].sent
    from swarm.protocol import TickObs

    assert decode(payload, TickObs).tick == node.st.tick  # only what the new process's own ticks saw


def test_lockstep_fails_once_every_robot_is_lost() -> None:
    """Every robot's token gone: a lockstep world failed "every robot is lost" only if it was
    waiting for a decision tick's states then; otherwise no tick waited for anyone, and it
    ran the rest of the episode on empty to its tick cap, a whole episode by its metrics
    (`swarm launch`: "episode metrics", done_reason "tick cap", the world's exit 0)."""
    import asyncio

    node = _node()
    node.pub_metrics = _Pub()
    node.live = set()  # all three processes gone before the next tick
    with pytest.raises(wn.RunFailed, match=r"^every robot is lost$"):
        asyncio.run(node._lockstep())
    assert node.st.tick == 0 and not node.st.done and sorted(r for _, r in node.lost) == [0, 1, 2]


def test_the_last_tick_sends_every_held_observation() -> None:
    """``_lockstep`` flushes on the tick that ends the episode: nothing stays held."""
    from swarm.protocol import ObsBatch

    node = _node()
    for _ in range(3):
        node._send_tick(flush=False)
        node.st = engine.step(node.st, node.world)
    node.st.done = True
    deciding = bool(node.st.done or (node.st.due & node.st.alive).any())
    node._send_tick(flush=deciding)
    for p in node.pubs["obs"]:
        (payload,) = p.sent
        assert [o.flush for o in decode(payload, ObsBatch).obs] == [False, False, False, True]
    assert not any(node.held_obs.values())


def test_the_first_robot_to_decide_gets_what_it_holds_inside_its_request() -> None:
    """Robots decide in turn: each one after the first is sent what it holds at once (to
    digest while the others decide) and its request carries only their plans; the first's
    request carries what it holds, with no batch before it."""
    import asyncio

    from swarm.protocol import DecideReq, Plan

    node = _node()
    node.live = {0, 1, 2}
    node._send_tick()
    node._route([_dgram(0, 0)], 0)  # pending for robots 1 and 2
    node.st = _with_due(node.st, [1, 2])
    for i in (1, 2):  # their answers are in already (taken as the world takes an answer: by hand,
        # since the world takes none to a request it has not sent)
        path = node.st.pos[i : i + 1].copy()
        d = Datagram(src=i, dst=-1, seq=9, tick=0, kind="plan", body=b"p")
        node.inbox.plans[(i, 1)] = Plan(tick=0, robot=i, seq=1, path=path, goal=tuple(path[0]), index=0, idle=True,
                                        digest="", radio=(d,))
        node.inbox.radio_plans[(0, i)] = d
    asyncio.run(node._decisions(0))
    assert not node.pubs["rx"][1].sent  # robot 1 decides first: no batch before its request
    (rx2,) = node.pubs["rx"][2].sent
    assert [d.src for d in decode(rx2, RxBatch).datagrams] == [0]
    req1 = decode(node.pubs["obs"][1].sent[-1], DecideReq)
    req2 = decode(node.pubs["obs"][2].sent[-1], DecideReq)
    assert [(d.src, d.kind) for d in req1.rx] == [(0, "state")] and req1.rx_seq == 0
    assert [(d.src, d.kind) for d in req2.rx] == [(1, "plan")] and req2.rx_seq == 1


def _with_due(st, robots):
    from dataclasses import replace

    due = np.zeros_like(st.due)
    due[robots] = True
    return replace(st, due=due)


@pytest.mark.parametrize("leaf", ["radio/abc/tx", "radio/01/tx", "body/-1/cmd", "body/65535/cmd", "body/x/cmd"])
def test_a_message_on_a_key_that_names_no_robot_is_dropped_and_the_pump_goes_on(leaf: str) -> None:
    """Keys under the world's wildcards need not name a robot; such a message is counted,
    and the next good one is still taken (a pump that died stalled the episode for good)."""
    node = _node(sent=1)
    good = _sample(node, 1, encode(TxBatch(robot=1, datagrams=(_dgram(1, 0),))))
    handler = node._on_tx if leaf.startswith("radio") else node._on_cmd
    node._take(RawSample(f"{node.keys.prefix}/{leaf}", good.payload), handler)
    assert node.counters["dropped_unexpected"] + node.counters["dropped_malformed"] == 1
    node._take(good, node._on_tx)
    assert (0, 1) in node.inbox.states


def test_a_failing_handler_is_counted_and_does_not_end_the_pump() -> None:
    node = _node()

    def broken(sample):
        raise RuntimeError("a bug")

    node._take(_sample(node, 1, b"x"), broken)
    assert node.counters["dropped_unexpected"] == 1 and node.counters["received"] == 1


def test_a_digest_mismatch_is_counted_every_time_and_said_once_per_robot_and_process(caplog) -> None:
    import logging

    from swarm.protocol import Plan

    node = _node()
    node.incarnation[:] = 1

    def commit(i: int) -> None:
        path = node.st.pos[i : i + 1].copy()
        node._commit(i, Plan(tick=0, robot=i, seq=1, path=path, goal=tuple(path[0]), index=0, idle=True, digest="x"))

    with caplog.at_level(logging.WARNING, logger="swarm.world_node"):
        commit(1)
        commit(1)
        node.incarnation[1] = 2  # robot 1's process was replaced
        commit(1)
    said = [r.getMessage() for r in caplog.records if "differs from the engine" in r.getMessage()]
    assert node.counters["digest_mismatch"] == 3
    assert len(said) == 2 and "unknown: a bug?" in said[0] and "it rejoined" in said[1]
    # after a loss the survivors' knowledge of the lost robot differs: that loss is named
    caplog.clear()
    node.live = {0, 1, 2}
    node._apply_liveliness()
    node.live.discard(2)
    node._apply_liveliness()
    with caplog.at_level(logging.WARNING, logger="swarm.world_node"):
        commit(0)
    said = [r.getMessage() for r in caplog.records if "differs from the engine" in r.getMessage()]
    assert len(said) == 1 and "robot 2 was lost at tick 0" in said[0] and "a bug" not in said[0], said


def test_the_metrics_name_the_deciders_the_followers_plans_gave_else_the_configured_one() -> None:
    """A robot's ``--policy`` and a live swap change what decides; the metrics say so (they
    named the run config's decider whatever the robots ran)."""
    from swarm.deciders import decider_label
    from swarm.protocol import Plan

    node = _node(4)
    configured = decider_label(node.cfg.decider_for(3))
    assert node._decider_name() == configured  # no plan yet

    def commit(i: int, name: str) -> None:
        path = node.st.pos[i : i + 1].copy()
        node._commit(i, Plan(tick=0, robot=i, seq=1, path=path, goal=tuple(path[0]), index=0, idle=True,
                             digest="", decider=name))

    commit(0, "nearest")  # the leader's own rule is not a follower's decider
    commit(1, "policy:a")
    commit(1, "policy:b")  # swapped live
    commit(2, "greedy-conn")
    commit(2, "")  # a plan that names none adds nothing
    assert node._decider_name() == "+".join(sorted({"policy:a", "policy:b", "greedy-conn", configured}))


def test_what_the_medium_holds_rides_on_the_next_obs_batch_not_in_an_rx_batch() -> None:
    from swarm.protocol import ObsBatch, TickObs

    node = _node()
    node._send_tick(flush=False)  # tick 0: held
    node._route([_dgram(1, 0)], 0)  # pending for robots 0 and 2
    node.st = engine.step(node.st, node.world)
    node._send_tick(flush=True)  # tick 1, a decision tick
    for j in range(3):
        (payload,) = node.pubs["obs"][j].sent
        batch = decode(payload, (ObsBatch, TickObs))
        assert [o.tick for o in batch.obs] == [0, 1]
        assert [(d.src, d.rx_tick) for d in batch.rx] == ([] if j == 1 else [(1, 0)])
    assert all(not p.sent for p in node.pubs["rx"]) and not any(node.pending.values())
    assert list(node.rx_seq) == [0, 0, 0]  # no RxBatch to wait for


def test_a_leader_goto_is_answered_with_what_becomes_of_it() -> None:
    from swarm.messages import Ack, LeaderGoto

    node = _node()
    occ, reach = node.world.occupied, node.world.reachable
    h, w = occ.shape

    def ask(x: int, y: int) -> Ack:
        return decode(node._goto_query(encode(LeaderGoto(x=x, y=y))), Ack)

    free = np.argwhere(reach)[len(np.argwhere(reach)) // 2]
    # before the episode starts (no robot has joined): it said "taken at tick 0", as of a
    # leader on its way; the goal waits for the first tick, and the answer says so
    node.st, node.live = None, set()
    a = ask(int(free[1]), int(free[0]))
    assert a.ok and a.detail == (f"goto x={free[1]} y={free[0]} queued: the episode has not started (the world waits "
                                 "for its robots to join); the leader goes there from the first tick")
    assert node.pending_goto == (int(free[0]), int(free[1]))
    node.st = engine.reset(node.world, node.starts)
    node.live = {0, 1, 2}
    a = ask(int(free[1]), int(free[0]))
    assert a.ok and a.detail == f"goto x={free[1]} y={free[0]} taken at tick 0"
    assert node.pending_goto == (int(free[0]), int(free[1]))
    wall = np.argwhere(occ)[0]
    a = ask(int(wall[1]), int(wall[0]))
    assert a.ok and "it is an obstacle cell, so the leader will stop as near to it as it can" in a.detail
    assert node.events[-1]["level"] == "WARN" and node.pending_goto == (int(wall[0]), int(wall[1]))
    import dataclasses

    closed = reach.copy()
    closed[tuple(free)] = False  # as if walls closed it off from the start
    node.world = dataclasses.replace(node.world, reachable=closed)
    a = ask(int(free[1]), int(free[0]))
    assert a.ok and "no free path leads there from the start" in a.detail
    before = node.pending_goto
    a = ask(w, 0)
    assert not a.ok and a.detail == f"cell x={w} y=0 is outside the map of {w} columns x {h} rows; nothing changed"
    assert node.pending_goto == before
    a = ask(0, h)  # one row past the last, as x = w is one column past
    assert not a.ok and a.detail == f"cell x=0 y={h} is outside the map of {w} columns x {h} rows; nothing changed"
    assert node.pending_goto == before
    assert ask(w - 1, h - 1).ok and node.pending_goto == (h - 1, w - 1)  # the last cell is on the map
    node.pending_goto = before
    a = decode(node._goto_query(b"\x93garbage"), Ack)
    assert not a.ok and a.detail.startswith("malformed leader goto") and node.counters["dropped_malformed"] == 1
    # the leader's process is gone: the goal waits for the next one, and the answer says so
    node.live.discard(0)
    a = ask(int(free[1]), int(free[0]))
    assert a.ok and a.detail.startswith(f"goto x={free[1]} y={free[0]} queued at tick 0: the leader (robot 0) is not "
                                        "running; it goes there once robot 0 is started again and rejoins")
    assert node.pending_goto == (int(free[0]), int(free[1]))


def test_a_split_event_names_the_deadlock_rule_when_it_let_a_robot_go() -> None:
    """The world says why the team split when the motion guard's deadlock rule let a robot
    go, and says nothing more for any other split (a robot lost, or a bug)."""
    node = _node()
    node.pub_metrics = _Pub()
    node._publish_metrics()  # tick 0: connected
    split = node.st.copy()
    split.connected, split.comp = False, np.array([0, 0, 1], np.int32)
    split.forced = (0,)
    node.st = split
    node._publish_metrics()
    node.st = node.st.copy()
    node.st.connected, node.st.forced = True, ()
    node._publish_metrics()
    node.st = node.st.copy()
    node.st.connected = False
    node._publish_metrics()
    texts = [e["text"] for e in node.events if "comm graph" in e["text"]]
    assert texts == [f"comm graph split into 2 components: robot 0 went on after every robot that wanted to move had "
                     f"been held {engine.PACING_MAX_WAIT} ticks (the motion guard's deadlock rule)",
                     "comm graph connected again", "comm graph split into 2 components"]


def test_realtime_commits_a_plan_that_comes_within_the_tick_period_before_the_tick() -> None:
    """A robot that answers in time must not stand still for it: its plan is committed while
    the clock runs, before the tick; one that answers another request is dropped, and a
    robot with no answer yet is still due (it is the one that stands, counted as late)."""
    import asyncio
    import time

    from swarm.protocol import Plan

    node = _node()
    node.opts = wn.WorldOptions(run="u", mode="realtime")
    asked = {1: 4, 2: 7}  # robot 0 committed already; 1 and 2 were asked
    node.st.due[:] = [False, True, True]

    def plan(i: int, seq: int) -> Plan:
        path = node.st.pos[i : i + 1].copy()
        return Plan(tick=0, robot=i, seq=seq, path=path, goal=tuple(path[0]), index=0, idle=True, digest="")

    async def answer_then_wait() -> None:
        async def answer() -> None:
            await asyncio.sleep(0.02)
            node.inbox.plans[(1, 4)] = plan(1, 4)  # in time, the current request
            node.inbox.plans[(2, 6)] = plan(2, 6)  # an older request's answer
            node.changed.set()

        task = asyncio.create_task(answer())
        await node._tick_period(time.monotonic() + 0.2, asked)
        await task

    asyncio.run(answer_then_wait())
    assert list(node.st.due) == [False, False, True]
    assert asked == {2: 7} and not node.inbox.plans
    assert node.st.n_decisions == 1


def _plain_obs(node: wn.WorldNode, st: engine.WorldState, told: np.ndarray, decide: np.ndarray) -> dict:
    """Each alive robot's TickObs of ``st`` as the obvious code builds it: its own scan into
    its own copy of what it was told, its peers read off the hop matrix one by one."""
    from swarm.protocol import TickObs
    from worldsim.comm import adjacency, hops
    from worldsim.sensing import ray_table, scan_into

    hm = hops(adjacency(st.pos, node.world.cfg.comm, node.world.occupied, st.alive))
    out = {}
    for i in range(node.n):
        if not st.alive[i]:
            continue
        rows = scan_into(node.world.occupied, told, np.ones_like(node.world.occupied, np.uint8), st.pos,
                         ray_table(node.world.cfg.sensor), np.array([i]))
        out[i] = TickObs(
            tick=int(st.tick), robot=i, pose=(int(st.pos[i, 0]), int(st.pos[i, 1])), path_idx=int(st.path_idx[i]),
            cells=rows[:, 1:3], codes=bytes(rows[:, 3].astype(np.uint8)),
            peers=tuple((j, int(hm[i, j])) for j in range(node.n) if j != i and hm[i, j] > 0),
            alive=bytes(st.alive.astype(np.uint8)), arrived=bool(st.path_idx[i] >= len(st.paths[i]) - 1),
            blocked=bool(st.blocked[i]), decide=bool(decide[i]), rx_seq=int(node.rx_seq[i]), flush=True)
    return out


def test_the_observations_sent_are_those_built_one_robot_at_a_time() -> None:
    """``_send_tick`` slices one scan of the whole team per robot; the obvious twin scans each
    robot alone. Over an in-process episode's states (robot 2 dead from tick 40 on, so one
    robot in the middle of ``who`` is missing), every message is the same."""
    from swarm.deciders import resolve_decider
    from swarm.protocol import TickObs
    from worldsim.runner import run_episode

    node = _node(4)
    states: list[engine.WorldState] = []
    run_episode(make_map("std", seed=0), EpisodeConfig(n_robots=4, max_ticks=120), resolve_decider("greedy-conn"),
                seed=0, on_tick=states.append)
    told = np.zeros_like(node.told)
    rng = np.random.default_rng(3)
    cells, without_2 = 0, 0
    for st in states:
        if st.tick >= 40:
            st = engine.kill(st, node.world, 2) if st.alive[2] else st
        node.st = st
        node.rx_seq[:] = rng.integers(0, 9, node.n)
        decide = rng.random(node.n) < 0.3
        want = _plain_obs(node, st, told, decide)
        for p in node.pubs["obs"]:
            p.sent.clear()
        node._send_tick(decide_mask=decide, flush=True)
        got = {i: decode(p.sent[0], TickObs) for i, p in enumerate(node.pubs["obs"]) if p.sent}
        assert set(got) == set(want), st.tick
        for i in want:
            assert encode(got[i]) == encode(want[i]), (st.tick, i)
        cells += sum(len(m.cells) for m in got.values())
        without_2 += 2 not in got
    assert cells > 1000 and without_2 == len(states) - 39
    np.testing.assert_array_equal(node.told, told)  # and the world remembers the same


def _slow_path_problem(path, start, shape):
    """The obvious twin of world_node.path_problem: cell by cell."""
    cells = [tuple(int(v) for v in c) for c in path]
    if not cells:
        return "empty"
    if cells[0] != tuple(int(v) for v in start):
        return "start"
    for r, c in cells:
        if not (0 <= r < shape[0] and 0 <= c < shape[1]):
            return "off"
    for (r0, c0), (r1, c1) in itertools.pairwise(cells):
        if max(abs(r1 - r0), abs(c1 - c0)) > 1:
            return "jump"
    return None


def test_path_problem_agrees_with_its_slow_twin() -> None:
    rng = np.random.default_rng(3)
    seen = set()
    shape = (12, 9)
    for _ in range(3000):
        k = int(rng.integers(0, 6))
        start = rng.integers(-1, 13, 2).astype(np.int32)
        steps = rng.integers(-1, 2, (k, 2)) if rng.random() < 0.7 else rng.integers(-3, 4, (k, 2))
        path = (start + np.cumsum(steps, axis=0)).astype(np.int32).reshape(-1, 2)
        if k and rng.random() < 0.8:
            path[0] = start
        got, want = wn.path_problem(path, start, shape), _slow_path_problem(path, start, shape)
        said = {"empty": "is empty", "start": "does not start at its cell", "off": "leaves the 12x9 map",
                "jump": "jumps over cells (each step must go to a neighbouring cell)", None: None}
        assert got == said[want], (path.tolist(), start.tolist(), got, want)  # the same problem, first first
        seen.add(want)
    assert seen == {"empty", "start", "off", "jump", None}


def test_a_plan_off_the_map_or_jumping_over_cells_is_dropped_and_the_robot_stays(caplog) -> None:
    """A well-formed Plan whose path leaves the map crashed the world's engine (IndexError);
    one that skipped cells carried the robot through walls. Both are dropped and counted, and
    the robot stands where it is."""
    import logging

    from swarm.protocol import Plan

    node = _node()
    pos = node.st.pos[1].copy()
    h, w = node.world.occupied.shape
    bad = {"leaves the 100x100 map": [pos.tolist(), [9999, 9999]],
           "jumps over cells": [pos.tolist(), [2, 2], [2, 3]]}
    assert (h, w) == (100, 100)
    with caplog.at_level(logging.DEBUG, logger="swarm.world_node"):
        for k, (why, path) in enumerate(bad.items(), start=1):
            path = np.asarray(path, np.int32)
            accepted = node._commit(1, Plan(tick=0, robot=1, seq=k, path=path, goal=tuple(path[-1]), index=3,
                                            idle=False, digest="x"))
            assert not accepted and node.counters["dropped_unexpected"] == k
            said = [r for r in caplog.records if why in r.getMessage()]
            assert [r.levelname for r in said] == ["WARNING" if k == 1 else "DEBUG"], why  # said once per robot
            assert any(why in e["text"] for e in node.events)
            # nothing of it is taken: not its goal, nor a decision in the trajectory
            assert (node.st.goals[1] == pos).all() and node.st.idle[1] and node.traj.decisions == []
            node.st = engine.step(node.st, node.world)  # the engine takes it without an IndexError
            assert (node.st.pos[1] == pos).all()


# --- messages that decode and still must not end or wedge the world (from a fuzz of live nodes) ---


def _big(src: int, seq: int, tick: int, size: int) -> Datagram:
    return Datagram(src=src, dst=-1, seq=seq, tick=tick, kind="state", body=b"w" * size)


def test_a_realtime_flood_is_capped_per_robot_and_tick_and_its_rx_batches_fit() -> None:
    """313 batches of 16 datagrams from one robot in one tick ended the world: the RxBatch it
    built held 4768 items (more than 4096), and two robots' 1 MB batches made one of 2 MB."""
    from swarm.messages import MAX_MESSAGE_BYTES

    node = _node()
    node.opts = wn.WorldOptions(run="u", mode="realtime")
    node._send_tick()
    batch = encode(TxBatch(robot=2, datagrams=tuple(Datagram(src=2, dst=-1, seq=k, tick=0, kind="state", body=b"")
                                                    for k in range(16))))
    for _ in range(313):
        node._on_tx(RawSample(node.keys.tx(2), batch))
    assert len(node.inbox.realtime_tx) == wn.RT_DATAGRAMS_PER_TICK
    # the first INGRESS_MESSAGES_PER_TICK batches are decoded, the rest dropped undecoded
    assert node.counters["dropped_undecoded"] == 313 - wn.INGRESS_MESSAGES_PER_TICK
    assert node.counters["dropped_flood"] == wn.INGRESS_MESSAGES_PER_TICK * 16 - wn.RT_DATAGRAMS_PER_TICK
    for r in (0, 1):  # and two 1 MB batches at once
        node._on_tx(RawSample(node.keys.tx(r), encode(TxBatch(robot=r, datagrams=tuple(
            _big(r, k, 0, 64_000) for k in range(16))))))
    node._route(node.inbox.realtime_tx, 0)
    got = {j: [decode(p, RxBatch) for p in node.pubs["rx"][j].sent] for j in range(3)}
    assert all(len(p) <= MAX_MESSAGE_BYTES for j in range(3) for p in node.pubs["rx"][j].sent)
    assert sum(len(b.datagrams) for b in got[0]) == 16 + wn.RT_DATAGRAMS_PER_TICK  # robot 1's and robot 2's
    assert sum(len(b.datagrams) for b in got[2]) == 32 and len(got[2]) > 1  # split to fit
    assert int(node.rx_seq[2]) == len(got[2])


def test_lockstep_takes_states_only_of_ticks_whose_observations_went_out() -> None:
    """States sent before the episode (or of ticks to come) were kept, routed as the team's
    once the tick came, and a DecideReq carrying them was too big to encode (the world
    ended); states of ticks routed already were kept for good."""
    node = _node(sent=2)
    st, node.st = node.st, None
    node._on_tx(_sample(node, 1, encode(TxBatch(robot=1, datagrams=(_dgram(1, 0),)))))  # before the episode
    node.st = st
    node._on_tx(_sample(node, 1, encode(TxBatch(robot=1, datagrams=(_dgram(1, 1), _dgram(1, 2), _dgram(1, 50))))))
    assert set(node.inbox.states) == {(1, 1)} and node.counters["dropped_unexpected"] == 3
    node.routed_through = 1
    node._on_tx(_sample(node, 2, encode(TxBatch(robot=2, datagrams=(_dgram(2, 1),)))))  # routed already
    assert node.counters["dropped_unexpected"] == 4


def test_what_is_too_big_to_ride_on_a_request_goes_ahead_in_rx_batches() -> None:
    import asyncio

    from swarm.messages import MAX_MESSAGE_BYTES
    from swarm.protocol import DecideReq, Plan

    node = _node()
    node.live = {0, 1, 2}
    node._send_tick()
    node.pending[1] = [_big(j, 1, 0, 400_000) for j in (0, 2, 0, 2)]  # 1.6 MB held for robot 1
    node.st = _with_due(node.st, [1])
    path = node.st.pos[1:2].copy()
    node.inbox.plans[(1, 1)] = Plan(tick=0, robot=1, seq=1, path=path, goal=tuple(path[0]), index=0, idle=True,
                                    digest="", radio=())
    node.inbox.radio_plans[(0, 1)] = Datagram(src=1, dst=-1, seq=9, tick=0, kind="plan", body=b"p")
    asyncio.run(node._decisions(0))
    req = decode(node.pubs["obs"][1].sent[-1], DecideReq)
    batches = [decode(p, RxBatch) for p in node.pubs["rx"][1].sent]
    assert req.rx == () and req.rx_seq == len(batches) >= 2  # the robot waits for them, then decides
    assert sum(len(b.datagrams) for b in batches) == 4
    assert all(len(p) <= MAX_MESSAGE_BYTES for p in node.pubs["rx"][1].sent)


def test_a_want_beyond_the_observations_sent_is_dropped() -> None:
    """want_through = 2**62 was kept as the robot's want (the largest seen), so its real want
    was never answered and the lockstep run failed on the reply timeout."""
    node = _node(sent=3)
    node._on_tx(_sample(node, 1, encode(TxBatch(robot=1, datagrams=(), want_through=2**29))))
    node._on_tx(_sample(node, 1, encode(TxBatch(robot=1, datagrams=(), want_through=2))))  # tick 2 is its own
    assert node.rx_wanted == {} and node.counters["dropped_unexpected"] == 2
    node._on_tx(_sample(node, 1, encode(TxBatch(robot=1, datagrams=(), want_through=1))))
    assert node.rx_wanted == {1: {1}}


def test_a_higher_want_does_not_hide_a_lower_one() -> None:
    """Only the highest want was kept: a want for a later tick (forged, or sent ahead) hid the
    robot's own, which could then be answered only after states the robot held back while it
    waited, and the lockstep run failed on the reply timeout."""
    node = _node(sent=4)
    node.live = {0, 1, 2}
    node.hops_at = {t: np.array([[0, 1, 1], [1, 0, 1], [1, 1, 0]]) for t in range(4)}
    node._on_tx(_sample(node, 1, encode(TxBatch(robot=1, datagrams=(), want_through=0))))  # its own
    node._on_tx(_sample(node, 1, encode(TxBatch(robot=1, datagrams=(), want_through=2))))  # one ahead
    assert node.rx_wanted == {1: {0, 2}}
    for r in (0, 1, 2):
        node._on_tx(_sample(node, r, encode(TxBatch(robot=r, datagrams=(_dgram(r, 0),)))))
    node._route_arrived()
    (got,) = [decode(p, RxBatch) for p in node.pubs["rx"][1].sent]
    assert got.through == 0 and node.rx_wanted == {1: {2}}  # its own answered; the later one waits


def test_a_plan_to_no_request_is_dropped_and_a_late_one_let_go() -> None:
    from swarm.protocol import Plan

    node = _node()
    path = node.st.pos[1:2].copy()

    def plan(seq: int) -> RawSample:
        return _cmd(node, 1, encode(Plan(tick=0, robot=1, seq=seq, path=path, goal=tuple(path[0]), index=0, idle=True,
                                         digest="", radio=())))

    node.decide_seq[1] = 3
    for seq in (4, 399):  # never asked: kept, they would have been taken (a hijack) or kept for good
        node._on_cmd(plan(seq))
    node._on_cmd(plan(2))  # an earlier request's answer: late, as realtime's _take_plans says
    assert node.inbox.plans == {} and node.counters["dropped_unexpected"] == 2
    node._on_cmd(plan(3))
    assert set(node.inbox.plans) == {(1, 3)}


def test_a_liveliness_key_that_is_not_as_keys_writes_it_names_no_robot() -> None:
    """A token on robot/00/alive was taken for robot 0's: declared and undeclared, it took the
    real leader out of the run for good."""
    node = _node()
    for i in range(3):
        node._on_alive(_token(node, i, "put"))
    for odd in ("00", "01", "+1", "0x1", "٣"):
        node._on_alive(RawSample(f"{node.keys.prefix}/robot/{odd}/alive", b"", "put"))
        node._on_alive(RawSample(f"{node.keys.prefix}/robot/{odd}/alive", b"", "delete"))
    assert node.live == {0, 1, 2} and list(node.incarnation) == [1, 1, 1]


def test_the_same_goto_sent_again_and_again_is_said_once(caplog) -> None:
    """A flood of one goto on a wall wrote a WARNING and an event per message (17,300 lines in 5 s)."""
    import logging

    from swarm.messages import LeaderGoto

    node = _node()
    node.live = {0, 1, 2}
    wall = np.argwhere(node.world.occupied)[0]
    with caplog.at_level(logging.WARNING, logger="swarm.world_node"):
        for _ in range(200):
            node._goto_query(encode(LeaderGoto(x=int(wall[1]), y=int(wall[0]))))
        for _ in range(200):
            node._goto_query(encode(LeaderGoto(x=10**6, y=0)))  # outside the map
    warned = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warned) == 2, warned
    assert sum("leader goto" in e["text"] for e in node.events) == 1


def test_what_the_subscribers_dropped_is_in_the_counters() -> None:
    """Payloads over the size limit were dropped in the Zenoh callback and counted only in the
    queue's own counters, which nothing reported."""
    from types import SimpleNamespace

    node = _node()
    node._subs = [SimpleNamespace(counters={"received": 9, "dropped_oversize": 2}),
                  SimpleNamespace(counters={"dropped_overflow": 5, "dropped_oversize": 1})]
    node.counters.inc("dropped_malformed")
    c = node.all_counters()
    assert (c["dropped_oversize"], c["dropped_overflow"], c["dropped_malformed"]) == (3, 5, 1)


def test_a_failing_handler_is_said_with_its_traceback_once_per_kind(caplog) -> None:
    """A token on robot/<5000 digits>/alive raised in int() and each one logged a traceback
    (400 in 0.6 s); now such a key names no robot, and any handler's failure is said once."""
    import logging

    node = _node()
    huge = "7" * 5000
    node._take(RawSample(f"{node.keys.prefix}/robot/{huge}/alive", b"", "put"), node._on_alive)
    assert node.live == set() and node.counters["dropped_unexpected"] == 0

    def broken(sample):
        raise RuntimeError("a bug")

    with caplog.at_level(logging.DEBUG, logger="swarm.world_node"):
        for _ in range(50):
            node._take(_sample(node, 1, b"x"), broken)
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and errors[0].exc_info is not None and node.counters["dropped_unexpected"] == 50


def test_gotos_to_two_walls_in_turn_are_said_at_most_once_a_second(caplog) -> None:
    import logging

    from swarm.messages import LeaderGoto

    node = _node()
    node.live = {0, 1, 2}
    walls = np.argwhere(node.world.occupied)[:2]
    with caplog.at_level(logging.WARNING, logger="swarm.world_node"):
        for k in range(400):
            w = walls[k % 2]
            node._goto_query(encode(LeaderGoto(x=int(w[1]), y=int(w[0]))))
    assert sum("leader goto" in r.getMessage() for r in caplog.records) <= 2
    assert sum("leader goto" in e["text"] for e in node.events) <= 2


def test_a_plan_whose_goal_is_off_the_map_is_dropped() -> None:
    from swarm.protocol import Plan

    node = _node()
    path = node.st.pos[1:2].copy()
    assert not node._commit(1, Plan(tick=0, robot=1, seq=1, path=path, goal=(10**6, 10**6), index=0, idle=True,
                                    digest="", radio=()))
    assert node.counters["dropped_unexpected"] == 1


@pytest.mark.parametrize("loss", [0.0, 0.5])
def test_the_live_metrics_carry_an_imperfect_radios_counters(loss: float) -> None:
    """The live metrics (and so `swarm launch`'s progress line) said nothing of a lossy or
    capped radio until the run's JSON at the end; with the ideal radio there is nothing to say."""
    from swarm.medium import MediumConfig
    from swarm.messages import Metrics

    cfg = RunConfig(episode=EpisodeConfig(n_robots=3))
    node = wn.WorldNode(cfg, make_map("std", seed=0), wn.WorldOptions(run="u", medium=MediumConfig(loss=loss)))
    node.pubs = {"obs": [_Pub() for _ in range(3)], "rx": [_Pub() for _ in range(3)]}
    node.pub_metrics = _Pub()
    node.st = engine.reset(node.world, node.starts)
    node._send_tick(flush=False)
    node._route([_dgram(1, 0, seq=k) for k in range(1, 21)], 0)  # 20 broadcasts, 2 receivers each
    node._publish_metrics()
    extra = decode(node.pub_metrics.sent[-1], Metrics).extra
    if loss == 0.0:
        assert node.medium is None and not any(k.startswith("radio_") for k in extra)
        return
    c = node.medium.counters
    assert extra["radio_delivered"] == c["delivered"] and extra["radio_lost"] == c["dropped_loss"] > 0
    assert extra["radio_over_cap"] == 0 and c["delivered"] + c["dropped_loss"] == 40


def test_realtime_goes_on_from_a_stall_at_its_rate_rather_than_in_a_burst_of_ticks(monkeypatch) -> None:
    """A world that stalls (a loaded host, a pause) for five tick periods must not make them
    up in a burst of ticks: no robot can answer in one (each would stand, counted late), and
    the team would move five cells at once. The clock goes on from the stall at its rate, and
    the time it fell behind is counted and said once it reaches a second. (It made the five
    ticks up back to back: 0 s apart, robots counted late for the world's stall.)"""
    import asyncio
    import types

    clock = [100.0]
    monkeypatch.setattr(wn, "time", types.SimpleNamespace(monotonic=lambda: clock[0], time=wn.time.time,
                                                          perf_counter=wn.time.perf_counter))
    node = wn.WorldNode(RunConfig(episode=EpisodeConfig(n_robots=3, max_ticks=12)), make_map("std", seed=0),
                        wn.WorldOptions(run="u", mode="realtime", rate=10.0))
    node.pubs = {"obs": [_Pub() for _ in range(3)], "rx": [_Pub() for _ in range(3)]}
    node.pub_metrics = _Pub()
    node.live, node.incarnation[:] = {0, 1, 2}, 1
    sent_at: list[float] = []
    send_tick = node._send_tick
    monkeypatch.setattr(node, "_send_tick", lambda *a, **k: (sent_at.append(clock[0]), send_tick(*a, **k)))

    async def tick_period(until: float, asked: dict) -> None:  # the clock runs to the tick; no robot answers
        clock[0] = max(clock[0], until)
        if len(sent_at) == 4:
            clock[0] += 0.5  # the world stalls after its fourth tick's period

    monkeypatch.setattr(node, "_tick_period", tick_period)
    asyncio.run(node._realtime())
    gaps = np.diff(sent_at)
    assert len(sent_at) == 13 and gaps[3] == pytest.approx(0.6)
    assert np.all(gaps >= 0.1 - 1e-9), gaps  # at its rate after the stall, no tick early
    assert node.behind_s == pytest.approx(0.5)
    node._behind(0.6)  # a second in all: said once, in the log and the events
    node._behind(2.0)
    assert [e["text"] for e in node.events if e["level"] == "WARN"] == ["the world fell behind its clock at 10 ticks/s"]


def test_realtime_hands_a_delayed_datagram_over_when_its_latency_is_up(monkeypatch) -> None:
    """--latency-ms: a datagram goes to its receivers once its latency is up, not at the next
    10 ms poll of the world's loop (3 ms per hop came 10 ms late, more than three times the
    delay asked for). A copy a tick latency still holds does not make the loop spin."""
    import asyncio
    import types

    from swarm.medium import Medium, MediumConfig

    clock = [100.0]
    monkeypatch.setattr(wn, "time", types.SimpleNamespace(monotonic=lambda: clock[0], time=wn.time.time,
                                                          perf_counter=wn.time.perf_counter))
    node = _node()
    node.opts = wn.WorldOptions(run="u", mode="realtime")
    node.medium = Medium(MediumConfig(latency_s_per_hop=0.003), np.random.default_rng(0))
    node.hops_at = {0: np.array([[0, 1, 2], [1, 0, 1], [2, 1, 0]])}  # a chain 0 - 1 - 2
    waits: list[float] = []
    got: dict[int, float] = {}

    async def wait(seconds: float) -> None:  # nothing comes in: the clock runs to the wait's end
        for j in (1, 2):  # what the loop sent before it waits again
            if node.pubs["rx"][j].sent:
                got.setdefault(j, clock[0])
        waits.append(seconds)
        clock[0] += seconds

    monkeypatch.setattr(node, "_wait", wait)
    node.inbox.realtime_tx.append(_dgram(0, 0))
    asyncio.run(node._tick_period(100.05, {}))
    assert got[1] - 100.0 == pytest.approx(0.003, abs=1e-6), got  # one hop
    assert got[2] - 100.0 == pytest.approx(0.006, abs=1e-6), got  # two
    assert min(waits) > 0
    # a copy due by its seconds but not by its tick (--latency-ticks too) waits for its tick
    node.medium = Medium(MediumConfig(latency_ticks_per_hop=1, latency_s_per_hop=0.001), np.random.default_rng(0))
    node.inbox.realtime_tx.append(_dgram(0, 0, seq=2))
    waits.clear()
    asyncio.run(node._tick_period(clock[0] + 0.05, {}))
    assert node.medium.pending() == 2 and len(waits) <= 10 and min(waits) > 0, waits


def test_a_process_replaced_between_two_ticks_gets_its_peers_whole_beliefs() -> None:
    """A robot whose process went and came back before a tick noticed is lost for that tick
    and back on the next, as any rejoin: its peers, which would otherwise have seen it in
    reach all along, then send the new process their whole beliefs (it knows nothing yet)."""
    from swarm.protocol import ObsBatch, RadioState, TickObs
    from swarm.robot_node import FULL_EVERY, RobotNode, RobotOptions
    from swarm.transport import loopback_endpoint
    from worldsim.memory import RobotMemory

    node = _node()
    for i in range(3):
        node._on_alive(_token(node, i, "put"))
    peer = RobotNode(RobotOptions(robot=0, run="u", connect=(loopback_endpoint(),)))
    peer.n, peer.prev_peers = 3, frozenset()
    peer.mem = RobotMemory(0, 3, 0, node.world.occupied.shape, node.starts)
    tx = _Pub()

    def tick() -> None:  # the world's tick as the lockstep loop runs it, robot 0 taking its observation
        node._apply_liveliness()
        node._send_tick()
        msg = decode(node.pubs["obs"][0].sent[-1], (TickObs, ObsBatch))
        for o in msg.obs if isinstance(msg, ObsBatch) else (msg,):
            peer._take_obs(o, tx)
        node.st = engine.step(node.st, node.world)

    tick()
    assert {p for p, _ in peer.peers} == {1, 2}
    tx.sent.clear()
    node._on_alive(_token(node, 2, "delete"))
    node._on_alive(_token(node, 2, "put"))
    for _ in range(3):
        tick()
    assert node.st.alive[2] and node.st.tick < FULL_EVERY
    fulls = [s.tick for p in tx.sent for d in decode(p, TxBatch).datagrams if (s := decode(d.body, RadioState)).full]
    assert fulls, "robot 0 never sent robot 2's new process its whole belief"


def test_a_digest_mismatch_names_every_cause_that_applies(caplog) -> None:
    """With a robot lost and an imperfect radio, a mismatch may come of either: both are named
    (the loss alone was, however lossy the radio); a peer's rejoin is named too."""
    import logging

    from swarm.medium import Medium, MediumConfig
    from swarm.protocol import Plan

    node = _node()
    node.medium = Medium(MediumConfig(loss=0.3), np.random.default_rng(0))
    for i in range(3):
        node._on_alive(_token(node, i, "put"))
    node._apply_liveliness()
    node._on_alive(_token(node, 2, "delete"))
    node._apply_liveliness()

    def commit(i: int) -> str:
        caplog.clear()
        path = node.st.pos[i : i + 1].copy()
        with caplog.at_level(logging.WARNING, logger="swarm.world_node"):
            node._commit(i, Plan(tick=0, robot=i, seq=1, path=path, goal=tuple(path[0]), index=0, idle=True,
                                 digest="x"))
        said = [r.getMessage() for r in caplog.records if "differs from the engine" in r.getMessage()]
        assert len(said) == 1, said
        return said[0]

    said = commit(0)
    assert "robot 2 was lost at tick 0" in said and "the radio is lossy" in said, said
    node._on_alive(_token(node, 2, "put"))
    node._apply_liveliness()
    said = commit(1)
    assert "robot 2 rejoined" in said and "the radio is lossy" in said and "it rejoined" not in said, said
    said = commit(2)
    assert "it rejoined" in said and "robot 2 rejoined" not in said, said


class _Metrics:
    def put(self, payload: bytes) -> None:
        pass


def _ticking(mode: str, **opts) -> wn.WorldNode:
    node = wn.WorldNode(RunConfig(episode=EpisodeConfig(n_robots=3)), make_map("std", seed=0),
                        wn.WorldOptions(run="u", mode=mode, **opts))
    node.pubs = {"obs": [_Pub() for _ in range(3)], "rx": [_Pub() for _ in range(3)]}
    node.pub_metrics = _Metrics()
    node.st = engine.reset(node.world, node.starts)
    node._unrouted = []
    return node


def test_the_worlds_per_tick_state_holds_what_is_still_needed_only() -> None:
    """A long run: the comm graphs kept per tick are those a datagram may still be routed on
    (realtime: the current tick's; lockstep: every tick after the last one routed, however far
    behind), not the last 4096 ticks' (67 MB for a team of 64); the trajectory (positions per
    tick, decisions) is kept only for --trajectory."""
    node = _ticking("realtime")
    for _ in range(60):
        node._send_tick()
        node._publish_metrics()
        node.st = engine.step(node.st, node.world)
    assert list(node.hops_at) == [59]
    assert node.traj.pos == [] and node.traj.connected == [] and node.traj.decisions == []

    node = _ticking("lockstep")
    for t in range(60):
        node._send_tick(flush=False)
        node._unrouted.append((t, [0, 1, 2]))  # no robot's state has come: nothing is routed
        node.st = engine.step(node.st, node.world)
    assert list(node.hops_at) == list(range(60))  # every one may still be routed
    node.routed_through = 49
    node._send_tick(flush=False)
    assert list(node.hops_at) == list(range(50, 61))


def test_the_trajectory_is_kept_for_the_trajectory_file() -> None:
    node = _ticking("realtime", trajectory=True)
    seen = []
    for _ in range(5):
        node._send_tick()
        node._publish_metrics()
        seen.append(node.st.pos.copy())
        node.st = engine.step(node.st, node.world)
    assert len(node.traj.connected) == 5
    np.testing.assert_array_equal(np.stack(node.traj.pos), np.stack(seen))


@pytest.mark.parametrize(("live", "says"), [(set(range(28)), "robots 28-63 (36 of 64) did not come up within 0.2 s"),
                                            (set(range(64)) - {5}, "robot 5 did not come up within 0.2 s")])
def test_robots_that_do_not_come_up_are_named_as_runs_with_the_flag_that_waits_longer(live, says) -> None:
    """A team of 64 whose robots 28..63 were slow to start: the world said "robots [28, 29,
    ..., 63] did not come up within 0 s" (a list 150 wide, a 0.2 s timeout rounded to 0 s)
    and not what to do about it."""
    import asyncio
    from dataclasses import replace

    node = _node(64)
    node.opts = replace(node.opts, ready_timeout=0.2)
    node.live = set(live)
    with pytest.raises(wn.RunFailed) as err:
        asyncio.run(node._wait_ready())
    msg = str(err.value)
    assert msg.startswith(says) and "--ready-timeout" in msg and "\n" not in msg, msg


@pytest.mark.parametrize(("held_s", "cpu_s", "woke_loop_first", "stood_still"),
                         [(3.0, 0.01, False, True),   # SIGSTOP 3 s: Zenoh's thread sees the link closed first
                          (3.0, 0.01, True, True),    # ... or the loop beat first and noted it
                          (0.1, 0.0, False, False),   # the loop beating: the router (or the network) went
                          (3.0, 2.9, False, False)])  # the loop held 3 s by work: Zenoh's threads kept the link
def test_a_world_the_router_dropped_while_it_stood_still_says_so_rather_than_blame_the_router(
        held_s, cpu_s, woke_loop_first, stood_still, caplog) -> None:
    """Multi-host (``swarm world --connect``): the world SIGSTOPped 3 s, past its lease (1 s),
    then woken. The router, which never stopped, had dropped it, and the world said "the link
    to the router ... closed (it stopped, or the network to it went)", blaming the router. The
    link's close comes on Zenoh's thread, before or after the loop's heartbeat has beaten again;
    the router is blamed still where it went while the world's loop beat, or worked."""
    import logging
    from dataclasses import replace

    from swarm.transport import StandStill

    node = _node()
    node.opts = replace(node.opts, connect=("tcp/127.0.0.1:7447",))
    now, cpu = [100.0], [10.0]
    node.still = StandStill(node.opts.lease_ms, monotonic=lambda: now[0], process_time=lambda: cpu[0])
    node.still.beat(0.25)
    now[0], cpu[0] = 100.0 + 0.25 + held_s, 10.0 + cpu_s
    if woke_loop_first:  # the heartbeat's turn: it notes the stand-still and beats again
        node.still.stood_still()
        node.still.beat(0.25)
        now[0] += 0.01
    with caplog.at_level(logging.WARNING, logger="swarm.world_node"):
        node._router_link_closed()
    said = [r.getMessage() for r in caplog.records]
    assert len(said) == 1 and "the link to the router at tcp/127.0.0.1:7447 closed" in said[0], said
    if stood_still:
        assert f"this process stood still for at least {held_s:.1f} s (stopped, or starved of CPU)" in said[0], said
        assert "lease of 1.0 s, so the router dropped it" in said[0] and "it stopped" not in said[0], said
    else:
        assert "(it stopped, or the network to it went)" in said[0] and "stood still" not in said[0], said


@pytest.mark.parametrize(("late_s", "noted"), [(0.55, True), (0.8, True), (0.45, False), (0.1, False)])
def test_a_stand_still_short_of_the_lease_that_can_have_cost_the_link_is_noted(late_s, noted) -> None:
    """The router drops a link silent for its lease (1 s), and keep-alives go every quarter
    lease, so a stop of 0.8 s can end it; the beat after it, 0.25 s apart, can be late by
    only 0.55 s. The rule asked for a beat later than the whole lease, and a robot stopped for
    1.0 s blamed the router (3 of 3 real runs): it notes a beat later than 0.75 - 0.25 s."""
    from swarm.transport import StandStill

    now, cpu = [100.0], [10.0]
    still = StandStill(1000, monotonic=lambda: now[0], process_time=lambda: cpu[0])
    assert still.enough_s(0.25) == pytest.approx(0.5)
    still.beat(0.25)
    now[0] += 0.25 + late_s
    assert still.stood_still() is noted
    if noted:
        assert still.recent_s() == pytest.approx(late_s)
        assert f"stood still for at least {still.recent_s():.1f} s" in still.line() and "lease of 1.0 s" in still.line()


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
@pytest.mark.parametrize("stood_still", [True, False])
def test_a_world_whose_router_link_closed_says_what_its_mode_does_next(mode, stood_still, caplog) -> None:
    """Both lines ended "it goes on to its tick cap", but a lockstep world cannot step without
    its robots, which all leave with the link: it fails at once ("every robot is lost")."""
    import logging
    from dataclasses import replace

    from swarm.transport import StandStill

    node = _node()
    node.opts = replace(node.opts, connect=("tcp/127.0.0.1:7447",), mode=mode)
    now, cpu = [100.0], [10.0]
    node.still = StandStill(node.opts.lease_ms, monotonic=lambda: now[0], process_time=lambda: cpu[0])
    node.still.beat(0.25)
    now[0] += 0.25 + (3.0 if stood_still else 0.1)
    with caplog.at_level(logging.WARNING, logger="swarm.world_node"):
        node._router_link_closed()
    said = [r.getMessage() for r in caplog.records]
    assert len(said) == 1, said
    if mode == "realtime":  # it waits --lost-timeout (60 s) for them to rejoin, then fails; 0 waits to the cap
        assert "it goes on for 60 s (--lost-timeout), then fails, and robots started again meanwhile" in said[0], said
        assert "lockstep" not in said[0], said
        node.opts = replace(node.opts, lost_timeout=0.0)
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="swarm.world_node"):
            node._router_link_closed()
        assert "it goes on to its tick cap, and robots started again" in caplog.records[0].getMessage()
    else:
        assert "this lockstep run ends with them" in said[0] and "tick cap" not in said[0], said


def test_the_world_runs_its_heartbeat_with_the_episode(monkeypatch) -> None:
    """The stand-still above is noted only by a heartbeat that runs: the world's run starts it
    beside its other tasks (on a router of its own here; the session is real, on loopback)."""
    import asyncio
    from dataclasses import replace

    from swarm.transport import loopback_endpoint

    node = _node()
    node.opts = replace(node.opts, listen=(loopback_endpoint(),), ready_timeout=0.6)
    beats = []
    monkeypatch.setattr(node.still, "beat", lambda period_s: beats.append(period_s))
    with pytest.raises(wn.RunFailed):  # no robot comes up
        asyncio.run(node.run())
    assert beats and all(p == 0.25 for p in beats), beats


def test_a_realtime_flood_past_a_robots_ingress_budget_is_dropped_undecoded_counted_and_said_once(
        monkeypatch, caplog) -> None:
    """A robot that sent radio batches as fast as it could cost a realtime world its clock:
    each was decoded before the 64-datagram cap dropped it (1.1 ticks/s instead of 10), and
    64 datagrams of 0.5 MB a tick went on to every robot (846 MB peak, bench/bench_flood.py).
    Past INGRESS_MESSAGES_PER_TICK messages or INGRESS_BYTES_PER_TICK bytes a tick on one of
    its keys, the rest is dropped before decoding; other robots' messages of that tick are
    taken, the budget is new each tick, and the drops are said once."""
    import logging

    from swarm.messages import MAX_MESSAGE_BYTES

    decoded: list[str] = []
    real = wn.decode

    def counting(payload, expected):
        decoded.append("x")
        return real(payload, expected)

    monkeypatch.setattr(wn, "decode", counting)
    node = _node()
    node.opts = wn.WorldOptions(run="u", mode="realtime")
    node._send_tick()
    one = encode(TxBatch(robot=2, datagrams=(_dgram(2, 0),)))
    with caplog.at_level(logging.DEBUG, logger="swarm.world_node"):
        for _ in range(1000):
            node._take(_sample(node, 2, one), node._on_tx)
        node._take(_sample(node, 1, encode(TxBatch(robot=1, datagrams=(_dgram(1, 0),)))), node._on_tx)
    assert len(decoded) == wn.INGRESS_MESSAGES_PER_TICK + 1
    assert node.counters["dropped_undecoded"] == 1000 - wn.INGRESS_MESSAGES_PER_TICK
    assert [d.src for d in node.inbox.realtime_tx].count(1) == 1  # robot 1's, in the same tick, is taken
    said = [r for r in caplog.records if "undecoded" in r.getMessage()]
    assert [r.levelname for r in said][:2] == ["WARNING", "DEBUG"] and len(said) == 1000 - wn.INGRESS_MESSAGES_PER_TICK
    # the budget is new each tick
    node.st = engine.step(node.st, node.world)
    node._take(_sample(node, 2, one), node._on_tx)
    assert node.counters["dropped_undecoded"] == 1000 - wn.INGRESS_MESSAGES_PER_TICK
    # bytes: the first message of a tick always goes, the rest while they fit the budget
    big = encode(Datagram(src=0, dst=-1, seq=1, tick=1, kind="state", body=b"b" * (MAX_MESSAGE_BYTES - 200)))
    for _ in range(3):
        node._take(_sample(node, 0, big), node._on_tx)
    assert node.counters["dropped_undecoded"] == 1000 - wn.INGRESS_MESSAGES_PER_TICK + 3 - 2
    # a key of a robot not in the team: dropped undecoded too (it was decoded, then dropped)
    n_dec = len(decoded)
    node._take(_sample(node, 7, one), node._on_tx)
    node._take(RawSample(node.keys.cmd(9), b"\xc1garbage"), node._on_cmd)
    assert len(decoded) == n_dec and node.counters["dropped_unexpected"] == 2


def test_lockstep_has_no_ingress_budget_and_the_queues_fifo_is_the_robot_the_key_names() -> None:
    """Lockstep ticks last as long as the robots take: a count per tick is no rate there, and
    a budget would drop the very message the world waits for; every message of a robot of the
    team is decoded. The tx and cmd queues keep one FIFO per robot of the team and one for
    every other key (as Keys writes ids: radio/01/tx is no robot's)."""
    node = _node(sent=1)
    for k in range(3 * wn.INGRESS_MESSAGES_PER_TICK):
        node._take(_sample(node, 2, encode(TxBatch(robot=2, datagrams=(_dgram(2, 0, seq=k + 1),)))), node._on_tx)
    assert node.counters["dropped_undecoded"] == 0 and (0, 2) in node.inbox.states
    keys = node.keys
    assert [node._sender(k) for k in (keys.tx(0), keys.cmd(2), keys.tx(3), keys.tx(65535), f"{keys.prefix}/radio/01/tx",
                                      f"{keys.prefix}/radio/abc/tx", f"{keys.prefix}/radio/-1/tx", "x")] == [
        0, 2, -1, -1, -1, -1, -1, -1]


# --- found by mutating the world node (what the tests above let through) -------------------


def test_the_ideal_radio_routes_along_the_comm_graph_with_hop_counts_and_a_unicast_to_its_robot_only() -> None:
    """Without a medium (the ideal radio) a datagram reaches every robot of its sender's
    component and no other, with the graph distance as its hops, and a unicast only the
    robot it names. The tests above route on a start where everyone is one hop from
    everyone, so a copy for a robot out of reach, every copy counted one hop, or a unicast
    handed to the whole component went through them (only the multi-process runs of
    tests/test_runtime.py, broadcasts only, looked at it)."""
    node = _node(4)
    assert node.medium is None
    node.hops_at[0] = np.array([[0, 1, 2, -1], [1, 0, 1, -1], [2, 1, 0, -1], [-1, -1, -1, 0]])  # 0-1-2, 3 alone
    unicast = Datagram(src=2, dst=1, seq=2, tick=0, kind="state", body=b"u")
    node._route([_dgram(0, 0), unicast, _dgram(3, 0)], 0)
    got = {j: sorted((d.src, d.dst, d.hops, d.rx_tick) for d in node.pending[j]) for j in range(4)}
    assert got == {0: [], 1: [(0, -1, 1, 0), (2, 1, 1, 0)], 2: [(0, -1, 2, 0)], 3: []}


def test_a_tick_is_routed_once_every_robot_of_it_that_is_still_running_has_sent_its_state() -> None:
    """The lockstep barrier: a tick's states go out only once each robot alive at that tick
    has sent its own, the first robot's too; a robot whose process is gone is not waited for."""
    node = _node(sent=2)
    node.live = {0, 1, 2}
    node.hops_at = {t: np.array([[0, 1, 1], [1, 0, 1], [1, 1, 0]]) for t in range(2)}

    def state(r: int, t: int) -> None:
        node._on_tx(_sample(node, r, encode(TxBatch(robot=r, datagrams=(_dgram(r, t, t + 1),)))))

    for r in (2, 1):  # robot 0 last
        state(r, 0)
        assert node._route_arrived() is True and node.routed_through == -1 and not any(node.pending.values())
    state(0, 0)
    assert node._route_arrived() is True and node.routed_through == 0  # tick 1 is still owed
    assert {j: sorted(d.src for d in node.pending[j]) for j in range(3)} == {0: [1, 2], 1: [0, 2], 2: [0, 1]}
    node.live.discard(0)  # its token went before it sent tick 1's state
    state(1, 1)
    assert node._route_arrived() is True and node.routed_through == 0
    state(2, 1)
    assert node._route_arrived() is False and node.routed_through == 1


def test_a_rejoined_process_counts_its_radio_batches_from_zero() -> None:
    """A DecideReq tells its robot how many radio batches came before it (rx_seq); a new
    process has heard none of its predecessor's, and would wait RX_WAIT_MAX_S for each
    decision for batches that never come were the count not started again."""
    node = _node()
    for i in range(3):
        node._on_alive(_token(node, i, "put"))
    node._apply_liveliness()
    node._send_tick()
    node._route([_dgram(0, 0)], 0)
    node._flush_pending(0, every=True)
    assert int(node.rx_seq[2]) == 1
    node._on_alive(_token(node, 2, "delete"))
    node._apply_liveliness()
    node._on_alive(_token(node, 2, "put"))
    node._apply_liveliness()
    assert node.st.alive[2] and int(node.rx_seq[2]) == 0 and int(node.rx_seq[1]) == 1


@pytest.mark.parametrize("kind", ["tx", "cmd"])
def test_a_payload_that_does_not_decode_is_counted_malformed(kind: str) -> None:
    node = _node(sent=1)
    handler, key = (node._on_tx, node.keys.tx(1)) if kind == "tx" else (node._on_cmd, node.keys.cmd(1))
    node._take(RawSample(key, b"\x93\x01\x02"), handler)
    assert node.counters["received"] == 1 and node.counters["dropped_malformed"] == 1
    assert node.counters["dropped_unexpected"] == 0 and not node.inbox.states and not node.inbox.plans


def test_a_tx_batch_naming_another_robot_is_dropped_with_its_want() -> None:
    """A batch on robot 2's key in robot 1's name is not taken, not even the want it carries
    (an empty batch has no datagram whose sender would give it away)."""
    node = _node(sent=3)
    node._on_tx(_sample(node, 2, encode(TxBatch(robot=1, datagrams=(), want_through=0))))
    assert node.counters["dropped_unexpected"] == 1 and node.rx_wanted == {}


def test_the_radio_copy_of_a_dropped_plan_goes_to_no_peer() -> None:
    """A plan whose path is unusable is dropped and its robot stays; its peers must not hear
    the path it did not take."""
    import asyncio

    from swarm.protocol import Plan

    node = _node()
    node.live = {0, 1, 2}
    node._send_tick()
    node.st = _with_due(node.st, [1])
    pos = node.st.pos[1].tolist()
    path = np.asarray([pos, [pos[0] + 5, pos[1] + 5]], np.int32)  # jumps over cells
    d = Datagram(src=1, dst=-1, seq=9, tick=0, kind="plan", body=b"p")
    node.inbox.plans[(1, 1)] = Plan(tick=0, robot=1, seq=1, path=path, goal=tuple(path[-1]), index=0, idle=False,
                                    digest="", radio=(d,))
    node.inbox.radio_plans[(0, 1)] = d
    asyncio.run(node._decisions(0))
    assert node.counters["dropped_unexpected"] == 1
    assert not any(node.pending.values())

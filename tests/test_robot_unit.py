"""A robot node's message handling without processes: a batch of radio datagrams is heard
exactly as the obvious one-by-one code hears it (hostile datagrams included), and the
observations of an ObsBatch are taken in order, a bad one dropped and counted."""

from __future__ import annotations

import numpy as np
import pytest

from swarm.messages import Datagram, decode, encode
from swarm.protocol import ObsBatch, RadioPlan, RadioState, TickObs, codes_bytes
from swarm.robot_node import RobotNode, RobotOptions
from swarm.transport import loopback_endpoint
from worldsim.memory import RobotMemory, pack_belief, unpack_belief

pytestmark = pytest.mark.timeout(60)

N, ME, SHAPE = 5, 1, (40, 30)


def _node() -> RobotNode:
    node = RobotNode(RobotOptions(robot=ME, run="u", connect=(loopback_endpoint(),)))
    node.n = N
    node.mem = RobotMemory(ME, N, 0, SHAPE, np.zeros((N, 2), np.int32))
    node.prev_peers = frozenset()
    return node


def _state(rng, src: int, tick: int, *, robot: int | None = None, full: bool = False, n: int = 12) -> Datagram:
    cells = np.stack([rng.integers(0, SHAPE[0], n), rng.integers(0, SHAPE[1], n)], axis=1).astype(np.int32)
    codes = rng.integers(1, 3, n).astype(np.uint8)
    path = np.stack([rng.integers(0, SHAPE[0], 6), rng.integers(0, SHAPE[1], 6)], axis=1).astype(np.int32)
    other = rng.integers(0, 3, SHAPE).astype(np.uint8)
    body = RadioState(tick=tick, robot=src if robot is None else robot, path=path, cells=cells,
                      codes=codes_bytes(codes), full=pack_belief(other) if full else b"")
    return Datagram(src=src, dst=-1, seq=tick, tick=tick, kind="state", body=encode(body), hops=1, rx_tick=tick)


def _plan(rng, src: int, tick: int) -> Datagram:
    path = np.stack([rng.integers(0, SHAPE[0], 9), rng.integers(0, SHAPE[1], 9)], axis=1).astype(np.int32)
    return Datagram(src=src, dst=-1, seq=tick, tick=tick, kind="plan",
                    body=encode(RadioPlan(tick=tick, robot=src, path=path)), hops=1, rx_tick=tick)


def _hostile(rng, k: int) -> Datagram:
    """One bad datagram of each kind a peer (or a broken medium) could send."""
    good = _state(rng, 2, 7)
    bad_cells = RadioState(tick=7, robot=2, path=np.array([[1, 1]], np.int32), cells=np.array([[SHAPE[0], 0]], np.int32),
                           codes=b"\x01", full=b"")
    kinds = [
        Datagram(src=ME, dst=-1, seq=1, tick=7, kind="state", body=good.body),  # from myself
        Datagram(src=N, dst=-1, seq=1, tick=7, kind="state", body=good.body),  # no such robot
        _state(rng, 2, 7, robot=3),  # the body names another robot
        Datagram(src=2, dst=-1, seq=1, tick=7, kind="state", body=encode(bad_cells)),  # off the map
        Datagram(src=2, dst=-1, seq=1, tick=7, kind="state", body=encode(RadioState(
            tick=7, robot=2, path=np.zeros((0, 2), np.int32), cells=np.zeros((0, 2), np.int32), codes=b"", full=b""))),
        Datagram(src=2, dst=-1, seq=1, tick=7, kind="state", body=encode(RadioState(
            tick=7, robot=2, path=np.array([[1, 1]], np.int32), cells=np.array([[2, 2]], np.int32), codes=b"\x03", full=b""))),
        Datagram(src=2, dst=-1, seq=1, tick=7, kind="state", body=encode(RadioState(
            tick=7, robot=2, path=np.array([[1, 1]], np.int32), cells=np.array([[2, 2]], np.int32), codes=b"\x01\x01", full=b""))),
        Datagram(src=2, dst=-1, seq=1, tick=7, kind="state", body=encode(RadioState(
            tick=7, robot=2, path=np.array([[1, 1]], np.int32), cells=np.zeros((0, 2), np.int32), codes=b"", full=b"junk"))),
        Datagram(src=2, dst=-1, seq=1, tick=7, kind="gossip", body=good.body),  # unknown kind
        Datagram(src=2, dst=-1, seq=1, tick=7, kind="plan", body=good.body),  # a state body as a plan
        Datagram(src=2, dst=-1, seq=1, tick=7, kind="state", body=b"\x93\x01\x02"),  # not a message
        Datagram(src=3, dst=-1, seq=1, tick=7, kind="plan", body=encode(RadioPlan(
            tick=7, robot=3, path=np.array([[0, SHAPE[1]]], np.int32)))),  # a plan off the map
    ]
    return kinds[k % len(kinds)]


def _batch(rng, size: int, hostile: int) -> list[Datagram]:
    out = []
    for t in range(size):
        src = int(rng.choice([0, 2, 3, 4]))
        out.append(_plan(rng, src, t) if rng.random() < 0.2 else _state(rng, src, t, full=rng.random() < 0.1))
    for _ in range(hostile):
        out.insert(int(rng.integers(0, len(out) + 1)), _hostile(rng, int(rng.integers(0, 100))))
    return out


def _same(a: RobotNode, b: RobotNode) -> None:
    np.testing.assert_array_equal(a.mem.belief, b.mem.belief)
    np.testing.assert_array_equal(a.mem.heard_tick, b.mem.heard_tick)
    for pa, pb in zip(a.mem.heard_path, b.mem.heard_path, strict=True):
        np.testing.assert_array_equal(pa, pb)
    assert a.counters["dropped_malformed"] == b.counters["dropped_malformed"]


@pytest.mark.parametrize("hostile", [0, 1, 3])
def test_a_batch_is_heard_as_one_by_one(hostile: int) -> None:
    """Clean batches take the vectorised path, a batch with a bad datagram in it falls back
    to one by one: both are held to the one-by-one code, and both paths are taken."""
    rng = np.random.default_rng(hostile)
    fast, slow = _node(), _node()
    fell_back = []
    fast._hear = lambda d, hear=fast._hear: (fell_back.append(d), hear(d))[1]
    paths, bad = {"fast": 0, "one by one": 0}, 0
    for k in range(40):
        h = hostile if k % 2 else 0  # every other batch is clean
        batch = _batch(rng, int(rng.integers(1, 40)), h)
        before = len(fell_back)
        fast._hear_all(batch)
        for d in batch:
            slow._hear(d)
        _same(fast, slow)
        paths["one by one" if len(fell_back) > before else "fast"] += 1
        bad += h
    assert paths == ({"fast": 20, "one by one": 20} if hostile else {"fast": 40, "one by one": 0})
    assert fast.counters["dropped_malformed"] == bad
    assert (fast.mem.belief > 0).any()


def test_every_hostile_datagram_is_dropped_whole() -> None:
    rng = np.random.default_rng(5)
    for k in range(12):
        node = _node()
        node._hear(_hostile(rng, k))
        assert node.counters["dropped_malformed"] == 1, k
        assert not node.mem.belief.any() and not node.mem.heard_tick.any(), k


def test_a_datagram_in_its_own_name_is_dropped_one_by_one_too() -> None:
    """The one-by-one path (what a batch with anything wrong in it falls back to) drops a
    datagram from the robot itself: its own old state would overwrite its own path."""
    node = _node()
    mine = _state(np.random.default_rng(2), ME, 7, full=True)
    before = [p.copy() for p in node.mem.heard_path]
    node._hear(mine)
    assert node.counters["dropped_malformed"] == 1
    assert not node.mem.belief.any() and not node.mem.heard_tick.any()
    for a, b in zip(node.mem.heard_path, before, strict=True):
        np.testing.assert_array_equal(a, b)


def test_merging_cells_that_come_twice_keeps_the_larger_code() -> None:
    mem = RobotMemory(0, 1, 0, (4, 4), np.zeros((1, 2), np.int32))
    cells = np.array([[1, 1], [1, 1], [2, 3], [2, 3], [0, 0]], np.int32)
    mem.merge_cells(cells, np.array([2, 1, 1, 2, 1], np.uint8))
    expect = np.zeros((4, 4), np.uint8)
    expect[1, 1] = expect[2, 3] = 2
    expect[0, 0] = 1
    np.testing.assert_array_equal(mem.belief, expect)


@pytest.mark.parametrize("seed", range(10))
def test_merging_cells_is_the_cell_by_cell_maximum(seed: int) -> None:
    """``merge_cells`` (one ``np.maximum.at``) against the plain loop over the cells, on a
    belief that already knows some: repeats with either code first, the map's corners, no
    cell at all; and ``merge_full`` against the loop over the whole raster."""
    rng = np.random.default_rng(seed)
    h, w = (int(v) for v in rng.integers(1, 12, size=2))
    mem = RobotMemory(0, 1, 0, (h, w), np.zeros((1, 2), np.int32))
    mem.belief[:] = rng.integers(0, 3, (h, w))
    m = int(rng.integers(0, 60)) if seed else 0
    corners = np.array([[0, 0], [h - 1, w - 1]] * (seed % 2)).reshape(-1, 2)
    cells = np.concatenate([np.stack([rng.integers(0, h, m), rng.integers(0, w, m)], 1), corners]).astype(np.int32)
    codes = rng.integers(0, 3, len(cells)).astype(np.uint8)
    want = mem.belief.copy()
    for (r, c), code in zip(cells.tolist(), codes.tolist(), strict=True):
        want[r, c] = max(want[r, c], code)
    mem.merge_cells(cells, codes)
    np.testing.assert_array_equal(mem.belief, want)
    other = rng.integers(0, 3, (h, w)).astype(np.uint8)
    for r in range(h):
        for c in range(w):
            want[r, c] = max(want[r, c], other[r, c])
    mem.merge_full(pack_belief(other))
    np.testing.assert_array_equal(mem.belief, want)


def test_an_index_past_the_end_of_a_new_path_holds_the_robot_at_its_end() -> None:
    """In realtime the world may still count along the old, longer path when it reports a
    tick: the robot then stands at the end of its new path, which stays its remaining path."""
    mem = RobotMemory(0, 2, 0, (6, 6), np.array([[1, 1], [4, 4]], np.int32))
    mem.set_path(3, np.array([[2, 2], [2, 3]], np.int32))
    mem.observe(4, (2, 3), 5, np.zeros((0, 2), np.int32), np.zeros(0, np.uint8))
    np.testing.assert_array_equal(mem.remaining(), [[2, 3]])
    np.testing.assert_array_equal(mem.heard_path[0], [[2, 3]])
    assert mem.knowledge(4).view.pos[0].tolist() == [2, 3]


class _Pub:
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.sent.append(payload)


def _obs(tick: int, robot: int = ME, codes: bytes = b"\x01", flush: bool = False) -> TickObs:
    return TickObs(tick=tick, robot=robot, pose=(0, 0), path_idx=0, cells=np.array([[tick, 0]], np.int32), codes=codes,
                   peers=(), alive=b"\x01" * N, arrived=True, blocked=False, decide=False, rx_seq=0, flush=flush)


def test_an_obs_batch_is_taken_in_order_and_a_bad_observation_is_dropped() -> None:
    node, pub = _node(), _Pub()
    batch = ObsBatch(robot=ME, obs=(_obs(0), _obs(1, robot=2), _obs(2, codes=b"\x07"), _obs(3, flush=True)))
    for o in batch.obs:
        node._take_obs(o, pub)
    assert node.counters["dropped_malformed"] == 2
    assert node.tick == 3
    assert node.mem.belief[0, 0] == 1 and node.mem.belief[3, 0] == 1
    assert not node.mem.belief[1:3].any()
    assert len(pub.sent) == 1  # the flush tick sends the held states of ticks 0 and 3


def test_the_whole_belief_goes_out_every_full_every_ticks_with_the_same_peers() -> None:
    """With no peer coming into reach, a robot's radio state carries its whole belief every
    FULL_EVERY ticks only (which makes good the deltas a lossy radio dropped)."""
    from swarm.protocol import TxBatch
    from swarm.robot_node import FULL_EVERY

    node, pub = _node(), _Pub()
    node.prev_peers = frozenset({2})
    for t in range(1, FULL_EVERY + 1):
        node._take_obs(TickObs(tick=t, robot=ME, pose=(0, 0), path_idx=0, cells=np.array([[t, 0]], np.int32),
                               codes=b"\x01", peers=((2, 1),), alive=b"\x01" * N, arrived=True, blocked=False,
                               decide=False, rx_seq=0, flush=True), pub)
    states = [decode(d.body, RadioState) for p in pub.sent for d in decode(p, TxBatch).datagrams]
    assert [s.tick for s in states] == list(range(1, FULL_EVERY + 1))
    assert [s.tick for s in states if s.full] == [FULL_EVERY]
    np.testing.assert_array_equal(unpack_belief(states[-1].full, SHAPE), node.mem.belief)


class _Done(Exception):
    pass


class _WorldTokenSeenThenGone:
    """What the world-token watch reads: the world's token seen, then gone."""

    def __init__(self) -> None:
        from swarm.transport import RawSample

        self.items = [RawSample("w", b"", kind="put"), RawSample("w", b"", kind="delete")]

    async def get(self):
        return self.items.pop(0)


class _Sub:
    """What the body task reads: the payloads given, then the end of the test."""

    def __init__(self, payloads: list[bytes]) -> None:
        self.items = list(payloads)

    async def get(self):
        from swarm.transport import RawSample

        if not self.items:
            raise _Done
        return RawSample("k", self.items.pop(0))


def test_the_body_task_takes_observations_batched_or_not_and_queues_decisions() -> None:
    import asyncio

    from swarm.protocol import DecideReq

    node, pub = _node(), _Pub()
    req = DecideReq(tick=4, robot=ME, seq=1, rx_seq=0, goal_row=-1, goal_col=-1)
    sub = _Sub([
        encode(ObsBatch(robot=2, obs=(_obs(0),))),  # a batch for another robot: dropped whole
        encode(ObsBatch(robot=ME, obs=(_obs(1), _obs(2, robot=2)))),  # the second one is not ours
        encode(_obs(3, flush=True)),
        encode(req),
        b"\x00garbage",
    ])

    async def main() -> None:
        with pytest.raises(_Done):
            await node._body(sub, pub)

    asyncio.run(main())
    assert node.counters["dropped_malformed"] == 3
    assert node.counters["received"] == 5
    assert node.mem.belief[1, 0] == 1 and node.mem.belief[3, 0] == 1
    assert not node.mem.belief[0].any() and not node.mem.belief[2].any()
    assert node.decide_q.qsize() == 1 and node.decide_q.get_nowait() == req
    assert len(pub.sent) == 1  # the flush tick's TxBatch: the states of ticks 1 and 3


def test_datagrams_riding_on_an_obs_batch_are_heard_after_its_observations() -> None:
    """The medium hands what it holds for a robot over inside its next ObsBatch: the same
    belief and peers' paths as the observations and then an RxBatch of those datagrams."""
    import asyncio

    rng = np.random.default_rng(5)
    rx = tuple(_batch(rng, 12, 1))  # one of them hostile: dropped and counted the same way
    obs = (_obs(0), _obs(1, flush=True))
    riding, separate = _node(), _node()
    for node, payloads in ((riding, [encode(ObsBatch(robot=ME, obs=obs, rx=rx))]),
                           (separate, [encode(ObsBatch(robot=ME, obs=obs))])):
        async def main(node=node, payloads=payloads) -> None:
            with pytest.raises(_Done):
                await node._body(_Sub(payloads), _Pub())

        asyncio.run(main())
    separate._hear_all(rx)
    _same(riding, separate)
    assert riding.counters["dropped_malformed"] == 1 and (riding.mem.belief > 0).sum() > 2


def test_status_names_the_spec_each_robot_runs():
    """``swarm status`` shows the spec, the default spelt out (so whether the shield is on
    shows), a baseline by name, and nothing for the leader, which runs no policy."""
    import json

    from swarm.deciders import default_decider_spec
    from swarm.protocol import WorldInfo

    info = WorldInfo(run="r", mode="lockstep", episode=json.dumps({"n_robots": 4}), seed=0, height=20, width=20,
                     starts=np.array([[5, 5], [5, 6], [5, 7], [5, 8]], np.int32),
                     deciders=json.dumps({"2": "nearest", "3": "default"}))
    got = {}
    for rid in range(4):
        node = RobotNode(RobotOptions(robot=rid, run="r", connect=(loopback_endpoint(),)))
        node._setup(info)
        st = node.status()
        got[rid] = (st.policy_kind, st.policy_path)
    assert got[0] == ("leader", "")
    assert got[1][1] == default_decider_spec() and got[1][1] != ""
    assert got[2] == ("baseline", "nearest")
    assert got[3][1] == default_decider_spec()  # 'default' spelt out too


def test_a_policy_swapped_in_mid_decision_does_not_take_the_old_deciders_plan_as_its_own():
    """`swarm policy set` loads the new decider on a thread and swaps it in whenever it is
    ready, which may be while a decision is under way: that decision's plan is the old
    decider's, and so is its label (the world's metrics name the deciders from it)."""
    import asyncio
    import json

    from swarm.messages import PolicySwap
    from swarm.protocol import DecideReq, Plan, WorldInfo

    info = WorldInfo(run="r", mode="lockstep", episode=json.dumps({"n_robots": 3}), seed=0, height=20, width=20,
                     starts=np.array([[5, 5], [5, 6], [5, 7]], np.int32), deciders=json.dumps({"2": "nearest"}))
    node, pub = RobotNode(RobotOptions(robot=2, run="r", connect=(loopback_endpoint(),))), _Pub()
    node._setup(info)
    rows, cols = np.mgrid[2:9, 3:11]
    cells = np.stack([rows.ravel(), cols.ravel()], axis=1).astype(np.int32)
    node._take_obs(TickObs(tick=0, robot=2, pose=(5, 7), path_idx=0, cells=cells, codes=b"\x01" * len(cells),
                           peers=((0, 1), (1, 1)), alive=b"\x01" * 3, arrived=True, blocked=False, decide=True,
                           rx_seq=0, flush=True), pub)
    old = node.decider

    class SwappedWhileItScores:
        """``nearest``, with the swap thread landing while it scores the candidates."""

        name = old.name

        def scores(self, ctx):
            assert node.swap_policy(encode(PolicySwap(path="greedy")))  # the thread's work, done now
            return old.scores(ctx)

    node.decider = SwappedWhileItScores()

    cmd = _Pub()

    async def main() -> None:
        planned = asyncio.Event()
        cmd.put = lambda payload: (cmd.sent.append(payload), planned.set())
        task = asyncio.create_task(node._decisions(cmd))
        node.decide_q.put_nowait(DecideReq(tick=0, robot=2, seq=1, rx_seq=0, goal_row=-1, goal_col=-1))
        await planned.wait()
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)

    asyncio.run(asyncio.wait_for(main(), 10))
    (plan,) = [decode(p, Plan) for p in cmd.sent]
    assert plan.decider == "nearest", plan.decider
    assert node.decider.name == "greedy" and node.policy_spec == "greedy"  # the next decision is the new one's


def test_a_policy_the_robot_cannot_load_is_refused_and_logged_and_the_old_one_kept(tmp_path, caplog):
    """A policy that loads where `swarm policy set` runs may not where the robot runs (another
    host, another file there): the robot refuses it, keeps its decider, and says so in its own
    log too, which had only the swaps that worked."""
    import json
    import logging

    from swarm.messages import Ack, PolicySwap
    from swarm.protocol import WorldInfo

    info = WorldInfo(run="r", mode="lockstep", episode=json.dumps({"n_robots": 3}), seed=0, height=20, width=20,
                     starts=np.array([[5, 5], [5, 6], [5, 7]], np.int32), deciders=json.dumps({"2": "nearest"}))
    node = RobotNode(RobotOptions(robot=2, run="r", connect=(loopback_endpoint(),)))
    node._setup(info)
    old = node.decider
    (tmp_path / "bad.onnx").write_bytes(b"not an onnx model")
    with caplog.at_level(logging.WARNING, logger="swarm.robot_node"):
        ack = decode(node.swap_policy(encode(PolicySwap(path=str(tmp_path / "bad.onnx")))), Ack)
    assert not ack.ok and "is not a loadable ONNX model" in ack.detail
    assert node.decider is old and node.policy_spec == "nearest" and node.status().policy_path == "nearest"
    said = [r.getMessage() for r in caplog.records]
    assert any(f"robot 2 refused the policy {tmp_path / 'bad.onnx'} (" in m and "it keeps deciding with nearest" in m
               for m in said), said


def test_status_says_where_the_robot_is_and_where_it_goes():
    """The status carries the robot's cell, the goal of its last decision and the moves left
    on its path: none of them before it has observed or decided, then what it was told and
    what it decided, as it moves along."""
    import json

    from swarm.protocol import WorldInfo
    from worldsim.decision import decide

    info = WorldInfo(run="r", mode="lockstep", episode=json.dumps({"n_robots": 3}), seed=0, height=20, width=20,
                     starts=np.array([[5, 5], [5, 6], [5, 7]], np.int32), deciders=json.dumps({"2": "nearest"}))
    node, pub = RobotNode(RobotOptions(robot=2, run="r", connect=(loopback_endpoint(),))), _Pub()
    node._setup(info)
    st = node.status()
    assert (st.row, st.col, st.goal_row, st.goal_col, st.path_left) == (-1, -1, -1, -1, -1)
    # it sees a free room around it at tick 0
    rows, cols = np.mgrid[2:9, 3:11]
    cells = np.stack([rows.ravel(), cols.ravel()], axis=1).astype(np.int32)
    obs = TickObs(tick=0, robot=2, pose=(5, 7), path_idx=0, cells=cells, codes=b"\x01" * len(cells),
                  peers=((0, 1), (1, 1)), alive=b"\x01" * 3, arrived=True, blocked=False, decide=True, rx_seq=0,
                  flush=True)
    node._take_obs(obs, pub)
    st = node.status()
    assert (st.row, st.col, st.path_left) == (5, 7, 0) and (st.goal_row, st.goal_col) == (-1, -1)
    d = decide(node.mem.knowledge(0), node.cfg, node.decider, node.rng)
    assert len(d.path) >= 2, "it moves"
    node.last_decision = d
    node.mem.set_path(0, d.path)
    st = node.status()
    assert (st.goal_row, st.goal_col) == tuple(int(v) for v in d.goal)
    assert (st.row, st.col, st.path_left) == (5, 7, len(d.path) - 1)
    # one move along its path
    step = tuple(int(v) for v in d.path[1])
    node._take_obs(TickObs(tick=1, robot=2, pose=step, path_idx=1, cells=cells[:0], codes=b"", peers=obs.peers,
                           alive=obs.alive, arrived=False, blocked=False, decide=False, rx_seq=0, flush=True), pub)
    st = node.status()
    assert (st.row, st.col, st.path_left, st.tick) == (*step, len(d.path) - 2, 1)


@pytest.mark.parametrize("busy", [True, False])
def test_the_heartbeat_tells_a_process_that_got_no_cpu_from_a_long_decision(busy: bool) -> None:
    """The loop held past the lease: by work (a long decision; Zenoh's threads keep the link,
    so the robot was not away) or with no CPU (SIGSTOP, starvation: the router drops it)."""
    import asyncio
    import time

    node = RobotNode(RobotOptions(robot=1, run="hb", connect=(loopback_endpoint(),), lease_ms=200))

    share = []

    async def main() -> None:
        beat = asyncio.create_task(node.still.run(period_s=0.05))
        await asyncio.sleep(0.12)
        t0, c0 = time.monotonic(), time.process_time()
        if busy:
            while time.process_time() - c0 < 0.6 or time.monotonic() - t0 < 0.6:  # CPU work that holds the loop
                sum(range(1000))
        else:
            time.sleep(0.6)  # noqa: ASYNC251 - on purpose: the loop held, the process given no CPU
        share.append((time.process_time() - c0) / (time.monotonic() - t0))
        await asyncio.sleep(0.12)
        beat.cancel()

    asyncio.run(main())
    assert not node.done.is_set()  # noted only: alone it proves no dropped link
    if busy:
        if share[0] < 0.5:  # a loaded host gave the busy loop 0.6 s of CPU in 4.1 s: starved, as the rule says
            pytest.skip(f"the host gave this process {share[0]:.0%} of a core while it held the loop: no longer "
                        "a process given CPU (the rule itself: test_a_loop_held_past_the_lease_is_away_only_with_under_a_quarter_of_its_time_on_the_cpu)")
        assert node.still.away is None
    else:
        assert node.still.away is not None and 0.4 < node.still.away[1] < 2.0


@pytest.mark.parametrize("cpu_s, away", [(0.6, False), (0.16, False), (0.14, True), (0.0, True)])
def test_a_loop_held_past_the_lease_is_away_only_with_under_a_quarter_of_its_time_on_the_cpu(cpu_s, away) -> None:
    """The heartbeat's rule, on clocks the test holds: the loop held 0.6 s past its beat (the
    lease is 0.2 s) counts as away only when the process had under a quarter of that on the
    CPU. (The real-time test above, busy, failed on a loaded host: its busy loop got 0.6 s of
    CPU in 4.1 s, which this rule rightly calls starved.)"""
    from swarm.transport import StandStill

    node = RobotNode(RobotOptions(robot=1, run="hb", connect=(loopback_endpoint(),), lease_ms=200))
    now, cpu = [100.0], [10.0]
    node.still = StandStill(200, monotonic=lambda: now[0], process_time=lambda: cpu[0])
    node.still.beat(0.05)
    now[0], cpu[0] = 100.0 + 0.05 + 0.6, 10.0 + cpu_s
    assert node.still.stood_still() is away
    assert (node.still.away is not None) is away and (not away or abs(node.still.away[1] - 0.6) < 1e-9)


@pytest.mark.parametrize("stood_still", [True, False])
def test_the_worlds_token_gone_after_a_stand_still_ends_the_run_at_once(stood_still: bool, monkeypatch) -> None:
    """The world's token goes: after a stand-still past the lease it was the router dropping
    this robot, and it leaves at once, its token taken back before a reconnection could
    declare it again; otherwise the world may be ending the run, and it waits 0.5 s for the
    clock's word first."""
    import asyncio
    import time


    class _Token:
        undeclared = False

        def undeclare(self):
            self.undeclared = True

    node = RobotNode(RobotOptions(robot=1, run="hb", connect=(loopback_endpoint(),), lease_ms=200))
    node._token = _Token()
    node.link_closed = stood_still  # the router dropped it: its link closed (swarm.robot_node._link_closed)
    cpu = time.process_time()
    node.still._beat = (time.monotonic() - (1.0 if stood_still else 0.0), cpu, 0.05)
    waits, real = [], asyncio.timeout

    def timeout(delay):  # which waits it went through, not how long they took
        waits.append(delay)
        return real(delay)

    monkeypatch.setattr(asyncio, "timeout", timeout)
    asyncio.run(asyncio.wait_for(node._watch_world(_WorldTokenSeenThenGone()), 5))
    assert node.world_lost and node.done.is_set()
    assert node._token.undeclared is stood_still and (node.still.away is not None) is stood_still
    assert waits == ([] if stood_still else [0.5])


def test_a_stand_still_that_closed_no_link_does_not_take_the_blame_for_the_worlds_token(monkeypatch) -> None:
    """A stand-still is noted from half a lease late (keep-alives go every quarter lease), and a
    stop that short ends no link. The world's token then going with the link still open is the
    world's doing: its run ending (the clock's "done" may come just after the token goes), or
    the world or its router gone. The robot took any token loss within 10 s of such a stall
    for the router dropping it: it left at once, exit 3, "stood still ... so the router dropped
    it", from a run that had ended."""
    import asyncio
    import time


    node = RobotNode(RobotOptions(robot=1, run="hb", connect=(loopback_endpoint(),), lease_ms=1000))
    node.still._beat = (time.monotonic() - 0.25 - 0.6, time.process_time(), 0.25)  # 0.6 s late, no CPU
    assert node.still.stood_still() and not node.link_closed

    def the_end() -> None:  # the clock's word, just after the token's
        node.ended = True
        node.done.set()

    async def main() -> None:
        asyncio.get_running_loop().call_later(0.1, the_end)
        await asyncio.wait_for(node._watch_world(_WorldTokenSeenThenGone()), 5)

    asyncio.run(main())
    assert node.done.is_set() and not node.world_lost
    node.world_lost = True  # had the world gone: the line says so, not that the router dropped this robot
    assert "stood still" not in node._lost_line() and "the world node is gone" in node._lost_line()


def test_a_robot_whose_router_link_closed_is_not_declared_again_on_reconnection() -> None:
    """The router dropped a robot that stood still (SIGSTOP past its lease): Zenoh reconnects a
    few milliseconds after the robot wakes and declares its token again, before the robot's loop
    has seen the world's token go, and the world took the stopped process back into the run for a
    while (tests/test_faults.py's stopped robot, 1 run in 13). The token is taken back when the
    link closes, on Zenoh's thread. (70ad571 took it back in the heartbeat where no router was
    listed: on waking the router is still listed, then again 3 ms on, so it never did.) A router
    restart closes the link as a drop does; a token with no hook shows that Zenoh redeclares."""
    import time

    from swarm.transport import (
        Router,
        alive_tokens,
        client_config,
        declare_token,
        on_link_closed,
        open_session,
    )

    ep = loopback_endpoint()
    node = RobotNode(RobotOptions(robot=1, run="hb", connect=(ep,), lease_ms=1000))

    def tokens(r: Router, want: list[str]) -> list[str]:
        deadline = time.monotonic() + 10
        while (got := alive_tokens(r.session, "hb/**")) != want and time.monotonic() < deadline:
            time.sleep(0.05)
        return got

    router = Router([ep]).open()
    try:
        with open_session(client_config([ep], lease_ms=1000, connect_timeout_ms=5000)) as session:
            node._token = declare_token(session, "hb/robot/1/alive")
            control = declare_token(session, "hb/control/alive")  # no hook: Zenoh declares it again
            links = on_link_closed(session, node._link_closed)
            assert tokens(router, ["hb/control/alive", "hb/robot/1/alive"]) == ["hb/control/alive", "hb/robot/1/alive"]
            router.close()
            router = Router([ep]).open()  # the session reconnects to it
            assert tokens(router, ["hb/control/alive"]) == ["hb/control/alive"]
            links.undeclare()
            control.undeclare()
    finally:
        router.close()


def test_a_robot_whose_router_restarted_says_its_link_closed_not_that_the_world_is_gone() -> None:
    """A separate router restarts (or stalls a second, past the robots' lease, and drops them on
    waking): the robot's link closes, the world's token goes with it, and the robot leaves. The
    world lives on (it reconnects), and by the time the robot looks a router answers again: it
    said "the world node is gone", which sent the user after a world that was running."""
    import asyncio

    from swarm.transport import (
        Router,
        client_config,
        declare_token,
        on_link_closed,
        open_session,
        subscribe_liveliness,
    )

    ep = loopback_endpoint()
    node = RobotNode(RobotOptions(robot=1, run="rr", connect=(ep,), lease_ms=1000))
    cfg = lambda: client_config([ep], lease_ms=1000, connect_timeout_ms=5000)  # noqa: E731
    router = Router([ep]).open()
    try:
        with open_session(cfg()) as world, open_session(cfg()) as session:
            world_token = declare_token(world, "rr/world/alive")  # Zenoh declares it again on reconnection
            node._session = session
            node._token = declare_token(session, "rr/robot/1/alive")
            links = on_link_closed(session, node._link_closed)

            class _Counted:  # the subscription, counting what the robot took from it
                def __init__(self, sub):
                    self.sub, self.took, self.first = sub, 0, asyncio.Event()

                async def get(self):
                    item = await self.sub.get()
                    self.took += 1
                    self.first.set()
                    return item

            async def watch() -> None:
                sub = subscribe_liveliness(session, "rr/world/alive")
                try:
                    counted = _Counted(sub)
                    task = asyncio.create_task(node._watch_world(counted))
                    await asyncio.wait_for(counted.first.wait(), 5)  # it saw the world's token
                    assert counted.took == 1
                    nonlocal router
                    router.close()
                    router = Router([ep]).open()  # both sessions reconnect to it
                    await asyncio.wait_for(task, 10)
                finally:
                    sub.close()

            asyncio.run(watch())
            links.undeclare()
            world_token.undeclare()
    finally:
        router.close()
    assert node.world_lost and node.link_closed and not node.router_lost
    line = node._lost_line()
    assert f"the link to the router at {ep} closed" in line and "a router answers there again" in line, line
    assert "the world node is gone" not in line, line


@pytest.mark.parametrize("stood_still", [True, False])
def test_a_robot_the_clock_told_the_run_ended_is_not_lost_when_the_worlds_token_goes(stood_still: bool) -> None:
    """Woken from a stand-still past the lease after the world had said "done" and left, the
    clock's word waits in its queue behind the token's: the robot said the router had dropped
    it and "the run goes on without it", and exited 3, from a run that had ended."""
    import asyncio
    import time

    from swarm.messages import Clock
    from swarm.transport import RawSample

    class _Sub:
        def __init__(self, items):
            self.items = items

        async def get(self):
            return self.items.pop(0)

        def get_nowait(self):
            return self.items.pop(0) if self.items else None

    node = RobotNode(RobotOptions(robot=1, run="hb", connect=(loopback_endpoint(),), lease_ms=200))
    node._subs = {"clock": _Sub([RawSample("c", encode(Clock(tick=72, phase="observe", done=False))),
                                 RawSample("c", encode(Clock(tick=73, phase="observe", done=True)))])}
    node.still._beat = (time.monotonic() - (1.0 if stood_still else 0.0), time.process_time(), 0.05)
    world = _Sub([RawSample("w", b"", kind="put"), RawSample("w", b"", kind="delete")])
    asyncio.run(asyncio.wait_for(node._watch_world(world), 5))
    assert node.done.is_set() and node.ended and not node.world_lost


def test_a_robot_asks_again_when_the_medium_does_not_answer_its_want(monkeypatch) -> None:
    """A world that took the robot for lost drops its want (swarm.world_node._answer_wanted):
    every WANT_AGAIN_S the robot asks again, with nothing more to send, until answered."""
    import asyncio

    import swarm.robot_node as rn
    from swarm.protocol import TxBatch

    monkeypatch.setattr(rn, "WANT_AGAIN_S", 0.02)
    node = _node()
    node.lockstep = True
    sent = []
    thrice = asyncio.Event()

    class _Pub:
        def put(self, payload):
            sent.append(decode(payload, TxBatch))
            if len(sent) == 3:
                thrice.set()

    async def main():
        wait = asyncio.create_task(node._hear_through(4, _Pub()))
        await thrice.wait()
        assert not wait.done()
        node.heard_through = 4  # as _radio does on hearing an RxBatch whose through covers it
        node.through_event.set()
        await asyncio.wait_for(wait, 5)

    asyncio.run(asyncio.wait_for(main(), 10))
    assert all(b.want_through == 4 and b.datagrams == () for b in sent[1:])
    assert node.heard_through == 4


def test_a_whole_belief_waits_for_what_the_medium_routed_before_it() -> None:
    """swarm.protocol step 2, the robot's side: before an observation that brings a peer into
    reach, the robot sends the states it holds with want_through = tick - 1 and takes that
    tick in only once an RxBatch whose ``through`` covers it has been heard, so the whole
    belief it sends holds what that batch carried."""
    import asyncio

    from swarm.messages import RxBatch
    from swarm.protocol import TxBatch
    from swarm.transport import RawSample

    rng = np.random.default_rng(5)
    node = _node()
    node.lockstep = True
    later = _state(rng, 3, 4)  # robot 3's state of tick 4, routed to us later than our obs of tick 5

    class _Pub:
        def __init__(self):
            self.sent = []

        def put(self, payload):
            self.sent.append(payload)

    class _Sub:
        def __init__(self, items):
            self.q: asyncio.Queue | None = None
            self.first = list(items)

        async def get(self):
            if self.q is None:
                self.q = asyncio.Queue()
                for it in self.first:
                    self.q.put_nowait(it)
            return await self.q.get()

    def obs(tick, peers):
        return TickObs(tick=tick, robot=ME, pose=(0, 0), path_idx=0, cells=np.zeros((0, 2), np.int32), codes=b"",
                       peers=peers, alive=bytes([1] * N), arrived=True, blocked=False, decide=False, rx_seq=0,
                       flush=tick == 5)

    pub = _Pub()
    body_sub = _Sub([RawSample("o", encode(ObsBatch(robot=ME, obs=(obs(4, ()), obs(5, ((3, 1),))))))])
    radio_sub = _Sub([])

    async def main():
        body = asyncio.create_task(node._body(body_sub, pub))
        radio = asyncio.create_task(node._radio(radio_sub))
        for _ in range(50):
            await asyncio.sleep(0)
        sent = [decode(p, TxBatch) for p in pub.sent]
        assert [(b.want_through, [d.tick for d in b.datagrams]) for b in sent] == [(4, [4])]  # tick 4's, then wait
        assert node.tick == 4  # tick 5 not taken in yet
        radio_sub.q.put_nowait(RawSample("r", encode(RxBatch(tick=5, robot=ME, datagrams=(later,), through=4))))
        for _ in range(50):
            await asyncio.sleep(0)
        body.cancel()
        radio.cancel()
        await asyncio.gather(body, radio, return_exceptions=True)

    asyncio.run(asyncio.wait_for(main(), 10))
    assert node.tick == 5 and node.heard_through == 4
    last = decode(pub.sent[-1], TxBatch)
    assert len(pub.sent) == 2  # the want, then tick 5's state: the answer came before WANT_AGAIN_S
    assert last.want_through == -1 and [d.tick for d in last.datagrams] == [5]
    full = decode(last.datagrams[0].body, RadioState).full
    assert full and np.array_equal(unpack_belief(full, SHAPE), node.mem.belief)  # robot 3's cells are in it
    assert np.count_nonzero(node.mem.belief) > 0


# --- messages that decode and still must not end the robot (from a fuzz of live nodes) ------


def test_a_tick_beyond_int32_is_refused_by_the_decoder() -> None:
    """A peer's radio state of tick 2**31 decoded, was routed, and overflowed the int32 ticks
    of every robot that heard it (OverflowError: each one ended)."""
    from swarm.messages import MAX_TICK, MessageError

    big = RadioState.trusted(tick=2**31, robot=2, path=np.array([[1, 1]], np.int32), cells=np.zeros((0, 2), np.int32),
                             codes=b"", full=b"")
    with pytest.raises(MessageError, match=f"outside \\[0, {MAX_TICK}\\]"):
        decode(encode(big), RadioState)
    node = _node()
    node._hear_all([Datagram(src=2, dst=-1, seq=1, tick=5, kind="state", body=encode(big))])
    assert node.counters["dropped_malformed"] == 1 and not node.mem.belief.any()
    node._hear_all([_state(np.random.default_rng(0), 2, MAX_TICK)])  # the largest tick there is: heard
    assert node.counters["dropped_malformed"] == 1 and node.mem.belief.any()


def test_an_observation_with_its_pose_off_the_map_is_dropped() -> None:
    """The pose was never checked against the map (the cells were): the next decision died
    on an IndexError and took the robot with it."""
    node = _node()
    off = TickObs(tick=3, robot=ME, pose=(10**6, 10**6), path_idx=0, cells=np.zeros((0, 2), np.int32), codes=b"",
                  peers=(), alive=b"\x01" * N, arrived=True, blocked=False, decide=False, rx_seq=0)
    node._take_obs(off, _Pub())
    assert node.counters["dropped_malformed"] == 1 and node.tick == -1


def test_a_decision_request_far_ahead_of_the_radio_is_dropped_and_one_just_ahead_is_given_up_on(monkeypatch) -> None:
    """rx_seq = 2**62 wedged the decision task for good (realtime's radio batches kept waking
    it, so even the 5 s warning never came): refused as no world's; one a little ahead is
    waited for up to RX_WAIT_MAX_S in all, then decided on what was heard."""
    import asyncio

    import swarm.robot_node as rn
    from swarm.protocol import DecideReq

    node = _node()
    far = DecideReq(tick=1, robot=ME, seq=9, rx_seq=2**62, goal_row=-1, goal_col=-1)
    near = DecideReq(tick=1, robot=ME, seq=10, rx_seq=3, goal_row=-1, goal_col=-1)

    async def main() -> float:
        with pytest.raises(_Done):
            await node._body(_Sub([encode(far), encode(near)]), _Pub())
        assert node.decide_q.qsize() == 1 and node.decide_q.get_nowait() == near

        async def wake() -> None:  # radio batches keep coming, none of them the one asked for
            while True:
                node.rx_event.set()
                await asyncio.sleep(0.01)

        waker = asyncio.create_task(wake())
        t0 = asyncio.get_running_loop().time()
        await node._wait_rx(near)
        waker.cancel()
        return asyncio.get_running_loop().time() - t0

    monkeypatch.setattr(rn, "RX_WAIT_MAX_S", 0.3)
    took = asyncio.run(main())
    assert 0.3 <= took < 3.0
    assert node.counters["dropped_malformed"] == 1 and node.counters["dropped_unexpected"] == 1


def test_a_message_that_fails_past_its_checks_is_counted_and_the_task_goes_on(monkeypatch, caplog) -> None:
    """A safety net under the checks: whatever a message that passed them raises is counted in
    dropped_failing and said once with its traceback; the radio task hears the next batch."""
    import asyncio

    from swarm.messages import RxBatch

    node = _node()
    rng = np.random.default_rng(1)
    calls = []
    real = node._hear_all

    def hear_all(datagrams):
        calls.append(len(datagrams))
        if len(calls) == 1:
            raise OverflowError("a check this node lacks")
        real(datagrams)

    monkeypatch.setattr(node, "_hear_all", hear_all)
    batches = [encode(RxBatch(tick=t, robot=ME, datagrams=(_state(rng, 2, t),))) for t in range(3)]

    async def main() -> None:
        with pytest.raises(_Done):
            await node._radio(_Sub(batches))

    with caplog.at_level("DEBUG", logger="swarm.robot_node"):
        asyncio.run(main())
    assert calls == [1, 1, 1] and node.rx_count == 3 and node.counters["dropped_failing"] == 1
    errors = [r for r in caplog.records if r.levelname == "ERROR"]
    assert len(errors) == 1 and errors[0].exc_info is not None


def test_lockstep_takes_observations_in_turn_and_only_of_peers_in_the_team() -> None:
    """A TickObs of a tick to come that brought a peer made the robot wait for good for what
    the medium had routed before it (the world, rightly, never answered that want); a peer id
    outside the team was taken as a peer."""
    import asyncio

    node, pub = _node(), _Pub()
    node.lockstep = True

    def obs(tick: int, peers=()) -> bytes:
        return encode(TickObs(tick=tick, robot=ME, pose=(0, 0), path_idx=0, cells=np.zeros((0, 2), np.int32),
                              codes=b"", peers=tuple(peers), alive=b"\x01" * N, arrived=True, blocked=False,
                              decide=False, rx_seq=0))

    async def main() -> None:
        with pytest.raises(_Done):
            await node._body(_Sub([obs(4), obs(5), obs(40, peers=[(2, 1)]), obs(6, peers=[(999, 1)]),
                                   obs(6, peers=[(ME, 1)]), obs(6)]), pub)

    asyncio.run(asyncio.wait_for(main(), 10))  # it waited for good before
    assert node.tick == 6
    assert node.counters["dropped_unexpected"] == 1 and node.counters["dropped_malformed"] == 2


def test_a_policy_swapped_away_from_is_freed_at_once() -> None:
    """``swarm policy set``: the policy a robot swaps away from goes at once (with its
    inference session), not when the cyclic garbage collector comes by: fifty swaps grew a
    robot by 64 MB."""
    import gc
    import json
    import weakref

    from swarm.messages import Ack, PolicySwap
    from swarm.protocol import WorldInfo

    pytest.importorskip("onnxruntime")
    info = WorldInfo(run="r", mode="realtime", episode=json.dumps({"n_robots": 3}), seed=0, height=20, width=20,
                     starts=np.array([[5, 5], [5, 6], [5, 7]], np.int32), deciders=json.dumps({}))
    node = RobotNode(RobotOptions(robot=1, run="r", connect=(loopback_endpoint(),)))
    node._setup(info)
    swapped = []
    gc.disable()
    try:
        for spec in ("default", "greedy", "default", "nearest"):
            swapped.append(weakref.ref(node.decider))
            assert decode(node.swap_policy(encode(PolicySwap(path=spec))), Ack).ok
        assert [r() is None for r in swapped] == [True] * len(swapped)
    finally:
        gc.enable()


def test_radio_batches_queued_behind_the_clocks_done_are_heard_before_the_robot_ends() -> None:
    """The world routes the last tick's states before its clock says "done"; when the clock's
    task ran first, the robot ended (and recorded) a map without them. What is still queued is
    heard, malformed batches dropped and counted as the radio task would."""
    from swarm.messages import RxBatch
    from swarm.transport import RawSample

    class _Queued:
        def __init__(self, payloads):
            self.items = [RawSample("r", p) for p in payloads]

        def get_nowait(self):
            return self.items.pop(0) if self.items else None

    rng = np.random.default_rng(7)
    last = [_state(rng, 2, 9), _state(rng, 3, 9, full=True)]
    node, twin = _node(), _node()
    node._subs = {"rx": _Queued([encode(RxBatch(tick=9, robot=ME, datagrams=tuple(last), through=9)), b"\x00junk"])}
    node._hear_what_is_left()
    twin._hear_all(last)
    twin.counters.inc("dropped_malformed")  # the junk batch
    _same(node, twin)
    assert node.rx_count == 1 and node.heard_through == 9 and node.counters["dropped_malformed"] == 1
    assert node._subs["rx"].items == [] and np.count_nonzero(node.mem.belief) > 0
    _node()._hear_what_is_left()  # no subscriptions yet (it ended before it joined): nothing to hear


def _told_done_at(node: RobotNode, tick: int, took_in: int) -> RobotNode:
    """``node`` in lockstep, its last observation of tick ``took_in``, and the clock's "done" at ``tick``."""
    node.lockstep, node.tick, node.ended, node.end_tick = True, took_in, True, tick
    return node


def test_a_robot_told_done_waits_for_the_worlds_last_radio_batch_that_comes_after_the_clocks_word(caplog) -> None:
    """zenoh-python runs each subscription's callbacks on a thread of its own, so the batch of
    the last tick's states, sent before the clock's "done", reached the rx queue after it now
    and then (hearing what was queued at the end did not help: it was not queued yet), and the
    robot ended (and recorded) a map a peer's last cells short: CI failed
    test_each_robots_recorded_final_map_is_the_one_it_ends_with on robot 2 again after
    016041e. The robot waits, the radio task running, until it has heard the world's batch
    ``through`` the last tick, here 0.2 s late from another thread."""
    import asyncio
    import threading
    import time

    from swarm.messages import RxBatch
    from swarm.transport import RawSample, SampleQueue

    rng = np.random.default_rng(9)
    last = (_state(rng, 2, 9), _state(rng, 3, 9))
    node, twin = _told_done_at(_node(), 9, 9), _node()
    twin._hear_all(last)

    async def main() -> float:
        q = SampleQueue(64)
        radio = asyncio.create_task(node._radio(q))
        late = threading.Timer(0.2, q.put_threadsafe,
                               (RawSample("r", encode(RxBatch(tick=9, robot=ME, datagrams=last, through=9))),))
        late.start()
        t0 = time.monotonic()
        try:
            await node._hear_the_end()
            return time.monotonic() - t0
        finally:
            late.join()
            radio.cancel()
            await asyncio.gather(radio, return_exceptions=True)

    waited = asyncio.run(asyncio.wait_for(main(), 20))
    _same(node, twin)
    assert node.heard_through == 9 and np.count_nonzero(node.mem.belief) > 0
    assert 0.15 < waited < 1.9, waited  # it came: no wait for the rest of END_RX_WAIT_S
    assert "did not come" not in caplog.text


@pytest.mark.parametrize("case", ["never comes", "took the last tick in", "lost before the end", "realtime"])
def test_the_wait_for_the_worlds_last_radio_batch_is_bounded_and_only_where_one_comes(case, monkeypatch,
                                                                                     caplog) -> None:
    """A batch that never comes costs END_RX_WAIT_S and is said; a robot the world took for lost
    (it did not take the last tick in) is sent none and does not wait, nor does one in realtime."""
    import asyncio
    import time

    from swarm import robot_node

    monkeypatch.setattr(robot_node, "END_RX_WAIT_S", 0.3)
    node = _told_done_at(_node(), 9, 8 if case == "lost before the end" else 9)
    node.lockstep = case != "realtime"
    if case == "took the last tick in":
        node.heard_through = 9  # heard already
    t0 = time.monotonic()
    asyncio.run(asyncio.wait_for(node._hear_the_end(), 10))
    waited = time.monotonic() - t0
    if case == "never comes":
        assert 0.25 < waited < 5 and "did not come within 0.3 s" in caplog.text
    else:
        assert waited < 0.25 and "did not come" not in caplog.text


def test_a_peers_earlier_word_heard_after_a_later_one_does_not_take_the_peer_back() -> None:
    """What the medium hands over comes in an ObsBatch, a DecideReq and RxBatches: three
    subscriptions, three tasks, three callback threads. An RxBatch sent before an ObsBatch
    can be heard after it; the robot then took robot 2 to be where it said it was at tick 3,
    not at tick 5, and decided on knowledge the engine's differs from. Both ways of hearing
    keep the later word; a later one still replaces an earlier one, a plan of the same tick
    its state."""
    rng = np.random.default_rng(11)
    five, three, plan5, six = _state(rng, 2, 5), _state(rng, 2, 3), _plan(rng, 2, 5), _state(rng, 2, 6)
    fast, slow = _node(), _node()
    for batch, newest in (([five], five), ([three], five), ([plan5], plan5), ([six, three], six)):
        fast._hear_all(batch)
        for d in batch:
            slow._hear(d)
        _same(fast, slow)
        body = decode(newest.body, RadioPlan if newest.kind == "plan" else RadioState)
        assert fast.mem.heard_tick[2] == body.tick
        np.testing.assert_array_equal(fast.mem.heard_path[2], body.path)
    cells = decode(three.body, RadioState).cells
    assert (fast.mem.belief[cells[:, 0], cells[:, 1]] > 0).all()  # the late state's cells are kept all the same


# --- found by mutating the robot node (what the tests above let through) -------------------


def test_lockstep_takes_observations_in_turn_from_the_first_tick_and_drops_one_of_a_tick_taken_already() -> None:
    """The robot's first tick is any, then each the one after the last: one of a tick to come
    right after tick 0, or of a tick taken already (a duplicate), is dropped and counted."""
    import asyncio

    node, pub = _node(), _Pub()
    node.lockstep = True

    async def main() -> None:
        with pytest.raises(_Done):
            await node._body(_Sub([encode(_obs(t)) for t in (0, 3, 1, 1, 0, 2)]), pub)

    asyncio.run(asyncio.wait_for(main(), 10))
    assert node.tick == 2 and node.counters["dropped_unexpected"] == 3
    assert [int(node.mem.belief[t, 0]) for t in range(4)] == [1, 1, 1, 0]


def test_a_batch_holding_a_datagram_in_the_robots_own_name_drops_it_as_one_by_one_does() -> None:
    """The batch path checks the sender too: a datagram from the robot itself whose body
    names the robot (nothing else wrong with it) is dropped, not merged."""
    node = _node()
    node._hear_all([_state(np.random.default_rng(2), ME, 7, full=True)])
    assert node.counters["dropped_malformed"] == 1
    assert not node.mem.belief.any() and not node.mem.heard_tick.any()


def test_a_batch_whose_states_have_codes_for_each_others_cells_is_dropped_as_one_by_one_does() -> None:
    """Two states whose code counts are each wrong but add up to the batch's cells: each is
    refused one by one, and the batch must not merge the codes shifted onto the cells."""
    def state(src: int, cells: list, codes: bytes) -> Datagram:
        body = RadioState(tick=3, robot=src, path=np.array([[1, 1]], np.int32), cells=np.array(cells, np.int32),
                          codes=codes, full=b"")
        return Datagram(src=src, dst=-1, seq=1, tick=3, kind="state", body=encode(body), hops=1, rx_tick=3)

    batch = [state(2, [[2, 2], [2, 3]], b"\x01"), state(3, [[4, 4]], b"\x02\x02")]
    fast, slow = _node(), _node()
    fast._hear_all(batch)
    for d in batch:
        slow._hear(d)
    _same(fast, slow)
    assert fast.counters["dropped_malformed"] == 2 and not fast.mem.belief.any()


def test_a_radio_batch_for_another_robot_is_dropped() -> None:
    from swarm.messages import RxBatch
    from swarm.transport import RawSample

    node = _node()
    node._take_rx(RawSample("r", encode(RxBatch(tick=3, robot=2, datagrams=(_state(np.random.default_rng(1), 3, 3),),
                                                through=3))))
    assert node.counters["dropped_malformed"] == 1 and node.rx_count == 0 and node.heard_through == -1
    assert not node.mem.belief.any()


def test_a_decision_waits_for_the_last_radio_batch_sent_before_its_request() -> None:
    """rx_seq counts the batches sent before the request: with one still to come, the
    decision waits for it (and goes on once it is heard)."""
    import asyncio

    from swarm.messages import RxBatch
    from swarm.protocol import DecideReq
    from swarm.transport import RawSample

    node = _node()
    node.rx_count = 2
    req = DecideReq(tick=1, robot=ME, seq=1, rx_seq=3, goal_row=-1, goal_col=-1)

    async def main() -> None:
        wait = asyncio.create_task(node._wait_rx(req))
        for _ in range(20):
            await asyncio.sleep(0)
        assert not wait.done()
        node._take_rx(RawSample("r", encode(RxBatch(tick=1, robot=ME, datagrams=()))))
        await asyncio.wait_for(wait, 5)

    asyncio.run(asyncio.wait_for(main(), 10))
    assert node.rx_count == 3 and node.counters["dropped_unexpected"] == 0


def test_the_robot_sends_its_states_once_it_holds_tx_batch_max_of_them() -> None:
    from swarm.protocol import TX_BATCH_MAX, TxBatch

    node, pub = _node(), _Pub()
    for t in range(TX_BATCH_MAX - 1):
        node._take_obs(_obs(t), pub)
    assert pub.sent == []
    node._take_obs(_obs(TX_BATCH_MAX - 1), pub)
    (payload,) = pub.sent
    assert [d.tick for d in decode(payload, TxBatch).datagrams] == list(range(TX_BATCH_MAX))
    assert node.tx_held == []

"""The recorder's queue (deploy.background.BackgroundRecorder) bounds the bytes it holds.

It was bounded by items alone (4096): a world tick pins its engine state (every robot's belief,
the team map: 552 KB on a 300x300 map with 5 robots) and a robot's observation a copy of its
belief, so a recorder that fell behind (a slow disk) let a node's memory grow by up to 2.2 GB
before it held the node back (``python bench/bench_memory.py --slow-recorder``)."""

from __future__ import annotations

import dataclasses
import logging
import threading
import time

import numpy as np
import pytest

from deploy.background import BackgroundRecorder, held_bytes
from swarm.deciders import resolve_decider
from worldsim import engine
from worldsim.config import EpisodeConfig
from worldsim.maps import make_map
from worldsim.runner import run_episode

pytestmark = pytest.mark.timeout(60)

MB = 1 << 20


class Gated:
    """A recorder whose hooks wait for ``gate``: one that has fallen behind."""

    def __init__(self) -> None:
        self.gate = threading.Event()
        self.seen: list[int] = []
        self.closed = False

    def observe(self, tick, belief, path, pose) -> None:
        self.gate.wait(30)
        self.seen.append(int(tick))

    def tick(self, st, world, hm=None) -> None:
        self.gate.wait(30)
        self.seen.append(int(st.tick))

    def close(self) -> None:
        self.closed = True


def _feed(rec: BackgroundRecorder, n: int, belief: np.ndarray, done: list[int]) -> threading.Thread:
    def run() -> None:
        for t in range(n):
            rec.observe(t, belief, np.zeros((0, 2), np.int32), (0, 0))
            done.append(t)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


def test_a_recorder_that_falls_behind_holds_the_node_back_at_its_byte_bound_not_after_4096_beliefs(caplog) -> None:
    """Behind a stuck recorder, 1 MB beliefs queued on up to 4096 items (4 GB); with the default
    32 MB bound the node waits once 32 of them are queued (one line at WARNING says so), and
    every call reaches the recorder, in order, once it catches up: nothing is dropped."""
    inner = Gated()
    rec = BackgroundRecorder(inner)
    belief, done = np.zeros((1024, 1024), np.uint8), []
    with caplog.at_level(logging.WARNING, logger="deploy.background"):
        th = _feed(rec, 100, belief, done)
        # until the node waits for room (not until it has been quiet a while: a loaded host can
        # give the producer no CPU for longer than any quiet time, and it had not waited yet)
        waited = _wait_until(lambda: rec.waits == 1 or not th.is_alive())
        held = len(done)
        assert waited and th.is_alive(), f"the node handed over all {held} MB without waiting for its recorder"
        assert 30 <= held <= 33, held  # 32 MB queued (the one in the hook's hands counted), the next one waits
        inner.gate.set()
        th.join(20)
        assert not th.is_alive()
        rec.close()
    assert inner.seen == list(range(100)) and inner.closed
    assert rec.waits >= 1 and rec.waited_s > 0 and rec.peak_bytes <= 32 * MB
    lines = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(lines) == 1 and "waits for it" in lines[0], lines


def test_a_hook_call_larger_than_the_byte_bound_goes_in_alone_rather_than_waiting_forever() -> None:
    """An item over ``max_bytes`` (a huge map) is let in once the queue is empty: the bound must
    never deadlock a node."""
    inner = Gated()
    inner.gate.set()
    rec = BackgroundRecorder(inner, max_bytes=1 * MB)
    big = np.zeros((2048, 2048), np.uint8)  # 4 MB
    t0 = time.monotonic()
    for t in range(5):
        rec.observe(t, big, np.zeros((0, 2), np.int32), (0, 0))
    rec.close()
    assert inner.seen == list(range(5)) and time.monotonic() - t0 < 10


def test_a_world_tick_counts_the_bytes_its_state_pins_and_not_the_world_every_tick_shares() -> None:
    """A queued tick keeps its engine state alive (beliefs, team map, coverage series, ...): those
    bytes count against the bound; the world (true map, reachability) is one object for all
    ticks and does not."""
    cfg = EpisodeConfig(n_robots=3, max_ticks=50)
    grid = make_map("std", seed=0)
    world = engine.make_world(grid, cfg)
    states: list = []
    run_episode(grid, cfg, resolve_decider("greedy-conn"), seed=0, on_tick=states.append)
    fields = [f.name for f in dataclasses.fields(engine.WorldState)]

    def pinned(s) -> int:  # the slow twin: every array field of the state, by name
        return sum(getattr(s, f).nbytes for f in fields if isinstance(getattr(s, f), np.ndarray))

    assert pinned(states[0]) > states[0].beliefs.nbytes + states[0].team.nbytes
    inner = Gated()
    rec = BackgroundRecorder(inner)
    hm = np.zeros((3, 3), np.int16)
    for s in states[:10]:
        rec.tick(s, world, hm)
    assert rec.peak_bytes == sum(pinned(s) + hm.nbytes for s in states[:10])
    assert all(held_bytes((s, hm)) == pinned(s) + hm.nbytes for s in states[:10])
    inner.gate.set()
    rec.close()
    assert inner.seen == [s.tick for s in states[:10]]


def _handing_over(rec: BackgroundRecorder, n: int, size: int, done: list[int]) -> threading.Thread:
    """A node (a thread of its own here) handing ``n`` observations of ``size`` bytes over."""
    return _feed(rec, n, np.zeros(size, np.uint8), done)


def _wait_until(cond, limit_s: float = 20.0) -> bool:
    deadline = time.monotonic() + limit_s
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.01)
    return cond()


@pytest.mark.parametrize("bound", ["items", "bytes"])
def test_a_node_waiting_for_room_when_the_recorder_is_closed_is_let_go_not_left_waiting_forever(bound: str) -> None:
    """close() from another thread while a hook call waits for room: the stop took a place in
    the queue and was never taken out of it (the thread ends on it), so the waiting call, bounded
    to one item (``max_queue=1``) or bigger than ``max_bytes`` alone, saw a queue never empty and
    waited forever; with a larger bound it went in behind the stop, where nothing records it."""
    inner = Gated()
    rec = BackgroundRecorder(inner, **({"max_queue": 1} if bound == "items" else {"max_bytes": 100}))
    done: list[int] = []
    th = _handing_over(rec, 3, 1000, done)
    assert _wait_until(lambda: rec.waits == 1), "the second call did not wait for room"
    closer = threading.Thread(target=rec.close, daemon=True)
    closer.start()
    assert _wait_until(lambda: rec._closed)
    inner.gate.set()
    closer.join(20)
    th.join(20)
    assert not closer.is_alive() and inner.closed
    assert not th.is_alive(), f"the node still waits for room in a closed recorder (handed over: {done})"
    assert inner.seen == [0] and done == [0, 1, 2]


class _Dies(Gated):
    """A hook that raises past ``Exception``: the recorder thread ends."""

    def observe(self, tick, belief, path, pose) -> None:
        self.gate.wait(30)
        raise SystemExit(f"hook {tick}")


def test_a_node_is_not_left_waiting_forever_behind_a_recorder_thread_that_died(monkeypatch) -> None:
    """A hook that raised past ``Exception`` ended the recorder thread: the queue drained no
    more, and the node waited forever once it was full (4096 items before the byte bound; 32 MB
    now, so sooner). It goes on now; what it hands over is dropped (nothing would record it)."""
    died: list[str] = []
    monkeypatch.setattr(threading, "excepthook", lambda a: died.append(str(a.exc_value)))
    inner = _Dies()
    rec = BackgroundRecorder(inner, max_queue=2)
    done: list[int] = []
    th = _handing_over(rec, 10, 1000, done)
    assert _wait_until(lambda: rec.waits == 1), "the third call did not wait for room"
    inner.gate.set()
    th.join(20)
    assert not th.is_alive(), f"the node still waits behind a dead recorder (handed over: {done})"
    assert done == list(range(10)) and died == ["hook 0"]
    rec.close()
    assert inner.closed

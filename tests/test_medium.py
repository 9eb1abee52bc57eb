"""Radio medium: multi-hop reach, per-hop loss, latency queueing, bit-rate cap."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from swarm.medium import Medium, MediumConfig
from swarm.messages import BROADCAST, Datagram
from worldsim.comm import hops as bfs_hops  # the world node's hop matrix
from worldsim.errors import InputError


def _adj(n: int, edges: list[tuple[int, int]]) -> np.ndarray:
    a = np.zeros((n, n), dtype=bool)
    for u, v in edges:
        a[u, v] = a[v, u] = True
    return a


A, B, C, D = 0, 1, 2, 3
CHAIN = bfs_hops(_adj(3, [(A, B), (B, C)]))  # A - B - C
CUT = bfs_hops(_adj(3, []))  # B gone: nobody hears anybody


def _dg(src: int, dst: int = BROADCAST, size: int = 10, seq: int = 0, tick: int = 0) -> Datagram:
    return Datagram(src=src, dst=dst, seq=seq, tick=tick, kind="state", body=b"x" * size)


def _medium(seed: int = 0, **cfg: object) -> Medium:
    return Medium(MediumConfig(**cfg), np.random.default_rng(seed))  # type: ignore[arg-type]


def _floyd(adj: np.ndarray) -> np.ndarray:
    """Slow twin of the hop matrix (worldsim.comm.hops, which test_comm also holds to a BFS)."""
    n = adj.shape[0]
    inf = 10**9
    d = np.where(adj | adj.T, 1, inf).astype(np.int64)
    np.fill_diagonal(d, 0)
    for k in range(n):
        d = np.minimum(d, d[:, [k]] + d[[k], :])
    return np.where(d >= inf, -1, d)


# -- topology ---------------------------------------------------------------------------


def test_bfs_hops_chain_and_components() -> None:
    np.testing.assert_array_equal(CHAIN, [[0, 1, 2], [1, 0, 1], [2, 1, 0]])
    two = bfs_hops(_adj(4, [(A, B), (C, D)]))
    assert two[A, B] == 1 and two[A, C] == -1 and two[C, D] == 1 and two[B, D] == -1


def test_bfs_hops_matches_floyd_on_random_graphs() -> None:
    rng = np.random.default_rng(1)
    for _ in range(50):
        n = int(rng.integers(1, 12))
        adj = rng.random((n, n)) < 0.25
        adj = adj | adj.T  # radio links are both ways
        np.testing.assert_array_equal(bfs_hops(adj), _floyd(adj))


def test_chain_multi_hop_and_cut() -> None:
    med = _medium()
    assert med.route(0, A, C, 10, CHAIN) == [(C, 2)]
    assert med.route(0, A, BROADCAST, 10, CHAIN) == [(B, 1), (C, 2)]
    assert med.route(0, C, BROADCAST, 10, CHAIN) == [(B, 1), (A, 2)]
    # remove B: A can no longer reach C
    assert med.route(1, A, C, 10, CUT) == []
    assert med.counters["dropped_unreachable"] == 1
    assert med.route(1, A, BROADCAST, 10, CUT) == []
    assert med.counters["no_receivers"] == 1


def test_broadcast_stays_in_the_senders_component() -> None:
    hm = bfs_hops(_adj(5, [(0, 1), (1, 2), (3, 4)]))
    med = _medium()
    assert med.route(0, 0, BROADCAST, 1, hm) == [(1, 1), (2, 2)]
    assert med.route(0, 4, BROADCAST, 1, hm) == [(3, 1)]
    assert med.route(0, 0, 4, 1, hm) == []


def test_invalid_src_dst_counted_and_bad_matrix_refused() -> None:
    med = _medium()
    assert med.route(0, 5, BROADCAST, 1, CHAIN) == []
    assert med.route(0, A, 7, 1, CHAIN) == []
    assert med.route(0, A, A, 1, CHAIN) == []
    assert med.counters["dropped_invalid"] == 3
    with pytest.raises(InputError, match="square"):
        med.route(0, A, B, 1, np.zeros((2, 3), dtype=int))
    with pytest.raises(InputError, match="square"):
        med.route(0, A, B, 1, CHAIN.astype(float))


@pytest.mark.parametrize(
    "cfg",
    [
        {"loss": 1.0},
        {"loss": -0.1},
        {"latency_ticks_per_hop": -1},
        {"latency_ticks_per_hop": 1.5},
        {"latency_s_per_hop": float("nan")},
        {"bitrate_bytes_per_tick": -5},
        {"bitrate_bytes_per_tick": True},
    ],
)
def test_config_validation(cfg: dict[str, object]) -> None:
    with pytest.raises(InputError):
        MediumConfig(**cfg)  # type: ignore[arg-type]


# -- loss -------------------------------------------------------------------------------


def test_loss_statistics_one_hop() -> None:
    hm = bfs_hops(_adj(2, [(A, B)]))
    med = _medium(seed=42, loss=0.2)
    delivered = sum(len(med.route(t, A, B, 10, hm)) for t in range(5000))
    assert abs(delivered / 5000 - 0.8) <= 0.03
    assert med.counters["dropped_loss"] + delivered == 5000


def test_loss_compounds_per_hop() -> None:
    med = _medium(seed=7, loss=0.2)
    delivered = sum(len(med.route(t, A, C, 10, CHAIN)) for t in range(5000))
    assert abs(delivered / 5000 - 0.64) <= 0.03  # (1 - 0.2) ** 2


def test_relay_loss_is_shared_by_its_subtree() -> None:
    med = _medium(seed=3, loss=0.3)
    heard = {"B": 0, "C": 0}
    for t in range(2000):
        got = dict(med.route(t, A, BROADCAST, 10, CHAIN))
        heard["B"] += B in got
        heard["C"] += C in got
        if C in got:
            assert B in got  # C hears A only through B
    # B hears 70 %, C 49 % (0.7 * 0.7: the relay's loss and its own), not 70 % (each hop apart)
    assert abs(heard["B"] / 2000 - 0.7) <= 0.04 and abs(heard["C"] / 2000 - 0.49) <= 0.04, heard


class _Draws:
    """An rng stub: ``random()`` gives the values it was made with, in turn."""

    def __init__(self, *values: float) -> None:
        self.values = list(values)

    def random(self) -> float:
        return self.values.pop(0)


def test_a_relay_is_a_neighbour_one_hop_closer_not_any_robot_one_hop_closer() -> None:
    """B and C are one hop from A, D hangs off C alone: D's relay is C (B is one hop closer
    to A too, but not D's neighbour). The edge A-C lost and A-B kept, D does not hear A."""
    hm = bfs_hops(_adj(4, [(A, B), (A, C), (C, D)]))
    med = Medium(MediumConfig(loss=0.5), _Draws(0.9, 0.1, 0.9))  # type: ignore[arg-type]
    # draws in target order B, C, D: edge A-B kept, A-C lost, C-D kept
    assert med.route(0, A, BROADCAST, 10, hm) == [(B, 1)]
    assert med.counters["dropped_loss"] == 2
    assert med._parent(hm, A, D) == C and med._parent(hm, A, B) == A


def test_loss_is_deterministic_given_the_rng() -> None:
    runs = []
    for _ in range(2):
        med = _medium(seed=11, loss=0.4)
        runs.append([tuple(med.route(t, A, BROADCAST, 10, CHAIN)) for t in range(300)])
    assert runs[0] == runs[1]
    assert len({r for r in runs[0]}) > 1  # the loss actually did something


# -- latency ----------------------------------------------------------------------------


def test_zero_latency_is_due_the_same_tick() -> None:
    med = _medium()
    assert med.submit(4, _dg(A, tick=4), CHAIN) == 2
    out = med.due(4)
    assert [(r, d.hops, d.rx_tick) for r, d in out] == [(B, 1, 4), (C, 2, 4)]
    assert med.due(5) == [] and med.pending() == 0


def test_latency_ticks_per_hop_queues() -> None:
    med = _medium(latency_ticks_per_hop=2)
    med.submit(0, _dg(A, seq=1), CHAIN)
    med.submit(1, _dg(C, dst=A, seq=2, tick=1), CHAIN)
    assert med.due(0) == [] and med.due(1) == []
    first = med.due(2)
    assert [(r, d.seq, d.hops, d.rx_tick) for r, d in first] == [(B, 1, 1, 2)]
    assert med.due(4) == [(C, dataclasses.replace(_dg(A, seq=1), hops=2, rx_tick=4))]
    assert [(r, d.seq, d.hops) for r, d in med.due(5)] == [(A, 2, 2)]
    assert med.pending() == 0


def test_delivered_counts_only_what_was_handed_over() -> None:
    """A copy a latency still holds is not delivered: an episode that ends before it is due
    never hands it over (the world's JSON once counted 252 delivered where its 3 robots had
    heard 192, the rest queued past the last tick)."""
    med = _medium(latency_ticks_per_hop=3)
    assert med.submit(0, _dg(A), CHAIN) == 2
    assert med.counters["delivered"] == 0 and med.pending() == 2
    assert [r for r, _ in med.due(3)] == [B]
    assert med.counters["delivered"] == 1 and med.pending() == 1
    assert [r for r, _ in med.due(6)] == [C]
    assert med.counters["delivered"] == 2 and med.pending() == 0
    held = _medium(latency_s_per_hop=1.0)
    held.submit(0, _dg(A), CHAIN, now_s=0.0)
    assert held.due(5, now_s=0.5) == [] and held.counters["delivered"] == 0  # its time has not come


def test_a_copy_for_a_dead_receiver_is_not_delivered() -> None:
    """A robot that died while a copy was on its way never hears it: the world's
    ``radio_delivered`` once counted such copies."""
    med = _medium(latency_ticks_per_hop=2)
    assert med.submit(0, _dg(A), CHAIN) == 2  # B at tick 2, C at tick 4
    alive = np.array([True, True, False])  # C dies in between
    assert [r for r, _ in med.due(4, alive=alive)] == [B]
    assert med.counters["delivered"] == 1 and med.counters["dropped_dead"] == 1 and med.pending() == 0


def test_late_poll_gets_everything_in_due_order() -> None:
    med = _medium(latency_ticks_per_hop=1)
    for t in range(3):
        med.submit(t, _dg(A, seq=t, tick=t), CHAIN)
    out = med.due(10)
    # by due tick (tick + hops), then submission order
    assert [(d.seq, r) for r, d in out] == [(0, B), (0, C), (1, B), (1, C), (2, B), (2, C)]
    assert all(d.rx_tick == 10 for _, d in out)


def test_latency_seconds_per_hop() -> None:
    med = _medium(latency_s_per_hop=0.5)
    med.submit(0, _dg(A), CHAIN, now_s=100.0)
    assert med.next_due_s() == 100.5
    assert med.due(0, now_s=100.2) == []
    assert [r for r, _ in med.due(0, now_s=100.6)] == [B]
    assert [r for r, _ in med.due(1, now_s=101.0)] == [C]


# -- bit-rate cap -----------------------------------------------------------------------


def test_bitrate_cap_per_sender_per_tick() -> None:
    med = _medium(bitrate_bytes_per_tick=100)
    hm = bfs_hops(_adj(3, [(A, B), (B, C), (A, C)]))
    assert med.submit(0, _dg(A, size=40), hm) == 2  # a broadcast is charged once
    assert med.submit(0, _dg(A, dst=B, size=40), hm) == 1
    assert med.submit(0, _dg(A, size=40), hm) == 0  # 120 > 100
    assert med.counters["dropped_bitrate"] == 1
    assert med.submit(0, _dg(A, size=20), hm) == 2  # exactly 100 still fits
    assert med.submit(0, _dg(B, size=100), hm) == 2  # another sender has its own budget
    assert med.submit(1, _dg(A, size=100), hm) == 2  # the budget resets each tick
    assert med.submit(1, _dg(A, size=1), hm) == 0  # and is used up again
    assert med.counters["dropped_bitrate"] == 2


def test_a_datagram_bigger_than_a_ticks_budget_goes_when_the_radio_is_idle_and_owes_the_next_ticks() -> None:
    """A whole belief (a reconnection's exchange) can be bigger than a tick's budget: it was
    dropped every time, so under such a cap the map exchange never happened. It goes once the
    sender's radio is idle, and its airtime comes out of the next ticks' budgets."""
    med = _medium(bitrate_bytes_per_tick=100)
    hm = bfs_hops(_adj(3, [(A, B), (B, C), (A, C)]))
    assert med.submit(0, _dg(A, size=10), hm) == 2
    assert med.submit(0, _dg(A, size=250), hm) == 0  # the radio is busy: a full queue, as before
    assert med.submit(1, _dg(A, size=250), hm) == 2  # idle: sent whole, 150 bytes owed
    assert med.submit(1, _dg(A, size=1), hm) == 0
    assert med.submit(2, _dg(A, size=1), hm) == 0  # tick 2's budget goes to the debt (50 still owed)
    assert med.submit(3, _dg(A, size=60), hm) == 0  # 50 left at tick 3: not idle, and 60 does not fit
    assert med.submit(3, _dg(A, size=50), hm) == 2
    assert med.submit(5, _dg(A, size=100), hm) == 2  # no budget saved up beyond one tick's
    assert med.submit(5, _dg(A, size=1), hm) == 0
    assert med.submit(1, _dg(B, size=1000), hm) == 2  # each sender its own radio
    assert med.counters["dropped_bitrate"] == 5


def test_the_bitrate_cap_agrees_with_a_slow_airtime_ledger() -> None:
    """Random datagram sizes and ticks against the obvious model: a ledger of the bytes on the
    air in each tick. A datagram goes if it fits what is left of its tick, or if nothing is on
    the air then (idle); it fills its tick and spills into the following ones. Over any span of
    ticks a sender then puts at most its budgets plus one datagram on the air."""
    from collections import defaultdict

    rng = np.random.default_rng(7)
    cap = 120
    med = _medium(bitrate_bytes_per_tick=cap)
    hm = bfs_hops(_adj(2, [(A, B)]))
    air: dict[int, int] = defaultdict(int)  # tick -> bytes on the air in it
    sent = []
    for tick in range(400):
        for _ in range(int(rng.integers(0, 4))):
            size = int(rng.choice([0, 5, 40, 90, 130, 300]))
            ok = size <= cap - air[tick] or air[tick] == 0
            if ok:
                t, rest = tick, size
                while rest > 0:
                    put = min(rest, cap - air[t])
                    air[t], rest, t = air[t] + put, rest - put, t + 1
                sent.append((tick, size))
            assert (med.submit(tick, _dg(A, size=size), hm) > 0) == ok, (tick, size)
    assert len(sent) > 200 and len(sent) < 600
    for t0 in range(0, 400, 37):
        for t1 in range(t0, 400, 53):
            assert sum(size for t, size in sent if t0 <= t <= t1) <= (t1 - t0 + 1) * cap + 300


def test_unlimited_bitrate() -> None:
    med = _medium()
    for _ in range(100):
        assert med.submit(0, _dg(A, size=10_000), CHAIN) == 2
    assert med.counters["dropped_bitrate"] == 0

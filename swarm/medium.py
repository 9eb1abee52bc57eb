"""The radio medium as pure logic: who receives a datagram, after how long, or not at all.

The world node owns one :class:`Medium`. Each tick it computes the comm graph of the
current poses (the simulator's job, line of sight included) as an ``(n, n)`` hop matrix and
hands every datagram a robot sent to :meth:`Medium.submit`; :meth:`Medium.due` then yields
the ``(receiver, datagram)`` pairs to publish on ``radio/<receiver>/rx``. No Zenoh, no
clock, no global RNG: the same inputs and the same ``np.random.Generator`` give the same
deliveries.

Model (per datagram, decided at submit time with the graph of the submit tick):

* **Reach.** Multi-hop within the sender's connected component; hop count = graph
  distance. A unicast to an unreachable robot is dropped (``dropped_unreachable``).
* **Loss.** Each hop of a shortest-path tree rooted at the sender loses the datagram with
  probability ``loss``; a lost relay loses its whole subtree, so
  ``P(deliver at h hops) = (1 - loss) ** h`` and losses along shared relays are correlated,
  as on a real relayed radio. The tree's parent of ``v`` is the lowest-id neighbour one hop
  closer to the sender (deterministic).
* **Bit-rate cap.** Each sender may put ``bitrate_bytes_per_tick`` bytes of datagram body
  on the air per tick (a broadcast is sent once); a datagram that does not fit the rest of
  the sender's budget for the tick is dropped (``dropped_bitrate``) — a full transmit
  queue, not a deferral, so the medium holds no per-sender backlog. A datagram larger than
  what is left goes all the same when the sender's radio is idle (a whole tick's budget
  untouched), and what it takes beyond this tick's budget comes out of the sender's next
  ticks' (its airtime: it is delivered as any other datagram, the latency model's delay only). So a datagram bigger than one tick's budget (a whole
  belief on reconnection) is sent, not dropped for good, and the sender stays within
  ``bitrate_bytes_per_tick`` on average (over ``k`` ticks, at most ``k`` budgets plus one
  datagram).
* **Latency.** Delivery at ``tick + latency_ticks_per_hop * hops`` and, for the realtime
  mode, not before ``now_s + latency_s_per_hop * hops``.

Counters (:attr:`Medium.counters`): ``submitted``, ``delivered`` (receiver copies handed
over by :meth:`Medium.due`; a copy that survived and is still queued is not delivered yet:
:meth:`Medium.pending` has those, e.g. the ones a latency holds past the episode's end),
``dropped_unreachable``, ``dropped_loss`` (receiver copies lost), ``dropped_bitrate``,
``dropped_invalid`` (bad src/dst), ``no_receivers`` (a broadcast with nobody in reach),
``dropped_dead`` (copies that came due for a receiver :meth:`Medium.due` was told is dead).
"""

from __future__ import annotations

import dataclasses
import heapq
import math
from dataclasses import dataclass

import numpy as np

from swarm.messages import BROADCAST, Counters, Datagram
from worldsim.errors import InputError

Delivery = tuple[int, int]  # (receiver, hops)


@dataclass(frozen=True)
class MediumConfig:
    """Radio medium parameters (per hop unless stated)."""

    latency_ticks_per_hop: int = 0
    """Ticks added per hop before a datagram is due (0 = same tick)."""
    latency_s_per_hop: float = 0.0
    """Seconds added per hop (realtime mode); ``due(now_s=...)`` holds it back until then."""
    loss: float = 0.0
    """Probability that one hop loses the datagram, in ``[0, 1)``."""
    bitrate_bytes_per_tick: int = 0
    """Body bytes one sender may send per tick; 0 = unlimited."""

    def __post_init__(self) -> None:
        if (
            isinstance(self.latency_ticks_per_hop, bool)
            or not isinstance(self.latency_ticks_per_hop, int)
            or self.latency_ticks_per_hop < 0
        ):
            raise InputError(
                f"latency_ticks_per_hop={self.latency_ticks_per_hop!r}: use an int >= 0"
            )
        if not (math.isfinite(self.latency_s_per_hop) and self.latency_s_per_hop >= 0):
            raise InputError(f"latency_s_per_hop={self.latency_s_per_hop!r}: use a float >= 0")
        if not 0.0 <= self.loss < 1.0:
            raise InputError(f"loss={self.loss!r}: use a probability in [0, 1)")
        if (
            isinstance(self.bitrate_bytes_per_tick, bool)
            or not isinstance(self.bitrate_bytes_per_tick, int)
            or self.bitrate_bytes_per_tick < 0
        ):
            raise InputError(
                f"bitrate_bytes_per_tick={self.bitrate_bytes_per_tick!r}: "
                "use an int >= 0 (0 = unlimited)"
            )


@dataclass(order=True)
class _Pending:
    due_tick: int
    due_s: float
    order: int
    receiver: int = dataclasses.field(compare=False)
    datagram: Datagram = dataclasses.field(compare=False)


class Medium:
    """Queueing, loss and bit-rate state of the radio; see the module docstring."""

    def __init__(self, cfg: MediumConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.rng = rng
        self.counters = Counters(
            "submitted",
            "delivered",
            "dropped_unreachable",
            "dropped_loss",
            "dropped_bitrate",
            "dropped_invalid",
            "no_receivers",
            "dropped_dead",
        )
        self._queue: list[_Pending] = []
        self._order = 0
        self._air: dict[int, tuple[int, int]] = {}
        """Per sender: (tick, bytes of that tick's budget left; below 0, owed by the next ticks)."""

    # -- routing ----------------------------------------------------------------------------
    def _check_matrix(self, hops_matrix: np.ndarray) -> np.ndarray:
        hm = np.asarray(hops_matrix)
        if hm.ndim != 2 or hm.shape[0] != hm.shape[1] or hm.dtype.kind not in "iu":
            raise InputError(
                f"hops_matrix must be a square (n, n) int array, got {hm.dtype} {hm.shape}"
            )
        return hm

    def _fits_budget(self, tick: int, src: int, size: int) -> bool:
        cap = self.cfg.bitrate_bytes_per_tick
        if cap == 0:
            return True
        last, left = self._air.get(src, (tick, cap))
        left = min(cap, left + max(0, tick - last) * cap)  # each tick brings one budget; none is saved up
        if size > max(left, 0) and left < cap:  # too big for what is left, and the radio is not idle
            self._air[src] = (tick, left)
            return False
        self._air[src] = (tick, left - size)  # below 0: on the air into the next ticks
        return True

    def _parent(self, hm: np.ndarray, src: int, v: int) -> int:
        """Lowest-id neighbour of ``v`` one hop closer to ``src``."""
        closer = np.flatnonzero((hm[src] == hm[src, v] - 1) & (hm[v] == 1))
        return int(closer[0]) if closer.size else src

    def route(
        self, tick: int, src: int, dst: int, payload_size: int, hops_matrix: np.ndarray
    ) -> list[Delivery]:
        """Receivers ``[(receiver, hops), ...]`` (by hops, then id) that get this datagram.

        Applies the bit-rate budget of ``src`` at ``tick``, reachability and per-hop loss
        (drawing from the medium's rng); updates :attr:`counters` (all but ``delivered``,
        which :meth:`due` counts). ``dst`` is a robot id or
        :data:`~swarm.messages.BROADCAST`.
        """
        hm = self._check_matrix(hops_matrix)
        n = hm.shape[0]
        self.counters.inc("submitted")
        if not 0 <= src < n or not (dst == BROADCAST or (0 <= dst < n and dst != src)):
            self.counters.inc("dropped_invalid")
            return []
        if dst != BROADCAST and hm[src, dst] < 0:
            self.counters.inc("dropped_unreachable")
            return []
        if not self._fits_budget(tick, src, payload_size):
            self.counters.inc("dropped_bitrate")
            return []
        row = hm[src]
        if dst == BROADCAST:
            targets = [int(v) for v in np.flatnonzero(row > 0)]
            if not targets:
                self.counters.inc("no_receivers")
                return []
        else:
            targets = [dst]
        targets.sort(key=lambda v: (int(row[v]), v))
        got = self._sample_loss(hm, src, targets)
        out = [(v, int(row[v])) for v in targets if got[v]]
        self.counters.inc("dropped_loss", len(targets) - len(out))
        return out

    def _sample_loss(self, hm: np.ndarray, src: int, targets: list[int]) -> dict[int, bool]:
        """Per-hop loss on the shortest-path tree; ``{node: survived}`` for targets + relays.

        One draw per tree edge on the way to each target, even below a lost relay, so the
        number of draws (hence all later randomness) depends only on the topology.
        """
        if self.cfg.loss == 0.0:
            return dict.fromkeys(targets, True)
        ok: dict[int, bool] = {src: True}
        for v in targets:  # sorted by hops: shared relays are drawn once
            chain = []
            u = v
            while u not in ok:
                chain.append(u)
                u = self._parent(hm, src, u)
            for w in reversed(chain):  # from the sender outwards
                edge = bool(self.rng.random() >= self.cfg.loss)
                ok[w] = ok[self._parent(hm, src, w)] and edge
        return ok

    # -- queueing ---------------------------------------------------------------------------
    def submit(
        self, tick: int, datagram: Datagram, hops_matrix: np.ndarray, now_s: float = 0.0
    ) -> int:
        """Route ``datagram`` (sent at ``tick``) and queue its copies; returns how many.

        The payload size charged against the bit-rate cap is ``len(datagram.body)``. The
        caller (world node) must already have checked that ``datagram.src`` matches the
        ``radio/<id>/tx`` key it arrived on.
        """
        deliveries = self.route(tick, datagram.src, datagram.dst, len(datagram.body), hops_matrix)
        cfg = self.cfg
        for receiver, hops in deliveries:
            item = _Pending(
                due_tick=tick + cfg.latency_ticks_per_hop * hops,
                due_s=now_s + cfg.latency_s_per_hop * hops,
                order=self._order,
                receiver=receiver,
                datagram=dataclasses.replace(datagram, hops=hops),
            )
            self._order += 1
            heapq.heappush(self._queue, item)
        return len(deliveries)

    def due(self, tick: int, now_s: float = math.inf, alive: np.ndarray | None = None) -> list[tuple[int, Datagram]]:
        """Pop every copy due at or before ``tick`` (and ``now_s``), in due order.

        Each datagram comes back with ``hops`` and ``rx_tick=tick`` filled in. With a
        seconds latency, a copy whose tick is due but whose time is not stays queued. With
        ``alive`` (one flag per robot), a due copy for a dead receiver is dropped and counted
        ``dropped_dead``, not ``delivered``.
        """
        out: list[tuple[int, Datagram]] = []
        held: list[_Pending] = []
        while self._queue and self._queue[0].due_tick <= tick:
            item = heapq.heappop(self._queue)
            if item.due_s > now_s:
                held.append(item)
                continue
            if alive is not None and not alive[item.receiver]:
                self.counters.inc("dropped_dead")
                continue
            out.append((item.receiver, dataclasses.replace(item.datagram, rx_tick=tick)))
        for item in held:
            heapq.heappush(self._queue, item)
        self.counters.inc("delivered", len(out))
        return out

    def pending(self) -> int:
        """Copies queued and not yet due."""
        return len(self._queue)

    def next_due_s(self, tick: int | None = None) -> float | None:
        """Earliest ``due_s`` among queued copies (for a realtime loop's sleep), or None; with
        ``tick``, among those :meth:`due` would hand over at ``tick`` only."""
        return min((p.due_s for p in self._queue if tick is None or p.due_tick <= tick), default=None)

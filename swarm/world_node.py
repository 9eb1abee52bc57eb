"""The world node: drives the simulator engine, owns the clock, and is the radio medium.

It runs a Zenoh router in-process (or joins one with ``connect``), waits for the team's
liveliness tokens, then plays the episode with the protocol of :mod:`swarm.protocol`. A
datagram goes only to the robots its sender can reach on the comm graph of the tick it
was sent (multi-hop within the component, with a hop count), so no robot hears a robot it
could not reach. A robot whose liveliness token goes away is removed from the comm graph.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from deploy.config import RunConfig
from swarm.deciders import decider_label
from swarm.keys import Keys, id_ranges
from swarm.medium import Medium, MediumConfig
from swarm.messages import (
    MAX_MESSAGE_BYTES,
    Ack,
    Clock,
    Counters,
    Datagram,
    LeaderGoto,
    MessageError,
    Metrics,
    RxBatch,
    decode,
    encode,
)
from swarm.protocol import (
    RX_FLUSH_TICKS,
    TX_BATCH_MAX,
    DecideReq,
    ObsBatch,
    Plan,
    TickObs,
    TxBatch,
    WorldInfo,
    codes_bytes,
)
from swarm.transport import (
    AsyncQueryable,
    StandStill,
    alive_tokens,
    client_config,
    declare_publisher,
    declare_token,
    on_link_closed,
    open_session_async,
    queue_drops,
    router_config,
    subscribe,
    subscribe_liveliness,
)
from worldsim import engine
from worldsim.comm import adjacency, hops
from worldsim.decision import Candidates, Decision
from worldsim.errors import InputError
from worldsim.metrics import EpisodeMetrics
from worldsim.runner import Trajectory, episode_metrics
from worldsim.sensing import ray_table, scan_into

log = logging.getLogger(__name__)

METRICS_PERIOD_S = 0.05
QUEUE_BYTES = 256 << 20
"""Payload bytes the world's tx and cmd queues hold at most (a team's traffic is far below)."""
EVENTS_KEPT = 2000
"""Events the world's JSON keeps (the last ones); the node holds at most twice as many."""
RT_DATAGRAMS_PER_TICK = 64
"""Realtime: datagrams one robot may put on the air in one tick (it sends one state a tick
and a plan a decision); the rest are dropped (``dropped_flood``)."""
INGRESS_MESSAGES_PER_TICK = 16
INGRESS_BYTES_PER_TICK = 2 * MAX_MESSAGE_BYTES
"""Realtime: what the world takes from one robot on one of its keys (``radio/<id>/tx``,
``body/<id>/cmd``) in one tick, before it decodes any of it: at most this many messages and
bytes (the first message of a tick always goes: none is over the size limit). A robot sends
one radio batch a tick and one plan a decision; the rest is a flood, dropped undecoded
(``dropped_undecoded``): decoding it, and sending 64 datagrams of 0.5 MB a tick on to every
robot in reach, was what made a flood cost the world its clock (bench/bench_flood.py).
Lockstep has no such budget: its ticks last as long as the robots take, so a count per tick
is no rate, and a flood on a robot's key that filled it would drop the very message the
world waits for (the fair queues still keep one robot's flood from the others)."""
TEAM_QUEUE_BYTES = 16 << 20
"""Payload bytes one robot's FIFO of the world's tx or cmd queue holds at most (16 of the
largest messages; its items: as many as the whole queue); every key that names no robot of
the team shares one FIFO (see :class:`swarm.transport.FairSampleQueue`: a flood pushes out
its sender's own messages only, and holds 16 MB, not the whole queue's 256 MB: a realtime
world flooded with 0.5 MB datagrams peaked at 128 MB with 16 MB, 286 MB with 64 MB, 808 MB
with the shared queue). Not fewer items: a lockstep robot whose key a flood of malformed
messages shared lost its own states from a FIFO of 1024 and the run failed; with the whole
queue's 65536 it ran to its end, as before (bench/bench_flood.py)."""
RIDE_MAX_BYTES = MAX_MESSAGE_BYTES // 2
RIDE_MAX_ITEMS = 1024
"""What the medium holds for a robot rides on its next observation batch or decision request
up to these sizes; beyond them it goes ahead in radio batches of its own."""
"""Live metrics go out at most every 50 ms, and on every change of connectivity and at the end."""


@dataclass(frozen=True)
class WorldOptions:
    run: str
    mode: str = "lockstep"
    """'lockstep' (deterministic, the default) or 'realtime'."""
    rate: float = 10.0
    """Ticks per second in realtime mode."""
    listen: tuple[str, ...] = ()
    """Router listen endpoints (the world runs the router)."""
    connect: tuple[str, ...] = ()
    """Join an external router instead (multi-host)."""
    ready_timeout: float = 30.0
    """Seconds to wait for every robot's liveliness token."""
    lost_timeout: float = 60.0
    """Realtime: seconds the run goes on with every robot lost, for one to rejoin, before it
    fails ("every robot is lost"); 0: to the tick cap. Lockstep fails at once."""
    reply_timeout: float = 30.0
    """Seconds to wait for a robot's answer in lockstep before giving up on it."""
    lease_ms: int = 1000
    deciders: dict[int, str] = field(default_factory=dict)
    recorder: object | None = None
    """A world recorder (deploy.recording) or None: logging is an adapter, off by default."""
    medium: MediumConfig | None = None
    """Per-hop latency, loss and bit-rate cap of the radio; None = an ideal radio."""
    auth_dictionary: str | None = None
    """As the router: usrpwd dictionary file (``user:password`` lines); None = no auth."""
    access_control: dict | None = None
    """As the router: zenoh's ``access_control`` section (:func:`deploy.security.acl_rules`)."""
    user: str | None = None
    """With ``connect``: the world's login on the external router (usually ``world``)."""
    password: str | None = None
    tls: object | None = None
    """A :class:`swarm.transport.Tls` for tls/ endpoints: as the router (``listen``), or as a
    client of the external router (``connect``)."""
    on_open: Callable[[], None] | None = None
    """Called once the session is open (the router listens, or the external router took us)."""
    trajectory: bool = False
    """Keep every tick's positions and every decision (``WorldNode.traj``, for ``--trajectory``):
    off, the node keeps none (they took 0.15 MB per 1000 ticks for 4 robots, 0.65 MB for 64,
    and 90 bytes a decision, whole: a tick cap may be 1,000,000)."""


class RunFailed(RuntimeError):
    pass


def path_problem(path: np.ndarray, start: np.ndarray, shape: tuple[int, int]) -> str | None:
    """What is wrong with a plan's path ((k, 2) cells) for a robot at ``start`` on a map of
    ``shape``, or None: it must start at the robot's cell, stay on the map and move at most
    one cell (8-neighbour) a step, a repeated cell being a wait. The engine moves a robot one
    path cell a tick, so a path that skips cells would carry it through walls."""
    if len(path) == 0:
        return "is empty"
    if not (path[0] == start).all():
        return "does not start at its cell"
    h, w = shape
    if not ((path[:, 0] >= 0) & (path[:, 0] < h) & (path[:, 1] >= 0) & (path[:, 1] < w)).all():
        return f"leaves the {h}x{w} map"
    if len(path) > 1 and int(np.abs(np.diff(path, axis=0)).max()) > 1:
        return "jumps over cells (each step must go to a neighbouring cell)"
    return None


def _no_candidates() -> Candidates:
    """A committed plan's candidates: the robot scored them, the world never sees them."""
    return Candidates(np.zeros((0, 2), np.int32), np.zeros(0, np.int32), np.zeros(0, bool), np.zeros(0, np.int32))


def _send_order(d: Datagram) -> tuple[int, int]:
    """Route by sender, and each sender's datagrams in the order it sent them: a plan comes
    on ``cmd`` and the states on ``tx``, so in realtime they may reach the world out of
    order, and a receiver keeps the path of the last datagram it hears from a robot."""
    return (d.src, d.seq)


@dataclass
class _Inbox:
    states: dict[tuple[int, int], Datagram] = field(default_factory=dict)  # (tick, src)
    plans: dict[tuple[int, int], Plan] = field(default_factory=dict)  # (robot, seq)
    radio_plans: dict[tuple[int, int], Datagram] = field(default_factory=dict)  # (tick, src)
    realtime_tx: list[Datagram] = field(default_factory=list)


class WorldNode:
    def __init__(self, cfg: RunConfig, grid, opts: WorldOptions):
        self.cfg = cfg
        self.grid = grid
        self.opts = opts
        self.keys = Keys(opts.run)
        self.world = engine.make_world(grid, cfg.episode)
        self.n = cfg.episode.n_robots
        self.starts = grid.start_cells(self.n)
        self.counters = Counters("received", "dropped_malformed", "dropped_unexpected", "sent", "digest_mismatch", "late_answers")
        self.inbox = _Inbox()
        self.changed = asyncio.Event()
        self.live: set[int] = set()
        self.incarnation = np.zeros(self.n, np.int64)  # liveliness tokens seen per robot
        self._applied_incarnation = np.zeros(self.n, np.int64)
        self.lost: list[tuple[int, int]] = []  # (tick, robot)
        self.lost_wall: list[float] = []  # time.time() when each loss was noticed
        self._mismatch_seen: dict[int, int] = {}  # robot -> incarnation of its last digest mismatch
        self.used_deciders: dict[int, set[str]] = {}  # follower -> names its committed plans gave
        self.rx_seq = np.zeros(self.n, np.int64)
        self.decide_seq = np.zeros(self.n, np.int64)
        self.hops_at: dict[int, np.ndarray] = {}
        self._metrics_at = -1e9
        h, w = self.world.occupied.shape
        self.told = np.zeros((self.n, h, w), np.uint8)
        """What each robot's own lidar has told it (its TickObs cells so far). A robot's TickObs
        carries what its scan sees that is not in here: new to the robot itself, whatever the
        engine's model of its belief has heard by radio. The two differ once a datagram is
        lost for good (a robot dies before its last state goes out): the engine shared those
        cells, the robots never got them, and a robot must still see a wall it walks into."""
        self._team_scratch = np.ones((h, w), np.uint8)  # scan_into's team map: never written
        self.pending: dict[int, list[Datagram]] = {i: [] for i in range(self.n)}
        """Lockstep: datagrams routed to each robot and not yet handed over (see protocol)."""
        self._handed_over_the_end = False
        """Lockstep: whether the last radio batches (``through`` the last tick) went out."""
        self.rx_wanted: dict[int, set[int]] = {}
        """Lockstep: robot -> the ticks it wants what was routed to it through (each answered
        once routed; a want is kept on its own, so a higher one never hides a lower one)."""
        """Lockstep: robot -> the tick through which it waits for what was routed to it
        (``TxBatch.want_through``, see swarm.protocol step 2)."""
        self.routed_through = -1
        self._rt_count: dict[int, tuple[int, int]] = {}  # realtime: robot -> (tick, datagrams taken in it)
        self._ingress: dict[tuple[int, str], tuple[int, int, int]] = {}  # (robot, key kind) -> (tick, messages, bytes)
        self._senders: dict[str, int] = {}  # a team robot's tx or cmd key -> its id (see _sender)
        self._goto_noted: tuple[int, int] | None = None  # the cell of the last goto said, and when
        self._goto_noted_at = -1e9
        """Lockstep: every robot's radio state of every tick up to this one has been routed."""
        self.held_obs: dict[int, list[TickObs]] = {i: [] for i in range(self.n)}
        """Lockstep: each robot's observations of the ticks since its last ObsBatch."""
        self.pending_goto: tuple[int, int] | None = None
        self._goto_active: tuple[int, int] | None = None
        """The human's goal (row, col) the leader was last given, until it is done with it."""
        self.events: list[dict] = []
        self.st: engine.WorldState | None = None
        self.ready_s = 0.0
        self._t_done: float | None = None
        self._link_closed_at: float | None = None
        """time.monotonic() when the link to an external router closed, until it opens again."""
        self.cpu_s: float | None = None
        """CPU seconds of this process (all its threads) during the episode."""
        self.loop_cpu_s: float | None = None
        """Of ``cpu_s``, the event loop's thread (the rest: Zenoh's threads, any others)."""
        self.waited = {"states": 0.0, "decisions": 0.0}
        """Lockstep: seconds the world spent waiting on the robots, for their radio states
        before a decision tick and for their decisions (the rest of the episode is its own work)."""
        self.traj = Trajectory()
        self.still = StandStill(opts.lease_ms)
        """Whether this process stood still past its lease with no CPU: the router then drops it
        (:meth:`_router_link_closed` says so, rather than blame the router)."""
        self.behind_s = 0.0
        """Realtime: seconds the world fell behind its clock (a stall, a --rate the host cannot
        run), which it did not make up: the episode took that much longer than ticks / rate."""
        m = opts.medium
        ideal = m is None or (m.loss == 0 and m.latency_ticks_per_hop == 0 and m.latency_s_per_hop == 0
                              and m.bitrate_bytes_per_tick == 0)
        self.medium = None if ideal else Medium(m, np.random.default_rng([cfg.seed, 0x5EED]))

    # --- plumbing -----------------------------------------------------------------------

    def _config(self):
        o = self.opts
        if o.connect:
            # a client of an external router: that router holds the dictionary and the ACL
            return client_config(list(o.connect), lease_ms=o.lease_ms, user=o.user, password=o.password, tls=o.tls)
        # the router's own session (this node) is not subject to the ACL: it filters the
        # router's transport faces (the robots' and the operator's sessions) only
        return router_config(list(o.listen), lease_ms=o.lease_ms, dictionary_file=o.auth_dictionary,
                             access_control=o.access_control, tls=o.tls)

    def info(self) -> WorldInfo:
        return WorldInfo(
            run=self.opts.run,
            mode=self.opts.mode,
            episode=json.dumps(asdict(self.cfg.episode)),
            seed=self.cfg.seed,
            height=int(self.world.occupied.shape[0]),
            width=int(self.world.occupied.shape[1]),
            starts=self.starts.astype(np.int32),
            deciders=json.dumps({str(k): v for k, v in self.opts.deciders.items()}),
        )

    async def _pump(self, sub, handler) -> None:
        while True:
            self._take(await sub.get(), handler)
            for sample in sub.drain():  # what came in meanwhile, in order, before the loop moves on
                self._take(sample, handler)

    def _take(self, sample, handler) -> None:
        """One sample through its handler. Nothing a sample holds may end the pump: a dead
        pump would stall the episode for good."""
        self.counters.inc("received")
        try:
            handler(sample)
        except MessageError as exc:
            self.counters.drop("dropped_malformed", log, "dropped a malformed message on %s: %s", sample.key, exc)
        except InputError as exc:  # a key under a wildcard that names no robot: radio/abc/tx
            self.counters.drop("dropped_unexpected", log, "dropped a message on a key that names no robot: %s", exc)
        except Exception as exc:  # a bug of ours, shown but survived: with its traceback once per kind
            self.counters.failed("dropped_unexpected", log, (getattr(handler, "__name__", "?"), type(exc).__name__),
                                 "handling a message on %.200s failed", sample.key)
        self.changed.set()

    def _sender(self, key: str) -> int:
        """(On Zenoh's thread.) The FIFO of the tx and cmd queues a key's samples go in: the robot
        id the key names, as :class:`Keys` writes it, or -1 for every key that names no robot of
        this team (``radio/abc/tx``, ``radio/01/tx``, ``radio/99/tx`` in a team of 5)."""
        known = self._senders.get(key)
        if known is not None:
            return known
        parts = key.split("/")
        rid = parts[-2] if len(parts) >= 2 else ""
        if rid.isascii() and rid.isdigit() and len(rid) <= 5 and rid == str(int(rid)) and int(rid) < self.n:
            self._senders[key] = int(rid)  # the team's keys only: a flood of others' must not grow it
            return int(rid)
        return -1

    def _admit(self, rid: int | None, kind: str, size: int) -> bool:
        """Whether a message of ``size`` bytes on robot ``rid``'s ``kind`` key may be decoded:
        a robot of the team and, in realtime, within its ingress budget for the tick
        (INGRESS_MESSAGES_PER_TICK, INGRESS_BYTES_PER_TICK). The rest is dropped undecoded and
        counted (``dropped_unexpected``, ``dropped_undecoded``), said once at WARNING."""
        if rid is None or not 0 <= rid < self.n:
            self.counters.drop("dropped_unexpected", log, "dropped a message on a key of robot %s, who is not in this "
                               "team of %s", rid, self.n)
            return False
        if self.opts.mode != "realtime":
            return True
        tick = int(self.st.tick) if self.st is not None else -1
        at, msgs, nbytes = self._ingress.get((rid, kind), (tick, 0, 0))
        if at != tick:
            msgs, nbytes = 0, 0
        if msgs >= INGRESS_MESSAGES_PER_TICK or (msgs and nbytes + size > INGRESS_BYTES_PER_TICK):
            self.counters.drop("dropped_undecoded", log, "dropped a message of robot %s on its %s key undecoded: more than "
                               "%s messages or %s bytes in tick %s", rid, kind, INGRESS_MESSAGES_PER_TICK,
                               INGRESS_BYTES_PER_TICK, tick)
            return False
        self._ingress[(rid, kind)] = (tick, msgs + 1, nbytes + size)
        return True

    def _on_tx(self, sample) -> None:
        _, rid = self.keys.parse(sample.key)
        if not self._admit(rid, "tx", len(sample.payload)):
            return
        msg = decode(sample.payload, (Datagram, TxBatch))
        if isinstance(msg, TxBatch):
            if msg.robot != rid:
                self.counters.drop("dropped_unexpected", log, "dropped a radio batch of robot %s sent on robot %s's key",
                                   msg.robot, rid)
                return
            for d in msg.datagrams:
                self._on_datagram(rid, d)
            if msg.want_through >= 0 and self.opts.mode == "lockstep" and rid is not None and 0 <= rid < self.n:
                if msg.want_through >= self._sent_through():  # a robot wants ticks before the one it is at
                    self.counters.drop("dropped_unexpected", log, "dropped robot %s's want of what was routed through "
                                       "tick %s: observations went out through tick %s", rid, msg.want_through,
                                       self._sent_through())
                    return
                self.rx_wanted.setdefault(rid, set()).add(msg.want_through)
                self._answer_wanted()  # what it waits for may be routed already
        else:
            self._on_datagram(rid, msg)

    def _on_datagram(self, rid: int | None, d: Datagram) -> None:
        if rid is None or d.src != rid or not 0 <= rid < self.n:
            self.counters.drop("dropped_unexpected", log, "dropped a datagram from robot %s sent on robot %s's key",
                               d.src, rid)
            return
        if self.st is None:  # nothing is on the air before the episode (lockstep would route it as the team's)
            self.counters.drop("dropped_unexpected", log, "dropped a datagram of robot %s sent before the episode began",
                               rid)
            return
        if self.opts.mode == "realtime":
            if self._rt_count.get(rid, (-1, 0))[0] != self.st.tick:
                self._rt_count[rid] = (self.st.tick, 0)
            sent = self._rt_count[rid][1] + 1
            self._rt_count[rid] = (self.st.tick, sent)
            if sent > RT_DATAGRAMS_PER_TICK:  # a flood: every copy would go to every robot in reach
                self.counters.drop("dropped_flood", log, "dropped a datagram of robot %s: more than %s in tick %s",
                                   rid, RT_DATAGRAMS_PER_TICK, self.st.tick)
                return
            self.inbox.realtime_tx.append(d)
        elif (d.kind == "state" and not self.routed_through < d.tick <= self._sent_through()) or (
                d.kind == "plan" and d.tick != self.st.tick):
            # a state of a tick routed already or to come, a plan not of the tick being decided:
            # kept, it would be routed as the robot's, or wait for good
            self.counters.drop("dropped_unexpected", log, "dropped a %s datagram of robot %s for tick %s at tick %s "
                               "(routed through %s)", d.kind, rid, d.tick, self.st.tick, self.routed_through)
        elif d.kind == "state":
            self.inbox.states[(d.tick, d.src)] = d
        elif d.kind == "plan":
            self.inbox.radio_plans[(d.tick, d.src)] = d
        else:
            self.counters.drop("dropped_unexpected", log, "dropped a datagram of kind %r in lockstep (only state and "
                               "plan are sent)", d.kind)

    def all_counters(self) -> dict[str, int]:
        """The node's counters, with what its subscribers dropped before it saw it (a payload
        over the size limit, a full queue) added to ``dropped_oversize`` and ``dropped_overflow``."""
        out = self.counters.as_dict()
        for name, n in queue_drops(getattr(self, "_subs", ())).items():
            out[name] = out.get(name, 0) + n
        return out

    def _sent_through(self) -> int:
        """Lockstep: the last tick whose observations went out (-1 before the first): no robot
        has a state of a later one."""
        unrouted = getattr(self, "_unrouted", None)
        return unrouted[-1][0] if unrouted else self.routed_through

    def _on_cmd(self, sample) -> None:
        _, rid = self.keys.parse(sample.key)
        if not self._admit(rid, "cmd", len(sample.payload)):
            return
        p = decode(sample.payload, Plan)
        if rid is None or p.robot != rid or not 0 <= rid < self.n:
            self.counters.drop("dropped_unexpected", log, "dropped a plan of robot %s sent on robot %s's key", p.robot, rid)
            return
        if p.seq > self.decide_seq[rid]:  # never asked for: kept, it would wait (or be taken) for good
            self.counters.drop("dropped_unexpected", log, "dropped a plan of robot %s for request %s, which was "
                               "never sent", rid, p.seq)
            return
        if p.seq < self.decide_seq[rid]:  # the answer to an earlier request: too late, as _take_plans says
            return
        for d in p.radio:  # the plan's datagram for the radio, as if it had come on tx
            self._on_datagram(rid, d)
        self.inbox.plans[(p.robot, p.seq)] = p

    def _on_control(self, sample) -> None:
        self._goto(decode(sample.payload, LeaderGoto))

    def _goto_query(self, payload: bytes) -> bytes:
        """``world/control`` as a query: the goto is taken as a put would be, and the answer
        (an :class:`Ack`) tells the operator what becomes of it."""
        try:
            g = decode(payload, LeaderGoto)
        except MessageError as exc:
            self.counters.inc("dropped_malformed")
            return encode(Ack(ok=False, detail=f"malformed leader goto: {exc}"[:1000]))
        return encode(self._goto(g))

    def _goto(self, g: LeaderGoto) -> Ack:
        h, w = self.world.occupied.shape
        where = f"x={g.x} y={g.y}"
        if not (0 <= g.y < h and 0 <= g.x < w):
            self.counters.drop("dropped_unexpected", log, "leader goto (%d, %d) is outside the %dx%d map", g.x, g.y, w, h)
            return Ack(ok=False, detail=f"cell {where} is outside the map of {w} columns x {h} rows; nothing changed")
        tick = self.st.tick if self.st is not None else 0
        note = ""
        # the human cannot know the true map: the leader goes as near as it can, and is told so
        if self.world.occupied[g.y, g.x]:
            note = "; it is an obstacle cell, so the leader will stop as near to it as it can"
        elif not self.world.reachable[g.y, g.x]:
            note = "; no free path leads there from the start, so the leader will stop as near to it as it can"
        now = time.monotonic()
        if note and self._goto_noted != (g.y, g.x) and now - self._goto_noted_at >= 1.0:
            # said once for a goal sent again and again, and at most once a second: not per message
            log.warning("leader goto (%d, %d)%s", g.x, g.y, note)
            self._event(tick, f"leader goto {where}{note}", "WARN")
            self._goto_noted, self._goto_noted_at = (g.y, g.x), now
        # a goal not reached yet (queued, or the one the leader heads for) is dropped for this
        # one: the operator who sent it is told, not left waiting for an arrival that never comes
        before = self.pending_goto or (self.st.external_goal if self.st is not None else None)
        if before is not None and before != (g.y, g.x):
            note += f"; it replaces the goto x={before[1]} y={before[0]}, which the leader had not reached"
        self.pending_goto = (g.y, g.x)
        if self.st is None:  # taken up when the episode starts (reset)
            return Ack(ok=True, detail=f"goto {where} queued: the episode has not started (the world waits for its "
                                       f"robots to join); the leader goes there from the first tick{note}")
        if self.st.done:
            return Ack(ok=True, detail=f"goto {where} taken, but the episode is over{note}")
        lead = self.world.leader
        if self.st is not None and not (self.st.alive[lead] and lead in self.live):
            # held until a leader process is in the run again (_apply_liveliness)
            return Ack(ok=True, detail=f"goto {where} queued at tick {tick}: the leader (robot {lead}) is not running; "
                                       f"it goes there once robot {lead} is started again and rejoins{note}")
        return Ack(ok=True, detail=f"goto {where} taken at tick {tick}{note}")

    def _on_alive(self, sample) -> None:
        parts = sample.key.split("/")
        # the id as Keys writes it: "00" or "+1" is no robot's (it took robot 0 out of the run)
        if (len(parts) < 2 or not (parts[-2].isascii() and parts[-2].isdigit()) or len(parts[-2]) > 6
                or parts[-2] != str(int(parts[-2]))):
            return
        rid = int(parts[-2])
        if not 0 <= rid < self.n:
            return
        if sample.kind == "put":
            self.live.add(rid)
            self.incarnation[rid] += 1  # a new process, even if the old one's loss was missed
        elif rid in self.live:
            self.live.discard(rid)
            if self._t_done is not None:  # the episode is over: robots leave, nobody is lost
                return
            self.lost_wall.append(time.time())
            log.warning("robot %d's liveliness token is gone", rid)

    # --- the episode ----------------------------------------------------------------------

    async def run(self) -> EpisodeMetrics:
        t0 = time.perf_counter()
        async with open_session_async(self._config()) as session:
            if self.opts.connect:  # on a router of its own no other world can be
                await self._refuse_a_twin(session)
            if self.opts.on_open is not None:
                self.opts.on_open()
            token = declare_token(session, f"{self.keys.prefix}/world/alive")
            # on an external router: say when the link to it closes (every robot is then out of reach,
            # each lost after its lease; the run ends at its tick cap), which the robots' losses alone do not
            links = (on_link_closed(session, self._router_link_closed, self._router_link_opened) if self.opts.connect
                     else None)
            pubs = {
                # not express: a put only queues (2 us, against 15 us express), at the same latency
                "obs": [declare_publisher(session, self.keys.obs(i)) for i in range(self.n)],
                "rx": [declare_publisher(session, self.keys.rx(i)) for i in range(self.n)],
            }
            self.pub_metrics = declare_publisher(session, self.keys.metrics, congestion="drop")
            self.pub_clock = declare_publisher(session, self.keys.clock)
            self.pubs = pubs
            info_q = AsyncQueryable(session, f"{self.keys.prefix}/world/info")
            # one FIFO per robot: a robot's flood pushes out its own messages, not the team's
            fair = {"key_max_bytes": TEAM_QUEUE_BYTES, "bucket": self._sender}
            control_q = AsyncQueryable(session, self.keys.control)  # a goto that wants an answer
            subs = [
                (subscribe(session, self.keys.robot_wildcard("tx"), maxsize=65536, max_bytes=QUEUE_BYTES,
                           fair=fair | {"key_maxsize": 65536}), self._on_tx),
                (subscribe(session, self.keys.robot_wildcard("cmd"), maxsize=4096, max_bytes=QUEUE_BYTES,
                           fair=fair | {"key_maxsize": 4096}), self._on_cmd),
                (subscribe(session, self.keys.control, maxsize=64), self._on_control),
                (subscribe_liveliness(session, self.keys.robot_wildcard("alive")), self._on_alive),
            ]
            info_payload = encode(self.info())
            self._subs = [s for s, _ in subs]
            tasks = [asyncio.create_task(self._pump(s, h)) for s, h in subs]
            tasks.append(asyncio.create_task(info_q.serve(lambda q: info_payload)))
            tasks.append(asyncio.create_task(control_q.serve(lambda q: self._goto_query(q.payload))))
            tasks.append(asyncio.create_task(self.still.run(), name="heartbeat"))
            try:
                await self._wait_ready()
                self.ready_s = time.perf_counter() - t0
                log.info("all %d robots are up after %.2f s; the episode starts", self.n, self.ready_s)
                self._t_episode = time.perf_counter()
                cpu0, loop0 = time.process_time(), time.thread_time()
                if self.opts.mode == "realtime":
                    await self._realtime()
                else:
                    await self._lockstep()
                self._t_done = time.perf_counter()  # the episode ends here, before the teardown
                self.cpu_s = time.process_time() - cpu0
                self.loop_cpu_s = time.thread_time() - loop0
            finally:
                if self.st is not None:
                    if self.opts.mode == "lockstep" and not self._handed_over_the_end:
                        with contextlib.suppress(Exception):  # stopped early: what was routed, and the end
                            self._flush_pending(int(self.st.tick), every=True)
                    with contextlib.suppress(Exception):
                        self.pub_clock.put(encode(Clock(tick=self.st.tick, phase="end", done=True)))
                    await asyncio.sleep(0.1)  # the clock's "done" reaches the robots first
                for t in tasks:
                    t.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)
                for s, _ in subs:
                    s.close()
                info_q.close()
                control_q.close()
                if links is not None:
                    with contextlib.suppress(Exception):
                        links.undeclare()
                token.undeclare()
                await asyncio.sleep(0.05)  # let the final clock message leave
        return self.metrics()

    def _router_link_closed(self) -> None:
        """(On Zenoh's thread.) The link to the external router closed: the router, or the
        network to it, went; or this world stood still past its lease and the router dropped
        it (woken from a SIGSTOP, it had blamed the router, which never stopped)."""
        if self._t_done is not None:  # the teardown's
            return
        self._link_closed_at = time.monotonic()
        at = ", ".join(self.opts.connect)
        if self.st is None:
            # still waiting for the team: nothing ends, and robots that join once the router is
            # back start the episode (it said a lockstep run ended here, and one went on to finish)
            why = self.still.line() if self.still.stood_still() else "it stopped, or the network to it went"
            log.warning("the link to the router at %s closed (%s) before the episode started: any robot that had "
                        "joined loses this world and leaves (start it again); the world waits for its robots as "
                        "before (--ready-timeout %g s from its start), and robots started once the router is back "
                        "join (Zenoh reconnects when it can)", at, why, self.opts.ready_timeout)
            return
        realtime = self.opts.mode == "realtime"  # lockstep cannot step without them: "every robot is lost"
        wait = (f"it goes on for {self.opts.lost_timeout:g} s (--lost-timeout), then fails" if self.opts.lost_timeout
                else "it goes on to its tick cap")
        if self.still.stood_still():
            log.warning("the link to the router at %s closed: %s; the robots lose this world and leave; %s", at,
                        self.still.line(), f"{wait}, and robots started again meanwhile rejoin" if realtime
                        else "this lockstep run ends with them (start it again)")
        else:
            log.warning("the link to the router at %s closed (it stopped, or the network to it went): the robots "
                        "lose this world and leave; %s (Zenoh reconnects when it can)", at,
                        f"{wait}, and robots started again meanwhile, once the router is back, rejoin"
                        if realtime else "this lockstep run ends with them (start it again once the router is back)")

    def _router_link_opened(self) -> None:
        """(On Zenoh's thread.) A link to the external router opened after one closed: Zenoh
        reconnected. Said, with how long it was down (an operator who read "closed" heard
        nothing more, though the world went on and robots could join again)."""
        closed, self._link_closed_at = self._link_closed_at, None
        if closed is None or self._t_done is not None:
            return
        joins = self.st is None or self.opts.mode == "realtime"  # a lockstep episode ended with its robots
        log.warning("the link to the router at %s is back after %.1f s%s", ", ".join(self.opts.connect),
                    time.monotonic() - closed, ": robots started again join" if joins else "")

    async def _refuse_a_twin(self, session) -> None:
        """Refuse to join a router where this run's world node is alive already: two worlds
        would both drive the same robots (the robots would take the second one's
        observations and plans, and the first would lose them all)."""
        key = f"{self.keys.prefix}/world/alive"
        if await asyncio.to_thread(alive_tokens, session, key, timeout_s=1.0):
            raise InputError(f"a world node of run {self.opts.run!r} is already running at {', '.join(self.opts.connect)} "
                             f"(its liveliness token {key} is alive); stop it first, or start this one with another --run")

    async def _wait_ready(self) -> None:
        deadline = time.monotonic() + self.opts.ready_timeout
        while len(self.live) < self.n:
            left = deadline - time.monotonic()
            if left <= 0:
                missing = set(range(self.n)) - self.live
                which = (f"robot {min(missing)} did" if len(missing) == 1
                         else f"robots {id_ranges(missing)} ({len(missing)} of {self.n}) did")
                raise RunFailed(f"{which} not come up within {self.opts.ready_timeout:g} s; see the robot logs, "
                                "and give a host that starts them slowly a longer --ready-timeout")
            await self._wait(min(left, 0.5))
        # subscribers of the robots are declared before their tokens: publishers match
        await asyncio.sleep(0.05)

    async def _wait(self, seconds: float) -> None:
        # asyncio.timeout, not wait_for: on Python 3.11 wait_for can swallow a cancellation
        # (Ctrl-C) that lands while the awaited event fires
        self.changed.clear()
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(seconds):
                await self.changed.wait()

    def metrics(self) -> EpisodeMetrics:
        st = self.st
        seen0 = self._seen0
        name = getattr(self.grid, "name", "map")
        m = episode_metrics(st, self.world, self.starts, seen0, name, self.cfg.seed, self._decider_name())
        if hasattr(self, "_t_episode"):
            m.wall_s = (self._t_done or time.perf_counter()) - self._t_episode
        return m

    def _decider_name(self) -> str:
        """As the in-process runner names the deciders (``policy:default:shield``…): the
        names the followers' plans gave (a robot's ``--policy`` and a live swap are its own
        business), and for a follower that has made no plan, its spec in the config (the
        world never loads its robots' policies)."""
        names = set()
        for i in range(1, self.n):
            if self.used_deciders.get(i):
                names |= self.used_deciders[i]
                continue
            spec = self.cfg.decider_for(i)
            try:
                names.add(decider_label(spec))
            except InputError:  # the robot refuses it at start; the metrics still name it
                names.add(spec)
        return "+".join(sorted(names)) if names else "none"

    # --- per tick ---------------------------------------------------------------------

    def _lose(self, i: int, why: str) -> engine.WorldState:
        self.st = engine.kill(self.st, self.world, i)
        self.lost.append((self.st.tick, i))
        self._event(self.st.tick, f"robot {i} lost", "WARN")
        log.warning("robot %d %s at tick %d", i, why, self.st.tick)
        return self.st

    def _apply_liveliness(self) -> set[int]:
        """Apply losses and rejoins to the engine; returns the robots whose process changed
        (lost, rejoined, or replaced by a new process between two ticks)."""
        st = self.st
        changed = set()
        for i in range(self.n):
            replaced = False
            if st.alive[i] and i in self.live and self._applied_incarnation[i] not in (0, self.incarnation[i]):
                # its token went and came back before a tick noticed: a new process all the same,
                # lost for this tick and back on the next, as any rejoin (its peers, which would
                # have seen it in reach all along, then send it their whole beliefs: swarm.robot_node)
                st = self._lose(i, "was replaced by a new process")
                replaced = True
            if i in self.live:
                if self._applied_incarnation[i] not in (0, self.incarnation[i]):
                    changed.add(i)
                self._applied_incarnation[i] = self.incarnation[i]
            if not st.alive[i] and i in self.live and not replaced:
                self.st = st = engine.revive(st, self.world, i, self.starts)
                self.rx_seq[i] = 0  # a new process counts its radio batches from zero
                self.pending[i] = []
                self.held_obs[i] = []
                self.told[i] = 0  # a new process knows nothing yet
                self._event(st.tick, f"robot {i} rejoined")
                log.warning("robot %d rejoined at tick %d", i, st.tick)
            if st.alive[i] and i not in self.live:
                st = self._lose(i, "lost")
                self.held_obs[i] = []
                changed.add(i)
        self._goto_done()
        if self.pending_goto is not None and st.alive[self.world.leader]:
            self.st = engine.set_external_goal(st, self.world, self.pending_goto)
            self._event(st.tick, f"leader goto x={self.pending_goto[1]} y={self.pending_goto[0]} applied")
            self._goto_active, self.pending_goto = self.pending_goto, None
        return changed

    def _goto_done(self) -> None:
        """Say when the leader is done with the human's goal (the engine drops it once the leader
        stands on it, or as near to it as its map lets it get): the goto's answer came when it was
        taken, and otherwise only the leader's next goal in ``swarm status`` told the operator."""
        goal, st = self._goto_active, self.st
        if goal is None or st.external_goal is not None:
            return
        self._goto_active = None
        row, col = (int(v) for v in st.pos[self.world.leader])
        where = f"goto x={goal[1]} y={goal[0]}"
        text = (f"leader reached {where}" if (row, col) == goal
                else f"leader stopped at x={col} y={row}, as near to {where} as it can get")
        log.info("%s at tick %d", text, st.tick)
        self._event(st.tick, text)

    def _send_tick(self, decide_mask: np.ndarray | None = None, flush: bool = True) -> None:
        st = self.st
        hm = hops(adjacency(st.pos, self.world.cfg.comm, self.world.occupied, st.alive))
        self.hops_at[st.tick] = hm
        # kept while a tick may still be routed on it (lockstep: those after routed_through)
        # and for the current tick: the last 4096 ticks' were 67 MB for a team of 64
        keep = st.tick if self.opts.mode == "realtime" else min(self.routed_through + 1, st.tick)
        while (first := next(iter(self.hops_at))) < keep:  # in tick order: ticks only grow
            del self.hops_at[first]
        who = np.nonzero(st.alive)[0]
        nc = scan_into(self.world.occupied, self.told, self._team_scratch, st.pos, ray_table(self.world.cfg.sensor), who)
        alive = st.alive.astype(np.uint8).tobytes()
        # each robot's rows of the scan lie together, in the order of ``who`` (the scan goes
        # robot by robot): its slice of one contiguous copy (tests/test_world_unit.py checks
        # the messages against one robot at a time)
        start = np.searchsorted(nc[:, 0], who, "left").tolist()
        end = np.searchsorted(nc[:, 0], who, "right").tolist()
        cells, codes = np.ascontiguousarray(nc[:, 1:3]), codes_bytes(nc[:, 3])
        hm_l, pos, idx, blocked = hm.tolist(), st.pos.tolist(), st.path_idx.tolist(), st.blocked.tolist()
        decide = [False] * self.n if decide_mask is None else np.asarray(decide_mask, bool).tolist()
        rx_seq, tick, n = self.rx_seq.tolist(), int(st.tick), self.n
        out: list[tuple[int, bytes]] = []
        for k, i in enumerate(who.tolist()):
            row = hm_l[i]
            msg = TickObs.trusted(
                tick=tick,
                robot=i,
                pose=(pos[i][0], pos[i][1]),
                path_idx=idx[i],
                cells=cells[start[k]:end[k]],
                codes=codes[start[k]:end[k]],
                peers=tuple((j, row[j]) for j in range(n) if j != i and row[j] > 0),
                alive=alive,
                arrived=idx[i] >= len(st.paths[i]) - 1,
                blocked=blocked[i],
                decide=decide[i],
                rx_seq=rx_seq[i],
                flush=flush,
            )
            if self.opts.mode == "realtime":
                out.append((i, encode(msg)))
                continue
            held = self.held_obs[i]
            held.append(msg)
            if flush or len(held) >= TX_BATCH_MAX:
                # what the medium holds for it rides along (a message fewer than an RxBatch)
                rx, self.pending[i] = self._riding(i, tuple(self.pending[i]), held[-1].tick), []
                one = len(held) == 1 and not rx
                out.append((i, encode(held[0] if one else ObsBatch.trusted(robot=i, obs=tuple(held), rx=rx))))
                self.held_obs[i] = []
        # every message first, then the puts back to back: each put wakes a robot, which on a
        # busy host preempts this thread before it has built the next robot's message
        for i, payload in out:
            self.pubs["obs"][i].put(payload)
            self.counters.inc("sent")

    def _route(self, dgrams: list[Datagram], tick: int) -> None:
        """Deliver datagrams sent at ``tick`` along that tick's comm graph, one batch per robot.

        In lockstep the delivery belongs to ``tick`` (it happens before any later decision),
        so the batch and each datagram's ``rx_tick`` carry ``tick``."""
        hm = self.hops_at.get(tick)
        if hm is None:
            return
        st = self.st
        per: dict[int, list[Datagram]] = {int(i): [] for i in np.nonzero(st.alive)[0]}
        if self.medium is not None:
            now = time.monotonic()
            for d in sorted(dgrams, key=_send_order):
                self.medium.submit(tick, d, hm, now_s=now)
            for j, d in self.medium.due(tick, now, alive=st.alive):
                per[j].append(d)
            self._flush_batches(per, tick)
            return
        for d in sorted(dgrams, key=_send_order):
            for j in per:
                if j == d.src or hm[d.src, j] <= 0:
                    continue
                if d.dst not in (-1, j):
                    continue
                per[j].append(
                    Datagram.trusted(src=d.src, dst=d.dst, seq=d.seq, tick=d.tick, kind=d.kind, body=d.body,
                                     hops=int(hm[d.src, j]), rx_tick=tick)
                )
        self._flush_batches(per, tick)

    def _flush_batches(self, per: dict[int, list[Datagram]], tick: int) -> None:
        if self.opts.mode == "lockstep":
            # held until the robot's next DecideReq or RX_FLUSH_TICKS (see swarm.protocol)
            for j, items in per.items():
                self.pending[j].extend(items)
            return
        for j, items in per.items():
            if items:  # in realtime nobody counts batches: send only what carries data
                self._send_rx(j, items, tick)

    def _send_rx(self, j: int, items: list[Datagram], tick: int, through: int = -1) -> None:
        """``items`` to robot ``j`` in one RxBatch, or in as many as it takes to keep each
        within the message limits (``through`` on the last); a datagram too big to go alone
        is dropped and counted. Robots' own datagrams never come near the limits: a flood's
        would have ended the world (its batch refused by the encoder)."""
        try:
            payload = encode(RxBatch(tick=tick, robot=j, datagrams=tuple(items), through=through))
        except MessageError:
            if len(items) <= 1:
                self.counters.drop("dropped_oversize", log, "dropped a datagram of robot %s too big for any radio batch",
                                   items[0].src if items else None)
                if through < 0:
                    return
                payload = encode(RxBatch(tick=tick, robot=j, datagrams=(), through=through))
            else:
                half = len(items) // 2
                self._send_rx(j, items[:half], tick)
                self._send_rx(j, items[half:], tick, through)
                return
        self.pubs["rx"][j].put(payload)
        self.rx_seq[j] += 1
        self.counters.inc("sent")

    def _riding(self, j: int, rx: tuple[Datagram, ...], tick: int) -> tuple[Datagram, ...]:
        """What may ride on robot ``j``'s next observation batch or decision request: ``rx``,
        or nothing when it is too big for one message (then it goes ahead in radio batches)."""
        if sum(len(d.body) for d in rx) + 256 * len(rx) <= RIDE_MAX_BYTES and len(rx) <= RIDE_MAX_ITEMS:
            return rx
        self._send_rx(j, list(rx), tick)
        return ()

    def _flush_pending(self, tick: int, every: bool = False) -> None:
        """Lockstep: hand over held datagrams whose oldest was routed RX_FLUSH_TICKS ago
        (``every``: all of them, at the end of the episode, to every robot alive with
        ``through`` = ``tick``, an empty batch too: a robot told "done" by the clock waits for
        it, as the clock's word may reach it first; see RobotNode._hear_the_end).

        This never overtakes a robot's held observations: a datagram is routed at tick t
        only once every robot alive at t has sent its state of t, so each has been sent its
        observations up to t (and a robot that rejoins later holds none of those ticks)."""
        if every:
            self._handed_over_the_end = True
        for j, items in self.pending.items():
            if every and self.st.alive[j]:
                self._send_rx(j, items, tick, through=tick)
                self.pending[j] = []
            elif items and (every or items[0].rx_tick <= tick - RX_FLUSH_TICKS):
                if self.st.alive[j]:
                    self._send_rx(j, items, tick)
                self.pending[j] = []

    async def _await(self, ready, what: str, robots, kind: str) -> bool:
        """Wait until ``ready()``; False if every robot in ``robots()`` died meanwhile. The
        time spent counts in ``self.waited[kind]``."""
        t0 = time.perf_counter()
        deadline = time.monotonic() + self.opts.reply_timeout
        try:
            while not ready():
                if not robots():
                    return False
                if time.monotonic() > deadline:
                    raise RunFailed(f"no answer from the team for {self.opts.reply_timeout:.0f} s while waiting for {what}")
                await self._wait(0.05)
            return True
        finally:
            self.waited[kind] += time.perf_counter() - t0

    def _record_tick(self) -> None:
        rec = self.opts.recorder
        if rec is not None:
            rec.tick(self.st, self.world, self.hops_at.get(self.st.tick))

    def _publish_metrics(self) -> None:
        st = self.st
        prev = getattr(self, "_prev_connected", True)
        if prev and not st.connected:
            why = f": robot {st.forced[0]} went on after {engine.forced_why(st, self.world)}" if st.forced else ""
            self._event(st.tick, f"comm graph split into {len(set(st.comp[st.comp >= 0].tolist()))} components{why}",
                        "WARN")
        elif not prev and st.connected:
            self._event(st.tick, "comm graph connected again")
        self._prev_connected = st.connected
        if self.opts.trajectory and (not self.traj.pos or len(self.traj.pos) <= st.tick):
            self.traj.pos.append(st.pos.copy())
            self.traj.connected.append(bool(st.connected))
        self._record_tick()
        now = time.monotonic()
        if not (st.done or st.connected != prev or now - self._metrics_at >= METRICS_PERIOD_S):
            return  # the live view needs no more (the trajectory and the recorder get every tick)
        self._metrics_at = now
        alive = st.alive
        hm = self.hops_at.get(st.tick)
        peers = float(((hm > 0).sum(axis=1)[alive]).mean()) if hm is not None and alive.any() else 0.0
        comps = len(set(st.comp[st.comp >= 0].tolist()))
        extra = {"peers_mean": peers, "decisions": float(st.n_decisions), "alive": float(alive.sum()),
                 "done": float(st.done)}
        if self.medium is not None:  # an imperfect radio: what it has done so far (ideal: all delivered at once)
            c = self.medium.counters
            extra |= {"radio_delivered": float(c["delivered"]), "radio_lost": float(c["dropped_loss"]),
                      "radio_over_cap": float(c["dropped_bitrate"])}
        m = Metrics(
            tick=st.tick,
            coverage=float(engine.coverage(st, self.world)),
            connected=bool(st.connected),
            n_components=comps,
            extra=extra,
        )
        self.pub_metrics.put(encode(m))

    async def _lockstep(self) -> None:
        """Ticks without decisions do not wait for the robots: their radio states are routed
        (in tick order, on the graph of the tick they were sent) as soon as all have come
        in; before any decision, every earlier tick's datagrams have been delivered."""
        self.st = engine.reset(self.world, self.starts)
        self._seen0 = int(np.count_nonzero((self.st.team == 1) & self.world.reachable))
        self._unrouted: list[tuple[int, list[int]]] = []  # (tick, robots expected)
        while True:
            self._apply_liveliness()
            if not self.st.done and not self.st.alive.any():
                # as the wait for a decision tick's states says: with nobody left, no tick waits
                # for a robot, and the episode ran on empty to its tick cap as if it had been whole
                raise RunFailed("every robot is lost")
            tick = self.st.tick
            deciding = bool(self.st.done or (self.st.due & self.st.alive).any())
            self._send_tick(flush=deciding)
            self._publish_metrics()
            self._unrouted.append((tick, [int(i) for i in np.nonzero(self.st.alive)[0]]))
            self._route_arrived()
            if deciding:
                ok = await self._await(lambda: not self._route_arrived(), f"tick {tick} states", self._alive_ids, "states")
                if not ok:
                    raise RunFailed("every robot is lost")
            if self.st.done:
                self._flush_pending(tick, every=True)
                break
            await self._decisions(tick)
            self.inbox.radio_plans.clear()  # the tick's plans are committed; any other is of nobody asked
            self._flush_pending(tick)
            self.st = engine.step(self.st, self.world)

    def _route_arrived(self) -> bool:
        """Route every complete tick in order; True while some tick is still incomplete."""
        try:
            while self._unrouted:
                t, expect = self._unrouted[0]
                waiting = [i for i in expect if (t, i) not in self.inbox.states and i in self.live]
                if waiting:
                    return True
                self._unrouted.pop(0)
                self._route([self.inbox.states.pop((t, i)) for i in expect if (t, i) in self.inbox.states], t)
                self.routed_through = t
                for key in [k for k in self.inbox.states if k[0] <= t]:  # of a robot not expected at t: never routed
                    del self.inbox.states[key]
            return False
        finally:
            self._answer_wanted()

    def _answer_wanted(self) -> None:
        """Hand each robot that waits for what was routed to it through a tick now routed
        everything it has (an empty batch says so too): see swarm.protocol, step 2."""
        for j, wants in list(self.rx_wanted.items()):
            if min(wants) <= self.routed_through:
                wants -= {w for w in wants if w <= self.routed_through}
                if not wants:
                    del self.rx_wanted[j]
                if j not in self.pending:  # no robot of this team: nothing to answer
                    continue
                items, self.pending[j] = self.pending[j], []
                if self.st is not None and self.st.alive[j]:
                    self._send_rx(j, items, int(self.st.tick), through=self.routed_through)

    def _event(self, tick: int, text: str, level: str = "INFO") -> None:
        self.events.append({"tick": tick, "level": level, "text": text})
        if len(self.events) > 2 * EVENTS_KEPT:  # the JSON keeps the last EVENTS_KEPT; memory twice that
            del self.events[:EVENTS_KEPT]
        if self.opts.recorder is not None:
            self.opts.recorder.event(tick, text, level)

    def _alive_ids(self) -> list[int]:
        return [int(i) for i in np.nonzero(self.st.alive)[0] if int(i) in self.live]

    async def _decisions(self, tick: int) -> None:
        due = [int(i) for i in np.nonzero(self.st.due & self.st.alive)[0] if int(i) in self.live]
        # every robot that is to decide after another gets what it holds now at once, and
        # digests it while the robots before it decide; its DecideReq then carries only their
        # plans. The first needs it at once: it comes inside its DecideReq (a message fewer)
        for i in due[1:]:
            if self.pending[i]:
                self._send_rx(i, self.pending[i], tick)
                self.pending[i] = []
        for i in due:
            if i not in self.live:
                continue
            self.decide_seq[i] += 1
            seq = int(self.decide_seq[i])
            goal = self.st.external_goal if i == self.world.leader else None
            rx, self.pending[i] = self._riding(i, tuple(self.pending[i]), tick), []
            req = DecideReq(tick=tick, robot=i, seq=seq, rx_seq=int(self.rx_seq[i]),
                            goal_row=-1 if goal is None else goal[0], goal_col=-1 if goal is None else goal[1], rx=rx,
                            held=int(self.st.held[i]))
            self.pubs["obs"][i].put(encode(req))
            alive = lambda i=i: [i] if i in self.live else []  # noqa: E731
            got = await self._await(
                lambda i=i, seq=seq: (i, seq) in self.inbox.plans and (tick, i) in self.inbox.radio_plans,
                f"robot {i}'s decision", alive, "decisions",
            )
            if not got:
                continue
            plan = self.inbox.plans.pop((i, seq))
            rp = self.inbox.radio_plans.pop((tick, i))
            if self._commit(i, plan):  # a dropped plan's radio copy is not for the peers either
                self._route([rp], tick)

    def _commit(self, i: int, plan: Plan) -> bool:
        """Commit robot ``i``'s plan; False when its path is unusable (:func:`path_problem`):
        then the plan is dropped, counted and said (once per robot, at WARNING), and the robot
        stays where it is, idle, until it decides again."""
        st = self.st
        path = np.asarray(plan.path, np.int32).reshape(-1, 2)
        bad = path_problem(path, st.pos[i], self.world.occupied.shape)
        h, w = self.world.occupied.shape
        if bad is None and not (0 <= plan.goal[0] < h and 0 <= plan.goal[1] < w):
            bad = f"goes with a goal {tuple(plan.goal)} off the {h}x{w} map"
        if bad is not None:
            self.counters.drop("dropped_unexpected", log, f"robot {i} sent a path that %s; dropped (it stays where "
                               "it is)", bad)
            stay = st.pos[i : i + 1].copy()
            self.st = engine.commit(st, Decision(i, stay[0].copy(), stay, _no_candidates(), np.zeros(0), -1, idle=True))
            self._event(st.tick, f"robot {i}'s plan dropped: its path {bad}", "WARN")
            return False
        if self.opts.mode == "lockstep":
            mine = engine.knowledge_digest(engine.knowledge(st, self.world, i))
            if mine != plan.digest:
                self.counters.inc("digest_mismatch")
                # expected after a rejoin (the new process lacks what the old one alone saw),
                # after a loss (the engine heard the lost robot, and shared its scans, up to the
                # tick its loss was noticed; its peers only up to its last message) and with a
                # lossy, delayed or capped radio (the engine's model shares everything at once): said once per
                # robot and process, counted every time, with every one of those causes that applies
                first = self._mismatch_seen.get(i) != self.incarnation[i]
                self._mismatch_seen[i] = int(self.incarnation[i])
                back = [str(j) for j in range(self.n) if j != i and self.incarnation[j] > 1]
                why = "; ".join(
                    (["it rejoined"] if self.incarnation[i] > 1 else [])
                    + ([f"robot{'s' * (len(back) > 1)} {', '.join(back)} rejoined"] if back else [])
                    + ([f"robot {self.lost[-1][1]} was lost at tick {self.lost[-1][0]}: the engine's model heard it "
                        "until then, its peers only until its last message"] if self.lost else [])
                    + (["the radio is lossy, delayed or capped"] if self.medium is not None else [])
                ) or "unknown: a bug?"
                (log.warning if first else log.debug)(
                    "robot %d decided at tick %d on knowledge that differs from the engine's (%s)%s", i, st.tick, why,
                    "; further ones are counted in digest_mismatch" if first else "")
        if plan.decider and i != self.world.leader:
            self.used_deciders.setdefault(i, set()).add(plan.decider)
        d = Decision(i, np.asarray(plan.goal, np.int32), path, _no_candidates(), np.zeros(0), plan.index, idle=plan.idle)
        self.st = engine.commit(st, d)
        if self.opts.trajectory:
            self.traj.decisions.append((st.tick, i, int(plan.goal[0]), int(plan.goal[1]), int(plan.index)))
        self._event(st.tick, f"robot {i} decided: goal {tuple(plan.goal)}" + (" (idle)" if plan.idle else ""), "DEBUG")
        return True

    # --- realtime -----------------------------------------------------------------------

    async def _realtime(self) -> None:
        period = 1.0 / self.opts.rate
        self.st = engine.reset(self.world, self.starts)
        self._seen0 = int(np.count_nonzero((self.st.team == 1) & self.world.reachable))
        asked: dict[int, int] = {}  # robot -> seq asked
        next_t = time.monotonic()
        all_lost_since: float | None = None
        while True:
            goal_before = self.st.external_goal
            for i in self._apply_liveliness():
                asked.pop(i, None)  # a lost or new process holds no request of ours
            if self.st.alive.any() or not self.opts.lost_timeout:
                all_lost_since = None
            elif all_lost_since is None:  # the clock goes on for them to rejoin, for --lost-timeout
                all_lost_since = time.monotonic()
                log.warning("every robot is lost at tick %d; waiting %g s for one to rejoin (--lost-timeout), then the "
                            "run fails", self.st.tick, self.opts.lost_timeout)
            elif time.monotonic() - all_lost_since >= self.opts.lost_timeout:
                # it had run on empty to its tick cap (3000 ticks: 5 min at 10 Hz) and exited 0
                raise RunFailed(f"every robot is lost (none rejoined within {self.opts.lost_timeout:g} s, --lost-timeout)")
            if self.st.external_goal != goal_before:
                asked.pop(self.world.leader, None)  # ask the leader again, with the new goal
            st = self.st
            self._take_plans(asked)
            decide = np.zeros(self.n, bool)
            for i in np.nonzero(self.st.due & self.st.alive)[0]:
                if int(i) not in asked:
                    self.decide_seq[i] += 1
                    asked[int(i)] = int(self.decide_seq[i])
                    decide[i] = True
            self._send_tick(decide)
            for i in np.nonzero(decide)[0]:
                goal = self.st.external_goal if i == self.world.leader else None
                req = DecideReq(tick=self.st.tick, robot=int(i), seq=asked[int(i)], rx_seq=0,
                                goal_row=-1 if goal is None else goal[0], goal_col=-1 if goal is None else goal[1],
                                held=int(self.st.held[i]))
                self.pubs["obs"][int(i)].put(encode(req))
            self._publish_metrics()
            if self.st.done:
                break
            next_t += period
            await self._tick_period(next_t, asked)
            late = time.monotonic() - next_t
            if late > period:
                # more than a tick behind (the host stalled the world, or cannot run --rate): the
                # clock goes on from now. Made up in a burst, the missed ticks would come too fast
                # for any robot to answer (each counted late for the world's stall) and move the
                # team as many cells at once
                self._behind(late)
                next_t += late
            # robots whose answer is late stand still (they are due: their path has ended)
            self.counters.inc("late_answers", int(np.count_nonzero(self.st.due & self.st.alive)))
            self.st = engine.step(self.st, self.world)
            _ = st

    def _take_plans(self, asked: dict[int, int]) -> None:
        """Realtime: commit the plans that answer the current requests; drop the rest."""
        for (i, seq), plan in list(self.inbox.plans.items()):
            self.inbox.plans.pop((i, seq))
            if asked.get(i) == seq and self.st.due[i] and self.st.alive[i]:
                self._commit(i, plan)
                asked.pop(i)

    async def _tick_period(self, until: float, asked: dict[int, int]) -> None:
        """Realtime, until the clock's next tick: the radio routes what arrives on the current
        graph, and a plan that comes in time is committed before the tick, so a robot that
        answers within the period never stands still for it. (Robots do not move between
        the request and the tick, so the plan still starts at its robot's cell.)"""
        gave = False  # whether the pumps have had the loop in this period
        while True:
            tx, self.inbox.realtime_tx = self.inbox.realtime_tx, []
            if tx or (self.medium is not None and self.medium.pending()):
                self._route(tx, self.st.tick)
            self._take_plans(asked)
            now = time.monotonic()
            if now >= until:
                if gave:
                    break
                # behind the clock: the pumps still take what came in (they never ran when the
                # world fell behind, so no plan was committed and no datagram routed)
                await asyncio.sleep(0)
                gave = True
                continue
            wake = min(until, now + 0.01)
            due_s = None if self.medium is None else self.medium.next_due_s(self.st.tick)
            if due_s is not None:  # a datagram whose latency is up goes then, not at the next poll
                wake = min(wake, max(due_s, now + 1e-4))
            await self._wait(wake - now)
            gave = True

    def _behind(self, late_s: float) -> None:
        """Count the ``late_s`` seconds the world fell behind its clock and did not make up
        (``behind_s``), and say once when they come to more than a second: ticks then come
        as fast as this host runs them, not at ``--rate``."""
        self.behind_s += late_s
        if self.behind_s > 1.0 and not getattr(self, "_said_behind", False):
            self._said_behind = True
            log.warning("the world has fallen %.1f s behind its clock at %g ticks/s (by tick %d): this host cannot "
                        "run the episode that fast, or it stalled the world; the ticks it missed are not made up, so "
                        "the episode runs behind the clock (behind_s in --json); a lower --rate keeps to it",
                        self.behind_s, self.opts.rate, self.st.tick)
            self._event(self.st.tick, f"the world fell behind its clock at {self.opts.rate:g} ticks/s", "WARN")

"""A robot node: one asyncio loop with a body, a radio, a decision and a telemetry task.

Zenoh callbacks only hand raw samples to the loop (bounded queues, see
:mod:`swarm.transport`); every message is decoded and validated on the loop, and a
malformed one is dropped and counted. The robot keeps its own belief from its lidar plus
its peers' map deltas, tracks its peers' poses and remaining paths from their radio
datagrams, and decides with the engine's own decision code (:func:`worldsim.decision.decide`).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from swarm.deciders import expand_spec, resolve_decider
from swarm.keys import Keys, other_runs_hint
from swarm.messages import (
    Ack,
    Clock,
    Counters,
    Datagram,
    MessageError,
    PolicySwap,
    RobotStatus,
    RxBatch,
    decode,
    encode,
)
from swarm.protocol import (
    TX_BATCH_MAX,
    DecideReq,
    ObsBatch,
    Plan,
    RadioPlan,
    RadioState,
    TickObs,
    TxBatch,
    WorldInfo,
    alive_array,
    codes_array,
    codes_bytes,
    read_world_info,
    wire_label,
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
    query,
    queue_drops,
    subscribe,
    subscribe_liveliness,
    world_runs,
)
from worldsim.config import EpisodeConfig, config_from_dict
from worldsim.decision import decide
from worldsim.engine import knowledge_digest
from worldsim.errors import InputError
from worldsim.memory import RobotMemory, pack_belief, unpack_belief
from worldsim.runner import robot_rngs

log = logging.getLogger(__name__)

EXIT_WORLD_LOST = 3
RX_AHEAD_MAX = 4096
"""Radio batches a decision request may be ahead of what the robot heard: more is no world's."""
RX_WAIT_MAX_S = 5.0
"""How long a decision waits for the radio batches sent before it (they come within
milliseconds; well below the world's 30 s reply timeout, so a request that asks for batches
that never come costs the run a decision, not the run)."""
FULL_EVERY = 25
"""Ticks between two broadcasts of a robot's whole (compressed) belief."""
WANT_AGAIN_S = 5.0
"""Lockstep: seconds a robot waits for the medium's answer to its want before it asks again."""
END_RX_WAIT_S = 2.0
"""Lockstep, once the clock said the run ended: how long a robot that took the last tick in
waits for the world's last radio batch (``through`` the last tick). It comes within
milliseconds, but on a thread of its own: zenoh-python runs each subscription's callbacks on a
thread of its own, so the clock's word can be queued before the batch the world sent ahead of
it. Well below the launcher's 5 s grace for robots once the world has exited."""


class WorldLost(RuntimeError):
    pass


_NO_CELLS = np.zeros((0, 2), np.int32)


def _inside(cells: np.ndarray, shape: tuple[int, int]) -> bool:
    """Every (row, col) of ``cells`` (non-negative, as decoded) lies inside ``shape``."""
    if not len(cells):
        return True
    top = cells.max(axis=0)
    return bool(top[0] < shape[0] and top[1] < shape[1])


@dataclass(frozen=True)
class RobotOptions:
    robot: int
    run: str
    connect: tuple[str, ...]
    policy: str = ""
    """Decider spec; '' = what the world's config says for this robot, else the default."""
    decider: object | None = None
    """``policy`` already resolved (the CLI loads it to fail fast): used, not loaded again."""
    join_timeout: float = 30.0
    lease_ms: int = 1000
    recorder: object | None = None
    """A robot recorder (deploy.recording) or None."""
    user: str | None = None
    """usrpwd login on the router (``robot-K``); None = anonymous (a router without auth)."""
    password: str | None = None
    tls: object | None = None
    """A :class:`swarm.transport.Tls` for a tls/ router (its CA; a certificate for mutual TLS)."""


class RobotNode:
    def __init__(self, opts: RobotOptions):
        self.opts = opts
        self.id = opts.robot
        self.keys = Keys(opts.run)
        self.counters = Counters("received", "sent", "dropped_malformed", "dropped_unexpected", "decisions")
        self.rx_count = 0
        self.rx_event = asyncio.Event()
        self.decide_q: asyncio.Queue[DecideReq] = asyncio.Queue(maxsize=64)
        self.done = asyncio.Event()
        self.world_lost = False
        self.ended = False
        """Whether the world's clock said the episode ended."""
        self.end_tick = -1
        """The tick the clock said the episode ended at."""
        self.router_lost = False
        """Whether no router was reachable either when the world's token went."""
        self.link_closed = False
        """Whether this robot's link to its router closed while it ran (the router stalled past
        the lease, restarted, or went): the world's token goes with the link, whatever the world does."""
        self.still = StandStill(opts.lease_ms)
        """Whether this process stood still past the lease with no CPU (stopped, or starved): the
        router has then dropped this robot, and the world's token vanishes for it although the
        world is alive (:meth:`_watch_world` then leaves at once, and the line at the end says why)."""
        self.tx_seq = 0
        self.tx_held: list[Datagram] = []  # radio states not sent yet (see swarm.protocol)
        self.lockstep = False  # set from the world's info
        self.heard_through = -1
        self.through_event = asyncio.Event()
        self.tick = -1
        self.peers: tuple[tuple[int, int], ...] = ()
        self.policy_spec = ""
        self.decider = None
        self.last_decision = None
        self.decide_s = 0.0
        """Seconds spent in ``decide`` (candidates, policy, path) over all decisions."""
        self.cpu_s = float("nan")
        """CPU seconds of this process (all its threads) from ready to the episode's end."""
        self.loop_cpu_s = float("nan")
        """Of ``cpu_s``, the event loop's thread (the rest: Zenoh's threads, a policy's)."""
        self.inject_delay = float(os.environ.get("SWARM_INJECT_DECISION_DELAY", "0") or 0)

    # --- setup ------------------------------------------------------------------------

    JOIN_QUIET_S = 5.0
    """How long a robot waits for its world without a word: then it says so, once, with the
    runs whose world nodes do answer on its router (a mistyped --run waited its whole
    --join-timeout, 30 s, in silence)."""

    async def _join(self, session) -> WorldInfo:
        key = f"{self.keys.prefix}/world/info"
        started = time.monotonic()
        deadline = started + self.opts.join_timeout
        bad = ""
        said = False
        while True:
            replies = await asyncio.to_thread(query, session, key, None, timeout_s=1.0)
            for r in replies:
                if not r.error:
                    info, problem = read_world_info(r.payload)
                    if info is not None:
                        return info
                    self.counters.inc("dropped_malformed")
                    if problem != bad:
                        log.warning("bad world info on %s: %s; dropped, still waiting for a world node", key, problem)
                    bad = problem
            if time.monotonic() > deadline:
                if bad:
                    raise InputError(f"run {self.opts.run!r}'s world info was unusable for {self.opts.join_timeout:.0f} s "
                                     f"({bad}); is that world node of another swarm version?")
                raise InputError(f"no world node answered on run {self.opts.run!r} within {self.opts.join_timeout:.0f} s; "
                                 f"{await self._other_runs(session)}")
            if not said and not bad and time.monotonic() - started > self.JOIN_QUIET_S:
                said = True
                log.warning("robot %d: no world node has answered on run %r for %.0f s; still waiting (up to %g s, "
                            "--join-timeout): %s", self.id, self.opts.run, time.monotonic() - started,
                            self.opts.join_timeout, await self._other_runs(session))
            await asyncio.sleep(0.1)

    async def _other_runs(self, session) -> str:
        """What to check, with the runs whose world nodes answer on this router now. A login
        (or a certificate) may be under an ACL, which refuses the query across runs without a
        word: nothing heard then says nothing of what the router has."""
        hint = other_runs_hint(self.opts.run, await asyncio.to_thread(world_runs, session))
        if hint:
            return hint[2:]
        if self.opts.user is not None or self.opts.tls is not None:
            return ("no other run's world node answers this login either (a run's ACL shows it its own run only): "
                    "start `swarm world`, or check --run/--connect")
        return "no world node answers on this router yet: start `swarm world`, or check --run/--connect"

    async def _refuse_a_twin(self, session) -> None:
        """Refuse to start while another process holds this robot's liveliness token: the
        world hears one token per key, so a twin's decisions would go unnoticed into the run
        (and the first process's death would go unseen)."""
        key = self.keys.alive(self.id)
        if await asyncio.to_thread(alive_tokens, session, key, timeout_s=1.0):
            raise InputError(f"robot {self.id} is already running in run {self.opts.run!r} (its liveliness token "
                             f"{key} is alive); stop that process first, or start another --id")

    def _setup(self, info: WorldInfo) -> None:
        self.cfg: EpisodeConfig = config_from_dict(EpisodeConfig, json.loads(info.episode), "world info episode")
        self.n = self.cfg.n_robots
        if not 0 <= self.id < self.n:
            raise InputError(f"robot id {self.id} is not in this run's team 0..{self.n - 1}")
        self.leader = 0
        self.mem = RobotMemory(self.id, self.n, self.leader, (info.height, info.width), info.starts)
        self.rng = robot_rngs(info.seed, self.n)[self.id]
        specs = {int(k): v for k, v in json.loads(info.deciders).items()}
        self.policy_spec = self.opts.policy or specs.get(self.id, "")
        if self.id == self.leader:
            self.decider = None
        elif self.opts.policy and self.opts.decider is not None:
            self.decider = self.opts.decider
        else:
            self.decider = resolve_decider(self.policy_spec)
        self.prev_peers: frozenset[int] = frozenset()
        self.lockstep = info.mode == "lockstep"
        self.heard_through = -1
        """Lockstep: every datagram the medium routed to this robot up to this tick has been
        heard (an RxBatch's ``through``)."""

    # --- tasks ------------------------------------------------------------------------

    async def _body(self, sub, pub_tx) -> None:
        while True:
            s = await sub.get()
            self.counters.inc("received")
            try:
                msg = decode(s.payload, (TickObs, ObsBatch, DecideReq))
                if msg.robot != self.id:
                    raise MessageError(f"addressed to robot {msg.robot}")
                if isinstance(msg, DecideReq):
                    if msg.rx_seq > self.rx_count + RX_AHEAD_MAX:  # no world sends that many ahead of one
                        raise MessageError(f"decide: radio batch {msg.rx_seq} asked for, {self.rx_count} heard")
                    self.decide_q.put_nowait(msg)
                    continue
            except MessageError as exc:
                self.counters.drop("dropped_malformed", log, "dropped a malformed body message: %s", exc)
                continue
            except asyncio.QueueFull:
                self.counters.inc("dropped_unexpected")  # realtime: the world asked again before the answer
                log.debug("dropped a decision request: one is still waiting")
                continue
            try:
                if isinstance(msg, ObsBatch) and msg.rx:
                    self._hear_all(msg.rx)  # routed to us before these ticks: a whole belief among them holds it
                # realtime: a TickObs with ``decide`` is followed by the DecideReq that asks
                for obs in msg.obs if isinstance(msg, ObsBatch) else (msg,):
                    if self._out_of_turn(obs):
                        continue
                    if self.lockstep and self._brings_a_peer(obs):
                        await self._hear_through(obs.tick - 1, pub_tx)
                    self._take_obs(obs, pub_tx)
            except Exception:  # a message that passed its checks and still failed: survived, and said
                self._failed("an observation")

    def _failed(self, what: str) -> None:
        """A message that passed every check and still could not be handled (a check this
        node lacks, or a bug of ours): counted in ``dropped_failing``, said with its traceback
        the first time for each ``what``, and the node goes on: a message must never end it."""
        self.counters.failed("dropped_failing", log, what, "robot %d: handling %s failed; dropped", self.id, what)

    def _out_of_turn(self, obs: TickObs) -> bool:
        """Drop (and count) an observation that no world sends: in lockstep one not of the tick
        after the last (the world sends every tick's, in order), or one naming a peer outside
        the team. One of a tick to come, bringing a peer, made the robot wait for good for what
        the medium routed before it."""
        if self.lockstep and self.tick >= 0 and obs.tick != self.tick + 1:
            self.counters.drop("dropped_unexpected", log, "dropped the observation of tick %d after tick %d", obs.tick,
                               self.tick)
            return True
        if any(not 0 <= p < self.n or p == self.id for p, _ in obs.peers):
            self.counters.drop("dropped_malformed", log, "dropped an observation naming a peer outside the team: %s",
                               obs.peers)
            return True
        return False

    def _brings_a_peer(self, obs: TickObs) -> bool:
        """Whether ``obs`` brings a peer into reach that was not on the previous tick: then this
        tick's radio state carries the robot's whole belief (:meth:`_observe`)."""
        return obs.robot == self.id and bool(frozenset(p for p, _ in obs.peers) - self.prev_peers)

    async def _hear_through(self, tick: int, pub_tx) -> None:
        """Lockstep: before a whole belief goes out, hear every datagram the medium routed to
        this robot up to ``tick`` (swarm.protocol, step 2): send the states held so far with
        ``want_through``, and wait for the medium's answer."""
        if self.heard_through >= tick:
            return
        pub_tx.put(encode(TxBatch.trusted(robot=self.id, datagrams=tuple(self.tx_held), want_through=tick)))
        self.tx_held = []
        self.counters.inc("sent")
        while self.heard_through < tick:
            self.through_event.clear()
            try:
                async with asyncio.timeout(WANT_AGAIN_S):  # not wait_for: it can swallow a cancel
                    await self.through_event.wait()
            except TimeoutError:
                # asked again: a world that took this robot for lost meanwhile dropped the want,
                # and answers it once the robot is back in its team
                log.warning("tick %d: still waiting for what the medium routed through tick %d (heard through %d); "
                            "asking again", tick + 1, tick, self.heard_through)
                pub_tx.put(encode(TxBatch.trusted(robot=self.id, datagrams=(), want_through=tick)))
                self.counters.inc("sent")

    def _take_obs(self, msg: TickObs, pub_tx) -> None:
        try:
            if msg.robot != self.id:
                raise MessageError(f"tick_obs addressed to robot {msg.robot}")
            cells = msg.cells
            codes = codes_array(msg.codes, len(cells), "tick_obs.codes")
            alive = alive_array(msg.alive, self.n, "tick_obs.alive")
            if not _inside(cells, self.mem.belief.shape):
                raise MessageError("tick_obs: cells outside the map")
            if not _inside(np.asarray([msg.pose], np.int64), self.mem.belief.shape):
                raise MessageError(f"tick_obs: pose {tuple(msg.pose)} outside the map")
        except MessageError as exc:
            self.counters.drop("dropped_malformed", log, "dropped a malformed tick observation: %s", exc)
            return
        self._observe(msg, cells, codes, alive, pub_tx)

    def _observe(self, msg: TickObs, cells, codes, alive, pub_tx) -> None:
        mem = self.mem
        self.tick = msg.tick
        if not np.array_equal(mem.alive, alive):
            for j in np.flatnonzero(mem.alive & ~alive):  # the world's word: its process is gone
                log.info("robot %d: robot %d lost at tick %d (%.6f)", self.id, j, msg.tick, time.time())
            for j in np.flatnonzero(~mem.alive & alive):
                log.info("robot %d: robot %d back at tick %d", self.id, j, msg.tick)
        mem.alive = alive
        mem.observe(msg.tick, msg.pose, msg.path_idx, cells, codes)
        if self.opts.recorder is not None:
            self.opts.recorder.observe(msg.tick, mem.belief, mem.remaining(), msg.pose)
        self.peers = msg.peers
        peers = frozenset(p for p, _ in msg.peers)
        # the whole belief when a peer comes into reach (each side gets what it missed), and
        # every FULL_EVERY ticks, so that deltas lost on a lossy radio are made good
        full = bool(peers - self.prev_peers) or msg.tick % FULL_EVERY == 0
        self.prev_peers = peers
        # our own messages, from values we hold in their normal types: no need to check them
        body = RadioState.trusted(
            tick=msg.tick, robot=self.id, path=mem.remaining(), cells=cells,
            codes=codes_bytes(codes), full=pack_belief(mem.belief) if full else b"",
        )
        self.tx_seq += 1
        self.tx_held.append(Datagram.trusted(src=self.id, dst=-1, seq=self.tx_seq, tick=msg.tick, kind="state",
                                             body=encode(body)))
        if msg.flush or len(self.tx_held) >= TX_BATCH_MAX:
            pub_tx.put(encode(TxBatch.trusted(robot=self.id, datagrams=tuple(self.tx_held))))
            self.tx_held = []
            self.counters.inc("sent")

    async def _radio(self, sub) -> None:
        while True:
            self._take_rx(await sub.get())

    def _take_rx(self, s) -> None:
        self.counters.inc("received")
        try:
            batch = decode(s.payload, RxBatch)
            if batch.robot != self.id:
                raise MessageError(f"rx batch addressed to robot {batch.robot}")
        except MessageError as exc:
            self.counters.drop("dropped_malformed", log, "dropped a malformed rx batch: %s", exc)
            return
        try:
            self._hear_all(batch.datagrams)
        except Exception:
            self._failed("a radio batch")
        self.rx_count += 1
        self.rx_event.set()
        if batch.through > self.heard_through:
            self.heard_through = batch.through
            self.through_event.set()

    def _hear_what_is_left(self) -> None:
        """The run is over: hear the radio batches still queued. The world routes the last
        tick's states before its clock says "done", but the clock's task may run first, and the
        map the robot ends with (and records) lacked them (a peer's last few cells, now and then)."""
        sub = getattr(self, "_subs", {}).get("rx")
        while sub is not None and (s := sub.get_nowait()) is not None:
            self._take_rx(s)

    def _hear(self, d: Datagram) -> None:
        """Hear one datagram: decoded and checked whole before any of it is kept."""
        mem = self.mem
        try:
            if not 0 <= d.src < self.n or d.src == self.id:
                raise MessageError(f"datagram from robot {d.src}")
            if d.kind == "state":
                b = decode(d.body, RadioState)
                codes = codes_array(b.codes, len(b.cells), "radio_state.codes")
                if not (_inside(b.cells, mem.belief.shape) and _inside(b.path, mem.belief.shape)):
                    raise MessageError("radio_state: cells outside the map")
            elif d.kind == "plan":
                b = decode(d.body, RadioPlan)
                if not _inside(b.path, mem.belief.shape):
                    raise MessageError("radio_plan: cells outside the map")
            else:
                raise MessageError(f"unknown datagram kind {d.kind!r}")
            if b.robot != d.src:
                raise MessageError("datagram body names another robot")
            if len(b.path) == 0:
                raise MessageError(f"{b.TAG}: empty path")
            if d.kind == "state":
                if b.full:
                    try:
                        mem.merge_full(b.full)
                    except ValueError as exc:
                        raise MessageError(f"radio_state.full: {exc}") from None
                mem.merge_cells(b.cells, codes)
            self._heard(b)
        except MessageError as exc:
            self.counters.drop("dropped_malformed", log, "dropped a malformed datagram: %s", exc)

    def _hear_all(self, datagrams: Sequence[Datagram]) -> None:
        """Hear a batch as :meth:`_hear` would one by one (the tests hold the two to the same
        belief, paths and counters), in about half the time: the bodies are decoded one by
        one, but their cells are checked and merged all at once. Anything wrong anywhere in
        the batch and it is heard one by one instead, which drops and counts exactly the bad
        datagrams."""
        mem = self.mem
        try:
            bodies = []
            for d in datagrams:
                if not 0 <= d.src < self.n or d.src == self.id:
                    raise MessageError("datagram from a robot it cannot come from")
                b = decode(d.body, RadioState if d.kind == "state" else RadioPlan if d.kind == "plan" else ())
                if b.robot != d.src or len(b.path) == 0:
                    raise MessageError("bad body")
                bodies.append(b)
            states = [b for b in bodies if type(b) is RadioState]
            cells = np.concatenate([b.cells for b in states] + [b.path for b in bodies]) if bodies else _NO_CELLS
            if not _inside(cells, mem.belief.shape):
                raise MessageError("cells outside the map")
            n_cells = sum(len(b.cells) for b in states)
            codes = codes_array(b"".join(b.codes for b in states), n_cells, "radio_state.codes")
            if any(len(b.codes) != len(b.cells) for b in states):
                raise MessageError("codes and cells differ in length")
            full = None  # the fulls folded into one map: a batch may hold many
            for b in states:
                if b.full:
                    other = unpack_belief(b.full, mem.belief.shape)
                    full = other.copy() if full is None else np.maximum(full, other, out=full)
        except (MessageError, ValueError):
            for d in datagrams:
                self._hear(d)
            return
        if full is not None:
            np.maximum(mem.belief, full, out=mem.belief)
        mem.merge_cells(cells[:n_cells], codes)
        for b in bodies:
            self._heard(b)

    def _heard(self, b: RadioState | RadioPlan) -> None:
        """A peer's path as it said it at ``b.tick``, unless the robot has heard it say a later
        one: what the medium hands over comes on three subscriptions (an ObsBatch's, a
        DecideReq's, an RxBatch's), each read by its own task and fed by its own callback
        thread, so an RxBatch sent before an ObsBatch could be heard after it, and the peer
        was taken to be where it was ticks before (a decision on knowledge the engine's
        differs from)."""
        if b.tick >= self.mem.heard_tick[b.robot]:
            self.mem.hear(b.robot, b.tick, b.path)

    async def _wait_rx(self, req: DecideReq) -> None:
        """Until the radio batches sent before ``req`` are heard, or RX_WAIT_MAX_S in all
        (counted from the start: batches that keep coming do not restart it); then it is
        decided on what is heard, and said."""
        start = time.monotonic()
        while self.rx_count < req.rx_seq:
            if time.monotonic() - start > RX_WAIT_MAX_S:
                self.counters.drop("dropped_unexpected", log, "decision %d: radio batch %d never came (heard %d) in "
                                   f"{RX_WAIT_MAX_S:.0f} s; deciding on what was heard", req.seq, req.rx_seq,
                                   self.rx_count)
                return
            self.rx_event.clear()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(1.0):  # not wait_for: it can swallow a cancel
                    await self.rx_event.wait()

    async def _decisions(self, pub_cmd) -> None:
        while True:
            req = await self.decide_q.get()
            await self._wait_rx(req)
            self._hear_all(req.rx)  # what the medium routed to us since our last batch
            goal = None if req.goal_row < 0 else (req.goal_row, req.goal_col)
            # in lockstep req.tick is the robot's tick; in realtime the robot may be ahead
            kn = self.mem.knowledge(max(req.tick, self.mem.tick), goal, req.held)
            digest = knowledge_digest(kn)
            t0 = time.perf_counter()
            # the decider of this decision, held to its end: `swarm policy set` loads the next
            # one on a thread of its own and swaps it in whenever it is ready, mid-decision too,
            # and the plan named (and the recorder scored) the new one for what the old one chose
            decider = self.decider
            if decider is not None and getattr(decider, "slow", False):
                d = await asyncio.to_thread(decide, kn, self.cfg, decider, self.rng)
            else:
                d = decide(kn, self.cfg, decider, self.rng)
            self.decide_s += time.perf_counter() - t0
            if self.inject_delay > 0:  # fault injection for tests: a robot slow to decide
                await asyncio.sleep(self.inject_delay)
            self.last_decision = d
            self.mem.set_path(req.tick, d.path)
            if self.opts.recorder is not None:
                probs = getattr(decider, "last_probs", None)
                self.opts.recorder.decision(req.tick, d, probs)
            path = d.path.astype(np.int32)
            self.tx_seq += 1
            radio = Datagram(src=self.id, dst=-1, seq=self.tx_seq, tick=req.tick, kind="plan",
                             body=encode(RadioPlan(tick=req.tick, robot=self.id, path=path)))
            plan = Plan(tick=req.tick, robot=self.id, seq=req.seq, path=path, goal=(int(d.goal[0]), int(d.goal[1])),
                        index=int(d.index), idle=bool(d.idle), digest=digest, radio=(radio,),
                        decider=wire_label(str(getattr(decider, "name", "") or "")))
            pub_cmd.put(encode(plan))
            self.counters.inc("sent")
            self.counters.inc("decisions")

    async def _clock(self, sub) -> None:
        while True:
            s = await sub.get()
            self.counters.inc("received")
            try:
                c = decode(s.payload, Clock)
            except MessageError as exc:
                self.counters.drop("dropped_malformed", log, "dropped a malformed clock message: %s", exc)
                continue
            if c.done:
                self.ended, self.end_tick = True, c.tick
                self.done.set()
                return

    def _told_done(self) -> bool:
        """Whether the clock said the episode ended, its queue read too: woken from a stand-still,
        its word may wait there behind the world's token's (the world ends, then leaves)."""
        sub = getattr(self, "_subs", {}).get("clock")
        while not self.ended and sub is not None and (s := sub.get_nowait()) is not None:
            with contextlib.suppress(MessageError):
                c = decode(s.payload, Clock)
                self.ended, self.end_tick = c.done, c.tick
        return self.ended

    async def _hear_the_end(self) -> None:
        """Lockstep, the clock said the run ended: hear the world's last radio batch (``through``
        the last tick: the last tick's states, routed before the clock said "done") before the
        robot ends, for at most END_RX_WAIT_S. Each subscription's callbacks run on a thread of
        their own, so the clock's word was taken in first now and then, and the robot ended (and
        recorded) a map a peer's last cells short. A robot that did not take the last tick in
        (the world took it for lost) is sent nothing, and does not wait."""
        end = self.end_tick
        if not (self.lockstep and self.ended and not self.world_lost and 0 <= end <= self.tick):
            return
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(END_RX_WAIT_S):  # not wait_for: it can swallow a cancel
                while self.heard_through < end:
                    self.through_event.clear()
                    await self.through_event.wait()
        if self.heard_through < end:
            log.warning("robot %d: the world's last radio batch (through tick %d) did not come within %g s of the "
                        "end; heard through tick %d, so the map it ends with may lack a peer's last cells", self.id,
                        end, END_RX_WAIT_S, self.heard_through)

    def _link_closed(self) -> None:
        """(On Zenoh's thread.) The link to the router closed (it dropped us after a stand-still,
        or it went): take our token back now. Zenoh reconnects within a few milliseconds and
        declares it again, before this process's loop has run (woken from a stand-still, the
        router is still listed when the loop first looks, and listed again 3 ms on), and the
        world took the stopped process back into the run for a while. Whatever closed the link,
        the world's token goes with it, and :meth:`_watch_world` then leaves; a link that only
        stalled stays open and keeps the token."""
        self.link_closed = True
        self._take_token_back()

    def _take_token_back(self) -> None:
        token = getattr(self, "_token", None)
        if token is not None:
            with contextlib.suppress(Exception):  # already taken back: Zenoh says so
                token.undeclare()

    async def _watch_world(self, sub) -> None:
        seen = False
        while True:
            s = await sub.get()
            if s.kind == "put":
                seen = True
            elif seen and self._told_done():  # the run ended: the world left after saying so
                self.done.set()
                return
            elif seen and self.link_closed and self.still.stood_still():
                # the router dropped us while we stood still: leave at once, and take our token
                # back before Zenoh's reconnection declares it again (the world would take this
                # process, and what it knew before, into the run again for a while). Only where
                # the link did close: a stand-still is noted from half a lease, which ends no link
                # alone, and the world's token that goes with the link still open is the world's
                self._take_token_back()
                self.world_lost = True
                self.done.set()
                return
            elif seen:
                # the world says "done" on its clock just before it leaves: give it a moment
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(0.5):
                        await self.done.wait()
                if not self.done.is_set():
                    self.world_lost = True
                    # with no router left either, it may be the router that went (a separate
                    # `swarm router`, or the network to it) rather than the world behind it
                    with contextlib.suppress(Exception):
                        self.router_lost = not list(self._session.info.routers_zid())
                    self.done.set()
                return

    def status(self) -> RobotStatus:
        kind = getattr(self.decider, "kind", None) or ("leader" if self.decider is None else "baseline")
        counters = self.counters.as_dict()
        for name, n in queue_drops(getattr(self, "_subs", {}).values()).items():  # dropped before the node saw it
            if n:
                counters[name] = counters.get(name, 0) + n
        if hasattr(self, "mem"):
            counters["known_cells"] = int(np.count_nonzero(self.mem.belief))
        # the spec it runs, the default spelt out (shield or not shows): none for the leader
        spec = "" if self.decider is None else expand_spec(self.policy_spec)
        where = {}
        if hasattr(self, "mem") and self.tick >= 0:
            left = self.mem.remaining()
            where = {"row": int(left[0, 0]), "col": int(left[0, 1]), "path_left": len(left) - 1}
        if self.last_decision is not None:
            where |= {"goal_row": int(self.last_decision.goal[0]), "goal_col": int(self.last_decision.goal[1])}
        return RobotStatus(robot=self.id, policy_kind=str(kind), policy_path=spec,
                           tick=self.tick, peers=self.peers, counters=counters, **where)

    def swap_policy(self, payload: bytes) -> bytes:
        try:
            req = decode(payload, PolicySwap)
        except MessageError as exc:
            self.counters.inc("dropped_malformed")
            return encode(Ack(ok=False, detail=f"malformed request: {exc}"[:1000]))
        if self.id == self.leader:
            return encode(Ack(ok=False, detail="robot 0 is the leader: it explores greedily and runs no policy"))
        try:
            new = resolve_decider(req.path)
        except InputError as exc:
            # said here too: on another host than the operator's, this log is where it shows
            log.warning("robot %d refused the policy %s (%s); it keeps deciding with %s", self.id, req.path, exc,
                        self.policy_spec or "the run's")
            return encode(Ack(ok=False, detail=str(exc)[:1000]))
        self.decider = new
        self.policy_spec = req.path
        log.info("robot %d now decides with %s", self.id, req.path)
        return encode(Ack(ok=True, detail=f"robot {self.id} now decides with {req.path}"))

    # --- main ---------------------------------------------------------------------------

    async def run(self) -> int:
        cfg = client_config(list(self.opts.connect), lease_ms=self.opts.lease_ms, connect_timeout_ms=int(self.opts.join_timeout * 1000), user=self.opts.user, password=self.opts.password,
                            tls=self.opts.tls)
        def slow() -> None:  # a robot may start before its router (another host, a later world)
            tls = any(e.startswith("tls/") for e in self.opts.connect)
            log.warning("robot %d: no router at %s has taken this robot's session yet (none listens there, or it "
                        "refuses this login%s); waiting up to %g s (--join-timeout)",
                        self.id, ", ".join(self.opts.connect), " or this TLS handshake" if tls else "",
                        self.opts.join_timeout)

        # said only where the wait goes on for a while: a short --join-timeout ends in its error soon anyway
        slow_s = 2.0
        async with open_session_async(cfg, on_slow=slow if self.opts.join_timeout > 2 * slow_s else None,
                                      slow_s=slow_s) as session:
            self._session = session
            from worldsim.grid import warm_up

            warm = asyncio.create_task(asyncio.to_thread(warm_up))  # while we wait for the world
            info = await self._join(session)
            await warm
            self._setup(info)
            await self._refuse_a_twin(session)
            pub_tx = declare_publisher(session, self.keys.tx(self.id))
            pub_cmd = declare_publisher(session, self.keys.cmd(self.id))
            subs = {
                "obs": subscribe(session, self.keys.obs(self.id), maxsize=4096, max_bytes=64 << 20),
                "rx": subscribe(session, self.keys.rx(self.id), maxsize=4096, max_bytes=64 << 20),
                "clock": subscribe(session, self.keys.clock, maxsize=64),
                "world": subscribe_liveliness(session, f"{self.keys.prefix}/world/alive"),
            }
            self._subs = subs
            status_q = AsyncQueryable(session, self.keys.status(self.id))
            policy_q = AsyncQueryable(session, self.keys.policy(self.id))
            await asyncio.sleep(0.05)  # subscriptions reach the router before we say we are up
            token = self._token = declare_token(session, self.keys.alive(self.id))
            links = on_link_closed(session, self._link_closed)
            cpu0 = time.process_time()  # every thread of the process: ours and Zenoh's
            loop0 = time.thread_time()  # this one, the event loop's
            log.info("robot %d ready at %.6f after %.3f s of CPU", self.id, time.time(), cpu0)
            tasks = [
                asyncio.create_task(self._body(subs["obs"], pub_tx), name="body"),
                asyncio.create_task(self._radio(subs["rx"]), name="radio"),
                asyncio.create_task(self._decisions(pub_cmd), name="decision"),
                asyncio.create_task(status_q.serve(lambda q: encode(self.status())), name="telemetry"),
                # a policy loads off the loop (an ONNX session, a checkpoint from a slow disk)
                asyncio.create_task(policy_q.serve(lambda q: asyncio.to_thread(self.swap_policy, q.payload)),
                                    name="policy"),
                asyncio.create_task(self._clock(subs["clock"]), name="clock"),
                asyncio.create_task(self._watch_world(subs["world"]), name="watch"),
                asyncio.create_task(self.still.run(), name="heartbeat"),
            ]
            try:
                waiter = asyncio.create_task(self.done.wait())
                await asyncio.wait([waiter, *tasks], return_when=asyncio.FIRST_COMPLETED)
                self.cpu_s = time.process_time() - cpu0
                self.loop_cpu_s = time.thread_time() - loop0
                for t in tasks:
                    if t.done() and not t.cancelled() and t.exception() is not None:
                        raise t.exception()
                await self._hear_the_end()
            finally:
                for t in tasks:
                    t.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)
                self._hear_what_is_left()
                with contextlib.suppress(Exception):
                    links.undeclare()
                with contextlib.suppress(Exception):
                    token.undeclare()
                for s in subs.values():
                    s.close()
                status_q.close()
                policy_q.close()
        log.info("robot %d: %d decisions, %.3f s in the decision code, %.3f s CPU from ready to the end (%.3f s in "
                 "its event loop's thread)", self.id, self.counters["decisions"], self.decide_s, self.cpu_s,
                 self.loop_cpu_s)
        if self.opts.recorder is not None and hasattr(self, "mem"):
            # the map it ends with: its last tick's radio deliveries came after that tick's observation
            self.opts.recorder.final_belief(self.mem.belief)
        if self.world_lost:
            log.error("%s", self._lost_line())
            return EXIT_WORLD_LOST
        return 0

    def _lost_line(self) -> str:
        """Why this robot lost its world, in one line (it then exits with EXIT_WORLD_LOST)."""
        at = ", ".join(self.opts.connect)
        if self.link_closed and self.still.recent_s() is not None:  # else the router dropped nothing
            return (f"robot {self.id}: {self.still.line()}; exiting (the run, unless it ended meanwhile, goes on "
                    "without it: start it again to rejoin)")
        if self.router_lost:
            return (f"robot {self.id}: the world node is gone, or the link to it: no router answers at {at} now (the "
                    "world's own, or a `swarm router` that is gone or out of reach); holding position and exiting")
        if self.link_closed:
            # a router answers again: it dropped this robot (it stood still past the robot's lease, a
            # blip of a second is enough) or restarted, and the world's token went with the link
            return (f"robot {self.id}: the link to the router at {at} closed (the router stalled past this robot's "
                    "lease, restarted, or the network to it dropped) and took the world's token with it; a router "
                    "answers there again, and the world may run on without this robot: holding position and "
                    "exiting (start it again to rejoin)")
        return f"robot {self.id}: the world node is gone; holding position and exiting"

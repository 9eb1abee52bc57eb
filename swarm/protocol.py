"""Runtime messages of the world node and the robot nodes (on top of :mod:`swarm.messages`).

Lockstep protocol, one tick ``t`` (the world node is also the radio medium):

1. world → robot ``body/<id>/obs``: :class:`TickObs` — pose, path index, the cells the
   robot's own lidar saw, reachable peers (range-limited discovery), who is alive, and
   ``flush`` when this tick has a decision (or ends the episode). Nothing waits for the
   robots on the other ticks, so the world holds their observations and sends them, in
   tick order, as one :class:`ObsBatch` with the next ``flush`` tick's (or once it holds
   :data:`TX_BATCH_MAX`): one message per robot per decision tick instead of one per
   tick, which is most of the messages a lockstep run sends.
2. robot → medium ``radio/<id>/tx``: a :class:`Datagram` of kind ``state`` whose body is a
   :class:`RadioState` — its remaining path, its new cells, and its whole belief when a
   peer it could not reach on the previous tick has come into reach (and every
   ``FULL_EVERY`` ticks, which makes good what a lossy radio dropped). A robot sends its
   states of several ticks as one :class:`TxBatch`: on a ``flush`` tick, or when it holds
   :data:`TX_BATCH_MAX` of them. Nothing waits for them on the other ticks, but for one:
   a whole belief sent at tick ``t`` must hold what the medium routed to the robot up to
   ``t - 1`` (in process the team's beliefs merge every tick, so a robot passes on at once
   what it heard: robot 2 hears robot 0 at tick 86 and robot 1 at 88, and robot 1 learns
   robot 0's cells at 88). In lockstep those datagrams may not have reached it yet (they
   come after the observations of the ticks it is taking in), so before a tick whose state
   carries its belief because a peer came into reach, a robot sends the states it holds
   with ``want_through = t - 1`` and waits for the medium's :class:`RxBatch` with ``through``
   covering it.
3. the medium routes each datagram on the comm graph of the tick it was sent, to the robots
   in the sender's component (hop counts filled in, ``rx_tick`` = that tick). It hands them
   over inside the robot's next :class:`ObsBatch` (step 1, heard before its observations) or
   :class:`DecideReq`, or in one :class:`RxBatch` on ``radio/<id>/rx`` once the oldest is
   :data:`RX_FLUSH_TICKS` ticks old, whichever comes first: in lockstep a datagram routed
   at tick ``t`` is always held by its receivers before any decision at a tick ``>= t``,
   and before any whole belief they send after ``t`` (step 2).
4. only when robots must decide: world → robot :class:`DecideReq` (in id order) with the
   datagrams routed to it since its last batch; the robot waits until it holds ``rx_seq``
   batches, decides with the engine's own decision code and answers :class:`Plan` on
   ``body/<id>/cmd``; the plan carries the robot's ``plan`` datagram (:class:`RadioPlan`)
   for the radio, which the medium routes to its component before the next robot is asked
   (one message per decision, not two). Then the world steps the engine.

In realtime mode the world ticks on the clock, asks due robots with ``TickObs.decide``, and
applies a plan when it arrives; a late robot stands still. There every tick is a ``flush``
tick and routed datagrams go out at once.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Annotated, ClassVar, Final

import numpy as np

from swarm.messages import (
    BODY,
    BOOL,
    CELL,
    CELLS,
    NAME,
    OPT_COORD,
    OPT_TICK,
    PEERS,
    ROBOT,
    SEQ,
    TEXT,
    TICK,
    Datagram,
    Int,
    Message,
    MessageError,
    MessageList,
    Str,
    register,
)

INDEX: Final = Int(-1, (1 << 31) - 1)
JSON: Final = Str(max_len=65536)
LABEL: Final = Str(max_len=1024, pattern=r"[^\x00-\x1f\x7f]*")
"""A decider's name on the wire: printable (it lands in tables and logs)."""
TX_BATCH_MAX: Final = 16
"""Most radio states a robot holds back before sending them as one :class:`TxBatch`, and
most observations the world holds back before sending them as one :class:`ObsBatch`."""
RX_FLUSH_TICKS: Final = 8
"""Lockstep: routed datagrams wait at most this many ticks for a robot's next decision."""


@register
@dataclass(frozen=True, eq=False)
class TickObs(Message):
    TAG: ClassVar[str] = "tick_obs"
    tick: Annotated[int, TICK]
    robot: Annotated[int, ROBOT]
    pose: Annotated[tuple[int, int], CELL]
    path_idx: Annotated[int, INDEX]
    cells: Annotated[np.ndarray, CELLS]  # (m, 2) newly seen by this robot's own lidar
    codes: Annotated[bytes, BODY]  # (m,) uint8 FREE=1 / OCCUPIED=2
    peers: Annotated[tuple[tuple[int, int], ...], PEERS]
    alive: Annotated[bytes, BODY]  # (n,) uint8
    arrived: Annotated[bool, BOOL]
    blocked: Annotated[bool, BOOL]
    decide: Annotated[bool, BOOL]  # realtime mode: decide now
    rx_seq: Annotated[int, SEQ]  # rx batches sent to this robot so far
    flush: Annotated[bool, BOOL] = True  # send the held radio states now (a decision, or the end, follows)


@register
@dataclass(frozen=True, eq=False)
class DecideReq(Message):
    TAG: ClassVar[str] = "decide"
    tick: Annotated[int, TICK]
    robot: Annotated[int, ROBOT]
    seq: Annotated[int, SEQ]
    rx_seq: Annotated[int, SEQ]
    goal_row: Annotated[int, OPT_COORD]  # a human's goal for the leader, -1 if none
    goal_col: Annotated[int, OPT_COORD]
    rx: Annotated[tuple[Datagram, ...], MessageList(Datagram)] = ()  # routed since the last RxBatch
    held: Annotated[int, TICK] = 0  # ticks in a row the motion guard has held the robot


@register
@dataclass(frozen=True, eq=False)
class ObsBatch(Message):
    """World → robot on ``body/<id>/obs`` in lockstep: the robot's observations of several
    ticks, oldest first (see step 1 above)."""

    TAG: ClassVar[str] = "obs_batch"
    robot: Annotated[int, ROBOT]
    obs: Annotated[tuple[TickObs, ...], MessageList(TickObs, max_len=TX_BATCH_MAX)]
    rx: Annotated[tuple[Datagram, ...], MessageList(Datagram)] = ()  # routed to it since its last batch, heard before obs


@register
@dataclass(frozen=True, eq=False)
class TxBatch(Message):
    """Robot → medium on ``radio/<id>/tx``: several datagrams (radio states of held ticks)."""

    TAG: ClassVar[str] = "tx_batch"
    robot: Annotated[int, ROBOT]
    datagrams: Annotated[tuple[Datagram, ...], MessageList(Datagram, max_len=TX_BATCH_MAX)]
    want_through: Annotated[int, OPT_TICK] = -1
    """Lockstep: the robot waits for every datagram routed to it up to this tick before it
    goes on (its whole belief, sent when a peer comes into reach, must hold them: step 2
    above); the medium answers with an :class:`RxBatch` whose ``through`` covers it. -1: no wait."""


@register
@dataclass(frozen=True, eq=False)
class Plan(Message):
    TAG: ClassVar[str] = "plan"
    tick: Annotated[int, TICK]
    robot: Annotated[int, ROBOT]
    seq: Annotated[int, SEQ]
    path: Annotated[np.ndarray, CELLS]  # starts at the robot's cell
    goal: Annotated[tuple[int, int], CELL]
    index: Annotated[int, INDEX]
    idle: Annotated[bool, BOOL]
    digest: Annotated[str, TEXT]  # knowledge digest the decision was made on
    radio: Annotated[tuple[Datagram, ...], MessageList(Datagram, max_len=1)] = ()
    """The robot's ``plan`` datagram for the radio (its :class:`RadioPlan`), or none: the
    medium routes it as if it had come on the robot's ``tx`` key."""
    decider: Annotated[str, LABEL] = ""
    """The ``name`` of the decider that made this plan (``policy:default:shield``,
    ``greedy-conn``…), or "" (the leader, which runs none): the world's metrics name the
    deciders the robots used, which a robot's ``--policy`` or a live swap can make differ
    from the run's config."""


@register
@dataclass(frozen=True, eq=False)
class RadioState(Message):
    TAG: ClassVar[str] = "radio_state"
    tick: Annotated[int, TICK]
    robot: Annotated[int, ROBOT]
    path: Annotated[np.ndarray, CELLS]  # remaining path, from the robot's cell
    cells: Annotated[np.ndarray, CELLS]
    codes: Annotated[bytes, BODY]
    full: Annotated[bytes, BODY]  # zlib belief raster, or b"" (see worldsim.memory)


@register
@dataclass(frozen=True, eq=False)
class RadioPlan(Message):
    TAG: ClassVar[str] = "radio_plan"
    tick: Annotated[int, TICK]
    robot: Annotated[int, ROBOT]
    path: Annotated[np.ndarray, CELLS]


@register
@dataclass(frozen=True, eq=False)
class WorldInfo(Message):
    """Reply of ``world/info``: what a robot needs to join (never the true map)."""

    TAG: ClassVar[str] = "world_info"
    run: Annotated[str, TEXT]
    mode: Annotated[str, NAME]
    episode: Annotated[str, JSON]  # EpisodeConfig as JSON
    seed: Annotated[int, SEQ]
    height: Annotated[int, SEQ]
    width: Annotated[int, SEQ]
    starts: Annotated[np.ndarray, CELLS]
    deciders: Annotated[str, JSON]  # JSON {robot id: spec}


def read_world_info(payload: bytes) -> tuple[WorldInfo | None, str]:
    """A ``world/info`` reply as ``(info, "")``, or ``(None, what is wrong)``: it must decode
    and pass :func:`world_info_problem` (the robot joining and the client commands read it so)."""
    from swarm.messages import MessageError, decode

    try:
        info = decode(payload, WorldInfo)
    except MessageError as exc:
        return None, str(exc)
    problem = world_info_problem(info)
    return (None, problem) if problem else (info, "")


def world_info_problem(info: WorldInfo) -> str | None:
    """What makes a well-formed :class:`WorldInfo` unusable, or None: its episode must be a
    valid EpisodeConfig, the map's sides within the map limits, ``starts`` one cell on the map
    per robot and ``deciders`` a table of robot id -> spec. (A robot that joined on a bad one
    died allocating the map or parsing the JSON; this is its check first.)"""
    import json

    from worldsim.config import EpisodeConfig, config_from_dict
    from worldsim.errors import InputError
    from worldsim.maps import MAX_SIDE, MIN_SIDE

    if info.mode not in ("lockstep", "realtime"):
        return f"mode {info.mode!r} is neither lockstep nor realtime"
    if not (MIN_SIDE <= info.height <= MAX_SIDE and MIN_SIDE <= info.width <= MAX_SIDE):
        return f"a {info.height}x{info.width} map: each side must be {MIN_SIDE}..{MAX_SIDE}"
    try:
        cfg = config_from_dict(EpisodeConfig, json.loads(info.episode), "its episode")
        cfg.validate()
        deciders = json.loads(info.deciders)
    except (ValueError, InputError) as exc:  # json's errors are ValueErrors
        return f"its episode or deciders do not parse ({str(exc).splitlines()[0][:200]})"
    if not isinstance(deciders, dict) or not all(
            isinstance(k, str) and k.isascii() and k.isdigit() and isinstance(v, str) for k, v in deciders.items()):
        return "its deciders are not a table of robot id -> spec"
    starts = np.asarray(info.starts)
    if starts.shape != (cfg.n_robots, 2):
        return f"{len(starts)} start cells for a team of {cfg.n_robots}"
    if not ((starts[:, 0] < info.height) & (starts[:, 1] < info.width)).all():
        return f"a start cell off the {info.height}x{info.width} map"
    return None


def wire_label(name: str) -> str:
    """``name`` as :data:`LABEL` accepts it: control characters become ``?``, and it is cut to
    the length limit (a policy file's stem is the user's to choose)."""
    return re.sub(r"[\x00-\x1f\x7f]", "?", name)[: LABEL.max_len]


def codes_bytes(codes: np.ndarray) -> bytes:
    return np.ascontiguousarray(codes, np.uint8).tobytes()


def codes_array(raw: bytes, m: int, where: str) -> np.ndarray:
    if len(raw) != m:
        raise MessageError(f"{where}: {len(raw)} codes for {m} cells")
    a = np.frombuffer(raw, np.uint8)
    if m and (a.min() < 1 or a.max() > 2):
        raise MessageError(f"{where}: cell codes must be 1 (free) or 2 (occupied)")
    return a


def alive_array(raw: bytes, n: int, where: str) -> np.ndarray:
    if len(raw) != n:
        raise MessageError(f"{where}: alive mask of {len(raw)} robots, expected {n}")
    a = np.frombuffer(raw, np.uint8)
    if (a > 1).any():
        raise MessageError(f"{where}: alive mask must be 0/1")
    return a.astype(bool)

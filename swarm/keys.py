"""Zenoh key expressions of one run: every key lives under ``swarm/<run>/``.

=====================  ==================  ===============================================
key (under prefix)     from → to           content
=====================  ==================  ===============================================
``body/<id>/obs``      world → robot       :mod:`swarm.protocol` ``TickObs``, ``ObsBatch``, ``DecideReq``
``body/<id>/cmd``      robot → world       :class:`swarm.protocol.Plan` (with its radio datagram)
``radio/<id>/tx``      robot → medium      :class:`swarm.messages.Datagram`, ``TxBatch``
``radio/<id>/rx``      medium → robot      :class:`swarm.messages.RxBatch`
``robot/<id>/alive``   liveliness token    (no payload)
``robot/<id>/status``  queryable           :class:`swarm.messages.RobotStatus`
``robot/<id>/policy``  queryable           :class:`swarm.messages.PolicySwap` → ``Ack``
``world/clock``        world → all         :class:`swarm.messages.Clock`
``world/metrics``      world → all         :class:`swarm.messages.Metrics`
``world/control``      human → world       :class:`swarm.messages.LeaderGoto` (a put, or a query the world answers with an ``Ack``)
``world/alive``        liveliness token    the world node is up
``world/info``         queryable           run description from the world node
=====================  ==================  ===============================================

Robot ids are non-negative ints; a run id is 1-64 letters, digits, ``-`` or ``_`` so that it
can never inject ``/``, ``*`` or ``$`` into a key expression. :meth:`Keys.parse` turns a
concrete key back into ``(kind, robot_id)`` (``robot_id`` is ``None`` for world keys).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Final

from worldsim.errors import InputError

ROOT: Final = "swarm"
MAX_ROBOT_ID: Final = 65535
_RUN_RE: Final = re.compile(r"[A-Za-z0-9_-]{1,64}")
_ID_RE: Final = re.compile(r"0|[1-9][0-9]{0,4}")

#: per-robot kinds: kind -> (group, leaf)
ROBOT_KINDS: Final[dict[str, tuple[str, str]]] = {
    "obs": ("body", "obs"),
    "cmd": ("body", "cmd"),
    "tx": ("radio", "tx"),
    "rx": ("radio", "rx"),
    "alive": ("robot", "alive"),
    "status": ("robot", "status"),
    "policy": ("robot", "policy"),
}
#: world kinds: kind -> leaf under ``world/``
WORLD_KINDS: Final[dict[str, str]] = {
    "clock": "clock",
    "metrics": "metrics",
    "control": "control",
    "world_alive": "alive",
    "info": "info",
}
_BY_PATH: Final = {v: k for k, v in ROBOT_KINDS.items()}
_WORLD_BY_LEAF: Final = {v: k for k, v in WORLD_KINDS.items()}


def validate_run(run: str) -> str:
    """Return ``run`` if it is a valid run id, else raise :class:`InputError`."""
    if not isinstance(run, str) or _RUN_RE.fullmatch(run) is None:
        raise InputError(
            f"bad run id {run!r}: use 1-64 letters, digits, '-' or '_' (e.g. --run demo-1)"
        )
    return run


def is_run_id(text: str) -> bool:
    """Whether ``text`` is a valid run id (a key's run part: no wildcard)."""
    return isinstance(text, str) and _RUN_RE.fullmatch(text) is not None


def other_runs_hint(run: str, runs: list[str]) -> str:
    """For a run no world node answers: the runs whose world nodes do (``runs``, from
    :func:`swarm.transport.world_runs`), as the rest of the error ('' when none does)."""
    runs = sorted(r for r in set(runs) if r != run)
    if not runs:
        return ""
    listed = ", ".join(repr(r) for r in runs[:8]) + (" ..." if len(runs) > 8 else "")
    return f"; this router has world nodes of run{'s' if len(runs) > 1 else ''} {listed}: check --run"


def validate_robot_id(robot: int) -> int:
    """Return ``robot`` if it is an int in ``[0, MAX_ROBOT_ID]``, else raise InputError."""
    if isinstance(robot, bool) or not isinstance(robot, int) or not 0 <= robot <= MAX_ROBOT_ID:
        raise InputError(f"bad robot id {robot!r}: use an int in [0, {MAX_ROBOT_ID}]")
    return robot


def id_ranges(ids) -> str:
    """Robot ids as runs: ``0-29, 31, 40-63`` (the ids of a team of 64 made a line of 250)."""
    runs: list[list[int]] = []
    for i in sorted(set(ids)):
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)


@dataclass(frozen=True)
class Keys:
    """Key expression builders for one run (``Keys("demo").tx(3)`` → ``swarm/demo/radio/3/tx``)."""

    run: str

    def __post_init__(self) -> None:
        validate_run(self.run)

    @property
    def prefix(self) -> str:
        """``swarm/<run>`` (no trailing slash)."""
        return f"{ROOT}/{self.run}"

    # -- per robot ------------------------------------------------------------------------
    def robot_key(self, kind: str, robot: int) -> str:
        """Concrete key of ``kind`` (one of :data:`ROBOT_KINDS`) for ``robot``."""
        try:
            group, leaf = ROBOT_KINDS[kind]
        except KeyError:
            raise InputError(
                f"unknown robot key kind {kind!r}: use one of {', '.join(ROBOT_KINDS)}"
            ) from None
        return f"{self.prefix}/{group}/{validate_robot_id(robot)}/{leaf}"

    def robot_wildcard(self, kind: str) -> str:
        """Key expression matching ``kind`` for every robot (``.../radio/*/tx``)."""
        if kind not in ROBOT_KINDS:
            raise InputError(
                f"unknown robot key kind {kind!r}: use one of {', '.join(ROBOT_KINDS)}"
            )
        group, leaf = ROBOT_KINDS[kind]
        return f"{self.prefix}/{group}/*/{leaf}"

    def obs(self, robot: int) -> str:
        return self.robot_key("obs", robot)

    def cmd(self, robot: int) -> str:
        return self.robot_key("cmd", robot)

    def tx(self, robot: int) -> str:
        return self.robot_key("tx", robot)

    def rx(self, robot: int) -> str:
        return self.robot_key("rx", robot)

    def alive(self, robot: int) -> str:
        return self.robot_key("alive", robot)

    def status(self, robot: int) -> str:
        return self.robot_key("status", robot)

    def policy(self, robot: int) -> str:
        return self.robot_key("policy", robot)

    # -- world ----------------------------------------------------------------------------
    @property
    def clock(self) -> str:
        return f"{self.prefix}/world/clock"

    @property
    def metrics(self) -> str:
        return f"{self.prefix}/world/metrics"

    @property
    def control(self) -> str:
        return f"{self.prefix}/world/control"

    @property
    def world_alive(self) -> str:
        """Liveliness token of the world node."""
        return f"{self.prefix}/world/alive"

    @property
    def info(self) -> str:
        """Queryable of the world node (run description)."""
        return f"{self.prefix}/world/info"

    @property
    def everything(self) -> str:
        """``swarm/<run>/**``."""
        return f"{self.prefix}/**"

    # -- parsing --------------------------------------------------------------------------
    def parse(self, key: str) -> tuple[str, int | None]:
        """``(kind, robot_id)`` of a concrete key of this run; world keys give ``robot_id=None``.

        Raises :class:`InputError` for a key of another run or of no known kind.
        """
        run, kind, robot = parse_key(key)
        if run != self.run:
            raise InputError(f"key {key!r} belongs to run {run!r}, not {self.run!r}")
        return kind, robot


def parse_key(key: str) -> tuple[str, str, int | None]:
    """``(run, kind, robot_id)`` of any concrete swarm key; :class:`InputError` otherwise."""
    if not isinstance(key, str):
        raise InputError(f"bad key {key!r}: expected a str such as 'swarm/<run>/radio/0/tx'")
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != ROOT or _RUN_RE.fullmatch(parts[1]) is None:
        raise InputError(f"bad key {key!r}: expected 'swarm/<run>/...'")
    run = parts[1]
    if len(parts) == 4 and parts[2] == "world" and parts[3] in _WORLD_BY_LEAF:
        return run, _WORLD_BY_LEAF[parts[3]], None
    if len(parts) == 5 and _ID_RE.fullmatch(parts[3]) is not None:
        kind = _BY_PATH.get((parts[2], parts[4]))
        robot = int(parts[3])
        if kind is not None and robot <= MAX_ROBOT_ID:
            return run, kind, robot
    raise InputError(f"bad key {key!r}: not a known swarm key (see swarm.keys)")

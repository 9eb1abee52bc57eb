"""Frozen configuration dataclasses, one per component. Only entry points parse them.

Units: cells for lengths, ticks for time. A robot moves one cell (8-connected) per tick.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any, Literal

from worldsim.errors import InputError

MAX_TICKS = 1_000_000
"""The largest tick cap (and wait) a config may ask for: 17 minutes at 1000 ticks a second."""
MAX_SENSOR_RANGE = 500.0
"""The largest lidar range in cells (its ray table grows with the range)."""


@dataclass(frozen=True)
class SensorConfig:
    range: float = 10.0
    """Lidar range in cells (a cell is seen if its ray reaches it within this distance)."""
    n_rays: int = 360
    """Number of evenly spaced rays over 360 degrees."""
    rays: Literal["sampled", "exact"] = "sampled"
    """How a ray's cells are found (:mod:`worldsim.sensing`): 'sampled' every 0.25 cells
    along it (what every stored benchmark ran; it sees about 1 % of its cells past a wall's
    corner), or 'exact': every cell whose inside the ray crosses, so no wall corner lets it
    through."""

    def validate(self) -> None:
        if self.rays not in ("sampled", "exact"):
            raise InputError(f"sensor rays model {self.rays!r}: use 'sampled' or 'exact' (e.g. --lidar exact)")
        if not 0 < self.range <= MAX_SENSOR_RANGE:
            raise InputError(
                f"sensor range must be in (0, {MAX_SENSOR_RANGE}] cells, got {self.range}; pass e.g. --sensor-range 10"
            )
        if not 8 <= self.n_rays <= 100_000:
            raise InputError(f"sensor rays must be in [8, 100000], got {self.n_rays}")

    @property
    def area(self) -> float:
        """Sensor coverage area pi * r^2 in cells, the normaliser of explored-area features."""
        import math

        return math.pi * self.range * self.range


@dataclass(frozen=True)
class CommConfig:
    rho: float = 25.0
    """Communication range in cells: an edge exists iff two robots are within rho."""
    model: Literal["disk", "los"] = "disk"
    """'disk': distance only; 'los': also needs line of sight (walls block)."""
    los: Literal["sampled", "exact"] = "sampled"
    """How 'los' tells a wall between two robots (:func:`worldsim.comm.line_of_sight`): the segment
    sampled every 0.25 cells (what the stored runs used; it can slip past a wall cell's corner), or
    'exact': every cell it crosses."""

    def validate(self) -> None:
        if not 0 < self.rho < float("inf"):
            raise InputError(f"comm range rho must be finite and > 0, got {self.rho}; pass e.g. --rho 25")
        if self.model not in ("disk", "los"):
            raise InputError(f"comm model must be 'disk' or 'los', got {self.model!r}")
        if self.los not in ("sampled", "exact"):
            raise InputError(f"line of sight {self.los!r}: use 'sampled' or 'exact' (e.g. --los exact)")


@dataclass(frozen=True)
class GoalConfig:
    k_max: int = 32
    """Upper bound on the number of candidate goals (frontier + regular) per decision."""
    n_regular: int = 12
    """Regular goals sampled per decision (uniform over known-free cells)."""
    regular_spacing: float = 4.0
    """Minimum distance in cells between two regular goals."""
    min_frontier_size: int = 3
    """Frontier clusters with fewer cells are dropped."""
    frontier_goal: Literal["centroid", "in_view"] = "in_view"
    """Where a frontier cluster's goal goes. ``"centroid"``: the reachable cell nearest the
    cluster's centroid (the rule before 2026-12-18: the checkpoints here were trained on it,
    and the reports older than that used it). It can stall: the centroid of a ring of
    frontier around a disk the lidar has seen is the disk's centre, farther than the lidar
    reaches from every frontier cell, so a robot that goes there sees nothing new
    (``swarm sim --map std --seed 3 --decider nearest`` with it explores 59.6 % and stops).
    ``"in_view"`` (the default): a goal farther than the lidar's range from every cell of its
    cluster moves to the reachable cell touching the cluster that is nearest the centroid
    (``bench/bench_frontier_goals.py`` compares the two)."""

    def validate(self) -> None:
        if not 1 <= self.k_max <= 4096:
            raise InputError(f"k_max must be in [1, 4096], got {self.k_max}")
        if self.n_regular < 0 or self.n_regular > self.k_max:
            raise InputError(f"n_regular must be in [0, k_max={self.k_max}], got {self.n_regular}")
        if not 0 <= self.regular_spacing <= 10_000:
            raise InputError(f"regular_spacing must be in [0, 10000] cells, got {self.regular_spacing}")
        if self.min_frontier_size < 1:
            raise InputError(f"min_frontier_size must be >= 1, got {self.min_frontier_size}")
        if self.frontier_goal not in ("centroid", "in_view"):
            raise InputError(f"frontier_goal must be 'centroid' or 'in_view', got {self.frontier_goal!r}")


@dataclass(frozen=True)
class EpisodeConfig:
    n_robots: int = 5
    """Team size; robot 0 is the leader."""
    max_ticks: int = 3000
    """Tick cap: the episode is truncated here."""
    coverage_done: float = 0.99
    """The episode ends once this share of the reachable free cells is explored."""
    pacing: Literal["off", "leader", "all"] = "all"
    """Motion guard: 'leader' = the leader waits rather than break the comm graph (or while
    the team is split); 'all' = any robot waits rather than break it; 'off' = nobody waits."""
    held_replan: int = 6
    """A follower held by the 'all' guard this many ticks in a row decides again."""
    leader_split_wait: Literal["held", "split"] = "split"
    """How long the paced leader of a split team waits for the others to come back before it
    moves on. ``"split"`` (the default since 2026-12-18): for the first 60 ticks of the split;
    then it goes on until the team is whole again. ``"held"`` (the rule before): while the
    guard has held it fewer than 60 ticks in a row. But a leader held that long re-decides,
    finds no goal a split team can follow and stands idle, which ends the run of held ticks,
    so it could wait at its cell for the rest of the episode while followers that meet at its
    plan's end wait for it there (``reports/bench_ab_leader_split_wait*.md``)."""
    held_replan_every: int = 1
    """... and again every this many ticks while it stays held (1 = every tick: on a maze a
    held team makes most of an episode's decisions this way). 6 halves the decisions on mazes
    and made greedy-conn faster there, but split a test-map team that 1 did not and made the
    default policy slower on offices (``reports/bench_ab_held_replan_every*.md``)."""
    idle_wait: int = 3
    """Ticks a robot with no candidate goal waits before deciding again."""
    held_parked: int = 6
    """A follower the motion guard has held this many ticks in a row (it re-decides then,
    see ``held_replan``) prefers the candidates whose way keeps the team with every other
    robot parked where it is; if there is none, it checks the others' plans as with 0 (to
    stay put would reset its held count, and the deadlock rule would never fire: a stall).
    The guard lets moves through one by one, so plans that are safe only if their robots
    move together can hold each other until the deadlock rule splits the team (a stretched
    chain whose links each want to move away from the next). 0 = never: the on-the-way
    check always trusts the others' plans (the rule before 2026-12-18)."""
    stall_wait: int = 60
    """Under ``pacing = "all"``: when the team map has not grown for this many ticks, the team
    is stalled (a livelock: held robots wait on each other while the others move about in
    known space, so the deadlock rule, which needs every robot that wants to move to be held,
    never fires), and the first in line of the robots the guard has held this many ticks in
    a row moves anyway, as in a deadlock; the leader, whose held count ends each time it
    re-decides and stays (its team cannot follow it), goes once it has stood still this many
    ticks and the guard has held it a whole round (LEADER_REPLAN ticks), as under "leader"
    below. 0 = never (the rule before 2026-12-18: on the
    paper's 10 mazes 7 greedy-conn teams and 8 of the default policy's hit the tick cap). Its
    first version (6c10ecf..53e21b7) waited until every held robot had been held this long,
    which a follower held a few ticks at a time kept off. Under ``pacing = "leader"`` (since
    2026-12-24): when the team map and the leader have both stood still this many ticks, a
    leader the guard has held a whole round (LEADER_REPLAN ticks) goes on along its plan,
    unpaced until it commits another or the team splits."""
    reconnect: Literal["straight", "walk"] = "walk"
    """How the expert (the imitation teacher, and the shield's last resort for a robot that
    cannot keep the team) measures the movement that would reconnect a candidate with the
    leader's predicted component. ``"straight"``: the straight-line gap from the candidate,
    distance less ``comm.rho`` (the paper's rule). It counts neither the way to the candidate
    (a robot may take a goal 250 ticks' walk round a maze because it ends 4 cells too far
    from the team) nor walls (a candidate across a maze wall from the team looks nearly
    connected). ``"walk"``: the ticks to the candidate plus the gap from there along a walk
    through the robot's belief (free or unknown cells) to each robot of that component, on a
    rendezvous (see ``DecisionContext.rendezvous``). The default since 2026-12-18 (before,
    ``"straight"``): side by side it gave shorter episodes on the test maps, the mazes and
    the offices (``reports/bench_ab_reconnect*.md``). The policies' input feature stays the
    straight-line gap either way."""
    sensor: SensorConfig = field(default_factory=SensorConfig)
    comm: CommConfig = field(default_factory=CommConfig)
    goals: GoalConfig = field(default_factory=GoalConfig)

    def validate(self) -> None:
        if not 1 <= self.n_robots <= 64:
            raise InputError(
                f"robot count must be in [1, 64], got {self.n_robots}; pass e.g. --robots 5"
            )
        if not 1 <= self.max_ticks <= MAX_TICKS:
            raise InputError(f"max_ticks must be in [1, {MAX_TICKS}], got {self.max_ticks}; pass e.g. --max-ticks 3000")
        if not 0 < self.coverage_done <= 1:
            raise InputError(f"coverage_done must be in (0, 1], got {self.coverage_done}")
        if self.pacing not in ("off", "leader", "all"):
            raise InputError(f"pacing must be 'off', 'leader' or 'all', got {self.pacing!r}")
        if self.leader_split_wait not in ("held", "split"):
            raise InputError(f"leader_split_wait must be 'held' or 'split', got {self.leader_split_wait!r}")
        if not 1 <= self.held_replan <= MAX_TICKS:
            raise InputError(f"held_replan must be in [1, {MAX_TICKS}], got {self.held_replan}")
        if not 1 <= self.held_replan_every <= MAX_TICKS:
            raise InputError(f"held_replan_every must be in [1, {MAX_TICKS}], got {self.held_replan_every}")
        if not 1 <= self.idle_wait <= MAX_TICKS:
            raise InputError(f"idle_wait must be in [1, {MAX_TICKS}], got {self.idle_wait}")
        if not 0 <= self.held_parked <= MAX_TICKS:
            raise InputError(f"held_parked must be in [0, {MAX_TICKS}] (0 = never), got {self.held_parked}")
        if not 0 <= self.stall_wait <= MAX_TICKS:
            raise InputError(f"stall_wait must be in [0, {MAX_TICKS}] (0 = never), got {self.stall_wait}")
        if self.reconnect not in ("straight", "walk"):
            raise InputError(f"reconnect must be 'straight' or 'walk', got {self.reconnect!r}")
        self.sensor.validate()
        self.comm.validate()
        self.goals.validate()


EPISODE_ADDED = {"sensor": {"rays": "sampled"}, "comm": {"los": "sampled"}}
"""EpisodeConfig fields added after runs and eval files were first recorded, with the value every
run had before them (the sampled lidar and line of sight): a record without one ran that value."""


def config_from_dict(cls: type, data: dict[str, Any], where: str = "config") -> Any:
    """Build a (nested) config dataclass from a dict, rejecting unknown keys with one line."""
    if not isinstance(data, dict):
        raise InputError(f"{where} must be a table, got {type(data).__name__}")
    known = {f.name: f for f in fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in known:
            raise InputError(f"unknown key {key!r} in {where}; known keys: {', '.join(sorted(known))}")
        default = getattr(cls(), key)
        if hasattr(default, "__dataclass_fields__"):
            kwargs[key] = config_from_dict(type(default), value, f"{where}.{key}")
        else:
            expect = type(default)
            if expect is float and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            if not isinstance(value, expect) or (expect is int and isinstance(value, bool)):
                raise InputError(
                    f"{where}.{key} must be {expect.__name__}, got {type(value).__name__} {value!r}"
                )
            kwargs[key] = value
    return replace(cls(), **kwargs)

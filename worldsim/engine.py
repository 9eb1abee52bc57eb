"""The episode engine: a pure, deterministic step over numpy state.

One tick, in named phases (:func:`step`):

1. ``_move``   each living robot advances one cell along its path; the leader may wait
               (pacing); a robot whose next cell turns out to be a wall, or a diagonal
               step past a wall's corner, stays (blocked).
2. ``_sense``  robots that moved scan; their beliefs and the team map are updated.
3. ``_comm``   the comm graph of the new tick (disk or line of sight), its components.
4. ``_share``  robots in one component merge beliefs and learn each other's pose and path.
5. ``_events`` arrivals and blocked robots become due to decide; metrics are updated.

Decisions happen between ticks: due robots decide in id order with :func:`decide` on their
own :func:`knowledge`, each :func:`commit` telling its component, so a later robot sees an
earlier robot's choice. The in-process runner and the distributed world node both drive
these functions, so their trajectories are the same.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from worldsim.comm import adjacency, components, is_connected
from worldsim.config import EpisodeConfig
from worldsim.decision import ALONG_HORIZON, LEADER_REPLAN, Decision, Knowledge
from worldsim.errors import InputError
from worldsim.goals import frontier_mask
from worldsim.grid import FREE, distance_field
from worldsim.prediction import TeamView
from worldsim.sensing import ray_table, scan_into

PACING_MAX_WAIT = 60
DEADLOCK_RULE = f"every robot that wanted to move had been held {PACING_MAX_WAIT} ticks (the motion guard's deadlock rule)"
"""Why the guard let a move split the team: said by the world's split event and `swarm sim`."""
"""With the team already split, the paced leader waits at most this many ticks in a row for
the others to come back, then moves on; under ``"all"``, a team none of whose robots has
moved for this many ticks is deadlocked, and the first in line moves anyway."""
SQRT2 = float(np.sqrt(2.0))


@dataclass
class WorldState:
    """Everything that changes during an episode. ``copy()`` is independent of the original."""

    tick: int
    pos: np.ndarray  # (n, 2) int32 cells
    paths: list[np.ndarray]  # n arrays (L_i, 2) int32, the committed paths
    path_idx: np.ndarray  # (n,) int32 index of each robot's cell in its path
    goals: np.ndarray  # (n, 2) int32 current goal cells
    beliefs: np.ndarray  # (n, H, W) uint8 per-robot belief maps
    team: np.ndarray  # (H, W) uint8 team map union M^t
    heard_tick: np.ndarray  # (n, n) int32 when robot i last heard robot j
    heard_path: list[list[np.ndarray]]  # [i][j] j's remaining path as i last heard it
    alive: np.ndarray  # (n,) bool
    due: np.ndarray  # (n,) bool robots that must decide before the next tick
    blocked: np.ndarray  # (n,) bool robots whose path was blocked this tick
    idle: np.ndarray  # (n,) bool robots whose last decision found nothing to do
    comp: np.ndarray  # (n,) int32 component label on the current tick, -1 dead
    connected: bool
    held: np.ndarray  # (n,) int32 ticks each robot has been held in a row by the guard
    travelled: np.ndarray  # (n,) float64 distance moved, cells
    n_decisions: int
    n_disconnections: int
    connected_ticks: int
    coverage: np.ndarray  # (max_ticks + 1,) float32 coverage after each tick
    external_goal: tuple[int, int] | None = None
    done: bool = False
    done_reason: str = ""
    new_cells: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), np.int32))
    """(m, 4) rows (robot, row, col, code): cells new to each robot's own scan this tick."""
    forced: tuple[int, ...] = ()
    """Robots the guard's deadlock or stall rule let move on the last tick although the move
    splits the team (see :func:`_guard`)."""
    forced_rule: str = ""
    """Which rule let ``forced`` go: ``"deadlock"`` or ``"stall"`` (see :func:`forced_why`)."""
    forced_stood: bool = False
    """The stall rule let the leader go for having stood ``stall_wait`` ticks, not for its held
    count (which its re-decisions end): so :func:`forced_why` says "stood"."""
    n_forced: int = 0
    """How many such moves in the episode: the splits pacing 'all' lets happen."""
    n_stall_forced: int = 0
    """How many of them the stall rule let go (the others: the deadlock rule)."""
    split_ticks: int = 0
    """Ticks in a row the comm graph has been split (0 while it is connected)."""
    leader_still: int = 0
    """Ticks in a row the leader has not moved (the stall rule under ``pacing = "leader"``)."""
    released: int = -1
    """The leader once the stall rule under ``pacing = "leader"`` has let it go: unpaced along
    its plan until it commits another or the team splits (-1: none)."""

    def copy(self) -> WorldState:
        return replace(
            self,
            pos=self.pos.copy(),
            paths=list(self.paths),
            path_idx=self.path_idx.copy(),
            goals=self.goals.copy(),
            beliefs=self.beliefs.copy(),
            team=self.team.copy(),
            heard_tick=self.heard_tick.copy(),
            heard_path=[list(r) for r in self.heard_path],
            alive=self.alive.copy(),
            due=self.due.copy(),
            blocked=self.blocked.copy(),
            idle=self.idle.copy(),
            comp=self.comp.copy(),
            held=self.held.copy(),
            travelled=self.travelled.copy(),
            coverage=self.coverage.copy(),
            new_cells=self.new_cells.copy(),
        )


@dataclass(frozen=True)
class World:
    """What does not change during an episode: the true map and the configuration."""

    occupied: np.ndarray  # (H, W) bool ground truth
    reachable: np.ndarray  # (H, W) bool explorable free cells (reachable from the start)
    cfg: EpisodeConfig
    leader: int = 0

    @property
    def n_reachable(self) -> int:
        return int(self.reachable.sum())


def make_world(grid, cfg: EpisodeConfig) -> World:
    """A :class:`World` from a ``worldsim.maps.GridMap``-like object (``occupied``, ``reachable``)."""
    cfg.validate()
    occ = np.ascontiguousarray(grid.occupied, dtype=bool)
    reach = grid.reachable() if callable(grid.reachable) else grid.reachable
    return World(occ, np.asarray(reach, dtype=bool), cfg)


def reset(world: World, start_cells: np.ndarray) -> WorldState:
    """Tick 0: robots at ``start_cells`` ((n, 2) (row, col) free cells), first scan and share,
    everyone due. Other cells are a one-line InputError (a cell off the map, or -1 numpy
    reads from the far edge, put a robot inside no map; one on a wall stood in it)."""
    cfg = world.cfg
    n = cfg.n_robots
    h, w = world.occupied.shape
    cells = np.asarray(start_cells)
    if cells.shape != (n, 2) or not np.issubdtype(cells.dtype, np.integer):
        raise InputError(f"start_cells must be {n} integer (row, col) cells, shape ({n}, 2), one per robot; "
                         f"got {cells.dtype} of shape {cells.shape}")
    off = ~((cells >= 0) & (cells < (h, w))).all(axis=1)
    wall = np.zeros(n, bool)
    wall[~off] = world.occupied[cells[~off, 0], cells[~off, 1]]
    if off.any() or wall.any():
        i = int(np.argmax(off | wall))
        raise InputError(f"robot {i}'s start cell {tuple(int(v) for v in cells[i])} is "
                         + (f"off the {h}x{w} map" if off[i] else "a wall") + "; start every robot on a free cell")
    pos = cells.astype(np.int32).copy()
    paths = [pos[i : i + 1].copy() for i in range(n)]
    st = WorldState(
        tick=0,
        pos=pos,
        paths=paths,
        path_idx=np.zeros(n, np.int32),
        goals=pos.copy(),
        beliefs=np.zeros((n, h, w), np.uint8),
        team=np.zeros((h, w), np.uint8),
        heard_tick=np.zeros((n, n), np.int32),
        heard_path=[[paths[j] for j in range(n)] for _ in range(n)],
        alive=np.ones(n, bool),
        due=np.ones(n, bool),
        blocked=np.zeros(n, bool),
        idle=np.zeros(n, bool),
        comp=np.zeros(n, np.int32),
        connected=True,
        held=np.zeros(n, np.int32),
        travelled=np.zeros(n),
        n_decisions=0,
        n_disconnections=0,
        connected_ticks=0,
        coverage=np.zeros(cfg.max_ticks + 1, np.float32),
    )
    st.new_cells = scan_into(world.occupied, st.beliefs, st.team, st.pos, ray_table(cfg.sensor))
    _comm(st, world)
    _share(st)
    st.coverage[0] = coverage(st, world)
    return st


# --- phases ---------------------------------------------------------------------------


def _next_cells(st: WorldState) -> np.ndarray:
    nxt = st.pos.copy()
    for i in range(len(st.pos)):
        k = st.path_idx[i]
        if st.alive[i] and k + 1 < len(st.paths[i]):
            nxt[i] = st.paths[i][k + 1]
    return nxt


def _move(st: WorldState, world: World) -> np.ndarray:
    """Advance robots one cell; returns (n,) bool who moved."""
    nxt = _next_cells(st)
    # a robot still due to decide (realtime: its answer is late) stands still; in lockstep
    # every due robot has decided before the tick, so this never holds anyone there
    nxt[st.due] = st.pos[st.due]
    # a diagonal step needs both of its orthogonal neighbours free (grid's motion rule). Paths
    # planned through unknown cells (the leader's way to a human's goal; a robot process's
    # plan) can run between the two wall cells of a diagonal wall, which checking only the
    # cell stepped on let the robot pass: such a step is blocked as one onto a wall is
    occ = world.occupied
    diag = (nxt[:, 0] != st.pos[:, 0]) & (nxt[:, 1] != st.pos[:, 1])
    corner = diag & (occ[st.pos[:, 0], nxt[:, 1]] | occ[nxt[:, 0], st.pos[:, 1]])
    wall = occ[nxt[:, 0], nxt[:, 1]] | corner
    st.blocked = wall & st.alive
    nxt[wall] = st.pos[wall]
    st.forced, st.forced_rule, st.forced_stood = (), "", False
    held = _guard(st, world, nxt)
    st.n_forced += len(st.forced)
    st.n_stall_forced += len(st.forced) if st.forced_rule == "stall" else 0
    nxt[held] = st.pos[held]
    # ticks in a row the guard has held a robot; a robot that stands because its answer is
    # late (realtime) keeps its count: were it reset, a team whose robots keep re-deciding
    # goals the guard holds (every held_replan ticks) would never reach PACING_MAX_WAIT and
    # the deadlock rule would never fire. In lockstep no robot is due here: nothing changes
    st.held = np.where(held, st.held + 1, np.where(st.due & st.alive, st.held, 0)).astype(np.int32)
    moved = (nxt != st.pos).any(axis=1)
    # a robot advances along its path unless held or blocked; a repeated cell is a wait
    remaining = np.array([st.path_idx[i] + 1 < len(st.paths[i]) for i in range(len(nxt))])
    advance = remaining & st.alive & ~held & ~wall & ~st.due
    for i in np.nonzero(moved)[0]:
        d = np.abs(nxt[i] - st.pos[i]).sum()
        st.travelled[i] += 1.0 if d == 1 else SQRT2
    st.path_idx[advance] += 1
    st.pos = nxt
    st.leader_still = 0 if moved[world.leader] else st.leader_still + 1
    return moved


def _connected(world: World, pos: np.ndarray, alive: np.ndarray) -> bool:
    return bool(is_connected(adjacency(pos, world.cfg.comm, world.occupied, alive), alive))


def _guard(st: WorldState, world: World, nxt: np.ndarray) -> np.ndarray:
    """(n,) bool robots that wait this tick rather than break the comm graph (pacing).

    Sets ``st.forced`` to the robot the deadlock rule lets go, if any.

    A paced robot splits a connected team only in a deadlock (below): the leader waits as
    long as it has to (and re-decides every LEADER_REPLAN ticks held, see :func:`_events`).
    Under ``"leader"`` the leader steps only where the followers' committed plans keep the team connected with
    it parked on its next cell (:func:`_parked_safe`), so followers that plan against a
    parked leader (the shield) never split the team either. Under ``"all"`` moves are let
    through one by one while the graph holds, leader first, then robots by id, in passes
    until no more can go; in a deadlock (no robot moved for PACING_MAX_WAIT ticks) the first
    in line goes anyway, and in a stall (the team map has not grown in ``stall_wait`` ticks)
    the first in line of those held as long. A split team: the leader waits up to PACING_MAX_WAIT ticks for the
    others to come back, counted from the split (``leader_split_wait = "split"``, the default) or
    by its own held ticks (``"held"``), then goes on."""
    mode = world.cfg.pacing
    n = len(nxt)
    held = np.zeros(n, bool)
    lead = world.leader
    moving = (nxt != st.pos).any(axis=1)
    if mode == "off" or not moving.any():
        return held
    if not st.connected:
        st.released = -1
        waited = st.held[lead] if world.cfg.leader_split_wait == "held" else st.split_ticks
        held[lead] = bool(moving[lead]) and waited < PACING_MAX_WAIT
        return held
    if mode == "leader":
        if not moving[lead] or _parked_safe(st, world, nxt):
            return held
        if st.released == lead or _leader_stalled(st, world):
            # nothing makes the followers come along under 'leader' (they are never held): a
            # leader that keeps re-deciding the same goal would wait until the tick cap. Let go,
            # it walks its plan unpaced (stopped at its next step, it would wait a round again);
            # a step of it that splits the team is the rule's move
            st.released = lead
            stay = nxt.copy()
            stay[lead] = st.pos[lead]
            if not _connected(world, nxt, st.alive) and _connected(world, stay, st.alive):
                st.forced, st.forced_rule = (lead,), "stall"
            return held
        held[lead] = True
        return held
    if _connected(world, nxt, st.alive):
        return held
    trial = st.pos.copy()
    waiting = [i for i in [lead] + [j for j in range(n) if j != lead] if moving[i]]
    while waiting:  # passes until none more can go: a move let through may unblock another
        left = []
        for i in waiting:
            t2 = trial.copy()
            t2[i] = nxt[i]
            if _connected(world, t2, st.alive):
                trial = t2
            else:
                left.append(i)
        if len(left) == len(waiting):
            break
        waiting = left
    go, rule = -1, ""
    if waiting and _deadlocked(st, waiting, moving):
        # no robot has moved for PACING_MAX_WAIT ticks (deciders that keep choosing goals the
        # team cannot reach together; the shield does not): the first in line, the leader if
        # it wants to move, goes anyway
        go, rule = int(waiting[0]), "deadlock"
    elif waiting and (go := _stalled(st, world, waiting)) >= 0:
        rule = "stall"
    if rule:
        st.forced = (go,)
        st.forced_rule = rule
        st.forced_stood = rule == "stall" and go == lead and st.held[lead] < world.cfg.stall_wait
        waiting = [i for i in waiting if i != go]
    held[waiting] = True
    return held


def _deadlocked(st: WorldState, waiting: list[int], moving: np.ndarray) -> bool:
    """Every robot that wants to move is held and has been for PACING_MAX_WAIT ticks."""
    return len(waiting) == int(moving.sum()) and int(st.held[waiting].min()) >= PACING_MAX_WAIT


def _map_still(st: WorldState, wait: int) -> bool:
    """The stall rule is on (``wait`` > 0) and the team map has not grown in ``wait`` ticks."""
    t = min(st.tick, len(st.coverage) - 1)
    return 0 < wait <= t and st.coverage[t] <= st.coverage[t - wait]


def _stalled(st: WorldState, world: World, waiting: list[int]) -> int:
    """The robot the stall rule lets go, or -1: when the team map has not grown in
    ``stall_wait`` ticks, the first in line of the held robots that have been held as long,
    or the leader once :func:`_leader_stalled` (see :class:`~worldsim.config.EpisodeConfig`)."""
    wait = world.cfg.stall_wait
    if not _map_still(st, wait):
        return -1
    lead = world.leader
    # the leader's held count never reaches wait while its team cannot follow it: held a round,
    # it re-decides, finds no goal the team can follow and stays (which ends the count), so it
    # is let go as under 'leader', once it has stood still as long as the map (_leader_stalled)
    return next((int(i) for i in waiting if st.held[i] >= wait or (i == lead and _leader_stalled(st, world))), -1)


def _leader_stalled(st: WorldState, world: World) -> bool:
    """The stall rule's test for the leader (either pacing): the team map has not grown in
    ``stall_wait`` ticks, the leader has stood as long, and the guard has held it a whole
    round, so that it would re-decide now (LEADER_REPLAN ticks). Its held count alone would not do: a held leader
    re-decides, finds no goal the team can follow, stays a few ticks (which ends the count),
    takes the same goal again and is held again, until the tick cap."""
    wait = world.cfg.stall_wait
    lead = world.leader
    return _map_still(st, wait) and st.leader_still >= wait and st.held[lead] + 1 >= LEADER_REPLAN


def forced_why(st: WorldState, world: World) -> str:
    """Why the guard let ``st.forced`` go on the last tick (empty if it let none go)."""
    if not st.forced:
        return ""
    if st.forced_rule != "stall":
        return DEADLOCK_RULE
    return stall_rule(world.cfg.stall_wait, world.cfg.pacing, "leader" if st.forced_stood else "follower")


def stall_rule(wait: int, pacing: str = "all", who: str = "follower") -> str:
    """Why the stall rule lets a robot go, as the world's split event and `swarm sim` say it:
    a held follower had been held ``wait`` ticks; the leader (under ``"all"`` too: its held count
    ends each time it re-decides) had stood that long; ``who="any"`` for a count of either."""
    how = ("stood" if pacing == "leader" or who == "leader" else
           "been held" if who == "follower" else "been held (the leader: stood)")
    return f"it had {how} {wait} ticks while the team map did not grow (the motion guard's stall rule)"


def _parked_safe(st: WorldState, world: World, nxt: np.ndarray) -> bool:
    """Whether the team stays connected with the leader parked on ``nxt[leader]`` while the
    followers go on along their committed plans and wait at their ends (up to ALONG_HORIZON
    ticks ahead), starting with everyone on ``nxt``."""
    n = len(nxt)
    lead = world.leader
    rest = [0]
    for i in range(n):
        if i != lead and st.alive[i]:
            rest.append(len(st.paths[i]) - 1 - int(st.path_idx[i]))
    horizon = min(max(rest), ALONG_HORIZON)
    traj = np.repeat(nxt[None].astype(np.float64), horizon + 1, axis=0)
    for i in range(n):
        if i == lead or not st.alive[i]:
            continue
        stepped = int((nxt[i] != st.pos[i]).any())
        path = st.paths[i]
        idx = np.minimum(int(st.path_idx[i]) + stepped + np.arange(horizon + 1), len(path) - 1)
        traj[1:, i] = path[idx[1:]]
    occ = world.occupied if world.cfg.comm.model == "los" else None
    adj = adjacency(traj, world.cfg.comm, occ, st.alive)
    return bool(np.all(is_connected(adj, st.alive)))


def _sense(st: WorldState, world: World, moved: np.ndarray) -> None:
    who = np.nonzero(moved & st.alive)[0]
    st.new_cells = scan_into(world.occupied, st.beliefs, st.team, st.pos, ray_table(world.cfg.sensor), who)


def _comm(st: WorldState, world: World) -> None:
    adj = adjacency(st.pos, world.cfg.comm, world.occupied, st.alive)
    st.comp = components(adj, st.alive)
    st.connected = bool(is_connected(adj, st.alive))


def _share(st: WorldState) -> None:
    """Robots of one component merge beliefs and hear each other's pose and path."""
    for label in np.unique(st.comp[st.comp >= 0]):
        members = np.nonzero(st.comp == label)[0]
        if len(members) > 1:
            merged = np.maximum.reduce(st.beliefs[members], axis=0)
            st.beliefs[members] = merged
        for i in members:
            for j in members:
                st.heard_tick[i, j] = st.tick
                st.heard_path[i][j] = st.paths[j][st.path_idx[j] :]


def _events(st: WorldState, world: World) -> None:
    arrived = np.array([st.path_idx[i] >= len(st.paths[i]) - 1 for i in range(len(st.pos))])
    lead = world.leader
    # done with the human's goal once there (or once it proved unreachable). Not while the
    # leader is still due (realtime: its answer is late): its path and idle flag are then those
    # of its last plan, made before the goal came, and a goal given as that plan's idle wait
    # ended was dropped before the leader had planned for it (the world said it stopped there)
    if st.external_goal is not None and arrived[lead] and not st.due[lead] and (
        tuple(int(v) for v in st.pos[lead]) == st.external_goal or st.idle[lead]
    ):
        st.external_goal = None
    first, every = world.cfg.held_replan, world.cfg.held_replan_every
    stuck = (st.held >= first) & ((st.held - first) % every == 0)
    # the leader re-decides when held LEADER_REPLAN ticks in a row, and every as many after
    stuck[lead] = st.held[lead] > 0 and st.held[lead] % LEADER_REPLAN == 0
    st.due = (st.due | arrived | st.blocked | stuck) & st.alive  # due until it commits
    if st.connected:
        st.connected_ticks += 1
    st.coverage[min(st.tick, len(st.coverage) - 1)] = coverage(st, world)


def coverage(st: WorldState, world: World) -> float:
    """Share of the reachable free cells that the team map knows."""
    return float(np.count_nonzero((st.team == FREE) & world.reachable)) / max(1, world.n_reachable)


def no_reachable_frontier(st: WorldState, world: World) -> bool:
    """True when the team map has no frontier cell next to free space the team can reach."""
    passable = st.team == FREE
    dist = distance_field(passable, st.pos[st.alive])
    fm = frontier_mask(st.team)
    if not fm.any():
        return True
    reach = dist >= 0
    near = np.zeros_like(reach)
    near[1:] |= reach[:-1]
    near[:-1] |= reach[1:]
    near[:, 1:] |= reach[:, :-1]
    near[:, :-1] |= reach[:, 1:]
    return not (fm & near).any()


def step(st: WorldState, world: World) -> WorldState:
    """One tick. Returns a new state; ``st`` is left as it was."""
    if st.done:
        return st
    s = st.copy()
    was_connected = s.connected
    moved = _move(s, world)
    s.tick += 1
    _sense(s, world, moved)
    _comm(s, world)
    _share(s)
    if was_connected and not s.connected:
        s.n_disconnections += 1
    s.split_ticks = 0 if s.connected else s.split_ticks + 1
    _events(s, world)
    _check_done(s, world)
    return s


def _check_done(s: WorldState, world: World) -> None:
    cfg = world.cfg
    if s.coverage[min(s.tick, len(s.coverage) - 1)] >= cfg.coverage_done:
        s.done, s.done_reason = True, "explored"
    elif s.idle[world.leader] and s.due[world.leader] and no_reachable_frontier(s, world):
        s.done, s.done_reason = True, "no reachable frontier"
    elif s.tick >= cfg.max_ticks:
        s.done, s.done_reason = True, "tick cap"


# --- decisions between ticks -------------------------------------------------------------


def team_view(tick: int, heard_tick: np.ndarray, heard_path: list[np.ndarray], alive: np.ndarray) -> TeamView:
    """Dead reckoning from what a robot last heard: robot j, heard at ``heard_tick[j]`` with
    remaining path ``heard_path[j]``, is taken to have moved on one cell per tick since."""
    n = len(heard_path)
    pos = np.empty((n, 2), np.int32)
    heard = np.empty((n, 2), np.int32)
    paths = []
    # news from "later" than ``tick`` (a realtime robot deciding on an older request) is now
    age = np.maximum(tick - np.asarray(heard_tick), 0).astype(np.int32)
    for j in range(n):
        hp = heard_path[j]
        k = min(int(age[j]), len(hp) - 1)
        pos[j] = hp[k]
        heard[j] = hp[0]
        paths.append(hp[k:])
    return TeamView(pos, tuple(paths), age, np.asarray(alive, bool).copy(), heard)


def knowledge(st: WorldState, world: World, robot: int) -> Knowledge:
    """What ``robot`` knows now: its belief and its (dead-reckoned) view of the team."""
    view = team_view(st.tick, st.heard_tick[robot], st.heard_path[robot], st.alive)
    ext = st.external_goal if robot == world.leader else None
    return Knowledge(robot, world.leader, st.tick, st.beliefs[robot], view, ext, int(st.held[robot]))


def knowledge_digest(kn: Knowledge) -> str:
    """A short hash of everything a decision depends on (to check that two processes agree)."""
    import hashlib

    h = hashlib.blake2b(digest_size=8)
    h.update(np.int64(kn.tick).tobytes())
    h.update(np.ascontiguousarray(kn.belief).tobytes())
    h.update(kn.view.pos.astype(np.int32).tobytes())
    h.update(kn.view.alive.astype(np.uint8).tobytes())
    if kn.view.heard is not None:
        h.update(np.ascontiguousarray(kn.view.heard, np.int32).tobytes())
    for p in kn.view.paths:
        h.update(np.int32(len(p)).tobytes())
        h.update(np.ascontiguousarray(p, np.int32).tobytes())
    h.update(repr(kn.external_goal).encode())
    h.update(np.int64(kn.held).tobytes())
    return h.hexdigest()


def commit(st: WorldState, decision: Decision) -> WorldState:
    """Apply one robot's decision between ticks; its component hears the new path at once."""
    s = replace(st, paths=list(st.paths), path_idx=st.path_idx.copy(), goals=st.goals.copy(),
                heard_tick=st.heard_tick.copy(), heard_path=[list(r) for r in st.heard_path],
                due=st.due.copy(), idle=st.idle.copy())
    i = decision.robot
    path = np.array(decision.path, np.int32)
    path.flags.writeable = False  # shared by copies of the state: never edited in place
    if not (path[0] == s.pos[i]).all():
        raise ValueError(f"robot {i}'s path starts at {tuple(path[0])}, not at its cell {tuple(s.pos[i])}")
    s.paths[i] = path
    s.path_idx[i] = 0
    s.released = -1 if s.released == i else s.released  # a new plan is paced again
    s.goals[i] = decision.goal
    s.due[i] = False
    s.idle[i] = decision.idle
    s.n_decisions += 1
    if s.comp[i] >= 0:
        for j in np.nonzero(s.comp == s.comp[i])[0]:
            s.heard_tick[j, i] = s.tick
            s.heard_path[j][i] = path
    return s


def kill(st: WorldState, world: World, robot: int) -> WorldState:
    """A robot is lost: it leaves the comm graph and decides no more. A loss that splits
    the rest of the team counts as a disconnection, as one in a step does."""
    s = st.copy()
    was_connected = s.connected
    s.alive[robot] = False
    s.due[robot] = False
    _comm(s, world)
    if was_connected and not s.connected:
        s.n_disconnections += 1
    return s


def revive(st: WorldState, world: World, robot: int, starts: np.ndarray) -> WorldState:
    """A lost robot is back (its process restarted where its body stood): it rejoins the
    comm graph with an empty memory and decides at once; it gets the map back from the
    robots it can reach (the share phase), as its peers send it what it is missing. Back
    out of everyone's range (the team moved on), it splits the team: a disconnection.

    An empty memory is what a new robot process starts with (:class:`worldsim.memory.RobotMemory`):
    every robot at its start cell ``starts[j]`` ((n, 2), the episode's), heard at tick 0. The
    share phase then fills in the robots it can reach; of the others it knows no more."""
    s = st.copy()
    was_connected = s.connected
    s.alive[robot] = True
    s.beliefs[robot] = 0
    here = s.pos[robot : robot + 1].copy()
    here.flags.writeable = False
    s.paths[robot] = here
    s.path_idx[robot] = 0
    s.goals[robot] = s.pos[robot]
    cells = np.asarray(starts, np.int32).reshape(len(s.pos), 2)
    s.heard_tick[robot] = 0
    s.heard_path[robot] = [cells[j : j + 1].copy() for j in range(len(s.pos))]
    s.due[robot] = True
    s.idle[robot] = False
    s.held[robot] = 0
    _comm(s, world)
    _share(s)
    if was_connected and not s.connected:
        s.n_disconnections += 1
    return s


def set_external_goal(st: WorldState, world: World, goal: tuple[int, int] | None) -> WorldState:
    """A human's goal (row, col) for the leader; it re-decides at once."""
    s = st.copy()
    s.external_goal = None if goal is None else (int(goal[0]), int(goal[1]))
    s.due[world.leader] = s.alive[world.leader]
    return s

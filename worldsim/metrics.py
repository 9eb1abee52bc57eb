"""Per-episode metrics and the lower bounds on makespan, written out as JSON."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from worldsim.grid import distance_field


@dataclass
class EpisodeMetrics:
    map: str
    seed: int
    n_robots: int
    decider: str
    ticks: int
    """Makespan in ticks (until done, or the tick cap)."""
    done_reason: str
    comm_ratio: float
    """Share of ticks with the comm graph connected (ticks 1..T)."""
    coverage: float
    """Final share of reachable free cells explored."""
    max_distance: float
    """Largest distance travelled by one robot (cells): the other makespan."""
    total_distance: float
    decisions: int
    disconnections: int
    """Connected-to-disconnected transitions."""
    sweep_bound: float
    reach_bound: float
    wall_s: float = 0.0
    coverage_curve: list[float] = field(default_factory=list)
    """Coverage after each tick 0..T."""

    def to_dict(self) -> dict:
        return asdict(self)

    def summary(self) -> dict:
        d = self.to_dict()
        d.pop("coverage_curve")
        return d


def sweep_bound(n_free: int, n_seen0: int, n_robots: int, sensor_range: float, speed: float = 1.0) -> float:
    """T >= (A_free - A_seen0) / (k * 2r * v): each robot sweeps at most a 2r-wide strip per tick."""
    return max(0.0, (n_free - n_seen0) / (n_robots * 2.0 * sensor_range * speed))


def reach_bound(reachable: np.ndarray, starts: np.ndarray, sensor_range: float, speed: float = 1.0) -> float:
    """max over cells of min over robots of ticks needed to come within sensor range of it.

    A robot moves at most one king step per tick, and a cell seen from ``p`` lies at most
    ``ceil(r)`` king steps from ``p`` along its (free) ray, so seeing cell ``c`` takes at least
    ``d(start, c) - ceil(r)`` ticks, with ``d`` the geodesic king distance from the start cells.
    """
    dist = distance_field(reachable, starts)
    d = dist[reachable & (dist >= 0)]
    if d.size == 0:
        return 0.0
    return max(0.0, (float(d.max()) - math.ceil(sensor_range)) / speed)


def team_gain(prev_team: np.ndarray, team: np.ndarray, new_cells: np.ndarray, n: int) -> np.ndarray:
    """(n,) float64 the area each robot newly added to the team map on one tick: each cell
    unknown in ``prev_team`` and known in ``team`` is credited to the robots whose own scans
    saw it first that tick (``new_cells``, a :class:`~worldsim.engine.WorldState`'s rows
    ``(robot, row, col, code)``), split equally between them (the paper's reward's ``new``)."""
    gain = np.zeros(n)
    nc = np.asarray(new_cells)
    if len(nc):
        fresh = (prev_team[nc[:, 1], nc[:, 2]] == 0) & (team[nc[:, 1], nc[:, 2]] != 0)
        rows = nc[fresh]
        if len(rows):
            flat = rows[:, 1].astype(np.int64) * team.shape[1] + rows[:, 2]
            # one (robot, cell) pair each, in (robot, cell) order; a cell seen by m robots gives
            # each 1/m. Unique on one int64 key rather than rows (``axis=0``): that compares rows
            # as structured arrays, and a Ctrl-C inside turned into numpy's TypeError (a traceback)
            pairs = np.unique(rows[:, 0].astype(np.int64) * team.size + flat)
            robot, cell = np.divmod(pairs, team.size)
            _, inv, cnt = np.unique(cell, return_inverse=True, return_counts=True)
            np.add.at(gain, robot, 1.0 / cnt[inv])
    return gain


RESULT_KEYS = (("config", "metrics"), ("decider", "episodes", "summary"))
"""A results file of swarm is a JSON object with all the keys of one of these: an episode's
(``swarm sim``, the world node) or an evaluation's (``swarm eval``). A benchmark's report
has a ``summary`` too, and is no such file."""


def check_json_output(path, flag: str = "--json") -> None:
    """Refuse a results file's path that holds something else (after
    :func:`~worldsim.errors.check_writable` and the check that it is no input): it may replace
    only what is missing or empty, no regular file (a pipe, /dev/null), or an earlier results
    file. ``swarm eval --json run/best.pt`` replaced a checkpoint, and ``--json run/state.json``
    a training run's state, so that it could not be resumed."""
    from worldsim.errors import InputError

    p = Path(path)
    if not p.is_file() or p.stat().st_size == 0:
        return
    try:
        with open(p, "rb") as f:
            head = f.read(64).lstrip()
            data = json.loads(head + f.read()) if head.startswith(b"{") else None  # a checkpoint is not read
    except (OSError, ValueError):
        data = None
    if not (isinstance(data, dict) and any(all(k in data for k in keys) for keys in RESULT_KEYS)):
        what = " or ".join("/".join(keys) for keys in RESULT_KEYS)
        raise InputError(f"{flag} {str(p)!r} exists and is not a results file of swarm (a JSON object of {what}), "
                         "so it is kept; pass another path, or move that file first")


def write_json(path: str | Path, payload, flag: str = "--json") -> None:
    """Write ``payload`` as JSON, atomically; a failure (a full disk) is an InputError naming ``flag``."""
    from worldsim.errors import write_atomically

    text = (json.dumps(payload, indent=2) + "\n").encode()
    write_atomically(Path(path), flag, lambda f: f.write(text))  # an old file stays whole if this fails

"""The Rerun adapter: every process of a run logs into one recording.

Each process (the world node, each robot node) opens its own :class:`rerun.RecordingStream`
with ``application_id="swarm"`` and ``recording_id=<run>``, so the viewer shows them as one
recording. A process tees to a live viewer over gRPC (``connect_url``) and/or to its own
``.rrd`` file (``save``); at the end :func:`merge_recordings` merges the files with
``rerun rrd merge`` and checks the result with ``rerun rrd verify``.

Only this module imports ``rerun``. A run without recording never imports it: the nodes
hold ``recorder=None`` and call no hook (see ``swarm.world_node`` / ``swarm.robot_node``).

Entity layout (coordinates: a cell (row, col) is drawn at x = col + 0.5, y = row + 0.5, the
centre of its pixel in the map images):

=============================  ==========================================================
``map``, ``robots/<id>``        AnnotationContext (static, one per process): 0 unknown
                               (transparent), 1 free, 2 occupied, 3 frontier
``map/truth`` (static)         the ground-truth map, dimmed (SegmentationImage)
``map/explored``               the team map with frontier cells, every ``every`` ticks
``map/robots``                 robot poses (Points2D, one colour per robot, labelled)
``map/trails``                 the last ``trail`` positions of each robot (LineStrips2D),
                               every ``every`` ticks
``map/paths``, ``map/goals``   the committed paths and goals (logged when one changes)
``map/comm``                   1-hop comm links (LineStrips2D): green while the team is
                               connected, red when it is split
``graph/comm``                 GraphNodes (at the robots' cells, scaled by GRAPH_SCALE;
                               coloured by component: all green when connected) +
                               GraphEdges (1-hop links)
``metrics/coverage``           Scalars: coverage; ``metrics/connected`` 1/0;
``metrics/components``         number of components; ``metrics/decisions`` cumulative
                               decision count (leader included) of the state at that tick:
                               the decisions taken at tick t count from t + 1 (a robot's
                               ``decision/count`` is at t); ``metrics/travelled``
                               one series per robot (cells)
``events``                     TextLog of the world's events
``summary``                    TextDocument with the final metrics (at the last tick)
``robots/<id>/belief``         the robot's own belief with frontiers, every ``every`` ticks
``robots/<id>/pose|path|goal`` its pose (every tick), its path (the new one at each
                               decision, the remaining one every ``every`` ticks), its goal
``robots/<id>/decision/...``   ``candidates`` (Points2D coloured and sized by probability),
                               ``chosen`` (big magenta point), ``count`` (Scalars: the
                               robot's decisions so far, one row per decision), ``log``
=============================  ==========================================================

Timelines: ``tick`` (sequence) and ``sim_time`` (duration, ``tick * tick_s`` seconds).

Probabilities shown for a decision are the policy's own when the decider exposes them
(``probs``; a shielded policy's are taken before the shield). A candidate its decider scored
``-inf`` (never to be chosen: the ones the shield drops) is grey and smallest, labelled
``dropped``, whatever its probability. Baselines only have scores, on scales that differ
between baselines (cells, utilities), so for them the adapter shows a *display softmax*: ``softmax((s - max s) / std s)``
over the finite scores (``-inf`` → 0). It ranks candidates visually; it is not a policy.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import os
import re
import shutil
import socket
import subprocess
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from deploy.background import BackgroundRecorder  # noqa: F401  (re-exported: it lived here)
from deploy.tape import (
    RRD_MAGIC,  # in deploy.tape so that swarm.runargs checks --save without importing rerun
)
from worldsim.errors import InputError

log = logging.getLogger(__name__)

APPLICATION_ID = "swarm"

UNKNOWN, FREE, OCCUPIED, FRONTIER = 0, 1, 2, 3
CLASSES = [
    (UNKNOWN, "unknown", (0, 0, 0, 0)),
    (FREE, "free", (205, 205, 200, 255)),
    (OCCUPIED, "occupied", (70, 60, 55, 255)),
    (FRONTIER, "frontier", (255, 140, 0, 255)),
]
# one colour per robot (tab10), and per component when the comm graph is split
PALETTE = np.array(
    [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
     (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)], np.uint8)
CONNECTED = (40, 200, 80)
SPLIT = (230, 40, 40)
SPLIT_COMPONENTS = np.array(
    [(230, 40, 40), (160, 60, 220), (240, 200, 0), (0, 170, 230), (255, 110, 180), (130, 90, 40)], np.uint8)
DEAD = (110, 110, 110)
CHOSEN = (255, 0, 200)
GRAPH_SCALE = 10.0
"""Graph-view node positions are the robots' (x, y) times this, so that labelled nodes a few
cells apart do not overlap (the graph view fits its own bounds)."""


@dataclass(frozen=True)
class RecordingOptions:
    """How one process records. Build one per process; every process of a run uses the
    same ``run``."""

    run: str
    """The recording id shared by every process of the run (the run id)."""
    save: Path | None = None
    """This process's own ``.rrd`` file (a FileSink), or None."""
    connect_url: str | None = None
    """gRPC url of a live viewer, e.g. ``rerun+http://127.0.0.1:9876/proxy``, or None."""
    every: int = 5
    """Log maps (explored map, beliefs), trails and remaining paths every ``every`` ticks
    (and at the last); poses and the comm graph every tick; scalars are buffered and sent
    every ``every`` ticks (one row per tick)."""
    tick_s: float = 0.1
    """Seconds of simulated time per tick (the ``sim_time`` timeline)."""
    trail: int = 100
    """Ticks of past positions in each robot's trail."""
    close_timeout_s: float = 5.0
    """Seconds :meth:`close` waits for the last data to reach the sinks."""
    application_id: str = APPLICATION_ID

    def __post_init__(self) -> None:
        if not self.run:
            raise InputError("recording: the run id is empty; pass the run's id (e.g. --run demo)")
        if self.save is None and self.connect_url is None:
            raise InputError("recording: give a file to save to, a viewer url to connect to, or both")
        if self.every < 1:
            raise InputError(f"recording: every must be >= 1 tick, got {self.every}")
        if not self.tick_s > 0:
            raise InputError(f"recording: tick_s must be > 0, got {self.tick_s}")
        if self.trail < 1:
            raise InputError(f"recording: trail must be >= 1 tick, got {self.trail}")


def xy(cells: np.ndarray) -> np.ndarray:
    """(…, 2) (row, col) cells → (N, 2) float32 (x, y) at the pixel centres."""
    return np.asarray(cells, np.float32).reshape(-1, 2)[:, ::-1] + np.float32(0.5)


def map_classes(belief: np.ndarray) -> np.ndarray:
    """A belief / team map (0 unknown, 1 free, 2 occupied) with its frontier cells as 3."""
    from worldsim.goals import frontier_mask

    out = np.array(belief, np.uint8, copy=True)
    out[frontier_mask(belief)] = FRONTIER
    return out


def display_probs(scores: np.ndarray, probs: np.ndarray | None, k: int) -> tuple[np.ndarray, str]:
    """(K,) probabilities to show for K candidates and where they came from.

    The policy's ``probs`` when they fit; else the display softmax of the finite scores
    (scaled by their standard deviation); else zeros (no scores: leader, idle)."""
    if probs is not None:
        p = np.asarray(probs, np.float64).reshape(-1)
        if len(p) == k and np.isfinite(p).all():
            return p, "policy"
    s = np.asarray(scores, np.float64).reshape(-1)
    out = np.zeros(k)
    if len(s) != k:
        return out, "none"
    fin = np.isfinite(s)
    if not fin.any():
        return out, "none"
    z = s[fin]
    scale = float(z.std())
    e = np.exp((z - z.max()) / (scale if scale > 1e-12 else 1.0))
    out[fin] = e / e.sum()
    return out, "softmax"


def viewer_reachable(url: str, timeout: float = 0.5) -> bool:
    """True when something accepts TCP connections at the url's host and port."""
    m = re.match(r"^[a-z+]+://\[?([^\]/]+?)\]?(?::(\d+))?(?:/|$)", url)
    if m is None:
        raise InputError(f"recording: {url!r} is not a viewer url; use rerun+http://HOST:PORT/proxy")
    host, port = m.group(1), int(m.group(2) or 9876)
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


class _Recorder:
    """One process's recording stream: sinks, timelines, idempotent close."""

    def __init__(self, opts: RecordingOptions):
        self.opts = opts
        self.closed = False
        self.rec = rr.RecordingStream(opts.application_id, recording_id=opts.run)
        sinks: list[Any] = []
        self._target = self._write_to = None
        self._logged = False
        self.wall: float | None = None
        """The wall clock of what is logged next, when it comes from a tape (:meth:`use_tape_clock`)."""
        self._tape_clock = False
        if opts.save is not None:
            path = Path(opts.save)
            path.parent.mkdir(parents=True, exist_ok=True)
            # an existing file is replaced only by a run that records something, at its end: a
            # node that never gets going (no router, no robots) left a stub in its place
            self._target = path
            self._write_to = path.with_name(f".{path.name}.partial") if path.exists() else path
            if self._write_to != path:
                log.info("recording into %s: it replaces %s when this process ends (if it is killed first, "
                         "the older file stays and this one is there)", self._write_to, path)
            sinks.append(rr.FileSink(str(self._write_to)))
        self.live = False
        if opts.connect_url is not None:
            # set_sinks and disconnect each block ~5 s on a viewer that is not there: with a
            # file to write, skip an unreachable viewer; without one, keep trying it
            self.live = viewer_reachable(opts.connect_url)
            if self.live or not sinks:
                sinks.append(rr.GrpcSink(opts.connect_url))
            else:
                log.warning("rerun: no viewer at %s; recording to %s only", opts.connect_url, opts.save)
        self.rec.set_sinks(*sinks)
        atexit.register(self.close)

    def use_tape_clock(self) -> None:
        """Stamp ``log_time`` with :attr:`wall` (the time a tape's record was written) instead
        of the time of logging: a replayed tape's log_time is then the run's, not the replay's
        (none where a tape holds no clock)."""
        self.rec.set_log_time_enabled(False)
        self._tape_clock = True

    def _now(self) -> float | None:
        return self.wall if self._tape_clock else time.time()

    def _at(self, tick: int) -> None:
        # time is per thread: set it before every group of logs
        self._logged = True
        self.rec.set_time("tick", sequence=int(tick))
        self.rec.set_time("sim_time", duration=float(tick) * self.opts.tick_s)
        if self._tape_clock and self.wall is not None:
            self.rec.set_time("log_time", timestamp=float(self.wall))

    def _final(self) -> None:
        """Log what is still unlogged (the last maps) before closing."""

    def flush(self) -> None:
        """Push everything logged so far to the sinks (bounded by ``close_timeout_s``)."""
        if self.closed:
            return
        try:
            self.rec.flush(timeout_sec=self.opts.close_timeout_s)
        except Exception as exc:  # a viewer that went away must not fail the run
            log.warning("rerun flush: %s", exc)

    def close(self) -> None:
        """Flush and finalize the sinks: the file gets its footer and verifies. Idempotent;
        call it from the process's ``finally`` (normal exit, SIGINT, SIGTERM)."""
        if self.closed:
            return
        try:
            self._final()
        except Exception as exc:
            log.warning("rerun: final log failed: %s", exc)
        self.flush()
        self.closed = True
        with contextlib.suppress(Exception):
            atexit.unregister(self.close)
        try:
            self.rec.disconnect()
        except Exception as exc:
            log.warning("rerun disconnect: %s", exc)
        self._settle_file()

    def _settle_file(self) -> None:
        """The file written into place: a run that recorded no tick leaves none (and an older
        file at the path as it was); one that did replaces an older file only now."""
        if self._write_to is None:
            return
        try:
            if not self._logged:
                self._write_to.unlink(missing_ok=True)
            elif self._write_to != self._target:
                os.replace(self._write_to, self._target)
        except OSError as exc:
            log.warning("rerun: the recording stays at %s (%s)", self._write_to, exc.strerror or exc)

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def default_blueprint(n_robots: int) -> rrb.Blueprint:
    """The map (2-D, all layers) with the time series under it; the comm graph, per-robot
    views and the final summary on the right; the event log at the bottom right."""
    map_contents = ["+ /map/**", "- /map/truth/info"]
    log_contents = ["+ /events"]
    for i in range(n_robots):
        map_contents += [f"+ /robots/{i}/decision/candidates", f"+ /robots/{i}/decision/chosen"]
        log_contents.append(f"+ /robots/{i}/decision/log")
    robot_views = [
        rrb.Spatial2DView(
            name=f"robot {i} belief", origin=f"/robots/{i}",
            contents=["+ $origin/**", "- $origin/decision/count", "- $origin/decision/log"],
        )
        for i in range(n_robots)
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(name="map", origin="/", contents=map_contents),
                rrb.Horizontal(
                    rrb.TimeSeriesView(name="coverage & connectivity", origin="/metrics",
                                       contents=["+ /metrics/coverage", "+ /metrics/connected"]),
                    rrb.TimeSeriesView(name="distance travelled (cells)", origin="/metrics/travelled"),
                ),
                row_shares=[3, 1],
            ),
            rrb.Vertical(
                rrb.GraphView(name="comm graph", origin="/graph"),
                rrb.Tabs(*robot_views, rrb.TextDocumentView(name="summary", origin="/summary")),
                rrb.TextLogView(name="events", origin="/", contents=log_contents),
                row_shares=[2, 3, 2],
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="tick", play_state="following"),
        collapse_panels=False,
    )


class _Scalars:
    """Scalar rows buffered per entity and sent as columns (``send_columns``): one call per
    entity every ``every`` ticks instead of one ``log`` per scalar per tick."""

    def __init__(self, rec: rr.RecordingStream, tick_s: float):
        self.rec, self.tick_s = rec, tick_s
        self.rows: dict[str, tuple[list[int], list, list]] = {}

    def add(self, entity: str, tick: int, value, wall: float | None = None) -> None:
        """One row; ``wall`` its log_time (the rows of a send have one only if every row has)."""
        ticks, values, walls = self.rows.setdefault(entity, ([], [], []))
        ticks.append(tick)
        values.append(value)
        walls.append(wall)

    def send(self) -> None:
        for entity, (ticks, values, walls) in self.rows.items():
            if not ticks:
                continue
            t = np.asarray(ticks, np.int64)
            indexes = [rr.TimeColumn("tick", sequence=t), rr.TimeColumn("sim_time", duration=t * self.tick_s)]
            if all(w is not None for w in walls):  # columns get no log_time of their own: on that timeline too
                indexes.append(rr.TimeColumn("log_time", timestamp=np.asarray(walls, np.float64)))
            self.rec.send_columns(entity, indexes=indexes,
                                  columns=rr.Scalars.columns(scalars=np.asarray(values, np.float64)))
            ticks.clear()
            values.clear()
            walls.clear()


class WorldRecorder(_Recorder):
    """The world node's recorder: ground truth, the team map, poses, trails, the comm graph,
    scalars, events and the final summary. Sends the default blueprint at its first tick.

    Cost: per tick only what moves is logged (positions, the comm links); colours, labels and
    sizes are logged when they change, paths and goals when a robot commits a new one,
    maps and trails every ``every`` ticks, and the scalars are sent as columns every
    ``every`` ticks (so a live viewer's plots lag by up to ``every`` ticks)."""

    def __init__(self, opts: RecordingOptions):
        super().__init__(opts)
        self.ticks_logged = 0
        self._trails: list[deque] = []
        self._last: tuple[Any, Any, int] | None = None  # (st, world, tick) last seen
        self._maps_at = -1
        self._summarised = False
        self._started = False
        self._scalars = _Scalars(self.rec, opts.tick_s)
        self._alive: np.ndarray | None = None
        self._paths: list[Any] = []
        self._edges: tuple | None = None
        self._groups: tuple | None = None
        self._connected: bool | None = None

    def _start(self, st, world) -> None:
        n = len(st.pos)
        self._trails = [deque(maxlen=self.opts.trail) for _ in range(n)]
        self._paths = [None] * n
        self.rec.send_blueprint(default_blueprint(n), make_active=True, make_default=True)
        self.rec.log("map", rr.AnnotationContext(CLASSES), static=True)
        truth = np.where(world.occupied, OCCUPIED, FREE).astype(np.uint8)
        self.rec.log("map/truth", rr.SegmentationImage(truth, opacity=0.35, draw_order=-10.0), static=True)
        self.rec.log("map/explored", rr.SegmentationImage.from_fields(opacity=1.0, draw_order=0.0), static=True)
        self.rec.log("map/truth/info", rr.TextDocument(
            f"map {world.occupied.shape[0]}x{world.occupied.shape[1]}, {n} robots, "
            f"comm range {world.cfg.comm.rho:g} ({world.cfg.comm.model}), sensor range {world.cfg.sensor.range:g}"),
            static=True)
        colors = PALETTE[np.arange(n) % len(PALETTE)]
        self.rec.log("metrics/coverage", rr.SeriesLines(names="coverage", colors=(30, 144, 255)), static=True)
        self.rec.log("metrics/connected", rr.SeriesLines(names="connected", colors=CONNECTED), static=True)
        self.rec.log("metrics/travelled", rr.SeriesLines(names=[f"r{i}" for i in range(n)], colors=colors), static=True)
        self.rec.log("map/robots", rr.Points2D.from_fields(radii=1.2, show_labels=True, draw_order=40.0), static=True)
        self.rec.log("map/trails", rr.LineStrips2D.from_fields(radii=0.25, colors=colors, draw_order=10.0), static=True)
        self.rec.log("map/comm", rr.LineStrips2D.from_fields(radii=0.2, draw_order=20.0), static=True)
        ids = [f"r{i}" for i in range(n)]
        self.rec.log("graph/comm", rr.GraphNodes.from_fields(node_ids=ids, labels=ids, show_labels=True, radii=2.0),
                     static=True)
        self._started = True

    def tick(self, st, world, hops_matrix: np.ndarray | None = None) -> None:
        """Log one tick. ``hops_matrix`` (n, n), -1 unreachable; computed when None."""
        if self.closed:
            return
        if not self._started:
            self._start(st, world)
        if hops_matrix is None:
            from worldsim.comm import adjacency, hops

            hops_matrix = hops(adjacency(st.pos, world.cfg.comm, world.occupied, st.alive))
        t = int(st.tick)
        self._at(t)
        self._last = (st, world, t)
        for i in range(len(st.pos)):
            self._trails[i].append((int(st.pos[i, 0]), int(st.pos[i, 1])))
        due = t % self.opts.every == 0 or bool(st.done)
        pts = xy(st.pos)
        self._log_robots(st, pts, due)
        self._log_comm(st, pts, np.asarray(hops_matrix))
        self._add_scalars(st, world, t)
        if due:
            self._log_maps(st, t)
            self._scalars.send()
        if st.done and not self._summarised:
            self._log_summary(st, world)
        self.ticks_logged += 1

    def _log_maps(self, st, t: int) -> None:
        self.rec.log("map/explored", rr.SegmentationImage(map_classes(st.team)))
        self.rec.log("map/trails", rr.LineStrips2D([xy(np.array(tr)) for tr in self._trails]))
        self._maps_at = t

    def _log_robots(self, st, pts: np.ndarray, due: bool) -> None:
        n = len(st.pos)
        alive = np.asarray(st.alive, bool)
        if self._alive is None or not np.array_equal(alive, self._alive):
            colors = PALETTE[np.arange(n) % len(PALETTE)].copy()
            colors[~alive] = DEAD
            labels = [f"r{i}" + (" leader" if i == 0 else "") + ("" if alive[i] else " (lost)") for i in range(n)]
            self.rec.log("map/robots", rr.Points2D(pts, colors=colors, labels=labels))
            self._alive = alive.copy()
        else:
            self.rec.log("map/robots", rr.Points2D(pts))
        changed = [i for i in range(n) if st.paths[i] is not self._paths[i]]
        if changed:
            colors = PALETTE[np.arange(n) % len(PALETTE)]
            paths = [xy(p) if len(p) >= 2 else xy(np.repeat(np.asarray(p).reshape(-1, 2)[:1], 2, axis=0))
                     for p in (np.asarray(q).reshape(-1, 2) for q in st.paths)]
            self.rec.log("map/paths", rr.LineStrips2D(paths, radii=0.15, colors=colors, draw_order=12.0))
            self.rec.log("map/goals", rr.Points2D(xy(st.goals), radii=0.8, colors=colors, draw_order=35.0))
            self._paths = list(st.paths)

    def _log_comm(self, st, pts: np.ndarray, hm: np.ndarray) -> None:
        n = len(st.pos)
        ii, jj = np.nonzero(np.triu(hm == 1, 1))
        strips = np.stack([pts[ii], pts[jj]], axis=1)  # (E, 2, 2)
        connected = bool(st.connected)
        if connected != self._connected:
            self.rec.log("map/comm", rr.LineStrips2D(strips, colors=CONNECTED if connected else SPLIT))
        else:
            self.rec.log("map/comm", rr.LineStrips2D(strips))
        comp = np.asarray(st.comp)
        alive = np.asarray(st.alive, bool)
        groups = (connected, tuple(comp.tolist()), tuple(alive.tolist()))
        if groups != self._groups:
            if connected:
                node_colors = np.tile(np.array(CONNECTED, np.uint8), (n, 1))
            else:
                order = {c: k for k, c in enumerate(sorted(set(comp[comp >= 0].tolist())))}
                node_colors = np.array([SPLIT_COMPONENTS[order[c] % len(SPLIT_COMPONENTS)] if c >= 0 else DEAD
                                        for c in comp.tolist()], np.uint8).reshape(n, 3)
            node_colors[~alive] = DEAD
            self.rec.log("graph/comm", rr.GraphNodes.from_fields(positions=pts * GRAPH_SCALE, colors=node_colors))
            self._groups = groups
        else:
            self.rec.log("graph/comm", rr.GraphNodes.from_fields(positions=pts * GRAPH_SCALE))
        edges = tuple(zip(ii.tolist(), jj.tolist(), strict=True))
        if edges != self._edges:
            self.rec.log("graph/comm", rr.GraphEdges([(f"r{i}", f"r{j}") for i, j in edges], graph_type="undirected"))
            self._edges = edges
        self._connected = connected

    @staticmethod
    def _coverage(st, world) -> float:
        from worldsim.engine import coverage

        return coverage(st, world)

    def _add_scalars(self, st, world, t: int) -> None:
        comp = np.asarray(st.comp)
        sc, w = self._scalars, self._now()
        sc.add("metrics/coverage", t, self._coverage(st, world), w)
        sc.add("metrics/connected", t, 1.0 if st.connected else 0.0, w)
        sc.add("metrics/components", t, float(len(set(comp[comp >= 0].tolist()))), w)
        sc.add("metrics/decisions", t, float(st.n_decisions), w)
        sc.add("metrics/travelled", t, np.asarray(st.travelled, np.float64), w)

    def _log_summary(self, st, world) -> None:
        t = max(1, int(st.tick))
        rows = {
            "ticks": int(st.tick),
            "done": st.done_reason or "-",
            "coverage": f"{self._coverage(st, world):.4f}",
            "decisions (leader included)": int(st.n_decisions),
            "disconnections": int(st.n_disconnections),
            "comm ratio": f"{st.connected_ticks / t:.4f}",
            "max distance (cells)": f"{float(np.max(st.travelled)):.1f}",
            "total distance (cells)": f"{float(np.sum(st.travelled)):.1f}",
        }
        self.summary(rows)

    def summary(self, metrics: Mapping[str, Any]) -> None:
        """Log final metrics (e.g. ``EpisodeMetrics.to_dict()``) as a TextDocument at the
        last tick seen. :meth:`tick` calls it on the done tick; callable again with more."""
        if self.closed:
            return
        if self._last is not None:
            self._at(self._last[2])
        body = "\n".join(f"| {k} | {_cell(v)} |" for k, v in metrics.items() if not isinstance(v, list | dict))
        md = f"# run {self.opts.run}\n\n| metric | value |\n|---|---|\n{body}\n"
        self.rec.log("summary", rr.TextDocument(md, media_type=rr.MediaType.MARKDOWN))
        self._summarised = True

    def event(self, tick: int, text: str, level: str = "INFO") -> None:
        """One line of the world's event log."""
        if self.closed:
            return
        self._at(tick)
        self.rec.log("events", rr.TextLog(str(text), level=str(level).upper()))

    def _final(self) -> None:
        self._scalars.send()
        if self._last is not None:
            st, _world, t = self._last
            if self._maps_at != t:
                self._at(t)
                self._log_maps(st, t)


def _cell(v: Any) -> str:
    """A summary value as the table shows it: a float to 6 significant digits (0.991736, not
    0.9917355179786682); a string already formatted (a replayed tape's) likewise."""
    if isinstance(v, str):  # a tape keeps each value as the text repr() gave it
        whole, dot, frac = v.partition(".")
        if not (dot and len(frac) > 6 and whole.lstrip("-").isdigit() and frac.isdigit()):
            return v
        return f"{float(v):.6g}"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


class RobotRecorder(_Recorder):
    """One robot node's recorder: its belief, pose, path and goal, and its decisions.

    Per tick only the pose's position is logged; the belief and the remaining path every
    ``every`` ticks; the new path, goal and candidates at each decision."""

    def __init__(self, opts: RecordingOptions, robot: int):
        super().__init__(opts)
        self.robot = int(robot)
        self.root = f"robots/{self.robot}"
        self.decisions_logged = 0
        self._belief: np.ndarray | None = None
        self._tick = -1
        self._belief_at = -1
        self._color = tuple(int(c) for c in PALETTE[self.robot % len(PALETTE)])
        # one annotation context per process, each on its own subtree: the viewer does not
        # apply a context logged (statically) by several processes at one entity path
        self.rec.log(self.root, rr.AnnotationContext(CLASSES), static=True)
        label = f"r{self.robot}" + (" leader" if self.robot == 0 else "")
        self.rec.log(f"{self.root}/pose", rr.Points2D.from_fields(radii=1.2, colors=self._color, labels=label,
                                                                   show_labels=True, draw_order=40.0), static=True)
        self.rec.log(f"{self.root}/path", rr.LineStrips2D.from_fields(radii=0.2, colors=self._color, draw_order=12.0),
                     static=True)
        self.rec.log(f"{self.root}/belief", rr.SegmentationImage.from_fields(opacity=1.0, draw_order=0.0), static=True)

    def observe(self, tick: int, belief: np.ndarray, remaining_path: np.ndarray, pose) -> None:
        """Every tick: the pose; every ``every`` ticks: the belief and the remaining path."""
        if self.closed:
            return
        t = int(tick)
        self._at(t)
        self._belief, self._tick = belief, t
        self.rec.log(f"{self.root}/pose", rr.Points2D(xy(np.asarray(pose))))
        if t % self.opts.every == 0:
            self._log_belief(t)
            self._log_path(remaining_path, pose)

    def _log_path(self, path, pose) -> None:
        p = np.asarray(path).reshape(-1, 2)
        if len(p) < 2:
            p = np.repeat(np.asarray(pose).reshape(1, 2), 2, axis=0)
        self.rec.log(f"{self.root}/path", rr.LineStrips2D([xy(p)]))

    def _log_belief(self, t: int) -> None:
        self.rec.log(f"{self.root}/belief", rr.SegmentationImage(map_classes(self._belief)))
        self._belief_at = t

    def decision(self, tick: int, decision, probs: np.ndarray | None = None) -> None:
        """At every decision: the candidates coloured and sized by probability, the chosen
        one marked, the new path and goal, a count and a log line."""
        if self.closed:
            return
        t = int(tick)
        self._at(t)
        cells = np.asarray(decision.cands.cells).reshape(-1, 2)
        k = len(cells)
        p, source = display_probs(decision.scores, probs, k)
        root = f"{self.root}/decision"
        s = np.asarray(decision.scores, np.float64).reshape(-1)
        # scored -inf (or NaN): never to be chosen, as the shield scores what it drops; the
        # policy's own probabilities (taken before the shield) still rate them
        never = ~(s > -np.inf) if len(s) == k else np.zeros(k, bool)
        if k:
            shown = np.where(never, 0.0, p)
            rel = shown / shown.max() if shown.max() > 0 else np.zeros(k)
            lo, hi = np.array([40, 70, 200], np.float64), np.array([255, 230, 0], np.float64)
            colors = (lo[None] + rel[:, None] * (hi - lo)[None]).astype(np.uint8)
            colors[shown <= 0] = (120, 120, 120)
            # no probability to show (the leader's greedy choice, a baseline without scores): no p=
            labels = ([f"p={q:.2f}" + (", dropped" if out else "") for q, out in zip(p, never, strict=True)]
                      if source != "none" else [f"candidate {i}" for i in range(k)])
            self.rec.log(f"{root}/candidates", rr.Points2D(xy(cells), radii=0.5 + 1.0 * rel, colors=colors,
                                                           labels=labels, show_labels=False, draw_order=30.0))
        else:
            self.rec.log(f"{root}/candidates", rr.Points2D(np.zeros((0, 2), np.float32)))
        idx = int(decision.index)
        if 0 <= idx < k:
            self.rec.log(f"{root}/chosen", rr.Points2D(xy(cells[idx]), radii=2.2, colors=CHOSEN,
                                                       labels=f"r{self.robot}: p={p[idx]:.2f}" if source != "none"
                                                       else f"r{self.robot}: {decision.reason}", show_labels=True,
                                                       draw_order=31.0))
        else:
            self.rec.log(f"{root}/chosen", rr.Points2D(np.zeros((0, 2), np.float32)))
        self.rec.log(f"{self.root}/goal", rr.Points2D(xy(np.asarray(decision.goal)), radii=1.0, colors=CHOSEN,
                                                       draw_order=35.0))
        g = np.asarray(decision.goal).reshape(-1)
        self._log_path(decision.path, g)
        self.decisions_logged += 1
        self.rec.log(f"{root}/count", rr.Scalars(float(self.decisions_logged)))
        what = "idle" if decision.idle else f"goal ({int(g[0])}, {int(g[1])})"
        ptxt = f" p={p[idx]:.2f} ({source})" if 0 <= idx < k and source != "none" else ""
        if never.any() and source != "none":
            ptxt += f", {int(never.sum())} dropped"
        self.rec.log(f"{root}/log", rr.TextLog(
            f"r{self.robot} t={t}: {what}, candidate {idx} of {k}{ptxt}, {decision.reason}", level="DEBUG"))

    def final_belief(self, belief: np.ndarray) -> None:
        """The belief the robot ends with, logged at its last tick on close when it differs
        from the one logged (radio deliveries after the last tick's observation are in it)."""
        if self._belief is not None and not np.array_equal(belief, self._belief):
            self._belief, self._belief_at = belief, None

    def _final(self) -> None:
        if self._belief is not None and self._belief_at != self._tick:
            self._at(self._tick)
            self._log_belief(self._tick)


def replay_tape(tape: Path | str, out: Path | str, *, close_timeout_s: float = 5.0) -> Path:
    """Turn a node's tape (:mod:`deploy.tape`) into its ``.rrd`` part: the same hooks, in
    the same order, through a real :class:`RobotRecorder` or :class:`WorldRecorder`.
    ValueError if ``tape`` is no tape."""
    from deploy.tape import read_tape

    header, records = read_tape(tape)
    if header["kind"] == "world":
        return _replay_world(header, records, Path(out), close_timeout_s)
    return _replay_robot(header, records, Path(out), close_timeout_s)


def _replay_world(header: dict, records, out: Path, close_timeout_s: float) -> Path:
    from types import SimpleNamespace

    from deploy.tape import array_of, grid_of

    rec = _ReplayedWorldRecorder(RecordingOptions(run=str(header["run"]), save=out, every=int(header["every"]),
                                                  tick_s=float(header["tick_s"]), close_timeout_s=close_timeout_s))
    world, paths, team, st, team_at = None, [], None, None, -1
    rec.use_tape_clock()
    try:
        for r in records:
            rec.wall = r.get("w")  # None on a tape from before tapes kept the clock
            if r["k"] == "W":
                occupied, reachable = (grid_of(r[k], r["shape"]).astype(bool) for k in ("occupied", "reachable"))
                cfg = SimpleNamespace(comm=SimpleNamespace(rho=r["rho"], model=r["model"]),
                                      sensor=SimpleNamespace(range=r["sensor_range"]))
                world = SimpleNamespace(occupied=occupied, reachable=reachable, n_reachable=int(reachable.sum()),
                                        cfg=cfg)
            elif r["k"] == "t" and world is not None:
                pos = array_of(r["pos"], np.int32)
                paths = paths or [None] * len(pos)
                paths = [array_of(r["paths"][str(i)], np.int32) if str(i) in r["paths"] else p
                         for i, p in enumerate(paths)]  # the same object while a robot keeps its path
                if r["team"] is not None:  # on the ticks the recorder logs the maps (it reads it then only)
                    team = grid_of(r["team"], world.occupied.shape)
                st = SimpleNamespace(
                    tick=r["t"], pos=pos, goals=array_of(r["goals"], np.int32), paths=paths, coverage_now=r["coverage"],
                    alive=array_of(r["alive"], np.bool_), comp=array_of(r["comp"], np.int32),
                    connected=r["connected"], team=team,
                    travelled=array_of(r["travelled"], np.float64), n_decisions=r["n_decisions"],
                    n_disconnections=r["n_disconnections"], connected_ticks=r["connected_ticks"],
                    done=r["done"], done_reason=r["done_reason"])
                rec.tick(st, world, array_of(r["hops"], np.int16))
            elif r["k"] == "e":
                rec.event(r["t"], r["text"], r["level"])
            elif r["k"] == "s":
                rec.summary(r["metrics"])
            elif r["k"] == "T" and st is not None and world is not None and st.tick == r["t"]:
                st.team = grid_of(r["team"], world.occupied.shape)  # the last tick's, which close() logs
                team_at = st.tick
                continue
            if r["k"] == "t" and r["team"] is not None:
                team_at = r["t"]
    finally:
        if st is not None and team_at != st.tick:  # cut short after a map tick: no map newer than the
            rec._maps_at = st.tick  # last one on the tape, rather than that one again at a later tick
        rec.close()
    return out


class _ReplayedWorldRecorder(WorldRecorder):
    """A WorldRecorder fed from a tape: the coverage of each tick comes with it (the team map
    only on the ticks the maps are logged)."""

    @staticmethod
    def _coverage(st, world) -> float:
        return float(st.coverage_now)


def _replay_robot(header: dict, records, out: Path, close_timeout_s: float) -> Path:
    from types import SimpleNamespace

    from deploy.tape import array_of, belief_of

    rec = RobotRecorder(RecordingOptions(run=str(header["run"]), save=Path(out), every=int(header["every"]),
                                         close_timeout_s=close_timeout_s), int(header["robot"]))
    belief, path = np.zeros((1, 1), np.uint8), np.zeros((0, 2), np.int32)
    rec.use_tape_clock()
    try:
        for r in records:
            rec.wall = r.get("w")  # None on a tape from before tapes kept the clock
            if r["k"] == "o":
                if "belief" in r:
                    belief, path = belief_of(r), array_of(r["path"], np.int32)
                rec.observe(r["t"], belief, path, tuple(r["pose"]))
            elif r["k"] == "d":
                d = SimpleNamespace(cands=SimpleNamespace(cells=array_of(r["cells"], np.int32)),
                                    scores=array_of(r["scores"], np.float64), index=r["index"],
                                    goal=np.asarray(r["goal"], np.int32), path=array_of(r["path"], np.int32),
                                    idle=r["idle"], reason=r["reason"])
                rec.decision(r["t"], d, array_of(r["probs"], np.float64))
            else:  # the belief the robot ended with, which close() logs if it was not yet
                rec.final_belief(belief_of(r))
    finally:
        rec.close()
    return out


# --- files: merge and verify -------------------------------------------------------------

_VERIFIED = re.compile(r"(\d+) files? verified without error")

RERUN_S_PER_MB = 4.0
"""Seconds ``rerun rrd merge`` and ``rerun rrd verify`` are given per MB of their input, on top
of their base timeout: both take time in proportion to the recording, which grows with the
run by 2.3-3.7 MB a minute (floorplan, 5-7 robots at 6-10 Hz; the world's part about 40 % of
it). On the 2-core host ``verify`` took 1.8-8.1 s for the 23-25 MB of such a run of 6-11
minutes, and 6.8 s for one world part of 9.8 MB; ``merge`` 1.4 s for 25 MB. With the base
alone (60 s to verify) a run of one to a few hours at 10 Hz lost its merged recording ("rerun rrd
verify took longer than 60 s"), and ``swarm view`` could not merge its parts either, under
the same limits. 4 s a MB is several times the slowest rate seen: a busy host, not a hung
CLI, is what it allows for."""


def _timeout_for(paths, base: float) -> float:
    """``base`` seconds, plus :data:`RERUN_S_PER_MB` for every MB in ``paths`` (those that exist)."""
    size = sum(p.stat().st_size for p in map(Path, paths) if p.is_file())
    return base + RERUN_S_PER_MB * size / 1e6


def rerun_cli() -> str:
    """The ``rerun`` binary: the wheel's own (``rerun_cli/rerun``, skipping the Python
    wrapper on PATH, which costs an interpreter start and leaves its child behind when it
    is killed), ``$RERUN_CLI_PATH``, or whatever ``rerun`` is on PATH."""
    env = os.environ.get("RERUN_CLI_PATH")
    if env:
        return env
    import importlib.util

    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin is not None:
        exe = Path(spec.origin).parent / ("rerun.exe" if os.name == "nt" else "rerun")
        if exe.is_file():
            return str(exe)
    found = shutil.which("rerun")
    if found is None:
        raise InputError("the rerun CLI is not installed: pip install rerun-sdk==0.41.0")
    return found


def _rerun(args: list[str], timeout: float) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env.setdefault("RUST_LOG", "warn")
    try:
        return subprocess.run([rerun_cli(), *args], capture_output=True, text=True, timeout=timeout, env=env, check=False)
    except FileNotFoundError:
        raise InputError("the rerun CLI is not on PATH: pip install rerun-sdk==0.41.0") from None
    except subprocess.TimeoutExpired:
        raise RuntimeError(f"rerun {' '.join(args[:2])} took longer than {timeout:.0f} s") from None


def verify_recording(path: Path | str, *, check_footers: bool = True, timeout: float = 60.0) -> bool:
    """True when ``rerun rrd verify`` loads the file and reports it verified.

    ``rerun rrd verify`` exits 0 on a file with no data at all ("0 files verified"), so the
    count is checked too. ``check_footers=False`` accepts a file cut short (a SIGKILLed
    process's file has no footer). ``timeout`` grows with the file (:func:`_timeout_for`)."""
    p = Path(path)
    if not p.is_file() or p.stat().st_size == 0:
        return False
    r = _rerun(["rrd", "verify", f"--check-footers={str(check_footers).lower()}", str(p.absolute())],
               _timeout_for([p], timeout))
    m = _VERIFIED.search(r.stdout + r.stderr)
    return r.returncode == 0 and m is not None and int(m.group(1)) == 1


def merge_parts(parts_dir: Path | str, out: Path | str, warn=None, *, keep_parts: bool = False) -> tuple[Path, int]:
    """A run's ``parts/`` folder into one verified recording ``out``: each node's tape
    replayed into its ``.rrd`` part, then every part merged. A tape that fails is left out
    with a line to ``warn`` (default: the log), never the others. ``keep_parts``: leave the
    folder as it is (the tapes are replayed into a temporary folder), as for a reader who is
    not the run's launcher. Returns ``(out, parts merged)``; RuntimeError as
    :func:`merge_recordings`."""
    import tempfile

    warn = warn or log.warning
    parts_dir = Path(parts_dir)
    tapes = sorted(parts_dir.glob("*.tape"))
    with tempfile.TemporaryDirectory(prefix="swarm-parts-") as scratch:
        # a node's .rrd part next to its tape is an earlier replay of it: the tape is the part
        rrds = [r for r in sorted(parts_dir.glob("*.rrd")) if r.with_suffix(".tape") not in tapes]
        for tape in tapes:  # nodes that recorded without Rerun
            part = (Path(scratch) if keep_parts else parts_dir) / f"{tape.stem}.rrd"
            try:
                replay_tape(tape, part)
            except Exception as exc:  # a damaged tape costs its own part, never the others
                why = str(exc) if isinstance(exc, ValueError | OSError) else f"{exc!r:.300}"
                warn(f"{tape.name} left out of the recording: {why}")
                part.unlink(missing_ok=True)
                continue
            rrds.append(part)
            if not keep_parts:
                tape.unlink()
        return merge_recordings(sorted(rrds), Path(out)), len(_usable(rrds))



def _why_unusable(p: Path) -> str | None:
    """Why a part cannot go into the merge (None: it can): a process that died before writing
    leaves no file or an empty one; a file that is no Rerun recording would be dropped by
    the merge and still counted as merged."""
    if not p.is_file() or p.stat().st_size == 0:
        return "missing or empty"
    try:
        with open(p, "rb") as f:
            head = f.read(len(RRD_MAGIC))
    except OSError as exc:
        return f"unreadable: {exc.strerror or exc}"
    return None if head == RRD_MAGIC else "not a Rerun recording"


def _usable(parts) -> list[Path]:
    """The parts that can be merged (see :func:`_why_unusable`)."""
    return [p for p in map(Path, parts) if _why_unusable(p) is None]


def _plain(text: str) -> str:
    """Rerun's log text on one line, without its terminal colours."""
    import re

    return " ".join(re.sub(r"\x1b\[[0-9;]*[A-Za-z]", "", text).split())


def merge_recordings(parts: list[Path], out: Path, *, timeout: float = 120.0) -> Path:
    """Merge the processes' ``.rrd`` files into ``out`` and verify it.

    Missing and empty parts (a process that died before writing) are skipped with a
    warning. Parts without a footer (a process killed by SIGKILL) are accepted by
    ``rerun rrd merge`` as they are; a message cut off at the end is dropped. Should the
    merge still fail on a corrupt part, it is retried with ``--continue-on-error`` (the
    undecodable messages are skipped, with a warning). Raises RuntimeError when nothing
    verifiable comes out. ``timeout`` (for each of the merge and the verify) grows with the
    parts' size (:func:`_timeout_for`)."""
    out = Path(out)
    usable = _usable(parts)
    for part in sorted(set(map(Path, parts)) - set(usable)):
        log.warning("rerun merge: skipping %s (%s)", part, _why_unusable(part))
    if not usable:
        raise RuntimeError(f"rerun merge: none of the {len(parts)} recordings exists or has data")
    out.parent.mkdir(parents=True, exist_ok=True)
    # written beside it and moved into place once it verifies: a merge cut short (a killed
    # launcher) or one that fails leaves no file that looks like the run's recording
    tmp = out.with_name(f".{out.stem}.merging.rrd")
    names = [str(p.absolute()) for p in usable]  # absolute: a path that starts with '-' is no flag to rerun
    merge_s = _timeout_for(usable, timeout)
    try:
        r = _rerun(["rrd", "merge", *names, "-o", str(tmp.absolute())], merge_s)
        if r.returncode != 0:
            log.warning("rerun merge failed (%s); retrying with --continue-on-error", _plain(r.stderr)[-300:])
            r = _rerun(["rrd", "merge", "--continue-on-error", *names, "-o", str(tmp.absolute())], merge_s)
            if r.returncode != 0:
                raise RuntimeError(f"rerun rrd merge failed: {_plain(r.stderr)[-500:]}")
        if not verify_recording(tmp, timeout=timeout):
            raise RuntimeError(f"rerun rrd verify failed on the merged recording {out}")
        os.replace(tmp, out)
    finally:
        with contextlib.suppress(OSError):  # a read-only folder: nothing was written there either
            tmp.unlink(missing_ok=True)
    return out

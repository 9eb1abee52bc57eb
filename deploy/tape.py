"""A node's recording written down as a tape, for Rerun data made later in another process.

``import rerun`` alone costs a process about 67 MB of memory, which would put a robot with
an ONNX policy at about 200 MB (the target is 150). So under ``swarm launch`` a robot that
records to a file (no live viewer) writes what :class:`deploy.recording.RobotRecorder`'s
hooks receive, and only what they use, as a stream of msgpack records; at the end the
launcher replays each tape through a real ``RobotRecorder``
(:func:`deploy.recording.replay_tape`) and merges the result with the other parts. The
recording comes out the same (a test compares the two entity by entity). This module does
not import Rerun.

The world node does the same when no live viewer watches (:class:`WorldTape`), so that no
node loads Rerun during a run (``python bench/bench_runtime.py --recording`` measures what
the tapes cost an episode; ``bench/bench_memory.py`` what Rerun costs a process).

Records, after :data:`MAGIC`: a header ``{"run", "kind", "every", ...}``. A robot's tape
(``kind`` "robot", with ``"robot"``) has ``{"k": "o"}`` per observation (the pose; the
belief, zlib, and the remaining path every ``every`` ticks), ``{"k": "d"}`` per decision,
and ``{"k": "f"}`` with the last belief on close. The world's (``kind`` "world") has one
``{"k": "W"}`` with the true map, then ``{"k": "t"}`` per tick (what
:class:`deploy.recording.WorldRecorder` reads of the state; a path only when the robot
committed a new one), ``{"k": "e"}`` per event and ``{"k": "s"}`` per summary. A tape cut
short (a node killed by SIGKILL) is read up to its last whole record.
"""

from __future__ import annotations

import time
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

MAGIC = b"SWARM-TAPE 1\n"
RRD_MAGIC = b"RRF"
"""How a Rerun recording file begins (``RRF2`` and its version): what a tape replays into."""
KINDS = {"robot": ("o", "d", "f"), "world": ("W", "t", "e", "s", "T")}
"""The record kinds of each tape kind."""
MAX_RECORD = 64 << 20
"""Largest record a reader accepts (a 4096 x 4096 belief compresses far below it)."""


def _arr(a: np.ndarray, dtype) -> dict[str, Any]:
    a = np.ascontiguousarray(a, dtype)
    return {"shape": list(a.shape), "data": a.tobytes()}


def _unarr(d: dict[str, Any], dtype) -> np.ndarray:
    return np.frombuffer(d["data"], dtype).reshape(d["shape"])


def _wall() -> float:
    """The wall clock a record is stamped with."""
    return time.time()


def _plain(o: Any) -> Any:
    """msgpack's fallback for numpy scalars and anything else in a summary."""
    return o.item() if isinstance(o, np.generic) else str(o)


class _Tape:
    """A tape file: :data:`MAGIC`, the header, then one msgpack record per hook call."""

    def __init__(self, path: str | Path, header: dict[str, Any]):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.every = int(header["every"])
        self.run = str(header["run"])
        self._f = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._f.write(MAGIC)
        self._write(header)
        self._f.flush()  # a node killed at once still leaves a tape that says whose it is
        self.closed = False

    def _write(self, record: dict[str, Any]) -> None:
        record["w"] = _wall()  # the wall clock: the replay's log_time (the replay's own would be its time)
        self._f.write(msgpack.packb(record, use_bin_type=True, default=_plain))

    def _final(self) -> None:
        """The last record(s) before the file closes."""

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self._final()
        self._f.close()


class RobotTape(_Tape):
    """The recorder hooks of a robot node (``observe``, ``decision``, ``close``), written to
    ``path``. Wrap it in :class:`deploy.recording.BackgroundRecorder`, which copies the
    belief it is handed."""

    def __init__(self, path: str | Path, run: str, robot: int, every: int = 5):
        self.robot = int(robot)
        self.decisions_logged = 0
        self._last: tuple[int, np.ndarray] | None = None
        super().__init__(path, {"run": run, "kind": "robot", "robot": self.robot, "every": int(every)})

    def observe(self, tick: int, belief: np.ndarray, remaining_path: np.ndarray, pose) -> None:
        if self.closed:
            return
        t = int(tick)
        rec: dict[str, Any] = {"k": "o", "t": t, "pose": [int(v) for v in np.asarray(pose).reshape(-1)[:2]]}
        if t % self.every == 0:
            rec["belief"], rec["shape"] = _pack(belief), list(belief.shape)
            rec["path"] = _arr(np.asarray(remaining_path).reshape(-1, 2), np.int32)
        self._write(rec)
        self._last = (t, belief)
        if "belief" in rec:
            self._f.flush()  # a node killed by SIGKILL loses at most ``every`` ticks, as the world's tape

    def decision(self, tick: int, decision, probs: np.ndarray | None = None) -> None:
        if self.closed:
            return
        self._write({
            "k": "d", "t": int(tick),
            "cells": _arr(np.asarray(decision.cands.cells).reshape(-1, 2), np.int32),
            "scores": _arr(np.asarray(decision.scores).reshape(-1), np.float64),
            "probs": None if probs is None else _arr(np.asarray(probs).reshape(-1), np.float64),
            "index": int(decision.index), "goal": [int(v) for v in np.asarray(decision.goal).reshape(-1)[:2]],
            "path": _arr(np.asarray(decision.path).reshape(-1, 2), np.int32), "idle": bool(decision.idle),
            "reason": str(decision.reason),
        })
        self.decisions_logged += 1

    def final_belief(self, belief: np.ndarray) -> None:
        """The belief the robot ends with: radio deliveries after its last tick's observation
        are in it (the close's final record carries it)."""
        if self._last is not None:
            self._last = (self._last[0], belief)

    def _final(self) -> None:
        if self._last is not None:
            t, belief = self._last
            self._write({"k": "f", "t": t, "belief": _pack(belief), "shape": list(belief.shape)})


class WorldTape(_Tape):
    """The recorder hooks of the world node (``tick``, ``event``, ``summary``, ``close``),
    written to ``path``: what :class:`deploy.recording.WorldRecorder` reads of each state,
    replayed through one by :func:`deploy.recording.replay_tape`. Wrap it in
    :class:`deploy.recording.BackgroundRecorder` (the world hands over states it never
    mutates again)."""

    def __init__(self, path: str | Path, run: str, every: int = 5, tick_s: float = 0.1):
        self.ticks_logged = 0
        self._paths: list[Any] = []
        self._started = False
        self._last: tuple[int, np.ndarray] | None = None  # a tick whose team map is not on the tape yet
        super().__init__(path, {"run": run, "kind": "world", "every": int(every), "tick_s": float(tick_s)})

    def tick(self, st, world, hops_matrix: np.ndarray | None = None) -> None:
        """One tick: the team map only when the recorder logs it (every ``every`` ticks and
        the done tick; the last one on close), its coverage every tick."""
        if self.closed:
            return
        from worldsim.engine import coverage

        if not self._started:
            occ = np.asarray(world.occupied, bool)
            self._write({"k": "W", "shape": list(occ.shape), "occupied": _pack(occ), "reachable": _pack(world.reachable),
                         "rho": float(world.cfg.comm.rho), "model": str(world.cfg.comm.model),
                         "sensor_range": float(world.cfg.sensor.range)})
            self._paths = [None] * len(st.pos)
            self._started = True
        if hops_matrix is None:
            from worldsim.comm import adjacency, hops

            hops_matrix = hops(adjacency(st.pos, world.cfg.comm, world.occupied, st.alive))
        changed = {str(i): _arr(np.asarray(p).reshape(-1, 2), np.int32)
                   for i, p in enumerate(st.paths) if p is not self._paths[i]}
        self._paths = list(st.paths)
        t = int(st.tick)
        due = t % self.every == 0 or bool(st.done)
        self._write({
            "k": "t", "t": t, "pos": _arr(st.pos, np.int32), "goals": _arr(st.goals, np.int32),
            "alive": _arr(st.alive, np.bool_), "comp": _arr(st.comp, np.int32), "connected": bool(st.connected),
            "hops": _arr(hops_matrix, np.int16), "paths": changed, "team": _pack(st.team) if due else None,
            "coverage": coverage(st, world), "travelled": _arr(st.travelled, np.float64),
            "n_decisions": int(st.n_decisions), "n_disconnections": int(st.n_disconnections),
            "connected_ticks": int(st.connected_ticks), "done": bool(st.done), "done_reason": str(st.done_reason or ""),
        })
        self._last = None if due else (t, st.team)
        self.ticks_logged += 1
        if due:
            self._f.flush()  # a node killed by SIGKILL loses at most ``every`` ticks

    def event(self, tick: int, text: str, level: str = "INFO") -> None:
        if not self.closed:
            self._write({"k": "e", "t": int(tick), "text": str(text), "level": str(level)})

    def summary(self, metrics) -> None:
        """The rows the recorder shows, as the text it shows (lists and dicts it leaves out)."""
        if not self.closed:
            rows = {str(k): f"{v}" for k, v in dict(metrics).items() if not isinstance(v, list | dict)}
            self._write({"k": "s", "metrics": rows})

    def _final(self) -> None:
        if self._last is not None:  # the team map of the last tick
            t, team = self._last
            self._write({"k": "T", "t": t, "team": _pack(team)})


def read_tape(path: str | Path) -> tuple[dict[str, Any], Iterator[dict[str, Any]]]:
    """(header, records) of a tape; ValueError if it is no tape. Records stop at the last
    whole one."""
    f = open(path, "rb")  # noqa: SIM115 - closed by the generator
    head = f.read(len(MAGIC))
    if head != MAGIC:
        f.close()
        raise ValueError(f"{path} is empty (its node died before writing it)" if not head
                         else f"{path} is not a recording tape")
    unpacker = msgpack.Unpacker(f, raw=False, max_buffer_size=MAX_RECORD, strict_map_key=False)
    try:
        header = next(unpacker)
    except (StopIteration, ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError):
        f.close()
        raise ValueError(f"{path} is an empty tape") from None
    need = {"run", "kind", "every"} | ({"tick_s"} if isinstance(header, dict) and header.get("kind") == "world" else set())
    if not isinstance(header, dict) or not need <= header.keys() or header["kind"] not in KINDS:
        f.close()
        raise ValueError(f"{path}: the tape's header is malformed")

    def records() -> Iterator[dict[str, Any]]:
        try:
            for rec in unpacker:
                if isinstance(rec, dict) and rec.get("k") in KINDS[header["kind"]]:
                    yield rec
        except (ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError):
            return  # cut short or damaged: what came before stands
        finally:
            f.close()

    return header, records()


def is_blank(path: str | Path) -> bool:
    """Whether a tape holds nothing to replay: an empty file, or its header alone (a node
    stopped before it recorded a thing, as in a run stopped while it starts). A file that is
    no tape is not blank: the merge says what is wrong with it."""
    try:
        _, records = read_tape(path)
    except ValueError:
        return Path(path).stat().st_size == 0
    try:
        return next(records, None) is None
    finally:
        records.close()


def nothing_recorded(parts) -> bool:
    """Whether a run's parts (its ``.tape`` and ``.rrd`` files) hold nothing to merge: every
    tape blank (:func:`is_blank`) and every ``.rrd`` empty, as a run stopped while it started
    leaves them. The launcher and ``swarm view`` judge a run by it alike."""
    return all(is_blank(p) if Path(p).suffix == ".tape" else not Path(p).stat().st_size for p in parts)


def _pack(belief: np.ndarray) -> bytes:
    return zlib.compress(np.ascontiguousarray(belief, np.uint8).tobytes(), 1)


def grid_of(raw: bytes, shape) -> np.ndarray:
    """A (H, W) uint8 grid packed by :func:`_pack`."""
    return np.frombuffer(zlib.decompress(raw), np.uint8).reshape(shape)


def belief_of(rec: dict[str, Any]) -> np.ndarray:
    return grid_of(rec["belief"], rec["shape"])


def array_of(d: dict[str, Any] | None, dtype) -> np.ndarray | None:
    return None if d is None else _unarr(d, dtype)

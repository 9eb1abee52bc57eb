"""A robot's recording written down as a tape, for Rerun data made later in another process.

``import rerun`` alone costs a process about 67 MB of memory, which would put a robot with
an ONNX policy at about 200 MB (the target is 150). So under ``swarm launch`` a robot that
records to a file (no live viewer) writes what :class:`deploy.recording.RobotRecorder`'s
hooks receive, and only what they use, as a stream of msgpack records; at the end the
launcher replays each tape through a real ``RobotRecorder``
(:func:`deploy.recording.replay_tape`) and merges the result with the other parts. The
recording comes out the same (a test compares the two entity by entity). This module does
not import Rerun.

Records, after :data:`MAGIC`: a header ``{"run", "robot", "every"}``, then
``{"k": "o"}`` per observation (the pose; the belief, zlib, and the remaining path every
``every`` ticks), ``{"k": "d"}`` per decision, and ``{"k": "f"}`` with the last belief on
close. A tape cut short (a robot killed by SIGKILL) is read up to its last whole record.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

MAGIC = b"SWARM-TAPE 1\n"
MAX_RECORD = 64 << 20
"""Largest record a reader accepts (a 4096 x 4096 belief compresses far below it)."""


def _arr(a: np.ndarray, dtype) -> dict[str, Any]:
    a = np.ascontiguousarray(a, dtype)
    return {"shape": list(a.shape), "data": a.tobytes()}


def _unarr(d: dict[str, Any], dtype) -> np.ndarray:
    return np.frombuffer(d["data"], dtype).reshape(d["shape"])


class RobotTape:
    """The recorder hooks of a robot node (``observe``, ``decision``, ``close``), written to
    ``path``. Wrap it in :class:`deploy.recording.BackgroundRecorder`, which copies the
    belief it is handed."""

    def __init__(self, path: str | Path, run: str, robot: int, every: int = 5):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.every = int(every)
        self.robot = int(robot)
        self.run = run
        self.decisions_logged = 0
        self._f = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._f.write(MAGIC)
        self._write({"run": self.run, "robot": self.robot, "every": self.every})
        self._last: tuple[int, np.ndarray] | None = None
        self.closed = False

    def _write(self, record: dict[str, Any]) -> None:
        self._f.write(msgpack.packb(record, use_bin_type=True))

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

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if self._last is not None:
            t, belief = self._last
            self._write({"k": "f", "t": t, "belief": _pack(belief), "shape": list(belief.shape)})
        self._f.close()


def read_tape(path: str | Path) -> tuple[dict[str, Any], Iterator[dict[str, Any]]]:
    """(header, records) of a tape; ValueError if it is no tape. Records stop at the last
    whole one."""
    f = open(path, "rb")  # noqa: SIM115 - closed by the generator
    if f.read(len(MAGIC)) != MAGIC:
        f.close()
        raise ValueError(f"{path} is not a robot tape")
    unpacker = msgpack.Unpacker(f, raw=False, max_buffer_size=MAX_RECORD)
    try:
        header = next(unpacker)
    except (StopIteration, ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError):
        f.close()
        raise ValueError(f"{path} is an empty robot tape") from None
    if not isinstance(header, dict) or not {"run", "robot", "every"} <= header.keys():
        f.close()
        raise ValueError(f"{path}: the tape's header is malformed")

    def records() -> Iterator[dict[str, Any]]:
        try:
            for rec in unpacker:
                if isinstance(rec, dict) and rec.get("k") in ("o", "d", "f"):
                    yield rec
        except (ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError):
            return  # cut short or damaged: what came before stands
        finally:
            f.close()

    return header, records()


def _pack(belief: np.ndarray) -> bytes:
    return zlib.compress(np.ascontiguousarray(belief, np.uint8).tobytes(), 1)


def belief_of(rec: dict[str, Any]) -> np.ndarray:
    return np.frombuffer(zlib.decompress(rec["belief"]), np.uint8).reshape(rec["shape"])


def array_of(d: dict[str, Any] | None, dtype) -> np.ndarray | None:
    return None if d is None else _unarr(d, dtype)

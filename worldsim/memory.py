"""What a robot process remembers: its belief and what it last heard from each peer.

Pure bookkeeping, shared by the distributed robot node; the engine keeps the same
information in :class:`worldsim.engine.WorldState`, and both build a decision's
:class:`~worldsim.decision.Knowledge` with :func:`worldsim.engine.team_view`, so a robot
process decides exactly as the in-process engine does.
"""

from __future__ import annotations

import zlib

import numpy as np

from worldsim.decision import Knowledge
from worldsim.engine import team_view


class RobotMemory:
    def __init__(self, robot: int, n: int, leader: int, shape: tuple[int, int], starts: np.ndarray):
        self.robot = robot
        self.n = n
        self.leader = leader
        self.belief = np.zeros(shape, np.uint8)
        starts = np.asarray(starts, np.int32).reshape(n, 2)
        self.heard_tick = np.zeros(n, np.int32)
        self.heard_path: list[np.ndarray] = [starts[j : j + 1].copy() for j in range(n)]
        self.alive = np.ones(n, bool)
        self.path = starts[robot : robot + 1].copy()
        self.path_idx = 0
        self.tick = 0
        self.peers: frozenset[int] = frozenset()

    # --- own body ---------------------------------------------------------------------

    def observe(self, tick: int, pose: tuple[int, int], path_idx: int, cells: np.ndarray, codes: np.ndarray) -> None:
        """Own sensing of ``tick``: ``cells`` (m, 2) with ``codes`` (m,) FREE/OCCUPIED."""
        self.tick = tick
        self.path_idx = int(path_idx)
        if not (self.path[min(self.path_idx, len(self.path) - 1)] == pose).all():
            # the world moved us off our own path (should not happen): follow the world
            self.path = np.asarray([pose], np.int32)
            self.path_idx = 0
        self.merge_cells(cells, codes)
        self.hear(self.robot, tick, self.remaining())

    def remaining(self) -> np.ndarray:
        return self.path[min(self.path_idx, len(self.path) - 1) :]

    def set_path(self, tick: int, path: np.ndarray) -> None:
        self.path = np.asarray(path, np.int32)
        self.path_idx = 0
        self.hear(self.robot, tick, self.path)

    # --- radio ------------------------------------------------------------------------

    def merge_cells(self, cells: np.ndarray, codes: np.ndarray) -> None:
        """Keep the larger code of each cell; a cell may come more than once (``maximum.at``)."""
        if len(cells):
            np.maximum.at(self.belief, (cells[:, 0], cells[:, 1]), codes.astype(np.uint8, copy=False))

    def merge_full(self, packed: bytes) -> None:
        other = unpack_belief(packed, self.belief.shape)
        np.maximum(self.belief, other, out=self.belief)

    def hear(self, robot: int, tick: int, path: np.ndarray) -> None:
        self.heard_tick[robot] = tick
        self.heard_path[robot] = np.asarray(path, np.int32)

    # --- decisions --------------------------------------------------------------------

    def knowledge(self, tick: int, external_goal: tuple[int, int] | None = None, held: int = 0) -> Knowledge:
        view = team_view(tick, self.heard_tick, self.heard_path, self.alive)
        ext = external_goal if self.robot == self.leader else None
        return Knowledge(self.robot, self.leader, tick, self.belief, view, ext, held)


def pack_belief(belief: np.ndarray) -> bytes:
    return zlib.compress(np.ascontiguousarray(belief, np.uint8).tobytes(), 1)


def unpack_belief(packed: bytes, shape: tuple[int, int]) -> np.ndarray:
    """Inverse of :func:`pack_belief`; ValueError if the bytes are not a belief of ``shape``."""
    try:
        raw = zlib.decompressobj().decompress(packed, shape[0] * shape[1] + 1)
    except zlib.error as exc:
        raise ValueError(f"belief is not zlib data: {exc}") from None
    if len(raw) != shape[0] * shape[1]:
        raise ValueError(f"belief has {len(raw)} cells, expected {shape[0] * shape[1]}")
    arr = np.frombuffer(raw, np.uint8).reshape(shape)
    if arr.max(initial=0) > 2:
        raise ValueError("belief holds codes other than 0, 1, 2")
    return arr

"""The simulator's compiled hot loops, behind one interface, with two backends.

* ``c``: :mod:`worldsim._ckernels`, a small C extension built by ``pip install`` (the
  default). It loads in microseconds and adds no memory to speak of, which is what a robot
  process with a 150 MB budget needs.
* ``numba``: :mod:`worldsim._numba_kernels`, the same algorithms compiled at first use.
  It is the fallback where no C compiler was at hand when the package was installed;
  importing numba costs about 90 MB and 0.2 s, and the kernels another 60 MB.

``SWARM_KERNELS=c|numba`` forces one (``auto``, the default, takes C when it is built).
Both give identical results; the tests check each against the slow Python twins.
"""

from __future__ import annotations

import importlib
import os
from functools import cache

import numpy as np

from worldsim.errors import InputError

BACKENDS = ("c", "numba")


@cache
def backend() -> str:
    """The backend in use: ``SWARM_KERNELS`` if set, else ``c`` when it is built, else ``numba``."""
    choice = os.environ.get("SWARM_KERNELS", "auto").strip().lower() or "auto"
    if choice not in ("auto", *BACKENDS):
        raise InputError(f"SWARM_KERNELS={choice!r}: use auto, c or numba")
    if choice in ("auto", "c"):
        try:
            importlib.import_module("worldsim._ckernels")
        except ImportError:
            if choice == "c":
                raise InputError("SWARM_KERNELS=c but the C kernels are not built; reinstall with a C "
                                 "compiler (`pip install -e .`) or use SWARM_KERNELS=numba") from None
            return "numba"
        return "c"
    return "numba"


def available() -> list[str]:
    """The backends that can run here."""
    out = []
    try:
        importlib.import_module("worldsim._ckernels")
        out.append("c")
    except ImportError:
        pass
    try:
        importlib.import_module("numba")
        out.append("numba")
    except ImportError:
        pass
    return out


def _as(a: np.ndarray, dtype) -> np.ndarray:
    """``a`` as a C-ordered array of ``dtype`` (no copy when it already is one)."""
    return np.ascontiguousarray(a, dtype)


def _c():
    from worldsim import _ckernels

    return _ckernels


def _nb():
    from worldsim import _numba_kernels

    return _numba_kernels


def bfs(passable: np.ndarray, sources: np.ndarray, max_dist: int, which: str | None = None) -> np.ndarray:
    """(H, W) int32 distance field; ``passable`` (H, W) bool C-order, ``sources`` (k, 2) int32."""
    if (which or backend()) == "numba":
        return _nb()._bfs(passable, sources, max_dist)
    h, w = passable.shape
    dist = np.empty((h, w), np.int32)
    src = _as(sources, np.int32).reshape(-1, 2)
    _c().bfs(_as(passable, np.bool_), h, w, src, len(src), int(max_dist), dist)
    return dist


def extract(dist: np.ndarray, passable: np.ndarray, gr: int, gc: int, which: str | None = None) -> np.ndarray:
    """(L+1, 2) int32 path from the field's source to ``(gr, gc)``, which must be reachable."""
    h, w = dist.shape
    # what the C kernel refuses, refused here for numba's twin too: it checks no index, and a
    # goal off the map (a row of -1 read from the far edge) or unreachable (a path of -1 + 1
    # cells, written at [-1]) gave a made-up path or wrote before the array
    if not (0 <= gr < h and 0 <= gc < w):
        raise ValueError("goal outside the map")
    if dist[gr, gc] < 0:
        raise ValueError("goal is unreachable")
    if (which or backend()) == "numba":
        return _nb()._extract(dist, passable, gr, gc)
    path = np.empty((int(dist[gr, gc]) + 1, 2), np.int32)
    _c().extract(_as(dist, np.int32), _as(passable, np.bool_), h, w, gr, gc, path)
    return path


def los_pairs(occupied: np.ndarray, pos: np.ndarray, which: str | None = None, exact: bool = False) -> np.ndarray:
    """(n, n) bool line of sight; ``occupied`` (H, W) bool C-order, ``pos`` (n, 2) int64 (cells
    off the map block nothing; ``exact``: see :func:`worldsim.comm.line_of_sight`)."""
    pos = _as(pos, np.int64).reshape(-1, 2)
    if (which or backend()) == "numba":
        return (_nb()._los_pairs_exact if exact else _nb()._los_pairs)(occupied, pos)
    h, w = occupied.shape
    n = len(pos)
    out = np.empty((n, n), np.bool_)
    c = _c()
    if exact and not hasattr(c, "los_pairs_exact"):
        raise InputError("the C kernels were built from an older source (no exact line of sight); rebuild them: "
                         "`python3 -m pip install -e .` (or `python3 setup.py build_ext --inplace`)")
    (c.los_pairs_exact if exact else c.los_pairs)(_as(occupied, np.bool_), h, w, pos, n, out)
    return out


def nearest_cells(cells: np.ndarray, points: np.ndarray, which: str | None = None) -> np.ndarray:
    """(k,) int64: for each point, the index of the nearest cell (first on ties); -1 if none."""
    c = np.ascontiguousarray(cells, np.float64).reshape(-1, 2)
    p = np.ascontiguousarray(points, np.float64).reshape(-1, 2)
    if (which or backend()) == "numba":
        return _nb()._nearest_cells(c, p)
    out = np.empty(len(p), np.int64)
    _c().nearest_cells(c, len(c), p, len(p), out)
    return out


def scan_into(occupied, beliefs, team, pos, offsets, lengths, who, out, which: str | None = None) -> int:
    """Walk the rays of robots ``who``; write new cells into ``beliefs``/``team`` and ``out``."""
    h, w = occupied.shape
    n_rays, n_steps = offsets.shape[:2]
    # beliefs, team and out are written in place: they must already be what C reads (numba's
    # twin too: it checks no bound, and a smaller beliefs or team was written past its end)
    for name, a, dt, shape in (("beliefs", beliefs, np.uint8, (beliefs.shape[0], h, w)), ("team", team, np.uint8, (h, w)),
                               ("out", out, np.int32, (len(out), 4))):
        if not (a.flags.c_contiguous and a.dtype == dt and a.shape == shape):
            raise ValueError(f"scan_into: {name} must be a C-ordered {np.dtype(dt)} array of shape {shape}")
    if (which or backend()) == "numba":
        # what the C kernel refuses, refused here too: numba checks no index (a robot -1 was
        # robot n - 1, one past the team read and wrote beyond the arrays)
        who = np.asarray(who, np.int64)
        if who.size and not (who.min() >= 0 and who.max() < min(len(beliefs), len(pos))):
            raise ValueError("who: robot index out of range")
        m = int(_nb()._scan_into(occupied, beliefs, team, pos, offsets, lengths, who, out))
        if m < 0:
            raise ValueError("out: too small for the scanned cells")
        return m
    who = _as(who, np.int64)
    return _c().scan_into(_as(occupied, np.bool_), h, w, beliefs, beliefs.shape[0], team, _as(pos, np.int64),
                          _as(offsets, np.int32), n_rays, n_steps, _as(lengths, np.int64), who, len(who), out, len(out))


def warm_up() -> None:
    """Load every kernel once (numba: from its cache), so the first real call does not pay."""
    from worldsim.comm import line_of_sight
    from worldsim.config import SensorConfig
    from worldsim.grid import distance_field, extract_path
    from worldsim.sensing import ray_table
    from worldsim.sensing import scan_into as scan

    p = np.ones((6, 6), bool)
    d = distance_field(p, np.array([[1, 1]]))
    extract_path(d, p, (4, 4))
    scan(np.zeros((6, 6), bool), np.zeros((1, 6, 6), np.uint8), np.zeros((6, 6), np.uint8),
         np.array([[2, 2]]), ray_table(SensorConfig(range=2.0, n_rays=8)))
    nearest_cells(np.zeros((2, 2)), np.zeros((1, 2)))
    line_of_sight(np.zeros((6, 6), bool), np.array([[1, 1], [4, 4]]))

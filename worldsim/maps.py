"""True world maps: the :class:`GridMap` type, map generators, file loaders and PNG previews.

Cells are ``(row, col)`` integer pairs (row = y, col = x); grids are ``[row, col]`` arrays.
Row 0 is the top row of an image file (files are read as they look, never flipped).

Every map made here is *closed*: its outermost ring of cells is wall (loaders set it), so no
robot or ray can leave the map. Unknown cells of a ROS map (grey 205) are walls in the true
world: nothing can be explored there.

Start cells. Generators and loaders (when no start is given) pick the same way: the free cell
of the largest free component that lies nearest to that component's centroid (ties: first in
row-major order). On generated maps that is a cell near the map centre.

Motion is 8-connected without corner cutting (see :mod:`worldsim.grid`). A diagonal step
needs both orthogonal neighbours free, so its two ends are also joined by two orthogonal
steps: the cells reachable under that motion are exactly the 4-connected free component of
the start, which :func:`free_components` finds in one pass on any map size.

Map specs (:func:`make_map`): ``random``, ``maze``, ``office`` (generators), ``std`` (the
standard 100x100 random-obstacle scenario), ``train:K`` / ``test:K`` (the K-th map of the two
disjoint 50-map sets of the paper's protocol), ``floorplan`` (the shipped ROS example) or a
file path (``.png``/``.pgm``/other images, a ROS map_server ``.yaml``, or ``.npy``).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from worldsim.errors import InputError, check_readable

MIN_SIDE = 8
"""Smallest map side in cells."""
MAX_SIDE = 4096
"""Largest map side in cells."""
SET_SIZE_MAX = 10_000
"""Seeds per map set: train map K uses seed K, test map K uses seed TEST_SEED_OFFSET + K,
validation map K seed VAL_SEED_OFFSET + K."""
TEST_SEED_OFFSET = 10_000
VAL_SEED_OFFSET = 20_000
SPLITS = ("train", "val", "test")
"""Map sets: ``train`` for training episodes, ``val`` for choosing among training rounds
and iterations, ``test`` only for the benchmarks."""
ROS_FREE = 254
ROS_OCCUPIED = 0
ROS_UNKNOWN = 205
ROS_OCCUPIED_THRESH = 0.65
ROS_FREE_THRESH = 0.196

IMAGE_SUFFIXES = frozenset(
    {".png", ".pgm", ".ppm", ".pbm", ".bmp", ".jpg", ".jpeg", ".tif", ".tiff"}
)
YAML_SUFFIXES = frozenset({".yaml", ".yml"})
IMAGE_MAGIC = (b"\x89PNG\r\n\x1a\n", b"P1", b"P2", b"P3", b"P4", b"P5", b"P6", b"BM", b"II*\x00", b"MM\x00*",
               b"\xff\xd8")
"""How the data of the image types of IMAGE_SUFFIXES begins; other data (WebP, JPEG 2000, HDR,
which OpenCV would decode whatever the file's suffix) is refused before it is decoded."""
EXAMPLE_FLOORPLAN = Path(__file__).resolve().parent / "data" / "floorplan.yaml"
"""The shipped ROS map_server example (300x200 cells, 0.05 m/cell); spec ``floorplan``."""

_FILE_HINT = "pass an existing PNG/PGM/YAML/NPY path or a generator name such as std"


def free_components(free: np.ndarray) -> tuple[np.ndarray, int]:
    """Label the 4-connected components of ``free`` (H, W) bool: (labels int32, count), 0 where
    not free and 1..count numbered in raster order of each component's first cell, as
    ``scipy.ndimage.label`` numbers them (the tests hold the two equal). OpenCV's labelling,
    because importing ``scipy.ndimage`` costs a world node 0.17 s of CPU at start-up."""
    count, labels = cv2.connectedComponents(np.asarray(free, np.uint8), connectivity=4, ltype=cv2.CV_32S)
    return labels, int(count) - 1


# --------------------------------------------------------------------------------------
# GridMap
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False, repr=False)
class GridMap:
    """A static true world. Immutable; :meth:`reachable` is computed once and cached."""

    occupied: np.ndarray  # (H, W) bool, True = obstacle (or unknown in the source); read-only
    start: tuple[int, int]  # (row, col) a free cell where the team starts
    name: str = "map"
    resolution: float = 1.0  # metres per cell (from a ROS yaml; 1.0 for generators)
    # ROS origin (x, y, yaw) of the bottom-left pixel, metres; (0, 0, 0) for generators
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        occ = np.asarray(self.occupied)
        if occ.ndim != 2 or occ.size == 0:
            raise InputError(
                f"map {self.name!r} grid has shape {occ.shape}; it must be a non-empty 2-D (H, W) array"
            )
        occ = np.array(occ, dtype=bool, copy=True)
        occ.flags.writeable = False
        object.__setattr__(self, "occupied", occ)
        object.__setattr__(self, "start", _check_start(occ, self.start, self.name))
        object.__setattr__(self, "resolution", float(self.resolution))
        object.__setattr__(self, "origin", tuple(float(v) for v in self.origin))

    def __repr__(self) -> str:
        return f"GridMap(name={self.name!r}, shape={self.height}x{self.width}, start={self.start})"

    def __reduce__(self) -> tuple[Any, ...]:
        # rebuild through __init__ so an unpickled map is read-only and validated again
        return (GridMap, (self.occupied, self.start, self.name, self.resolution, self.origin))

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.occupied.shape[0]), int(self.occupied.shape[1]))

    @property
    def height(self) -> int:
        return int(self.occupied.shape[0])

    @property
    def width(self) -> int:
        return int(self.occupied.shape[1])

    def reachable(self) -> np.ndarray:
        """(H, W) bool, read-only: free cells reachable from ``start`` (8-connected, no corner
        cutting, which equals the 4-connected component; see the module docstring)."""
        cached = self.__dict__.get("_reachable")
        if cached is None:
            labels, _ = free_components(~self.occupied)
            cached = labels == labels[self.start]
            cached.flags.writeable = False
            object.__setattr__(self, "_reachable", cached)
        return cached

    def start_cells(self, n: int) -> np.ndarray:
        """(n, 2) int32: the robots' start cells, ``start`` first, then the reachable cells in
        breadth-first order (8-connected, no corner cutting), each BFS level row-major."""
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
            raise InputError(f"robot count must be a positive integer, got {n!r}")
        n = int(n)
        k = int(np.count_nonzero(self.reachable()))
        if k < n:
            raise InputError(
                f"map {self.name!r} has only {k} reachable free cells near the start; use fewer robots"
            )
        return _bfs_first(self.occupied, self.start, n)


def _check_start(occ: np.ndarray, start: Any, name: str) -> tuple[int, int]:
    try:
        r, c = (int(v) for v in start)
        if (r, c) != tuple(start):
            raise ValueError
    except (TypeError, ValueError):
        raise InputError(
            f"start of map {name!r} must be a (row, col) pair of integers, got {start!r}"
        ) from None
    h, w = occ.shape
    if not (0 <= r < h and 0 <= c < w):
        raise InputError(
            f"start {(r, c)} is outside map {name!r} ({h}x{w} cells); pick a free (row, col) inside or omit start"
        )
    if occ[r, c]:
        raise InputError(
            f"start {(r, c)} is not a free cell of map {name!r}; pick a free (row, col) or omit start"
        )
    return (r, c)


def _bfs_first(occupied: np.ndarray, start: tuple[int, int], n: int) -> np.ndarray:
    """The first ``n`` cells of a level-by-level BFS from ``start``, each level row-major.

    Visits only about ``n`` cells (plus one BFS level), so it is cheap on any map size;
    callers check first that at least ``n`` cells are reachable.
    """
    h, w = occupied.shape
    seen = {start}
    order = [start]
    level = [start]
    while len(order) < n and level:
        nxt: set[tuple[int, int]] = set()
        for r, c in level:
            for dr in (-1, 0, 1):
                for dc in (-1, 0, 1):
                    rr, cc = r + dr, c + dc
                    if (dr == 0 and dc == 0) or not (0 <= rr < h and 0 <= cc < w):
                        continue
                    if occupied[rr, cc] or (rr, cc) in seen:
                        continue
                    if dr and dc and (occupied[r + dr, c] or occupied[r, c + dc]):
                        continue
                    nxt.add((rr, cc))
        level = sorted(nxt)
        seen.update(level)
        order.extend(level)
    return np.asarray(order[:n], dtype=np.int32).reshape(-1, 2)


def default_start(occupied: np.ndarray, name: str = "map") -> tuple[int, int]:
    """The free cell of the largest free component nearest to its centroid (ties row-major)."""
    labels, count = free_components(~np.asarray(occupied, dtype=bool))
    if count == 0:
        low = str(name).lower()
        hint = ("a .npy map is free where it is 0" if low.endswith(".npy")
                else "its image is free where light, or where 0 in mode raw (check the image, 'negate', "
                     "'free_thresh' or 'mode')" if low.endswith((".yaml", ".yml"))
                else "light pixels are free (check the image)")
        raise InputError(f"map {name!r} has no free cell; {hint}")
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    rows, cols = np.nonzero(labels == int(np.argmax(sizes)))
    d2 = (rows - rows.mean()) ** 2 + (cols - cols.mean()) ** 2
    i = int(np.argmin(d2))
    return (int(rows[i]), int(cols[i]))


def _close_border(occ: np.ndarray) -> np.ndarray:
    occ[0, :] = occ[-1, :] = True
    occ[:, 0] = occ[:, -1] = True
    return occ


def _check_side(h: int, w: int, name: str) -> None:
    if not (MIN_SIDE <= h <= MAX_SIDE and MIN_SIDE <= w <= MAX_SIDE):
        raise InputError(
            f"map {name!r} is {h}x{w} cells; each side must be {MIN_SIDE}..{MAX_SIDE} cells, so crop, pad or resize it"
        )


# --------------------------------------------------------------------------------------
# Generators
# --------------------------------------------------------------------------------------


def _size_hw(size: int | tuple[int, int], what: str) -> tuple[int, int]:
    if isinstance(size, int | np.integer) and not isinstance(size, bool):
        h = w = int(size)
    elif (
        isinstance(size, tuple | list)
        and len(size) == 2
        and all(isinstance(v, int | np.integer) and not isinstance(v, bool) for v in size)
    ):
        h, w = int(size[0]), int(size[1])
    else:
        raise InputError(
            f"{what} size must be an int or a (height, width) pair of ints, got {size!r}"
        )
    if not (MIN_SIDE <= h <= MAX_SIDE and MIN_SIDE <= w <= MAX_SIDE):
        raise InputError(
            f"{what} size {h}x{w} is out of range; each side must be {MIN_SIDE}..{MAX_SIDE} cells"
        )
    return h, w


def _check_seed(seed: int) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}; pass e.g. --seed 0")
    return int(seed)


def _check_int(value: Any, lo: int, hi: int, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not lo <= value <= hi:
        raise InputError(f"{what} must be an integer in [{lo}, {hi}], got {value!r}")
    return int(value)


def _draw_obstacles(
    h: int, w: int, density: float, lo: int, hi: int, rng: np.random.Generator
) -> np.ndarray:
    """Border walls plus random rectangles (60 %) and ellipses (40 %) until ``density`` of the
    interior is covered."""
    occ = _close_border(np.zeros((h, w), dtype=bool))
    target = round(density * (h - 2) * (w - 2))
    filled = 0
    for _ in range(1_000_000):
        if filled >= target:
            break
        cr, cc = int(rng.integers(1, h - 1)), int(rng.integers(1, w - 1))
        if rng.random() < 0.6:
            hh, ww = int(rng.integers(lo, hi + 1)), int(rng.integers(lo, hi + 1))
            r0, c0 = max(1, cr - hh // 2), max(1, cc - ww // 2)
            r1, c1 = min(h - 1, cr - hh // 2 + hh), min(w - 1, cc - ww // 2 + ww)
            mask = np.ones((r1 - r0, c1 - c0), dtype=bool)
        else:
            ra, rb = rng.uniform(lo / 2, hi / 2, size=2) + 0.5
            theta = rng.uniform(0.0, math.pi)
            ext = math.ceil(max(ra, rb))
            r0, c0 = max(1, cr - ext), max(1, cc - ext)
            r1, c1 = min(h - 1, cr + ext + 1), min(w - 1, cc + ext + 1)
            y, x = np.ogrid[r0 - cr : r1 - cr, c0 - cc : c1 - cc]
            u = x * math.cos(theta) + y * math.sin(theta)
            v = -x * math.sin(theta) + y * math.cos(theta)
            mask = (u / ra) ** 2 + (v / rb) ** 2 <= 1.0
        window = occ[r0:r1, c0:c1]
        filled += int(np.count_nonzero(mask & ~window))
        window |= mask
    return occ


def random_obstacles(
    size: int | tuple[int, int] = 100,
    seed: int = 0,
    density: float | None = None,
    *,
    obstacle: tuple[int, int] = (2, 12),
    name: str | None = None,
) -> GridMap:
    """Random rectangles and ellipses on open ground (default 100x100, 15-25 % obstacles).

    ``density``: share of the interior covered by obstacles; ``None`` draws it uniformly
    from [0.15, 0.25] with the map's own generator. ``obstacle``: (min, max) obstacle side
    in cells (shrunk on tiny maps). A drawn map is kept only if at least 90 % of its free
    cells are reachable from the start; otherwise it is redrawn from the same generator
    (deterministic), and after 30 tries the best one is kept if it reaches 50 %.
    """
    h, w = _size_hw(size, "random map")
    seed = _check_seed(seed)
    rng = np.random.default_rng(seed)
    if density is None:
        density = float(rng.uniform(0.15, 0.25))
    if (
        isinstance(density, bool)
        or not isinstance(density, int | float)
        or not 0.0 <= density <= 0.5
    ):
        raise InputError(f"obstacle density must be a number in [0, 0.5], got {density!r}")
    lo = _check_int(obstacle[0], 1, MAX_SIDE, "smallest obstacle side")
    hi = _check_int(obstacle[1], lo, MAX_SIDE, "largest obstacle side")
    cap = max(1, (min(h, w) - 2) // 3)
    lo, hi = min(lo, cap), min(hi, cap)
    name = name or f"random-{h}x{w}-s{seed}"
    best: tuple[float, np.ndarray, tuple[int, int]] | None = None
    for _ in range(30):
        occ = _draw_obstacles(h, w, float(density), lo, hi, rng)
        if not (~occ).any():
            continue
        start = default_start(occ, name)
        share = _reach_share(occ, start)
        if best is None or share > best[0]:
            best = (share, occ, start)
        if share >= 0.9:
            break
    if best is None or best[0] < 0.5:
        raise InputError(
            f"random map {name!r} with density {density} is too cluttered to explore; use a lower density"
        )
    return GridMap(best[1], best[2], name=name)


def _reach_share(occ: np.ndarray, start: tuple[int, int]) -> float:
    labels, _ = free_components(~occ)
    return float(np.count_nonzero(labels == labels[start]) / np.count_nonzero(labels))


def maze(
    size: int | tuple[int, int] = 100,
    seed: int = 0,
    corridor: int = 6,
    *,
    wall: int = 2,
    name: str | None = None,
) -> GridMap:
    """A perfect maze (one path between any two places) with corridors 6 cells wide.

    ``corridor``: passage width in cells (default 6), ``wall``: wall thickness. Depth-first
    backtracking on a lattice of maze cells of pitch ``corridor + wall``; the lattice is
    centred and the spare rim is wall. Default 100x100: 12x12 maze cells, about 30 % wall.
    """
    h, w = _size_hw(size, "maze")
    seed = _check_seed(seed)
    corridor = _check_int(corridor, 1, MAX_SIDE, "maze corridor width")
    wall = _check_int(wall, 1, MAX_SIDE, "maze wall thickness")
    pitch = corridor + wall
    nr, nc = (h - wall) // pitch, (w - wall) // pitch
    if nr < 2 or nc < 2:
        raise InputError(
            f"a {h}x{w} maze with corridor {corridor} and wall {wall} has fewer than 2x2 maze cells; "
            "use a larger size or a narrower corridor"
        )
    rng = np.random.default_rng(seed)
    # lattice image: odd (row, col) = maze cells, even = walls between them
    lat = np.ones((2 * nr + 1, 2 * nc + 1), dtype=bool)
    lat[1::2, 1::2] = False
    visited = np.zeros((nr, nc), dtype=bool)
    u = rng.random(2 * nr * nc + 1)
    k = 0
    first = (int(rng.integers(nr)), int(rng.integers(nc)))
    stack = [first]
    visited[first] = True
    while stack:
        r, c = stack[-1]
        options = [
            (r + dr, c + dc)
            for dr, dc in ((-1, 0), (0, 1), (1, 0), (0, -1))
            if 0 <= r + dr < nr and 0 <= c + dc < nc and not visited[r + dr, c + dc]
        ]
        if not options:
            stack.pop()
            continue
        nxt = options[min(int(u[k] * len(options)), len(options) - 1)]
        k += 1
        visited[nxt] = True
        lat[r + nxt[0] + 1, c + nxt[1] + 1] = False  # the wall between the two cells
        stack.append(nxt)
    rows = np.where(np.arange(2 * nr + 1) % 2 == 1, corridor, wall)
    cols = np.where(np.arange(2 * nc + 1) % 2 == 1, corridor, wall)
    body = np.repeat(np.repeat(lat, rows, axis=0), cols, axis=1)
    occ = np.ones((h, w), dtype=bool)
    r0, c0 = (h - body.shape[0]) // 2, (w - body.shape[1]) // 2
    occ[r0 : r0 + body.shape[0], c0 : c0 + body.shape[1]] = body
    name = name or f"maze-{h}x{w}-s{seed}"
    return GridMap(_close_border(occ), default_start(occ, name), name=name)


def _layout_axis(
    length: int, block: int, corridor: int, min_box: int, rng: np.random.Generator
) -> list[tuple[int, int]]:
    """Split [0, length) into wall boxes ``(first, last)`` (inclusive) separated by corridors.

    The first box starts at 0 and the last ends at ``length - 1`` (the map's border walls).
    """
    k = max(1, round((length + corridor) / (block + corridor)))
    while k > 1 and (length - (k - 1) * corridor) // k < min_box:
        k -= 1
    avail = length - (k - 1) * corridor
    parts = [avail // k + (1 if i < avail % k else 0) for i in range(k)]
    base = min(parts)
    jitter = max(0, min(base // 6, (base - min_box) // 2))
    for i in range(k - 1):
        shift = int(rng.integers(-jitter, jitter + 1)) if jitter else 0
        parts[i] += shift
        parts[i + 1] -= shift
    boxes, pos = [], 0
    for p in parts:
        boxes.append((pos, pos + p - 1))
        pos += p + corridor
    return boxes


def _split_rooms(
    occ: np.ndarray,
    region: tuple[int, int, int, int],
    rng: np.random.Generator,
    room_min: int,
    room_max: int,
    door: int,
) -> list[tuple[int, int, int, int]]:
    """Binary space partition of a walled region (rows r0..r1-1, cols c0..c1-1 free) into
    rooms by 1-cell walls, each with one ``door``-wide gap. A new wall never lands in a door
    of the walls it meets, so all rooms of the region stay connected. Returns the rooms."""
    rooms = []
    todo = [(region, frozenset(), frozenset())]  # region, rows and cols taken by doors
    while todo:
        (r0, r1, c0, c1), bad_rows, bad_cols = todo.pop()
        hh, ww = r1 - r0, c1 - c0
        if max(hh, ww) <= room_max:
            rooms.append((r0, r1, c0, c1))
            continue
        axes = ["v", "h"] if ww > hh or (ww == hh and rng.random() < 0.5) else ["h", "v"]
        done = False
        for axis in axes:
            lo_, hi_, bad = (c0, c1, bad_cols) if axis == "v" else (r0, r1, bad_rows)
            cand = [p for p in range(lo_ + room_min, hi_ - room_min) if p not in bad]
            if not cand:
                continue
            p = cand[int(rng.integers(len(cand)))]
            if axis == "v":
                q = r0 + int(rng.integers(0, hh - door + 1))
                occ[r0:r1, p] = True
                occ[q : q + door, p] = False
                rows = bad_rows | frozenset(range(q, q + door))
                todo += [((r0, r1, c0, p), rows, bad_cols), ((r0, r1, p + 1, c1), rows, bad_cols)]
            else:
                q = c0 + int(rng.integers(0, ww - door + 1))
                occ[p, c0:c1] = True
                occ[p, q : q + door] = False
                cols = bad_cols | frozenset(range(q, q + door))
                todo += [((r0, p, c0, c1), bad_rows, cols), ((p + 1, r1, c0, c1), bad_rows, cols)]
            done = True
            break
        if not done:
            rooms.append((r0, r1, c0, c1))
    return rooms


def office(
    size: int | tuple[int, int] = 100,
    seed: int = 0,
    *,
    corridor: int = 5,
    door: int = 3,
    block: int = 32,
    name: str | None = None,
) -> GridMap:
    """An office floor: a grid of corridors between blocks of rooms with doors.

    Blocks of about ``block`` cells a side (jittered) are separated by ``corridor``-wide
    corridors that run the full map; each block is split by 1-cell walls into rooms of
    6..16 cells a side. Every inner wall has one ``door``-wide gap and every room on a
    corridor has a door onto it, so all free space is connected. Default 100x100:
    3x3 blocks, about 30 rooms, about 15 % wall.
    """
    h, w = _size_hw(size, "office")
    seed = _check_seed(seed)
    corridor = _check_int(corridor, 3, MAX_SIDE, "office corridor width")
    door = _check_int(door, 3, 64, "office door width")
    block = _check_int(block, 12, MAX_SIDE, "office block size")
    room_min, room_max = max(6, door + 2), max(16, 2 * door + 4)
    rng = np.random.default_rng(seed)
    occ = np.zeros((h, w), dtype=bool)
    row_boxes = _layout_axis(h, block, corridor, room_min + 2, rng)
    col_boxes = _layout_axis(w, block, corridor, room_min + 2, rng)
    for br0, br1 in row_boxes:
        for bc0, bc1 in col_boxes:
            occ[br0 : br1 + 1, [bc0, bc1]] = True
            occ[[br0, br1], bc0 : bc1 + 1] = True
            rooms = _split_rooms(occ, (br0 + 1, br1, bc0 + 1, bc1), rng, room_min, room_max, door)
            for r0, r1, c0, c1 in rooms:
                _corridor_doors(occ, (r0, r1, c0, c1), (br0, br1, bc0, bc1), (h, w), door, rng)
    occ = _close_border(occ)
    name = name or f"office-{h}x{w}-s{seed}"
    return GridMap(occ, default_start(occ, name), name=name)


def _corridor_doors(
    occ: np.ndarray,
    room: tuple[int, int, int, int],
    box: tuple[int, int, int, int],
    hw: tuple[int, int],
    door: int,
    rng: np.random.Generator,
) -> None:
    """Open a door from ``room`` onto each corridor its block wall faces: one for sure, more
    with probability 0.35."""
    r0, r1, c0, c1 = room
    br0, br1, bc0, bc1 = box
    h, w = hw
    sides = []  # (wall is a row?, wall index, span start, span end)
    if r0 - 1 == br0 and br0 > 0:
        sides.append((True, br0, c0, c1))
    if r1 == br1 and br1 < h - 1:
        sides.append((True, br1, c0, c1))
    if c0 - 1 == bc0 and bc0 > 0:
        sides.append((False, bc0, r0, r1))
    if c1 == bc1 and bc1 < w - 1:
        sides.append((False, bc1, r0, r1))
    sides = [s for s in sides if s[3] - s[2] >= door]
    if not sides:
        return
    sure = int(rng.integers(len(sides)))
    for i, (is_row, at, a, b) in enumerate(sides):
        if i != sure and rng.random() >= 0.35:
            continue
        q = a + int(rng.integers(0, b - a - door + 1))
        if is_row:
            occ[at, q : q + door] = False
        else:
            occ[q : q + door, at] = False


def map_set(split: Literal["train", "val", "test"], n: int = 50, size: int = 100) -> list[GridMap]:
    """The paper's protocol: ``n`` random-obstacle maps per split; train map K has seed K,
    test map K seed 10000 + K, validation map K seed 20000 + K, so no two sets share a
    seed. Names ``train-007``."""
    n = _check_int(n, 1, SET_SIZE_MAX, "map set size")
    return [set_map(split, k, size) for k in range(n)]


def set_map(split: Literal["train", "val", "test"], k: int, size: int = 100) -> GridMap:
    """The ``k``-th map of a map set (see :func:`map_set`)."""
    if split not in SPLITS:
        raise InputError(f"map set must be 'train', 'val' or 'test', got {split!r}")
    k = _check_int(k, 0, SET_SIZE_MAX - 1, f"{split} map index")
    seed = {"train": 0, "val": VAL_SEED_OFFSET, "test": TEST_SEED_OFFSET}[split] + k
    return random_obstacles(size, seed, name=f"{split}-{k:03d}")


def episode_map(envs: str, k: int, size: int | None = None) -> GridMap:
    """Map ``k`` of a map set (``train``/``val``/``test``), else generator ``envs``'s map of
    seed ``k``: episode K of ``swarm eval --envs ENVS --seed S`` is ``episode_map(ENVS, K)`` for
    a set and ``episode_map(ENVS, S + K)`` for a generator."""
    if envs in SPLITS:
        return set_map(envs, k, 100 if size is None else size)  # type: ignore[arg-type]
    return make_map(envs, seed=k, size=size)


GENERATORS: dict[str, Callable[..., GridMap]] = {
    "random": random_obstacles,
    "maze": maze,
    "office": office,
}
"""Map generators by name; each is called as ``fn(size=..., seed=...)``."""


def describe_generators() -> list[tuple[str, str]]:
    """(name, one-line description) of each generator, from its docstring."""
    return [(name, (fn.__doc__ or "").strip().splitlines()[0]) for name, fn in GENERATORS.items()]


def _spec_names() -> str:
    return f"{', '.join(GENERATORS)}, std, floorplan, train:K, val:K, test:K (K in 0..{SET_SIZE_MAX - 1}) or a PNG/PGM/YAML/NPY file path"


def map_files(spec: str) -> list[Path]:
    """The files map ``spec`` reads, resolved: none for a generator, ``std`` or a map set (a
    file of that name is not read), else the file and a ROS yaml's image (if it names one)."""
    text = os.fspath(spec).strip()
    if text in GENERATORS or text == "std" or (":" in text and text.partition(":")[0] in SPLITS):
        return []
    p = EXAMPLE_FLOORPLAN if text == "floorplan" else Path(text)
    if not p.is_file():
        return []
    out = [p.resolve()]
    if p.suffix.lower() in YAML_SUFFIXES:
        import yaml

        try:
            image = Path(str(yaml.safe_load(p.read_text(encoding="utf-8")).get("image", "")))
        except Exception:  # not a map yaml: loading it says what is wrong
            return out
        out.append((image if image.is_absolute() else p.parent / image).resolve())
    return out


def takes_size(spec: str) -> bool:
    """True for the specs that a size applies to: generators and map sets (not ``std``, files)."""
    text = os.fspath(spec).strip() if isinstance(spec, str | os.PathLike) else ""
    split, sep, _ = text.partition(":")
    return text in GENERATORS or bool(sep and split in SPLITS)


def make_map(spec: str, seed: int = 0, size: int | tuple[int, int] | None = None) -> GridMap:
    """A map from a spec: a generator name, ``std``, ``train:K``/``val:K``/``test:K``, ``floorplan``
    or a file path. ``size`` (default 100) applies to generators and map sets only."""
    if not isinstance(spec, str | os.PathLike):
        raise InputError(
            f"map spec must be a string, got {type(spec).__name__}; use one of {_spec_names()}"
        )
    text = os.fspath(spec).strip()
    if text in GENERATORS:
        return GENERATORS[text](size=100 if size is None else size, seed=seed)
    if text == "std":
        if size not in (None, 100, (100, 100)):
            raise InputError(
                "map 'std' is the standard 100x100 scenario; drop the size or use map 'random'"
            )
        return random_obstacles(100, seed, name=f"std-s{_check_seed(seed)}")
    split, sep, index = text.partition(":")
    if sep and split in SPLITS:
        if not (index.isascii() and index.isdigit()):
            raise InputError(
                f"map spec {text!r} needs an index, e.g. {split}:7 (0..{SET_SIZE_MAX - 1})"
            )
        return set_map(split, int(index), 100 if size is None else size)  # type: ignore[arg-type]
    suffixes = IMAGE_SUFFIXES | YAML_SUFFIXES | {".npy"}
    is_file = text == "floorplan" or Path(text).suffix.lower() in suffixes
    if text == "":
        raise InputError(f"empty map spec; use one of {_spec_names()}")
    if is_file or os.sep in text or Path(text).exists():
        if text != "floorplan" and not Path(text).exists():
            raise InputError(f"map file {text!r} not found; {_FILE_HINT}")
        if size is not None:
            what = "the shipped floor plan 'floorplan'" if text == "floorplan" else f"map file {text!r}"
            raise InputError(f"a size applies to generated maps, not to {what}; drop the size")
        return load_map(EXAMPLE_FLOORPLAN if text == "floorplan" else text)
    raise InputError(f"unknown map {text!r}; use one of {_spec_names()}")


# --------------------------------------------------------------------------------------
# Loaders
# --------------------------------------------------------------------------------------


def load_map(path: str | os.PathLike[str], start: tuple[int, int] | None = None) -> GridMap:
    """Load a map file: an image (dark = wall, light = free, ROS thresholds), a ROS
    map_server YAML (image + thresholds + negate), or a 2-D ``.npy`` (nonzero = wall, so a
    ROS OccupancyGrid's 0 / 100 / -1 become free / wall / wall). The border ring becomes
    wall. ``start`` defaults to :func:`default_start`."""
    p = Path(path)
    if p.is_dir():
        raise InputError(f"map {str(p)!r} is a folder, not a map file; {_FILE_HINT}")
    if p.exists() and not p.is_file():  # a FIFO, a device: there, but nothing to read a map from
        raise InputError(f"map file {str(p)!r} is not a regular file; {_FILE_HINT}")
    if not p.is_file():
        raise InputError(f"map file {str(p)!r} not found; {_FILE_HINT}")
    check_readable(p, "map file")
    suffix = p.suffix.lower()
    resolution, origin = 1.0, (0.0, 0.0, 0.0)
    if suffix in YAML_SUFFIXES:
        occ, resolution, origin = _load_ros_yaml(p)
    elif suffix == ".npy":
        occ = _load_npy(p)
    elif suffix in IMAGE_SUFFIXES:
        occ = _classify(
            _read_image(p, p.name), False, ROS_OCCUPIED_THRESH, ROS_FREE_THRESH, "trinary"
        )
    else:
        raise InputError(
            f"map file {p.name!r} has an unsupported type {suffix or '(none)'!r}; {_FILE_HINT}"
        )
    name = p.stem
    _check_side(occ.shape[0], occ.shape[1], p.name)
    occ = _close_border(np.array(occ, dtype=bool))
    start = default_start(occ, p.name) if start is None else start
    return GridMap(occ, start, name=name, resolution=resolution, origin=origin)


def _declared_size(data: bytes) -> tuple[int, int] | None:
    """(height, width) as a PNG's IHDR or a PGM/PPM header declares them, None for another
    format or a header that does not parse (the decoder then says what is wrong)."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR" and len(data) >= 24:
        return int.from_bytes(data[20:24], "big"), int.from_bytes(data[16:20], "big")
    if data[:1] == b"P" and data[1:2] in (b"2", b"3", b"5", b"6"):
        fields = _netpbm_fields(data, 2)
        if fields is not None:
            return fields[1], fields[0]
    if data[:2] == b"\xff\xd8":
        return _jpeg_size(data)
    return None


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(height, width) as a JPEG's frame header (its first SOF segment) declares them, None
    where the segments before it do not parse or it declares no height (the decoder then says
    what is wrong)."""
    i, n = 2, len(data)
    while i + 4 <= n and data[i] == 0xFF:
        marker = data[i + 1]
        if marker == 0xFF:  # a fill byte before the marker
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:  # no length field
            i += 2
            continue
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # SOF0..SOF15, not DHT/JPG/DAC
            if i + 9 > n:
                return None
            h, w = int.from_bytes(data[i + 5 : i + 7], "big"), int.from_bytes(data[i + 7 : i + 9], "big")
            return (h, w) if h else None  # height 0: given later (DNL)
        if marker == 0xDA or length < 2:  # a scan before any frame header, or a broken length
            return None
        i += 2 + length
    return None


def _netpbm_fields(data: bytes, count: int) -> list[int] | None:
    """The first ``count`` numbers of a PGM/PPM header after its magic: whitespace between
    them, a ``#`` comment running to the end of its line (``\n`` or ``\r``); None if the
    header ends or holds anything else first (the decoder then says what is wrong)."""
    out: list[int] = []
    i, n = 2, len(data)
    while len(out) < count:
        while i < n and data[i] in b" \t\n\r\v\f":
            i += 1
        if i < n and data[i] == ord("#"):
            while i < n and data[i] not in b"\n\r":
                i += 1
            continue
        j = i
        while j < n and 48 <= data[j] <= 57:
            j += 1
        if j in (i, n) or data[j] not in b" \t\n\r\v\f#":  # no digits, or a number the file cuts
            return None
        out.append(int(data[i:j]))
        i = j
    return out


def _read_image(p: Path, label: str) -> np.ndarray:
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise InputError(
            f"cannot read map image {label!r} ({exc.strerror or exc}); check the path and permissions"
        ) from None
    if _is_preview(data[:128]):  # scaled and with the start drawn on: 40x40 cells loaded as 600x600
        raise InputError(f"map image {label!r} is a preview that `swarm maps --preview` drew (several pixels a cell, "
                         "the start a red disc), not a map; pass the map it shows (its name says which, e.g. "
                         "random-40x40-s0.png is --map random --size 40 --seed 0)")
    declared = _declared_size(data)
    if declared is not None:  # before decoding: a small file can declare gigapixels
        _check_side(*declared, label)
    elif not data.startswith(IMAGE_MAGIC):  # OpenCV decodes by content: a 38-byte WebP took 4.7 GB
        raise InputError(f"map image {label!r} is not a readable image (not PNG, PGM/PPM/PBM, BMP, JPEG or TIFF "
                         "data); save it as an 8-bit grayscale PNG or PGM")
    log = cv2.utils.logging
    level = log.getLogLevel()
    log.setLogLevel(log.LOG_LEVEL_SILENT)  # OpenCV would log a broken file to stderr
    said: list[str] = []
    try:
        with _decoder_stderr(said):  # libpng and libjpeg write their complaints there themselves
            img = (
                cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_GRAYSCALE)
                if data
                else None
            )
    except cv2.error:
        img = None
    finally:
        log.setLogLevel(level)
    text = "".join(said)
    damage = [ln.strip() for ln in text.splitlines() if ln.strip().startswith(DECODER_DAMAGE)]
    rest = "".join(ln for ln in text.splitlines(keepends=True) if not ln.strip().startswith(DECODER_DAMAGE))
    if rest.strip():  # warnings (an sRGB profile libpng dislikes), or another thread's lines: not ours to keep
        import sys

        sys.stderr.write(rest if rest.endswith("\n") else rest + "\n")
    why = " ".join(" ".join(damage).split())[:160]
    if img is None or img.ndim != 2 or img.size == 0:
        raise InputError(
            f"map image {label!r} is not a readable image{f' ({why})' if why else ''}; save it as an 8-bit "
            "grayscale PNG or PGM"
        )
    if why:  # decoded all the same, from damaged data (a JPEG with bytes missing): not the map it was
        raise InputError(f"map image {label!r} is damaged ({why}); save it again as an 8-bit grayscale PNG or PGM")
    return img


DECODER_DAMAGE = ("libpng error", "Corrupt JPEG data", "Premature end of JPEG", "Invalid JPEG", "Not a JPEG")
"""How the image libraries' own stderr lines begin when the data is damaged (a warning, such
as libpng's about an sRGB profile, is passed on to stderr and the map loads)."""


def _decoder_stderr(said: list[str]):
    """A context manager that takes what is written to file descriptor 2 meanwhile (the image
    libraries' own messages) into ``said`` instead of the terminal. The redirection is the
    whole process's: the caller writes back what is not the decoder's complaint."""
    import contextlib
    import sys
    import tempfile

    @contextlib.contextmanager
    def cm():
        with contextlib.suppress(Exception):
            sys.stderr.flush()
        try:
            saved = os.dup(2)
        except OSError:  # no stderr at all: nothing to take
            yield
            return
        with tempfile.TemporaryFile() as tmp:
            os.dup2(tmp.fileno(), 2)
            try:
                yield
            finally:
                os.dup2(saved, 2)
                os.close(saved)
                tmp.seek(0)
                said.append(tmp.read(4096).decode("utf-8", "replace"))

    return cm()


def _classify(
    img: np.ndarray, negate: bool, occupied_thresh: float, free_thresh: float, mode: str
) -> np.ndarray:
    """ROS map_server semantics; returns True where the cell is not free (wall or unknown).

    trinary/scale: ``p = (255 - x) / 255`` (``x / 255`` if negate); free iff ``p < free_thresh``
    (``p > occupied_thresh`` is wall, anything between is unknown). raw: the pixel value is the
    occupancy 0..100 and only 0 is free.
    """
    if mode == "raw":
        return img != 0
    x = img.astype(np.float64)
    p = x / 255.0 if negate else (255.0 - x) / 255.0
    return ~(p < free_thresh)


def _yaml_loader():
    """PyYAML's safe loader, reading as floats also the numbers with an exponent that YAML 1.1
    takes for strings (``5e-2``, ``1e-05``, ``1.0e5``): YAML 1.2 and ROS map_server (yaml-cpp)
    read them as numbers, and :func:`save_ros_map` writes such values as Python does."""
    import re

    import yaml

    class Loader(yaml.SafeLoader):
        pass

    Loader.add_implicit_resolver("tag:yaml.org,2002:float",
                                 re.compile(r"^[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)[eE][-+]?[0-9]+$"),
                                 list("-+0123456789."))
    return Loader


def _yaml_error(exc: Exception) -> str:
    problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
    mark = getattr(exc, "problem_mark", None)
    return f"{problem} at line {mark.line + 1}" if mark is not None else str(problem)


def _number(doc: dict[str, Any], key: str, label: str) -> float:
    value = doc[key]
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise InputError(f"map yaml {label!r}: {key} must be a number, got {value!r}")
    return float(value)


def _load_ros_yaml(p: Path) -> tuple[np.ndarray, float, tuple[float, float, float]]:
    import yaml

    label = p.name
    try:
        doc = yaml.load(p.read_text(encoding="utf-8"), Loader=_yaml_loader())  # a SafeLoader
    except yaml.YAMLError as exc:
        raise InputError(
            f"map yaml {label!r} is not valid YAML ({_yaml_error(exc)}); fix its syntax"
        ) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read map yaml {label!r} ({exc}); save it as UTF-8 text") from None
    if not isinstance(doc, dict):
        raise InputError(
            f"map yaml {label!r} must be a mapping with keys image, resolution, occupied_thresh, free_thresh"
        )
    missing = [k for k in ("image", "resolution", "occupied_thresh", "free_thresh") if k not in doc]
    if missing:
        raise InputError(
            f"map yaml {label!r} lacks key(s) {', '.join(missing)}; add them as ROS map_server does"
        )
    image = doc["image"]
    if not isinstance(image, str) or not image.strip():
        raise InputError(f"map yaml {label!r}: image must be a file name, got {image!r}")
    resolution = _number(doc, "resolution", label)
    if resolution <= 0:
        raise InputError(
            f"map yaml {label!r}: resolution must be > 0 metres per cell, got {resolution}"
        )
    occ_t = _number(doc, "occupied_thresh", label)
    free_t = _number(doc, "free_thresh", label)
    if not (0.0 <= free_t < occ_t <= 1.0):
        raise InputError(
            f"map yaml {label!r}: thresholds must satisfy 0 <= free_thresh < occupied_thresh <= 1, "
            f"got free_thresh={free_t} occupied_thresh={occ_t}; ROS defaults are 0.196 and 0.65"
        )
    negate = doc.get("negate", 0)
    if negate not in (0, 1) or isinstance(negate, float):
        raise InputError(f"map yaml {label!r}: negate must be 0 or 1, got {negate!r}")
    mode = doc.get("mode", "trinary")
    if mode not in ("trinary", "scale", "raw"):
        raise InputError(f"map yaml {label!r}: mode must be trinary, scale or raw, got {mode!r}")
    origin = doc.get("origin", [0.0, 0.0, 0.0])
    if (
        not isinstance(origin, list | tuple)
        or len(origin) not in (2, 3)
        or not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in origin)
    ):
        raise InputError(f"map yaml {label!r}: origin must be [x, y, yaw] finite numbers, got {origin!r}")
    origin3 = (float(origin[0]), float(origin[1]), float(origin[2]) if len(origin) == 3 else 0.0)
    img_path = Path(image)
    if not img_path.is_absolute():
        img_path = p.parent / img_path
    if img_path.is_dir():
        raise InputError(f"map yaml {label!r}: image {image!r} is a folder ({str(img_path)!r}); "
                         "fix 'image' to name the map's picture")
    if img_path.exists() and not img_path.is_file():
        raise InputError(f"map yaml {label!r}: image {image!r} is not a regular file ({str(img_path)!r}: a device or "
                         "a pipe); fix 'image' to name the map's picture")
    if not img_path.is_file():
        raise InputError(
            f"map yaml {label!r}: image {image!r} not found at {str(img_path)!r}; fix 'image' (relative to the yaml's folder)"
        )
    check_readable(img_path, f"map yaml {label!r}: image")
    img = _read_image(img_path, img_path.name)
    return _classify(img, bool(negate), occ_t, free_t, mode), resolution, origin3


def _npy_declared_shape(p: Path) -> tuple | None:
    """The shape a .npy file's header declares, None where it does not parse (np.load then says
    what is wrong)."""
    from numpy.lib import format as npformat

    try:
        with open(p, "rb") as f:
            version = npformat.read_magic(f)
            read = {(1, 0): npformat.read_array_header_1_0, (2, 0): npformat.read_array_header_2_0}.get(version)
            return None if read is None else tuple(read(f, max_header_size=100_000)[0])
    except (OSError, ValueError, EOFError, SyntaxError):
        return None


def _load_npy(p: Path) -> np.ndarray:
    shape = _npy_declared_shape(p)
    if shape is not None and len(shape) == 2 and max(shape) > MAX_SIDE:  # before reading: a sparse file can
        _check_side(int(shape[0]), int(shape[1]), p.name)  # declare gigabytes (the rest is said after reading)
    try:
        arr = np.load(p, allow_pickle=False)
    except ValueError as exc:
        if str(exc).startswith("Object arrays"):  # numpy refuses to unpickle one, rightly
            raise InputError(f"map file {p.name!r} holds Python objects, not numbers; save a bool or integer "
                             "array with numpy.save") from None
        raise InputError(
            f"map file {p.name!r} is not a readable .npy array (ValueError); save it with numpy.save"
        ) from None
    except (OSError, EOFError) as exc:
        raise InputError(
            f"map file {p.name!r} is not a readable .npy array ({type(exc).__name__}); save it with numpy.save"
        ) from None
    if not isinstance(arr, np.ndarray):
        raise InputError(
            f"map file {p.name!r} holds several arrays; save one 2-D array with numpy.save"
        )
    if arr.ndim != 2:
        raise InputError(f"map array in {p.name!r} has shape {arr.shape}; it must be 2-D (H, W)")
    if not (
        arr.dtype == np.bool_
        or np.issubdtype(arr.dtype, np.integer)
        or np.issubdtype(arr.dtype, np.floating)
    ):
        raise InputError(
            f"map array in {p.name!r} has dtype {arr.dtype}; use bool or integers (nonzero = wall)"
        )
    return arr != 0


# --------------------------------------------------------------------------------------
# Writers
# --------------------------------------------------------------------------------------


def save_ros_map(
    grid: GridMap,
    yaml_path: str | os.PathLike[str],
    *,
    negate: bool = False,
    image_suffix: str = ".pgm",
) -> Path:
    """Write ``grid`` as a ROS map_server pair: ``<stem><image_suffix>`` (free 254, wall 0)
    next to ``yaml_path``. Returns the YAML's path; :func:`load_map` reads it back."""
    yp = Path(yaml_path)
    img = np.where(grid.occupied, ROS_OCCUPIED, ROS_FREE).astype(np.uint8)
    if negate:
        img = 255 - img
    image = yp.with_suffix(image_suffix)
    text = (
        f"image: {image.name}\n"
        f"resolution: {grid.resolution!r}\n"
        f"origin: [{grid.origin[0]!r}, {grid.origin[1]!r}, {grid.origin[2]!r}]\n"
        f"negate: {int(negate)}\n"
        f"occupied_thresh: {ROS_OCCUPIED_THRESH}\n"
        f"free_thresh: {ROS_FREE_THRESH}\n"
    )
    _imwrite(image, img)
    try:
        yp.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise InputError(
            f"cannot write map yaml {str(yp)!r} ({exc.strerror or exc}); check the folder exists"
        ) from None
    return yp


def _imwrite(path: Path, img: np.ndarray) -> None:
    try:
        ok = cv2.imwrite(str(path), img)
    except cv2.error:
        ok = False
    if not ok:
        raise InputError(
            f"cannot write image {str(path)!r}; check the folder exists and the name ends in .png or .pgm"
        )


PREVIEW_TEXT = b"Software\0swarm maps --preview"
"""The PNG text chunk (keyword, NUL, text) a preview carries, so that ``swarm maps
--preview`` replaces its own earlier previews and no other file."""


def _with_text_chunk(png: bytes, text: bytes) -> bytes:
    """``png`` with a ``tEXt`` chunk of ``text`` right after its IHDR chunk."""
    import struct
    import zlib

    ihdr_end = 8 + 4 + 4 + 13 + 4  # the signature, then IHDR's length, type, 13 bytes and CRC
    chunk = struct.pack(">I", len(text)) + b"tEXt" + text + struct.pack(">I", zlib.crc32(b"tEXt" + text))
    return png[:ihdr_end] + chunk + png[ihdr_end:]


def is_preview_png(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a PNG that :func:`save_preview_png` wrote."""
    try:
        with open(path, "rb") as f:
            head = f.read(128)
    except OSError:
        return False
    return _is_preview(head)


def _is_preview(head: bytes) -> bool:
    """Whether a file's first 128 bytes are those of a :func:`save_preview_png` PNG."""
    return head.startswith(b"\x89PNG\r\n\x1a\n") and b"tEXt" + PREVIEW_TEXT in head


def save_preview_png(
    grid: GridMap,
    path: str | os.PathLike[str],
    belief: np.ndarray | None = None,
    *,
    scale: int | None = None,
) -> Path:
    """Write a PNG of ``grid``: walls black, reachable free white, unreachable free light
    grey, the start a red disc. ``belief`` ((H, W) uint8 codes of :mod:`worldsim.grid`:
    0 unknown, 1 free, 2 occupied) dims the cells still unknown. ``scale`` (pixels per cell)
    defaults to about 600 pixels on the longer side. Returns the path."""
    p = Path(path)
    if p.suffix.lower() != ".png":
        raise InputError(f"preview file {str(p)!r} must end in .png")
    h, w = grid.shape
    img = np.full((h, w, 3), 255, dtype=np.uint8)
    img[~grid.occupied & ~grid.reachable()] = (215, 215, 215)
    img[grid.occupied] = (0, 0, 0)
    if belief is not None:
        b = np.asarray(belief)
        if b.shape != (h, w):
            raise InputError(f"belief has shape {b.shape}; it must match the map's {(h, w)}")
        unknown = b == 0
        img[unknown] = (img[unknown] // 2 + 64).astype(np.uint8)
    s = (
        max(1, round(600 / max(h, w)))
        if scale is None
        else _check_int(scale, 1, 64, "preview scale")
    )
    img = np.repeat(np.repeat(img, s, axis=0), s, axis=1)
    r, c = grid.start
    radius = max(2, round(1.5 * s))
    cv2.circle(img, (int(c * s + s // 2), int(r * s + s // 2)), radius, (0, 0, 255), thickness=-1)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise InputError(f"cannot encode the preview {str(p)!r} as PNG ({img.shape[1]}x{img.shape[0]} pixels)")
    try:
        p.write_bytes(_with_text_chunk(buf.tobytes(), PREVIEW_TEXT))
    except OSError as exc:
        raise InputError(f"cannot write image {str(p)!r} ({exc.strerror or exc}); check the folder exists "
                         "and is writable") from None
    return p


def _example_floorplan() -> GridMap:
    """The shipped example: a 184x284 office inside an 8-cell rim of unknown, 0.05 m/cell."""
    inner = office((184, 284), seed=7)
    occ = np.ones((200, 300), dtype=bool)
    occ[8:192, 8:292] = inner.occupied
    return GridMap(occ, default_start(occ, "floorplan"), name="floorplan", resolution=0.05)


def _write_example_floorplan(folder: Path) -> Path:
    """Regenerate ``worldsim/data/floorplan.{pgm,yaml}`` (unknown rim as ROS grey 205)."""
    grid = _example_floorplan()
    yp = save_ros_map(grid, folder / "floorplan.yaml")
    img = np.where(grid.occupied, ROS_OCCUPIED, ROS_FREE).astype(np.uint8)
    rim = np.ones(grid.shape, dtype=bool)
    rim[8:192, 8:292] = False
    img[rim] = ROS_UNKNOWN
    _imwrite(yp.with_suffix(".pgm"), img)
    return yp

"""worldsim.kernels: the C and numba backends give identical results, and the choice of
backend is checked (each backend is also held to the slow twins in test_grid, test_sensing,
test_comm and test_goals, which run once per backend)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import backend_missing

from worldsim import kernels
from worldsim.config import SensorConfig
from worldsim.errors import InputError
from worldsim.sensing import ray_table

pytestmark = pytest.mark.timeout(60)



@pytest.fixture
def both():
    for name in ("c", "numba"):
        backend_missing(name)


def _map(rng, h=40, w=50, p=0.3):
    return rng.random((h, w)) < p


@pytest.mark.usefixtures("both")
@pytest.mark.parametrize("seed", range(8))
def test_bfs_and_paths_agree(seed: int) -> None:
    rng = np.random.default_rng(seed)
    passable = ~_map(rng)
    sources = rng.integers(-2, 52, size=(int(rng.integers(0, 4)), 2)).astype(np.int32)
    for max_dist in (-1, 0, 3, 17):
        c = kernels.bfs(passable, sources, max_dist, which="c")
        n = kernels.bfs(passable, sources, max_dist, which="numba")
        np.testing.assert_array_equal(c, n)
    reach = np.argwhere(c >= 0)
    for g in reach[rng.permutation(len(reach))[:10]]:
        np.testing.assert_array_equal(kernels.extract(c, passable, int(g[0]), int(g[1]), which="c"),
                                      kernels.extract(c, passable, int(g[0]), int(g[1]), which="numba"))


@pytest.mark.usefixtures("both")
@pytest.mark.parametrize("seed", range(5))
def test_los_nearest_and_scan_agree(seed: int) -> None:
    rng = np.random.default_rng(seed)
    occ = _map(rng, p=0.15)
    pos = rng.integers(0, 40, size=(6, 2)).astype(np.int64)
    np.testing.assert_array_equal(kernels.los_pairs(occ, pos, which="c"), kernels.los_pairs(occ, pos, which="numba"))
    cells = rng.integers(0, 40, size=(30, 2)).astype(np.float64)
    pts = rng.random((7, 2)) * 40
    np.testing.assert_array_equal(kernels.nearest_cells(cells, pts, which="c"),
                                  kernels.nearest_cells(cells, pts, which="numba"))
    table = ray_table(SensorConfig(range=6.0, n_rays=64))
    who = np.array([0, 2, 5], np.int64)
    res = []
    for which in ("c", "numba"):
        beliefs = np.zeros((6, *occ.shape), np.uint8)
        team = np.zeros(occ.shape, np.uint8)
        out = np.zeros((len(who) * (len(table.disk) + 1), 4), np.int32)
        m = kernels.scan_into(occ, beliefs, team, pos, table.offsets, table.lengths, who, out, which=which)
        res.append((beliefs, team, out[:m]))
    for a, b in zip(*res, strict=True):
        np.testing.assert_array_equal(a, b)
    assert len(res[0][2]) > 0


@pytest.mark.parametrize("which", ["c", "numba"])
@pytest.mark.parametrize("seed", range(4))
def test_nearest_cells_is_numpys_argmin_ties_and_all(which: str, seed: int) -> None:
    """Against the plain squared-distance argmin (the first on ties): points on a half-cell
    lattice among repeated cells, so many are equally near two or more cells."""
    backend_missing(which)
    rng = np.random.default_rng(seed)
    cells = rng.integers(0, 6, size=(25, 2)).astype(np.float64)  # repeats: exact ties
    pts = rng.integers(0, 13, size=(40, 2)) / 2.0  # midpoints: ties between neighbours
    want = np.argmin(((cells[None] - pts[:, None]) ** 2).sum(-1), axis=1)
    d2 = ((cells[None] - pts[:, None]) ** 2).sum(-1)
    assert ((d2 == d2.min(1, keepdims=True)).sum(1) > 1).any(), "no tie: the test would not test them"
    np.testing.assert_array_equal(kernels.nearest_cells(cells, pts, which=which), want)
    assert (kernels.nearest_cells(np.zeros((0, 2)), pts[:3], which=which) == -1).all()
    # no point, one cell, every cell the same: the argmin's first
    assert kernels.nearest_cells(cells, np.zeros((0, 2)), which=which).shape == (0,)
    np.testing.assert_array_equal(kernels.nearest_cells(cells[:1], pts, which=which), np.zeros(len(pts), np.int64))
    np.testing.assert_array_equal(kernels.nearest_cells(np.repeat(cells[:1], 5, axis=0), pts, which=which), np.zeros(len(pts)))


def test_backend_choice(monkeypatch) -> None:
    kernels.backend.cache_clear()
    try:
        monkeypatch.setenv("SWARM_KERNELS", "fortran")
        with pytest.raises(InputError, match="SWARM_KERNELS='fortran': use auto, c or numba"):
            kernels.backend()
        kernels.backend.cache_clear()
        monkeypatch.setenv("SWARM_KERNELS", "numba")
        assert kernels.backend() == "numba"
        kernels.backend.cache_clear()
        monkeypatch.setitem(__import__("sys").modules, "worldsim._ckernels", None)  # as if never built
        monkeypatch.setenv("SWARM_KERNELS", "auto")
        assert kernels.backend() == "numba"
        kernels.backend.cache_clear()
        monkeypatch.setenv("SWARM_KERNELS", "c")
        with pytest.raises(InputError, match="the C kernels are not built"):
            kernels.backend()
    finally:
        kernels.backend.cache_clear()


def test_the_c_kernels_refuse_short_buffers() -> None:
    backend_missing("c")
    from worldsim import _ckernels

    with pytest.raises(ValueError, match="dist: buffer of"):
        _ckernels.bfs(np.ones((4, 4), bool), 4, 4, np.zeros((1, 2), np.int32), 1, -1, np.empty(3, np.int32))
    with pytest.raises(ValueError, match="unreachable"):
        d = np.full((3, 3), -1, np.int32)
        _ckernels.extract(d, np.ones((3, 3), bool), 3, 3, 1, 1, np.empty((1, 2), np.int32))


def test_the_c_bfs_ignores_sources_off_the_map_whatever_lies_beyond_it() -> None:
    """A source a row above or below the map names memory next to the map's buffers: the
    kernel must not read it. The buffers here are rows in the middle of larger ones (all
    passable, all unreached), so a source let in there would be reached and spread into the
    map; with fresh arrays the memory beyond held nothing passable and such a source passed
    by chance. Nothing outside the given rows is written either."""
    backend_missing("c")
    from worldsim import _ckernels

    h, w = 5, 6
    big_pass = np.ones((h + 2, w), bool)
    big_pass[3, 3] = False  # a wall in the map: a source let in would not overrun the kernel's queue
    big_dist = np.full((h + 2, w), -7, np.int32)
    passable, dist = big_pass[1:-1], big_dist[1:-1]  # C-ordered views: the kernel sees their buffers
    for src in ([[-1, 2]], [[h, 3]], [[-1, 0], [h, w - 1], [2, -1], [2, w]], [[h, 0], [1, 1]]):
        big_dist[:] = -7
        s = np.array(src, np.int32)
        _ckernels.bfs(passable, h, w, s, len(s), -1, dist)
        want = kernels.bfs(passable.copy(), s, -1, which="numba")
        np.testing.assert_array_equal(dist, want, err_msg=str(src))
        assert (big_dist[[0, -1]] == -7).all(), f"{src}: wrote outside the distance field"


@pytest.mark.parametrize("which", ["c", "numba"])
def test_both_scan_kernels_refuse_a_robot_off_the_team_and_a_short_output(which: str) -> None:
    """The C kernel refused a robot index outside the team and an output too small for the
    cells seen; numba checks no index, so its twin took robot -1 for the last robot and read
    and wrote past the arrays for one past the team. Both refuse them alike."""
    backend_missing(which)
    table = ray_table(SensorConfig(range=2.0, n_rays=8))
    pos = np.array([[2, 2], [3, 3]], np.int64)

    def scan(who, rows=40):
        beliefs = np.zeros((2, 6, 6), np.uint8)
        out = np.zeros((rows, 4), np.int32)
        return kernels.scan_into(np.zeros((6, 6), bool), beliefs, np.zeros((6, 6), np.uint8), pos, table.offsets,
                                 table.lengths, np.array(who, np.int64), out, which=which)

    for who in ([-1], [2], [0, 7]):
        with pytest.raises(ValueError, match="who: robot index out of range"):
            scan(who)
    with pytest.raises(ValueError, match="out: too small for the scanned cells"):
        scan([0, 1], rows=3)
    assert scan([0, 1]) > 3 and scan([]) == 0


@pytest.mark.parametrize("which", ["c", "numba"])
def test_both_scan_kernels_refuse_beliefs_team_or_output_of_another_shape(which: str) -> None:
    """The C wrapper refused a beliefs, team or output that is not the map's shape; numba's
    twin took them and wrote past a smaller one's end."""
    backend_missing(which)
    table = ray_table(SensorConfig(range=2.0, n_rays=8))
    occ, pos, who = np.zeros((6, 6), bool), np.array([[4, 4]], np.int64), np.array([0], np.int64)
    ok = {"beliefs": np.zeros((1, 6, 6), np.uint8), "team": np.zeros((6, 6), np.uint8), "out": np.zeros((40, 4), np.int32)}
    for name, bad in (("beliefs", np.zeros((1, 3, 3), np.uint8)), ("team", np.zeros((3, 3), np.uint8)),
                      ("out", np.zeros((40, 3), np.int32)), ("beliefs", np.zeros((1, 6, 6), np.int32))):
        a = {**ok, name: bad}
        with pytest.raises(ValueError, match=f"scan_into: {name} must be"):
            kernels.scan_into(occ, a["beliefs"], a["team"], pos, table.offsets, table.lengths, who, a["out"], which=which)


@pytest.mark.usefixtures("both")
def test_a_whole_episode_is_the_same_on_both_backends(monkeypatch) -> None:
    from swarm.deciders import resolve_decider
    from worldsim.config import EpisodeConfig
    from worldsim.maps import make_map
    from worldsim.runner import run_episode

    runs = {}
    for which in ("c", "numba"):
        monkeypatch.setattr(kernels, "backend", lambda which=which: which)
        g = make_map("random", size=40, seed=3)
        r = run_episode(g, EpisodeConfig(n_robots=3, max_ticks=400), resolve_decider("greedy-conn"), seed=3, record=True)
        runs[which] = (r.metrics.ticks, r.metrics.decisions, np.array(r.trajectory.pos), r.trajectory.decisions)
    c, n = runs["c"], runs["numba"]
    assert c[:2] == n[:2] and c[3] == n[3]
    np.testing.assert_array_equal(c[2], n[2])
    assert c[0] > 10 and c[1] > 3


def test_the_c_wrappers_take_any_int_dtype_and_refuse_wrong_outputs() -> None:
    backend_missing("c")
    passable = np.ones((5, 6), bool)
    d32 = kernels.bfs(passable, np.array([[1, 1]], np.int32), -1, which="c")
    d64 = kernels.bfs(passable.astype(np.uint8), np.array([[1, 1]], np.int64), -1, which="c")
    np.testing.assert_array_equal(d32, d64)
    np.testing.assert_array_equal(kernels.los_pairs(np.zeros((5, 6), bool), np.array([[0, 0], [4, 5]], np.int32), which="c"),
                                  np.ones((2, 2), bool))
    table = ray_table(SensorConfig(range=2.0, n_rays=8))
    with pytest.raises(ValueError, match="beliefs must be a C-ordered uint8"):
        kernels.scan_into(np.zeros((6, 6), bool), np.zeros((1, 6, 6), np.int16), np.zeros((6, 6), np.uint8),
                          np.array([[2, 2]]), table.offsets, table.lengths, np.array([0]), np.zeros((40, 4), np.int32), which="c")


def test_numba_caches_its_kernels_outside_the_package_folder(tmp_path) -> None:
    """numba's default cache is a __pycache__ beside the source: in an installed package, the
    install folder, which pip uninstall leaves behind as an importable, empty worldsim. The
    kernels cache in the user's cache (XDG_CACHE_HOME here), or where NUMBA_CACHE_DIR says."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    backend_missing("numba")
    pkg = Path(kernels.__file__).resolve().parent
    script = ("import numpy as np; from numba import config; from worldsim import kernels, _numba_kernels as k; "
              "kernels.bfs(np.ones((4, 4), bool), np.zeros((1, 2), np.int32), -1, which='numba'); "
              "print(k._bfs._cache.cache_path); print(repr(config.CACHE_DIR))")
    for var in ("XDG_CACHE_HOME", "NUMBA_CACHE_DIR"):
        where = tmp_path / var
        env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
        env[var] = str(where)
        out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True,
                             timeout=60, check=True).stdout.splitlines()
        path = Path(out[0]).resolve()
        assert path.is_relative_to(where) and not path.is_relative_to(pkg), (var, path)
        assert any(path.glob("_numba_kernels._bfs-*.nbi")), (var, sorted(path.iterdir()))
        # numba's setting is put back: the process's own jitted functions cache where they did
        assert out[1] == (repr(str(where)) if var == "NUMBA_CACHE_DIR" else "''"), out


def test_c_kernels_built_from_an_older_source_say_to_rebuild_for_the_exact_line_of_sight(monkeypatch) -> None:
    """An editable install whose C extension predates the exact line of sight (pulled, not
    rebuilt): one line that says how to rebuild, not an AttributeError."""
    import types

    from worldsim.errors import InputError

    old = types.SimpleNamespace(los_pairs=lambda *a: None)  # what such a build has
    monkeypatch.setattr(kernels, "_c", lambda: old)
    with pytest.raises(InputError, match="rebuild them"):
        kernels.los_pairs(np.zeros((4, 4), bool), np.array([[0, 0], [3, 3]]), which="c", exact=True)

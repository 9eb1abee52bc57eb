"""ab_trees: the same paper episodes in two checkouts, side by side."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import ab_trees

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(120)


def _rec(map_index: int, ticks: int, comm: float = 1.0, **kw) -> dict:
    r = {"method": "nearest", "shield": False, "learned": False, "envs": "test", "size": 100, "n_robots": 5,
         "map_index": map_index, "seed_index": 0, "pacing": "all", "max_ticks": 3000, "ticks": ticks,
         "decisions": 10, "comm_ratio": comm, "disconnections": 0, "capped": False,
         "forced_moves": 0, "stall_moves": 0}
    r.update(kw)
    return r


def test_changed_episodes_are_counted_and_named() -> None:
    a = [_rec(0, 400), _rec(1, 500), _rec(2, 600)]
    b = [_rec(0, 400), _rec(1, 530, comm=0.9), _rec(2, 600, decisions=11), _rec(3, 1)]  # map 3: only in b
    md, n = ab_trees.compare(a, b, "A", "B")
    assert n == 2
    row = next(line for line in md.splitlines() if line.startswith("| nearest"))
    assert "| 3 | 2 | +15.0 | 30 |" in row and "500.0 → 510.0" in row
    assert "test:1 seed 1000: ticks 500 → 530, comm_ratio 1 → 0.9" in md
    assert "test:2 seed 2000: decisions 10 → 11" in md
    assert ab_trees.compare(a, a, "A", "B")[1] == 0


def test_bad_arguments_are_one_line_exit_2(tmp_path: Path) -> None:
    for args in (["--trees", str(ROOT)], ["--trees", f"{ROOT},{tmp_path}"],
                 ["--trees", f"{ROOT},{ROOT}", "--envs", "maze", "--size", "150"],
                 ["--trees", f"{ROOT},{ROOT}", "--maps", "0"], ["--trees", f"{ROOT},{ROOT}", "--shield", "yes"],
                 ["--trees", f"{ROOT},{ROOT}", "--committed", str(tmp_path / "none.json.gz")],
                 ["--trees", f"{ROOT},{ROOT}", "--out", str(tmp_path / "f" / "x")]):
        (tmp_path / "f").write_text("")
        p = subprocess.run([sys.executable, str(ROOT / "bench" / "ab_trees.py"), *args],
                           capture_output=True, text=True, timeout=60)
        assert p.returncode == 2 and "Traceback" not in p.stderr and len(p.stderr.splitlines()) == 1, (args, p.stderr)


def test_one_tree_twice_gives_the_same_episode(tmp_path: Path) -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run([sys.executable, str(ROOT / "bench" / "ab_trees.py"), "--trees", f"{ROOT},{ROOT}",
                        "--maps", "1", "--seeds", "1", "--methods", "hungarian", "--out", str(tmp_path / "ab")],
                       capture_output=True, text=True, timeout=100, env=env, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    text = (tmp_path / "ab.md").read_text()
    assert "0 episode(s) changed" in text and "| hungarian | — | 1 | 0 |" in text

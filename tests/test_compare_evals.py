"""bench/compare_evals.py: two policies' `swarm eval --json` outputs, paired episode by episode."""

from __future__ import annotations

import gzip
import json
import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import compare_evals

from worldsim.errors import InputError

pytestmark = pytest.mark.timeout(60)


def _ep(m: int, seed: int, ticks: int, comm: float = 1.0, splits: int = 0, ret: float = 1.0,
        done: str = "explored", n: int = 5) -> dict:
    return {"map": f"test-{m:03d}", "seed": seed, "n_robots": n, "ticks": ticks, "comm_ratio": comm,
            "disconnections": splits, "return": ret, "done_reason": done}


def _write(path: Path, eps: list[dict]) -> str:
    path.write_text(json.dumps({"episodes": eps, "summary": {}}))
    return str(path)


def test_episodes_are_paired_by_map_seed_and_team_whatever_their_order(tmp_path: Path) -> None:
    a = [_ep(0, 0, 500), _ep(1, 1, 600, comm=0.9, splits=2), _ep(2, 2, 700, done="tick cap")]
    b = [_ep(2, 2, 650), _ep(0, 0, 520, ret=3.0), _ep(1, 1, 560)]  # another order: paired by key
    row = compare_evals.compare(a, b, "r")
    d = [520 - 500, 560 - 600, 650 - 700]  # by hand, per episode
    mean = sum(d) / 3
    se = math.sqrt(sum((x - mean) ** 2 for x in d) / 2) / math.sqrt(3)
    assert row["episodes"] == 3 and row["diff_mean"] == pytest.approx(mean) and row["diff_se"] == pytest.approx(se)
    assert (row["b_sooner"], row["b_later"]) == (2, 1)
    assert row["ticks"] == pytest.approx([600.0, 1730 / 3])
    assert row["comm_ratio"] == pytest.approx([2.9 / 3, 1.0]) and row["split_episodes"] == [1, 0]
    assert row["return"] == pytest.approx([1.0, 5 / 3]) and row["unfinished"] == [1, 0]


@pytest.mark.parametrize(("b", "says"), [
    ([_ep(0, 0, 500), _ep(1, 9, 600)], "the two sides ran different episodes"),
    ([_ep(0, 0, 500), _ep(1, 1, 600, n=3)], "the two sides ran different episodes"),
    ([_ep(0, 0, 500), _ep(0, 0, 510), _ep(1, 1, 600)], "appears twice"),
])
def test_sides_that_did_not_run_the_same_episodes_are_refused(b: list[dict], says: str) -> None:
    with pytest.raises(InputError, match=says):
        compare_evals.compare([_ep(0, 0, 500), _ep(1, 1, 600)], b, "r")


def test_the_report_is_written_and_bad_files_are_one_line_and_exit_2(tmp_path: Path, capsys) -> None:
    fa = _write(tmp_path / "a.json", [_ep(0, 0, 500), _ep(1, 1, 600)])
    fb = str(tmp_path / "b.json.gz")  # as the committed reports keep them
    Path(fb).write_bytes(gzip.compress(json.dumps({"episodes": [_ep(0, 0, 490), _ep(1, 1, 610)]}).encode()))
    out = tmp_path / "rep"
    assert compare_evals.main(["--names", "old,new", "--row", "test", fa, fb, "--out", str(out)]) == 0
    md = (tmp_path / "rep.md").read_text()
    assert "| test | 2 | 550.0 / 550.0 | +0.0 ± 10.0 | 1 / 1 |" in md, md
    assert json.loads((tmp_path / "rep.json").read_text())["rows"][0]["episodes"] == 2
    capsys.readouterr()
    (tmp_path / "bad.json").write_text('{"episodes": [{"map": "x"}]}')
    for row in ([fa, str(tmp_path / "nope*.json")], [fa, str(tmp_path / "bad.json")]):
        assert compare_evals.main(["--row", "t", *row, "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("compare_evals: ") and "\n" not in err and "Traceback" not in err, err
    assert compare_evals.main(["--names", "x", "--row", "t", fa, fb, "--out", str(out)]) == 2
    assert "give two names" in capsys.readouterr().err


def test_generated_maps_of_another_size_are_refused_naming_size() -> None:
    """A generated map's name has its size in it (random-20x20-s0), so evals at --size 20 and 24
    are other episodes: the refusal said to pass the same --envs, --episodes, --robots and
    --seed, the four that were the same, and not the --size that was not."""
    def gen(side: int) -> list[dict]:
        return [{**_ep(0, k, 500), "map": f"random-{side}x{side}-s{k}"} for k in range(2)]

    with pytest.raises(InputError, match="the two sides ran different episodes") as exc:
        compare_evals.compare(gen(20), gen(24), "r")
    assert "--size" in str(exc.value), exc.value


def test_evals_of_other_map_sizes_or_episode_settings_are_refused_not_paired(tmp_path: Path, capsys) -> None:
    """A map set's map K is named ``test-00K`` at every ``--size``, so two ``swarm eval`` runs at
    --size 20 and 24 (or at another --pacing) were paired as "the same episodes" and their
    makespans differenced as if one policy had beaten the other."""
    from swarm import cli

    def ev(name: str, *extra: str) -> str:
        out = tmp_path / f"{name}.json"
        assert cli.main(["eval", "--policy", "greedy", "--envs", "test", "--robots", "2", "--episodes", "2",
                         "--max-ticks", "150", *extra, "--json", str(out)]) == 0
        return str(out)

    a, same, other_size, other_rules = (ev("a", "--size", "20"), ev("same", "--size", "20"),
                                        ev("size", "--size", "24"), ev("rules", "--size", "20", "--pacing", "off"))
    d = json.loads(Path(a).read_text())
    assert d["size"] == 20 and [e["map_shape"] for e in d["episodes"]] == [[20, 20], [20, 20]]
    out = str(tmp_path / "rep")
    assert compare_evals.main(["--row", "t", a, same, "--out", out]) == 0
    capsys.readouterr()
    for b, says in ((other_size, "is 20x20 cells in"), (other_rules, "pacing 'all' / 'off'")):
        assert compare_evals.main(["--row", "t", a, b, "--out", out]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("compare_evals: row 't': ") and says in err and "\n" not in err, err
    other_lidar = ev("lidar", "--size", "20", "--lidar", "exact")
    assert compare_evals.main(["--row", "t", a, other_lidar, "--out", out]) == 2
    assert "sensor.rays 'sampled' / 'exact'" in capsys.readouterr().err
    # a file from before --lidar and --los records neither: its lidar and line of sight were the
    # sampled ones (one without comm.los was refused against every newer file)
    old = json.loads(Path(a).read_text())
    del old["episode"]["sensor"]["rays"], old["episode"]["comm"]["los"]
    Path(tmp_path / "old.json").write_text(json.dumps(old))
    assert compare_evals.main(["--row", "t", str(tmp_path / "old.json"), same, "--out", out]) == 0
    assert compare_evals.main(["--row", "t", str(tmp_path / "old.json"), other_lidar, "--out", out]) == 2

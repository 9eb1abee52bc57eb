"""bench_ab: an EpisodeConfig option at several values, side by side."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import bench_ab

from worldsim.config import EpisodeConfig
from worldsim.errors import InputError

pytestmark = pytest.mark.timeout(120)


def test_values_take_the_type_of_the_option() -> None:
    assert bench_ab.parse_values("held_parked", "0, 6") == [0, 6]
    assert bench_ab.parse_values("goals.frontier_goal", "centroid,in_view") == ["centroid", "in_view"]
    assert bench_ab.parse_values("comm.rho", "20,25.5") == [20.0, 25.5]
    cfg = bench_ab.option_config("goals.frontier_goal", "centroid")
    assert cfg.goals.frontier_goal == "centroid" and cfg.goals.k_max == EpisodeConfig().goals.k_max
    assert bench_ab.option_config("held_parked", 0).held_parked == 0


@pytest.mark.parametrize(("option", "values", "says"), [
    ("goals.nope", "1,2", "'nope' is not a setting of the episode config"),
    ("goals", "1,2", "is a table"),
    ("held_parked", "0,x", "'x' is not of type int"),
    ("held_parked", "6", "two or more values"),
])
def test_a_bad_option_or_value_is_named(option: str, values: str, says: str) -> None:
    with pytest.raises(InputError, match=says):
        bench_ab.parse_values(option, values)


def test_a_value_the_config_refuses_is_refused_before_any_episode() -> None:
    with pytest.raises(InputError, match="held_parked must be in"):
        bench_ab.option_config("held_parked", -3)


def test_rows_side_by_side_count_what_differs_from_the_first_value(tmp_path) -> None:
    rows = [{"decider": "d", "value": v, "map": k, "ticks": t, "done_reason": "explored", "comm_ratio": c,
             "coverage": 0.99, "max_distance": 1.0, "disconnections": s, "deadlock_moves": s, "stall_moves": s,
             "decisions": t // 10, "wall_s": t / 1000}
            for v, k, t, c, s in [(0, 0, 500, 0.9, 1), (0, 1, 400, 1.0, 0), (6, 0, 480, 1.0, 0), (6, 1, 400, 1.0, 0)]]
    md = bench_ab.render(rows, "> header", 2, "held_parked", [0, 6], "t")
    base = next(line for line in md if line.startswith("| `d` | `0`"))
    new = next(line for line in md if line.startswith("| `d` | `6`"))
    assert "| 450.0 |" in base and "| 95.00 | 1/2 | 1, 1 (1) |" in base and base.endswith("| 45.0 | 0.45 | - |")
    assert "| 440.0 |" in new and "| 100.00 | 0/2 | 0, 0 (0) |" in new and new.endswith("| 44.0 | 0.44 | 1/2 |")
    del rows[0]["decisions"]  # a row from before decisions were kept
    assert "| ? | 0.45 | - |" in "\n".join(bench_ab.render(rows, "> header", 2, "held_parked", [0, 6], "t"))


def test_episode_maps_are_swarm_evals_and_a_bad_envs_is_refused_before_any_episode(tmp_path, monkeypatch) -> None:
    from swarm.commands.eval import _episodes
    from worldsim import maps

    assert np.array_equal(maps.episode_map("maze", 3).occupied, maps.make_map("maze", seed=3).occupied)
    assert np.array_equal(maps.episode_map("test", 2).occupied, maps.set_map("test", 2).occupied)
    assert [g.name for g, _ in _episodes("maze", 2, None)] == [maps.episode_map("maze", k).name for k in range(2)]
    started = []
    monkeypatch.setattr(bench_ab, "one", lambda job: started.append(job))
    with pytest.raises(InputError, match="nonsense"):
        bench_ab.run("stall_wait", [0, 60], ["greedy-conn"], 2, 1, tmp_path / "ab", "t", envs="nonsense")
    with pytest.raises(InputError, match="test map index"):
        bench_ab.run("stall_wait", [0, 60], ["greedy-conn"], 10001, 1, tmp_path / "ab", "t")
    assert started == [] and not list(tmp_path.iterdir())


def test_ab_runtime_reads_a_variant_and_names_a_bad_one(tmp_path: Path) -> None:
    import ab_runtime

    repo = Path(__file__).resolve().parents[1]
    name, tree, env = ab_runtime.parse_variant(f"one={repo}|ZENOH_RUNTIME=(rx: (handover: app))|X=1")
    assert (name, tree, env) == ("one", repo, {"ZENOH_RUNTIME": "(rx: (handover: app))", "X": "1"})
    assert ab_runtime.parse_variant(f"two={repo}")[2] == {}
    with pytest.raises(InputError, match="write NAME=TREE"):
        ab_runtime.parse_variant(str(repo))
    with pytest.raises(InputError, match="not a checkout of this project"):
        ab_runtime.parse_variant(f"empty={tmp_path}")
    with pytest.raises(InputError, match="'X' is not VAR=VALUE"):
        ab_runtime.parse_variant(f"one={repo}|X")


def test_ab_runtime_exits_2_with_one_line_on_a_bad_variant(tmp_path: Path) -> None:
    import subprocess

    script = Path(__file__).resolve().parents[1] / "bench" / "ab_runtime.py"
    out = subprocess.run([sys.executable, str(script), "--variant", f"a={tmp_path}"], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "not a checkout of this project" in out.stderr


def test_set_fixes_other_settings_for_every_value() -> None:
    fixed = bench_ab.parse_set(["pacing=leader", "comm.rho = 20"])
    assert fixed == (("pacing", "leader"), ("comm.rho", 20.0))
    cfg = bench_ab.option_config("leader_split_wait", "split", fixed)
    assert (cfg.pacing, cfg.comm.rho, cfg.leader_split_wait) == ("leader", 20.0, "split")
    assert cfg.comm.model == EpisodeConfig().comm.model  # the rest of the table stays default
    with pytest.raises(InputError, match="write KEY=VALUE"):
        bench_ab.parse_set(["pacing"])
    with pytest.raises(InputError, match="--set nope: 'nope' is not a setting"):
        bench_ab.parse_set(["nope=1"])
    with pytest.raises(InputError, match="pacing must be"):
        bench_ab.option_config("held_parked", 6, bench_ab.parse_set(["pacing=sometimes"]))


@pytest.mark.timeout(60)
def test_a_negative_first_value_reaches_the_config_check_not_argparse(tmp_path: Path) -> None:
    """`--values -1,60` was argparse's "expected one argument"; now the value itself is named."""
    import subprocess

    assert bench_ab.joined_values(["--values", "-1,60", "--maps", "1"]) == ["--values=-1,60", "--maps", "1"]
    assert bench_ab.joined_values(["--values", "0,6", "--values", "--maps"]) == ["--values", "0,6", "--values", "--maps"]
    script = Path(__file__).resolve().parents[1] / "bench" / "bench_ab.py"
    out = subprocess.run([sys.executable, str(script), "--option", "stall_wait", "--values", "-1,60", "--maps", "1",
                          "--out", str(tmp_path / "ab")], capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert out.returncode == 2 and out.stderr.strip().count("\n") == 0, out.stderr
    assert "stall_wait must be in" in out.stderr and "got -1" in out.stderr
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize(("argv", "says"), [(["--decider", "bogus"], "unknown decider 'bogus'"),
                                            (["--seed", "-1"], "--seed must be in 0.."),
                                            (["--one"], "--variant given once: give two or more")])
def test_ab_runtime_refuses_a_bad_decider_seed_or_one_variant_before_any_run(tmp_path: Path, monkeypatch, capsys,
                                                                             argv, says) -> None:
    """A bad --decider or --seed was the child's traceback and then a RuntimeError; one
    variant wrote a one-row "side by side" report."""
    import ab_runtime

    repo = Path(__file__).resolve().parents[1]
    variants = ["--variant", f"a={repo}"] + ([] if argv == ["--one"] else ["--variant", f"b={repo}"])
    monkeypatch.setattr(ab_runtime, "run_once", lambda *a: pytest.fail("ran a variant"))
    monkeypatch.setattr(sys, "argv", ["ab_runtime.py", *variants, *[a for a in argv if a != "--one"], "--rounds", "1",
                                      "--out", str(tmp_path / "r")])
    with pytest.raises(SystemExit) as e:
        ab_runtime.main()
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and err.count("\n") == 0 and "Traceback" not in err and says in err, err
    assert not list(tmp_path.iterdir())


def test_ab_runtime_a_failed_run_is_one_line_and_exit_1(tmp_path: Path, monkeypatch, capsys) -> None:
    """A run that fails: its exit code and last output in one line, exit code 1, no report."""
    import ab_runtime

    repo = Path(__file__).resolve().parents[1]
    monkeypatch.setattr(ab_runtime, "ONE_RUN", "raise SystemExit('RuntimeError: the episode broke')")
    monkeypatch.setattr(sys, "argv", ["ab_runtime.py", "--variant", f"a={repo}", "--variant", f"b={repo}",
                                      "--rounds", "1", "--out", str(tmp_path / "r")])
    with pytest.raises(SystemExit) as e:
        ab_runtime.main()
    err = capsys.readouterr().err.strip()
    assert e.value.code == 1 and err.count("\n") == 0 and "Traceback" not in err, err
    assert "round 1 a: a run in" in err and "exited with code 1: RuntimeError: the episode broke" in err, err
    assert not list(tmp_path.iterdir())


def test_the_report_says_the_team_size_cap_and_coverage_the_episodes_ran_with() -> None:
    """It said "5 robots" and "the cap (3000)" whatever --option or --set gave them."""
    rows = [{"decider": "d", "value": v, "map": 0, "ticks": 60, "done_reason": "tick cap", "comm_ratio": 1.0,
             "coverage": 0.3, "max_distance": 1.0, "disconnections": 0, "deadlock_moves": 0, "stall_moves": 0,
             "decisions": 9, "wall_s": 0.1} for v in (3, 4)]
    text = "\n".join(bench_ab.render(rows, "> h", 1, "n_robots", [3, 4], "t", fixed=(("max_ticks", 60),)))
    assert "episodes, 3 (`3`), 4 (`4`) robots on the first 1" in text and "or the cap (60)." in text, text
    assert "5 robots" not in text and "3000" not in text
    text = "\n".join(bench_ab.render(rows, "> h", 1, "n_robots", [3, 4], "t", fixed=(("coverage_done", 0.9),)))
    assert "ticks until 90 % explored" in text
    rows = [dict(r, value=v) for r, v in zip(rows, (0, 6), strict=True)]
    text = "\n".join(bench_ab.render(rows, "> h", 1, "held_parked", [0, 6], "t"))
    assert "episodes, 5 robots on" in text and "ticks until 99 % explored, or the cap (3000)." in text


def test_no_decider_is_refused_not_an_empty_report(tmp_path: Path, monkeypatch) -> None:
    """`--deciders ,` wrote a report with no row and exited 0."""
    import subprocess

    monkeypatch.setattr(bench_ab, "one", lambda job: pytest.fail("ran an episode"))
    with pytest.raises(InputError, match="--deciders names no decider"):
        bench_ab.run("held_parked", [0, 6], [], 1, 1, tmp_path / "ab", "t")
    bench = Path(__file__).resolve().parents[1] / "bench"
    for argv in (["bench_ab.py", "--option", "held_parked", "--values", "0,6"], ["bench_frontier_goals.py"]):
        out = subprocess.run([sys.executable, str(bench / argv[0]), *argv[1:], "--deciders", ",", "--maps", "1",
                              "--out", str(tmp_path / "r")], capture_output=True, text=True, timeout=60)
        assert out.returncode == 2 and out.stderr.strip().count("\n") == 0, out.stderr
        assert "--deciders names no decider" in out.stderr
    assert not list(tmp_path.iterdir())


def test_ab_runtime_names_the_commit_of_each_variants_tree(tmp_path: Path, monkeypatch, capsys) -> None:
    """The report named each tree by its folder only (a /tmp clone), so which code a variant
    ran was the reader's guess; the header's commit is the tree the script ran from."""
    import ab_runtime
    from paper import git_commit

    repo = Path(__file__).resolve().parents[1]
    res = {"same": True, "in_process_s": 1.0, "lockstep_s": 3.0, "world_cpu_s": 1.0, "robots_cpu_s": 2.0,
           "robots_decide_s": 0.5, "wait_states_s": 0.5, "wait_decisions_s": 0.5, "exit_codes": [0] * 6}
    monkeypatch.setattr(ab_runtime, "run_once", lambda *a: dict(res))
    monkeypatch.setattr(sys, "argv", ["ab_runtime.py", "--variant", f"a={repo}", "--variant", f"b={repo}",
                                      "--rounds", "1", "--out", str(tmp_path / "r")])
    ab_runtime.main()
    commit = git_commit(repo)
    md = (tmp_path / "r.md").read_text()
    assert f"| a | `{repo}` ({commit}) | - | 3.00 |" in md, md
    assert {v["commit"] for v in json.loads((tmp_path / "r.json").read_text()).values()} == {commit}

"""The benchmark scripts judge their targets from the measured values, in the right direction,
and their report code runs (a report is written only after minutes of measuring)."""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import bench_lossy_radio
import bench_runtime


def _row(seed: int, done: str = "explored", comm: float = 1.0) -> dict:
    return {"seed": seed, "ticks": 500, "done_reason": done, "comm_ratio": comm, "coverage": 0.991,
            "medium": {"dropped_loss": 10, "delivered": 90}, "splits": int(comm < 1), "deadlock_moves": int(comm < 1),
            "decisions": 120, "late_answers": 3}


def test_lossy_radio_verdict() -> None:
    a = argparse.Namespace(loss=0.2, latency_ms=50.0, rate=20.0, robots=5)
    assert bench_lossy_radio.render([_row(0), _row(1, comm=0.99)], a, "> h")[-1].endswith("met in every seed.")
    for bad in (_row(1, comm=0.989), _row(1, done="tick cap"), {**_row(1), "robots_failed": [3]}):
        assert "NOT MET" in bench_lossy_radio.render([_row(0), bad], a, "> h")[-1]
    # a ratio just under the target does not print as the target
    assert "| 0.9895 |" in "\n".join(bench_lossy_radio.render([_row(0, comm=0.9895)], a, "> h"))


def test_runtime_targets() -> None:
    def summary(ratio: float, rss: float, ready: float, launch: float) -> dict:
        return {5: {"ratio_episode": ratio, "rss_mb_max": rss, "ready_s_max": ready, "ready_launch_s_max": launch}}

    def verdicts(s: dict, policy: str = "x.onnx") -> dict:
        return {t["target"]: (t["measured"], t["result"]) for t in bench_runtime.targets(s, policy)}

    got = verdicts(summary(1.5, 150, 1.5, 1.5))
    assert {r for _, r in got.values()} == {"met"}  # the bounds are inclusive
    got = verdicts(summary(1.51, 151, 1.51, 1.51))
    assert {r for _, r in got.values()} == {"NOT MET"}
    assert len(got) == 4  # ratio, RSS, ready all at once, ready as swarm launch starts them
    # each row judges its own value: one failing at a time, each shown as measured
    rows = {"lockstep / in-process wall time (episode)": (summary(2.55, 79, 1.0, 0.4), "2.55x"),
            "robot RSS, peak": (summary(1.2, 151, 1.0, 0.4), "151 MB"),
            "time to ready, all at once (max)": (summary(1.2, 79, 1.57, 0.4), "1.57 s"),
            "time to ready, as swarm launch starts them (max)": (summary(1.2, 79, 0.4, 1.57), "1.57 s")}
    for failing, (s, shown) in rows.items():
        got = verdicts(s)
        assert [k for k, (_, r) in got.items() if r == "NOT MET"] == [failing]
        assert got[failing][0] == shown
    assert verdicts(summary(1.0, 80, 1.0, 1.0), "greedy-conn")["robot RSS, peak"][1] == "met (not an ONNX policy)"


def test_every_bench_script_takes_a_stem_or_a_folder_for_out(tmp_path: Path) -> None:
    """``--out`` is one thing in every bench script: a file stem, or a folder to write the
    script's own NAME.md/.json into (three of them took only a folder, the rest only a stem)."""
    from paper import out_stem

    from worldsim.errors import InputError

    assert out_stem(tmp_path, "bench_x") == tmp_path / "bench_x"
    assert out_stem(tmp_path / "a" / "b", "bench_x") == tmp_path / "a" / "b"
    assert (tmp_path / "a").is_dir()  # its folder is made
    assert out_stem(tmp_path / "r.md", "bench_x") == tmp_path / "r"
    assert out_stem(str(tmp_path / "r.json"), "bench_x") == tmp_path / "r"
    assert out_stem(f"{tmp_path}/new/", "bench_x") == tmp_path / "new" / "bench_x"  # a slash: a folder
    assert out_stem(tmp_path / "lat_v1.5", "bench_x").name == "lat_v1.5"  # other dots are the stem's
    for bad in (tmp_path / "r.md" / "x", "/proc/nope/x"):  # under a file; where nothing can be made
        (tmp_path / "r.md").write_text("")
        with pytest.raises(InputError, match="--out"):
            out_stem(bad, "bench_x")
    bench = Path(__file__).resolve().parents[1] / "bench"
    for script in sorted(bench.glob("*.py")):
        text = script.read_text()
        if '"--out"' in text and script.name != "paper.py":
            assert "out_stem(" in text, f"{script.name}: its --out does not go through out_stem"
            # defaults are the checkout's files wherever the script runs (paper.checkout)
            assert not re.search(r'default="(reports/|BENCHMARKS)|or f"reports/', text), (
                f"{script.name}: a default output relative to the current folder")


def test_checkout_names_a_file_of_this_checkout() -> None:
    from paper import checkout

    assert checkout("reports/x") == str(Path(__file__).resolve().parents[1] / "reports" / "x")


def test_counts_are_checked_when_parsed() -> None:
    import argparse as ap

    from paper import at_least, fraction

    assert at_least(1)("3") == 3 and at_least(0)("0") == 0 and fraction("0.2") == 0.2
    for parse, text in ((at_least(1), "0"), (at_least(1), "-5"), (at_least(2, 64), "65"), (at_least(1), "x"),
                        (fraction, "1"), (fraction, "-0.1"), (fraction, "nan")):
        with pytest.raises(ap.ArgumentTypeError):
            parse(text)


@pytest.mark.timeout(120)
def test_a_bench_script_refuses_bad_input_before_measuring(tmp_path: Path) -> None:
    """An --out that cannot be written, a count of 0, a checkpoint that is not one: one line,
    exit code 2, no traceback, and nothing measured first (bench_sim took its --out only after
    the episodes, and died there with a PermissionError)."""
    import subprocess

    bench = Path(__file__).resolve().parents[1] / "bench"
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    for argv in (["bench_sim.py", "--out", "/proc/nope/x"], ["bench_sim.py", "--episodes", "0"],
                 ["bench_sim.py", "--teams", "5,x"], ["bench_sim.py", "--teams", "0,5"], ["bench_sim.py", "--teams", "65"],
                 ["bench_sim.py", "--team-ticks", "99999999"],
                 ["bench_policy_latency.py", "--runs", "2", "--ckpt", str(junk), "--out", str(tmp_path / "p")],
                 ["bench_policy_latency.py", "--runs", "2", "--seed", "-1", "--out", str(tmp_path / "p")]):  # numpy's traceback
        r = subprocess.run([sys.executable, str(bench / argv[0]), *argv[1:]], capture_output=True, text=True,
                           timeout=100, cwd=tmp_path)
        assert r.returncode == 2, (argv, r.stderr)
        assert "Traceback" not in r.stderr and "error:" in r.stderr.strip().splitlines()[-1], r.stderr
        assert r.stdout.strip() == "", (argv, r.stdout)  # refused before any measuring


@pytest.mark.timeout(120)
def test_the_team_size_table_runs_each_size_for_at_most_its_ticks() -> None:
    bench = Path(__file__).resolve().parents[1] / "bench"
    sys.path.insert(0, str(bench))
    try:
        import bench_sim
    finally:
        sys.path.remove(str(bench))
    rows = bench_sim.teams([2, 3], ticks=15, seeds=2)
    assert [r["robots"] for r in rows] == [2, 3]
    for r in rows:
        assert len(r["ticks"]) == 2 and all(0 < t <= 15 for t in r["ticks"])
        assert r["ms_per_tick"] > 0 and r["ms_per_decision"] > 0


@pytest.mark.timeout(120)
def test_mcts_teacher_finds_its_default_checkpoint_from_any_folder(tmp_path: Path) -> None:
    """Its --checkpoint default was relative to the current folder: run from anywhere but the
    checkout's root, it stopped at once with "checkpoint 'policy/checkpoints/default.pt' not
    found". A bad --configs is checked only after the checkpoint has loaded: what it says
    tells how far the script got."""
    import subprocess

    bench = Path(__file__).resolve().parents[1] / "bench"
    r = subprocess.run([sys.executable, str(bench / "mcts_teacher.py"), "--configs", "x", "--out", str(tmp_path / "t"),
                        "--benchmarks", str(tmp_path / "B.md")], capture_output=True, text=True, timeout=100, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert "not found" not in r.stderr and "--configs 'x'" in r.stderr, r.stderr
    assert not list(tmp_path.iterdir())  # refused before measuring: nothing written


@pytest.mark.timeout(120)
def test_mcts_teacher_refuses_a_malformed_state_in_one_line(tmp_path: Path) -> None:
    """A --state that is not a training state.json was a JSONDecodeError or KeyError traceback."""
    import subprocess

    bench = Path(__file__).resolve().parents[1] / "bench"
    for text in ("{not json", '{"iteration": 3}', '{"config": [1, 2]}'):
        state = tmp_path / "state.json"
        state.write_text(text)
        r = subprocess.run([sys.executable, str(bench / "mcts_teacher.py"), "--state", str(state), "--out",
                            str(tmp_path / "t"), "--benchmarks", str(tmp_path / "B.md")],
                           capture_output=True, text=True, timeout=100, cwd=tmp_path)
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and "not an MCTS training state.json" in r.stderr, r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.json"]  # nothing written


@pytest.mark.timeout(120)
def test_mcts_teacher_refuses_a_state_that_is_not_there(tmp_path: Path) -> None:
    """`--state typo.json` was taken as no state at all: the search ran with MCTSConfig's defaults,
    and the report said its configuration came "from the checkpoint's training state". (A bad
    --configs is checked after the state: reaching it would mean the state was taken.)"""
    import subprocess

    bench = Path(__file__).resolve().parents[1] / "bench"
    r = subprocess.run([sys.executable, str(bench / "mcts_teacher.py"), "--state", str(tmp_path / "typo.json"),
                        "--configs", "x", "--out", str(tmp_path / "t"), "--benchmarks", str(tmp_path / "B.md")],
                       capture_output=True, text=True, timeout=100, cwd=tmp_path)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert f"--state '{tmp_path / 'typo.json'}' not found" in r.stderr, r.stderr
    assert not list(tmp_path.iterdir())


def test_mcts_teacher_names_the_checkpoint_policy_whatever_its_suffix() -> None:
    """The policy's rows were named "policy" only for a file ending in .pt: a .pth checkpoint's
    rows were named by its path, and the summary's by["policy"] was a KeyError."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    import mcts_teacher

    row = mcts_teacher.run_job(("policy", "greedy-conn", 0, 2, 1))  # the label is the job's, not the spec's
    assert row["method"] == "policy" and row["makespan"] > 0


def test_every_report_the_docs_cite_by_git_show_is_at_that_commit() -> None:
    """The docs point at reports of past commits as `git show C:PATH`; docs/rules.md cited
    `git show 6660372:reports/paper_*.md`, which prints nothing (no path has that name), and
    exits 0. Each C:PATH must name a file of C (skipped where the history is not here)."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    if subprocess.run(["git", "-C", str(root), "rev-parse", "--git-dir"], capture_output=True).returncode != 0:
        pytest.skip("not a git checkout")
    docs = [root / "README.md", root / "BENCHMARKS.md", *sorted((root / "docs").glob("*.md"))]
    cited = {m.group(1) for d in docs if d.is_file()
             for m in re.finditer(r"git show\s+([0-9a-f]{7,40}:[^`\s)]+)", d.read_text())}
    assert cited
    missing = []
    for ref in sorted(cited):
        if subprocess.run(["git", "-C", str(root), "cat-file", "-e", ref.split(":")[0] + "^{commit}"],
                          capture_output=True).returncode != 0:
            continue  # a shallow clone: that commit is not here
        if subprocess.run(["git", "-C", str(root), "cat-file", "-e", ref], capture_output=True).returncode != 0:
            missing.append(ref)
    assert not missing, f"cited as `git show C:PATH`, and C has no such file: {missing}"


def test_a_report_names_a_file_of_the_checkout_from_its_root(tmp_path: Path) -> None:
    """BENCHMARKS.md named the default report by this host's absolute path."""
    from paper import REPO, checkout, shown

    assert shown(checkout("reports/bench_runtime.md")) == "reports/bench_runtime.md"
    assert shown(REPO / "reports" / "x.md") == "reports/x.md"
    assert shown(tmp_path / "r.md") == str(tmp_path / "r.md")  # elsewhere: as given


def _refused(run, capsys, code: int = 2) -> str:
    """``run()`` ends the script with ``code``, one line on stderr and no traceback; the line."""
    with pytest.raises(SystemExit) as e:
        run()
    err = capsys.readouterr().err.strip()
    assert e.value.code == code, err
    assert err.count("\n") == 0 and "Traceback" not in err and "error:" in err, err
    return err


@pytest.mark.parametrize(("argv", "says"), [(["--rate", "0"], "--rate must be a finite number > 0"),
                                            (["--rate", "nan"], "--rate must be a finite number > 0"),
                                            (["--latency-ms", "-3"], "--latency-ms must be a finite number >= 0"),
                                            (["--keep", "FILE/logs"], "is not a folder")])
def test_lossy_radio_refuses_bad_options_before_any_run(tmp_path: Path, monkeypatch, capsys, argv, says) -> None:
    """--rate 0 or --latency-ms -3 gave a FileNotFoundError about m0.json after the world had
    died unseen; a --keep it cannot make, a traceback from mkdir."""
    from paper import script_main

    (tmp_path / "FILE").write_text("")
    argv = [a.replace("FILE", str(tmp_path / "FILE")) for a in argv]
    monkeypatch.setattr(bench_lossy_radio, "one", lambda *a, **k: pytest.fail("ran an episode"))
    monkeypatch.setattr(sys, "argv", ["bench_lossy_radio.py", *argv, "--seeds", "1", "--out", str(tmp_path / "r")])
    assert says in _refused(lambda: script_main(bench_lossy_radio.main, "bench_lossy_radio"), capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["FILE"]  # no report, no folder made


def test_lossy_radio_names_a_world_that_failed(tmp_path: Path, monkeypatch, capsys) -> None:
    """A world that exits with an error is named with its exit code and its last output (its
    output went to DEVNULL, and the JSON it never wrote was read anyway)."""
    import subprocess

    real = subprocess.Popen

    def fake(argv, **kw):  # the world fails at once, the robots end at once
        world = argv[3] == "world"  # python -m swarm world ...
        code = "print('world: error: the radio is broken'); raise SystemExit(2)" if world else "pass"
        return real([sys.executable, "-c", code], **kw)

    monkeypatch.setattr(bench_lossy_radio.subprocess, "Popen", fake)
    monkeypatch.setattr(sys, "argv", ["bench_lossy_radio.py", "--seeds", "1", "--robots", "2",
                                      "--out", str(tmp_path / "r")])
    from paper import script_main

    err = _refused(lambda: script_main(bench_lossy_radio.main, "bench_lossy_radio"), capsys, code=1)
    assert "seed 0: the world node exited with code 2" in err and "the radio is broken" in err, err
    assert not list(tmp_path.glob("r.*"))  # no report of no rows


@pytest.mark.parametrize("argv", [["--interval-ms", "nan"], ["--interval-ms", "-1"], ["--interval-ms", "0"],
                                  ["--interval-ms", "inf"], ["--pad", "-5"], ["--n", "10"]])
def test_medium_latency_refuses_bad_numbers_before_measuring(tmp_path: Path, monkeypatch, capsys, argv) -> None:
    """--interval-ms nan timed out in a traceback; -1 and --pad -5 were taken ("every -1.0 ms")."""
    import bench_medium_latency

    monkeypatch.setattr(bench_medium_latency, "_run_setup", lambda *a: pytest.fail("measured"))
    err = _refused(lambda: bench_medium_latency.main([*argv, "--n", "60", "--out", str(tmp_path / "r")])
                   if argv[0] != "--n" else bench_medium_latency.main([*argv, "--out", str(tmp_path / "r")]), capsys)
    assert f"argument {argv[0]}" in err and "out of range" in err, err
    assert not list(tmp_path.iterdir())


def _budget_run(tmp_path: Path) -> tuple[Path, Path]:
    """A two-iteration MCTS run's train_log.csv and state.json, as mcts_budget reads them."""
    log, state = tmp_path / "train_log.csv", tmp_path / "state.json"
    log.write_text("iteration,eval_makespan,eval_return,searches\n0,300,1.0,0\n1,280,1.5,10\n")
    state.write_text(json.dumps({"config": {"iterations": 1, "episodes": 1, "searches_per_episode": 10,
                                            "search_every": 4, "max_ticks": 900}}))
    return log, state


def test_mcts_budget_checks_its_evals_before_writing(tmp_path: Path, monkeypatch, capsys) -> None:
    """--evals g=/nope.json was a FileNotFoundError traceback (and a file not JSON, a
    JSONDecodeError); --baseline zz one line but exit code 1."""
    import mcts_budget
    from paper import script_main

    log, state = _budget_run(tmp_path)
    good = tmp_path / "g.json"
    good.write_text(json.dumps({"decider": "greedy-conn", "envs": "val", "robots": 5, "policy": "greedy-conn",
                                "episodes": [{"map": 0, "seed": 0, "ticks": 300, "comm_ratio": 1.0, "return": 1.0}]}))
    (tmp_path / "text.json").write_text("not json")
    (tmp_path / "other.json").write_text(json.dumps({"episodes": [{"map": 1, "seed": 0, "ticks": 3, "comm_ratio": 1}]}))
    before = sorted(tmp_path.iterdir())
    for evals, says in ((["g=/nope.json"], "'/nope.json' not found"),
                        ([f"g={tmp_path / 'text.json'}"], "is not a swarm eval --json output"),
                        ([f"g={tmp_path}"], "is a folder"),
                        ([f"g={good}", "--baseline", "zz"], "--baseline 'zz' is not among the --evals names ['g']"),
                        ([f"g={good}", f"o={tmp_path / 'other.json'}", "--baseline", "g"], "other maps or seeds")):
        monkeypatch.setattr(sys, "argv", ["mcts_budget.py", f"a={log}:{state}", "--evals", *evals,
                                          "--out", str(tmp_path / "r"), "--benchmarks", str(tmp_path / "B.md")])
        assert says in _refused(lambda: script_main(mcts_budget.main, "mcts_budget"), capsys)
        assert sorted(tmp_path.iterdir()) == before  # no report, no section written


def test_mcts_budget_gives_an_evals_size_and_seed_in_its_command(tmp_path: Path, monkeypatch, capsys) -> None:
    """An eval of --size 50 --seed 4 was listed as `swarm eval ... --robots 3 --json F`: the
    command "as the file records it" ran other maps (100 cells, seeds 0..)."""
    import mcts_budget
    from paper import script_main

    log, state = _budget_run(tmp_path)
    ev = tmp_path / "e.json"
    ev.write_text(json.dumps({"decider": "greedy-conn", "envs": "test", "robots": 3, "policy": "greedy-conn",
                              "size": 50, "seed": 4,
                              "episodes": [{"map": "test-000", "seed": 4, "ticks": 300, "comm_ratio": 1.0}]}))
    monkeypatch.setattr(sys, "argv", ["mcts_budget.py", f"a={log}:{state}", "--evals", f"g={ev}", "--baseline", "g",
                                      "--out", str(tmp_path / "r"), "--benchmarks", str(tmp_path / "B.md")])
    with pytest.raises(SystemExit) as done:
        script_main(mcts_budget.main, "mcts_budget")
    assert done.value.code == 0
    assert f"--robots 3 --size 50 --seed 4 --json {ev}`" in (tmp_path / "r.md").read_text()
    # the section it keeps went where --benchmarks said, and it says so (the checkout's file, by default)
    assert f"section 'bench mcts_budget' of {tmp_path / 'B.md'} rewritten" in capsys.readouterr().err


@pytest.mark.parametrize(("log", "config", "says"), [
    ("a,b\n1,2\n", None, "is not a swarm train mcts train_log.csv"),  # a KeyError traceback
    ("iteration,eval_makespan,eval_return,searches\n0,300,1.0,\n", None, "with an iteration after 0"),  # max() of nothing
    ("iteration,eval_makespan,eval_return,searches\n0,300,1.0,\n1,x,1.5,10\n", None, "train_log.csv"),
    ("iteration,eval_makespan,eval_return,searches\n0,300,1.0,\n1,280,1.5,10\n", {"iterations": 1},
     "no \"config\" with iterations, episodes, searches_per_episode"),  # a KeyError traceback after the checks
])
def test_mcts_budget_names_a_log_or_state_it_cannot_read(tmp_path: Path, monkeypatch, capsys, log, config,
                                                         says) -> None:
    import mcts_budget
    from paper import script_main

    good = {"iterations": 1, "episodes": 1, "searches_per_episode": 10, "search_every": 4, "max_ticks": 900}
    (tmp_path / "log.csv").write_text(log)
    (tmp_path / "state.json").write_text(json.dumps({"config": good if config is None else config}))
    monkeypatch.setattr(sys, "argv", ["mcts_budget.py", f"a={tmp_path / 'log.csv'}:{tmp_path / 'state.json'}",
                                      "--out", str(tmp_path / "r"), "--benchmarks", str(tmp_path / "B.md")])
    assert says in _refused(lambda: script_main(mcts_budget.main, "mcts_budget"), capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.csv", "state.json"]  # no report, no section


def _distributed_result(**over) -> dict:
    """What bench_runtime.distributed returns, for a run that went well (or as ``over`` says)."""
    d = {k: 1.0 for k in ("episode_s", "total_s", "waited_states_s", "waited_decisions_s", "robots_decide_s",
                          "robots_cpu_s", "world_cpu_s", "robots_other_threads_cpu_s", "world_other_threads_cpu_s",
                          "rss_mb_max", "pss_mb_max", "ready_s_median", "ready_s_max", "startup_cpu_s_median")}
    return d | {"ticks": 400, "decisions": 150, "digest_mismatch": 0, "messages": 1000, "rss_mb": [80.0] * 5,
                "exit_codes": [0] * 6} | over


@pytest.mark.parametrize(("bad", "says"), [
    ({}, None),
    ({"digest_mismatch": 2}, "the world up first run had 2 digest mismatch(es)"),
    ({"exit_codes": [0, 0, 1, 0, 0, 0]}, "the world up first run's processes exited with codes [0, 0, 1, 0, 0, 0]"),
    ({"ticks": 401}, "the world up first run played another episode: 401 ticks"),
])
def test_runtime_reports_only_runs_that_ended_well_and_played_the_same_episode(tmp_path: Path, monkeypatch, capsys,
                                                                               bad, says) -> None:
    """A distributed run with a digest mismatch, or a process that exited with an error, was
    measured and reported as any other (only its ticks and decisions were compared)."""
    from paper import script_main

    ip = {"wall_s": 1.0, "ticks": 400, "decisions": 150, "decide_s": 0.5, "decision_ticks": 100}
    monkeypatch.setattr(bench_runtime, "compile_sources", lambda: None)
    monkeypatch.setattr(bench_runtime, "in_process", lambda *a: dict(ip))
    monkeypatch.setattr(bench_runtime, "distributed",
                        lambda *a, world_first=False, **k: _distributed_result(**(bad if world_first else {})))
    monkeypatch.setattr(bench_runtime, "round_trip",
                        lambda **k: {"rtt_s": 1e-4, "cpu_per_msg_world_s": 1e-5, "cpu_per_msg_robot_s": 1e-5})
    for recording in ((), ("--recording",)):
        monkeypatch.setattr(sys, "argv", ["bench_runtime.py", "--seeds", "1", *recording, "--out", str(tmp_path / "r"),
                                          "--benchmarks", str(tmp_path / "B.md")])
        if recording:  # the runs with and without recording: the one with, as the bad one
            monkeypatch.setattr(bench_runtime, "distributed",
                                lambda *a, record=False, **k: _distributed_result(**(bad if record else {})))
            monkeypatch.setattr(bench_runtime, "replay_and_merge", lambda *a: 1.0)
        if says is None:
            with pytest.raises(SystemExit) as e:
                script_main(bench_runtime.main, "bench_runtime")
            assert e.value.code == 0
            continue
        err = _refused(lambda: script_main(bench_runtime.main, "bench_runtime"), capsys, code=1)
        want = says.replace("world up first", "recording on") if recording else says
        assert want in err, err
        assert not list(tmp_path.glob("r*")) and not (tmp_path / "B.md").exists()  # no report of it
    if says is None:
        assert (tmp_path / "r.md").is_file() and (tmp_path / "r_recording.md").is_file()


def test_runtime_chain_column_gives_each_median_not_a_difference_of_medians(tmp_path: Path, monkeypatch) -> None:
    """The chain's round trips are decision ticks + decisions in each seed, but the median of
    those sums is not the sum of the two medians: the report gave median chain - median decision
    ticks as the decisions (189 where the median was 190, in reports/bench_runtime.md)."""
    from paper import script_main

    per_seed = {0: (161, 189), 1: (172, 213), 2: (155, 190)}  # reports/bench_runtime.json's 5-robot seeds

    def ip(seed, *a):
        ticks, decisions = per_seed[seed]
        return {"wall_s": 1.0, "ticks": 400, "decisions": decisions, "decide_s": 0.5, "decision_ticks": ticks}

    monkeypatch.setattr(bench_runtime, "compile_sources", lambda: None)
    monkeypatch.setattr(bench_runtime, "in_process", ip)
    monkeypatch.setattr(bench_runtime, "distributed",
                        lambda seed, *a, **k: _distributed_result(decisions=per_seed[seed][1]))
    monkeypatch.setattr(bench_runtime, "round_trip",
                        lambda **k: {"rtt_s": 1e-4, "cpu_per_msg_world_s": 1e-5, "cpu_per_msg_robot_s": 1e-5})
    monkeypatch.setattr(sys, "argv", ["bench_runtime.py", "--seeds", "3", "--out", str(tmp_path / "r"),
                                      "--benchmarks", str(tmp_path / "B.md")])
    with pytest.raises(SystemExit) as e:
        script_main(bench_runtime.main, "bench_runtime")
    assert e.value.code == 0
    md = (tmp_path / "r.md").read_text()
    table = md[md.index("round trips along the chain"):]
    row = next(ln for ln in table.splitlines() if ln.startswith("| 5 |"))
    assert [int(x) for x in re.findall(r"\d+", row.split("|")[2])] == [161, 190, 350]  # each a median over seeds
    assert json.loads((tmp_path / "r.json").read_text())["summary"]["5"]["decisions"] == 190

"""The CLI reads a flag as the user means it, the same way on every command: integers in plain
decimal (``int()`` took ``--robots 1_0`` for 10), a leading ``~`` in every path flag (no shell
expands it after ``=``: ``--out=~/runs`` made a folder named ``~``), ``--policy K=PATH`` with
K a robot id, and the commands its hints suggest shell-quoted (a path with a space broke them)."""

from __future__ import annotations

import argparse
import json
import re
import shlex
import types
from pathlib import Path

import pytest

from swarm.cli import build_parser
from swarm.cli import main as cli_main
from worldsim.errors import InputError

pytestmark = pytest.mark.timeout(120)


def _actions():
    """(command words, action) of every option and positional of the whole ``swarm`` CLI."""
    out = []

    def walk(parser, words):
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sub in a.choices.items():
                    walk(sub, [*words, name])
            elif not isinstance(a, argparse._HelpAction) and a.nargs != 0:
                out.append((words, a))

    walk(build_parser(), [])
    return out


def _one_line(capsys, run) -> str:
    """Run ``run`` (a CLI call): exit code 2 (argparse's or the command's), one line, no traceback."""
    try:
        code = run()
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    return err.strip()


# --- integers: plain decimal only -----------------------------------------------------


def test_no_option_of_the_cli_is_parsed_by_pythons_int() -> None:
    """``type=int`` takes '1_0' (10), ' 7' and '\u0663' (3): every integer flag goes through
    swarm.runargs.integer instead, which refuses them and still takes what int() took right."""
    from swarm.runargs import integer

    acts = _actions()
    assert not [(w, a.dest) for w, a in acts if a.type is int]
    ints = [(w, a) for w, a in acts if a.type is integer]
    assert len(ints) >= 40  # every command's counts, seeds, sizes, ports, ids
    for _, a in ints:
        assert (a.type("10"), a.type("-3"), a.type("007"), a.type("+2")) == (10, -3, 7, 2)
        for bad in ("1_0", " 7", "7 ", "\u0663", "0x10", "1e3", "", "-"):
            with pytest.raises(argparse.ArgumentTypeError, match="not a plain decimal integer"):
                a.type(bad)


def test_no_option_of_the_cli_is_parsed_by_pythons_float() -> None:
    """``type=float`` takes '2_5' (25), ' 8' and Arabic-Indic digits as ``int`` does: every float
    flag goes through swarm.runargs.real (or seconds), which refuses them and takes what a
    user writes for a number."""
    from swarm.runargs import real, seconds

    acts = _actions()
    assert not [(w, a.dest) for w, a in acts if a.type is float]
    reals = [(w, a) for w, a in acts if a.type in (real, seconds)]
    assert len(reals) >= 15  # ranges, rates, losses, timeouts, learning rates
    for _, a in reals:
        assert (a.type("2.5"), a.type("1e-3"), a.type(".5"), a.type("+3")) == (2.5, 1e-3, 0.5, 3.0)
        for bad in ("2_5", " 8", "8 ", "\u0663", "0x10", "", "-", "1e", "1.2.3"):
            with pytest.raises(argparse.ArgumentTypeError, match=r"not a (plain decimal number|number of seconds)"):
                a.type(bad)


def test_a_float_flag_with_an_underscore_is_one_line_naming_the_flag(capsys) -> None:
    """``--rho 2_5`` ran with a comm range of 25 cells."""
    err = _one_line(capsys, lambda: cli_main(["sim", "--rho", "2_5", "--map", f"{NOWHERE}/m.npy"]))
    assert "--rho" in err and "'2_5' is not a plain decimal number" in err and "e.g. 25" in err, err
    err = _one_line(capsys, lambda: cli_main(["launch", "--ready-timeout", "6_0"]))
    assert "--ready-timeout" in err and "not a plain decimal number" in err and "e.g. 60" in err, err


NOWHERE = "/nonexistent-never-made"
"""A path that makes each command below fail at once if it parsed '1_0' after all (no node, no run)."""


@pytest.mark.parametrize(("argv", "flag", "fix"), [
    (["launch", "--robots", "1_0", "--map", f"{NOWHERE}/m.npy"], "--robots", "e.g. 10"),
    (["sim", "--robots", "2", "--seed", "1_000", "--map", f"{NOWHERE}/m.npy"], "--seed", "e.g. 1000"),
    (["world", "--max-ticks", " 30", "--map", f"{NOWHERE}/m.npy"], "--max-ticks", "e.g. 30"),
    (["robot", "--id", "1_0", "--credentials", f"{NOWHERE}/c.json"], "--id", "e.g. 10"),
    (["train", "imitate", "--rounds", "2_0", "--lr", "nan"], "--rounds", "e.g. 20"),
    (["eval", "--policy", "nearest", "--episodes", "\u0663", "--envs", f"{NOWHERE}/m.npy"], "--episodes", "e.g. 5"),
    (["view", f"{NOWHERE}/x.rrd", "--port", "9_090"], "--port", "e.g. 9090"),
    (["policy", "set", "--robot", "1_0", "nearest", "--runs-dir", NOWHERE], "--robot", "e.g. 10"),
])
def test_an_integer_flag_with_an_underscore_or_a_space_is_one_line_naming_the_flag(capsys, argv, flag, fix) -> None:
    err = _one_line(capsys, lambda: cli_main(argv))
    assert f"argument {flag}: {argv[argv.index(flag) + 1]!r} is not a plain decimal integer" in err and fix in err, err


def test_the_leader_goto_cell_and_the_other_entry_points_take_plain_decimal_only(tmp_path, capsys) -> None:
    from bench.paper import at_least
    from deploy import security

    err = _one_line(capsys, lambda: cli_main(["leader", "goto", "1_2", "30", "--runs-dir", NOWHERE]))
    assert "X='1_2' is not a plain decimal integer" in err, err
    with pytest.raises(argparse.ArgumentTypeError, match="not a plain decimal integer"):
        at_least(1)("1_0")  # every bench script's counts
    assert at_least(1)("10") == 10
    with pytest.raises(SystemExit) as exc:
        security.main(["--run", "r", "--robots", "1_0", "--out", str(tmp_path / "secrets")])
    assert exc.value.code == 2 and "not a plain decimal integer" in capsys.readouterr().err
    assert not (tmp_path / "secrets").exists()


def test_valid_integers_still_parse_and_range_errors_still_name_the_range(capsys) -> None:
    from swarm.runargs import run_config_from_args

    args = build_parser("sim").parse_args(["sim", "--robots", "10", "--seed", "007", "--max-ticks", "3000"])
    cfg = run_config_from_args(args)
    assert (cfg.episode.n_robots, cfg.seed, cfg.episode.max_ticks) == (10, 7, 3000)
    err = _one_line(capsys, lambda: cli_main(["sim", "--robots", "2", "--seed", "-1"]))
    assert "--seed must be in 0.." in err, err


# --- ~ in path flags --------------------------------------------------------------------

NOT_PATHS = {"comm_model", "los", "lidar", "pacing", "reconnect", "run", "mode", "rerun_url", "log_level", "listen",
             "connect", "x", "y", "target", "bind", "split_penalty",
             "policy"}  # sim/launch/world's --policy is [K=]PATH, read by parse_policy_overrides (below)
"""Options that name no file (choices, ids, endpoints, URLs, cells)."""


def test_every_path_flag_reads_a_leading_tilde_as_the_home_folder(monkeypatch, tmp_path) -> None:
    """The shell expands ``--out ~/runs`` but not ``--out=~/runs``, nor ``--policy 2=~/p.onnx``:
    every option that may name a file takes the ``~`` itself, as a config file's paths do."""
    monkeypatch.setenv("HOME", str(tmp_path))
    home = str(tmp_path)
    checked = []
    for words, a in _actions():
        if a.dest in NOT_PATHS and not (a.dest == "policy" and words in (["robot"], ["eval"])):
            continue
        assert a.type is not None, f"swarm {' '.join(words)} {a.option_strings or a.dest}: no type reads its ~"
        try:
            got = a.type("~/x y/f.onnx")
        except (argparse.ArgumentTypeError, ValueError):  # a number: counts, seconds, rates, team sizes
            continue
        assert str(got) == f"{home}/x y/f.onnx", (words, a.dest, got)
        checked.append((tuple(words), a.dest))
    assert len(checked) >= 40 and (("launch",), "out") in checked and (("sim",), "config") in checked
    assert (("export",), "checkpoint") in checked and (("policy", "set"), "path") in checked
    # a decider spec's shield: prefix stays in front; ~nobody-like names stay as written
    deciders = next(a for w, a in _actions() if w == ["sim"] and a.dest == "decider")
    assert deciders.type("shield:~/p.onnx") == f"shield:{home}/p.onnx"
    assert deciders.type("greedy-conn") == "greedy-conn"
    assert deciders.type("~no-such-user-here/p.onnx") == "~no-such-user-here/p.onnx"


def test_a_config_and_a_policy_given_with_equals_and_tilde_are_found(monkeypatch, tmp_path) -> None:
    from deploy.config import parse_policy_overrides
    from swarm.runargs import run_config_from_args

    monkeypatch.setenv("HOME", str(tmp_path))
    (tmp_path / "c.toml").write_text("seed = 5\n")
    args = build_parser("sim").parse_args(["sim", "--config=~/c.toml", "--robots", "3", "--map=~/m.npy",
                                           "--policy", "2=~/p.onnx", "--decider=~/all.onnx"])
    cfg = run_config_from_args(args)
    assert cfg.seed == 5 and cfg.map == f"{tmp_path}/m.npy"
    assert cfg.decider_for(1) == f"{tmp_path}/all.onnx" and cfg.decider_for(2) == f"{tmp_path}/p.onnx"
    assert parse_policy_overrides(["~/p.onnx", "1=shield:~/q.onnx"]) == {-1: f"{tmp_path}/p.onnx",
                                                                        1: f"shield:{tmp_path}/q.onnx"}


# --- hints that show a command: paths shell-quoted ------------------------------------


def _hinted(text: str) -> list[str]:
    """The words of the first `command` quoted in ``text``, as a shell splits them."""
    m = re.search(r"`([^`]+)`", text)
    assert m, text
    return shlex.split(m.group(1))


def test_swarm_view_hints_quote_a_run_folder_with_a_space(tmp_path, capsys) -> None:
    parts = tmp_path / "my runs" / "k1" / "parts"
    parts.mkdir(parents=True)
    (parts / "world.tape").write_bytes(b"x")
    for target in (parts, parts / "world.tape"):
        err = _one_line(capsys, lambda t=target: cli_main(["view", str(t)]))
        assert _hinted(err) == ["swarm", "view", str(parts.parent)], err


def test_launch_merge_hint_quotes_a_run_folder_with_a_space(tmp_path, capsys, monkeypatch) -> None:
    import deploy.recording as recording
    from swarm.commands import launch

    parts = tmp_path / "my runs" / "r1" / "parts"
    parts.mkdir(parents=True)
    (parts / "world.tape").write_bytes(b"x")

    def full_disk(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(recording, "merge_parts", full_disk)
    assert launch._merge(types.SimpleNamespace(parts_dir=str(parts)), parts.parent / "r1.rrd") is False
    err = capsys.readouterr().err
    assert _hinted(err) == ["swarm", "view", str(parts.parent)], err


def test_an_ended_runs_hint_quotes_its_folder(tmp_path) -> None:
    from deploy.runs import NoLiveRun, resolve_target, write_json_atomic

    root = tmp_path / "my runs"
    write_json_atomic(root / "old" / "run.json", {"run": "old", "ended": "2026-12-24T06:00:00", "exit_code": 0})
    (root / "old" / "old.rrd").write_bytes(b"rrd")
    with pytest.raises(NoLiveRun) as exc:
        resolve_target("old", None, root)
    assert _hinted(str(exc.value)) == ["swarm", "view", str(root / "old")]


def test_the_other_trainers_resume_hint_names_its_out_folder_quoted(tmp_path) -> None:
    """It said `swarm train mcts --resume`, which resumes runs/mcts, not the folder it was about."""
    from policy.imitation import read_training_state

    out = tmp_path / "my il"
    out.mkdir()
    (out / "state.json").write_text(json.dumps({"config": {}, "iteration": 2, "history": []}))
    with pytest.raises(InputError) as exc:
        read_training_state(out, {}, "round", frozenset())
    said = str(exc.value)
    assert _hinted(said[said.index("resume it with"):]) == ["swarm", "train", "mcts", "--out", str(out), "--resume"]


def test_the_bench_command_line_it_records_quotes_its_paths(tmp_path) -> None:
    from swarm.commands.bench import _command

    args = build_parser("bench").parse_args(["bench", "paper", "--quick", "--out", str(tmp_path / "my out"),
                                             "--benchmarks", str(tmp_path / "B M.md")])
    assert shlex.split(_command(args)) == ["swarm", "bench", "paper", "--quick", "--out", str(tmp_path / "my out"),
                                           "--benchmarks", str(tmp_path / "B M.md")]


def test_a_policy_for_a_robot_outside_the_team_names_where_it_was_given_and_the_fix(capsys, tmp_path,
                                                                                    monkeypatch) -> None:
    """``--robots 3`` with a config of five robots whose ``[robots.4]`` names a policy said only
    "policy override for robot 4, but the team has robots 0..2": not which flag or file gave it,
    nor what to change."""
    monkeypatch.chdir(tmp_path)
    cfg = tmp_path / "run.toml"
    cfg.write_text('[episode]\nn_robots = 5\n[robots.4]\npolicy = "nearest"\n')
    for argv, source in ((["--robots", "3", "--config", str(cfg)], f"[robots.4] in config '{cfg}'"),
                         (["--robots", "3", "--policy", "4=nearest"], "--policy 4=nearest"),
                         (["--config", str(cfg), "--robots", "3", "--policy", "4=greedy"], "--policy 4=greedy")):
        for full in (["launch", *argv, "--out", str(tmp_path / "runs")], ["sim", *argv, "--max-ticks", "1"]):
            err = _one_line(capsys, lambda full=full: cli_main(full))
            assert f"policy override for robot 4 ({source}), but the team has robots 0..2" in err, err
            assert "give it to a follower 1..2, or make the team larger (--robots 5 or more)" in err, err
    err = _one_line(capsys, lambda: cli_main(["launch", "--robots", "1", "--policy", "1=nearest",
                                              "--out", str(tmp_path / "runs")]))
    assert "the team has robots 0..0; make the team larger (--robots 2 or more)" in err, err
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("argv", [
    ["sim", "--decider", "shield:policy/checkpoints/default.onnx", "--max-ticks", "1"],
    ["eval", "--policy", "policy/checkpoints/default.onnx", "--episodes", "1"],
    ["launch", "--robots", "3", "--policy", "2=policy/checkpoints/default.onnx", "--no-record"],
    ["world", "--robots", "3", "--policy", "2=policy/checkpoints/default.onnx"],
    ["robot", "--id", "1", "--policy", "policy/checkpoints/default.onnx"],
    ["policy", "set", "--robot", "2", "shield:policy/checkpoints/default.onnx"],
    ["export", "policy/checkpoints/default.pt", "-o", "x.onnx"],
    ["train", "mcts", "--init", "policy/checkpoints/imitation.pt", "--out", "mc"],
])
def test_a_shipped_policy_named_from_another_folder_says_where_it_is(argv, capsys, tmp_path, monkeypatch) -> None:
    """The README's `shield:policy/checkpoints/default.onnx`, typed outside the checkout's root,
    said only "not found; check the path": the error names the shipped file (and `default`)."""
    import policy

    shipped = Path(policy.__file__).resolve().parent / "checkpoints"
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("SWARM_RUNS_DIR", raising=False)
    err = _one_line(capsys, lambda: cli_main(argv))
    name = Path(argv[argv.index("--init") + 1] if "--init" in argv else next(a for a in argv if "checkpoints/" in a)).name
    # train mcts names the file by its absolute path: that one is not "read from the folder you run in"
    here = "" if "--init" in argv else "a path is read from the folder you run in, and "
    assert f"not found; {here}the shipped one is {shipped / name}" in err, err
    assert ("or `default`" in err) == (name == "default.onnx"), err
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing written, nothing started

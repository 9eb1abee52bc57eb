"""`swarm sim` end to end, and its bad-input catalogue: one line on stderr, exit 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from swarm.transport import loopback_endpoint

pytestmark = pytest.mark.timeout(60)


def swarm(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "swarm", *args], capture_output=True, text=True, timeout=60, cwd=cwd)


def test_sim_runs_and_writes_json(tmp_path):
    out = tmp_path / "m.json"
    r = swarm("sim", "--robots", "3", "--map", "random", "--size", "40", "--seed", "1", "--json", str(out))
    assert r.returncode == 0, r.stderr
    m = json.loads(out.read_text())["metrics"]
    assert m["n_robots"] == 3 and m["ticks"] > 0
    assert len(m["coverage_curve"]) == m["ticks"] + 1
    assert "comm_ratio" in r.stdout
    assert json.loads(out.read_text())["deadlock_moves"] == 0 and "deadlock rule" not in r.stdout
    # the settings it ran with, so that the file alone says how to rerun it
    c = json.loads(out.read_text())["config"]
    # the default as the world's metrics.json names it, not by this checkout's absolute path (a file
    # another checkout or host lacks); the metrics name what it was
    assert (c["map"], c["size"], c["seed"], c["n_robots"], c["deciders"]) == ("random", 40, 1, 3,
                                                                          {"1": "default", "2": "default"})
    assert json.loads(out.read_text())["metrics"]["decider"] == "policy:default:shield"
    # rerun from the saved settings, in another folder: the same episode
    again = tmp_path / "again"
    again.mkdir()
    r = swarm("sim", "--robots", str(c["n_robots"]), "--map", c["map"], "--size", str(c["size"]), "--seed",
              str(c["seed"]), "--decider", c["deciders"]["1"], "--json", "m.json", cwd=again)
    assert r.returncode == 0, r.stderr
    assert json.loads((again / "m.json").read_text())["metrics"] == json.loads(out.read_text())["metrics"] | {
        "wall_s": json.loads((again / "m.json").read_text())["metrics"]["wall_s"]}
    assert c["episode"]["n_robots"] == 3 and c["episode"]["pacing"] == "all" and c["episode"]["comm"]["rho"] > 0


def test_a_config_sets_the_map_size_and_flags_override_it(tmp_path):
    """``size`` in the TOML is ``--size``: the same map, the same episode; a flag overrides
    it, and a flagged map that takes no size (std, a file) drops the config's."""
    (tmp_path / "run.toml").write_text('map = "maze"\nsize = 30\nseed = 2\n[episode]\nn_robots = 2\nmax_ticks = 40\n')
    runs = {"config": ["--config", "run.toml"], "flags": ["--map", "maze", "--size", "30", "--seed", "2", "--robots",
                                                          "2", "--max-ticks", "40"],
            "override": ["--config", "run.toml", "--size", "24"], "std": ["--config", "run.toml", "--map", "std"]}
    got = {}
    for name, args in runs.items():
        r = swarm("sim", *args, "--decider", "greedy-conn", "--json", f"{name}.json", cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        got[name] = json.loads((tmp_path / f"{name}.json").read_text())
    assert got["config"]["config"]["size"] == got["flags"]["config"]["size"] == 30
    assert got["config"]["metrics"]["coverage_curve"] == got["flags"]["metrics"]["coverage_curve"]
    assert got["override"]["config"]["size"] == 24
    assert got["override"]["metrics"]["coverage_curve"] != got["config"]["metrics"]["coverage_curve"]
    assert (got["std"]["config"]["map"], got["std"]["config"]["size"]) == ("std", None)
    for bad, why in (("size = 4", "size must be an integer in 8..4096"), ('size = "30"', "size must be an integer")):
        (tmp_path / "bad.toml").write_text(f'map = "maze"\n{bad}\n')
        r = swarm("sim", "--config", "bad.toml", cwd=tmp_path)
        assert r.returncode == 2 and why in r.stderr and "Traceback" not in r.stderr, r.stderr
    (tmp_path / "std.toml").write_text('map = "std"\nsize = 40\n')
    r = swarm("sim", "--config", "std.toml", cwd=tmp_path)
    assert r.returncode == 2 and "drop the size" in r.stderr, r.stderr


def test_sim_says_when_the_deadlock_rule_split_the_team(tmp_path):
    # unshielded nearest on std seed 0 locks itself once; with the stall rule off (it would
    # let a robot go first) the guard's deadlock rule lets one go, which is the one
    # disconnection of the episode
    out = tmp_path / "m.json"
    toml = tmp_path / "no_stall.toml"
    toml.write_text("[episode]\nstall_wait = 0\n")
    r = swarm("sim", "--config", str(toml), "--robots", "5", "--map", "std", "--seed", "0", "--decider", "nearest",
              "--json", str(out))
    assert r.returncode == 0, r.stderr
    d = json.loads(out.read_text())
    assert d["deadlock_moves"] == d["metrics"]["disconnections"] == 1
    assert "note: 1 of the 1 disconnection(s) were a robot going on after every robot that wanted to move had been " \
           "held 60 ticks (the motion guard's deadlock rule)" in " ".join(r.stdout.split())


def test_sim_says_when_the_stall_rule_split_the_team(tmp_path):
    # greedy-conn on maze seed 5 stalls (held followers, the map not growing) 6 times; each
    # time the stall rule lets one go, and those are the episode's disconnections; the team
    # explores the maze
    out = tmp_path / "m.json"
    r = swarm("sim", "--robots", "5", "--map", "maze", "--seed", "5", "--decider", "greedy-conn", "--json", str(out))
    assert r.returncode == 0, r.stderr
    d = json.loads(out.read_text())
    assert d["stall_moves"] == d["deadlock_moves"] == d["metrics"]["disconnections"] == 6
    assert d["metrics"]["done_reason"] == "explored"
    text = " ".join(r.stdout.split())
    assert "note: 6 of the 6 disconnection(s) were a robot going on after it had been held (the leader: stood) 60 " \
           "ticks while the " \
           "team map did not grow (the motion guard's stall rule)" in text
    assert "deadlock rule" not in text


def _bad_files(tmp_path):
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 10)
    walls = tmp_path / "walls.npy"
    np.save(walls, np.ones((20, 20), bool))
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("map = [unclosed\n")
    unknown_key = tmp_path / "unknown.toml"
    unknown_key.write_text("[episode]\nn_robotz = 3\n")
    (tmp_path / "bad.yaml").write_text("image: [unclosed\n")
    (tmp_path / "trunc.pt").write_bytes(b"PK\x03\x04" + b"\x00" * 40)  # a zip header, then nothing
    (tmp_path / "wrong.onnx").write_bytes(b"not an onnx model")
    tiny = tmp_path / "tiny.npy"
    g = np.ones((10, 10), bool)
    g[4:6, 4:6] = False
    np.save(tiny, g)
    return corrupt, walls, bad_toml, unknown_key, tiny


@pytest.mark.parametrize(
    "case",
    ["missing map", "corrupt map", "no free start", "robots do not fit", "rho <= 0", "zero robots",
     "bad toml", "unknown config key", "unknown decider", "missing policy file", "negative seed",
     "invalid yaml map", "truncated checkpoint", "corrupt onnx", "negative sensor range", "max ticks 0"],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, case):
    corrupt, walls, bad_toml, unknown_key, tiny = _bad_files(tmp_path)
    args = {
        "missing map": ["--map", str(tmp_path / "nope.png")],
        "corrupt map": ["--map", str(corrupt)],
        "no free start": ["--map", str(walls)],
        "robots do not fit": ["--map", str(tiny), "--robots", "8"],
        "rho <= 0": ["--rho", "0"],
        "zero robots": ["--robots", "0"],
        "bad toml": ["--config", str(bad_toml)],
        "unknown config key": ["--config", str(unknown_key)],
        "unknown decider": ["--decider", "telepathy"],
        "missing policy file": ["--decider", str(tmp_path / "none.onnx")],
        "negative seed": ["--seed", "-1"],
        "invalid yaml map": ["--map", str(tmp_path / "bad.yaml")],
        "truncated checkpoint": ["--decider", str(tmp_path / "trunc.pt")],
        "corrupt onnx": ["--decider", str(tmp_path / "wrong.onnx")],
        "negative sensor range": ["--sensor-range", "-3"],
        "max ticks 0": ["--max-ticks", "0"],
    }[case]
    r = swarm("sim", *args)
    assert r.returncode == 2, (case, r.stdout, r.stderr)
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert len(lines) == 1, (case, r.stderr)
    assert "Traceback" not in r.stderr
    assert lines[0].startswith("swarm"), lines[0]


@pytest.mark.parametrize("command", ["robot", "world", "launch"])
def test_nodes_run_numerical_libraries_on_one_thread_unless_told(monkeypatch, command):
    from swarm import cli

    for name in cli.ONE_THREAD_ENV:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")  # the user's choice stands
    cli.one_thread_per_node(command)
    assert os.environ["OPENBLAS_NUM_THREADS"] == "1" and os.environ["MKL_NUM_THREADS"] == "1"
    assert os.environ["OMP_NUM_THREADS"] == "3"


def test_other_commands_keep_the_libraries_thread_pools(monkeypatch):
    from swarm import cli

    for name in cli.ONE_THREAD_ENV:
        monkeypatch.delenv(name, raising=False)
    for command in ("sim", "train", "bench", None):
        cli.one_thread_per_node(command)
    assert not any(name in os.environ for name in cli.ONE_THREAD_ENV)


def test_a_robot_process_starts_no_blas_threads(tmp_path):
    """Set before numpy loads: an OpenBLAS pool would show as one more thread per core."""
    code = ("import sys, os; from swarm import cli; cli.one_thread_per_node('robot'); import numpy; "
            "print(len(os.listdir('/proc/self/task')))")
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    one = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60, check=True)
    plain = subprocess.run([sys.executable, "-c", "import os, numpy; print(len(os.listdir('/proc/self/task')))"],
                           env=env, capture_output=True, text=True, timeout=60, check=True)
    assert int(one.stdout) == 1
    if len(os.sched_getaffinity(0)) > 1:  # the premise: left alone, the pool has a thread per core
        assert int(plain.stdout) > 1


def test_the_world_refuses_what_no_robot_could_run_and_another_principals_login(tmp_path):
    from deploy.security import make_credentials

    r = swarm("world", "--robots", "3", "--policy", f"2={tmp_path / 'missing.onnx'}")
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        f"swarm world: error: policy file '{tmp_path / 'missing.onnx'}' for robot 2 not found; check the path"]
    (tmp_path / "dir.onnx").mkdir()
    r = swarm("world", "--robots", "3", "--policy", f"2={tmp_path / 'dir.onnx'}")
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        f"swarm world: error: policy file '{tmp_path / 'dir.onnx'}' for robot 2 is a folder, not a policy file; "
        "check the path"]
    r = swarm("world", "--robots", "3", "--policy", "0=nearest")
    assert r.returncode == 2 and "robot 0 is the leader" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    creds = make_credentials(tmp_path / "run", 3, run="w1")
    r = swarm("world", "--robots", "3", "--run", "w1", "--connect", loopback_endpoint(), "--credentials",
              str(creds.robot(1)))
    assert r.returncode == 2 and "are the login 'robot-1', not the world's ('world')" in r.stderr, r.stderr


@pytest.mark.parametrize("value", ["nan", "inf", "-1", "0", "soon"])
def test_a_robot_refuses_a_join_timeout_that_is_no_wait(value):
    r = swarm("robot", "--id", "1", "--join-timeout", value, "--connect", loopback_endpoint())
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--join-timeout" in r.stderr, r.stderr


def test_a_robot_with_a_short_join_timeout_and_no_router_says_one_line():
    """No "still waiting" warning ahead of the error when the wait is short: the error alone
    (with the default 30 s the warning comes after 2 s: tests/test_faults.py)."""
    r = swarm("robot", "--id", "1", "--join-timeout", "3", "--connect", loopback_endpoint())
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot open a zenoh client session" in lines[0] and "swarm router" in lines[0], lines


@pytest.mark.parametrize("node", ["robot", "world"])
def test_a_node_takes_a_tape_or_rerun_not_both(tmp_path, node):
    who = ["--id", "1"] if node == "robot" else []
    r = swarm(node, *who, "--tape", str(tmp_path / "r.tape"), "--save", str(tmp_path / "r.rrd"),
              "--connect", loopback_endpoint())
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        f"swarm {node}: error: --tape is instead of --save and --rerun-url (a tape becomes Rerun data later); give one"]
    assert not (tmp_path / "r.tape").exists() and not (tmp_path / "r.rrd").exists()


@pytest.mark.parametrize("node", ["robot", "world"])
def test_a_node_refuses_a_recording_file_that_is_not_rrd(tmp_path, node):
    who = ["--id", "1"] if node == "robot" else []
    r = swarm(node, *who, "--save", str(tmp_path / "r.txt"), "--connect", loopback_endpoint())
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "the recording file must end in .rrd" in lines[0], r.stderr
    assert not (tmp_path / "r.txt").exists()


@pytest.mark.parametrize(("argv", "who", "extra"), [
    (["status", "--bogus"], "swarm status", "--bogus"), (["--bogus", "status"], "swarm", "--bogus"),
    (["launch", "--robots", "3", "--bogus", "1"], "swarm launch", "--bogus 1"),
    # named by the subcommand it was given to ("swarm leader: ... 3" named the parent)
    (["leader", "goto", "1", "2", "3"], "swarm leader goto", "3"),
    (["leader", "--bogus", "goto", "1", "2"], "swarm leader", "--bogus"),
    (["policy", "set", "--robot", "1", "greedy", "3"], "swarm policy set", "3"),
    (["bench", "paper", "--bogus"], "swarm bench paper", "--bogus")])
def test_an_unknown_flag_is_named_by_the_command_it_was_given_to(argv, who, extra):
    r = swarm(*argv)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        f"{who}: error: unrecognized arguments: {extra} (see --help)"]


@pytest.mark.timeout(120)
def test_sigterm_is_taken_as_ctrl_c_and_eval_keeps_its_finished_episodes(tmp_path):
    """SIGTERM (a scheduler's stop) killed `swarm eval` at once: no line, exit 143, and the
    episodes it had finished were lost; now it is Ctrl-C's "interrupted", 130 and --json."""
    import signal

    out = tmp_path / "e.json"
    proc = subprocess.Popen([sys.executable, "-m", "swarm", "eval", "--policy", "greedy-conn", "--envs", "random",
                             "--size", "30", "--robots", "3", "--episodes", "300", "--json", str(out)],
                            cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not _catches(proc.pid, signal.SIGTERM):  # its imports done: the handler is in
            assert proc.poll() is None and time.monotonic() < deadline, "eval never took SIGTERM over"
            time.sleep(0.05)
        time.sleep(4)  # 300 maps made (0.3 s), then episodes of about 0.1-0.3 s each
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130 and err == "swarm eval: interrupted\n", (proc.returncode, err)
    data = json.loads(out.read_text())
    assert data["partial"] is True and 0 < len(data["episodes"]) < 300


def _catches(pid: int, sig: int) -> bool:
    """Whether process ``pid`` has a handler for ``sig`` (SigCgt in /proc/PID/status)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) >> (sig - 1) & 1)
    return False


def test_a_ctrl_c_while_the_command_is_imported_is_one_line_and_130(monkeypatch, capsys):
    """Ctrl-C in the first moments of `swarm launch` (its modules importing) printed a
    28-line traceback: it is an interrupt like any other."""
    from swarm import cli

    def import_module(name):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli.importlib, "import_module", import_module)
    assert cli.main(["launch", "--robots", "3"]) == 130
    assert capsys.readouterr().err == "swarm launch: interrupted\n"

    def broken(name):  # an ImportError of its own is not hidden
        raise ImportError("a real one")

    monkeypatch.setattr(cli.importlib, "import_module", broken)
    with pytest.raises(ImportError, match="a real one"):
        cli.main(["launch"])


def test_a_ctrl_c_a_library_turned_into_its_own_error_is_still_an_interrupt(monkeypatch, capsys):
    """onnxruntime, interrupted while it loads, raises ImportError from the KeyboardInterrupt:
    that is exit 130 and one line, like any Ctrl-C; an ImportError of its own is not."""
    from swarm import cli
    from swarm.commands import maps

    def interrupted_import(args):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            raise ImportError("initialization failed")  # noqa: B904 - as the library does

    monkeypatch.setattr(maps, "run", interrupted_import)
    assert cli.main(["maps"]) == 130
    assert capsys.readouterr().err == "swarm maps: interrupted\n"

    def broken(args):
        raise ImportError("a real one")

    monkeypatch.setattr(maps, "run", broken)
    with pytest.raises(ImportError, match="a real one"):
        cli.main(["maps"])


def _numpy_like_interrupt(sig: int) -> None:
    """What numpy's row-wise ``unique`` did with a Ctrl-C that came inside it: the handler's
    KeyboardInterrupt replaced by numpy's own TypeError, with no trace of it (raised in C)."""
    import os
    import time

    try:
        os.kill(os.getpid(), sig)
        time.sleep(5)  # the handler raises here
    except KeyboardInterrupt:
        pass
    raise TypeError("Cannot compare structured arrays unless they have a common dtype.")


@pytest.mark.parametrize("sig_name", ["SIGINT", "SIGTERM"])
def test_an_error_raised_in_place_of_a_ctrl_c_with_no_trace_of_it_is_an_interrupt(monkeypatch, capsys, sig_name):
    """numpy, interrupted inside ``np.unique(axis=0)``, raised its own TypeError and dropped the
    KeyboardInterrupt (1 stop in 150 of ``swarm eval``, and once in CI): a traceback, exit 1.
    The CLI counts Ctrl-Cs (and SIGTERMs taken as one), so such an error is the interrupt;
    the same error with no Ctrl-C before it is not hidden."""
    import signal

    from swarm import cli
    from swarm.commands import maps

    monkeypatch.setattr(maps, "run", lambda args: _numpy_like_interrupt(getattr(signal, sig_name)))
    assert cli.main(["maps"]) == 130
    assert capsys.readouterr().err == "swarm maps: interrupted\n"
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # put back

    def broken(args):
        raise TypeError("a real one")

    monkeypatch.setattr(maps, "run", broken)
    with pytest.raises(TypeError, match="a real one"):
        cli.main(["maps"])


def test_a_command_run_off_the_main_thread_sets_no_handler(capsys):
    """``cli.main`` on another thread (an embedding program's worker) ran its command before
    Ctrl-Cs were counted; counting them set a SIGINT handler there, and that raised
    "ValueError: signal only works in main thread" before the command ran."""
    import threading

    from swarm import cli

    got: list = []

    def run() -> None:
        try:
            got.append(cli.main(["maps"]))
        except BaseException as exc:  # what the thread would have died of
            got.append(exc)

    th = threading.Thread(target=run)
    th.start()
    th.join(60)
    assert got == [0], got
    assert capsys.readouterr().out.startswith("map generators")


@pytest.mark.timeout(120)
def test_eval_keeps_its_episodes_when_a_library_raised_its_own_error_for_the_ctrl_c(monkeypatch, tmp_path, capsys):
    """The same in ``swarm eval``'s loop: the episodes finished before it are kept (--json,
    partial) rather than lost with a traceback."""
    import signal

    import worldsim.runner
    from swarm import cli

    real, calls = worldsim.runner.run_episode, []

    def episode(*a, **k):
        calls.append(1)
        if len(calls) == 3:
            _numpy_like_interrupt(signal.SIGINT)
        return real(*a, **k)

    monkeypatch.setattr(worldsim.runner, "run_episode", episode)
    out = tmp_path / "e.json"
    assert cli.main(["eval", "--policy", "greedy-conn", "--envs", "random", "--size", "20", "--robots", "2",
                     "--episodes", "5", "--json", str(out)]) == 130
    assert capsys.readouterr().err.endswith("swarm eval: interrupted\n")
    d = json.loads(out.read_text())
    assert d["partial"] is True and len(d["episodes"]) == 2


@pytest.mark.timeout(120)
def test_an_error_after_the_ctrl_c_eval_took_is_not_hidden_as_it(monkeypatch, tmp_path, capsys):
    """eval takes the Ctrl-C, then prints its partial table: a full disk there (stdout to a
    file) is its own error, exit 2 and the disk named, not "interrupted" (the table the user
    waited for was lost, and the counted Ctrl-C took the blame for the error after it)."""
    import errno
    import signal

    import worldsim.runner
    from swarm import cli
    from swarm.commands import eval as eval_cmd

    real, calls = worldsim.runner.run_episode, []

    def episode(*a, **k):
        calls.append(1)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5)  # the handler raises here
        return real(*a, **k)

    class FullDisk:
        def print(self, *a, **k):
            raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(worldsim.runner, "run_episode", episode)
    monkeypatch.setattr(eval_cmd, "table", lambda *a, **k: "")
    monkeypatch.setattr("swarm.commands.console", lambda **k: FullDisk())
    assert cli.main(["eval", "--policy", "greedy-conn", "--envs", "random", "--size", "20", "--robots", "2",
                     "--episodes", "5"]) == 2
    err = capsys.readouterr().err
    assert err.endswith("swarm eval: error: no space left on the device (No space left on device); free some space "
                        "and run it again\n"), err


@pytest.mark.timeout(60)
def test_a_reader_that_goes_away_ends_a_command_quietly() -> None:
    """``swarm maps | head -1``: the pipe's reader is gone before the listing is written; the
    command ends as one killed by SIGPIPE would (141), without a traceback."""
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-m", "swarm", "maps"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        p.stdout.close()  # long before the interpreter has started
        err = p.stderr.read().decode()
        assert p.wait(timeout=30) == 141, err
        assert err == ""
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=10)
        p.stderr.close()


def test_maps_refuses_size_and_seed_without_a_map(capsys) -> None:
    from swarm.cli import main as cli_main

    for argv, needle in ((["--size", "0"], "--size only applies"), (["--seed", "-1"], "--seed only applies")):
        assert cli_main(["maps", *argv]) == 2
        err = capsys.readouterr().err
        assert needle in err and len(err.strip().splitlines()) == 1, err


def test_a_flagged_map_that_takes_a_size_keeps_the_configs_size(tmp_path):
    """Only a map that takes no size (std, a file) drops the config's ``size``: ``--map random``
    over ``size = 30`` is a 30-cell random map, not the generator's default 100."""
    import argparse

    from swarm.runargs import add_run_arguments, run_config_from_args

    p = argparse.ArgumentParser()
    add_run_arguments(p)
    toml = tmp_path / "run.toml"
    toml.write_text('map = "maze"\nsize = 30\n')
    assert run_config_from_args(p.parse_args(["--config", str(toml), "--map", "random"])).size == 30
    assert run_config_from_args(p.parse_args(["--config", str(toml), "--map", "std"])).size is None


def test_reconnect_comes_from_the_flag_over_the_config(tmp_path):
    import argparse

    from swarm.runargs import add_run_arguments, run_config_from_args

    p = argparse.ArgumentParser()
    add_run_arguments(p)
    toml = tmp_path / "straight.toml"
    toml.write_text('[episode]\nreconnect = "straight"\n')
    assert run_config_from_args(p.parse_args([])).episode.reconnect == "walk"
    assert run_config_from_args(p.parse_args(["--reconnect", "straight"])).episode.reconnect == "straight"
    assert run_config_from_args(p.parse_args(["--config", str(toml)])).episode.reconnect == "straight"
    assert run_config_from_args(p.parse_args(["--config", str(toml), "--reconnect", "walk"])).episode.reconnect \
        == "walk"
    bad = tmp_path / "bad.toml"
    bad.write_text('[episode]\nreconnect = "teleport"\n')
    r = swarm("sim", "--config", str(bad))
    assert r.returncode == 2 and "reconnect must be 'straight' or 'walk', got 'teleport'" in r.stderr
    assert "Traceback" not in r.stderr



@pytest.mark.parametrize("command", ["sim", "world", "launch"])
@pytest.mark.parametrize(("decider", "says"), [("nosuch", "unknown decider 'nosuch'"),
                                               ("/nonexistent.onnx", "policy '/nonexistent.onnx' not found"),
                                               ("shield:shield:greedy", "says 'shield:' twice"),
                                               ("", "--decider: names no decider"),  # ran the default, unasked
                                               (" ", "--decider: names no decider")])
def test_a_bad_decider_is_refused_for_a_team_of_one_too(tmp_path, command, decider, says):
    """A team of one robot has no follower to run the decider; it is still checked (it was
    taken, and the run went on, exit 0)."""
    extra = ["--no-record", "--out", str(tmp_path / "runs")] if command == "launch" else []
    r = swarm(command, "--robots", "1", "--map", "random", "--size", "30", "--decider", decider, *extra)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and says in lines[0], r.stderr
    assert not (tmp_path / "runs").exists()


def test_names_are_printed_as_they_are_not_as_emoji_or_markup(tmp_path):
    """A policy file x.onnx is 'policy:x:shield' behind the shield: rich would print ':x:' as
    an emoji (and '[...]' as markup); the tables print names literally."""
    import shutil

    shutil.copy(Path(__file__).resolve().parents[1] / "policy" / "checkpoints" / "imitation.onnx", tmp_path / "x.onnx")
    r = swarm("sim", "--robots", "2", "--map", "random", "--size", "30", "--decider", f"shield:{tmp_path / 'x.onnx'}")
    assert r.returncode == 0, r.stderr
    assert "policy:x:shield" in r.stdout and "\u274c" not in r.stdout, r.stdout


def test_swarm_world_says_it_listens_only_once_it_does(tmp_path):
    """With the port taken it said "listening on ..." and then failed: now the one line is the error."""
    import socket

    ep = loopback_endpoint()
    port = int(ep.rsplit(":", 1)[1])
    with socket.socket() as held:
        held.bind(("127.0.0.1", port))
        held.listen()
        r = swarm("world", "--robots", "2", "--map", "random", "--size", "30", "--listen", ep)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "in use" in lines[0], r.stderr
    assert "listening on" not in r.stderr


def test_swarm_world_refuses_listen_and_connect_together():
    r = swarm("world", "--robots", "2", "--listen", loopback_endpoint(), "--connect", loopback_endpoint())
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "--listen and --connect: give one" in lines[0], r.stderr


def test_trajectory_adds_npz_to_a_name_and_not_to_a_device_or_a_pipe(tmp_path):
    """``--trajectory /dev/null`` wrote a regular file /dev/null.npz."""
    from swarm.commands.sim import trajectory_path

    assert trajectory_path(str(tmp_path / "t")) == tmp_path / "t.npz"
    assert trajectory_path(str(tmp_path / "t.npz")) == tmp_path / "t.npz"
    (tmp_path / "plain").write_bytes(b"")  # a regular file without .npz is still a name
    assert trajectory_path(str(tmp_path / "plain")) == tmp_path / "plain.npz"
    os.mkfifo(tmp_path / "fifo")
    assert trajectory_path(str(tmp_path / "fifo")) == tmp_path / "fifo"
    assert trajectory_path("/dev/null") == Path("/dev/null")
    assert trajectory_path("/dev/stdout") == Path("/dev/stdout")  # even when it resolves to a file


def test_swarm_world_checks_its_trajectory_path_before_the_run(tmp_path):
    """It ran the whole episode, then died with a FileNotFoundError from numpy (sim checked it)."""
    for bad, why in (("/proc/x.npz", "--trajectory"), (tmp_path, "--trajectory")):
        r = swarm("world", "--robots", "2", "--trajectory", str(bad), "--listen", loopback_endpoint())
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and why in lines[0], r.stderr


@pytest.mark.timeout(120)
def test_launch_hands_its_log_level_to_every_node(tmp_path):
    """swarm launch --log-level INFO: the world's and each robot's INFO lines are in the run's logs."""
    r = swarm("launch", "--robots", "2", "--map", "random", "--size", "30", "--no-record", "--no-progress",
              "--log-level", "info", "--run", "logs-x", "--out", str(tmp_path / "runs"))
    assert r.returncode == 0, r.stderr
    run = tmp_path / "runs" / "logs-x"
    assert "all 2 robots are up" in (run / "world.log").read_text()
    for k in (0, 1):
        assert f"robot {k}: " in (run / f"robot-{k}.log").read_text() and " decisions, " in (run / f"robot-{k}.log").read_text()
    bad = swarm("launch", "--robots", "2", "--log-level", "loud", "--out", str(tmp_path / "runs2"))
    lines = bad.stderr.strip().splitlines()
    assert bad.returncode == 2 and len(lines) == 1 and "--log-level 'loud': use DEBUG, INFO, WARNING or ERROR" in lines[0]
    assert not (tmp_path / "runs2").exists()


@pytest.mark.timeout(120)
def test_a_recording_saved_into_a_folder_named_like_the_run_is_the_one_view_opens(tmp_path):
    """run.json says --save put it elsewhere ("saved"); swarm view of the run folder opens it
    (it was taken for the run folder's own copy, which is not there)."""
    from swarm.commands.view import resolve_recording

    save = tmp_path / "rec" / "demo-x" / "demo-x.rrd"
    r = swarm("launch", "--robots", "2", "--map", "random", "--size", "30", "--no-progress", "--run", "demo-x",
              "--out", str(tmp_path / "runs"), "--save", str(save))
    assert r.returncode == 0, r.stderr
    run_json = json.loads((tmp_path / "runs" / "demo-x" / "run.json").read_text())
    assert run_json["saved"] is True and run_json["recording"] == str(save) and run_json["merged"] is True
    assert resolve_recording(tmp_path / "runs" / "demo-x") == save


def test_every_command_that_takes_a_policy_refuses_a_doubled_shield_on_a_file_that_exists(tmp_path):
    """eval, launch/world and policy set took one 'shield:' off by hand and then said
    "policy 'shield:p.onnx' not found" of a file that is there."""
    import shutil

    p = tmp_path / "p.onnx"
    shutil.copy(Path(__file__).resolve().parents[1] / "policy" / "checkpoints" / "imitation.onnx", p)
    spec = f"shield:shield:{p}"
    for argv in (["eval", "--policy", spec, "--episodes", "1"],
                 ["world", "--robots", "3", "--policy", f"2={spec}"],
                 ["launch", "--robots", "3", "--policy", f"2={spec}", "--out", str(tmp_path / "runs")],
                 ["policy", "set", "--robot", "1", spec, "--run", "nosuch", "--connect", loopback_endpoint()]):
        r = swarm(*argv)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and "says 'shield:' twice" in lines[0], (argv, r.stderr)


def test_decider_and_a_bare_policy_together_are_refused():
    """Both set every follower; --policy silently won."""
    for extra in ([], ["world", "--listen", loopback_endpoint()]):
        argv = ["--decider", "greedy", "--policy", "nearest"]
        r = swarm(*(extra[:1] or ["sim"]), *argv, *extra[1:])
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and "both set every follower's decider; give one" in lines[0], r.stderr


def test_eval_refuses_a_second_policy_rather_than_evaluate_only_the_last():
    r = swarm("eval", "--policy", "greedy-conn", "--policy", "nearest", "--episodes", "1")
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and lines == ["swarm eval: error: --policy is given 2 times ('greedy-conn', 'nearest'); "
                                           "swarm eval evaluates one: run it once per policy"], r.stderr


def test_train_and_bench_without_a_subcommand_name_their_choices():
    r = swarm("train")
    assert r.returncode == 2 and "`swarm train imitate`" in r.stderr and "`swarm train mcts`" in r.stderr, r.stderr
    r = swarm("bench")
    assert r.returncode == 2 and r.stderr == "swarm bench: error: choose a benchmark: paper (see swarm bench --help)\n"


def test_tables_fold_long_names_rather_than_cut_them(monkeypatch) -> None:
    """Piped output is 80 columns wide: a map's or decider's name must stay whole (folded onto a
    second line), not end in '…' (``office-4…`` was all two different maps showed)."""
    import io

    from swarm.commands import console
    from swarm.commands.eval import COLUMNS
    from swarm.commands.eval import table as eval_table
    from swarm.commands.sim import metrics_table

    monkeypatch.delenv("COLUMNS", raising=False)
    row = {k: 123.456 for _, k in COLUMNS} | {"map": "office-100x100-s12345", "ticks": 1234, "decisions": 321}
    summary = {name: {k: 1.0 for _, k in COLUMNS[1:]} for name in ("mean", "std")}
    sim_row = {"map": "office-100x100-s12345", "decider": "shield:policy/checkpoints/default.onnx",
               "n_robots": 5, "ticks": 1234, "comm_ratio": 1.0, "coverage": 0.999, "max_distance": 432.1,
               "decisions": 321, "disconnections": 0, "sweep_bound": 100.5, "reach_bound": 88.0,
               "done_reason": "explored", "wall_s": 1.234}
    def column(text: str, k: int) -> str:  # column k's cells of the body, line after line, joined
        return "".join(line.split("│")[k + 1].strip() for line in text.splitlines() if line.startswith("│"))

    # a terminal of 80 columns: the eval table's map folds
    buf = io.StringIO()
    console(file=buf, width=80).print(eval_table([row], summary, "t"))
    assert "…" not in buf.getvalue() and sim_row["map"] in column(buf.getvalue(), 0), buf.getvalue()
    # piped (a file, no COLUMNS): each table as wide as it needs, every cell whole on one line
    for t, cells in ((eval_table([row], summary, "t"), (sim_row["map"], "123.456")),
                     (metrics_table([sim_row]), (sim_row["map"], sim_row["decider"], "432.100", "explored"))):
        buf = io.StringIO()
        console(file=buf).print(t)
        text = buf.getvalue()
        assert "…" not in text and all(c in text for c in cells), text


def test_sim_says_when_the_configs_runtime_is_not_its_own(tmp_path, capsys):
    """``[runtime] loss = 0.5`` was silently an ideal radio in ``swarm sim``."""
    from swarm.cli import main

    conf = tmp_path / "r.toml"
    conf.write_text("[runtime]\nloss = 0.5\nlatency_ticks = 5\n")
    small = ["--map", "random", "--size", "20", "--robots", "2", "--decider", "greedy-conn"]
    assert main(["sim", "--config", str(conf), *small]) == 0
    err = capsys.readouterr().err
    assert "note: the config's [runtime] (loss = 0.5, latency_ticks = 5) is for swarm launch and swarm world" in err
    conf.write_text("[runtime]\nready_timeout = 30\n")  # nothing an episode would miss
    assert main(["sim", "--config", str(conf), *small]) == 0
    assert "[runtime]" not in capsys.readouterr().err



@pytest.mark.parametrize(("runtime", "says"), [
    ("latency_ticks = 500", "latency_ticks = 500 in the config's [runtime] is not below the episode's tick cap (300)"),
    ('mode = "realtime"\nrate = 10\nlatency_ms = 30000', "latency_ms = 30000 in the config's [runtime] is not below"),
])
def test_sim_refuses_a_runtime_that_launch_refuses_under_any_flags(tmp_path, runtime, says):
    """A latency no datagram could outlast: swarm launch refuses it whatever its flags, and swarm
    sim noted that [runtime] was not its own and ran (one config, two answers)."""
    conf = tmp_path / "r.toml"
    conf.write_text(f"[episode]\nmax_ticks = 300\n[runtime]\n{runtime}\n")
    for command in ("sim", "launch"):
        extra = ["--no-record", "--out", str(tmp_path / "runs")] if command == "launch" else []
        r = swarm(command, "--config", str(conf), "--map", "random", "--size", "20", "--robots", "2", *extra)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and says in lines[0], (command, r.stderr)
    assert not (tmp_path / "runs").exists()


def test_the_exact_lidar_is_a_flag_or_a_config_key_and_a_bad_name_is_one_line(tmp_path):
    """``--lidar exact`` and ``[episode.sensor] rays = "exact"`` run the same episode, saved
    in the JSON's settings; the default (sampled) runs another on this maze; a model that is
    neither is refused in one line (and so is --los's, the line of sight's)."""
    (tmp_path / "exact.toml").write_text('[episode.sensor]\nrays = "exact"\n')
    base = ["sim", "--robots", "3", "--map", "maze", "--size", "30", "--seed", "1", "--decider", "greedy-conn"]
    got = {}
    for name, extra in {"flag": ["--lidar", "exact"], "config": ["--config", "exact.toml"], "default": []}.items():
        r = swarm(*base, *extra, "--json", f"{name}.json", cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        got[name] = json.loads((tmp_path / f"{name}.json").read_text())
    assert got["flag"]["config"]["episode"]["sensor"]["rays"] == "exact"
    assert got["default"]["config"]["episode"]["sensor"]["rays"] == "sampled"
    assert got["flag"]["metrics"]["coverage_curve"] == got["config"]["metrics"]["coverage_curve"]
    assert got["flag"]["metrics"]["coverage_curve"] != got["default"]["metrics"]["coverage_curve"]
    (tmp_path / "bad.toml").write_text('[episode.sensor]\nrays = "perfect"\n')
    (tmp_path / "badlos.toml").write_text('[episode.comm]\nlos = "perfect"\n')
    for extra in (["--config", "bad.toml"], ["--lidar", "perfect"], ["--config", "badlos.toml"], ["--los", "perfect"]):
        r = swarm("sim", *extra, cwd=tmp_path)
        lines = [x for x in r.stderr.splitlines() if x.strip()]
        assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
        assert "exact" in lines[0], lines[0]


def test_the_exact_line_of_sight_is_a_flag_or_a_config_key(tmp_path):
    """``--comm-model los --los exact`` and ``[episode.comm] los = "exact"``: the same episode,
    saved in the JSON's settings."""
    (tmp_path / "los.toml").write_text('[episode.comm]\nmodel = "los"\nlos = "exact"\n')
    base = ["sim", "--robots", "4", "--map", "office", "--size", "40", "--seed", "3", "--decider", "greedy-conn",
            "--max-ticks", "300"]
    got = {}
    for name, extra in {"flag": ["--comm-model", "los", "--los", "exact"], "config": ["--config", "los.toml"]}.items():
        r = swarm(*base, *extra, "--json", f"{name}.json", cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        got[name] = json.loads((tmp_path / f"{name}.json").read_text())
    assert got["flag"]["config"]["episode"]["comm"] == {"rho": 25.0, "model": "los", "los": "exact"}
    assert got["flag"]["metrics"]["coverage_curve"] == got["config"]["metrics"]["coverage_curve"]

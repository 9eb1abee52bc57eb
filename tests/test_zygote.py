"""The zygote that forks robots for ``swarm launch`` (deploy.zygote): what a forked command
gets (log, environment, directory, exit code, name), that it is the caller's own child,
and that bad requests and threads stop it from forking. Every process is ended by PID."""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from pathlib import Path

import pytest

from deploy import zygote
from swarm.transport import free_port

pytestmark = [pytest.mark.timeout(90),
              pytest.mark.skipif(not zygote.available(), reason="forking robots needs Linux's PR_SET_CHILD_SUBREAPER")]


@pytest.fixture
def zyg(tmp_path: Path):
    z = zygote.Zygote(log_path=tmp_path / "zygote.log")
    try:
        yield z
    finally:
        z.close()
        assert z.proc.returncode == 0, (tmp_path / "zygote.log").read_text()


def _ppid(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        stat = f.read()
    return int(stat[stat.rindex(")") + 2:].split()[1])


def test_a_forked_command_gets_its_log_environment_directory_and_exit_code(tmp_path: Path) -> None:
    runs = tmp_path / "no-runs"
    # the zygote's own environment names a runs folder; the robots' do not all: each gets its own
    z = zygote.Zygote(env={**os.environ, "SWARM_RUNS_DIR": str(runs)}, log_path=tmp_path / "zygote.log")
    try:
        work = tmp_path / "work"
        (work / "runs").mkdir(parents=True)
        (work / "runs" / "latest.json").write_text("{broken")
        env = {k: v for k, v in os.environ.items() if k != "SWARM_RUNS_DIR"}
        bad = z.spawn(["robot", "--id", "-3"], tmp_path / "bad.log", env)
        status = z.spawn(["status"], tmp_path / "status.log", {**env, "SWARM_RUNS_DIR": str(runs)}, cwd=work)
        other = z.spawn(["status"], tmp_path / "other.log", env, cwd=work)  # ./runs in its own folder
        assert bad.wait(30) == 2 and status.wait(30) == 1 and other.wait(30) == 2  # a corrupt record is bad input
    finally:
        z.close()
    assert (tmp_path / "bad.log").read_text().strip() == "swarm robot: error: --id must be a robot id in [0, 65535], got -3"
    assert "no live run found" in (tmp_path / "status.log").read_text()
    assert "runs/latest.json is not a run record" in (tmp_path / "other.log").read_text()


def test_a_forked_robot_is_our_child_bears_its_name_and_ends_by_pid(tmp_path: Path, zyg) -> None:
    port = free_port()  # nobody listens: the robot waits for its router
    p = zyg.spawn(["robot", "--id", "3", "--run", "zyg", "--connect", f"tcp/127.0.0.1:{port}", "--join-timeout", "60"],
                  tmp_path / "robot.log", dict(os.environ))
    try:
        assert _ppid(p.pid) == os.getpid()  # adopted: waited for by PID like any child
        deadline = time.monotonic() + 10  # the fork may not have run yet: it names itself first
        while Path(f"/proc/{p.pid}/comm").read_text().strip() != "swarm-robot-3" and time.monotonic() < deadline:
            time.sleep(0.01)
        assert Path(f"/proc/{p.pid}/comm").read_text().strip() == "swarm-robot-3"
        while os.getsid(p.pid) != p.pid and time.monotonic() < deadline:
            time.sleep(0.01)
        assert os.getsid(p.pid) == p.pid  # its own session, as start_new_session gives
        time.sleep(0.5)
        assert p.poll() is None
    finally:
        if p.poll() is None:
            os.kill(p.pid, signal.SIGKILL)
    assert p.wait(10) == -signal.SIGKILL
    assert p.poll() == -signal.SIGKILL  # reaped once, then remembered


def test_a_bad_request_is_answered_and_the_zygote_goes_on(tmp_path: Path, zyg) -> None:
    zyg.wait_ready()
    for line in (b"not json\n", b'{"argv": "robot"}\n', json.dumps({"argv": [1], "log": "x", "env": {}, "cwd": "/"}).encode() + b"\n"):
        zyg.proc.stdin.write(line)
        zyg.proc.stdin.flush()
        assert "error" in zyg._read(10, "an answer")
    ok = zyg.spawn(["robot", "--id", "-1"], tmp_path / "after.log", dict(os.environ))
    assert ok.wait(30) == 2


def test_the_zygote_never_forks_beside_another_thread(tmp_path: Path) -> None:
    import subprocess

    code = ("from deploy import zygote\n"
            "zygote._threads = lambda: 2\n"
            "try:\n"
            "    zygote._fork({'argv': ['robot', '--id', '-1'], 'log': 'x.log', 'env': {}, 'cwd': '.'})\n"
            "except zygote.ZygoteError as exc:\n"
            "    print(exc)\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "the zygote has 2 threads: it will not fork"
    assert not (tmp_path / "x.log").exists()  # nothing was forked


def test_the_preload_starts_no_thread(tmp_path: Path) -> None:
    """What makes forking safe: after every preloaded import the process has one thread."""
    import subprocess

    code = ("import os, importlib; from deploy import zygote\n"
            "for m in zygote.PRELOAD: importlib.import_module(m)\n"
            "print(len(os.listdir('/proc/self/task')))")
    env = {k: v for k, v in os.environ.items() if k not in zygote.ONE_THREAD_ENV}
    env.update(dict.fromkeys(zygote.ONE_THREAD_ENV, "1"))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "1"


@pytest.mark.parametrize("how", ["crash", "hang"])
def test_a_zygote_that_cannot_start_is_an_error_not_a_hang(tmp_path: Path, how: str) -> None:
    shadow = tmp_path / "shadow"
    shadow.mkdir()  # a numpy that breaks or hangs, first on the zygote's path
    (shadow / "numpy.py").write_text("raise ImportError('no numpy here')\n" if how == "crash" else "import time\ntime.sleep(60)\n")
    z = zygote.Zygote(env={**os.environ, "PYTHONPATH": str(shadow)}, log_path=tmp_path / "z.log", ready_timeout_s=3)
    t0 = time.monotonic()
    try:
        with pytest.raises(zygote.ZygoteError, match="ended" if how == "crash" else "within 3 s"):
            z.wait_ready()
        assert time.monotonic() - t0 < 20
    finally:
        z.close()
    assert z.proc.returncode is not None


def test_a_spawn_the_zygote_does_not_answer_leaves_nothing_behind(tmp_path: Path) -> None:
    z = zygote.Zygote(log_path=tmp_path / "zygote.log")
    try:
        z.wait_ready()
        os.kill(z.proc.pid, signal.SIGSTOP)  # it never answers
        with pytest.raises(zygote.ZygoteError, match="within 1 s"):
            z.spawn(["robot", "--id", "-1"], tmp_path / "r.log", dict(os.environ), timeout_s=1)
        assert z.proc.wait(10) == -signal.SIGKILL  # killed, not left stopped
    finally:
        z.close()
    assert not any(zygote._is_zygote_command(zygote._cmdline(p)) for p in zygote._children())


def test_a_robot_the_zygote_forked_but_never_reported_is_ended(tmp_path: Path) -> None:
    port = free_port()
    z = zygote.Zygote(log_path=tmp_path / "zygote.log")
    p = None
    try:
        p = z.spawn(["robot", "--id", "1", "--run", "zyg", "--connect", f"tcp/127.0.0.1:{port}", "--join-timeout", "60"],
                    tmp_path / "robot.log", dict(os.environ))
        z.spawned.discard(p.pid)  # as if its answer were lost
        z._end_strays()
        assert p.pid not in zygote._children()
        with pytest.raises(ChildProcessError):
            os.waitpid(p.pid, os.WNOHANG)  # ended and reaped
    finally:
        if p is not None and p.pid in zygote._children():
            os.kill(p.pid, signal.SIGKILL)
            os.waitpid(p.pid, 0)
        z.close()
    assert z.proc.returncode == -signal.SIGKILL  # the zygote that failed is ended too

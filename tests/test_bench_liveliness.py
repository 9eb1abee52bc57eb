"""bench_liveliness: how soon a dead or hung robot is noticed, by the world and its peers."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "bench" / "bench_liveliness.py"

pytestmark = pytest.mark.timeout(180)


@pytest.mark.parametrize(("args", "says"), [
    (["--how", "never"], "unknown --how 'never'; use killed and/or hung"),
    (["--modes", "fast"], "unknown mode 'fast'; use lockstep and/or realtime"),
    (["--modes", ","], "--modes names no mode; use lockstep and/or realtime"),  # was an empty report, exit 0
    (["--how", ""], "--how names no case; use killed and/or hung"),
    (["--robots", "1"], "bench_liveliness.py: error: argument --robots: 1 is out of range: use 2..64 (see --help)"),
    (["--trials", "0"], "bench_liveliness.py: error: argument --trials: 0 is out of range: use 1 or more (see --help)"),
])
def test_bad_arguments_exit_2_with_one_line(tmp_path, args, says) -> None:
    r = subprocess.run([sys.executable, str(BENCH), *args, "--out", str(tmp_path)], capture_output=True, text=True,
                       timeout=60)
    want = says if says.startswith("bench_liveliness.py") else f"bench_liveliness: {says}"
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [want], r.stderr
    assert not list(tmp_path.iterdir())


def test_one_trial_measures_the_world_and_every_peer(tmp_path) -> None:
    """A real trial: a killed robot, lockstep and realtime; every surviving robot's notice
    time is read from its own log, and the report says which target it met."""
    r = subprocess.run([sys.executable, str(BENCH), "--trials", "1", "--robots", "3", "--how", "killed",
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=170)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = json.loads((tmp_path / "bench_liveliness.json").read_text())["trials"]
    assert [(x["mode"], x["how"]) for x in rows] == [("lockstep", "killed"), ("realtime", "killed")]
    for x in rows:
        assert sorted(x["peers_s"]) == ["0", "1"]  # JSON keys: the two survivors of 3
        assert 0 <= x["world_s"] <= min(x["peers_s"].values()), x  # the world tells the peers
    md = (tmp_path / "bench_liveliness.md").read_text()
    assert "| lockstep | killed |" in md and "| realtime | killed |" in md


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_benchs_nodes_die_with_it() -> None:
    """The bench starts its world and robots in sessions of their own; a bench killed (its
    test's timeout) left them running. ``dying_with_me`` ties each to the bench's life."""
    import os
    import signal
    import time

    from runtime_helpers import running

    code = ("import subprocess, sys, time\n"
            "from worldsim.pools import dying_with_me\n"
            "c = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'], start_new_session=True,"
            " preexec_fn=dying_with_me())\n"
            "print(c.pid, flush=True)\n"
            "time.sleep(60)\n")
    bench = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=REPO)
    child = int(bench.stdout.readline())
    try:
        assert running(child)
        bench.kill()
        bench.wait(timeout=10)
        deadline = time.monotonic() + 10
        while running(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not running(child)
    finally:
        if running(child):
            os.kill(child, signal.SIGKILL)
        if bench.poll() is None:
            bench.kill()
            bench.wait(timeout=10)
        bench.stdout.close()

"""Faults with real processes: the world node dies; a robot is slow to decide."""

from __future__ import annotations

import signal
import time

import pytest
from runtime_helpers import Procs, endpoint, read_json

pytestmark = [pytest.mark.slow, pytest.mark.timeout(120)]


def test_robots_hold_and_exit_when_the_world_node_dies(tmp_path):
    ep, run = endpoint(), "wkill"
    with Procs(tmp_path) as procs:
        procs.start("world", "world", "--map", "std", "--robots", "3", "--mode", "realtime", "--rate", "20",
                    "--decider", "greedy-conn", "--run", run, "--listen", ep, "--log-level", "INFO")
        for i in range(3):
            procs.start(f"robot{i}", "robot", "--id", str(i), "--run", run, "--connect", ep)
        deadline = time.monotonic() + 60
        while "the episode starts" not in procs.log("world") and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.0)
        t0 = time.monotonic()
        procs.kill("world", signal.SIGKILL)
        codes = [procs.wait(f"robot{i}", 15) for i in range(3)]
        took = time.monotonic() - t0
        assert codes == [3, 3, 3], [procs.log(f"robot{i}") for i in range(3)]
        # lease 1 s (robots' client sessions) + 2 s
        assert took <= 3.0 + 0.5, f"robots took {took:.2f} s to leave"
        for i in range(3):
            log = procs.log(f"robot{i}")
            assert "the world node is gone; holding position and exiting" in log
            assert "Traceback" not in log


def test_a_slow_robot_does_not_stall_the_others_in_realtime(tmp_path):
    """Robot 2 takes 1.5 s per decision (injected); the world keeps ticking at its rate,
    robot 1 keeps deciding, and robot 2 stands still while it thinks."""
    ep, run = endpoint(), "slow1"
    out, traj = tmp_path / "m.json", tmp_path / "t.npz"
    with Procs(tmp_path) as procs:
        procs.start("world", "world", "--map", "std", "--robots", "3", "--mode", "realtime", "--rate", "20",
                    "--max-ticks", "120", "--decider", "greedy-conn", "--run", run, "--listen", ep,
                    "--json", str(out), "--trajectory", str(traj))
        procs.start("robot0", "robot", "--id", "0", "--run", run, "--connect", ep)
        procs.start("robot1", "robot", "--id", "1", "--run", run, "--connect", ep)
        procs.start("robot2", "robot", "--id", "2", "--run", run, "--connect", ep,
                    env={"SWARM_INJECT_DECISION_DELAY": "1.5"})
        t0 = time.monotonic()
        assert procs.wait("world", 60) == 0, procs.log("world")
        wall = time.monotonic() - t0
    d = read_json(out)
    assert d["metrics"]["ticks"] == 120
    assert wall < 120 / 20 + 8, f"the world stalled: {wall:.1f} s for 120 ticks at 20 Hz"
    import numpy as np

    dec = np.load(traj)["decisions"]
    fast = int((dec[:, 1] == 1).sum())
    slow = int((dec[:, 1] == 2).sum())
    assert fast >= 3 * max(1, slow), (fast, slow)
    assert slow >= 1

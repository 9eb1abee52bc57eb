"""What a robot process has imported by the time it is ready: nothing its configuration does not
use. Eight robots starting at once on two cores are ready only when the last one's start-up CPU
is spent, so a module that creeps into every robot's start-up costs the team its import time."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from runtime_helpers import Procs, endpoint, owned

pytestmark = pytest.mark.timeout(120)

REPO = Path(__file__).resolve().parents[1]

# `swarm robot ARGS`, writing its sys.modules to OUT when it logs that it is ready
ROBOT = r'''
import logging, runpy, sys
out = sys.argv.pop(1)

class Dump(logging.Handler):
    def emit(self, record):
        if str(record.msg).startswith("robot %d ready at"):
            with open(out + ".part", "w") as f:
                f.write("\n".join(sorted(sys.modules)) + "\n")
            import os
            os.replace(out + ".part", out)

logging.getLogger("swarm.robot_node").addHandler(Dump())
sys.argv = ["swarm", *sys.argv[1:]]
runpy.run_module("swarm", run_name="__main__")
'''

NEVER = ("torch", "rerun", "tomllib", "scipy", "rich", "pettingzoo", "policy.network", "policy.imitation",
         "policy.mcts")
"""Not in a robot without recording: torch (an ONNX policy or a baseline), Rerun, the TOML reader
(a robot reads no --config), the training code and the CLI's tables."""


def test_a_ready_robot_has_imported_only_what_its_decider_needs(tmp_path: Path) -> None:
    ep, run = endpoint(), "startup"
    onnx = REPO / "policy" / "checkpoints" / "default.onnx"
    robots = {1: "greedy-conn", 2: str(onnx)}  # a baseline, and the shipped ONNX policy
    with Procs(tmp_path) as procs:
        procs.start("world", "world", "--map", "std", "--robots", "3", "--decider", "greedy-conn", "--run", run,
                    "--listen", ep, "--ready-timeout", "60")
        started = []
        for rid, spec in robots.items():
            log = open(tmp_path / f"robot{rid}.log", "w")  # noqa: SIM115 - closed below
            started.append(subprocess.Popen(
                [sys.executable, "-c", ROBOT, str(tmp_path / f"modules{rid}.txt"), "robot", "--id", str(rid),
                 "--run", run, "--connect", ep, "--policy", spec, "--log-level", "INFO"],
                stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
                env=dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))))
            log.close()
        with owned(*started):
            deadline = time.monotonic() + 90
            while not all((tmp_path / f"modules{r}.txt").is_file() for r in robots) and time.monotonic() < deadline:
                assert all(p.poll() is None for p in started), [(tmp_path / f"robot{r}.log").read_text() for r in robots]
                time.sleep(0.1)
            missing = [r for r in robots if not (tmp_path / f"modules{r}.txt").is_file()]
            assert not missing, [(tmp_path / f"robot{r}.log").read_text() for r in missing]
            mods = {r: set((tmp_path / f"modules{r}.txt").read_text().split()) for r in robots}
    for rid, spec in robots.items():
        have = [m for m in NEVER if m in mods[rid]]
        assert not have, f"robot {rid} ({spec}) imported {have} by the time it was ready"
    assert "onnxruntime" in mods[2] and "policy.decider" in mods[2]  # the ONNX robot did load its policy
    assert "onnxruntime" not in mods[1] and "policy" not in mods[1]  # a baseline loads nothing of it

"""Multi-process: the lockstep runtime stays exact while robot processes are slow at random
moments (a seeded schedule stops them with SIGSTOP for a few to tens of milliseconds and
continues them), so that the team's messages come in late and in varied orders.

Every process is started by the test and ended by PID (runtime_helpers.Procs); every robot
the schedule stopped is continued (SIGCONT) before the test ends, however it ends."""

from __future__ import annotations

import contextlib
import os
import random
import signal
import threading

import numpy as np
import pytest
from runtime_helpers import Procs, endpoint, read_json

pytestmark = [pytest.mark.slow, pytest.mark.timeout(120)]

# Line of sight, no pacing, six robots on a small office: the team splits and joins often
# (13 disconnections in 191 ticks), and robots have a peer come into reach in the middle of a
# batch of observations, whose earlier ticks the medium has not routed yet (it takes the
# robots' states in only while it waits, at a tick with a decision): their whole
# belief must first hold what was routed to them through the tick before (the whole-belief
# wait, swarm.protocol step 2). Without that wait robot 5 decided at tick 147 on knowledge
# that differed from the engine's, 7 digests differed in all and the episode took 105
# decisions against 103 in process, in every run, stalled or not: what a robot that does
# not wait has heard is fixed by the batches, not by timing (the office case of
# test_runtime.py, 5 robots, passes without the wait, stalled or not). The stalls check
# that the wait keeps the episode exact whichever robot is late: the one that waits (its
# want comes after the others' states), or the others (their states come after its want).
CASE = ["--map", "office", "--size", "40", "--robots", "6", "--seed", "11", "--rho", "11", "--sensor-range", "8",
        "--max-ticks", "500", "--decider", "greedy-conn", "--pacing", "off", "--comm-model", "los"]
N = 6


class _Stalls(threading.Thread):
    """Stops one or two robots at a time (chosen at random) for ``pause_s`` seconds and
    continues them, with a pause of ``gap_s`` between, until :meth:`finish`. A robot stopped
    is continued before the next is chosen and, whatever happens, before :meth:`finish`
    returns; a stop never lasts near the link's lease (1 s), so no robot is dropped."""

    def __init__(self, pids: list[int], seed: int, pause_s=(0.002, 0.04), gap_s=(0.0, 0.015)):
        super().__init__(name="stalls", daemon=True)
        self.pids, self.rng, self.pause_s, self.gap_s = pids, random.Random(seed), pause_s, gap_s
        self.stopped: set[int] = set()
        self.lock = threading.Lock()
        self.quit = threading.Event()
        self.count = 0
        self.robots_stopped: set[int] = set()
        self.error: BaseException | None = None

    def _signal(self, pid: int, sig: int) -> None:
        # a robot that has ended is a zombie until the test reaps it (after finish): its
        # pid is not reused meanwhile
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, sig)

    def _cont_all(self) -> None:
        with self.lock:
            for pid in sorted(self.stopped):
                self._signal(pid, signal.SIGCONT)
            self.stopped.clear()

    def run(self) -> None:
        try:
            while not self.quit.is_set():
                k = self.rng.choice([1, 1, 2])
                who = self.rng.sample(range(len(self.pids)), k)
                with self.lock:
                    for i in who:
                        self.stopped.add(self.pids[i])
                        self._signal(self.pids[i], signal.SIGSTOP)
                self.count += 1
                self.robots_stopped.update(who)
                self.quit.wait(self.rng.uniform(*self.pause_s))
                self._cont_all()
                self.quit.wait(self.rng.uniform(*self.gap_s))
        except BaseException as exc:  # reported by finish: a thread's exception would be a warning
            self.error = exc
        finally:
            self._cont_all()

    def finish(self) -> None:
        self.quit.set()
        if self.is_alive():
            self.join(10)
        self._cont_all()  # in case the thread never started, or is stuck


def test_lockstep_stays_exact_while_robots_are_stopped_at_random_moments(tmp_path, capsys):
    from swarm.cli import main as cli_main

    ref, ref_traj = tmp_path / "sim.json", tmp_path / "sim.npz"
    out, traj = tmp_path / "m.json", tmp_path / "t.npz"
    assert cli_main(["sim", *CASE, "--json", str(ref), "--trajectory", str(ref_traj)]) == 0
    capsys.readouterr()
    want = read_json(ref)["metrics"]
    assert want["comm_ratio"] < 1 and want["disconnections"] > 3, "the case must split and join the team"

    ep, run = endpoint(), "stalls"
    with Procs(tmp_path) as procs:
        procs.start("world", "world", *CASE, "--run", run, "--listen", ep, "--ready-timeout", "60",
                    "--log-level", "INFO", "--json", str(out), "--trajectory", str(traj))
        # each decision takes 30 ms at least (65 ticks have one: 2 s), so the episode outlasts 20 of
        # the schedule's stops (one in 28 ms) however fast the host: without it the episode took
        # 2.3 s here, and with the schedule 10 times slower (as on a host 10 times faster) only
        # 22 stops came in while it ran
        robots = [procs.start(f"robot{i}", "robot", "--id", str(i), "--run", run, "--connect", ep,
                              env={"SWARM_INJECT_DECISION_DELAY": "0.03"}) for i in range(N)]
        stalls = _Stalls([p.pid for p in robots], seed=20261224)
        try:
            procs.wait_for_log("world", "the episode starts", 60)
            stalls.start()
            rc = procs.wait("world", 90)
            during = stalls.count  # stops while the episode ran
        finally:
            stalls.finish()
        assert stalls.error is None, repr(stalls.error)
        assert rc == 0, procs.log("world")
        for i in range(N):
            assert procs.wait(f"robot{i}", 15) == 0, procs.log(f"robot{i}")
        log = procs.log("world")
    print(f"{during} stops of {sorted(stalls.robots_stopped)} while the episode ran")
    assert during >= 20 and len(stalls.robots_stopped) == N, "the schedule must stall the robots often, each of them"

    got = read_json(out)
    # a stalled robot is late, not lost
    assert got["lost"] == [] and "liveliness token is gone" not in log, log
    for key in ("ticks", "decisions", "comm_ratio", "coverage", "disconnections", "done_reason"):
        assert got["metrics"][key] == want[key], (key, got["metrics"][key], want[key])
    assert got["counters"]["digest_mismatch"] == 0, log
    assert got["counters"]["dropped_malformed"] == 0
    a, b = np.load(traj), np.load(ref_traj)
    assert a["pos"].shape == b["pos"].shape
    for t in range(len(b["pos"])):  # tick by tick, so a failure names the first differing tick
        assert (a["pos"][t] == b["pos"][t]).all(), f"positions differ at tick {t}"
    assert (a["decisions"] == b["decisions"]).all()
    assert (a["connected"] == b["connected"]).all()

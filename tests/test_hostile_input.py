"""Hostile input: 10,000 malformed, truncated, oversized and wrong-type payloads on every key
the robots and the world node listen to cause no crash and no hang, and are counted."""

from __future__ import annotations

import json
import random
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest
import zenoh
from runtime_helpers import Procs, endpoint, read_json

from swarm.keys import Keys
from swarm.messages import PROTOCOL_VERSION, Ack, Clock, LeaderGoto, Metrics, encode
from swarm.protocol import DecideReq, ObsBatch, TickObs
from swarm.transport import client_config, open_session

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]


def payloads(rng: random.Random, n: int):
    """Garbage of every kind: random bytes, truncated valid messages, oversized blobs,
    wrong versions, wrong types, valid messages of the wrong type, hostile field values."""
    valid = [
        encode(Clock(tick=1, phase="x", done=False)),
        encode(Metrics(tick=3, coverage=0.5, connected=True, n_components=1)),
        encode(Ack(ok=True, detail="hi")),
        encode(LeaderGoto(x=10**6, y=10**6)),  # well formed, off the map
        encode(DecideReq(tick=1, robot=1, seq=1, rx_seq=10**9, goal_row=-1, goal_col=-1)),
    ]
    obs = TickObs(tick=1, robot=1, pose=(5, 5), path_idx=0, cells=np.zeros((2, 2), np.int32), codes=b"\x01\x01",
                  peers=(), alive=b"\x01", arrived=True, blocked=False, decide=False, rx_seq=0)
    for k in range(n):
        kind = k % 8
        if kind == 0:
            yield rng.randbytes(rng.randint(0, 200))
        elif kind == 1:
            v = rng.choice(valid)
            yield v[: rng.randint(0, len(v) - 1)]
        elif kind == 2:
            yield b"\x00" * (1 << 20) + b"x" if k % 64 == 2 else rng.randbytes(5000)
        elif kind == 3:
            yield msgpack.packb({"v": 99, "t": "clock", "tick": 1, "phase": "x", "done": False})
        elif kind == 4:
            yield msgpack.packb({"v": PROTOCOL_VERSION, "t": "tick_obs", "tick": "one", "robot": True})
        elif kind == 5:
            yield rng.choice(valid)  # a valid message of a type this key does not take
        elif kind == 6:  # a tick_obs with inconsistent fields (codes for 2 cells, alive for 1 robot)
            yield encode(obs) if k % 16 == 6 else encode(ObsBatch(robot=1, obs=(obs,) * 3))
        else:
            yield msgpack.packb([1, 2, {"deep": [[[[[]]]]]}] * rng.randint(1, 50))


def test_ten_thousand_bad_payloads_no_crash_no_hang(tmp_path):
    ep = endpoint()
    run = "fuzz1"
    out = tmp_path / "m.json"
    keys = Keys(run)
    n_robots = 3
    with Procs(tmp_path) as procs:
        # 10 Hz: the map takes about 190 ticks (19 s) to explore, so the team is still up for the
        # status query after the flood on a loaded host (at 40 Hz it could be done first)
        procs.start("world", "world", "--map", "random", "--size", "50", "--seed", "3", "--robots", str(n_robots),
                    "--mode", "realtime", "--rate", "10", "--max-ticks", "500", "--decider", "greedy-conn",
                    "--run", run, "--listen", ep, "--json", str(out), "--ready-timeout", "60", "--log-level", "INFO")
        for i in range(n_robots):
            procs.start(f"robot{i}", "robot", "--id", str(i), "--run", run, "--connect", ep)
        targets = [keys.control, keys.clock, keys.metrics]
        for i in range(n_robots):
            targets += [keys.obs(i), keys.rx(i), keys.tx(i), keys.cmd(i)]
        rng = random.Random(7)
        sent = 0
        with open_session(client_config([ep], connect_timeout_ms=20000)) as s:
            procs.wait_for_log("world", "the episode starts", 60)  # the team is up and the episode runs
            for p in payloads(rng, 10_000):
                s.put(targets[sent % len(targets)], p)
                sent += 1
                if sent % 500 == 0:
                    for name, proc in procs.procs.items():
                        assert proc.poll() is None, f"{name} died: {procs.log(name)[-2000:]}"
            # the team still answers its status queryable
            r = subprocess.run([sys.executable, "-m", "swarm", "status", "--run", run, "--connect", ep, "--json",
                                "--timeout", "3"], capture_output=True, text=True, timeout=30)
            assert r.returncode == 0, r.stderr
            statuses = {x["robot"]: x for x in json.loads(r.stdout)["robots"]}
        assert sent == 10_000
        assert sorted(statuses) == list(range(n_robots))
        dropped = sum(x["counters"].get("dropped_malformed", 0) for x in statuses.values())
        assert dropped > 1000, statuses
        assert procs.wait("world", 120) == 0, procs.log("world")[-3000:]
        for i in range(n_robots):
            assert procs.wait(f"robot{i}", 15) == 0, procs.log(f"robot{i}")[-3000:]
    d = read_json(out)
    # In realtime the world decodes at most 16 messages a tick from each of a robot's keys and
    # drops the rest undecoded, and its queues drop the oldest when full: how the ~5,800 payloads
    # on its keys split between those and the decoded-then-rejected depends on the host's speed,
    # so the test asks that they were all counted somewhere, and that some were decoded and rejected
    c = d["counters"]
    rejected = c.get("dropped_malformed", 0) + c.get("dropped_unexpected", 0)
    hostile = rejected + sum(c.get(k, 0) for k in ("dropped_undecoded", "dropped_overflow", "dropped_oversize"))
    assert hostile > 1000 and rejected > 100, c
    assert d["metrics"]["ticks"] > 0
    for i in range(n_robots):
        assert "Traceback" not in procs.log(f"robot{i}")
    assert "Traceback" not in procs.log("world")


def test_garbage_on_keys_that_name_no_robot_does_not_stall_a_lockstep_run(tmp_path):
    """The world's wildcards (``radio/*/tx``, ``body/*/cmd``) also match keys that name no
    robot. Such a message once ended the world's pump for good, and a lockstep run then waited
    for the team's states until it failed: here it must run to its end, with the drops counted."""
    ep, run = endpoint(), "fuzz2"
    out = tmp_path / "m.json"
    keys = Keys(run)
    with Procs(tmp_path) as procs:
        procs.start("world", "world", "--map", "random", "--size", "100", "--seed", "3", "--robots", "3",
                    "--max-ticks", "1500", "--decider", "greedy-conn", "--run", run, "--listen", ep, "--json", str(out))
        for i in range(3):
            procs.start(f"robot{i}", "robot", "--id", str(i), "--run", run, "--connect", ep, "--log-level", "INFO")
        bad = [f"{keys.prefix}/{leaf}" for leaf in ("radio/abc/tx", "radio/01/tx", "body/-1/cmd", "body/x/cmd",
                                                     "body/65535/cmd")]
        rng = random.Random(3)
        with open_session(client_config([ep], connect_timeout_ms=20000)) as s:
            deadline = time.monotonic() + 60
            while "ready at" not in procs.log("robot2") and time.monotonic() < deadline:
                time.sleep(0.05)
            assert "ready at" in procs.log("robot2")
            for k, p in enumerate(payloads(rng, 500)):  # BLOCK: a loaded host's link must not drop them (DROP did)
                s.put(bad[k % len(bad)], p, congestion_control=zenoh.CongestionControl.BLOCK)
        assert procs.wait("world", 150) == 0, procs.log("world")[-3000:]
        for i in range(3):
            assert procs.wait(f"robot{i}", 15) == 0, procs.log(f"robot{i}")[-3000:]
    d = read_json(out)
    assert d["counters"]["dropped_malformed"] + d["counters"]["dropped_unexpected"] >= 400, d["counters"]
    assert d["metrics"]["done_reason"] in ("explored", "no reachable frontier", "tick cap"), d["metrics"]  # it ran to its end
    assert "Traceback" not in procs.log("world")


@pytest.mark.timeout(120)
@pytest.mark.parametrize("argv", [
    ["sim", "--map", "{L}.png"], ["sim", "--policy", "2={L}.onnx"], ["sim", "--decider", "shield:{L}.onnx"],
    ["world", "--json", "{tmp}/{L}.json"], ["status", "--runs-dir", "{tmp}/{L}"], ["launch", "--save", "{tmp}/{L}.rrd"],
], ids=["map", "policy", "decider", "world-json", "runs-dir", "save"])
def test_a_path_too_long_for_the_file_system_is_one_line_and_exit_2(argv, tmp_path) -> None:
    long = "y" * 300  # over NAME_MAX (255): stat() raises ENAMETOOLONG
    args = [a.format(L=long, tmp=tmp_path) for a in argv]
    r = subprocess.run([sys.executable, "-m", "swarm", *args], capture_output=True, text=True, timeout=100, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "refused by the file system" in lines[0] and "Traceback" not in r.stderr, r.stderr
    assert long not in lines[0]  # named by its start, not in full


def test_a_loop_of_links_and_an_os_error_under_ctrl_c_are_told_apart(tmp_path, monkeypatch, capsys) -> None:
    """ELOOP is named with its own advice; any other OSError raised while a Ctrl-C was being
    handled is still 'interrupted' (130), not a traceback."""
    import errno

    from swarm import cli
    from swarm.commands import maps
    from worldsim.errors import name_refused

    (tmp_path / "a.png").symlink_to(tmp_path / "b.png")
    (tmp_path / "b.png").symlink_to(tmp_path / "a.png")
    try:
        (tmp_path / "a.png").stat()
    except OSError as exc:
        assert exc.errno == errno.ELOOP and "check the symbolic links" in name_refused(exc)
    assert name_refused(OSError(errno.EIO, "I/O error", "x")) is None

    def interrupted(args):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            raise OSError(errno.EIO, "I/O error while stopping") from None

    monkeypatch.setattr(maps, "run", interrupted)
    assert cli.main(["maps"]) == 130
    assert capsys.readouterr().err.strip() == "swarm maps: interrupted"


def _vm_kb(pid: int, field: str) -> int:
    import re
    from pathlib import Path

    try:
        m = re.search(rf"{field}:\s+(\d+)", Path(f"/proc/{pid}/status").read_text())
    except OSError:
        return 0
    return int(m.group(1)) if m else 0


@pytest.mark.timeout(180)
def test_a_robot_flooding_big_valid_datagrams_does_not_cost_a_realtime_world_its_clock_or_memory(tmp_path):
    """A process that joined as robot 2 and sent valid datagrams of 0.5 MB as fast as it could
    took a realtime world (std, 3 robots, 10 Hz) to 1.2 ticks/s, 109 s behind its clock and
    846 MB peak (bench/bench_flood.py): each was decoded and 64 a tick went on to every robot,
    from a shared queue of 256 MB. Now robot 2's messages past its ingress budget are dropped
    undecoded, and its FIFO holds 16 MB at most: the world keeps its clock and its memory."""
    import threading

    from swarm.messages import Datagram
    from swarm.protocol import RadioState

    ep, run = endpoint(), "flood1"
    out = tmp_path / "m.json"
    keys = Keys(run)
    rng = np.random.default_rng(5)
    cells = np.stack([rng.integers(0, 100, 60_000), rng.integers(0, 100, 60_000)], axis=1).astype(np.int32)
    body = encode(RadioState(tick=1, robot=2, path=cells[:1].copy(), cells=cells, codes=b"\x01" * 60_000, full=b""))
    payload = encode(Datagram(src=2, dst=-1, seq=1, tick=1, kind="state", body=body))
    stop = threading.Event()
    with Procs(tmp_path) as procs:
        world = procs.start("world", "world", "--map", "std", "--seed", "0", "--robots", "3", "--mode", "realtime",
                            "--rate", "10", "--max-ticks", "80", "--decider", "greedy-conn", "--run", run, "--listen", ep,
                            "--json", str(out), "--ready-timeout", "60", "--log-level", "INFO")
        for i in range(3):
            procs.start(f"robot{i}", "robot", "--id", str(i), "--run", run, "--connect", ep)
        with open_session(client_config([ep], connect_timeout_ms=20000)) as s:
            procs.wait_for_log("world", "the episode starts", 60)
            pub = s.declare_publisher(keys.tx(2), congestion_control=zenoh.CongestionControl.BLOCK)

            def flood() -> None:
                while not stop.is_set():
                    pub.put(payload)

            t = threading.Thread(target=flood, daemon=True)
            t.start()
            try:
                peak = 0
                deadline = time.monotonic() + 150
                while world.poll() is None and time.monotonic() < deadline:
                    peak = max(peak, _vm_kb(world.pid, "VmHWM"))
                    time.sleep(0.25)
            finally:
                stop.set()
                t.join(10)
        assert procs.wait("world", 30) == 0, procs.log("world")[-3000:]
        for i in range(3):
            assert procs.wait(f"robot{i}", 15) == 0, procs.log(f"robot{i}")[-3000:]
    d = read_json(out)
    assert d["metrics"]["ticks"] == 80
    assert d["behind_s"] < 5.0, (d["behind_s"], d["counters"])
    assert 0 < peak < 400 * 1024, peak  # kB
    assert d["counters"]["dropped_undecoded"] > 100, d["counters"]
    assert "Traceback" not in procs.log("world")

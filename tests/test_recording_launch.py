"""The .rrd of a real `swarm launch` run tells the truth about the run (read back with the
SDK's reader), and a Ctrl-C'd run still leaves a valid merged file."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from runtime_helpers import owned
from test_recording import read_rows, timed

from deploy.recording import verify_recording

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]

ARGS = ["--robots", "3", "--map", "random", "--size", "40", "--seed", "2", "--decider", "greedy-conn", "--no-progress"]


def _launch(tmp_path: Path, run: str, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "swarm", "launch", *ARGS, "--run", run, "--out", str(tmp_path), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)


def test_launch_recording_matches_the_run(tmp_path):
    with owned(_launch(tmp_path, "rec1")) as p:
        out, _ = p.communicate(timeout=150)
    assert p.returncode == 0, out
    rrd = tmp_path / "rec1" / "rec1.rrd"
    assert verify_recording(rrd)
    assert json.loads((tmp_path / "rec1" / "run.json").read_text())["recording"] == str(rrd)  # swarm view finds it
    m = json.loads((tmp_path / "rec1" / "metrics.json").read_text())["metrics"]
    rows = read_rows(rrd)
    for entity in ("/map/truth", "/map/explored", "/map/robots", "/graph/comm", "/metrics/coverage", "/events",
                   "/robots/1/belief", "/robots/2/decision/candidates"):
        assert entity in rows, entity
    cov = timed(rows["/metrics/coverage"])
    assert cov[-1][0] == m["ticks"]
    assert cov[-1][1]["Scalars:scalars"][0] == pytest.approx(m["coverage"], abs=1e-6)
    dec = timed(rows["/metrics/decisions"])
    assert dec[-1][1]["Scalars:scalars"] == [float(m["decisions"])]
    # every robot process logged its own decisions: followers' counts + the leader's = metrics
    followers = sum(len(timed(rows[f"/robots/{i}/decision/count"])) for i in (1, 2))
    leader = len(timed(rows.get("/robots/0/decision/count", [])))
    assert followers + leader == m["decisions"]


def test_ctrl_c_run_leaves_a_valid_recording(tmp_path):
    cmd = [sys.executable, "-m", "swarm", "launch", "--robots", "3", "--map", "std", "--seed", "1", "--decider",
           "greedy-conn", "--no-progress", "--run", "rec2", "--out", str(tmp_path), "--mode", "realtime", "--rate", "20"]
    with owned(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                start_new_session=True)) as p:
        deadline = time.monotonic() + 60
        parts = tmp_path / "rec2" / "parts"
        want = [parts / n for n in ("world.tape", "robot-0.tape", "robot-1.tape", "robot-2.tape")]  # no Rerun in a node
        while time.monotonic() < deadline and not all(w.exists() and w.stat().st_size > 0 for w in want):
            time.sleep(0.2)
        assert all(w.exists() and w.stat().st_size > 0 for w in want), sorted(parts.glob("*"))
        first = [w.stat().st_size for w in want]
        while time.monotonic() < deadline and not all(w.stat().st_size > n for w, n in zip(want, first, strict=True)):
            time.sleep(0.2)  # every tape grows: the episode is under way (a fixed sleep may end before it starts)
        assert all(w.stat().st_size > n for w, n in zip(want, first, strict=True)), "the episode never started"
        time.sleep(1.0)
        t0 = time.monotonic()
        os.kill(p.pid, signal.SIGINT)
        out, _ = p.communicate(timeout=60)
        assert p.returncode == 130, out
        assert time.monotonic() - t0 < 20
    rrd = tmp_path / "rec2" / "rec2.rrd"
    assert verify_recording(rrd), out
    d = json.loads((tmp_path / "rec2" / "metrics.json").read_text())
    assert d["partial"] is True
    rows = read_rows(rrd)
    cov = timed(rows["/metrics/coverage"])
    assert cov and cov[-1][0] <= d["metrics"]["ticks"]
    assert timed(rows["/map/explored"], "SegmentationImage:buffer")  # the world's tape, replayed
    # the summary says why it ended, as metrics.json does (its done_reason was blank)
    assert d["metrics"]["done_reason"] == "interrupted"
    summary = timed(rows["/summary"], "TextDocument:text")[-1][1]["TextDocument:text"]
    assert "| done_reason | interrupted |" in "".join(summary), summary
    for i in range(3):  # the robots' tapes, replayed into the recording
        assert timed(rows[f"/robots/{i}/pose"], "Points2D:positions"), i
        assert timed(rows[f"/robots/{i}/belief"], "SegmentationImage:buffer"), i
    assert not list(parts.glob("*.tape"))


def _listeners(ports: set[int]) -> set[str]:
    """The IPv4 addresses of this host's TCP sockets listening on any of ``ports``
    (/proc/net/tcp: state 0A is LISTEN; addresses are little-endian hex)."""
    import ipaddress

    found = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        addr, port = local.split(":")
        if state == "0A" and int(port, 16) in ports:
            found.add(str(ipaddress.IPv4Address(int(addr, 16).to_bytes(4, "little"))))
    return found


@pytest.mark.parametrize("when", ["serving after the run", "during the run"])
def test_sigterm_ends_the_launcher_and_its_web_viewer(tmp_path, when):
    """``--serve-web`` keeps serving the viewer after the run until Ctrl-C or SIGTERM, and
    either ends the viewer with the launcher; a run stopped by SIGTERM does not serve on."""
    from runtime_helpers import LineReader, children_of, end_by_pid, running

    rate = ["--mode", "realtime", "--rate", "5", "--max-ticks", "4000"] if when == "during the run" else []
    launcher = subprocess.Popen(
        [sys.executable, "-m", "swarm", "launch", "--robots", "2", "--map", "random", "--size", "40", "--seed", "1",
         "--serve-web", "--no-progress", "--out", str(tmp_path / "runs"), *rate],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True, text=True)
    seen: set[int] = set()
    lines: list[str] = []
    out = LineReader(launcher.stdout)
    try:
        wait_for = "still serving the viewer" if when == "serving after the run" else "run "
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = out.next(deadline - time.monotonic())
            if line is None:  # the launcher ended, or said nothing until the deadline
                break
            lines.append(line)
            seen.update(children_of(launcher.pid))
            if wait_for in line:
                break
        if when == "during the run":
            time.sleep(3.0)
        seen.update(children_of(launcher.pid))
        assert any(wait_for in line for line in lines), lines
        assert any(running(k) for k in seen)  # at least the viewer
        if when == "serving after the run":  # the viewer listens on loopback only
            (url,) = [w for line in lines if "still serving" in line for w in line.split() if w.startswith("http://")]
            ports = {int(url.split(":")[2].split("/")[0]), int(url.split("%3A")[-1].split("%2F")[0])}
            assert _listeners(ports) == {"127.0.0.1"}, url
        launcher.send_signal(signal.SIGTERM)
        launcher.wait(timeout=30)
        rest = out.rest(10)
        assert launcher.returncode == (0 if when == "serving after the run" else 130), "".join(lines) + rest
        assert "still serving" not in rest  # a stopped run does not keep the viewer up
        assert ("swarm launch: viewer stopped" in rest) == (when == "serving after the run"), rest
        deadline = time.monotonic() + 10
        while any(running(k) for k in seen) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(running(k) for k in seen), [k for k in seen if running(k)]
    finally:
        end_by_pid(launcher, seen)
        out.close()


def test_ctrl_c_during_the_merge_is_the_exit_code_run_json_and_latest_json_give(tmp_path, monkeypatch, capsys):
    """The run ends well, then a Ctrl-C comes while the launcher merges the recording: the
    command exits 130, and run.json and latest.json say 130 too (they said 0)."""
    import deploy.recording as recording
    from swarm import cli

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(recording, "merge_parts", interrupted)
    monkeypatch.delenv("SWARM_RUNS_DIR", raising=False)
    rc = cli.main(["launch", *ARGS, "--run", "mg1", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 130, err
    run = json.loads((tmp_path / "mg1" / "run.json").read_text())
    assert run["exit_code"] == 130 and "recording not merged (interrupted)" in run["notes"]
    assert all(p["exit"] == 0 for p in run["processes"].values())  # the run itself ended well
    assert json.loads((tmp_path / "latest.json").read_text())["exit_code"] == 130


def test_each_robots_recorded_final_map_is_the_one_it_ends_with(tmp_path):
    """One component all along (rho 200): every robot ends with the team's map, the last tick's
    radio deliveries in it. The recording ended on the map of the last observation, before
    them (robots 0 and 2 five cells short of the world's on this episode)."""
    import numpy as np

    run = "rec3"
    args = ["--robots", "3", "--map", "random", "--size", "30", "--rho", "200", "--decider", "greedy-conn",
            "--no-progress", "--run", run, "--out", str(tmp_path)]
    with owned(subprocess.Popen([sys.executable, "-m", "swarm", "launch", *args], stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True, start_new_session=True)) as p:
        out, _ = p.communicate(timeout=150)
    assert p.returncode == 0, out
    rows = read_rows(tmp_path / run / f"{run}.rrd")
    team = timed(rows["/map/explored"], "SegmentationImage:buffer")[-1][1]["SegmentationImage:buffer"]
    for i in range(3):
        last = timed(rows[f"/robots/{i}/belief"], "SegmentationImage:buffer")[-1][1]["SegmentationImage:buffer"]
        assert np.array_equal(np.asarray(last), np.asarray(team)), i

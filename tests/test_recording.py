"""The Rerun adapter tells the truth: a real episode is recorded by a world recorder and one
robot recorder per robot (each its own .rrd, as separate processes would), the files are
merged, and the merged file is read back with the SDK's reader and checked against the
episode. Processes interrupted mid-recording (SIGINT, SIGTERM, SIGKILL) are checked too."""

from __future__ import annotations

import dataclasses
import inspect
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from deploy.recording import (
    RecordingOptions,
    RobotRecorder,
    WorldRecorder,
    display_probs,
    merge_recordings,
    rerun_cli,
    verify_recording,
)
from swarm.transport import free_port
from worldsim import engine
from worldsim.baselines import make_decider
from worldsim.comm import adjacency, hops
from worldsim.config import EpisodeConfig
from worldsim.errors import InputError
from worldsim.goals import frontier_mask
from worldsim.maps import make_map
from worldsim.runner import run_episode

REPO = Path(__file__).resolve().parents[1]
RUN = "rec-test"
N = 3


def read_rows(path: Path) -> dict[str, list[tuple[int | None, dict]]]:
    """entity path -> [(tick or None for static, {column: value})] from the SDK's reader."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    out: dict[str, list[tuple[int | None, dict]]] = defaultdict(list)
    for chunk in RrdReader(path).stream():
        rb = chunk.to_record_batch()
        d = {name: rb.column(name).to_pylist() for name in rb.schema.names if ":" in name or name == "tick"}
        if "sim_time" in rb.schema.names:  # duration (ns), as integers
            d["sim_time_ns"] = rb.column("sim_time").cast(pa.int64()).to_pylist()
        n = chunk.num_rows
        ticks = d.get("tick", [None] * n)
        for k in range(n):
            out[chunk.entity_path].append((ticks[k], {c: v[k] for c, v in d.items()}))
    return out


def timed(rows: list[tuple[int | None, dict]], component: str | None = None) -> list[tuple[int, dict]]:
    """Temporal rows by tick (those that carry ``component``, when given)."""
    out = [(t, r) for t, r in rows if t is not None and (component is None or r.get(component) is not None)]
    return sorted(out, key=lambda x: x[0])


def latest_at(rows: list[tuple[int | None, dict]], component: str, tick: int):
    """The component's value the viewer shows at ``tick``: static wins, else the last
    temporal row at or before ``tick`` (latest-at)."""
    static = [r[component] for t, r in rows if t is None and r.get(component) is not None]
    if static:
        return static[-1]
    before = [(t, r[component]) for t, r in timed(rows, component) if t <= tick]
    return before[-1][1] if before else None


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    grid = make_map("random", size=40, seed=1)
    cfg = EpisodeConfig(n_robots=N)
    world = engine.make_world(grid, cfg)
    wrec = WorldRecorder(RecordingOptions(run=RUN, save=d / "world.rrd", every=3))
    robots = {i: RobotRecorder(RecordingOptions(run=RUN, save=d / f"robot{i}.rrd", every=3), i) for i in range(N)}
    calls: dict[int, int] = defaultdict(int)

    def on_tick(st):
        wrec.tick(st, world, hops(adjacency(st.pos, cfg.comm, world.occupied, st.alive)))
        for i in range(N):
            robots[i].observe(st.tick, st.beliefs[i], st.paths[i][st.path_idx[i]:], tuple(st.pos[i]))
        if st.tick == 5:
            wrec.event(st.tick, "five ticks in", "INFO")

    def on_decision(st, dec):
        calls[dec.robot] += 1
        robots[dec.robot].decision(st.tick, dec, None)

    res = run_episode(grid, cfg, make_decider("greedy-conn"), seed=0, record=True,
                      on_tick=on_tick, on_decision=on_decision)
    for r in [wrec, *robots.values()]:
        r.close()
    parts = [d / "world.rrd", *(d / f"robot{i}.rrd" for i in range(N))]
    merged = merge_recordings(parts, d / "run.rrd")
    return {"res": res, "calls": dict(calls), "parts": parts, "merged": merged, "rows": read_rows(merged),
            "world_rec": wrec, "robot_recs": robots}


@pytest.mark.timeout(120)
def test_episode_ran(recorded):
    m = recorded["res"].metrics
    assert m.ticks > 10 and m.decisions > 0
    assert recorded["world_rec"].ticks_logged == m.ticks


@pytest.mark.timeout(60)
def test_entity_paths(recorded):
    rows = recorded["rows"]
    expected = ["/map", "/map/truth", "/map/explored", "/map/robots", "/map/trails", "/map/paths", "/map/goals",
                "/map/comm", "/graph/comm", "/metrics/coverage", "/metrics/connected", "/metrics/components",
                "/metrics/decisions", "/metrics/travelled", "/events", "/summary"]
    for i in range(N):
        expected.append(f"/robots/{i}")
        expected += [f"/robots/{i}/{e}" for e in ("belief", "pose", "path", "goal", "decision/candidates",
                                                  "decision/chosen", "decision/count", "decision/log")]
    missing = [e for e in expected if e not in rows]
    assert not missing, missing
    # one annotation context per process, on its own subtree (see deploy.recording)
    contexts = [e for e, rs in rows.items() if any(r.get("AnnotationContext:context") for _, r in rs)]
    assert sorted(contexts) == sorted(["/map", *(f"/robots/{i}" for i in range(N))])
    assert timed(rows["/map/explored"], "SegmentationImage:buffer")
    assert timed(rows["/graph/comm"], "GraphEdges:edges")


@pytest.mark.timeout(60)
def test_one_recording_and_a_blueprint(recorded):
    from rerun.chunk import RrdReader

    r = RrdReader(recorded["merged"])
    recs = r.recordings()
    assert [(s.application_id, s.recording_id) for s in recs] == [("swarm", RUN)]
    assert len(r.blueprints()) == 1


@pytest.mark.timeout(60)
def test_follower_decisions_are_all_logged(recorded):
    res, rows, calls = recorded["res"], recorded["rows"], recorded["calls"]
    traj = res.trajectory.as_arrays()["decisions"]
    leader = 0
    follower_decisions = int((traj[:, 1] != leader).sum())
    logged = 0
    for i in range(1, N):
        count = timed(rows[f"/robots/{i}/decision/count"])
        assert len(count) == calls[i] == int((traj[:, 1] == i).sum())
        assert count[-1][1]["Scalars:scalars"] == [float(calls[i])]
        # the tick of each logged decision is the tick the episode decided at
        assert [t for t, _ in count] == sorted(traj[traj[:, 1] == i, 0].tolist())
        assert recorded["robot_recs"][i].decisions_logged == calls[i]
        logged += len(count)
    assert logged == follower_decisions > 0
    # metrics.decisions counts the leader's too: the world's series ends on it
    dec = timed(rows["/metrics/decisions"])
    assert dec[-1][1]["Scalars:scalars"] == [float(res.metrics.decisions)]
    assert res.metrics.decisions == follower_decisions + int((traj[:, 1] == leader).sum())


@pytest.mark.timeout(60)
def test_chosen_candidate_is_the_goal(recorded):
    rows, traj = recorded["rows"], recorded["res"].trajectory.as_arrays()["decisions"]
    i = 1
    mine = traj[traj[:, 1] == i]
    chosen = timed(rows[f"/robots/{i}/decision/chosen"])
    for (t, r), (dt, _rob, grow, gcol, idx) in zip(chosen, mine, strict=True):
        assert t == dt
        pts = r["Points2D:positions"]
        if idx >= 0:
            assert pts == [[gcol + 0.5, grow + 0.5]]  # x = col, y = row, at the pixel centre
        else:
            assert not pts
    cands = timed(rows[f"/robots/{i}/decision/candidates"])
    assert all(len(r["Points2D:colors"]) == len(r["Points2D:positions"]) for _, r in cands)


@pytest.mark.timeout(60)
def test_final_coverage_and_ticks(recorded):
    m, rows = recorded["res"].metrics, recorded["rows"]
    cov = timed(rows["/metrics/coverage"])
    last_tick, last = cov[-1]
    assert last_tick == m.ticks
    # the engine stores coverage as float32; the recorder logs engine.coverage (float64)
    assert last["Scalars:scalars"][0] == pytest.approx(m.coverage, abs=1e-6)
    assert [t for t, _ in cov] == list(range(1, m.ticks + 1))
    assert [r["sim_time_ns"] for _, r in cov[:3]] == [100_000_000, 200_000_000, 300_000_000]  # tick / 10 s
    summary = timed(rows["/summary"])
    assert summary[-1][0] == m.ticks and f"{m.coverage:.4f}" in summary[-1][1]["TextDocument:text"][0]
    conn = [r["Scalars:scalars"][0] for _, r in timed(rows["/metrics/connected"])]
    assert set(conn) <= {0.0, 1.0}
    assert sum(conn) == pytest.approx(m.comm_ratio * m.ticks)


@pytest.mark.timeout(60)
def test_poses_match_the_trajectory(recorded):
    rows, pos = recorded["rows"], recorded["res"].trajectory.as_arrays()["pos"]
    robots = timed(rows["/map/robots"])
    assert len(robots) == len(pos) - 1
    for t, r in robots[:: max(1, len(robots) // 10)]:
        want = [[float(c) + 0.5, float(rw) + 0.5] for rw, c in pos[t]]
        assert r["Points2D:positions"] == want
    pose1 = dict(timed(rows["/robots/1/pose"]))
    t = robots[-1][0]
    assert pose1[t]["Points2D:positions"] == [[float(pos[t][1][1]) + 0.5, float(pos[t][1][0]) + 0.5]]


@pytest.mark.timeout(60)
def test_maps_every_k_ticks_and_at_the_end(recorded):
    rows, m = recorded["rows"], recorded["res"].metrics
    ticks = [t for t, _ in timed(rows["/map/explored"])]
    assert ticks == sorted({*range(3, m.ticks + 1, 3), m.ticks})  # every 3rd, and the last
    last = np.array(timed(rows["/map/explored"])[-1][1]["SegmentationImage:buffer"][0], np.uint8)
    team = recorded["res"].state.team
    want = team.copy()
    want[frontier_mask(team)] = 3
    assert np.array_equal(last.reshape(team.shape), want)
    belief_ticks = [t for t, _ in timed(rows["/robots/2/belief"])]
    assert belief_ticks[-1] == m.ticks  # close() logs the last belief


@pytest.mark.timeout(60)
def test_split_graph_is_red_with_a_colour_per_component(tmp_path):
    import dataclasses

    from deploy.recording import CONNECTED, SPLIT

    grid = make_map("random", size=40, seed=1)
    cfg = EpisodeConfig(n_robots=N)
    world = engine.make_world(grid, cfg)
    st = engine.reset(world, grid.start_cells(N))
    path = tmp_path / "w.rrd"
    with WorldRecorder(RecordingOptions(run="split", save=path)) as w:
        w.tick(st, world)  # the start: connected
        hm = np.array([[0, -1, -1], [-1, 0, 1], [-1, 1, 0]])
        split = dataclasses.replace(st, tick=1, connected=False, comp=np.array([0, 1, 1], np.int32))
        w.tick(split, world, hm)
    rows = read_rows(path)
    comm, nodes = rows["/map/comm"], rows["/graph/comm"]
    assert latest_at(comm, "LineStrips2D:colors", 0)[0] >> 8 == int.from_bytes(bytes(CONNECTED), "big")
    assert latest_at(comm, "LineStrips2D:colors", 1)[0] >> 8 == int.from_bytes(bytes(SPLIT), "big")
    assert len(latest_at(comm, "LineStrips2D:strips", 1)) == 1  # the one 1-hop link, 1-2
    c0, c1 = latest_at(nodes, "GraphNodes:colors", 0), latest_at(nodes, "GraphNodes:colors", 1)
    assert len(set(c0)) == 1  # connected: one colour
    assert c1[1] == c1[2] != c1[0]  # split: one colour per component
    assert latest_at(nodes, "GraphNodes:node_ids", 1) == ["r0", "r1", "r2"]
    edges = latest_at(nodes, "GraphEdges:edges", 1)
    assert [tuple(e.values()) if isinstance(e, dict) else tuple(e) for e in edges] == [("r1", "r2")]
    assert timed(rows["/metrics/connected"])[-1][1]["Scalars:scalars"] == [0.0]


@pytest.mark.timeout(60)
def test_events_logged(recorded):
    ev = timed(recorded["rows"]["/events"])
    assert [(t, r["TextLog:text"][0], r["TextLog:level"][0]) for t, r in ev] == [(5, "five ticks in", "INFO")]


@pytest.mark.timeout(60)
def test_every_file_verifies(recorded):
    for p in [*recorded["parts"], recorded["merged"]]:
        assert verify_recording(p), p
    r = subprocess.run([rerun_cli(), "rrd", "verify", str(recorded["merged"])], capture_output=True, text=True,
                       timeout=60, check=False)
    assert r.returncode == 0 and "1 file verified" in r.stdout + r.stderr


@pytest.mark.timeout(30)
def test_close_is_idempotent_and_hooks_after_close_do_nothing(tmp_path):
    r = RobotRecorder(RecordingOptions(run="x", save=tmp_path / "r.rrd"), 1)
    r.observe(0, np.zeros((5, 5), np.uint8), np.zeros((0, 2), np.int32), (1, 1))
    r.close()
    size = (tmp_path / "r.rrd").stat().st_size
    r.close()  # the test's timeout guards a second close that would wait on a closed stream
    r.observe(1, np.zeros((5, 5), np.uint8), np.zeros((0, 2), np.int32), (1, 1))
    assert (tmp_path / "r.rrd").stat().st_size == size
    assert verify_recording(tmp_path / "r.rrd")
    with WorldRecorder(RecordingOptions(run="x", save=tmp_path / "w.rrd")) as w:
        w.event(0, "hello")
    assert w.closed and verify_recording(tmp_path / "w.rrd")


@pytest.mark.timeout(30)
def test_options_are_checked():
    with pytest.raises(InputError):
        RecordingOptions(run="x")
    with pytest.raises(InputError):
        RecordingOptions(run="", save=Path("a.rrd"))
    with pytest.raises(InputError):
        RecordingOptions(run="x", save=Path("a.rrd"), every=0)


@pytest.mark.timeout(30)
def test_unreachable_viewer_falls_back_to_the_file(tmp_path):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again below: nothing listens there
    r = RobotRecorder(RecordingOptions(run="x", save=tmp_path / "r.rrd", connect_url=f"rerun+http://127.0.0.1:{port}/proxy"), 1)
    r.observe(0, np.zeros((5, 5), np.uint8), np.zeros((0, 2), np.int32), (1, 1))
    r.close()  # the test's timeout guards a recorder that would wait on the absent viewer
    assert not r.live
    assert verify_recording(tmp_path / "r.rrd")


def test_display_probs():
    p, src = display_probs(np.array([1.0, -np.inf, 3.0, 2.0]), None, 4)
    assert src == "softmax" and p[1] == 0 and p.sum() == pytest.approx(1) and p.argmax() == 2
    q, src = display_probs(np.array([1.0, 2.0]), np.array([0.7, 0.3]), 2)
    assert src == "policy" and q.tolist() == [0.7, 0.3]
    z, src = display_probs(np.zeros(0), None, 3)  # leader / idle: no scores
    assert src == "none" and z.tolist() == [0, 0, 0]
    u, _ = display_probs(np.array([5.0, 5.0]), None, 2)
    assert u.tolist() == [0.5, 0.5]


@pytest.mark.timeout(60)
def test_candidates_the_shield_dropped_are_shown_dropped(tmp_path):
    """A shielded policy's probabilities are the policy's, before the shield: the candidates the
    shield dropped (scored -inf) were drawn in colour and size by them, as eligible as the
    rest, so the chosen one looked like a pick of a less likely goal (``swarm launch`` with the
    default policy: 6-10 of 16 candidates dropped per decision, none shown so)."""
    from types import SimpleNamespace

    cells = np.array([[2, 2], [2, 5], [5, 2], [5, 5]], np.int32)
    d = SimpleNamespace(cands=SimpleNamespace(cells=cells), scores=np.array([0.1, -np.inf, 0.4, -np.inf]), index=2,
                        goal=cells[2], path=np.array([[2, 2], [3, 2], [4, 2], [5, 2]], np.int32), idle=False,
                        reason="arrived")
    r = RobotRecorder(RecordingOptions(run="x", save=tmp_path / "r.rrd"), 1)
    r.decision(0, d, np.array([0.2, 0.5, 0.25, 0.05]))  # the most likely one (0.5) was dropped
    r.close()
    rows = read_rows(tmp_path / "r.rrd")
    (_, c), = timed(rows["/robots/1/decision/candidates"], "Points2D:labels")
    assert c["Points2D:labels"] == ["p=0.20", "p=0.50, dropped", "p=0.25", "p=0.05, dropped"]
    grey = 0x787878FF
    assert [col == grey for col in c["Points2D:colors"]] == [False, True, False, True]
    radii = c["Points2D:radii"]
    assert radii[1] == radii[3] == min(radii) < radii[0] < radii[2] == max(radii)  # the chosen one is the largest
    (_, log), = timed(rows["/robots/1/decision/log"], "TextLog:text")
    assert "p=0.25 (policy), 2 dropped" in log["TextLog:text"][0]


# --- files: merge, verify, interrupted processes ------------------------------------------

CHILD = """
import dataclasses, signal, sys, time
from pathlib import Path
from deploy.recording import RecordingOptions, WorldRecorder
from worldsim import engine
from worldsim.config import EpisodeConfig
from worldsim.maps import make_map

signal.signal(signal.SIGINT, signal.default_int_handler)      # even when started with SIGINT ignored
signal.signal(signal.SIGTERM, lambda *a: sys.exit(143))        # as the nodes' loops turn SIGTERM into cancel
grid = make_map("random", size=40, seed=1)
cfg = EpisodeConfig(n_robots=3)
world = engine.make_world(grid, cfg)
st = engine.reset(world, grid.start_cells(3))
rec = WorldRecorder(RecordingOptions(run=sys.argv[2], save=Path(sys.argv[1]), every=2))
try:
    k = 0
    while True:
        rec.tick(dataclasses.replace(st, tick=k), world)
        print(k, flush=True)
        k += 1
        time.sleep(0.002)
except KeyboardInterrupt:
    sys.exit(130)
finally:
    rec.close()
"""


def _record_then_signal(tmp_path: Path, sig: signal.Signals, after_s: float = 1.0) -> tuple[Path, int, int]:
    """Start a recording child, signal it by PID ~after_s after its first tick; return
    (its file, its exit code, the last tick it had logged)."""
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    out = tmp_path / f"child-{sig.name}.rrd"
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    lines: list[str] = []
    first = threading.Event()
    proc = subprocess.Popen([sys.executable, str(script), str(out), RUN], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, cwd=tmp_path, env=env)

    def reader():
        for line in proc.stdout:
            lines.append(line.strip())
            first.set()

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    try:
        assert first.wait(60), "the child never logged a tick"
        time.sleep(after_s)
        os.kill(proc.pid, sig)
        rc = proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    th.join(10)
    proc.stdout.close()
    return out, rc, int(lines[-1])


def _last_tick(path: Path) -> int:
    return timed(read_rows(path)["/metrics/coverage"])[-1][0]


def _other_part(tmp_path: Path) -> Path:
    p = tmp_path / "other.rrd"
    with RobotRecorder(RecordingOptions(run=RUN, save=p), 1) as r:
        r.observe(0, np.zeros((40, 40), np.uint8), np.zeros((0, 2), np.int32), (1, 1))
    return p


@pytest.mark.timeout(90)
def test_parts_whose_paths_start_with_a_dash_merge(tmp_path, monkeypatch):
    """``swarm launch --out=-runs`` (or ``--run=-x``): ``rerun rrd merge -runs/-x/parts/...``
    took each part for a flag, and the run's recording was not saved."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "-p").mkdir()
    parts = []
    for i in (1, 2):
        with RobotRecorder(RecordingOptions(run=RUN, save=tmp_path / "-p" / f"-r{i}.rrd"), i) as r:
            r.observe(0, np.zeros((40, 40), np.uint8), np.zeros((0, 2), np.int32), (1, 1))
        parts.append(Path("-p") / f"-r{i}.rrd")
    merged = merge_recordings(parts, Path("-p") / "-run.rrd")
    assert merged == Path("-p/-run.rrd") and verify_recording(merged)
    assert sorted(p.name for p in (tmp_path / "-p").iterdir()) == ["-r1.rrd", "-r2.rrd", "-run.rrd"]


@pytest.mark.timeout(90)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["sigint", "sigterm"])
def test_interrupted_process_leaves_a_valid_file(tmp_path, sig):
    out, rc, printed = _record_then_signal(tmp_path, sig)
    assert rc in (130, 143)
    assert verify_recording(out)  # close() in the finally wrote the footer
    merged = merge_recordings([out, _other_part(tmp_path)], tmp_path / "run.rrd")
    assert verify_recording(merged)
    last = _last_tick(merged)
    assert printed <= last <= printed + 1  # everything logged before the signal is there


@pytest.mark.timeout(90)
def test_sigkilled_process_file_has_no_footer_but_merges(tmp_path):
    out, rc, printed = _record_then_signal(tmp_path, signal.SIGKILL)
    assert rc == -signal.SIGKILL
    # what a SIGKILL leaves: no footer, so strict verification fails; the data decodes
    assert not verify_recording(out)
    assert verify_recording(out, check_footers=False)
    merged = merge_recordings([out, _other_part(tmp_path)], tmp_path / "run.rrd")
    assert verify_recording(merged)
    last = _last_tick(merged)
    # the batcher flushes every 200 ms: the last ticks before the kill may be lost
    assert 0 < last <= printed + 1
    print(f"SIGKILL: child logged tick {printed}, merged file ends at tick {last} ({printed - last} lost)")


@pytest.mark.timeout(60)
def test_merge_skips_missing_and_empty_parts(tmp_path, caplog):
    import logging

    from deploy.recording import _usable

    good = _other_part(tmp_path)
    (tmp_path / "empty.rrd").write_bytes(b"")
    (tmp_path / "garbage.rrd").write_bytes(os.urandom(4096))  # no recording: it was dropped, and counted as merged
    parts = [tmp_path / "missing.rrd", tmp_path / "empty.rrd", tmp_path / "garbage.rrd", good]
    with caplog.at_level(logging.WARNING, logger="deploy.recording"):
        merged = merge_recordings(parts, tmp_path / "run.rrd")
    assert verify_recording(merged) and _usable(parts) == [good]
    said = " ".join(r.getMessage() for r in caplog.records)
    assert "garbage.rrd (not a Rerun recording)" in said and "empty.rrd (missing or empty)" in said
    assert "retrying" not in said  # left out before the merge, which then has nothing to fail on
    with pytest.raises(RuntimeError):
        merge_recordings([tmp_path / "missing.rrd", tmp_path / "empty.rrd"], tmp_path / "none.rrd")


@pytest.mark.timeout(60)
def test_merge_and_verify_get_time_in_proportion_to_the_recording(tmp_path, monkeypatch):
    """A long run's recording takes the rerun CLI time in proportion to its size (the world's
    part of a 3904-tick, 6-robot floorplan run, 9.8 MB, took 6.8 s to verify here): with fixed
    limits (120 s to merge, 60 s to verify) a run of one to a few hours at 10 Hz lost its merged
    recording, and `swarm view` failed on its parts the same way. The CLI is faked here: what
    is checked is the time each call is given, for a 500 MB part (a sparse file)."""
    import deploy.recording as recording
    from deploy.tape import RRD_MAGIC

    size = 500_000_000
    big = tmp_path / "world.rrd"
    with open(big, "wb") as f:
        f.write(RRD_MAGIC)
        f.truncate(size)
    given: list[tuple[str, float]] = []

    def fake_rerun(args, timeout):
        given.append((args[1], timeout))
        if args[1] == "merge":
            with open(args[-1], "wb") as f:  # the merged file: as big as its part
                f.write(RRD_MAGIC)
                f.truncate(size)
            return subprocess.CompletedProcess(args, 0, "", "")
        return subprocess.CompletedProcess(args, 0, "", "1 file verified without error")

    monkeypatch.setattr(recording, "_rerun", fake_rerun)
    out = merge_recordings([big], tmp_path / "run.rrd")
    assert out.stat().st_size == size
    assert verify_recording(out)
    assert [c for c, _ in given] == ["merge", "verify", "verify"]
    for call, timeout in given:  # at least the measured 0.7 s per MB (6.8 s for 9.8 MB)
        assert timeout >= 0.7 * size / 1e6, (call, timeout)
    small = _other_part(tmp_path)
    given.clear()
    assert verify_recording(small)
    assert given[0][1] < 61  # a small file keeps about the base limit


@pytest.mark.timeout(60)
def test_merge_of_garbage_fails_and_verify_says_no(tmp_path):
    bad = tmp_path / "bad.rrd"
    bad.write_bytes(b"not a recording at all")
    # `rerun rrd verify` itself exits 0 here ("0 files verified"): verify_recording counts
    assert not verify_recording(bad)
    assert not verify_recording(bad, check_footers=False)
    with pytest.raises(RuntimeError):
        merge_recordings([bad], tmp_path / "run.rrd")


@pytest.mark.timeout(60)
def test_a_run_without_rerun_does_not_import_it():
    code = "import sys, swarm.world_node, swarm.robot_node; assert 'rerun' not in sys.modules, 'rerun imported'"
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=env, check=False)
    assert r.returncode == 0, r.stderr


# --- swarm view ---------------------------------------------------------------------------


@pytest.mark.timeout(60)
def test_view_rejects_missing_and_invalid_files(tmp_path, capsys):
    from swarm.cli import main

    assert main(["view", str(tmp_path / "missing.rrd")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no such file" in err
    bad = tmp_path / "bad.rrd"
    bad.write_bytes(b"garbage")
    assert main(["view", str(bad)]) == 2
    assert "not a Rerun recording" in capsys.readouterr().err
    assert main(["view", str(tmp_path)]) == 2


def _two_free_ports() -> tuple[int, int]:
    """Two different ports that were free a moment ago (the viewer's HTTP and gRPC ports)."""
    a = free_port()
    while (b := free_port()) == a:
        pass
    return a, b


@pytest.mark.timeout(60)
@pytest.mark.parametrize(("display", "web", "want_web"), [(None, False, True), (":0", False, False), (":0", True, True)],
                         ids=["no-display", "display", "display-forced-web"])
def test_view_picks_the_viewer(recorded, monkeypatch, capsys, display, web, want_web):
    import swarm.commands.view as view
    from swarm.cli import main

    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if display is None:
        monkeypatch.delenv("DISPLAY", raising=False)
    else:
        monkeypatch.setenv("DISPLAY", display)
    calls: list[list[str]] = []
    monkeypatch.setattr(view, "run_viewer", lambda cmd: calls.append(cmd) or 0)
    port, grpc = _two_free_ports()  # the web viewer's ports are checked free: none fixed
    argv = ["view", str(recorded["merged"]), "--port", str(port), "--grpc-port", str(grpc)] + (["--web"] if web else [])
    assert main(argv) == 0
    (cmd,) = calls
    assert cmd[1] == str(recorded["merged"])
    assert ("--serve-web" in cmd) == want_web
    if want_web:
        assert f"http://127.0.0.1:{port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy" in capsys.readouterr().out


@pytest.mark.timeout(60)
@pytest.mark.parametrize(("env", "native"), [({}, False), ({"DISPLAY": ":0"}, True), ({"WAYLAND_DISPLAY": "wayland-0"}, True)],
                         ids=["none", "x11", "wayland"])
def test_launch_viewer_judges_the_display_as_view_does(tmp_path, monkeypatch, capsys, env, native):
    """`swarm launch --viewer` looked at $DISPLAY alone: on a Wayland session it served the web
    viewer and said there was no display, where `swarm view` opens the native one."""
    import swarm.commands.launch as launch
    from swarm.cli import main

    class Started(Exception):
        pass

    def start(want_native):
        calls.append(want_native)
        raise Started

    for k in ("DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(k, raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    calls: list[bool] = []
    monkeypatch.setattr(launch, "_start_viewer", start)
    with pytest.raises(Started):
        main(["launch", "--robots", "2", "--viewer", "--out", str(tmp_path / "runs")])
    assert calls == [native]


@pytest.mark.timeout(60)
def test_view_warns_of_a_recording_cut_short(recorded, tmp_path, monkeypatch, capsys):
    """A whole recording is served quietly; a copy cut in half (no footer, as a killed process
    or a broken copy leaves it) is served too, with one line saying its end may be missing."""
    import swarm.commands.view as view
    from swarm.cli import main

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    calls: list[list[str]] = []
    monkeypatch.setattr(view, "run_viewer", lambda cmd: calls.append(cmd) or 0)
    whole = recorded["merged"]
    cut = tmp_path / "cut.rrd"
    data = whole.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    assert not verify_recording(cut) and verify_recording(cut, check_footers=False)
    for path, warned in ((whole, False), (cut, True)):
        port, grpc = _two_free_ports()
        assert main(["view", str(path), "--port", str(port), "--grpc-port", str(grpc)]) == 0
        err = capsys.readouterr().err
        assert ("has no footer" in err) == warned, err
        assert err.count("\n") == int(warned)
    assert [c[1] for c in calls] == [str(whole), str(cut)]


@pytest.mark.timeout(120)
def test_view_of_a_read_only_run_folder_merges_its_parts_elsewhere(tmp_path, monkeypatch, capsys):
    """A killed run's folder on a read-only place: the merge goes to the temporary folder
    and is served from there, and the run's folder is left as it is (a traceback before)."""
    import os
    import shutil
    import tempfile

    import swarm.commands.view as view
    from swarm.cli import main

    _world_hooks_both_ways(tmp_path / "w", stop=20)
    run_dir = tmp_path / "runs" / "run-ro"
    (run_dir / "parts").mkdir(parents=True)
    shutil.copy(tmp_path / "w" / "w.tape", run_dir / "parts" / "world.tape")
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: False if Path(p) == run_dir.resolve() else real_access(p, mode))
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    calls: list[list[str]] = []
    monkeypatch.setattr(view, "run_viewer", lambda cmd: calls.append(cmd) or 0)
    http, grpc = _two_free_ports()
    assert main(["view", str(run_dir), "--web", "--port", str(http), "--grpc-port", str(grpc)]) == 0
    (merged,) = (tmp_path / "tmp").glob(f"swarm-view-{os.getuid()}-*-run-ro.rrd")
    assert f"recording: {merged} (1 parts merged, verified)" in capsys.readouterr().out
    assert calls and calls[0][1] == str(merged) and verify_recording(merged)
    assert sorted(p.name for p in run_dir.iterdir()) == ["parts"]


@pytest.mark.timeout(120)
def test_view_of_a_run_folder_merges_the_parts_a_killed_launcher_left(tmp_path, monkeypatch, capsys):
    """A launcher killed by SIGKILL leaves runs/<run>/parts/ (the nodes' tapes) unmerged:
    ``swarm view runs/<run>`` replays and merges them, then opens the result."""
    import shutil

    import swarm.commands.view as view
    from swarm.cli import main

    _world_hooks_both_ways(tmp_path / "w", stop=40)
    _robot_hooks_both_ways(tmp_path / "r", 1)
    run_dir = tmp_path / "runs" / "run-x"
    parts = run_dir / "parts"
    parts.mkdir(parents=True)
    shutil.copy(tmp_path / "w" / "w.tape", parts / "world.tape")
    shutil.copy(tmp_path / "r" / "r.tape", parts / "robot-1.tape")
    (parts / "robot-2.tape").write_bytes(b"")  # a robot that died before writing
    calls: list[list[str]] = []
    monkeypatch.setattr(view, "run_viewer", lambda cmd: calls.append(cmd) or 0)
    http, grpc = _two_free_ports()
    ports = ["--port", str(http), "--grpc-port", str(grpc)]
    assert main(["view", str(run_dir), "--web", *ports]) == 0
    out, err = capsys.readouterr()
    merged = run_dir / "run-x.rrd"
    assert f"recording: {merged} (2 parts merged, verified)" in out
    assert "robot-2.tape left out of the recording" in err and "died before writing" in err
    assert calls and calls[0][1] == str(merged) and verify_recording(merged)
    rows = read_rows(merged)
    assert "/map/explored" in rows and "/robots/1/pose" in rows
    assert sorted(p.name for p in parts.iterdir()) == ["robot-1.tape", "robot-2.tape", "world.tape"]  # only read
    assert sorted(p.name for p in run_dir.iterdir()) == ["parts", "run-x.rrd"]  # no half-merged file beside it
    calls.clear()
    assert main(["view", str(run_dir), "--web", *ports]) == 0 and calls[0][1] == str(merged)  # merged once: opened as is
    assert "parts merged" not in capsys.readouterr().out
    # --save put the run's recording elsewhere: run.json names it
    elsewhere = tmp_path / "mine.rrd"
    merged.rename(elsewhere)
    (run_dir / "run.json").write_text(json.dumps({"run": "run-x", "recording": str(elsewhere)}))
    calls.clear()
    assert main(["view", str(run_dir), "--web", *ports]) == 0 and calls[0][1] == str(elsewhere)
    assert not merged.exists()
    # a run folder copied (or moved) keeps the run.json it was written with, which names the
    # recording where the launcher put it: the copy opens its own (it opened the original's)
    elsewhere.rename(merged)
    for named in (str(merged), "runs/run-x/run-x.rrd"):  # as written: absolute, or relative to the launcher's folder
        (run_dir / "run.json").write_text(json.dumps({"run": "run-x", "recording": named}))
        copy = tmp_path / "copies" / "run-x-copy"
        shutil.rmtree(copy, ignore_errors=True)
        shutil.copytree(run_dir, copy)
        calls.clear()
        assert main(["view", str(copy), "--web", *ports]) == 0 and calls[0][1] == str(copy / "run-x.rrd")
        (copy / "run-x.rrd").unlink()  # only its parts: they are merged, in the copy
        calls.clear()
        assert main(["view", str(copy), "--web", *ports]) == 0 and calls[0][1] == str(copy / "run-x-copy.rrd")
        assert verify_recording(copy / "run-x-copy.rrd")
    assert merged.is_file()
    # --save into a folder named like the run: run.json says it was saved elsewhere
    saved = tmp_path / "rec" / "run-x" / "run-x.rrd"
    saved.parent.mkdir(parents=True)
    merged.rename(saved)
    for p in parts.iterdir():
        p.unlink()
    (run_dir / "run.json").write_text(json.dumps({"run": "run-x", "recording": str(saved), "saved": True}))
    calls.clear()
    assert main(["view", str(run_dir), "--web", *ports]) == 0 and calls[0][1] == str(saved)


@pytest.mark.timeout(120)
def test_view_of_a_run_whose_merge_was_cut_short_merges_its_parts_not_the_file_save_named(tmp_path):
    """`swarm launch --save old.rrd`, where old.rrd is another run's recording, and Ctrl-C while
    the recording merges: the launcher says "`swarm view runs/<run>` merges its parts", and
    view opened old.rrd, the other run's, as this run's (run.json named it)."""
    from deploy.recording import verify_recording
    from deploy.tape import WorldTape
    from swarm.commands.view import resolve_recording

    old = tmp_path / "old.rrd"
    old.write_bytes(b"RRF2 another run's recording")
    run_dir = tmp_path / "runs" / "r1"
    tape = WorldTape(run_dir / "parts" / "world.tape", "r1")
    tape.event(0, "the episode starts")
    tape.close()
    info = {"run": "r1", "recording": str(old), "saved": True}
    (run_dir / "run.json").write_text(json.dumps({**info, "merged": False}))
    got = resolve_recording(run_dir)
    assert got == run_dir / "r1.rrd" and verify_recording(got)
    assert old.read_bytes() == b"RRF2 another run's recording"
    got.unlink()
    (run_dir / "run.json").write_text(json.dumps({**info, "merged": True}))  # as the launcher writes it once merged
    assert resolve_recording(run_dir) == old


@pytest.mark.timeout(60)
def test_view_of_a_run_stopped_before_it_recorded_is_one_line(tmp_path, capsys):
    """A run Ctrl-C'd as it started leaves tapes with their headers alone: the launcher says "no
    recording", and `swarm view` of the run said two "skipping" lines and that its parts do not
    merge."""
    from deploy.tape import RobotTape, WorldTape
    from swarm.cli import main

    run_dir = tmp_path / "runs" / "r1"
    WorldTape(run_dir / "parts" / "world.tape", "r1").close()
    RobotTape(run_dir / "parts" / "robot-0.tape", "r1", 0).close()
    (run_dir / "run.json").write_text(json.dumps({"run": "r1", "recording": str(run_dir / "r1.rrd"), "saved": False,
                                                  "merged": False}))
    assert main(["view", str(run_dir)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.splitlines() == [f"swarm view: error: {run_dir}: run r1 stopped before any process recorded: there is no "
                                "recording"], err
    assert sorted(p.name for p in (run_dir / "parts").iterdir()) == ["robot-0.tape", "world.tape"]


@pytest.mark.timeout(60)
def test_view_of_a_run_still_going_is_refused_and_touches_nothing(tmp_path, capsys):
    from deploy.runs import LatestRun, now_iso, write_latest
    from swarm.cli import main

    run_dir = tmp_path / "runs" / "live-x"
    (run_dir / "parts").mkdir(parents=True)
    (run_dir / "parts" / "world.tape").write_bytes(b"")
    write_latest(tmp_path / "runs", LatestRun("live-x", "tcp/127.0.0.1:9", now_iso(), {"launcher": os.getpid()}))
    assert main(["view", str(run_dir)]) == 2
    err = capsys.readouterr().err
    assert "run live-x is still going" in err and err.count("\n") == 1
    assert sorted(p.name for p in run_dir.rglob("*")) == ["parts", "world.tape"]


@pytest.mark.timeout(60)
def test_a_merge_that_fails_leaves_no_file_behind(tmp_path):
    junk = tmp_path / "junk.rrd"
    junk.write_bytes(b"not a recording" * 100)
    out = tmp_path / "run.rrd"
    with pytest.raises(RuntimeError):
        merge_recordings([junk], out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["junk.rrd"]


@pytest.mark.timeout(60)
def test_tees_to_a_live_viewer_and_the_file(tmp_path):
    """A real gRPC server (`rerun --serve-grpc --save`) on a free loopback port gets the data
    while the recorder's own file gets it too."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    served = tmp_path / "served.rrd"
    srv = subprocess.Popen([rerun_cli(), "--serve-grpc", "--port", str(port), "--bind", "127.0.0.1", "--save", str(served)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=dict(os.environ, RUST_LOG="warn"))
    try:
        deadline = time.monotonic() + 20
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                assert time.monotonic() < deadline, "the gRPC server did not come up"
                time.sleep(0.1)
        opts = RecordingOptions(run=RUN, save=tmp_path / "own.rrd", connect_url=f"rerun+http://127.0.0.1:{port}/proxy")
        with RobotRecorder(opts, 2) as r:
            assert r.live
            for t in range(20):
                r.observe(t, np.ones((8, 8), np.uint8), np.zeros((0, 2), np.int32), (1, 1))
        assert verify_recording(tmp_path / "own.rrd")
        deadline = time.monotonic() + 10
        poses: list = []
        while len(poses) < 20:
            assert time.monotonic() < deadline, f"the viewer got {len(poses)} of 20 poses"
            time.sleep(0.2)
            if served.exists() and verify_recording(served, check_footers=False):
                poses = timed(read_rows(merge_recordings([served], tmp_path / "s.rrd"))["/robots/2/pose"])
        assert [t for t, _ in poses] == list(range(20))
    finally:
        srv.terminate()
        try:
            srv.wait(10)
        except subprocess.TimeoutExpired:
            srv.kill()
            srv.wait()


def _log_times(path: Path) -> dict[str, list[tuple[int, float]]]:
    """entity path -> (tick, log_time in seconds) of each of its temporal rows, by tick (the
    reader's chunks come in no particular order)."""
    from rerun.chunk import RrdReader

    out: dict[str, list[tuple[int, float]]] = defaultdict(list)
    for chunk in RrdReader(path).stream():
        rb = chunk.to_record_batch()
        if "log_time" in rb.schema.names:
            out[chunk.entity_path] += [(k, t.timestamp()) for k, t in zip(rb.column("tick").to_pylist(),
                                                                          rb.column("log_time").to_pylist(), strict=True)
                                       if t is not None]
    return {e: sorted(v) for e, v in out.items()}


def test_a_replayed_tape_keeps_the_runs_log_time(tmp_path, monkeypatch):
    """log_time of a replayed tape was the replay's (every row stamped about when the run
    ended, the robots' before the world's), and the metrics had none: now each row carries
    the time its record was written in the run."""
    import itertools

    import deploy.tape as tape_mod
    from deploy.recording import replay_tape
    from deploy.tape import RobotTape, WorldTape

    base = 1_000_000_000.0  # 2001: far from the replay's own clock
    clock = itertools.count()
    monkeypatch.setattr(tape_mod, "_wall", lambda: base + next(clock))
    grid = make_map("random", size=40, seed=3)
    cfg = EpisodeConfig(n_robots=N)
    world = engine.make_world(grid, cfg)
    wt, rt = WorldTape(tmp_path / "world.tape", RUN, every=3), RobotTape(tmp_path / "robot-1.tape", RUN, 1, every=3)

    def on_tick(st):
        wt.tick(st, world)
        rt.observe(st.tick, st.beliefs[1], st.paths[1][st.path_idx[1]:], tuple(st.pos[1]))

    run_episode(grid, dataclasses.replace(cfg, max_ticks=30), make_decider("greedy-conn"), seed=0, on_tick=on_tick,
                on_decision=lambda st, dec: rt.decision(st.tick, dec) if dec.robot == 1 else None)
    wt.close()
    rt.close()
    written = next(clock)
    for tape in ("world", "robot-1"):
        times = _log_times(replay_tape(tmp_path / f"{tape}.tape", tmp_path / f"{tape}.rrd"))
        assert times, tape
        for entity, rows in times.items():
            assert all(base <= t < base + written for _, t in rows), (tape, entity, rows[:3])
        if tape == "world":
            assert "/metrics/coverage" in times and "/map/robots" in times
            stamps = [t for _, t in times["/map/robots"]]
            assert stamps == sorted(stamps) and stamps[-1] > stamps[0]  # later ticks, later stamps


def test_a_choice_without_probabilities_shows_none_and_the_summary_rounds(tmp_path):
    """The leader's greedy choices were labelled p=0.00 (they have no probability), and the
    world's last summary showed floats to 16 digits (0.9917355179786682)."""
    from types import SimpleNamespace

    cells = np.array([[3, 4], [5, 6]], np.int32)
    d = SimpleNamespace(cands=SimpleNamespace(cells=cells), scores=np.zeros(0), index=1, goal=cells[1],
                        path=np.array([[1, 1], [5, 6]], np.int32), idle=False, reason="nearest frontier")
    with RobotRecorder(RecordingOptions(run=RUN, save=tmp_path / "r0.rrd"), 0) as r:
        r.decision(3, d, None)
    with WorldRecorder(RecordingOptions(run=RUN, save=tmp_path / "w.rrd")) as w:
        w.event(0, "the episode starts")
        w.summary({"coverage": 0.9917355179786682, "ticks": 124, "done": "explored"})
    rows = read_rows(tmp_path / "r0.rrd")
    labels = [r["Points2D:labels"] for _, r in timed(rows["/robots/0/decision/candidates"], "Points2D:labels")]
    chosen = [r["Points2D:labels"] for _, r in timed(rows["/robots/0/decision/chosen"], "Points2D:labels")]
    log = [r["TextLog:text"] for _, r in timed(rows["/robots/0/decision/log"], "TextLog:text")]
    assert labels == [["candidate 0", "candidate 1"]] and chosen == [["r0: nearest frontier"]], (labels, chosen)
    assert "p=" not in str(log) and "candidate 1 of 2" in str(log), log
    doc = [r for _, r in read_rows(tmp_path / "w.rrd")["/summary"]]
    assert "| coverage | 0.991736 |" in str(doc) and "| ticks | 124 |" in str(doc), doc


def test_a_robots_tape_is_flushed_as_the_worlds_is(tmp_path):
    """A SIGKILLed robot lost the end of its part: its tape was never flushed (the world's is,
    every ``every`` ticks). Read while still open, it holds every tick up to the last map."""
    from deploy.tape import RobotTape, read_tape

    rt = RobotTape(tmp_path / "r.tape", RUN, 1, every=5)
    belief = np.zeros((40, 40), np.uint8)
    for t in range(12):
        rt.observe(t, belief, np.zeros((0, 2), np.int32), (1, 1))
    _, records = read_tape(tmp_path / "r.tape")  # another reader, as after a SIGKILL
    ticks = [r["t"] for r in records if r["k"] == "o"]
    assert ticks[:11] == list(range(11))  # through tick 10, the last one with a belief
    rt.close()


# --- a robot's tape, replayed later, is the same recording --------------------------------


def _robot_hooks_both_ways(tmp_path: Path, robot: int, every: int = 3):
    """One episode's hook calls for ``robot``, to a RobotRecorder and to a RobotTape at once."""
    from deploy.recording import BackgroundRecorder
    from deploy.tape import RobotTape

    grid = make_map("random", size=40, seed=3)
    cfg = EpisodeConfig(n_robots=N)
    direct = BackgroundRecorder(RobotRecorder(RecordingOptions(run=RUN, save=tmp_path / "direct.rrd", every=every), robot))
    tape = BackgroundRecorder(RobotTape(tmp_path / "r.tape", RUN, robot, every=every))

    def on_tick(st):
        for r in (direct, tape):
            r.observe(st.tick, st.beliefs[robot], st.paths[robot][st.path_idx[robot]:], tuple(st.pos[robot]))

    def on_decision(st, dec):
        if dec.robot == robot:
            probs = np.full(len(dec.cands.cells), 1.0 / max(1, len(dec.cands.cells))) if robot == 2 else None
            for r in (direct, tape):
                r.decision(st.tick, dec, probs)

    run_episode(grid, cfg, make_decider("greedy-conn"), seed=1, record=True, on_tick=on_tick, on_decision=on_decision)
    direct.close()
    tape.close()
    return direct, tape


@pytest.mark.timeout(120)
@pytest.mark.parametrize("robot", [0, 2], ids=["leader", "follower-with-probs"])
def test_a_replayed_tape_is_the_recording_the_robot_would_have_made(tmp_path, robot):
    from deploy.recording import replay_tape

    direct, tape = _robot_hooks_both_ways(tmp_path, robot)
    assert tape.decisions_logged == direct.decisions_logged > 0
    replay_tape(tmp_path / "r.tape", tmp_path / "replayed.rrd")
    a, b = read_rows(tmp_path / "direct.rrd"), read_rows(tmp_path / "replayed.rrd")
    assert sorted(a) == sorted(b) and any(e.startswith(f"/robots/{robot}/") for e in a)
    for entity in a:
        if entity != "/__properties":  # the recording's start time: when each was made
            assert sorted(a[entity], key=repr) == sorted(b[entity], key=repr), entity


def _world_hooks_both_ways(tmp_path: Path, every: int = 3, stop: int | None = None):
    """One episode's world hook calls, to a WorldRecorder and to a WorldTape at once, each
    behind a BackgroundRecorder as the world node runs them (events and a summary too).
    ``stop``: the last tick handed over, as from a world interrupted there."""
    from deploy.recording import BackgroundRecorder
    from deploy.tape import WorldTape

    grid = make_map("random", size=40, seed=3)
    cfg = EpisodeConfig(n_robots=N)
    world = engine.make_world(grid, cfg)
    direct = BackgroundRecorder(WorldRecorder(RecordingOptions(run=RUN, save=tmp_path / "direct.rrd", every=every)))
    tape = BackgroundRecorder(WorldTape(tmp_path / "w.tape", RUN, every=every))

    def on_tick(st):
        if stop is not None and st.tick > stop:
            return
        if 10 <= st.tick < 20:  # as the world shows a robot it lost, then one that came back
            st = engine.kill(st, world, 2)
        elif st.tick == 20:
            st = engine.revive(engine.kill(st, world, 2), world, 2, grid.start_cells(N))
        hm = hops(adjacency(st.pos, cfg.comm, world.occupied, st.alive)) if st.tick % 2 else None  # both ways
        for r in (direct, tape):
            r.tick(st, world, hm)
            if st.tick in (4, 10):
                r.event(st.tick, f"tick {st.tick} event", "WARN" if st.tick == 10 else "INFO")

    res = run_episode(grid, cfg, make_decider("greedy-conn"), seed=1, record=True, on_tick=on_tick)
    summary = {"coverage": np.float64(res.metrics.coverage), "ticks": np.int64(res.metrics.ticks), "f32": np.float32(0.1),
               "pair": (1, 2), "lost_at": {3: 1}, "curve": [0.1, 0.2], "note": "x"}
    for r in (direct, tape):
        r.summary(summary)
        r.event(res.metrics.ticks, "after the summary")
        r.close()
    return direct, tape


@pytest.mark.timeout(120)
@pytest.mark.parametrize("stop", [None, 50], ids=["to-the-end", "interrupted-between-map-ticks"])
def test_a_replayed_world_tape_is_the_recording_the_world_would_have_made(tmp_path, stop):
    from deploy.recording import replay_tape

    direct, tape = _world_hooks_both_ways(tmp_path, stop=stop)  # 50 % 3: the last map comes on close
    assert tape.inner.ticks_logged == direct.inner.ticks_logged > 10
    replay_tape(tmp_path / "w.tape", tmp_path / "replayed.rrd")
    a, b = read_rows(tmp_path / "direct.rrd"), read_rows(tmp_path / "replayed.rrd")
    assert sorted(a) == sorted(b)
    for must in ("/map/explored", "/map/robots", "/graph/comm", "/metrics/coverage", "/events", "/summary"):
        assert must in a, must
    for entity in a:
        if entity != "/__properties":
            assert sorted(a[entity], key=repr) == sorted(b[entity], key=repr), entity


def test_a_world_killed_by_sigkill_leaves_a_tape_to_its_last_map_tick(tmp_path):
    """The tape is flushed after its header and on every tick the maps are logged, so a
    world node killed outright (no close) loses at most ``every`` ticks; an empty file says
    its node died before writing."""
    from dataclasses import replace

    from deploy.tape import WorldTape, read_tape

    grid = make_map("random", size=30, seed=0)
    world = engine.make_world(grid, EpisodeConfig(n_robots=2))
    st = engine.reset(world, np.array([grid.start, grid.start]))
    tape = WorldTape(tmp_path / "w.tape", RUN, every=3)
    header, records = read_tape(tmp_path / "w.tape")  # nothing closed: the header is on disk
    assert header["kind"] == "world" and list(records) == []
    for t in range(8):
        tape.tick(replace(st, tick=t), world)
    _, records = read_tape(tmp_path / "w.tape")
    ticks = [r for r in records if r["k"] == "t"]
    assert [r["t"] for r in ticks] == list(range(7))  # up to tick 6, the last map tick
    assert [r["t"] for r in ticks if r["team"] is not None] == [0, 3, 6]  # the map only when it is logged
    tape._f.flush()  # as when the buffer filled: tick 7 is on disk, its map is not (the node dies now)
    from deploy.recording import replay_tape

    replay_tape(tmp_path / "w.tape", tmp_path / "killed.rrd")
    rows = read_rows(tmp_path / "killed.rrd")
    assert [t for t, _ in timed(rows["/map/explored"], "SegmentationImage:buffer")] == [0, 3, 6]  # not tick 6's at 7
    assert timed(rows["/map/robots"], "Points2D:positions")[-1][0] == 7
    tape.close()
    (tmp_path / "empty.tape").write_bytes(b"")
    with pytest.raises(ValueError, match=r"is empty \(its node died before writing it\)"):
        read_tape(tmp_path / "empty.tape")
    import msgpack

    from deploy.tape import MAGIC

    (tmp_path / "old.tape").write_bytes(MAGIC + msgpack.packb({"run": RUN, "kind": "world", "every": 3}))
    with pytest.raises(ValueError, match="the tape's header is malformed"):  # no tick_s: refused whole
        read_tape(tmp_path / "old.tape")


def test_the_tapes_defaults_are_the_recorders():
    from deploy.tape import RobotTape, WorldTape

    opts = {f.name: f.default for f in dataclasses.fields(RecordingOptions)}
    for cls in (RobotTape, WorldTape):
        assert inspect.signature(cls).parameters["every"].default == opts["every"]
    assert inspect.signature(WorldTape).parameters["tick_s"].default == opts["tick_s"]


@pytest.mark.timeout(60)
def test_a_tape_cut_short_replays_up_to_its_last_whole_record_and_junk_is_refused(tmp_path):
    from deploy.recording import replay_tape

    _robot_hooks_both_ways(tmp_path, 1)
    whole = (tmp_path / "r.tape").read_bytes()
    cut = tmp_path / "cut.tape"
    cut.write_bytes(whole[: len(whole) * 2 // 3])  # as a robot killed by SIGKILL leaves it
    replay_tape(cut, tmp_path / "cut.rrd")
    assert verify_recording(tmp_path / "cut.rrd")
    rows = read_rows(tmp_path / "cut.rrd")
    assert timed(rows["/robots/1/pose"], "Points2D:positions")
    junk = tmp_path / "junk.tape"
    junk.write_bytes(b"not a tape at all")
    with pytest.raises(ValueError, match="is not a recording tape"):
        replay_tape(junk, tmp_path / "junk.rrd")


def test_the_tapes_do_not_load_rerun():
    code = ("import sys, numpy as np; from deploy.tape import RobotTape, WorldTape; import tempfile, os; "
            "from worldsim import engine; from worldsim.config import EpisodeConfig; from worldsim.maps import make_map; "
            "t = RobotTape(os.path.join(tempfile.mkdtemp(), 'x.tape'), 'r', 1); "
            "t.observe(0, np.zeros((4, 4), np.uint8), np.zeros((1, 2), np.int32), (0, 0)); t.close(); "
            "cfg = EpisodeConfig(n_robots=2); g = make_map('random', size=30, seed=0); w = engine.make_world(g, cfg); "
            "st = engine.reset(w, np.array([g.start, g.start])); "
            "wt = WorldTape(os.path.join(tempfile.mkdtemp(), 'w.tape'), 'r'); wt.tick(st, w); wt.event(0, 'e'); "
            "wt.close(); print(wt.ticks_logged, 'rerun' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert r.stdout.strip() == "1 False"


def test_a_second_ctrl_c_during_the_merge_says_how_to_merge_later(tmp_path, monkeypatch, capsys):
    """Ctrl-C while the launcher merges the parts: it says the recording was not merged and
    how to merge it (the parts stay), and the interrupt goes on up (exit 130)."""
    import types

    import deploy.recording as recording
    from swarm.commands import launch

    parts = tmp_path / "runs" / "r1" / "parts"
    parts.mkdir(parents=True)
    (parts / "world.tape").write_bytes(b"x")

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(recording, "merge_parts", interrupted)
    plan = types.SimpleNamespace(parts_dir=str(parts))
    with pytest.raises(KeyboardInterrupt):
        launch._merge(plan, tmp_path / "runs" / "r1" / "r1.rrd")
    out, err = capsys.readouterr()
    assert "replaying and merging 1 part ..." in out
    assert err.strip().splitlines() == [
        f"swarm launch: recording not merged (interrupted); `swarm view {parts.parent}` merges its parts"]
    assert (parts / "world.tape").exists()


@pytest.mark.parametrize("what", ["no parts folder", "empty parts", "tapes with their header alone"])
def test_a_run_stopped_before_anything_was_recorded_says_so_and_points_at_nothing(tmp_path, capsys, what):
    """Ctrl-C a second into `swarm launch`: it said "recording not saved ...; its parts are
    kept: `swarm view runs/r1` merges them", and there were none to merge. Stopped once the
    world listened and before the first tick, the nodes' tapes hold their headers alone: it
    said so too, having replayed them into nothing and removed them."""
    import types

    from deploy.tape import RobotTape, WorldTape
    from swarm.commands import launch

    parts = tmp_path / "runs" / "r1" / "parts"
    if what == "empty parts":
        parts.mkdir(parents=True)
        (parts / "world.rrd").write_bytes(b"")
    elif what == "tapes with their header alone":
        WorldTape(parts / "world.tape", "r1").close()
        RobotTape(parts / "robot-0.tape", "r1", 0).close()
        (parts / "robot-1.tape").write_bytes(b"")
    plan = types.SimpleNamespace(parts_dir=str(parts))
    assert launch._merge(plan, tmp_path / "runs" / "r1" / "r1.rrd") is False
    out, err = capsys.readouterr()
    assert out == "" and err.strip().splitlines() == [
        "swarm launch: no recording: the run stopped before any process recorded"]
    assert not (tmp_path / "runs" / "r1" / "r1.rrd").exists()


def test_a_ctrl_c_before_the_merge_starts_is_said_too(tmp_path, monkeypatch, capsys):
    """A third Ctrl-C at shutdown landed in _merge before its try (importing the recorder):
    no line said the recording was not merged."""
    import builtins
    import types

    from swarm.commands import launch

    parts = tmp_path / "runs" / "r1" / "parts"
    parts.mkdir(parents=True)
    (parts / "world.tape").write_bytes(b"x")
    real = builtins.__import__

    def importing(name, *a, **k):
        if name == "deploy.recording":
            raise KeyboardInterrupt
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", importing)
    with pytest.raises(KeyboardInterrupt):
        launch._merge(types.SimpleNamespace(parts_dir=str(parts)), tmp_path / "runs" / "r1" / "r1.rrd")
    monkeypatch.undo()
    assert capsys.readouterr().err.strip().splitlines() == [
        f"swarm launch: recording not merged (interrupted); `swarm view {parts.parent}` merges its parts"]


@pytest.mark.timeout(60)
def test_the_viewer_stopped_by_a_signal_is_interrupted_and_130(capsys):
    """As every command says it on Ctrl-C: "interrupted" and 130 (it said "stopped"); the viewer goes too."""
    import swarm.commands.view as view

    cmd = [sys.executable, "-c", "import time; time.sleep(600)"]  # the pytest timeout fails it if it waits that out
    timer = threading.Timer(1.0, lambda: os.kill(os.getpid(), signal.SIGTERM))
    timer.start()
    try:
        assert view.run_viewer(cmd) == 130
    finally:
        timer.cancel()  # had run_viewer come back first, the signal would end the test run
    assert capsys.readouterr().err == "swarm view: interrupted\n"


@pytest.mark.timeout(60)
def test_the_viewer_runs_with_its_info_lines_off_unless_rust_log_says_otherwise(capfd, monkeypatch):
    import swarm.commands.view as view

    cmd = [sys.executable, "-c", "import os; print('RUST_LOG=' + os.environ['RUST_LOG'])"]
    monkeypatch.delenv("RUST_LOG", raising=False)
    assert view.run_viewer(cmd) == 0 and "RUST_LOG=warn" in capfd.readouterr().out
    monkeypatch.setenv("RUST_LOG", "debug")
    assert view.run_viewer(cmd) == 0 and "RUST_LOG=debug" in capfd.readouterr().out


@pytest.mark.timeout(120)
def test_a_node_that_records_no_tick_leaves_an_older_recording_whole_and_no_stub(tmp_path):
    """--save over an existing file: a node that never gets going (no router, robots that do
    not come) wrote a stub over it; now the old file stays, and a new path gets no stub. A
    node that records replaces the old file at its end."""
    keep = tmp_path / "keep.rrd"
    keep.write_bytes(b"RRF2 an older run's recording")
    RobotRecorder(RecordingOptions(run=RUN, save=keep), 1).close()
    assert keep.read_bytes() == b"RRF2 an older run's recording"
    fresh = tmp_path / "fresh.rrd"
    RobotRecorder(RecordingOptions(run=RUN, save=fresh), 1).close()
    assert not fresh.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["keep.rrd"]
    rec = RobotRecorder(RecordingOptions(run=RUN, save=keep, every=1), 1)
    belief = np.zeros((20, 20), np.uint8)
    rec.observe(0, belief, np.array([[3, 3]], np.int32), (3, 3))
    assert keep.read_bytes() == b"RRF2 an older run's recording"  # replaced at the end only
    rec.close()
    assert verify_recording(keep) and sorted(p.name for p in tmp_path.iterdir()) == ["keep.rrd"]


def test_a_tape_is_blank_only_when_it_holds_no_record(tmp_path):
    """What the launcher takes for "nothing recorded": a tape with one event replays into a
    recording (the world's event log), and a file that is no tape is for the merge to name."""
    from deploy.tape import WorldTape, is_blank

    t = WorldTape(tmp_path / "world.tape", "r1")
    t.close()
    assert is_blank(tmp_path / "world.tape")
    t = WorldTape(tmp_path / "events.tape", "r1")
    t.event(0, "leader goto x=1 y=1")
    t.close()
    assert not is_blank(tmp_path / "events.tape")
    (tmp_path / "other.tape").write_bytes(b"not a tape")
    assert not is_blank(tmp_path / "other.tape")
    (tmp_path / "empty.tape").write_bytes(b"")
    assert is_blank(tmp_path / "empty.tape")


@pytest.mark.timeout(60)
@pytest.mark.parametrize("how", ["direct", "tape"])
def test_the_recorded_final_map_is_the_one_the_robot_ends_with(tmp_path, how):
    """The last tick's radio deliveries come after its observation: the recording ended on a
    map without them (a lockstep team of three, 30x30, rho 200: 5 cells fewer than the team's), both
    when the robot's last tick was a map tick and when it was not."""
    from deploy.recording import BackgroundRecorder, map_classes, replay_tape
    from deploy.tape import RobotTape

    seen, final = np.zeros((20, 20), np.uint8), np.zeros((20, 20), np.uint8)
    seen[5:8, 5:8] = 1
    final[5:8, 5:12] = 1  # what the peers' last states brought
    for last in (6, 7):  # every=3: 6 logs the map when observed, 7 on close
        out = tmp_path / f"{last}.rrd"
        inner = (RobotRecorder(RecordingOptions(run=RUN, save=out, every=3), 1) if how == "direct"
                 else RobotTape(tmp_path / f"{last}.tape", RUN, 1, every=3))
        rec = BackgroundRecorder(inner)
        for t in range(last + 1):
            rec.observe(t, seen, np.zeros((0, 2), np.int32), (6, 6))
        rec.final_belief(final)
        rec.close()
        if how == "tape":
            replay_tape(tmp_path / f"{last}.tape", out)
        rows = timed(read_rows(out)["/robots/1/belief"], "SegmentationImage:buffer")
        assert rows[-1][0] == last
        got = np.asarray(rows[-1][1]["SegmentationImage:buffer"], np.uint8).reshape(-1)
        assert np.array_equal(got, map_classes(final).reshape(-1)), (how, last)

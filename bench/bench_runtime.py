"""Distributed runtime benchmark, measured side by side in one run.

* the ``std`` episode, lockstep distributed (world + N robot processes) vs in-process, as a
  wall-time ratio (episode time, and also including process start-up);
* robot process RSS (peak VmHWM) and time to ready (process start -> liveliness token);
* the same at ``--robots 8`` on this machine's cores.

    python bench/bench_runtime.py [--seeds 3] [--policy SPEC] [--out reports/bench_runtime]
"""

from __future__ import annotations

import argparse
import asyncio
import compileall
import json
import os
import re
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from deploy.zygote import Zygote
from swarm.deciders import resolve_decider
from swarm.transport import free_port
from worldsim import runner
from worldsim.config import EpisodeConfig
from worldsim.maps import make_map
from worldsim.pools import dying_with_me
from worldsim.runner import run_episode

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paper import (
    OUT_HELP,
    ArgumentParser,
    at_least,
    benchmarks_file,
    checkout,
    commit_after,
    git_commit,
    header_line,
    host,
    out_stem,
    rewrite_section,
    shown,
)


def in_process(seed: int, n: int, spec: str) -> dict:
    """One in-process episode; ``decide_s``: its time in the decision code (``runner.decide``,
    wrapped here for the count: the robots time the same call)."""
    grid = make_map("std", seed=seed)
    cfg = EpisodeConfig(n_robots=n)
    deciders = {i: resolve_decider(spec) for i in range(1, n)}
    spent = [0.0]
    ticks: set[int] = set()
    plain = runner.decide

    def timed(*a, **k):
        ticks.add(int(a[0].tick))
        t0 = time.perf_counter()
        try:
            return plain(*a, **k)
        finally:
            spent[0] += time.perf_counter() - t0

    runner.decide = timed
    try:
        t = time.perf_counter()
        r = run_episode(grid, cfg, deciders, seed=seed)
        wall = time.perf_counter() - t
    finally:
        runner.decide = plain
    return {"wall_s": wall, "ticks": r.metrics.ticks, "decisions": r.metrics.decisions, "decide_s": spent[0],
            "decision_ticks": len(ticks)}


class _ThreadQueueSub:
    """:func:`round_trip`'s ``raw`` subscriber: its Zenoh callback hands each payload to a
    ``queue.SimpleQueue``, and ``get`` blocks the caller's thread on it (a coroutine only in
    name: it never gives the loop a turn), so no message goes through an event loop's hand-off
    (``call_soon_threadsafe``, the loop's wake-up) as the runtime's :class:`AsyncSubscriber` do."""

    def __init__(self, session, key: str) -> None:
        import queue

        self._q = queue.SimpleQueue()
        self._sub = session.declare_subscriber(key, lambda sample: self._q.put(sample.payload.to_bytes()))

    async def get(self, wait_s: float | None = None):
        import queue
        from types import SimpleNamespace

        try:
            return SimpleNamespace(payload=self._q.get(timeout=wait_s))
        except queue.Empty:
            raise TimeoutError from None

    def drain(self) -> None:
        while not self._q.empty():
            self._q.get()


async def _next(sub, wait_s: float):
    """The next message of either kind of subscriber, or TimeoutError after ``wait_s``."""
    if isinstance(sub, _ThreadQueueSub):
        return await sub.get(wait_s)
    async with asyncio.timeout(wait_s):
        return await sub.get()


def _subscriber(session, key: str, raw: bool):
    from swarm.transport import subscribe

    return _ThreadQueueSub(session, key) if raw else subscribe(session, key)


def _echo(endpoint: str, raw: bool = False) -> None:
    """The robot side of :func:`round_trip`: a client session that answers every message."""
    from swarm.transport import client_config, declare_publisher, open_session

    async def serve() -> None:
        with open_session(client_config([endpoint])) as s:
            sub, pub = _subscriber(s, "rt/ping", raw), declare_publisher(s, "rt/pong")
            cpu0, n = time.process_time(), 0
            while (m := await sub.get()).payload != b"end":
                pub.put(m.payload)
                n += 1
            print(json.dumps({"cpu_per_msg_s": (time.process_time() - cpu0) / max(n, 1)}), flush=True)

    asyncio.run(serve())


def _rt_server(n: int, size: int, raw: bool = False) -> None:
    """The world side of :func:`round_trip` (prints its JSON result)."""
    from swarm.transport import Router, declare_publisher

    async def run() -> dict:
        ep = f"tcp/127.0.0.1:{free_port()}"
        with Router([ep]) as r:
            sub, pub = _subscriber(r.session, "rt/pong", raw), declare_publisher(r.session, "rt/ping")
            child = subprocess.Popen([sys.executable, __file__, "--echo", ep, *(["--raw"] if raw else [])],  # noqa: ASYNC220
                                     stdout=subprocess.PIPE)
            try:
                while True:  # until the child's subscription is up
                    pub.put(b"hello")
                    try:
                        await _next(sub, 0.2)
                        break
                    except TimeoutError:
                        pass
                await asyncio.sleep(0.2)
                sub.drain()
                payload, rtts = b"x" * size, []
                cpu0 = time.process_time()
                for _ in range(n):
                    t0 = time.perf_counter()
                    pub.put(payload)
                    await sub.get()
                    rtts.append(time.perf_counter() - t0)
                cpu = (time.process_time() - cpu0) / n
                pub.put(b"end")
                out, _ = child.communicate(timeout=30)
            finally:
                if child.poll() is None:
                    child.kill()
                    child.wait()
            return {"rtt_s": statistics.median(rtts), "cpu_per_msg_world_s": cpu,
                    "cpu_per_msg_robot_s": json.loads(out.decode().strip().splitlines()[-1])["cpu_per_msg_s"]}

    print(json.dumps(asyncio.run(run())), flush=True)


def round_trip(n: int = 2000, size: int = 400, one_core: bool = False, raw: bool = False) -> dict:
    """What one message costs on this host: a world-like router session and a robot-like
    client, each in its own process, ``n`` back-to-back round trips of ``size`` bytes through
    the runtime's own transport code (``Router``, ``AsyncSubscriber``, ``declare_publisher``).
    The median round trip and the CPU per message on each side; ``one_core``: both processes
    pinned to one core; ``raw``: the same sessions, but each side reads its messages off a
    thread queue instead of an asyncio loop (what the loop's hand-off adds)."""
    cpu = min(os.sched_getaffinity(0)) if one_core else None
    pin = (lambda: os.sched_setaffinity(0, {cpu})) if one_core else None
    out = subprocess.run([sys.executable, __file__, "--rt-server", str(n), str(size), *(["--raw"] if raw else [])],
                         capture_output=True, preexec_fn=pin, timeout=120, check=True)
    return json.loads(out.stdout.decode().strip().splitlines()[-1])


def _pss_kb(pid: int) -> int:
    """Proportional set size: pages shared with others (a forked robot's with its zygote and
    siblings) count in shares, so it is what this process costs the host."""
    try:
        txt = Path(f"/proc/{pid}/smaps_rollup").read_text()
    except OSError:
        return 0
    m = re.search(r"^Pss:\s+(\d+) kB", txt, re.M)
    return int(m.group(1)) if m else 0


def _hwm_kb(pid: int) -> int:
    try:
        txt = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return 0
    m = re.search(r"VmHWM:\s+(\d+) kB", txt)
    return int(m.group(1)) if m else 0


def _wait_listening(port: int, timeout: float = 60.0) -> None:
    import socket

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.01)
    raise RuntimeError(f"nothing listens on port {port}")


def _record_args(record: bool | str, tmp: Path, name: str) -> list[str]:
    """``record``: False, True or "tape" (a tape, as swarm launch does without a viewer), or
    "rrd" (the node writes Rerun itself, ``--save``)."""
    if not record:
        return []
    return ["--save", str(tmp / f"{name}.rrd")] if record == "rrd" else ["--tape", str(tmp / f"{name}.tape")]


def distributed(seed: int, n: int, spec: str, tmp: Path, record: bool | str = False, world_first: bool = False,
                one_core: bool = False, zygote: bool = False) -> dict:
    """One lockstep run. ``world_first``: start the robots only once the world's router
    listens, so their time to ready is their own (imports, session, join, policy) rather
    than the world's start-up (map generation) that they wait for when all start at once.
    ``one_core``: every process pinned to the same core (Linux), to tell how much of the
    episode is spent in parallel: none of it, if it takes as long as on all the cores.
    ``zygote``: as ``swarm launch`` starts them: a zygote (:mod:`deploy.zygote`) preloads
    while the world starts, and the robots are forked from it once the world listens."""
    cpu = min(os.sched_getaffinity(0)) if one_core else None
    pin = (lambda: os.sched_setaffinity(0, {cpu})) if one_core else None
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    out = tmp / f"m-{seed}-{n}.json"
    t0 = time.perf_counter()
    world = subprocess.Popen(
        [sys.executable, "-m", "swarm", "world", "--map", "std", "--seed", str(seed), "--robots", str(n),
         "--decider", spec, "--run", f"b{seed}", "--listen", ep, "--json", str(out),
         *_record_args(record, tmp, f"w-{seed}-{n}")],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True, preexec_fn=dying_with_me(pin))
    zyg = Zygote() if zygote else None
    if world_first or zygote:
        _wait_listening(port)
    robots, logs, starts = [], [], []
    for i in range(n):
        argv = ["robot", "--id", str(i), "--run", f"b{seed}", "--connect", ep,
                *(["--policy", spec] if i else []),  # as swarm launch: the leader runs no policy
                "--log-level", "INFO", *_record_args(record, tmp, f"r-{seed}-{n}-{i}")]
        path = tmp / f"r{seed}-{n}-{i}.log"
        log = open(path, "w")  # noqa: SIM115
        starts.append(time.time())
        if zyg is not None:
            robots.append(zyg.spawn(argv, path, dict(os.environ)))
        else:
            robots.append(subprocess.Popen([sys.executable, "-m", "swarm", *argv], stdout=log, stderr=subprocess.STDOUT,
                                           start_new_session=True, preexec_fn=dying_with_me(pin)))
        logs.append(log)
    if zyg is not None:
        zyg.close()
    hwm, pss = [0] * n, [0] * n
    while world.poll() is None:
        for i, r in enumerate(robots):
            hwm[i] = max(hwm[i], _hwm_kb(r.pid))
            if zygote:
                pss[i] = max(pss[i], _pss_kb(r.pid))
        time.sleep(0.05)
    total = time.perf_counter() - t0
    for r in robots:
        r.wait(timeout=30)
    ready, startup_cpu, decide_s, cpu_s, loop_s = [], [], 0.0, 0.0, 0.0
    for i, log in enumerate(logs):
        log.close()
        txt = (tmp / f"r{seed}-{n}-{i}.log").read_text()
        m = re.search(r"ready at ([0-9.]+) after ([0-9.]+) s of CPU", txt)
        if m:
            ready.append(float(m.group(1)) - starts[0])  # since the first robot was started
            startup_cpu.append(float(m.group(2)))
        m = re.search(r"decisions, ([0-9.]+) s in the decision code, ([0-9.na]+) s CPU", txt)
        decide_s += float(m.group(1)) if m else float("nan")
        cpu_s += float(m.group(2)) if m else float("nan")
        m = re.search(r"s CPU from ready to the end \(([0-9.na]+) s in its event loop's thread\)", txt)
        loop_s += float(m.group(1)) if m else float("nan")
    if not out.is_file():
        from deploy.launcher import LaunchError

        raise LaunchError(f"the world exited with code {world.returncode} and wrote no {out.name}")
    d = json.loads(out.read_text())
    return {
        "episode_s": d["metrics"]["wall_s"], "total_s": total, "ticks": d["metrics"]["ticks"],
        "decisions": d["metrics"]["decisions"], "digest_mismatch": d["counters"]["digest_mismatch"],
        "waited_states_s": d["waited_s"]["states"], "waited_decisions_s": d["waited_s"]["decisions"],
        "robots_decide_s": decide_s, "robots_cpu_s": cpu_s, "world_cpu_s": d["episode_cpu_s"],
        "robots_other_threads_cpu_s": cpu_s - loop_s, "world_other_threads_cpu_s": d["episode_cpu_s"] - d["episode_loop_cpu_s"],
        "messages": d["counters"]["sent"] + d["counters"]["received"], "rss_mb_max": max(hwm) / 1024,
        "rss_mb": [h / 1024 for h in hwm], "pss_mb_max": max(pss) / 1024, "ready_s_median": statistics.median(ready) if ready else None,
        "ready_s_max": max(ready) if ready else None,
        "startup_cpu_s_median": statistics.median(startup_cpu) if startup_cpu else None, "exit_codes": [world.returncode] + [r.returncode for r in robots],
    }


def same_episode(ref: dict, runs: dict[str, dict]) -> None:
    """Each run of ``runs`` (name -> :func:`distributed`'s result) ended well, every process
    with exit code 0, and played ``ref``'s episode: its ticks and decisions, no digest
    mismatch. Else a :class:`~deploy.launcher.LaunchError` naming the run: a figure of a run
    that failed or played another episode is not the figure the report says it is."""
    from deploy.launcher import LaunchError

    for name, d in runs.items():
        if any(d["exit_codes"]):
            raise LaunchError(f"the {name} run's processes exited with codes {d['exit_codes']} (world first)")
        if (d["ticks"], d["decisions"]) != (ref["ticks"], ref["decisions"]):
            raise LaunchError(f"the {name} run played another episode: {d['ticks']} ticks and {d['decisions']} "
                              f"decisions against {ref['ticks']} and {ref['decisions']}")
        if d["digest_mismatch"]:
            raise LaunchError(f"the {name} run had {d['digest_mismatch']} digest mismatch(es): a robot's belief "
                              "was not the world's")


def compile_sources() -> None:
    """Write the project's bytecode first, as an install does: a robot's time to ready is then
    what it is after the first run, whatever PYTHONDONTWRITEBYTECODE says. (Without the cache
    every process compiles the project's modules it imports: 8 robots starting at once took
    1.45 s to ready that way against 1.33 s with it, medians of 3 runs of the same code.)"""
    root = Path(__file__).resolve().parents[1]
    for pkg in ("swarm", "worldsim", "policy", "deploy"):
        compileall.compile_dir(str(root / pkg), quiet=1)


def targets(summary: dict, policy: str) -> list[dict]:
    """The issue's targets, each judged on the measured medians (maxima for time to ready)."""
    onnx = policy.endswith(".onnx")
    out = []
    for n, s in summary.items():
        out.append({"target": "lockstep / in-process wall time (episode)", "robots": n, "measured": f"{s['ratio_episode']:.2f}x",
                    "needed": "<= 1.5x", "result": "met" if s["ratio_episode"] <= 1.5 else "NOT MET"})
        out.append({"target": "robot RSS, peak", "robots": n, "measured": f"{s['rss_mb_max']:.0f} MB", "needed": "<= 150 MB",
                    "result": ("met" if s["rss_mb_max"] <= 150 else "NOT MET") + ("" if onnx else " (not an ONNX policy)")})
        out.append({"target": "time to ready, all at once (max)", "robots": n, "measured": f"{s['ready_s_max']:.2f} s",
                    "needed": "<= 1.5 s", "result": "met" if s["ready_s_max"] <= 1.5 else "NOT MET"})
        out.append({"target": "time to ready, as swarm launch starts them (max)", "robots": n,
                    "measured": f"{s['ready_launch_s_max']:.2f} s", "needed": "<= 1.5 s",
                    "result": "met" if s["ready_launch_s_max"] <= 1.5 else "NOT MET"})
    return out


def main() -> int | None:
    from deploy.launcher import LaunchError

    ap = ArgumentParser(description=__doc__.split("\n\n")[0])  # the first paragraph: a whole sentence
    ap.add_argument("--seeds", type=at_least(1), default=3)
    ap.add_argument("--policy", default="greedy-conn", help="followers' decider (a baseline or a .onnx/.pt file)")
    ap.add_argument("--out", default=checkout("reports/bench_runtime"), help=OUT_HELP)
    ap.add_argument("--benchmarks", default=checkout("BENCHMARKS.md"), help="file whose generated section is rewritten")
    ap.add_argument("--recording", action="store_true",
                    help="instead: the distributed std run with Rerun recording on vs off, side by side")
    ap.add_argument("--echo", help=argparse.SUPPRESS)  # internal: the robot side of round_trip
    ap.add_argument("--rt-server", nargs=2, type=int, help=argparse.SUPPRESS)  # internal: its world side
    ap.add_argument("--raw", action="store_true", help=argparse.SUPPRESS)  # internal: round_trip's raw variant
    a = ap.parse_args()
    if a.echo:
        return _echo(a.echo, raw=a.raw)
    if a.rt_server:
        return _rt_server(*a.rt_server, raw=a.raw)
    if a.recording:
        return recording_ratio(a)
    out = out_stem(a.out, "bench_runtime")
    benchmarks_file(a.benchmarks, report=out.with_name(out.name + ".md"))  # said now, not after the measuring
    rows = []
    commit = git_commit()
    compile_sources()
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        in_process(0, 5, a.policy)  # warm the compiled kernels' cache
        for n in (5, 8):
            for seed in range(a.seeds):
                ip = in_process(seed, n, a.policy)
                try:
                    di = distributed(seed, n, a.policy, tmp)
                    wf = distributed(seed, n, a.policy, tmp, world_first=True)
                    oc = distributed(seed, n, a.policy, tmp, one_core=True)
                    lz = distributed(seed, n, a.policy, tmp, zygote=True)  # as swarm launch starts them
                    same_episode(ip, {"all at once": di, "world up first": wf, "one core": oc, "as swarm launch": lz})
                except LaunchError as exc:  # one line and exit code 1, as swarm launch; no report
                    print(f"bench_runtime: error: {n} robots, seed {seed}: {exc}", file=sys.stderr)
                    return 1
                rt, rt1, rtr = round_trip(), round_trip(one_core=True), round_trip(raw=True)
                chain = ip["decision_ticks"] + ip["decisions"]
                rows.append({"robots": n, "seed": seed, "in_process_s": ip["wall_s"], "in_process_decide_s": ip["decide_s"], **di,
                             "ratio_episode": di["episode_s"] / ip["wall_s"], "ratio_total": di["total_s"] / ip["wall_s"],
                             "ready_world_first_s_median": wf["ready_s_median"], "ready_world_first_s_max": wf["ready_s_max"],
                             "ready_launch_s_median": lz["ready_s_median"], "ready_launch_s_max": lz["ready_s_max"],
                             "startup_cpu_launch_s_median": lz["startup_cpu_s_median"], "rss_mb_launch": lz["rss_mb_max"],
                             "pss_mb_launch": lz["pss_mb_max"],
                             "one_core_episode_s": oc["episode_s"], "one_core_cpu_s": oc["world_cpu_s"] + oc["robots_cpu_s"],
                             "one_core_decide_s": oc["robots_decide_s"],
                             "decision_ticks": ip["decision_ticks"], "chain_round_trips": chain,
                             "rtt_s": rt["rtt_s"], "rtt_one_core_s": rt1["rtt_s"],
                             "rt_cpu_s": rt["cpu_per_msg_world_s"] + rt["cpu_per_msg_robot_s"],
                             "rt_cpu_one_core_s": rt1["cpu_per_msg_world_s"] + rt1["cpu_per_msg_robot_s"],
                             "rtt_raw_s": rtr["rtt_s"], "rt_cpu_raw_s": rtr["cpu_per_msg_world_s"] + rtr["cpu_per_msg_robot_s"],
                             "floor_s": ip["wall_s"] + chain * rt["rtt_s"],
                             "floor_ratio": (ip["wall_s"] + chain * rt["rtt_s"]) / ip["wall_s"],
                             "message_cpu_s": di["messages"] * (rt["cpu_per_msg_world_s"] + rt["cpu_per_msg_robot_s"]) / 2,
                             "own_s": di["episode_s"] - di["waited_states_s"] - di["waited_decisions_s"],
                             "rss_mb_max": max(di["rss_mb_max"], wf["rss_mb_max"]),
                             "startup_cpu_s_median": wf["startup_cpu_s_median"]})
                print(rows[-1], flush=True)
    summary = {}
    for n in (5, 8):
        rs = [r for r in rows if r["robots"] == n]
        summary[n] = {k: statistics.median([r[k] for r in rs]) for k in
                      ("in_process_s", "episode_s", "total_s", "ratio_episode", "ratio_total", "rss_mb_max", "ready_s_median",
                       "ready_world_first_s_median", "in_process_decide_s", "robots_decide_s", "waited_states_s",
                       "waited_decisions_s", "robots_cpu_s", "world_cpu_s", "one_core_episode_s", "one_core_cpu_s",
                       "one_core_decide_s", "messages", "decision_ticks", "decisions", "chain_round_trips", "rtt_s", "rtt_one_core_s",
                       "rtt_raw_s", "rt_cpu_raw_s",
                       "rt_cpu_s", "rt_cpu_one_core_s", "floor_s", "floor_ratio", "message_cpu_s", "startup_cpu_s_median",
                       "own_s", "ready_launch_s_median", "startup_cpu_launch_s_median", "rss_mb_launch",
                       "pss_mb_launch", "robots_other_threads_cpu_s", "world_other_threads_cpu_s")}
        summary[n]["ready_s_max"] = max(r["ready_s_max"] for r in rs)
        summary[n]["ready_world_first_s_max"] = max(r["ready_world_first_s_max"] for r in rs)
        summary[n]["ready_launch_s_max"] = max(r["ready_launch_s_max"] for r in rs)
        summary[n]["rss_mb_launch"] = max(r["rss_mb_launch"] for r in rs)
        summary[n]["pss_mb_launch"] = max(r["pss_mb_launch"] for r in rs)
        summary[n]["rss_mb_max"] = max(r["rss_mb_max"] for r in rs)
    res = {"date": time.strftime("%Y-%m-%d %H:%M:%S"), "cpus": os.cpu_count(), "policy": a.policy,
           "commit": commit_after(commit), "machine": host(), "rows": rows, "summary": summary}
    res["targets"] = targets(summary, a.policy)
    out.with_name(out.name + ".json").write_text(json.dumps(res, indent=2) + "\n")
    md = [f"# Runtime benchmark ({res['date']}, {res['cpus']} cpus, followers: {a.policy}, {a.seeds} seeds)", "",
          f"> commit {res['commit']} · {res['machine']}", "",
          "| target | robots | measured | needed | result |", "|---|---:|---:|---:|---|",
          *(f"| {t['target']} | {t['robots']} | {t['measured']} | {t['needed']} | {t['result']} |" for t in res["targets"]), "",
          "| robots | in-process s | distributed episode s | incl. start-up s | ratio (episode) | ratio (total) | robot RSS max MB | ready, all start at once: median / max s | ready, world up first: median / max s | ready, as swarm launch starts them: median / max s |",
          "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for n, s in summary.items():
        md.append(f"| {n} | {s['in_process_s']:.2f} | {s['episode_s']:.2f} | {s['total_s']:.2f} | {s['ratio_episode']:.2f} | "
                  f"{s['ratio_total']:.2f} | {s['rss_mb_max']:.0f} | {s['ready_s_median']:.2f} / {s['ready_s_max']:.2f} | "
                  f"{s['ready_world_first_s_median']:.2f} / {s['ready_world_first_s_max']:.2f} | "
                  f"{s['ready_launch_s_median']:.2f} / {s['ready_launch_s_max']:.2f} |")
    md += ["", "Where the distributed episode's time goes (medians, seconds):", "",
           "| robots | in-process episode | of it, the decision code | distributed episode | world waiting for radio states | world waiting for decisions | robots' decision code (sum) | the world's own work | CPU: world + robots | of it, threads other than the event loops' (Zenoh's, a policy's): world + robots | distributed, every process on one core | CPU, on one core | of it, the robots' decision code |",
           "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for n, s in summary.items():
        own = s["own_s"]
        md.append(f"| {n} | {s['in_process_s']:.2f} | {s['in_process_decide_s']:.2f} | {s['episode_s']:.2f} | "
                  f"{s['waited_states_s']:.2f} | {s['waited_decisions_s']:.2f} | {s['robots_decide_s']:.2f} | {own:.2f} | "
                  f"{s['world_cpu_s']:.2f} + {s['robots_cpu_s']:.2f} | "
                  f"{s['world_other_threads_cpu_s']:.3f} + {s['robots_other_threads_cpu_s']:.3f} | {s['one_core_episode_s']:.2f} | {s['one_core_cpu_s']:.2f} | {s['one_core_decide_s']:.2f} |")
    md += ["", "Start-up: CPU seconds a robot process spends from its start to ready (imports, policy, session, join;",
           "median, world up first), and that times N over this machine's cores: how long N robots starting together",
           "must take at least, before the world's own start-up. *Forked*: the same for a robot forked from the",
           "zygote that `swarm launch` starts (`deploy.zygote`): its imports are done before it exists. A forked",
           "robot's RSS counts the pages it shares with the zygote and its siblings in full; its PSS counts them in",
           "shares (what it costs the host).", "",
           "| robots | one robot's start-up CPU s | N x that / cores s | ready, all at once: max s | forked: one robot's start-up CPU s | forked: ready max s | forked: robot RSS / PSS max MB |",
           "|---:|---:|---:|---:|---:|---:|---:|"]
    for n, s in summary.items():
        md.append(f"| {n} | {s['startup_cpu_s_median']:.2f} | {n * s['startup_cpu_s_median'] / res['cpus']:.2f} | {s['ready_s_max']:.2f} | "
                  f"{s['startup_cpu_launch_s_median']:.3f} | {s['ready_launch_s_max']:.2f} | {s['rss_mb_launch']:.0f} / {s['pss_mb_launch']:.0f} |")
    cores = f"{res['cpus']} cores"
    md += ["", "What moving the messages costs on this host (medians; round trips measured in the same run, see below):", "",
           f"| robots | decision ticks / decisions / round trips along the chain (in a seed, the first two added) | round trip µs, {cores} / 1 core | CPU per round trip (both sides) µs, {cores} / 1 core | without the event loop: round trip / CPU µs | floor: in-process + chain round trips × round trip, s | floor ratio | messages through the world | their CPU at the measured cost, s |",
           "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for n, s in summary.items():
        # three medians over seeds: the chain's need not be the sum of the other two's
        md.append(f"| {n} | {s['decision_ticks']:.0f} / {s['decisions']:.0f} / {s['chain_round_trips']:.0f} | "
                  f"{s['rtt_s'] * 1e6:.0f} / {s['rtt_one_core_s'] * 1e6:.0f} | {s['rt_cpu_s'] * 1e6:.0f} / {s['rt_cpu_one_core_s'] * 1e6:.0f} | "
                  f"{s['rtt_raw_s'] * 1e6:.0f} / {s['rt_cpu_raw_s'] * 1e6:.0f} | "
                  f"{s['floor_s']:.2f} | {s['floor_ratio']:.2f} | {s['messages']:.0f} | {s['message_cpu_s']:.2f} |")
    md += ["", "Round trip: a world-like router session and a robot-like client, each its own process, bouncing a 400-byte",
           "message 2000 times back to back through the runtime's own transport code (`bench_runtime.round_trip`), once on",
           "this machine's cores and once with both pinned to one core. *Without the event loop*: the same two sessions, each",
           "side reading its messages off a thread queue that the Zenoh callback fills, instead of an asyncio loop's (the",
           "runtime's nodes must run one: what that hand-off costs per message). A lockstep episode needs at least one round trip per",
           "decision tick (observations out, radio states back) and one per decision (request out, plan back), one after",
           "another, so even with free message handling it takes the in-process time plus that many round trips: the floor.",
           "The last column prices every message the world sent or received at half a round trip's CPU.",
           "", "Decisions are sequential in both: a follower decides on the plans of those that decided before it in",
           "the same tick, so the world waits for each decision in turn, and before a decision tick it waits for every",
           "robot's radio state of that tick (the decider must have heard them). Waiting for decisions = the robots'",
           "decision code + one round trip and the robot's message work per decision. CPU: seconds of CPU (all threads) the",
           "world used during the episode and the robots from ready to the end (a little longer than the episode, so the",
           "CPU of a one-core run can come out a little above its wall time); *of it, threads other than the event",
           "loops'*: that less each process's event-loop thread's own CPU (`time.thread_time`), so Zenoh's threads, an",
           "ONNX session's and any other. *On one core*: the same run with every",
           "process pinned to one core. When it takes about as long as on all the cores, the processes hardly ever work at",
           "the same time: each waits for another's message, so the episode lasts as long as the CPU work along that one",
           "chain of messages, and more cores would not shorten it; only less work per message, or fewer messages, does.",
           "", "Each figure is the median over seeds of that figure, a ratio the median of the per-seed ratios (so it",
           "need not equal the ratio of the medians beside it), but for the peaks and worst cases, which are the largest",
           "over seeds: every RSS and PSS figure and every *max* of the times to ready. Every distributed run had the same ticks and decisions",
           "as the in-process run, no digest mismatch, and every process exited with code 0. *The world's own work*: per seed, the episode less the two waits.",
           "Ready = the first robot's start -> this robot's liveliness token. *All at once*: world and robots start together, so the",
           "robots also wait for the world's start-up (map generation, router); *world up first*: the robots start",
           "together once the world's router listens. Both on this machine's cores, N robots starting at the same time,",
           "each a fresh `python -m swarm robot`. *As swarm launch starts them*: a zygote starts with the world and",
           "imports what a robot needs; once the world listens each robot is forked from it (ready = the first fork",
           "request -> this robot's token). A robot on a host of its own starts as in *world up first*, alone.",
           "Targets (the table at the top): ratio <= 1.5x; robot RSS <= 150 MB with an ONNX policy; ready <= 1.5 s."]
    out.with_name(out.name + ".md").write_text("\n".join(md) + "\n")
    cmd = shlex.join(["python", "bench/bench_runtime.py", *sys.argv[1:]])
    section = [f"## Distributed runtime, followers `{a.policy}` (`{cmd.strip()}`)", "",
               f"> {res['date']} · commit {res['commit']} · {res['machine']} · file `{shown(out.with_name(out.name + '.md'))}`", "", *md[4:]]
    rewrite_section(Path(a.benchmarks), "\n".join(section), name=f"bench_runtime {out.name}")
    print("\n".join(md))


def replay_and_merge(tmp: Path, seed: int) -> float:
    """What ``swarm launch`` does after a recorded run: each node's tape into its ``.rrd``
    part, then the parts merged into one verified file. Its wall time, s."""
    from deploy.recording import merge_recordings, replay_tape

    t0 = time.perf_counter()
    parts = [replay_tape(t, t.with_suffix(".rrd")) for t in sorted(tmp.glob(f"*-{seed}-5*.tape"))]
    merge_recordings(parts, tmp / f"merged-{seed}.rrd")
    return time.perf_counter() - t0


def recording_ratio(a) -> int | None:
    from deploy.launcher import LaunchError

    out = out_stem(a.out, "bench_runtime")
    out = out.with_name(out.name + "_recording")
    rows = []
    commit = git_commit()
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        for seed in range(a.seeds):
            try:
                if seed % 2:  # the order alternates, so that neither always runs on a warmer host
                    on = distributed(seed, 5, a.policy, tmp, record=True)
                    off = distributed(seed, 5, a.policy, tmp)
                else:
                    off = distributed(seed, 5, a.policy, tmp)
                    on = distributed(seed, 5, a.policy, tmp, record=True)
                same_episode(off, {"recording off": off, "recording on": on})
            except LaunchError as exc:  # one line and exit code 1; no report
                print(f"bench_runtime: error: seed {seed}: {exc}", file=sys.stderr)
                return 1
            post = replay_and_merge(tmp, seed)
            rows.append({"seed": seed, "off_s": off["episode_s"], "on_s": on["episode_s"], "ratio": on["episode_s"] / off["episode_s"],
                         "rss_off_mb": off["rss_mb_max"], "rss_on_mb": on["rss_mb_max"], "post_s": post,
                         "end_to_end_ratio": (on["total_s"] + post) / off["total_s"]})
            print(rows[-1], flush=True)
    med = statistics.median(r["ratio"] for r in rows)
    out.with_name(out.name + ".json").write_text(json.dumps({"date": time.strftime("%Y-%m-%d %H:%M:%S"), "rows": rows, "median_ratio": med,
                                                       "median_end_to_end_ratio": statistics.median(r["end_to_end_ratio"] for r in rows)}, indent=2) + "\n")
    md = [f"# Recording overhead, distributed lockstep std run, 5 robots ({time.strftime('%Y-%m-%d %H:%M:%S')}, {os.cpu_count()} cpus)", "",
          header_line(commit), "",
          f"Followers: {a.policy}.", "",
          "| seed | recording off s | recording on s | ratio | replay + merge after the run s | end to end ratio | robot RSS max off / on MB |",
          "|---:|---:|---:|---:|---:|---:|---:|"]
    md += [f"| {r['seed']} | {r['off_s']:.2f} | {r['on_s']:.2f} | {r['ratio']:.2f} | {r['post_s']:.2f} | {r['end_to_end_ratio']:.2f} "
           f"| {r['rss_off_mb']:.0f} / {r['rss_on_mb']:.0f} |" for r in rows]
    e2e = statistics.median(r["end_to_end_ratio"] for r in rows)
    md += ["", f"Median ratio: {med:.2f} (target <= 1.3x: {'met' if med <= 1.3 else 'NOT MET'}). Episode time from the world node's metrics (start-up excluded).",
           f"End to end (processes started to one verified .rrd, the replay and merge included): median {e2e:.2f}x.",
           "Each seed's two runs played the same episode (ticks, decisions), with no digest mismatch and every process "
           "ending with exit code 0.",
           "Recording as `swarm launch` does it without a live viewer: every node writes a tape (`--tape`, no Rerun in",
           "its process) that the launcher replays into Rerun after the run and merges. RSS: the robots' peak (VmHWM)."]
    out.with_name(out.name + ".md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from paper import script_main

    script_main(main, "bench_runtime")

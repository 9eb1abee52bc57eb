"""How soon a dead robot process is noticed, by the world node and by its peers.

Each trial starts a world node and ``--robots`` robot processes (as separate ``swarm world``
and ``swarm robot`` commands, on a free loopback port), waits until the episode runs, then
SIGKILLs the last robot by PID (*killed*), or SIGSTOPs it (*hung*: a process that no longer
answers), and lets the episode finish without it. It reads:

* *world*: the time the world's liveliness subscriber saw the robot's token go (its JSON's
  ``lost_wall``) less the time of the kill;
* *peers*: the time each surviving robot logged ``robot K: robot J lost`` (the world's word,
  in the ``alive`` of the next observation that robot processed) less the time of the kill.

All on one host, so one clock (``time.time``). Target (#5): a process that dies is noticed
within 2 s by both.

    python bench/bench_liveliness.py [--trials 5] [--robots 4] [--modes lockstep,realtime]
                                     [--how killed,hung] [--out reports]

Writes ``<out>/bench_liveliness.json`` and ``.md``.
"""

from __future__ import annotations

import json
import os
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paper import OUT_HELP, ArgumentParser, at_least, end_by_pid, git_commit, header_line, out_stem

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from swarm.transport import loopback_endpoint  # noqa: E402
from worldsim.pools import dying_with_me  # noqa: E402

TARGET_S = 2.0
LOST = re.compile(r"robot (\d+): robot (\d+) lost at tick (\d+) \(([0-9.]+)\)")


def _start(argv: list[str], log: Path) -> subprocess.Popen:
    with open(log, "w") as fh:
        return subprocess.Popen([sys.executable, "-m", "swarm", *argv], stdout=fh, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True, cwd=REPO, preexec_fn=dying_with_me())


def trial(tmp: Path, k: int, n: int, mode: str, how: str, seed: int) -> dict:
    ep = loopback_endpoint()
    run = f"lv{k}"
    out = tmp / f"w{k}.json"
    rate = ["--mode", "realtime", "--rate", "20", "--max-ticks", "300"] if mode == "realtime" else []
    procs = [_start(["world", "--map", "std", "--seed", str(seed), "--robots", str(n), "--decider", "greedy-conn",
                     "--run", run, "--listen", ep, "--json", str(out), "--log-level", "INFO", *rate], tmp / f"w{k}.log")]
    try:
        for i in range(n):
            procs.append(_start(["robot", "--id", str(i), "--run", run, "--connect", ep, "--log-level", "INFO"],
                                tmp / f"r{k}-{i}.log"))
        deadline = time.monotonic() + 60
        while "the episode starts" not in (tmp / f"w{k}.log").read_text() and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
        victim = n - 1
        t_kill = time.time()
        os.kill(procs[1 + victim].pid, signal.SIGKILL if how == "killed" else signal.SIGSTOP)
        if procs[0].wait(timeout=120) != 0:  # well inside its test's 170 s: the finally ends them
            raise RuntimeError(f"trial {k}: the world failed:\n{(tmp / f'w{k}.log').read_text()[-3000:]}")
    finally:
        if procs[-1].poll() is None and how == "hung":
            os.kill(procs[-1].pid, signal.SIGKILL)  # stopped: it would not act on SIGTERM
        end_by_pid(procs)
    d = json.loads(out.read_text())
    if [x["robot"] for x in d["lost"]] != [victim]:
        raise RuntimeError(f"trial {k}: the world lost {d['lost']}, not robot {victim}")
    peers = {}
    for i in range(n - 1):
        for m in LOST.finditer((tmp / f"r{k}-{i}.log").read_text()):
            if int(m.group(1)) == i and int(m.group(2)) == victim:
                peers[i] = float(m.group(4)) - t_kill
                break
    if len(peers) != n - 1:
        raise RuntimeError(f"trial {k}: robots {sorted(set(range(n - 1)) - set(peers))} never logged the loss")
    return {"mode": mode, "how": how, "world_s": d["lost_wall"][0] - t_kill, "peers_s": peers, "ticks": d["metrics"]["ticks"],
            "done_reason": d["metrics"]["done_reason"]}


def report(rows: list[dict], args, path: Path) -> None:
    what = " or ".join({"killed": "a SIGKILLed", "hung": "a SIGSTOPped"}.get(h, h) for h in args.how)
    lines = [f"# Liveliness: {what} robot noticed ({time.strftime('%Y-%m-%d %H:%M:%S')}, {os.cpu_count()} cpus)", "",
             header_line(git_commit()), "",
             f"{args.trials} trial(s) per mode, {args.robots} robots on `std` (greedy-conn followers), the last robot "
             "SIGKILLed (*killed*) or SIGSTOPped (*hung*) 0.5 s after the episode starts; seconds from the signal. "
             "The realtime episodes run at 20 Hz to a cap of 300 ticks.", "",
             "| mode | robot | world: median / max s | peers: median / max s (every surviving robot, every trial) | target | "
             "result | episodes completed |", "|---|---|---:|---:|---:|---|---:|"]
    for mode, how in [(m, h) for h in args.how for m in args.modes]:
        mine = [r for r in rows if r["mode"] == mode and r["how"] == how]
        w = [r["world_s"] for r in mine]
        p = [s for r in mine for s in r["peers_s"].values()]
        ok = max(w) <= TARGET_S and max(p) <= TARGET_S
        done = sum(r["done_reason"] in ("explored", "no reachable frontier", "tick cap") for r in mine)
        lines.append(f"| {mode} | {how} | {statistics.median(w):.3f} / {max(w):.3f} | {statistics.median(p):.3f} / {max(p):.3f} "
                     f"| <= {TARGET_S:g} s | {'met' if ok else 'NOT MET'} | {done}/{len(mine)} |")
    lines += ["", "*World*: its liveliness subscriber's callback (Zenoh drops the token when the link closes, "
              "at once for a killed process on this host; for a hung one, once the link lease the robot declared runs out: "
              "1000 ms, `RobotOptions.lease_ms`). *Peers*: the robot's "
              "log line when an observation from the world first marks the robot dead (lockstep batches "
              "observations up to the next decision tick, so peers hear of it up to a few ticks later).", ""]
    path.with_name(path.name + ".md").write_text("\n".join(lines))
    path.with_name(path.name + ".json").write_text(json.dumps({"commit": git_commit(), "trials": rows}, indent=1))


def main() -> None:
    ap = ArgumentParser(description=__doc__.split("\n\n")[0])  # the first paragraph: a whole sentence
    ap.add_argument("--trials", type=at_least(1), default=5)
    ap.add_argument("--robots", type=at_least(2, 64), default=4)
    ap.add_argument("--modes", default="lockstep,realtime")
    ap.add_argument("--how", default="killed,hung", help="killed (SIGKILL) and/or hung (SIGSTOP)")
    ap.add_argument("--out", default=str(REPO / "reports" / "bench_liveliness"), help=OUT_HELP)
    args = ap.parse_args()
    args.modes = [m for m in args.modes.split(",") if m]
    if not args.modes:  # an empty report, exit code 0, had looked like a run
        print("bench_liveliness: --modes names no mode; use lockstep and/or realtime", file=sys.stderr)
        sys.exit(2)
    if bad := [m for m in args.modes if m not in ("lockstep", "realtime")]:
        print(f"bench_liveliness: unknown mode {bad[0]!r}; use lockstep and/or realtime", file=sys.stderr)
        sys.exit(2)
    args.how = [h for h in args.how.split(",") if h]
    if not args.how:
        print("bench_liveliness: --how names no case; use killed and/or hung", file=sys.stderr)
        sys.exit(2)
    if bad := [h for h in args.how if h not in ("killed", "hung")]:
        print(f"bench_liveliness: unknown --how {bad[0]!r}; use killed and/or hung", file=sys.stderr)
        sys.exit(2)
    out = out_stem(args.out, "bench_liveliness")
    rows = []
    with tempfile.TemporaryDirectory() as td:
        for k in range(args.trials):
            for mode, how in [(m, h) for h in args.how for m in args.modes]:
                r = trial(Path(td), len(rows), args.robots, mode, how, seed=k)
                print(f"{mode} {how} trial {k}: world {r['world_s']:.3f} s, peers "
                      + ", ".join(f"{i}: {s:.3f}" for i, s in r["peers_s"].items()), flush=True)
                rows.append(r)
    report(rows, args, out)
    print(out.with_name(out.name + ".md").read_text())


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from paper import script_main

    script_main(main, "bench_liveliness")

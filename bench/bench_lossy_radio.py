"""Lossy radio: 20 % datagram loss per hop and 50 ms delay per hop injected in the medium,
realtime mode; does the episode complete, and what is the comm ratio (shielded deciders)?

    python bench/bench_lossy_radio.py [--seeds 2] [--rate 20] [--out reports/bench_lossy_radio] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from swarm.runargs import real
from swarm.transport import free_port
from worldsim.engine import DEADLOCK_RULE

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paper import (
    OUT_HELP,
    ArgumentParser,
    at_least,
    checkout,
    fraction,
    git_commit,
    header_line,
    out_stem,
)


def one(seed: int, rate: float, tmp: Path, loss: float, latency_ms: float, n: int, keep: Path | None = None) -> dict:
    """One realtime episode; ``keep``: write the processes' logs and the world's JSON there
    (else in ``tmp``). A world that fails is a :class:`~deploy.launcher.LaunchError` naming
    its exit code and the last lines of its log."""
    from deploy.launcher import LaunchError, tail

    ep = f"tcp/127.0.0.1:{free_port()}"
    where = keep / f"seed{seed}" if keep is not None else tmp
    where.mkdir(parents=True, exist_ok=True)
    out = where / f"m{seed}.json"
    logs = [open(where / f"{name}.log", "w")  # noqa: SIM115
            for name in ["world", *(f"robot{i}" for i in range(n))]]
    run = f"lossy{seed}"
    world = subprocess.Popen([sys.executable, "-m", "swarm", "world", "--map", "std", "--seed", str(seed),
                              "--robots", str(n), "--mode", "realtime", "--rate", str(rate), "--decider", "greedy-conn",
                              "--loss", str(loss), "--latency-ms", str(latency_ms), "--run", run, "--listen", ep,
                              "--json", str(out)], stdout=logs[0], stderr=subprocess.STDOUT)
    robots = [subprocess.Popen([sys.executable, "-m", "swarm", "robot", "--id", str(i), "--run", run, "--connect", ep,
                                "--log-level", "INFO"], stdout=logs[1 + i], stderr=subprocess.STDOUT) for i in range(n)]
    t0 = time.monotonic()
    try:
        world.wait(timeout=900)
        # a robot that had ended by then with a code other than 0 failed during the run (those
        # still running are ended below, as the episode is over)
        failed = [i for i, r in enumerate(robots) if r.poll() not in (None, 0)]
    finally:
        for p in [world, *robots]:
            if p.poll() is None:
                p.terminate()
            p.wait(timeout=10)
        for f in logs:
            f.close()
    if world.returncode != 0 or not out.is_file():
        lines = tail(where / "world.log", 3)
        kept = f"log: {where / 'world.log'}" if keep is not None else "pass --keep DIR to keep its log"
        raise LaunchError(f"seed {seed}: the world node exited with code {world.returncode}"
                          f"{'' if out.is_file() else ' and wrote no ' + out.name}: "
                          f"{' | '.join(lines) if lines else '(empty log)'} ({kept})")
    d = json.loads(out.read_text())
    m = d["metrics"]
    return {"seed": seed, "ticks": m["ticks"], "done_reason": m["done_reason"], "comm_ratio": m["comm_ratio"],
            "coverage": m["coverage"], "wall_s": time.monotonic() - t0, "medium": d["medium"],
            "splits": m["disconnections"], "deadlock_moves": d["deadlock_moves"],
            "decisions": m["decisions"], "late_answers": d["counters"].get("late_answers", 0),
            "exit_codes": [world.returncode] + [r.returncode for r in robots], "robots_failed": failed}


def render(rows: list[dict], a: argparse.Namespace, header: str) -> list[str]:
    """The report's lines: the table of seeds and the target's verdict."""
    md = [f"# Lossy radio ({time.strftime('%Y-%m-%d %H:%M:%S')}): {a.loss:.0%} loss and {a.latency_ms:g} ms per hop, "
          f"realtime {a.rate:g} Hz, {a.robots} robots, std map, greedy-conn (shield built in)", "", header, "",
          "| seed | ticks | end | comm ratio | splits | of them, the deadlock rule's | coverage | datagrams lost | delivered | decisions | robot-ticks stood waiting for a late answer | robots that failed |",
          "|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    md += [f"| {r['seed']} | {r['ticks']} | {r['done_reason']} | {r['comm_ratio']:.4f} | {r['splits']} | "
           f"{r['deadlock_moves']} | {r['coverage']:.3f} | {r['medium']['dropped_loss']} | {r['medium']['delivered']} | "
           f"{r['decisions']} | {r['late_answers']} | {', '.join(map(str, r.get('robots_failed', []))) or 'none'} |"
           for r in rows]
    md += ["", "*Splits*: the times the comm graph split. *The deadlock rule's*: the splits where a robot went on "
           f"after {DEADLOCK_RULE} (the world's events name the robot; `--keep` keeps them). A split that is not the "
           "rule's, with no robot lost, would be a bug. *Stood waiting*: robot-ticks in which a robot that had been "
           "asked to decide stood still because its plan had not come by the tick. *Robots that failed*: those that "
           "had exited with a code other than 0 before the world ended the episode (the comm ratio has 4 decimals, so "
           "that one under 0.99 never shows as 0.990)."]
    ok = all(r["done_reason"] == "explored" and r["comm_ratio"] >= 0.99 and not r.get("robots_failed") for r in rows)
    verdict = "met in every seed." if ok else "NOT MET in some seed (see the table)."
    return [*md, "", f"Target: the episode completes, no robot fails and the comm ratio is >= 99 % with the shield: {verdict}"]


def main() -> int:
    ap = ArgumentParser(description=__doc__.split("\n\n")[0])  # the first paragraph: a whole sentence
    ap.add_argument("--seeds", type=at_least(1), default=2)
    ap.add_argument("--rate", type=real, default=20.0)
    ap.add_argument("--robots", type=at_least(2, 64), default=5)
    ap.add_argument("--loss", type=fraction, default=0.2)
    ap.add_argument("--latency-ms", type=real, default=50.0)
    ap.add_argument("--out", default=checkout("reports/bench_lossy_radio"), help=OUT_HELP)
    ap.add_argument("--keep", default=None, help="keep every process's log and the world's JSON here")
    a = ap.parse_args()
    from deploy.config import RunConfig
    from deploy.launcher import LaunchError
    from swarm.runargs import runtime_from_args
    from worldsim.errors import check_writable

    # the world's own checks of --rate and --latency-ms (the flag named), before any work
    runtime_from_args(argparse.Namespace(mode="realtime", rate=a.rate, loss=a.loss, latency_ms=a.latency_ms),
                      RunConfig())
    if a.keep is not None:
        check_writable(a.keep, "--keep", folder=True)
    out = out_stem(a.out, "bench_lossy_radio")
    commit = git_commit()
    rows = []
    with tempfile.TemporaryDirectory() as td:
        for seed in range(a.seeds):
            try:
                rows.append(one(seed, a.rate, Path(td), a.loss, a.latency_ms, a.robots,
                                Path(a.keep) if a.keep is not None else None))
            except LaunchError as exc:  # a run that failed: one line and exit code 1, as swarm launch
                print(f"bench_lossy_radio: error: {exc}", file=sys.stderr)
                return 1
            print(rows[-1], flush=True)
    out.with_name(out.name + ".json").write_text(json.dumps({"date": time.strftime("%Y-%m-%d %H:%M:%S"), "args": vars(a),
                                                   "rows": rows}, indent=2) + "\n")
    md = render(rows, a, header_line(commit))
    out.with_name(out.name + ".md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from paper import script_main

    script_main(main, "bench_lossy_radio")
